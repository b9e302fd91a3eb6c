"""The six task-agnostic features of every state of a task.

For the state reached by action a after `prev`, with psi = steps done / total
steps and (e_p, e_m) the participant's physical and mental rating of a:
[psi*e_p, psi*e_m, (1-psi)*e_p, (1-psi)*e_m, same part, same tool].
The start state's features are 0. Each column is divided by its L2 norm over
all states of the task, so features are comparable across tasks.
"""

from __future__ import annotations

import numpy as np

from pipeline.model.tasks import NONE, TaskGraph

FEATURE_NAMES: tuple[str, ...] = (
    "back_physical", "back_mental", "front_physical", "front_mental", "same_part", "same_tool",
)
N_FEATURES = len(FEATURE_NAMES)


def similarity(graph: TaskGraph) -> tuple[np.ndarray, np.ndarray]:
    """(A, A) same-part and same-tool matrices derived from the part/tool names.

    An action without a tool shares a tool only with itself.
    """
    actions = graph.task.actions
    parts = [a.part.casefold() for a in actions]
    tools = [a.tool.casefold() if a.tool else None for a in actions]
    n = len(actions)
    same_part = np.array([[parts[i] == parts[j] for j in range(n)] for i in range(n)], dtype=float)
    same_tool = np.array(
        [[(tools[i] == tools[j]) if tools[i] is not None else (i == j) for j in range(n)]
         for i in range(n)], dtype=float)
    return same_part, same_tool


def state_features(graph: TaskGraph, ratings: np.ndarray, normalise: bool = True) -> np.ndarray:
    """(S, 6) features of every state, given (A, 2) physical/mental ratings."""
    ratings = np.asarray(ratings, dtype=float)
    if ratings.shape != (graph.task.n_actions, 2):
        raise ValueError(f"ratings must be ({graph.task.n_actions}, 2), got {ratings.shape}")
    same_part, same_tool = similarity(graph)
    last = graph.last.astype(np.int64)
    prev = graph.prev.astype(np.int64)
    has_last = last != NONE
    has_prev = prev != NONE
    psi = graph.layer / graph.n_steps
    effort = np.where(has_last[:, None], ratings[np.where(has_last, last, 0)], 0.0)
    phi = np.zeros((graph.n_states, N_FEATURES))
    phi[:, 0:2] = psi[:, None] * effort
    phi[:, 2:4] = (1.0 - psi)[:, None] * effort
    both = has_last & has_prev
    li, pi = np.where(both, last, 0), np.where(both, prev, 0)
    phi[:, 4] = np.where(both, same_part[li, pi], 0.0)
    phi[:, 5] = np.where(both, same_tool[li, pi], 0.0)
    if normalise:
        norms = np.linalg.norm(phi, axis=0)
        phi = phi / np.where(norms > 0, norms, 1.0)
    return phi
