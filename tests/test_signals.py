"""Signals everywhere alike, on a machine under load.

- Ctrl-C to the main `pipeline detect` process only (not its workers: a `kill -INT PID`),
  TRIES times in a loop, each time once the run is in a known state: its worker pool starting
  (the chunk folder appeared), a chunk running (a worker decoded a frame), a chunk's result
  in (its file in the chunk folder). Each try is bounded: a hang fails the test. It once
  deadlocked 1 in 12 tries (the pool's shutdown waited on a future's lock for ever).
- `pipeline study run` on its own LocalCluster gets SIGTERM, SIGHUP or SIGINT once a detect
  task is running: exit 128 + n, `interrupted`, no traceback, no leaked-semaphore warning, no
  temporary or chunk folder left, no process of the run alive.

Two busy processes (`yes`) share the cores meanwhile. `make test` runs 3 tries and the SIGTERM
study case; `make faults` (PIPELINE_FAULTS=all) 50 tries and all three study cases.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import psutil
import pytest

from tests.builders import demonstration_csv, ingested_with_short_chunks

ROOT = Path(__file__).resolve().parents[1]
FAULTS = os.environ.get("PIPELINE_FAULTS") == "all"
TRIES = 50 if FAULTS else 3
HANG_S = 60          # a try that takes longer than this after its signal has hung
STATE_S = 240        # the longest wait for the state a try signals in
STUDY_SIGNALS = ("SIGTERM", "SIGHUP", "SIGINT", "SIGINT group") if FAULTS else ("SIGTERM",)
# what a killed writer leaves: `.<name>.tmp-…`, `.staging-…`, `.old-…`, `.<stem>.detect-chunks.…`
TEMPORARY = re.compile(r"^\..+\.((tmp|staging|old)-|detect-chunks\.)")


@pytest.fixture
def busy() -> Iterator[None]:
    """Two processes that keep the machine's cores busy (the suite held on a quiet machine
    and failed beside two of these: issue 19, section 6); killed after the test."""
    hogs = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(2)]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def _env(marker: str, **extra: str) -> dict[str, str]:
    """The command's environment; `marker` is inherited by every process it starts, so a test
    finds them all (forked workers, Dask's nannies and workers) even once they are orphans."""
    return {**os.environ, "PYTHONPATH": str(ROOT), "CI": "1", "PYTHONUNBUFFERED": "1",
            "PIPELINE_SIGNAL_TEST": marker, **extra}


def _marked(marker: str) -> list[psutil.Process]:
    found = []
    for process in psutil.process_iter():
        with contextlib.suppress(psutil.Error):
            if process.environ().get("PIPELINE_SIGNAL_TEST") == marker \
                    and process.status() != psutil.STATUS_ZOMBIE:
                found.append(process)
    return found


def _wait_for(condition: Callable[[], bool], process: subprocess.Popen, what: str) -> None:
    """Poll until `condition()`, failing if the command ended first or STATE_S passed."""
    deadline = time.monotonic() + STATE_S
    while not condition():
        assert process.poll() is None, f"the command ended (exit {process.returncode}) before {what}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def _lines(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except FileNotFoundError:
        return []


def _stopped(process: subprocess.Popen, how: str, marker: str) -> int:
    """The exit code of `process` after `how` (a signal's name: to the process; with " group":
    to its process group, as a terminal's Ctrl-C); a hang fails the test (and kills what is left)."""
    name, _, group = how.partition(" ")
    if group:
        os.killpg(process.pid, getattr(signal, name))
    else:
        process.send_signal(getattr(signal, name))
    try:
        return process.wait(timeout=HANG_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{how}: the command hung (no exit {HANG_S} s after the signal)")
    finally:
        for left in _marked(marker):
            with contextlib.suppress(psutil.Error):
                left.kill()


def _no_process_left(marker: str) -> None:
    """Every process of the run ends with it (workers die within a few seconds of it)."""
    _gone, alive = psutil.wait_procs(_marked(marker), timeout=30)
    assert [p for p in alive if p.status() != psutil.STATUS_ZOMBIE] == [], "processes outlived the run"


def _temporaries(out: Path) -> list[str]:
    return sorted(str(p.relative_to(out)) for p in out.rglob(".*") if TEMPORARY.match(p.name))


# ------------------------------------------------------------------ Ctrl-C during detect (point 10)


@pytest.fixture(scope="module")
def ingested(rendered_canonical: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A one-recording session (12 s at 1280x720), ingested, and a study with 1 s chunks:
    twelve chunks, so a run signalled at its first chunk has most of its work ahead."""
    return ingested_with_short_chunks(rendered_canonical, tmp_path_factory.mktemp("signals"))


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# The moments a try signals at, in turn: the pool starting (the chunk folder is made just
# before it), a worker decoding its chunk (the main thread waits on the futures), a chunk's
# result in (the main thread went back to waiting after spilling it).
def _pool_starting(spills: list[Path], trace: Path, main_pid: int) -> bool:
    return bool(spills)


def _chunk_running(spills: list[Path], trace: Path, main_pid: int) -> bool:
    return any(line.split()[0] != str(main_pid) for line in _lines(trace) if " detect.frame " in line)


def _chunk_done(spills: list[Path], trace: Path, main_pid: int) -> bool:
    return any(any(folder.glob("*.npz")) for folder in spills)


MOMENTS = (_pool_starting, _chunk_running, _chunk_done)


def _interrupt_detect(ingested: dict[str, Path], out: Path, tmp_path: Path, attempt: int) -> None:
    """One try: `pipeline detect` started, SIGINT to its main process at the try's moment."""
    moment, folder = MOMENTS[attempt % len(MOMENTS)], out / "P02"
    marker, trace = uuid.uuid4().hex, tmp_path / f"trace-{attempt}"
    stderr_path = tmp_path / f"stderr-{attempt}"
    with stderr_path.open("w") as stderr:
        process = subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", "detect", str(ingested["session"]), "--out", str(out),
             "--study", str(ingested["study"]), "--workers", "2"],
            env=_env(marker, PIPELINE_FAULT_TRACE=str(trace)), stdout=subprocess.DEVNULL, stderr=stderr)
        try:
            _wait_for(lambda: moment(list(folder.glob(".canonical.detect-chunks.*")), trace, process.pid),
                      process, f"try {attempt}: {moment.__name__}")
            code = _stopped(process, "SIGINT", marker)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    printed = stderr_path.read_text()
    where = f"try {attempt} ({moment.__name__}): {printed[-2000:]}"
    assert code == 130, where
    assert "Traceback" not in printed and printed.strip().splitlines()[-1:] == ["interrupted"], where
    _no_process_left(marker)
    assert sorted(p.name for p in folder.iterdir()) == ["canonical.mcap"], where


@pytest.mark.main_thread  # signal handlers in this process
def test_ctrl_c_to_the_main_process_during_detect_never_hangs(ingested: dict[str, Path], busy: None,
                                                              tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(ingested["out"], out)
    before = _digest(out / "P02" / "canonical.mcap")
    for attempt in range(TRIES):
        _interrupt_detect(ingested, out, tmp_path, attempt)
    assert _digest(out / "P02" / "canonical.mcap") == before


# The hang itself, made certain: the signal lands while `concurrent.futures.wait()` holds the
# first of its futures' locks (CPython checks for signals between any two bytecodes, so an
# external signal hits that moment only now and then). A handler that raises leaves the lock
# held, and the pool's shutdown joins its manager thread, which waits for it in
# Future.cancel(), for ever.
LANDING = r"""
import contextlib, os, signal, sys, time
from concurrent.futures import _base
from pipeline.detect.chunks import ChunkSpec
from pipeline.detect.pool import run_chunks
from pipeline.io.processes import process_map

def landing(self):
    for future in self.futures:
        future._condition.acquire()
        if not landing.sent:
            landing.sent = True
            os.kill(os.getpid(), signal.SIGINT)   # its handler runs here, one lock held
landing.sent = False

def chunk(spec, progress):
    time.sleep(600)   # only the interrupt ends the run

def item(x):
    time.sleep(600)

_base._AcquireFutures.__enter__ = landing
try:
    if sys.argv[1] == "run_chunks":
        specs = [ChunkSpec(k, 10 * k, 10 * k + 10, k, k + 1) for k in range(4)]
        with contextlib.closing(run_chunks(chunk, specs, workers=2)) as results:
            list(results)
    else:
        process_map(item, range(4), workers=2)
except KeyboardInterrupt:
    print("interrupted", landing.sent)
    sys.exit(130)
"""


@pytest.mark.parametrize("pool", ["run_chunks", "process_map"])
def test_a_signal_while_wait_holds_a_futures_lock_does_not_hang(pool: str) -> None:
    marker = uuid.uuid4().hex
    process = subprocess.Popen([sys.executable, "-c", LANDING, pool], env=_env(marker),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        printed, _ = process.communicate(timeout=HANG_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{pool}: hung after a Ctrl-C inside wait()")
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert (process.returncode, printed) == (130, "interrupted True\n")
    _no_process_left(marker)


# ------------------------------------------------------------------ study run (point 9)


@pytest.fixture(scope="module")
def study_sessions(study, simulated_session: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One session: the canonical task on video (44 s at 640x360, 10 fps), the actual task a
    demonstration CSV (its truth)."""
    import pandas as pd

    root = tmp_path_factory.mktemp("signals-study") / "sessions"
    folder = root / "P01"
    folder.mkdir(parents=True)
    shutil.copy(simulated_session / "canonical.mp4", folder / "canonical.mp4")
    truth = pd.read_csv(simulated_session / "truth.csv")
    actual = truth.query("task == 'actual'").action_id
    (folder / "actual.csv").write_text(demonstration_csv(study, "actual", actual))
    (folder / "session.toml").write_text('participant = "P01"\n'
                                         '[recordings.canonical]\nvideo = "canonical.mp4"\n'
                                         '[recordings.actual]\ndemonstration = "actual.csv"\n')
    return root


@pytest.mark.parametrize("how", STUDY_SIGNALS)
def test_study_run_stops_cleanly_on_a_signal(study_sessions: Path, busy: None, tmp_path: Path,
                                             how: str) -> None:
    out, marker = tmp_path / "out", uuid.uuid4().hex
    stderr_path = tmp_path / "stderr"
    with stderr_path.open("w") as stderr:
        process = subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", "study", "run", str(study_sessions), "--out", str(out),
             "--workers", "2", "--trials", "5"],
            env=_env(marker), stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
        try:
            # a detect task is running on a worker: its chunk folder is there
            _wait_for(lambda: any((out / "P01").glob(".canonical.detect-chunks.*")), process,
                      "the detect task to start")
            code = _stopped(process, how, marker)
        finally:
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
    _no_process_left(marker)   # also Python's resource tracker, which would print the warning
    printed = stderr_path.read_text()
    assert code == 128 + getattr(signal, how.split()[0]), printed
    assert printed.strip().splitlines()[-1:] == ["interrupted"], printed
    assert "Traceback" not in printed and "leaked" not in printed, printed
    assert _temporaries(out) == []


def test_a_closing_worker_keeps_quiet_about_its_lost_connection_and_a_running_one_does_not() -> None:
    """What a worker logs when its scheduler connection closes under it, because the worker is
    closing (the cluster's close after a signal), printed ERROR tracebacks on runs that stopped
    cleanly: its heartbeat's failure, and tornado's report of its client's callbacks failing
    (a detect task's cancel of its chunks: `CommClosedError`, the CI failure of 2026-12-21; the
    client's periodic scheduler query: "ConnectionPool is closed"). Each is made here by Dask's
    and tornado's own code; all are dropped while the worker closes and printed while it runs
    (the scheduler lost), and a callback error of anything but the client always is."""
    import asyncio
    import logging
    from types import SimpleNamespace

    from distributed import Client
    from distributed.comm import CommClosedError
    from distributed.core import Status
    from tornado.ioloop import IOLoop, PeriodicCallback

    from pipeline.jobs.worker_setup import (
        CALLBACK_ERRORS,
        HEARTBEAT_FAILED,
        LostConnectionWhileClosing,
        dask_setup,
    )

    class ClosedConnections(Client):
        """A client that still runs, whose scheduler connection and connection pool are closed."""
        _Client__loop = None  # never connected: nothing for __del__ to close

        def __init__(self) -> None:
            self.status = "running"
            self.scheduler_comm = SimpleNamespace(send=self._closed)
            self.scheduler = SimpleNamespace(identity=self._pool_closed)

        def __repr__(self) -> str:
            return "<Client: closed connections>"

        @staticmethod
        def _closed(msg: object) -> None:
            raise CommClosedError("Comm <TCP (closed) Client->Scheduler> already closed.")

        @staticmethod
        async def _pool_closed(**_: object) -> None:
            queried.append(True)
            raise RuntimeError("ConnectionPool is closed")

    queried: list[bool] = []
    client = ClosedConnections()
    worker = SimpleNamespace(status=Status.running)
    loggers, seen = [logging.getLogger(n) for n in ("distributed.worker", CALLBACK_ERRORS)], []
    handler = logging.Handler()
    handler.emit = lambda record: seen.append(   # type: ignore[method-assign]
        (worker.status, record.name, record.exc_info[0].__name__ if record.exc_info else None))

    def callbacks_fail() -> None:
        """As Dask runs them: the send scheduled on the loop, the periodic query; and a callback
        that is not the client's."""
        async def run() -> None:
            loop = IOLoop.current()
            loop.add_callback(client._send_to_scheduler_safe, {"op": "cancel-keys", "keys": []})
            loop.add_callback(lambda: 1 / 0)
            query = PeriodicCallback(client._update_scheduler_info, 1)
            queried.clear()
            query.start()
            while not queried:   # the query ran, and failed (logged in the same step), after
                await asyncio.sleep(0.001)   # the two callbacks queued before it
            query.stop()
        asyncio.run(run())

    ctrl_c = signal.getsignal(signal.SIGINT)
    dask_setup(worker)   # what the preload runs in each worker process
    log_filter = next(f for f in loggers[0].filters if isinstance(f, LostConnectionWhileClosing))
    for logger in loggers:
        logger.addHandler(handler)
    try:
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
        for status in (Status.running, Status.closing, Status.closing_gracefully, Status.closed):
            worker.status = status
            loggers[0].error(HEARTBEAT_FAILED + ".")
            loggers[0].error("another error")
            callbacks_fail()
    finally:
        for logger in loggers:
            logger.removeHandler(handler)
            logger.removeFilter(log_filter)
        signal.signal(signal.SIGINT, ctrl_c)
    worker_log, callback = "distributed.worker", CALLBACK_ERRORS
    running = [row for row in seen if row[0] == Status.running]
    assert sorted(running, key=str) == sorted([
        (Status.running, worker_log, None), (Status.running, worker_log, None),
        (Status.running, callback, "CommClosedError"), (Status.running, callback, "RuntimeError"),
        (Status.running, callback, "ZeroDivisionError")], key=str), running
    for status in (Status.closing, Status.closing_gracefully, Status.closed):
        assert [row for row in seen if row[0] == status] == [
            (status, worker_log, None), (status, callback, "ZeroDivisionError")], seen


# ------------------------------------------------------------------ outside the worker pools


def _ingest_stopped(session: Path, out: Path, how: str, tmp_path: Path, *, after_frames: int) -> int:
    """`pipeline ingest SESSION` stopped by `how` once it wrote `after_frames` frames to its
    MCAP; checks that it stopped as Ctrl-C stops it (exit code, `interrupted`, no process and
    nothing partial left) and returns how many frames it had written."""
    marker, trace, stderr_path = uuid.uuid4().hex, tmp_path / "trace", tmp_path / "err"
    with stderr_path.open("w") as stderr:
        process = subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", "ingest", str(session), "--out", str(out)],
            env=_env(marker, PIPELINE_FAULT_TRACE=str(trace)), stdout=subprocess.DEVNULL, stderr=stderr,
            start_new_session=True)
        try:
            _wait_for(lambda: sum(" ingest.frame " in line for line in _lines(trace)) >= after_frames,
                      process, f"ingest to write {after_frames} frame(s)")
            code = _stopped(process, how, marker)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    printed = stderr_path.read_text()
    assert code == 128 + getattr(signal, how.split()[0]), printed
    assert "Traceback" not in printed and printed.strip().splitlines()[-1:] == ["interrupted"], printed
    _no_process_left(marker)
    assert _temporaries(out) == [] and not (out / "P02" / "canonical.mcap").exists()
    return sum(" ingest.frame " in line for line in _lines(trace))


@pytest.mark.parametrize("how", ("SIGTERM", "SIGHUP") if FAULTS else ("SIGHUP",))
def test_a_termination_outside_the_pools_stops_like_ctrl_c(ingested: dict[str, Path], busy: None,
                                                           tmp_path: Path, how: str) -> None:
    """SIGTERM / SIGHUP while ingest writes its MCAP (no worker pool: the command's own
    process): not the end on the spot, but Ctrl-C's clean-up, exit code and message."""
    _ingest_stopped(ingested["session"], tmp_path / "out", how, tmp_path, after_frames=1)


@pytest.fixture(scope="module")
def bframe_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A session whose one video has B-frames (ingest transcodes it): 900 frames, 30 s, written
    once for the tests below, before their busy cores (writing it takes longer than its ingest)."""
    from tests.video_fixtures import write_video

    session = tmp_path_factory.mktemp("bframes")
    write_video(session / "canonical.mp4", frames=900, bframes=2, width=640, height=360)
    (session / "session.toml").write_text(
        'participant = "P02"\n[recordings.canonical]\nvideo = "canonical.mp4"\n')
    return session


@pytest.mark.parametrize("how", ("SIGINT group", "SIGTERM"))
def test_a_signal_during_a_transcode_stops_it_and_its_decoder_thread(bframe_session: Path, busy: None,
                                                                    tmp_path: Path, how: str) -> None:
    """A source with B-frames is transcoded, its decoder a few frames ahead in a thread of its
    own (pipeline/io/read_ahead.py): Ctrl-C or SIGTERM while the frames are written still ends
    the command with Ctrl-C's clean-up, exit code and message, and leaves nothing partial."""
    written = _ingest_stopped(bframe_session, tmp_path / "out", how, tmp_path, after_frames=10)
    assert written < 900, "the transcode ended before its signal: nothing was tested"


def test_an_interrupted_study_run_sweeps_only_what_dead_processes_of_this_host_left(tmp_path: Path) -> None:
    """What `study run` removes after closing its cluster on a signal (sweep_interrupted)."""
    from pipeline.io.atomic import HOST
    from pipeline.jobs.plan import SessionPlan
    from pipeline.jobs.study import sweep_interrupted
    from pipeline.model.session import Session

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out, live = tmp_path / "out", os.getpid()
    folder = out / "P01"
    folder.mkdir(parents=True)
    spill_host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname()) or "host"   # detect/spill.py
    stale = [folder / f".canonical.mcap.tmp-{HOST}-{dead.pid}-ab12cd.mcap",
             folder / f".canonical.detect-chunks.{dead.pid}@{spill_host}.x1y2",
             out / f".study.staging-{HOST}-{dead.pid}-zz99"]
    kept = [folder / f".canonical.mcap.tmp-{HOST}-{live}-ab12cd.mcap",          # a live process's
            folder / f".canonical.detect-chunks.{live}@{spill_host}.x1y2",
            folder / f".canonical.mcap.tmp-otherhost-{dead.pid}-ab12cd.mcap",   # another host's
            folder / ".notes.tmp-mine", folder / "canonical.mcap"]              # not ours
    for path in stale + kept:
        if ".detect-chunks." in path.name or ".staging-" in path.name:
            path.mkdir()
        else:
            path.write_text("x")
    session = Session(participant="P01", manifest=tmp_path / "P01" / "session.toml", recordings={})
    removed = sweep_interrupted(out, [SessionPlan("P01", tmp_path / "P01" / "session.toml", session)])
    assert sorted(removed) == sorted(stale)
    assert [p for p in stale if os.path.lexists(p)] == [] and all(p.exists() for p in kept)


@pytest.mark.main_thread  # signal handlers in this process
def test_a_signal_while_the_spill_folder_is_made_leaves_no_folder(ingested: dict[str, Path], tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """The moment the loop above catches only under load (`_pool_starting`): Ctrl-C right after the
    chunk folder exists, before the stage holds it. It still acts (KeyboardInterrupt), and the
    folder goes with it."""
    import tempfile
    import types

    from pipeline.detect import detect_recording
    from pipeline.detect import spill as spill_module
    from pipeline.model.study import load_study

    def mkdtemp(**kwargs: object) -> str:
        made = tempfile.mkdtemp(**kwargs)  # type: ignore[arg-type]
        signal.raise_signal(signal.SIGINT)  # lands here, as a user's Ctrl-C can
        return made

    monkeypatch.setattr(spill_module, "tempfile", types.SimpleNamespace(mkdtemp=mkdtemp))
    spill_dir = tmp_path / "spill"
    spill_dir.mkdir()
    with pytest.raises(KeyboardInterrupt):
        detect_recording(ingested["out"] / "P02" / "canonical.mcap", load_study(ingested["study"]),
                         task="canonical", participant="P02", workers=1, spill_dir=spill_dir)
    assert list(spill_dir.iterdir()) == []


def test_a_clients_closed_stream_keeps_quiet_once_a_cluster_was_opened(tmp_path: Path) -> None:
    """`make faults` failed once in 12 runs of `study run` on SIGINT: the command's own Dask
    client logged "Batched Comm Closed" (INFO, with a traceback) as its connection closed,
    after the cluster's close had undone `silence_logs`. Made here by Dask's own BatchedSend
    on a closed connection: printed before any cluster is opened; not after (`open_cluster`
    installs the filter, even for a call it refuses), while its WARNING records still print."""
    import asyncio
    import logging

    from distributed.batched import BatchedSend
    from distributed.comm import CommClosedError

    from pipeline.jobs.cluster import ClosedCommInfo, open_cluster
    from pipeline.jobs.outcome import Options
    from pipeline.model.errors import InputError

    class ClosedComm:
        def closed(self) -> bool:
            return False

        async def write(self, *_: object, **__: object) -> int:
            raise CommClosedError()

        def abort(self) -> None:
            pass

    async def send_on_a_closed_connection() -> None:
        stream = BatchedSend(interval="1ms")
        stream.start(ClosedComm())
        stream.send({"op": "close-client"})
        await stream.stopped.wait()   # its write failed and it gave up (logged, or not)

    logger, seen = logging.getLogger("distributed.batched"), []
    handler = logging.Handler(logging.DEBUG)
    handler.emit = lambda record: seen.append((record.levelname, str(record.msg)))  # type: ignore[method-assign]
    before, level = list(logger.filters), logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)   # what the cluster's close restores
    try:
        for f in [f for f in logger.filters if isinstance(f, ClosedCommInfo)]:
            logger.removeFilter(f)
        asyncio.run(send_on_a_closed_connection())
        printed_before = list(seen)
        seen.clear()
        with pytest.raises(InputError), open_cluster(Options(tmp_path / "out", workers=0)):
            pass
        asyncio.run(send_on_a_closed_connection())
        logger.warning("Batched Comm Closed, as a warning")
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        for f in list(logger.filters):
            logger.removeFilter(f)
        for f in before:
            logger.addFilter(f)
    assert printed_before == [("INFO", "Batched Comm Closed %r")], printed_before
    assert seen == [("WARNING", "Batched Comm Closed, as a warning")], seen
