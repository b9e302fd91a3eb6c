"""An image folder with a gap keeps its timing: the number in a frame's
name gives its time (frame n at (n - first) / fps), so frames after missing ones stay where
they were taken, and the gap is a warning and the `missing_frames` metadata."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from pipeline.ingest import ingest_recording
from pipeline.io.mcap_video import iter_video_messages, read_recording_metadata
from pipeline.model.errors import InputError
from tests.video_fixtures import pattern

FPS = 25
NS = 1_000_000_000


def folder_of(path: Path, numbers: list[int]) -> Path:
    path.mkdir()
    for n in numbers:
        cv2.imwrite(str(path / f"frame{n:04d}.png"), cv2.cvtColor(pattern(n, noise=8), cv2.COLOR_RGB2BGR))
    return path


def test_frames_after_a_gap_keep_their_times_and_the_gap_is_reported(tmp_path):
    numbers = [n for n in range(30) if not 10 <= n <= 12]  # frame0010-frame0012 missing
    mcap = tmp_path / "canonical.mcap"
    result = ingest_recording(folder_of(tmp_path / "frames", numbers), mcap, participant="P01",
                              task="canonical", image_fps=FPS, start_time_ns=5 * NS)
    times = [t for t, _ in iter_video_messages(mcap)]
    assert times == [5 * NS + round(n * NS / FPS) for n in numbers]  # 13 at 0.52 s, not 0.40 s
    meta = read_recording_metadata(mcap)
    assert json.loads(meta["missing_frames"]) == [[10, 12]]
    assert meta["frames"] == "27" and float(meta["duration_s"]) == pytest.approx(30 / FPS)
    assert result.warnings == ("frames: 3 frames missing (frames 10-12): later frames keep their "
                               "times (frame n at n / fps)",)


def test_numbering_may_start_anywhere_and_a_single_missing_frame_is_named(tmp_path):
    numbers = [n for n in range(101, 121) if n != 117]
    mcap = tmp_path / "canonical.mcap"
    result = ingest_recording(folder_of(tmp_path / "frames", numbers), mcap, participant="P01",
                              task="canonical", image_fps=FPS)
    assert [t for t, _ in iter_video_messages(mcap)] == [round((n - 101) * NS / FPS) for n in numbers]
    assert json.loads(read_recording_metadata(mcap)["missing_frames"]) == [[117, 117]]
    assert result.warnings == ("frames: 1 frame missing (frame 117): later frames keep their times "
                               "(frame n at (n - 101) / fps)",)


def test_a_folder_without_gaps_reports_none(tmp_path):
    mcap = tmp_path / "canonical.mcap"
    result = ingest_recording(folder_of(tmp_path / "frames", list(range(12))), mcap, participant="P01",
                              task="canonical", image_fps=FPS)
    assert "missing_frames" not in read_recording_metadata(mcap) and not result.warnings


def test_two_images_with_one_number_are_refused(tmp_path):
    folder = folder_of(tmp_path / "frames", list(range(6)))
    (folder / "frame4.jpg").write_bytes((folder / "frame0004.png").read_bytes())
    with pytest.raises(InputError) as caught:
        ingest_recording(folder, tmp_path / "canonical.mcap", participant="P01", task="canonical")
    assert str(caught.value) == (f"{folder}: frame 4: two images have this frame number "
                                 "(frame0004.png, frame4.jpg)")
    assert not (tmp_path / "canonical.mcap").exists()
