"""Locate and load the data contracts kept in `schemas/`."""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.model.errors import InputError

if TYPE_CHECKING:  # imported where a document is validated: `pipeline --help` reads schemas only
    import jsonschema


def schema_dir() -> Path:
    """`schemas/` of the source tree, or the copy packed into the wheel."""
    packed = Path(__file__).resolve().parent.parent / "_schemas"
    if packed.is_dir():
        return packed
    return Path(__file__).resolve().parents[2] / "schemas"


@cache
def load_json_schema(name: str) -> dict[str, Any]:
    return json.loads((schema_dir() / name).read_text())


def key_path(path: Any) -> str:
    """`['tasks', 'actual', 'actions', 4]` -> `tasks.actual.actions[4]`."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "(top level)"


def _non_finite(value: Any, path: tuple[Any, ...] = ()) -> tuple[tuple[Any, ...], float] | None:
    """The first nan or inf in a document (TOML has them, JSON does not; JSON Schema's
    ranges cannot refuse nan: every comparison with it is false)."""
    if isinstance(value, float) and not math.isfinite(value):
        return path, value
    items = value.items() if isinstance(value, dict) else (
        enumerate(value) if isinstance(value, list) else ())
    for key, item in items:
        found = _non_finite(item, (*path, key))
        if found is not None:
            return found
    return None


def _message(err: jsonschema.ValidationError) -> str:
    """jsonschema's message, except that a pattern or a fixed value is explained by its description."""
    if err.validator in ("pattern", "const") and isinstance(err.schema, dict) and "description" in err.schema:
        what = "key " if "propertyNames" in err.schema_path else ""
        return f"{what}{err.instance!r}: expected {err.schema['description']}"
    return err.message


def validate(document: Any, schema_name: str, file: str | Path) -> None:
    """Validate against a JSON Schema; report the first error by key path."""
    found = _non_finite(document)
    if found is not None:
        raise InputError(file, key_path(found[0]), f"expected a finite number, got {found[1]}")
    import jsonschema

    validator = jsonschema.Draft202012Validator(load_json_schema(schema_name))
    errors = sorted(validator.iter_errors(document), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        raise InputError(file, key_path(err.absolute_path), _message(err))
