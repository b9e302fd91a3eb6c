"""Segmentation of simulated sessions of published participants (a few of them; all 19 in
`make accuracy`), and the transfer results computed from the segmented sequences."""

from __future__ import annotations

import functools
import subprocess
import sys

import pandas as pd
import pytest

from pipeline import accuracy
from pipeline.accuracy import (
    T_END_TOLERANCE_S,
    edit_alignment,
    evaluate_participant,
    published_sequences,
)
from pipeline.io.processes import machine_workers

# Rendering dominates, so the suite samples: the default profile on P04's canonical recording
# (36 s of video, 1280x720 at 25 fps), the hard profile on both of P05's recordings (140 s, at
# 960x540: its tags are smaller there, and it costs 40 % less than 1280x720 with both sequences
# still exact), which also carry the transfer check, and the real profile's idle hand and lens on
# P04's canonical recording at a lower resolution; `make accuracy` runs all 19, both tasks, all
# three profiles, at 1280x720 and 30 fps.
SAMPLE = {("default", "P04"): ("canonical",), ("hard", "P05"): ("canonical", "actual")}
SAMPLE_RENDER = {"default": {"width": 1280, "height": 720}, "hard": {"width": 960, "height": 540}}
# The real profile's sample: the idle hand and the lens (with [camera] in the manifest, as a lab
# would give it), 960x540 at 15 fps (at 640x360 detect's decimation loses the corner tags).
REAL_SAMPLE = ("P04", "canonical")
REAL_RENDER = {"width": 960, "height": 540, "fps": 15.0, "effects": ("lens", "idle_hand")}


def test_make_accuracy_runs_without_a_warning():
    """`make accuracy` runs `python -m pipeline.accuracy`: the package must not import
    that module first (runpy's RuntimeWarning about unpredictable behaviour)."""
    run = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-m", "pipeline.accuracy",
                          "--help"], capture_output=True, text=True, timeout=120, check=False)
    assert run.returncode == 0 and "RuntimeWarning" not in run.stderr, run.stderr


def _fake_scores(study, data_dir, participant, *, sequences, work, profile, detect_workers,
                 given=None, **_):
    """What evaluate_participant returns, made up from the arguments (no rendering): a step
    wrong in P06's hard recordings, all else exact. The detect workers it was given go to a
    file of its own in the folder `given` (forked workers write there too, without racing)."""
    from pipeline.simulate import RecordingScore

    if given is not None:
        (given / f"{profile}-{participant}").write_text(str(detect_workers))
    wrong = (1,) if (profile, participant) == ("hard", "P06") else ()
    return [RecordingScore(participant, task, profile, len(seq), not wrong, len(wrong), wrong, (),
                           0.1 * int(participant[1:])) for task, seq in sequences.items()], work


def test_the_harness_scores_the_same_whatever_the_worker_count(study_data, monkeypatch, capfd,
                                                                 tmp_path):
    """`--workers` spreads participants over processes (forked: they see the patched function);
    the printed lines (in the order they finish) and the summary are the same."""
    argv = ["--data", str(study_data), "--no-write", "--profiles", "default", "hard",
            "--participants", "P04", "P05", "P06"]
    printed, given = {}, {}
    for workers in (1, 2):
        given[workers] = tmp_path / f"workers-{workers}"
        given[workers].mkdir()
        monkeypatch.setattr(accuracy, "evaluate_participant",
                            functools.partial(_fake_scores, given=given[workers]))
        assert accuracy.main([*argv, "--workers", str(workers)]) == 0
        printed[workers] = capfd.readouterr().out.splitlines()
    lines = [line for line in printed[1] if " exact=" in line]
    assert len(lines) == 3 * 2 * 2 and sorted(lines) == sorted(x for x in printed[2] if " exact=" in x)
    # participants side by side detect in one process each; one at a time, over every core
    for workers, each in ((2, "1"), (1, str(machine_workers()))):
        assert sorted(f.name for f in given[workers].iterdir()) == sorted(
            f"{p}-{q}" for p in ("default", "hard") for q in ("P04", "P05", "P06"))
        assert {f.read_text() for f in given[workers].iterdir()} == {each}
    summary = [line for line in printed[1] if " exact=" not in line]
    assert summary == [line for line in printed[2] if " exact=" not in line]
    hard = next(line for line in summary if line.split()[0] == "hard")
    # recordings, exact ones, steps right: 3 x (6 + 17) steps, one wrong in each of P06's two
    assert hard.split()[1:4] == ["6", "4", f"{1 - 2 / 69:.6f}"]


def test_a_recording_a_stage_fails_on_is_scored_missed_and_the_others_go_on():
    """Detect fails on `actual`: segment runs on `canonical` only, and `actual` scores as no step
    found (not exact, every true step missed, none a confident wrong step)."""
    from pipeline.jobs.outcome import DONE, FAILED, Outcome

    calls = []

    def stage(name, fails=()):
        def run(tasks):
            calls.append((name, list(tasks)))
            error = "error: actual.mcap: /overhead/video: no corner tags"
            return [Outcome("S", "P04", t, name, FAILED if t in fails else DONE,
                            error=error if t in fails else None) for t in tasks]
        return run

    failed = accuracy.run_stages(["canonical", "actual"], stages=(
        stage("ingest"), stage("detect", fails=("actual",)), stage("segment")))
    assert calls == [("ingest", ["canonical", "actual"]), ("detect", ["canonical", "actual"]),
                     ("segment", ["canonical"])]
    assert failed == {"actual": "detect: error: actual.mcap: /overhead/video: no corner tags"}
    truth = pd.DataFrame({"step": [0, 1, 2], "action_id": [4, 2, 7], "t_start": [1.0, 3.0, 5.0],
                          "t_end": [2.0, 4.0, 6.0]})
    score = accuracy.score_recording(accuracy.NO_ACTIONS, truth, "P04", task="actual", profile="real")
    assert (score.exact, score.edit_distance, score.wrong_steps, score.unflagged_wrong) == (False, 3, (), ())


def test_edit_alignment_by_hand():
    assert edit_alignment([0, 1, 2], [0, 1, 2]) == (0, {0, 1, 2})
    distance, kept = edit_alignment([0, 1, 2, 3], [0, 2, 3])  # one step missed
    assert distance == 1 and kept == {0, 1, 2}
    distance, kept = edit_alignment([0, 1, 2], [0, 5, 2])  # one step wrong
    assert distance == 1 and kept == {0, 2}


@pytest.fixture(scope="module")
def evaluated(study, study_data, tmp_path_factory):
    sequences = published_sequences(study, study_data)
    work = tmp_path_factory.mktemp("accuracy")
    results = {}
    for (profile, participant), tasks in SAMPLE.items():
        results[(profile, participant)] = evaluate_participant(
            study, study_data, participant, work=work, profile=profile, fps=25.0,
            sequences={task: sequences[participant][task] for task in tasks}, **SAMPLE_RENDER[profile])
    return sequences, results


def test_default_profile_is_exact(evaluated):
    _, results = evaluated
    for (profile, participant), (scores, _) in results.items():
        if profile != "default":
            continue
        for score in scores:
            assert score.exact, (participant, score.task, score.wrong_steps)
            assert score.max_t_end_error_s <= T_END_TOLERANCE_S, (participant, score.task)
            # every t_start and t_end within 0.5 s of the truth, or flagged
            assert not score.unflagged_mistimed, (participant, score.task, score.mistimed_steps)


@pytest.fixture(scope="module")
def real(study, study_data, tmp_path_factory):
    """The real-profile sample: its score, and its actions table."""
    from pipeline.jobs import catalog
    from pipeline.model.session import load_session

    participant, task = REAL_SAMPLE
    sequence = published_sequences(study, study_data)[participant][task]
    (score,), folder = evaluate_participant(study, study_data, participant, profile="real",
                                            work=tmp_path_factory.mktemp("accuracy-real"),
                                            sequences={task: sequence}, **REAL_RENDER)
    session = load_session(folder / "session.toml", study)
    assert session.camera is not None  # detect is told the lens
    actions = pd.read_parquet(catalog.path("actions", folder / "out", session, task))
    return score, actions.sort_values("step")


def test_real_profile_sequence_is_exact(real):
    """The idle hand lands on the short bolt 0.9 s after it comes to rest and stays 5.5 s (over
    the screw-short-bolt dwell): the place is still observed."""
    score, _ = real
    assert score.exact, (score.participant, score.task, score.wrong_steps)


def test_real_profile_steps_never_overlap(real):
    _, actions = real
    assert (actions.t_end.to_numpy()[:-1] <= actions.t_start.to_numpy()[1:]).all(), actions


def test_real_profile_no_wrong_step_goes_unflagged(real):
    """Every step right in its action and within 0.5 s in its times, or flagged."""
    score, _ = real
    assert not score.unflagged_wrong, (score.task, score.wrong_steps, score.mistimed_steps)


def test_hard_profile_errors_are_flagged(evaluated):
    _, results = evaluated
    scores = [s for (profile, _), (found, _) in results.items() if profile == "hard" for s in found]
    steps = sum(s.steps for s in scores)
    assert 1 - sum(s.edit_distance for s in scores) / steps >= 0.97
    # the hard profile's target is on actions only: a mistimed step may go unflagged there
    unflagged = [sorted(set(s.unflagged_wrong) - set(s.unflagged_mistimed)) for s in scores]
    assert not any(unflagged), unflagged


def test_transfer_from_video_equals_transfer_from_published_sequences(study, study_data, evaluated):
    """The published sequences of the participant rendered with both tasks, transferred in
    memory, against the whole pipeline run on its rendered videos."""
    from pipeline.jobs import Context, Key, Options, make
    from pipeline.jobs.reproduce import load_published_study, locate_inputs
    from pipeline.model.session import load_session
    from pipeline.transfer.stage import TransferConfig, tabulate, transfer_participant

    _, results = evaluated
    joined = load_published_study(study, locate_inputs(study_data))
    config = TransferConfig()
    both = [key for key, tasks in SAMPLE.items() if set(tasks) == set(study.tasks)]
    assert both, "the sample renders no participant with both tasks"
    for profile, participant in both:
        scores, folder = results[(profile, participant)]
        # The transfer needs both sequences right; with them right, hard-profile timing errors
        # cannot reach it (it reads only the order of the steps).
        assert all(score.exact for score in scores), [score.wrong_steps for score in scores]
        session = load_session(folder / "session.toml", study)
        tables = make("transfer", Key(session), Context(study, Options(out=folder / "out", force=True,
                                                                        transfer=config))).tables
        published = tabulate([transfer_participant(study, joined.participant(study, participant), config)],
                             config, study=study)
        predictions, weights = published.predictions, published.weights
        expected = predictions[predictions.participant == participant]
        pd.testing.assert_frame_equal(tables.predictions.reset_index(drop=True),
                                      expected.reset_index(drop=True))
        expected_weights = weights[weights.participant == participant]
        pd.testing.assert_frame_equal(tables.weights.reset_index(drop=True),
                                      expected_weights.reset_index(drop=True))
