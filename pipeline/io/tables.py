"""Arrow table schemas from `schemas/arrow/*.json`, enforced on every Parquet write."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)
import pyarrow.parquet as pq

from pipeline.io import typed
from pipeline.io.atomic import atomic_files, atomic_path, output_error
from pipeline.model.schemas import schema_dir

if TYPE_CHECKING:  # annotations only: `pipeline query` reads provenance without loading pandas
    import pandas as pd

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
    "timestamp[ns, UTC]": pa.timestamp("ns", tz="UTC"),
    "duration[ns]": pa.duration("ns"),
    typed.DICTIONARY_TYPE: typed.DICTIONARY,
    f"list<{typed.DICTIONARY_TYPE}>": pa.list_(typed.DICTIONARY),
}

from pipeline.io.provenance import PROVENANCE_KEY  # noqa: E402 (defined without pyarrow for `pipeline query`)


class SchemaViolation(ValueError):
    """Data about to be written does not match its declared contract (a bug, not bad input)."""


@cache
def table_spec(name: str) -> dict[str, Any]:
    """`schemas/arrow/<name>.json` as declared."""
    return json.loads((schema_dir() / "arrow" / f"{name}.json").read_text())


_FIELD_KEYS = ("concept", "order", "unit")  # kept in each field's metadata besides its description


def _order_note(column: dict[str, Any]) -> dict[str, str]:
    """Where a categorical's order comes from (its values go under `categories` when encoded)."""
    if "categories" in column:
        return {"order": f"declared: schemas/categories.json {column['categories']}"}
    return {}


@cache
def table_schema(name: str) -> pa.Schema:
    spec = table_spec(name)
    fields = [pa.field(c["name"], _TYPES[c["type"]], nullable=c.get("nullable", False),
                       metadata={"description": c.get("description", ""),
                                 **{k: str(c[k]) for k in _FIELD_KEYS if k in c}, **_order_note(c)})
              for c in spec["columns"]]
    return pa.schema(fields, metadata={"table": name, "description": spec.get("description", "")})


@cache
def _plain_schema(name: str) -> pa.Schema:
    """The declared schema with categoricals as the strings they are encoded from."""
    schema = table_schema(name)
    return pa.schema([f.with_type(typed.plain(f.type)) for f in schema], metadata=schema.metadata)


def integer_concepts(name: str) -> dict[str, str]:
    """{column: concept} of the table's declared integer columns."""
    return {c["name"]: c["concept"] for c in table_spec(name)["columns"] if "concept" in c}


def _typed(table: pa.Table, name: str, given: dict[str, list[str] | None],
           concepts: dict[str, str] | None = None) -> pa.Table:
    """Categoricals encoded in their declared order, the pandas dtypes of the integer concepts."""
    try:
        table = typed.encode(table, table_spec(name)["columns"], given)
    except typed.TypingError as exc:
        raise SchemaViolation(f"table '{name}': {exc}") from None
    metadata = dict(table.schema.metadata or {})
    concepts = integer_concepts(name) if concepts is None else concepts
    metadata[b"pandas"] = typed.pandas_metadata(table, concepts)
    return table.replace_schema_metadata(metadata)


def to_arrow(frame: pd.DataFrame, name: str) -> pa.Table:
    """Cast a DataFrame to the declared schema: exact columns, types, no nulls where forbidden."""
    schema = _plain_schema(name)
    expected = schema.names
    if list(frame.columns) != expected:
        raise SchemaViolation(f"table '{name}': columns {list(frame.columns)}, expected {expected}")
    given = {f.name: typed.given_order(frame[f.name]) for f in table_schema(name)
             if typed.is_categorical(f.type)}
    given_columns = [c for c, order in given.items() if order is not None]
    if given_columns:  # a Categorical converts to strings, its order kept in `given`
        frame = frame.astype(dict.fromkeys(given_columns, object))
    try:
        table = pa.Table.from_pandas(frame, schema=schema, preserve_index=False, safe=True)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise SchemaViolation(f"table '{name}': {exc}") from exc
    for field, column in zip(schema, table.columns, strict=True):
        if not field.nullable and column.null_count:
            raise SchemaViolation(f"table '{name}': column '{field.name}' has "
                                  f"{column.null_count} null(s) but is not nullable")
    return _typed(table, name, given)


def _with_provenance(table: pa.Table, provenance: dict[str, Any] | None) -> pa.Table:
    if provenance is None:
        return table
    metadata = dict(table.schema.metadata or {})
    metadata[PROVENANCE_KEY] = json.dumps(provenance, sort_keys=True).encode()
    return table.replace_schema_metadata(metadata)


def check_arrow(table: pa.Table, name: str) -> pa.Table:
    """An Arrow table cast to the declared schema: exact columns, types, no nulls where forbidden."""
    schema = _plain_schema(name)
    if table.schema.names != schema.names:
        raise SchemaViolation(f"table '{name}': columns {table.schema.names}, expected {schema.names}")
    for field, column in zip(schema, table.columns, strict=True):
        if not field.nullable and column.null_count:
            raise SchemaViolation(f"table '{name}': column '{field.name}' has "
                                  f"{column.null_count} null(s) but is not nullable")
    given = {f.name: typed.given_order(table.column(f.name)) for f in table_schema(name)
             if typed.is_categorical(f.type)}
    try:
        plain = pa.Table.from_arrays([_decoded(c).cast(f.type, safe=True) for f, c in
                                      zip(schema, table.columns, strict=True)], schema=schema)
    except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError) as exc:
        raise SchemaViolation(f"table '{name}': {exc}") from exc
    return _typed(plain, name, given)


def _decoded(column: pa.ChunkedArray) -> pa.ChunkedArray:
    """A dictionary column as its values (cast cannot take a dictionary to another order)."""
    if pa.types.is_dictionary(column.type):
        return column.cast(column.type.value_type)
    return column


# Tables whose columns after the declared ones come from the study file (participants.json's
# "answers"): their Arrow types by kind; every such field says its kind and Qualtrics id.
ANSWER_TYPES: dict[str, pa.DataType] = {
    "likert": pa.int64(),
    "choice": pa.dictionary(pa.int32(), pa.string(), ordered=True),
    "text": pa.string(),
}


@cache
def _answer_tables() -> frozenset[str]:
    return frozenset(path.stem for path in (schema_dir() / "arrow").glob("*.json")
                     if "answers" in json.loads(path.read_text()))


def answer_field(name: str, kind: str, metadata: dict[str, str]) -> pa.Field:
    """A study-declared column of an answers table: nullable (a question may be skipped)."""
    # one integer type per concept (io/typed.py); a choice's values for `pipeline query`'s ENUM
    extra = ({"concept": "rating"} if kind == "likert" else
             {"categories": metadata["choices"]} if kind == "choice" and "choices" in metadata else {})
    return pa.field(name, ANSWER_TYPES[kind], nullable=True, metadata={**metadata, "kind": kind, **extra})


def check_answers(table: pa.Table, name: str) -> pa.Table:
    """An answers table (participants) checked: the declared leading columns, then fields of the
    answer types, each with its kind and Qualtrics id; choices re-encoded to the declared order
    (a Parquet file keeps only the choices it uses, so concatenated files disagree)."""
    schema = table_schema(name)
    head = table.schema.names[:len(schema)]
    if head != schema.names:
        raise SchemaViolation(f"table '{name}': columns {table.schema.names}, expected {schema.names} first")
    given = {f.name: typed.given_order(table.column(i)) for i, f in enumerate(schema)
             if typed.is_categorical(f.type)}
    plain = _plain_schema(name)
    fields, columns = list(plain), [_decoded(table.column(i)).cast(f.type) for i, f in enumerate(plain)]
    for i in range(len(schema), table.num_columns):
        field, column = table.schema.field(i), table.column(i)
        meta = {k.decode(): v.decode() for k, v in (field.metadata or {}).items()}
        kind = meta.get("kind")
        if kind not in ANSWER_TYPES or "qualtrics_id" not in meta:
            raise SchemaViolation(f"table '{name}': column '{field.name}' lacks its kind or qualtrics_id")
        if kind == "choice":
            choices = json.loads(meta["choices"])
            values = column.cast(pa.string()) if pa.types.is_dictionary(column.type) else column
            indices = pa.compute.index_in(values, value_set=pa.array(choices, pa.string()))
            if indices.null_count != values.null_count:
                raise SchemaViolation(f"table '{name}': column '{field.name}' holds undeclared choices")
            column = pa.chunked_array(
                [pa.DictionaryArray.from_arrays(chunk.cast(pa.int32()), pa.array(choices, pa.string()),
                                                ordered=True) for chunk in indices.chunks],
                ANSWER_TYPES["choice"])
        else:
            try:
                column = column.cast(ANSWER_TYPES[kind], safe=True)
            except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError) as exc:
                raise SchemaViolation(f"table '{name}': column '{field.name}': {exc}") from exc
        fields.append(answer_field(field.name, kind, meta))
        columns.append(column)
    for field, column in zip(schema, columns, strict=False):
        if not field.nullable and column.null_count:
            raise SchemaViolation(f"table '{name}': column '{field.name}' has "
                                  f"{column.null_count} null(s) but is not nullable")
    concepts = {f.name: "rating" for f in fields[len(schema):]
                if (f.metadata or {}).get(b"kind") == b"likert"}
    return _typed(pa.Table.from_arrays(columns, schema=pa.schema(fields, metadata=schema.metadata)), name,
                  given, {**integer_concepts(name), **concepts})


def _checked(frame: pd.DataFrame | pa.Table, name: str) -> pa.Table:
    if name in _answer_tables():
        if not isinstance(frame, pa.Table):
            raise SchemaViolation(f"table '{name}': expected an Arrow table (its fields carry metadata)")
        return check_answers(frame, name)
    return check_arrow(frame, name) if isinstance(frame, pa.Table) else to_arrow(frame, name)


class TableWriter:
    """Stream a declared table into a Parquet file batch by batch, in row groups of at least
    `rows_per_group` rows (the last one may be smaller), so a long table is never whole in
    memory. Every batch is checked against the schema; provenance goes into the file's
    key-value metadata as with `write_table`. Not atomic by itself: write into a path from
    `atomic_path` and let that rename it. The file's schema is the first batch's (its fields hold
    the categoricals' values); a later batch whose categoricals differ is refused."""

    def __init__(self, name: str, path: str | Path, *, provenance: dict[str, Any] | None = None,
                 rows_per_group: int = 65536) -> None:
        schema = table_schema(name)
        schema = schema.with_metadata({**schema.metadata, b"pandas": typed.pandas_metadata(
            schema.empty_table(), integer_concepts(name))})
        if provenance is not None:
            metadata = dict(schema.metadata or {})
            metadata[PROVENANCE_KEY] = json.dumps(provenance, sort_keys=True).encode()
            schema = schema.with_metadata(metadata)
        self.name, self.rows_per_group = name, rows_per_group
        self._schema = schema
        self._pending: list[pa.Table] = []
        self._rows = 0
        self._path = str(path)
        self._writer: pq.ParquetWriter | None = None

    def _open(self, schema: pa.Schema) -> pq.ParquetWriter:
        if self._writer is None:
            self._schema = schema.with_metadata(self._schema.metadata)
            self._writer = pq.ParquetWriter(self._path, self._schema)
        return self._writer

    def write(self, batch: pa.Table) -> None:
        batch = check_arrow(batch, self.name).replace_schema_metadata(self._schema.metadata)
        self._open(batch.schema)
        if [f.metadata for f in batch.schema] != [f.metadata for f in self._schema]:
            raise SchemaViolation(f"table '{self.name}': a batch's categoricals differ from the first "
                                  "batch's (one file holds one dictionary per column)")
        self._pending.append(batch)
        self._rows += batch.num_rows
        if self._rows >= self.rows_per_group:
            self._flush()

    def _flush(self) -> None:
        if self._pending:
            table = pa.concat_tables(self._pending)
            self._open(table.schema).write_table(table, row_group_size=max(table.num_rows, 1))
        self._pending, self._rows = [], 0

    def close(self) -> None:
        self._flush()
        if self._writer is None:  # no batch: an empty table of the declared schema
            self._open(check_arrow(_plain_schema(self.name).empty_table(), self.name).schema)
        assert self._writer is not None
        self._writer.close()

    def __enter__(self) -> TableWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None:
            self.close()
        elif self._writer is not None:
            self._writer.close()


def write_table(frame: pd.DataFrame | pa.Table, name: str, path: str | Path,
                *, provenance: dict[str, Any] | None = None) -> Path:
    """Validate and write atomically, with provenance in the Parquet key-value metadata."""
    table = _with_provenance(_checked(frame, name), provenance)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def write_tables(folder: str | Path, frames: dict[str, pd.DataFrame | pa.Table],
                 *, provenance: dict[str, Any] | None = None) -> dict[str, Path]:
    """`folder/<name>.parquet` for each table, as a set: all are validated and written to
    temporaries before any is renamed into place (in the order given), so a failure leaves
    the old set."""
    tables = {name: _with_provenance(_checked(frame, name), provenance) for name, frame in frames.items()}
    paths = {name: Path(folder) / f"{name}.parquet" for name in tables}
    with atomic_files(list(paths.values())) as temporaries:
        for (name, table), tmp in zip(tables.items(), temporaries, strict=True):
            try:
                pq.write_table(table, tmp)
            except OSError as exc:
                raise output_error(exc, paths[name]) from None
    return paths


# What reading a Parquet file's provenance raises when the file is unreadable, foreign or has none.
PROVENANCE_ERRORS = (OSError, pa.ArrowException, KeyError, ValueError)


def read_provenance(path: str | Path) -> dict[str, Any]:
    metadata = pq.read_schema(path).metadata or {}
    return json.loads(metadata[PROVENANCE_KEY])
