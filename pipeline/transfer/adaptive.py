"""Online adaptation during the actual task: a Bayesian update under a Boltzmann policy.

The robot starts from the transferred weights w0 and, after every observed
step, updates a posterior over weights, then predicts the next step with the
posterior's mode. The posterior lives on a fixed set of K particles around w0
(weights matter only up to scale, so every particle is normalised to sum 1):

    z_0 = 0, z_k ~ N(0, s^2 I_6) for s in `scales` (n per scale; seeded, the same for everyone)
    w_k = exp(log w0 + z_k) / sum(exp(log w0 + z_k))                        (K, 6)
    d_k = |clr(w_k) - clr(w0)| = |z_k - mean(z_k)|,  clr(w) = log w - mean(log w)   (K,)

with hyperparameters the temperature beta and the prior width sigma:

    log p(w_k)              = -d_k^2 / (2 sigma^2)
    log pi_k(a | s_t)       = beta Q_k(s_t, a) - log sum_b exp(beta Q_k(s_t, b))     (Boltzmann)
    L_k(0)                  = log p(w_k)
    L_k(t + 1)              = L_k(t) + log pi_k(a_t | s_t)          (the update after step t)
    k*(t)                   = argmax_k L_k(t)   (first index on ties, so k*(0) = 0: w0 itself)
    prediction at step t    = argmax_a Q_{k*(t)}(s_t, a), ties scored exactly as in predict.py

Q_k(s_t, a) = R_k(s_t) + V_k(s') along the demonstrated states does not depend
on the posterior, so one batched value-iteration sweep of the K rewards,
(S, K), gives the (T, A, K) tensor every step and every (beta, sigma) needs;
each grid point is then arithmetic, which is what makes leave-one-participant-
out selection of (beta, sigma) cheap. With sigma -> 0 the mode stays at w0 and
the method is `paper`; large sigma lets the evidence move it anywhere in the set.

`hindsight` uses the same particles: the one with the best accuracy over the
whole demonstration (a ceiling estimate for fixed weights, not a predictor).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.model.tasks import TaskGraph
from pipeline.transfer.planning import best_actions
from pipeline.transfer.predict import StepPredictions, step_q_values

ADAPTIVE_SEED = 0xADA  # second word of the particle generator's seed: [seed, ADAPTIVE_SEED]


@dataclass(frozen=True)
class AdaptiveParams:
    """The two hyperparameters of `adaptive`."""

    temperature: float  # beta of the Boltzmann likelihood (Q of weights normalised to sum 1)
    prior_width: float  # sigma of the prior around the transferred weights (log-ratio units)


@dataclass(frozen=True)
class AdaptiveConfig:
    """Particles and the hyperparameter grid; `fixed` skips cross-validation (study.toml)."""

    temperatures: tuple[float, ...] = (30.0, 100.0, 300.0, 1000.0, 3000.0)
    prior_widths: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)
    per_scale: int = 200
    scales: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)
    fixed: AdaptiveParams | None = None

    def grid(self) -> tuple[AdaptiveParams, ...]:
        """Prior width outermost, ascending: on a tie the selection keeps the least adaptation."""
        return tuple(AdaptiveParams(t, w) for w in sorted(self.prior_widths)
                     for t in sorted(self.temperatures))

    def as_dict(self) -> dict[str, object]:
        return {"temperatures": list(self.temperatures), "prior_widths": list(self.prior_widths),
                "per_scale": self.per_scale, "scales": list(self.scales),
                "fixed": None if self.fixed is None else vars(self.fixed)}


@dataclass(frozen=True)
class ParticleSet:
    """One participant's particles and their predictions along the demonstration (T steps)."""

    weights: np.ndarray  # (K, 6) normalised; row 0 is w0 / sum(w0)
    distance2: np.ndarray  # (K,) squared log-ratio distance to w0
    true_action: np.ndarray  # (T,)
    q: np.ndarray  # (T, A, K) Q_k(s_t, a); -inf infeasible
    accuracy: np.ndarray  # (T, K) each particle's exact (tie-aware) accuracy at each step


def particle_offsets(*, per_scale: int, scales: Sequence[float], seed: int) -> np.ndarray:
    """(1 + per_scale * len(scales), 6) log-space offsets, row 0 = 0."""
    rng = np.random.default_rng([seed, ADAPTIVE_SEED])
    return np.vstack([np.zeros((1, 6))] + [s * rng.standard_normal((per_scale, 6)) for s in scales])


def particle_set(graph: TaskGraph, phi: np.ndarray, w0: np.ndarray, *, sequence: Sequence[int],
                 offsets: np.ndarray) -> ParticleSet:
    """Particles around w0 and their Q-values along `sequence`, in one batched sweep."""
    w0 = np.asarray(w0, dtype=float)
    if (w0 <= 0).any():
        raise ValueError("the transferred weights must be positive (the particles live in log space)")
    weights = np.exp(np.log(w0) + offsets)
    weights /= weights.sum(axis=1, keepdims=True)
    # clr(w_k) - clr(w0) = z_k - mean(z_k): the normalisation cancels (exactly 0 for w0 itself)
    centred = offsets - offsets.mean(axis=1, keepdims=True)
    distance2 = (centred ** 2).sum(axis=1)
    true = np.asarray(sequence, dtype=np.int64)
    q = step_q_values(graph, phi @ weights.T, true)  # (T, A, K)
    best = best_actions(np.moveaxis(q, 2, 1))  # (T, K, A)
    hits = best[np.arange(len(true)), :, true]  # (T, K)
    accuracy = np.where(hits, 1.0 / best.sum(axis=2), 0.0)
    return ParticleSet(weights, distance2, true, q, accuracy)


def step_log_likelihood(q: np.ndarray, true: np.ndarray, temperature: float) -> np.ndarray:
    """(T, K): log pi_k(a_t | s_t) under the Boltzmann policy of each particle."""
    z = temperature * q  # -inf stays -inf
    peak = z.max(axis=1, keepdims=True)
    log_norm = peak[:, 0, :] + np.log(np.exp(z - peak).sum(axis=1))
    return z[np.arange(len(true)), true, :] - log_norm


def evidence(particles: ParticleSet, temperature: float) -> np.ndarray:
    """(T + 1, K): sum_{tau < t} log pi_k(a_tau | s_tau), the log-likelihood seen before step t."""
    steps = step_log_likelihood(particles.q, particles.true_action, temperature)
    return np.vstack([np.zeros((1, steps.shape[1])), np.cumsum(steps, axis=0)])


def log_posterior(particles: ParticleSet, params: AdaptiveParams,
                  seen: np.ndarray | None = None) -> np.ndarray:
    """(T + 1, K): L_k(t) before step t is predicted; the last row has seen every step.
    `seen`: evidence(particles, params.temperature), when already computed."""
    prior = -particles.distance2 / (2.0 * params.prior_width ** 2)
    seen = evidence(particles, params.temperature) if seen is None else seen
    return prior[None, :] + seen


def modes(particles: ParticleSet, params: AdaptiveParams) -> np.ndarray:
    """(T + 1,) k*(t), the posterior mode before each step (and after the last)."""
    return np.argmax(log_posterior(particles, params), axis=1)


def adaptive_accuracy(particles: ParticleSet, params: AdaptiveParams) -> np.ndarray:
    """(T,) accuracy of the adaptive predictions."""
    k = modes(particles, params)[:-1]
    return particles.accuracy[np.arange(len(k)), k]


def grid_scores(particles: ParticleSet, grid: Sequence[AdaptiveParams]) -> np.ndarray:
    """(H,) mean adaptive accuracy of one participant at every grid point (the evidence is
    computed once per temperature)."""
    seen = {t: evidence(particles, t) for t in {p.temperature for p in grid}}
    steps = np.arange(len(particles.true_action))
    scores = []
    for params in grid:
        k = np.argmax(log_posterior(particles, params, seen[params.temperature]), axis=1)[:-1]
        scores.append(particles.accuracy[steps, k].mean())
    return np.array(scores)


def lopo_select(scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-participant-out choice of a grid point.

    scores: (P, H) mean accuracy of participant p at grid point h. Fold p takes
    the h maximising the mean over the other P - 1 participants (first on ties);
    row p is never read for fold p. Returns (P,) chosen indices and (P,) the
    training mean at the choice.
    """
    scores = np.asarray(scores, dtype=float)
    n = scores.shape[0]
    if n < 2:
        raise ValueError("leave-one-participant-out needs at least 2 participants")
    chosen, training = np.empty(n, dtype=np.int64), np.empty(n)
    for p in range(n):
        others = np.delete(scores, p, axis=0).mean(axis=0)
        chosen[p] = int(np.argmax(others))
        training[p] = others[chosen[p]]
    return chosen, training


def _predictions_of(particles: ParticleSet, k: np.ndarray) -> StepPredictions:
    """Greedy predictions with particle k[t] at step t."""
    steps = np.arange(len(k))
    q = particles.q[steps, :, k]  # (T, A)
    best = best_actions(q)
    return StepPredictions(particles.true_action, tuple(np.flatnonzero(row) for row in best),
                           particles.accuracy[steps, k], q)


@dataclass(frozen=True)
class AdaptiveResult:
    predictions: StepPredictions
    weights: np.ndarray  # (6,) the posterior mode after the last step
    modes: np.ndarray  # (T + 1,) particle index of the mode before each step
    params: AdaptiveParams


def adapt(particles: ParticleSet, params: AdaptiveParams) -> AdaptiveResult:
    """The adaptive method's predictions with given hyperparameters."""
    k = modes(particles, params)
    return AdaptiveResult(_predictions_of(particles, k[:-1]), particles.weights[k[-1]], k, params)


def hindsight(particles: ParticleSet) -> tuple[StepPredictions, np.ndarray, int]:
    """The single particle with the best accuracy over the whole demonstration (first on ties)."""
    k = int(np.argmax(particles.accuracy.mean(axis=0)))
    steps = len(particles.true_action)
    return _predictions_of(particles, np.full(steps, k)), particles.weights[k], k
