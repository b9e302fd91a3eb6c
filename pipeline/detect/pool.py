"""Run a recording's chunks in local worker processes that never outlive the command.

`run_chunks` hands chunks to `workers` forked processes one at a time (a worker
that finishes takes the next, so uneven chunks balance out) and yields the results
in plan order, with at most 2 x workers results held at once.

Workers die with their parent and leave Ctrl-C to it (pipeline/io/processes.py), so a
`kill -9` of the command leaves no orphan blocked on a pipe. While the workers run,
Ctrl-C, SIGTERM and SIGHUP in the parent only set a flag that the wait loop checks every
POLL_S (`signals_deferred`), and raise `Interrupted` (exit 128 + n) from there, outside any
future's lock; on that, on any error and when the caller stops early, the parent kills its
workers before the exception leaves `run_chunks`.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from pipeline.detect.chunks import ChunkProgress, ChunkResult, ChunkSpec
from pipeline.io.processes import frozen_for_fork, init_worker, kill_workers, signals_deferred

Job = Callable[..., ChunkResult]          # job(spec, progress=...) -> ChunkResult
Progress = Callable[[int, int | None], None]

POLL_S = 0.05

_JOB: Job | None = None
_QUEUE: Any = None


def _init_worker(parent: int, job: Job, progress_queue: Any) -> None:
    global _JOB, _QUEUE
    init_worker(parent)
    _JOB, _QUEUE = job, progress_queue


def _run_one(spec: ChunkSpec) -> ChunkResult:
    assert _JOB is not None
    return _JOB(spec, progress=_QUEUE.put)


def run_chunks(job: Job, specs: Sequence[ChunkSpec], *, workers: int,
               progress: Progress | None = None) -> Iterator[ChunkResult]:
    """`job(spec, progress=...)` for every spec, results in plan order.

    Forked workers inherit `job` (it need not pickle; only the specs and results do). With one
    worker (or one chunk) the chunks run here, one after the other. Use as
    `with contextlib.closing(run_chunks(...)) as results:` so stopping early also
    stops the workers.
    """
    total = sum(s.frames for s in specs)
    done = 0

    def report(n: int) -> None:
        nonlocal done
        done += n
        if progress is not None:
            progress(done, total)

    if workers <= 1 or len(specs) <= 1:
        for spec in specs:
            yield job(spec, progress=report)
        return
    yield from _in_processes(job, list(specs), min(workers, len(specs)), report)


def _in_processes(job: Job, specs: list[ChunkSpec], workers: int,
                  report: ChunkProgress) -> Iterator[ChunkResult]:
    # fork starts a worker at once (spawn re-imports numpy, cv2 and av in every worker)
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    progress_queue = ctx.Queue()

    def drain() -> None:
        while True:
            try:
                report(progress_queue.get_nowait())
            except queue.Empty:
                return

    # The whole life of the pool, its start (the first submission forks the workers and starts
    # the manager thread) and its shutdown included: a signal is acted on only by stop.check().
    with signals_deferred() as stop:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                   initargs=(os.getpid(), job, progress_queue))
        finished = False
        try:
            todo = iter(specs)
            pending: deque[Future[ChunkResult]] = deque()

            def refill() -> None:
                while len(pending) < 2 * workers:
                    spec = next(todo, None)
                    if spec is None:
                        return
                    pending.append(pool.submit(_run_one, spec))

            with frozen_for_fork():   # the first submission forks the workers
                refill()
            while pending:
                stop.check()
                # only the running ones: a later chunk already done would end every wait at
                # once while the first still runs, and the loop would spin on a core
                wait([f for f in pending if not f.done()], timeout=POLL_S,
                     return_when=FIRST_COMPLETED)
                stop.check()
                drain()
                while pending and pending[0].done():
                    result = pending.popleft().result()   # raises the chunk's error
                    refill()
                    drain()
                    yield result
                    stop.check()
                for future in pending:  # a failure further on stops the run now
                    if future.done() and future.exception() is not None:
                        raise future.exception()  # type: ignore[misc]
            finished = True
        finally:
            if not finished:
                kill_workers(pool)
            pool.shutdown(wait=True, cancel_futures=True)
            drain()
            progress_queue.close()
