"""Events from tracks: where a part comes to rest in its place (a place) and where a tool
dwells over a target (a screw or insert); each with its candidate actions, confidence and the
intervals its start and end can lie in (`*_lo`, `*_hi`), before decoding over the task graph."""


from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from pipeline.model.rig import PlaceSignature, Rig, RigTask, ToolSignature
from pipeline.segment.decode import (
    TIME_TOLERANCE_S,
)
from pipeline.segment.tracks import Rest, Timeline, Track, true_runs

NO_STORAGE_REST = 0.6  # confidence factor: the part was seen in storage but never at rest there


# No hand carries a tool across the table faster than this (a fast reach peaks near 1.5 m/s):
# a tool seen 50 cm from its target was not within reach less than 0.2 s before or after.
MAX_HAND_SPEED_CM_S = 250.0


class Candidate(NamedTuple):
    """One reading of an event: action, confidence, the tags supporting it."""

    action: int
    confidence: float
    tags: tuple[int, ...]


@dataclass(frozen=True)
class Event:
    """A raw place or tool event; `candidates[0]` is the best reading."""

    kind: str  # "place" | "tool"
    candidates: tuple[Candidate, ...]
    t_start: float
    t_end: float
    frame_start: int
    frame_end: int
    detail: dict[str, float] = field(default_factory=dict, compare=False)
    start_bounds: tuple[float, float] | None = None  # where the evidence leaves the start (None: exact)
    end_bounds: tuple[float, float] | None = None

    @property
    def action(self) -> int:
        return self.candidates[0].action

    @property
    def confidence(self) -> float:
        return self.candidates[0].confidence

    @property
    def tags(self) -> tuple[int, ...]:
        return self.candidates[0].tags


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(min(x, 50.0), -50.0)))


def _margin(value: float, threshold: float, scale_fraction: float = 0.15) -> float:
    """0.5 exactly at the threshold, -> 1 as `value` clears it (positive = on the good side)."""
    return _sigmoid((value - threshold) / (scale_fraction * abs(threshold) or 1.0))


def _coverage_score(coverage: float) -> float:
    # a third of the frames seen is already convincing; none is not evidence
    return _sigmoid((coverage - 0.3) / 0.1)


def _in_zone(zone: Any, xy: np.ndarray) -> np.ndarray:
    x, y = xy[..., 0], xy[..., 1]
    with np.errstate(invalid="ignore"):
        return (x >= zone.x0) & (x < zone.x1) & (y >= zone.y0) & (y < zone.y1)


def _previous_sighting(observed: np.ndarray, frame: int) -> int | None:
    """The last observed frame before `frame` (None if none)."""
    seen = np.flatnonzero(observed[:max(frame, 0)])
    return int(seen[-1]) if seen.size else None


def _next_sighting(observed: np.ndarray, frame: int, *, inclusive: bool = False) -> int | None:
    """The first observed frame after (or at, `inclusive`) `frame` (None if none)."""
    first = frame if inclusive else frame + 1
    seen = np.flatnonzero(observed[first:])
    return int(first + seen[0]) if seen.size else None


def _close_gaps(mask: np.ndarray, t: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Fill False runs shorter than `max_gap_s` between True runs (brief exits, e.g. wobble)."""
    out = mask.copy()
    runs = true_runs(mask)
    for (_, b), (a2, _) in zip(runs[:-1], runs[1:], strict=True):
        if t[a2] - t[b] <= max_gap_s:
            out[b:a2] = True
    return out


@dataclass(frozen=True)
class _Context:
    rig: Rig
    task: RigTask
    tracks: dict[int, Track]
    timeline: Timeline

    def last_known(self, tag: int) -> np.ndarray:
        """(F, 2) last known position; fixed objects fall back to the rig's position."""
        track = self.tracks.get(tag)
        out = track.last_known() if track is not None else np.full((self.timeline.n_frames, 2), np.nan)
        fixed = {o.id: o.position for o in self.task.fixed}
        if tag in fixed:
            missing = np.isnan(out[:, 0])
            if track is not None and track.n_observed:
                # a fixed object seen later was there all along: back-fill its first sighting
                out[missing] = track.xy[int(np.argmax(track.observed))]
            else:
                out[missing] = fixed[tag]
        return out


def detect_events(tracks: dict[int, Track], timeline: Timeline, rig: Rig, *, task_key: str) -> list[Event]:
    """Place and tool events by the rig's signatures, in time order (by t_end)."""
    ctx = _Context(rig, rig.tasks[task_key], tracks, timeline)
    events = _place_events(ctx)
    events += _tool_events(ctx)
    return sorted(events, key=lambda e: (e.t_end, e.t_start, e.action))


def _place_events(ctx: _Context) -> list[Event]:
    by_object: dict[int, list[PlaceSignature]] = {}
    for sig in ctx.task.signatures:
        if isinstance(sig, PlaceSignature):
            for obj in sig.objects:
                by_object.setdefault(obj, []).append(sig)
    events = []
    for obj, sigs in by_object.items():
        track = ctx.tracks.get(obj)
        if track is not None and track.n_observed:
            event = _place_event(ctx, obj, sigs, track)
            if event is not None:
                events.append(event)
    return events


def _place_event(ctx: _Context, obj: int, sigs: list[PlaceSignature], track: Track) -> Event | None:
    """The first storage -> workbench rest of `obj` near one of its anchors (placed once)."""
    rig, th, t = ctx.rig, ctx.rig.thresholds, ctx.timeline.t
    in_storage = _in_zone(rig.storage, track.xy) & track.observed
    last_storage: Rest | None = None
    for rest in track.rests:
        zone = rig.zone_of(*rest.xy)
        if zone == "storage":
            last_storage = rest
            continue
        if zone != "workbench":
            continue
        if last_storage is not None:
            start, leave = last_storage.last, 1.0
        else:
            seen = np.flatnonzero(in_storage[:rest.first])
            if not seen.size:
                continue  # never seen in storage: no evidence it was picked up there
            start, leave = int(seen[-1]), NO_STORAGE_REST
        window = min(rest.last, ctx.timeline.frame_at(t[rest.first] + th.still_min_s))
        coverage = float(track.observed[rest.first:window + 1].mean())
        still = _margin(rest.duration(ctx.timeline), th.still_min_s)
        candidates = []
        for sig in sigs:
            anchor = ctx.last_known(sig.anchor)[rest.first]
            if np.isnan(anchor).any():
                continue
            distance = float(np.hypot(*(np.asarray(rest.xy) - anchor)))
            if distance <= th.place_radius_cm:
                # 1 cm inside a 20 cm radius is already fairly clear: scale 5 % of the radius
                near = _sigmoid((th.place_radius_cm - distance) / (0.05 * th.place_radius_cm))
                conf = max(near * still * _coverage_score(coverage) * leave, 1e-3)
                candidates.append((Candidate(sig.action, conf, (obj, sig.anchor)), distance))
        if not candidates:
            continue  # put down elsewhere on the bench; it may still be moved to its anchor
        candidates.sort(key=lambda c: (-c[0].confidence, c[1]))
        # the start: between the last sighting at rest in storage and the next sighting
        at_rest = _previous_sighting(track.observed, start + 1)
        moved = _next_sighting(track.observed, start)
        # (a sighting a still part's scatter off the storage spot, the grasping hand over half
        # its tag, is no evidence that it left)
        scatter = th.still_speed_cm_s * th.still_min_s
        home = track.xy[start if at_rest is None else at_rest]
        while moved is not None and moved < rest.first and np.hypot(*(track.xy[moved] - home)) <= scatter:
            moved = _next_sighting(track.observed, moved)
        start_bounds = (float(t[at_rest if at_rest is not None else start]),
                        float(t[moved if moved is not None else start]))
        # the end: between the last sighting before the rest and the first sighting in it
        settled = _next_sighting(track.observed, rest.first, inclusive=True)
        settled = rest.first if settled is None else settled
        before = _previous_sighting(track.observed, settled)
        end, end_lo = rest.first, float(t[before]) if before is not None else float(t[start])
        # Sightings a few mm off the rest just after seconds unseen (a tag half under the hand
        # that covered it) are no evidence of motion: the part may have arrived before them.
        moving = before
        while (moving is not None and moving > start
               and np.hypot(*(track.xy[moving] - np.asarray(rest.xy))) <= scatter):
            moving = _previous_sighting(track.observed, moving)
        if moving is not None and moving != before:
            near = _next_sighting(track.observed, moving)
            if near is not None and t[near] - t[moving] > th.still_min_s:
                end_lo = float(t[moving])
        if (before is not None and before > start and t[settled] - t[before] > TIME_TOLERANCE_S
                and np.hypot(*(track.xy[before] - np.asarray(rest.xy))) <= th.place_radius_cm):
            # seen moving near where it comes to rest, then hidden (a hand over it) until seen
            # at rest: it arrived by the last evidence of motion, not seconds later
            end = before
        return Event("place", tuple(c for c, _ in candidates), float(t[start]), float(t[end]),
                     start, end,
                     {"distance_cm": candidates[0][1], "still_s": rest.duration(ctx.timeline),
                      "coverage": coverage},
                     start_bounds, (min(end_lo, float(t[end])), max(float(t[settled]), float(t[end]))))
    return None


def _tool_events(ctx: _Context) -> list[Event]:
    by_tool: dict[int, list[ToolSignature]] = {}
    for sig in ctx.task.signatures:
        if isinstance(sig, ToolSignature):
            by_tool.setdefault(sig.tool, []).append(sig)
    events = []
    for tool, sigs in by_tool.items():
        track = ctx.tracks.get(tool)
        if track is not None and track.n_observed:
            events += _dwells(ctx, track, [(x, s.action) for s in sigs for x in s.targets])
    return events


def _dwells(ctx: _Context, tool: Track, targets: list[tuple[int, int]]) -> list[Event]:
    """Dwells of one tool, each on the target nearest to it; other targets within reach
    over most of the dwell are alternatives (two bolts close together)."""
    th, t = ctx.rig.thresholds, ctx.timeline.t
    radius = th.tool_radius_cm
    usable = tool.known & (tool.gap_s <= th.max_gap_s) & _in_zone(ctx.rig.workbench, tool.xy)
    dist = np.full((len(targets), ctx.timeline.n_frames), np.inf)
    for j, (target, _) in enumerate(targets):
        where = ctx.last_known(target)
        ok = usable & _in_zone(ctx.rig.workbench, where)  # a target counts once it is on the bench
        with np.errstate(invalid="ignore"):
            d = np.hypot(*(tool.xy - where).T)
        dist[j, ok] = d[ok]
    if not len(targets):
        return []
    nearest = np.argmin(dist, axis=0)
    near = dist.min(axis=0) < radius
    spans = []
    for j in range(len(targets)):
        for a, b in true_runs(_close_gaps(near & (nearest == j), t, th.max_gap_s)):
            if t[b] - t[a] >= th.tool_dwell_s:
                spans.append((a, b, j))
    spans.sort()
    worked: set[int] = set()
    events = []
    for a, b, j in spans:
        length = float(t[b] - t[a])
        coverage = float(tool.observed[a:b + 1].mean())
        scored = []
        for k, (target, action) in enumerate(targets):
            within = dist[k, a:b + 1] < radius
            if target in worked or (k != j and within.mean() < 0.5):
                continue  # each target is worked on once; a later dwell on it is no new action
            distance = float(np.median(dist[k, a:b + 1][within]))
            dwell = length * float(within.mean())
            score = (_margin(dwell, th.tool_dwell_s)
                     * _sigmoid((radius - distance) / (0.1 * radius)) * _coverage_score(coverage))
            scored.append((score, distance, target, action, dwell))
        if not scored:
            continue
        scored.sort(key=lambda s: (-s[0], s[1], s[2]))
        best_per_action: dict[int, tuple] = {}
        for item in scored:
            best_per_action.setdefault(item[3], item)
        total = sum(item[0] for item in best_per_action.values())
        # targets of two signatures both fit (e.g. a main-wing and the tail-wing bolt): share the belief
        candidates = tuple(Candidate(item[3], max(item[0] * item[0] / total, 1e-3), (tool.tag, item[2]))
                           for item in best_per_action.values())
        best = scored[0]
        worked.add(best[2])
        # the dwell's edges: between its first (last) frame and the sighting out of reach
        # before (after) it (the recording's ends bound a dwell going on there), narrowed by
        # the way that sighting still had to go (or had come) at the fastest a hand moves. A
        # sighting still within reach across a gap is no edge: the dwell may have gone on; nor
        # is one while the target's place is not known yet (no sighting out of reach before
        # the dwell: it may have begun at the recording's start).
        target_xy = ctx.last_known(best[2])
        with np.errstate(invalid="ignore"):
            out_of_reach = tool.observed & (np.hypot(*(tool.xy - target_xy).T) >= radius)
        s_lo, s_hi = _previous_sighting(out_of_reach, a), _next_sighting(tool.observed, a, inclusive=True)
        e_lo, e_hi = _previous_sighting(tool.observed, b + 1), _next_sighting(out_of_reach, b)
        start_lo = t[0] if s_lo is None else min(
            t[a], t[s_lo] + _travel_s(tool.xy[s_lo], target_xy[a], radius))
        end_hi = t[-1] if e_hi is None else max(
            t[b], t[e_hi] - _travel_s(tool.xy[e_hi], target_xy[b], radius))
        events.append(Event("tool", candidates, float(t[a]), float(t[b]), a, b,
                            {"distance_cm": best[1], "dwell_s": best[4], "coverage": coverage},
                            (float(start_lo), float(t[a if s_hi is None else s_hi])),
                            (float(t[b if e_lo is None else e_lo]), float(end_hi))))
    return events


def _travel_s(xy: np.ndarray, target: np.ndarray, radius: float) -> float:
    """The least time (s) from `xy` to within `radius` of `target` at MAX_HAND_SPEED_CM_S."""
    distance = float(np.hypot(*(np.asarray(xy) - np.asarray(target))))
    return max(distance - radius, 0.0) / MAX_HAND_SPEED_CM_S if np.isfinite(distance) else 0.0
