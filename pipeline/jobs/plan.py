"""A study run's task graph, planned on the client before anything runs (no Dask here).

One task per (session, recording, stage), with the real dependencies:

    render(session)?  ─> ingest(rec) ─> detect(rec) ─> segment(rec) ─┐   (each video recording)
                                                                      ├─> transfer(session) ─> review(session)
    a recording given as a demonstration CSV has no video tasks ──────┘          │
    study tables (OUT/study/) <── every session's transfer ───────────────────────┘
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from pipeline.jobs.outcome import FAILED, NOT_RUN, Outcome
from pipeline.jobs.study_tables import session_folders
from pipeline.model.errors import InputError
from pipeline.model.session import Session, load_session, require_files
from pipeline.model.study import Study

STAGES = ("load", "render", "ingest", "detect", "segment", "transfer", "review", "study")
RECORDING_STAGES = ("ingest", "detect", "segment")


@dataclass(frozen=True)
class StudyTask:
    """One task of the graph: a stage on a recording, a session or the study."""


    key: str
    stage: str
    folder: str | None                    # session folder name; None for the study tables
    session: Session | None
    recording: str | None = None          # task of the recording; None for a session or study stage
    needs: tuple[str, ...] = ()           # keys of the tasks whose records this one receives
    priority: int = 0                     # higher runs first: the longest recordings start first
    manifests: tuple[tuple[str, Path], ...] = ()  # study: (folder, manifest) of the sessions it joins


@dataclass(frozen=True)
class SessionPlan:
    folder: str
    path: Path
    session: Session | None
    error: str | None = None


def load_plans(study: Study, sessions_dir: Path) -> list[SessionPlan]:
    """Every session folder's manifest, read on the client: a bad one fails its session only."""
    folders = session_folders(sessions_dir)
    if not folders:
        raise InputError(sessions_dir, None, "no session folders (*/session.toml) found")
    plans: list[SessionPlan] = []
    owner: dict[str, str] = {}
    for folder in folders:
        try:
            session = load_session(folder, study, check_files=False)
            if not session.needs_render():
                require_files(session)  # a simulated session's missing files are rendered by a task
        except InputError as exc:
            plans.append(SessionPlan(folder.name, folder, None, f"error: {exc}"))
            continue
        if session.participant in owner:
            plans.append(SessionPlan(folder.name, folder, session,
                                     f"participant {session.participant} is also session "
                                     f"{owner[session.participant]}: their outputs would collide"))
            continue
        owner[session.participant] = folder.name
        plans.append(SessionPlan(folder.name, folder, session))
    return plans


def _size_mb(path: Path | None) -> int:
    if path is None:
        return 0
    with contextlib.suppress(OSError):
        if path.is_dir():
            return sum(p.stat().st_size for p in path.iterdir()) >> 20
        return path.stat().st_size >> 20
    return 0


def plan_tasks(plans: Sequence[SessionPlan]) -> tuple[list[StudyTask], list[Outcome]]:
    """The task graph, in status order, and the records known before anything runs
    (manifests that failed to load, sessions without a questionnaire)."""
    specs: list[StudyTask] = []
    known: list[Outcome] = []
    transfers: list[str] = []
    for plan in plans:
        session = plan.session
        if plan.error is not None or session is None:
            known.append(Outcome(plan.folder, session.participant if session else None, None, "load",
                                    FAILED, plan.error))
            continue
        f = plan.folder
        sizes = {task: _size_mb(rec.video) for task, rec in session.recordings.items()}
        priority = max(sizes.values(), default=0)
        first: tuple[str, ...] = ()
        if session.needs_render():
            specs.append(StudyTask(f"render/{f}", "render", f, session, priority=priority))
            first = (specs[-1].key,)
        last = []
        for task, rec in session.recordings.items():
            if rec.video is None:
                continue
            needs = first
            for stage in RECORDING_STAGES:
                specs.append(StudyTask(f"{stage}/{f}/{task}", stage, f, session, task, needs, sizes[task]))
                needs = (specs[-1].key,)
            last.append(specs[-1].key)
        ends = tuple(last) or first
        if session.questionnaire is not None:
            specs.append(StudyTask(f"transfer/{f}", "transfer", f, session, None, ends, priority))
            transfers.append(specs[-1].key)
            ends = (specs[-1].key,)
        else:
            known.append(Outcome(f, session.participant, None, "transfer", NOT_RUN,
                                    f"no questionnaire in {session.manifest.name}: stopped after "
                                    "segmenting (add `questionnaire = ...`)"))
        specs.append(StudyTask(f"review/{f}", "review", f, session, None, ends, priority))
    manifests = tuple((plan.folder, plan.session.manifest) for plan in plans
                      if plan.session is not None and f"transfer/{plan.folder}" in transfers)
    specs.append(StudyTask("study", "study", None, None, None, tuple(transfers), -1, manifests))
    return specs, known
