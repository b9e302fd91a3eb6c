"""What C libraries print to stdio's `stderr` while they run for us, minus the lines known to
mean nothing to a user.

pupil-apriltags' detector prints "WRN: Matrix is singular." to the terminal whenever the
homography of a candidate quad cannot be solved (`homography_compute2` in apriltag's
common/homography.c; the candidate then decodes as no tag). `make run` showed four such lines among
its progress, with nothing saying which command, file or frame they were about, and nothing for a
user to do. Only C's stdio stream is swapped (the `stderr` FILE* of libc, pointed at an in-memory
stream, `open_memstream`, for the duration): Python's own writes to file descriptor 2 and the
terminal's display are untouched. Anything else captured is written to `sys.stderr` when the
capture ends. Where libc has no such symbol, nothing is captured and the lines print as before.
"""

from __future__ import annotations

import contextlib
import ctypes
import sys
import threading
from collections.abc import Iterator

# Lines a C library prints that say nothing a user can act on (the whole line, without "\n").
HARMLESS = frozenset({"WRN: Matrix is singular."})


def _libc_stderr() -> tuple[ctypes.CDLL, ctypes.c_void_p] | None:
    """libc and its `stderr` variable (glibc, musl: `stderr`; macOS: `__stderrp`), or None."""
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return None
    for name in ("stderr", "__stderrp"):
        try:
            variable = ctypes.c_void_p.in_dll(libc, name)
        except ValueError:
            continue
        if not hasattr(libc, "open_memstream"):
            return None
        libc.open_memstream.restype = ctypes.c_void_p
        libc.open_memstream.argtypes = [ctypes.POINTER(ctypes.c_char_p), ctypes.POINTER(ctypes.c_size_t)]
        for function in (libc.fclose, libc.fflush, libc.free):
            function.argtypes = [ctypes.c_void_p]
        return libc, variable
    return None


class _Stream:
    """An `open_memstream` FILE* and the buffer and size it writes back on fflush/fclose."""

    def __init__(self, libc: ctypes.CDLL) -> None:
        self.buffer, self.size, self.read = ctypes.c_char_p(), ctypes.c_size_t(), 0
        self.file = libc.open_memstream(ctypes.byref(self.buffer), ctypes.byref(self.size))

    def unread(self, libc: ctypes.CDLL, *, close: bool) -> bytes:
        """What was written since the last call (fflush or fclose updates buffer and size)."""
        (libc.fclose if close else libc.fflush)(self.file)
        text = ctypes.string_at(self.buffer, self.size.value)[self.read:]
        self.read = self.size.value
        if close:
            libc.free(self.buffer)
        return text


class _Capture:
    """One memory stream in place of C's `stderr` while any thread is inside `c_warnings_dropped`
    (the detector releases the GIL: two threads may be in it at once).

    A stream swapped out stays open until the next one is: a C thread of another library that
    read the `stderr` pointer just before the swap back may still be writing to it."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.inside = 0
        self.found = _libc_stderr()
        self.saved: int | None = None
        self.current: _Stream | None = None
        self.retired: _Stream | None = None

    def enter(self) -> None:
        with self.lock:
            self.inside += 1
            if self.inside > 1 or self.found is None:
                return
            libc, variable = self.found
            stream = _Stream(libc)
            if stream.file:
                self.saved, self.current, variable.value = variable.value, stream, stream.file

    def exit(self) -> bytes:
        """What was captured, once the last thread leaves (b"" before)."""
        with self.lock:
            self.inside -= 1
            if self.inside or self.current is None or self.found is None:
                return b""
            libc, variable = self.found
            variable.value = self.saved
            late = self.retired.unread(libc, close=True) if self.retired is not None else b""
            self.retired, self.current = self.current, None
            return late + self.retired.unread(libc, close=False)


_CAPTURE = _Capture()


def kept_lines(text: str) -> str:
    """`text` without the HARMLESS lines."""
    return "".join(line for line in text.splitlines(keepends=True)
                   if line.rstrip("\r\n") not in HARMLESS)


@contextlib.contextmanager
def c_warnings_dropped() -> Iterator[None]:
    """Within: C's `stderr` goes to memory; at the end, all but the HARMLESS lines of it go to
    `sys.stderr`."""
    _CAPTURE.enter()
    try:
        yield
    finally:
        captured = _CAPTURE.exit()
        if captured:
            kept = kept_lines(captured.decode("utf-8", errors="replace"))
            if kept:
                sys.stderr.write(kept)
                sys.stderr.flush()
