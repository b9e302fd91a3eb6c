"""Predict each next action along a participant's true actual-task states.

At every step the prediction is the set of feasible actions with maximal Q
(ties within planning.TIE_RTOL). Accuracy is its expectation under uniform
tie-breaking: 1/|ties| when the true action is among them, else 0 (exact,
not sampled).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.model.tasks import TaskGraph
from pipeline.transfer.planning import best_actions, value_iteration


@dataclass(frozen=True)
class StepPredictions:
    """Per-step predictions for one participant and method (T steps, A actions)."""

    true_action: np.ndarray  # (T,) int
    predicted: tuple[np.ndarray, ...]  # T arrays of predicted action ids
    accuracy: np.ndarray  # (T,) expected accuracy per step
    q_values: np.ndarray  # (T, A), -inf where infeasible; NaN where not defined (baselines)

    @property
    def mean_accuracy(self) -> float:
        return float(self.accuracy.mean())


def step_q_values(graph: TaskGraph, reward: np.ndarray, sequence: Sequence[int]) -> np.ndarray:
    """Q(s_t, a) along the demonstrated states: (T, A) for reward (S,), (T, A, K) for (S, K)."""
    values = value_iteration(graph, reward)
    states = graph.path(sequence)[:-1]
    succ = graph.successor[states]  # (T, A)
    vn = values[np.where(succ >= 0, succ, 0)]
    r = reward[states]
    if reward.ndim == 1:
        return np.where(succ < 0, -np.inf, r[:, None] + vn)
    return np.where((succ < 0)[..., None], -np.inf, r[:, None, :] + vn)


def predict_sequence(graph: TaskGraph, phi: np.ndarray, weights: np.ndarray,
                     sequence: Sequence[int]) -> StepPredictions:
    """Greedy predictions of one weight vector along a demonstration."""
    true = np.asarray(sequence, dtype=np.int64)
    q = step_q_values(graph, phi @ weights, true)
    best = best_actions(q)
    hits = best[np.arange(len(true)), true]
    accuracy = np.where(hits, 1.0 / best.sum(axis=1), 0.0)
    return StepPredictions(true, tuple(np.flatnonzero(row) for row in best), accuracy, q)
