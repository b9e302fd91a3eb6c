"""What real rigs do that the default look does not: when and where (`render.py` draws it).

Each effect is scheduled from the plan in table cm and seconds, from a random stream of its
own, so a render without effects draws exactly what it drew before effects existed:
- the idle hand: the other hand flat on the workbench for 3-6 s every 10-20 s, its palm over a
  fixed part's tag or over a part placed moments before (what people do while they hold the
  fuselage), hiding that tag;
- a knock: the camera turns 2-3 degrees and shifts 2-3 % of the frame width, once, for good,
  somewhere in the middle of the recording;
- a shadow: a person leaning over darkens a band a third of the table wide for 2.5-5 s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.model.rig import PlaceSignature, Rig
from pipeline.simulate.scene import Event, Plan

IDLE_HAND = "idle_hand"
RECENT_PLACE_S = (0.3, 1.2)  # the idle hand lands this long after a part came to rest
SHADOW_FADE_S = 0.4


@dataclass(frozen=True)
class Knock:
    """At `t` the image turns by `turn_deg` about its centre and shifts by `shift_px`."""

    t: float
    turn_deg: float
    shift_px: tuple[float, float]

    def matrix(self, width: int, height: int) -> np.ndarray:
        """Ideal image px before the knock -> after it (3x3)."""
        c = np.array([(width - 1) / 2, (height - 1) / 2])
        a = math.radians(self.turn_deg)
        r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        out = np.eye(3)
        out[:2, :2] = r
        out[:2, 2] = c - r @ c + np.asarray(self.shift_px)
        return out


@dataclass(frozen=True)
class Shadow:
    """A person leaning over: table x in [x0, x1) (cm, full depth) darker by `depth`."""

    t0: float
    t1: float
    x0: float
    x1: float
    depth: float  # 0.4: the band at 60 % of its light at full strength

    def strength(self, t: float) -> float:
        """0 outside, 1 at full strength, easing in and out over SHADOW_FADE_S."""
        if not self.t0 <= t <= self.t1:
            return 0.0
        return float(min(1.0, (t - self.t0) / SHADOW_FADE_S, (self.t1 - t) / SHADOW_FADE_S))


@dataclass(frozen=True)
class RigEffects:
    """The schedule of one recording's effects (empty where an effect is off)."""

    idle_hands: tuple[Event, ...] = ()  # kind "idle_hand", `tag` the one its palm covers
    knock: Knock | None = None
    shadows: tuple[Shadow, ...] = ()

    def idle_hand_at(self, t: float) -> int | None:
        """Index of the idle hand on the table at `t`, or None."""
        for k, event in enumerate(self.idle_hands):
            if event.t0 <= t <= event.t1:
                return k
        return None


def schedule(rig: Rig, plan: Plan, names: frozenset[str], rng: np.random.Generator,
             *, width: int, knock_fits: Callable[[Knock], bool]) -> RigEffects:
    """The effects in `names` for `plan`; `knock_fits` says whether a knocked camera still sees
    every corner tag whole (a draw that does not is drawn again)."""
    idle = tuple(idle_hands(rig, plan, rng)) if IDLE_HAND in names else ()
    knock = draw_knock(plan, rng, width=width, fits=knock_fits) if "knock" in names else None
    shadows = tuple(draw_shadows(rig, plan, rng)) if "shadow" in names else ()
    return RigEffects(idle, knock, shadows)


def idle_hands(rig: Rig, plan: Plan, rng: np.random.Generator) -> list[Event]:
    """The idle hand's visits: every other one over a part placed moments before (when one
    comes to rest in the next few seconds), the others over a fixed part."""
    fixed = [o.id for o in plan.task.fixed]
    placed = [(s.t_end, int(s.objects)) for s in plan.steps
              if isinstance(plan.task.signature(s.action_id), PlaceSignature)]
    events: list[Event] = []
    t = rng.uniform(3.0, 8.0)
    while t < plan.duration - 3.5:
        start, tag = t, fixed[int(rng.integers(len(fixed)))]
        if len(events) % 2:
            coming = [(end, part) for end, part in placed if t - 3.0 <= end < t + 8.0]
            if coming:
                end, tag = coming[0]
                start = end + rng.uniform(*RECENT_PLACE_S)
        length = rng.uniform(3.0, 6.0)
        end_t = min(start + length, plan.duration - 0.5)
        if end_t - start >= 3.0:
            xy = plan.pose(tag, np.array([start]))[0][0] + rng.uniform(-0.8, 0.8, size=2)
            events.append(Event(IDLE_HAND, float(start), float(end_t),
                                (float(xy[0]), float(xy[1])), tag=tag))
        t = start + rng.uniform(10.0, 20.0)
    return events


def draw_knock(plan: Plan, rng: np.random.Generator, *, width: int,
               fits: Callable[[Knock], bool]) -> Knock:
    t = float(rng.uniform(0.35, 0.65) * plan.duration)
    for _ in range(200):
        turn = float(rng.uniform(2.0, 3.0) * rng.choice([-1.0, 1.0]))
        shift = rng.uniform(0.02, 0.03) * width
        heading = rng.uniform(0.0, 2 * math.pi)
        knock = Knock(t, turn, (float(shift * math.cos(heading)), float(shift * math.sin(heading))))
        if fits(knock):
            return knock
    raise ValueError("no knock of 2-3 degrees and 2-3 % keeps the corner tags in view")


def draw_shadows(rig: Rig, plan: Plan, rng: np.random.Generator) -> list[Shadow]:
    width = rig.table_size_cm[0]
    shadows: list[Shadow] = []
    t = rng.uniform(5.0, 12.0)
    while t < plan.duration - 3.0:
        x0 = float(rng.uniform(0.0, 2 * width / 3))
        length = rng.uniform(2.5, 5.0)
        shadows.append(Shadow(float(t), float(min(t + length, plan.duration)), x0, x0 + width / 3,
                              float(rng.uniform(0.3, 0.45))))
        t += rng.uniform(20.0, 35.0)
    return shadows
