"""Parsing the pipeline's TOML files (study.toml, session.toml, corrections.toml) with a depth limit.

tomllib parses arrays and inline tables by recursion, so `a = [[[[…]]]]` a few hundred levels
deep raises RecursionError; dotted keys (`a.a.a.….b = 1`) parse at any depth, and then every
walk over the document (the finite-number check, JSON Schema) recurses instead. No file of
the pipeline nests anywhere near MAX_DEPTH levels, so deeper is refused as bad input.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pipeline.model.errors import InputError

MAX_DEPTH = 32


def loads_toml(text: str, file: str | Path) -> dict[str, Any]:
    """`tomllib.loads(text)`; InputError naming `file` for invalid TOML or a document nested
    deeper than MAX_DEPTH tables and arrays."""
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(file, None, f"not valid TOML: {exc}") from None
    except RecursionError:
        raise InputError(file, None, f"arrays or inline tables nested too deeply to read (expected at "
                         f"most {MAX_DEPTH} levels)") from None
    deep = _deeper_than(document, MAX_DEPTH)
    if deep is not None:
        raise InputError(file, _key_path(deep), f"nested more than {MAX_DEPTH} levels deep (tables "
                         f"and arrays within each other; expected at most {MAX_DEPTH})")
    return document


def _deeper_than(document: dict[str, Any], limit: int) -> list[Any] | None:
    """The key path of the first value nested deeper than `limit`, found without recursion."""
    stack: list[tuple[Any, list[Any]]] = [(document, [])]
    while stack:
        value, path = stack.pop()
        items = value.items() if isinstance(value, dict) else (
            enumerate(value) if isinstance(value, list) else ())
        for key, item in items:
            if isinstance(item, dict | list):
                if len(path) + 1 > limit:
                    return [*path, key]
                stack.append((item, [*path, key]))
    return None


def _key_path(path: list[Any]) -> str:
    """`['a', 'b', 0]` -> `a.b[0]` (as pipeline.model.schemas.key_path writes it)."""
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out
