"""The body of a study run's task, as a Dask worker runs it: one `make` of a declared stage
(pipeline/jobs/stages.py, study_stages.py): a simulated session's render, a recording's ingest,
detect (its chunks as Dask tasks of their own) and segment, a session's transfer and review,
the study tables.

A task never raises: it returns an `Outcome` (done, up to date, failed with the one-line error,
or not run because a task before it did not succeed: `outcome.blocker`, the rule `pipeline run`
follows too), so one broken session does not stop the others.
"""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

from pipeline.jobs.catalog import STUDY
from pipeline.jobs.cluster import DaskChunks, worker_address
from pipeline.jobs.make import Context, Key, make, stage_of
from pipeline.jobs.outcome import (
    DONE,
    FAILED,
    NOT_RUN,
    UP_TO_DATE,
    Options,
    Outcome,
    blocker,
    not_run,
    one_line,
)
from pipeline.jobs.plan import StudyTask
from pipeline.jobs.study_stages import study_key
from pipeline.model.errors import InputError
from pipeline.model.study import Study

# (outcome, CPU s of the chunk tasks or None): while a detect task's chunks run, its worker runs
# other tasks too, so its own CPU is counted by thread (`run_task`), the chunks' by theirs.
TaskResult = tuple[Outcome, float | None]


def _key(task: StudyTask, upstream: Sequence[Outcome]) -> Key:
    if stage_of(task.stage).unit == STUDY:
        return study_key(task.manifests, upstream)
    assert task.session is not None
    return Key(task.session, task.recording, task.folder)


def _stage(task: StudyTask, study: Study, options: Options, upstream: Sequence[Outcome]) -> TaskResult:
    return make(task.stage, _key(task, upstream), Context(study, options, workers=1)), None


def _detect(task: StudyTask, study: Study, options: Options, upstream: Sequence[Outcome]) -> TaskResult:
    """Detection of one recording: its chunks (`pipeline.detect.plan_chunks`) run as Dask tasks
    of their own, so one long video spreads over the workers; this task merges and writes.
    Off a Dask worker (a test calling `run_task`), the chunks run here, one after the other."""
    if worker_address() is None:
        return _stage(task, study, options, upstream)[0], 0.0
    chunks = DaskChunks()
    outcome = make("detect", _key(task, upstream), Context(study, options, workers=1, runner=chunks))
    if outcome.state == DONE:
        outcome = replace(outcome, detail=f"{outcome.detail}; {chunks.count} chunk task(s) on "
                          f"{len(chunks.workers)} worker(s)")
    return outcome, chunks.cpu_s


def _transfer(task: StudyTask, study: Study, options: Options, upstream: Sequence[Outcome]) -> TaskResult:
    """The session's transfer; its status says what it found (the mean accuracy per method)."""
    outcome = make("transfer", _key(task, upstream), Context(study, options))
    fixed = options.transfer.adaptive.fixed if options.transfer.adaptive is not None else None
    note = (f"; adaptive: hyperparameters from {study.source or 'the study file'} (temperature "
            f"{fixed.temperature:g}, prior width {fixed.prior_width:g}), not cross-validated"
            if fixed is not None else "")
    if outcome.state == UP_TO_DATE:
        return replace(outcome, detail=note.removeprefix("; ") or None), None
    assert outcome.tables is not None
    accuracy = outcome.tables.predictions.groupby("method", sort=False)["accuracy"].mean()
    return replace(outcome, detail="mean accuracy " + ", ".join(f"{m} {a:.3f}" for m, a in accuracy.items())
                   + note), None


_TASKS: dict[str, Callable[[StudyTask, Study, Options, Sequence[Outcome]], TaskResult]] = {
    "render": _stage, "ingest": _stage, "detect": _detect, "segment": _stage,
    "transfer": _transfer, "review": _stage, "study": _stage}


def _outcome(task: StudyTask, state: str) -> Outcome:
    participant = task.session.participant if task.session else None
    return Outcome(task.folder, participant, task.recording, task.stage, state)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def run_task(task: StudyTask, study: Study, options: Options, *upstream: Outcome) -> Outcome:
    """Run one task: the outcome, the one-line error of bad input, or why it did not run. A bug
    of ours raises: Dask carries it to the client, which records the task failed with its
    traceback (study._collect), prints that, and exits 1."""
    base = _outcome(task, NOT_RUN)
    # a failed upstream stops every stage but the study's, which joins those that succeeded
    if stage_of(task.stage).unit != STUDY and (before := blocker(upstream)) is not None:
        return not_run(base, before)
    start, cpu, thread_cpu = _now(), time.process_time(), time.thread_time()
    try:
        outcome, chunks_cpu = _TASKS[task.stage](task, study, options, upstream)
    except InputError as exc:  # bad input: its one line says it all
        outcome, chunks_cpu = replace(base, state=FAILED, error=one_line(exc)), None
    except Exception as bug:  # any bug of ours: re-raised unchanged below, so none is hidden
        # the client records it failed; when, where and for how long ride with the exception
        # (pickled with it: an exception's attributes are part of its state)
        bug.task_timing = TaskTiming(start, _now(), worker_address(), time.process_time() - cpu)  # type: ignore[attr-defined]
        raise
    used = (time.thread_time() - thread_cpu + chunks_cpu if chunks_cpu is not None
            else time.process_time() - cpu)
    # the client keeps the record, not the tables (they are on disk) nor the exception
    return replace(outcome, start=start, end=_now(), worker=worker_address(), cpu_s=used, tables=None,
                   problem=None)


@dataclass(frozen=True)
class TaskTiming:
    """When a task that raised ran, where, and its worker process's CPU seconds meanwhile."""

    start: dt.datetime
    end: dt.datetime
    worker: str | None
    cpu_s: float
