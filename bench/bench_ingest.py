"""Benchmark video ingest on a ~10 s 1080p30 H.264 source.

Rows: PyAV decode-only (the baseline), remux (the normal path), transcode (a B-frame
copy of the same content) and MCAP size / source size. Sources are rendered once and
cached under .bench/ingest/.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import av

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_ingest.py`
    sys.path.insert(0, str(ROOT))

from bench.common import textured_clip  # noqa: E402
from pipeline.ingest.stage import ingest_recording  # noqa: E402

CACHE = ROOT / ".bench" / "ingest"
WIDTH, HEIGHT, FPS, SECONDS = 1920, 1080, 30, 10


def decode_only(path: Path) -> tuple[int, float]:
    """Frames and wall seconds to decode every frame with PyAV (threaded)."""
    start = time.perf_counter()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        frames = sum(1 for _ in container.decode(stream))
    return frames, time.perf_counter() - start


def timed_ingest(source: Path, out_dir: Path, repeats: int = 1) -> tuple[object, float]:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        result = ingest_recording(source, out_dir / f"{source.stem}.mcap",
                                  participant="bench", task="bench")
        best = min(best, time.perf_counter() - start)
    return result, best


def run() -> list[dict]:
    """Measure and return benchmark rows (name, value, unit[, baseline, ratio])."""
    plain = textured_clip(CACHE / "overhead_1080p30_nob.mp4", SECONDS)
    with_b = textured_clip(CACHE / "overhead_1080p30_bframes.mp4", SECONDS, bframes=2)
    frames, decode_s = decode_only(plain)
    duration = frames / FPS
    decode_x = duration / decode_s
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        remux, remux_s = timed_ingest(plain, Path(tmp), repeats=3)
        transcode, transcode_s = timed_ingest(with_b, Path(tmp))
    assert not remux.transcoded and transcode.transcoded
    remux_x, transcode_x = remux.duration_s / remux_s, transcode.duration_s / transcode_s
    return [
        {"name": "ingest.decode_only_fps", "value": frames / decode_s, "unit": "frames/s"},
        {"name": "ingest.decode_only_x_realtime", "value": decode_x, "unit": "x"},
        {"name": "ingest.remux_x_realtime", "value": remux_x, "unit": "x",
         "baseline": "ingest.decode_only_x_realtime", "ratio": remux_x / decode_x, "target": ">= 50x"},
        {"name": "ingest.remux_fps", "value": remux.frames / remux_s, "unit": "frames/s"},
        {"name": "ingest.transcode_fps", "value": transcode.frames / transcode_s,
         "unit": "frames/s", "baseline": "ingest.decode_only_fps",
         "ratio": (transcode.frames / transcode_s) / (frames / decode_s)},
        {"name": "ingest.transcode_x_realtime", "value": transcode_x, "unit": "x",
         "baseline": "ingest.decode_only_x_realtime", "ratio": transcode_x / decode_x},
        {"name": "ingest.mcap_size_ratio", "value": remux.mcap_bytes / remux.source_bytes,
         "unit": "mcap/source", "target": "<= 1.05"},
        {"name": "ingest.source_mbit_s", "value": plain.stat().st_size * 8 / duration / 1e6,
         "unit": "Mbit/s"},
    ]


if __name__ == "__main__":
    for row in run():
        extra = (f"  ({row['ratio']:.2f}x {row['baseline']})" if "baseline" in row else "")
        print(f"{row['name']:34s} {row['value']:12.3f} {row['unit']}{extra}")
