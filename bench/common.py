"""Timing helpers for the benchmarks: best-of-N wall time, rows with ratios."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import av
import numpy as np


def best_time(fn: Callable[[], Any], repeat: int = 5, number: int = 1) -> float:
    """Best of `repeat` runs of `number` calls, in seconds per call (least disturbed by noise)."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - start) / number)
    return best


def row(name: str, value: float, unit: str, baseline: str | None = None,
        ratio: float | None = None, target: str = "") -> dict[str, Any]:
    return {"name": name, "value": value, "unit": unit, "baseline": baseline, "ratio": ratio,
            "target": target}


def print_rows(rows: Iterable[dict[str, Any]]) -> None:
    """A module's rows as `python bench/bench_<name>.py` prints them (`make bench` draws its table)."""
    for r in rows:
        ratio = f"  {r['ratio']:.2f}x {r['baseline']}" if r.get("ratio") is not None else ""
        print(f"{r['name']:<70} {r['value']:>10.3g} {r['unit']:<12} {r.get('target') or '':<18}{ratio}",
              flush=True)


def textured_clip(path: Path, seconds: float, *, bframes: int = 0, crf: int | None = 23,
                  bit_rate: int | None = None, cell: int = 4, width: int = 1920, height: int = 1080,
                  fps: int = 30, preset: str = "veryfast") -> Path:
    """An H.264 source (1080p30 unless told) with realistic detail and motion, rendered once
    and cached.

    Scrolling smoothed noise (cells of `cell` px) plus a bright block moving across gives
    a bitrate like a real overhead camera's; 1 s GOP; round(fps * seconds) frames.
    """
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 256, size=(height // cell + 40, width // cell + 40, 3), dtype=np.uint8)
    big = np.repeat(np.repeat(coarse, cell, axis=0), cell, axis=1)
    texture = np.clip(big.astype(np.int16) + rng.integers(-8, 9, size=big.shape, dtype=np.int16),
                      0, 255).astype(np.uint8)
    span_x, span_y = texture.shape[1] - width, texture.shape[0] - height
    tmp = path.with_suffix(".tmp.mp4")
    with av.open(str(tmp), "w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        options = {"preset": preset, "bf": str(bframes), "g": str(fps)}
        if bit_rate:
            stream.bit_rate = bit_rate
        elif crf is not None:
            options["crf"] = str(crf)
        stream.options = options
        for i in range(round(fps * seconds)):
            dx, dy = (3 * i) % span_x, i % span_y
            frame = np.ascontiguousarray(texture[dy:dy + height, dx:dx + width])
            left = (11 * i) % (width - 200)
            frame[400:600, left:left + 200] = 255  # a moving part on the bench
            out.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        out.mux(stream.encode(None))
    tmp.replace(path)
    return path
