"""Locate and load the data contracts kept in `schemas/`."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema

from pipeline.model.errors import InputError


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


def validate(document: Any, schema_name: str, file: str | Path) -> None:
    """Validate against a JSON Schema; report the first error by key path."""
    validator = jsonschema.Draft202012Validator(load_json_schema(schema_name))
    errors = sorted(validator.iter_errors(document), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        raise InputError(file, key_path(err.absolute_path), err.message)
