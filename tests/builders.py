"""The suite's shared builders: detection tables built from scripts without rendering video
(keyframed tag tracks, `Script`; a canonical session performing a given sequence,
`canonical_script`; the simulator's exact plans, `plan_detections`), synthetic top-down clips
(`compose_clip`), and small helpers the test modules share."""

from __future__ import annotations

import contextlib
import io
import os
import signal
import threading
from collections import defaultdict
from collections.abc import Callable, Sequence
from concurrent.futures import process as futures_process
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pandas as pd
import pytest
from rerun.chunk import RrdReader

from pipeline.cli import main
from pipeline.ingest.stage import ingest_recording
from pipeline.model.rig import Rig

FPS = 30.0
T0_NS = 5_000_000_000  # recordings need not start at 0
CORNERS = {0: (4.0, 4.0), 1: (116.0, 4.0), 2: (116.0, 76.0), 3: (4.0, 76.0)}


@dataclass
class Script:
    """Keyframed tag positions (linear between keys) and intervals where a tag is hidden."""

    duration: float
    keys: dict[int, list[tuple[float, float, float]]] = field(default_factory=dict)
    hidden: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    wobble: dict[int, list[tuple[float, float, float]]] = field(default_factory=dict)  # t0, t1, amp

    def rest(self, tag: int, xy: Sequence[float], t: float = 0.0) -> Script:
        self.keys.setdefault(tag, []).append((t, float(xy[0]), float(xy[1])))
        return self

    def move(self, tag: int, t0: float, t1: float, dest: Sequence[float]) -> Script:
        """Stay until t0, then travel at constant speed to `dest`, arriving at t1."""
        _, x, y = self.keys[tag][-1]
        self.keys[tag] += [(t0, x, y), (t1, float(dest[0]), float(dest[1]))]
        return self

    def hide(self, tag: int, t0: float, t1: float) -> Script:
        self.hidden.setdefault(tag, []).append((t0, t1))
        return self

    def times(self) -> np.ndarray:
        return np.arange(int(round(self.duration * FPS)) + 1) / FPS

    def position(self, tag: int, t: np.ndarray) -> np.ndarray:
        keys = np.asarray(self.keys[tag])
        xy = np.stack([np.interp(t, keys[:, 0], keys[:, 1]), np.interp(t, keys[:, 0], keys[:, 2])], axis=1)
        for t0, t1, amp in self.wobble.get(tag, []):
            inside = (t > t0) & (t < t1)
            xy[inside, 0] += amp * np.sin(2 * np.pi * 1.5 * t[inside])
            xy[inside, 1] += 0.6 * amp * np.sin(2 * np.pi * 3.0 * t[inside] + 1.0)
        return xy

    def detections(self, *, participant: str = "P01", task: str = "canonical", noise_cm: float = 0.0,
                   corners: bool = True, seed: int = 0, extra: pd.DataFrame | None = None) -> pd.DataFrame:
        rng = np.random.default_rng(seed)
        t = self.times()
        frames = np.arange(t.size)
        parts = []
        tags = dict.fromkeys(CORNERS) if corners else {}
        for tag in [*tags, *self.keys]:
            xy = (np.repeat([CORNERS[tag]], t.size, axis=0) if tag in CORNERS else self.position(tag, t))
            visible = np.ones(t.size, dtype=bool)
            for t0, t1 in self.hidden.get(tag, []):
                visible &= ~((t >= t0) & (t <= t1))
            xy = xy + rng.normal(0.0, noise_cm, xy.shape) if noise_cm else xy
            parts.append(pd.DataFrame({"frame": frames[visible], "tag_id": tag,
                                       "x": xy[visible, 0], "y": xy[visible, 1]}))
        rows = pd.concat(parts, ignore_index=True).sort_values(["frame", "tag_id"], kind="stable")
        n = len(rows)
        out = pd.DataFrame({
            "participant": participant, "task": task,
            "frame": rows["frame"].to_numpy(np.int64),
            "t_ns": (t_ns := T0_NS + np.round(rows["frame"].to_numpy() / FPS * 1e9).astype(np.int64)),
            "time": pd.to_datetime(t_ns, unit="ns", utc=True),
            "tag_id": rows["tag_id"].to_numpy(np.int64),
            "cx": rows["x"].to_numpy() * 10, "cy": rows["y"].to_numpy() * 10,
            "corners": [[0.0] * 8] * n, "decision_margin": 60.0, "hamming": 0,
            "table_x_cm": rows["x"].to_numpy(), "table_y_cm": rows["y"].to_numpy(),
            "accepted": True, "reject_reason": None,
        })
        if extra is not None:
            out = pd.concat([out, extra], ignore_index=True).sort_values(["frame", "tag_id"], kind="stable")
        return out.reset_index(drop=True)


# canonical layout: storage homes (x < 40) and workbench destinations near the anchors
HOME = {12: (9.0, 12.0), 13: (20.0, 12.0), 14: (31.0, 12.0), 15: (9.0, 23.0), 16: (31.0, 66.0)}
DEST = {12: (76.0, 28.0), 13: (86.0, 54.0), 14: (104.0, 36.0), 15: (56.0, 46.0)}
BOXES = {10: (66.0, 36.0), 11: (96.0, 46.0)}
# what each canonical action moves: place object, or tool target
PLACE = {0: 12, 1: 13, 2: 14, 5: 15}
TOOL = {3: 12, 4: 13}


@dataclass(frozen=True)
class Truth:
    action: int
    t_start: float
    t_end: float


def canonical_script(sequence: Sequence[int] = (0, 1, 2, 3, 4, 5), *, hide_carry: bool = True,
                     dwell: float = 3.0, dwells: dict[int, float] | None = None, lead_s: float = 2.0,
                     tail_s: float | None = None) -> tuple[Script, list[Truth]]:
    """A canonical session performing `sequence`; returns the script and the true spans.

    `dwells` overrides the tool dwell of single actions (a short one leaves no event). The
    first action starts `lead_s` after the first frame; with `tail_s`, the last frame comes
    that long after the last action ends (else 4 s after a tool's, 3.5 s after a place's)."""
    script = Script(duration=0.0)
    for tag, xy in {**HOME, **BOXES}.items():
        script.rest(tag, xy)
    t = lead_s
    truth = []
    for action in sequence:
        if action in PLACE:
            tag = PLACE[action]
            t1 = t + 1.0
            script.move(tag, t, t1, DEST[tag])
            if hide_carry:
                script.hide(tag, t - 0.2, t1 + 0.3)  # the hand covers it from the grasp to the release
            truth.append(Truth(action, t, t1))
            t = t1 + 1.5
        else:
            dwell_s = (dwells or {}).get(action, dwell)
            target = DEST[TOOL[action]]
            head = (target[0] + 0.8, target[1] - 0.6)
            arrive = t + 1.0
            script.move(16, t, arrive, head)
            script.hide(TOOL[action], arrive - 0.1, arrive + dwell_s + 0.1)  # under the tool
            script.wobble.setdefault(16, []).append((arrive, arrive + dwell_s, 0.5))
            script.move(16, arrive + dwell_s, arrive + dwell_s + 1.0, HOME[16])
            truth.append(Truth(action, arrive, arrive + dwell_s))
            t = arrive + dwell_s + 2.0
    script.duration = t + 2.0 if tail_s is None else truth[-1].t_end + tail_s
    return script, truth


def plan_detections(plan, rig, task: str, seed: int, noise_cm: float = 0.05) -> pd.DataFrame:
    """Detections straight from the simulator's exact tracks: a held part is hidden by the hand,
    a target by a tool head within 3 cm (no rendering, so this stays fast)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(np.ceil(plan.duration * FPS))) / FPS
    rig_task = rig.tasks[task]
    tools = [o.id for o in rig_task.storage if o.kind == "tool"]
    pose = {tag: plan.pose(tag, t)[0] for tag in rig_task.tag_ids}
    parts = []
    for tag in rig_task.tag_ids:
        visible = np.ones(t.size, dtype=bool)
        if tag not in tools:
            for hold in plan.holds:
                if hold.tag == tag:
                    visible &= ~((t >= hold.t0) & (t <= hold.t1))
            for tool in tools:
                visible &= np.hypot(*(pose[tool] - pose[tag]).T) > 3.0
        xy = pose[tag] + rng.normal(0.0, noise_cm, pose[tag].shape)
        f = np.flatnonzero(visible)
        parts.append(pd.DataFrame({"frame": f, "t_ns": np.round(t[f] * 1e9).astype(np.int64), "tag_id": tag,
                                   "table_x_cm": xy[f, 0], "table_y_cm": xy[f, 1], "accepted": True}))
    return pd.concat(parts, ignore_index=True).sort_values(["frame", "tag_id"], kind="stable")


# ------------------------------------------------------------------ synthetic top-down clips

PX_PER_CM = 8.0           # of the top-down canvas
SIZE = (960, 640)         # camera image
CLIP_FPS = 30  # of compose_clip's videos
# canvas px -> camera px: a little rotation, scale and perspective
CAMERA = np.array([[0.95, 0.03, 22.0], [-0.02, 0.96, 18.0], [1e-5, -2e-5, 1.0]])
Layout = Callable[[int], dict[int, tuple[float, float]]]


def _tag_patch(tag: int, size_cm: float) -> np.ndarray:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    side = int(round(size_cm * PX_PER_CM))
    marker = cv2.resize(cv2.aruco.generateImageMarker(dictionary, tag, 8), (side, side),
                        interpolation=cv2.INTER_NEAREST)
    quiet = int(PX_PER_CM)
    return cv2.copyMakeBorder(np.where(marker > 127, 235, 25).astype(np.uint8),
                              quiet, quiet, quiet, quiet, cv2.BORDER_CONSTANT, value=235)


def _paste(canvas: np.ndarray, patch: np.ndarray, xy: tuple[float, float]) -> None:
    h, w = patch.shape
    x0, y0 = int(round(xy[0] * PX_PER_CM - w / 2)), int(round(xy[1] * PX_PER_CM - h / 2))
    canvas[y0:y0 + h, x0:x0 + w] = patch


def compose_clip(path: Path, rig: Rig, layout: Layout, frames: int, corners: bool = True,
                 camera: Callable[[int], np.ndarray] = lambda f: CAMERA) -> Path:
    """An MCAP of a synthetic top-down clip: corner tags, `layout(frame)` = {tag: table xy}."""
    rng = np.random.default_rng(0)
    base = np.full((int(80 * PX_PER_CM), int(120 * PX_PER_CM)), 150, np.uint8)
    base += rng.integers(0, 12, base.shape, dtype=np.uint8)  # some table texture
    if corners:
        for corner in rig.corners:
            _paste(base, _tag_patch(corner.id, rig.corner_tag_size_cm), corner.center)
    patches: dict[int, np.ndarray] = {}
    mp4 = path.with_suffix(".mp4")
    with av.open(str(mp4), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(CLIP_FPS))
        stream.width, stream.height, stream.pix_fmt = SIZE[0], SIZE[1], "yuv420p"
        stream.options = {"preset": "ultrafast", "crf": "18", "bf": "0", "g": str(CLIP_FPS)}
        for f in range(frames):
            canvas = base.copy()
            for tag, xy in layout(f).items():
                size = rig.corner_tag_size_cm if tag in rig.corner_ids else rig.object_tag_size_cm
                patch = patches.setdefault(tag, _tag_patch(tag, size))
                _paste(canvas, patch, xy)
            image = cv2.warpPerspective(canvas, camera(f), SIZE, flags=cv2.INTER_LINEAR,
                                        borderValue=90)
            noisy = np.clip(image + rng.normal(0, 1.5, image.shape), 0, 255).astype(np.uint8)
            frame = av.VideoFrame.from_ndarray(cv2.cvtColor(noisy, cv2.COLOR_GRAY2BGR), format="bgr24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    ingest_recording(mp4, path, participant="P01", task="canonical")
    return path


def _canonical_layout(f: int) -> dict[int, tuple[float, float]]:
    """Fixed boxes at their rig positions, a bolt sliding slowly, a false tag id 99, and
    a short bolt that teleports far away for two frames (40, 41) and comes back."""
    layout = {10: (66.0, 36.0), 11: (96.0, 46.0), 12: (15.0 + 0.2 * f, 20.0), 99: (25.0, 60.0),
              13: (15.0, 40.0)}
    if f in (40, 41):
        layout[13] = (85.0, 70.0)
    return layout


def run(*argv: str) -> tuple[int, list[str], str]:
    """`pipeline ARGV` in-process: (exit code, printed lines, stderr)."""
    printed, errors = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(errors):
        code = main(list(argv))
    return code, printed.getvalue().splitlines(), errors.getvalue()


def interrupt_pool_start(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C lands while a process pool starts its manager thread: the moment at which an
    unprotected pool can no longer be shut down ("cannot join thread before it is started")."""
    def start(self: threading.Thread) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        threading.Thread.start(self)

    monkeypatch.setattr(futures_process._ExecutorManagerThread, "start", start, raising=False)


def read_rrd(path: Path, only: tuple[str, ...] | None = None) -> dict[str, list[dict]]:
    """Entity path -> rows (dicts of column -> value) of every chunk of the recording
    (of the entities at or below the paths `only` names)."""
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        entity = chunk.entity_path
        if only is None or any(entity == p or entity.startswith(p.rstrip("/") + "/") for p in only):
            rows[entity].extend(chunk.to_record_batch().to_pylist())
    return rows


def demonstration_csv(study, task: str, sequence) -> str:
    """A hand annotation of `sequence` (action ids): 1-based steps, action names."""
    return "step,action\n" + "".join(f"{k + 1},{study.tasks[task].actions[int(a)].name}\n"
                                     for k, a in enumerate(sequence))


def annotated_manifest(participant: str, *, questionnaire: str | Path | None,
                       actual: str = 'demonstration = "actual.csv"') -> str:
    """A session.toml with CSV demonstrations (no video); `actual` replaces the actual
    recording's line (a video, say); no questionnaire line when it is None."""
    answers = "" if questionnaire is None else f'questionnaire = "{questionnaire}"\n'
    return (f'participant = "{participant}"\n{answers}'
            f'[recordings.canonical]\ndemonstration = "canonical.csv"\n[recordings.actual]\n{actual}\n')


def annotated_sessions(study, root: Path, count: int, *, seed: int, export: str = "data",
                       only: int | None = None) -> list:
    """`count` simulated participants: their questionnaire export in root/<export>/
    survey_data.csv, and (the first `only` of them, else all) as annotated sessions in
    root/sessions/<P>/ (canonical.csv, actual.csv, session.toml). Returns the people."""
    from pipeline.simulate.study import simulate_study

    people = simulate_study(study, root / export, count, seed=seed)
    for person in people[:only]:
        folder = root / "sessions" / person.participant
        folder.mkdir(parents=True)
        for task in ("canonical", "actual"):
            (folder / f"{task}.csv").write_text(demonstration_csv(study, task, person.sequences[task]))
        (folder / "session.toml").write_text(annotated_manifest(
            person.participant, questionnaire=f"../../{export}/survey_data.csv"))
    return people


def ingested_with_short_chunks(rendered_canonical: Path, root: Path) -> dict[str, Path]:
    """A one-recording session (P02, the rendered canonical video), ingested into root/out,
    and a study file with 1 s detect chunks (a dozen chunks: a signal sent at the first one
    finds most of the work ahead). Returns {"session", "study", "out"}."""
    import shutil

    folder = root / "session"
    folder.mkdir()
    shutil.copy(rendered_canonical.with_suffix(".mp4"), folder / "canonical.mp4")
    (folder / "session.toml").write_text('participant = "P02"\n'
                                         '[recordings.canonical]\nvideo = "canonical.mp4"\n')
    study = root / "study.toml"
    text = (Path(__file__).resolve().parents[1] / "sessions" / "study.toml").read_text()
    assert "\nchunk_s = 10.0" in text
    study.write_text(text.replace("\nchunk_s = 10.0", "\nchunk_s = 1.0"))
    out = root / "out"
    assert main(["ingest", str(folder), "--out", str(out)]) == 0
    return {"session": folder, "study": study, "out": out}


def system_tool(name: str, what: str, *, under_ci: bool | None = None) -> str:
    """The path of a system tool a test needs (`what` names it for the reader); absent ->
    skip, except under CI (the suite's starting environment, unless told) where it must be."""
    import shutil

    from tests.conftest import UNDER_CI

    path = shutil.which(name)
    if path is None:
        reason = f"{what} is not installed (`.ci/install-system-deps` installs it)"
        if UNDER_CI if under_ci is None else under_ci:
            pytest.fail(f"{reason}; under CI it is required")
        pytest.skip(reason)
    return path
