"""A camera with a lens: barrel distortion of a wide webcam, and a ChArUco board recording.

Distorting a rendered frame needs, for every output (distorted) pixel, the point of the ideal
pinhole image it shows: `cv2.undistortPoints` of the output pixel grid with P = K gives it
(`source_map`). The renderer composes that map with its own image -> canvas homography, so a
frame is still warped once (`cv2.remap` instead of `cv2.warpPerspective`).
"""

from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from pipeline.detect import CRITERIA, Board, distortion_vector
from pipeline.io.atomic import atomic_path
from pipeline.io.encoder_threads import SLICE_THREADS
from pipeline.model.rig import Rig
from pipeline.model.session import Intrinsics

LENSES = ("wide",)


def draw_lens(rng: np.random.Generator, kind: str = "wide") -> tuple[float, float]:
    """(k1, k2) of a lens: a wide webcam's barrel distortion, k1 in [-0.3, -0.15], k2 small."""
    if kind not in LENSES:
        raise ValueError(f"unknown lens '{kind}' (lenses: {list(LENSES)})")
    return float(rng.uniform(-0.3, -0.15)), float(rng.uniform(0.0, 0.04))


def distort_normalized(xy: np.ndarray, distortion: tuple[float, ...]) -> np.ndarray:
    """Plumb-bob distortion of normalized image points (N, 2) (OpenCV's model, 5 coefficients)."""
    k1, k2, p1, p2, k3 = (tuple(distortion) + (0.0,) * 5)[:5]
    x, y = np.asarray(xy, dtype=float).reshape(-1, 2).T
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
    return np.column_stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y])


def lens_intrinsics(rig: Rig, width: int, height: int, k1: float, k2: float,
                    *, height_cm: float = 160.0, fill: float = 0.86) -> Intrinsics:
    """The camera of a session with this lens: principal point at the image centre, the focal
    length that frames the table (seen straight down from `height_cm`, distorted) to `fill`
    of the frame, which leaves room for the recordings' tilts of up to 12 degrees."""
    w, h = rig.table_size_cm
    corners = np.array([[-3, -3], [w + 3, -3], [w + 3, h + 3], [-3, h + 3]]) - [w / 2, h / 2]
    reach = np.abs(distort_normalized(corners / height_cm, (k1, k2))).max(axis=0)
    f = fill * min(width / 2 / reach[0], height / 2 / reach[1])
    return Intrinsics(fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2,
                      distortion=(k1, k2, 0.0, 0.0, 0.0))


def matrix(camera: Intrinsics) -> np.ndarray:
    return np.array([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]])


def camera_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation of a camera up to ~12 deg off overhead: a tilt of 3-12 deg in a random
    direction and a roll of up to 4 deg (three draws from `rng`, in that order)."""
    tilt = math.radians(rng.uniform(3.0, 12.0))
    azimuth = rng.uniform(0.0, 2 * math.pi)
    roll = math.radians(rng.uniform(-4.0, 4.0))
    ax, ay = tilt * math.cos(azimuth), tilt * math.sin(azimuth)
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0],
                   [0, 0, 1]])
    return rz @ rx @ ry


def aimed_homography(rig: Rig, camera: Intrinsics, rng: np.random.Generator,
                     *, height_cm: float = 160.0) -> np.ndarray:
    """Table cm -> ideal (undistorted) image px of a camera up to ~12 deg off overhead, its
    optical axis on the table's centre (draws what `render.camera_homography` draws)."""
    rotation = camera_rotation(rng)
    w, h = rig.table_size_cm
    # camera coordinates of a table point p: R p + t, with the table centre at depth height_cm
    t = np.array([0.0, 0.0, height_cm]) - rotation @ np.array([w / 2, h / 2, 0.0])
    out = matrix(camera) @ np.column_stack([rotation[:, 0], rotation[:, 1], t])
    return out / out[2, 2]


def source_map(camera: Intrinsics, width: int, height: int) -> np.ndarray:
    """(height, width, 2) float64: the ideal-image pixel each output pixel of the lens shows."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    grid = np.column_stack([xs.ravel(), ys.ravel()]).reshape(-1, 1, 2)
    k = matrix(camera)
    ideal = cv2.undistortPoints(grid, k, distortion_vector(camera.distortion), P=k, criteria=CRITERIA)
    return ideal.reshape(height, width, 2)


def remap_through(source: np.ndarray, homography: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (fixed point) that read, for each output pixel, `homography` applied to
    its ideal-image point: the output of a lens looking at what `homography` maps from."""
    h, w = source.shape[:2]
    pts = source.reshape(-1, 2)
    p = np.column_stack([pts, np.ones(len(pts))]) @ np.asarray(homography, dtype=float).T
    xy = (p[:, :2] / p[:, 2:3]).astype(np.float32).reshape(h, w, 2)
    return cv2.convertMaps(xy, None, cv2.CV_16SC2)


# ------------------------------------------------------------------ a ChArUco board recording

def render_board_video(out_video: str | Path, *, camera: Intrinsics, width: int, height: int,
                       rng: np.random.Generator, board: Board | None = None, views: int = 15,
                       fps: float = 5.0) -> None:
    """A recording of `board` held at `views` poses (tilted up to ~40 deg, spread over the
    frame) by the camera `camera` (its distortion included), one pose per frame, H.264;
    `board` defaults to `Board()`, what `pipeline calibrate` looks for by default."""
    board = board or Board()
    ppm = 3.0  # board image px per mm: finer than the camera sees it, then smoothed
    art = board.opencv().generateImage((int(board.squares_x * board.square_mm * ppm),
                                        int(board.squares_y * board.square_mm * ppm)))
    margin = int(board.square_mm * ppm / 2)  # the white paper around the printed squares
    art = cv2.copyMakeBorder(art, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    art = cv2.GaussianBlur(art, (0, 0), 1.2)
    centre_px = np.array([art.shape[1] / 2, art.shape[0] / 2])
    to_mm = np.array([[1 / ppm, 0, -centre_px[0] / ppm], [0, 1 / ppm, -centre_px[1] / ppm],
                      [0, 0, 1]])
    k = matrix(camera)
    source = source_map(camera, width, height)
    board_h = board.squares_y * board.square_mm
    rate = Fraction(fps).limit_denominator(1001)
    with (atomic_path(out_video, suffix=Path(out_video).suffix or ".mp4") as tmp,
          av.open(str(tmp), "w", format="mp4") as container):
        stream = container.add_stream("libx264", rate=rate)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.thread_type, stream.thread_count = SLICE_THREADS  # io/encoder_threads.py
        stream.options = {"preset": "ultrafast", "crf": "14", "g": "1"}
        for i in range(views):
            sign = 1 if i % 2 else -1
            rvec = np.radians([sign * rng.uniform(10, 40), -sign * rng.uniform(0, 35),
                               rng.uniform(-20, 20)])
            rotation, _ = cv2.Rodrigues(rvec)
            # the board's centre on a ray through a point spread over the frame
            target = rng.uniform([0.3 * width, 0.3 * height], [0.7 * width, 0.7 * height])
            depth = camera.fy * board_h / (rng.uniform(0.75, 0.95) * height)
            ray = np.linalg.solve(k, [*target, 1.0])
            t = ray / ray[2] * depth
            ideal = k @ np.column_stack([rotation[:, 0], rotation[:, 1], t]) @ to_mm
            maps = remap_through(source, np.linalg.inv(ideal))
            gray = cv2.remap(art, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=90)
            noise = rng.normal(0.0, 2.0, gray.shape)
            gray = np.clip(gray + noise, 0, 255).astype(np.uint8)
            bgr = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
            frame = av.VideoFrame.from_ndarray(bgr, format="bgr24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
