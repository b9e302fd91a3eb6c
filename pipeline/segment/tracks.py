"""Per-object tracks in table coordinates from accepted tag detections (pure numpy).

A track lives on the recording's frame grid. Observed frames hold a median-
filtered position (removes single-frame outliers, keeps edges); gaps between
observations are bridged linearly (a hand hides a carried part, a tool hides
its target). Speed comes from a Savitzky-Golay smoothed copy and only serves to
find still intervals robustly; the interval boundaries are then refined on the
unsmoothed positions, so timing is not blurred by the smoothing window.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MEDIAN_WINDOW_S = 0.15   # outlier filter width (about 5 frames at 30 fps)
SPEED_WINDOW_S = 0.5     # smoothing for the speed estimate; jitter ~0.2 cm -> ~0.4 cm/s
REST_MARGIN = 2.5        # a rest's boundary: within this times the noise envelope of the rest point


@dataclass(frozen=True)
class Timeline:
    """Frame times of one recording: frame i at `t[i]` seconds after `t0_ns`."""

    t0_ns: int
    t: np.ndarray  # (F,) float64 seconds, non-decreasing

    @property
    def n_frames(self) -> int:
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        """Typical frame interval (median), seconds."""
        if self.n_frames < 2:
            return 1.0 / 30.0
        return float(np.median(np.diff(self.t))) or 1.0 / 30.0

    def frame_at(self, seconds: float) -> int:
        """The frame nearest to a time (clipped to the recording)."""
        i = int(np.searchsorted(self.t, seconds))
        if i <= 0:
            return 0
        if i >= self.n_frames:
            return self.n_frames - 1
        return i if self.t[i] - seconds < seconds - self.t[i - 1] else i - 1

    def frames(self, seconds: float) -> float:
        """A duration in (fractional) frames."""
        return seconds / self.dt


def build_timeline(frame: np.ndarray, t_ns: np.ndarray, t0_ns: int | None = None) -> Timeline:
    """Frames 0..max(frame); times of frames without any detection are interpolated."""
    frame = np.asarray(frame, dtype=np.int64)
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if frame.size == 0:
        return Timeline(int(t0_ns or 0), np.zeros(0))
    uniq, first = np.unique(frame, return_index=True)
    known_t = t_ns[first].astype(np.float64)
    t0 = int(t_ns.min()) if t0_ns is None else int(t0_ns)
    grid = np.arange(int(uniq.max()) + 1, dtype=np.float64)
    if uniq.size >= 2:
        times = np.interp(grid, uniq, known_t)
        # np.interp holds the ends flat; extrapolate frames before the first detection
        step = float(np.median(np.diff(known_t) / np.diff(uniq)))
        before = grid < uniq[0]
        times[before] = known_t[0] - (uniq[0] - grid[before]) * step
    else:
        times = np.full(grid.shape, known_t[0]) - (uniq[0] - grid) * (1e9 / 30.0)
    return Timeline(t0, (times - t0) / 1e9)


@dataclass(frozen=True)
class Rest:
    """A still interval [first, last] (frames, inclusive) at `xy`."""

    first: int
    last: int
    xy: tuple[float, float]
    coverage: float  # fraction of its frames with a detection

    def duration(self, timeline: Timeline) -> float:
        return float(timeline.t[self.last] - timeline.t[self.first]) + timeline.dt


@dataclass(frozen=True)
class Track:
    """One tag on the frame grid; NaN/False outside its first..last observation."""

    tag: int
    xy: np.ndarray        # (F, 2) cm: filtered where observed, linear across gaps
    observed: np.ndarray  # (F,) bool: an accepted detection in this frame
    known: np.ndarray     # (F,) bool: between the first and last observation
    gap_s: np.ndarray     # (F,) length of the detection gap a frame lies in (0 where observed)
    speed: np.ndarray     # (F,) cm/s (NaN where unknown)
    still: np.ndarray     # (F,) bool
    rests: tuple[Rest, ...]

    @property
    def n_observed(self) -> int:
        return int(self.observed.sum())

    def last_known(self) -> np.ndarray:
        """(F, 2): the last observed position at or before each frame (NaN before the first)."""
        index = np.where(self.observed, np.arange(self.observed.size), -1)
        index = np.maximum.accumulate(index) if index.size else index
        out = np.full(self.xy.shape, np.nan)
        ok = index >= 0
        out[ok] = self.xy[index[ok]]
        return out


def _odd_window(seconds: float, dt: float, minimum: int) -> int:
    n = max(minimum, int(round(seconds / dt)))
    return n + 1 if n % 2 == 0 else n


def _running_median(values: np.ndarray, window: int) -> np.ndarray:
    """Median over `window` consecutive samples (shrunk at the ends), per column."""
    n = values.shape[0]
    if n < 3 or window < 3:
        return values.copy()
    half = window // 2
    if n < window:
        return np.repeat(np.median(values, axis=0, keepdims=True), n, axis=0)
    views = np.lib.stride_tricks.sliding_window_view(values, window, axis=0)  # (n - 2 half, 2, window)
    out = values.copy()
    out[half:n - half] = np.median(views, axis=-1)
    # shrink the window at the ends (padding would repeat the end sample and keep its noise)
    for i in range(half):
        out[i] = np.median(values[:2 * i + 1], axis=0)
        out[n - 1 - i] = np.median(values[n - 1 - 2 * i:], axis=0)
    return out


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive [first, last] index ranges of the True runs of a 1-D mask."""
    if mask.size == 0:
        return []
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def build_track(tag: int, frames: np.ndarray, xy: np.ndarray, timeline: Timeline, *,
                still_speed_cm_s: float, still_min_s: float) -> Track:
    """A track from one tag's accepted detections (frame indices and table positions)."""
    n = timeline.n_frames
    t = timeline.t
    dt = timeline.dt
    frames = np.asarray(frames, dtype=np.int64)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    ok = (frames >= 0) & (frames < n) & np.isfinite(xy).all(axis=1)
    frames, xy = frames[ok], xy[ok]
    observed = np.zeros(n, dtype=bool)
    grid = np.full((n, 2), np.nan)
    if frames.size == 0:
        empty = np.zeros(n, dtype=bool)
        return Track(tag, grid, observed, empty, np.full(n, np.inf), np.full(n, np.nan), empty, ())
    # several detections of one tag in a frame (a reflection, a duplicate): take their median
    uniq, inverse = np.unique(frames, return_inverse=True)
    per_frame = np.stack([np.bincount(inverse, weights=xy[:, k]) / np.bincount(inverse)
                          for k in (0, 1)], axis=1)
    if uniq.size != frames.size:
        for i in np.flatnonzero(np.bincount(inverse) > 1):
            per_frame[i] = np.median(xy[inverse == i], axis=0)
    # filter each run of observations on its own: a window straddling a long gap would mix
    # the positions before and after a hidden carry
    filtered = np.empty_like(per_frame)
    breaks = np.flatnonzero(np.diff(t[uniq]) > MEDIAN_WINDOW_S) + 1
    for part in np.split(np.arange(uniq.size), breaks):
        filtered[part] = _running_median(per_frame[part], _odd_window(MEDIAN_WINDOW_S, dt, 3))
    observed[uniq] = True
    known = np.zeros(n, dtype=bool)
    known[uniq[0]:uniq[-1] + 1] = True
    span = np.arange(uniq[0], uniq[-1] + 1)
    grid[span, 0] = np.interp(t[span], t[uniq], filtered[:, 0])
    grid[span, 1] = np.interp(t[span], t[uniq], filtered[:, 1])

    gap_s = np.full(n, np.inf)
    gap_s[observed] = 0.0
    # a frame inside a gap knows how long the whole gap is (first..last observation around it)
    jump = np.zeros(n, dtype=bool)
    for k in np.flatnonzero(np.diff(uniq) > 1):
        a, b = int(uniq[k]), int(uniq[k + 1])
        gap_s[a + 1:b] = t[b] - t[a]
        # hidden while it moved: never call that still, however slowly it seems to move
        if np.hypot(*(filtered[k + 1] - filtered[k])) > still_speed_cm_s * still_min_s:
            jump[a + 1:b] = True

    speed = np.full(n, np.nan)
    seg = grid[span]
    if span.size >= 3:
        window = min(_odd_window(SPEED_WINDOW_S, dt, 5), span.size if span.size % 2 else span.size - 1)
        # imported here: scipy.signal takes 0.9 s to import, which every command that only looks
        # at the stages (an up-to-date segment, ingest, review) would pay
        from scipy.signal import savgol_filter

        smooth = savgol_filter(seg, window, 2, axis=0) if window >= 3 else seg
        v = np.gradient(smooth, t[span], axis=0)
        speed[span] = np.hypot(v[:, 0], v[:, 1])
    else:
        speed[span] = 0.0
    still = known & (speed < still_speed_cm_s) & ~jump
    rests = _rests(grid, observed, known, still, timeline, still_min_s, still_speed_cm_s)
    return Track(tag, grid, observed, known, gap_s, speed, still, rests)


def _rests(xy: np.ndarray, observed: np.ndarray, known: np.ndarray, still: np.ndarray,
           timeline: Timeline, still_min_s: float, still_speed_cm_s: float) -> tuple[Rest, ...]:
    """Still runs lasting >= still_min_s, their boundaries refined to the rest point."""
    dt = timeline.dt
    n = xy.shape[0]
    reach = _odd_window(SPEED_WINDOW_S, dt, 5)  # how far the smoothing can move a boundary
    rests: list[Rest] = []
    for a, b in true_runs(still):
        inside = np.arange(a, b + 1)
        obs = inside[observed[inside]]
        if obs.size == 0:
            continue
        # Each edge is refined against the point the object rests at next to it: a rest the
        # other hand hides for seconds may be seen a few mm apart before and after (the tag
        # half under a finger, the lens), and that shift must not move the edges into the gap.
        hidden = np.flatnonzero(np.diff(timeline.t[obs]) > still_min_s)
        first_piece = obs[:hidden[0] + 1] if hidden.size else obs
        last_piece = obs[hidden[-1] + 1:] if hidden.size else obs
        away = _away_from(xy, known, first_piece, a, b, reach, still_speed_cm_s * dt)
        lo_probe = min(b, a + reach)
        before = np.flatnonzero(away[:lo_probe + 1])
        first = int(before[-1]) + 1 if before.size else 0
        if hidden.size:
            away = _away_from(xy, known, last_piece, a, b, reach, still_speed_cm_s * dt)
        hi_probe = max(first, b - reach)
        after = np.flatnonzero(away[hi_probe:])
        last = int(hi_probe + after[0]) - 1 if after.size else n - 1
        if last < first or not observed[first:last + 1].any():
            first, last = a, b
        if rests and first <= rests[-1].last + 1:
            # refined onto the previous one (a speed blip split one stillness): merge them
            first = min(first, rests[-1].first)
            last = max(last, rests[-1].last)
            rests.pop()
        span = np.arange(first, last + 1)
        point = np.median(xy[span[observed[span]]], axis=0)
        rests.append(Rest(first, last, (float(point[0]), float(point[1])),
                          float(observed[first:last + 1].mean())))
    return tuple(r for r in rests if r.duration(timeline) >= still_min_s - 1e-9)


def _away_from(xy: np.ndarray, known: np.ndarray, obs: np.ndarray, a: int, b: int, reach: int,
               floor: float) -> np.ndarray:
    """(F,) bool: frames away from the rest point of the sightings `obs` (unknown = away)."""
    point = np.median(xy[obs], axis=0)
    # the noise envelope: the largest deviation in the core of the run, where the speed
    # estimate is not affected by the motion before or after
    core = obs[(obs >= a + reach) & (obs <= b - reach)]
    core = core if core.size >= 3 else obs
    envelope = float(np.hypot(*(xy[core] - point).T).max())
    # `floor`, one frame at the still speed: the tolerance for noise-free tracks
    tol = max(floor, REST_MARGIN * envelope)
    away = ~known | (np.hypot(*(xy - point).T) > tol)
    return np.where(np.isnan(xy[:, 0]), True, away)
