"""What the `pipeline` command sets up for its own process: OpenBLAS without threads of its
own (the pipeline's parallelism is its worker processes), unless the user chose a number."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT

# Threads of a process that has imported the CLI and run one matrix product big enough for
# OpenBLAS to use its thread pool.
COUNT_THREADS = """
import os
import pipeline.cli
import numpy as np
a = np.ones((512, 512))
a @ a
print(os.environ["OPENBLAS_NUM_THREADS"], len(os.listdir("/proc/self/task")))
"""


def _threads(blas_threads: str | None) -> tuple[str, int]:
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if blas_threads is not None:
        env["OPENBLAS_NUM_THREADS"] = blas_threads
    out = subprocess.run([sys.executable, "-c", COUNT_THREADS], cwd=ROOT, env=env, check=True,
                         capture_output=True, text=True).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads in /proc")
def test_openblas_gets_one_thread_unless_the_user_chose() -> None:
    setting, threads = _threads(None)
    assert setting == "1"
    assert threads == _threads("1")[1]
    # a user's choice is kept, and reaches OpenBLAS: more threads (numpy's pool; OpenBLAS caps it
    # at the cores there are, so on 2 cores one more)
    setting, more = _threads("3")
    assert setting == "3" and more > threads
