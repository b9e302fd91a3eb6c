"""Timing helpers for the benchmarks: best-of-N wall time, rows with ratios."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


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
