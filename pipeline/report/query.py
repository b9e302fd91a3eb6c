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

The connection is a sandbox: only single SELECT (or EXPLAIN) statements run, DuckDB may
read files only under OUT, and it neither installs nor loads extensions (nothing leaves
the machine). Results are streamed in record batches, so `--csv`/`--parquet` of a large
`detections` view never sits in memory whole.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq
from rich.table import Table

from pipeline.io.tables import PROVENANCE_ERRORS, read_provenance
from pipeline.model.errors import InputError, OutputError
from pipeline.report import exports

STUDY_DIR = "study"
VIEW_ORDER = ("predictions", "weights", "summary", "tests", "participants", "ratings", "explanations",
              "demonstrations", "actions", "detections", "status")
ALLOWED_STATEMENTS = ("SELECT", "EXPLAIN")
PER_SESSION_STAGES = ("detect", "segment", "transfer")  # provenance stages of `pipeline run`
BATCH_ROWS = 65_536


@dataclass(frozen=True)
class View:
    name: str
    files: tuple[Path, ...]
    source: str  # "study folder" | "participant folders"
    add_participant: bool = False  # participant column taken from the folder name

    def sql(self) -> str:
        """The SELECT behind the view."""
        if self.add_participant:
            return " UNION ALL BY NAME ".join(
                f"SELECT {_literal(f.parent.name)} AS participant, * FROM read_parquet({_literal(f)})"
                for f in self.files)
        paths = ", ".join(_literal(f) for f in self.files)
        return f"SELECT * FROM read_parquet([{paths}], union_by_name = true)"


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


def _stage(path: Path) -> str:
    try:
        return str(read_provenance(path).get("stage", ""))
    except PROVENANCE_ERRORS:  # no or foreign metadata: not a study job's table
        return ""


def _kind_of_folder(folder: Path) -> str:
    """"participant", "study" (another study's results) or "other", by the tables' provenance."""
    stages = {_stage(p) for p in _tables_in(folder)}
    if any(s.startswith("study") for s in stages):
        return "study"
    return "participant" if stages & set(PER_SESSION_STAGES) else "other"


def _has_participant_column(path: Path) -> bool:
    return "participant" in pq.read_schema(path).names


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
    for folder in sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if folder == study_dir or not _tables_in(folder):
            continue
        kind = _kind_of_folder(folder)
        if kind == "participant":
            participants.append(folder)
        elif kind == "study":
            others.append(folder)
    views: dict[str, View] = {}
    if study_dir is not None:
        for path in _tables_in(study_dir):
            if "." not in path.stem:
                views[path.stem] = View(path.stem, (path,), "study folder")
    per_folder: dict[str, list[Path]] = {}
    for folder in participants:
        for path in _tables_in(folder):
            name = path.stem.rsplit(".", 1)[-1]
            if "." in path.stem or name not in views:
                per_folder.setdefault(name, []).append(path)
    for name, files in per_folder.items():
        add = not all(_has_participant_column(f) for f in files)
        views[name] = View(name, tuple(files), "participant folders", add_participant=add)
    if not views:
        raise InputError(out, None, "no tables found: expected the study tables (`pipeline study "
                         "run` or `study reproduce`) or participant folders (`pipeline run`)"
                         + (f"; {', '.join(str(o) for o in others)} holds a study of its own: "
                            "query it with --out" if others else ""))
    ordered = tuple(sorted(views.values(), key=lambda v: _order(v.name)))
    return Catalog(out, study_dir, tuple(participants), ordered, tuple(others))


def connect(source: str | Path | Catalog) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with one view per table, sandboxed to the output folder.

    For notebooks and scripts as much as for the CLI: `connect("out").sql("...").df()`.
    """
    found = source if isinstance(source, Catalog) else catalog(source)
    con = duckdb.connect(":memory:")
    for view in found.views:
        con.execute(f"CREATE VIEW {_identifier(view.name)} AS {view.sql()}")
    root = str(found.out.resolve()) + "/"
    con.execute(f"SET allowed_directories = [{_literal(root)}]")
    for setting in ("enable_external_access = false", "autoinstall_known_extensions = false",
                    "autoload_known_extensions = false", "lock_configuration = true"):
        con.execute(f"SET {setting}")
    return con


def _one_line(error: duckdb.Error, found: Catalog) -> str:
    lines = [line.strip() for line in str(error).splitlines()]
    kept = [line for line in lines if line and not line.startswith("LINE ") and set(line) != {"^"}]
    message = re.sub(r"\s+", " ", " ".join(kept)).strip() or type(error).__name__
    if isinstance(error, duckdb.CatalogException):
        message += f" (views here: {', '.join(v.name for v in found.views)})"
    return message


def _statement(con: duckdb.DuckDBPyConnection, sql: str, found: Catalog) -> str:
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise InputError(None, "query", _one_line(exc, found)) from None
    if len(statements) != 1:
        raise InputError(None, "query", f"expected one SQL statement, got {len(statements)}")
    kind = statements[0].type.name
    if kind not in ALLOWED_STATEMENTS:
        raise InputError(None, "query", f"only queries run here (SELECT, EXPLAIN), not {kind}: "
                         "the output folder is read, never changed")
    return kind


def _batches(relation: duckdb.DuckDBPyRelation) -> Iterator[pa.RecordBatch]:
    yield from relation.to_arrow_reader(BATCH_ROWS)


def run_query(sql: str, *, out: str | Path, max_rows: int = 50, csv: str | Path | None = None,
              parquet: str | Path | None = None, force: bool = False) -> QueryResult:
    """Run one SELECT over the output folder's views.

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
    if exports.is_stdout(target):
        if parquet is not None and sys.stdout.isatty():
            raise OutputError(None, "--parquet -", "standard output is a terminal, not a place for "
                              "Parquet's binary data: redirect it (> rows.parquet) or give a file name")
    elif target is not None:
        inputs = {f.resolve() for v in found.views for f in v.files}
        if target.resolve() in inputs:
            raise InputError(target, None, "is one of the query's input tables: choose another file")
        exports.check_target(target, force=force)  # before the query runs, not after
    con = connect(found)
    kind = _statement(con, sql, found)
    try:
        relation = con.sql(sql)
        columns, types = list(relation.columns), [str(t) for t in relation.types]
        shown: list[tuple[Any, ...]] = []
        total = 0
        if target is None:
            for batch in _batches(relation):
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


def _write_to(sink: Any, reader: pa.RecordBatchReader, as_csv: bool, max_rows: int,
              record: dict[str, Any]) -> tuple[int, list[tuple[Any, ...]]]:
    total, shown = 0, []
    writer: Any = (pa_csv.CSVWriter(sink, reader.schema) if as_csv else
                   pq.ParquetWriter(sink, reader.schema.with_metadata(exports.parquet_metadata(record))))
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
            infos.append(ViewInfo(view.name, int(rows), view.source, view.files, columns))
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
        table.add_column(f"{name}\n{kind.lower()}", justify="right" if numeric else "left",
                         overflow="fold")
    for row in result.rows:
        table.add_row(*(format_value(v) for v in row))
    shown = len(result.rows)
    table.caption = (f"{result.total_rows} row{'s' * (result.total_rows != 1)}"
                     + (f" (first {shown} shown)" if shown < result.total_rows else ""))
    return table


_NUMERIC = {"TINYINT", "SMALLINT", "INTEGER", "BIGINT", "HUGEINT", "UTINYINT", "USMALLINT",
            "UINTEGER", "UBIGINT", "FLOAT", "DOUBLE", "DECIMAL"}


def views_table(found: Catalog, infos: list[ViewInfo]) -> Table:
    """`pipeline query --tables`: view, rows, where it reads from, columns and types."""
    table = Table(title=f"views over {found.out}", header_style="bold")
    table.add_column("view")
    table.add_column("rows", justify="right")
    table.add_column("from")
    table.add_column("columns", overflow="fold")
    for info in infos:
        folders = sorted({str(f.parent) for f in info.files})
        where = (f"{folders[0]}/" if len(folders) == 1
                 else f"{len(info.files)} files in {len(folders)} participant folders")
        table.add_row(info.name, str(info.rows), where,
                      ", ".join(f"{c} {t.lower()}" for c, t in info.columns))
    if found.other_studies:
        table.caption = ("not included (studies of their own; query them with --out): "
                         + ", ".join(str(p) for p in found.other_studies))
    return table

