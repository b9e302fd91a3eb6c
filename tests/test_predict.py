"""Predictions: exact tie-broken accuracy, baselines, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.model.tasks import build_task_graph
from pipeline.transfer.baselines import baseline_rng, random_actions, random_weights
from pipeline.transfer.features import state_features
from pipeline.transfer.predict import predict_sequence
from tests.helpers import TOY_TASK, study_with

ACTUAL_DEMO = [0, 2, 4, 2, 4, 2, 2, 4, 4, 1, 3, 5, 6, 6, 6, 6, 7]


def test_tied_prediction_scores_one_over_ties():
    graph = build_task_graph(study_with({"toy": TOY_TASK}).tasks["toy"])
    phi = state_features(graph, np.array([[2, 2], [2, 2], [2, 2]]))
    # Only effort features, equal ratings: every first action ties.
    pred = predict_sequence(graph, phi, np.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0]), [0, 2, 1])
    assert list(pred.predicted[0]) == [0, 1]
    assert pred.accuracy[0] == pytest.approx(0.5)
    # With a same-part preference, after "a" the same-part "c" is the one best action.
    pred = predict_sequence(graph, phi, np.array([0, 0, 0, 0, 1.0, 0]), [0, 2, 1])
    assert list(pred.predicted[1]) == [2] and pred.accuracy[1] == 1.0
    pred = predict_sequence(graph, phi, np.array([0, 0, 0, 0, 1.0, 0]), [0, 1, 2])
    assert pred.accuracy[1] == 0.0


def test_random_actions_is_one_over_feasible(study):
    graph = build_task_graph(study.actual)
    pred = random_actions(graph, ACTUAL_DEMO)
    assert pred.accuracy[0] == pytest.approx(1 / 3)  # main wing, tail wing, propeller
    assert list(pred.predicted[0]) == [0, 1, 6]
    assert pred.accuracy[-1] == 1.0  # only the propeller base is left


def test_random_weights_batch_equals_one_trial_at_a_time(study):
    graph = build_task_graph(study.actual)
    phi = state_features(graph, np.random.default_rng(1).integers(1, 8, size=(8, 2)))
    batched = random_weights(graph, phi, ACTUAL_DEMO, rng=baseline_rng(0, "P01"), trials=20)
    weights = baseline_rng(0, "P01").random((20, 6))
    loop = np.mean([predict_sequence(graph, phi, w, ACTUAL_DEMO).accuracy for w in weights], axis=0)
    np.testing.assert_allclose(batched.accuracy, loop)


def test_random_weights_are_seeded_per_participant(study):
    graph = build_task_graph(study.actual)
    phi = state_features(graph, np.random.default_rng(2).integers(1, 8, size=(8, 2)))
    a = random_weights(graph, phi, ACTUAL_DEMO, rng=baseline_rng(0, "P01"))
    b = random_weights(graph, phi, ACTUAL_DEMO, rng=baseline_rng(0, "P01"))
    other_seed = random_weights(graph, phi, ACTUAL_DEMO, rng=baseline_rng(1, "P01"))
    other_participant = random_weights(graph, phi, ACTUAL_DEMO, rng=baseline_rng(0, "P02"))
    np.testing.assert_array_equal(a.accuracy, b.accuracy)
    np.testing.assert_array_equal(a.q_values, b.q_values)
    assert not np.array_equal(a.q_values, other_seed.q_values)
    assert not np.array_equal(a.q_values, other_participant.q_values)

