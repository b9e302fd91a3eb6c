"""Plain-Python reference implementations, as research code commonly writes them.

Dictionaries keyed by state tuples, one state at a time. They are the
independent check for the vectorised planners in tests, and the naive
baseline in `make bench`. Not used by the pipeline itself.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping

from pipeline.model.study import TaskSpec

State = tuple[tuple[int, ...], int, int]  # (counts, last, prev)


def can_do(task: TaskSpec, counts: tuple[int, ...], action: int) -> bool:
    spec = task.actions[action]
    if counts[action] >= spec.repetitions:
        return False
    for req in spec.requires:
        needed = counts[action] + 1 if req.per_repetition else task.actions[req.action].repetitions
        if counts[req.action] < needed:
            return False
    return True


def successors(task: TaskSpec) -> dict[State, dict[int, State]]:
    """Every reachable state -> {action: next state}, by depth-first search."""
    start: State = ((0,) * task.n_actions, -1, -1)
    graph: dict[State, dict[int, State]] = {}
    stack = [start]
    while stack:
        state = stack.pop()
        if state in graph:
            continue
        counts, last, _ = state
        moves = {}
        for action in range(task.n_actions):
            if can_do(task, counts, action):
                new_counts = tuple(c + (i == action) for i, c in enumerate(counts))
                moves[action] = (new_counts, action, last)
        graph[state] = moves
        stack.extend(moves.values())
    return graph


def value_iteration(graph: Mapping[State, Mapping[int, State]],
                    reward: Callable[[State], float]) -> dict[State, float]:
    """V(s) = R(s) + max_a V(s'), sweeping until nothing changes."""
    values = {s: 0.0 for s in graph}
    changed = True
    while changed:
        changed = False
        for state, moves in graph.items():
            best = max((values[n] for n in moves.values()), default=0.0)
            new = reward(state) + best
            if new != values[state]:
                values[state], changed = new, True
    return values


def trajectories(task: TaskSpec) -> Iterator[tuple[int, ...]]:
    """Every complete feasible action sequence."""
    def extend(counts: tuple[int, ...], prefix: tuple[int, ...]) -> Iterator[tuple[int, ...]]:
        if len(prefix) == task.n_steps:
            yield prefix
            return
        for action in range(task.n_actions):
            if can_do(task, counts, action):
                new_counts = tuple(c + (i == action) for i, c in enumerate(counts))
                yield from extend(new_counts, (*prefix, action))
    yield from extend((0,) * task.n_actions, ())
