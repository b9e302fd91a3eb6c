"""Learning feature weights from one demonstration.

Both methods run the authors' optimiser: exponentiated gradient ascent,
w0 = 1, w <- w * exp(lr_k * g), lr_k = lr0 / (1 + k), stopping when
max|dw| < tol, with g = demonstrated feature counts - expected feature counts.
They differ only in the policy behind the expectation:

- `paper`: the greedy (argmax-Q) policy, probability split uniformly over tied
  best actions. The authors sampled rollouts; this forward pass is the exact
  expectation of those rollouts.
- `maxent`: Ziebart et al. (2008) maximum-entropy IRL. A soft backward pass
  (log-sum-exp instead of max) gives the policy pi(a|s) = exp(Q(s,a) - V(s)),
  a forward pass its state visitation. Here g is the exact gradient of the
  demonstration's log-likelihood, which is concave in w, so the same rule
  converges to its maximum over the positive orthant (or stops at max_iter).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from pipeline.model.tasks import TaskGraph
from pipeline.transfer.planning import best_actions, layer_moves, padded, padded_value_iteration

Method = Literal["paper", "maxent"]
METHODS: tuple[Method, ...] = ("paper", "maxent")


@dataclass(frozen=True)
class FitResult:
    method: str
    weights: np.ndarray
    iterations: int
    converged: bool


def demo_feature_counts(graph: TaskGraph, phi: np.ndarray, sequence: Sequence[int]) -> np.ndarray:
    """Sum of the features of the states a demonstration reaches."""
    return phi[graph.path(sequence)[1:]].sum(axis=0)


def greedy_visitation(graph: TaskGraph, reward: np.ndarray) -> np.ndarray:
    """Probability of visiting each state under the greedy policy (ties split evenly)."""
    values = padded_value_iteration(graph, reward)
    visits = np.zeros(graph.n_states + 1)  # + the sentinel, which receives nothing
    visits[0] = 1.0
    for move in layer_moves(graph):
        here = visits[move.states]
        q = reward[move.states][:, None] + values[move.successor]
        best = best_actions(q)
        share = np.where(best, (here / best.sum(axis=1))[:, None], 0.0)
        visits += np.bincount(move.successor.ravel(), share.ravel(), minlength=len(visits))
    return visits[: graph.n_states]


def _logsumexp_rows(x: np.ndarray) -> np.ndarray:
    """log sum exp over axis 1, -inf entries allowed (scipy's is much slower on small rows)."""
    peak = x.max(axis=1)
    return peak + np.log(np.exp(x - peak[:, None]).sum(axis=1))


def _padded_soft_values(graph: TaskGraph, reward: np.ndarray) -> np.ndarray:
    values = padded(graph, reward)
    terminal = graph.layer_slice(graph.n_steps)
    values[terminal] = reward[terminal]
    for move in reversed(layer_moves(graph)):
        values[move.states] = reward[move.states] + _logsumexp_rows(values[move.successor])
    return values


def soft_values(graph: TaskGraph, reward: np.ndarray) -> np.ndarray:
    """Soft value iteration: V(s) = R(s) + log sum_a exp V(s')."""
    return _padded_soft_values(graph, reward)[: graph.n_states]


def soft_visitation(graph: TaskGraph, reward: np.ndarray) -> np.ndarray:
    """State visitation of the maximum-entropy policy pi(a|s) = exp(V(s') - (V(s) - R(s)))."""
    values = _padded_soft_values(graph, reward)
    visits = np.zeros(graph.n_states + 1)
    visits[0] = 1.0
    for move in layer_moves(graph):
        vn = values[move.successor]
        policy = np.exp(vn - (values[move.states] - reward[move.states])[:, None])
        flow = visits[move.states][:, None] * policy  # 0 where infeasible (exp(-inf))
        visits += np.bincount(move.successor.ravel(), flow.ravel(), minlength=len(visits))
    return visits[: graph.n_states]


def log_likelihood(graph: TaskGraph, phi: np.ndarray, weights: np.ndarray,
                   sequence: Sequence[int]) -> float:
    """log P(demonstration | w) under the maximum-entropy trajectory distribution."""
    reward = phi @ weights
    return float(demo_feature_counts(graph, phi, sequence) @ weights
                 - soft_values(graph, reward)[0] + reward[0])


def expected_feature_counts(graph: TaskGraph, phi: np.ndarray, weights: np.ndarray,
                            *, method: Method) -> np.ndarray:
    reward = phi @ weights
    visits = greedy_visitation(graph, reward) if method == "paper" else soft_visitation(graph, reward)
    return visits @ phi


def fit_weights(graph: TaskGraph, phi: np.ndarray, sequence: Sequence[int], *, method: Method,
                lr0: float = 0.6, tol: float = 1e-3, max_iter: int = 10_000) -> FitResult:
    """Exponentiated gradient ascent from w0 = 1 (see module docstring)."""
    if method not in METHODS:
        raise ValueError(f"unknown IRL method {method!r}; expected one of {METHODS}")
    demonstrated = demo_feature_counts(graph, phi, sequence)
    weights = np.ones(phi.shape[1])
    for k in range(max_iter):
        gradient = demonstrated - expected_feature_counts(graph, phi, weights, method=method)
        updated = weights * np.exp(lr0 / (1.0 + k) * gradient)
        step = np.max(np.abs(updated - weights))
        weights = updated
        if step < tol:
            return FitResult(method, weights, k + 1, True)
    return FitResult(method, weights, max_iter, False)
