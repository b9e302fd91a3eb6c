"""`oracle`: the paper IRL fitted on the demonstration it then predicts, checked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.model.tasks import build_task_graph
from pipeline.transfer.oracle import accuracy_gap, fit_oracle
from pipeline.transfer.predict import predict_sequence
from tests.helpers import TOY_TASK, study_with

A, B, C = 0, 1, 2  # the toy task: a, b, then c (which needs a)


@pytest.fixture(scope="module")
def toy():
    """The toy graph and hand-made features: the state after b carries feature 0 (0.8), the
    state after a feature 1 (1.0); every other state is 0. Orders: abc, acb, bac."""
    graph = build_task_graph(study_with({"toy": TOY_TASK}).tasks["toy"])
    after_a, after_b = int(graph.successor[0, A]), int(graph.successor[0, B])
    phi = np.zeros((graph.n_states, 6))
    phi[after_b, 0] = 0.8
    phi[after_a, 1] = 1.0
    return graph, phi


def test_oracle_fits_a_demonstration_that_w0_does_not_explain(toy):
    """Demo b, a, c. At w0 = 1 the greedy policy starts with a (Q = 1.0 > 0.8): the
    demonstrated counts are (0.8, 0, ...), the expected (0, 1, ...), so one step of
    w <- w exp(0.6 g) gives w = (e^0.48, e^-0.6, 1, 1, 1, 1). Then Q(b) = 0.8 e^0.48 = 1.29 >
    Q(a) = e^-0.6 = 0.55: the greedy policy is the demonstration, g = 0, and the next
    iteration stops (|dw| = 0 < tol). Every step is then predicted right: accuracy 1."""
    graph, phi = toy
    demo = (B, A, C)
    before = predict_sequence(graph, phi, np.ones(6), demo)
    assert before.accuracy.tolist() == [0.0, 1.0, 1.0]  # w0 = 1 gets the first step wrong
    fit, predictions = fit_oracle(graph, phi, demo)
    np.testing.assert_allclose(fit.weights, [math.exp(0.48), math.exp(-0.6), 1, 1, 1, 1])
    assert (fit.method, fit.iterations, fit.converged) == ("oracle", 2, True)
    assert predictions.accuracy.tolist() == [1.0, 1.0, 1.0]
    assert [p.tolist() for p in predictions.predicted] == [[B], [A], [C]]


def test_oracle_keeps_a_demonstration_w0_already_explains(toy):
    """Demo a, b, c: at w0 = 1 the greedy policy starts with a, then b and c tie (both reach a
    state with zero features), so the expected counts equal the demonstrated ones: g = 0 and
    the fit stops at once, w = 1. Step 1 is a tie of two: accuracy 1/2."""
    graph, phi = toy
    fit, predictions = fit_oracle(graph, phi, (A, B, C))
    np.testing.assert_array_equal(fit.weights, np.ones(6))
    assert (fit.iterations, fit.converged) == (1, True)
    assert predictions.accuracy.tolist() == [1.0, 0.5, 1.0]


def test_accuracy_gap_per_step_and_participant():
    upper = np.array([[1.0, 1.0, 0.5], [1.0, 0.0, 1.0]])
    lower = np.array([[0.0, 1.0, 0.5], [1.0, 0.5, 0.0]])
    gap = accuracy_gap(upper, lower)
    np.testing.assert_allclose(gap.per_step, [0.5, -0.25, 0.5])
    np.testing.assert_allclose(gap.per_participant, [1 / 3, 1 / 6])
    assert gap.mean == pytest.approx(0.25)
    with pytest.raises(ValueError, match="one shape"):
        accuracy_gap(upper, lower[:, :2])
