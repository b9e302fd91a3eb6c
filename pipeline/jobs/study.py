"""`pipeline study run` on dask.distributed: every session of a study folder as one task graph.

One task per (session, recording, stage), with the real dependencies:

    render(session)?  ─> ingest(rec) ─> detect(rec) ─> segment(rec) ─┐   (each video recording)
                                                                      ├─> transfer(session) ─> review(session)
    a recording given as a demonstration CSV has no video tasks ──────┘          │
    study tables (OUT/study/) <── every session's transfer ───────────────────────┘

Each task calls the per-recording (or per-session) job of `pipeline.jobs.session`, which skips
an output whose provenance names the same inputs and parameters, so an interrupted run picks
up where it stopped. A task never raises: it returns a `TaskRecord` (done, up to date, failed
with the one-line error, or not run because a task before it failed), so one broken session
does not stop the others. The client collects the records and writes OUT/study/status.parquet
after the study folder has been swapped in.

The cluster is a `LocalCluster` (one single-threaded worker process per core, everything on
127.0.0.1, dashboard off) or an existing scheduler (`--scheduler tcp://HOST:PORT`); OUT and the
sessions must then be on a filesystem every worker (and this client) sees under the same path.
A recording's detection is split into its keyframe-aligned chunks (`[detector] chunk_s` of
video each, fixed by the file, not by the worker count), which its detect task submits as Dask
tasks of their own and then merges and writes, so one long video spreads over the workers.
Results do not depend on where or in which order tasks run: the chunks are merged in plan
order and the study tables are concatenated in session-folder order.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import os
import re
import time
import traceback
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline import __version__
from pipeline.detect import SPILL_KIND, sweep_spills
from pipeline.io.atomic import stale_temporaries, sweep_stale
from pipeline.io.layout import STUDY_DIR, STUDY_STATUS, STUDY_TABLES, participant_dir, table_file
from pipeline.io.outputs import (
    check_output_tree,
    check_replaceable,
    read_marker,
    recorded_write,
    staged_directory,
)
from pipeline.io.processes import SignalFlag, machine_workers, signals_deferred
from pipeline.io.provenance import provenance
from pipeline.io.scratch import run_scratch
from pipeline.io.tables import write_table
from pipeline.jobs.session import (
    STUDY_RUN,
    RecordingOutcome,
    detect_one,
    ingest_one,
    review_session,
    segment_one,
    session_folders,
    transfer_or_skip,
    write_study_outputs,
)
from pipeline.model.errors import InputError
from pipeline.model.session import Session, load_session, require_files
from pipeline.model.study import Study
from pipeline.transfer import TransferConfig

STAGES = ("load", "render", "ingest", "detect", "segment", "transfer", "review", "study")
RECORDING_STAGES = ("ingest", "detect", "segment")
DONE, UP_TO_DATE, FAILED, NOT_RUN = "done", "up to date", "failed", "not run"
STATES = (DONE, UP_TO_DATE, FAILED, NOT_RUN)
SUCCEEDED = (DONE, UP_TO_DATE)

CONNECT_TIMEOUT_S = 30
POLL_S = 0.05   # how often the client looks for finished tasks and for a signal
WAIT_FOR_WORKERS_S = 120
# Chunk tasks before any stage task (whose priority is its video's size in MB): a detect task
# that has submitted its chunks waits, holding a thread, until they are done, so they go first.
CHUNK_PRIORITY = 2**40


@dataclass(frozen=True)
class StudyOptions:
    out: Path = Path("out")
    force: bool = False
    salvage: bool = False
    workers: int | None = None       # worker processes; None: one per core (or any, with a scheduler)
    scheduler: str | None = None     # tcp://HOST:PORT of a running scheduler; None: a LocalCluster
    transfer: TransferConfig = field(default_factory=TransferConfig)   # per session
    study_transfer: TransferConfig | None = None   # the study tables' (default: `transfer`), e.g. --adaptive
    memory_limit: str | int | float = "auto"  # per LocalCluster worker: "auto" splits the machine's memory
    figures: str = "report"  # the study figures' style (report.figures.STYLES)


@dataclass(frozen=True)
class StageOptions:
    """What every task needs besides its own inputs."""

    out: Path
    force: bool
    salvage: bool
    transfer: TransferConfig
    study_transfer: TransferConfig | None = None
    figures: str = "report"  # the study figures' style


@dataclass(frozen=True)
class TaskSpec:
    key: str
    stage: str
    folder: str | None                    # session folder name; None for the study tables
    session: Session | None
    recording: str | None = None          # task of the recording; None for a session or study stage
    needs: tuple[str, ...] = ()           # keys of the tasks whose records this one receives
    priority: int = 0                     # higher runs first: the longest recordings start first
    manifests: tuple[tuple[str, Path], ...] = ()  # study: (folder, manifest) of the sessions it joins


@dataclass(frozen=True)
class TaskRecord:
    """What became of one task: a row of status.parquet."""

    folder: str | None
    participant: str | None
    recording: str | None
    stage: str
    state: str
    error: str | None = None
    detail: str | None = None
    start: dt.datetime | None = None
    end: dt.datetime | None = None
    worker: str | None = None
    cpu_s: float | None = None      # CPU time of the worker process meanwhile (detect: of its
                                    # thread and of its chunk tasks, wherever they ran)

    @property
    def label(self) -> str:
        return " ".join(p for p in (self.stage, self.participant or self.folder, self.recording) if p)

    @property
    def duration_s(self) -> float | None:
        return (self.end - self.start).total_seconds() if self.start and self.end else None


@dataclass(frozen=True)
class SessionPlan:
    folder: str
    path: Path
    session: Session | None
    error: str | None = None


@dataclass
class StudyProgress:
    """Tasks finished of the whole graph, and per stage (recordings, sessions)."""

    total: int
    finished: int = 0
    failed: int = 0
    stages: dict[str, list[int]] = field(default_factory=dict)  # stage -> [finished, total]

    def count(self, record: TaskRecord) -> None:
        self.finished += 1
        self.failed += record.state == FAILED
        self.stages.setdefault(record.stage, [0, 0])[0] += 1


@dataclass(frozen=True)
class ClusterInfo:
    scheduler: str
    workers: int
    threads: int
    memory_limit: int        # bytes per worker (0: none)
    local: bool
    dashboard: str | None


@dataclass(frozen=True)
class StatusSummary:
    counts: dict[str, int]                  # state -> tasks
    sessions: int
    in_tables: list[str]                    # participants whose rows are in the study tables
    left_out: list[tuple[str, str]]         # (session, why)
    tables_written: bool

    @property
    def exit_code(self) -> int:
        return 1 if self.counts.get(FAILED, 0) else 0

    def line(self) -> str:
        tasks = sum(self.counts.values())
        states = ", ".join(f"{self.counts[s]} {s}" for s in STATES if self.counts.get(s))
        tables = (f"study tables over {len(self.in_tables)} of {self.sessions} sessions"
                  if self.tables_written else "no study tables")
        left = ("; left out: " + "; ".join(f"{who} ({why})" for who, why in self.left_out)
                if self.left_out else "")
        return f"{tasks} tasks: {states}. {tables}{left}"


@dataclass(frozen=True)
class StatusReport:
    path: Path
    frame: pd.DataFrame
    summary: StatusSummary


@dataclass
class StudyRun:
    records: list[TaskRecord]
    status: StatusReport
    cluster: ClusterInfo
    study_dir: Path
    tables: dict[str, pd.DataFrame] | None = None   # the study tables, when written

    @property
    def exit_code(self) -> int:
        return self.status.summary.exit_code


# --------------------------------------------------------------------------- the graph (no Dask)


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
            if not (session.simulated is not None and session.missing_files()):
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


def plan_tasks(plans: Sequence[SessionPlan]) -> tuple[list[TaskSpec], list[TaskRecord]]:
    """The task graph, in status order, and the records known before anything runs
    (manifests that failed to load, sessions without a questionnaire)."""
    specs: list[TaskSpec] = []
    known: list[TaskRecord] = []
    transfers: list[str] = []
    for plan in plans:
        session = plan.session
        if plan.error is not None or session is None:
            known.append(TaskRecord(plan.folder, session.participant if session else None, None, "load",
                                    FAILED, plan.error))
            continue
        f = plan.folder
        sizes = {task: _size_mb(rec.video) for task, rec in session.recordings.items()}
        priority = max(sizes.values(), default=0)
        first: tuple[str, ...] = ()
        if session.simulated is not None and session.missing_files():
            specs.append(TaskSpec(f"render/{f}", "render", f, session, priority=priority))
            first = (specs[-1].key,)
        last = []
        for task, rec in session.recordings.items():
            if rec.video is None:
                continue
            needs = first
            for stage in RECORDING_STAGES:
                specs.append(TaskSpec(f"{stage}/{f}/{task}", stage, f, session, task, needs, sizes[task]))
                needs = (specs[-1].key,)
            last.append(specs[-1].key)
        ends = tuple(last) or first
        if session.questionnaire is not None:
            specs.append(TaskSpec(f"transfer/{f}", "transfer", f, session, None, ends, priority))
            transfers.append(specs[-1].key)
            ends = (specs[-1].key,)
        else:
            known.append(TaskRecord(f, session.participant, None, "transfer", NOT_RUN,
                                    f"no questionnaire in {session.manifest.name}: stopped after "
                                    "segmenting (add `questionnaire = ...`)"))
        specs.append(TaskSpec(f"review/{f}", "review", f, session, None, ends, priority))
    manifests = tuple((plan.folder, plan.session.manifest) for plan in plans
                      if plan.session is not None and f"transfer/{plan.folder}" in transfers)
    specs.append(TaskSpec("study", "study", None, None, None, tuple(transfers), -1, manifests))
    return specs, known


# --------------------------------------------------------------------------- tasks (run on workers)


def detect_task(study: Study, session: Session, task: str, out_dir: Path, *,
                force: bool, chunks: DaskChunks | None = None) -> RecordingOutcome:
    """Detection of one recording: its chunks (`pipeline.detect.plan_chunks`) run as Dask tasks
    of their own, so one long video spreads over the workers; this task merges and writes.
    Off a Dask worker (a test calling `run_task`), the chunks run here, one after the other."""
    if _worker_address() is None:
        return detect_one(study, session, task, out_dir, force=force)
    chunks = chunks if chunks is not None else DaskChunks()
    outcome = detect_one(study, session, task, out_dir, force=force, runner=chunks)
    if outcome.status == "written":
        outcome = replace(outcome, detail=f"{outcome.detail}; {chunks.count} chunk task(s) on "
                          f"{len(chunks.workers)} worker(s)")
    return outcome


def _chunk_task(job: Callable[..., Any], spec: Any) -> tuple[Any, str | None, float]:
    """A chunk's result, where it ran and its CPU seconds (of this thread: the worker may run
    other tasks meanwhile)."""
    cpu = time.thread_time()
    result = job(spec)
    return result, _worker_address(), time.thread_time() - cpu


@dataclass
class DaskChunks:
    """`pipeline.detect.pool.run_chunks` on Dask: every chunk a task, results in plan order;
    afterwards `count` chunks ran on `workers` (addresses).

    Called inside a task: `worker_client` takes that task out of the worker's thread pool while
    it waits (secede), so its worker runs chunks meanwhile; no process pool is started (a Dask
    worker's processes are daemonic). `workers` and `progress` of the call are the local pool's
    and unused: the cluster decides where chunks run and the study's display counts tasks."""

    count: int = 0
    workers: set[str] = field(default_factory=set)
    cpu_s: float = 0.0

    def __call__(self, job: Callable[..., Any], specs: Sequence[Any], *, workers: int = 1,
                 progress: Any = None) -> Iterator[Any]:
        from distributed import worker_client

        token = uuid.uuid4().hex[:8]
        with worker_client() as client:
            futures = [client.submit(_chunk_task, job, spec, key=f"detect-chunk-{token}-{spec.index}",
                                     pure=False, priority=CHUNK_PRIORITY + spec.frames) for spec in specs]
            try:
                for future in futures:
                    result, worker, cpu = future.result()
                    self.count += 1
                    self.workers.add(str(worker))
                    self.cpu_s += cpu
                    yield result
            finally:
                client.cancel([f for f in futures if not f.done()])


def _outcome(outcome: RecordingOutcome) -> tuple[str, str | None]:
    if outcome.status == "failed":
        raise _Failed(outcome.detail)
    return (UP_TO_DATE if outcome.status == "up to date" else DONE), outcome.detail or None


class _Failed(Exception):
    """A stage that reports its failure as an outcome (ingest): the message is the error line."""


def _session(spec: TaskSpec) -> Session:
    assert spec.session is not None
    return spec.session


def _render(spec: TaskSpec, study: Study, options: StageOptions,
            upstream: Sequence[TaskRecord]) -> tuple[str, str | None]:
    from pipeline.simulate import render_missing

    session = _session(spec)
    missing = len(session.missing_files())
    render_missing(study, session)
    require_files(session)
    return DONE, f"rendered {missing} missing file(s) of the simulated session"


def _ingest(spec: TaskSpec, study: Study, options: StageOptions,
            upstream: Sequence[TaskRecord]) -> tuple[str, str | None]:
    assert spec.recording is not None
    return _outcome(ingest_one(_session(spec), spec.recording, options.out, salvage=options.salvage,
                               force=options.force))


def _detect(spec: TaskSpec, study: Study, options: StageOptions,
            upstream: Sequence[TaskRecord]) -> tuple[str, str | None, float]:
    """(state, detail, CPU s of the chunk tasks): while they run this task's worker runs other
    tasks too, so its own CPU is counted by thread (`run_task`), the chunks' by theirs."""
    assert spec.recording is not None
    chunks = DaskChunks()
    state, detail = _outcome(detect_task(study, _session(spec), spec.recording, options.out,
                                         force=options.force, chunks=chunks))
    return state, detail, chunks.cpu_s


def _segment(spec: TaskSpec, study: Study, options: StageOptions,
             upstream: Sequence[TaskRecord]) -> tuple[str, str | None]:
    assert spec.recording is not None
    return _outcome(segment_one(study, _session(spec), spec.recording, options.out, force=options.force))


def _transfer(spec: TaskSpec, study: Study, options: StageOptions,
              upstream: Sequence[TaskRecord]) -> tuple[str, str | None]:
    outcome, tables = transfer_or_skip(study, _session(spec), options.out, config=options.transfer,
                                       force=options.force)
    fixed = options.transfer.adaptive.fixed if options.transfer.adaptive is not None else None
    note = (f"; adaptive: hyperparameters from {study.source or 'the study file'} (temperature "
            f"{fixed.temperature:g}, prior width {fixed.prior_width:g}), not cross-validated"
            if fixed is not None else "")
    if outcome.status == "up to date":
        return UP_TO_DATE, note.removeprefix("; ") or None
    accuracy = tables.predictions.groupby("method", sort=False)["accuracy"].mean()
    return DONE, "mean accuracy " + ", ".join(f"{m} {a:.3f}" for m, a in accuracy.items()) + note


def _review(spec: TaskSpec, study: Study, options: StageOptions,
            upstream: Sequence[TaskRecord]) -> tuple[str, str | None]:
    result = review_session(study, _session(spec), options.out)
    return DONE, "; ".join(result.warnings) or None


def _study_tables(spec: TaskSpec, study: Study, options: StageOptions,
                  upstream: Sequence[TaskRecord]) -> tuple[str, str | None]:
    """OUT/study/ over the sessions whose transfer succeeded, in session-folder order."""
    ok = [r for r in upstream if r.state in SUCCEEDED and r.participant]
    if not ok:
        with staged_directory(options.out / STUDY_DIR, command=STUDY_RUN,
                              inputs=[path for _, path in spec.manifests]):
            pass  # the study folder is this run's: no tables, only the status written next
        return NOT_RUN, ("no session's transfer succeeded" if upstream
                         else "no session has a questionnaire")
    manifests = dict(spec.manifests)
    write_study_outputs(options.out, [r.participant for r in ok if r.participant],
                        [manifests[str(r.folder)] for r in ok],
                        config=options.study_transfer or options.transfer, study=study,
                        figures=options.figures)
    return DONE, f"{len(ok)} of {len(upstream)} sessions with a questionnaire"


_STAGE_FUNCTIONS: dict[str, Callable[[TaskSpec, Study, StageOptions, Sequence[TaskRecord]],
                                     tuple[Any, ...]]] = {
    "render": _render, "ingest": _ingest, "detect": _detect, "segment": _segment,
    "transfer": _transfer, "review": _review, "study": _study_tables}


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _worker_address() -> str | None:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except ValueError:  # not on a Dask worker
        return None


def one_line(exc: BaseException) -> str:
    """`error: FILE: WHERE: WHAT` for bad input, `Type: message` for anything else, on one line."""
    text = " ".join(str(exc).split())
    return f"error: {text}" if isinstance(exc, InputError | _Failed) else f"{type(exc).__name__}: {text}"


def run_task(spec: TaskSpec, study: Study, options: StageOptions, *upstream: TaskRecord) -> TaskRecord:
    """Run one task; never raises: the outcome, the one-line error or why it did not run."""
    participant = spec.session.participant if spec.session else None
    base = TaskRecord(spec.folder, participant, spec.recording, spec.stage, NOT_RUN)
    if spec.stage != "study":
        blocked = next((u for u in upstream if u.state not in SUCCEEDED), None)
        if blocked is not None:
            why = blocked.error if blocked.state == NOT_RUN else f"{blocked.label} failed"
            return replace(base, error=why)
    start, cpu, thread_cpu = _now(), time.process_time(), time.thread_time()
    try:
        state, detail, *chunks_cpu = _STAGE_FUNCTIONS[spec.stage](spec, study, options, upstream)
        error = None
    # A task's failure, bad input or a bug of ours, must not stop the other sessions (issue 12):
    # it is recorded, not hidden: its status row names the type (not "error:" as bad input is),
    # a bug's row keeps its traceback in `detail`, and the study run exits 1.
    except Exception as exc:  # isolation, not hiding: recorded with its traceback, the run exits 1
        state, error, chunks_cpu = FAILED, one_line(exc), []
        detail = None if isinstance(exc, InputError | _Failed) else "".join(
            traceback.format_exception(exc)).rstrip()
    used = (time.thread_time() - thread_cpu + sum(chunks_cpu) if chunks_cpu
            else time.process_time() - cpu)
    return replace(base, state=state, error=error, detail=detail, start=start, end=_now(),
                   worker=_worker_address(), cpu_s=used)


# --------------------------------------------------------------------------- the cluster


def _package_version() -> str:
    return __version__


def check_scheduler(address: str) -> str:
    """`address` if it is a scheduler `study run` can connect to: plain TCP (`tcp://HOST:PORT`,
    or `HOST:PORT`, which Dask reads as tcp). Dask's tls:// and wss:// need a security
    configuration (certificates) and ucx:// a transport package this command does not set up:
    they would fail only after the connect timeout, with a TypeError."""
    scheme, separator, rest = address.partition("://")
    if separator and scheme.lower() != "tcp" or not (rest if separator else address).strip():
        raise InputError(None, "--scheduler", f"expected tcp://HOST:PORT, got '{address}' (plain TCP is "
                         "the only scheme `study run` supports: tls://, wss://, ucx:// and ws:// need "
                         "security or transport settings it does not take)")
    return address


@contextlib.contextmanager
def open_cluster(options: StudyOptions) -> Iterator[tuple[Any, ClusterInfo]]:
    """A client of a LocalCluster on 127.0.0.1 (closed on exit), or of `options.scheduler`.

    The LocalCluster's scratch and locks live in OUT/.scratch/<this run>/, removed on exit;
    an external scheduler's workers keep their own."""
    import dask
    from distributed import Client, LocalCluster

    if options.workers is not None and options.workers < 1:
        raise InputError(None, "--workers", f"expected at least 1 worker process, got {options.workers}")
    if options.scheduler is None:
        # Scratch space and lock files below --out, not in the shared temp folder (see
        # pipeline/io/scratch.py); the config covers the scheduler, which takes no such option.
        with run_scratch(options.out) as scratch, \
                dask.config.set({"temporary-directory": str(scratch)}), \
                LocalCluster(n_workers=options.workers or machine_workers(), threads_per_worker=1,
                             processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0",
                             memory_limit=options.memory_limit, silence_logs=logging.ERROR,
                             local_directory=str(scratch)) as cluster, \
                Client(cluster, set_as_default=False) as client:
            yield client, _info(client, local=True)
        return
    check_scheduler(options.scheduler)
    try:
        client = Client(options.scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(None, "--scheduler", f"cannot connect to {options.scheduler}: "
                         f"{' '.join(str(exc).split())}") from None
    with client:
        wanted = options.workers or 1
        try:
            client.wait_for_workers(wanted, timeout=WAIT_FOR_WORKERS_S)
        except TimeoutError:
            raise InputError(None, "--scheduler", f"{options.scheduler}: fewer than {wanted} worker(s) "
                             f"connected after {WAIT_FOR_WORKERS_S} s (start them with "
                             f"`dask worker {options.scheduler}`)") from None
        versions = client.run(_package_version)
        other = {address: v for address, v in versions.items() if v != __version__}
        if other:
            raise InputError(None, "--scheduler", f"workers run another version of the pipeline than "
                             f"this client ({__version__}): {other}")
        yield client, _info(client, local=False)


def _info(client: Any, *, local: bool) -> ClusterInfo:
    info = client.scheduler_info()
    workers = info.get("workers", {})
    limits = [int(w.get("memory_limit") or 0) for w in workers.values()]
    port = info.get("services", {}).get("dashboard")
    host = str(info.get("address", "")).removeprefix("tcp://").rsplit(":", 1)[0]
    return ClusterInfo(str(info.get("address", "")), len(workers),
                       sum(int(w.get("nthreads", 1)) for w in workers.values()),
                       min(limits, default=0), local,
                       f"http://{host}:{port}/status" if port is not None and _has_bokeh() else None)


def _has_bokeh() -> bool:
    """Dask's dashboard needs bokeh; without it the scheduler serves only /health and /metrics."""
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


# --------------------------------------------------------------------------- the run (client side)


OnCluster = Callable[[ClusterInfo], None]
OnTask = Callable[[StudyProgress, TaskRecord | None], None]


def run_study(study: Study, sessions_dir: Path, options: StudyOptions, *,
              on_cluster: OnCluster | None = None, on_task: OnTask | None = None) -> StudyRun:
    """Every session below `sessions_dir` as one task graph on Dask; then OUT/study/status.parquet.

    `on_task` is called (on this thread) once the graph is known and after every task."""
    sessions_dir = Path(sessions_dir).resolve()
    options = replace(options, out=Path(options.out).resolve())
    plans = load_plans(study, sessions_dir)
    specs, known = plan_tasks(plans)
    # OUT/study is replaced whole at the end: refuse it now, not after every session has run
    check_output_tree(options.out, command=STUDY_RUN)
    check_replaceable(options.out / STUDY_DIR, command=STUDY_RUN,
                      inputs=[sessions_dir, study.source, *(p.path for p in plans)])
    stage_options = StageOptions(options.out, options.force, options.salvage, options.transfer,
                                 options.study_transfer, options.figures)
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
            with _workers_leave_ctrl_c(), open_cluster(options) as (client, cluster):
                stop.check()
                if on_cluster:
                    on_cluster(cluster)
                records = _execute(client, specs, study, stage_options, progress, on_task, stop)
            stop.check()
        except KeyboardInterrupt:
            # the cluster is closed: what its killed workers were writing is removed
            sweep_interrupted(options.out, plans)
            raise
        ordered = _in_status_order(plans, known, [records[s.key] for s in specs])
        status = write_status(options.out, ordered, plans, options=options, cluster=cluster)
    run = StudyRun(ordered, status, cluster, options.out / STUDY_DIR)
    if status.summary.tables_written:
        run.tables = {name: pd.read_parquet(table_file(run.study_dir, name))
                      for name in (*STUDY_TABLES, "hyperparameters")
                      if table_file(run.study_dir, name).is_file()}
    return run


WORKER_SETUP = "pipeline.jobs.worker_setup"


def _workers_leave_ctrl_c() -> contextlib.AbstractContextManager[object]:
    """The worker processes of a LocalCluster started inside preload WORKER_SETUP (as well as
    any preload configured), which ignores Ctrl-C there: the nannies read the setting when the
    cluster makes them, and keep it for any worker they restart."""
    import dask
    import distributed  # noqa: F401  (its defaults in dask.config first: set() restores only what it saw)

    preload = dask.config.get("distributed.worker.preload", default=None) or []
    preload = [preload] if isinstance(preload, str) else list(preload)
    return dask.config.set({"distributed.worker.preload": [*preload, WORKER_SETUP]})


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


def _execute(client: Any, specs: Sequence[TaskSpec], study: Study, options: StageOptions,
             progress: StudyProgress, on_task: OnTask | None, stop: SignalFlag) -> dict[str, TaskRecord]:
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    futures: dict[str, Any] = {}
    by_future: dict[str, TaskSpec] = {}
    for spec in specs:
        future = client.submit(run_task, spec, study, options, *(futures[k] for k in spec.needs),
                               key=f"{spec.stage}-{token}-{spec.key}", priority=spec.priority, pure=False)
        futures[spec.key] = future
        by_future[future.key] = spec
    records: dict[str, TaskRecord] = {}
    try:
        completed = as_completed(list(futures.values()), loop=client.loop)
        while not completed.is_empty():
            stop.check()   # a signal's flag, every POLL_S at the latest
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


def _collect(future: Any, spec: TaskSpec, futures: dict[str, Any]) -> TaskRecord:
    """The task's record; a task Dask could not run (its worker died, say) is failed, and its
    dependents, which Dask errs with it, are not run."""
    if future.status == "finished":
        return future.result()
    participant = spec.session.participant if spec.session else None
    base = TaskRecord(spec.folder, participant, spec.recording, spec.stage, FAILED)
    upstream = [futures[k] for k in spec.needs]
    if any(f.status != "finished" for f in upstream):
        return replace(base, state=NOT_RUN, error="a task before it could not run")
    try:
        exc = future.exception()
    except BaseException as cancelled:  # a cancelled future raises instead
        exc = cancelled
    return replace(base, error=one_line(exc))


def _in_status_order(plans: Sequence[SessionPlan], known: Sequence[TaskRecord],
                     ran: Sequence[TaskRecord]) -> list[TaskRecord]:
    """Session-folder order; within a session load and render, each recording's stages in
    manifest order, then transfer and review; the study tables last."""
    folders = {plan.folder: i for i, plan in enumerate(plans)}
    tasks = {plan.folder: list(plan.session.recordings) if plan.session else [] for plan in plans}

    def key(r: TaskRecord) -> tuple[int, int, int, int]:
        if r.folder is None:
            return (len(plans), 0, 0, 0)
        group = 1 if r.stage in RECORDING_STAGES else 0 if r.stage in ("load", "render") else 2
        recording = tasks[r.folder].index(r.recording) if r.recording in tasks[r.folder] else 0
        return (folders[r.folder], group, recording, STAGES.index(r.stage))
    return sorted([*known, *ran], key=key)


# --------------------------------------------------------------------------- status


STATUS_COLUMNS = ("session", "participant", "recording", "stage", "state", "error", "detail", "start",
                  "end", "duration_s", "duration", "cpu_s", "worker")


def status_frame(records: Sequence[TaskRecord]) -> pd.DataFrame:
    frame = pd.DataFrame({
        "session": [r.folder for r in records], "participant": [r.participant for r in records],
        "recording": [r.recording for r in records], "stage": [r.stage for r in records],
        "state": [r.state for r in records], "error": [r.error for r in records],
        "detail": [r.detail for r in records],
        "start": pd.to_datetime([r.start for r in records], utc=True).floor("ms"),
        "end": pd.to_datetime([r.end for r in records], utc=True).floor("ms"),
        "duration_s": [r.duration_s for r in records],
        "duration": pd.to_timedelta([r.duration_s for r in records], unit="s").round("ms"),
        "cpu_s": [r.cpu_s for r in records], "worker": [r.worker for r in records]},
        columns=list(STATUS_COLUMNS))
    return frame.astype({"duration_s": "float64", "cpu_s": "float64"})


def write_status(out: Path, records: Sequence[TaskRecord], plans: Sequence[SessionPlan], *,
                 options: StudyOptions, cluster: ClusterInfo) -> StatusReport:
    """OUT/study/status.parquet, written after the study task swapped OUT/study/ in."""
    path = table_file(Path(out) / STUDY_DIR, STUDY_STATUS)
    manifests = {f"session_{i}": plan.session.manifest for i, plan in enumerate(plans)
                 if plan.session is not None}
    record = provenance(manifests, {"workers": cluster.workers, "scheduler": options.scheduler,
                                    "force": options.force, "salvage": options.salvage,
                                    "transfer": options.transfer.as_dict()}, "study run")
    frame = status_frame(records)
    if read_marker(path.parent) is None and not (path.parent.is_dir() and any(path.parent.iterdir())):
        with staged_directory(path.parent, command=STUDY_RUN):
            pass  # the study task made no folder (it failed): the status is this run's only file there
    with recorded_write(path) as tmp:  # OUT/study's record lists it: the next run may replace it
        write_table(frame, STUDY_STATUS, tmp, provenance=record)
    return StatusReport(path, frame, summarise_status(frame))


def read_status(out: Path) -> StatusReport:
    """OUT/study/status.parquet of the last `study run` into OUT."""
    import pyarrow as pa

    path = table_file(Path(out) / STUDY_DIR, STUDY_STATUS)
    if not path.is_file():
        raise InputError(path, None, "missing: run `pipeline study run SESSIONS_DIR --out OUT` first")
    try:
        frame = pd.read_parquet(path)
    except (OSError, pa.ArrowException) as exc:
        raise InputError(path, None, f"cannot read the status table: {exc}") from None
    return StatusReport(path, frame, summarise_status(frame))


def summarise_status(frame: pd.DataFrame) -> StatusSummary:
    """Counts per state; which sessions the study tables hold, which were left out and why."""
    counts = {state: int((frame.state == state).sum()) for state in STATES}
    sessions = frame[frame.session.notna()]
    in_tables, left_out = [], []
    for folder, rows in sessions.groupby("session", sort=False):
        who = str(rows.participant.dropna().iloc[0]) if rows.participant.notna().any() else str(folder)
        transfer = rows[rows.stage == "transfer"]
        if len(transfer) and transfer.state.iloc[0] in SUCCEEDED:
            in_tables.append(who)
            continue
        failed = rows[rows.state == FAILED]
        reason = rows[rows.stage.isin(("load", "transfer"))]
        if len(failed):
            row = failed.iloc[0]
            where = " ".join(str(p) for p in (row.stage, row.recording) if isinstance(p, str))
            left_out.append((who, f"{where} failed: {row.error}"))
        elif len(reason):
            left_out.append((who, str(reason.error.iloc[0])))
    study = frame[frame.stage == "study"]
    written = bool(len(study)) and study.state.iloc[0] == DONE
    return StatusSummary(counts, int(sessions.session.nunique()), in_tables if written else [], left_out,
                         written)
