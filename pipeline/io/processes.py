"""Worker processes (and programs started) that never outlive the command; an ordered map.

Every process the pipeline forks asks the kernel for SIGKILL when its parent goes (Linux
`PR_SET_PDEATHSIG`; elsewhere a thread watches the parent pid), so a `kill -9` of the
command leaves no orphan; and ignores SIGINT (a terminal's Ctrl-C reaches the whole process
group: the parent decides).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ALL_COMPLETED, FIRST_EXCEPTION, ProcessPoolExecutor, wait
from typing import Any, TypeVar

PR_SET_PDEATHSIG = 1
POLL_S = 0.05   # how often a pool's wait looks at the signal flag

T = TypeVar("T")
R = TypeVar("R")


def die_with(parent: int) -> None:
    """This process gets SIGKILL when `parent` exits (or exits now if it already has)."""
    armed = False
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        armed = libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)
    if not armed:
        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(0.2)
            os._exit(1)
        threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def die_with_parent_preexec(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A `subprocess.Popen` preexec_fn: Linux sends the child `sig` when this process dies
    (None elsewhere). For programs the pipeline starts (the Rerun server, a browser)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here, before the fork
    except (OSError, AttributeError):
        return None

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)

    return preexec


HELD_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))
TERMINATING_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))

SignalHandler = Callable[[int, Any], object]


@contextlib.contextmanager
def handlers_set(numbers: Iterable[int], handler: SignalHandler) -> Iterator[None]:
    """`handler` for each signal of `numbers` inside the block; the previous ones restored
    after. Main thread only (Python's rule for signal.signal)."""
    previous = {number: signal.signal(number, handler) for number in numbers}
    try:
        yield
    finally:
        for number, old in previous.items():
            signal.signal(number, old)


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Ctrl-C, SIGTERM and SIGHUP received inside the block are acted on when it ends.

    Around a pool's first submission, which forks its workers and starts its manager thread:
    interrupted inside that, the pool can be neither used nor shut down ("cannot join thread
    before it is started"), and the command ended with a traceback instead of its exit code.
    The handlers are swapped, not the signal mask: a mask is per thread, and the kernel hands
    a process's signal to any thread not blocking it (a progress display's, say). Main thread
    only (elsewhere nothing is held)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    try:
        with handlers_set(HELD_SIGNALS, lambda n, _frame: caught.append(n)):
            yield
    finally:
        for number in dict.fromkeys(caught):
            signal.raise_signal(number)   # now handled as it would have been


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, SIGTERM or SIGHUP, acted on where the command chose to (`signals_deferred`):
    like Ctrl-C's KeyboardInterrupt, the command prints `interrupted` and exits 128 + signum."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class SignalFlag:
    """The signals `signals_deferred` received; `check()` raises the first as `Interrupted`."""

    def __init__(self) -> None:
        self.received: list[int] = []
        self.acted = False

    def __call__(self, signum: int, _frame: Any) -> None:   # the handler: no lock, no raise
        self.received.append(signum)

    def check(self) -> None:
        if self.received and not self.acted:
            self.acted = True
            raise Interrupted(self.received[0])


@contextlib.contextmanager
def signals_deferred() -> Iterator[SignalFlag]:
    """Ctrl-C, SIGTERM and SIGHUP inside the block only set a flag, which the block's loop
    checks (`flag.check()` raises `Interrupted`) at points of its choosing.

    A handler that raises does so wherever the main thread is: inside `concurrent.futures.wait()`
    it can leave a future's lock held, and the pool's shutdown then waited on it for ever (1 in
    12 Ctrl-Cs during detect); inside a Dask cluster's start or close, half of it was left.
    A signal the block never acted on is raised as `Interrupted` when it ends (or handed to the
    previous handler if that is one of ours, or dropped if it was ignored). Main thread only
    (elsewhere the flag is never set)."""
    flag = SignalFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = {number: signal.getsignal(number) for number in HELD_SIGNALS}
    try:
        with handlers_set(HELD_SIGNALS, flag):
            yield flag
    finally:
        if flag.received and not flag.acted:
            number = flag.received[0]
            before = previous[number]
            if callable(before) and before is not signal.default_int_handler:
                signal.raise_signal(number)   # an enclosing block's or the caller's handler decides
            elif before != signal.SIG_IGN:
                flag.acted = True
                raise Interrupted(number)


@contextlib.contextmanager
def terminations_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP inside the block raise `Interrupted`, as Ctrl-C raises
    KeyboardInterrupt: the command's clean-up runs and it exits 143 / 129 with `interrupted`,
    instead of ending on the spot wherever it was. Main thread only (elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, _frame: Any) -> None:
        raise Interrupted(signum)

    with handlers_set(TERMINATING_SIGNALS, interrupt):
        yield


REDELIVER_S = 0.05   # by then the main thread is out of the finalizer that swallowed a signal


def _signal_of(exc: BaseException) -> int | None:
    """The signal a swallowed exception stood for: Ctrl-C's KeyboardInterrupt, or the
    SystemExit(128 + n) of a termination handler (pipeline/detect/pool.py)."""
    if isinstance(exc, Interrupted):
        return exc.signum
    if isinstance(exc, KeyboardInterrupt):
        return signal.SIGINT
    if isinstance(exc, SystemExit) and isinstance(exc.code, int) and exc.code - 128 in HELD_SIGNALS:
        return exc.code - 128
    return None


@contextlib.contextmanager
def interrupts_kept() -> Iterator[None]:
    """A Ctrl-C (or SIGTERM, SIGHUP) that a finalizer swallowed is delivered again.

    Raised inside `__del__` or a weakref callback, a KeyboardInterrupt cannot leave it: Python
    prints "Exception ignored in ..." and goes on, and the command ran to its end and exited 0.
    Here it is not printed; the signal is sent to the main thread again REDELIVER_S later (a
    timer thread), or raised when the block ends, whichever comes first. Main thread only
    (elsewhere nothing changes; without `pthread_kill`, only the block's end delivers)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = sys.unraisablehook
    main_thread = threading.get_ident()
    lock = threading.Lock()
    undelivered: list[int] = []   # swallowed, not delivered again yet

    def deliver() -> None:
        with lock:
            if not undelivered:
                return
            number = undelivered.pop(0)
        signal.pthread_kill(main_thread, number)   # a real signal: it also ends a blocking call

    def hook(unraisable: Any) -> None:
        number = _signal_of(unraisable.exc_value)
        if number is None:
            previous(unraisable)
            return
        with lock:
            undelivered.append(number)
        if hasattr(signal, "pthread_kill"):
            timer = threading.Timer(REDELIVER_S, deliver)
            timer.daemon = True
            timer.start()

    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous
        with lock:
            left, undelivered[:] = list(undelivered), []
        if left:
            signal.raise_signal(left[0])


def init_worker(parent: int) -> None:
    """What every worker process does first: die with `parent`, leave Ctrl-C to it, and drop
    the parent's SIGTERM/SIGHUP handlers (inherited by fork, as are `signals_held`'s)."""
    die_with(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_DFL)


@contextlib.contextmanager
def frozen_for_fork() -> Iterator[None]:
    """Forks made inside see every object this process holds frozen (`gc.freeze`: Python's
    advice for fork without exec): their full collections then skip the parent's modules and
    tables (a tenth of drawing the figures, measured with `gc.callbacks`) and leave those pages
    shared. The objects return to this process's collections afterwards."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def kill_workers(pool: ProcessPoolExecutor) -> None:
    """Kill the pool's workers now (Python 3.14 has pool.kill_workers(); 3.11 does not)."""
    killer = getattr(pool, "kill_workers", None)
    if killer is not None:
        killer()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(OSError, ValueError, AttributeError):
            process.kill()


def machine_workers() -> int:
    """One worker process per core this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def can_fork_workers() -> bool:
    """False inside a daemonic process (a Dask or multiprocessing worker): it cannot have
    children, so work runs in the process itself."""
    return not mp.current_process().daemon and "fork" in mp.get_all_start_methods()


def process_map(function: Callable[[T], R], items: Iterable[T], *, workers: int,
                meanwhile: Callable[[], object] | None = None) -> list[R]:
    """`[function(item) for item in items]`, in order, over up to `workers` forked processes.

    `function` and the items must pickle; results are the same whatever `workers` is (the
    function must not depend on which process runs it). One worker, one item, or a process that
    cannot fork: no process is started.
    `meanwhile` (e.g. importing what the caller needs next) runs once in this process: after
    every worker has been forked, while they compute; without workers, before the items.
    """
    items = list(items)
    workers = min(workers, len(items))
    if workers <= 1 or not can_fork_workers():
        if meanwhile is not None:
            meanwhile()
        return [function(item) for item in items]
    # As in the detect pool: a signal only sets a flag, looked at between waits, so none is
    # raised inside the pool's start, a future's lock or the shutdown.
    with signals_deferred() as stop:
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=init_worker,
                                   initargs=(os.getpid(),))
        try:
            # A fork pool starts all its workers at the first submission, so nothing `meanwhile`
            # imports or holds is forked into them half-done.
            with frozen_for_fork():
                futures = [pool.submit(function, item) for item in items]
            stop.check()
            if meanwhile is not None:
                meanwhile()
            when = FIRST_EXCEPTION
            while True:
                done, not_done = wait(futures, timeout=POLL_S, return_when=when)
                stop.check()
                if not not_done:
                    break
                if when == FIRST_EXCEPTION and any(f.exception() is not None for f in done):
                    when = ALL_COMPLETED   # on an error, the items not started are dropped, not run
                    for future in not_done:
                        future.cancel()
            failed = [f for f in futures if not f.cancelled() and f.exception() is not None]
            if failed:   # the first failed item's error, in item order
                raise failed[0].exception()  # type: ignore[misc]
            results = [future.result() for future in futures]
        except BaseException:   # a signal or an error: the items running are not waited for
            kill_workers(pool)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return results


# items a forked child sends at once: a pipe holds one batch while the child makes the next
CHILD_BATCH = 32


def made_in_child(produce: Callable[[], Iterable[T]], *, batch: int = CHILD_BATCH) -> Iterator[T]:
    """The items of `produce()`, made in a forked child process while this one uses them: a
    two-stage pipeline on two cores (e.g. a recording's messages encoded there, written here).

    The child runs at most a batch ahead (a pipe's send waits for the receiver), so memory
    stays at about two batches. Items must pickle. The child's error is raised here, with its
    traceback as a note; a child that dies without a word is a RuntimeError. Closing the
    iterator early, an error here or a signal ends the child (it also dies with this process,
    as every worker does). A process that cannot fork makes the items itself."""
    if not can_fork_workers():
        yield from produce()
        return
    context = mp.get_context("fork")
    receiver, sender = context.Pipe(duplex=False)
    child = context.Process(target=_produce_into, args=(produce, sender, os.getpid(), batch),
                            daemon=True, name="made-in-child")
    with signals_held(), frozen_for_fork():   # started whole, or not at all
        child.start()
    sender.close()
    try:
        while True:
            try:
                kind, value = receiver.recv()
            except EOFError:
                child.join(5)
                raise RuntimeError("the process making the items ended without them (exit code "
                                   f"{child.exitcode})") from None
            if kind == "items":
                yield from value
            elif kind == "error":
                error, where = value
                error.add_note(where)
                raise error
            else:
                return
    finally:
        if child.is_alive():
            child.kill()
        child.join()
        receiver.close()


def _produce_into(produce: Callable[[], Iterable[T]], sender: Any, parent: int, batch: int) -> None:
    init_worker(parent)
    try:
        items: list[T] = []
        for item in produce():
            items.append(item)
            if len(items) >= batch:
                sender.send(("items", items))
                items = []
        sender.send(("items", items))
        sender.send(("end", None))
    except BaseException as exc:  # any error goes to the parent, which raises it
        # the traceback as text beside the error, noted by the parent: whether a pickled
        # exception keeps its notes depends on what else is loaded (tblib, with Dask)
        where = "in the child process:\n" + traceback.format_exc().rstrip()
        try:  # a send pickles whole before it writes: a failed one sends nothing
            sender.send(("error", (exc, where)))
        # what pickle raises for an object it cannot pickle (a lock, a local class): its text
        except (pickle.PicklingError, TypeError, AttributeError):
            sender.send(("error", (RuntimeError(f"{type(exc).__name__}: {exc}"), where)))
    finally:
        sender.close()
