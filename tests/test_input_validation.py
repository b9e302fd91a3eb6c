"""Inputs the pipeline used to accept (or crash on)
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
from pipeline.io.mcap_video import iter_video_messages, read_recording_metadata
from pipeline.jobs import stages as jobs_stages
from pipeline.join.demonstrations import read_published_demonstrations, read_session_demonstration
from pipeline.join.questionnaire import read_questionnaire
from pipeline.model.errors import InputError
from pipeline.model.names import is_name
from pipeline.model.schemas import load_json_schema
from pipeline.model.session import load_session
from pipeline.model.study import load_study, parse_study
from pipeline.segment.corrections import parse_corrections
from pipeline.simulate.study import simulate_participants, simulate_study, write_qualtrics_export
from tests.builders import annotated_sessions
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


# ------------------------------------------------------------- 2: duplicate questionnaire columns


def test_duplicate_column_name_is_an_error_naming_both_positions(study, export):
    rows = rows_of(export)
    first = rows[0].index("Q7_1")
    extra = rows[0].index("Q1") + 1  # a second Q7_1 right after Q1: every later column shifts
    for k, row in enumerate(rows):
        row.insert(extra, "Q7_1" if k == 0 else ("Q7_1 again" if k == 1 else "1"))
    write_rows(export, rows)
    with pytest.raises(InputError) as err:
        read_questionnaire(export, study)
    assert err.value.where == f"row 1, columns {extra + 1} and {first + 2}"
    assert err.value.message == "duplicate column name 'Q7_1'"


def test_repeated_question_texts_are_legitimate(study, export):
    before = read_questionnaire(export, study)
    rows = rows_of(export)
    rows[1][rows[0].index("Q8_1")] = rows[1][rows[0].index("Q7_1")]  # row 2 may repeat
    write_rows(export, rows)
    after = read_questionnaire(export, study)
    pd.testing.assert_frame_equal(before.ratings, after.ratings)


def test_published_export_repeats_question_texts_and_reads(study, study_data):
    rows = rows_of(study_data / "survey_data.csv")
    assert len(set(rows[1])) < len(rows[1]) and len(set(rows[0])) == len(rows[0])
    assert len(read_questionnaire(study_data / "survey_data.csv", study).participants) == 19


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


# ------------------------------------------------------------- 8: numbers have ranges


SIMULATED = ('participant = "P01"\n[recordings.canonical]\nvideo = "c.mp4"\n'
             "[simulated]\nseed = 1\n")


@pytest.mark.parametrize("extra, where, message", [
    ("width = 100000\n", "simulated.width", "maximum of 3840"),
    ("width = 321\n", "simulated.width", "multiple of 2"),
    ("height = 5000\n", "simulated.height", "maximum of 2160"),
    ("fps = 0\n", "simulated.fps", "minimum of 1"),
    ("fps = 1000\n", "simulated.fps", "maximum of 120"),
    ("fps = nan\n", "simulated.fps", "expected a finite number, got nan"),
    ("fps = inf\n", "simulated.fps", "expected a finite number, got inf"),
    ("seed = 4294967296\n", "simulated.seed", "maximum of 4294967295"),
    ("user_id = 0\n", "simulated.user_id", "minimum of 1"),
])
def test_simulated_fields_have_ranges(study, tmp_path, extra, where, message):
    folder = tmp_path / "s"
    folder.mkdir()
    text = SIMULATED.replace("seed = 1\n", "") if extra.startswith("seed") else SIMULATED
    (folder / "session.toml").write_text(text + extra)
    with pytest.raises(InputError) as err:
        load_session(folder, study, check_files=False)
    assert err.value.where == where and message in err.value.message


@pytest.mark.parametrize("text, where, message", [
    ('[recordings.canonical]\nvideo = "frames"\nfps = inf\n', "recordings.canonical.fps", "finite"),
    ('[recordings.canonical]\nvideo = "frames"\nfps = -nan\n', "recordings.canonical.fps", "finite"),
    ('[recordings.canonical]\nvideo = "frames"\nfps = 0\n', "recordings.canonical.fps", "less than or"),
    ('[recordings.canonical]\nvideo = "c.mp4"\nstart_time = 1969-12-31T23:59:59Z\n',
     "recordings.canonical.start_time", "between 1970-01-01 and 2262-04-11"),
    ('[recordings.canonical]\nvideo = "c.mp4"\nstart_time = 9999-01-01T00:00:00Z\n',
     "recordings.canonical.start_time", "between 1970-01-01 and 2262-04-11"),
    ('[recordings.canonical]\nvideo = "c.mp4"\n[camera]\nfx = nan\nfy = 1.0\ncx = 1.0\ncy = 1.0\n',
     "camera.fx", "finite"),
    ('[recordings.canonical]\nvideo = "c.mp4"\n[camera]\nfx = 0.0\nfy = 1.0\ncx = 1.0\ncy = 1.0\n',
     "camera.fx", "less than or equal to the minimum"),
    ('[recordings.canonical]\nvideo = "c.mp4"\n[camera]\nfx = 1.0\nfy = 1.0\ncx = -1.0\ncy = 1.0\n',
     "camera.cx", "minimum of 0"),
    ('[recordings.canonical]\nvideo = "c.mp4"\n[camera]\nfx = 1.0\nfy = 1.0\ncx = 1.0\ncy = 1.0\n'
     "distortion = [0.1, inf]\n", "camera.distortion[1]", "finite"),
])
def test_manifest_numbers_have_ranges(study, tmp_path, text, where, message):
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "session.toml").write_text('participant = "P01"\n' + text)
    with pytest.raises(InputError) as err:
        load_session(folder, study, check_files=False)
    assert err.value.where == where and message in err.value.message


@pytest.mark.parametrize("key, value, message", [
    ("quad_sigma", math.nan, "expected a finite number, got nan"),
    ("threads", 2, "2: expected 1 (pupil-apriltags 1.0.4's thread pool can crash the process"),
    ("mosaic_width", 10**6, "maximum of 16384"),
])
def test_study_numbers_have_ranges(key, value, message):
    document = base_document()
    document["detector"][key] = value
    with pytest.raises(InputError) as err:
        parse_study(document, "study.toml")
    assert err.value.where == f"detector.{key}" and message in err.value.message


@pytest.mark.parametrize("key, value, where, message", [
    ("object_tag_size_cm", 10_000.0, "rig.object_tag_size_cm", "maximum of 100"),
    ("corner_tag_size_cm", math.inf, "rig.corner_tag_size_cm", "expected a finite number, got inf"),
    ("table_size_cm", [120.0, 1e7], "rig.table_size_cm[1]", "maximum of 1000"),
])
def test_rig_sizes_have_ranges(key, value, where, message):
    """A 100 m tag would make the simulator draw a sprite of 10^9 pixels."""
    document = base_document()
    document["rig"][key] = value
    with pytest.raises(InputError) as err:
        parse_study(document, "study.toml")
    assert err.value.where == where and message in err.value.message


def test_correction_times_are_finite(study):
    document = tomllib.loads("[[canonical]]\nstep = 0\nt_start = inf\n")
    with pytest.raises(InputError) as err:
        parse_corrections(document, study, Path("corrections.toml"))
    assert err.value.where == "canonical[0].t_start" and "finite" in err.value.message


@pytest.mark.parametrize("argv, option, message", [
    (["study", "reproduce", "--data", "D", "--out", "O", "--trials", "0"], "--trials",
     "expected an integer 1-10000, got '0'"),
    (["study", "reproduce", "--data", "D", "--out", "O", "--trials", "-1"], "--trials", "got '-1'"),
    (["study", "reproduce", "--data", "D", "--out", "O", "--trials", "many"], "--trials",
     "got 'many'"),
    (["study", "reproduce", "--data", "D", "--out", "O", "--seed", "-1"], "--seed",
     "expected an integer 0-4294967295, got '-1'"),
    (["run", "S", "--out", "O", "--workers", "0"], "--workers", "expected an integer 1-64"),
    (["run", "S", "--out", "O", "--trials", "1e3"], "--trials", "got '1e3'"),
    (["study", "run", "S", "--out", "O", "--workers", "65"], "--workers", "got '65'"),
    (["detect", "S", "--out", "O", "--workers", "-2"], "--workers", "got '-2'"),
    (["simulate", "session", "--out", "O", "--fps", "0"], "--fps", "expected a number 1-120"),
    (["simulate", "session", "--out", "O", "--fps", "nan"], "--fps", "got 'nan'"),
    (["simulate", "session", "--out", "O", "--width", "100000"], "--width",
     "expected an even integer 320-3840, got '100000'"),
    (["simulate", "session", "--out", "O", "--height", "241"], "--height", "even integer 180-2160"),
    (["simulate", "session", "--out", "O", "--participant", "0"], "--participant",
     "expected an integer 1-999999"),
    (["simulate", "session", "--out", "O", "--seed", "4294967296"], "--seed", "0-4294967295"),
    (["simulate", "study", "--out", "O", "--participants", "0"], "--participants",
     "expected an integer 1-1000, got '0'"),
    (["simulate", "study", "--out", "O", "--participants", "1001"], "--participants", "1-1000"),
    (["simulate", "study", "--out", "O", "--width", "0"], "--width", "even integer 320-3840"),
    (["simulate", "session", "--out", "O", "--profile", "easy"], "--profile", "invalid choice"),
])
def test_cli_numbers_have_ranges(tmp_path, capsys, monkeypatch, argv, option, message):
    monkeypatch.chdir(tmp_path)
    err = one_line_error(capsys, argv)
    assert err.startswith(f"error: {option}: ") and message in err
    assert list(tmp_path.iterdir()) == []


def test_cli_usage_errors_are_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    err = one_line_error(capsys, ["run"])
    assert "required: session" in err and "pipeline run --help" in err
    err = one_line_error(capsys, ["run", "S", "--colour"])
    assert "unrecognized arguments: --colour" in err
    assert list(tmp_path.iterdir()) == []


def test_smallest_trial_count_runs(study, tmp_path, capsys):
    simulate_study(study, tmp_path / "data", 2, seed=0)
    assert main(["study", "reproduce", "--data", str(tmp_path / "data"), "--out",
                 str(tmp_path / "out"), "--trials", "1"]) == 0
    predictions = pd.read_parquet(tmp_path / "out" / "predictions.parquet")
    assert predictions.accuracy.notna().all()


# ------------------------------------------------------------- 9: lenient inputs


@pytest.mark.parametrize("value", ["inf", "-inf", "nan", "NaN", "1e400", "Infinity"])
def test_demonstration_times_must_be_finite(study, tmp_path, value):
    path = tmp_path / "demo.csv"
    path.write_text(f"step,action,t_start,t_end\n0,0,{value},\n")
    with pytest.raises(InputError) as err:
        read_session_demonstration(path, study.canonical, "P07")
    assert err.value.where == "line 2, column t_start"
    assert err.value.message == f"expected a finite number of seconds, got '{value}'"


@pytest.mark.parametrize("raw", ["-4", "-0", "4.5", "²", "٣", "1e3", "four"])
def test_participant_number_is_a_plain_non_negative_integer(study, export, raw):
    rows = rows_of(export)
    rows[4][rows[0].index("Q1")] = raw
    write_rows(export, rows)
    with pytest.raises(InputError) as err:
        read_questionnaire(export, study)
    assert err.value.where == "line 5, column Q1"
    assert err.value.message == f"expected a participant number (0, 1, 2, ...), got '{raw}'"


def test_non_ascii_digits_are_not_action_ids(study, tmp_path):
    path = tmp_path / "demo.csv"
    path.write_text("step,action\n²,0\n")
    with pytest.raises(InputError, match="line 2, column step: expected an integer, got '²'"):
        read_session_demonstration(path, study.canonical, "P07")
    path.write_text("step,action\n0,²\n")
    with pytest.raises(InputError, match="unknown action '²'"):
        read_session_demonstration(path, study.canonical, "P07")
    path.write_text("\n".join(["²"] + ["0"] * 5) + "\n")
    with pytest.raises(InputError, match="row 1, column 1, participant P01: expected an action id"):
        read_published_demonstrations(path, study.canonical, ["P01"])


# ------------------------------------------------------------- 14: catch what you mean


@pytest.fixture()
def recording(tmp_path: Path) -> Path:
    from pipeline.ingest import ingest_recording

    write_video(tmp_path / "c.mp4", frames=8)
    return ingest_recording(tmp_path / "c.mp4", tmp_path / "out" / "c.mcap", participant="P01",
                            task="canonical").path


class GeneratorBug(RuntimeError):
    pass


def test_a_bug_in_a_new_channel_keeps_its_traceback(recording):
    before = recording.read_bytes()

    def messages():
        yield 0, {"frame": 0}
        raise GeneratorBug("a bug in the stage")

    with pytest.raises(GeneratorBug) as info:
        rewrite_mcap(recording, [json_channel("/test", "tag_detections", messages())])
    assert any(frame.name == "messages" for frame in info.traceback)
    assert recording.read_bytes() == before
    assert sorted(p.name for p in recording.parent.iterdir()) == ["c.mcap"]


@pytest.mark.parametrize("cut", [0.3, 0.6, 0.95])
def test_a_damaged_mcap_is_still_an_input_error(recording, cut):
    data = recording.read_bytes()
    recording.write_bytes(data[: int(len(data) * cut)])
    with pytest.raises(InputError) as err:
        rewrite_mcap(recording, [json_channel("/test", "tag_detections", [(0, {"frame": 0})])])
    assert err.value.file == str(recording) and "not a readable MCAP" in err.value.message
    assert sorted(p.name for p in recording.parent.iterdir()) == ["c.mcap"]


def test_up_to_date_checks_redo_unreadable_outputs_but_keep_bugs(recording, monkeypatch):
    table = recording.parent / "t.parquet"
    for content in (b"", b"not parquet", None):
        if content is None:
            pd.DataFrame({"a": [1]}).to_parquet(table)  # readable, but without provenance
        else:
            table.write_bytes(content)
        assert not jobs_stages.is_current(table, {"inputs": {}, "parameters": {}})
    broken = recording.with_suffix(".broken")
    broken.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 40)
    record = {"inputs": {}, "parameters": {}}
    assert not jobs_stages.ingest_is_current(broken, record, False)

    def bug(*args, **kwargs):
        raise GeneratorBug("a bug in the reader")

    monkeypatch.setattr(jobs_stages, "read_provenance", bug)
    with pytest.raises(GeneratorBug):
        jobs_stages.is_current(table, {"inputs": {}, "parameters": {}})
    monkeypatch.setattr(jobs_stages, "mcap_provenance", bug)
    with pytest.raises(GeneratorBug):
        jobs_stages.ingest_is_current(recording, record, False)


@pytest.mark.parametrize("damage", ["half", "empty", "text"])
def test_video_reader_turns_a_damaged_mcap_into_an_input_error(recording, damage):
    data = recording.read_bytes()
    recording.write_bytes({"half": data[: len(data) // 2], "empty": b"", "text": b"not an MCAP"}[damage])
    with pytest.raises(InputError, match="not a readable MCAP"):
        list(iter_video_messages(recording))
    with pytest.raises(InputError, match="not a readable MCAP"):
        read_recording_metadata(recording)


# ------------------------------------------------------------- 15: one participant's bad row


@pytest.fixture()
def shared_export(study, tmp_path: Path) -> Path:
    """Three annotated sessions sharing one export; P02's row has a bad rating."""
    annotated_sessions(study, tmp_path, 3, seed=2)
    survey = tmp_path / "data" / "survey_data.csv"
    rows = rows_of(survey)
    rows[4][rows[0].index("Q14_5")] = "9"
    write_rows(survey, rows)
    return tmp_path


def test_a_bad_row_fails_only_its_own_participant(shared_export, capsys):
    root = shared_export
    out = root / "out"
    for participant in ("P01", "P03"):
        assert main(["run", str(root / "sessions" / participant), "--out", str(out),
                     "--trials", "2"]) == 0
        assert len(pd.read_parquet(out / participant / "ratings.parquet")) == 14
    capsys.readouterr()
    survey = root / "data" / "survey_data.csv"
    err = one_line_error(capsys, ["run", str(root / "sessions" / "P02"), "--out", str(out),
                                  "--trials", "2"])
    as_named = root / "sessions" / "P02" / ".." / ".." / "data" / "survey_data.csv"
    assert err == f"error: {as_named}: line 5, participant P02, column Q14_5: rating 9 outside 1-7"
    assert not (out / "P02").exists()
    err = one_line_error(capsys, ["study", "reproduce", "--data", str(root / "data"),
                                  "--out", str(root / "reproduced"), "--trials", "2"])
    assert err == f"error: {survey}: line 5, participant P02, column Q14_5: rating 9 outside 1-7"


def test_a_session_run_skips_other_rows_but_not_its_own(study, export):
    rows = rows_of(export)
    q1 = rows[0].index("Q1")
    rows[5][q1] = "someone"          # a row whose participant cannot be told
    rows[4][rows[0].index("Q7_1")] = "0"  # P02's rating is out of range
    write_rows(export, rows)
    mine = read_questionnaire(export, study, participants={"P01"})
    assert mine.participants == ("P01",) and set(mine.ratings.participant) == {"P01"}
    with pytest.raises(InputError, match="line 5, participant P02, column Q7_1: rating 0"):
        read_questionnaire(export, study, participants={"P02"})
    with pytest.raises(InputError, match="line 5, participant P02, column Q7_1"):
        read_questionnaire(export, study)
    duplicated = copy.deepcopy(rows)
    duplicated[5][q1] = "1"
    write_rows(export, duplicated)
    with pytest.raises(InputError, match="line 6, participant P01, column Q1: duplicated"):
        read_questionnaire(export, study, participants={"P01"})


def test_lines_are_counted_in_the_file_not_in_rows(study, export, tmp_path):
    """A quoted cell may span lines and blank lines are skipped: errors still name the
    line where the row starts."""
    rows = rows_of(export)
    rows[3][rows[0].index("Q9")] = "first line\nsecond line"  # P01's explanation, two lines
    rows[4][rows[0].index("Q7_1")] = "12"
    write_rows(export, rows)
    with pytest.raises(InputError, match="line 6, participant P02, column Q7_1: rating 12"):
        read_questionnaire(export, study)
    path = tmp_path / "demo.csv"
    path.write_text('step,action,note\n0,0,"a\nlong note"\n\n1,fly,\n')
    with pytest.raises(InputError, match="line 5, participant P07, column action: unknown action 'fly'"):
        read_session_demonstration(path, study.canonical, "P07")
