"""Questionnaire and demonstration readers: tidy tables, PII dropped, precise errors."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from pipeline.join.demonstrations import read_published_demonstrations, read_session_demonstration
from pipeline.join.questionnaire import IDENTIFYING_COLUMNS, parse_rating, read_questionnaire
from pipeline.model.errors import InputError
from pipeline.simulate.study import simulate_participants, write_qualtrics_export


@pytest.fixture()
def export(tmp_path, study) -> Path:
    path = tmp_path / "survey.csv"
    write_qualtrics_export(path, study, simulate_participants(study, 3, seed=0))
    return path


def edit_cell(path: Path, data_row: int, column: str, value: str) -> None:
    rows = list(csv.reader(path.open(newline="")))
    rows[3 + data_row][rows[0].index(column)] = value
    with path.open("w", newline="") as handle:
        csv.writer(handle).writerows(rows)


def test_rating_labels():
    assert parse_rating("1 (No effort at all)") == 1
    assert parse_rating("7 (A lot of effort)") == 7
    assert parse_rating("4") == 4 and parse_rating(" 5 ") == 5
    assert parse_rating("lots") is None and parse_rating("4.5") is None


def test_published_export(study, study_data):
    q = read_questionnaire(study_data / "survey_data.csv", study)
    assert len(q.participants) == 19 and q.participants[0] == "P04" and "P15" not in q.participants
    assert len(q.ratings) == 19 * 14
    p04 = q.ratings[(q.ratings.participant == "P04") & (q.ratings.task == "actual")]
    # P04 rated "insert main wing" physical 4 (Q14_1), mental 2 (Q15_1), familiarity 5
    assert p04.iloc[0][["physical", "mental", "familiarity"]].tolist() == [4, 2, 5]
    assert set(q.explanations.question_id) == {"Q9", "Q11", "Q12", "Q16", "Q18", "Q19"}
    for table in (q.ratings, q.explanations):
        assert not set(table.columns) & IDENTIFYING_COLUMNS


def test_identifying_values_never_reach_the_tables(study, export):
    q = read_questionnaire(export, study)
    text = q.ratings.to_csv() + q.explanations.to_csv()
    for leaked in ("192.0.2.", "example.invalid", "Doe", "R_synthetic", "34.0224", "ext-1"):
        assert leaked not in text


@pytest.mark.parametrize("value, message", [
    ("0", "rating 0 outside 1-7"),
    ("8", "rating 8 outside 1-7"),
    ("", "missing physical rating"),
    ("a lot", "expected a rating 1-7, got 'a lot'"),
])
def test_bad_rating_names_participant_column_and_value(study, export, value, message):
    edit_cell(export, 1, "Q14_5", value)
    with pytest.raises(InputError) as err:
        read_questionnaire(export, study)
    assert err.value.file == str(export)
    assert "participant P02" in err.value.where and "column Q14_5" in err.value.where
    assert message in err.value.message


def test_duplicate_and_missing_participant(study, export, tmp_path):
    edit_cell(export, 2, "Q1", "1")
    with pytest.raises(InputError, match="participant P01, column Q1: duplicated participant"):
        read_questionnaire(export, study)
    rows = list(csv.reader(export.open(newline="")))
    k = rows[0].index("Q1")
    with (tmp_path / "no_id.csv").open("w", newline="") as handle:
        csv.writer(handle).writerows([r[:k] + r[k + 1:] for r in rows])
    with pytest.raises(InputError, match="column Q1: participant id column"):
        read_questionnaire(tmp_path / "no_id.csv", study)


def test_not_a_qualtrics_export(study, tmp_path):
    path = tmp_path / "plain.csv"
    path.write_text("Q1,Q7_1\n4,3\n5,2\n")
    with pytest.raises(InputError, match="ImportId"):
        read_questionnaire(path, study)


def test_published_demonstrations(study, study_data):
    participants = read_questionnaire(study_data / "survey_data.csv", study).participants
    demos = read_published_demonstrations(study_data / "complex_demos.csv", study.actual,
                                          participants)
    assert len(demos) == 19 * 17 and set(demos.source) == {"published"}
    p04 = demos[demos.participant == "P04"].action_id.tolist()
    assert p04[:3] == [1, 3, 5] and p04[-1] == 7


def test_infeasible_published_demo_names_everything(study, tmp_path):
    path = tmp_path / "canonical.csv"
    path.write_text("\n".join(["0,3", "3,0", "1,1", "4,4", "2,2", "5,5"]) + "\n")
    with pytest.raises(InputError) as err:
        read_published_demonstrations(path, study.canonical, ["P01", "P02"])
    assert err.value.where == "participant P02, step 0, action 3 'screw long bolt'"
    assert "needs 'insert long bolt into large box' done" in err.value.message


def test_session_csv_by_name_or_id_with_times(study, tmp_path):
    path = tmp_path / "canonical.csv"
    path.write_text("step,action,t_start,t_end\n1,insert long bolt into large box,0.5,3.0\n"
                    "2,3,3.5,6\n3,1,7,9\n4,screw short bolt,9.5,12\n5,2,13,15\n6,5,16,18.5\n")
    demo = read_session_demonstration(path, study.canonical, "P07")
    assert demo.action_id.tolist() == [0, 3, 1, 4, 2, 5]
    assert demo.step.tolist() == list(range(6))
    assert demo.t_end.tolist()[-1] == 18.5 and set(demo.source) == {"annotation"}


@pytest.mark.parametrize("body, where, message", [
    ("step,action\n0,insert bolt\n", "line 2, participant P07, column action",
     "unknown action 'insert bolt'"),
    ("step,action\n0,0\n1,4\n", "participant P07, step 1, action 4 'screw short bolt'",
     "needs 'insert short bolt into small box' done"),
    ("step,action,t_start\n0,0,soon\n", "line 2, column t_start", "expected seconds"),
    ("action\n0\n", "header", "missing column 'step'"),
])
def test_session_csv_errors(study, tmp_path, body, where, message):
    path = tmp_path / "demo.csv"
    path.write_text(body)
    with pytest.raises(InputError) as err:
        read_session_demonstration(path, study.canonical, "P07")
    assert err.value.where == where and message in err.value.message
