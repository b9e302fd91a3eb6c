"""Baselines: a random feasible action, and random weights."""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

from pipeline.model.tasks import TaskGraph
from pipeline.transfer.features import N_FEATURES
from pipeline.transfer.planning import best_actions
from pipeline.transfer.predict import StepPredictions, step_q_values


def baseline_rng(seed: int, participant: str) -> np.random.Generator:
    """A generator per (seed, participant): a participant's draws do not depend on who else runs."""
    return np.random.default_rng([seed, zlib.crc32(participant.encode())])


def random_actions(graph: TaskGraph, sequence: Sequence[int]) -> StepPredictions:
    """Uniform over the feasible actions: accuracy exactly 1/|feasible|."""
    true = np.asarray(sequence, dtype=np.int64)
    states = graph.path(true)[:-1]
    feasible = graph.successor[states] >= 0
    accuracy = np.where(feasible[np.arange(len(true)), true], 1.0 / feasible.sum(axis=1), 0.0)
    q = np.full(feasible.shape, np.nan)
    return StepPredictions(true, tuple(np.flatnonzero(row) for row in feasible), accuracy, q)


def random_weights(graph: TaskGraph, phi: np.ndarray, sequence: Sequence[int],
                   *, rng: np.random.Generator, trials: int = 100) -> StepPredictions:
    """Mean over `trials` weight vectors drawn from U[0, 1)^6, all in one batched sweep.

    `predicted` lists every action that at least one trial ranked best; the
    accuracy is the mean over trials of each trial's tie-broken accuracy.
    """
    true = np.asarray(sequence, dtype=np.int64)
    weights = rng.random((trials, N_FEATURES))
    q = step_q_values(graph, phi @ weights.T, true)  # (T, A, K)
    best = best_actions(np.moveaxis(q, 2, 1))  # (T, K, A)
    steps = np.arange(len(true))
    hits = best[steps, :, true]  # (T, K)
    accuracy = np.where(hits, 1.0 / best.sum(axis=2), 0.0).mean(axis=1)
    predicted = tuple(np.flatnonzero(row) for row in best.any(axis=1))
    return StepPredictions(true, predicted, accuracy, q.mean(axis=2))
