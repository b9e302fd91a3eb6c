"""Undiscounted value iteration as one backward sweep over the layers.

V(terminal) = R(terminal); V(s) = R(s) + max_a V(s'); Q(s, a) = R(s) + V(s').
Works on one reward vector (S,) or a batch (S, K) in the same sweep.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from pipeline.tasks import TaskGraph

TIE_RTOL = 1e-9   # Q values this close (relative) count as tied
TIE_ATOL = 1e-12  # floor so that ties at Q = 0 are still ties


@dataclass(frozen=True)
class LayerMoves:
    """Successors of one layer, padded so a layer is one fancy-indexing step."""

    states: slice
    successor: np.ndarray  # (n, A) int64, infeasible entries point at state 0
    infeasible: np.ndarray  # (n, A) bool


@cache
def layer_moves(graph: TaskGraph) -> tuple[LayerMoves, ...]:
    moves = []
    for k in range(graph.n_steps):
        sl = graph.layer_slice(k)
        succ = graph.successor[sl].astype(np.int64)
        moves.append(LayerMoves(sl, np.where(succ >= 0, succ, 0), succ < 0))
    return tuple(moves)


def successor_values(values: np.ndarray, move: LayerMoves) -> np.ndarray:
    """V(s') for every (state, action) of a layer; -inf where infeasible."""
    vn = values[move.successor]
    mask = move.infeasible if vn.ndim == 2 else move.infeasible[..., None]
    return np.where(mask, -np.inf, vn)


def value_iteration(graph: TaskGraph, reward: np.ndarray) -> np.ndarray:
    """State values V for reward (S,) or (S, K)."""
    values = np.empty_like(reward, dtype=float)
    terminal = graph.layer_slice(graph.n_steps)
    values[terminal] = reward[terminal]
    for move in reversed(layer_moves(graph)):
        values[move.states] = reward[move.states] + successor_values(values, move).max(axis=1)
    return values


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
