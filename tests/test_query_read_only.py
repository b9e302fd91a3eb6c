"""`pipeline query` answers any read-only question and changes nothing: PIVOT, DESCRIBE,
SUMMARIZE, WITH, EXPLAIN and read_csv of what --allow names run; writing statements, and
reading anything else, are refused with one line. `connect()` gives Python the same."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import duckdb
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.cli import main
from pipeline.model.errors import InputError
from pipeline.report import arrow_schema, query


def run(capsys, *argv: str) -> str:
    assert main(["query", *argv]) == 0, capsys.readouterr().err
    return capsys.readouterr().out


def refused(capsys, *argv: str) -> str:
    assert main(["query", *argv]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith("error: ") and "\n" not in err and not captured.out
    return err


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_pivot_runs_alone_as_a_subquery_and_in_a_cte(synthetic_results):
    out = synthetic_results.out
    weights = pd.read_parquet(out / "weights.parquet").astype({"participant": str, "method": str})
    expected = weights.pivot(index="participant", columns="method", values="back_physical")
    for sql in ("pivot weights on method using first(back_physical) group by participant "
                "order by participant",
                "select * from (pivot weights on method using first(back_physical) "
                "group by participant) order by participant",
                "with p as (pivot weights on method using first(back_physical) group by participant) "
                "select * from p order by participant"):
        result = query.run_query(sql, out=out)
        assert result.statement == "PIVOT"
        got = pd.DataFrame(result.rows, columns=result.columns).set_index("participant")
        assert sorted(got.columns) == sorted(expected.columns)
        pd.testing.assert_frame_equal(got[expected.columns], expected, check_names=False)


def test_describe_summarize_with_and_explain_run(synthetic_results, capsys):
    out = str(synthetic_results.out)
    described = query.run_query("describe weights", out=out)
    assert [r[0] for r in described.rows] == pq.read_schema(synthetic_results.out / "weights.parquet").names
    summary = query.run_query("summarize tests", out=out)
    assert "column_name" in summary.columns and summary.total_rows == len(
        pq.read_schema(synthetic_results.out / "tests.parquet").names)
    n = len(pd.read_parquet(synthetic_results.out / "predictions.parquet"))
    assert query.run_query("with p as (select * from predictions) select count(*) from p",
                           out=out).rows == [(n,)]
    for sql in ("explain select * from weights", "explain analyze select count(*) from weights",
                "explain pivot weights on method using first(back_physical)", "pragma version"):
        printed = run(capsys, sql, "--out", out).splitlines()  # not a terminal: tab-separated rows
        assert len(printed) >= 3, printed  # a header, rows, and the count


def test_read_csv_of_an_allowed_file_or_folder_runs(synthetic_results, study_data, capsys, monkeypatch):
    survey = study_data / "survey_data.csv"
    with survey.open(newline="", encoding="utf-8-sig") as handle:
        rows = len(list(csv.DictReader(handle)))
    sql = f"select count(*) from read_csv('{survey}', header = true)"
    for allow in (survey, study_data):
        result = query.run_query(sql, out=synthetic_results.out, allow=[allow])
        assert result.rows == [(rows,)]
    monkeypatch.chdir(study_data.parent)  # a relative path, as the analyst writes it
    printed = run(capsys, "select count(*) from read_csv('study-2022/survey_data.csv', header = true)",
                  "--out", str(synthetic_results.out), "--allow", "study-2022")
    assert printed.splitlines()[1] == str(rows), printed  # not a terminal: header, then the row


def test_a_file_outside_the_allowed_set_is_refused(synthetic_results, tmp_path, capsys):
    (tmp_path / "allowed").mkdir()
    (tmp_path / "allowed" / "a.csv").write_text("x\n1\n")
    (tmp_path / "allowed-too.csv").write_text("x\n2\n")  # a prefix of the folder's name: not in it
    secret = tmp_path / "secret.csv"
    secret.write_text("x\n3\n")
    out = str(synthetic_results.out)
    allow = ["--allow", str(tmp_path / "allowed")]
    printed = run(capsys, f"select x from read_csv('{tmp_path}/allowed/a.csv')", "--out", out, *allow)
    assert printed.splitlines()[1] == "1", printed
    for path in (secret, tmp_path / "allowed-too.csv", tmp_path / "allowed" / ".." / "secret.csv"):
        err = refused(capsys, f"select * from read_csv('{path}')", "--out", out, *allow)
        assert "Permission Error" in err and "what --allow names only" in err
    assert "--allow: not found" in refused(capsys, "select 1", "--out", out, "--allow", str(tmp_path / "no"))


@pytest.mark.parametrize("statement, named", [
    ("copy (select 1 as x) to '{target}/x.csv'", "COPY is refused"),
    ("copy (pivot weights on method using first(back_physical)) to '{target}/x.csv'",
     "COPY (with a PIVOT) is refused"),
    ("explain analyze copy (select 1) to '{target}/x.csv'", "EXPLAIN of COPY is refused"),
    ("export database '{target}/db'", "EXPORT is refused"),
    ("attach '{target}/x.duckdb' as x", "ATTACH is refused"),
    ("create table t as pivot weights on method", "CREATE (with a PIVOT) is refused"),
])
def test_writing_into_an_allowed_folder_is_refused_and_nothing_is_written(
        synthetic_results, tmp_path, capsys, statement, named):
    target = tmp_path / "allowed"
    target.mkdir()
    (target / "keep.csv").write_text("x\n1\n")
    before_out, before_target = tree(synthetic_results.out), tree(target)
    for out in (str(synthetic_results.out), None):  # into the allowed folder, and into OUT
        sql = statement.format(target=target if out is None else synthetic_results.out)
        err = refused(capsys, sql, "--out", str(synthetic_results.out), "--allow", str(target))
        assert named in err
    assert tree(target) == before_target and tree(synthetic_results.out) == before_out


@pytest.mark.parametrize("sql, named", [
    ("attach ':memory:' as m", "ATTACH is refused"),
    ("set enable_external_access = true", "SET is refused"),
    ("reset lock_configuration", "RESET is refused"),
    ("pragma threads = 1", "PRAGMA threads is refused"),
    ("pragma import_database('x')", "PRAGMA import_database is refused"),
    ("install httpfs", "INSTALL is refused"),
    ("load parquet", "LOAD is refused"),
    ("use memory", "USE is refused"),
    ("insert into weights select * from weights", "INSERT is refused"),
    ("create view v as select 1", "CREATE is refused"),
    ("with x as (insert into weights select * from weights returning *) select * from x",
     "INSERT (inside a WITH) is refused"),
])
def test_statements_that_change_state_are_refused_naming_them(synthetic_results, capsys, sql, named):
    assert named in refused(capsys, sql, "--out", str(synthetic_results.out))


def test_connect_gives_the_same_views_and_restrictions(synthetic_results, tmp_path):
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    (allowed / "a.csv").write_text("x\n7\n")
    with query.connect(synthetic_results.out, allow=[allowed]) as con:
        frame = con.sql("pivot weights on method using first(back_physical) group by participant").df()
        assert len(frame) == pd.read_parquet(synthetic_results.out / "weights.parquet").participant.nunique()
        assert con.sql(f"select x from read_csv('{allowed}/a.csv')").fetchall() == [(7,)]
        assert con.execute("select count(*) from weights").fetchall()[0][0] > 0
        for sql in (f"copy (select 1) to '{allowed}/b.csv'", "attach ':memory:' as m", "set threads = 1"):
            with pytest.raises(InputError, match="is refused"):
                con.sql(sql)
            with pytest.raises(InputError, match="is refused"):
                con.execute(sql)
        with pytest.raises(duckdb.PermissionException):
            con.sql(f"select * from read_csv('{tmp_path}/other.csv')")
        # the settings themselves are locked: not even the raw DuckDB connection can undo them
        with pytest.raises(duckdb.InvalidInputException, match="locked"):
            con.duckdb.execute("set enable_external_access = true")
    assert sorted(p.name for p in allowed.iterdir()) == ["a.csv"]


def test_dictionary_columns_are_enums_in_dictionary_order(tmp_path):
    """Generic: any Parquet column stored as an Arrow dictionary of strings, in any table."""
    out = tmp_path / "out"
    out.mkdir()
    order = ["paper", "maxent", "random"]  # not alphabetical; "random" is never used
    method = pa.DictionaryArray.from_arrays(pa.array([1, 0, 1], pa.int8()), pa.array(order),
                                            ordered=True)
    pq.write_table(pa.table({"method": method, "x": [1, 2, 3]}), out / "scores.parquet")
    # participant folders: one view over two files whose dictionaries differ
    for person, values, codes in (("P01", ["canonical"], [0]), ("P02", ["actual", "canonical"], [0, 1])):
        (out / person).mkdir()
        table = pa.table({"participant": [person] * len(codes), "task": pa.DictionaryArray.from_arrays(
            pa.array(codes, pa.int32()), pa.array(values))})
        pq.write_table(table.replace_schema_metadata(
            {b"pipeline.provenance": json.dumps({"stage": "segment"}).encode()}),
            out / person / "both.steps.parquet")
    con = query.connect(out)
    types = dict(con.sql("describe scores").fetchall()[i][:2] for i in range(2))
    assert types == {"method": "ENUM('paper', 'maxent', 'random')", "x": "BIGINT"}
    assert [r[0] for r in con.sql("select method from scores order by method").fetchall()] == \
        ["paper", "maxent", "maxent"]
    frame = con.sql("select * from scores").df()
    assert frame.method.dtype == "category" and frame.method.cat.categories.tolist() == order
    steps = dict((r[0], r[1]) for r in con.sql("describe steps").fetchall())
    assert steps["task"] == "ENUM('canonical', 'actual')"  # first seen first, then the new ones
    assert con.sql("select participant, task from steps order by all").fetchall() == [
        ("P01", "canonical"), ("P02", "canonical"), ("P02", "actual")]  # in the ENUM's order


def test_arrow_schema_is_read_as_pyarrow_reads_it(tmp_path):
    """The footer's ARROW:schema is decoded without pyarrow: names and dictionary columns agree."""
    table = pa.table({
        "s": pa.array(["x", "y"]).dictionary_encode(), "i": pa.array([1, 2]).dictionary_encode(),
        "l": pa.array(["x", "y"], pa.large_string()).dictionary_encode(), "plain": ["a", "b"],
        "nested": [[1], [2]], "struct": [{"q": 1}, {"q": 2}], "ünïcode name": [1.0, 2.0]})
    path = tmp_path / "mixed.parquet"
    pq.write_table(table, path)
    value = pq.read_metadata(path).metadata[b"ARROW:schema"]
    assert arrow_schema.arrow_fields(value) == [
        ("s", True), ("i", False), ("l", True), ("plain", False), ("nested", False),
        ("struct", False), ("ünïcode name", False)]
    # lists of dictionaries, durations and the field metadata (the declared categories)
    flags = pa.array([["b"], []], pa.list_(pa.dictionary(pa.int32(), pa.string())))
    typed = pa.table({"flags": flags, "d": pa.array([1, None], pa.duration("ns")), "plain": ["a", "b"]})
    typed = typed.cast(typed.schema.set(0, typed.schema.field("flags").with_metadata(
        {"categories": '["a", "b"]', "description": "what"})))
    pq.write_table(typed, path)
    value = pq.read_metadata(path).metadata[b"ARROW:schema"]
    infos = arrow_schema.field_infos(value)
    assert [(f.name, f.kind) for f in infos] == [("flags", "list<dictionary>"), ("d", "duration"),
                                                 ("plain", "")]
    assert infos[0].categories == ["a", "b"] and infos[0].metadata["description"] == "what"
    assert infos[2].categories is None


def test_a_query_loads_neither_pyarrow_nor_pandas(synthetic_results, tmp_path):
    """What a short query costs is DuckDB's: pyarrow, numpy and pandas stay unloaded, though every
    table has categoricals (their declared values are read from the fields' metadata, decoded
    without pyarrow); a foreign dictionary column without them is read with pyarrow."""
    import shutil
    import subprocess
    import sys

    out = tmp_path / "results"
    shutil.copytree(synthetic_results.out, out)
    code = ("import sys; from pipeline.report import query; "
            "r = query.run_query('select method, count(*) from predictions group by 1', "
            f"out={str(out)!r}); "
            "assert r.total_rows > 0; print(sorted(m for m in ('pyarrow', 'numpy', 'pandas', 'matplotlib') "
            "if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
