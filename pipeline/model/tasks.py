"""Task spec -> state graph as numpy arrays, and feasibility of demonstrations.

A state is (count performed of each action, last action, the action before it),
with -1 for "none yet". The graph depends only on the task, never on a
participant, so it is built once and shared.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache

import numpy as np

from pipeline.model.errors import InputError
from pipeline.model.study import ActionSpec, TaskSpec

NONE = -1  # "no action yet" in last/prev


@dataclass(frozen=True, eq=False)  # identity hash: graphs are cached, shared
class TaskGraph:
    """All states reachable from the start, sorted by steps done.

    States of layer k (k actions done) are the contiguous index range
    `layer_start[k]:layer_start[k + 1]`; state 0 is the start state.
    """

    task: TaskSpec
    counts: np.ndarray       # (S, A) int16: repetitions done of each action
    last: np.ndarray         # (S,) int16: last action, NONE at the start
    prev: np.ndarray         # (S,) int16: the action before it
    layer: np.ndarray        # (S,) int16: steps done
    layer_start: np.ndarray  # (n_steps + 2,) int64 offsets into the state axis
    successor: np.ndarray    # (S, A) int32: next state, -1 where the action is infeasible
    index: dict[tuple[int, ...], int]  # state key -> state index

    @property
    def n_states(self) -> int:
        return int(self.counts.shape[0])

    @property
    def n_steps(self) -> int:
        return self.task.n_steps

    @property
    def terminal(self) -> np.ndarray:
        return self.layer == self.n_steps

    @property
    def edges(self) -> np.ndarray:
        """(E, 3) int32 rows of (state, action, next state)."""
        state, action = np.nonzero(self.successor >= 0)
        return np.stack([state, action, self.successor[state, action]], axis=1).astype(np.int32)

    def layer_slice(self, k: int) -> slice:
        return slice(int(self.layer_start[k]), int(self.layer_start[k + 1]))

    def feasible(self, state: int) -> np.ndarray:
        """Feasible action ids in a state."""
        return np.flatnonzero(self.successor[state] >= 0)

    def path(self, sequence: Sequence[int]) -> np.ndarray:
        """State indices visited by a feasible sequence, start state included (T + 1,)."""
        states = [0]
        for action in sequence:
            nxt = int(self.successor[states[-1], action])
            if nxt < 0:
                raise ValueError(f"action {action} infeasible at step {len(states) - 1}")
            states.append(nxt)
        return np.asarray(states, dtype=np.int64)


def _unmet(action: ActionSpec, counts: Sequence[int], task: TaskSpec) -> str | None:
    """Why `action` cannot be performed next, or None if it can."""
    if counts[action.id] >= action.repetitions:
        return f"all {action.repetitions} repetition(s) of '{action.name}' are already done"
    for req in action.requires:
        needed = task.actions[req.action]
        if req.per_repetition:
            k = counts[action.id] + 1
            if counts[req.action] < k:
                return (f"repetition {k} of '{action.name}' needs at least {k} of "
                        f"'{needed.name}' (done: {counts[req.action]})")
        elif counts[req.action] < needed.repetitions:
            return (f"'{action.name}' needs '{needed.name}' done "
                    f"({counts[req.action]} of {needed.repetitions} so far)")
    return None


@dataclass(frozen=True)
class Feasibility:
    ok: bool
    step: int | None = None      # first failing step (0-based)
    action: int | None = None    # the action attempted there
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


def is_feasible(task: TaskSpec, sequence: Sequence[int]) -> Feasibility:
    """Check a complete demonstration against the task's preconditions."""
    counts = [0] * task.n_actions
    for step, action_id in enumerate(sequence):
        if not 0 <= action_id < task.n_actions:
            return Feasibility(False, step, action_id, f"unknown action id {action_id}")
        reason = _unmet(task.actions[action_id], counts, task)
        if reason:
            return Feasibility(False, step, action_id, reason)
        counts[action_id] += 1
    if len(sequence) != task.n_steps:
        missing = [f"'{a.name}' x{a.repetitions - counts[a.id]}" for a in task.actions
                   if counts[a.id] < a.repetitions]
        return Feasibility(False, len(sequence), None,
                           f"incomplete: {len(sequence)} of {task.n_steps} steps; missing "
                           + ", ".join(missing))
    return Feasibility(True)


@cache
def build_task_graph(task: TaskSpec) -> TaskGraph:
    """Enumerate the reachable states layer by layer (breadth first)."""
    n_actions = task.n_actions
    start = (0,) * n_actions + (NONE, NONE)
    layers: list[list[tuple[int, ...]]] = [[start]]
    transitions: list[tuple[tuple[int, ...], int, tuple[int, ...]]] = []
    for _ in range(task.n_steps):
        seen: dict[tuple[int, ...], None] = {}
        for state in layers[-1]:
            counts, last = state[:n_actions], state[n_actions]
            for action in task.actions:
                if _unmet(action, counts, task) is None:
                    new_counts = list(counts)
                    new_counts[action.id] += 1
                    nxt = (*new_counts, action.id, last)
                    seen.setdefault(nxt)
                    transitions.append((state, action.id, nxt))
        if not seen:
            raise InputError(None, f"tasks.{task.key}",
                             f"no order of actions completes the task: stuck after "
                             f"{len(layers) - 1} of {task.n_steps} steps (check 'requires')")
        layers.append(list(seen))

    states = [s for layer in layers for s in layer]
    index = {s: i for i, s in enumerate(states)}
    keys = np.asarray(states, dtype=np.int16)
    successor = np.full((len(states), n_actions), -1, dtype=np.int32)
    for state, action, nxt in transitions:
        successor[index[state], action] = index[nxt]
    sizes = [len(layer) for layer in layers]
    layer = np.repeat(np.arange(len(layers), dtype=np.int16), sizes)
    graph = TaskGraph(
        task=task,
        counts=keys[:, :n_actions],
        last=keys[:, n_actions],
        prev=keys[:, n_actions + 1],
        layer=layer,
        layer_start=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        successor=successor,
        index=index,
    )
    for array in (graph.counts, graph.last, graph.prev, graph.layer, graph.successor):
        array.setflags(write=False)  # shared by every participant
    return graph
