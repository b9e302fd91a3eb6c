"""`pipeline query` as printed: a result's rows and the views' columns as rich tables."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import duckdb
from rich.table import Table

from pipeline.report.views import Catalog, ViewInfo

if TYPE_CHECKING:
    from pipeline.report.query import QueryResult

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
