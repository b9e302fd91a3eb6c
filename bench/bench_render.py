"""Benchmark: rendered + encoded frames/s of the session simulator at 1280x720.

Baseline, measured in the same run: encoding the same number of identical blank
frames with the same H.264 settings (the floor any renderer pays for encoding).
"""

from __future__ import annotations

import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_render.py`
    sys.path.insert(0, str(ROOT))

from bench.common import print_rows  # noqa: E402
from pipeline.model.study import load_study  # noqa: E402
from pipeline.simulate.render import RenderSettings, render_recording  # noqa: E402

SEQUENCE = [0, 3]  # a place and a tool step: carry, blur, dwell with wobble


def _render_fps(profile: str, out: Path) -> tuple[float, int]:
    rig = load_study().require_rig()
    frames = [0]

    def progress(done: int, total: int) -> None:
        frames[0] = total

    start = time.perf_counter()
    render_recording(rig, "canonical", SEQUENCE, out_video=out, rng=np.random.default_rng(1),
                     settings=RenderSettings(profile=profile), progress=progress)
    return frames[0] / (time.perf_counter() - start), frames[0]


def _blank_encode_fps(n: int, out: Path, width: int = 1280, height: int = 720) -> float:
    blank = np.full((height * 3 // 2, width), 128, np.uint8)
    start = time.perf_counter()
    with av.open(str(out), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(30))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"preset": "ultrafast", "crf": "23", "bf": "0", "g": "30"}
        for i in range(n):
            frame = av.VideoFrame.from_ndarray(blank, format="yuv420p")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return n / (time.perf_counter() - start)


def run() -> list[dict]:
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for profile in ("default", "hard"):
            fps, n = _render_fps(profile, Path(tmp) / f"{profile}.mp4")
            baseline = _blank_encode_fps(n, Path(tmp) / "blank.mp4")
            base_name = f"encode blank 1280x720 frames, same x264 settings ({profile} run)"
            rows.append({"name": base_name, "value": baseline, "unit": "frames/s"})
            rows.append({"name": f"render + encode 1280x720, {profile} profile", "value": fps,
                         "unit": "frames/s", "baseline": base_name, "ratio": fps / baseline,
                         "target": ">= 60 frames/s"})
    return rows


if __name__ == "__main__":
    print_rows(run())
