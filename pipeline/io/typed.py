"""The typed-table rules of `schemas/arrow/*.json`, applied to every table as it is written.

- **Categoricals** (participant, task, method, action, flags, ...) are Arrow dictionaries of
  strings, `ordered=True`, whose values are in a declared order: a list of
  `schemas/categories.json` (`"categories": "method"`: the paper's order), or a rule
  (`"order"`): `natural` (ids, P2 before P10), `given` (the study's order, handed over by the
  stage as a pandas Categorical or Arrow dictionary; else first appearance) or the name of the
  id column beside it (`"order": "action_id"`: actions in the task's order, per task).
  pandas reads them as ordered categoricals; `pipeline query` as ENUMs.
- **Integers** are Arrow int64; each carries a `concept` (`id`, `index`, `count`, `time`: ns, `rating`)
  and reads in pandas as one dtype per concept: `Int64` (nullable) for ratings, a question
  may be skipped; `int64` for the rest, never null. The Parquet file's pandas metadata says so.
- An **action** appears as id and name side by side; each id names one action (per task).
"""

from __future__ import annotations

import json
import re
from functools import cache
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from pipeline.model.schemas import schema_dir

DICTIONARY = pa.dictionary(pa.int32(), pa.string(), ordered=True)
DICTIONARY_TYPE = "dictionary<int32, string, ordered>"
# The pandas dtype each integer concept reads as.
PANDAS_INTEGERS = {"id": "int64", "index": "int64", "count": "int64", "time": "int64", "rating": "Int64"}


class TypingError(ValueError):
    """A value outside its column's declared categories, or an id naming two actions (a bug)."""


@cache
def categories() -> dict[str, tuple[str, ...]]:
    """The declared category lists of `schemas/categories.json`."""
    spec = json.loads((schema_dir() / "categories.json").read_text())
    return {k: tuple(v) for k, v in spec.items() if isinstance(v, list)}


def natural_key(value: str) -> tuple[Any, ...]:
    """P2 before P10: digit runs compare as numbers."""
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p) for p in re.split(r"(\d+)", value) if p)


def is_categorical(kind: pa.DataType) -> bool:
    listed = pa.types.is_list(kind) and pa.types.is_dictionary(kind.value_type)
    return pa.types.is_dictionary(kind) or listed


def plain(kind: pa.DataType) -> pa.DataType:
    """The type a categorical column holds before it is encoded (string, list<string>)."""
    if pa.types.is_dictionary(kind):
        return kind.value_type
    if pa.types.is_list(kind) and pa.types.is_dictionary(kind.value_type):
        return pa.list_(kind.value_type.value_type)
    return kind


def given_order(values: Any) -> list[str] | None:
    """The categories a stage handed over: a pandas Categorical's or an Arrow dictionary's."""
    if isinstance(values, pa.ChunkedArray):
        if pa.types.is_dictionary(values.type) and values.num_chunks:
            seen: dict[str, None] = {}
            for chunk in values.chunks:
                seen.update(dict.fromkeys(chunk.dictionary.to_pylist()))
            return [v for v in seen if v is not None]
        return None
    cat = getattr(values, "cat", None)
    if cat is not None:
        return [str(v) for v in cat.categories]
    return None


def _flat(column: pa.ChunkedArray) -> pa.Array:
    array = column.combine_chunks() if column.num_chunks else pa.array([], column.type)
    return pc.list_flatten(array) if pa.types.is_list(array.type) else array


def _first_seen(values: pa.Array) -> list[str]:
    """The distinct values in the order they first appear (Arrow's unique keeps that order;
    a detections table has a row per tag per frame: no Python list of it)."""
    return [v for v in pc.unique(values).to_pylist() if v is not None]


def _by_ids(table: pa.Table, name: str, ids: str) -> list[str]:
    """The names of column `name` ordered by (task, id) from the id column `ids` beside it;
    TypingError when an id names two actions, or a name two ids, within a task."""
    names, numbers = _flat(table.column(name)), _flat(table.column(ids))
    if len(names) != len(numbers):
        raise TypingError(f"column '{name}' and its ids '{ids}' differ in length")
    tasks: list[Any] = [None] * len(names)
    if "task" in table.column_names and not pa.types.is_list(table.schema.field(name).type):
        tasks = table.column("task").cast(pa.string()).to_pylist()
    task_order = {t: i for i, t in enumerate(dict.fromkeys(tasks))}
    pairs: dict[tuple[Any, int], str] = {}
    for task, number, value in zip(tasks, numbers.to_pylist(), names.to_pylist(), strict=True):
        if value is None or number is None:
            continue
        if pairs.setdefault((task, number), value) != value:
            raise TypingError(f"column '{ids}': id {number} names both '{pairs[(task, number)]}' "
                              f"and '{value}'")
    named: dict[tuple[Any, str], int] = {}
    for (task, number), value in pairs.items():
        if named.setdefault((task, value), number) != number:
            raise TypingError(f"column '{name}': '{value}' has ids {named[(task, value)]} and {number}")
    ordered = sorted(pairs.items(), key=lambda kv: (task_order[kv[0][0]], kv[0][1]))
    return list(dict.fromkeys(value for _, value in ordered))


def order_of(spec: dict[str, Any], table: pa.Table, given: list[str] | None) -> list[str]:
    """A categorical column's values in its declared order (see the module docstring)."""
    name = spec["name"]
    if "categories" in spec:
        return list(categories()[spec["categories"]])
    rule = spec.get("order", "given")
    present = _first_seen(_flat(table.column(name)))
    if rule == "natural":  # whatever order a stage hands over (e.g. an export's rows: P23, P22)
        return sorted(dict.fromkeys([*(given or []), *present]), key=natural_key)
    if given is not None:
        return given + [v for v in present if v not in given]  # the check below names strays
    if rule == "given":
        return present
    return _by_ids(table, name, rule)


def encode(table: pa.Table, specs: list[dict[str, Any]], given: dict[str, list[str] | None]) -> pa.Table:
    """`table` (categoricals still as strings) with every categorical column encoded as an
    ordered dictionary of its declared values; TypingError naming a value outside them."""
    for spec in specs:
        name = spec["name"]
        if spec["type"] not in (DICTIONARY_TYPE, f"list<{DICTIONARY_TYPE}>"):
            continue
        if (spec.get("order") not in (None, "natural", "given") and "categories" not in spec
                and given.get(name) is not None):
            _by_ids(table, name, spec["order"])  # checked when the stage gave the order (else order_of does)
        values = pa.array(order_of(spec, table, given.get(name)), pa.string())
        index = table.column_names.index(name)
        column = table.column(index)
        chunks = []
        for chunk in column.chunks:
            flat = pc.list_flatten(chunk) if pa.types.is_list(chunk.type) else chunk
            codes = pc.index_in(flat, value_set=values)
            if codes.null_count != flat.null_count:
                stray = sorted({v for v, c in zip(flat.to_pylist(), codes.to_pylist(), strict=True)
                                if v is not None and c is None})
                raise TypingError(f"column '{name}': {stray} not among its declared values "
                                  f"{values.to_pylist()}")
            encoded = pa.DictionaryArray.from_arrays(codes.cast(pa.int32()), values, ordered=True)
            if pa.types.is_list(chunk.type):
                offsets = pc.subtract(chunk.offsets, chunk.offsets[0])  # a slice's offsets start above 0
                encoded = pa.ListArray.from_arrays(offsets, encoded, mask=chunk.is_null())
            chunks.append(encoded)
        kind = pa.list_(DICTIONARY) if pa.types.is_list(column.type) else DICTIONARY
        field = table.schema.field(index)
        metadata = {**(field.metadata or {}), b"categories": json.dumps(values.to_pylist()).encode()}
        field = field.with_type(kind).with_metadata(metadata)
        table = table.set_column(index, field, pa.chunked_array(chunks, kind))
    return table


def pandas_metadata(table: pa.Table, concepts: dict[str, str]) -> bytes:
    """The `pandas` key of a table's metadata that makes pandas read each integer column as
    its concept's dtype (PANDAS_INTEGERS), whatever frame the table was written from."""
    empty = table.slice(0, 0).replace_schema_metadata(None).to_pandas()
    for column, concept in concepts.items():
        if column in empty.columns:
            empty[column] = empty[column].astype(PANDAS_INTEGERS[concept])
    return pa.Schema.from_pandas(empty, preserve_index=False).metadata[b"pandas"]
