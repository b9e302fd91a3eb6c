"""Render an overhead camera video of a planned session, plus its ground truth.

Each frame is drawn in a top-down table-plane canvas (a few px/cm) on top of a
pre-rendered static layer (background, corner tags and the objects at rest),
then warped once to the camera view; photometric effects are one fused
`addWeighted`. Only moving things are drawn per frame and only their ROI is
motion-blurred, which keeps rendering + H.264 encoding well above real time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from fractions import Fraction
from functools import cache
from pathlib import Path

import av
import cv2
import numpy as np
import pandas as pd
from av.video.frame import PictureType

from pipeline.io.atomic import atomic_path
from pipeline.model.rig import Rig
from pipeline.model.session import Intrinsics
from pipeline.simulate.effects import Knock, RigEffects, schedule
from pipeline.simulate.lens import (
    aimed_homography,
    camera_rotation,
    distort_normalized,
    remap_through,
    source_map,
)
from pipeline.simulate.scene import HAND, SHOULDER_CM, Event, Plan, is_tool, plan_recording

CANVAS_CM = (-18.0, -14.0, 138.0, 96.0)  # x0, y0, x1, y1 of the drawn world (table + floor)
OTHER_SHOULDER_CM = (22.0, 132.0)
SKIN_BGR = (120, 152, 205)
SLEEVE_BGR = (110, 80, 60)
INK, PAPER = 28, 232  # printed black and white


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


def render_recording(rig: Rig, task_key: str, sequence: Sequence[int], *, out_video: Path,
                     rng: np.random.Generator, settings: RenderSettings = RenderSettings(),
                     progress: Callable[[int, int], None] | None = None) -> pd.DataFrame:
    """Render `sequence` (action ids of `task_key`) to an H.264 .mp4; return the truth.

    Truth columns: step, action_id, t_start, t_end (seconds), objects ("23" for a
    place, "33@24" for a tool on a target). The plan is drawn from `rng` first,
    so `plan_recording(rig, task_key, sequence, <same fresh rng>, hard)` gives
    the exact object tracks behind the video.
    """
    scene = prepare_scene(rig, task_key, sequence, rng=rng, settings=settings)
    with atomic_path(out_video, suffix=Path(out_video).suffix or ".mp4") as tmp:
        _encode(scene, tmp, settings, progress)
    return scene.plan.truth()


def prepare_scene(rig: Rig, task_key: str, sequence: Sequence[int], *, rng: np.random.Generator,
                  settings: RenderSettings = RenderSettings()) -> _Scene:
    """What `render_recording` draws from: the plan (`scene.plan`), the effects' schedule
    (`scene.rig_effects`) and each frame (`scene.render(i, t)` of `scene.frames`)."""
    profile = _profile(settings)
    plan = plan_recording(rig, task_key, sequence, rng=rng, hard=settings.profile == "hard")
    return _Scene(rig, plan, settings, profile, rng)


def frame_times(plan: Plan, settings: RenderSettings, rng: np.random.Generator,
                *, drop_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices kept in the stream and their times (dropped frames are skipped)."""
    n = int(math.ceil(plan.duration * settings.fps))
    keep = rng.random(n) >= drop_rate
    keep[0] = True
    index = np.nonzero(keep)[0]
    return index, index / settings.fps


def _profile(settings: RenderSettings) -> Profile:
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


# ------------------------------------------------------------------ encoding

def _encode(scene: _Scene, path: Path, settings: RenderSettings,
            progress: Callable[[int, int], None] | None) -> None:
    rate = Fraction(settings.fps).limit_denominator(1001)
    gop = int(math.ceil(settings.fps))
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=rate)
        stream.width, stream.height = settings.width, settings.height
        stream.pix_fmt = "yuv420p"
        stream.codec_context.time_base = 1 / rate
        stream.options = {"preset": "ultrafast", "crf": "23", "bf": "0", "g": str(gop),
                          "x264-params": "scenecut=0:bframes=0"}
        index, times = scene.frames
        next_key = 0.0
        # one worker renders frame i+1 while x264 encodes frame i (both release the GIL);
        # frames are still rendered strictly in order, so the output stays deterministic
        with ThreadPoolExecutor(max_workers=1) as pool:
            pending = pool.submit(scene.render_yuv, 0, float(times[0]))
            for done, (k, t) in enumerate(zip(index, times, strict=True)):
                yuv = pending.result()
                if done + 1 < len(index):
                    pending = pool.submit(scene.render_yuv, done + 1, float(times[done + 1]))
                next_key = _encode_one(container, stream, yuv, int(k), float(t), next_key)
                if progress is not None:
                    progress(done + 1, len(index))
        container.mux(stream.encode(None))


def _encode_one(container: av.container.OutputContainer, stream: av.video.stream.VideoStream,
                yuv: np.ndarray, k: int, t: float, next_key: float) -> float:
    """Encode one I420 frame at PTS k (1/fps units); returns the next keyframe time."""
    frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
    frame.pts = k  # dropped frames leave PTS gaps
    if t >= next_key - 1e-9:  # a keyframe every second of stream time
        frame.pict_type = PictureType.I
        next_key = math.floor(t) + 1.0
    container.mux(stream.encode(frame))
    return next_key


# ------------------------------------------------------------------ the scene

@dataclass(frozen=True)
class Canvas:
    """The top-down drawing surface: `px_per_cm` pixels per cm, origin at CANVAS_CM."""

    px_per_cm: float
    width: int
    height: int

    @classmethod
    def for_output(cls, height: int) -> Canvas:
        # about the camera's own resolution on the table, so the warp neither blurs nor aliases
        s = float(np.clip(round(height / 80.0 * 1.15), 4, 24))
        x0, y0, x1, y1 = CANVAS_CM
        return cls(s, int((x1 - x0) * s), int((y1 - y0) * s))

    def px(self, xy: Sequence[float] | np.ndarray) -> np.ndarray:
        return (np.asarray(xy, dtype=float) - np.array(CANVAS_CM[:2])) * self.px_per_cm

    def to_world(self) -> np.ndarray:
        s = self.px_per_cm
        return np.array([[1 / s, 0, CANVAS_CM[0]], [0, 1 / s, CANVAS_CM[1]], [0, 0, 1]])


@dataclass(frozen=True)
class Sprite:
    """An object drawn top-down, its tag centre at the sprite centre."""

    bgr: np.ndarray
    mask: np.ndarray  # bool
    shade: np.ndarray  # float32 multiplier for its drop shadow (1 = no shadow)


class _Scene:
    """Everything needed to draw frame after frame of one plan."""

    def __init__(self, rig: Rig, plan: Plan, settings: RenderSettings, profile: Profile,
                 rng: np.random.Generator) -> None:
        self.rig, self.plan, self.settings, self.profile = rig, plan, settings, profile
        self.canvas = Canvas.for_output(settings.height)
        camera = settings.camera
        self.world_to_image = (camera_homography(rig, settings, rng) if camera is None
                               else aimed_homography(rig, camera, rng))
        self.warp = self.world_to_image @ self.canvas.to_world()
        # through a lens, each output pixel reads the canvas where its ideal-image point comes from
        self._lens_source = (None if camera is None
                             else source_map(camera, settings.width, settings.height))
        self.lens_maps = (None if camera is None else
                          remap_through(self._lens_source, np.linalg.inv(self.warp)))
        self.light = _light_map(self.canvas, self.warp, settings, rng)
        self.background = _background(rig, self.canvas, rng)
        self.sprites = {tag: _object_sprite(plan.task.name_of(tag), tag, is_tool(plan.task, tag),
                                            rig, self.canvas.px_per_cm, rng)
                        for tag in plan.task.tag_ids}
        self.stray = {e.tag: _tag_patch(e.tag, rig.object_tag_size_cm, rig.quiet_zone_cm,
                                        self.canvas.px_per_cm)
                      for e in plan.events if e.kind == "stray_tag"}
        self.noise = [_noise(settings, profile.noise_sigma, rng) for _ in range(6)]
        self.frames = frame_times(plan, settings, rng, drop_rate=profile.drop_rate)
        self.gain = _gain_curve(self.frames[1], profile, rng)
        self.noise_pick = rng.integers(0, len(self.noise), size=len(self.frames[1]))
        self._poses = {tag: plan.pose(tag, self.frames[1]) for tag in plan.paths}
        self._static_key: tuple | None = None
        self._static: np.ndarray | None = None
        self.effects = effects_of(settings)
        self.exposure = BLUR_EXPOSURE if "blur" in self.effects else profile.exposure
        self.rig_effects = RigEffects()
        self.knocked: tuple[np.ndarray, tuple | None] | None = None
        if self.effects:
            # drawn last, from a stream of their own: without effects nothing above changes
            fx = np.random.default_rng(int(rng.integers(0, 2 ** 63)))
            self.rig_effects = schedule(rig, plan, self.effects, fx, width=settings.width,
                                        knock_fits=self._knock_fits)
        if self.rig_effects.knock is not None:
            warp = self.knock_matrix() @ self.warp
            # through a lens the remap maps are the pose's: rebuilt for the knocked one
            self.knocked = (warp, None if camera is None else remap_through(
                self._lens_source, np.linalg.inv(warp)))
        self._shadow_masks = [self._shadow_mask(shadow.x0, shadow.x1)
                              for shadow in self.rig_effects.shadows]

    def render_yuv(self, i: int, t: float) -> np.ndarray:
        return cv2.cvtColor(self.render(i, t), cv2.COLOR_BGR2YUV_I420)

    def render(self, i: int, t: float) -> np.ndarray:
        """The i-th kept frame (time t) as a BGR camera image."""
        holding = self.plan.holding(t)
        static = self._static_layer(t, holding)
        img = static.copy()
        if holding is not None:
            self._draw_object(img, holding, i)
        for event in self.plan.events:
            if event.t0 <= t <= event.t1:
                self._draw_event(img, event)
        hand_xy = self._poses[HAND][0][i]
        # a hand on a tool grips the handle: short fingers, so the tool's tag stays visible
        fingers = 3.0 if holding is not None and is_tool(self.plan.task, holding) else 7.5
        self._draw_hand(img, hand_xy, SHOULDER_CM, self.profile.hand_scale, fingers)
        self._blur_motion(img, static, i, hand_xy)
        for shadow, mask in zip(self.rig_effects.shadows, self._shadow_masks, strict=True):
            strength = shadow.strength(t)
            if strength > 0:
                _darken(img, mask, shadow.depth * strength)
        warp, maps = self.warp, self.lens_maps
        if self.knocked is not None and t >= self.rig_effects.knock.t:  # type: ignore[union-attr]
            warp, maps = self.knocked
        if maps is None:
            warped = cv2.warpPerspective(img, warp, (self.settings.width, self.settings.height),
                                         flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        else:
            warped = cv2.remap(img, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        noise = self.noise[self.noise_pick[i]]
        # gain (flicker, exposure) and zero-mean noise (stored +128) in one saturating pass
        return cv2.addWeighted(warped, float(self.gain[i]), noise, 1.0, -128.0)

    def _static_layer(self, t: float, holding: int | None) -> np.ndarray:
        released = sum(1 for h in self.plan.holds if h.t1 < t)
        idle = self.rig_effects.idle_hand_at(t)
        key = (holding, released, idle)
        if key != self._static_key or self._static is None:
            layer = self.background.copy()
            for tag in self.plan.task.tag_ids:
                if tag != holding:
                    xy, yaw = self.plan.pose(tag, np.array([t]))
                    self._paste(layer, tag, xy[0], float(yaw[0]))
            if idle is not None:
                # flat on the table and still: part of the still layer, under what is carried
                self._draw_hand(layer, np.asarray(self.rig_effects.idle_hands[idle].xy),
                                OTHER_SHOULDER_CM, 1.1)
            self._static, self._static_key = layer, key
        return self._static

    def _draw_object(self, img: np.ndarray, tag: int, i: int) -> None:
        xy, yaw = self._poses[tag]
        self._paste(img, tag, xy[i], float(yaw[i]), lift=0.0 if is_tool(self.plan.task, tag)
                    else 1.0)

    def _paste(self, img: np.ndarray, tag: int, xy: np.ndarray, yaw: float,
               lift: float = 0.0) -> None:
        sprite = _rotated(self.sprites[tag], round(yaw))
        center = self.canvas.px(xy)
        gain = self._light_at(center)
        # lifted objects cast their shadow further away
        offset = self.canvas.px_per_cm * np.array([0.5, 0.7]) * (1.0 + 2.0 * lift)
        _shade(img, sprite.shade, center + offset)
        _blit(img, sprite.bgr, sprite.mask, center, gain)

    def _light_at(self, center: np.ndarray) -> float:
        x = int(np.clip(center[0], 0, self.canvas.width - 1))
        y = int(np.clip(center[1], 0, self.canvas.height - 1))
        return float(self.light[y, x])

    def _draw_hand(self, img: np.ndarray, hand_xy: np.ndarray, shoulder: Sequence[float],
                   scale: float, fingers_cm: float = 7.5) -> None:
        s = self.canvas.px_per_cm
        if hand_xy[1] > CANVAS_CM[3] + 12:
            return  # resting off the table, out of view
        gain = self._light_at(self.canvas.px(hand_xy))
        hand = self.canvas.px(hand_xy)
        shoulder_px = self.canvas.px(shoulder)
        along = hand - shoulder_px
        along /= max(np.linalg.norm(along), 1e-6)
        across = np.array([-along[1], along[0]])
        skin = tuple(min(255, int(c * gain)) for c in SKIN_BGR)
        dark = tuple(int(c * gain * 0.8) for c in SKIN_BGR)
        sleeve = tuple(int(c * gain) for c in SLEEVE_BGR)
        _shade_ellipse(img, hand + s * np.array([1.2, 1.6]), s * 5.5 * scale, 0.72)
        elbow = hand - along * s * 20
        cv2.line(img, _pt(shoulder_px), _pt(elbow), sleeve, int(s * 10 * scale), cv2.LINE_AA)
        cv2.line(img, _pt(elbow), _pt(hand), dark, int(s * 7.5 * scale), cv2.LINE_AA)
        cv2.line(img, _pt(elbow), _pt(hand), skin, int(s * 5.5 * scale), cv2.LINE_AA)
        angle = math.degrees(math.atan2(along[1], along[0]))
        palm = 6.0 if fingers_cm > 5 else 5.0
        axes = (int(s * palm * scale), int(s * 5.0 * scale))
        cv2.ellipse(img, _pt(hand), axes, angle, 0, 360, skin, -1, cv2.LINE_AA)
        for j in range(4):  # fingers, fanned ahead of the palm
            side = across * s * (j - 1.5) * scale
            base = hand + along * s * 2.0 * scale + side * 1.5
            tip = base + along * s * fingers_cm * scale + side * 0.5
            cv2.line(img, _pt(base), _pt(tip), dark, int(s * 1.9 * scale), cv2.LINE_AA)
        thumb = hand + across * s * 6.0 * scale + along * s * 2.0 * scale
        cv2.line(img, _pt(hand), _pt(thumb), dark, int(s * 2.2 * scale), cv2.LINE_AA)

    def knock_matrix(self) -> np.ndarray:
        """The knock in the camera's ideal image (identity without one)."""
        knock = self.rig_effects.knock
        return np.eye(3) if knock is None else knock.matrix(self.settings.width, self.settings.height)

    def image_points(self, table_xy: np.ndarray, knock: Knock | None = None) -> np.ndarray:
        """Where table points (cm, (n, 2)) are in the frame (px, through the lens): before the
        knock, or after `knock`."""
        settings = self.settings
        h = self.world_to_image
        if knock is not None:
            h = knock.matrix(settings.width, settings.height) @ h
        ideal = _apply(h, np.asarray(table_xy, dtype=float).reshape(-1, 2))
        camera = settings.camera
        if camera is None:
            return ideal
        normalized = (ideal - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
        return distort_normalized(normalized, camera.distortion) * [camera.fx, camera.fy] + [
            camera.cx, camera.cy]

    def corner_outlines(self, knock: Knock | None = None) -> np.ndarray:
        """(corners, 4, 2) frame px of the corner tags' quiet-zone outlines (`image_points`)."""
        rig = self.rig
        half = rig.corner_tag_size_cm / 2 + rig.quiet_zone_cm
        square = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
        table = np.concatenate([np.asarray(c.center) + square for c in rig.corners])
        return self.image_points(table, knock).reshape(len(rig.corners), 4, 2)

    def _knock_fits(self, knock: Knock) -> bool:
        xy = self.corner_outlines(knock)
        margin = 2.0
        return bool((xy[..., 0] >= margin).all() and (xy[..., 0] <= self.settings.width - margin).all()
                    and (xy[..., 1] >= margin).all()
                    and (xy[..., 1] <= self.settings.height - margin).all())

    def _shadow_mask(self, x0: float, x1: float) -> tuple[slice, np.ndarray]:
        """Canvas columns a shadow band reaches and its soft-edged weight there (0..1)."""
        s, canvas = self.canvas.px_per_cm, self.canvas
        soft = 4.0 * s  # a person's shadow under room light: edges some cm wide
        a, b = int(canvas.px((x0, 0.0))[0]), int(canvas.px((x1, 0.0))[0])
        lo, hi = max(a - int(3 * soft), 0), min(b + int(3 * soft), canvas.width)
        xs = np.arange(lo, hi, dtype=np.float32)
        ramp = np.clip(np.minimum(xs - a, b - xs) / soft + 0.5, 0.0, 1.0)
        weight = np.repeat(ramp[None, :], canvas.height, axis=0)
        return slice(lo, hi), np.ascontiguousarray(weight)

    def _draw_event(self, img: np.ndarray, event: Event) -> None:
        if event.kind == "other_hand":
            self._draw_hand(img, np.asarray(event.xy), OTHER_SHOULDER_CM, 1.1)
            return
        patch = _rotated(self.stray[event.tag], round(event.yaw))
        _blit(img, patch.bgr, patch.mask, self.canvas.px(event.xy), 1.0)

    def _blur_motion(self, img: np.ndarray, static: np.ndarray, i: int,
                     hand_xy: np.ndarray) -> None:
        """Smear what moves (hand, carried object) along its motion; the table stays sharp."""
        xy = self._poses[HAND][0]
        j0, j1 = max(i - 1, 0), min(i + 1, len(xy) - 1)
        times = self.frames[1]
        if j1 == j0:
            return
        velocity = (xy[j1] - xy[j0]) / (times[j1] - times[j0])  # cm/s
        length = np.linalg.norm(velocity) * self.exposure / self.settings.fps
        length_px = int(round(length * self.canvas.px_per_cm))
        if length_px < 2:
            return
        s = self.canvas.px_per_cm
        center = self.canvas.px(hand_xy)
        half = int(s * 13) + length_px
        x0, y0 = (int(v) for v in np.maximum(center - half, 0))
        x1 = min(int(center[0] + half), img.shape[1])
        y1 = min(int(center[1] + half), img.shape[0])
        if x1 <= x0 or y1 <= y0:
            return
        angle = round(math.degrees(math.atan2(velocity[1], velocity[0])) / 5) * 5
        roi = img[y0:y1, x0:x1]
        kernel = _line_kernel(min(length_px, 61), angle)
        moved = np.any(roi != static[y0:y1, x0:x1], axis=2).astype(np.float32)
        weight = cv2.filter2D(moved, -1, kernel)[..., None]
        smeared = cv2.filter2D(roi, -1, kernel)
        # where the smear reaches, blend the blurred object over the sharp table
        mixed = static[y0:y1, x0:x1] * (1.0 - weight) + smeared * weight
        roi[:] = mixed.astype(np.uint8)


# ------------------------------------------------------------------ camera and light

def camera_homography(rig: Rig, settings: RenderSettings, rng: np.random.Generator) -> np.ndarray:
    """Table cm -> image px of a camera up to ~12 deg off overhead, framing the table."""
    rotation = camera_rotation(rng)
    width, height = rig.table_size_cm
    centre = np.array([width / 2, height / 2, -160.0])  # 1.6 m above the table, z into it
    t = -rotation @ centre
    h = np.column_stack([rotation[:, 0], rotation[:, 1], t])
    corners = np.array([[-3, -3], [width + 3, -3], [width + 3, height + 3], [-3, height + 3]])
    projected = _apply(h, corners)
    lo, hi = projected.min(axis=0), projected.max(axis=0)
    scale = min(0.95 * settings.width / (hi - lo)[0], 0.95 * settings.height / (hi - lo)[1])
    mid = (lo + hi) / 2
    fit = np.array([[scale, 0, settings.width / 2 - scale * mid[0]],
                    [0, scale, settings.height / 2 - scale * mid[1]], [0, 0, 1]])
    out = fit @ h
    return out / out[2, 2]


def _apply(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.column_stack([xy, np.ones(len(xy))]) @ h.T
    return p[:, :2] / p[:, 2:3]


def _light_map(canvas: Canvas, warp: np.ndarray, settings: RenderSettings,
               rng: np.random.Generator) -> np.ndarray:
    """Illumination gain per canvas pixel: an off-centre lamp times the lens vignette."""
    ys, xs = np.mgrid[0:canvas.height:4, 0:canvas.width:4].astype(np.float32)
    lamp = canvas.px(rng.uniform([30, 10], [90, 70]))
    r = np.hypot(xs - lamp[0], ys - lamp[1]) / (canvas.px_per_cm * 140)
    light = 1.1 - 0.35 * r * r
    image = _apply(warp, np.column_stack([xs.ravel(), ys.ravel()])).reshape(*xs.shape, 2)
    rv = np.hypot(image[..., 0] / settings.width - 0.5, image[..., 1] / settings.height - 0.5)
    light *= 1.0 - 0.45 * rv * rv
    return cv2.resize(light.astype(np.float32), (canvas.width, canvas.height),
                      interpolation=cv2.INTER_LINEAR)


def _gain_curve(times: np.ndarray, profile: Profile, rng: np.random.Generator) -> np.ndarray:
    """Per-frame exposure gain: slow flicker, plus sudden exposure jumps (hard profile)."""
    p1, p2 = rng.uniform(0, 2 * math.pi, size=2)
    gain = (1.0 + 0.03 * np.sin(2 * math.pi * 0.23 * times + p1)
            + 0.012 * np.sin(2 * math.pi * 1.3 * times + p2))
    if profile.exposure_jumps and len(times):
        t = rng.uniform(2.0, 8.0)
        while t < times[-1]:
            span = (times >= t) & (times < t + rng.uniform(0.4, 2.5))
            gain[span] *= rng.choice([rng.uniform(0.7, 0.85), rng.uniform(1.15, 1.3)])
            t += rng.uniform(5.0, 12.0)
    return gain


def _noise(settings: RenderSettings, sigma: float, rng: np.random.Generator) -> np.ndarray:
    shape = (settings.height, settings.width, 3)
    noise = rng.normal(128.0, sigma, size=shape).astype(np.float32)
    return np.clip(noise, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ background

def _background(rig: Rig, canvas: Canvas, rng: np.random.Generator) -> np.ndarray:
    """Floor, wooden table with grain, the storage mat and the four corner tags, unlit."""
    s = canvas.px_per_cm
    floor = _smooth_noise(canvas, rng, 6.0, 18.0) + np.array([72.0, 76.0, 80.0])
    img = floor.astype(np.float32)
    width, height = rig.table_size_cm
    tx0, ty0 = (int(v) for v in canvas.px((0, 0)))
    tx1, ty1 = (int(v) for v in canvas.px((width, height)))
    ys = np.arange(ty1 - ty0, dtype=np.float32)[:, None] / s
    xs = np.arange(tx1 - tx0, dtype=np.float32)[None, :] / s
    wobble = _smooth_noise(canvas, rng, 3.0, 1.0)[ty0:ty1, tx0:tx1, 0]
    grain = 0.5 + 0.5 * np.sin(2 * math.pi * (ys * 0.6 + 0.3 * np.sin(xs * 0.04) + 0.4 * wobble))
    wood = np.array([118.0, 158.0, 196.0]) * (0.93 + 0.07 * grain[..., None])
    img[ty0:ty1, tx0:tx1] = wood + _smooth_noise(canvas, rng, 4.0, 8.0)[ty0:ty1, tx0:tx1]
    zone = rig.storage
    mx0, my0 = (int(v) for v in canvas.px((zone.x0 + 1.5, zone.y0 + 1.5)))
    mx1, my1 = (int(v) for v in canvas.px((zone.x1 - 1.0, zone.y1 - 1.5)))
    img[my0:my1, mx0:mx1] = 0.35 * img[my0:my1, mx0:mx1] + np.array([62.0, 70.0, 66.0])
    bx = int(canvas.px((rig.workbench.x0, 0))[0])
    img[ty0:ty1, bx - int(s * 0.6):bx + int(s * 0.6)] = (60, 170, 205)  # tape on the zone line
    out = np.clip(img, 0, 255).astype(np.uint8)
    cv2.rectangle(out, (tx0, ty0), (tx1, ty1), (70, 95, 120), max(1, int(s * 0.6)))
    for corner in rig.corners:
        patch = _tag_patch(corner.id, rig.corner_tag_size_cm, rig.quiet_zone_cm, s)
        _blit(out, patch.bgr, patch.mask, canvas.px(corner.center), 1.0)
    return out


def _smooth_noise(canvas: Canvas, rng: np.random.Generator, cell_cm: float,
                  amplitude: float) -> np.ndarray:
    """Low-frequency 3-channel-equal noise, by upsampling a coarse random grid."""
    gw = max(2, int(canvas.width / (canvas.px_per_cm * cell_cm)))
    gh = max(2, int(canvas.height / (canvas.px_per_cm * cell_cm)))
    coarse = rng.normal(0.0, amplitude, size=(gh, gw)).astype(np.float32)
    fine = cv2.resize(coarse, (canvas.width, canvas.height), interpolation=cv2.INTER_CUBIC)
    return np.repeat(fine[..., None], 3, axis=2)


# ------------------------------------------------------------------ sprites

@cache
def _marker(tag: int) -> np.ndarray:
    """The tag36h11 bitmap (8 x 8 cells including the black border), 0/255."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return cv2.aruco.generateImageMarker(dictionary, tag, 8)


def _tag_image(tag: int, side_px: int) -> np.ndarray:
    # nearest keeps cell edges crisp; the later warp anti-aliases them like a lens would
    big = cv2.resize(_marker(tag), (side_px, side_px), interpolation=cv2.INTER_NEAREST)
    return np.where(big > 127, PAPER, INK).astype(np.uint8)


def _tag_patch(tag: int, size_cm: float, quiet_cm: float, s: float) -> Sprite:
    """A printed tag: black square of `size_cm` on a white quiet zone."""
    tag_px = int(round(size_cm * s))
    side = int(round((size_cm + 2 * quiet_cm) * s))
    bgr = np.full((side, side, 3), PAPER, np.uint8)
    o = (side - tag_px) // 2
    bgr[o:o + tag_px, o:o + tag_px] = _tag_image(tag, tag_px)[..., None]
    mask = np.ones((side, side), bool)
    return Sprite(bgr, mask, np.ones((side, side), np.float32))


def _object_sprite(name: str, tag: int, tool: bool, rig: Rig, s: float,
                   rng: np.random.Generator) -> Sprite:
    """A top-down drawing of an object, shaped after its name, with its tag on top."""
    side = int(s * 34)  # room for the longest body under any rotation
    bgr = np.zeros((side, side, 3), np.uint8)
    mask = np.zeros((side, side), np.uint8)
    c = np.array([side / 2, side / 2])
    shapes = _body_shapes(name.casefold(), tool, rng)
    for kind, colour, geometry in shapes:
        _draw_shape(bgr, mask, kind, colour, geometry, c, s)
    patch = _tag_patch(tag, rig.object_tag_size_cm, rig.quiet_zone_cm, s)
    _blit(bgr, patch.bgr, patch.mask, c, 1.0)
    _blit(mask[..., None], np.full(patch.bgr.shape[:2] + (1,), 255, np.uint8), patch.mask, c, 1.0)
    keep = mask > 0
    blurred = cv2.GaussianBlur(keep.astype(np.float32), (0, 0), s * 0.8)
    return _crop(Sprite(bgr, keep, (1.0 - 0.45 * blurred).astype(np.float32)), s)


def _crop(sprite: Sprite, s: float) -> Sprite:
    """Trim a sprite to the centred square that holds it under any rotation (less to copy)."""
    side = sprite.mask.shape[0]
    ys, xs = np.nonzero(sprite.mask)
    radius = np.hypot(xs - side / 2, ys - side / 2).max() + 3 * s  # + room for the shadow
    half = int(min(side / 2, math.ceil(radius)))
    cut = slice(side // 2 - half, side // 2 + half)
    return Sprite(sprite.bgr[cut, cut].copy(), sprite.mask[cut, cut].copy(),
                  sprite.shade[cut, cut].copy())


def _body_shapes(name: str, tool: bool, rng: np.random.Generator) -> list[tuple]:
    """(kind, BGR colour, geometry in cm around the tag centre) for a named object."""
    jitter = rng.uniform(0.9, 1.1)
    if tool:
        handle = (40, 40, 190) if "screw" in name else (40, 180, 215)
        return [("rect", (88, 90, 96), (-3.8, -3.8, 3.8, 3.8)),
                ("rect", (70, 72, 78), (-0.8, 3.6, 0.8, 5.5)),
                ("rect", handle, (-1.5, 5.3, 1.5, 14.0))]
    if "box" in name:
        w, h = (11.0, 8.0) if "large" in name else (8.0, 6.0)
        return [("rect", (72, 128, 172), (-w, -h, w, h)),
                ("rect", (150, 190, 215), (-w, -0.8, w, 0.8))]
    if "fuselage" in name:
        return [("rect", (205, 205, 210), (-17.0, -4.5, 17.0, 4.5)),
                ("circle", (170, 175, 185), (-17.0, 0.0, 4.5))]
    if "propeller base" in name:
        return [("circle", (82, 82, 88), (0.0, 0.0, 6.5))]
    if "wing" in name:
        w = 5.5 if "main" in name else 4.5
        return [("poly", (200, 175, 130), ((-w, -3.6), (w, -4.2), (w, 4.2), (-w, 3.6)))]
    if "propeller" in name:
        return [("ellipse", (40, 120, 230), (0.0, 0.0, 7.5, 1.8)),
                ("circle", (50, 50, 55), (0.0, 0.0, 3.6))]
    if "wire" in name:
        colour = (50, 50, 200) if "long" in name else (200, 90, 40)
        return [("rect", (60, 60, 64), (-3.6, -3.6, 3.6, 3.6)),
                ("wire", colour, (3.6, 4.2 * jitter))]
    return [("rect", (165, 165, 170), (-3.6, -3.6, 3.6, 3.6)),
            ("circle", (120, 120, 125), (3.6, 0.0, 1.4))]


def _draw_shape(bgr: np.ndarray, mask: np.ndarray, kind: str, colour: tuple, geometry: tuple,
                c: np.ndarray, s: float) -> None:
    def p(x: float, y: float) -> tuple[int, int]:
        return int(round(c[0] + x * s)), int(round(c[1] + y * s))

    for target, value in ((bgr, colour), (mask, 255)):
        if kind == "rect":
            x0, y0, x1, y1 = geometry
            cv2.rectangle(target, p(x0, y0), p(x1, y1), value, -1, cv2.LINE_AA)
        elif kind == "circle":
            x, y, r = geometry
            cv2.circle(target, p(x, y), int(r * s), value, -1, cv2.LINE_AA)
        elif kind == "ellipse":
            x, y, a, b = geometry
            cv2.ellipse(target, p(x, y), (int(a * s), int(b * s)), 0, 0, 360, value, -1,
                        cv2.LINE_AA)
        elif kind == "poly":
            cv2.fillPoly(target, [np.array([p(*q) for q in geometry], np.int32)], value,
                         cv2.LINE_AA)
        elif kind == "wire":
            x, length = geometry
            pts = np.array([p(x + k * length / 6, 1.5 * math.sin(k)) for k in range(7)], np.int32)
            cv2.polylines(target, [pts], False, value, max(1, int(s * 0.5)), cv2.LINE_AA)


@cache
def _line_kernel(length: int, angle_deg: int) -> np.ndarray:
    kernel = np.zeros((length, length), np.float32)
    c = (length - 1) / 2
    dx, dy = math.cos(math.radians(angle_deg)) * c, math.sin(math.radians(angle_deg)) * c
    cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))),
             (int(round(c + dx)), int(round(c + dy))), 1.0, 1, cv2.LINE_AA)
    return kernel / kernel.sum()


_ROTATED: dict[tuple[int, int], Sprite] = {}


def _rotated(sprite: Sprite, yaw_deg: int) -> Sprite:
    """The sprite turned by `yaw_deg` (clockwise on screen, y down), cached per degree."""
    key = (id(sprite), yaw_deg)
    if key not in _ROTATED or _ROTATED[key][0] is not sprite:
        h, w = sprite.mask.shape
        m = cv2.getRotationMatrix2D((w / 2, h / 2), -yaw_deg, 1.0)
        bgr = cv2.warpAffine(sprite.bgr, m, (w, h), flags=cv2.INTER_LINEAR)
        mask = cv2.warpAffine(sprite.mask.astype(np.uint8) * 255, m, (w, h)) > 127
        shade = cv2.warpAffine(sprite.shade, m, (w, h), borderValue=1.0)
        if len(_ROTATED) > 4096:
            _ROTATED.clear()
        _ROTATED[key] = (sprite, Sprite(bgr, mask, shade))  # type: ignore[assignment]
    return _ROTATED[key][1]  # type: ignore[index]


def _window(img: np.ndarray, shape: tuple[int, int], center: np.ndarray
            ) -> tuple[slice, slice, slice, slice] | None:
    """Overlapping slices of an image and a `shape` patch centred at `center`."""
    h, w = shape
    x0, y0 = int(round(center[0] - w / 2)), int(round(center[1] - h / 2))
    ix0, iy0 = max(x0, 0), max(y0, 0)
    ix1, iy1 = min(x0 + w, img.shape[1]), min(y0 + h, img.shape[0])
    if ix1 <= ix0 or iy1 <= iy0:
        return None
    return (slice(iy0, iy1), slice(ix0, ix1), slice(iy0 - y0, iy1 - y0), slice(ix0 - x0, ix1 - x0))


def _blit(img: np.ndarray, bgr: np.ndarray, mask: np.ndarray, center: np.ndarray,
          gain: float) -> None:
    win = _window(img, mask.shape, center)
    if win is None:
        return
    iy, ix, py, px = win
    src = bgr[py, px] if gain == 1.0 else cv2.convertScaleAbs(bgr[py, px], alpha=gain)
    np.copyto(img[iy, ix], src, where=mask[py, px][..., None])


def _shade(img: np.ndarray, shade: np.ndarray, center: np.ndarray) -> None:
    win = _window(img, shade.shape, center)
    if win is None:
        return
    iy, ix, py, px = win
    roi = img[iy, ix]
    roi[:] = cv2.multiply(roi, cv2.merge([shade[py, px]] * 3), dtype=cv2.CV_8U)


def _shade_ellipse(img: np.ndarray, center: np.ndarray, radius: float, factor: float) -> None:
    """A soft dark blob (a hand's shadow) without touching the rest of the frame."""
    r = int(radius * 1.4)
    x0, y0 = int(center[0]) - r, int(center[1]) - r
    ix0, iy0 = max(x0, 0), max(y0, 0)
    ix1, iy1 = min(x0 + 2 * r, img.shape[1]), min(y0 + 2 * r, img.shape[0])
    if ix1 <= ix0 or iy1 <= iy0:
        return
    blob = _soft_disc(r, int(radius))
    roi = img[iy0:iy1, ix0:ix1]
    weight = blob[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0]
    roi[:] = (roi * (1.0 - (1.0 - factor) * weight)[..., None]).astype(np.uint8)


@cache
def _soft_disc(r: int, radius: int) -> np.ndarray:
    disc = np.zeros((2 * r, 2 * r), np.float32)
    cv2.circle(disc, (r, r), radius, 1.0, -1)
    return cv2.GaussianBlur(disc, (0, 0), max(1.0, radius * 0.25))


def _darken(img: np.ndarray, band: tuple[slice, np.ndarray], depth: float) -> None:
    """Multiply the band's columns by 1 - depth * weight (a soft-edged shadow)."""
    cols, weight = band
    roi = img[:, cols]
    factor = 1.0 - depth * weight
    roi[:] = cv2.multiply(roi, cv2.merge([factor] * 3), dtype=cv2.CV_8U)


def _pt(xy: np.ndarray) -> tuple[int, int]:
    return int(round(xy[0])), int(round(xy[1]))
