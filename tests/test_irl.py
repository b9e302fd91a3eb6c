"""IRL: exact expectations against enumeration, the gradient, published weights, recovery."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.join.stage import ParticipantData
from pipeline.model.tasks import build_task_graph
from pipeline.simulate.study import simulate_participant
from pipeline.transfer import reference
from pipeline.transfer.features import state_features
from pipeline.transfer.irl import (
    demo_feature_counts,
    expected_feature_counts,
    fit_weights,
    greedy_visitation,
    log_likelihood,
    soft_visitation,
)
from pipeline.transfer.planning import best_actions, value_iteration
from pipeline.transfer.stage import TransferConfig, transfer_participant


@pytest.fixture(scope="module")
def canonical(study):
    graph = build_task_graph(study.canonical)
    phi = state_features(graph, np.random.default_rng(5).integers(1, 8, size=(6, 2)))
    return graph, phi


def path_features(graph, phi, sequence):
    return phi[graph.path(sequence)[1:]].sum(axis=0)


def test_soft_expectation_equals_enumeration_of_all_orders(study, canonical):
    graph, phi = canonical
    weights = np.array([0.3, 1.2, 0.5, 0.9, 2.0, 0.1])
    orders = list(reference.trajectories(study.canonical))
    assert len(orders) == 180  # 6! / 2 / 2: two precedence constraints
    counts = np.array([path_features(graph, phi, order) for order in orders])
    p = np.exp(counts @ weights)
    p /= p.sum()
    np.testing.assert_allclose(expected_feature_counts(graph, phi, weights, method="maxent"), p @ counts)
    for layer in range(graph.n_steps + 1):
        assert soft_visitation(graph, phi @ weights)[graph.layer_slice(layer)].sum() == \
            pytest.approx(1.0)


def greedy_by_recursion(graph, reward, state=0, prob=1.0, out=None):
    """Expected visits of the greedy policy, ties split evenly, one branch at a time."""
    out = np.zeros(graph.n_states) if out is None else out
    out[state] += prob
    succ = graph.successor[state]
    if (succ < 0).all():
        return out
    values = value_iteration(graph, reward)
    q = np.where(succ >= 0, reward[state] + values[np.where(succ >= 0, succ, 0)], -np.inf)
    best = np.flatnonzero(best_actions(q))
    for action in best:
        greedy_by_recursion(graph, reward, int(succ[action]), prob / len(best), out)
    return out


def test_greedy_expectation_splits_ties_exactly(study):
    graph = build_task_graph(study.canonical)
    phi = state_features(graph, np.full((6, 2), 3.0))  # equal ratings: many ties
    weights = np.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    visits = greedy_visitation(graph, phi @ weights)
    np.testing.assert_allclose(visits, greedy_by_recursion(graph, phi @ weights))
    assert 0 < visits[graph.layer_slice(1)].max() < 1  # there really were ties
    np.testing.assert_allclose(expected_feature_counts(graph, phi, weights, method="paper"), visits @ phi)


def test_maxent_gradient_matches_finite_differences(canonical):
    graph, phi = canonical
    demo = [1, 4, 2, 0, 3, 5]
    weights = np.array([0.7, 1.1, 0.4, 1.6, 0.9, 0.3])
    gradient = demo_feature_counts(graph, phi, demo) - expected_feature_counts(
        graph, phi, weights, method="maxent")
    h = 1e-6
    numeric = [(log_likelihood(graph, phi, weights + h * e, demo)
                - log_likelihood(graph, phi, weights - h * e, demo)) / (2 * h)
               for e in np.eye(6)]
    np.testing.assert_allclose(gradient, numeric, rtol=1e-5, atol=1e-8)


def test_fit_reports_iterations_and_convergence(canonical):
    graph, phi = canonical
    fit = fit_weights(graph, phi, [0, 3, 1, 4, 2, 5], method="paper")
    assert fit.converged and 1 <= fit.iterations < 10_000
    capped = fit_weights(graph, phi, [0, 3, 1, 4, 2, 5], method="maxent", max_iter=2)
    assert capped.iterations == 2 and not capped.converged
    with pytest.raises(ValueError, match="unknown IRL method"):
        fit_weights(graph, phi, [0, 3, 1, 4, 2, 5], method="bayes")  # type: ignore[arg-type]


def test_paper_method_reproduces_published_p04_weights(study, study_data):
    from pipeline.jobs.reproduce import load_published_study, locate_inputs

    joined = load_published_study(study, locate_inputs(study_data))
    data = joined.participant(study, "P04")
    graph = build_task_graph(study.canonical)
    fit = fit_weights(graph, state_features(graph, data.canonical_ratings),
                      data.canonical_sequence, method="paper")
    published = [1.173, 1.173, 0.761, 0.761, 1.326, 0.428]
    np.testing.assert_allclose(fit.weights, published, atol=0.005)


def test_both_methods_recover_synthetic_preferences(study):
    """Demonstrations from the optimal policy of known weights -> actual-task accuracy >= 0.95."""
    rng = np.random.default_rng(0)
    config = TransferConfig(trials=1)
    accuracy = {"paper": [], "maxent": []}
    for number in range(1, 61):
        person = simulate_participant(study, number, rng)
        data = ParticipantData(person.participant,
                               person.ratings["canonical"][:, :2].astype(float),
                               person.ratings["actual"][:, :2].astype(float),
                               person.sequences["canonical"], person.sequences["actual"])
        result = transfer_participant(study, data, config)
        for method in accuracy:
            accuracy[method].append(result.predictions[method].mean_accuracy)
    for method, values in accuracy.items():
        assert np.mean(values) >= 0.95, method
