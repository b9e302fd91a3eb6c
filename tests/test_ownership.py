"""Ownership by record, not by shape.

A command that replaces a folder whole removes only the files its record
(`.assembly-pipeline.json`) lists as its own; provenance makes no file its own. Each test
runs the reported case through the CLI and checks the folder byte for byte afterwards.
The matrix (tests/test_bad_inputs.py, `# ---- issue 17: ownership`) has the one-line cases
on stand-in folders; these use the real commands' outputs.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.io.atomic import write_text_atomic
from pipeline.io.layout import OUTPUT_MARKER, TRUTH_WEIGHTS_FILE
from pipeline.io.outputs import read_marker, recorded_write, staged_directory, survey
from pipeline.io.provenance import sha256_file
from pipeline.jobs.catalog import STUDY_DIR
from pipeline.model.names import RESERVED_PARTICIPANTS
from pipeline.simulate.study import simulate_study
from tests.builders import annotated_sessions

ROOT = Path(__file__).resolve().parents[1]
STUDY_TOML = ROOT / "sessions" / "study.toml"


def tree(folder: Path) -> dict[str, bytes]:
    """Every file below `folder` (hidden ones too), byte for byte."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def cli_error(capsys: pytest.CaptureFixture[str], *argv: object) -> str:
    """Run the CLI in-process: exit 2 and exactly one `error: ...` line, no traceback."""
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err.strip()


def reproduce_argv(data: Path, out: Path) -> list[str]:
    return ["study", "reproduce", "--data", str(data), "--out", str(out), "--trials", "2",
            "--study", str(STUDY_TOML)]


@pytest.fixture(scope="module")
def world(study, tmp_path_factory) -> Path:
    """A synthetic study (4 participants), P04 as an annotated session, and one `pipeline
    run` of it into run-out/ (P04/: its tables and review.rrd). Read only by the tests."""
    root = tmp_path_factory.mktemp("ownership")
    annotated_sessions(study, root, 4, seed=3)
    session = root / "sessions" / "P04"
    assert main(["run", str(session), "--out", str(root / "run-out"), "--trials", "2"]) == 0
    return root


@pytest.fixture(scope="module")
def reproduced(world) -> Path:
    """`study reproduce` of the study once (tests work on copies: the record stays true)."""
    assert main(reproduce_argv(world / "data", world / "reproduced")) == 0
    return world / "reproduced"


def test_reproduce_leaves_a_pipeline_run_tree_untouched(world, tmp_path, capsys):
    """Point 4: `study reproduce --out X` over a `pipeline run` output folder deleted its
    P04/ tables and review.rrd (exit 0)."""
    out = Path(shutil.copytree(world / "run-out", tmp_path / "run-out"))
    before = tree(out)
    assert "P04/review.rrd" in before and sum(n.startswith("P04/") and n.endswith(".parquet")
                                              for n in before) >= 8
    err = cli_error(capsys, *reproduce_argv(world / "data", out))
    assert err.startswith(f"error: {out}: --out: holds P04/") and "(made by `pipeline run`)" in err
    assert tree(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["run-out"]
    err = cli_error(capsys, *reproduce_argv(world / "data", out / "P04"))  # the participant folder
    assert f"{out / 'P04'}: --out: holds" in err and tree(out) == before


def test_a_renamed_copy_of_a_table_survives(world, reproduced, tmp_path, capsys):
    """Point 4: copies such as weights_backup_before_rerun.parquet carry the provenance of
    the command's own tables; they were deleted as its own."""
    out = Path(shutil.copytree(reproduced, tmp_path / "result"))
    shutil.copy(out / "weights.parquet", out / "weights_backup_before_rerun.parquet")
    shutil.copy(out / "predictions.parquet", out / "P01_predictions_keep.parquet")
    before = tree(out)
    err = cli_error(capsys, *reproduce_argv(world / "data", out))
    assert "P01_predictions_keep.parquet, weights_backup_before_rerun.parquet (made by `study reproduce`)" \
        in err and f"its record ({OUTPUT_MARKER})" in err
    assert tree(out) == before
    for copy in ("weights_backup_before_rerun.parquet", "P01_predictions_keep.parquet"):
        (out / copy).rename(tmp_path / copy)
    assert main(reproduce_argv(world / "data", out)) == 0  # its own folder again: replaced
    assert (tmp_path / "weights_backup_before_rerun.parquet").read_bytes() == \
        before["weights_backup_before_rerun.parquet"]


def test_simulate_study_and_reproduce_refuse_each_others_folders(world, reproduced, tmp_path, capsys):
    """Point 4: they replaced each other's folders, truth_weights.csv included."""
    simulated = tmp_path / "simulated"
    reproduced = Path(shutil.copytree(reproduced, tmp_path / "reproduced"))
    assert main(["simulate", "study", "--out", str(simulated), "--participants", "2"]) == 0
    sim_before, rep_before = tree(simulated), tree(reproduced)
    assert TRUTH_WEIGHTS_FILE in sim_before
    err = cli_error(capsys, *reproduce_argv(world / "data", simulated))
    assert err == (f"error: {simulated}: --out: was made by `simulate study` (its record {OUTPUT_MARKER} "
                   "says so), and `study reproduce` replaces only a folder it made itself: choose "
                   "another --out")
    err = cli_error(capsys, "simulate", "study", "--out", reproduced, "--participants", "2")
    assert "was made by `study reproduce`" in err and "`simulate study` replaces only" in err
    err = cli_error(capsys, "simulate", "session", "--out", simulated, "--force", "--width", "320",
                    "--height", "240", "--fps", "5")  # --force overwrote truth_weights.csv
    assert "was made by `simulate study`" in err
    assert tree(simulated) == sim_before and tree(reproduced) == rep_before


def test_a_folder_inside_another_commands_folder_is_refused(study, tmp_path, capsys):
    """OUT/sessions/P01 of `simulate study --video` is that command's (its record lists it)."""
    simulated = tmp_path / "simulated"
    simulate_study(study, simulated, 1, seed=1)
    listed = read_marker(simulated)["files"]
    # stand-in for --video (rendering is slow): the record lists a session folder's files
    (simulated / "sessions" / "P01").mkdir(parents=True)
    (simulated / "sessions" / "P01" / "session.toml").write_text('participant = "P01"\n')
    write_text_atomic(simulated / OUTPUT_MARKER, json.dumps(
        {**read_marker(simulated), "files": {**listed, "sessions/P01/session.toml":
                                             sha256_file(simulated / "sessions/P01/session.toml")}}))
    before = tree(simulated)
    err = cli_error(capsys, "simulate", "session", "--out", simulated / "sessions" / "P01", "--force",
                    "--width", "320", "--height", "240", "--fps", "5")
    assert f"is inside {simulated}, which `simulate study` made whole" in err
    assert tree(simulated) == before


def test_an_older_versions_folder_is_refused_and_named(world, reproduced, tmp_path, capsys):
    """No record, provenance only (an earlier version's study reproduce folder): refused, with
    what to do; the older folder is left as it was."""
    out = Path(shutil.copytree(reproduced, tmp_path / "result"))
    (out / OUTPUT_MARKER).unlink()
    before = tree(out)
    err = cli_error(capsys, *reproduce_argv(world / "data", out))
    assert "(made by `study reproduce`) but no record" in err and "older version" in err
    assert tree(out) == before


def test_review_study_records_what_it_rewrites(world, reproduced, tmp_path):
    """A later stage that writes into a recorded folder keeps the record true, so the command
    that made the folder may still replace it."""
    out = Path(shutil.copytree(reproduced, tmp_path / "result"))
    assert main(["review", "--study", str(out)]) == 0
    record = read_marker(out)
    assert record["command"] == "study reproduce"
    assert record["files"]["study.rrd"] == sha256_file(out / "study.rrd")
    assert main(reproduce_argv(world / "data", out)) == 0


def test_a_recorded_write_killed_before_its_rename_leaves_the_folder_replaceable(tmp_path, monkeypatch):
    with staged_directory(tmp_path / "out", command="test") as staging:
        (staging / "status.parquet").write_text("old")
    target = tmp_path / "out" / "status.parquet"

    real = os.replace

    def killed(source, destination, **kwargs):
        if Path(destination) == target:  # stands in for a kill between the record and the rename
            raise KeyboardInterrupt
        return real(source, destination, **kwargs)

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt), recorded_write(target) as tmp:
        tmp.write_text("new")
    monkeypatch.undo()
    assert target.read_text() == "old" and len(read_marker(tmp_path / "out")["files"]["status.parquet"]) == 2
    assert not survey(tmp_path / "out", command="test").foreign
    with recorded_write(target) as tmp:
        tmp.write_text("new")
    assert read_marker(tmp_path / "out")["files"]["status.parquet"] == sha256_file(target)
    with staged_directory(tmp_path / "out", command="test") as staging:
        pass
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [OUTPUT_MARKER]


def test_participant_study_is_refused_by_run(world, tmp_path, capsys):
    """Point 5: participant `study` is OUT/study/: the study tables' swap deleted its outputs."""
    session = Path(shutil.copytree(world / "sessions" / "P04", tmp_path / "sessions" / "P04"))
    manifest = session / "session.toml"
    manifest.write_text(manifest.read_text().replace('"P04"', '"study"')
                        .replace("../../data", str(world / "data")))
    err = cli_error(capsys, "run", session, "--out", tmp_path / "out", "--trials", "2")
    assert err.startswith(f"error: {manifest}: participant: participant id 'study': expected a name "
                          "other than 'study'")
    assert not (tmp_path / "out").exists()


def test_participant_study_fails_only_its_session_in_study_run(world, tmp_path, capsys):
    sessions = tmp_path / "sessions"
    good = Path(shutil.copytree(world / "sessions" / "P04", sessions / "P04"))
    bad = Path(shutil.copytree(good, sessions / "x-study"))
    for folder, participant in ((good, "P04"), (bad, "study")):
        manifest = folder / "session.toml"
        manifest.write_text(manifest.read_text().replace('"P04"', f'"{participant}"')
                            .replace("../../data", str(world / "data")))
    out = tmp_path / "out"
    code = main(["study", "run", str(sessions), "--out", str(out), "--trials", "2", "--workers", "1"])
    printed = capsys.readouterr()
    assert code == 1 and "Traceback" not in printed.out + printed.err
    assert "participant id 'study'" in " ".join(printed.out.split())
    assert (out / "P04" / "weights.parquet").is_file() and (out / STUDY_DIR / "weights.parquet").is_file()
    assert read_marker(out / STUDY_DIR)["command"] == "study run"


def test_the_reserved_names_are_the_output_trees_own():
    assert STUDY_DIR in RESERVED_PARTICIPANTS


def test_a_study_runs_status_alone_is_recorded(tmp_path):
    """When the study task made no OUT/study (it failed), the status written there still comes
    with a record, so the next `study run` may replace it."""
    from pipeline.io.outputs import check_replaceable
    from pipeline.jobs import ClusterInfo, Options
    from pipeline.jobs.status import write_status

    out = tmp_path / "out"
    cluster = ClusterInfo("inproc://", 1, 1, 0, True, None)
    for _ in range(2):
        report = write_status(out, [], [], options=Options(out=out), cluster=cluster)
        record = read_marker(out / STUDY_DIR)
        assert record["command"] == "study run"
        assert record["files"] == {"status.parquet": sha256_file(report.path)}
        assert check_replaceable(out / STUDY_DIR, command="study run") is not None
