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


def dask_setup(worker: Any) -> None:
    ignore_ctrl_c()
    quiet_heartbeat_while_closing(worker)


def ignore_ctrl_c() -> None:
    """Ctrl-C is the command's: a terminal's reaches the whole process group, workers
    included, where it ended them with KeyboardInterrupt tracebacks of their own. The
    command cancels its tasks and closes the cluster, which ends them (as `init_worker`
    does for the command's own worker pools)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class HeartbeatWhileClosing(logging.Filter):
    """Drops HEARTBEAT_FAILED once `worker` is no longer running (closing, retiring, closed):
    a lost connection then is the close itself. While it runs, the message stays."""

    def __init__(self, worker: Any) -> None:
        super().__init__()
        self.worker = worker

    def filter(self, record: logging.LogRecord) -> bool:
        from distributed.core import Status

        running = self.worker.status in (Status.running, Status.paused)
        return running or not record.getMessage().startswith(HEARTBEAT_FAILED)


def quiet_heartbeat_while_closing(worker: Any) -> logging.Filter:
    log_filter = HeartbeatWhileClosing(worker)
    logging.getLogger("distributed.worker").addFilter(log_filter)
    return log_filter
