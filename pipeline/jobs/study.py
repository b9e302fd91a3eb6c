"""`pipeline study run` on dask.distributed: every session of a study folder as one task graph.

One task per (session, recording, stage), with the real dependencies (pipeline/jobs/plan.py).
Each task is one `make` (pipeline/jobs/tasks.py), which skips an output whose provenance names
the same inputs and parameters, so an interrupted run picks up where it stopped. A task never
raises: it returns an `Outcome` (done, up to date, failed with the one-line error, or not run
because a task before it did not succeed), so one broken session does not stop the others.
The client collects the records and writes OUT/study/status.parquet after the study folder has
been swapped in.

The cluster (pipeline/jobs/cluster.py) is a `LocalCluster` or an existing scheduler. A
recording's detection is split into its keyframe-aligned chunks (`[detector] chunk_s` of video
each, fixed by the file, not by the worker count), which its detect task submits as Dask tasks
of their own and then merges and writes, so one long video spreads over the workers.
Results do not depend on where or in which order tasks run: the chunks are merged in plan
order and the study tables are concatenated in session-folder order.
"""

from __future__ import annotations

import os
import re
import time
import traceback
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.detect import SPILL_KIND, sweep_spills
from pipeline.io.atomic import stale_temporaries, sweep_stale
from pipeline.io.outputs import check_output_tree, check_replaceable
from pipeline.io.processes import SignalFlag, signals_deferred
from pipeline.jobs import catalog
from pipeline.jobs.catalog import HYPERPARAMETERS, STUDY, STUDY_TABLES, participant_dir, study_dir
from pipeline.jobs.cluster import ClusterInfo, open_cluster, workers_preloaded
from pipeline.jobs.make import stage_of
from pipeline.jobs.outcome import FAILED, NOT_RUN, Options, Outcome, one_line
from pipeline.jobs.plan import SessionPlan, StudyTask, load_plans, plan_tasks
from pipeline.jobs.status import StatusReport, in_status_order, write_status
from pipeline.jobs.study_tables import STUDY_RUN
from pipeline.jobs.tasks import run_task
from pipeline.model.study import Study

POLL_S = 0.05   # how often the client looks for finished tasks and for a signal


@dataclass
class StudyProgress:
    """Tasks finished of the whole graph, and per stage (recordings, sessions)."""

    total: int
    finished: int = 0
    failed: int = 0
    stages: dict[str, list[int]] = field(default_factory=dict)  # stage -> [finished, total]

    def count(self, record: Outcome) -> None:
        self.finished += 1
        self.failed += record.state == FAILED
        self.stages.setdefault(record.stage, [0, 0])[0] += 1

@dataclass
class StudyRun:
    records: list[Outcome]
    status: StatusReport
    cluster: ClusterInfo
    study_dir: Path
    tables: dict[str, pd.DataFrame] | None = None   # the study tables, when written

    @property
    def exit_code(self) -> int:
        return self.status.summary.exit_code

OnCluster = Callable[[ClusterInfo], None]
OnTask = Callable[[StudyProgress, Outcome | None], None]


def run_study(study: Study, sessions_dir: Path, options: Options, *,
              on_cluster: OnCluster | None = None, on_task: OnTask | None = None) -> StudyRun:
    """Every session below `sessions_dir` as one task graph on Dask; then OUT/study/status.parquet.

    `on_task` is called (on this thread) once the graph is known and after every task."""
    sessions_dir = Path(sessions_dir).resolve()
    options = replace(options, out=Path(options.out).resolve())
    plans = load_plans(study, sessions_dir)
    specs, known = plan_tasks(plans)
    # OUT/study is replaced whole at the end: refuse it now, not after every session has run
    check_output_tree(options.out, command=STUDY_RUN)
    check_replaceable(study_dir(options.out), command=STUDY_RUN,
                      inputs=[sessions_dir, study.source, *(p.path for p in plans)])
    progress = StudyProgress(total=len(specs) + len(known))
    for stage in [*(r.stage for r in known), *(s.stage for s in specs)]:
        progress.stages.setdefault(stage, [0, 0])[1] += 1
    for record in known:
        progress.count(record)
    if on_task:
        on_task(progress, None)
    # Ctrl-C, SIGTERM and SIGHUP only set a flag, acted on between tasks: never inside the
    # cluster's start or close (half a cluster left, semaphores leaked, workers orphaned).
    with signals_deferred() as stop:
        try:
            with workers_preloaded(), open_cluster(options) as (client, cluster):
                stop.check()
                if on_cluster:
                    on_cluster(cluster)
                records = _execute(client, specs, study, options, progress, on_task, stop)
            stop.check()
        except KeyboardInterrupt:
            # the cluster is closed: what its killed workers were writing is removed
            sweep_interrupted(options.out, plans)
            raise
        ordered = in_status_order(plans, known, [records[s.key] for s in specs])
        status = write_status(options.out, ordered, plans, options=options, cluster=cluster)
    run = StudyRun(ordered, status, cluster, study_dir(options.out))
    if status.summary.tables_written:
        found = {name: catalog.path(f"study/{name}", options.out)
                 for name in (*STUDY_TABLES, HYPERPARAMETERS)}
        run.tables = {name: pd.read_parquet(path) for name, path in found.items() if path.is_file()}
    return run

# `.<name>.tmp-…`/`.staging-…`/`.old-…` (pipeline/io/atomic.py), `.<stem>.detect-chunks.…`
_TEMPORARY = re.compile(r"\.(?P<target>.+?)\.(?:tmp|staging|old)-")
_SPILL = re.compile(rf"\.(?P<stem>.+?)\.{re.escape(SPILL_KIND)}\.")


def sweep_interrupted(out: Path, plans: Sequence[SessionPlan]) -> list[Path]:
    """Remove the temporaries and chunk folders that killed processes of this host left in
    OUT and its sessions' folders (a worker stopped mid-write by the cluster's close); those
    of live processes (another run, an external worker still busy) stay. Returns what went."""
    folders = [Path(out), *(participant_dir(out, plan.session.participant) for plan in plans
                            if plan.session is not None)]
    removed: list[Path] = []
    for folder in dict.fromkeys(folders):
        try:
            names = sorted(os.listdir(folder))
        except OSError:
            continue
        for name in names:
            if (match := _SPILL.match(name)) is not None:
                removed += sweep_spills(folder, match["stem"])
            elif (match := _TEMPORARY.match(name)) is not None and os.path.lexists(folder / name):
                stale = [path for _, path in stale_temporaries(folder / match["target"])]
                sweep_stale(folder / match["target"])
                removed += [path for path in stale if not os.path.lexists(path)]
    return removed


def _execute(client: Any, specs: Sequence[StudyTask], study: Study, options: Options,
             progress: StudyProgress, on_task: OnTask | None, stop: SignalFlag) -> dict[str, Outcome]:
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    futures: dict[str, Any] = {}
    by_future: dict[str, StudyTask] = {}
    records: dict[str, Outcome] = {}

    def submit(spec: StudyTask, upstream: Sequence[Any]) -> Any:
        future = client.submit(run_task, spec, study, options, *upstream,
                               key=f"{spec.stage}-{token}-{spec.key}", priority=spec.priority, pure=False)
        futures[spec.key] = future
        by_future[future.key] = spec
        return future

    # The study-level tasks join the sessions that succeeded: they are given their upstream's
    # records once all are in, never the futures, which Dask would err with a task's bug.
    later = [spec for spec in specs if stage_of(spec.stage).unit == STUDY]
    for spec in specs:
        if spec not in later:
            submit(spec, [futures[k] for k in spec.needs])
    try:
        completed = as_completed(list(futures.values()), loop=client.loop)
        while not completed.is_empty() or later:
            stop.check()   # a signal's flag, every POLL_S at the latest
            for spec in [s for s in later if all(k in records for k in s.needs)]:
                later.remove(spec)
                completed.add(submit(spec, [records[k] for k in spec.needs]))
            batch = completed.next_batch(block=False)
            if not batch:
                time.sleep(POLL_S)
            for future in batch:
                spec = by_future[future.key]
                records[spec.key] = _collect(future, spec, futures)
                progress.count(records[spec.key])
                if on_task:
                    on_task(progress, records[spec.key])
    except BaseException:
        client.cancel(list(futures.values()))  # an interrupted run leaves the cluster idle
        raise
    return records


def _collect(future: Any, spec: StudyTask, futures: dict[str, Any]) -> Outcome:
    """The task's record. A task that raised (a bug of ours) or that Dask could not run (its
    worker died, say) is failed, a bug with its traceback; its dependents, which Dask errs
    with it, are not run."""
    if future.status == "finished":
        return future.result()
    participant = spec.session.participant if spec.session else None
    base = Outcome(spec.folder, participant, spec.recording, spec.stage, FAILED)
    upstream = [futures[k] for k in spec.needs if k in futures]
    if stage_of(spec.stage).unit != STUDY and any(f.status != "finished" for f in upstream):
        return replace(base, state=NOT_RUN, error="a task before it could not run")
    try:
        exc = future.exception()
    except BaseException as cancelled:  # a cancelled future raises instead
        return replace(base, error=one_line(cancelled))
    tb = future.traceback()  # None when the task never ran (its worker died)
    trace = "".join(traceback.format_exception(type(exc), exc, tb)).rstrip() if tb is not None else None
    timing = getattr(exc, "task_timing", None)  # run_task's, when the task itself raised
    if timing is not None:
        base = replace(base, start=timing.start, end=timing.end, worker=timing.worker, cpu_s=timing.cpu_s)
    return replace(base, error=one_line(exc), detail=trace)
