"""Session manifests (`sessions/<id>/session.toml`): load, validate, typed config.

Paths in a manifest are relative to the manifest. A recording is either a
video (file or image folder) or a hand-annotated demonstration CSV.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pipeline.model.errors import InputError
from pipeline.model.inputs import not_regular, read_regular
from pipeline.model.names import check_participant
from pipeline.model.schemas import validate
from pipeline.model.study import Study
from pipeline.model.tomlfile import loads_toml

MANIFEST = "session.toml"
# Beside a simulated session's manifest: the [simulated] its files were rendered from and each
# file's SHA-256 (simulate/session.py writes it), so that a changed [simulated] renders them
# again, replacing only files that are still the ones rendered.
RENDER_RECORD = "rendered.json"
_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
_LAST = dt.datetime(2262, 4, 11, tzinfo=dt.UTC)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the overhead camera, in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()
    distortion_model: str = "plumb_bob"


@dataclass(frozen=True)
class Recording:
    task: str
    video: Path | None
    demonstration: Path | None
    start_time_ns: int | None  # UTC nanoseconds since the epoch; None: not given (ingest takes the video's)
    fps: float | None  # only for image folders
    clip: tuple[float, float] | None = None  # (in, out) seconds from the video's first frame


@dataclass(frozen=True)
class Simulated:
    """How a synthetic session was made, so its files can be rendered on first use."""

    seed: int
    user_id: int = 1
    profile: str = "default"
    width: int = 1280
    height: int = 720
    fps: float = 30.0
    lens: str | None = None  # "wide": barrel distortion; the manifest's [camera] gives it
    effects: tuple[str, ...] | None = None  # real-rig effects (simulate.render.EFFECTS); None: the profile's
    population: str = "optimal"  # whom the participant is drawn from (simulate/population.py)


@dataclass(frozen=True)
class Session:
    participant: str
    manifest: Path
    recordings: dict[str, Recording]
    questionnaire: Path | None = None
    camera: Intrinsics | None = None
    simulated: Simulated | None = None

    @property
    def root(self) -> Path:
        return self.manifest.parent

    def missing_files(self) -> list[tuple[str, Path]]:
        """(manifest key, path) of every referenced file that does not exist."""
        missing = []
        for task, rec in self.recordings.items():
            for kind, path in (("video", rec.video), ("demonstration", rec.demonstration)):
                if path is not None and not _exists(path, self.manifest, f"recordings.{task}.{kind}"):
                    missing.append((f"recordings.{task}.{kind}", path))
        if self.questionnaire is not None and not _exists(self.questionnaire, self.manifest, "questionnaire"):
            missing.append(("questionnaire", self.questionnaire))
        return missing

    def needs_render(self) -> bool:
        """A simulated session with files missing, or rendered from another [simulated] than
        the manifest's (its render record says so; files without a record are left as they are)."""
        if self.simulated is None:
            return False
        record = self.render_record()
        return bool(self.missing_files()) or (record is not None and record.get("simulated")
                                              != simulated_fields(self.simulated))

    def render_record(self) -> dict[str, Any] | None:
        """The render record beside the manifest (None: there is none, or it is not ours)."""
        try:
            record = json.loads((self.root / RENDER_RECORD).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return record if isinstance(record, dict) and isinstance(record.get("files"), dict) else None


def simulated_fields(simulated: Simulated) -> dict[str, Any]:
    """[simulated] as its render record keeps it (JSON: tuples as lists)."""
    return json.loads(json.dumps(asdict(simulated)))


def _exists(path: Path, manifest: Path, key: str) -> bool:
    """Whether `path` exists; a path that cannot even be looked up (a name over 255 bytes, a
    loop of links) is bad input of the manifest, not a traceback."""
    try:
        path.stat()
    except (FileNotFoundError, NotADirectoryError):
        return False
    except OSError as exc:
        raise InputError(manifest, key, f"{exc.strerror}: {path}") from None
    return True


def manifest_path(session: str | Path) -> Path:
    """A session folder or its manifest -> the manifest's path."""
    path = Path(session)
    return path / MANIFEST if path.is_dir() or path.suffix != ".toml" else path


def _start_time_ns(value: Any, file: Path, where: str) -> int:
    if isinstance(value, dt.datetime):
        moment = value
    else:
        try:
            moment = dt.datetime.fromisoformat(str(value).replace("Z", "+00:00"))
        except ValueError:
            raise InputError(file, where, f"expected an RFC 3339 time such as "
                             f"2026-01-31T14:05:00Z, got '{value}'") from None
    if moment.tzinfo is None:
        raise InputError(file, where, "expected a time zone (e.g. 'Z' or '+01:00')")
    if not _EPOCH <= moment < _LAST:  # log times are unsigned; int64 nanoseconds end in 2262
        raise InputError(file, where, f"expected a time between 1970-01-01 and 2262-04-11, got "
                         f"{moment.isoformat()}")
    return int(moment.timestamp()) * 1_000_000_000 + moment.microsecond * 1000


_CLOCK = re.compile(r"(?:(?:(\d+):)?([0-5]?\d):)?(\d+(?:\.\d+)?)")


def clip_seconds(value: Any, file: Path, where: str) -> float:
    """A time from the video's start: seconds (a number) or "[[HH:]MM:]SS[.fff]"."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        seconds = float(value)
    else:
        match = _CLOCK.fullmatch(str(value))
        if match is None:
            raise InputError(file, where, f"expected seconds or a time such as 00:01:10.5, got {value!r}")
        hours, minutes, rest = match.groups()
        seconds = int(hours or 0) * 3600 + int(minutes or 0) * 60 + float(rest)
        if minutes is not None and float(rest) >= 60:
            raise InputError(file, where, f"seconds must be below 60 in {value!r}")
    if not (math.isfinite(seconds) and seconds >= 0):
        raise InputError(file, where, f"expected a time at or after the video's start, got {value!r}")
    return seconds


def _clip(rec: dict[str, Any], file: Path, where: str) -> tuple[float, float]:
    if "video" not in rec:
        raise InputError(file, f"{where}.clip", "a clip needs a `video` to cut it from")
    start, end = (clip_seconds(v, file, f"{where}.clip[{i}]") for i, v in enumerate(rec["clip"]))
    if end <= start:
        raise InputError(file, f"{where}.clip", f"the out-point ({end:g} s) must come after the "
                         f"in-point ({start:g} s)")
    return start, end


def load_session(session: str | Path, study: Study, check_files: bool = True) -> Session:
    """Read and validate a manifest; with `check_files`, every referenced file must exist."""
    path = manifest_path(session)
    try:
        text = read_regular(path).decode("utf-8")
    except OSError as exc:
        raise InputError(path, None, f"cannot read session manifest ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise InputError(path, None, f"not valid TOML: {exc}") from None
    document = loads_toml(text, path)
    # TOML datetimes are not JSON types: validate them as strings, parse them below.
    validate(_jsonable(document), "session.schema.json", path)
    check_participant(document["participant"], file=path, where="participant")
    root = path.parent
    recordings = {}
    for task, rec in document["recordings"].items():
        where = f"recordings.{task}"
        if task not in study.tasks:
            raise InputError(path, where, f"unknown task '{task}' (study tasks: {sorted(study.tasks)})")
        recordings[task] = Recording(
            task=task,
            video=root / rec["video"] if "video" in rec else None,
            demonstration=root / rec["demonstration"] if "demonstration" in rec else None,
            start_time_ns=_start_time_ns(rec["start_time"], path, f"{where}.start_time")
            if "start_time" in rec else None,
            fps=rec.get("fps"),
            clip=_clip(rec, path, where) if "clip" in rec else None,
        )
    camera = document.get("camera")
    simulated = document.get("simulated")
    result = Session(
        participant=document["participant"],
        manifest=path,
        recordings=recordings,
        questionnaire=root / document["questionnaire"] if "questionnaire" in document else None,
        camera=Intrinsics(**{**camera, "distortion": tuple(camera.get("distortion", ()))})
        if camera else None,
        simulated=Simulated(**{**simulated, **({"effects": tuple(simulated["effects"])}
                                                if "effects" in simulated else {})})
        if simulated else None,
    )
    if check_files:
        require_files(result)
    return result


def require_files(session: Session) -> None:
    for key, missing in session.missing_files():
        raise InputError(session.manifest, key, f"file not found: {missing}")
    # A FIFO or device would block or never end when read: refused here, before any stage.
    named = [(f"recordings.{task}.{kind}", path, kind == "video")
             for task, rec in session.recordings.items()
             for kind, path in (("video", rec.video), ("demonstration", rec.demonstration))]
    named.append(("questionnaire", session.questionnaire, False))
    for key, path, folder_ok in named:
        problem = not_regular(path, folder_ok=folder_ok) if path is not None else None
        if problem is not None:
            raise InputError(session.manifest, key, f"{problem}: {path}")


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    if isinstance(value, dt.datetime | dt.date | dt.time):
        return value.isoformat()
    return value
