"""State graphs: the published counts, structure, and feasibility reports."""

from __future__ import annotations

import numpy as np

from pipeline.model.tasks import NONE, build_task_graph, is_feasible
from tests.helpers import TOY_TASK, study_with


def test_published_state_counts(study):
    assert build_task_graph(study.canonical).n_states == 175
    assert build_task_graph(study.actual).n_states == 3224


def test_toy_graph_by_hand():
    toy = study_with({"toy": TOY_TASK}).tasks["toy"]
    graph = build_task_graph(toy)
    # start; a | b; ab, ac, ba; abc, acb, bac  (c needs a)
    assert graph.n_states == 9
    assert list(np.diff(graph.layer_start)) == [1, 2, 3, 3]
    assert int(graph.terminal.sum()) == 3
    assert list(graph.feasible(0)) == [0, 1]


def test_edges_are_consistent(study):
    graph = build_task_graph(study.actual)
    edges = graph.edges
    assert len(edges) == int((graph.successor >= 0).sum())
    state, action, nxt = edges.T
    expected_counts = graph.counts[state].astype(int)
    expected_counts[np.arange(len(edges)), action] += 1
    assert np.array_equal(graph.counts[nxt], expected_counts)
    assert np.array_equal(graph.last[nxt], action)
    assert np.array_equal(graph.prev[nxt], graph.last[state])
    assert np.all(graph.layer[nxt] == graph.layer[state] + 1)
    assert graph.last[0] == NONE and graph.prev[0] == NONE
    assert np.all(graph.counts[graph.terminal].sum(axis=1) == 17)


def test_graph_is_shared_and_read_only(study):
    graph = build_task_graph(study.actual)
    assert build_task_graph(study.actual) is graph
    assert not graph.successor.flags.writeable


def test_feasibility_reports_first_failing_step(study):
    actual = study.actual
    good = [0, 2, 4, 2, 4, 2, 2, 4, 4, 1, 3, 5, 6, 6, 6, 6, 7]
    assert is_feasible(actual, good)
    bad = [0, 2, 4, 4, 2, 2, 2, 4, 4, 1, 3, 5, 6, 6, 6, 6, 7]
    result = is_feasible(actual, bad)
    assert (result.ok, result.step, result.action) == (False, 3, 4)
    assert "repetition 2 of 'screw long bolt into main wing' needs at least 2" in result.reason
    result = is_feasible(actual, [7])
    assert result.step == 0 and "needs 'screw propeller' done (0 of 4 so far)" in result.reason
    result = is_feasible(actual, good[:-1])
    assert not result and result.step == 16 and "incomplete" in result.reason
    path = build_task_graph(actual).path(good)
    assert len(path) == 18 and build_task_graph(actual).terminal[path[-1]]
