"""`pipeline calibrate`: a camera's intrinsics from a video of a ChArUco board, written as the
`[camera]` table of a session manifest. The calibration is the detect stage's
(`pipeline.detect.calibrate`); this module checks the output and writes it.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.detect import DICTIONARIES, Board, Calibration, NoBoard, calibrate, video_frames
from pipeline.io.atomic import write_text_atomic
from pipeline.model.errors import InputError, OutputError


def calibrate_camera(video: Path, out: Path, *, force: bool = False, squares_x: int, squares_y: int,
                     square_mm: float, marker_mm: float, dictionary: str) -> Calibration:
    """Calibrate from `video` and write `out` (a regular file, replaced only with `force`,
    never the video itself); OutputError or InputError (naming the option) before any work."""
    if os.path.lexists(out) and (out.is_symlink() or not out.is_file()):
        raise OutputError(out, None, "exists and is not a regular file: choose another --out")
    if out.exists() and not force:
        raise OutputError(out, None, "exists: choose another --out, or --force to replace it")
    if out.exists() and video.exists() and out.samefile(video):
        raise OutputError(out, None, "is the input video: choose another --out")
    if dictionary not in DICTIONARIES:
        raise InputError(None, "--dictionary", f"unknown ArUco dictionary '{dictionary}' "
                         "(e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250)")
    try:
        board = Board(squares_x, squares_y, square_mm, marker_mm, dictionary)
    except ValueError as exc:
        raise InputError(None, "--marker-mm", str(exc)) from None
    try:
        result = calibrate(video_frames(video), board=board)
    except NoBoard as exc:
        raise InputError(video, None, str(exc)) from None
    write_text_atomic(out, result.camera_toml(video.name))
    return result
