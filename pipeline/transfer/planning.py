"""Undiscounted value iteration as one backward sweep over the layers.

V(terminal) = R(terminal); V(s) = R(s) + max_a V(s'); Q(s, a) = R(s) + V(s').
Works on one reward vector (S,) or a batch (S, K) in the same sweep.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from pipeline.model.tasks import TaskGraph

TIE_RTOL = 1e-9   # Q values this close (relative) count as tied
TIE_ATOL = 1e-12  # floor so that ties at Q = 0 are still ties


@dataclass(frozen=True)
class LayerMoves:
    """Successors of one layer as an (n, A) array, so a layer is one indexing step.

    Infeasible entries point at a sentinel row (index S) of the padded value
    arrays, which holds -inf: no masking is needed in the inner loops.
    """

    states: slice
    successor: np.ndarray  # (n, A) int64; S where infeasible
    infeasible: np.ndarray  # (n, A) bool


@cache
def layer_moves(graph: TaskGraph) -> tuple[LayerMoves, ...]:
    moves = []
    for k in range(graph.n_steps):
        sl = graph.layer_slice(k)
        succ = graph.successor[sl].astype(np.int64)
        moves.append(LayerMoves(sl, np.where(succ >= 0, succ, graph.n_states), succ < 0))
    return tuple(moves)


def padded(graph: TaskGraph, reward: np.ndarray) -> np.ndarray:
    """An empty value array with the -inf sentinel row at index S."""
    values = np.empty((graph.n_states + 1, *reward.shape[1:]))
    values[graph.n_states] = -np.inf
    return values


def padded_value_iteration(graph: TaskGraph, reward: np.ndarray) -> np.ndarray:
    """Values with the sentinel row, for the inner loops of IRL."""
    values = padded(graph, reward)
    terminal = graph.layer_slice(graph.n_steps)
    values[terminal] = reward[terminal]
    for move in reversed(layer_moves(graph)):
        values[move.states] = reward[move.states] + values[move.successor].max(axis=1)
    return values


def value_iteration(graph: TaskGraph, reward: np.ndarray) -> np.ndarray:
    """State values V for reward (S,) or (S, K)."""
    return padded_value_iteration(graph, reward)[: graph.n_states]


def q_values(graph: TaskGraph, reward: np.ndarray, values: np.ndarray, state: int) -> np.ndarray:
    """Q(state, a) for every action; -inf where infeasible. Batch-aware."""
    succ = graph.successor[state]
    vn = values[np.where(succ >= 0, succ, 0)]
    mask = succ < 0 if vn.ndim == 1 else (succ < 0)[:, None]
    return np.where(mask, -np.inf, reward[state] + vn)


def best_actions(q: np.ndarray) -> np.ndarray:
    """Boolean mask of the tied maximal entries along the action axis (axis 0 or last of 2-D)."""
    qmax = q.max(axis=-1, keepdims=True)
    return np.isfinite(q) & (np.abs(q - qmax) <= TIE_ATOL + TIE_RTOL * np.abs(qmax))
