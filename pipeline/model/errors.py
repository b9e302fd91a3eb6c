"""The one exception type for bad user input.

The CLI turns it into a single line and exit code 2; anything else is a bug
and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input: which file, where in it, and what was expected."""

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
        return ": ".join([*parts, self.message])
