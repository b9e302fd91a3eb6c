"""Accuracy statistics over participants, and paired t-tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import special


@dataclass(frozen=True)
class MethodSummary:
    method: str
    n_participants: int
    mean_accuracy: float
    se_participants: float  # standard error of the participant means
    se_timesteps: float  # the published "SE": std (ddof=1) of the per-timestep means / sqrt(steps)


@dataclass(frozen=True)
class PairedTest:
    method: str
    baseline: str
    t: float
    df: int
    p: float


def summarise(method: str, accuracy: np.ndarray) -> MethodSummary:
    """accuracy: (participants, steps)."""
    n, steps = accuracy.shape
    per_participant = accuracy.mean(axis=1)
    per_timestep = accuracy.mean(axis=0)
    se_participants = float(per_participant.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    return MethodSummary(method, n, float(per_participant.mean()), se_participants,
                         float(per_timestep.std(ddof=1) / np.sqrt(steps)))


def paired_test(method: str, baseline: str, method_accuracy: np.ndarray,
                baseline_accuracy: np.ndarray) -> PairedTest:
    """Paired t-test of participant mean accuracies (both (participants, steps))."""
    a, b = method_accuracy.mean(axis=1), baseline_accuracy.mean(axis=1)
    if len(a) < 2:
        return PairedTest(method, baseline, float("nan"), 0, float("nan"))
    # t = mean(d) / (sd(d) / sqrt(n)), as scipy.stats.ttest_rel; the p-value from
    # scipy.special, because importing scipy.stats is slow at start-up.
    diff = a - b
    df = len(diff) - 1
    with np.errstate(divide="ignore", invalid="ignore"):  # identical pairs: t = ±inf or nan, as scipy
        t = float(diff.mean() / (diff.std(ddof=1) / np.sqrt(len(diff))))
    return PairedTest(method, baseline, t, df, float(2.0 * special.stdtr(df, -abs(t))))


def cosine_to_truth(recovered: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Row-wise cosine similarity: weights matter only up to scale for a greedy policy."""
    recovered, truth = np.atleast_2d(recovered), np.atleast_2d(truth)
    return (recovered * truth).sum(axis=1) / (
        np.linalg.norm(recovered, axis=1) * np.linalg.norm(truth, axis=1))
