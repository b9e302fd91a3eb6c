"""`oracle`: the `paper` IRL fitted on the actual-task demonstration itself.

Same optimiser, features and stopping rule as `paper` (irl.fit_weights:
w0 = 1, w <- w * exp(lr_k * (mu_demo - mu_greedy(w))), lr_k = lr0 / (1 + k),
stop when max|dw| < tol), but on the actual task's graph (S = 3224 states for
the airplane) with the participant's actual ratings and demonstration, and
then scored on that same demonstration. Not a fair predictor: the reference
the transfer is compared with, so that

    gap[p, t] = accuracy_oracle[p, t] - accuracy_paper[p, t]        (P, T)

separates "the features cannot express this person" (oracle low too) from
"the canonical task did not teach the weights" (oracle high, paper low).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.model.tasks import TaskGraph
from pipeline.transfer.irl import FitResult, fit_weights
from pipeline.transfer.predict import StepPredictions, predict_sequence


def fit_oracle(graph: TaskGraph, phi: np.ndarray, sequence: Sequence[int], *, lr0: float = 0.6,
               tol: float = 1e-3, max_iter: int = 10_000) -> tuple[FitResult, StepPredictions]:
    """Fit on `sequence` with the `paper` IRL and predict that same `sequence`."""
    fit = fit_weights(graph, phi, sequence, method="paper", lr0=lr0, tol=tol, max_iter=max_iter)
    result = FitResult("oracle", fit.weights, fit.iterations, fit.converged)
    return result, predict_sequence(graph, phi, fit.weights, sequence)


@dataclass(frozen=True)
class Gap:
    per_step: np.ndarray  # (T,) mean over participants of upper - lower
    per_participant: np.ndarray  # (P,) mean over steps
    mean: float


def accuracy_gap(upper: np.ndarray, lower: np.ndarray) -> Gap:
    """upper, lower: (P, T) accuracies of the same participants and steps."""
    upper, lower = np.asarray(upper, dtype=float), np.asarray(lower, dtype=float)
    if upper.shape != lower.shape or upper.ndim != 2:
        raise ValueError(f"expected two (P, T) arrays of one shape, got {upper.shape} and {lower.shape}")
    diff = upper - lower
    return Gap(diff.mean(axis=0), diff.mean(axis=1), float(diff.mean()))
