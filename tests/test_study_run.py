"""`pipeline study run` over session folders equals `study reproduce` on the same data."""

from __future__ import annotations

import contextlib
import io
import shlex

import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.transfer.features import FEATURE_NAMES
from tests.builders import annotated_manifest, annotated_sessions

N = 3


@pytest.fixture(scope="module")
def sessions(study, tmp_path_factory):
    """Synthetic participants as annotated sessions (CSV demonstrations, no video)."""
    root = tmp_path_factory.mktemp("study")
    annotated_sessions(study, root, N, seed=2)
    return root


@pytest.fixture(scope="module")
def study_run(sessions):
    """`pipeline study run` over the sessions once: (OUT, what it printed)."""
    out = sessions / "out"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["study", "run", str(sessions / "sessions"), "--out", str(out), "--trials", "10"]) == 0
    return out, printed.getvalue()


def test_study_run_equals_reproduce(sessions, study_run):
    (out, printed), reproduced = study_run, sessions / "reproduced"
    assert "stopped" not in printed and f"t({N - 1})" in printed
    assert main(["study", "reproduce", "--data", str(sessions / "data"), "--out", str(reproduced),
                 "--trials", "10"]) == 0
    for name in ("weights", "predictions", "summary", "tests"):
        ours = pd.read_parquet(out / "study" / f"{name}.parquet")
        theirs = pd.read_parquet(reproduced / f"{name}.parquet")
        pd.testing.assert_frame_equal(ours, theirs, check_exact=False, rtol=1e-12)
    demos = pd.read_parquet(out / "study" / "demonstrations.parquet")
    assert set(demos.source) == {"annotation"}
    assert (out / "study" / "study.rrd").is_file()
    for person in ("P01", "P02", "P03"):
        assert (out / person / "review.rrd").is_file()
    weights = pd.read_parquet(out / "P01" / "weights.parquet")
    assert list(weights.columns[2:8]) == list(FEATURE_NAMES) and len(weights) == 3  # + oracle


def test_review_of_the_study(study_run, capsys):
    out, _ = study_run
    (out / "study" / "study.rrd").unlink()
    assert main(["review", "--study", str(out)]) == 0
    assert (out / "study" / "study.rrd").is_file()
    assert "review written" in capsys.readouterr().out


def test_session_without_questionnaire_stops_after_segmenting(sessions, tmp_path, capsys):
    folder = tmp_path / "P09"
    folder.mkdir()
    for task in ("canonical", "actual"):
        (folder / f"{task}.csv").write_text(
            (sessions / "sessions" / "P01" / f"{task}.csv").read_text())
    (folder / "session.toml").write_text(annotated_manifest("P09", questionnaire=None))
    assert main(["run", str(folder), "--out", str(tmp_path / "out")]) == 0
    assert "stopped after segmenting" in capsys.readouterr().out
    assert not (tmp_path / "out" / "P09" / "predictions.parquet").exists()


def test_missing_stage_output_names_the_command(study, sessions, tmp_path, capsys):
    folder = tmp_path / "P05"
    folder.mkdir()
    (folder / "canonical.mp4").write_bytes(b"")
    (folder / "session.toml").write_text(
        'participant = "P05"\n[recordings.canonical]\nvideo = "canonical.mp4"\n')
    assert main(["segment", str(folder), "--out", str(tmp_path / "out")]) == 2
    printed = capsys.readouterr().err
    command = printed.split("run `", 1)[1].split("` first", 1)[0]  # runnable as printed:
    assert shlex.split(command)[-4:] == ["detect", str(folder), "--out", str(tmp_path / "out")]
