"""One plan's frames: the scene that draws frame after frame of a planned recording (the
still layer, what moves, the real-rig effects, the warp through the camera and its lens)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.model.rig import Rig
from pipeline.simulate.drawing import (
    CANVAS_CM,
    Canvas,
    apply_homography,
    blit,
    camera_homography,
    darken,
    draw_background,
    gain_curve,
    int_point,
    light_map,
    line_kernel,
    noise_frame,
    object_sprite,
    rotated,
    shade_ellipse,
    shade_patch,
    tag_patch,
)
from pipeline.simulate.effects import Knock, RigEffects, schedule
from pipeline.simulate.lens import aimed_homography, distort_normalized, remap_through, source_map
from pipeline.simulate.profiles import BLUR_EXPOSURE, Profile, RenderSettings, effects_of, frame_times
from pipeline.simulate.scene import HAND, SHOULDER_CM, Event, Plan, is_tool

OTHER_SHOULDER_CM = (22.0, 132.0)
SKIN_BGR = (120, 152, 205)
SLEEVE_BGR = (110, 80, 60)


class Scene:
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
        self.light = light_map(self.canvas, self.warp, settings, rng)
        self.background = draw_background(rig, self.canvas, rng)
        self.sprites = {tag: object_sprite(plan.task.name_of(tag), tag, is_tool(plan.task, tag),
                                            rig, self.canvas.px_per_cm, rng)
                        for tag in plan.task.tag_ids}
        self.stray = {e.tag: tag_patch(e.tag, rig.object_tag_size_cm, rig.quiet_zone_cm,
                                        self.canvas.px_per_cm)
                      for e in plan.events if e.kind == "stray_tag"}
        self.noise = [noise_frame(settings, profile.noise_sigma, rng) for _ in range(6)]
        self.frames = frame_times(plan, settings, rng, drop_rate=profile.drop_rate)
        self.gain = gain_curve(self.frames[1], profile, rng)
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
        """`render` as I420: (height * 3 // 2, width) uint8, what the encoder takes."""
        return cv2.cvtColor(self.render(i, t), cv2.COLOR_BGR2YUV_I420)

    def render(self, i: int, t: float) -> np.ndarray:
        """The i-th kept frame (time t) as a BGR camera image, (height, width, 3) uint8."""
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
                darken(img, mask, shadow.depth * strength)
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
        sprite = rotated(self.sprites[tag], round(yaw))
        center = self.canvas.px(xy)
        gain = self._light_at(center)
        # lifted objects cast their shadow further away
        offset = self.canvas.px_per_cm * np.array([0.5, 0.7]) * (1.0 + 2.0 * lift)
        shade_patch(img, sprite.shade, center + offset)
        blit(img, sprite.bgr, sprite.mask, center, gain)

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
        shade_ellipse(img, hand + s * np.array([1.2, 1.6]), s * 5.5 * scale, 0.72)
        elbow = hand - along * s * 20
        cv2.line(img, int_point(shoulder_px), int_point(elbow), sleeve, int(s * 10 * scale), cv2.LINE_AA)
        cv2.line(img, int_point(elbow), int_point(hand), dark, int(s * 7.5 * scale), cv2.LINE_AA)
        cv2.line(img, int_point(elbow), int_point(hand), skin, int(s * 5.5 * scale), cv2.LINE_AA)
        angle = math.degrees(math.atan2(along[1], along[0]))
        palm = 6.0 if fingers_cm > 5 else 5.0
        axes = (int(s * palm * scale), int(s * 5.0 * scale))
        cv2.ellipse(img, int_point(hand), axes, angle, 0, 360, skin, -1, cv2.LINE_AA)
        for j in range(4):  # fingers, fanned ahead of the palm
            side = across * s * (j - 1.5) * scale
            base = hand + along * s * 2.0 * scale + side * 1.5
            tip = base + along * s * fingers_cm * scale + side * 0.5
            cv2.line(img, int_point(base), int_point(tip), dark, int(s * 1.9 * scale), cv2.LINE_AA)
        thumb = hand + across * s * 6.0 * scale + along * s * 2.0 * scale
        cv2.line(img, int_point(hand), int_point(thumb), dark, int(s * 2.2 * scale), cv2.LINE_AA)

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
        ideal = apply_homography(h, np.asarray(table_xy, dtype=float).reshape(-1, 2))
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
        patch = rotated(self.stray[event.tag], round(event.yaw))
        blit(img, patch.bgr, patch.mask, self.canvas.px(event.xy), 1.0)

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
        kernel = line_kernel(min(length_px, 61), angle)
        moved = np.any(roi != static[y0:y1, x0:x1], axis=2).astype(np.float32)
        weight = cv2.filter2D(moved, -1, kernel)[..., None]
        smeared = cv2.filter2D(roi, -1, kernel)
        # where the smear reaches, blend the blurred object over the sharp table
        mixed = static[y0:y1, x0:x1] * (1.0 - weight) + smeared * weight
        roi[:] = mixed.astype(np.uint8)
