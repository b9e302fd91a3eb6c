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
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_ingest.py`
    sys.path.insert(0, str(ROOT))

from pipeline.video.ingest import ingest_recording  # noqa: E402

CACHE = ROOT / ".bench" / "ingest"
WIDTH, HEIGHT, FPS, SECONDS = 1920, 1080, 30, 10


def _texture(seed: int = 0) -> np.ndarray:
    """Smoothed noise twice the frame size; scrolling it gives realistic motion and detail."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(HEIGHT // 4 + 2, WIDTH // 2 + 2, 3), dtype=np.uint8)
    big = np.repeat(np.repeat(coarse, 4, axis=0), 4, axis=1)
    fine = rng.integers(-12, 13, size=big.shape, dtype=np.int16)
    return np.clip(big.astype(np.int16) + fine, 0, 255).astype(np.uint8)


def render_source(path: Path, bframes: int) -> Path:
    """Encode SECONDS of 1080p30 textured, moving content with libx264."""
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    texture = _texture()
    tmp = path.with_suffix(".tmp.mp4")
    with av.open(str(tmp), "w") as out:
        stream = out.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        stream.options = {"preset": "veryfast", "crf": "23", "bf": str(bframes), "g": str(FPS)}
        for i in range(FPS * SECONDS):
            dx, dy = (6 * i) % WIDTH, (2 * i) % (texture.shape[0] - HEIGHT)
            frame = np.ascontiguousarray(texture[dy:dy + HEIGHT, dx:dx + WIDTH])
            left = (11 * i) % (WIDTH - 200)
            frame[400:600, left:left + 200] = 255  # a moving part on the bench
            out.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        out.mux(stream.encode(None))
    tmp.replace(path)
    return path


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
    plain = render_source(CACHE / "overhead_1080p30_nob.mp4", bframes=0)
    with_b = render_source(CACHE / "overhead_1080p30_bframes.mp4", bframes=2)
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
         "baseline": "ingest.decode_only_x_realtime", "ratio": remux_x / decode_x},
        {"name": "ingest.remux_fps", "value": remux.frames / remux_s, "unit": "frames/s"},
        {"name": "ingest.transcode_fps", "value": transcode.frames / transcode_s,
         "unit": "frames/s", "baseline": "ingest.decode_only_fps",
         "ratio": (transcode.frames / transcode_s) / (frames / decode_s)},
        {"name": "ingest.transcode_x_realtime", "value": transcode_x, "unit": "x",
         "baseline": "ingest.decode_only_x_realtime", "ratio": transcode_x / decode_x},
        {"name": "ingest.mcap_size_ratio", "value": remux.mcap_bytes / remux.source_bytes,
         "unit": "mcap/source"},
        {"name": "ingest.source_mbit_s", "value": plain.stat().st_size * 8 / duration / 1e6,
         "unit": "Mbit/s"},
    ]


if __name__ == "__main__":
    for row in run():
        extra = (f"  ({row['ratio']:.2f}x {row['baseline']})" if "baseline" in row else "")
        print(f"{row['name']:34s} {row['value']:12.3f} {row['unit']}{extra}")
