"""Rejecting implausible detections (pure numpy): bad decodes, duplicates, teleports.

Every function here is local to a row, a frame or one tag's time series, so the
merge of a recording's chunks can apply them chunk by chunk (the first three) or
on the few columns of one tag it collects over the whole recording (teleports).
"""

from __future__ import annotations

import numpy as np

REASONS = ("unknown_id", "hamming", "low_margin", "duplicate", "corner_outlier", "teleport")


def classify(ids: np.ndarray, hamming: np.ndarray, margin: np.ndarray, *, known: set[int],
             max_hamming: int, min_margin: float) -> np.ndarray:
    """Reject reason per detection ('' when plausible so far), first matching reason wins."""
    reason = np.full(len(ids), "", dtype=object)
    reason[margin < min_margin] = "low_margin"
    reason[hamming > max_hamming] = "hamming"
    reason[~np.isin(ids, sorted(known))] = "unknown_id"
    return reason


def mark_duplicates(frames: np.ndarray, ids: np.ndarray, margin: np.ndarray,
                    *, reason: np.ndarray) -> np.ndarray:
    """Two sightings of one id in one frame: all but the highest-margin one are duplicates."""
    reason = reason.copy()
    ok = np.nonzero(reason == "")[0]
    order = ok[np.lexsort((-margin[ok], ids[ok], frames[ok]))]
    f, i = frames[order], ids[order]
    repeat = np.zeros(len(order), dtype=bool)
    repeat[1:] = (f[1:] == f[:-1]) & (i[1:] == i[:-1])
    reason[order[repeat]] = "duplicate"
    return reason


def teleports(t_s: np.ndarray, xy_cm: np.ndarray, max_speed: float, *, max_frames: int) -> np.ndarray:
    """Sightings of one tag (in time order) that jump away faster than `max_speed` and back.

    The series is cut wherever consecutive sightings imply more than `max_speed`; a run of
    at most `max_frames` sightings between two cuts is a teleport when its neighbours
    agree with each other (the tag came back), or when it is at the start or end of the
    series next to a longer run.
    """
    n = len(t_s)
    out = np.zeros(n, dtype=bool)
    if n < 2:
        return out
    for _ in range(3):  # removing a spike can expose the next one
        idx = np.nonzero(~out)[0]
        if len(idx) < 2:
            break
        speed = _speeds(t_s[idx], xy_cm[idx])
        cuts = np.nonzero(speed > max_speed)[0] + 1
        if not len(cuts):
            break
        runs = np.split(np.arange(len(idx)), cuts)
        changed = False
        for r, run in enumerate(runs):
            if len(run) > max_frames:
                continue
            before = runs[r - 1] if r > 0 else None
            after = runs[r + 1] if r + 1 < len(runs) else None
            if before is not None and after is not None:
                a, b = idx[before[-1]], idx[after[0]]
                dt = max(t_s[b] - t_s[a], 1e-6)
                spike = np.hypot(*(xy_cm[b] - xy_cm[a])) / dt <= max_speed
            else:
                neighbour = before if before is not None else after
                spike = neighbour is not None and len(neighbour) > len(run)
            if spike:
                out[idx[run]] = True
                changed = True
        if not changed:
            break
    return out


def _speeds(t_s: np.ndarray, xy: np.ndarray) -> np.ndarray:
    dt = np.maximum(np.diff(t_s), 1e-6)
    return np.hypot(*np.diff(xy, axis=0).T) / dt

