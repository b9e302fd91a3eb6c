"""Preloaded into every worker process of the LocalCluster `pipeline study run` starts
(Dask's `distributed.worker.preload`; pipeline/jobs/study.py)."""

from __future__ import annotations

import logging
import signal
from typing import Any

# Logged by a worker (at ERROR, with a traceback) when its heartbeat's connection closes under
# it, which happens when the worker closes while a heartbeat is on the way: the command's
# cluster close, e.g. after Ctrl-C or SIGTERM, printed it on a run that ended cleanly.
HEARTBEAT_FAILED = "Failed to communicate with scheduler during heartbeat"
# Where tornado logs (with a traceback) a callback's error. While the worker closes, its
# client's callbacks fail on the connections the close takes from under them: a detect task's
# cancel of its chunks (`CommClosedError`: the CI failure of 2026-12-21), the client's periodic
# scheduler query ("ConnectionPool is closed": the worker closed the connections it shares).
CALLBACK_ERRORS = "tornado.application"


def dask_setup(worker: Any) -> None:
    ignore_ctrl_c()
    quiet_lost_connections_while_closing(worker)


def ignore_ctrl_c() -> None:
    """Ctrl-C is the command's: a terminal's reaches the whole process group, workers
    included, where it ended them with KeyboardInterrupt tracebacks of their own. The
    command cancels its tasks and closes the cluster, which ends them (as `init_worker`
    does for the command's own worker pools)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class LostConnectionWhileClosing(logging.Filter):
    """Drops what the worker's lost scheduler connection logs (HEARTBEAT_FAILED; an error in a
    callback of its Dask client) once `worker` is no longer running (closing, retiring,
    closed): the connection's loss then is the close itself. While it runs, both stay."""

    def __init__(self, worker: Any) -> None:
        super().__init__()
        self.worker = worker

    def filter(self, record: logging.LogRecord) -> bool:
        from distributed.core import Status

        if self.worker.status in (Status.running, Status.paused):
            return True
        return not (str(record.msg).startswith(HEARTBEAT_FAILED) or _a_clients_callback(record))


def _a_clients_callback(record: logging.LogRecord) -> bool:
    """Whether `record` is tornado's "Exception in callback %r" for a method of a Dask client
    (bound, or in a functools.partial, as the client schedules them)."""
    from distributed import Client

    args = record.args if isinstance(record.args, tuple) else ()
    callback = getattr(args[0], "func", args[0]) if args else None
    return record.name == CALLBACK_ERRORS and isinstance(getattr(callback, "__self__", None), Client)


def quiet_lost_connections_while_closing(worker: Any) -> logging.Filter:
    log_filter = LostConnectionWhileClosing(worker)
    for name in ("distributed.worker", CALLBACK_ERRORS):
        logging.getLogger(name).addFilter(log_filter)
    return log_filter
