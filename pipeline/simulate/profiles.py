"""How a rendered session looks: the render settings, the appearance profiles and the
real-rig effects they draw, and which frames a recording keeps."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.model.session import Intrinsics
from pipeline.simulate.scene import Plan


@dataclass(frozen=True)
class RenderSettings:
    width: int = 1280
    height: int = 720
    fps: float = 30.0
    profile: str = "default"  # or "hard", "real"
    # a lens (`simulate.lens`): this camera's intrinsics and distortion, aimed at the table centre
    camera: Intrinsics | None = None
    # the real-rig effects drawn (names from EFFECTS); None: the profile's own
    effects: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Profile:
    """Appearance knobs of a rendering profile."""

    noise_sigma: float
    exposure: float  # shutter time as a fraction of the frame interval (motion blur length)
    drop_rate: float
    exposure_jumps: bool
    extras: bool  # other hand resting on the table, stray tag-like patterns
    hand_scale: float
    effects: tuple[str, ...] = ()  # what real rigs do (EFFECTS), on top of the rest


# What a real rig's camera does that the default look does not (the `real` profile has them
# all; `RenderSettings.effects` / `simulate session --effects` picks any of them alone):
# lens: a wide webcam's barrel distortion (its intrinsics go into the manifest's [camera]);
# idle_hand: the other hand flat on the workbench, over a fixed part or one placed moments
# before; knock: the camera turned and shifted once, for good; shadow: a person leaning over a
# third of the table; blur: the whole frame interval's motion blur on what moves.
EFFECTS = ("lens", "idle_hand", "knock", "shadow", "blur")

PROFILES = {
    "default": Profile(3.0, 0.5, 0.0, False, False, 1.0),
    "hard": Profile(6.0, 1.0, 0.1, True, True, 1.2),
    "real": Profile(4.0, 0.5, 0.0, False, False, 1.0, effects=EFFECTS),
}
BLUR_EXPOSURE = 1.0  # the `blur` effect: the shutter open the whole frame interval (dim room)


def frame_times(plan: Plan, settings: RenderSettings, rng: np.random.Generator,
                *, drop_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices kept in the stream and their times (dropped frames are skipped): two (n,)
    arrays, int64 indices and float seconds."""
    n = int(math.ceil(plan.duration * settings.fps))
    keep = rng.random(n) >= drop_rate
    keep[0] = True
    index = np.nonzero(keep)[0]
    return index, index / settings.fps


def check_settings(settings: RenderSettings) -> Profile:
    if settings.profile not in PROFILES:
        raise ValueError(f"unknown profile '{settings.profile}' (profiles: {sorted(PROFILES)})")
    if settings.width % 2 or settings.height % 2:
        raise ValueError("width and height must be even (yuv420p)")
    effects = effects_of(settings)
    if "lens" in effects and settings.camera is None:
        raise ValueError("the lens effect needs the camera's intrinsics (RenderSettings.camera)")
    return PROFILES[settings.profile]


def effects_of(settings: RenderSettings) -> frozenset[str]:
    """The real-rig effects a render draws: the settings' own, else its profile's."""
    chosen = settings.effects if settings.effects is not None else (
        PROFILES[settings.profile].effects if settings.profile in PROFILES else ())
    unknown = sorted(set(chosen) - set(EFFECTS))
    if unknown:
        raise ValueError(f"unknown effect(s) {unknown} (effects: {list(EFFECTS)})")
    return frozenset(chosen)

