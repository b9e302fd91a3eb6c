"""Drawing on the top-down table-plane canvas: the canvas itself, the camera that looks at
it and its light, the static background, the objects' sprites (a tag on a body shaped after
the object's name) and the pasting, shading and blurring primitives the frames use.

Images are BGR `uint8` arrays of shape (height, width, 3); masks and shades (height, width).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache

import cv2
import numpy as np

from pipeline.model.rig import Rig
from pipeline.simulate.lens import camera_rotation
from pipeline.simulate.profiles import Profile, RenderSettings

CANVAS_CM = (-18.0, -14.0, 138.0, 96.0)  # x0, y0, x1, y1 of the drawn world (table + floor)
INK, PAPER = 28, 232  # printed black and white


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



# ------------------------------------------------------------------ camera and light

def camera_homography(rig: Rig, settings: RenderSettings, rng: np.random.Generator) -> np.ndarray:
    """Table cm -> image px of a camera up to ~12 deg off overhead, framing the table."""
    rotation = camera_rotation(rng)
    width, height = rig.table_size_cm
    centre = np.array([width / 2, height / 2, -160.0])  # 1.6 m above the table, z into it
    t = -rotation @ centre
    h = np.column_stack([rotation[:, 0], rotation[:, 1], t])
    corners = np.array([[-3, -3], [width + 3, -3], [width + 3, height + 3], [-3, height + 3]])
    projected = apply_homography(h, corners)
    lo, hi = projected.min(axis=0), projected.max(axis=0)
    scale = min(0.95 * settings.width / (hi - lo)[0], 0.95 * settings.height / (hi - lo)[1])
    mid = (lo + hi) / 2
    fit = np.array([[scale, 0, settings.width / 2 - scale * mid[0]],
                    [0, scale, settings.height / 2 - scale * mid[1]], [0, 0, 1]])
    out = fit @ h
    return out / out[2, 2]


def apply_homography(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(n, 2) points through the (3, 3) homography `h` -> (n, 2)."""
    p = np.column_stack([xy, np.ones(len(xy))]) @ h.T
    return p[:, :2] / p[:, 2:3]


def light_map(canvas: Canvas, warp: np.ndarray, settings: RenderSettings,
               rng: np.random.Generator) -> np.ndarray:
    """Illumination gain per canvas pixel, (canvas.height, canvas.width) float32: an off-centre
    lamp times the lens vignette."""
    ys, xs = np.mgrid[0:canvas.height:4, 0:canvas.width:4].astype(np.float32)
    lamp = canvas.px(rng.uniform([30, 10], [90, 70]))
    r = np.hypot(xs - lamp[0], ys - lamp[1]) / (canvas.px_per_cm * 140)
    light = 1.1 - 0.35 * r * r
    image = apply_homography(warp, np.column_stack([xs.ravel(), ys.ravel()])).reshape(*xs.shape, 2)
    rv = np.hypot(image[..., 0] / settings.width - 0.5, image[..., 1] / settings.height - 0.5)
    light *= 1.0 - 0.45 * rv * rv
    return cv2.resize(light.astype(np.float32), (canvas.width, canvas.height),
                      interpolation=cv2.INTER_LINEAR)


def gain_curve(times: np.ndarray, profile: Profile, rng: np.random.Generator) -> np.ndarray:
    """Per-frame exposure gain, (n,) for the (n,) frame times: slow flicker, plus sudden exposure
    jumps (hard profile)."""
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


def noise_frame(settings: RenderSettings, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean camera noise stored around 128: (height, width, 3) uint8 of the output."""
    shape = (settings.height, settings.width, 3)
    noise = rng.normal(128.0, sigma, size=shape).astype(np.float32)
    return np.clip(noise, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ background

def draw_background(rig: Rig, canvas: Canvas, rng: np.random.Generator) -> np.ndarray:
    """Floor, wooden table with grain, the storage mat and the four corner tags, unlit:
    (canvas.height, canvas.width, 3) uint8."""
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
        patch = tag_patch(corner.id, rig.corner_tag_size_cm, rig.quiet_zone_cm, s)
        blit(out, patch.bgr, patch.mask, canvas.px(corner.center), 1.0)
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


def tag_patch(tag: int, size_cm: float, quiet_cm: float, s: float) -> Sprite:
    """A printed tag: black square of `size_cm` on a white quiet zone."""
    tag_px = int(round(size_cm * s))
    side = int(round((size_cm + 2 * quiet_cm) * s))
    bgr = np.full((side, side, 3), PAPER, np.uint8)
    o = (side - tag_px) // 2
    bgr[o:o + tag_px, o:o + tag_px] = _tag_image(tag, tag_px)[..., None]
    mask = np.ones((side, side), bool)
    return Sprite(bgr, mask, np.ones((side, side), np.float32))


def object_sprite(name: str, tag: int, tool: bool, rig: Rig, s: float,
                   rng: np.random.Generator) -> Sprite:
    """A top-down drawing of an object, shaped after its name, with its tag on top."""
    side = int(s * 34)  # room for the longest body under any rotation
    bgr = np.zeros((side, side, 3), np.uint8)
    mask = np.zeros((side, side), np.uint8)
    c = np.array([side / 2, side / 2])
    shapes = _body_shapes(name.casefold(), tool, rng)
    for kind, colour, geometry in shapes:
        _draw_shape(bgr, mask, kind, colour, geometry, c, s)
    patch = tag_patch(tag, rig.object_tag_size_cm, rig.quiet_zone_cm, s)
    blit(bgr, patch.bgr, patch.mask, c, 1.0)
    blit(mask[..., None], np.full(patch.bgr.shape[:2] + (1,), 255, np.uint8), patch.mask, c, 1.0)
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
def line_kernel(length: int, angle_deg: int) -> np.ndarray:
    kernel = np.zeros((length, length), np.float32)
    c = (length - 1) / 2
    dx, dy = math.cos(math.radians(angle_deg)) * c, math.sin(math.radians(angle_deg)) * c
    cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))),
             (int(round(c + dx)), int(round(c + dy))), 1.0, 1, cv2.LINE_AA)
    return kernel / kernel.sum()


_ROTATED: dict[tuple[int, int], Sprite] = {}


def rotated(sprite: Sprite, yaw_deg: int) -> Sprite:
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


def blit(img: np.ndarray, bgr: np.ndarray, mask: np.ndarray, center: np.ndarray,
          gain: float) -> None:
    """Paste the (h, w, 3) `bgr` patch where its (h, w) bool `mask` is set, centred at `center`
    (x, y px) of `img`, scaled by `gain`; what falls outside `img` is clipped."""
    win = _window(img, mask.shape, center)
    if win is None:
        return
    iy, ix, py, px = win
    src = bgr[py, px] if gain == 1.0 else cv2.convertScaleAbs(bgr[py, px], alpha=gain)
    np.copyto(img[iy, ix], src, where=mask[py, px][..., None])


def shade_patch(img: np.ndarray, shade: np.ndarray, center: np.ndarray) -> None:
    win = _window(img, shade.shape, center)
    if win is None:
        return
    iy, ix, py, px = win
    roi = img[iy, ix]
    roi[:] = cv2.multiply(roi, cv2.merge([shade[py, px]] * 3), dtype=cv2.CV_8U)


def shade_ellipse(img: np.ndarray, center: np.ndarray, radius: float, factor: float) -> None:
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


def darken(img: np.ndarray, band: tuple[slice, np.ndarray], depth: float) -> None:
    """Multiply the band's columns by 1 - depth * weight (a soft-edged shadow)."""
    cols, weight = band
    roi = img[:, cols]
    factor = 1.0 - depth * weight
    roi[:] = cv2.multiply(roi, cv2.merge([factor] * 3), dtype=cv2.CV_8U)


def int_point(xy: np.ndarray) -> tuple[int, int]:
    return int(round(xy[0])), int(round(xy[1]))
