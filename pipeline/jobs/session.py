"""One stage over a session's recordings (`pipeline ingest|detect|segment|review`): `make_all`
over the session's keys, so every recording's inputs are checked before any work and a
recording that fails does not stop the others.

Outputs go to the catalog's paths (`OUT/<participant>/<task>.<kind>`). A recording whose
output already exists and was made from the same source bytes with the same parameters is
skipped, so an interrupted run picks up where it stopped.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from pipeline.jobs.make import Context, Key, ProgressFactory, make, make_all
from pipeline.jobs.outcome import Options, Outcome
from pipeline.model.session import Session
from pipeline.model.study import Study


def recording_keys(session: Session, tasks: Iterable[str] | None = None, *,
                   videos: bool = True) -> list[Key]:
    """The session's recordings in manifest order (with `videos`, those with a video; only
    `tasks`, when given)."""
    wanted = None if tasks is None else set(tasks)
    return [Key(session, task) for task, rec in session.recordings.items()
            if (not videos or rec.video is not None) and (wanted is None or task in wanted)]


def ingest_session(session: Session, out_dir: Path, *, salvage: bool = False, force: bool = False,
                   progress: ProgressFactory | None = None,
                   tasks: Iterable[str] | None = None) -> list[Outcome]:
    """Ingest every video recording (or those of `tasks`); a recording without video is
    "no video"; a failing recording does not stop the others."""
    context = Context(None, Options(out=out_dir, force=force, salvage=salvage), progress)
    return make_all("ingest", session, recording_keys(session, tasks, videos=False), context)


def detect_session(study: Study, session: Session, out_dir: Path, *, force: bool = False,
                   workers: int = 2, progress: ProgressFactory | None = None,
                   tasks: Iterable[str] | None = None, runner: Any = None) -> list[Outcome]:
    """Detect tags in every ingested recording (or those of `tasks`); a recording detect cannot
    use is a failed outcome and the others go on. A missing MCAP is bad input (exit 2), found
    before any work. `runner` runs the chunks (default: `workers` local processes)."""
    context = Context(study, Options(out=out_dir, force=force), progress, workers=workers, runner=runner)
    return make_all("detect", session, recording_keys(session, tasks), context)


def segment_session(study: Study, session: Session, out_dir: Path, *,
                    force: bool = False, tasks: Iterable[str] | None = None) -> list[Outcome]:
    """Segment every detected recording (or those of `tasks`); a recording whose detections
    cannot be segmented is a failed outcome and the others go on. Missing detections and
    infeasible corrections are bad input (exit 2)."""
    return make_all("segment", session, recording_keys(session, tasks),
                    Context(study, Options(out=out_dir, force=force)))


def review_session(study: Study, session: Session, out_dir: Path) -> Outcome:
    """OUT/<participant>/review.rrd from whatever of the session the tree holds."""
    return make("review", Key(session), Context(study, Options(out=out_dir)))
