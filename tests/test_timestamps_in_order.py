"""Video timestamps that go back or repeat are re-stamped in order, never
written as they are: the MCAP's log times strictly increase, detect decodes every frame in
its place, and the repair is a warning and the `restamped_frames` metadata. A run that
cannot be placed honestly is refused with its frame number."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.detect.video import DecodeDamage, decode_range
from pipeline.ingest import ingest_recording
from pipeline.io.mcap_video import iter_video_messages, read_recording_metadata
from pipeline.model.errors import InputError
from tests.video_fixtures import FRAMES, source_frames, stamps, true_ms, write_mkv


def written_times(mcap: Path) -> list[int]:
    return [t for t, _ in iter_video_messages(mcap)]


def decoded_in_place(mcap: Path) -> tuple[int, DecodeDamage]:
    """(frames decoded, damage), and each decoded picture is the source frame of its index."""
    damage = DecodeDamage()
    grays = [gray.astype(np.float32).ravel() for _, _, gray in decode_range(mcap, 0, None, damage=damage)]
    sources = np.stack([cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32).ravel()
                        for rgb in source_frames()])
    decoded = np.stack(grays)
    distance = ((decoded ** 2).sum(1)[:, None] + (sources ** 2).sum(1)[None, :]
                - 2 * decoded @ sources.T)
    assert list(distance.argmin(axis=1)) == list(range(len(grays)))  # frame i looks like frame i
    return len(grays), damage


@pytest.mark.parametrize("name,shift,runs,warning", [
    # the case: frames 40-49 1.2 s early (Matroska)
    ("back", {i: -1200 for i in range(40, 50)}, [[40, 49]],
     "frames 40-49: timestamps out of order (1.200 s early)"),
    # two frames repeat their predecessor's stamp
    ("repeat", {20: true_ms(19) - true_ms(20), 61: true_ms(60) - true_ms(61)}, [[20, 20], [61, 61]],
     "frame 20: timestamps out of order (repeated the frame before's)"),
    # one frame stamped 1 s late, the next back in place
    ("late", {30: 1000}, [[30, 30]], "frame 30: timestamps out of order (1.000 s late)"),
])
def test_timestamps_out_of_order_are_restamped_in_presentation_order(tmp_path, name, shift, runs, warning):
    source = write_mkv(tmp_path / f"{name}.mkv", stamps(shift))
    mcap = tmp_path / "canonical.mcap"
    result = ingest_recording(source, mcap, participant="P01", task="canonical")

    times = written_times(mcap)
    assert len(times) == FRAMES
    assert all(b > a for a, b in zip(times, times[1:], strict=False))
    bad = {i for first, last in runs for i in range(first, last + 1)}
    for i, t in enumerate(times):  # every other frame keeps its own stamp; repaired ones land near theirs
        assert t == true_ms(i) * 1_000_000 if i not in bad else abs(t - true_ms(i) * 1_000_000) < 2_000_000
    count, damage = decoded_in_place(mcap)
    assert count == FRAMES and damage.undecodable == [] and damage.concealed == []
    assert json.loads(read_recording_metadata(mcap)["restamped_frames"]) == runs
    assert any(warning in w and "re-stamped in order" in w for w in result.warnings), result.warnings


def test_a_forward_jump_that_cannot_be_restamped_is_refused_with_the_frame_number(tmp_path):
    """Frames 40-49 1.2 s late: 36 frames after them are behind, with no room to place them."""
    source = write_mkv(tmp_path / "ahead.mkv", stamps({i: 1200 for i in range(40, 50)}))
    mcap = tmp_path / "canonical.mcap"
    with pytest.raises(InputError) as caught:
        ingest_recording(source, mcap, participant="P01", task="canonical")
    assert caught.value.file == str(source)
    assert caught.value.where == f"frame 50 ({true_ms(50) / 1000:.3f} s)"
    assert re.match(r"timestamps go back 1\.16\d s after 2\.83\d s and leave no room to re-stamp 36 "
                    r"frames in order", caught.value.message), caught.value.message
    assert not mcap.exists() and list(tmp_path.iterdir()) == [source]


def test_in_order_timestamps_are_not_restamped(tmp_path):
    source = write_mkv(tmp_path / "fine.mkv", stamps({}))
    mcap = tmp_path / "canonical.mcap"
    result = ingest_recording(source, mcap, participant="P01", task="canonical")
    assert written_times(mcap) == [true_ms(i) * 1_000_000 for i in range(FRAMES)]
    assert "restamped_frames" not in read_recording_metadata(mcap)
    assert not result.transcoded and not result.warnings
