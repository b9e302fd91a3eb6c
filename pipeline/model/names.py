"""Names that become part of a path: task keys (`OUT/<P>/<task>.mcap`) and participant ids
(`OUT/<P>/`). One rule, always matched in full (`re.fullmatch`: with `re.match` or
`re.search` and `$`, "P01\\n" would pass, since `$` also matches before a final newline).

The JSON schemas carry the same rule as `^[A-Za-z0-9][A-Za-z0-9_-]{0,63}(?!\\n)$`: the
look-ahead makes Python's `$` behave like ECMA-262's; `tests/test_input_validation.py`
checks that the two agree.
"""

from __future__ import annotations

import re
from pathlib import Path

from pipeline.model.errors import InputError

NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
NAME_RULE = ("letters, digits, '_' or '-', starting with a letter or digit, at most 64 characters "
             "(it becomes part of a file name)")


def is_name(value: object) -> bool:
    return isinstance(value, str) and NAME.fullmatch(value) is not None


def check_name(value: object, *, file: str | Path | None, where: str, what: str) -> str:
    """`value` if it is a valid name, else InputError: '<what> '<value>': expected ...'."""
    if not is_name(value):
        raise InputError(file, where, f"{what} {value!r}: expected {NAME_RULE}")
    assert isinstance(value, str)
    return value


# Names the output tree keeps for the pipeline's own folders beside OUT/<participant>/:
# OUT/study/ (io.layout.STUDY_DIR) holds `study run`'s tables, and its swap would replace a
# participant of that name. Dot-names (OUT/.scratch, the record, temporaries) are no names.
# Compared ignoring case: on a case-insensitive file system (macOS) "Study" is OUT/study/.
RESERVED_PARTICIPANTS = ("study",)
RESERVED_RULE = ("a name other than " + " or ".join(repr(r) for r in RESERVED_PARTICIPANTS)
                 + " in any case (OUT/study/ holds the study tables of `study run`, and its swap would "
                 "replace that participant's folder)")


def is_reserved(value: str) -> bool:
    return value.lower() in RESERVED_PARTICIPANTS


def check_participant(value: object, *, file: str | Path | None, where: str) -> str:
    """`value` if it can name OUT/<participant>/, else InputError naming what is expected."""
    name = check_name(value, file=file, where=where, what="participant id")
    if is_reserved(name):
        raise InputError(file, where, f"participant id {name!r}: expected {RESERVED_RULE}")
    return name
