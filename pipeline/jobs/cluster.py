"""The Dask cluster of a study run: a `LocalCluster` (one single-threaded worker process per
core, everything on 127.0.0.1, dashboard off) or an existing scheduler (`--scheduler
tcp://HOST:PORT`); OUT and the sessions must then be on a filesystem every worker (and the
client) sees under the same path. And `DaskChunks`: a recording's detection chunks as Dask
tasks of their own, so one long video spreads over the workers.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from pipeline import __version__
from pipeline.io.processes import machine_workers
from pipeline.io.scratch import run_scratch
from pipeline.jobs.outcome import Options
from pipeline.model.errors import InputError

CONNECT_TIMEOUT_S = 30
WAIT_FOR_WORKERS_S = 120
# Chunk tasks before any stage task (whose priority is its video's size in MB): a detect task
# that has submitted its chunks waits, holding a thread, until they are done, so they go first.
CHUNK_PRIORITY = 2**40


@dataclass(frozen=True)
class ClusterInfo:
    scheduler: str
    workers: int
    threads: int
    memory_limit: int        # bytes per worker (0: none)
    local: bool
    dashboard: str | None

def _chunk_task(job: Callable[..., Any], spec: Any) -> tuple[Any, str | None, float]:
    """A chunk's result, where it ran and its CPU seconds (of this thread: the worker may run
    other tasks meanwhile)."""
    cpu = time.thread_time()
    result = job(spec)
    return result, worker_address(), time.thread_time() - cpu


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

def worker_address() -> str | None:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except ValueError:  # not on a Dask worker
        return None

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


# Logged by a Dask client's batched stream (INFO, with a traceback) when its connection closes
# while a message is on the way: the client's own close after Ctrl-C, with the LocalCluster's
# `silence_logs` level already undone by the cluster's close (make faults: SIGINT, 1 run in 12).
COMM_CLOSED = "Batched Comm Closed"


class ClosedCommInfo(logging.Filter):
    """Drops COMM_CLOSED: a closed connection at INFO level says nothing to a user of a command
    that closes its own cluster; what a run's failure means is said by the run."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.levelno <= logging.INFO and str(record.msg).startswith(COMM_CLOSED))


def quiet_closed_comms() -> logging.Filter:
    """ClosedCommInfo on Dask's batched-stream logger of this process (once)."""
    logger = logging.getLogger("distributed.batched")
    found = next((f for f in logger.filters if isinstance(f, ClosedCommInfo)), None)
    if found is None:
        found = ClosedCommInfo()
        logger.addFilter(found)
    return found


@contextlib.contextmanager
def open_cluster(options: Options) -> Iterator[tuple[Any, ClusterInfo]]:
    """A client of a LocalCluster on 127.0.0.1 (closed on exit), or of `options.scheduler`.

    The LocalCluster's scratch and locks live in OUT/.scratch/<this run>/, removed on exit;
    an external scheduler's workers keep their own."""
    import dask
    from distributed import Client, LocalCluster

    quiet_closed_comms()  # for the rest of the process: the client's close may log after ours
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
    return importlib.util.find_spec("bokeh") is not None

WORKER_SETUP = "pipeline.jobs.worker_setup"


def workers_preloaded() -> contextlib.AbstractContextManager[object]:
    """The worker processes of a LocalCluster started inside preload WORKER_SETUP (as well as
    any preload configured), which ignores Ctrl-C there and keeps a closing worker's heartbeat
    error off the terminal: the nannies read the setting when the cluster makes them, and keep
    it for any worker they restart."""
    import dask
    import distributed  # noqa: F401  (its defaults in dask.config first: set() restores only what it saw)

    preload = dask.config.get("distributed.worker.preload", default=None) or []
    preload = [preload] if isinstance(preload, str) else list(preload)
    return dask.config.set({"distributed.worker.preload": [*preload, WORKER_SETUP]})
