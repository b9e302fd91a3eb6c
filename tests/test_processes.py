"""pipeline.io.processes: an ordered map over forked workers that never outlive the command,
and the two users of it in `study reproduce` (participants, figures) giving the same outputs
whatever the worker count."""

from __future__ import annotations

import argparse
import gc
import hashlib
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from pipeline import cli
from pipeline.io.processes import CHILD_BATCH, interrupts_kept, made_in_child, process_map, signals_held
from pipeline.model.errors import InputError
from pipeline.report import write_figures
from pipeline.transfer import TransferConfig, transfer_study
from tests.builders import interrupt_pool_start
from tests.helpers import ROOT
from tests.procs import alive, descendants, needs_proc

# Signal handlers and Ctrl-C in this process: the main thread's (tests/conftest.py).
pytestmark = pytest.mark.main_thread


def _pid_and_square(x: int) -> tuple[int, int]:
    return os.getpid(), x * x


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError(f"item {x}")
    return x


def test_results_come_back_in_order_from_other_processes() -> None:
    results = process_map(_pid_and_square, range(12), workers=2)
    assert [square for _, square in results] == [x * x for x in range(12)]
    assert os.getpid() not in {pid for pid, _ in results}


def test_one_worker_or_one_item_runs_here() -> None:
    assert {pid for pid, _ in process_map(_pid_and_square, range(4), workers=1)} == {os.getpid()}
    assert process_map(_pid_and_square, [5], workers=2) == [(os.getpid(), 25)]


def test_an_error_in_a_worker_reaches_the_caller() -> None:
    with pytest.raises(ValueError, match="item 3"):
        process_map(_fail_on_three, range(6), workers=2)


def _pids_and_numbers(n: int):
    for k in range(n):
        yield os.getpid(), k


def test_items_made_in_a_child_arrive_in_order_whole() -> None:
    n = 3 * CHILD_BATCH + 5   # batches and a last partial one
    items = list(made_in_child(lambda: _pids_and_numbers(n)))
    assert [k for _, k in items] == list(range(n))
    assert len({pid for pid, _ in items}) == 1 and items[0][0] != os.getpid()


def _fails_after_two(error: Exception):
    yield 1
    yield 2
    raise error


def test_the_childs_error_reaches_the_caller_after_its_items() -> None:
    got = []
    bad_input = InputError("v.mcap", "frame 2", "undecodable video")
    with pytest.raises(InputError) as caught:
        for item in made_in_child(lambda: _fails_after_two(bad_input), batch=1):
            got.append(item)
    assert got == [1, 2]
    assert str(caught.value) == "v.mcap: frame 2: undecodable video"   # the CLI's one line
    # where it happened: the child's traceback, as one note (a bug needs it)
    with pytest.raises(ValueError) as caught:
        list(made_in_child(lambda: _fails_after_two(ValueError("a bug"))))
    assert str(caught.value) == "a bug"
    [note] = caught.value.__notes__
    assert note.startswith("in the child process:") and "_fails_after_two" in note


class _HoldsALock(Exception):
    def __init__(self) -> None:
        super().__init__("held")
        self.lock = threading.Lock()   # does not pickle


def test_an_error_that_does_not_pickle_arrives_as_its_text() -> None:
    with pytest.raises(RuntimeError, match=r"^_HoldsALock: held\n") as caught:
        list(made_in_child(lambda: _fails_after_two(_HoldsALock())))
    assert "_fails_after_two" in caught.value.__notes__[0]


def _forever(pids: mp.Queue):
    pids.put(os.getpid())
    k = 0
    while True:
        yield k
        k += 1


@needs_proc
def test_stopping_early_ends_the_child() -> None:
    pids = mp.get_context("fork").Queue()
    items = made_in_child(lambda: _forever(pids), batch=4)
    assert next(items) == 0
    child = pids.get(timeout=30)
    assert alive(child)
    items.close()
    assert not alive(child)   # closed: killed and reaped


def _dies():
    yield 1
    os.kill(os.getpid(), signal.SIGKILL)
    yield 2


def test_a_child_that_dies_is_an_error_not_a_short_result() -> None:
    got = []
    with pytest.raises(RuntimeError, match=r"ended without them \(exit code -9\)"):
        for item in made_in_child(_dies, batch=1):
            got.append(item)
    assert got == [1]


def test_a_process_that_cannot_fork_makes_the_items_itself(monkeypatch: pytest.MonkeyPatch) -> None:
    import pipeline.io.processes as processes

    monkeypatch.setattr(processes, "can_fork_workers", lambda: False)
    assert {pid for pid, _ in made_in_child(lambda: _pids_and_numbers(5))} == {os.getpid()}


_HELD_BY_THE_PARENT = [object() for _ in range(3)]


def _frozen_and_collected(_: int) -> tuple[int, bool]:
    """What a worker sees: how many objects are frozen, and whether a full collection looks at
    an object the parent made (gc.get_objects lists only what collections look at)."""
    tracked = any(obj is _HELD_BY_THE_PARENT for obj in gc.get_objects(generation=2))
    return gc.get_freeze_count(), tracked


def test_workers_see_the_parents_objects_frozen_and_the_parent_gets_them_back() -> None:
    """Full collections in a worker skip what it inherited (gc.freeze before the fork), which
    costs the figures a tenth of their time otherwise; the parent collects as before after."""
    gc.collect()
    results = process_map(_frozen_and_collected, range(2), workers=2)
    assert all(count > 1000 and not tracked for count, tracked in results), results
    assert gc.get_freeze_count() == 0
    assert any(obj is _HELD_BY_THE_PARENT for obj in gc.get_objects(generation=2))


def test_detect_workers_see_the_parents_objects_frozen_too() -> None:
    """detect's chunk pool forks its workers the same way (pipeline/detect/pool.py)."""
    import contextlib

    from pipeline.detect.chunks import ChunkSpec
    from pipeline.detect.pool import run_chunks

    gc.collect()
    specs = [ChunkSpec(k, 10 * k, 10 * k + 10, k, k + 1) for k in range(2)]
    with contextlib.closing(run_chunks(lambda spec, progress: _frozen_and_collected(spec.index),
                                       specs, workers=2)) as results:
        seen = list(results)
    assert all(count > 1000 and not tracked for count, tracked in seen), seen
    assert gc.get_freeze_count() == 0


def _signal_handlers(_: int) -> tuple[object, object]:
    return signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)


def test_a_signal_waits_out_the_hold_and_then_arrives() -> None:
    """Also with another thread about, to which the kernel may hand the signal."""
    reached = False
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)
    other.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            with signals_held():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)          # handled now, it would interrupt this sleep
                reached = True
            pytest.fail("the held SIGINT never arrived")
    finally:
        stop.set()
    assert reached
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler




def _live_children() -> set[int]:
    return {pid for pid in descendants(os.getpid()) if alive(pid)}


@needs_proc
def test_the_signal_tests_hold_when_the_suite_starts_with_signals_ignored() -> None:
    """`make test &` in a script starts the suite with SIGINT ignored (and `nohup`, SIGHUP): the
    suite restores what an interactive shell gives (tests/conftest.py), or the test above and
    every Ctrl-C test would fail ("the held SIGINT never arrived")."""
    def ignore() -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGHUP, signal.SIG_IGN)

    probe = ("import signal; print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN, "
             "signal.getsignal(signal.SIGHUP) is signal.SIG_IGN)")
    inherited = subprocess.run([sys.executable, "-c", probe], preexec_fn=ignore, capture_output=True,
                               text=True, check=True)
    assert inherited.stdout.split() == ["True", "True"]  # what the suite would start with
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider",
         f"{__file__}::test_a_signal_waits_out_the_hold_and_then_arrives"],
        preexec_fn=ignore, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0 and "1 passed" in done.stdout, done.stdout + done.stderr


def test_ctrl_c_while_the_workers_start_stops_the_map_cleanly(monkeypatch: pytest.MonkeyPatch) -> None:
    before = _live_children()   # what earlier tests left running (e.g. a resource tracker)
    interrupt_pool_start(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        process_map(_pid_and_square, range(4), workers=2)
    assert _live_children() - before == set()
    monkeypatch.undo()
    # and workers do not keep the hold: SIGTERM still ends them, Ctrl-C is the parent's
    handlers = process_map(_signal_handlers, range(2), workers=2)
    assert handlers == [(signal.SIG_IGN, signal.SIG_DFL)] * 2


class _InterruptedFinalizer:
    """Ctrl-C lands while this object is being finalized: the KeyboardInterrupt is raised
    inside `__del__`, where Python prints it ("Exception ignored in") and drops it."""

    def __del__(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10_000):   # the handler runs here, inside __del__
            pass


def test_a_ctrl_c_a_finalizer_swallowed_is_delivered_again() -> None:
    start = time.monotonic()
    with pytest.raises(KeyboardInterrupt), interrupts_kept():
        _InterruptedFinalizer()   # dropped at once
        time.sleep(5)             # the delivery again interrupts this
    assert time.monotonic() - start < 2


def test_a_swallowed_ctrl_c_arrives_at_the_latest_when_the_block_ends() -> None:
    with pytest.raises(KeyboardInterrupt), interrupts_kept():
        _InterruptedFinalizer()
    time.sleep(0.3)   # and only once: the timer, firing now, finds nothing left to deliver


def test_the_command_exits_130_when_a_finalizer_swallowed_ctrl_c(monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    def command(_args: argparse.Namespace) -> int:
        _InterruptedFinalizer()
        time.sleep(5)
        return 0

    parser = argparse.ArgumentParser()
    parser.set_defaults(func=command)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    assert cli.main([]) == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1:] == ["interrupted"] and "Exception ignored" not in err


def _wait_for(flag: Path) -> bool:
    """True once `flag` exists (within 30 s): a worker that can only finish after `meanwhile`."""
    deadline = time.monotonic() + 30
    while not flag.exists():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_meanwhile_runs_here_once_while_the_workers_compute(tmp_path: Path) -> None:
    flag, calls = tmp_path / "meanwhile-ran", []

    def meanwhile() -> None:
        calls.append((os.getpid(), len(mp.active_children())))
        flag.touch()

    # Every worker waits for what `meanwhile` does: the map returns only if it ran in the
    # meantime, not after them.
    assert process_map(_wait_for, [flag, flag], workers=2, meanwhile=meanwhile) == [True, True]
    assert calls == [(os.getpid(), 2)]  # here, once, with both workers already forked


def test_meanwhile_without_workers_runs_before_the_items(tmp_path: Path) -> None:
    flag = tmp_path / "meanwhile-ran"
    assert process_map(_wait_for, [flag], workers=2, meanwhile=flag.touch) == [True]
    assert process_map(_pid_and_square, [2, 3], workers=1, meanwhile=lambda: None) == [
        (os.getpid(), 4), (os.getpid(), 9)]


def _map_in_a_daemon(queue: mp.Queue) -> None:
    queue.put({pid for pid, _ in process_map(_pid_and_square, range(4), workers=2)} == {os.getpid()})


def test_a_daemonic_process_maps_in_itself() -> None:
    """Inside a Dask or multiprocessing worker (daemonic: it may not have children)."""
    context = mp.get_context("fork")
    queue = context.Queue()
    daemon = context.Process(target=_map_in_a_daemon, args=(queue,), daemon=True)
    daemon.start()
    assert queue.get(timeout=60) is True
    daemon.join(timeout=60)
    assert daemon.exitcode == 0


SLEEPERS = """
import os, sys, time
from pipeline.io.processes import process_map

def sleep(x):
    os.write(1, f"{os.getpid()}\\n".encode())  # one write: the two workers' lines cannot interleave
    time.sleep(120)

process_map(sleep, range(2), workers=2)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads process states from /proc")
def test_workers_die_with_a_killed_parent(tmp_path: Path) -> None:
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    parent = subprocess.Popen([sys.executable, "-c", SLEEPERS], env=env, stdout=subprocess.PIPE, text=True)
    assert parent.stdout is not None
    workers = [int(parent.stdout.readline()) for _ in range(2)]
    assert all(_alive(pid) for pid in workers)
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=30)
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in workers)


def test_transfer_tables_do_not_depend_on_the_worker_count(study, published_results) -> None:
    joined = published_results.result.joined
    config = TransferConfig(trials=5)
    one, two = (transfer_study(study, joined, config, workers=n) for n in (1, 2))
    for name in ("weights", "predictions", "summary", "tests"):
        pd.testing.assert_frame_equal(getattr(one, name), getattr(two, name), obj=name)


def test_figures_do_not_depend_on_the_worker_count(published_results, tmp_path: Path) -> None:
    tables = {name: getattr(published_results.result.tables, name)
              for name in ("predictions", "weights", "summary", "tests")}
    digests = {}
    for workers in (1, 2):
        paths = write_figures(tables, tmp_path / str(workers), provenance={"run": 1}, workers=workers)
        digests[workers] = [(p.name, hashlib.sha256(p.read_bytes()).hexdigest()) for p in paths]
    assert digests[1] == digests[2]
    assert [name for name, _ in digests[1]] == [f"{figure}.{fmt}" for figure in
                                                ("accuracy_per_step", "weights", "participant_accuracy")
                                                for fmt in ("png", "svg")]
