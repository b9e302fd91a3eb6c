"""The detect stage: AprilTags per video frame -> detections, table homography, quality.

`detect_recording` is pure (reads the MCAP, computes, writes nothing);
`write_detections` is the I/O edge (detections.parquet plus the `/tags/detections`
and `/tags/annotations` channels in the recording's MCAP).

Speed: the frame range is split at keyframes into chunks decoded and searched in
separate processes; within a chunk, full-frame detector passes run every
`full_frame_every` frames (sooner and more often while a tag is missing) and the
frames in between search only crops around the tracked tags, packed into one mosaic
per frame; a resting tag whose crop has not changed keeps its last detection
(`pipeline.detect.search`).
Rejections and the homography are computed afterwards on all rows together, so
the result does not depend on the number of workers except through the tracking
state restarting at each chunk.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import queue
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from google.protobuf.timestamp_pb2 import Timestamp

from pipeline.detect.homography import (
    HomographyParams,
    HomographySegment,
    NotEnoughCorners,
    estimate_segments,
    segment_index,
    to_table,
)
from pipeline.detect.search import (
    CENTER,
    CORNERS,
    CX,
    CY,
    FLOAT_COLS,
    MARGIN,
    SearchStats,
    TagSearch,
    make_detector,
)
from pipeline.detect.video import DecodeDamage, decode_range, video_frame_count
from pipeline.io.layout import ANNOTATIONS_TOPIC, DETECTIONS_METADATA, DETECTIONS_TOPIC, VIDEO_TOPIC
from pipeline.io.mcap_rewrite import json_channel, protobuf_channel, rewrite_mcap
from pipeline.io.tables import to_arrow, write_table
from pipeline.model.detector import DetectorConfig
from pipeline.model.errors import InputError
from pipeline.model.study import Study

PROGRESS_EVERY = 30
REASONS = ("unknown_id", "hamming", "low_margin", "duplicate", "corner_outlier", "teleport")

Progress = Callable[[int, int | None], None]


@dataclass(frozen=True)
class DetectResult:
    detections: pd.DataFrame                 # detections.parquet rows (accepted and rejected)
    homographies: list[HomographySegment]
    quality: dict[str, Any]
    frame_times_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    participant: str = ""
    task: str = ""


# --------------------------------------------------------------------------- chunk workers


@dataclass
class _Chunk:
    frames: np.ndarray     # frame index per detection
    ids: np.ndarray
    hamming: np.ndarray
    values: np.ndarray     # (N, FLOAT_COLS)
    times: np.ndarray      # t_ns per frame of the chunk, in order
    stats: SearchStats
    damage: DecodeDamage = field(default_factory=DecodeDamage)  # frames decoding found damaged


_PROGRESS_QUEUE: Any = None


def _init_worker(progress_queue: Any) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = progress_queue


def _detect_chunk(mcap_path: str, start: int, stop: int, config: DetectorConfig,
                  wanted: tuple[int, ...], report: Callable[[int], None] | None = None) -> _Chunk:
    """Decode and search frames [start, stop)."""
    c = config
    search = TagSearch(
        full=make_detector(c.quad_decimate, c.quad_sigma, c.refine_edges, sharpening=c.decode_sharpening,
                           threads=c.threads),
        roi=make_detector(c.quad_decimate, c.quad_sigma, c.refine_edges, sharpening=c.decode_sharpening,
                          threads=c.threads),
        wanted=frozenset(wanted), full_every=c.full_frame_every, roi_scale=c.roi_scale,
        roi_margin_px=c.roi_margin_px, max_motion_px=c.max_motion_px,
        mosaic_width=c.mosaic_width, min_full_gap=c.min_full_gap, lost_full_every=c.lost_full_every,
        reuse_max_diff=c.reuse_max_diff,
        reuse_max_hamming=c.max_hamming, reuse_min_margin=c.min_decision_margin)
    frames, ids, hamming, values, times = [], [], [], [], []
    done = 0
    damage = DecodeDamage()
    for index, t_ns, gray in decode_range(Path(mcap_path), start, stop, damage=damage):
        found = search.detect(gray, index)
        frames.append(np.full(len(found.ids), index, np.int64))
        ids.append(found.ids)
        hamming.append(found.hamming)
        values.append(found.values)
        times.append(t_ns)
        done += 1
        if done % PROGRESS_EVERY == 0:
            if report is not None:
                report(PROGRESS_EVERY)
            elif _PROGRESS_QUEUE is not None:
                _PROGRESS_QUEUE.put(PROGRESS_EVERY)
    rest = done % PROGRESS_EVERY
    if rest:
        if report is not None:
            report(rest)
        elif _PROGRESS_QUEUE is not None:
            _PROGRESS_QUEUE.put(rest)
    return _Chunk(np.concatenate(frames) if frames else np.zeros(0, np.int64),
                  np.concatenate(ids) if ids else np.zeros(0, np.int64),
                  np.concatenate(hamming) if hamming else np.zeros(0, np.int64),
                  np.concatenate(values) if values else np.zeros((0, FLOAT_COLS)),
                  np.asarray(times, dtype=np.int64), search.stats, damage)


def _chunk_or_error(mcap_path: str, start: int, stop: int, config: DetectorConfig,
                    wanted: tuple[int, ...]) -> _Chunk | tuple[str | None, str | None, str]:
    """`_detect_chunk` in a worker; an InputError comes back as its fields (it does not pickle)."""
    try:
        return _detect_chunk(mcap_path, start, stop, config, wanted)
    except InputError as exc:
        return exc.file, exc.where, exc.message


def _run_chunks(mcap_path: Path, n_frames: int, config: DetectorConfig, wanted: tuple[int, ...],
                workers: int, progress: Progress | None) -> list[_Chunk]:
    bounds = [round(k * n_frames / workers) for k in range(workers + 1)]
    done = 0

    def report(n: int) -> None:
        nonlocal done
        done += n
        if progress is not None:
            progress(done, n_frames)

    if workers <= 1 or n_frames < 2 * PROGRESS_EVERY:
        return [_detect_chunk(str(mcap_path), 0, n_frames, config, wanted, report)]
    # fork starts a worker in milliseconds (spawn re-imports numpy, cv2, av: ~1 s per worker)
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    progress_queue = ctx.Queue()
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(progress_queue,)) as pool:
        futures = [pool.submit(_chunk_or_error, str(mcap_path), bounds[k], bounds[k + 1], config, wanted)
                   for k in range(workers)]
        while not all(f.done() for f in futures):
            with contextlib.suppress(queue.Empty):
                report(progress_queue.get(timeout=0.2))
        results = [f.result() for f in futures]
    for result in results:
        if isinstance(result, tuple):
            raise InputError(*result)
    chunks = [r for r in results if isinstance(r, _Chunk)]
    while True:
        try:
            report(progress_queue.get_nowait())
        except queue.Empty:
            break
    return chunks


# --------------------------------------------------------------------------- rejection (pure)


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


# --------------------------------------------------------------------------- the stage


def homography_params(config: DetectorConfig) -> HomographyParams:
    return HomographyParams(inlier_px=config.inlier_px, bump_px=config.bump_px,
                            bump_min_frames=config.bump_min_frames, bump_min_tags=config.bump_min_tags)


def detect_recording(mcap_path: Path, study: Study, *, task: str, participant: str,
                     config: DetectorConfig | None = None, workers: int = 2,
                     progress: Progress | None = None) -> DetectResult:
    """Detect, track and vet every tag of one recording; reads the MCAP, writes nothing.

    `config` defaults to the study's `[detector]` table."""
    rig = study.require_rig()
    config = config or study.detector
    mcap_path = Path(mcap_path)
    rig_task = rig.for_task(task)
    n_frames = video_frame_count(mcap_path)
    if n_frames == 0:
        raise InputError(mcap_path, VIDEO_TOPIC, "the video channel has no frames")
    corner_ids = set(rig.corner_ids)
    task_ids = set(rig_task.tag_ids)
    known = corner_ids | task_ids
    chunks = _run_chunks(mcap_path, n_frames, config, tuple(sorted(known)), max(1, workers), progress)
    times = np.concatenate([c.times for c in chunks])
    frames = np.concatenate([c.frames for c in chunks])
    ids = np.concatenate([c.ids for c in chunks])
    hamming = np.concatenate([c.hamming for c in chunks])
    values = np.concatenate([c.values for c in chunks])
    stats = [c.stats for c in chunks]
    damage = DecodeDamage([i for c in chunks for i in c.damage.undecodable],
                          [i for c in chunks for i in c.damage.concealed])
    del chunks  # the concatenated copies are all that is needed from here on
    n_frames = len(times)
    margin = values[:, MARGIN]
    reason = classify(ids, hamming, margin, known=known, max_hamming=config.max_hamming,
                      min_margin=config.min_decision_margin)
    reason = mark_duplicates(frames, ids, margin, reason=reason)

    is_corner = np.isin(ids, sorted(corner_ids)) & (reason == "")
    corners = {c.id: c.center for c in rig.corners}
    try:
        segments, inlier = estimate_segments(frames[is_corner], ids[is_corner], values[is_corner, CENTER],
                                             corners=corners, n_frames=n_frames,
                                             params=homography_params(config))
    except NotEnoughCorners:
        seen = sorted(set(ids[is_corner].tolist()))
        lead = (f"only corner tags {seen} of {sorted(corner_ids)}" if seen
                else f"no corner tags {_id_range(corner_ids)}")
        raise InputError(mcap_path, VIDEO_TOPIC,
                         f"{lead} seen in {n_frames} frames: cannot compute the table homography") from None
    corner_rows = np.nonzero(is_corner)[0]
    reason[corner_rows[~inlier]] = "corner_outlier"

    table = to_table(segments, frames, values[:, CENTER])
    task_seen = np.isin(ids, sorted(task_ids)) & (reason == "")
    if not task_seen.any():
        others = sorted(set(ids[reason != "unknown_id"].tolist()) - corner_ids)
        raise InputError(mcap_path, VIDEO_TOPIC,
                         f"none of task '{task}' tags {sorted(task_ids)} seen in {n_frames} frames"
                         + (f" (saw {others})" if others else " (is this the right task?)"))
    t_s = (times[frames] - times[0]) / 1e9
    for tag in sorted(task_ids):
        rows = np.nonzero((ids == tag) & (reason == ""))[0]
        rows = rows[np.argsort(frames[rows], kind="stable")]
        jump = teleports(t_s[rows], table[rows], config.max_speed_cm_s, max_frames=config.max_teleport_frames)
        reason[rows[jump]] = "teleport"

    df = _frame(participant, task, frames, times, ids, values, hamming, table, reason)
    quality = _quality(df, n_frames, segments, stats, sorted(known))
    quality["video_damage"] = damage.as_dict()
    return DetectResult(df, segments, quality, times, participant, task)


def _id_range(ids: set[int]) -> str:
    lo, hi = min(ids), max(ids)
    return f"{lo}-{hi}" if sorted(ids) == list(range(lo, hi + 1)) else str(sorted(ids))


def _frame(participant: str, task: str, frames: np.ndarray, times: np.ndarray, ids: np.ndarray,
           values: np.ndarray, hamming: np.ndarray, table: np.ndarray,
           reason: np.ndarray) -> pd.DataFrame:
    order = np.lexsort((values[:, CX], ids, frames))
    accepted = reason[order] == ""
    return pd.DataFrame({
        "participant": participant,
        "task": task,
        "frame": frames[order].astype(np.int64),
        "t_ns": times[frames[order]].astype(np.int64),
        "tag_id": ids[order].astype(np.int64),
        "cx": values[order, CX],
        "cy": values[order, CY],
        "corners": list(values[order, CORNERS]),
        "decision_margin": values[order, MARGIN],
        "hamming": hamming[order].astype(np.int64),
        "table_x_cm": table[order, 0],
        "table_y_cm": table[order, 1],
        "accepted": accepted,
        "reject_reason": pd.Series(np.where(accepted, None, reason[order]), dtype=object),
    })


def _quality(df: pd.DataFrame, n_frames: int, segments: list[HomographySegment],
             stats: list[SearchStats], tags: list[int]) -> dict[str, Any]:
    accepted = df[df["accepted"]]
    per_tag = accepted.groupby("tag_id")["frame"].nunique()
    rejected = df.loc[~df["accepted"], "reject_reason"].value_counts()
    return {
        "frames": int(n_frames),
        "detections": int(len(df)),
        "accepted": int(len(accepted)),
        "rejected": {r: int(rejected.get(r, 0)) for r in REASONS},
        "visibility": {str(t): round(float(per_tag.get(t, 0)) / n_frames, 4) for t in tags},
        "homography": {
            "segments": [s.as_dict() for s in segments],
            "bumps": sum(s.bumped for s in segments),
            "reprojection_error_px": round(max(s.reprojection_error_px for s in segments), 4),
        },
        "search": {"full_frame_passes": sum(s.full_passes for s in stats),
                   "roi_passes": sum(s.roi_passes for s in stats),
                   "reused_detections": sum(s.reused for s in stats),
                   "chunks": len(stats)},
    }


# --------------------------------------------------------------------------- writing


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


@dataclass(frozen=True)
class _Det:
    """One detection, as plain Python values for the per-frame messages."""

    id: int
    corners: list[list[float]]
    cx: float
    cy: float
    margin: float
    hamming: int
    table: list[float] | None
    accepted: bool
    reason: str | None


def _per_frame(result: DetectResult) -> Iterator[tuple[int, int, list[_Det]]]:
    """(frame, t_ns, detections) for every frame, from column arrays (rows sorted by frame):
    no per-frame DataFrames, so a long recording streams out cheaply."""
    df = result.detections
    frames = df["frame"].to_numpy()
    ids, hamming = df["tag_id"].to_numpy(), df["hamming"].to_numpy()
    cx, cy, margin = df["cx"].to_numpy(), df["cy"].to_numpy(), df["decision_margin"].to_numpy()
    tx, ty = df["table_x_cm"].to_numpy(dtype=float), df["table_y_cm"].to_numpy(dtype=float)
    accepted, reason = df["accepted"].to_numpy(), df["reject_reason"].to_numpy()
    corners = df["corners"].to_numpy()
    n = len(result.frame_times_ns)
    bounds = np.searchsorted(frames, np.arange(n + 1))
    for frame in range(n):
        items = [_Det(int(ids[k]), np.asarray(corners[k], dtype=float).reshape(4, 2).round(3).tolist(),
                      float(cx[k]), float(cy[k]), float(margin[k]), int(hamming[k]),
                      None if np.isnan(tx[k]) else [float(tx[k]), float(ty[k])],
                      bool(accepted[k]), None if accepted[k] else str(reason[k]))
                 for k in range(bounds[frame], bounds[frame + 1])]
        yield frame, int(result.frame_times_ns[frame]), items


def detection_messages(result: DetectResult) -> Iterator[tuple[int, dict[str, Any]]]:
    """One `/tags/detections` message per frame (schemas/mcap/tag_detections.schema.json)."""
    which = segment_index(result.homographies, np.arange(len(result.frame_times_ns)))
    for frame, t_ns, items in _per_frame(result):
        detections = [{"id": d.id, "corners": d.corners, "center": [round(d.cx, 3), round(d.cy, 3)],
                       "decision_margin": round(d.margin, 3), "hamming": d.hamming,
                       "table_cm": d.table, "accepted": d.accepted, "reject_reason": d.reason}
                      for d in items]
        yield t_ns, {"timestamp": _stamp(t_ns), "frame": frame,
                     "homography_segment": int(which[frame]), "detections": detections}


_GREEN = Color(r=0.1, g=0.9, b=0.2, a=1.0)
_RED = Color(r=1.0, g=0.2, b=0.1, a=1.0)
_LABEL_BG = Color(r=0.0, g=0.0, b=0.0, a=0.6)
_WHITE = Color(r=1.0, g=1.0, b=1.0, a=1.0)


def annotation_messages(result: DetectResult) -> Iterator[tuple[int, ImageAnnotations]]:
    """One foxglove.ImageAnnotations per frame: tag outlines and id labels (rejected in red)."""
    for _frame, t_ns, items in _per_frame(result):
        stamp = Timestamp()
        stamp.FromNanoseconds(t_ns)
        message = ImageAnnotations()
        for d in items:
            colour = _GREEN if d.accepted else _RED
            message.points.append(PointsAnnotation(
                timestamp=stamp, type=PointsAnnotation.Type.LINE_LOOP,
                points=[Point2(x=x, y=y) for x, y in d.corners], outline_color=colour, thickness=2.0))
            message.texts.append(TextAnnotation(
                timestamp=stamp, position=Point2(x=d.cx, y=d.cy),
                text=str(d.id) if d.accepted else f"{d.id} {d.reason}", font_size=14.0,
                text_color=colour if d.accepted else _WHITE, background_color=_LABEL_BG))
        yield t_ns, message


def write_detections(mcap_path: Path, result: DetectResult, parquet_path: Path,
                     *, provenance: dict[str, Any]) -> None:
    """Both channels (and a summary record) into the MCAP, then detections.parquet; each atomic.

    The table is checked against its schema first, so the only failures after the MCAP
    rewrite are I/O errors.
    """
    to_arrow(result.detections, "detections")
    summary = {"participant": result.participant, "task": result.task,
               "frames": str(result.quality["frames"]),
               "homographies": json.dumps([s.as_dict() for s in result.homographies]),
               "rejected": json.dumps(result.quality["rejected"])}
    rewrite_mcap(mcap_path,
                 add=[json_channel(DETECTIONS_TOPIC, "tag_detections", detection_messages(result)),
                      protobuf_channel(ANNOTATIONS_TOPIC, ImageAnnotations, annotation_messages(result))],
                 metadata={DETECTIONS_METADATA: summary})
    write_table(result.detections, "detections", parquet_path, provenance=provenance)
