"""What `pipeline query` lets through: the read-only statements by DuckDB's own statement
types (SELECT, WITH, PIVOT, DESCRIBE, SUMMARIZE, SHOW, EXPLAIN, the PRAGMAs that read), the
files and folders it may open, and DuckDB's errors as one line."""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from pathlib import Path

import duckdb

from pipeline.model.errors import InputError
from pipeline.report.views import Catalog

# What runs: DuckDB's SELECT type covers WITH, DESCRIBE, SUMMARIZE, SHOW, VALUES, UNPIVOT and
# FROM-first queries; PIVOT is a MULTI statement (checked in `read_only`); EXPLAIN of either.
READ_ONLY = "SELECT, WITH, PIVOT, DESCRIBE, SUMMARIZE, SHOW, EXPLAIN and the PRAGMAs that read"


# PRAGMAs that only report (each is a table function too); others change settings or run SQL
# from files (import_database), so they are refused.
READ_ONLY_PRAGMAS = frozenset({
    "table_info", "show", "show_tables", "show_tables_expanded", "show_databases",
    "database_list", "database_size", "version", "platform", "functions", "collations",
    "storage_info", "metadata_info", "user_agent"})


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


def one_line(error: duckdb.Error, found: Catalog) -> str:
    lines = [line.strip() for line in str(error).splitlines()]
    kept = [line for line in lines if line and not line.startswith("LINE ") and set(line) != {"^"}]
    message = re.sub(r"\s+", " ", " ".join(kept)).strip() or type(error).__name__
    if isinstance(error, duckdb.CatalogException):
        message += f" (views here: {', '.join(v.name for v in found.views)})"
    elif isinstance(error, duckdb.PermissionException) and "disabled by configuration" in message:
        message += f" (files are read from {found.out}/ and what --allow names only)"
    return message


def sql_tokens(sql: str) -> list[tuple[int, str, str]]:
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
        raise InputError(None, "query", one_line(exc, found)) from None
    if len(statements) != 1:
        raise InputError(None, "query", f"expected one SQL statement, got {len(statements)}")
    return _kind(con, statements[0].query, statements[0].type.name)


def _kind(con: duckdb.DuckDBPyConnection, sql: str, kind: str) -> str:
    tokens = sql_tokens(sql)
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
            raise _refused(f"EXPLAIN of {sql_tokens(inner[0].query)[0][2].upper()}") from None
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
