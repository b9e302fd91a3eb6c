"""Per-session jobs: run the stages over every recording of a session, resumably.

Outputs go to `OUT/<participant>/<task>.<kind>`. A recording whose output
already exists and was made from the same source bytes with the same
parameters is skipped, so an interrupted `pipeline run` picks up where it
stopped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError
from pipeline.session import Recording, Session

Progress = Callable[[int, int | None], None]
ProgressFactory = Callable[[str], Progress]


@dataclass(frozen=True)
class RecordingOutcome:
    task: str
    output: Path | None
    status: str  # "written" | "up to date" | "no video" | "failed"
    detail: str = ""
    error: InputError | None = None


def recording_dir(out_dir: Path, session: Session) -> Path:
    return out_dir / session.participant


def mcap_path(out_dir: Path, session: Session, task: str) -> Path:
    return recording_dir(out_dir, session) / f"{task}.mcap"


def ingest_is_current(target: Path, recording: Recording, salvage: bool) -> bool:
    """An MCAP from the same source bytes and start time needs no rework."""
    if not target.is_file() or recording.video is None:
        return False
    from pipeline.io.mcap_video import read_recording_metadata
    from pipeline.video.ingest import source_sha256

    try:
        meta = read_recording_metadata(target)
    except Exception:  # an unreadable old output is simply redone
        return False
    return (meta.get("source_sha256") == source_sha256(recording.video)
            and meta.get("start_time_ns") == str(recording.start_time_ns)
            and (salvage or meta.get("salvaged") != "true"))


def ingest_session(session: Session, out_dir: Path, *, salvage: bool = False, force: bool = False,
                   progress: ProgressFactory | None = None) -> list[RecordingOutcome]:
    """Ingest every video recording; a failing recording does not stop the others."""
    from pipeline.video.ingest import Intrinsics, ingest_recording

    outcomes = []
    for task, recording in session.recordings.items():
        if recording.video is None:
            outcomes.append(RecordingOutcome(task, recording.demonstration, "no video",
                                             "hand-annotated demonstration"))
            continue
        target = mcap_path(out_dir, session, task)
        if not force and ingest_is_current(target, recording, salvage):
            outcomes.append(RecordingOutcome(task, target, "up to date"))
            continue
        camera = session.camera
        try:
            result = ingest_recording(
                recording.video, target, participant=session.participant, task=task,
                start_time_ns=recording.start_time_ns,
                intrinsics=Intrinsics(camera.fx, camera.fy, camera.cx, camera.cy,
                                      camera.distortion, camera.distortion_model)
                if camera else None,
                image_fps=recording.fps or 30.0, salvage=salvage,
                progress=progress(f"{session.participant} {task}") if progress else None)
        except InputError as exc:
            outcomes.append(RecordingOutcome(task, None, "failed", str(exc), exc))
            continue
        detail = (f"{result.frames} frames, {result.duration_s:.1f} s, {result.codec} "
                  f"{result.width}x{result.height}, {result.mcap_bytes / 1e6:.1f} MB"
                  + (f", transcoded ({result.transcode_reason})" if result.transcoded else
                     ", remuxed")
                  + "".join(f"; warning: {w}" for w in result.warnings))
        outcomes.append(RecordingOutcome(task, target, "written", detail))
    return outcomes
