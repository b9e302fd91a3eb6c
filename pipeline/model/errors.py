"""The exception types for bad user input and for unusable output paths.

The CLI turns either into a single line and exit code 2; anything else is a bug
and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class _OneLineError(Exception):
    """A user-facing error: which file, where in it, and what is wrong or expected."""

    def __init__(self, file: str | Path | None, where: str | None, message: str) -> None:
        self.file = str(file) if file is not None else None
        self.where = where
        self.message = message
        super().__init__(self.__str__())

    def __reduce__(self) -> tuple[type, tuple[str | None, str | None, str]]:
        """Picklable (a worker process or a Dask task can raise it)."""
        return (type(self), (self.file, self.where, self.message))

    def __str__(self) -> str:
        parts = [p for p in (self.file, self.where) if p]
        return ": ".join([*parts, self.message]).translate(_ONE_LINE)


class InputError(_OneLineError):
    """Bad input: which file, where in it, and what was expected."""


class OutputError(_OneLineError):
    """An output path the pipeline cannot or may not write: unwritable, disk full, not a folder,
    or a folder it would have to replace but did not make. One line and exit 2, like InputError;
    a separate type (not an InputError) so that a stage's per-recording handling of bad input
    never swallows it."""


# A value quoted in a message may hold a newline (a CSV cell, a TOML string): the error
# stays one line, with control characters written as escapes.
_ONE_LINE = {c: repr(chr(c))[1:-1] for c in (*range(0x20), 0x7F) if c != 0x09}
