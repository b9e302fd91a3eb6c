"""Opening inputs: only regular files are read.

A FIFO blocks the reader until someone writes to it (forever, for a path left by
another user), a device such as /dev/zero never ends, and a socket cannot be
opened at all. Every input a command reads (session.toml, study.toml, the
questionnaire, demonstration CSVs, corrections.toml, videos, images) goes
through here, so that each of these is one `InputError` at once instead.
"""

from __future__ import annotations

import io
import os
import stat
from pathlib import Path
from typing import BinaryIO

from pipeline.model.errors import InputError

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISDIR, "a folder"))


def kind_of(mode: int) -> str | None:
    """None for a regular file, else what it is ("a FIFO", "a character device", ...)."""
    if stat.S_ISREG(mode):
        return None
    return next((name for test, name in _KINDS if test(mode)), "not a file")


def not_regular(path: str | Path, *, folder_ok: bool = False) -> str | None:
    """Why `path` (followed through symlinks) cannot be read as an input, or None when it can
    (or does not exist: that is the caller's "file not found")."""
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError:
        return None  # the open that follows names the error (permission, loop)
    if folder_ok and stat.S_ISDIR(mode):
        return None
    kind = kind_of(mode)
    return None if kind is None else f"not a regular file ({kind})"


def require_regular(path: str | Path, *, where: str | None = None, folder_ok: bool = False) -> None:
    """An InputError naming `path` unless it is a regular file (or, with `folder_ok`, a folder).

    For readers that open by name (FFmpeg, OpenCV): checked just before they open it."""
    problem = not_regular(path, folder_ok=folder_ok)
    if problem is not None:
        raise InputError(path, where, problem)


def open_regular(path: str | Path, *, where: str | None = None) -> BinaryIO:
    """Open `path` for reading in binary; InputError if it is not a regular file.

    O_NONBLOCK makes opening a FIFO return at once (a regular file ignores the flag), and the
    check is repeated on the opened descriptor, so nothing swapped in after the first check
    can block. OSError (missing, permission) is left to the caller's message."""
    require_regular(path, where=where)  # a device is not even opened (a tape rewinds on open)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        require_regular(path, where=where)  # swapped for a socket since (ENXIO): say so
        raise
    try:
        kind = kind_of(os.fstat(fd).st_mode)
        if kind is not None:
            raise InputError(path, where, f"not a regular file ({kind})")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def open_regular_text(path: str | Path, *, encoding: str = "utf-8", newline: str | None = None,
                      where: str | None = None) -> io.TextIOWrapper:
    """`open_regular` as text (for csv: newline="")."""
    return io.TextIOWrapper(open_regular(path, where=where), encoding=encoding, newline=newline)


def read_regular(path: str | Path, *, where: str | None = None) -> bytes:
    with open_regular(path, where=where) as handle:
        return handle.read()
