"""Merge a recording's chunk results: rejections, homography and quality over all rows.

Two passes over the chunks, holding one chunk at a time:

1. per chunk, the rejections local to a row or a frame (unknown id, hamming,
   margin, duplicates), and the corner-tag sightings are collected: about 4 per
   frame, (frame, id, x, y) each;
2. after the per-segment homography is fitted to those, per chunk, the table
   position of every accepted task-tag sighting is collected, per tag, for the
   teleport filter, which needs each tag's whole series: (frame, x, y, chunk, row).

What the result keeps besides the chunks is a reason code per row (1 byte) and a log
time per frame (8 bytes); the chunks stay where they are (in memory, or spilled to
disk by `detect_recording`) and `DetectResult.tables()` walks them one at a time.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline.detect.chunks import ChunkResult, known_tags
from pipeline.detect.homography import (
    HomographyParams,
    HomographySegment,
    NotEnoughCorners,
    corner_tag_errors_cm,
    estimate_segments,
    to_table,
    undistort,
)
from pipeline.detect.search import CENTER, CORNERS, CX, CY, MARGIN
from pipeline.detect.vetting import REASONS, classify, mark_duplicates, teleports
from pipeline.detect.video import DecodeDamage
from pipeline.io.layout import VIDEO_TOPIC
from pipeline.model.detector import DetectorConfig
from pipeline.model.errors import InputError
from pipeline.model.session import Intrinsics
from pipeline.model.study import Study

CODES = ("", *REASONS)   # a row's reason code: 0 accepted, k >= 1 rejected for CODES[k]
_CODE = {r: k for k, r in enumerate(CODES)}


@dataclass(frozen=True)
class DetectResult:
    """A recording's detections: the chunks' rows plus the merge's verdict on each.

    `tables()` gives the `detections` table chunk by chunk (rows in frame order);
    `detections` is all of it as one DataFrame, for small recordings and tests.
    """

    chunks: Sequence[ChunkResult]
    codes: tuple[np.ndarray, ...]            # per chunk: (N_k,) uint8 reason code, 0 = accepted
    homographies: list[HomographySegment]
    quality: dict[str, Any]
    frame_times_ns: np.ndarray               # (F,) int64 log time of every frame
    participant: str = ""
    task: str = ""
    camera: Intrinsics | None = None         # the intrinsics the points were undistorted with

    def table_xy(self, k: int) -> np.ndarray:
        """(N_k, 2) table cm of chunk k's tag centres (undistorted first when the camera is
        known); NaN where no homography covers the frame."""
        chunk = self.chunks[k]
        return to_table(self.homographies, chunk.frames, undistort(chunk.values[:, CENTER], self.camera))

    def table(self, k: int) -> pa.Table:
        """Chunk k's rows as the `detections` table (schemas/arrow/detections.json)."""
        chunk, code = self.chunks[k], self.codes[k]
        n = chunk.rows
        xy = self.table_xy(k)
        accepted = code == 0
        reason = pa.DictionaryArray.from_arrays(pa.array(code.astype(np.int8), mask=accepted),
                                                pa.array(CODES, pa.string())).dictionary_decode()
        constant = np.zeros(n, np.int8)
        return pa.table({
            "participant": pa.DictionaryArray.from_arrays(constant, [self.participant]).dictionary_decode(),
            "task": pa.DictionaryArray.from_arrays(constant, [self.task]).dictionary_decode(),
            "frame": chunk.frames,
            "t_ns": (t_ns := chunk.times_ns[chunk.frames - chunk.spec.start_frame]),
            "time": pa.array(t_ns, pa.int64()).cast(pa.timestamp("ns", tz="UTC")),  # the log time, typed
            "tag_id": chunk.ids,
            "cx": chunk.values[:, CX],
            "cy": chunk.values[:, CY],
            "corners": pa.ListArray.from_arrays(pa.array(np.arange(0, 8 * n + 1, 8, dtype=np.int32)),
                                                pa.array(chunk.values[:, CORNERS].ravel())),
            "decision_margin": chunk.values[:, MARGIN],
            "hamming": chunk.hamming,
            "table_x_cm": pa.array(xy[:, 0], from_pandas=True),   # NaN (no homography) -> null
            "table_y_cm": pa.array(xy[:, 1], from_pandas=True),
            "accepted": accepted,
            "reject_reason": reason,
        })

    def tables(self) -> Iterator[pa.Table]:
        for k in range(len(self.chunks)):
            yield self.table(k)

    @property
    def detections(self) -> pd.DataFrame:
        """Every row in memory (about 1 kB each in pandas): use `tables()` for long recordings."""
        return pa.concat_tables(list(self.tables())).to_pandas()

    def close(self) -> None:
        """Let go of spilled chunks (their folder is removed)."""
        close = getattr(self.chunks, "close", None)
        if close is not None:
            with contextlib.suppress(OSError):
                close()


def homography_params(config: DetectorConfig) -> HomographyParams:
    return HomographyParams(inlier_px=config.inlier_px, bump_px=config.bump_px,
                            bump_min_frames=config.bump_min_frames, bump_min_tags=config.bump_min_tags)


def merge_chunks(mcap_path: str | Path, chunks: Sequence[ChunkResult], study: Study, *, task: str,
                 participant: str, config: DetectorConfig | None = None,
                 camera: Intrinsics | None = None) -> DetectResult:
    """Vet every detection of a recording whose chunks (a whole plan, in order) are given.

    With `camera`, tag positions are undistorted before the homography and the table
    coordinates (the rows keep the image pixels detected). Pure: reads neither the MCAP nor
    anything else (`mcap_path` names the recording in errors). InputError when the corner
    tags or the task's tags were not seen.
    """
    config = config or study.detector
    mcap_path = Path(mcap_path)
    corner_ids, task_ids = known_tags(study, task)
    corner_centres = {c.id: c.center for c in study.require_rig().corners}
    known = corner_ids | task_ids
    if not len(chunks):
        raise ValueError("merge_chunks needs the chunks of a whole plan, got none")

    # pass 1: row- and frame-local rejections; corner sightings
    codes: list[np.ndarray] = []
    times: list[np.ndarray] = []
    corner_k, corner_rows, corner_frames, corner_tags, corner_xy, corner_raw = [], [], [], [], [], []
    not_unknown: set[int] = set()
    stats, expected = [], 0
    damage = DecodeDamage()
    for k, chunk in enumerate(chunks):
        if chunk.spec.start_frame != expected or chunk.spec.index != k:
            raise ValueError(f"chunk {k} (plan index {chunk.spec.index}) starts at frame "
                             f"{chunk.spec.start_frame}, expected {expected}: not a whole plan in order")
        expected = chunk.spec.stop_frame
        margin = chunk.values[:, MARGIN]
        reason = classify(chunk.ids, chunk.hamming, margin, known=known, max_hamming=config.max_hamming,
                          min_margin=config.min_decision_margin)
        reason = mark_duplicates(chunk.frames, chunk.ids, margin, reason=reason)
        code = _codes_of(reason)
        rows = np.nonzero(np.isin(chunk.ids, sorted(corner_ids)) & (code == 0))[0]
        corner_k.append(np.full(len(rows), k, np.int32))
        corner_rows.append(rows.astype(np.int32))
        corner_frames.append(chunk.frames[rows])
        corner_tags.append(chunk.ids[rows])
        corner_raw.append(chunk.values[rows, CENTER])
        corner_xy.append(undistort(corner_raw[-1], camera))
        not_unknown.update(np.unique(chunk.ids[code != _CODE["unknown_id"]]).tolist())
        codes.append(code)
        times.append(chunk.times_ns)
        stats.append(chunk.stats)
        damage.undecodable.extend(chunk.damage.undecodable)
        damage.concealed.extend(chunk.damage.concealed)
    frame_times = np.concatenate(times)
    n_frames = len(frame_times)

    c_k, c_rows = np.concatenate(corner_k), np.concatenate(corner_rows)
    c_frames, c_tags = np.concatenate(corner_frames), np.concatenate(corner_tags)
    try:
        segments, inlier = estimate_segments(c_frames, c_tags, np.concatenate(corner_xy),
                                             corners=corner_centres, n_frames=n_frames,
                                             params=homography_params(config))
        # what the homography of the points as detected would have been: detect.json compares
        raw_segments = (estimate_segments(c_frames, c_tags, np.concatenate(corner_raw),
                                          corners=corner_centres, n_frames=n_frames,
                                          params=homography_params(config))[0]
                        if camera is not None else None)
    except NotEnoughCorners as exc:
        seen = sorted(set(c_tags.tolist()))
        if set(seen) >= set(corner_ids):  # each seen, but never four between two camera bumps
            raise InputError(mcap_path, VIDEO_TOPIC,
                             f"{exc}: cannot compute the table homography") from None
        lead = (f"only corner tags {seen} of {sorted(corner_ids)}" if seen
                else f"no corner tags {_id_range(corner_ids)}")
        raise InputError(mcap_path, VIDEO_TOPIC,
                         f"{lead} seen in {n_frames} frames: cannot compute the table homography") from None
    for k, row in zip(c_k[~inlier], c_rows[~inlier], strict=True):
        codes[k][row] = _CODE["corner_outlier"]
    del c_k, c_rows, c_frames, c_tags, inlier, corner_xy, corner_raw

    # pass 2: each task tag's accepted sightings on the table, for the teleport filter; how far
    # the accepted corner-tag points land from the rig's corners, with and without undistortion
    series: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = {}
    errors = _CornerErrors(corner_centres, study.require_rig().corner_tag_size_cm, camera)
    for k, chunk in enumerate(chunks):
        errors.add(chunk, np.isin(chunk.ids, sorted(corner_ids)) & (codes[k] == 0), segments,
                   raw_segments)
        rows = np.nonzero(np.isin(chunk.ids, sorted(task_ids)) & (codes[k] == 0))[0]
        if not len(rows):
            continue
        xy = to_table(segments, chunk.frames[rows], undistort(chunk.values[rows, CENTER], camera))
        for tag in np.unique(chunk.ids[rows]).tolist():
            sel = chunk.ids[rows] == tag
            series.setdefault(tag, []).append((chunk.frames[rows[sel]].astype(np.int32), xy[sel],
                                               np.full(int(sel.sum()), k, np.int32),
                                               rows[sel].astype(np.int32)))
    if not series:
        others = sorted(not_unknown - corner_ids)
        raise InputError(mcap_path, VIDEO_TOPIC,
                         f"none of task '{task}' tags {sorted(task_ids)} seen in {n_frames} frames"
                         + (f" (saw {others})" if others else " (is this the right task?)"))
    for tag in sorted(series):
        frames, xy, ks, rows = (np.concatenate(parts) for parts in zip(*series.pop(tag), strict=True))
        t_s = (frame_times[frames] - frame_times[0]) / 1e9   # frames are in order: chunks, then rows
        jump = teleports(t_s, xy, config.max_speed_cm_s, max_frames=config.max_teleport_frames)
        for k, row in zip(ks[jump], rows[jump], strict=True):
            codes[k][row] = _CODE["teleport"]

    quality = _quality(chunks, codes, n_frames, segments, stats, sorted(known), damage)
    quality["homography"].update(errors.as_dict())
    return DetectResult(chunks, tuple(codes), segments, quality, frame_times, participant, task, camera)


class _CornerErrors:
    """Sums of squared table distances of corner-tag points (`corner_tag_errors_cm`), for the
    homography used and, when the points were undistorted, for the one of the raw points."""

    def __init__(self, centres: dict[int, tuple[float, float]], size_cm: float,
                 camera: Intrinsics | None) -> None:
        self.centres, self.size_cm, self.camera = centres, size_cm, camera
        self.used = self.raw = 0.0
        self.n = 0

    def add(self, chunk: ChunkResult, selected: np.ndarray, segments: list[HomographySegment],
            raw_segments: list[HomographySegment] | None) -> None:
        if not selected.any():
            return
        frames, ids = chunk.frames[selected], chunk.ids[selected]
        pts = chunk.values[selected, :10].reshape(-1, 5, 2)   # cx, cy, then the four corners
        used = corner_tag_errors_cm(segments, frames, ids, undistort(pts, self.camera),
                                    self.centres, self.size_cm)
        self.used += float(np.sum(used ** 2))
        self.n += len(used)
        if raw_segments is not None:
            raw = corner_tag_errors_cm(raw_segments, frames, ids, pts, self.centres, self.size_cm)
            self.raw += float(np.sum(raw ** 2))

    def _rms(self, total: float) -> float:
        return round(float(np.sqrt(total / self.n)), 4) if self.n else 0.0

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"undistorted": self.camera is not None,
                               "reprojection_error_cm": self._rms(self.used)}
        if self.camera is not None:
            out["reprojection_error_cm_without_undistortion"] = self._rms(self.raw)
        return out


def _codes_of(reason: np.ndarray) -> np.ndarray:
    """Reason strings ('' accepted) -> indices into CODES."""
    out = np.zeros(len(reason), np.uint8)
    for k, r in enumerate(CODES[1:], start=1):
        out[reason == r] = k
    return out


def _id_range(ids: set[int]) -> str:
    lo, hi = min(ids), max(ids)
    return f"{lo}-{hi}" if sorted(ids) == list(range(lo, hi + 1)) else str(sorted(ids))


def _quality(chunks: Sequence[ChunkResult], codes: list[np.ndarray], n_frames: int,
             segments: list[HomographySegment], stats: list[Any], tags: list[int],
             damage: DecodeDamage) -> dict[str, Any]:
    reasons = np.zeros(len(CODES), np.int64)
    seen: dict[int, int] = {}    # accepted sightings per tag: one per frame (duplicates are rejected)
    rows = 0
    for chunk, code in zip(chunks, codes, strict=True):
        reasons += np.bincount(code, minlength=len(CODES))
        ids, counts = np.unique(chunk.ids[code == 0], return_counts=True)
        for tag, n in zip(ids.tolist(), counts.tolist(), strict=True):
            seen[tag] = seen.get(tag, 0) + n
        rows += len(code)
    return {
        "frames": int(n_frames),
        "detections": int(rows),
        "accepted": int(reasons[0]),
        "rejected": {r: int(reasons[_CODE[r]]) for r in REASONS},
        "visibility": {str(t): round(seen.get(t, 0) / n_frames, 4) for t in tags},
        "homography": {
            "segments": [s.as_dict() for s in segments],
            "bumps": sum(s.bumped for s in segments),
            "reprojection_error_px": round(max(s.reprojection_error_px for s in segments), 4),
        },
        "search": {"full_frame_passes": sum(s.full_passes for s in stats),
                   "roi_passes": sum(s.roi_passes for s in stats),
                   "reused_detections": sum(s.reused for s in stats),
                   "chunks": len(stats)},
        "video_damage": damage.as_dict(),
    }
