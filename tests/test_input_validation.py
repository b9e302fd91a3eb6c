"""Issue 9, defects 2, 6, 8, 9, 14 and 15: inputs the pipeline used to accept (or crash on)
that are now refused with one line, and errors that are no longer hidden.

The broad sweep over every input is `tests/test_bad_inputs.py`; these tests pin each defect.
"""

from __future__ import annotations

import copy
import csv
import math
import tomllib
from pathlib import Path

import jsonschema
import pandas as pd
import pytest
import tomli_w

from pipeline.cli import main
from pipeline.io.mcap_rewrite import json_channel, rewrite_mcap
from pipeline.io.mcap_video import iter_video_messages
from pipeline.io.schemas import load_json_schema
from pipeline.jobs import session as jobs_session
from pipeline.join.demonstrations import read_published_demonstrations, read_session_demonstration
from pipeline.join.questionnaire import read_questionnaire
from pipeline.model.errors import InputError
from pipeline.model.names import is_name
from pipeline.model.session import load_session
from pipeline.model.study import load_study, parse_study
from pipeline.segment.corrections import parse_corrections
from pipeline.simulate.study import simulate_participants, simulate_study, write_qualtrics_export
from tests.helpers import ROOT, base_document
from tests.video_fixtures import write_video

STUDY_TOML = ROOT / "sessions" / "study.toml"


def rows_of(path: Path) -> list[list[str]]:
    with path.open(newline="", encoding="utf-8-sig") as handle:
        return list(csv.reader(handle))


def write_rows(path: Path, rows: list[list[str]]) -> Path:
    with path.open("w", newline="") as handle:
        csv.writer(handle).writerows(rows)
    return path


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith("error: ") and "\n" not in err, captured.err
    assert "Traceback" not in captured.err + captured.out
    return err


@pytest.fixture()
def export(tmp_path: Path, study) -> Path:
    path = tmp_path / "survey.csv"
    write_qualtrics_export(path, study, simulate_participants(study, 3, seed=0))
    return path


# ------------------------------------------------------------- 6: names that become paths


def escaping_study(tmp_path: Path, key: str = "../../ESCAPED") -> Path:
    """The real study with the canonical task renamed `key` everywhere."""
    document = base_document()
    document["tasks"] = {key if k == "canonical" else k: v for k, v in document["tasks"].items()}
    document["rig"]["tasks"] = {key if k == "canonical" else k: v
                                for k, v in document["rig"]["tasks"].items()}
    document["canonical_task"] = key
    for item in document["questionnaire"]["explanations"]:
        item["task"] = key if item["task"] == "canonical" else item["task"]
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "study.toml"
    path.write_text(tomli_w.dumps(document))
    return path


@pytest.mark.parametrize("key", ["../../ESCAPED", "canonical\n", "a/b", ".hidden", ""])
def test_task_key_must_be_a_name(tmp_path, key):
    with pytest.raises(InputError) as err:
        load_study(escaping_study(tmp_path, key))
    assert err.value.where in ("tasks", "rig.tasks") and repr(key) in err.value.message


def test_escaping_task_key_writes_nothing_outside_out(tmp_path, capsys):
    study_toml = escaping_study(tmp_path / "conf")
    session = tmp_path / "deep" / "er" / "P01"
    session.mkdir(parents=True)
    write_video(session / "c.mp4", frames=10)
    (session / "session.toml").write_text(
        'participant = "P01"\n[recordings."../../ESCAPED"]\nvideo = "c.mp4"\n')
    before = sorted(tmp_path.rglob("*"))
    err = one_line_error(capsys, ["ingest", str(session), "--out", str(tmp_path / "deep" / "out"),
                                  "--study", str(study_toml)])
    assert "study.toml: rig.tasks: key '../../ESCAPED': expected letters, digits" in err
    assert sorted(tmp_path.rglob("*")) == before


@pytest.mark.parametrize("participant", ["P01\n", "../P01", "P 01", "-P01", "P" * 65, "P01\r"])
def test_participant_id_is_matched_in_full(study, tmp_path, participant):
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "c.csv").write_text("step,action\n")
    (folder / "session.toml").write_text(tomli_w.dumps(
        {"participant": participant, "recordings": {"canonical": {"demonstration": "c.csv"}}}))
    with pytest.raises(InputError) as err:
        load_session(folder, study)
    assert err.value.where == "participant" and repr(participant) in err.value.message
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("fmt", ["../P{:02d}", "P{:02d}\n", "P {}", "P{:q}", "P{1}", "{x}"])
def test_participant_format_must_make_names(fmt):
    document = base_document()
    document["questionnaire"]["participant_format"] = fmt
    with pytest.raises(InputError) as err:
        parse_study(document, "study.toml")
    assert err.value.where == "questionnaire.participant_format"


@pytest.mark.parametrize("value", ["P01", "p-1", "A_b-9", "x", "P" * 64, "P01\n", "\nP01", "P 01",
                                   "../x", "-P", "_P", "", "P" * 65, "P01\r", "é"])
def test_schema_patterns_agree_with_the_full_match(value):
    session_schema = load_json_schema("session.schema.json")
    participant = session_schema["properties"]["participant"]
    for schema_name in ("study.schema.json", "session.schema.json", "corrections.schema.json"):
        name = load_json_schema(schema_name)["$defs"]["name"]
        assert jsonschema.Draft202012Validator(name).is_valid(value) == is_name(value), schema_name
    assert participant == {"$ref": "#/$defs/name"} or participant["$ref"] == "#/$defs/name"


def test_names_are_checked_by_every_schema_that_holds_them():
    study_schema = load_json_schema("study.schema.json")
    assert study_schema["properties"]["tasks"]["propertyNames"] == {"$ref": "#/$defs/name"}
    assert study_schema["$defs"]["rig"]["properties"]["tasks"]["propertyNames"] == {
        "$ref": "#/$defs/name"}
    session_schema = load_json_schema("session.schema.json")
    assert session_schema["properties"]["recordings"]["propertyNames"] == {"$ref": "#/$defs/name"}
    assert load_json_schema("corrections.schema.json")["propertyNames"] == {"$ref": "#/$defs/name"}
