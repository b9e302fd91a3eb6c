"""`pipeline simulate session` and `pipeline run` on a small rendered session."""

from __future__ import annotations

import hashlib
import shutil

import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.io.mcap_video import read_recording_metadata
from pipeline.join.questionnaire import read_questionnaire
from pipeline.model.session import load_session
from pipeline.model.tasks import is_feasible
from pipeline.transfer.features import FEATURE_NAMES


@pytest.fixture(scope="module")
def session_dir(simulated_run):
    """The suite's shared rendered session (conftest.simulated_run: P03, seed 5, 960x540 at 8 fps)."""
    return simulated_run.session


def test_session_folder_is_complete(study, session_dir):
    session = load_session(session_dir, study)
    assert session.participant == "P03" and session.simulated.seed == 5
    truth = pd.read_csv(session_dir / "truth.csv")
    assert truth.groupby("task").size().to_dict() == {"actual": 17, "canonical": 6}
    assert truth.query("task == 'actual'").action_id.tolist()[:5] == [0, 2, 2, 2, 2]
    ratings = read_questionnaire(session.questionnaire, study).ratings
    assert set(ratings.participant) == {"P03"}


def test_run_goes_end_to_end_and_resumes(study, simulated_run, tmp_path, capsys):
    """The shared session's first run (conftest.simulated_run), then a second one on a copy."""
    session_dir, first = simulated_run.session, simulated_run.printed
    out = tmp_path / "out"
    shutil.copytree(simulated_run.out, out)
    for stage in ("ingest", "detect", "segment"):
        assert first.count(f"{stage} P03") == 2 and f"{stage} P03 actual: written" in first
    meta = read_recording_metadata(out / "P03" / "actual.mcap")
    assert meta["participant"] == "P03" and meta["transcoded"] == "false"
    # What the run produced: at 960x540 both sequences are the simulator's truth (feasible),
    # every method's predictions and weights, the features table and the review.
    truth = pd.read_csv(session_dir / "truth.csv")
    for task, n_steps in (("canonical", 6), ("actual", 17)):
        actions = pd.read_parquet(out / "P03" / f"{task}.actions.parquet")
        assert len(actions) == n_steps and set(actions.participant) == {"P03"}
        assert actions.action_id.tolist() == truth.query(f"task == '{task}'").action_id.tolist(), task
        assert is_feasible(study.tasks[task], actions.action_id.tolist()).ok
    demonstrations = pd.read_parquet(out / "P03" / "demonstrations.parquet")
    assert set(demonstrations.source) == {"video"} and len(demonstrations) == 6 + 17
    predictions = pd.read_parquet(out / "P03" / "predictions.parquet")
    assert predictions.groupby("method").size().to_dict() == {
        "maxent": 17, "oracle": 17, "paper": 17, "random_actions": 17, "random_weights": 17}
    assert predictions.accuracy.between(0, 1).all()
    weights = pd.read_parquet(out / "P03" / "weights.parquet")
    assert weights.method.tolist() == ["paper", "maxent", "oracle"]
    assert (weights[list(FEATURE_NAMES)].to_numpy() > 0).all()
    assert len(pd.read_parquet(out / "P03" / "features.parquet")) == 6 + 17
    assert (out / "P03" / "review.rrd").stat().st_size > (out / "P03" / "actual.mcap").stat().st_size / 2
    def stage_outputs() -> dict[str, bytes]:  # what the up-to-date stages wrote, byte for byte
        return {p.name: p.read_bytes() for p in (out / "P03").iterdir()
                if p.name.split(".")[0] in ("canonical", "actual")}

    before = stage_outputs()
    assert main(["run", str(session_dir), "--out", str(out), "--trials", "10"]) == 0  # as the first run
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


def test_a_session_of_one_task_renders_the_same_video(study, tmp_path):
    """The suite's accuracy sample renders one participant's canonical task only: a task
    rendered alone gets the video and truth it has in the whole session (the actual task,
    rendered second in a whole session, is the case a renumbering would break)."""
    import numpy as np

    from pipeline.model.session import Simulated
    from pipeline.simulate.session import render_session
    from pipeline.simulate.study import simulate_participant

    person = simulate_participant(study, 2, np.random.default_rng([0, 2]))
    alone = type(person)(person.participant, person.number, person.weights, person.ratings,
                         {"actual": person.sequences["actual"]})
    simulated = Simulated(0, 2, "default", width=320, height=240, fps=4.0)
    render_session(study, tmp_path / "both", person, simulated=simulated)
    render_session(study, tmp_path / "one", alone, simulated=simulated)
    assert not (tmp_path / "one" / "canonical.mp4").exists()
    def digest(path):  # a failing comparison of whole videos would make pytest diff megabytes
        return hashlib.sha256(path.read_bytes()).hexdigest()

    assert digest(tmp_path / "one" / "actual.mp4") == digest(tmp_path / "both" / "actual.mp4")
    both = pd.read_csv(tmp_path / "both" / "truth.csv")
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "one" / "truth.csv"),
                                  both[both.task == "actual"].reset_index(drop=True))
    assert load_session(tmp_path / "one" / "session.toml", study).recordings.keys() == {"actual"}


def test_a_changed_simulated_renders_again_and_never_over_a_users_file(study, tmp_path):
    """The render record (rendered.json): files rendered from one [simulated] are rendered
    again when it changes, by `pipeline run` and as a study run's task; a file that is not the
    rendered one (replaced, or not recorded) stops the render and is kept."""
    from pipeline.jobs.plan import SessionPlan, plan_tasks
    from pipeline.jobs.run import prepare_session
    from pipeline.model.errors import InputError
    from pipeline.model.session import RENDER_RECORD, Simulated
    from pipeline.simulate.session import manifest_text

    folder = tmp_path / "sim"
    folder.mkdir()
    manifest = folder / "session.toml"

    def write(seed: int) -> None:
        manifest.write_text(manifest_text("P07", ("canonical", "actual"), Simulated(
            seed=seed, user_id=7, width=320, height=240, fps=2.0)))

    def files() -> dict[str, bytes]:
        return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.name != "session.toml"}

    write(1)
    prepare_session(folder, study)
    first = files()
    assert set(first) == {"canonical.mp4", "actual.mp4", "truth.csv", "truth_weights.csv",
                          "questionnaire.csv", RENDER_RECORD}
    record = load_session(folder, study).render_record()
    assert record["simulated"]["seed"] == 1
    assert record["files"]["truth.csv"] == hashlib.sha256(first["truth.csv"]).hexdigest()
    prepare_session(folder, study)
    assert files() == first  # the same [simulated]: nothing rendered
    write(2)
    session = load_session(folder, study, check_files=False)
    assert session.needs_render()
    assert [s.stage for s in plan_tasks([SessionPlan("sim", folder, session)])[0]][0] == "render"
    prepare_session(folder, study)
    second = files()
    assert second["truth.csv"] != first["truth.csv"] and second["canonical.mp4"] != first["canonical.mp4"]
    assert load_session(folder, study).render_record()["simulated"]["seed"] == 2

    (folder / "questionnaire.csv").write_text("the lab's own answers\n")
    write(3)
    with pytest.raises(InputError) as refused:
        prepare_session(folder, study)
    assert refused.value.where == "simulated" and "questionnaire.csv was replaced" in str(refused.value)
    assert main(["run", str(folder), "--out", str(tmp_path / "out")]) == 2  # the user's exit code
    assert not (tmp_path / "out").exists()
    assert (folder / "questionnaire.csv").read_text() == "the lab's own answers\n"
    assert {n: b for n, b in files().items() if n != "questionnaire.csv"} == \
        {n: b for n, b in second.items() if n != "questionnaire.csv"}  # nothing else touched
    # files without a record are not known to be ours: kept as they are, never rendered over
    (folder / RENDER_RECORD).unlink()
    assert not load_session(folder, study, check_files=False).needs_render()
    (folder / "actual.mp4").unlink()
    with pytest.raises(InputError, match="is not a file rendered.json shows as rendered"):
        prepare_session(folder, study)
    assert (folder / "canonical.mp4").read_bytes() == second["canonical.mp4"]


def test_a_lens_other_than_the_manifests_camera_is_refused_before_rendering(study, tmp_path):
    """A new seed of a session with a lens draws another lens than its [camera] gives: detect
    would undistort with the wrong one, so the render stops and prints the values to paste."""
    from pipeline.jobs.run import prepare_session
    from pipeline.model.errors import InputError
    from pipeline.model.session import Simulated
    from pipeline.simulate.session import manifest_text, session_camera

    folder = tmp_path / "lens"
    folder.mkdir()
    first = Simulated(seed=1, user_id=7, width=320, height=240, fps=2.0, lens="wide")
    camera = session_camera(study, first, 7)
    text = manifest_text("P07", ("canonical", "actual"), first, camera)
    (folder / "session.toml").write_text(text.replace("seed = 1", "seed = 2"))
    with pytest.raises(InputError) as refused:
        prepare_session(folder, study)
    lens = session_camera(study, Simulated(seed=2, user_id=7, width=320, height=240, fps=2.0, lens="wide"), 7)
    assert refused.value.where == "camera" and f"fx = {lens.fx}" in str(refused.value)
    assert lens != camera and sorted(p.name for p in folder.iterdir()) == ["session.toml"]
    # as a user runs it: exit 2, one line naming the manifest's [camera], nothing written
    out = tmp_path / "out"
    assert main(["run", str(folder), "--out", str(out)]) == 2
    assert not out.exists() and sorted(p.name for p in folder.iterdir()) == ["session.toml"]
