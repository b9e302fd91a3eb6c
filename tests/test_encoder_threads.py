"""The pipeline's encoders write the same bytes whatever the machine: each one, run on one core
and on two (CPU affinity, as `taskset` sets it), gives the same video.

x264 counts its threads from the cores this process may use unless told, and its bytes depend
on that count (pipeline/io/encoder_threads.py): before, the same seed rendered a different
simulated video on one core than on two, and the transcode and a clip's head differed too."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pipeline.io.encoder_threads import transcode_threads
from tests.video_fixtures import write_video

ROOT = Path(__file__).resolve().parents[1]

# Each case writes its video under argv[1] and prints the SHA-256 of its encoded frames.
_CASES = {
    "render": """
        from pipeline.model.study import load_study
        from pipeline.simulate.render import RenderSettings, render_recording
        video = out / "canonical.mp4"
        settings = RenderSettings(width=640, height=360, fps=10.0)
        render_recording(load_study(None).require_rig(), "canonical", [0, 1], out_video=video,
                         rng=np.random.default_rng(5), settings=settings)
        digest(frames_of(video))
    """,
    "board": """
        from pipeline.model.session import Intrinsics
        from pipeline.simulate.lens import render_board_video
        camera = Intrinsics(fx=600.0, fy=600.0, cx=320.0, cy=180.0, distortion=(-0.2, 0.03, 0.0, 0.0, 0.0))
        render_board_video(out / "board.mp4", camera=camera, width=640, height=360,
                           rng=np.random.default_rng(3), views=6)
        digest(frames_of(out / "board.mp4"))
    """,
    "transcode": """
        result = ingest_recording(source, out / "a.mcap", participant="P01", task="canonical")
        assert result.transcoded
        digest(m.data for _, m in iter_video_messages(result.path))
    """,
    "clip": """
        result = ingest_recording(source, out / "a.mcap", participant="P01", task="canonical",
                                  clip=(0.5, 2.0))
        assert not result.transcoded  # remuxed, but for the head re-encoded up to the next keyframe
        assert int(read_recording_metadata(result.path)["clip_head_transcoded"]) == 15
        digest(m.data for _, m in iter_video_messages(result.path))
    """,
}
_PRELUDE = """
import hashlib, os, sys
from pathlib import Path
import av
import numpy as np
from pipeline.ingest.stage import ingest_recording
from pipeline.io.mcap_video import iter_video_messages, read_recording_metadata
os.sched_setaffinity(0, {int(c) for c in sys.argv[3].split(",")})
out, source = Path(sys.argv[1]), Path(sys.argv[2])
def frames_of(video):
    with av.open(str(video)) as container:
        return [bytes(p) for p in container.demux(container.streams.video[0]) if p.size]
def digest(frames):
    h = hashlib.sha256()
    count = 0
    for data in frames:
        h.update(data)
        count += 1
    print(count, h.hexdigest())
"""


def _encoded_on(case: str, cpus: set[int], source: Path, folder: Path) -> str:
    folder.mkdir()
    script = _PRELUDE + textwrap.dedent(_CASES[case])
    done = subprocess.run([sys.executable, "-c", script, str(folder), str(source),
                           ",".join(map(str, sorted(cpus)))], capture_output=True, text=True,
                          cwd=ROOT, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout.split("\n")[-2]


@pytest.mark.parametrize("case", sorted(_CASES))
def test_each_encoder_writes_the_same_bytes_on_one_core_and_on_two(case, tmp_path):
    cpus = os.sched_getaffinity(0)
    if len(cpus) < 2:
        pytest.skip(f"this process may run on {len(cpus)} core: one and two cannot be compared")
    two = set(sorted(cpus)[:2])
    # the transcode's source has B-frames (so it is transcoded); the clip's has none (remuxed)
    # and a keyframe each second only (no scene cuts in the noise), so its in-point at 0.5 s
    # re-encodes the 15 frames up to 1 s
    source = write_video(tmp_path / "source.mp4", frames=75, width=640, height=360,
                         bframes=2 if case == "transcode" else 0, options={"x264-params": "scenecut=0"})
    one_core = _encoded_on(case, {min(cpus)}, source, tmp_path / "one")
    two_cores = _encoded_on(case, two, source, tmp_path / "two")
    frames = int(one_core.split()[0])
    assert frames > 0 and one_core == two_cores, (case, one_core, two_cores)


def test_the_transcode_threads_by_frame_size_alone():
    assert transcode_threads(1280, 720) == transcode_threads(1920, 1080) == ("FRAME", 3)
    assert transcode_threads(3840, 2160) == ("FRAME", 2)  # each thread holds 4K frames of its own
