"""participants.parquet: every non-identifying questionnaire answer, typed and labelled
(issue 20, section 1)."""

from __future__ import annotations

import csv
import json

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.cli import main
from pipeline.join import read_questionnaire
from pipeline.model.errors import InputError
from pipeline.simulate.study import simulate_participants, write_qualtrics_export

SURVEY = "survey_data.csv"


def export_columns(path) -> list[str]:
    with open(path, newline="", encoding="utf-8-sig") as handle:
        return next(csv.reader(handle))


def test_every_export_column_is_in_a_table_or_declared_excluded(study, published_results, study_data):
    """The done-when check: each column of the published export reaches some output table
    (by its column id: an answer's Qualtrics id in participants' field metadata, a rating's
    via the study file's mapping in ratings, an explanation's question_id) or the study file
    declares it identifying or administrative."""
    out = published_results.out
    q = study.questionnaire
    participants = pq.read_schema(out / "participants.parquet")
    in_participants = {f.metadata[b"qualtrics_id"].decode() for f in participants
                       if f.metadata and b"qualtrics_id" in f.metadata}
    ratings = pd.read_parquet(out / "ratings.parquet")
    rated = ratings.groupby(["task", "action_id"]).count()  # non-null values per rating kind
    in_ratings = {column for task, action, kind, column in study.rating_columns()
                  if rated.loc[(task.key, action.id), kind] == 19}
    in_explanations = set(pd.read_parquet(out / "explanations.parquet").question_id)
    participant_ids = set(pd.read_parquet(out / "participants.parquet").participant)
    excluded = set(q.identifying_columns) | set(q.administrative_columns)
    unaccounted = [c for c in export_columns(study_data / SURVEY)
                   if c not in in_participants | in_ratings | in_explanations | excluded
                   and not (c == q.participant_column and len(participant_ids) == 19)]
    assert unaccounted == []
    # the answers named in the issue are in the table
    for column in ("Q2", "Q3", "Q4", "Q5", "Q10_1", "Q10_4", "Q17_1", "Q17_4", "Q20", "Q21"):
        assert column in in_participants


def test_one_row_per_participant_typed_as_declared(study, published_results):
    path = published_results.out / "participants.parquet"
    schema = pq.read_schema(path)
    frame = pd.read_parquet(path)
    assert len(frame) == 19 and frame.participant.is_unique and frame.participant.iloc[0] == "P04"
    # the declared natural order, as in every other table, not the export's rows (P23 before P22)
    ids = list(frame.participant.cat.categories)
    assert ids == sorted(ids, key=lambda p: int(p[1:])) == list(
        pd.read_parquet(published_results.out / "weights.parquet").participant.cat.categories)
    assert (frame.participant < "P23").sum() == 18
    assert schema.names == ["participant", *(a.name for a in study.questionnaire.answers)]
    by_name = {a.name: a for a in study.questionnaire.answers}
    for field in schema:
        if field.name == "participant":
            continue
        answer, meta = by_name[field.name], {k.decode(): v.decode() for k, v in field.metadata.items()}
        assert meta["qualtrics_id"] == answer.column and meta["kind"] == answer.kind
        if answer.kind == "likert":
            assert field.type == pa.int64() and meta["scale"] == "1-7"
            assert str(frame[field.name].dtype) in {"int64", "Int64", "float64"}
            values = frame[field.name].dropna()
            assert values.between(1, 7).all() and len(values)
        elif answer.kind == "choice":
            assert pa.types.is_dictionary(field.type) and field.type.ordered
            assert json.loads(meta["choices"]) == list(answer.choices)
            dtype = frame[field.name].dtype
            assert isinstance(dtype, pd.CategoricalDtype) and dtype.ordered
            assert list(dtype.categories) == list(answer.choices)  # unused choices too
        else:
            assert field.type == pa.string()
    # names carry the task where the blocks repeat a question
    assert {"canonical_factor_physical_effort", "actual_factor_physical_effort"} <= set(schema.names)
    p04 = frame.set_index("participant").loc["P04"]
    assert p04.gender in {"Male", "Female"} and p04.canonical_factor_physical_effort in {"Yes", "No"}
    # ordered: an analyst can compare experience levels
    assert (frame.diy_assemblies >= "1-3 assemblies").any()


def test_simulated_study_reproduced_has_participants(synthetic_results, study):
    frame = pd.read_parquet(synthetic_results.out / "participants.parquet")
    assert len(frame) == 6 and list(frame.columns)[1:] == [a.name for a in study.questionnaire.answers]
    assert isinstance(frame.canonical_factor_mental_effort.dtype, pd.CategoricalDtype)
    assert frame.task_similarity.notna().all() and frame.gender.notna().all()
    # seeded: the same seed writes the same answers
    again = simulate_participants(study, 6, seed=7)
    assert [p.answers["Q2"] for p in again] == frame.gender.astype(str).tolist()


def test_query_selects_participants(published_results, capsys, tmp_path):
    out = str(published_results.out)
    assert main(["query", "select * from participants", "--out", out]) == 0
    printed = capsys.readouterr().out
    assert "19 rows" in printed  # 23 columns squeezed into the terminal; every value in the CSV
    assert main(["query", "select * from participants", "--out", out,
                 "--csv", str(tmp_path / "p.csv")]) == 0
    exported = pd.read_csv(tmp_path / "p.csv")
    assert len(exported) == 19 and list(exported.columns) == pq.read_schema(
        published_results.out / "participants.parquet").names
    assert main(["query", "select gender, count(*) as n from participants group by gender "
                 "order by gender", "--out", out, "--csv", str(tmp_path / "g.csv")]) == 0
    counts = pd.read_csv(tmp_path / "g.csv").set_index("gender").n
    assert counts.to_dict() == {"Female": 7, "Male": 12}  # the README's 12 M / 7 F


@pytest.fixture()
def export(tmp_path, study):
    path = tmp_path / "survey.csv"
    write_qualtrics_export(path, study, simulate_participants(study, 3, seed=0))
    return path


def rewrite(path, change) -> None:
    rows = list(csv.reader(path.open(newline="")))
    change(rows)
    with path.open("w", newline="") as handle:
        csv.writer(handle).writerows(rows)


def test_numeric_codes_are_read_through_the_mapping(study, export, tmp_path):
    labels = read_questionnaire(export, study).answers
    choices = {a.column: a for a in study.questionnaire.answers if a.kind == "choice"}

    def to_codes(rows):
        for k, name in enumerate(rows[0]):
            if name in choices:
                for row in rows[3:]:
                    if row[k]:
                        row[k] = str(choices[name].codes[choices[name].choices.index(row[k])])
    rewrite(export, to_codes)
    codes = read_questionnaire(export, study).answers
    assert codes.to_pylist() == labels.to_pylist()


def test_numeric_codes_without_declared_codes_are_refused(study, export):
    import dataclasses

    answers = tuple(dataclasses.replace(a, codes=()) if a.column == "Q3" else a
                    for a in study.questionnaire.answers)
    bare = dataclasses.replace(study, questionnaire=dataclasses.replace(study.questionnaire,
                                                                        answers=answers))
    choices = {a.column: a for a in answers if a.kind == "choice"}
    rewrite(export, lambda rows: [row.__setitem__(k, "1") for k, name in enumerate(rows[0])
                                  if name in choices for row in rows[3:]])
    with pytest.raises(InputError, match="column Q3: choices written as numeric codes"):
        read_questionnaire(export, bare)


def test_pipeline_run_and_study_run_write_participants(study, tmp_path):
    """Per session (`pipeline run`: OUT/<P>/participants.parquet, that participant's row) and
    at study level (`study run`: OUT/study/, everyone's rows, still typed and labelled)."""
    from tests.builders import annotated_sessions
    from tests.helpers import run_cli

    people = annotated_sessions(study, tmp_path, 3, seed=4, only=2)
    out = tmp_path / "out"
    run_cli("run", tmp_path / "sessions" / "P01", "--out", out, "--trials", "2")
    one = pq.read_table(out / "P01" / "participants.parquet")
    assert one.column("participant").to_pylist() == ["P01"]
    assert one.schema.field("gender").metadata[b"qualtrics_id"] == b"Q2"
    run_cli("study", "run", tmp_path / "sessions", "--out", out, "--trials", "2")
    path = out / "study" / "participants.parquet"
    frame = pd.read_parquet(path)
    assert frame.participant.tolist() == ["P01", "P02"]
    assert frame.gender.astype(str).tolist() == [p.answers["Q2"] for p in people[:2]]
    for answer in study.questionnaire.answers:
        field = pq.read_schema(path).field(answer.name)
        assert field.metadata[b"qualtrics_id"].decode() == answer.column
        if answer.kind == "choice":  # each session's file kept only its choices; re-encoded whole
            assert list(frame[answer.name].dtype.categories) == list(answer.choices)
            assert frame[answer.name].dtype.ordered


def test_the_writer_enforces_the_answer_contract(study, export, tmp_path):
    """write_table checks an answers table as it checks the others: the declared leading column,
    each answer field's kind and Qualtrics id, choices only from the declared ones."""
    from pipeline.io.tables import SchemaViolation, write_table

    table = read_questionnaire(export, study).answers
    write_table(table, "participants", tmp_path / "ok.parquet")
    assert pq.read_schema(tmp_path / "ok.parquet").field("gender").type.ordered
    bare = table.schema.field("gender").with_metadata({"description": "no id"})
    with pytest.raises(SchemaViolation, match="'gender' lacks its kind or qualtrics_id"):
        write_table(table.set_column(1, bare, table.column("gender")), "participants", tmp_path / "x.parquet")
    odd = pa.array(["Robot"] * table.num_rows, pa.string())
    with pytest.raises(SchemaViolation, match="'gender' holds undeclared choices"):
        write_table(table.set_column(1, table.schema.field("gender").with_type(pa.string()), odd),
                    "participants", tmp_path / "x.parquet")
    with pytest.raises(SchemaViolation, match="expected an Arrow table"):
        write_table(table.to_pandas(), "participants", tmp_path / "x.parquet")
    with pytest.raises(SchemaViolation, match="expected \\['participant'\\] first"):
        write_table(table.drop_columns(["participant"]), "participants", tmp_path / "x.parquet")
    assert not (tmp_path / "x.parquet").exists()


def test_answers_leave_every_other_draw_as_it_was(study):
    """The answers come from a stream of their own: participants drawn one after another from one
    generator get the same weights, ratings and demonstrations with or without declared answers."""
    import dataclasses

    import numpy as np

    from pipeline.simulate.study import simulate_participant

    bare = dataclasses.replace(study, questionnaire=dataclasses.replace(study.questionnaire, answers=()))
    def three(declared):  # one generator for all three, as a test or a notebook draws them
        rng = np.random.default_rng(5)
        return [simulate_participant(declared, n, rng) for n in (1, 2, 3)]

    with_answers, without = three(study), three(bare)
    assert all(p.answers for p in with_answers) and not any(p.answers for p in without)
    for a, b in zip(with_answers, without, strict=True):
        assert np.array_equal(a.weights, b.weights) and a.sequences == b.sequences
        assert all(np.array_equal(a.ratings[k], b.ratings[k]) for k in a.ratings)
