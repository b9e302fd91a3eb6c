"""What the pipeline may replace: the files a command recorded writing, and nothing else.

The commands that replace a folder whole (`study reproduce`, `simulate study`,
`simulate session`, the OUT/study folder of `study run`) stage the new folder beside the old
one and swap it in (`staged_directory`). They leave a record in it (`layout.OUTPUT_MARKER`:
the pipeline's name and version, the command, and the SHA-256 of every file it wrote). That
record is the only authority (docs/ownership.md): an existing folder is replaced only when it
is empty, or it is this command's (its record names this command) and every file in it is
listed in the record unchanged. A file the record does not list is refused with one line
naming it and what to do, whatever it is: a user's file, a renamed copy of the command's own
table, or another command's output with the pipeline's provenance (a `pipeline run` tree, an
older version's folder, which has no record). So is a folder whose record names another
command, a folder inside one whose record lists files in it, a `--out` that is a regular file,
that is or holds an input, or that is or holds the current directory. Only the files listed
in the old folder's record are removed from it. Commands that write into OUT/<participant>/
(`pipeline run`, its stages, `study run`) refuse an OUT that another command made whole
(`check_output_tree`). A later stage that rewrites a file of a recorded folder (`review
--study`, `study run`'s status) records it (`recorded_write`).
"""

from __future__ import annotations

import contextlib
import html
import json
import os
import re
import secrets
import shutil
import stat
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.io.atomic import (
    HOST,
    _fsync,
    _mkdir,
    atomic_path,
    current_umask,
    output_error,
    sweep_stale,
    temporary_prefix,
    write_text_atomic,
)
from pipeline.io.faults import checkpoint
from pipeline.io.layout import OUTPUT_MARKER, RERUN_APPLICATION_ID
from pipeline.io.provenance import sha256_file
from pipeline.model.errors import OutputError

PACKAGE = "assembly-pipeline"
WHERE = "--out"


@dataclass(frozen=True)
class Existing:
    """An existing output folder, file by file: what the pipeline wrote and what it did not."""

    path: Path
    ours: tuple[Path, ...]  # files (relative) the command's record lists, unchanged
    foreign: tuple[str, ...]    # the others, as shown to the user
    marked: bool


# ------------------------------------------------------------------ the marker


def write_marker(folder: Path, *, command: str, files: Iterable[str] | None = None) -> Path:
    """`folder/OUTPUT_MARKER`: name, version, command and the digest of each file written
    (by default every file below `folder`)."""
    folder = Path(folder)
    names = sorted(files) if files is not None else sorted(
        str(p.relative_to(folder)) for p in folder.rglob("*")
        if p.is_file() and not p.is_symlink() and p != folder / OUTPUT_MARKER)
    document = {"package": PACKAGE, "version": __version__, "command": command,
                "note": f"written by {PACKAGE}: `{command}` may replace this folder whole; "
                        "a file not listed here is never removed",
                "files": {name: sha256_file(folder / name) for name in names}}
    path = folder / OUTPUT_MARKER
    write_text_atomic(path, json.dumps(document, indent=1, sort_keys=True) + "\n")
    return path


def _accepted(entry: object) -> list[str]:
    """The digests a record accepts for a file: one, or (while a later stage renames its new
    version in: `recorded_write`) the old and the new."""
    if isinstance(entry, str):
        return [entry]
    return [e for e in entry if isinstance(e, str)] if isinstance(entry, list) else []


def _rewrite_record(folder: Path, marker: dict[str, object], name: str, digest: str | list[str]) -> None:
    files = dict(marker["files"])  # type: ignore[call-overload]
    files[name] = digest
    write_text_atomic(Path(folder) / OUTPUT_MARKER,
                      json.dumps({**marker, "files": files}, indent=1, sort_keys=True) + "\n")


def read_marker(folder: Path) -> dict[str, object] | None:
    """The folder's marker when it is one of ours, else None."""
    try:
        document = json.loads((Path(folder) / OUTPUT_MARKER).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(document, dict) or document.get("package") != PACKAGE \
            or not isinstance(document.get("files"), dict):
        return None
    return document


# ------------------------------------------------------------------ files with provenance


# Provenance stages of the files `pipeline run` (and its stage commands, and `study run`'s
# tasks) writes into OUT/<participant>/: what a refusal names as their maker.
_TREE_STAGES = {"ingest": "pipeline run", "detect": "pipeline run", "segment": "pipeline run",
                "transfer": "pipeline run", "review": "pipeline run"}


def written_by(path: Path) -> str | None:
    """The command a file's own provenance names as its maker (None: no pipeline provenance).
    Only to say whose a refused file is: what a command may remove is its record's business."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            from pipeline.io.tables import PROVENANCE_KEY

            try:
                metadata = pq.read_schema(path).metadata or {}
            except pa.ArrowException:
                return None
            record = json.loads(metadata.get(PROVENANCE_KEY, b"null"))
            return _maker(record) if isinstance(record, dict) and record.get("package") == PACKAGE else None
        if suffix == ".mcap":  # only ingest makes MCAPs (later stages add channels)
            return "pipeline run" if _mcap_library(path).startswith(PACKAGE) else None
        if suffix in (".png", ".svg"):  # figures: provenance in a PNG text chunk, an SVG's dc:source
            record = _figure_provenance(path, suffix)
            return _maker(record) if record.get("package") == PACKAGE else None
        if suffix == ".rrd":
            with path.open("rb") as handle:
                if handle.read(4) != b"RRF2":
                    return None
            from rerun.chunk import RrdReader

            try:
                stores = RrdReader(path).recordings()
            except (RuntimeError, ValueError):
                return None
            if stores and all(s.application_id == RERUN_APPLICATION_ID for s in stores):
                return "pipeline review"
    except (OSError, ValueError):
        return None
    return None


def carries_provenance(path: Path) -> bool:
    """A file the pipeline wrote, recognised by what it records (never a licence to remove it)."""
    return written_by(path) is not None


def _maker(record: dict[str, Any]) -> str:
    stage = str(record.get("stage") or "the pipeline")
    return _TREE_STAGES.get(stage, stage)


def figure_provenance(path: Path) -> dict[str, Any]:
    """The provenance record a PNG or SVG figure carries ({} when none or unreadable)."""
    try:
        return _figure_provenance(path, path.suffix.lower())
    except (OSError, ValueError):
        return {}


def _figure_provenance(path: Path, suffix: str) -> dict[str, Any]:
    """The `pipeline.provenance` record a figure carries ({} when none or unreadable)."""
    if suffix == ".png":
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as image:
                text = image.info.get("pipeline.provenance")
        except UnidentifiedImageError:
            return {}
    else:
        source = re.search(r"<dc:source>(.*?)</dc:source>", path.read_text(errors="replace"), re.S)
        text = html.unescape(source.group(1)) if source else None
    try:
        record = json.loads(text) if text else {}
    except json.JSONDecodeError:
        return {}
    return record if isinstance(record, dict) else {}


def _mcap_library(path: Path) -> str:
    """The `library` field of an MCAP's header record (magic, opcode 0x01, length, profile,
    library), or "" when the file does not start like an MCAP."""
    with path.open("rb") as handle:
        head = handle.read(1 << 12)
    magic = b"\x89MCAP0\r\n"
    if not head.startswith(magic) or head[len(magic):len(magic) + 1] != b"\x01":
        return ""
    at = len(magic) + 9
    fields = []
    for _ in range(2):  # profile, library: uint32 length + UTF-8
        if len(head) < at + 4:
            return ""
        (size,) = struct.unpack_from("<I", head, at)
        fields.append(head[at + 4:at + 4 + size].decode("utf-8", "replace"))
        at += 4 + size
    return fields[1]


# ------------------------------------------------------------------ checks


def check_out_path(target: str | Path, *, inputs: Sequence[str | Path | None] = ()) -> Path:
    """Refuse a `--out` that is a regular file or is (or holds) an input or the current
    directory; returns it resolved."""
    target = Path(target)
    if os.path.lexists(target) and not target.is_dir():
        raise OutputError(target, WHERE, "is a file, not a folder: give the path of a folder "
                          "(it is created if missing)")
    real = target.resolve()
    for item in inputs:
        if item is None:
            continue
        source = Path(item).resolve()
        if source == real or real in source.parents:
            what = "is" if source == real else "contains"
            raise OutputError(target, WHERE, f"{what} the input {item}, and this folder is replaced "
                              "whole: choose a folder that holds no input")
    cwd = Path.cwd().resolve()
    if cwd == real or real in cwd.parents:
        raise OutputError(target, WHERE, "is the current directory (or holds it), and this folder is "
                          "replaced whole: choose a new folder, e.g. --out results")
    return real


def owner(target: str | Path) -> tuple[Path, str] | None:
    """The folder whose record claims `target`, and the command the record names: `target`
    itself when it has a record, else the nearest folder above it whose record lists files
    below it (OUT/sessions/P01 of `simulate study`); None when no record claims it."""
    real = Path(target).resolve()
    marker = read_marker(real) if real.is_dir() else None
    if marker is not None:
        return real, str(marker.get("command"))
    for above in real.parents:
        marker = read_marker(above)
        if marker is not None:
            prefix = real.relative_to(above).as_posix() + "/"
            if any(str(name).startswith(prefix) for name in marker["files"]):  # type: ignore[union-attr]
                return above, str(marker.get("command"))
    return None


def check_owner(target: str | Path, *, command: str) -> None:
    """Refuse a `target` that another command's record claims, or that lies inside a folder a
    command made whole (replacing it would leave that record untrue)."""
    found = owner(target)
    if found is None:
        return
    folder, made_by = found
    if folder != Path(target).resolve():
        raise OutputError(target, WHERE, f"is inside {folder}, which `{made_by}` made whole (its record "
                          f"{OUTPUT_MARKER} lists files in it), and `{command}` replaces its --out whole: "
                          "choose a folder outside it")
    if made_by != command:
        raise OutputError(target, WHERE, f"was made by `{made_by}` (its record {OUTPUT_MARKER} says so), "
                          f"and `{command}` replaces only a folder it made itself: choose another --out")


def check_output_tree(out: str | Path, *, command: str) -> None:
    """`pipeline run`, its stages and `study run` write OUT/<participant>/ beside whatever else
    is there: refuse an OUT that a command made whole (its files would mix into that folder)."""
    found = owner(out)
    if found is not None:
        folder, made_by = found
        what = "was" if folder == Path(out).resolve() else f"is inside {folder}, which was"
        raise OutputError(out, WHERE, f"{what} made whole by `{made_by}` (its record {OUTPUT_MARKER} "
                          f"says so), and `{command}` would write its participant folders into it: "
                          "choose another --out")


def survey(folder: Path, *, command: str | None = None, enough: int | None = None) -> Existing:
    """Sort the files below an existing folder into those its record lists (as written) and the
    others. The record counts only when it names `command` (None: whichever command it names).
    With `enough`, stop once that many others are found (a refusal needs no more: `--out ~`)."""
    folder = Path(folder)
    marker = read_marker(folder)
    if marker is not None and command is not None and marker.get("command") != command:
        marker = None  # another command's record lists nothing of this command's
    listed: dict[str, object] = dict(marker["files"]) if marker else {}  # type: ignore[call-overload]
    ours: list[Path] = []
    foreign: list[str] = []

    def walk_error(exc: OSError) -> None:
        raise output_error(exc, Path(exc.filename or folder), "read the folder") from None

    for root, dirs, files in os.walk(folder, onerror=walk_error):
        here = Path(root)
        for name in sorted(dirs):
            if (here / name).is_symlink():
                foreign.append(str((here / name).relative_to(folder)))
        for name in sorted(files):
            path = here / name
            rel = str(path.relative_to(folder))
            if path.is_symlink() or not stat.S_ISREG(path.lstat().st_mode):
                foreign.append(rel)
            elif (rel == OUTPUT_MARKER and marker is not None) or (
                    rel in listed and sha256_file(path) in _accepted(listed[rel])):
                ours.append(Path(rel))
            elif rel in listed:
                foreign.append(f"{rel} {CHANGED}")
            else:
                foreign.append(rel)  # provenance or not: what the record does not list is not ours
        if enough is not None and len(foreign) >= enough:
            break
    return Existing(folder, tuple(ours), tuple(foreign), marker is not None)


CHANGED = "(changed since the pipeline wrote it)"


def refusal(existing: Existing, *, command: str, hint: str = "") -> OutputError:
    shown = existing.foreign[:3]
    names = ", ".join(shown) + (" and more" if len(existing.foreign) > 3 else "")
    makers = [written_by(existing.path / name) for name in shown if not name.endswith(CHANGED)]
    whose = sorted({m for m in makers if m})
    then = ("this folder is replaced whole: choose a new or empty folder, or move those files away"
            + (f" ({hint})" if hint else ""))
    if not whose:
        return OutputError(existing.path, WHERE, f"holds {names}, not written by the pipeline, and {then}")
    made = ("made by " if all(makers) else "some made by ") + " and ".join(f"`{m}`" for m in whose)
    if existing.marked:
        record = f"that its record ({OUTPUT_MARKER}) of what `{command}` wrote here does not list"
    elif whose == [command]:  # provenance, no record: an older version's folder
        record = (f"but no record ({OUTPUT_MARKER}) of the files `{command}` wrote here, as an older "
                  "version left it (remove those files yourself to reuse it)")
    else:
        record = f"with no record ({OUTPUT_MARKER}) that `{command}` wrote them"
    return OutputError(existing.path, WHERE, f"holds {names} ({made}) {record}; {then}")


def check_replaceable(target: str | Path, *, command: str, inputs: Sequence[str | Path | None] = (),
                      hint: str = "") -> Existing | None:
    """Everything `staged_directory` checks, done before a command starts its work: the
    existing folder (None when there is none), or an OutputError saying why not and what to do."""
    real = check_out_path(target, inputs=inputs)
    check_owner(target, command=command)
    if not real.is_dir():
        return None
    existing = survey(real, command=command, enough=4)
    if existing.foreign:
        raise refusal(Existing(Path(target), existing.ours, existing.foreign, existing.marked),
                      command=command, hint=hint)
    return existing


def remove_replaced(folder: Path) -> None:
    """Empty a retired folder of the files its record lists (as written) and remove it;
    whatever else it holds (a file put there while the new folder was being made) stays."""
    for root, _, _ in os.walk(folder):  # a read-only folder of ours (its mode went to the new one)
        with contextlib.suppress(OSError):
            os.chmod(root, stat.S_IMODE(os.stat(root).st_mode) | stat.S_IRWXU)
    try:
        existing = survey(folder)
    except OutputError:  # unreadable: leave it rather than guess
        return
    for rel in existing.ours:
        with contextlib.suppress(OSError):
            (folder / rel).unlink()
    for root, _, _ in sorted(os.walk(folder), key=lambda w: -len(Path(w[0]).parts)):
        with contextlib.suppress(OSError):
            os.rmdir(root)  # only empty folders go


@contextlib.contextmanager
def recorded_write(target: str | Path, *, suffix: str = ".tmp") -> Iterator[Path]:
    """Write `target` atomically (yield its temporary), keeping the record of its folder, if it
    has one, true: while the new file is renamed in, the record accepts the old digest and the
    new one (a kill in between leaves a folder its command may still replace), then the new one."""
    target = Path(target)
    folder = target.parent
    recorded: tuple[dict[str, object], str] | None = None
    with atomic_path(target, suffix) as tmp:
        yield tmp
        marker = read_marker(folder)
        if marker is not None:
            recorded = marker, sha256_file(tmp)
            old = _accepted(marker["files"].get(target.name))  # type: ignore[union-attr]
            _rewrite_record(folder, marker, target.name, [*old, recorded[1]])
    if recorded is not None:
        _rewrite_record(folder, recorded[0], target.name, recorded[1])


# ------------------------------------------------------------------ replacing a folder whole


@contextlib.contextmanager
def staged_directory(target: str | Path, *, command: str, inputs: Sequence[str | Path | None] = (),
                     hint: str = "") -> Iterator[Path]:
    """Yield an empty staging folder beside `target`; on success it is marked and swapped in
    for `target`, and the old folder's files (all the pipeline's: checked before and again at
    the swap) are removed. On failure `target` is untouched and the staging folder is removed.
    The new folder keeps the old one's permissions (or the umask's), not mkdtemp's 0700."""
    real = check_out_path(target, inputs=inputs)
    parent = real.parent
    _mkdir(parent)
    sweep_stale(real)
    existing = check_replaceable(target, command=command, inputs=inputs, hint=hint)
    mode = stat.S_IMODE(real.stat().st_mode) if existing is not None else 0o777 & ~current_umask()
    try:
        staging = Path(os.path.join(parent, temporary_prefix(real, "staging") + secrets.token_hex(4)))
        staging.mkdir(mode=0o700)
        os.chmod(staging, mode | stat.S_IWUSR | stat.S_IXUSR)  # writable while it is filled
    except OSError as exc:
        raise output_error(exc, real) from None
    try:
        try:
            yield staging
        except OutputError as exc:  # name the output's own path, not the staging folder's
            if exc.file and exc.file.startswith(str(staging)):
                raise OutputError(str(target) + exc.file[len(str(staging)):], exc.where,
                                  exc.message) from None
            raise
        try:
            write_marker(staging, command=command)
            _fsync(staging, directory=True)
            os.chmod(staging, mode)
            checkpoint("commit", real.name)
            if os.path.lexists(real):
                check_replaceable(target, command=command, inputs=inputs,
                                  hint=hint)  # again, just before the swap
                retired = parent / (temporary_prefix(real, "old") + secrets.token_hex(4))
                os.rename(real, retired)
                checkpoint("swap", real.name)  # the old folder retired, the new one not yet in
                try:
                    os.rename(staging, real)
                except OSError:
                    os.rename(retired, real)
                    raise
                _fsync(parent, directory=True)
                remove_replaced(retired)
            else:
                os.rename(staging, real)
                _fsync(parent, directory=True)
        except OSError as exc:
            raise output_error(exc, real) from None
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)


__all__ = ["HOST", "Existing", "carries_provenance", "check_out_path", "check_output_tree", "check_owner",
           "check_replaceable", "owner", "read_marker", "recorded_write", "remove_replaced",
           "staged_directory", "survey", "write_marker", "written_by"]
