"""Benchmark video ingest on a ~10 s 1080p30 H.264 source, and on a 4K30 one with B-frames.

Rows: PyAV decode-only (the baseline), remux (the normal path), transcode (a B-frame
copy of the same content) and MCAP size / source size; then issue 19's 4K row: a 24.5 s
3840x2160 30 fps source with B-frames at 40 Mbit/s (what a 4K webcam or action camera
records), its ingest (a transcode) in a fresh process against decoding it once with
PyAV (threaded) in the same run, and that process's peak RSS. Sources are rendered once
and cached under .bench/ingest/.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_ingest.py`
    sys.path.insert(0, str(ROOT))

from bench.common import print_rows, row, textured_clip  # noqa: E402
from pipeline.ingest.stage import ingest_recording  # noqa: E402

CACHE = ROOT / ".bench" / "ingest"
WIDTH, HEIGHT, FPS, SECONDS = 1920, 1080, 30, 10
UHD_SECONDS, UHD_MBIT = 24.5, 40
UHD_TARGET, UHD_RSS_MB = 2.5, 500

# A whole ingest in a fresh process: wall seconds and peak RSS (VmHWM: ru_maxrss would carry
# over exec from this, larger, process).
_INGEST_SCRIPT = """
import json, sys, time
from pathlib import Path
from pipeline.ingest.stage import ingest_recording
start = time.perf_counter()
result = ingest_recording(Path(sys.argv[1]), Path(sys.argv[2]), participant="bench", task="bench")
wall = time.perf_counter() - start
hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
print(json.dumps({"wall": wall, "hwm_kb": hwm, "frames": result.frames, "transcoded": result.transcoded,
                  "duration_s": result.duration_s, "mcap_bytes": result.mcap_bytes}))
"""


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


def uhd_source() -> Path:
    """24.5 s of 3840x2160 at 30 fps, 2 B-frames, 40 Mbit/s (rendered once: minutes)."""
    return textured_clip(CACHE / f"overhead_4k30_bframes_{UHD_MBIT}mbit.mp4", UHD_SECONDS, bframes=2,
                         bit_rate=UHD_MBIT * 1_000_000, cell=8, width=3840, height=2160,
                         preset="superfast")


def fresh_ingest(source: Path, out: Path) -> dict:
    """`_INGEST_SCRIPT` on `source`: wall seconds, peak RSS (kB), frames, transcoded."""
    done = subprocess.run([sys.executable, "-c", _INGEST_SCRIPT, str(source), str(out)], check=True,
                          capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    return json.loads(done.stdout.strip().splitlines()[-1])


def uhd_rows() -> list[dict]:
    """Issue 19: ingest of the 4K30 B-frame source within 2.5x one threaded decode, <= 500 MB.

    Decode and ingest alternate BENCH_REPEAT times (default 1; load on a shared machine drifts):
    the best of each."""
    source = uhd_source()
    decodes, ingests = [], []
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        for k in range(int(os.environ.get("BENCH_REPEAT", "1"))):
            decodes.append(decode_only(source))
            ingests.append(fresh_ingest(source, Path(tmp) / f"uhd{k}.mcap"))
    frames, decode_s = min(decodes, key=lambda d: d[1])
    best = min(ingests, key=lambda i: i["wall"])
    assert best["transcoded"] and best["frames"] == frames, best
    peak = max(i["hwm_kb"] for i in ingests) / 1024
    duration = best["duration_s"]
    mbit = source.stat().st_size * 8 / duration / 1e6  # x264's average bitrate overshoots what was asked
    base = f"decode once, PyAV threaded (4K30, {mbit:.0f} Mbit/s, B-frames)"
    return [
        row(base, decode_s, "s", target=f"{duration / decode_s:.2f}x real time"),
        row(f"ingest 4K30 B-frames ({duration:.1f} s, {mbit:.0f} Mbit/s): transcode, fresh process",
            best["wall"], "s", base, best["wall"] / decode_s, target=f"<= {UHD_TARGET}x decode"),
        row("ingest 4K30 B-frames: x real time", duration / best["wall"], "x"),
        row("ingest 4K30 B-frames: peak RSS", peak, "MB", target=f"<= {UHD_RSS_MB} MB"),
        row("ingest 4K30 B-frames: MCAP / source size", best["mcap_bytes"] / source.stat().st_size,
            "ratio"),
    ]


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
        *uhd_rows(),
    ]


if __name__ == "__main__":
    print_rows(run())
