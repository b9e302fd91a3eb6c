"""The unit of detection work: a keyframe-aligned chunk of fixed length in video time.

`plan_chunks` cuts a recording into chunks of `chunk_s` seconds, each starting at
the first keyframe at or after k * chunk_s from the first frame; the plan depends
on the file and `chunk_s` only, never on how many workers run it. `detect_chunk`
decodes and searches one chunk in whatever process it is called in (a local worker,
a Dask worker) and starts no process itself; its `ChunkResult` is plain numpy
arrays, small (about 100 bytes per detection) and picklable. The tag search's
tracking state starts afresh at every chunk, which is what makes the results the
same for any worker count.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.detect.search import (
    ALIGN,
    CX,
    FLOAT_COLS,
    SearchStats,
    TagSearch,
    make_detector,
    resolution_scale,
)
from pipeline.detect.video import ChunkFrames, DecodeDamage, keyframe_index, video_frame_count
from pipeline.io.layout import VIDEO_TOPIC
from pipeline.model.detector import DetectorConfig
from pipeline.model.errors import InputError
from pipeline.model.study import Study

PROGRESS_EVERY = 30   # frames between progress reports of a chunk

ChunkProgress = Callable[[int], None]   # frames just done


@dataclass(frozen=True)
class ChunkSpec:
    """Frames [start_frame, stop_frame) of the video, logged in [start_ns, stop_ns).

    `start_frame` is a keyframe (or frame 0); `stop_ns` is the log time of
    `stop_frame`, or one past the last frame's for the last chunk.
    """

    index: int          # position in the plan
    start_frame: int
    stop_frame: int
    start_ns: int
    stop_ns: int

    @property
    def frames(self) -> int:
        return self.stop_frame - self.start_frame


@dataclass(frozen=True)
class ChunkResult:
    """What one chunk's search found; N detections over F = spec.frames frames.

    Rows are sorted by (frame, tag id, cx), so concatenating the chunks of a plan in
    order gives the recording's rows in their final order.
    """

    spec: ChunkSpec
    times_ns: np.ndarray    # (F,) int64 log time of each frame of the chunk
    frames: np.ndarray      # (N,) int64 frame index (whole recording) per detection
    ids: np.ndarray         # (N,) int64 tag id
    hamming: np.ndarray     # (N,) int64 bits corrected
    values: np.ndarray      # (N, FLOAT_COLS) float64: cx, cy, corners x0 y0 .. x3 y3, margin
    stats: SearchStats
    damage: DecodeDamage = field(default_factory=DecodeDamage)  # undecodable / concealed frames

    @property
    def rows(self) -> int:
        return len(self.ids)


def plan_chunks(mcap_path: str | Path, *, chunk_s: float = 10.0) -> list[ChunkSpec]:
    """Keyframe-aligned chunks of about `chunk_s` seconds covering every frame, in order.

    Chunk k >= 1 starts at the first keyframe logged at or after t0 + k * chunk_s
    (t0: the first frame's log time) and later than the frame before it (so a
    log-time window selects exactly its frames). A video with keyframes rarer than
    `chunk_s` gets fewer, longer chunks; one with a single keyframe, one chunk.
    """
    if not chunk_s > 0:
        raise ValueError(f"chunk_s must be positive, not {chunk_s}")
    mcap_path = Path(mcap_path)
    if video_frame_count(mcap_path) == 0:
        raise InputError(mcap_path, VIDEO_TOPIC, "the video channel has no frames")
    times, keys, _codec = keyframe_index(mcap_path)
    if len(times) == 0:
        raise InputError(mcap_path, VIDEO_TOPIC, "the video channel has no frames")
    step = round(chunk_s * 1e9)
    # candidate starts: keyframes whose log time is later than their predecessor's
    candidates = np.nonzero(keys[1:] & (np.diff(times) > 0))[0] + 1
    starts = [0]
    k = 1
    while True:
        nominal = times[0] + k * step
        if nominal > times[-1]:
            break
        at = np.searchsorted(times[candidates], nominal, side="left")
        if at == len(candidates):
            break
        start = int(candidates[at])
        if start > starts[-1]:
            starts.append(start)
        # the next nominal boundary after this chunk's start (long GOPs skip some)
        k = max(k + 1, int((times[start] - times[0]) // step) + 1)
    stops = [*starts[1:], len(times)]
    stop_ns = [*(int(times[s]) for s in starts[1:]), int(times[-1]) + 1]
    return [ChunkSpec(i, a, b, int(times[a]), c)
            for i, (a, b, c) in enumerate(zip(starts, stops, stop_ns, strict=True))]


def known_tags(study: Study, task: str) -> tuple[set[int], set[int]]:
    """(corner tag ids, the task's object/tool tag ids); InputError without a rig or task."""
    rig = study.require_rig()
    return set(rig.corner_ids), set(rig.for_task(task).tag_ids)


_DETECTORS: dict[tuple[int, int, str, tuple[float, float, bool, float, int]], Any] = {}


def _detector(c: DetectorConfig, role: str, scale: int = 1) -> Any:
    """This thread's detector for `role` (making one costs little beside a chunk's search),
    its quad search decimating `scale` times more than `c.quad_decimate`.

    The detector keeps no state between images but is not thread-safe: keyed by thread (a
    Dask worker may run chunks in several threads) and process (a forked worker makes its
    own, and leaves the copies of its parent's alone)."""
    decimate = c.quad_decimate * scale
    params = (decimate, c.quad_sigma, c.refine_edges, c.decode_sharpening, c.threads)
    key = (os.getpid(), threading.get_ident(), role, params)
    if key not in _DETECTORS:
        _DETECTORS[key] = make_detector(decimate, c.quad_sigma, c.refine_edges,
                                        sharpening=c.decode_sharpening, threads=c.threads)
    return _DETECTORS[key]


def tag_search(c: DetectorConfig, wanted: frozenset[int], shape: tuple[int, int]) -> TagSearch:
    """The search for frames of `shape` (H, W): at 2160 lines and more (`resolution_scale`),
    unless `c.scale_with_resolution` is off, the quad search decimates 2x (3x ...) more and
    the crops' grid is as much coarser, so a 4K frame costs about what a 1080p one does; the
    tags' corners are still refined and decoded on the full-resolution image."""
    scale = resolution_scale(shape) if c.scale_with_resolution else 1
    return TagSearch(
        full=_detector(c, "full", scale), roi=_detector(c, "roi", scale),
        wanted=wanted, full_every=c.full_frame_every, roi_scale=c.roi_scale,
        roi_margin_px=c.roi_margin_px, max_motion_px=c.max_motion_px,
        mosaic_width=c.mosaic_width, min_full_gap=c.min_full_gap, lost_full_every=c.lost_full_every,
        reuse_max_diff=c.reuse_max_diff,
        reuse_max_hamming=c.max_hamming, reuse_min_margin=c.min_decision_margin, align=ALIGN * scale)


def detect_chunk(mcap_path: str | Path, spec: ChunkSpec, study: Study, *, task: str,
                 config: DetectorConfig | None = None,
                 progress: ChunkProgress | None = None) -> ChunkResult:
    """Decode and search the frames of `spec`; pure: reads the MCAP, writes nothing.

    `config` defaults to the study's `[detector]`; `progress(n)` is told every
    PROGRESS_EVERY frames (and at the end) how many more frames are done.
    """
    c = config or study.detector
    corners, task_tags = known_tags(study, task)
    wanted = frozenset(corners | task_tags)
    search: TagSearch | None = None  # made for the first frame's size
    video = ChunkFrames(Path(mcap_path), spec.start_frame, spec.stop_frame, spec.start_ns, spec.stop_ns)
    counts, ids, hamming, values = [], [], [], []
    since = 0
    for index, _t_ns, gray in video:
        if search is None:
            search = tag_search(c, wanted, gray.shape)
        found = search.detect(gray, index)
        counts.append((index, len(found.ids)))
        ids.append(found.ids)
        hamming.append(found.hamming)
        values.append(found.values)
        since += 1
        if since == PROGRESS_EVERY and progress is not None:
            progress(since)
            since = 0
    if since and progress is not None:
        progress(since)
    frames = np.repeat(np.array([f for f, _ in counts], dtype=np.int64),
                       np.array([n for _, n in counts], dtype=np.int64))
    ids_ = np.concatenate(ids) if ids else np.zeros(0, np.int64)
    hamming_ = np.concatenate(hamming) if hamming else np.zeros(0, np.int64)
    values_ = np.concatenate(values) if values else np.zeros((0, FLOAT_COLS))
    order = np.lexsort((values_[:, CX], ids_, frames))
    return ChunkResult(spec, np.asarray(video.times_ns, dtype=np.int64), frames[order],
                       ids_[order].astype(np.int64), hamming_[order].astype(np.int64),
                       np.ascontiguousarray(values_[order], dtype=np.float64),
                       search.stats if search is not None else SearchStats(),
                       video.damage)
