"""A video damaged in the middle: one line per recording without --salvage,
the readable parts with it; the other recordings go on. (Damage only decoding reveals:
tests/test_decode_damage.py.)"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.ingest.stage import ingest_recording
from pipeline.io.mcap_video import iter_video_messages, read_recording_metadata
from pipeline.model.errors import InputError
from tests.video_fixtures import annexb_source_packets, write_video

FRAMES, FPS, DAMAGE = 150, 30, 64 * 1024
NS = 1_000_000_000


@dataclass(frozen=True)
class Damaged:
    clean: Path
    broken: Path
    packets: list[tuple[int, int, bool]]  # (byte offset, size, keyframe) per packet, clean file
    hit: list[int]                        # packets overlapping the damaged bytes


@pytest.fixture(scope="module")
def damaged(tmp_path_factory) -> Damaged:
    folder = tmp_path_factory.mktemp("damaged")
    # A keyframe every second and no scene cuts, so the next keyframe after the damage is known.
    clean = write_video(folder / "clean.mp4", frames=FRAMES, fps=FPS,
                        options={"x264-params": "scenecut=0"})
    data = bytearray(clean.read_bytes())
    middle = len(data) // 2
    data[middle:middle + DAMAGE] = np.random.default_rng(3).bytes(DAMAGE)
    broken = folder / "broken.mp4"
    broken.write_bytes(bytes(data))
    with av.open(str(clean)) as container:
        packets = [(p.pos, p.size, p.is_keyframe) for p in container.demux(container.streams.video[0])
                   if p.size]
    hit = [i for i, (pos, size, _) in enumerate(packets) if pos < middle + DAMAGE and pos + size > middle]
    assert len(hit) >= 5 and hit[-1] < FRAMES - 2 * FPS  # damage in the middle, keyframes after it
    return Damaged(clean, broken, packets, hit)


def test_without_salvage_a_damaged_video_is_one_clear_error(damaged, tmp_path):
    with pytest.raises(InputError) as info:
        ingest_recording(damaged.broken, tmp_path / "out.mcap", participant="P01", task="canonical")
    error = info.value
    assert error.file == str(damaged.broken)
    first = damaged.hit[0]
    assert error.where in (f"frame {first} ({first / FPS:.3f} s)",
                           f"frame {first + 1} ({(first + 1) / FPS:.3f} s)")
    assert "corrupt" in error.message and "--salvage" in error.message and "\n" not in str(error)
    assert list(tmp_path.iterdir()) == []


def test_salvage_keeps_the_prefix_and_resumes_at_the_next_keyframe(damaged, tmp_path):
    start = 1_700_000_000_000_000_000
    result = ingest_recording(damaged.broken, tmp_path / "out.mcap", participant="P01", task="canonical",
                              salvage=True, start_time_ns=start)
    reference = annexb_source_packets(damaged.clean)
    messages = list(iter_video_messages(result.path))
    times = [(t - start) for t, _ in messages]
    kept = [round(t * FPS / NS) for t in times]
    # The first packet the damage touches may still pass the bitstream filter (its tail is
    # garbage; only decoding shows that): the readable prefix ends just before or after it.
    resume = next(i for i in range(damaged.hit[-1] + 1, FRAMES) if damaged.packets[i][2])
    prefix = kept.index(resume)
    assert prefix in (damaged.hit[0], damaged.hit[0] + 1)
    assert kept == list(range(prefix)) + list(range(resume, FRAMES))
    assert times == [reference[i][0] for i in kept]  # PTS, not renumbered
    clean_data = [reference[i][1] for i in kept]
    data = [m.data for _, m in messages]
    assert data[:damaged.hit[0]] == clean_data[:damaged.hit[0]]
    assert data[prefix:] == clean_data[prefix:]
    assert result.frames == len(messages) == FRAMES - (resume - prefix)
    [warning] = result.warnings
    assert f"({prefix / FPS:.3f}-{resume / FPS:.3f} s)" in warning, warning
    assert f"dropped {resume - prefix} frames" in warning and "resumed at the keyframe" in warning
    meta = read_recording_metadata(result.path)
    assert meta["salvaged"] == "true"
    assert meta["damaged_s"] == f"[[{prefix / FPS:.6f}, {resume / FPS:.6f}]]"
    assert meta["dropped_frames"] == str(resume - prefix)


def test_a_damaged_recording_does_not_stop_the_session(damaged, tmp_path):
    folder = tmp_path / "P01"
    folder.mkdir()
    (folder / "canonical.mp4").write_bytes(damaged.broken.read_bytes())
    (folder / "actual.mp4").write_bytes(damaged.clean.read_bytes())
    (folder / "session.toml").write_text('participant = "P01"\n[recordings.canonical]\n'
                                         'video = "canonical.mp4"\n[recordings.actual]\n'
                                         'video = "actual.mp4"\n')
    out = tmp_path / "out"
    printed, errors = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(errors):
        assert main(["ingest", str(folder), "--out", str(out)]) == 1
    lines = printed.getvalue().splitlines()
    [failed] = [line for line in lines if "canonical" in line]
    assert "ingest P01 canonical: failed" in failed and "corrupt packet" in failed
    assert any("ingest P01 actual: written" in line for line in lines)
    assert "Traceback" not in printed.getvalue() + errors.getvalue()
    assert (out / "P01" / "actual.mcap").is_file() and not (out / "P01" / "canonical.mcap").exists()

    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["ingest", str(folder), "--out", str(out), "--salvage"]) == 0
    text = printed.getvalue()
    assert "ingest P01 canonical: written" in text and "resumed at the keyframe" in text
    assert "ingest P01 actual: up to date" in text


def test_matroska_damage_is_not_silent(tmp_path):
    """Matroska's demuxer skips damaged blocks by itself, without an error: the jump in the
    timestamps is reported instead."""
    clean = write_video(tmp_path / "clean.mkv", frames=FRAMES, fps=FPS, options={"x264-params": "scenecut=0"})
    data = bytearray(clean.read_bytes())
    data[len(data) // 2:len(data) // 2 + DAMAGE] = np.random.default_rng(3).bytes(DAMAGE)
    (tmp_path / "broken.mkv").write_bytes(bytes(data))
    result = ingest_recording(tmp_path / "broken.mkv", tmp_path / "out.mcap", participant="P01",
                              task="canonical")
    times = [t for t, _ in iter_video_messages(result.path)]
    gap = int(np.argmax(np.diff(times)))
    assert result.frames < FRAMES
    assert result.warnings == (f"broken.mkv: timestamps jump from {times[gap] / NS:.3f} s to "
                               f"{times[gap + 1] / NS:.3f} s (typical frame gap {1 / FPS:.3f} s): "
                               "frames missing or damaged?",)
