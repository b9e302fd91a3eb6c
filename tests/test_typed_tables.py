"""The typed-table rules (issue 20 §2, pipeline/io/typed.py), checked over every table the
pipeline writes: a session's (`pipeline run`), a study's (`study reproduce`, with `adaptive`'s
hyperparameters), the simulator's truth and `study run`'s status. Each rule comes from the
table's schema in `schemas/arrow/`, so a new column is checked as it is declared.

- categoricals are ordered Arrow dictionaries whose values are the declared ones, in the declared
  order; pandas reads ordered categoricals, `pipeline query` ENUMs of the same values;
- times are `timestamp[ns, UTC]` and durations `duration[ns]`, consistent with the video seconds;
- an action's name sits beside its id, each id naming the study's action of that id;
- every integer has a concept, and each concept one Arrow type and one pandas dtype everywhere.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.io import typed
from pipeline.io.tables import table_spec, write_table
from pipeline.jobs.outcome import Outcome
from pipeline.jobs.reproduce import load_published_study, locate_inputs, write_study_tables
from pipeline.jobs.status import status_frame
from pipeline.model.schemas import schema_dir
from pipeline.report import query
from pipeline.transfer.adaptive import AdaptiveConfig
from pipeline.transfer.stage import TransferConfig, transfer_study

TABLES = sorted(p.stem for p in (schema_dir() / "arrow").glob("*.json"))
TINY = AdaptiveConfig(temperatures=(30.0,), prior_widths=(0.5, 2.0), per_scale=4, scales=(1.0,))


@pytest.fixture(scope="module")
def written(study, session_run, synthetic_results, tmp_path_factory) -> dict[str, list[Path]]:
    """Every Parquet table of the fixtures' output folders, by the table its schema names."""
    root = tmp_path_factory.mktemp("typed")
    joined = load_published_study(study, locate_inputs(synthetic_results.data))
    tables = transfer_study(study, joined, TransferConfig(trials=2, adaptive=TINY))
    write_study_tables(root / "adaptive", joined, tables, record={"stage": "study reproduce"})
    start = dt.datetime(2026, 5, 1, 9, 0, tzinfo=dt.UTC)
    records = [Outcome("P03", "P03", "canonical", "detect", "done", start=start,
                          end=start + dt.timedelta(seconds=2.5), worker="tcp://127.0.0.1:1", cpu_s=2.0),
               Outcome(None, None, None, "study", "not run", error="a session failed")]
    write_table(status_frame(records), "status", root / "status.parquet", provenance={"stage": "study run"})
    found: dict[str, list[Path]] = {}
    for folder in (session_run.out, synthetic_results.out, synthetic_results.data, root):
        for path in sorted(folder.rglob("*.parquet")):
            name = (pq.read_schema(path).metadata or {}).get(b"table", b"").decode()
            found.setdefault(name, []).append(path)
    return found


def _spec_columns(name: str, schema: pa.Schema) -> list[dict]:
    """The declared columns, and for an answers table its study-declared ones from the fields."""
    columns = list(table_spec(name)["columns"])
    for field in list(schema)[len(columns):]:
        meta = {k.decode(): v.decode() for k, v in (field.metadata or {}).items()}
        kind = meta["kind"]
        columns.append({"name": field.name, "type": {"likert": "int64", "text": "string"}.get(
            kind, typed.DICTIONARY_TYPE), **({"concept": "rating"} if kind == "likert" else {}),
            **({"choices": json.loads(meta["choices"])} if kind == "choice" else {})})
    return columns


def test_every_table_is_written_somewhere(written):
    assert sorted(n for n in written if n) == TABLES


def _declared(spec: dict, table: pa.Table, study) -> list[str] | None:
    """The values a categorical must hold, in order, where the rule fixes them."""
    if "categories" in spec:
        return list(typed.categories()[spec["categories"]])
    if "choices" in spec:
        return spec["choices"]
    if spec.get("order") == "natural":
        present = {v for v in table.column(spec["name"]).cast(pa.string()).to_pylist() if v is not None}
        return sorted(present, key=typed.natural_key)
    return None


def _task_actions(study, task: str | None) -> list[str]:
    tasks = [study.tasks[task]] if task else list(study.tasks.values())
    return [a.name for t in tasks for a in t.actions]


@pytest.mark.parametrize("name", TABLES)
def test_categoricals_are_ordered_dictionaries(written, study, name):
    for path in written[name]:
        table = pq.read_table(path)
        frame = pd.read_parquet(path)
        columns = _spec_columns(name, table.schema)
        assert table.schema.names == [c["name"] for c in columns], path
        for spec in columns:
            if spec["type"] not in (typed.DICTIONARY_TYPE, f"list<{typed.DICTIONARY_TYPE}>"):
                continue
            field = table.schema.field(spec["name"])
            kind = field.type.value_type if pa.types.is_list(field.type) else field.type
            where = f"{path}: {field.name}"
            assert pa.types.is_dictionary(kind) and kind.ordered, where
            assert pa.types.is_string(kind.value_type), where
            values = [c.dictionary.to_pylist() for c in (
                [ch.values for ch in table.column(field.name).chunks] if pa.types.is_list(field.type)
                else table.column(field.name).chunks)]
            values = values[0] if values else []
            assert json.loads(field.metadata[b"categories"]) == values, where
            declared = _declared(spec, table, study)
            if declared is not None:
                assert values == declared, where
            if field.name == "task" or field.name == "recording":
                assert values == [t for t in study.tasks if t in values], where  # the study's order
            if spec.get("order") in ("action_id", "true_action_id", "predicted_action_ids"):
                names = _task_actions(study, None)
                assert values == sorted(values, key=names.index), where  # the task's order
            if not pa.types.is_list(field.type):
                dtype = frame[field.name].dtype
                assert isinstance(dtype, pd.CategoricalDtype) and dtype.ordered, where
                assert list(dtype.categories) == values, where


def _pairs(table: pa.Table, ids: str, names: str) -> list[tuple[str | None, int, str]]:
    tasks = (table.column("task").cast(pa.string()).to_pylist() if "task" in table.column_names
             else [None] * table.num_rows)
    found = []
    for task, i, n in zip(tasks, table.column(ids).to_pylist(), table.column(names).cast(
            pa.list_(pa.string()) if pa.types.is_list(table.schema.field(names).type) else pa.string())
            .to_pylist(), strict=True):
        for one_id, one_name in (zip(i, n, strict=True) if isinstance(i, list) else [(i, n)]):
            found.append((task, one_id, one_name))
    return found


@pytest.mark.parametrize("name", TABLES)
def test_actions_appear_as_id_and_name(written, study, name):
    columns = {c["name"]: c for c in table_spec(name)["columns"]}
    named = {c: spec["order"] for c, spec in columns.items()
             if spec.get("order") in ("action_id", "true_action_id", "predicted_action_ids")}
    # wherever an action id is, its name is beside it, named after it
    for column in columns:
        if column.endswith("action_id") or column.endswith("action_ids"):
            assert column in named.values(), f"{name}: {column} has no name beside it"
    for path in written[name]:
        table = pq.read_table(path)
        for names, ids in named.items():
            for task, i, n in _pairs(table, ids, names):
                spec = study.tasks[task] if task else study.actual
                assert spec.actions[i].name == n, f"{path}: {ids} {i} is '{n}'"


@pytest.mark.parametrize("name", TABLES)
def test_times_are_typed(written, name):
    columns = {c["name"]: c for c in table_spec(name)["columns"]}
    for path in written[name]:
        table = pq.read_table(path)
        frame = pd.read_parquet(path)
        for column, spec in columns.items():
            kind = table.schema.field(column).type
            if spec["type"].startswith("timestamp"):
                assert kind == pa.timestamp("ns", tz="UTC"), f"{path}: {column}"
                assert str(frame[column].dtype) == "datetime64[ns, UTC]"
            if spec["type"].startswith("duration"):
                assert kind == pa.duration("ns"), f"{path}: {column}"
        if {"start_time", "t_start"} <= set(columns):  # the UTC times count the video seconds
            for _, rows in frame.dropna(subset=["start_time"]).groupby("task"):  # one recording each
                first = rows.start_time - pd.to_timedelta(rows.t_start, unit="s")
                assert (first - first.iloc[0]).abs().max() <= pd.Timedelta(microseconds=1), path
                assert ((rows.end_time - rows.start_time) == rows.duration).all(), path
        if "time" in columns:
            assert (frame.time.astype("int64") == frame.t_ns).all(), path


def test_one_integer_type_per_concept(written):
    """Every integer declares its concept; a column name has one concept in every table; each
    concept is one Arrow type and one pandas dtype wherever it is (typed.PANDAS_INTEGERS)."""
    concept_of: dict[str, str] = {}
    seen: dict[str, set[tuple[str, str]]] = {}
    for name in TABLES:
        for path in written[name]:
            table, frame = pq.read_table(path), pd.read_parquet(path)
            for spec in _spec_columns(name, table.schema):
                if spec["type"] != "int64":
                    continue
                column = spec["name"]
                assert "concept" in spec, f"{name}.{column} declares no concept"
                assert concept_of.setdefault(column, spec["concept"]) == spec["concept"], column
                seen.setdefault(spec["concept"], set()).add(
                    (str(table.schema.field(column).type), str(frame[column].dtype)))
    assert seen == {concept: {("int64", dtype)} for concept, dtype in typed.PANDAS_INTEGERS.items()}


def test_query_reads_categoricals_as_enums_in_order(written):
    """`pipeline query` (and connect()) over a study folder: ENUMs in the declared order, without
    pyarrow reading the dictionaries (the values are in the field metadata); durations as
    INTERVALs; weights_long beside weights."""
    folder = written["hyperparameters"][0].parent
    con = query.connect(folder)
    types = dict(con.sql("select column_name, column_type from (describe predictions)").fetchall())
    methods = typed.categories()["method"]
    assert types["method"] == "ENUM(" + ", ".join(f"'{m}'" for m in methods) + ")"
    assert types["predicted_actions"].endswith("[]") and types["predicted_actions"].startswith("ENUM(")
    catalog = query.catalog(folder)
    assert all(v.categories for v in catalog.views if v.dictionary_columns)
    long = con.sql("select method, feature, count(*) from weights_long group by all order by all").fetchall()
    weights = con.sql("select count(*) from weights").fetchall()[0][0]
    assert sum(n for *_, n in long) == 6 * weights
    assert [f for m, f, _ in long if m == "paper"] == list(typed.categories()["feature"])


def test_the_writer_refuses_what_breaks_the_rules(tmp_path):
    """An undeclared method, an id naming two actions: refused at write, nothing written."""
    from pipeline.io.tables import SchemaViolation

    frame = pd.DataFrame({"participant": ["P10", "P2"], "method": ["paper", "maxent"], "step": [0, 1],
                          "true_action_id": [1, 0], "true_action": ["b", "a"],
                          "predicted_action_ids": [[0, 1], [0]], "predicted_actions": [["a", "b"], ["a"]],
                          "accuracy": [0.5, 1.0], "q_values": [None, [1.0]]})
    write_table(frame, "predictions", tmp_path / "ok.parquet")
    back = pd.read_parquet(tmp_path / "ok.parquet")
    assert list(back.participant.cat.categories) == ["P2", "P10"] and back.true_action.cat.ordered
    for column, value, message in (("method", ["paper", "guess"], "'guess'"),
                                   ("true_action", ["b", "b"], "'b' has ids 1 and 0"),
                                   ("predicted_actions", [["a", "b"], ["b"]], "id 0 names both")):
        with pytest.raises(SchemaViolation, match=message):
            write_table(frame.assign(**{column: value}), "predictions", tmp_path / "bad.parquet")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ok.parquet"]
