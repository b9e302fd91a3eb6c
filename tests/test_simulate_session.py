"""`pipeline simulate session` and `pipeline run` on a small rendered session."""

from __future__ import annotations

import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.io.mcap_video import read_recording_metadata
from pipeline.join.questionnaire import read_questionnaire
from pipeline.model.session import load_session
from pipeline.model.tasks import is_feasible
from pipeline.transfer.features import FEATURE_NAMES


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "P03"
    assert main(["simulate", "session", "--out", str(out), "--participant", "3", "--seed", "5",
                 "--width", "640", "--height", "360", "--actual",
                 "0,2,2,2,2,4,4,4,4,1,3,5,6,6,6,6,7"]) == 0
    return out


def test_session_folder_is_complete(study, session_dir):
    session = load_session(session_dir, study)
    assert session.participant == "P03" and session.simulated.seed == 5
    truth = pd.read_csv(session_dir / "truth.csv")
    assert truth.groupby("task").size().to_dict() == {"actual": 17, "canonical": 6}
    assert truth.query("task == 'actual'").action_id.tolist()[:5] == [0, 2, 2, 2, 2]
    ratings = read_questionnaire(session.questionnaire, study).ratings
    assert set(ratings.participant) == {"P03"}


def test_run_goes_end_to_end_and_resumes(study, session_dir, tmp_path, capsys):
    """At 640x360 the object tags are too small to segment well: this checks the chain and
    its resumption, tests/test_accuracy.py checks the segmentation at 1280x720."""
    out = tmp_path / "out"
    assert main(["run", str(session_dir), "--out", str(out)]) == 0
    first = capsys.readouterr().out
    for stage in ("ingest", "detect", "segment"):
        assert first.count(f"{stage} P03") == 2 and f"{stage} P03 actual: written" in first
    meta = read_recording_metadata(out / "P03" / "actual.mcap")
    assert meta["participant"] == "P03" and meta["transcoded"] == "false"
    # What the run produced: complete feasible sequences, every method's predictions, weights.
    for task, n_steps in (("canonical", 6), ("actual", 17)):
        actions = pd.read_parquet(out / "P03" / f"{task}.actions.parquet")
        assert len(actions) == n_steps and set(actions.participant) == {"P03"}
        assert is_feasible(study.tasks[task], actions.action_id.tolist()).ok
    predictions = pd.read_parquet(out / "P03" / "predictions.parquet")
    assert predictions.groupby("method").size().to_dict() == {
        "maxent": 17, "oracle": 17, "paper": 17, "random_actions": 17, "random_weights": 17}
    assert predictions.accuracy.between(0, 1).all()
    weights = pd.read_parquet(out / "P03" / "weights.parquet")
    assert weights.method.tolist() == ["paper", "maxent", "oracle"]
    assert (weights[list(FEATURE_NAMES)].to_numpy() > 0).all()
    assert (out / "P03" / "review.rrd").stat().st_size > (out / "P03" / "actual.mcap").stat().st_size / 2
    def stage_outputs() -> dict[str, bytes]:  # what the up-to-date stages wrote, byte for byte
        return {p.name: p.read_bytes() for p in (out / "P03").iterdir()
                if p.name.split(".")[0] in ("canonical", "actual")}

    before = stage_outputs()
    assert main(["run", str(session_dir), "--out", str(out)]) == 0
    assert capsys.readouterr().out.count("up to date") == 7  # ingest, detect, segment x 2; transfer
    assert len(before) == 10 and stage_outputs() == before  # mcap, detections, detect, actions, quality


def test_a_failing_recording_gives_exit_1(session_dir, tmp_path, capsys):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "canonical.mp4").write_bytes((session_dir / "canonical.mp4").read_bytes())
    (broken / "actual.mp4").write_bytes(b"not a video" * 100)
    (broken / "session.toml").write_text('participant = "P03"\n[recordings.canonical]\n'
                                         'video = "canonical.mp4"\n[recordings.actual]\n'
                                         'video = "actual.mp4"\n')
    assert main(["ingest", str(broken), "--out", str(tmp_path / "out")]) == 1
    printed = capsys.readouterr().out
    assert "canonical: written" in printed and "actual: failed" in printed
    assert not (tmp_path / "out" / "P03" / "actual.mcap").exists()


def test_bad_manifest_gives_exit_2(tmp_path, capsys):
    (tmp_path / "session.toml").write_text('participant = "P03"\n[recordings.canonical]\n'
                                           'video = "nowhere.mp4"\n')
    assert main(["run", str(tmp_path)]) == 2
    assert "recordings.canonical.video: file not found" in capsys.readouterr().err


def test_infeasible_sequence_is_refused(tmp_path, capsys):
    assert main(["simulate", "session", "--out", str(tmp_path / "x"), "--canonical",
                 "3,0,1,4,2,5"]) == 2
    assert "--canonical: step 0" in capsys.readouterr().err


def test_study_video_sessions_match_the_study(study, tmp_path):
    out = tmp_path / "study"
    assert main(["simulate", "study", "--out", str(out), "--participants", "1", "--seed", "4",
                 "--video", "--width", "320", "--height", "240"]) == 0
    session = load_session(out / "sessions" / "P01", study)
    truth = pd.read_csv(out / "sessions" / "P01" / "truth.csv")
    published = pd.read_csv(out / "canonical_demos.csv", header=None)
    assert truth.query("task == 'canonical'").action_id.tolist() == published[0].tolist()
    assert session.simulated.user_id == 1 and session.simulated.seed == 4
