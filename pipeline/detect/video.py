"""Decode frame ranges of an ingested MCAP's video (Annex B samples) to grey images.

Every keyframe of the ingested stream carries its parameter sets, so a range
[start, stop) decodes from the last keyframe at or before `start`; earlier
messages are read but not decoded. A keyframe-aligned chunk (`ChunkFrames`)
seeks straight to its first message through the MCAP's chunk index, so a
worker reads only its own part of the file.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import av.error
import numpy as np
from mcap.reader import make_reader

from pipeline.io.annexb import is_keyframe
from pipeline.io.faults import checkpoint
from pipeline.io.layout import VIDEO_TOPIC
from pipeline.io.mcap_video import (
    MCAP_READ_ERRORS,
    iter_video_messages,
    iter_video_window,
    read_recording_metadata,
    unreadable,
)
from pipeline.model.errors import InputError

DECODERS = {"h264": "h264", "h265": "hevc"}


def video_frame_count(mcap_path: Path) -> int:
    """Number of /overhead/video messages; InputError if the channel is missing."""
    try:
        with open(mcap_path, "rb") as handle:
            summary = make_reader(handle).get_summary()
    except OSError as exc:
        raise InputError(mcap_path, None, f"cannot read MCAP ({exc.strerror})") from None
    except MCAP_READ_ERRORS as exc:  # what the mcap reader raises on corrupt files, and only that
        raise unreadable(mcap_path, exc) from None
    if summary is None:
        raise InputError(mcap_path, None, "MCAP has no summary (not finished writing?)")
    ids = [c.id for c in summary.channels.values() if c.topic == VIDEO_TOPIC]
    if not ids:
        raise InputError(mcap_path, None, "no /overhead/video channel; run `pipeline ingest` first")
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    return int(sum(counts.get(i, 0) for i in ids))


@dataclass
class DecodeDamage:
    """Frames decoding showed to be damaged (ingest does not decode, so it cannot see them):
    `undecodable` frames gave no picture (a blank one stands in), `concealed` ones came out
    repaired by the decoder (flagged corrupt) and are searched as they are."""

    undecodable: list[int] = field(default_factory=list)
    concealed: list[int] = field(default_factory=list)

    def as_dict(self, limit: int = 100) -> dict[str, Any]:
        return {"undecodable_frames": len(self.undecodable), "concealed_frames": len(self.concealed),
                "undecodable": self.undecodable[:limit], "concealed": self.concealed[:limit]}


def keyframe_index(mcap_path: Path) -> tuple[np.ndarray, np.ndarray, str]:
    """(log time ns (F,) int64, is keyframe (F,) bool, codec) of every video frame, in order.

    One pass over the file that parses no picture.
    """
    times: list[int] = []
    keys: list[bool] = []
    codec = None
    for index, (t_ns, message) in enumerate(iter_video_messages(mcap_path)):
        if codec is None:
            codec = _codec(mcap_path, message.format, index)
        times.append(t_ns)
        keys.append(is_keyframe(message.data, codec))
    return np.asarray(times, dtype=np.int64), np.asarray(keys, dtype=bool), codec or "h264"


@dataclass
class ChunkFrames:
    """Decoded frames [start, stop) of a keyframe-aligned chunk whose first frame is logged
    at `start_ns` and whose stop frame (excluded) at `stop_ns`.

    Iterate for (frame index, log time ns, grey image), one per frame as `decode_range`
    gives them (a flat grey stand-in for a frame the decoder gave no picture for);
    afterwards `times_ns` holds the log time of every frame of the chunk and `damage`
    the undecodable and concealed frames.
    """

    mcap_path: Path
    start: int
    stop: int
    start_ns: int
    stop_ns: int
    times_ns: list[int] = field(default_factory=list)
    damage: DecodeDamage = field(default_factory=DecodeDamage)

    def __iter__(self) -> Iterator[tuple[int, int, np.ndarray]]:
        path = Path(self.mcap_path)
        self.times_ns, self.damage = [], DecodeDamage()
        decoder = None
        codec = None
        times: dict[int, int] = {}
        blank = _Blank(path)
        index = self.start
        for t_ns, message in iter_video_window(path, self.start_ns, self.stop_ns):
            if codec is None:
                codec = _codec(path, message.format, index)
                if self.start > 0 and not is_keyframe(message.data, codec):
                    raise InputError(path, f"{VIDEO_TOPIC} frame {index}",
                                     "a detection chunk does not start at a keyframe "
                                     "(the file changed since the chunks were planned?)")
                decoder = av.CodecContext.create(DECODERS[codec], "r")
                decoder.thread_count = 1  # parallelism comes from chunks in separate processes
            self.times_ns.append(t_ns)
            times[index] = t_ns
            checkpoint("detect.frame", path.name)
            for frame in _decode(decoder, message.data, index):
                yield from _frames_up_to(frame, self.start, times, blank, self.damage)
            index += 1
        if index != self.stop:
            raise InputError(path, f"{VIDEO_TOPIC} frames {self.start}-{self.stop - 1}",
                             f"expected {self.stop - self.start} frames, read {index - self.start} "
                             "(the file changed since the chunks were planned?)")
        if decoder is not None:
            for frame in _decode(decoder, None, None):
                yield from _frames_up_to(frame, self.start, times, blank, self.damage)
        for i in sorted(times):  # frames that never came out
            self.damage.undecodable.append(i)
            yield i, times.pop(i), blank.image(None)


def _codec(path: Path, name: str, index: int) -> str:
    codec = name or "h264"
    if codec not in DECODERS:
        raise InputError(path, f"{VIDEO_TOPIC} frame {index}",
                         f"unsupported video format {codec!r} (expected h264 or h265)")
    return codec


def decode_range(mcap_path: Path, start: int = 0, stop: int | None = None, *,
                 damage: DecodeDamage | None = None) -> Iterator[tuple[int, int, np.ndarray]]:
    """(frame index, log time ns, grey image) for frames [start, stop), one per frame.

    The grey image is the decoder's luma plane (a view, valid until the next frame):
    no colour conversion, which would cost about as much as the decoding. A frame the
    decoder cannot decode comes out as a flat grey image of the video's size, so frame
    indices and times stay aligned; it is counted in `damage`, and so are frames the
    decoder flagged as concealed (damaged data, repaired from earlier frames).
    """
    damage = damage if damage is not None else DecodeDamage()
    pending: list[tuple[int, bytes]] = []  # since the last keyframe, before `start`
    decoder = None
    codec = None
    times: dict[int, int] = {}
    blank = _Blank(mcap_path)
    for index, (t_ns, message) in enumerate(iter_video_messages(mcap_path)):
        if stop is not None and index >= stop:
            break
        if codec is None:
            codec = _codec(mcap_path, message.format, index)
        if index < start:
            if is_keyframe(message.data, codec):
                pending = []
            pending.append((index, message.data))
            continue
        if decoder is None:
            decoder = av.CodecContext.create(DECODERS[codec], "r")
            decoder.thread_count = 1  # parallelism comes from chunks in separate processes
            for i, data in pending:
                _decode(decoder, data, i)  # reference frames before the range
            pending = []
        times[index] = t_ns
        checkpoint("detect.frame", mcap_path.name)
        for frame in _decode(decoder, message.data, index):
            yield from _frames_up_to(frame, start, times, blank, damage)
    if decoder is not None:
        for frame in _decode(decoder, None, None):
            yield from _frames_up_to(frame, start, times, blank, damage)
    for index in sorted(times):  # frames that never came out
        damage.undecodable.append(index)
        yield index, times.pop(index), blank.image(None)


class _Blank:
    """A flat grey luma image of the video's size (the last decoded frame's, or the metadata's).

    Grey, not black: the search compares a resting tag's crop after matching gains, and an
    all-zero crop matches anything at gain 0 (it would repeat the last detections)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.shape: tuple[int, int] | None = None

    def image(self, like: np.ndarray | None) -> np.ndarray:
        if like is not None:
            self.shape = like.shape[:2]
        if self.shape is None:
            meta = read_recording_metadata(self.path)
            if "width" not in meta or "height" not in meta:
                raise InputError(self.path, VIDEO_TOPIC, "no decodable frame and no frame size in "
                                 "the recording metadata")
            self.shape = (int(meta["height"]), int(meta["width"]))
        return np.full(self.shape, 128, np.uint8)


def _frames_up_to(frame: av.VideoFrame, start: int, times: dict[int, int], blank: _Blank,
                  damage: DecodeDamage) -> Iterator[tuple[int, int, np.ndarray]]:
    """`frame` (if in range), preceded by a blank for every earlier frame the decoder skipped."""
    if frame.pts < start:
        return
    gray = _luma(frame)
    for index in [i for i in times if i < frame.pts]:
        damage.undecodable.append(index)
        yield index, times.pop(index), blank.image(gray)
    if frame.is_corrupt:
        damage.concealed.append(int(frame.pts))
    blank.image(gray)
    yield frame.pts, times.pop(frame.pts), gray


def _decode(decoder: av.CodecContext, data: bytes | None, index: int | None) -> list[av.VideoFrame]:
    """Decoded frames (None flushes); an undecodable packet gives none (counted by the caller)."""
    packet = None
    if data is not None:
        packet = av.Packet(data)
        packet.pts = packet.dts = index
    try:
        return decoder.decode(packet)
    except av.error.FFmpegError:
        return []


def _luma(frame: av.VideoFrame) -> np.ndarray:
    if frame.format.name not in ("yuv420p", "yuvj420p", "yuv422p", "yuv444p", "gray"):
        return frame.to_ndarray(format="gray")
    plane = frame.planes[0]
    rows = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)
    return rows[:, :plane.width]
