"""Camera intrinsics from a recording of a printed ChArUco board (OpenCV's calibration).

`calibrate(frames, board=...)` is pure: grey frames in, `Calibration` out. The board's
chessboard corners are found in every frame (`cv2.aruco.CharucoDetector`); frames with
enough corners are views, and `cv2.calibrateCamera` fits the pinhole matrix and the
five plumb-bob coefficients [k1, k2, p1, p2, k3] to up to `max_views` of them, spread
over the recording. `video_frames(path)` reads a video file's frames for it.
`Calibration.camera_toml()` is the `[camera]` table a session manifest takes.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import av.error
import cv2
import numpy as np

from pipeline.model.errors import InputError

DICTIONARIES = tuple(sorted(name for name in dir(cv2.aruco) if name.startswith("DICT_")))


@dataclass(frozen=True)
class Board:
    """A ChArUco board as printed; OpenCV's tutorial board by default (5 x 7 squares of
    40 mm, 20 mm markers, DICT_6X6_250). Only the ratio of the two lengths matters to the
    intrinsics; the lengths set the unit of the board's poses."""

    squares_x: int = 5
    squares_y: int = 7
    square_mm: float = 40.0
    marker_mm: float = 20.0
    dictionary: str = "DICT_6X6_250"

    def __post_init__(self) -> None:
        if self.dictionary not in DICTIONARIES:
            raise ValueError(f"unknown ArUco dictionary '{self.dictionary}'")
        if not 0 < self.marker_mm < self.square_mm:
            raise ValueError("the marker must be smaller than its square")

    def opencv(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm,
                                      self.marker_mm, dictionary)

    def describe(self) -> str:
        return (f"{self.squares_x}x{self.squares_y} squares of {self.square_mm:g} mm, "
                f"{self.marker_mm:g} mm markers, {self.dictionary}")


@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics (pixels) and plumb-bob distortion of the camera that made the frames."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float]   # k1, k2, p1, p2, k3
    reprojection_error_px: float   # RMS over the corners of the views used
    views: int                     # frames the fit used
    frames: int                    # frames read
    width: int
    height: int

    def camera_toml(self, source: str = "") -> str:
        """The `[camera]` table to paste into a session manifest, with what it came from."""
        d = ", ".join(f"{v:.6g}" for v in self.distortion)
        return (f"# pipeline calibrate{' ' + source if source else ''}: {self.width}x{self.height}, "
                f"{self.views} of {self.frames} frames, reprojection error "
                f"{self.reprojection_error_px:.3f} px\n"
                f"# intrinsics are for this resolution: recalibrate for another one\n"
                "[camera]\n"
                f"fx = {self.fx:.4f}\nfy = {self.fy:.4f}\ncx = {self.cx:.4f}\ncy = {self.cy:.4f}\n"
                f"distortion = [{d}]\n")


class NoBoard(ValueError):
    """Too few frames showed the board to calibrate from."""


def calibrate(frames: Iterable[np.ndarray], *, board: Board = Board(), max_views: int = 40,
              min_corners: int = 8, min_views: int = 4) -> Calibration:
    """Intrinsics from grey frames of a ChArUco board; NoBoard when fewer than `min_views`
    frames show at least `min_corners` of its corners."""
    charuco = board.opencv()
    detector = cv2.aruco.CharucoDetector(charuco)
    views: list[tuple[np.ndarray, np.ndarray]] = []
    size: tuple[int, int] | None = None
    count = 0
    for gray in frames:
        count += 1
        size = (gray.shape[1], gray.shape[0])
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < min_corners:
            continue
        objects, image = charuco.matchImagePoints(corners, ids)
        # all corners on one line (or nearly) constrain nothing: OpenCV rejects them
        if objects is None or len(objects) < min_corners or not _spread(objects):
            continue
        views.append((objects.astype(np.float32), image.astype(np.float32)))
    if len(views) < min_views or size is None:
        raise NoBoard(f"the ChArUco board ({board.describe()}) was found in {len(views)} of "
                      f"{count} frames, and calibration needs at least {min_views}")
    if len(views) > max_views:  # spread over the recording: neighbouring frames repeat a pose
        views = [views[int(i)] for i in np.linspace(0, len(views) - 1, max_views).round()]
    rms, k, d, _, _ = cv2.calibrateCamera([o for o, _ in views], [i for _, i in views], size,
                                          None, None)
    d = np.asarray(d, dtype=float).ravel()
    return Calibration(fx=float(k[0, 0]), fy=float(k[1, 1]), cx=float(k[0, 2]), cy=float(k[1, 2]),
                       distortion=tuple(float(v) for v in d[:5]),  # type: ignore[arg-type]
                       reprojection_error_px=float(rms), views=len(views), frames=count,
                       width=size[0], height=size[1])


def _spread(objects: np.ndarray) -> bool:
    """The board points span two dimensions (not one row or column of corners)."""
    pts = objects.reshape(-1, 3)[:, :2]
    return bool(np.linalg.matrix_rank(pts - pts.mean(axis=0), tol=1e-6) == 2)


def video_frames(path: str | Path) -> Iterator[np.ndarray]:
    """Grey frames of a video file, in order; InputError when it cannot be read."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "file not found (expected a video of a ChArUco board)")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise InputError(path, "container", "no video stream found")
            for frame in container.decode(video=0):
                yield frame.to_ndarray(format="gray")
    except (av.error.FFmpegError, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"cannot read the video ({exc})") from None
