"""Fault injection for the kill-and-resume tests (tests/test_kill_resume.py, `make faults`).

Two environment variables, read once at import. Unset (always, outside those tests), a
checkpoint costs one boolean test.

- PIPELINE_KILL_AT="<point>=<n>": the n-th time a process reaches `point` (counted per
  process), SIGKILL the run: the process that imported this module first (the command's
  own process; a forked detect worker inherits it, and a Dask worker the study run starts
  finds it in PIPELINE_RUN_PID, so a worker kills the command, not itself, as `kill -9` of
  the command would).
- PIPELINE_KILL_AT="<point>@<label>=<n>": the n-th time any process of the run reaches
  `point` with `label` (a study run's tasks land on any worker: per-process counts are not
  reproducible), counted in the file PIPELINE_KILL_COUNTER (one byte per event, under a lock).
- PIPELINE_FAULT_TRACE=<file>: append "<pid> <point> <label>" at every checkpoint: the census
  of a clean run that a test chooses its kill points from.

Points: `ingest.frame` (a frame written to the MCAP; label participant/task), `detect.frame`
(a frame decoded; label the MCAP's name), `mcap.message` (a message copied into a rewritten
MCAP; label its name), `commit` (an atomic rename about to happen; label the target's name).
"""

from __future__ import annotations

import fcntl
import os
import signal

_KILL = os.environ.get("PIPELINE_KILL_AT", "")
_TRACE = os.environ.get("PIPELINE_FAULT_TRACE", "")
ACTIVE = bool(_KILL or _TRACE)
if ACTIVE:  # the command's own process, for every process it starts (os.environ is inherited)
    os.environ.setdefault("PIPELINE_RUN_PID", str(os.getpid()))
_RUN_PID = int(os.environ.get("PIPELINE_RUN_PID") or os.getpid())
_COUNTER = os.environ.get("PIPELINE_KILL_COUNTER", "")
_counts: dict[str, int] = {}
_counted_in = os.getpid()


def checkpoint(point: str, label: str = "") -> None:
    """A place a test may kill the run at (see the module docstring)."""
    if not ACTIVE:
        return
    global _counted_in
    if _TRACE:
        with open(_TRACE, "a", encoding="utf-8") as trace:
            trace.write(f"{os.getpid()} {point} {label}\n")
    name, _, n = _KILL.partition("=")
    name, at, wanted = name.partition("@")
    if at:
        if name == point and wanted == label and _shared_count() == int(n):
            os.kill(_RUN_PID, signal.SIGKILL)
        return
    if name != point:
        return
    if _counted_in != os.getpid():  # a forked worker counts its own events
        _counts.clear()
        _counted_in = os.getpid()
    _counts[point] = _counts.get(point, 0) + 1
    if _counts[point] == int(n):
        os.kill(_RUN_PID, signal.SIGKILL)


def _shared_count() -> int:
    """One more event in the run-wide counter file; the count so far."""
    with open(_COUNTER, "ab") as counter:
        fcntl.flock(counter, fcntl.LOCK_EX)
        counter.write(b".")
        counter.flush()
        return os.fstat(counter.fileno()).st_size
