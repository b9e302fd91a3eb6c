"""Per-frame AprilTag search: periodic full-frame passes, ROI mosaics in between.

Between full-frame passes only the neighbourhood of each tracked tag is searched:
the crops are packed into one small mosaic image and the detector runs once on it
(one call instead of one per tag). Crop and tile origins are aligned to
`ALIGN` px (times the resolution scale, `resolution_scale`), so the detector's
decimation and threshold-block grids fall on the same image pixels as in a full-frame
pass and a resting tag decodes to the same corners.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import pupil_apriltags

from pipeline.io.c_warnings import c_warnings_dropped

ALIGN = 8           # px; a multiple of the decimation (2) times the threshold block (4)
SCALE_LINES = 1080  # the detector's settings are for frames of up to this many lines (or columns)
TILE_GAP = 16       # px of flat grey between mosaic tiles
LOST_WIDEN_PX = 6.0  # px per frame a lost tag's crop grows (for a while)
EDGE_PX = 3.0       # a detection touching its tile edge may be a cut-off tag: dropped
# One row of floats per detection, columns by name: cx, cy, x0, y0, .. x3, y3, decision margin.
CX, CY, MARGIN = 0, 1, 10
CENTER = slice(0, 2)
CORNERS = slice(2, 10)
CORNERS_X, CORNERS_Y = slice(2, 10, 2), slice(3, 10, 2)
ALL_X, ALL_Y = slice(0, 10, 2), slice(1, 10, 2)    # centre and corners: shifted together
FLOAT_COLS = 11


@dataclass
class Track:
    center: np.ndarray
    side: float           # mean edge length, px
    velocity: np.ndarray  # px per frame
    last_frame: int
    lost: bool = False
    row: tuple[int, int, np.ndarray] | None = None   # (id, hamming, values) of the detection
    box: tuple[int, int, int, int] | None = None     # where `patch` was cut
    patch: np.ndarray | None = None                  # block means of the crop at detection
    alt: np.ndarray | None = None   # where it was before a jump: searched too, a jump may be a glitch
    alt_until: int = -1


@dataclass
class SearchStats:
    frames: int = 0
    full_passes: int = 0
    roi_passes: int = 0
    tiles: int = 0
    reused: int = 0


@dataclass
class FrameDetections:
    ids: np.ndarray       # (N,) int64
    hamming: np.ndarray   # (N,) int64
    values: np.ndarray    # (N, FLOAT_COLS) float64


def _free_detector(self: pupil_apriltags.Detector) -> None:
    """Free the C detector first, then its tag families.

    pupil-apriltags 1.0.4's own `Detector.__del__` frees the families first (pupil-labs/apriltags#65,
    unmerged). `apriltag_detector_destroy` then calls `quick_decode_uninit` on each freed family: it
    reads `family->impl` and stores NULL there. `impl` is the last word of the 72-byte family struct,
    the word where glibc keeps the freed chunk's size (`prev_size` of the next chunk) once the chunk
    is consolidated into a bin; zeroed, the next malloc that sorts that bin aborts ("malloc():
    mismatching next->prev_size (unsorted)"), or, consolidated before the read, `impl` is that size
    and the free of it segfaults.
    """
    pointer = getattr(self, "tag_detector_ptr", None)
    if pointer is None:
        return
    self.tag_detector_ptr = None
    self.libc.apriltag_detector_destroy.restype = None
    self.libc.apriltag_detector_destroy(pointer)
    for family, handle in getattr(self, "tag_families", {}).items():
        destroy = getattr(self.libc, f"{family}_destroy")
        destroy.restype = None
        destroy(handle)


# For every Detector in the process, also one made with pupil_apriltags.Detector(...) directly:
# tests/test_render.py did, and its destruction at the end of the test session corrupted the heap.
pupil_apriltags.Detector.__del__ = _free_detector  # type: ignore[method-assign]


class SafeDetector(pupil_apriltags.Detector):
    """The Detector the pipeline makes; freed by `_free_detector` (as every Detector is, once this
    module is imported). Its C library's "WRN: Matrix is singular." (a candidate quad whose
    homography has no solution: no tag) stays off the terminal (pipeline/io/c_warnings.py)."""

    __del__ = _free_detector

    def detect(self, img: np.ndarray, *args: Any, **kwargs: Any) -> list[pupil_apriltags.Detection]:
        with c_warnings_dropped():
            return super().detect(img, *args, **kwargs)


def make_detector(decimate: float, sigma: float, refine: bool, *, sharpening: float,
                  threads: int) -> pupil_apriltags.Detector:
    return SafeDetector("tag36h11", nthreads=threads, quad_decimate=decimate, quad_sigma=sigma,
                        refine_edges=int(refine), decode_sharpening=sharpening)


def resolution_scale(shape: tuple[int, int]) -> int:
    """How many times larger than 1080p the frame (H, W) is, rounded down, at least 1.

    Tags are that many times more pixels across: the quad search can decimate that many times
    more and still decode them (issue 19: a 4K frame searched like a 1080p one)."""
    return max(1, min(shape) // SCALE_LINES)


def _as_rows(detections: Iterable, offset: tuple[float, float] = (0.0, 0.0)) -> FrameDetections:
    dets = list(detections)
    ids = np.array([d.tag_id for d in dets], dtype=np.int64)
    hamming = np.array([d.hamming for d in dets], dtype=np.int64)
    values = np.empty((len(dets), FLOAT_COLS))
    for i, d in enumerate(dets):
        values[i, CENTER] = d.center
        values[i, CORNERS] = np.asarray(d.corners, dtype=float).ravel()
        values[i, MARGIN] = d.decision_margin
    values[:, ALL_X] += offset[0]
    values[:, ALL_Y] += offset[1]
    return FrameDetections(ids, hamming, values)


def pack_tiles(sizes: list[tuple[int, int]], width: int,
               align: int = ALIGN) -> tuple[list[tuple[int, int]], int, int]:
    """Shelf packing of (w, h) tiles into rows of `width`; (origins, mosaic w, mosaic h).

    Origins are multiples of `align`. Deterministic: tiles keep their order.
    """
    width = max([width, *(w + TILE_GAP for w, _ in sizes)])
    origins = []
    x = y = TILE_GAP
    row = 0
    for w, h in sizes:
        if x + w + TILE_GAP > width:
            x, y, row = TILE_GAP, _align_up(y + row + TILE_GAP, align), 0
        origins.append((x, y))
        x = _align_up(x + w + TILE_GAP, align)
        row = max(row, h)
    return origins, _align_up(width, align), _align_up(y + row + TILE_GAP, align)


def _align_up(v: float, align: int = ALIGN) -> int:
    return int(-(-int(np.ceil(v)) // align) * align)


def _align_down(v: float, align: int = ALIGN) -> int:
    return int(v) // align * align


@dataclass
class TagSearch:
    """Stateful search over consecutive frames of one chunk."""

    full: pupil_apriltags.Detector
    roi: pupil_apriltags.Detector
    wanted: frozenset[int]
    full_every: int = 15
    roi_scale: float = 1.6
    roi_margin_px: float = 16.0
    max_motion_px: float = 120.0
    mosaic_width: int = 1024
    min_full_gap: int = 5
    lost_full_every: int = 10     # while a tag is missing, full passes come this often
    reuse_max_diff: float = 6.0   # grey levels; <= 0 disables reusing unchanged crops
    reuse_max_hamming: int = 1    # only a plausible detection is worth repeating
    reuse_min_margin: float = 0.0
    align: int = ALIGN            # px grid of crops and tiles: ALIGN x the detectors' resolution scale
    tracks: dict[int, Track] = field(default_factory=dict)
    stats: SearchStats = field(default_factory=SearchStats)
    _since_full: int = 10**9
    _need_full: bool = True

    def detect(self, gray: np.ndarray, frame: int) -> FrameDetections:
        """Detections of one frame (image px); updates the tracks."""
        self.stats.frames += 1
        full = (self._since_full >= self.full_every or not self.tracks
                or (self._need_full and self._since_full >= self.min_full_gap)
                or (self._since_full >= self.lost_full_every and self._missing()))
        if full:
            found = _as_rows(self.full.detect(gray))
            self.stats.full_passes += 1
            self._since_full, self._need_full = 0, False
        else:
            found = self._roi_pass(gray, frame)
            self.stats.roi_passes += 1
        self._since_full += 1
        self._update(found, frame, full, gray)
        return found

    def _missing(self) -> bool:
        """A wanted tag is lost, or not seen yet: a chunk starts without tracks, and a tag
        hidden at its start must be looked for as often as one that went missing in it."""
        return len(self.tracks) < len(self.wanted) or any(t.lost for t in self.tracks.values())

    def _roi_pass(self, gray: np.ndarray, frame: int) -> FrameDetections:
        height, width = gray.shape
        boxes = []
        reused = []
        for track in self.tracks.values():
            if self._unchanged(gray, track):
                reused.append(track.row)
                continue
            gap = frame - track.last_frame
            # a recently lost tag was moving (or hidden): follow its velocity, widen the search
            recent = gap <= 2 * self.min_full_gap
            motion = track.velocity * gap if recent else np.zeros(2)
            if np.hypot(*motion) > self.max_motion_px:
                motion = motion * (self.max_motion_px / np.hypot(*motion))
            center = track.center + motion
            widen = min(LOST_WIDEN_PX * (gap - 1), self.max_motion_px) if track.lost and recent else 0.0
            half = (0.5 * self.roi_scale * track.side + self.roi_margin_px + 0.5 * np.hypot(*motion)
                    + widen)
            x0, y0 = (_align_down(max(center[0] - half, 0), self.align),
                      _align_down(max(center[1] - half, 0), self.align))
            x1, y1 = min(int(center[0] + half) + 1, width), min(int(center[1] + half) + 1, height)
            if x1 - x0 > 8 and y1 - y0 > 8:
                boxes.append((x0, y0, x1, y1))
            if track.alt is not None and frame <= track.alt_until:
                boxes.append(_box(track.alt, 0.5 * self.roi_scale * track.side + self.roi_margin_px,
                                  width, height, self.align))
        self.stats.reused += len(reused)
        if not boxes:
            return _from_rows(reused)
        origins, mw, mh = pack_tiles([(x1 - x0, y1 - y0) for x0, y0, x1, y1 in boxes],
                                     self.mosaic_width, self.align)
        mosaic = np.full((mh, mw), 128, dtype=np.uint8)
        for (x0, y0, x1, y1), (ox, oy) in zip(boxes, origins, strict=True):
            mosaic[oy:oy + y1 - y0, ox:ox + x1 - x0] = gray[y0:y1, x0:x1]
        self.stats.tiles += len(boxes)
        raw = _as_rows(self.roi.detect(mosaic))
        found = _unmosaic(raw, boxes, origins)
        if not reused:
            return found
        extra = _from_rows(reused)
        return FrameDetections(np.concatenate([extra.ids, found.ids]),
                               np.concatenate([extra.hamming, found.hamming]),
                               np.concatenate([extra.values, found.values]))

    def _unchanged(self, gray: np.ndarray, track: Track) -> bool:
        """A resting tag whose crop looks as it did when it was detected: same detection."""
        if (self.reuse_max_diff <= 0 or track.lost or track.patch is None or track.box is None
                or np.hypot(*track.velocity) > 0.25):
            return False
        now = _block_means(gray, track.box)
        if now.shape != track.patch.shape:
            return False
        # exposure flicker scales the whole crop; compare after matching the gains
        gain = cv2.sumElems(now)[0] / max(cv2.sumElems(track.patch)[0], 1e-6)
        low, high, _, _ = cv2.minMaxLoc(cv2.addWeighted(now, 1.0, track.patch, -gain, 0.0))
        return max(-low, high) <= self.reuse_max_diff

    def _update(self, found: FrameDetections, frame: int, full: bool,
                gray: np.ndarray | None = None) -> None:
        gray_shape = gray.shape if gray is not None else (0, 0)
        seen = set()
        for k in np.argsort(-found.values[:, MARGIN], kind="stable"):
            tag = int(found.ids[k])
            if tag not in self.wanted or tag in seen:
                continue
            seen.add(tag)
            old = self.tracks.get(tag)
            values = found.values[k]
            if (old is not None and old.row is not None and old.patch is not None
                    and np.array_equal(old.row[2], values)):
                # a reused detection: keep the reference crop, so slow drift adds up and shows
                old.last_frame, old.lost = frame, False
                continue
            center = values[CENTER].copy()
            corners = values[CORNERS].reshape(4, 2)
            side = float(np.mean(np.hypot(*(corners - np.roll(corners, 1, axis=0)).T)))
            velocity = np.zeros(2)
            if old is not None and 0 < frame - old.last_frame <= 2 * self.min_full_gap:
                velocity = (center - old.center) / (frame - old.last_frame)
            row = (tag, int(found.hamming[k]), values.copy())
            box = _patch_box(center, side, gray_shape)
            plausible = row[1] <= self.reuse_max_hamming and values[MARGIN] >= self.reuse_min_margin
            patch = _block_means(gray, box) if gray is not None and plausible else None
            track = Track(center, side, velocity, frame, False, row, box, patch)
            if old is not None and np.hypot(*(center - old.center)) > 3 * side:
                track.alt, track.alt_until = old.center, frame + 2 * self.min_full_gap
            elif old is not None and frame <= old.alt_until:
                track.alt, track.alt_until = old.alt, old.alt_until
            self.tracks[tag] = track
        for tag, track in self.tracks.items():
            if tag in seen:
                continue
            if not track.lost:
                track.lost = True
                self._need_full = True  # a tag went missing: look everywhere soon
            # a lost tag keeps its crop at its last position (a hand lifted off it shows it
            # again there); one that reappears elsewhere is found by the next full pass


def _box(center: np.ndarray, half: float, width: int, height: int,
         align: int = ALIGN) -> tuple[int, int, int, int]:
    x0, y0 = _align_down(max(center[0] - half, 0), align), _align_down(max(center[1] - half, 0), align)
    return x0, y0, min(int(center[0] + half) + 1, width), min(int(center[1] + half) + 1, height)


BLOCK = 8  # px; block means average the sensor noise away but keep sub-pixel edge shifts


def _patch_box(center: np.ndarray, side: float, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """The tag and its quiet zone, aligned to BLOCK, clipped to the image."""
    half = 0.75 * side
    x0, y0 = (max(int(v - half) // BLOCK * BLOCK, 0) for v in center)
    x1 = min(x0 + _align_up(2 * half), shape[1] // BLOCK * BLOCK)
    y1 = min(y0 + _align_up(2 * half), shape[0] // BLOCK * BLOCK)
    return x0, y0, x1, y1


def _block_means(gray: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """BLOCK x BLOCK means of the box (float32); the box is a multiple of BLOCK."""
    x0, y0, x1, y1 = box
    crop = gray[y0:y1, x0:x1]
    size = (crop.shape[1] // BLOCK, crop.shape[0] // BLOCK)
    if size[0] == 0 or size[1] == 0:
        return np.zeros((0, 0), np.float32)
    return cv2.resize(crop.astype(np.float32), size, interpolation=cv2.INTER_AREA)


def _from_rows(rows: list[tuple[int, int, np.ndarray] | None]) -> FrameDetections:
    kept = [r for r in rows if r is not None]
    if not kept:
        return _as_rows([])
    return FrameDetections(np.array([r[0] for r in kept], dtype=np.int64),
                           np.array([r[1] for r in kept], dtype=np.int64),
                           np.stack([r[2] for r in kept]))


def _unmosaic(raw: FrameDetections, boxes: list[tuple[int, int, int, int]],
              origins: list[tuple[int, int]]) -> FrameDetections:
    """Mosaic detections back to image px; drops ones cut by a tile edge or duplicated."""
    if not len(raw.ids):
        return raw
    keep_rows = []
    values = raw.values.copy()
    for k in range(len(raw.ids)):
        cx, cy = values[k, CENTER]
        for (x0, y0, x1, y1), (ox, oy) in zip(boxes, origins, strict=True):
            w, h = x1 - x0, y1 - y0
            if ox <= cx < ox + w and oy <= cy < oy + h:
                xs, ys = values[k, CORNERS_X] - ox, values[k, CORNERS_Y] - oy
                inside = (xs.min() >= EDGE_PX and ys.min() >= EDGE_PX
                          and xs.max() <= w - 1 - EDGE_PX and ys.max() <= h - 1 - EDGE_PX)
                # the crop touching the image border is a real border, not a cut
                if inside or _at_image_edge(xs, ys, w, h, x0, y0):
                    values[k, ALL_X] += x0 - ox
                    values[k, ALL_Y] += y0 - oy
                    keep_rows.append(k)
                break
    rows = np.array(keep_rows, dtype=np.int64)
    out = FrameDetections(raw.ids[rows], raw.hamming[rows], values[rows])
    return _dedupe(out)


def _at_image_edge(xs: np.ndarray, ys: np.ndarray, w: int, h: int, x0: int, y0: int) -> bool:
    return bool((x0 == 0 and xs.min() < EDGE_PX) or (y0 == 0 and ys.min() < EDGE_PX))


def _dedupe(found: FrameDetections) -> FrameDetections:
    """Overlapping crops see a tag twice: keep one per (id, position)."""
    keep: list[int] = []
    for k in range(len(found.ids)):
        duplicate = any(found.ids[j] == found.ids[k]
                        and np.hypot(*(found.values[j, CENTER] - found.values[k, CENTER])) < 2.0
                        for j in keep)
        if not duplicate:
            keep.append(k)
    rows = np.array(keep, dtype=np.int64)
    return FrameDetections(found.ids[rows], found.hamming[rows], found.values[rows])
