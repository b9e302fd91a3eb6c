"""The video and its tag overlays in a review recording: the MCAP's H.264 samples as a
VideoStream, and each frame's tag outlines (accepted green, rejected red) as LineStrips2D."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import rerun as rr
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError

from pipeline.io.annexb import is_keyframe
from pipeline.io.mcap_video import iter_video_messages
from pipeline.model.errors import InputError
from pipeline.review.contents import (
    ACCEPTED_RGBA,
    FRAME,
    LINES,
    REJECTED_RGBA,
    VIDEO,
    Log,
    video_time_column,
)

CODECS = {"h264": rr.VideoCodec.H264, "h265": rr.VideoCodec.H265}
# Bounded chunks keep memory flat on long recordings and let the viewer load lazily.
VIDEO_CHUNK_BYTES = 8 * 1024 * 1024
VIDEO_CHUNK_SAMPLES = 600
TAG_CHUNK_FRAMES = 1800


# The Arrow types of Rerun's VideoSample (bytes) and LineStrip2D (list of [x, y]) components,
# declared here: tests/test_review.py checks them against what the SDK's public API produces.
VIDEO_SAMPLE_TYPE = pa.list_(pa.field("item", pa.uint8(), nullable=False))
POINT2D_TYPE = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
LINE_STRIP2D_TYPE = pa.list_(pa.field("item", POINT2D_TYPE, nullable=False))


@dataclass
class Video:
    """What the video pass learned: frame times, (samples,) int64 ns from the first frame."""

    times_ns: np.ndarray
    samples: int


@dataclass
class _Batch:
    times: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)
    keys: list[bool] = field(default_factory=list)
    size: int = 0

    def add(self, t_ns: int, data: bytes, key: bool) -> None:
        self.times.append(t_ns)
        self.data.append(data)
        self.keys.append(key)
        self.size += len(data)

    @property
    def full(self) -> bool:
        return self.size >= VIDEO_CHUNK_BYTES or len(self.data) >= VIDEO_CHUNK_SAMPLES



def _video_messages(mcap: Path) -> Iterator[tuple[int, Any]]:
    """The MCAP's video messages; anything unreadable is the user's file, so InputError."""
    try:
        yield from iter_video_messages(mcap)
    except (McapError, DecodeError, struct.error, EOFError, ValueError, OSError) as exc:
        raise InputError(mcap, None, f"not a readable video MCAP ({type(exc).__name__}: {exc})") from None


def log_video(log: Log, entity: str, mcap: Path) -> Video:
    """Log every video message as one VideoStream sample, in bounded send_columns batches."""
    times: list[int] = []
    batch = _Batch()
    codec = None
    t0 = 0
    for log_time, message in _video_messages(mcap):
        if codec is None:
            codec = _codec(message.format, mcap)
            log.log(entity, rr.VideoStream(codec=codec), VIDEO, static=True)
            t0 = log_time
        data = bytes(message.data)
        batch.add(log_time - t0, data, is_keyframe(data, message.format.lower() or "h264"))
        times.append(log_time - t0)
        if batch.full:
            _send_samples(log, entity, batch, len(times) - len(batch.data))
            batch = _Batch()
    if codec is None:
        raise InputError(mcap, None,
                         "no video messages (expected foxglove.CompressedVideo on /overhead/video)")
    if batch.data:
        _send_samples(log, entity, batch, len(times) - len(batch.data))
    return Video(np.asarray(times, dtype=np.int64), len(times))


def _codec(name: str, mcap: Path) -> rr.VideoCodec:
    codec = CODECS.get(name.lower())
    if codec is None:
        raise InputError(mcap, "/overhead/video",
                         f"unsupported video format '{name}' (expected h264 or h265)")
    return codec


def _send_samples(log: Log, entity: str, batch: _Batch, first_frame: int) -> None:
    # Build the Arrow list<uint8> directly from the bytes: no per-sample Python conversion.
    lengths = np.fromiter((len(d) for d in batch.data), dtype=np.int32, count=len(batch.data))
    offsets = np.concatenate(([0], np.cumsum(lengths, dtype=np.int32))).astype(np.int32)
    values = pa.array(np.frombuffer(b"".join(batch.data), dtype=np.uint8))
    samples = pa.ListArray.from_arrays(pa.array(offsets), values, type=VIDEO_SAMPLE_TYPE)
    frames = np.arange(first_frame, first_frame + len(batch.data))
    log.columns(entity, [video_time_column(batch.times), rr.TimeColumn(FRAME, sequence=frames)],
                rr.VideoStream.columns(sample=samples, is_keyframe=batch.keys), VIDEO)


# --------------------------------------------------------------------------- tags


def log_tags(log: Log, entity: str, detections: pd.DataFrame, video: Video | None,
              role: str, warnings: list[str]) -> None:
    """One row per video frame (empty where nothing was seen, so stale outlines clear)."""
    det = detections.sort_values(["frame", "tag_id"], kind="stable")
    frames = det["frame"].to_numpy(dtype=np.int64)
    if video is not None:
        keep = (frames >= 0) & (frames < video.samples)
        if not keep.all():
            warnings.append(f"{role}: {int((~keep).sum())} detections name frames outside the video; dropped")
            det, frames = det[keep], frames[keep]
        frame_index = np.arange(video.samples)
        times = video.times_ns
    else:
        frame_index, first = np.unique(frames, return_index=True)
        t_ns = det["t_ns"].to_numpy(dtype=np.int64)
        times = t_ns[first] - t_ns.min()  # no MCAP: times relative to the first detection
    counts = np.bincount(np.searchsorted(frame_index, frames), minlength=len(frame_index))
    strips = _strips(det["corners"])
    accepted = det["accepted"].to_numpy(dtype=bool)
    colors = np.where(accepted, ACCEPTED_RGBA, REJECTED_RGBA).astype(np.uint32)
    labels = _tag_labels(det, accepted)
    log.log(entity, rr.LineStrips2D.from_fields(show_labels=True, radii=-1.5), LINES, static=True)
    ends = np.concatenate(([0], np.cumsum(counts)))
    for lo in range(0, len(frame_index), TAG_CHUNK_FRAMES):
        hi = min(lo + TAG_CHUNK_FRAMES, len(frame_index))
        a, b = int(ends[lo]), int(ends[hi])
        columns = rr.LineStrips2D.columns(strips=strips[a:b], colors=colors[a:b], labels=labels[a:b])
        indexes = [video_time_column(times[lo:hi]), rr.TimeColumn(FRAME, sequence=frame_index[lo:hi])]
        log.columns(entity, indexes, columns.partition(counts[lo:hi]), LINES)


def _strips(corners: pd.Series) -> pa.Array:
    """Closed 5-point outlines as Arrow list<[f32; 2]>, built in one piece: one per detection,
    from its four (x, y) corners (any value that reshapes to (4, 2))."""
    xy = np.stack(corners.to_numpy()).astype(np.float32).reshape(-1, 4, 2)
    closed = np.concatenate([xy, xy[:, :1]], axis=1).reshape(-1)
    points = pa.FixedSizeListArray.from_arrays(pa.array(closed), type=POINT2D_TYPE)
    offsets = pa.array(np.arange(0, 5 * len(xy) + 1, 5, dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, points, type=LINE_STRIP2D_TYPE)


def _tag_labels(det: pd.DataFrame, accepted: np.ndarray) -> pa.Array:
    ids = det["tag_id"].astype("int64").astype(str).to_numpy(dtype=object)
    reasons = det["reject_reason"].astype(object).fillna("rejected").astype(str).to_numpy(dtype=object)
    labels = np.where(accepted, ids, ids + " ✗ " + reasons)
    return pa.array(labels.tolist(), type=pa.utf8())

