"""Preloaded into every worker process of the LocalCluster `pipeline study run` starts
(Dask's `distributed.worker.preload`; pipeline/jobs/study.py)."""

from __future__ import annotations

import signal
from typing import Any


def dask_setup(worker: Any) -> None:
    """Ctrl-C is the command's: a terminal's reaches the whole process group, workers
    included, where it ended them with KeyboardInterrupt tracebacks of their own. The
    command cancels its tasks and closes the cluster, which ends them (as `init_worker`
    does for the command's own worker pools)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
