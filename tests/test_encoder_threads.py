"""The pipeline's encoders write the same bytes whatever the machine: each one, run on one core
and on two (CPU affinity, as `taskset` sets it), gives the same video.

x264 counts its threads from the cores this process may use unless told, and its bytes depend
on that count (pipeline/io/encoder_threads.py): before, the same seed rendered a different
simulated video on one core than on two, and the transcode and a clip's head differed too."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.io.encoder_threads import transcode_threads
from tests.video_fixtures import write_video

ROOT = Path(__file__).resolve().parents[1]

# Each case writes its video under `out` and prints "<case> <frames> <SHA-256 of the frames>".
_CASES = """
from pipeline.model.session import Intrinsics
from pipeline.model.study import load_study
from pipeline.simulate.lens import render_board_video
from pipeline.simulate.render import RenderSettings, render_recording
render_recording(load_study(None).require_rig(), "canonical", [0], out_video=out / "canonical.mp4",
                 rng=np.random.default_rng(5), settings=RenderSettings(width=320, height=180, fps=5.0))
digest("render", frames_of(out / "canonical.mp4"))
camera = Intrinsics(fx=300.0, fy=300.0, cx=160.0, cy=90.0, distortion=(-0.2, 0.03, 0.0, 0.0, 0.0))
render_board_video(out / "board.mp4", camera=camera, width=320, height=180, rng=np.random.default_rng(3),
                   views=3)
digest("board", frames_of(out / "board.mp4"))
result = ingest_recording(with_b, out / "transcoded.mcap", participant="P01", task="canonical")
assert result.transcoded
digest("transcode", (m.data for _, m in iter_video_messages(result.path)))
result = ingest_recording(without_b, out / "clip.mcap", participant="P01", task="canonical", clip=(0.5, 2.0))
assert not result.transcoded  # remuxed, but for the head re-encoded up to the next keyframe
assert int(read_recording_metadata(result.path)["clip_head_transcoded"]) == 15
digest("clip", (m.data for _, m in iter_video_messages(result.path)))
"""
_PRELUDE = """
import hashlib, os, sys
from pathlib import Path
import av
import numpy as np
from pipeline.ingest.stage import ingest_recording
from pipeline.io.mcap_video import iter_video_messages, read_recording_metadata
os.sched_setaffinity(0, {int(c) for c in sys.argv[4].split(",")})
out, with_b, without_b = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
def frames_of(video):
    with av.open(str(video)) as container:
        return [bytes(p) for p in container.demux(container.streams.video[0]) if p.size]
def digest(case, frames):
    h = hashlib.sha256()
    count = 0
    for data in frames:
        h.update(data)
        count += 1
    print(case, count, h.hexdigest())
"""


def _encoded_on(cpus: set[int], sources: tuple[Path, Path], folder: Path) -> dict[str, str]:
    """Each case's frames and digest, encoded in a process that may run on `cpus` only."""
    folder.mkdir()
    done = subprocess.run([sys.executable, "-c", _PRELUDE + _CASES, str(folder), *map(str, sources),
                           ",".join(map(str, sorted(cpus)))], capture_output=True, text=True,
                          cwd=ROOT, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return {case: rest for case, rest in (line.split(" ", 1) for line in done.stdout.splitlines())}


def test_each_encoder_writes_the_same_bytes_on_one_core_and_on_two(tmp_path):
    """The simulator's render and its calibration board, a transcode and a clip's head."""
    cpus = os.sched_getaffinity(0)
    if len(cpus) < 2:
        pytest.skip(f"this process may run on {len(cpus)} core: one and two cannot be compared")
    # the transcode's source has B-frames; the clip's has none (remuxed) and a keyframe each
    # second only (no scene cuts in the noise), so its in-point at 0.5 s re-encodes 15 frames
    sources = tuple(write_video(tmp_path / f"{name}.mp4", frames=75, width=640, height=360, bframes=b,
                                options={"x264-params": "scenecut=0"})
                    for name, b in (("with_b", 2), ("without_b", 0)))
    one_core = _encoded_on({min(cpus)}, sources, tmp_path / "one")
    two_cores = _encoded_on(set(sorted(cpus)[:2]), sources, tmp_path / "two")
    assert sorted(one_core) == ["board", "clip", "render", "transcode"]
    assert all(int(found.split()[0]) > 0 for found in one_core.values())
    differ = {case: (one_core[case], two_cores[case]) for case in one_core
              if one_core[case] != two_cores[case]}
    assert not differ, (sorted(differ), differ)


def test_the_transcode_threads_by_frame_size_alone():
    assert transcode_threads(1280, 720) == transcode_threads(1920, 1080) == ("FRAME", 3)
    assert transcode_threads(3840, 2160) == ("FRAME", 2)  # each thread holds 4K frames of its own
