"""Segmentation of simulated sessions of published participants (a few of them; all 19 in
`make accuracy`), and the transfer results computed from the segmented sequences."""

from __future__ import annotations

import pandas as pd
import pytest

from pipeline.simulate.evaluate import (
    T_END_TOLERANCE_S,
    edit_alignment,
    evaluate_participant,
    published_sequences,
)

# One participant per profile keeps the suite within its time budget (each renders, ingests and
# detects about 4 minutes of 1280x720 video); `make accuracy` runs all 19.
SAMPLE = {"default": ["P04"], "hard": ["P05"]}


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
    for profile, participants in SAMPLE.items():
        for participant in participants:
            results[(profile, participant)] = evaluate_participant(
                study, study_data, participant, sequences=sequences[participant], work=work,
                profile=profile, fps=25.0)
    return sequences, results


def test_default_profile_is_exact(evaluated):
    _, results = evaluated
    for (profile, participant), (scores, _) in results.items():
        if profile != "default":
            continue
        for score in scores:
            assert score.exact, (participant, score.task, score.wrong_steps)
            assert score.max_t_end_error_s <= T_END_TOLERANCE_S, (participant, score.task)


def test_hard_profile_errors_are_flagged(evaluated):
    _, results = evaluated
    scores = [s for (profile, _), (found, _) in results.items() if profile == "hard" for s in found]
    steps = sum(s.steps for s in scores)
    assert 1 - sum(s.edit_distance for s in scores) / steps >= 0.97
    assert all(not s.unflagged_wrong for s in scores), [s.unflagged_wrong for s in scores]


def test_transfer_from_video_equals_transfer_from_published_sequences(study, study_data, evaluated):
    """The published sequences of just these participants, transferred in memory, against the
    whole pipeline run on their rendered videos."""
    from pipeline.jobs.reproduce import load_published_study, locate_inputs
    from pipeline.jobs.session import transfer_session
    from pipeline.model.session import load_session
    from pipeline.transfer.stage import TransferConfig, tabulate, transfer_participant

    _, results = evaluated
    joined = load_published_study(study, locate_inputs(study_data))
    config = TransferConfig()
    for (profile, participant), (_, folder) in results.items():
        if profile != "default":
            continue
        session = load_session(folder / "session.toml", study)
        tables = transfer_session(study, session, folder / "out", config=config)
        published = tabulate([transfer_participant(study, joined.participant(study, participant), config)],
                             config)
        predictions, weights = published.predictions, published.weights
        expected = predictions[predictions.participant == participant]
        pd.testing.assert_frame_equal(tables.predictions.reset_index(drop=True),
                                      expected.reset_index(drop=True))
        expected_weights = weights[weights.participant == participant]
        pd.testing.assert_frame_equal(tables.weights.reset_index(drop=True),
                                      expected_weights.reset_index(drop=True))
