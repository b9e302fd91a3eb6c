"""What happens on the table: object layout and the participant's choreography.

Everything here is in table-plane centimetres and seconds; `render.py` turns it
into pixels. A `Plan` is the renderer's own ground-truth track: every entity
(object tags and the hand) has keyframes eased with a minimum-jerk profile, so
positions and speeds are known exactly at any time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from pipeline.model.rig import PlaceSignature, Rig, RigTask, ToolSignature

HAND = -1  # entity key of the participant's (right) hand
REST_HAND = (64.0, 104.0)  # off the table, on the participant's side
SHOULDER_CM = (64.0, 132.0)  # the participant's right shoulder, off the table
TOOL_GRIP_CM = 11.5  # tag centre -> where the hand holds the handle
TRUTH_DT = 0.001  # grid on which the truth spans are measured from the track


@dataclass
class Path:
    """Keyframed pose (x, y, yaw in degrees) with min-jerk easing between keys."""

    t: list[float] = field(default_factory=list)
    xy: list[tuple[float, float]] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)

    def key(self, t: float, xy: Sequence[float], yaw: float) -> None:
        if self.t and t < self.t[-1]:
            raise ValueError("keyframes must be in time order")
        self.t.append(t)
        self.xy.append((float(xy[0]), float(xy[1])))
        self.yaw.append(float(yaw))

    @property
    def last(self) -> tuple[float, tuple[float, float], float]:
        return self.t[-1], self.xy[-1], self.yaw[-1]

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 2) and yaws (n,) at `times` (held constant outside the keys)."""
        kt = np.asarray(self.t)
        kxy = np.asarray(self.xy)
        kyaw = np.asarray(self.yaw)
        times = np.asarray(times, dtype=float)
        if len(kt) == 1:
            return np.repeat(kxy, len(times), axis=0), np.repeat(kyaw, len(times))
        i = np.clip(np.searchsorted(kt, times, side="right") - 1, 0, len(kt) - 2)
        span = np.maximum(kt[i + 1] - kt[i], 1e-9)
        u = np.clip((times - kt[i]) / span, 0.0, 1.0)
        s = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)  # minimum-jerk: zero speed at keys
        xy = kxy[i] + s[:, None] * (kxy[i + 1] - kxy[i])
        return xy, kyaw[i] + s * (kyaw[i + 1] - kyaw[i])


@dataclass(frozen=True)
class Wobble:
    """A tool's screwing wobble: small periodic offsets while it dwells."""

    t0: float
    t1: float
    amplitude_cm: float
    yaw_deg: float
    hz: float
    phase: float

    def offsets(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inside = (times > self.t0) & (times < self.t1)
        # fade in/out over 0.3 s so the wobble starts and stops smoothly
        ramp = np.clip(np.minimum(times - self.t0, self.t1 - times) / 0.3, 0.0, 1.0) * inside
        w = 2 * math.pi * self.hz * (times - self.t0) + self.phase
        dx = self.amplitude_cm * ramp * np.sin(w)
        dy = self.amplitude_cm * 0.6 * ramp * np.sin(2 * w + 1.0)
        return np.stack([dx, dy], axis=1), self.yaw_deg * ramp * np.sin(w)


@dataclass(frozen=True)
class Hold:
    """The hand holds object `tag` over [t0, t1]."""

    t0: float
    t1: float
    tag: int


@dataclass(frozen=True)
class Event:
    """A timed extra (other hand resting on the table, a stray tag-like pattern)."""

    kind: str  # "other_hand" | "stray_tag"
    t0: float
    t1: float
    xy: tuple[float, float]
    tag: int = -1
    yaw: float = 0.0


@dataclass(frozen=True)
class StepTruth:
    step: int
    action_id: int
    t_start: float
    t_end: float
    objects: str


@dataclass
class Plan:
    """The whole recording in table coordinates: tracks, holds, extras and truth."""

    task: RigTask
    paths: dict[int, Path]
    wobbles: dict[int, list[Wobble]]
    holds: list[Hold]
    events: list[Event]
    steps: list[StepTruth]
    duration: float

    def pose(self, entity: int, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact pose of an object tag (or HAND) at `times`: xy (n, 2), yaw (n,)."""
        times = np.asarray(times, dtype=float)
        if entity == HAND:
            return self._hand(times)
        xy, yaw = self.paths[entity].sample(times)
        for wobble in self.wobbles.get(entity, ()):
            dxy, dyaw = wobble.offsets(times)
            xy, yaw = xy + dxy, yaw + dyaw
        return xy, yaw

    def holding(self, t: float) -> int | None:
        for hold in self.holds:
            if hold.t0 <= t <= hold.t1:
                return hold.tag
        return None

    def truth(self) -> pd.DataFrame:
        return pd.DataFrame({
            "step": [s.step for s in self.steps],
            "action_id": [s.action_id for s in self.steps],
            "t_start": [s.t_start for s in self.steps],
            "t_end": [s.t_end for s in self.steps],
            "objects": [s.objects for s in self.steps],
        })

    def _hand(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy, yaw = self.paths[HAND].sample(times)
        for hold in self.holds:
            inside = (times >= hold.t0) & (times <= hold.t1)
            if inside.any():
                oxy, oyaw = self.pose(hold.tag, times[inside])
                xy[inside] = grip_point(self.task, hold.tag, oxy, oyaw)
                yaw[inside] = oyaw
        return xy, yaw


def is_tool(task: RigTask, tag: int) -> bool:
    return any(o.id == tag and o.kind == "tool" for o in task.storage)


def grip_point(task: RigTask, tag: int, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Where the hand is when holding `tag`: over the tag (parts), at the handle (tools)."""
    if not is_tool(task, tag):
        return xy + np.array([0.0, 0.8])  # palm centred just below the tag: it hides it
    rad = np.radians(yaw)
    # handles point +y in the sprite frame; rotate that by yaw
    return xy + TOOL_GRIP_CM * np.stack([-np.sin(rad), np.cos(rad)], axis=1)


# ------------------------------------------------------------------ layout

def storage_slots(rig: Rig, task: RigTask, rng: np.random.Generator) -> dict[int, tuple]:
    """Starting (x, y, yaw) of the storage objects: a jittered grid, tools at the bottom."""
    zone = rig.storage
    cols = np.linspace(zone.x0 + 9.0, zone.x1 - 9.0, 3)
    rows = np.linspace(zone.y0 + 12.0, zone.y1 - 16.0, 6)
    grid = [(float(x), float(y)) for y in rows for x in cols]
    tools = [o for o in task.storage if o.kind == "tool"]
    parts = [o for o in task.storage if o.kind == "part"]
    # tools take the bottom row from the right, where their handles have room
    tool_slots = [grid.pop(len(grid) - 1 - i) for i in range(len(tools))]
    if len(parts) > len(grid):
        raise ValueError(f"storage holds at most {len(grid)} parts, task has {len(parts)}")
    out: dict[int, tuple] = {}
    for obj, (x, y) in zip(parts, grid, strict=False):
        out[obj.id] = (x + rng.uniform(-1, 1), y + rng.uniform(-1, 1), rng.uniform(-20, 20))
    for obj, (x, y) in zip(tools, tool_slots, strict=True):
        out[obj.id] = (x + rng.uniform(-1, 1), y - 2.0, rng.uniform(-8, 8))
    return out


def rest_spot(rig: Rig, anchor: tuple[float, float], occupied: list[tuple[float, float]],
              *, rng: np.random.Generator) -> tuple[float, float]:
    """A free workbench spot within the place radius of `anchor`."""
    radius = rig.thresholds.place_radius_cm
    zone = rig.workbench
    blocked = [*occupied, *(c.center for c in rig.corners)]
    for spacing in (10.5, 9.0, 7.5):
        for _ in range(300):
            r = rng.uniform(0.45, 0.8) * radius
            a = rng.uniform(0, 2 * math.pi)
            x, y = anchor[0] + r * math.cos(a), anchor[1] + r * math.sin(a)
            inside = zone.x0 + 6 <= x <= zone.x1 - 6 and zone.y0 + 6 <= y <= zone.y1 - 7
            if inside and all(math.dist((x, y), p) >= spacing for p in blocked):
                return x, y
    raise ValueError(f"no free spot near {anchor} on the workbench")


# ------------------------------------------------------------------ choreography

@dataclass
class _State:
    """Mutable bookkeeping while the plan is built."""

    t: float
    where: dict[int, tuple[float, float]]
    yaw: dict[int, float]
    home: dict[int, tuple[float, float, float]]
    placed: list[int] = field(default_factory=list)
    worked: set[int] = field(default_factory=set)


def plan_recording(rig: Rig, task_key: str, sequence: Sequence[int], *, rng: np.random.Generator,
                   hard: bool = False) -> Plan:
    """The choreography of `sequence` (action ids) with seeded timing and layout."""
    task = rig.for_task(task_key)
    home = storage_slots(rig, task, rng)
    paths: dict[int, Path] = {}
    state = _State(t=0.0, where={}, yaw={}, home=home)
    for obj in task.fixed:
        state.where[obj.id], state.yaw[obj.id] = obj.position, float(rng.uniform(-6, 6))
    for tag, (x, y, yaw) in home.items():
        state.where[tag], state.yaw[tag] = (x, y), yaw
    for tag in state.where:
        paths[tag] = Path()
        paths[tag].key(0.0, state.where[tag], state.yaw[tag])
    paths[HAND] = Path()
    paths[HAND].key(0.0, REST_HAND, 0.0)
    state.t = rng.uniform(1.5, 2.5)  # everything at rest at the start: a clean still frame
    wobbles: dict[int, list[Wobble]] = {}
    holds: list[Hold] = []
    steps: list[StepTruth] = []
    for step, action in enumerate(sequence):
        if not 0 <= action < len(task.signatures):
            raise ValueError(f"task '{task_key}' has no action {action}")
        signature = task.signature(action)
        if isinstance(signature, PlaceSignature):
            truth = _place(rig, task, signature, state, paths, holds, rng)
        else:
            truth = _tool(rig, task, signature, state, paths, holds, wobbles, rng)
        steps.append(StepTruth(step, action, *truth))
        state.t += _idle(rng)
    duration = state.t + rig.thresholds.still_min_s + rng.uniform(0.8, 1.5)
    events = _extras(rig, task, duration, rng) if hard else []
    plan = Plan(task, paths, wobbles, holds, events, steps, duration)
    plan.steps = [_measure(rig, plan, s) for s in steps]
    return plan


def _idle(rng: np.random.Generator) -> float:
    """Pause between actions: usually short, sometimes the participant thinks."""
    return float(rng.uniform(1.5, 3.0) if rng.random() < 0.1 else rng.uniform(0.2, 0.7))


def _move_time(distance: float, rng: np.random.Generator, speed: tuple[float, float]) -> float:
    return 0.35 + distance / rng.uniform(*speed)


def _reach(state: _State, paths: dict[int, Path], target: tuple[float, float],
           rng: np.random.Generator) -> None:
    """Hand from wherever it is to `target`, then a short grasp pause."""
    hand = paths[HAND]
    _, start, _ = hand.last
    hand.key(state.t, start, 0.0)
    state.t += _move_time(math.dist(start, target), rng, (60.0, 100.0))
    hand.key(state.t, target, 0.0)


def _retract(state: _State, paths: dict[int, Path], release_xy: tuple[float, float],
             rng: np.random.Generator, slide_off: bool = False) -> None:
    """Hand back to rest. After placing a part it first slides off sideways, quickly:
    retracting along the arm would keep the forearm over the part's tag, and a camera
    must see the part come to rest (the place signature ends there)."""
    hand = paths[HAND]
    hand.key(state.t, release_xy, 0.0)
    if slide_off:
        arm = np.subtract(release_xy, SHOULDER_CM)
        side = np.array([-arm[1], arm[0]]) / (np.linalg.norm(arm) or 1.0)
        side *= 1.0 if release_xy[0] < 100 else -1.0  # towards the table's middle
        release_xy = tuple(np.add(release_xy, side * rng.uniform(13.0, 15.0)))
        state.t += rng.uniform(0.12, 0.16)
        hand.key(state.t, release_xy, 0.0)
    rest = (REST_HAND[0] + rng.uniform(-8, 8), REST_HAND[1] + rng.uniform(-3, 3))
    state.t += _move_time(math.dist(release_xy, rest), rng, (60.0, 110.0))
    hand.key(state.t, rest, 0.0)


def _carry(state: _State, paths: dict[int, Path], tag: int, dest: tuple[float, float],
           yaw: float, rng: np.random.Generator) -> None:
    path = paths[tag]
    path.key(state.t, state.where[tag], state.yaw[tag])
    state.t += _move_time(math.dist(state.where[tag], dest), rng, (45.0, 80.0))
    path.key(state.t, dest, yaw)
    state.where[tag], state.yaw[tag] = dest, yaw


def _grip(task: RigTask, state: _State, tag: int) -> tuple[float, float]:
    g = grip_point(task, tag, np.array([state.where[tag]]), np.array([state.yaw[tag]]))
    return float(g[0, 0]), float(g[0, 1])


def _place(rig: Rig, task: RigTask, sig: PlaceSignature, state: _State,
           paths: dict[int, Path], holds: list[Hold],
           rng: np.random.Generator) -> tuple[float, float, str]:
    free = [o for o in sig.objects if o not in state.placed]
    if not free:
        raise ValueError(f"action {sig.action}: all of {list(sig.objects)} are already placed")
    if rig.zone_of(*state.where[sig.anchor]) != "workbench":
        raise ValueError(f"action {sig.action}: anchor {sig.anchor} is not on the workbench yet")
    tag = int(rng.choice(free))
    _reach(state, paths, _grip(task, state, tag), rng)
    t_grasp = state.t
    state.t += rng.uniform(0.1, 0.25)
    t_start = state.t
    occupied = [state.where[o] for o in state.where if o != tag]
    dest = rest_spot(rig, state.where[sig.anchor], occupied, rng=rng)
    _carry(state, paths, tag, dest, float(rng.uniform(-25, 25)), rng)
    # The hand lets go during the last, slowest moments of the carry and slides off,
    # so the part is in view as it comes to rest (where the place signature ends).
    state.t -= rng.uniform(0.10, 0.16)
    holds.append(Hold(t_grasp, state.t, tag))
    _retract(state, paths, _grip(task, state, tag), rng, slide_off=True)
    state.placed.append(tag)
    return t_start, state.t, str(tag)


def _tool(rig: Rig, task: RigTask, sig: ToolSignature, state: _State, paths: dict[int, Path],
          holds: list[Hold], wobbles: dict[int, list[Wobble]],
          rng: np.random.Generator) -> tuple[float, float, str]:
    fixed = {o.id for o in task.fixed}
    ready = [t for t in (*state.placed, *sig.targets)
             if t in sig.targets and t not in state.worked and (t in fixed or t in state.placed)]
    if not ready:
        raise ValueError(f"action {sig.action}: no placed, unworked target among "
                         f"{list(sig.targets)}")
    target = ready[0]
    tool = sig.tool
    home_xy, home_yaw = state.where[tool], state.yaw[tool]
    _reach(state, paths, _grip(task, state, tool), rng)
    t_grasp = state.t
    state.t += rng.uniform(0.2, 0.4)
    tx, ty = state.where[target]
    off = rng.uniform(-1.0, 1.0, size=2)  # the head sits roughly, not exactly, on the target
    _carry(state, paths, tool, (tx + off[0], ty + off[1]), float(rng.uniform(-20, 20)), rng)
    dwell = rig.thresholds.tool_dwell_s + rng.uniform(0.6, 2.0)
    wobbles.setdefault(tool, []).append(Wobble(
        state.t, state.t + dwell, float(rng.uniform(0.4, 0.9)), float(rng.uniform(6, 14)),
        float(rng.uniform(1.0, 2.2)), float(rng.uniform(0, 2 * math.pi))))
    state.t += dwell
    _carry(state, paths, tool, home_xy, home_yaw, rng)
    state.t += rng.uniform(0.15, 0.4)
    holds.append(Hold(t_grasp, state.t, tool))
    _retract(state, paths, _grip(task, state, tool), rng)
    state.worked.add(target)
    return 0.0, 0.0, f"{tool}@{target}"


def _measure(rig: Rig, plan: Plan, step: StepTruth) -> StepTruth:
    """Span of a step measured on the exact track, as the signature defines it."""
    action = step.action_id
    sig = plan.task.signature(action)
    if isinstance(sig, PlaceSignature):
        tag = int(step.objects)
        # the carry starts exactly at t_start; it ends where the speed first stays
        # below the stillness threshold (the object never moves again)
        t = np.arange(step.t_start, step.t_end + TRUTH_DT, TRUTH_DT)
        xy, _ = plan.pose(tag, t)
        speed = np.hypot(*np.diff(xy, axis=0).T) / TRUTH_DT
        moving = np.nonzero(speed >= rig.thresholds.still_speed_cm_s)[0]
        t_end = float(t[moving[-1] + 1]) if len(moving) else step.t_start
        return StepTruth(step.step, action, round(step.t_start, 3), round(t_end, 3), step.objects)
    tool, target = (int(v) for v in step.objects.split("@"))
    hold = plan.holds[step.step]  # every step holds exactly one object
    target_xy = plan.pose(target, np.array([hold.t0]))[0][0]
    t = np.arange(hold.t0, hold.t1, TRUTH_DT)
    xy, _ = plan.pose(tool, t)
    near = np.nonzero(np.hypot(*(xy - target_xy).T) < rig.thresholds.tool_radius_cm)[0]
    return StepTruth(step.step, action, round(float(t[near[0]]), 3),
                     round(float(t[near[-1]]), 3), step.objects)


def _extras(rig: Rig, task: RigTask, duration: float, rng: np.random.Generator) -> list[Event]:
    """Hard profile: the other hand rests on the table; stray tag-like patterns flash up."""
    events: list[Event] = []
    zone = rig.workbench
    used = set(task.tag_ids) | set(rig.corner_ids)
    t = rng.uniform(2.0, 6.0)
    while t < duration - 2.0:
        xy = (rng.uniform(zone.x0 + 8, zone.x1 - 10), rng.uniform(zone.y0 + 20, zone.y1 - 4))
        events.append(Event("other_hand", t, t + rng.uniform(1.5, 4.0), xy,
                            yaw=float(rng.uniform(-30, 30))))
        t += rng.uniform(6.0, 14.0)
    t = rng.uniform(3.0, 8.0)
    while t < duration - 1.0:
        tag = int(rng.integers(100, 587))
        while tag in used:
            tag = int(rng.integers(100, 587))
        width, height = rig.table_size_cm
        xy = (rng.uniform(10, width - 10), rng.uniform(10, height - 10))
        events.append(Event("stray_tag", t, t + rng.uniform(0.15, 0.5), xy, tag,
                            float(rng.uniform(-40, 40))))
        t += rng.uniform(8.0, 20.0)
    return events
