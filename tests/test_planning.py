"""Features and value iteration, checked by hand and against plain-Python references."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.model.tasks import build_task_graph
from pipeline.transfer import reference
from pipeline.transfer.features import state_features
from pipeline.transfer.planning import best_actions, q_values, value_iteration
from tests.helpers import TOY_TASK, study_with


@pytest.fixture(scope="module")
def toy():
    return build_task_graph(study_with({"toy": TOY_TASK}).tasks["toy"])


def state(graph, counts, last, prev):
    return graph.index[(*counts, last, prev)]


def test_value_iteration_by_hand(toy):
    s = {name: state(toy, *key) for name, key in {
        "start": ((0, 0, 0), -1, -1), "a": ((1, 0, 0), 0, -1), "b": ((0, 1, 0), 1, -1),
        "ab": ((1, 1, 0), 1, 0), "ac": ((1, 0, 1), 2, 0), "ba": ((1, 1, 0), 0, 1),
        "abc": ((1, 1, 1), 2, 1), "acb": ((1, 1, 1), 1, 2), "bac": ((1, 1, 1), 2, 0)}.items()}
    assert len(set(s.values())) == 9
    reward = np.zeros(9)
    for name, r in {"a": 1, "b": 2, "ac": 3, "ba": 1, "abc": 5, "bac": 1}.items():
        reward[s[name]] = r
    values = value_iteration(toy, reward)
    # V(abc)=5, V(acb)=0, V(bac)=1; V(ab)=0+5, V(ac)=3+0, V(ba)=1+1;
    # V(a)=1+max(5,3)=6, V(b)=2+2=4; V(start)=0+max(6,4)=6
    expected = {"abc": 5, "acb": 0, "bac": 1, "ab": 5, "ac": 3, "ba": 2, "a": 6, "b": 4, "start": 6}
    for name, v in expected.items():
        assert values[s[name]] == pytest.approx(v), name
    q = q_values(toy, reward, values, s["a"])  # Q(a, b) = 1 + V(ab), Q(a, c) = 1 + V(ac)
    assert q[1] == pytest.approx(6) and q[2] == pytest.approx(4) and q[0] == -np.inf
    assert list(np.flatnonzero(best_actions(q_values(toy, reward, values, s["start"])))) == [0]


def test_ties_are_detected_relatively():
    q = np.array([1.0, 1.0 + 1e-12, 0.9, -np.inf])
    assert list(best_actions(q)) == [True, True, False, False]
    assert list(best_actions(np.array([1e6, 1e6 * (1 + 1e-6)]))) == [False, True]


def test_features_by_hand(toy):
    ratings = np.array([[1, 2], [3, 4], [5, 6]])
    raw = state_features(toy, ratings, normalise=False)
    at = lambda *key: raw[state(toy, *key)]  # noqa: E731
    np.testing.assert_allclose(at((0, 0, 0), -1, -1), 0)
    # after "a" alone: psi = 1/3, no previous action
    np.testing.assert_allclose(at((1, 0, 0), 0, -1), [1 / 3, 2 / 3, 2 / 3, 4 / 3, 0, 0])
    # "a" then "c": psi = 2/3, c's ratings, same part p1, a has no tool
    np.testing.assert_allclose(at((1, 0, 1), 2, 0), [10 / 3, 4, 5 / 3, 2, 1, 0])
    # "c" then "b": different parts, both use tool t
    np.testing.assert_allclose(at((1, 1, 1), 1, 2), [3, 4, 0, 0, 0, 1])
    normalised = state_features(toy, ratings)
    np.testing.assert_allclose(normalised, raw / np.linalg.norm(raw, axis=0))
    np.testing.assert_allclose(np.linalg.norm(normalised, axis=0), 1)


def test_tool_less_action_shares_a_tool_only_with_itself(study):
    graph = build_task_graph(study.actual)
    raw = state_features(graph, np.ones((8, 2)), normalise=False)
    bolt_twice = graph.index[(1, 0, 2, 0, 0, 0, 0, 0, 2, 2)]
    wing_then_bolt = graph.index[(1, 0, 1, 0, 0, 0, 0, 0, 2, 0)]
    assert raw[bolt_twice, 5] == 1 and raw[wing_then_bolt, 5] == 0
    assert raw[wing_then_bolt, 4] == 1  # main wing and its bolt: same part


def test_matches_dictionary_value_iteration(study):
    rng = np.random.default_rng(3)
    for task in (study.canonical, study.actual):
        graph = build_task_graph(task)
        reward = rng.random(graph.n_states)
        fast = value_iteration(graph, reward)
        keyed = {s: reward[graph.index[(*s[0], s[1], s[2])]] for s in reference.successors(task)}
        naive = reference.value_iteration(reference.successors(task), keyed.__getitem__)
        assert len(naive) == graph.n_states
        for key, v in naive.items():
            assert fast[graph.index[(*key[0], key[1], key[2])]] == pytest.approx(v)


def test_batched_sweep_equals_one_at_a_time(study):
    graph = build_task_graph(study.actual)
    rewards = np.random.default_rng(4).random((graph.n_states, 7))
    batch = value_iteration(graph, rewards)
    for k in range(7):
        np.testing.assert_allclose(batch[:, k], value_iteration(graph, rewards[:, k]))
