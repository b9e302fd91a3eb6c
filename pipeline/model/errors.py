"""The exception types for bad user input and for unusable output paths.

The CLI turns either into a single line and exit code 2; anything else is a bug
and keeps its traceback.
"""

from __future__ import annotations

import re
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
        # escaped first, so that what is clipped is what would be printed; a path is kept whole
        quoted = [clip_values(p.translate(_ONE_LINE)) for p in (self.where, self.message) if p]
        return ": ".join([*([self.file] if self.file else []), *quoted]).translate(_ONE_LINE)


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

# A value quoted in a message may be huge (a 10 MB TOML string, a 400-digit rating): the line
# quotes its first QUOTE_LIMIT characters and says how long it was. The FILE part is kept whole.
QUOTE_LIMIT = 200
# a quoted value, or any unbroken run, over QUOTE_LIMIT characters (one pass: a clipped value
# is not clipped again); a command in backticks (`pipeline ingest SESSION --out OUT`) is the
# pipeline's own advice, kept whole so that it can be run as printed
_N = f"{{{QUOTE_LIMIT + 1},}}"
_LONG = re.compile(f"`[^`]*`|'[^']{_N}'|\"[^\"]{_N}\"|\\S{_N}")
# What is left once every value is clipped is the pipeline's own words (a list of a study's
# actions at most a few hundred characters); a value made of many short parts (a list of a
# million keys) is cut in the middle instead.
_LINE_LIMIT = 1000


def clip(value: str, limit: int = QUOTE_LIMIT) -> str:
    """`value`, or its first `limit` characters and `…(N characters)`."""
    return value if len(value) <= limit else f"{value[:limit]}…({len(value)} characters)"


def clip_values(text: str) -> str:
    """`text` with every quoted value and every unbroken run over QUOTE_LIMIT characters clipped."""
    if len(text) <= QUOTE_LIMIT:
        return text
    text = _LONG.sub(lambda m: _clip_match(m[0]), text)
    if len(text) > _LINE_LIMIT:
        head, tail = text[:2 * QUOTE_LIMIT], text[-QUOTE_LIMIT:]
        text = f"{head}…({len(text) - len(head) - len(tail)} characters)…{tail}"
    return text


def _clip_match(found: str) -> str:
    if found[0] == "`":
        return found
    if found[0] in "'\"" and found[-1] == found[0] and len(found) > 1:
        return found[0] + clip(found[1:-1]) + found[0]
    return clip(found)
