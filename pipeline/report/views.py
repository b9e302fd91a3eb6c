"""The views of an output folder: which tables make each view (the study folder, the
participant folders, told apart by provenance), their fields from the Parquet footers, the
derived views (weights_long, features_long) and each dictionary column's ENUM values."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import duckdb

from pipeline.io.provenance import PROVENANCE_KEY
from pipeline.model.errors import InputError
from pipeline.model.schemas import load_json_schema
from pipeline.report.arrow_schema import DECODE_ERRORS, FieldInfo, field_infos

if TYPE_CHECKING:
    import pyarrow as pa


STUDY_DIR = "study"

VIEW_ORDER = ("predictions", "weights", "weights_long", "summary", "tests", "participants", "ratings",
              "explanations", "demonstrations", "features", "features_long", "actions", "detections",
              "status")


PER_SESSION_STAGES = ("detect", "segment", "transfer")  # provenance stages of `pipeline run`


@dataclass(frozen=True)
class View:
    name: str
    files: tuple[Path, ...]
    source: str  # "study folder" | "participant folders"
    add_participant: bool = False  # participant column taken from the folder name
    dictionary_columns: tuple[str, ...] = ()  # stored as Arrow dictionaries of strings
    list_dictionary_columns: tuple[str, ...] = ()  # lists of them (flags, predicted_actions)
    duration_columns: tuple[str, ...] = ()  # Arrow duration[ns]: DuckDB reads the BIGINT ns
    categories: tuple[tuple[str, tuple[str, ...]], ...] = ()  # declared in every file's field metadata
    descriptions: tuple[tuple[str, str], ...] = ()  # (column, description) from the field metadata
    derived: str = ""  # a view over other views (weights_long): its SELECT
    description: str = ""  # the table's, from its schema (the files' key-value metadata)
    provenance: tuple[tuple[Path, Any], ...] = ()  # (file, its provenance record or None)

    def sql(self, enums: dict[str, list[str]] | None = None) -> str:
        """The SELECT behind the view; `enums` casts those columns (or lists of them) to ENUMs of
        those values, durations become INTERVALs."""
        if self.derived:
            return self.derived
        if self.add_participant:
            select = " UNION ALL BY NAME ".join(
                f"SELECT {literal(f.parent.name)} AS participant, * FROM read_parquet({literal(f)})"
                for f in self.files)
        else:
            paths = ", ".join(literal(f) for f in self.files)
            select = f"SELECT * FROM read_parquet([{paths}], union_by_name = true)"
        casts = [f"CAST({identifier(c)} AS ENUM({', '.join(map(literal, values))})"
                 f"{'[]' * (c in self.list_dictionary_columns)}) AS {identifier(c)}"
                 for c, values in (enums or {}).items()]
        casts += [f"to_microseconds(CAST({identifier(c)} AS BIGINT) // 1000) AS {identifier(c)}"
                  for c in self.duration_columns]  # ns -> INTERVAL (microseconds: DuckDB's unit)
        return f"SELECT * REPLACE ({', '.join(casts)}) FROM ({select})" if casts else select


# Views over other views, where analysts group by a feature: their columns are declared in
# schemas/views/<name>.json (with the view they read), their SELECT here.
DERIVED_VIEWS = {
    "weights_long": "SELECT participant, method, CAST(feature AS ENUM({features})) AS feature, weight FROM "
                    "(UNPIVOT weights ON {columns} INTO NAME feature VALUE weight)",
    "features_long": "SELECT participant, task, step, action_id, action, CAST(feature AS ENUM({features})) "
                     "AS feature, value FROM (UNPIVOT features ON {columns} INTO NAME feature VALUE value)",
}


def _derived(views: dict[str, View]) -> list[View]:
    found = []
    for name, select in DERIVED_VIEWS.items():
        spec = load_json_schema(f"views/{name}.json")
        needs = spec["from"]
        if needs in views and name not in views:
            features = load_json_schema("categories.json")["feature"]
            sql = select.format(features=", ".join(map(literal, features)),
                                columns=", ".join(map(identifier, features)))
            found.append(View(name, views[needs].files, views[needs].source, derived=sql,
                              descriptions=tuple((c["name"], c["description"]) for c in spec["columns"]),
                              description=spec["description"]))
    return found


@dataclass(frozen=True)
class Catalog:
    out: Path
    study_dir: Path | None
    participant_dirs: tuple[Path, ...]
    views: tuple[View, ...]
    other_studies: tuple[Path, ...] = ()

    def view(self, name: str) -> View:
        return next(v for v in self.views if v.name == name)


@dataclass(frozen=True)
class ViewInfo:
    name: str
    rows: int
    source: str
    files: tuple[Path, ...]
    columns: tuple[tuple[str, str], ...]  # (name, DuckDB type)
    descriptions: dict[str, str] = field(default_factory=dict)  # column -> its description
    description: str = ""  # the table's


def literal(value: object) -> str:
    return "'" + str(value).replace("'", "''") + "'"


def identifier(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _order(name: str) -> tuple[int, str]:
    return (VIEW_ORDER.index(name) if name in VIEW_ORDER else len(VIEW_ORDER), name)


def _tables_in(folder: Path) -> list[Path]:
    # is_file(): a FIFO or socket named *.parquet is no table (reading it would wait forever)
    return sorted(p for p in folder.glob("*.parquet") if not p.name.startswith(".") and p.is_file())


class _Footers:
    """Each table's key-value metadata, read by DuckDB in one go: provenance, column names and
    which columns are Arrow dictionaries (from the ARROW:schema entry, decoded here)."""

    def __init__(self, paths: Iterable[Path]) -> None:
        self._kv: dict[str, dict[str, bytes]] = {}
        listed = [str(p) for p in paths]
        if listed:
            con = duckdb.connect(":memory:")
            try:
                rows = con.sql(f"SELECT file_name, decode(key), value FROM parquet_kv_metadata("
                               f"{sql_list(listed)})").fetchall()
            except duckdb.Error:  # a file that is not Parquet: each on its own, below
                rows = []
                for path in listed:
                    with contextlib.suppress(duckdb.Error):
                        rows += con.sql(f"SELECT file_name, decode(key), value FROM "
                                        f"parquet_kv_metadata({literal(path)})").fetchall()
            finally:
                con.close()
            for name, key, value in rows:
                self._kv.setdefault(name, {})[key] = value
        self._fields: dict[Path, list[FieldInfo]] = {}

    def stage(self, path: Path) -> str:
        try:
            return str(json.loads(self._kv[str(path)][PROVENANCE_KEY.decode()]).get("stage", ""))
        except (KeyError, ValueError, AttributeError, TypeError):  # no or foreign metadata
            return ""

    def fields(self, path: Path) -> list[FieldInfo]:
        """Each top-level column: name, kind (dictionary of strings, list of them, duration), metadata."""
        if path not in self._fields:
            schema = self._kv.get(str(path), {}).get("ARROW:schema")
            try:
                self._fields[path] = field_infos(schema) if schema else _fields_by_pyarrow(path)
            except DECODE_ERRORS:
                self._fields[path] = _fields_by_pyarrow(path)
        return self._fields[path]

    def names(self, path: Path) -> list[str]:
        return [f.name for f in self.fields(path)]

    def columns(self, paths: tuple[Path, ...], kind: str) -> tuple[str, ...]:
        return tuple(dict.fromkeys(f.name for p in paths for f in self.fields(p) if f.kind == kind))

    def categories(self, paths: tuple[Path, ...]) -> tuple[tuple[str, tuple[str, ...]], ...]:
        """(column, declared values) of the categoricals whose every file declares them."""
        found: dict[str, dict[str, None] | None] = {}
        for path in paths:
            for f in self.fields(path):
                if f.kind in ("dictionary", "list<dictionary>"):
                    values, known = f.categories, found.get(f.name, {})
                    merged = None if values is None or known is None else {**known, **dict.fromkeys(values)}
                    found[f.name] = merged
        return tuple((c, tuple(v)) for c, v in found.items() if v is not None)

    def descriptions(self, paths: tuple[Path, ...]) -> tuple[tuple[str, str], ...]:
        found: dict[str, str] = {}
        for path in paths:
            for f in self.fields(path):
                if f.metadata.get("description"):
                    found.setdefault(f.name, f.metadata["description"])
        return tuple(found.items())

    def view(self, name: str, files: tuple[Path, ...], source: str, *, add_participant: bool = False) -> View:
        return View(name, files, source, add_participant=add_participant,
                    dictionary_columns=self.columns(files, "dictionary"),
                    list_dictionary_columns=self.columns(files, "list<dictionary>"),
                    duration_columns=self.columns(files, "duration"),
                    categories=self.categories(files), descriptions=self.descriptions(files),
                    description=self.description(files),
                    provenance=tuple((f, self.provenance(f)) for f in files))

    def provenance(self, path: Path) -> Any:
        try:
            return json.loads(self._kv[str(path)][PROVENANCE_KEY.decode()])
        except (KeyError, ValueError, TypeError):  # no or foreign metadata
            return None
    def description(self, paths: tuple[Path, ...]) -> str:
        for path in paths:
            value = self._kv.get(str(path), {}).get("description")
            if value:
                return value.decode(errors="replace") if isinstance(value, bytes) else str(value)
        return ""


def _fields_by_pyarrow(path: Path) -> list[FieldInfo]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    def strings(kind: pa.DataType) -> bool:
        return pa.types.is_dictionary(kind) and (pa.types.is_string(kind.value_type)
                                                 or pa.types.is_large_string(kind.value_type))

    try:
        schema = pq.read_schema(path)
    except (OSError, pa.ArrowException, ValueError):  # not Parquet: DuckDB says so when it is read
        return []
    found = []
    for f in schema:
        kind = ("dictionary" if strings(f.type) else "list<dictionary>"
                if pa.types.is_list(f.type) and strings(f.type.value_type)
                else "duration" if pa.types.is_duration(f.type) else "")
        metadata = {k.decode(): v.decode() for k, v in (f.metadata or {}).items()}
        found.append(FieldInfo(f.name, kind, metadata))
    return found


def _kind_of_folder(folder: Path, footers: _Footers) -> str:
    """"participant", "study" (another study's results) or "other", by the tables' provenance."""
    stages = {footers.stage(p) for p in _tables_in(folder)}
    if any(s.startswith("study") for s in stages):
        return "study"
    return "participant" if stages & set(PER_SESSION_STAGES) else "other"


def catalog(out: str | Path) -> Catalog:
    """Find the study folder, the participant folders and the views they make."""
    out = Path(out)
    if not out.is_dir():
        raise InputError(out, None, "output folder not found (give --out, default out)")
    study_dir = None
    if (out / STUDY_DIR).is_dir() and _tables_in(out / STUDY_DIR):
        study_dir = out / STUDY_DIR
    elif _tables_in(out):
        study_dir = out
    participants, others = [], []
    folders = sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith("."))
    footers = _Footers([*(_tables_in(study_dir) if study_dir is not None else []),
                        *(t for f in folders if f != study_dir for t in _tables_in(f))])
    for folder in folders:
        if folder == study_dir or not _tables_in(folder):
            continue
        kind = _kind_of_folder(folder, footers)
        if kind == "participant":
            participants.append(folder)
        elif kind == "study":
            others.append(folder)
    views: dict[str, View] = {}
    if study_dir is not None:
        for path in _tables_in(study_dir):
            if "." not in path.stem:
                views[path.stem] = footers.view(path.stem, (path,), "study folder")
    per_folder: dict[str, list[Path]] = {}
    for folder in participants:
        for path in _tables_in(folder):
            name = path.stem.rsplit(".", 1)[-1]
            if "." in path.stem or name not in views:
                per_folder.setdefault(name, []).append(path)
    for name, files in per_folder.items():
        add = not all("participant" in footers.names(f) for f in files)
        views[name] = footers.view(name, tuple(files), "participant folders", add_participant=add)
    if not views:
        raise InputError(out, None, "no tables found: expected the study tables (`pipeline study "
                         "run` or `study reproduce`) or participant folders (`pipeline run`)"
                         + (f"; {', '.join(str(o) for o in others)} holds a study of its own: "
                            "query it with --out" if others else ""))
    for derived in _derived(views):
        views[derived.name] = derived
    ordered = tuple(sorted(views.values(), key=lambda v: _order(v.name)))
    return Catalog(out, study_dir, tuple(participants), ordered, tuple(others))


def enum_values(view: View) -> dict[str, list[str]]:
    """Each dictionary column's values in order: the values every file declares in its field
    metadata (the pipeline's tables: no pyarrow needed), else the dictionaries' own, over the
    view's files and row groups (a value first seen in a later file goes after the earlier ones)."""
    declared = {c: list(v) for c, v in view.categories if v}  # an all-null column stays VARCHAR
    columns = [c for c in (*view.dictionary_columns, *view.list_dictionary_columns) if c not in declared]
    if not columns:
        return declared
    import pyarrow as pa
    import pyarrow.parquet as pq

    values: dict[str, dict[str, None]] = {c: {} for c in columns}
    for path in view.files:
        table = pq.ParquetFile(path)
        present = [c for c in columns if c in table.schema_arrow.names]
        for column in present:
            for chunk in table.read(columns=[column]).column(column).chunks:
                if isinstance(chunk, pa.ListArray):
                    chunk = chunk.values
                if isinstance(chunk, pa.DictionaryArray):
                    values[column].update(dict.fromkeys(v for v in chunk.dictionary.to_pylist()
                                                        if v is not None))
    return {**declared, **{c: list(v) for c, v in values.items() if v}}


def sql_list(values: list[str]) -> str:
    return "[" + ", ".join(literal(v) for v in values) + "]"
