"""`pipeline query`: SQL (DuckDB) over an output folder, one view per table.

Where each view reads from, so that no row is counted twice:

- the **study folder**, when there is one: `OUT/study/` (`study run`), else `OUT` itself
  when it holds study tables at its top level (`study reproduce`). Every `<name>.parquet`
  there is the view `<name>` (`predictions`, `weights`, `summary`, `tests`, `ratings`,
  `explanations`, `demonstrations`, `status`, ...);
- the **participant folders** `OUT/<P>/` (written by `pipeline run`): every
  `<task>.<kind>.parquet` joins the view `<kind>` (`actions`, `detections`), and every
  `<name>.parquet` joins the view `<name>` only when the study folder has no such table.
  A participant folder's tables without a `participant` column (`summary`, `tests`) get
  one, from the folder name.

Which subfolders are participant folders is read from their tables' provenance: a folder
with a table written by a per-session stage (`detect`, `segment`, `transfer`) and none by a
study job. A folder holding a study job's tables (stage `study ...`, e.g.
`out/example-study-results/`) is another study: left out, and listed in
`Catalog.other_studies`. Any other folder (`out/example-study/`, the simulator's data) is
not the pipeline's output and is ignored.

The connection reads and never writes. DuckDB itself limits what files it opens: OUT and
the files and folders named with `--allow` (`allowed_directories`, `allowed_paths`, with
`enable_external_access` off), neither installing nor loading extensions (nothing leaves
the machine), and the configuration locked so that no `SET` undoes it. Those settings still
let `COPY ... TO` write into an allowed folder, and `ATTACH` or `EXPORT DATABASE` run, so
each statement's DuckDB type is checked too (`read_only`): queries (SELECT, WITH, PIVOT,
UNPIVOT, DESCRIBE, SUMMARIZE, SHOW, VALUES), EXPLAIN of a query and the PRAGMAs that only
read run; anything else is refused with one line naming it.

Columns stored as Arrow dictionaries (categoricals) are cast to ENUMs of their dictionary,
in its order (DuckDB reads them as VARCHAR). Results are streamed in record batches, so
`--csv`/`--parquet` of a large `detections` view never sits in memory whole.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import duckdb
from rich.table import Table

from pipeline.io.provenance import PROVENANCE_KEY
from pipeline.model.errors import InputError, OutputError
from pipeline.model.schemas import load_json_schema
from pipeline.report.arrow_schema import DECODE_ERRORS, FieldInfo, field_infos

if TYPE_CHECKING:
    import pyarrow as pa

# pyarrow (with numpy, slow to import) is loaded only when a result is exported, is longer
# than what is shown, or a table has dictionary columns: a query costs what DuckDB costs.

STUDY_DIR = "study"
VIEW_ORDER = ("predictions", "weights", "weights_long", "summary", "tests", "participants", "ratings",
              "explanations", "demonstrations", "actions", "detections", "status")
# What runs: DuckDB's SELECT type covers WITH, DESCRIBE, SUMMARIZE, SHOW, VALUES, UNPIVOT and
# FROM-first queries; PIVOT is a MULTI statement (checked in `read_only`); EXPLAIN of either.
READ_ONLY = "SELECT, WITH, PIVOT, DESCRIBE, SUMMARIZE, SHOW, EXPLAIN and the PRAGMAs that read"
# PRAGMAs that only report (each is a table function too); others change settings or run SQL
# from files (import_database), so they are refused.
READ_ONLY_PRAGMAS = frozenset({
    "table_info", "show", "show_tables", "show_tables_expanded", "show_databases",
    "database_list", "database_size", "version", "platform", "functions", "collations",
    "storage_info", "metadata_info", "user_agent"})
PER_SESSION_STAGES = ("detect", "segment", "transfer")  # provenance stages of `pipeline run`
BATCH_ROWS = 65_536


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
                f"SELECT {_literal(f.parent.name)} AS participant, * FROM read_parquet({_literal(f)})"
                for f in self.files)
        else:
            paths = ", ".join(_literal(f) for f in self.files)
            select = f"SELECT * FROM read_parquet([{paths}], union_by_name = true)"
        casts = [f"CAST({_identifier(c)} AS ENUM({', '.join(map(_literal, values))})"
                 f"{'[]' * (c in self.list_dictionary_columns)}) AS {_identifier(c)}"
                 for c, values in (enums or {}).items()]
        casts += [f"to_microseconds(CAST({_identifier(c)} AS BIGINT) // 1000) AS {_identifier(c)}"
                  for c in self.duration_columns]  # ns -> INTERVAL (microseconds: DuckDB's unit)
        return f"SELECT * REPLACE ({', '.join(casts)}) FROM ({select})" if casts else select


# Views over other views, where analysts group by a feature: their columns are declared in
# schemas/views/<name>.json (with the view they read), their SELECT here.
DERIVED_VIEWS = {
    "weights_long": "SELECT participant, method, CAST(feature AS ENUM({features})) AS feature, weight FROM "
                    "(UNPIVOT weights ON {columns} INTO NAME feature VALUE weight)",
}


def _derived(views: dict[str, View]) -> list[View]:
    found = []
    for name, select in DERIVED_VIEWS.items():
        spec = load_json_schema(f"views/{name}.json")
        needs = spec["from"]
        if needs in views and name not in views:
            features = load_json_schema("categories.json")["feature"]
            sql = select.format(features=", ".join(map(_literal, features)),
                                columns=", ".join(map(_identifier, features)))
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


@dataclass
class QueryResult:
    columns: list[str]
    types: list[str]
    rows: list[tuple[Any, ...]]  # the first `max_rows` rows
    total_rows: int
    written: Path | None = None
    statement: str = field(default="SELECT", repr=False)


def _literal(value: object) -> str:
    return "'" + str(value).replace("'", "''") + "'"


def _identifier(name: str) -> str:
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
                               f"{_list(listed)})").fetchall()
            except duckdb.Error:  # a file that is not Parquet: each on its own, below
                rows = []
                for path in listed:
                    with contextlib.suppress(duckdb.Error):
                        rows += con.sql(f"SELECT file_name, decode(key), value FROM "
                                        f"parquet_kv_metadata({_literal(path)})").fetchall()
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


def allowed(paths: Iterable[str | Path] = ()) -> tuple[list[str], list[str]]:
    """(folders, files) DuckDB may read besides OUT: each as written and with links resolved, so
    that `read_csv('../shared/x.csv')` and its real path both match."""
    folders: list[str] = []
    files: list[str] = []
    for given in paths:
        path = Path(given)
        if path.is_dir():
            folders += [os.path.abspath(path) + "/", str(path.resolve()) + "/"]
        elif path.is_file():
            files += [os.path.abspath(path), str(path.resolve())]
        else:
            raise InputError(path, "--allow", "not found, or neither a regular file nor a folder")
    return list(dict.fromkeys(folders)), list(dict.fromkeys(files))


def _list(values: list[str]) -> str:
    return "[" + ", ".join(_literal(v) for v in values) + "]"


class Connection:
    """A DuckDB connection over an output folder's views that runs read-only SQL only.

    `sql`, `query` and `execute` refuse what `read_only` refuses (InputError, one line); the
    rest is DuckDB's own connection (`con.table("weights").df()` ...). Files are read as DuckDB's
    locked settings allow. Python itself can still write files, of course: this keeps SQL from
    changing the output folder, it is no sandbox against the notebook's author.
    """

    def __init__(self, con: duckdb.DuckDBPyConnection, found: Catalog) -> None:
        self.duckdb = con
        self.catalog = found

    def check(self, sql: str) -> str:
        return read_only(self.duckdb, sql, self.catalog)

    def sql(self, query: str, **options: Any) -> duckdb.DuckDBPyRelation:
        self.check(query)
        return self.duckdb.sql(query, **options)

    query = sql

    def execute(self, query: str, parameters: object = None) -> Connection:
        self.check(query)
        self.duckdb.execute(query, parameters)
        return self

    def executemany(self, query: str, parameters: object = None) -> Connection:
        self.check(query)
        self.duckdb.executemany(query, parameters)
        return self

    def cursor(self) -> Connection:
        return Connection(self.duckdb.cursor(), self.catalog)  # same database, same settings

    def __getattr__(self, name: str) -> Any:
        return getattr(self.duckdb, name)

    def __enter__(self) -> Connection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.duckdb.close()


def connect(source: str | Path | Catalog, *, allow: Iterable[str | Path] = ()) -> Connection:
    """An in-memory DuckDB connection with one view per table, reading only OUT and `allow`.

    For notebooks and scripts as much as for the CLI: `connect("out").sql("...").df()`.
    """
    found = source if isinstance(source, Catalog) else catalog(source)
    folders, files = allowed(allow)
    con = duckdb.connect(":memory:")
    for view in found.views:
        con.execute(f"CREATE VIEW {_identifier(view.name)} AS {view.sql(enum_values(view))}")
    folders.insert(0, str(found.out.resolve()) + "/")
    con.execute(f"SET allowed_directories = {_list(folders)}")
    if files:
        con.execute(f"SET allowed_paths = {_list(files)}")
    for setting in ("enable_external_access = false", "autoinstall_known_extensions = false",
                    "autoload_known_extensions = false", "lock_configuration = true"):
        con.execute(f"SET {setting}")
    return Connection(con, found)


def _one_line(error: duckdb.Error, found: Catalog) -> str:
    lines = [line.strip() for line in str(error).splitlines()]
    kept = [line for line in lines if line and not line.startswith("LINE ") and set(line) != {"^"}]
    message = re.sub(r"\s+", " ", " ".join(kept)).strip() or type(error).__name__
    if isinstance(error, duckdb.CatalogException):
        message += f" (views here: {', '.join(v.name for v in found.views)})"
    elif isinstance(error, duckdb.PermissionException) and "disabled by configuration" in message:
        message += f" (files are read from {found.out}/ and what --allow names only)"
    return message


def _tokens(sql: str) -> list[tuple[int, str, str]]:
    """(offset, type, text) of each token but comments, by DuckDB's own tokenizer."""
    found = duckdb.tokenize(sql)
    ends = [offset for offset, _ in found[1:]] + [len(sql)]
    return [(offset, kind.name, sql[offset:end].strip())
            for (offset, kind), end in zip(found, ends, strict=True) if kind.name != "comment"]


def _refused(what: str) -> InputError:
    return InputError(None, "query", f"{what} is refused: only read-only statements run here "
                      f"({READ_ONLY}); the output folder is read, never changed")


def read_only(con: duckdb.DuckDBPyConnection, sql: str, found: Catalog) -> str:
    """The statement's kind when it only reads (SELECT, PIVOT, EXPLAIN, PRAGMA), else InputError."""
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise InputError(None, "query", _one_line(exc, found)) from None
    if len(statements) != 1:
        raise InputError(None, "query", f"expected one SQL statement, got {len(statements)}")
    return _kind(con, statements[0].query, statements[0].type.name)


def _kind(con: duckdb.DuckDBPyConnection, sql: str, kind: str) -> str:
    tokens = _tokens(sql)
    if tokens and tokens[-1][2] == ";":  # DuckDB keeps the statement's own semicolon
        sql, tokens = sql[:tokens[-1][0]], tokens[:-1]
    first = tokens[0][2].upper() if tokens else kind
    if kind == "SELECT":
        # DuckDB parses `WITH x AS (INSERT ... RETURNING *) SELECT ...` as a SELECT
        changes = [t[2].upper() for t in tokens if t[1] == "keyword"
                   and t[2].upper() in ("INSERT", "UPDATE", "DELETE", "MERGE")]
        if changes:
            raise _refused(f"{changes[0]} (inside a {first})")
        return kind
    if first == "EXPLAIN" and kind in ("EXPLAIN", "MULTI"):  # MULTI: EXPLAIN of a PIVOT
        # EXPLAIN [ANALYZE] [(options)] statement; ANALYZE runs the statement
        rest = 1 + (len(tokens) > 1 and tokens[1][2].upper() == "ANALYZE")
        if rest < len(tokens) and tokens[rest][2] == "(":
            depth = 0
            for i in range(rest, len(tokens)):
                depth += {"(": 1, ")": -1}.get(tokens[i][2], 0)
                if depth == 0:
                    rest = i + 1
                    break
        inner = con.extract_statements(sql[tokens[rest][0]:]) if rest < len(tokens) else []
        if len(inner) != 1:
            raise _refused("EXPLAIN of more or less than one statement")
        try:
            _kind(con, inner[0].query, inner[0].type.name)
        except InputError:
            raise _refused(f"EXPLAIN of {_tokens(inner[0].query)[0][2].upper()}") from None
        return "EXPLAIN"
    if kind == "MULTI":
        # DuckDB turns a PIVOT whose columns come from the data into CREATE TYPE (the pivot's
        # ENUM) + the statement using it, which could be a COPY or CREATE. The same text
        # parsed as a subquery of a SELECT is one statement only if it is itself a query.
        try:
            wrapped = con.extract_statements(f"SELECT * FROM (\n{sql}\n)")
        except duckdb.Error:
            wrapped = []
        if len(wrapped) == 1 and wrapped[0].type.name in ("SELECT", "MULTI"):
            return "PIVOT"
        raise _refused(f"{first} (with a PIVOT)")
    if first == "PRAGMA":  # DuckDB's type is PRAGMA, or SET for `PRAGMA threads = 1`
        name = tokens[1][2].lower() if len(tokens) > 1 else ""
        if kind == "PRAGMA" and name in READ_ONLY_PRAGMAS and not any(t[2] == "=" for t in tokens):
            return "PRAGMA"
        raise _refused(f"PRAGMA {name}")
    raise _refused(first if first.isalpha() else kind)


def _batches(relation: duckdb.DuckDBPyRelation) -> Iterator[pa.RecordBatch]:
    yield from relation.to_arrow_reader(BATCH_ROWS)


def run_query(sql: str, *, out: str | Path, max_rows: int = 50, csv: str | Path | None = None,
              parquet: str | Path | None = None, force: bool = False,
              allow: Iterable[str | Path] = ()) -> QueryResult:
    """Run one read-only statement over the output folder's views (and the files `allow` names).

    Keeps the first `max_rows` rows for display and counts the rest; with `csv` or
    `parquet`, streams every row into that file (written whole or not at all), or to standard
    output for `-`. The file may replace an earlier export only, unless `force`; a symlink,
    FIFO, socket or device there is refused (pipeline/report/exports.py).
    Bad SQL raises InputError with DuckDB's message on one line.
    """
    if csv is not None and parquet is not None:
        raise InputError(None, "--csv/--parquet", "give one output file, not both")
    found = catalog(out)
    target = Path(csv if csv is not None else parquet) if (csv or parquet) else None
    if target is not None:
        from pipeline.report import exports
    if target is not None and exports.is_stdout(target):
        if parquet is not None and sys.stdout.isatty():
            raise OutputError(None, "--parquet -", "standard output is a terminal, not a place for "
                              "Parquet's binary data: redirect it (> rows.parquet) or give a file name")
    elif target is not None:
        inputs = {f.resolve() for v in found.views for f in v.files}
        if target.resolve() in inputs:
            raise InputError(target, None, "is one of the query's input tables: choose another file")
        exports.check_target(target, force=force)  # before the query runs, not after
    con = connect(found, allow=allow)
    try:
        kind = con.check(sql)
    except InputError:
        con.close()
        raise
    try:
        relation = con.duckdb.sql(sql)  # checked above
        columns, types = list(relation.columns), [str(t) for t in relation.types]
        shown: list[tuple[Any, ...]] = []
        total = 0
        if target is None:
            first = relation.limit(max_rows + 1).fetchall()
            if len(first) <= max_rows:  # all of it: no Arrow needed
                shown, total = [tuple(r) for r in first], len(first)
            else:  # more: run it again as an Arrow stream, to count without holding it
                for batch in _batches(con.duckdb.sql(sql)):
                    total += batch.num_rows
                    if len(shown) < max_rows:
                        shown.extend(_rows(batch.slice(0, max_rows - len(shown))))
        else:
            if csv is not None:  # CSV has no lists: write them as DuckDB prints them, '[1, 3]'
                relation = relation.project(", ".join(
                    f"CAST({_identifier(c)} AS VARCHAR) AS {_identifier(c)}" if _nested(t)
                    else _identifier(c) for c, t in zip(columns, types, strict=True)))
            record = exports.describe(sql=sql, out=found.out.resolve(), kind="csv" if csv is not None
                                      else "parquet")
            named = _views_named(found, sql)
            # what the export came from: each table read and its provenance; each column's description
            record["inputs"] = {v.name: [{"file": str(f), "provenance": p} for f, p in v.provenance]
                                for v in named}
            record["columns"] = _descriptions(named, columns)
            total, shown = _write(relation, target, csv is not None, max_rows, record=record, force=force)
    except duckdb.Error as exc:
        raise InputError(None, "query", _one_line(exc, found)) from None
    finally:
        con.close()
    return QueryResult(columns, types, shown, total, target, kind)


def _nested(kind: str) -> bool:
    return kind.endswith("]") or kind.split("(")[0] in ("STRUCT", "MAP", "UNION")


def _rows(batch: pa.RecordBatch) -> list[tuple[Any, ...]]:
    data = batch.to_pydict()
    return list(zip(*data.values(), strict=True)) if data else []


def _write(relation: duckdb.DuckDBPyRelation, target: Path, as_csv: bool, max_rows: int, *,
           record: dict[str, Any], force: bool) -> tuple[int, list[tuple[Any, ...]]]:
    from pipeline.report import exports

    reader = relation.to_arrow_reader(BATCH_ROWS)
    if exports.is_stdout(target):
        sys.stdout.flush()  # what was printed before goes first
        sink = sys.stdout.buffer
        try:
            shown = _write_to(sink, reader, as_csv, max_rows, record)
            sink.flush()
        except BrokenPipeError:  # the reader stopped (`| head`): nor fail flushing at exit
            with contextlib.suppress(OSError, ValueError):
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            raise
        return shown
    with exports.export_path(target, as_csv=as_csv, record=record, force=force) as tmp:
        return _write_to(tmp, reader, as_csv, max_rows, record)


def _views_named(found: Catalog, sql: str) -> list[View]:
    """The views the statement names (its identifiers that are view names), in catalog order."""
    names = {t[2].strip('"').lower() for t in _tokens(sql) if t[1] in ("identifier", "keyword")}
    named = [v for v in found.views if v.name.lower() in names]
    by_name = {v.name: v for v in found.views}
    for view in list(named):  # a derived view reads another: its inputs count too
        source = load_json_schema(f"views/{view.name}.json")["from"] if view.derived else None
        if source in by_name and by_name[source] not in named:
            named.append(by_name[source])
    return named


def _descriptions(views: list[View], columns: list[str]) -> dict[str, str]:
    """Each result column's description, where the views it may come from agree on one."""
    found: dict[str, set[str]] = {}
    for view in views:
        for name, text in view.descriptions:
            found.setdefault(name, set()).add(text)
    return {c: next(iter(found[c])) for c in columns if len(found.get(c, ())) == 1}


def _write_to(sink: Any, reader: pa.RecordBatchReader, as_csv: bool, max_rows: int,
              record: dict[str, Any]) -> tuple[int, list[tuple[Any, ...]]]:
    import pyarrow as pa
    import pyarrow.csv as pa_csv
    import pyarrow.parquet as pq

    from pipeline.report import exports

    total, shown = 0, []
    schema = reader.schema
    if not as_csv:  # each column keeps the description of the view column it comes from
        described = record.get("columns", {})
        schema = pa.schema([f.with_metadata({"description": described[f.name]}) if f.name in described else f
                            for f in schema], metadata=exports.parquet_metadata(record))
    writer: Any = pa_csv.CSVWriter(sink, reader.schema) if as_csv else pq.ParquetWriter(sink, schema)
    try:
        for batch in reader:
            writer.write_batch(batch)
            total += batch.num_rows
            if len(shown) < max_rows:
                shown.extend(_rows(batch.slice(0, max_rows - len(shown))))
    finally:
        writer.close()
    return total, shown


def describe(out: str | Path) -> tuple[Catalog, list[ViewInfo]]:
    """Every view with its row count, where it reads from, and its columns."""
    found = catalog(out)
    con = connect(found)
    try:
        infos = []
        for view in found.views:
            name = _identifier(view.name)
            columns = tuple((str(r[0]), str(r[1])) for r in con.sql(f"DESCRIBE {name}").fetchall())
            (rows,), = con.sql(f"SELECT count(*) FROM {name}").fetchall()
            infos.append(ViewInfo(view.name, int(rows), view.source, view.files, columns,
                                  dict(view.descriptions), view.description))
    finally:
        con.close()
    return found, infos


def format_value(value: Any) -> str:
    """A cell as a person reads it: NULL, ±inf, floats to 6 significant digits, lists inline."""
    if value is None:
        return "NULL"
    if isinstance(value, float):
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else f"{value:.6g}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    return str(value)


def result_table(result: QueryResult) -> Table:
    """The rows kept for display as a rich table, with the row count in its caption."""
    table = Table(show_lines=False, header_style="bold")
    for name, kind in zip(result.columns, result.types, strict=True):
        numeric = kind.split("(")[0] in _NUMERIC
        table.add_column(f"{name}\n{_short_type(kind)}", justify="right" if numeric else "left",
                         overflow="fold")
    for row in result.rows:
        table.add_row(*(format_value(v) for v in row))
    shown = len(result.rows)
    table.caption = (f"{result.total_rows} row{'s' * (result.total_rows != 1)}"
                     + (f" (first {shown} shown)" if shown < result.total_rows else ""))
    return table


_NUMERIC = {"TINYINT", "SMALLINT", "INTEGER", "BIGINT", "HUGEINT", "UTINYINT", "USMALLINT",
            "UINTEGER", "UBIGINT", "FLOAT", "DOUBLE", "DECIMAL"}


def _short_type(kind: str) -> str:
    """An ENUM's type without its values (listed by `select distinct`): `enum (8 values)`."""
    if kind.startswith("ENUM("):
        count = len(duckdb.tokenize(kind.split("(", 1)[1].rsplit(")", 1)[0])) // 2 + 1
        return f"enum ({count} values){'[]' if kind.endswith('[]') else ''}"
    return kind.lower()


def views_table(found: Catalog, infos: list[ViewInfo]) -> Table:
    """`pipeline query --tables`: view, rows, where it reads from, and each column with its type
    and description (from the tables' schemas)."""
    table = Table(title=f"views over {found.out}", header_style="bold")
    table.add_column("view")
    table.add_column("rows", justify="right")
    table.add_column("from")
    table.add_column("columns", overflow="fold")
    for info in infos:
        folders = sorted({str(f.parent) for f in info.files})
        where = (f"{folders[0]}/" if len(folders) == 1
                 else f"{len(info.files)} files in {len(folders)} participant folders")
        lines = [info.description] if info.description else []
        lines += [f"{c} {_short_type(t)}" + (f": {info.descriptions[c]}" if info.descriptions.get(c) else "")
                  for c, t in info.columns]
        table.add_row(info.name, str(info.rows), where, ";\n".join(lines))  # plain output: one line
    if found.other_studies:
        table.caption = ("not included (studies of their own; query them with --out): "
                         + ", ".join(str(p) for p in found.other_studies))
    return table
