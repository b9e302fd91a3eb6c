"""`pipeline query`: one view per table, no row counted twice, sandboxed, one-line errors."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline.cli import main
from pipeline.io.provenance import provenance
from pipeline.io.tables import read_provenance, write_table
from pipeline.jobs.reproduce import write_tables
from pipeline.model.errors import InputError
from pipeline.report import query
from tests.builders import annotated_manifest

STUDY_TABLES = ("participants", "ratings", "explanations", "demonstrations", "weights", "predictions",
                "summary", "tests")
PER_PARTICIPANT = ("ratings", "explanations", "demonstrations", "weights", "predictions")


T0 = pd.Timestamp("2026-05-01 09:00", tz="UTC")  # the recordings' first MCAP log time


def actions_from(demos: pd.DataFrame) -> pd.DataFrame:
    """A segmentation's table for each demonstrated sequence: 2 s per step."""
    n = len(demos)
    return pd.DataFrame({
        "participant": demos.participant.to_numpy(), "task": demos.task.to_numpy(),
        "step": demos.step.to_numpy(), "action_id": demos.action_id.to_numpy(),
        "action": demos.action.to_numpy(), "t_start": demos.step.to_numpy() * 2.0,
        "t_end": demos.step.to_numpy() * 2.0 + 1.5,
        "start_time": (start := T0 + pd.to_timedelta(demos.step.to_numpy() * 2.0, unit="s")),
        "end_time": (end := start + pd.Timedelta(seconds=1.5)), "duration": end - start,
        "t_start_lo": demos.step.to_numpy() * 2.0,
        "t_start_hi": demos.step.to_numpy() * 2.0, "t_end_lo": demos.step.to_numpy() * 2.0 + 1.5,
        "t_end_hi": demos.step.to_numpy() * 2.0 + 1.5, "confidence": np.full(n, 0.9),
        "flags": [["low_confidence"] if s == 1 else [] for s in demos.step],
        "evidence_tags": [[10] for _ in range(n)], "frame_start": demos.step.to_numpy() * 20,
        "frame_end": demos.step.to_numpy() * 20 + 15, "corrected": np.zeros(n, bool)})


def detections_for(participant: str, task: str, frames: int) -> pd.DataFrame:
    return pd.DataFrame([{
        "participant": participant, "task": task, "frame": f, "t_ns": f * 33_000_000,
        "time": pd.Timestamp(f * 33_000_000, unit="ns", tz="UTC"), "tag_id": tag,
        "cx": 10.0 + f, "cy": 20.0, "corners": [0.0] * 8, "decision_margin": 50.0, "hamming": 0,
        "table_x_cm": None, "table_y_cm": None, "accepted": tag != 99,
        "reject_reason": None if tag != 99 else "unknown_id"} for f in range(frames) for tag in (10, 99)])


@pytest.fixture(scope="module")
def study_run_layout(synthetic_results, tmp_path_factory) -> Path:
    """What `study run` leaves: OUT/<P>/ (its rows of the study tables, actions, detections)
    and OUT/study/ (everyone's rows); plus another study's results folder and a staging dir."""
    out = tmp_path_factory.mktemp("query") / "out"
    tables = synthetic_results.tables()
    for person in sorted(set(tables["predictions"].participant)):
        folder = out / person
        mine = {n: tables[n][tables[n].participant == person] for n in PER_PARTICIPANT}
        write_tables(folder, mine, {"stage": "transfer"})
        for task in ("canonical", "actual"):
            demo = mine["demonstrations"][mine["demonstrations"].task == task]
            write_table(actions_from(demo), "actions", folder / f"{task}.actions.parquet",
                        provenance={"stage": "segment"})
            write_table(detections_for(person, task, 5), "detections",
                        folder / f"{task}.detections.parquet", provenance={"stage": "detect"})
    (out / "study").mkdir()
    for name in STUDY_TABLES:
        shutil.copy(synthetic_results.out / f"{name}.parquet", out / "study" / f"{name}.parquet")
    shutil.copytree(synthetic_results.out, out / "example-study-results")  # another study
    shutil.copytree(synthetic_results.data, out / "example-study")  # not the pipeline's output
    pq.write_table(pq.read_table(synthetic_results.out / "weights.parquet").replace_schema_metadata(),
                   out / "example-study" / "truth_weights.parquet")  # a table without provenance
    (out / ".study.staging.x").mkdir()
    shutil.copy(synthetic_results.out / "weights.parquet", out / ".study.staging.x")
    return out


def scalar(sql: str, out: Path):
    result = query.run_query(sql, out=out)
    assert len(result.rows) == 1 and len(result.columns) == 1
    return result.rows[0][0]


def test_views_come_from_the_study_folder_and_the_participant_folders(study_run_layout):
    found = query.catalog(study_run_layout)
    assert found.study_dir == study_run_layout / "study"
    assert [p.name for p in found.participant_dirs] == [f"P0{i}" for i in range(1, 7)]
    assert found.other_studies == (study_run_layout / "example-study-results",)
    assert [v.name for v in found.views] == ["predictions", "weights", "weights_long", "summary", "tests",
                                              "participants",
                                              "ratings", "explanations", "demonstrations", "actions",
                                              "detections"]
    for name in STUDY_TABLES:
        assert found.view(name).files == (study_run_layout / "study" / f"{name}.parquet",)
    assert len(found.view("actions").files) == 12 and found.view("actions").source == "participant folders"


def test_no_row_is_counted_twice(study_run_layout, synthetic_results):
    tables = synthetic_results.tables()
    for name in STUDY_TABLES:
        assert scalar(f"select count(*) from {name}", study_run_layout) == len(tables[name])
    assert scalar("select count(*) from actions", study_run_layout) == len(tables["demonstrations"])
    assert scalar("select count(*) from detections", study_run_layout) == 6 * 2 * 5 * 2
    mean = scalar("select avg(accuracy) from predictions where method = 'paper'", study_run_layout)
    assert mean == pytest.approx(tables["summary"].set_index("method").loc["paper", "mean_accuracy"])


def test_without_a_study_folder_the_participant_folders_make_the_views(study_run_layout, tmp_path,
                                                                         synthetic_results):
    out = tmp_path / "out"
    shutil.copytree(study_run_layout, out, ignore=shutil.ignore_patterns("study"))
    tables = synthetic_results.tables()
    for person in ("P01", "P02"):  # `pipeline run` writes summary and tests per participant too
        for name in ("summary", "tests"):
            write_table(tables[name], name, out / person / f"{name}.parquet",
                        provenance={"stage": "transfer"})
    found = query.catalog(out)
    assert found.study_dir is None
    assert found.view("predictions").source == "participant folders"
    assert scalar("select count(*) from predictions", out) == len(tables["predictions"])
    assert scalar("select count(distinct participant) from weights", out) == 6
    rows = query.run_query("select participant, count(*) from summary group by 1 order by 1", out=out).rows
    n_methods = tables["summary"].method.nunique()
    assert n_methods == tables["predictions"].method.nunique() > 4  # oracle beside the paper's four
    assert rows == [("P01", n_methods), ("P02", n_methods)]  # a participant column, from the folder name


def test_a_study_reproduce_folder_is_its_own_study_folder(synthetic_results):
    found = query.catalog(synthetic_results.out)
    assert found.study_dir == synthetic_results.out and not found.participant_dirs
    assert {v.name for v in found.views} == {*STUDY_TABLES, "weights_long"}
    summary = synthetic_results.tables()["summary"]
    assert scalar("select count(*) from summary", synthetic_results.out) == len(summary)
    assert scalar("select count(distinct method) from summary", synthetic_results.out) == len(summary)


def test_a_fifo_named_like_a_table_is_not_read(synthetic_results, tmp_path):
    out = tmp_path / "results"
    shutil.copytree(synthetic_results.out, out)
    os.mkfifo(out / "extra.parquet")  # opening it to read would block until a writer comes
    found = query.catalog(out)
    assert "extra" not in {v.name for v in found.views}
    assert scalar("select count(*) from summary", out) == len(synthetic_results.tables()["summary"])


@pytest.mark.parametrize("damage", ["not parquet", "cut in half"])
def test_a_damaged_table_is_one_line_naming_it(synthetic_results, tmp_path, capsys, damage):
    out = tmp_path / "results"
    shutil.copytree(synthetic_results.out, out)
    table = out / "summary.parquet"
    data = table.read_bytes()
    table.write_bytes(b"garbage" if damage == "not parquet" else data[:len(data) // 2] + data[-8:])
    err = cli_error(capsys, "select count(*) from weights", "--out", str(out))
    assert err.startswith(f"error: {table}: view summary: cannot be read as a table (")
    assert err.endswith("redo the stage that wrote it")
    with pytest.raises(InputError, match="view summary: cannot be read"):
        query.connect(out)  # the notebooks' way in: the same one line


def test_cli_prints_a_table_as_a_person_reads_it(synthetic_results, capsys):
    out = str(synthetic_results.out)
    assert main(["query", "select method, round(mean_accuracy, 3) as mean from summary "
                 "order by mean desc", "--out", out]) == 0
    printed = capsys.readouterr().out
    summary = synthetic_results.tables()["summary"].sort_values("mean_accuracy", ascending=False)
    n = len(summary)
    lines = [line for line in printed.splitlines() if "\t" in line]  # not a terminal: tab-separated
    assert len(lines) == n + 1  # the header (names and types), then one line a method
    assert [line.split("\t")[0] for line in lines[-n:]] == summary.method.tolist()
    assert [line.split("\t")[1] for line in lines[-n:]] == [
        f"{round(v, 3):.6g}" for v in summary.mean_accuracy]
    # an ENUM's type names how many values it has (`select distinct` lists them)
    assert f"{n} rows" in printed and "method" in printed and "enum (8 values)" in printed


def test_lists_and_infinities_are_printed_readably():
    assert query.format_value([1.0, float("-inf"), 0.25]) == "[1, -inf, 0.25]"
    assert query.format_value(None) == "NULL" and query.format_value(2 / 3) == "0.666667"


def test_many_rows_show_the_first_and_count_all(study_run_layout, capsys, monkeypatch):
    monkeypatch.setattr(query, "BATCH_ROWS", 7)  # several record batches
    result = query.run_query("select * from detections", out=study_run_layout, max_rows=10)
    assert result.total_rows == 120 and len(result.rows) == 10
    assert main(["query", "select * from predictions", "--out", str(study_run_layout)]) == 0
    assert "(first 50 shown)" in capsys.readouterr().out


def test_csv_and_parquet_hold_every_row(study_run_layout, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(query, "BATCH_ROWS", 100)
    sql = "select participant, method, step, accuracy, predicted_action_ids from predictions order by all"
    assert main(["query", sql, "--out", str(study_run_layout), "--parquet",
                 str(tmp_path / "p.parquet")]) == 0
    assert main(["query", sql, "--out", str(study_run_layout), "--csv", str(tmp_path / "p.csv")]) == 0
    printed = capsys.readouterr().out
    expected = pd.read_parquet(study_run_layout / "study" / "predictions.parquet").sort_values(
        ["participant", "method", "step", "accuracy"]).reset_index(drop=True)
    assert f"{len(expected)} rows written to {tmp_path / 'p.csv'}" in printed
    back = pq.read_table(tmp_path / "p.parquet").to_pandas()
    pd.testing.assert_series_equal(back.accuracy, expected.accuracy)
    assert back.predicted_action_ids.map(list).tolist() == expected.predicted_action_ids.map(list).tolist()
    csv = pd.read_csv(tmp_path / "p.csv")
    assert len(csv) == len(expected) and csv.accuracy.tolist() == pytest.approx(expected.accuracy.tolist())
    assert csv.predicted_action_ids.tolist() == ["[" + ", ".join(map(str, p)) + "]"
                                                 for p in expected.predicted_action_ids]
    # no temporaries; the CSV export's record of what it wrote beside it (pipeline/report/exports.py)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".p.csv.query.json", "p.csv", "p.parquet"]


def cli_error(capsys, *argv: str) -> str:
    assert main(["query", *argv]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith("error: ") and "\n" not in err and not captured.out
    return err


@pytest.mark.parametrize("sql, message", [
    ("selec 1", "query: Parser Error: syntax error at or near \"selec\""),
    ("select * from nothing", "query: Catalog Error: Table with name nothing does not exist!"),
    ("select nope from weights", "query: Binder Error: Referenced column \"nope\" not found"),
    ("select 1; select 2", "query: expected one SQL statement, got 2"),
    ("create table t as select 1", "query: CREATE is refused: only read-only statements run"),
    ("insert into weights values (1)", "INSERT is refused"),
    ("set enable_external_access = true", "SET is refused"),
    ("select * from read_csv('/etc/passwd')", "Permission Error"),
    ("select * from read_parquet('https://example.invalid/x.parquet')", "Permission Error"),
])
def test_bad_sql_is_one_line_and_exit_2(study_run_layout, capsys, sql, message):
    err = cli_error(capsys, sql, "--out", str(study_run_layout))
    assert message in err
    if "Catalog" in message:
        assert "(views here: predictions, weights, weights_long, summary" in err


def test_copy_cannot_write_anywhere(study_run_layout, tmp_path, capsys):
    for target in (tmp_path / "x.csv", study_run_layout / "x.csv"):
        err = cli_error(capsys, f"copy (select 1) to '{target}'", "--out", str(study_run_layout))
        assert "COPY is refused" in err and not target.exists()


def test_a_failing_query_leaves_no_partial_file(study_run_layout, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(query, "BATCH_ROWS", 10)
    target = tmp_path / "partial.csv"
    sql = "select step, case when step < 16 then step else error('boom at the last step') end " \
          "from predictions"
    err = cli_error(capsys, sql, "--out", str(study_run_layout), "--csv", str(target))
    assert "boom at the last step" in err
    assert list(tmp_path.iterdir()) == []


def test_input_errors(study_run_layout, tmp_path, capsys):
    assert "output folder not found" in cli_error(capsys, "select 1", "--out", str(tmp_path / "no"))
    (tmp_path / "empty").mkdir()
    assert "no tables found" in cli_error(capsys, "select 1", "--out", str(tmp_path / "empty"))
    assert "give the SQL to run, or --tables" in cli_error(capsys, "--out", str(study_run_layout))
    weights = study_run_layout / "study" / "weights.parquet"
    before = weights.read_bytes()
    err = cli_error(capsys, "select 1", "--out", str(study_run_layout), "--parquet", str(weights))
    assert "is one of the query's input tables" in err and weights.read_bytes() == before
    with pytest.raises(InputError, match="give one output file"):
        query.run_query("select 1", out=study_run_layout, csv=tmp_path / "a", parquet=tmp_path / "b")


def test_tables_lists_views_rows_and_columns(study_run_layout, capsys):
    assert main(["query", "--tables", "--out", str(study_run_layout)]) == 0
    printed = capsys.readouterr().out
    found, infos = query.describe(study_run_layout)
    by_name = {i.name: i for i in infos}
    assert by_name["actions"].rows == scalar("select count(*) from actions", study_run_layout)
    flags = dict(by_name["actions"].columns)["flags"]  # the declared flags, in order
    assert flags == "ENUM('changed', 'inferred', 'corrected', 'low_confidence', 'uncertain_time')[]"
    assert by_name["actions"].descriptions["t_start"] == "start, seconds from the recording's first frame"
    assert "t_start double: start, seconds from the recording's first frame" in printed
    assert "flags enum (5 values)[]" in printed
    assert [c for c, _ in by_name["weights"].columns][:3] == ["participant", "method", "back_physical"]
    for name in by_name:
        assert f"\n{name}\t" in printed
    assert "12 files in 6" in printed  # actions: 2 tasks x 6 participant folders
    assert "example-study-results" in printed  # said to be left out


def test_notebooks_get_the_same_views(study_run_layout):
    con = query.connect(study_run_layout)
    frame = con.sql("select participant, count(*) as n from actions group by 1 order by 1").df()
    assert frame.n.tolist() == [6 + 17] * 6


def test_provenance_marks_study_outputs(tmp_path, synthetic_results):
    """A participant folder is told from another study's folder by its tables' provenance."""
    out = tmp_path / "out"
    folder = out / "P01"
    weights = synthetic_results.tables()["weights"]
    write_table(weights[weights.participant == "P01"], "weights", folder / "weights.parquet",
                provenance=provenance({}, {}, "transfer"))
    write_table(weights, "weights", out / "old" / "weights.parquet", provenance=provenance({}, {},
                                                                                           "study run"))
    found = query.catalog(out)
    assert [p.name for p in found.participant_dirs] == ["P01"] and found.other_studies == (out / "old",)
    mine = int((weights.participant == "P01").sum())  # one row per method with weights
    assert mine < len(weights) and scalar("select count(*) from weights", out) == mine


# --------------------------------------------------------------- every printed hint runs as printed


def printed_hints(text: str) -> list[str]:
    return [line.split("$ ", 1)[1] for line in text.splitlines() if "$ " in line]


def no_venv_env() -> dict[str, str]:
    """The environment of a newcomer's shell: the venv's bin folder is not on PATH (and a
    terminal 160 columns wide, so rich does not fold the cells the test reads)."""
    return {**os.environ, "PATH": "/usr/bin:/bin", "CI": "1", "COLUMNS": "160"}


def run_hint(line: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", "-c", line], cwd=cwd, env=no_venv_env(), capture_output=True,
                          text=True, timeout=300)


def serve_hint(line: str) -> None:
    """Run a `--serve` hint as printed: it prints a loopback URL that answers; Ctrl-C stops it."""
    process = subprocess.Popen(["bash", "-c", line], env=no_venv_env(), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        url = None
        for printed in process.stdout:  # type: ignore[union-attr]
            if "serving" in printed:
                url = re.search(r"http://127\.0\.0\.1:\d+\S*", printed).group(0)  # type: ignore[union-attr]
                break
        assert url, process.stderr.read()  # type: ignore[union-attr]
        with urllib.request.urlopen(url.split("?")[0], timeout=30) as response:
            assert response.status == 200
    finally:
        os.killpg(process.pid, signal.SIGINT)  # what Ctrl-C sends
        assert process.wait(timeout=60) == 0
    with pytest.raises(OSError):
        urllib.request.urlopen(url.split("?")[0], timeout=5)  # the viewer went with it


def assert_program_exists(line: str) -> None:
    program = shlex.split(line)[0]
    assert os.access(program, os.X_OK) or shutil.which(program, path="/usr/bin:/bin"), program


def test_every_hint_pipeline_run_prints_runs(session_run):
    printed = session_run.printed
    assert "duckdb -c" not in printed and "rerun " not in printed.replace(".venv/bin/rerun", "")
    hints = printed_hints(printed)
    assert len(hints) == 4, hints
    listing, steps, accuracy, viewer = hints
    for line in hints:
        assert_program_exists(line)
    result = run_hint(listing)
    assert result.returncode == 0, result.stderr
    assert "\nactions\t" in result.stdout and "\npredictions\t" in result.stdout
    result = run_hint(steps)
    assert result.returncode == 0, result.stderr
    actions = sum(len(pd.read_parquet(p)) for p in (session_run.out / "P03").glob("*.actions.parquet"))
    assert f"{actions} rows" in result.stdout
    result = run_hint(accuracy)
    assert result.returncode == 0, result.stderr
    assert "random_actions" in result.stdout and "paper" in result.stdout
    assert viewer.endswith("--serve")  # no display here: the web viewer on loopback
    serve_hint(viewer)


def test_the_transfer_line_counts_the_tables_it_wrote(session_run):
    folder = session_run.out / session_run.participant
    tables = [p for p in folder.glob("*.parquet") if p.name.count(".") == 1]  # not <task>.<kind>.parquet
    label = f"transfer {session_run.participant}"
    [line] = [text for text in session_run.printed.splitlines() if label in text]
    assert f"({len(tables)} tables)" in line, (line, sorted(p.name for p in tables))


def test_study_run_and_reproduce_hints_run(synthetic_results, tmp_path):
    """Annotated sessions (no video) of two synthetic participants through `study run`."""
    data = synthetic_results.data
    for person in ("P01", "P02"):
        folder = tmp_path / "sessions" / person
        folder.mkdir(parents=True)
        demos = synthetic_results.tables()["demonstrations"]
        for task in ("canonical", "actual"):
            mine = demos[(demos.participant == person) & (demos.task == task)]
            mine[["step", "action"]].assign(step=mine.step + 1).to_csv(folder / f"{task}.csv",
                                                                     index=False)
        (folder / "session.toml").write_text(
            annotated_manifest(person, questionnaire=data / "survey_data.csv"))
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["study", "run", str(tmp_path / "sessions"), "--out", str(tmp_path / "out"),
                     "--trials", "5"]) == 0
        assert main(["study", "reproduce", "--data", str(data), "--out", str(tmp_path / "repro"),
                     "--trials", "5"]) == 0
    text = printed.getvalue()
    assert f"figures: {tmp_path / 'out' / 'study' / 'figures'}/" in text
    assert f"figures written to {tmp_path / 'repro'}/figures/: accuracy_per_step.png" in text
    hints = printed_hints(text)
    serving = [h for h in hints if h.endswith("--serve")]
    queries = [h for h in hints if " query " in h]
    # study run prints the study's outputs, not each session's (`study status` lists those)
    assert len(serving) == 1 and len(queries) == 1 + 1
    for line in queries:
        assert_program_exists(line)
        result = run_hint(line)
        assert result.returncode == 0, (line, result.stderr)
        if "select * from summary" in line:
            out = Path(shlex.split(line)[-1])  # the --out the hint names
            study_folder = out / "study" if (out / "study").is_dir() else out  # study run / reproduce
            methods = pd.read_parquet(study_folder / "summary.parquet").method
            assert "random_weights" in result.stdout and f"{len(methods)} rows" in result.stdout
            assert all(f"\n{m}\t" in result.stdout for m in methods)
    study_viewer = [h for h in serving if "--study" in h]
    assert len(study_viewer) == 1
    serve_hint(study_viewer[0])


def test_hints_name_the_venv_path_from_the_project_folder(tmp_path, monkeypatch, synthetic_results):
    """From a project folder whose .venv is not on PATH, hints say `.venv/bin/pipeline`."""
    from pipeline.io import hints

    project = tmp_path / "project"
    (project / ".venv" / "bin").mkdir(parents=True)
    real_bin = Path(sys.executable).parent
    for name in ("python", "pipeline"):
        (project / ".venv" / "bin" / name).symlink_to(real_bin / name)
    monkeypatch.setattr(sys, "executable", str(project / ".venv" / "bin" / "python"))
    monkeypatch.chdir(project)
    monkeypatch.setenv("PATH", "/usr/bin:/bin")
    line = hints.command("pipeline", "query", "select count(*) from weights where method = 'paper'",
                         "--out", synthetic_results.out)
    assert line == (".venv/bin/pipeline query \"select count(*) from weights where method = 'paper'\""
                    f" --out {synthetic_results.out}")
    result = run_hint(line, cwd=project)
    assert result.returncode == 0, result.stderr
    assert re.search(r"\n6\n", result.stdout)  # six participants' paper weights
    monkeypatch.setenv("PATH", f"{project / '.venv' / 'bin'}:/usr/bin:/bin")
    assert hints.program("pipeline") == ["pipeline"]  # on PATH: the bare name
    (project / ".venv" / "bin" / "pipeline").unlink()
    assert hints.program("pipeline") == [".venv/bin/python", "-m", "pipeline.cli"]


@pytest.mark.parametrize("argv", [
    ["pipeline", "query", "select * from actions where participant = 'P07'"],
    ["pipeline", "query", "select \"odd name\" from t where x = 'it''s'"],
    ["pipeline", "query", "select '$HOME' as v, '!' as w"],
    ["pipeline", "review", "sessions/my session", "--out", "out dir"],
])
def test_hint_quoting_survives_the_shell(argv):
    from pipeline.io import hints

    line = hints.command(*argv)
    assert shlex.split(line)[1:] == argv[1:]
    echoed = subprocess.run(["bash", "-c", "printf '%s\\n' " + line.split(" ", 1)[1]],
                            capture_output=True, text=True, check=True).stdout.splitlines()
    assert echoed == argv[1:]


def test_review_open_without_a_display_names_installed_commands(monkeypatch):
    """`pipeline review --open` on a headless machine says how: with commands that exist, the
    native viewer's bound to loopback, the other `pipeline review --serve` (which binds
    127.0.0.1 itself; tests/test_review.py serves). (The native viewer is not run here: it needs
    a display.)"""
    from pipeline import review

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("PATH", "/usr/bin:/bin")
    message = review.open_viewer(Path("out/P04/review.rrd"))
    native, served = re.findall(r"`([^`]+)`", message)
    for line in (native, served):
        assert_program_exists(line)
    words = shlex.split(native)
    assert words[words.index("--bind") + 1] == "127.0.0.1" and "out/P04/review.rrd" in words
    assert shlex.split(served)[-3:] == ["review", "SESSION", "--serve"]


def test_exports_keep_descriptions_and_provenance(study_run_layout, tmp_path):
    """A Parquet export's fields keep their views' descriptions; its record (in the file, and
    beside a CSV) names every table read with that table's own provenance."""
    sql = "select participant, method, back_physical, 1 as one from weights order by all"
    target = tmp_path / "w.parquet"
    assert main(["query", sql, "--out", str(study_run_layout), "--parquet", str(target)]) == 0
    schema = pq.read_schema(target)
    assert schema.field("back_physical").metadata[b"description"] == b"weight of psi * physical effort"
    assert not schema.field("one").metadata
    record = json.loads(schema.metadata[b"pipeline.query"])
    [entry] = record["inputs"]["weights"]
    assert entry["provenance"] == read_provenance(entry["file"]) and entry["provenance"]["stage"]
    assert pd.read_parquet(target).method.cat.categories[0] == "paper"  # still the paper's order
    csv = tmp_path / "w.csv"
    assert main(["query", "select * from weights_long", "--out", str(study_run_layout),
                 "--csv", str(csv)]) == 0
    beside = json.loads((tmp_path / ".w.csv.query.json").read_text())
    assert set(beside["inputs"]) == {"weights", "weights_long"} and beside["columns"]["feature"]


def test_features_long_is_the_features_table_long_in_the_features_order(simulated_run):
    """A `pipeline run` folder's features (one row per task and step, six columns): the long
    view has one row per feature of each, its value the wide column's, `feature` an ENUM in the
    features' order and `task`/`action` the wide table's ENUMs."""
    from pipeline.transfer.features import FEATURE_NAMES

    con = query.connect(simulated_run.out)
    wide = con.sql("select * from features order by task, step").df()
    long = con.sql("select * from features_long").df()
    assert len(long) == 6 * len(wide) == 6 * (6 + 17)
    types = dict(con.sql("select column_name, column_type from (describe features_long)").fetchall())
    assert types["feature"] == "ENUM(" + ", ".join(f"'{f}'" for f in FEATURE_NAMES) + ")"
    assert types["task"].startswith("ENUM(") and types["action"].startswith("ENUM(")
    for feature in FEATURE_NAMES:
        rows = long[long.feature == feature].sort_values(["task", "step"])
        np.testing.assert_array_equal(rows.value.to_numpy(), wide[feature].to_numpy())
        assert rows.action.tolist() == wide.action.tolist()
    first = con.sql("select feature from features_long where task = 'actual' and step = 0 "
                    "order by feature").fetchall()  # the ENUM's order
    assert [f for (f,) in first] == list(FEATURE_NAMES)
