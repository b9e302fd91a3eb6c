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
import os
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import duckdb

from pipeline.model.errors import InputError, OutputError
from pipeline.model.schemas import load_json_schema

if TYPE_CHECKING:
    import pyarrow as pa

from pipeline.report.printing import format_value, result_table, views_table
from pipeline.report.statements import allowed, one_line, read_only, sql_tokens
from pipeline.report.views import Catalog, View, ViewInfo, catalog, enum_values, identifier, sql_list

# pyarrow (with numpy, slow to import) is loaded only when a result is exported, is longer
# than what is shown, or a table has dictionary columns: a query costs what DuckDB costs.

BATCH_ROWS = 65_536


@dataclass
class QueryResult:
    columns: list[str]
    types: list[str]
    rows: list[tuple[Any, ...]]  # the first `max_rows` rows
    total_rows: int
    written: Path | None = None
    statement: str = field(default="SELECT", repr=False)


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
        try:
            con.execute(f"CREATE VIEW {identifier(view.name)} AS {view.sql(enum_values(view))}")
        except duckdb.Error as error:  # a damaged table: bad input, named, not a traceback
            con.close()
            files = view.files[0] if len(view.files) == 1 else None
            raise InputError(files, f"view {view.name}", f"cannot be read as a table "
                             f"({one_line(error, found)}); redo the stage that wrote it") from None
    folders.insert(0, str(found.out.resolve()) + "/")
    con.execute(f"SET allowed_directories = {sql_list(folders)}")
    if files:
        con.execute(f"SET allowed_paths = {sql_list(files)}")
    for setting in ("enable_external_access = false", "autoinstall_known_extensions = false",
                    "autoload_known_extensions = false", "lock_configuration = true"):
        con.execute(f"SET {setting}")
    return Connection(con, found)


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
                    f"CAST({identifier(c)} AS VARCHAR) AS {identifier(c)}" if _nested(t)
                    else identifier(c) for c, t in zip(columns, types, strict=True)))
            record = exports.describe(sql=sql, out=found.out.resolve(), kind="csv" if csv is not None
                                      else "parquet")
            named = _views_named(found, sql)
            # what the export came from: each table read and its provenance; each column's description
            record["inputs"] = {v.name: [{"file": str(f), "provenance": p} for f, p in v.provenance]
                                for v in named}
            record["columns"] = _descriptions(named, columns)
            total, shown = _write(relation, target, csv is not None, max_rows, record=record, force=force)
    except duckdb.Error as exc:
        raise InputError(None, "query", one_line(exc, found)) from None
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
    names = {t[2].strip('"').lower() for t in sql_tokens(sql) if t[1] in ("identifier", "keyword")}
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
            name = identifier(view.name)
            columns = tuple((str(r[0]), str(r[1])) for r in con.sql(f"DESCRIBE {name}").fetchall())
            (rows,), = con.sql(f"SELECT count(*) FROM {name}").fetchall()
            infos.append(ViewInfo(view.name, int(rows), view.source, view.files, columns,
                                  dict(view.descriptions), view.description))
    finally:
        con.close()
    return found, infos


__all__ = ["Catalog", "Connection", "QueryResult", "View", "ViewInfo", "allowed", "catalog", "connect",
           "describe", "enum_values", "format_value", "read_only", "result_table", "run_query", "views_table"]
