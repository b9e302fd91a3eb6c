"""The most likely feasible action sequence given uncertain events (pure numpy).

An alignment of the observed events to a complete path through the task's
state graph (`build_task_graph`), by dynamic programming over (events
consumed, graph state):

- keep event i as action a (one of its candidates): cost -log(conf_a)
- drop event i (spurious):                          cost -log(1 - conf_best)
- insert action a with no event (missed):           cost `insert_cost` (minus a small
  bonus for long idle gaps, so a missed action lands where time was spent)

Graph edges always go from layer k to k + 1, so states in index order are a
topological order and inserts can be relaxed layer by layer within a row.
Ties are broken deterministically: keep before drop before insert, then by
state and action index.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from pipeline.model.tasks import TaskGraph
from pipeline.segment.tracks import Timeline

Candidates = Sequence[tuple[int, float]]  # (action id, confidence), best first

_START, _INSERT, _KEEP, _DROP = 0, 1, 2, 3


@dataclass(frozen=True)
class DecodeParams:
    """Costs of the alignment; confidences are clipped to [min, max] before taking logs."""

    insert_cost: float = 3.0          # -log P(an action happened but left no event), ~0.05
    gap_bonus: float = 0.1            # at most this much cheaper inserting into the longest idle gap
    low_confidence: float = 0.5       # steps below this get the "low_confidence" flag
    min_confidence: float = 1e-3
    max_confidence: float = 0.999     # so that even a certain-looking event can be dropped

    @property
    def inferred_confidence(self) -> float:
        return math.exp(-self.insert_cost)


TIME_TOLERANCE_S = 0.5  # a reported time that may be further than this from the truth is flagged
UNCERTAIN_TIME = "uncertain_time"


@dataclass(frozen=True)
class Step:
    """One row of the segmented sequence (times in seconds from the first frame).

    `start_bounds` and `end_bounds` are the intervals the evidence leaves for the start and
    the end (None: exactly the reported time)."""

    action: int
    t_start: float
    t_end: float
    confidence: float
    flags: tuple[str, ...] = ()
    evidence_tags: tuple[int, ...] = ()
    frame_start: int = 0
    frame_end: int = 0
    corrected: bool = False
    event: int | None = None  # index of the raw event it came from
    start_bounds: tuple[float, float] | None = None
    end_bounds: tuple[float, float] | None = None

    def bounds(self) -> tuple[float, float, float, float]:
        """(t_start_lo, t_start_hi, t_end_lo, t_end_hi), each interval holding its time."""
        s_lo, s_hi = self.start_bounds or (self.t_start, self.t_start)
        e_lo, e_hi = self.end_bounds or (self.t_end, self.t_end)
        return (min(s_lo, self.t_start), max(s_hi, self.t_start),
                min(e_lo, self.t_end), max(e_hi, self.t_end))

    @property
    def time_uncertainty(self) -> float:
        """How far the reported start or end may be from the truth: max(t - lo, hi - t)."""
        s_lo, s_hi, e_lo, e_hi = self.bounds()
        return max(self.t_start - s_lo, s_hi - self.t_start, self.t_end - e_lo, e_hi - self.t_end)


def flag_time(step: Step, tolerance: float = TIME_TOLERANCE_S) -> Step:
    """`uncertain_time` on exactly the steps whose times may be more than `tolerance` off."""
    uncertain = step.time_uncertainty > tolerance + 1e-9
    if uncertain == (UNCERTAIN_TIME in step.flags):
        return step  # flags keep their order
    kept = tuple(f for f in step.flags if f != UNCERTAIN_TIME)
    return replace(step, flags=(*kept, UNCERTAIN_TIME) if uncertain else kept)


def centre_times(step: Step, timeline: Timeline, tolerance: float = TIME_TOLERANCE_S) -> Step:
    """The step with each time whose interval is short enough moved (the least distance) to
    where no time in its interval is more than `tolerance` less a frame away: into
    [hi - slack, lo + slack], slack = tolerance - one frame (an edge is a sighting; the truth
    may lie up to a frame beyond it). The evidence's best guess at an edge of a short gap (the
    first frame seen at rest, 0.7 s after the last seen moving) becomes a time that is right
    wherever in the gap the truth lies, so it needs no flag. Times whose interval is wider
    than 2 slack stay where the evidence puts them (and are flagged)."""
    slack = tolerance - timeline.dt

    def centred(t: float, bounds: tuple[float, float] | None) -> float:
        if bounds is None or bounds[1] - bounds[0] > 2 * slack:
            return t
        lo, hi = min(bounds[0], t), max(bounds[1], t)
        return float(min(max(t, hi - slack), lo + slack))

    t_start, t_end = centred(step.t_start, step.start_bounds), centred(step.t_end, step.end_bounds)
    if (t_start, t_end) == (step.t_start, step.t_end) or t_start > t_end:
        return step  # a step as short as its doubt: left as the evidence has it
    return replace(step, t_start=t_start, t_end=t_end, frame_start=timeline.frame_at(t_start),
                   frame_end=timeline.frame_at(t_end))


def overlaps(steps: Sequence[Step]) -> list[int]:
    """Indices k where step k ends after step k + 1 starts (the invariant: none)."""
    return [k for k in range(len(steps) - 1) if steps[k].t_end > steps[k + 1].t_start + 1e-9]


def separate(steps: Sequence[Step], timeline: Timeline) -> list[Step]:
    """Steps in sequence order made not to overlap: where the evidence of two consecutive
    steps overlaps, both are cut at the middle of the overlap (kept within each step's own
    span), and each cut time's interval is widened to hold both the evidence and the cut."""
    out = list(steps)
    for k in range(len(out) - 1):
        a, b = out[k], out[k + 1]
        if a.t_end <= b.t_start:
            continue
        cut = max(0.5 * (a.t_end + b.t_start), a.t_start)
        a_lo, a_hi = a.end_bounds or (a.t_end, a.t_end)
        b_lo, b_hi = b.start_bounds or (b.t_start, b.t_start)
        out[k] = replace(a, t_end=cut, frame_end=timeline.frame_at(cut),
                         end_bounds=(min(a_lo, cut), max(a_hi, a.t_end)))
        b = replace(b, t_start=cut, frame_start=timeline.frame_at(cut),
                    start_bounds=(min(b_lo, b.t_start), max(b_hi, cut)))
        if b.t_end < cut:  # b lay wholly inside a (events come in t_end order, so not from decoding)
            e_lo, e_hi = b.end_bounds or (b.t_end, b.t_end)
            b = replace(b, t_end=cut, frame_end=timeline.frame_at(cut), end_bounds=(e_lo, max(e_hi, cut)))
        out[k + 1] = b
    return out


@dataclass(frozen=True)
class Aligned:
    """One step of the decoded sequence."""

    action: int
    event: int | None   # index of the event it keeps; None when inferred
    changed: bool       # kept with another action than the event's best candidate
    confidence: float


@dataclass(frozen=True)
class Alignment:
    steps: tuple[Aligned, ...]
    dropped: tuple[int, ...]  # event indices left out as spurious
    cost: float

    @property
    def sequence(self) -> tuple[int, ...]:
        return tuple(s.action for s in self.steps)

    @property
    def unchanged(self) -> bool:
        return not self.dropped and all(s.event is not None and not s.changed for s in self.steps)


def insert_costs(params: DecodeParams, gaps_s: Sequence[float]) -> np.ndarray:
    """Insert cost before event i (i = 0..n), cheaper where the idle gap is long."""
    gaps = np.maximum(np.asarray(gaps_s, dtype=np.float64), 0.0)
    scale = float(gaps.max()) if gaps.size and gaps.max() > 0 else 1.0
    return params.insert_cost - params.gap_bonus * gaps / scale


def decode(graph: TaskGraph, events: Sequence[Candidates], params: DecodeParams = DecodeParams(),
           *, gaps_s: Sequence[float] | None = None) -> Alignment:
    """Align `events` (each a list of (action, confidence) candidates) to a complete sequence.

    `gaps_s[i]` (n + 1 values) is the idle time before event i (the last: after the last
    event); it only breaks ties between otherwise equal insert positions.
    """
    n = len(events)
    n_states = graph.n_states
    ins = insert_costs(params, gaps_s if gaps_s is not None else np.zeros(n + 1))
    if ins.shape != (n + 1,):
        raise ValueError(f"gaps_s needs {n + 1} values, got {ins.shape[0]}")
    edges = graph.edges  # (E, 3): state, action, next; sorted by state, then action
    layer_of_edge = graph.layer[edges[:, 0]]
    by_layer = [np.flatnonzero(layer_of_edge == k) for k in range(graph.n_steps)]

    cost = np.full((n + 1, n_states), np.inf)
    op = np.zeros((n + 1, n_states), dtype=np.int8)
    back = np.full((n + 1, n_states), -1, dtype=np.int32)
    act = np.full((n + 1, n_states), -1, dtype=np.int16)
    cost[0, 0] = 0.0

    def relax(i: int, dst: np.ndarray, cand: np.ndarray, src: np.ndarray, kind: np.ndarray,
              action: np.ndarray) -> None:
        finite = np.isfinite(cand)
        if not finite.any():
            return
        dst, cand, src, kind, action = dst[finite], cand[finite], src[finite], kind[finite], action[finite]
        order = np.lexsort((np.arange(dst.size), cand))  # cheapest first, ties in given order
        uniq, first = np.unique(dst[order], return_index=True)
        pick = order[first]
        better = cand[pick] < cost[i, uniq]
        pick, uniq = pick[better], uniq[better]
        cost[i, uniq] = cand[pick]
        op[i, uniq] = kind[pick]
        back[i, uniq] = src[pick]
        act[i, uniq] = action[pick]

    for i in range(n + 1):
        for k in range(graph.n_steps):
            e = edges[by_layer[k]]
            relax(i, e[:, 2], cost[i, e[:, 0]] + ins[i], e[:, 0],
                  np.full(len(e), _INSERT, dtype=np.int8), e[:, 1])
        if i == n:
            break
        cands = _clip(events[i], params)
        parts = []
        for a, c in cands:
            e = edges[edges[:, 1] == a]
            parts.append((e[:, 2], cost[i, e[:, 0]] - math.log(c), e[:, 0],
                          np.full(len(e), _KEEP, dtype=np.int8), e[:, 1]))
        best = cands[0][1] if cands else params.min_confidence
        states = np.arange(n_states)
        parts.append((states, cost[i] - math.log(1.0 - best), states,
                      np.full(n_states, _DROP, dtype=np.int8), np.full(n_states, -1)))
        relax(i + 1, *(np.concatenate(p) for p in zip(*parts, strict=True)))

    terminal = np.flatnonzero(graph.terminal)
    end = int(terminal[np.argmin(cost[n, terminal])])
    total = float(cost[n, end])
    steps: list[Aligned] = []
    dropped: list[int] = []
    i, s = n, end
    while not (i == 0 and s == 0):
        kind, prev, a = int(op[i, s]), int(back[i, s]), int(act[i, s])
        if kind == _INSERT:
            steps.append(Aligned(a, None, False, params.inferred_confidence))
            s = prev
        elif kind == _KEEP:
            conf = dict(_clip(events[i - 1], params))[a]
            steps.append(Aligned(a, i - 1, a != events[i - 1][0][0], conf))
            i, s = i - 1, prev
        elif kind == _DROP:
            dropped.append(i - 1)
            i -= 1
        else:  # pragma: no cover - every reachable cell has a back pointer
            raise AssertionError(f"no back pointer at ({i}, {s})")
    return Alignment(tuple(reversed(steps)), tuple(reversed(dropped)), total)


def _clip(candidates: Candidates, params: DecodeParams) -> list[tuple[int, float]]:
    """Candidates with clipped confidences; a repeated action keeps its best confidence."""
    out: dict[int, float] = {}
    for a, c in candidates:
        c = min(max(float(c), params.min_confidence), params.max_confidence)
        out[int(a)] = max(out.get(int(a), 0.0), c)
    return sorted(out.items(), key=lambda item: -item[1])


def fill_inferred(steps: Sequence[Step | None], actions: Sequence[int], timeline: Timeline,
                  *, t_begin: float, t_finish: float, confidence: float,
                  flags: tuple[str, ...] = ("inferred",)) -> list[Step]:
    """Replace None entries by steps whose times split the gap between the known neighbours;
    the whole gap is the interval each of their times can lie in."""
    out: list[Step] = []
    i = 0
    while i < len(steps):
        if steps[i] is not None:
            out.append(steps[i])  # type: ignore[arg-type]
            i += 1
            continue
        j = i
        while j < len(steps) and steps[j] is None:
            j += 1
        lo = out[-1].t_end if out else t_begin
        hi = steps[j].t_start if j < len(steps) else t_finish  # type: ignore[union-attr]
        hi = max(hi, lo)
        edges = np.linspace(lo, hi, j - i + 1)
        for k in range(i, j):
            a, b = float(edges[k - i]), float(edges[k - i + 1])
            out.append(Step(actions[k], a, b, confidence, flags, (), timeline.frame_at(a),
                            timeline.frame_at(b), False, None, (lo, hi), (lo, hi)))
        i = j
    return out
