"""Image -> table-plane homography from the four fixed corner tags, per camera segment.

The corner tags are observed in many frames, each observation a noisy (or, when a
hand hides a tag, missing) image position of a known table point. Per segment we
take each corner's median image position (robust to stray detections), fit the
homography to the medians and count the observations within `inlier_px` of them.
A camera bump shows as every visible corner tag jumping by the same kind of
distance and staying there; the frames from that point get their own segment.

A camera whose intrinsics are known (the session manifest's `[camera]`) has its points
undistorted first (`undistort`, OpenCV's `undistortPoints` with P = K: still pixels, of the
ideal pinhole image), since a lens's distortion is what a homography cannot model.
`corner_tag_error_cm` measures how well a fit holds over the corner tags' own corners.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.model.session import Intrinsics

Matrix = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
# undistortPoints runs a fixed 5 iterations by default, visibly short of convergence towards the
# corners of a wide lens (k1 ~ -0.3): iterate until the points move less than 1e-6 px
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6)


@dataclass(frozen=True)
class HomographyParams:
    inlier_px: float = 4.0        # observation within this of its corner's median: an inlier
    bump_px: float = 6.0          # a corner tag this far from its reference has moved
    bump_min_frames: int = 10     # ... in this many consecutive observed frames: a bump
    bump_min_tags: int = 2        # ... and at least this many corner tags moved together
    reference_frames: int = 15    # a segment's reference position: median of its first N sightings


@dataclass(frozen=True)
class HomographySegment:
    """Frames [start_frame, end_frame) share `matrix` (image px -> table cm)."""

    start_frame: int
    end_frame: int
    matrix: Matrix
    inliers: int
    observations: int
    reprojection_error_px: float   # RMS image distance of inlier observations to the fit
    bumped: bool                   # True when this segment starts at a detected camera bump
    corners_seen: tuple[int, ...]
    fallback: str | None = None    # how the matrix was obtained when < 4 corners were seen

    @property
    def array(self) -> np.ndarray:
        return np.asarray(self.matrix, dtype=float)

    def as_dict(self) -> dict[str, object]:
        return {"start_frame": self.start_frame, "end_frame": self.end_frame,
                "matrix": [list(r) for r in self.matrix], "inliers": self.inliers,
                "observations": self.observations,
                "reprojection_error_px": round(self.reprojection_error_px, 4),
                "bumped": self.bumped, "corners_seen": list(self.corners_seen),
                "fallback": self.fallback}


class NotEnoughCorners(ValueError):
    """Fewer than four distinct corner tags were seen; no homography can be fitted."""


# --------------------------------------------------------------------------- small numpy helpers


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (N, 2) points through a 3x3 homography."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    p = np.column_stack([pts, np.ones(len(pts))]) @ np.asarray(h, dtype=float).T
    return p[:, :2] / p[:, 2:3]


def fit_homography(image_pts: np.ndarray, table_pts: np.ndarray, ransac_px: float = 4.0,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC homography image -> table over arbitrary correspondences; (H, inlier mask).

    `ransac_px` is measured in image pixels (the fit runs table -> image, then is inverted),
    since that is where the detection noise lives.
    """
    image_pts = np.asarray(image_pts, dtype=np.float64).reshape(-1, 2)
    table_pts = np.asarray(table_pts, dtype=np.float64).reshape(-1, 2)
    if len(image_pts) < 4:
        raise NotEnoughCorners(f"need at least 4 correspondences, got {len(image_pts)}")
    cv2.setRNGSeed(seed)  # RANSAC sampling, for deterministic output
    table_to_image, mask = cv2.findHomography(table_pts, image_pts, cv2.RANSAC, ransac_px,
                                              maxIters=4000, confidence=0.999)
    if table_to_image is None:
        raise NotEnoughCorners("degenerate correspondences (collinear points?)")
    inliers = mask.ravel().astype(bool)
    h = np.linalg.inv(table_to_image)
    return h / h[2, 2], inliers


def reprojection_errors(h: np.ndarray, image_pts: np.ndarray, table_pts: np.ndarray) -> np.ndarray:
    """Image-pixel distance between each observation and its table point mapped back."""
    back = apply_homography(np.linalg.inv(h), table_pts)
    return np.hypot(*(back - np.asarray(image_pts, dtype=float).reshape(-1, 2)).T)


def distortion_vector(coefficients: tuple[float, ...]) -> np.ndarray:
    """The coefficients as OpenCV takes them (4, 5, 8, 12 or 14): the ones a manifest leaves
    out, e.g. `[k1, k2]`, are zero."""
    size = next(n for n in (4, 5, 8, 12, 14) if n >= len(coefficients))
    return np.array([*coefficients, *[0.0] * (size - len(coefficients))], dtype=np.float64)


def undistort(points: np.ndarray, camera: Intrinsics | None) -> np.ndarray:
    """Image points (..., 2) as the ideal pinhole camera `camera` would see them (pixels);
    unchanged without intrinsics."""
    pts = np.asarray(points, dtype=np.float64)
    if camera is None or not len(pts):
        return pts
    k = np.array([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]])
    flat = np.ascontiguousarray(pts.reshape(-1, 1, 2))
    out = cv2.undistortPoints(flat, k, distortion_vector(camera.distortion), P=k, criteria=CRITERIA)
    return out.reshape(pts.shape)


def corner_tag_errors_cm(segments: list[HomographySegment], frames: np.ndarray, ids: np.ndarray,
                         points_px: np.ndarray, centres: Mapping[int, tuple[float, float]],
                         size_cm: float) -> np.ndarray:
    """Table distances (cm) of corner-tag points to where the rig puts them, through their
    frame's segment homography: each sighting's centre and four corners (`points_px` (N, 5, 2),
    centre first), a corner against the nearest corner of its tag's square of `size_cm`."""
    if not len(frames):
        return np.zeros(0)
    pts = np.asarray(points_px, dtype=float).reshape(len(frames), 5, 2)
    table = to_table(segments, np.repeat(frames, 5), pts.reshape(-1, 2)).reshape(-1, 5, 2)
    centre = np.array([centres[int(t)] for t in ids], dtype=float)
    half = size_cm / 2
    square = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    d_centre = np.hypot(*(table[:, 0] - centre).T)
    # (N, 4 detected, 4 expected): the nearest expected corner of each detected one
    d_corner = np.linalg.norm(table[:, 1:, None, :] - (centre[:, None, None, :] + square[None, None]),
                              axis=-1).min(axis=2)
    return np.concatenate([d_centre, d_corner.ravel()])


def _as_matrix(h: np.ndarray) -> Matrix:
    h = h / h[2, 2]
    return tuple(tuple(float(v) for v in row) for row in h)  # type: ignore[return-value]


# --------------------------------------------------------------------------- bump detection


def find_bumps(frames: np.ndarray, ids: np.ndarray, xy: np.ndarray,
               *, params: HomographyParams = HomographyParams()) -> list[int]:
    """First frames of camera segments after the first (frame indices where a bump starts).

    `frames`, `ids`, `xy`: corner-tag observations (any order). A frame is a bump
    candidate when at least `bump_min_tags` visible corners sit more than `bump_px` from
    their segment reference and none sits near it; `bump_min_frames` consecutive
    candidates make a bump, which starts at the first of them. Single-frame glitches and
    a hand hiding some corners never qualify.
    """
    order = np.lexsort((ids, frames))
    frames, ids, xy = frames[order], ids[order], np.asarray(xy, dtype=float)[order]
    unique, starts = np.unique(frames, return_index=True)
    bounds = np.append(starts, len(frames))
    bumps: list[int] = []
    i = 0
    while i < len(unique):
        i = _scan_segment(unique, bounds, ids, xy, i, params)
        if i < len(unique):
            bumps.append(int(unique[i]))
    return bumps


def _scan_segment(unique: np.ndarray, bounds: np.ndarray, ids: np.ndarray, xy: np.ndarray,
                  first: int, params: HomographyParams) -> int:
    """Index (into `unique`) of the first frame of the next segment, or len(unique)."""
    sightings: dict[int, list[np.ndarray]] = {}
    reference: dict[int, np.ndarray] = {}
    run_start, run = -1, 0
    for k in range(first, len(unique)):
        moved = still = 0
        for j in range(bounds[k], bounds[k + 1]):
            tag = int(ids[j])
            ref = reference.get(tag)
            if ref is None:
                continue
            if np.hypot(*(xy[j] - ref)) > params.bump_px:
                moved += 1
            else:
                still += 1
        if moved >= params.bump_min_tags and still == 0:
            run_start, run = (k, 1) if run == 0 else (run_start, run + 1)
            if run >= params.bump_min_frames:
                return run_start
            continue
        run = 0
        # references come from the segment's first sightings (median: a glitch cannot set them)
        for j in range(bounds[k], bounds[k + 1]):
            tag = int(ids[j])
            seen = sightings.setdefault(tag, [])
            if len(seen) < params.reference_frames:
                seen.append(xy[j])
                reference[tag] = np.median(np.asarray(seen), axis=0)
    return len(unique)


# --------------------------------------------------------------------------- segments


def estimate_segments(frames: np.ndarray, ids: np.ndarray, xy: np.ndarray,
                      *, corners: Mapping[int, tuple[float, float]], n_frames: int,
                      params: HomographyParams = HomographyParams()
                      ) -> tuple[list[HomographySegment], np.ndarray]:
    """Homography segments covering frames [0, n_frames) and an inlier flag per observation.

    Observations are corner-tag detections (frame, tag id, image xy); `corners` maps
    each corner tag id to its table-plane centre. A segment (the frames between camera
    bumps) that sees four distinct corner tags gets its own fit. The first such segment
    anchors the others: one with fewer corners takes its neighbour's homography, toward the
    anchor, moved by the similarity transform of the corners both see (a later segment its
    previous one's; one before the anchor, e.g. a corner under a tool at home until the
    camera was knocked, its next one's). Raises NotEnoughCorners when no segment sees four.
    """
    frames = np.asarray(frames, dtype=np.int64)
    ids = np.asarray(ids, dtype=np.int64)
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    known = np.isin(ids, list(corners))
    starts = [0, *find_bumps(frames[known], ids[known], xy[known], params=params)]
    ends = [*starts[1:], n_frames]
    inlier = np.zeros(len(frames), dtype=bool)
    spans, medians, closes = [], [], []
    for start, end in zip(starts, ends, strict=True):
        in_seg = known & (frames >= start) & (frames < end)
        found = {int(tag): np.median(xy[in_seg & (ids == tag)], axis=0) for tag in np.unique(ids[in_seg])}
        close = np.zeros(len(frames), dtype=bool)
        for tag, median in found.items():
            sel = in_seg & (ids == tag)
            close[sel] = np.hypot(*(xy[sel] - median).T) <= params.inlier_px
        inlier |= close
        spans.append((start, end, in_seg))
        medians.append(found)
        closes.append(close)
    anchor = next((k for k, found in enumerate(medians) if len(found) >= 4), None)
    if anchor is None:
        if len(medians) == 1:
            raise NotEnoughCorners(f"only corner tags {sorted(medians[0])} seen")
        raise NotEnoughCorners("no stretch between camera bumps sees four corner tags: " + "; ".join(
            f"frames {start}-{end - 1} {sorted(found)}"
            for (start, end, _), found in zip(spans, medians, strict=True)))
    homographies: dict[int, tuple[np.ndarray, str | None]] = {}
    seen: dict[int, np.ndarray] = {}  # the corners' medians over the segments done, nearest last
    for k in [*range(anchor, len(spans)), *range(anchor - 1, -1, -1)]:
        if k == anchor - 1:
            seen = dict(medians[anchor])  # backwards from the anchor
        if len(medians[k]) >= 4:
            homographies[k] = (_fit_segment(corners, medians[k], xy, ids, closes[k], spans[k][:2]), None)
        else:
            toward = k - 1 if k > anchor else k + 1
            homographies[k] = _moved(homographies[toward][0], seen, medians[k],
                                     "previous" if k > anchor else "next")
        seen = {**seen, **medians[k]}
    segments: list[HomographySegment] = []
    for k, ((start, end, in_seg), close) in enumerate(zip(spans, closes, strict=True)):
        h, fallback = homographies[k]
        errors = reprojection_errors(h, xy[close],
                                     np.array([corners[int(t)] for t in ids[close]], dtype=float))
        rms = float(np.sqrt(np.mean(errors ** 2))) if len(errors) else 0.0
        segments.append(HomographySegment(
            start_frame=int(start), end_frame=int(end), matrix=_as_matrix(h),
            inliers=int(close.sum()), observations=int(in_seg.sum()),
            reprojection_error_px=rms, bumped=k > 0, corners_seen=tuple(sorted(medians[k])),
            fallback=fallback))
    return segments, inlier


def _fit_segment(corners: Mapping[int, tuple[float, float]], medians: Mapping[int, np.ndarray],
                 xy: np.ndarray, ids: np.ndarray, close: np.ndarray, span: tuple[int, int]) -> np.ndarray:
    """A segment's image -> table homography from its corner tags' inlier sightings.

    Least squares over every inlier sighting. The table points take one value per corner tag,
    so sum_i |H(t_i) - x_i|^2 = sum_c n_c |H(t_c) - mean_c|^2 + const, and with four corners a
    homography meets every mean exactly: fitting the four inlier means is the same fit, without
    an N-point problem's time and memory (an hour of video has ~400k corner sightings).
    """
    tags = sorted(medians)
    image_pts = np.array([xy[close & (ids == t)].mean(axis=0) if (close & (ids == t)).any()
                          else medians[t] for t in tags], dtype=float)
    table_pts = np.array([corners[int(t)] for t in tags], dtype=float)
    table_to_image, _ = cv2.findHomography(table_pts, image_pts, 0)
    if table_to_image is None:
        raise NotEnoughCorners(f"frames {span[0]}-{span[1]}: degenerate corner tag positions")
    return np.linalg.inv(table_to_image)


def _moved(previous: np.ndarray, before: Mapping[int, np.ndarray],
           after: Mapping[int, np.ndarray], neighbour: str = "previous") -> tuple[np.ndarray, str]:
    """A neighbouring segment's homography (`previous`) composed with the image motion of the
    shared corner tags, from where they were there (`before`) to here (`after`)."""
    shared = sorted(set(before) & set(after))
    if not shared:
        return previous, f"{neighbour} segment (no shared corner tags)"
    src = np.array([before[t] for t in shared], dtype=np.float64)
    dst = np.array([after[t] for t in shared], dtype=np.float64)
    if len(shared) == 1:
        motion = np.eye(3)
        motion[:2, 2] = dst[0] - src[0]
        how = f"{neighbour} segment shifted by 1 corner tag"
    else:
        affine, _ = cv2.estimateAffinePartial2D(src, dst, method=cv2.LMEDS)
        motion = np.vstack([affine, [0.0, 0.0, 1.0]])
        how = f"{neighbour} segment moved by {len(shared)} corner tags (similarity)"
    h = previous @ np.linalg.inv(motion)
    return h / h[2, 2], how


def segment_index(segments: list[HomographySegment], frames: np.ndarray) -> np.ndarray:
    """Index of the segment holding each frame."""
    starts = np.array([s.start_frame for s in segments])
    return np.searchsorted(starts, np.asarray(frames), side="right") - 1


def to_table(segments: list[HomographySegment], frames: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Table-plane cm of image points, each through its frame's segment homography."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    out = np.full_like(xy, np.nan)
    which = segment_index(segments, frames)
    for k, segment in enumerate(segments):
        sel = which == k
        if sel.any():
            out[sel] = apply_homography(segment.array, xy[sel])
    return out
