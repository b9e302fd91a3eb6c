"""Arrow table schemas from `schemas/arrow/*.json`, enforced on every Parquet write."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.io.atomic import atomic_path
from pipeline.io.schemas import schema_dir

_TYPES: dict[str, pa.DataType] = {
    "string": pa.string(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "float64": pa.float64(),
    "bool": pa.bool_(),
    "list<int64>": pa.list_(pa.int64()),
    "list<float64>": pa.list_(pa.float64()),
    "list<string>": pa.list_(pa.string()),
    "timestamp[ms, UTC]": pa.timestamp("ms", tz="UTC"),
}

PROVENANCE_KEY = b"pipeline.provenance"


class SchemaViolation(ValueError):
    """Data about to be written does not match its declared contract (a bug, not bad input)."""


@cache
def table_schema(name: str) -> pa.Schema:
    spec = json.loads((schema_dir() / "arrow" / f"{name}.json").read_text())
    fields = [pa.field(c["name"], _TYPES[c["type"]], nullable=c.get("nullable", False),
                       metadata={"description": c.get("description", "")})
              for c in spec["columns"]]
    return pa.schema(fields, metadata={"table": name, "description": spec.get("description", "")})


def to_arrow(frame: pd.DataFrame, name: str) -> pa.Table:
    """Cast a DataFrame to the declared schema: exact columns, types, no nulls where forbidden."""
    schema = table_schema(name)
    expected = schema.names
    if list(frame.columns) != expected:
        raise SchemaViolation(f"table '{name}': columns {list(frame.columns)}, expected {expected}")
    try:
        table = pa.Table.from_pandas(frame, schema=schema, preserve_index=False, safe=True)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise SchemaViolation(f"table '{name}': {exc}") from exc
    for field, column in zip(schema, table.columns, strict=True):
        if not field.nullable and column.null_count:
            raise SchemaViolation(f"table '{name}': column '{field.name}' has "
                                  f"{column.null_count} null(s) but is not nullable")
    return table


def write_table(frame: pd.DataFrame, name: str, path: str | Path,
                *, provenance: dict[str, Any] | None = None) -> Path:
    """Validate and write atomically, with provenance in the Parquet key-value metadata."""
    table = to_arrow(frame, name)
    if provenance is not None:
        metadata = dict(table.schema.metadata or {})
        metadata[PROVENANCE_KEY] = json.dumps(provenance, sort_keys=True).encode()
        table = table.replace_schema_metadata(metadata)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def read_provenance(path: str | Path) -> dict[str, Any]:
    metadata = pq.read_schema(path).metadata or {}
    return json.loads(metadata[PROVENANCE_KEY])
