"""How well a segmentation matches the simulator's truth: the sequence (edit distance), and
t_start / t_end within 0.5 s (a step whose action is right but a time is further off is wrong
too: "mistimed"), and whether every wrong step carries a flag. Pure: tables in, a score out;
`make accuracy` (pipeline/accuracy.py) and the session report both use it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

T_END_TOLERANCE_S = 0.5
TIME_TOLERANCE_S = T_END_TOLERANCE_S  # t_start and t_end: further off than this is a wrong step


@dataclass(frozen=True)
class RecordingScore:
    participant: str
    task: str
    profile: str
    steps: int
    exact: bool
    edit_distance: int
    wrong_steps: tuple[int, ...]  # segmented steps not matched to the truth, or mistimed
    unflagged_wrong: tuple[int, ...]
    max_t_end_error_s: float  # over steps whose action is right
    mistimed_steps: tuple[int, ...] = ()  # action right, t_start or t_end more than 0.5 s off
    unflagged_mistimed: tuple[int, ...] = ()
    max_t_start_error_s: float = 0.0
    uncertain_steps: tuple[int, ...] = ()  # steps flagged `uncertain_time` (right or wrong)


def edit_alignment(truth: Sequence[int], found: Sequence[int]) -> tuple[int, set[int]]:
    """Levenshtein distance and the indices of `found` that a best alignment keeps as matches."""
    distance, pairs = matched_pairs(truth, found)
    return distance, set(pairs)


def matched_pairs(truth: Sequence[int], found: Sequence[int]) -> tuple[int, dict[int, int]]:
    """Levenshtein distance and, for each index of `found` a best alignment keeps as a match,
    the index of `truth` it matches."""
    n, m = len(truth), len(found)
    cost = np.zeros((n + 1, m + 1), dtype=int)
    cost[:, 0], cost[0, :] = np.arange(n + 1), np.arange(m + 1)
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            cost[i, j] = min(cost[i - 1, j] + 1, cost[i, j - 1] + 1,
                             cost[i - 1, j - 1] + (truth[i - 1] != found[j - 1]))
    matched: dict[int, int] = {}
    i, j = n, m
    while i > 0 and j > 0:
        if cost[i, j] == cost[i - 1, j - 1] + (truth[i - 1] != found[j - 1]):
            if truth[i - 1] == found[j - 1]:
                matched[j - 1] = i - 1
            i, j = i - 1, j - 1
        elif cost[i, j] == cost[i - 1, j] + 1:
            i -= 1
        else:
            j -= 1
    return int(cost[n, m]), matched


def score_recording(actions: pd.DataFrame, truth: pd.DataFrame, participant: str, *, task: str,
                    profile: str) -> RecordingScore:
    found = actions.sort_values("step")
    expected = truth.sort_values("step")
    distance, matched = matched_pairs(expected.action_id.tolist(), found.action_id.tolist())
    steps = found.step.tolist()
    start_error = {k: abs(float(found.t_start.iloc[k]) - float(expected.t_start.iloc[i]))
                   for k, i in matched.items()}
    end_error = {k: abs(float(found.t_end.iloc[k]) - float(expected.t_end.iloc[i]))
                 for k, i in matched.items()}
    mistimed = tuple(int(steps[k]) for k in sorted(matched)
                     if max(start_error[k], end_error[k]) > TIME_TOLERANCE_S)
    wrong = tuple(sorted({int(s) for k, s in enumerate(steps) if k not in matched} | set(mistimed)))
    flags = dict(zip(found.step, found["flags"], strict=True))
    unflagged = tuple(s for s in wrong if len(flags[s]) == 0)
    return RecordingScore(participant, task, profile, len(expected), distance == 0, distance, wrong,
                          unflagged, float(max(end_error.values(), default=0.0)), mistimed,
                          tuple(s for s in mistimed if len(flags[s]) == 0),
                          float(max(start_error.values(), default=0.0)),
                          tuple(int(s) for s in steps if "uncertain_time" in list(flags[s])))
