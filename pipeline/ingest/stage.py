"""Overhead video -> MCAP (foxglove.CompressedVideo) that opens in Foxglove and Rerun.

H.264/H.265 without B-frames is remuxed packet by packet into Annex B (no re-encode).
B-frame streams, MJPEG and numbered-image folders are transcoded once to H.264
without B-frames, because neither Foxglove nor Rerun plays B-frames.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import os
import re
import statistics
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import av.error
import cv2
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from pipeline import __version__
from pipeline.ingest.clip import ClipHead, HeadUndecodable
from pipeline.io.annexb import ParamSets, is_keyframe
from pipeline.io.atomic import atomic_path
from pipeline.io.faults import checkpoint
from pipeline.io.layout import CALIBRATION_TOPIC, PROVENANCE_METADATA, RECORDING_METADATA, VIDEO_TOPIC
from pipeline.io.provenance import sha256_file
from pipeline.model.errors import InputError
from pipeline.model.inputs import require_regular
from pipeline.model.session import Intrinsics

FRAME_ID = "overhead"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
REMUX_CODECS = {"h264": "h264", "hevc": "h265"}
TRANSCODE_CODECS = {"mjpeg"}
PROGRESS_EVERY = 10
TRANSCODE_PRESET, TRANSCODE_CRF = "ultrafast", "23"
TRANSCODE_THREADS = max(1, min(len(os.sched_getaffinity(0)), 8))
MIN_CHUNK_BYTES = 32 * 1024
MAX_CHUNK_BYTES = 8 * 1024 * 1024
NS = 1_000_000_000
JUMP_FRAMES, JUMP_MIN_S = 8, 0.25  # a timestamp jump worth a warning
_SALVAGE_NOTE = "kept the readable"

Progress = Callable[[int, int | None], None]


@dataclass(frozen=True)
class IngestResult:
    path: Path
    participant: str
    task: str
    frames: int
    duration_s: float
    codec: str           # "h264" | "h265" as written
    source_codec: str    # as read
    width: int
    height: int
    transcoded: bool
    transcode_reason: str | None
    source_bytes: int
    mcap_bytes: int
    warnings: tuple[str, ...]


@dataclass
class _Frame:
    """One encoded frame: time since the first frame, Annex B bytes, keyframe flag."""

    t_ns: int
    data: bytes
    key: bool
    duration_ns: int | None = None


@dataclass
class _Plan:
    """What we know about the source before writing the first frame."""

    source: Path
    source_codec: str
    codec: str
    width: int
    height: int
    expected_frames: int | None
    expected_duration_s: float | None
    bytes_per_s: float
    transcode_reason: str | None = None
    salvage: bool = False
    damage: _Damage | None = None  # remux: what was dropped
    clip_ns: tuple[int, int] | None = None  # [in, out) in ns from the video's first frame
    head_transcoded: int = 0  # clip: frames re-encoded from the in-point to the next keyframe
    image_gaps: list[tuple[int, int]] | None = None  # image folder: missing frame numbers
    restamped: list[_Restamp] | None = None  # frames whose timestamps went back or repeated


@dataclass(frozen=True)
class _Restamp:
    """A run of frames (write order, inclusive) re-stamped between their neighbours' times."""

    first: int
    last: int
    offset_s: float  # the first one's stamp minus its new time (< 0: it was early)
    repeated: bool  # the first one repeated the time of the frame before


class _NeedsTranscode(Exception):
    """Raised mid-remux when packets turn out to be reordered (B-frames)."""


# --------------------------------------------------------------------------- public API


def ingest_recording(source: Path, out_path: Path, *, participant: str, task: str,
                     start_time_ns: int | None = 0, intrinsics: Intrinsics | None = None,
                     image_fps: float = 30.0, salvage: bool = False,
                     clip: tuple[float, float] | None = None,
                     provenance: dict[str, Any] | None = None,
                     progress: Progress | None = None) -> IngestResult:
    """Write one recording's overhead video (file or image folder) to `out_path` as MCAP.

    `clip` = (in, out) seconds from the video's first frame keeps only the frames in
    [in, out) (pipeline/ingest/clip.py); timestamps stay start_time + time in the video.
    `start_time_ns` None (the manifest gives none): the video's creation time from its container
    metadata, else the file's modification time; the MCAP metadata says which (`start_time_source`).
    `provenance` (what the caller's up-to-date check compares) goes into the MCAP as the
    metadata record `provenance` ({"json": the record})."""
    extra = ({PROVENANCE_METADATA: {"json": json.dumps(provenance, sort_keys=True)}}
             if provenance is not None else {})
    source, out_path = Path(source), Path(out_path)
    if not source.exists():
        raise InputError(source, None, "file not found (expected a video file or image folder)")
    require_regular(source, folder_ok=True)  # FFmpeg would block on a FIFO, read /dev/zero forever
    warnings: list[str] = []
    start_time_ns, start_source = _start_time(source, start_time_ns)
    extra[START_METADATA] = {"start_time_source": start_source, "start_time_ns": str(start_time_ns)}
    with atomic_path(out_path) as tmp:
        if source.is_dir():
            plan, frames = _image_source(source, image_fps, salvage, warnings, clip)
            stats = _write_mcap(tmp, plan, frames, participant=participant, task=task,
                                start_time_ns=start_time_ns, extra=extra,
                                intrinsics=intrinsics, warnings=warnings, progress=progress)
        else:
            plan, stats = _ingest_file(source, tmp, participant, task, start_time_ns,
                                       intrinsics, salvage, warnings, progress, extra, clip)
    return IngestResult(
        path=out_path, participant=participant, task=task, frames=stats.frames,
        duration_s=stats.duration_s, codec=plan.codec, source_codec=plan.source_codec,
        width=plan.width, height=plan.height, transcoded=plan.transcode_reason is not None,
        transcode_reason=plan.transcode_reason, source_bytes=_source_bytes(source),
        mcap_bytes=out_path.stat().st_size, warnings=tuple(warnings))


START_METADATA = "start_time"  # the MCAP metadata record saying where the log times start from

# Container creation times at or before this are a writer's zero, not a recording's start.
_NOT_A_DATE_NS = 24 * 3600 * NS


def _start_time(source: Path, given: int | None) -> tuple[int, str]:
    """The wall-clock time of the video's time 0, and where it came from."""
    if given is not None:
        return given, "start_time given (session.toml)"
    if source.is_file():
        created = _creation_time_ns(source)
        if created is not None:
            return created, "video creation_time"
    return source.stat().st_mtime_ns, "file modification time"


def _creation_time_ns(source: Path) -> int | None:
    """`creation_time` of the container (or of its video stream), when it is a real date."""
    try:
        with av.open(str(source), "r") as container:
            tags = [container.metadata, *(s.metadata for s in container.streams.video)]
    except (av.error.FFmpegError, UnicodeDecodeError, OSError):
        return None  # reading it properly reports the damage, later
    for found in (t.get("creation_time") for t in tags):
        try:
            moment = dt.datetime.fromisoformat(str(found).replace("Z", "+00:00"))
        except ValueError:
            continue
        if moment.tzinfo is None:
            moment = moment.replace(tzinfo=dt.UTC)  # ffmpeg writes UTC
        ns = int(moment.timestamp()) * NS + moment.microsecond * 1000
        if ns > _NOT_A_DATE_NS:
            return ns
    return None


# --------------------------------------------------------------------------- video files


def _ingest_file(source: Path, tmp: Path, participant: str, task: str, start_time_ns: int,
                 intrinsics: Intrinsics | None, salvage: bool, warnings: list[str],
                 progress: Progress | None, extra: dict[str, dict[str, str]],
                 clip: tuple[float, float] | None) -> tuple[_Plan, _WriteStats]:
    """Remux if possible; fall back to one transcode when B-frames appear mid-stream."""
    with _open_container(source) as container:
        plan = _plan_file(source, container)
        plan.salvage = salvage
        _apply_clip(plan, clip)
        if plan.transcode_reason is None:
            try:
                frames = _remux_frames(source, container, plan, salvage, warnings)
                stats = _write_mcap(tmp, plan, frames, participant=participant, task=task,
                                    start_time_ns=start_time_ns, extra=extra,
                                    intrinsics=intrinsics, warnings=warnings, progress=progress)
                return plan, stats
            except _NeedsTranscode as reason:
                plan.transcode_reason = str(reason)
                plan.codec, plan.damage, plan.head_transcoded = "h264", None, 0
    warnings.clear()
    with _open_container(source) as container:
        decoded = _in_clip(_decode_frames(source, container, salvage, warnings), plan.clip_ns)
        frames = _encode_h264(decoded, plan)
        stats = _write_mcap(tmp, plan, frames, participant=participant, task=task,
                            start_time_ns=start_time_ns, extra=extra,
                            intrinsics=intrinsics, warnings=warnings, progress=progress)
    return plan, stats


def _open_container(source: Path) -> av.container.InputContainer:
    try:
        container = av.open(str(source), "r")
    except (av.error.FFmpegError, UnicodeDecodeError) as exc:
        raise InputError(source, "container",
                         f"not a readable video (expected mp4/mkv/avi): {exc}") from None
    if not container.streams.video:
        container.close()
        raise InputError(source, "container", "no video stream found")
    return container


def _plan_file(source: Path, container: av.container.InputContainer) -> _Plan:
    stream = container.streams.video[0]
    ctx = stream.codec_context
    name = ctx.name
    if name not in REMUX_CODECS and name not in TRANSCODE_CODECS:
        raise InputError(source, f"stream {stream.index}",
                         f"unsupported codec {name!r} (expected H.264, H.265 or MJPEG)")
    if not ctx.width or not ctx.height:
        raise InputError(source, f"stream {stream.index}", "video stream has no frame size")
    duration = _container_duration(container, stream)
    size = source.stat().st_size
    bitrate = stream.bit_rate or container.bit_rate or (size * 8 / duration if duration else 0)
    reason = None
    if name in TRANSCODE_CODECS:
        reason = f"{name} is not playable in Foxglove/Rerun"
    elif ctx.has_b_frames:
        reason = "stream has B-frames (not playable in Foxglove/Rerun)"
    return _Plan(source=source, source_codec=name,
                 codec=REMUX_CODECS.get(name, "h264") if reason is None else "h264",
                 width=ctx.width, height=ctx.height,
                 expected_frames=stream.frames or None, expected_duration_s=duration,
                 bytes_per_s=(bitrate or 8_000_000) / 8, transcode_reason=reason)


def _apply_clip(plan: _Plan, clip: tuple[float, float] | None) -> None:
    """Check a clip against the video's length; what the container says now applies to it."""
    if clip is None:
        return
    start, end = clip
    length = plan.expected_duration_s
    frame = 1 / _nominal_fps(plan)
    if length is not None and start >= length:
        raise InputError(plan.source, "clip", f"starts at {start:.3f} s, after the end of the video "
                         f"({length:.3f} s)")
    if length is not None and end > length + frame:
        raise InputError(plan.source, "clip", f"ends at {end:.3f} s, after the end of the video "
                         f"({length:.3f} s)")
    plan.clip_ns = (round(start * NS), round(end * NS))
    plan.expected_frames = None
    plan.expected_duration_s = (min(end, length) if length is not None else end) - start


def _in_clip(frames: Iterator[tuple[int, av.VideoFrame]],
             clip_ns: tuple[int, int] | None) -> Iterator[tuple[int, av.VideoFrame]]:
    """Decoded frames within [in, out) (all of them without a clip); stops at the out-point."""
    for t_ns, frame in frames:
        if clip_ns is not None and t_ns >= clip_ns[1]:
            return
        if clip_ns is None or t_ns >= clip_ns[0]:
            yield t_ns, frame


def _container_duration(container: av.container.InputContainer,
                        stream: av.VideoStream) -> float | None:
    if stream.duration and stream.time_base:
        return float(stream.duration * stream.time_base)
    if container.duration:
        return container.duration / 1_000_000
    return None


def _ns(ticks: int, time_base: Fraction) -> int:
    """Ticks in `time_base` units to integer nanoseconds (exact rational, then rounded)."""
    return round(ticks * time_base * NS)


def _remux_frames(source: Path, container: av.container.InputContainer, plan: _Plan,
                  salvage: bool, warnings: list[str]) -> Iterator[_Frame]:
    """Demux, convert to Annex B, and ensure parameter sets precede every keyframe.

    A packet the demuxer or the bitstream filter cannot read is damage: without `salvage`
    an InputError; with it, the packet and every frame up to the next keyframe (they may
    refer to it) are dropped and the remux resumes there. Nothing is decoded here: damage
    that only decoding shows is left to detect, which decodes anyway. With a clip, packets
    before the in-point are only kept from the last keyframe on (for `ClipHead`), and the
    stream stops at the out-point.
    """
    stream = container.streams.video[0]
    name = stream.codec_context.name
    bsf = av.BitStreamFilterContext(f"{name}_mp4toannexb", stream)
    params = ParamSets(plan.codec, stream.codec_context.extradata)
    time_base = stream.time_base
    damage = plan.damage = _Damage(source, salvage, warnings)
    clip_in, clip_out = plan.clip_ns or (0, math.inf)
    head = ClipHead(plan.codec, plan.width, plan.height) if plan.clip_ns else None
    first: int | None = None
    last = -math.inf
    for index, packet, problem in _demux(source, container, stream, salvage, warnings):
        ticks = packet.pts if packet.pts is not None else packet.dts
        if ticks is None:
            _fail_or_warn(source, f"frame {index}", "packet without timestamp", salvage,
                          warnings)
            return
        if ticks < last:
            raise _NeedsTranscode("packets are reordered (B-frames, or timestamps that go back), "
                                  "not playable in Foxglove/Rerun")
        last = ticks
        first = ticks if first is None else first
        t_ns = _ns(ticks - first, time_base)
        if t_ns >= clip_out:
            break
        data, key = None, False
        if problem is None:
            try:
                filtered = bsf.filter(packet)
            except av.error.FFmpegError as exc:
                problem = f"corrupt packet: {exc.strerror or exc}"
                bsf = av.BitStreamFilterContext(f"{name}_mp4toannexb", stream)
            else:
                [out] = filtered  # mp4toannexb: one packet out per packet in
                data = params.ensure(bytes(out)) if out.is_keyframe else bytes(out)
                # a random-access picture (IDR/IRAP), not just what the container flags
                key = bool(out.is_keyframe) and is_keyframe(data, plan.codec)
                duration = _ns(out.duration, time_base) if out.duration else None
        if t_ns < clip_in:  # before the clip: only the in-point's GOP is kept, to decode its head
            if head is not None and data is not None:
                head.before_in(data, key)
            elif head is not None:
                head.damaged_before_in()
            continue
        if head is not None and (head.frames or (data is not None and not key and not damage.open)):
            if data is not None and not key:
                head.add(t_ns, data)  # from the in-point up to the next keyframe: re-encoded
                continue
            yield from _head_frames(head, plan, damage, index - len(head.frames))
        head = None
        if data is None:
            damage.hit(index, t_ns, problem or "unreadable packet")
            continue
        if damage.open and not damage.resumes(index, t_ns, key):
            continue
        yield _Frame(t_ns, data, key, duration)
    if head is not None and head.frames:
        yield from _head_frames(head, plan, damage, index + 1 - len(head.frames))
    damage.finish()


def _head_frames(head: ClipHead, plan: _Plan, damage: _Damage, first: int) -> Iterator[_Frame]:
    """The clip's re-encoded first frames (`first`: the index of the first); if their GOP is
    damaged, that is damage too."""
    try:
        encoded = head.encode()
    except HeadUndecodable as exc:
        for k, (t, _) in enumerate(head.frames):
            damage.hit(first + k, t, str(exc))
        return
    plan.head_transcoded = len(encoded)
    for t, data in encoded:
        yield _Frame(t, data, is_keyframe(data, plan.codec))


class _Damage:
    """Damaged stretches of a remuxed source, as they are found (salvage) or the error."""

    def __init__(self, source: Path, salvage: bool, warnings: list[str]) -> None:
        self.source, self.salvage, self.warnings = source, salvage, warnings
        self.ranges: list[tuple[float, float | None]] = []  # seconds from the first frame
        self.dropped = 0
        self.open: tuple[int, int, str] | None = None  # first frame, its t_ns, why

    def hit(self, index: int, t_ns: int, problem: str) -> None:
        where = f"frame {index} ({t_ns / NS:.3f} s)"
        if not self.salvage:
            raise InputError(self.source, where, f"{problem}; --salvage keeps the readable parts")
        if self.open is None:
            self.open = (index, t_ns, problem)
        self.dropped += 1

    def resumes(self, index: int, t_ns: int, keyframe: bool) -> bool:
        """After damage, a frame is kept only from the next keyframe on."""
        if not keyframe:
            self.dropped += 1
            return False
        assert self.open is not None
        first, start, problem = self.open
        count = index - first
        self.warnings.append(
            f"{self.source.name}: frames {first}-{index - 1} ({start / NS:.3f}-{t_ns / NS:.3f} s) "
            f"damaged ({problem}): dropped {count} frames, resumed at the keyframe at "
            f"{t_ns / NS:.3f} s; {_SALVAGE_NOTE} parts")
        self.ranges.append((start / NS, t_ns / NS))
        self.open = None
        return True

    def finish(self) -> None:
        if self.open is None:
            return
        first, start, problem = self.open
        self.warnings.append(f"{self.source.name}: frames {first}- ({start / NS:.3f} s to the end) damaged "
                             f"({problem}): dropped {self.dropped} frames; {_SALVAGE_NOTE} prefix")
        self.ranges.append((start / NS, None))
        self.open = None


def _demux(source: Path, container: av.container.InputContainer, stream: av.VideoStream,
           salvage: bool, warnings: list[str]) -> Iterator[tuple[int, av.Packet, str | None]]:
    """(frame index, packet, problem) for packets with data; `problem` names a corrupt or
    cut-off packet. A read error ends the stream."""
    index = 0
    packets = container.demux(stream)
    while True:
        try:
            packet = next(packets)
        except StopIteration:
            return
        except av.error.FFmpegError as exc:
            _fail_or_warn(source, f"frame {index}", f"unreadable packet ({exc})", salvage,
                          warnings)
            return
        if packet.size == 0:
            continue
        yield index, packet, "corrupt or cut-off packet" if packet.is_corrupt else None
        index += 1


def _fail_or_warn(source: Path, where: str, message: str, salvage: bool,
                  warnings: list[str]) -> None:
    if not salvage:
        raise InputError(source, where, message)
    warnings.append(f"{source.name}: {where}: {message}; {_SALVAGE_NOTE} prefix")


# --------------------------------------------------------------------------- transcoding


def _decode_frames(source: Path, container: av.container.InputContainer, salvage: bool,
                   warnings: list[str]) -> Iterator[tuple[int, av.VideoFrame]]:
    """Decoded frames in presentation order with time since the first frame (ns)."""
    stream = container.streams.video[0]
    stream.thread_type = "AUTO"
    first: int | None = None
    index = 0
    for _, packet, problem in _demux(source, container, stream, salvage, warnings):
        if problem is not None:
            _fail_or_warn(source, f"frame {index}", problem, salvage, warnings)
            return
        try:
            frames = packet.decode()
        except av.error.FFmpegError as exc:
            _fail_or_warn(source, f"frame {index}", f"undecodable ({exc})", salvage, warnings)
            return
        for frame in frames:
            ticks = frame.pts if frame.pts is not None else index
            first = ticks if first is None else first
            yield _ns(ticks - first, frame.time_base or stream.time_base), frame
            index += 1
    try:
        for frame in stream.codec_context.decode(None):
            ticks = frame.pts if frame.pts is not None else index
            yield _ns(ticks - (first or 0), frame.time_base or stream.time_base), frame
    except av.error.FFmpegError as exc:
        _fail_or_warn(source, "end of stream", f"undecodable ({exc})", salvage, warnings)


def _encode_h264(frames: Iterator[tuple[int, av.VideoFrame]], plan: _Plan,
                 fps: float | None = None) -> Iterator[_Frame]:
    """Encode to H.264 (libx264, no B-frames, keyframe each second, SPS/PPS on each)."""
    rate = Fraction(fps or _nominal_fps(plan)).limit_denominator(1001)
    width, height = plan.width - plan.width % 2, plan.height - plan.height % 2
    encoder = av.CodecContext.create("libx264", "w")
    encoder.width, encoder.height, encoder.pix_fmt = width, height, "yuv420p"
    encoder.time_base = 1 / rate
    encoder.framerate = rate
    keyint = max(1, round(rate))
    # ultrafast at CRF 23 (the simulator's own settings): veryfast took 3.5x the CPU of decoding
    # a 4K source and, with its lookahead and 3 frame threads, 600 MB; this is ~1.4x, ~350 MB
    # (docs/ingest.md#transcoding). Frame threads, one per core: x264 runs beside the decoder's.
    encoder.thread_type, encoder.thread_count = "FRAME", TRANSCODE_THREADS
    encoder.options = {"preset": TRANSCODE_PRESET, "crf": TRANSCODE_CRF, "bf": "0", "g": str(keyint),
                       "x264-params": f"repeat-headers=1:keyint={keyint}:bframes=0"}
    params = ParamSets("h264", None)
    pending: deque[int] = deque()
    # The encoder's pts are just frame numbers; real timestamps ride alongside in order,
    # which holds because there are no B-frames (output order == input order).
    for index, (t_ns, frame) in enumerate(frames):
        pending.append(t_ns)
        image = frame.reformat(width=width, height=height, format="yuv420p")
        image.pts, image.time_base = index, encoder.time_base
        yield from _packets_out(encoder.encode(image), pending, params)
    yield from _packets_out(encoder.encode(None), pending, params)


def _packets_out(packets: list[av.Packet], pending: deque[int],
                 params: ParamSets) -> Iterator[_Frame]:
    for packet in packets:
        data = bytes(packet)
        yield _Frame(pending.popleft(), params.ensure(data) if packet.is_keyframe else data,
                     packet.is_keyframe)


def _nominal_fps(plan: _Plan) -> float:
    """Frame rate for the encoder's rate control only; timestamps come from PTS."""
    if plan.expected_frames and plan.expected_duration_s:
        return max(1.0, plan.expected_frames / plan.expected_duration_s)
    return 30.0


# --------------------------------------------------------------------------- image folders


def _image_source(folder: Path, fps: float, salvage: bool, warnings: list[str],
                  clip: tuple[float, float] | None) -> tuple[_Plan, Iterator[_Frame]]:
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(folder, None, f"image frame rate must be positive, got {fps}")
    numbered = numbered_image_frames(folder)
    files = [path for _, path in numbered]
    first = cv2.imread(str(files[0]), cv2.IMREAD_COLOR)
    if first is None:
        raise InputError(files[0], "frame 0", "unreadable image (expected png/jpg)")
    height, width = first.shape[:2]
    # The number gives the time (frame n at (n - first) / fps): a gap keeps the later frames
    # where they were taken, and is reported, rather than pulling them early.
    span = numbered[-1][0] - numbered[0][0] + 1
    gaps = image_gaps([n for n, _ in numbered])
    if gaps:
        missing = sum(b - a + 1 for a, b in gaps)
        warnings.append(f"{folder.name}: {missing} frame{'s' * (missing != 1)} missing "
                        f"({_frame_ranges(gaps)}): later frames keep their times (frame n at "
                        f"{'n' if not numbered[0][0] else f'(n - {numbered[0][0]})'} / fps)")
    plan = _Plan(source=folder, source_codec=f"images/{files[0].suffix.lower().lstrip('.')}",
                 codec="h264", width=width, height=height, expected_frames=len(files),
                 expected_duration_s=span / fps, bytes_per_s=_source_bytes(folder) /
                 max(span / fps, 1e-9), transcode_reason="image sequence",
                 salvage=salvage, image_gaps=gaps)
    _apply_clip(plan, clip)
    frames = _in_clip(_read_images(numbered, width, height, fps, salvage, warnings), plan.clip_ns)
    return plan, _encode_h264(frames, plan, fps)


def numbered_images(folder: Path) -> list[Path]:
    """png/jpg files in `folder`, sorted by the last number in the name (frame_2 < frame_10)."""
    return [path for _, path in numbered_image_frames(folder)]


def numbered_image_frames(folder: Path) -> list[tuple[int, Path]]:
    """(frame number, path) of the png/jpg files in `folder`, by number; the number is the last
    one in the name, and two images with one number are refused (they would share a time)."""
    images = [p for p in folder.iterdir() if not p.is_dir() and p.suffix.lower() in IMAGE_SUFFIXES]
    for path in images:
        require_regular(path)  # a FIFO named frame7.png is refused, not skipped or waited on
    if not images:
        raise InputError(folder, None, "no images found (expected numbered .png/.jpg files)")
    keyed = []
    for path in images:
        numbers = re.findall(r"\d+", path.stem)
        if not numbers:
            raise InputError(path, None, "image name has no frame number")
        keyed.append((int(numbers[-1]), path.name, path))
    keyed.sort()
    for (n, a, _), (m, b, _) in zip(keyed, keyed[1:], strict=False):
        if n == m:
            raise InputError(folder, f"frame {n}", f"two images have this frame number ({a}, {b})")
    return [(n, path) for n, _, path in keyed]


def image_gaps(numbers: list[int]) -> list[tuple[int, int]]:
    """Missing frame numbers between the first and the last, as inclusive (first, last) ranges."""
    return [(a + 1, b - 1) for a, b in zip(numbers, numbers[1:], strict=False) if b - a > 1]


def _frame_ranges(ranges: list[tuple[int, int]]) -> str:
    return ", ".join(f"frame {a}" if a == b else f"frames {a}-{b}" for a, b in ranges)


def _read_images(numbered: list[tuple[int, Path]], width: int, height: int, fps: float,
                 salvage: bool, warnings: list[str]) -> Iterator[tuple[int, av.VideoFrame]]:
    origin = numbered[0][0]
    for number, path in numbered:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape[:2] != (height, width):
            problem = ("unreadable image" if bgr is None
                       else f"image is {bgr.shape[1]}x{bgr.shape[0]}, expected {width}x{height}")
            _fail_or_warn(path, f"frame {number - origin}", problem, salvage, warnings)
            return
        yield round((number - origin) * NS / fps), av.VideoFrame.from_ndarray(bgr, format="bgr24")


# --------------------------------------------------------------------------- MCAP writing


@dataclass
class _WriteStats:
    frames: int
    duration_s: float
    salvaged: bool


def _write_mcap(tmp: Path, plan: _Plan, frames: Iterator[_Frame], *, participant: str,
                task: str, start_time_ns: int, intrinsics: Intrinsics | None,
                warnings: list[str], progress: Progress | None,
                extra: dict[str, dict[str, str]] | None = None) -> _WriteStats:
    """Stream frames into an MCAP at `tmp`, flushing a chunk about every second of video."""
    frames = _in_order(frames, plan, warnings)
    with open(tmp, "wb") as handle:
        writer = Writer(handle, chunk_size=_chunk_bytes(plan), compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"assembly-pipeline {__version__}")
        video = writer.register_channel(VIDEO_TOPIC, "protobuf",
                                        register_schema(writer, CompressedVideo))
        if intrinsics is not None:
            _write_calibration(writer, intrinsics, plan, start_time_ns + (plan.clip_ns or (0, 0))[0])
        count, last_t, gaps, flushed_at, last_dur = 0, 0, [], -math.inf, None
        first_t = 0
        for frame in frames:
            stamp = start_time_ns + frame.t_ns
            message = CompressedVideo(timestamp=_timestamp(stamp), frame_id=FRAME_ID,
                                      data=frame.data, format=plan.codec)
            writer.add_message(video, log_time=stamp, publish_time=stamp,
                               data=message.SerializeToString(), sequence=count)
            checkpoint("ingest.frame", f"{participant}/{task}")
            if count:
                gaps.append(frame.t_ns - last_t)
            else:
                first_t = frame.t_ns
            count, last_t, last_dur = count + 1, frame.t_ns, frame.duration_ns
            # Bound what a crash can lose: close the chunk after ~1 s of video.
            if frame.t_ns - flushed_at >= NS:
                writer.flush()
                flushed_at = frame.t_ns
            if progress is not None and count % PROGRESS_EVERY == 0:
                progress(count, plan.expected_frames)
        if count == 0:
            raise InputError(plan.source, "frame 0", "no readable video frames")
        duration_s = (last_t - first_t + (last_dur or _typical_gap(gaps))) / NS
        warnings.extend(_jumps(plan, first_t, gaps))
        dropped = plan.damage.dropped if plan.damage else 0
        _check_against_container(plan, count + dropped, duration_s, warnings)
        salvaged = any(_SALVAGE_NOTE in w for w in warnings)
        writer.add_metadata(RECORDING_METADATA, _metadata(plan, participant, task, count,
                                                     duration_s, salvaged, start_time_ns, first_t))
        for name, record in (extra or {}).items():
            writer.add_metadata(name, record)
        writer.finish()
    if progress is not None:
        progress(count, plan.expected_frames)
    return _WriteStats(count, duration_s, salvaged)


MAX_HELD_FRAMES = 600  # how long a run of backward timestamps may be and still be repaired


def _in_order(frames: Iterator[_Frame], plan: _Plan, warnings: list[str]) -> Iterator[_Frame]:
    """Frames (in the order they are presented) with strictly increasing times.

    A frame whose time is not after the last one written (a timestamp that went back, or
    repeated), and a lone frame stamped later than the frame after it, is held and re-stamped
    evenly between the frames around it once time moves on: frames 40-49 stamped 1.2 s early
    come back to where 39 and 50 put them. A run whose neighbours leave less than half a
    frame gap for each of its frames (a forward jump, not a backward one) cannot be placed
    honestly, and neither can one longer than MAX_HELD_FRAMES: an InputError naming the frame.
    Each repair is a warning and the `restamped_frames` metadata."""
    plan.restamped = []
    held: list[tuple[int, _Frame]] = []  # (index, frame) waiting for time to move past them
    recent: deque[int] = deque(maxlen=32)  # the last in-order frame gaps
    nominal = round(NS / _nominal_fps(plan))
    last: int | None = None  # time of the last frame written
    ahead: tuple[int, _Frame] | None = None  # one frame of lookahead (a lone frame stamped late)

    def typical() -> int:
        return int(statistics.median(recent)) if recent else nominal

    def release(until: int | None) -> Iterator[_Frame]:
        """The held run, spread evenly from `last` to `until` (None: the end, a typical gap apart)."""
        assert last is not None
        step = typical() if until is None else (until - last) / (len(held) + 1)
        first, frame = held[0]
        if step < typical() / 2:
            raise InputError(plan.source, f"frame {first} ({frame.t_ns / NS:.3f} s)",
                             f"timestamps go back {max(0, last - frame.t_ns) / NS:.3f} s after "
                             f"{last / NS:.3f} s and leave no room to re-stamp {len(held)} frames "
                             f"in order (the video's timestamps are damaged)")
        stamped = frame.t_ns
        for k, (_, one) in enumerate(held, start=1):
            one.t_ns = last + round(k * step)
        plan.restamped.append(_Restamp(first, held[-1][0], (stamped - frame.t_ns) / NS, stamped == last))
        for _, one in held:
            yield one
        held.clear()

    def place(index: int, frame: _Frame) -> Iterator[_Frame]:
        nonlocal last
        if last is not None and frame.t_ns <= last:
            held.append((index, frame))
            if len(held) > MAX_HELD_FRAMES:
                first, one = held[0]
                raise InputError(plan.source, f"frame {first} ({one.t_ns / NS:.3f} s)",
                                 f"timestamps go back {(last - one.t_ns) / NS:.3f} s and stay "
                                 f"behind for more than {MAX_HELD_FRAMES} frames")
            return
        if held:
            yield from release(frame.t_ns)
        elif last is not None:
            recent.append(frame.t_ns - last)
        last = frame.t_ns
        yield frame

    for index, frame in enumerate(frames):
        if ahead is not None:
            before, candidate = ahead
            if (last is not None and not held and last < frame.t_ns < candidate.t_ns
                    and candidate.t_ns - last > 2 * typical()):
                held.append(ahead)  # a lone frame stamped too late: placed between its neighbours
            else:
                yield from place(before, candidate)
        ahead = (index, frame)
    if ahead is not None:
        yield from place(*ahead)
    if held:
        yield from release(None)
    if plan.restamped:
        for run in plan.restamped:
            span = f"frame {run.first}" if run.first == run.last else f"frames {run.first}-{run.last}"
            how = ("repeated the frame before's" if run.repeated
                   else f"{abs(run.offset_s):.3f} s {'early' if run.offset_s < 0 else 'late'}")
            warnings.append(f"{plan.source.name}: {span}: timestamps out of order ({how}); "
                            f"re-stamped in order between the frames around them")


def _chunk_bytes(plan: _Plan) -> int:
    """About one second of video per chunk (the time-based flush is the primary bound)."""
    return int(min(MAX_CHUNK_BYTES, max(MIN_CHUNK_BYTES, plan.bytes_per_s)))


def _typical_gap(gaps: list[int]) -> int:
    return int(statistics.median(gaps)) if gaps else 0


def _jumps(plan: _Plan, first_t: int, gaps: list[int]) -> list[str]:
    """Timestamp jumps of more than JUMP_FRAMES typical frame gaps (and JUMP_MIN_S), not already
    reported as damage: some demuxers (Matroska) skip damaged blocks without an error."""
    if plan.image_gaps is not None:
        return []  # an image folder's gaps are known by number, and reported as such
    typical = _typical_gap(gaps)
    dropped = plan.damage.ranges if plan.damage else []
    out, t = [], first_t
    for gap in gaps:
        start, t = t, t + gap
        if gap > max(JUMP_FRAMES * typical, JUMP_MIN_S * NS) and not any(
                abs(end * NS - t) < typical for _, end in dropped if end is not None):
            out.append(f"{plan.source.name}: timestamps jump from {start / NS:.3f} s to {t / NS:.3f} s "
                       f"(typical frame gap {typical / NS:.3f} s): frames missing or damaged?")
    return out


def _timestamp(ns: int) -> Timestamp:
    stamp = Timestamp()
    stamp.FromNanoseconds(ns)
    return stamp


def _check_against_container(plan: _Plan, count: int, duration_s: float,
                             warnings: list[str]) -> None:
    """The container's frame count/duration, when it states them, must match what we read."""
    expected, want = plan.expected_frames, plan.expected_duration_s
    if expected and count != expected:
        short, message = count < expected, f"read {count} frames, container says {expected}"
    elif want and abs(duration_s - want) > max(2.5 * duration_s / count, 0.02 * want):
        short = duration_s < want
        message = f"video lasts {duration_s:.3f} s, container says {want:.3f} s"
    else:
        return
    if short:
        _fail_or_warn(plan.source, f"frame {count}", f"file ends early ({message})",
                      plan.salvage, warnings)
    else:
        warnings.append(f"{plan.source.name}: {message}")


def _write_calibration(writer: Writer, intrinsics: Intrinsics, plan: _Plan,
                       stamp: int) -> None:
    i = intrinsics
    message = CameraCalibration(
        timestamp=_timestamp(stamp), frame_id=FRAME_ID, width=plan.width, height=plan.height,
        distortion_model=i.distortion_model, D=list(i.distortion),
        K=[i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[i.fx, 0.0, i.cx, 0.0, 0.0, i.fy, i.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
    channel = writer.register_channel(CALIBRATION_TOPIC, "protobuf",
                                      register_schema(writer, CameraCalibration))
    writer.add_message(channel, log_time=stamp, publish_time=stamp,
                       data=message.SerializeToString())


def _metadata(plan: _Plan, participant: str, task: str, frames: int, duration_s: float,
              salvaged: bool, start_time_ns: int, first_t: int) -> dict[str, str]:
    return {
        "participant": participant, "task": task, "source_file": plan.source.name,
        "source_bytes": str(_source_bytes(plan.source)),
        "source_sha256": source_sha256(plan.source),
        "source_codec": plan.source_codec, "codec": plan.codec,
        "width": str(plan.width), "height": str(plan.height), "frames": str(frames),
        "duration_s": f"{duration_s:.6f}", "start_time_ns": str(start_time_ns),
        "transcoded": str(plan.transcode_reason is not None).lower(),
        "transcode_reason": plan.transcode_reason or "",
        "salvaged": str(salvaged).lower(), "pipeline_version": __version__,
        # video_time 0: the wall-clock time of the first frame written (a clip's in-point)
        "t0_ns": str(start_time_ns + first_t),
        **_damage_metadata(plan.damage), **_clip_metadata(plan, first_t),
        # image folder: frame numbers with no image, [first, last] inclusive
        **({"missing_frames": json.dumps([list(g) for g in plan.image_gaps])} if plan.image_gaps else {}),
        # frames (write order, [first, last]) whose timestamps went back or repeated, re-stamped
        **({"restamped_frames": json.dumps([[r.first, r.last] for r in plan.restamped])}
           if plan.restamped else {}),
    }


def _clip_metadata(plan: _Plan, first_t: int) -> dict[str, str]:
    """The span kept: as asked ([in, out) s from the video's first frame), the first frame's
    time, and how many frames were re-encoded to start it on a keyframe."""
    if plan.clip_ns is None:
        return {}
    start, end = plan.clip_ns
    return {"clip_s": f"[{start / NS:.6f}, {end / NS:.6f}]", "clip_first_frame_s": f"{first_t / NS:.6f}",
            "clip_head_transcoded": str(plan.head_transcoded)}


def _damage_metadata(damage: _Damage | None) -> dict[str, str]:
    """What salvage dropped: the damaged ranges (s from the first frame; null = to the end)."""
    if damage is None or not damage.ranges:
        return {}
    ranges = ", ".join(f"[{a:.6f}, {'null' if b is None else f'{b:.6f}'}]" for a, b in damage.ranges)
    return {"damaged_s": f"[{ranges}]", "dropped_frames": str(damage.dropped)}


def _source_bytes(source: Path) -> int:
    if source.is_dir():
        return sum(p.stat().st_size for p in numbered_images(source))
    return source.stat().st_size


def source_sha256(source: Path) -> str:
    """SHA-256 of the file; for a folder, of its 'name sha256' manifest in frame order."""
    if not source.is_dir():
        return sha256_file(source)
    manifest = "".join(f"{p.name} {sha256_file(p)}\n" for p in numbered_images(source))
    return hashlib.sha256(manifest.encode()).hexdigest()
