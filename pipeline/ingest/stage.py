"""Overhead video -> MCAP (foxglove.CompressedVideo) that opens in Foxglove and Rerun.

H.264/H.265 without B-frames is remuxed packet by packet into Annex B (no re-encode).
B-frame streams, MJPEG and numbered-image folders are transcoded once to H.264
without B-frames, because neither Foxglove nor Rerun plays B-frames.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import av.error

from pipeline.ingest.clip import ClipHead, HeadUndecodable
from pipeline.ingest.frames import (
    NS,
    Damage,
    Frame,
    Plan,
    Progress,
    fail_or_warn,
    nominal_fps,
)
from pipeline.ingest.images import (
    frame_ranges,
    image_gaps,
    numbered_image_frames,
    read_image,
    read_images,
    source_bytes,
)
from pipeline.ingest.writing import WriteStats, write_mcap
from pipeline.io.annexb import ParamSets, is_keyframe
from pipeline.io.atomic import atomic_path
from pipeline.io.encoder_threads import transcode_threads
from pipeline.io.layout import PROVENANCE_METADATA
from pipeline.io.read_ahead import read_ahead
from pipeline.model.errors import InputError
from pipeline.model.inputs import require_regular
from pipeline.model.session import Intrinsics

REMUX_CODECS = {"h264": "h264", "hevc": "h265"}
TRANSCODE_CODECS = {"mjpeg"}
TRANSCODE_PRESET, TRANSCODE_CRF = "ultrafast", "23"
DECODE_AHEAD = 3   # decoded frames waiting for the encoder (a 4K one is 12 MB)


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


class _NeedsTranscode(Exception):
    """Raised mid-remux when packets turn out to be reordered (B-frames)."""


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
            stats = write_mcap(tmp, plan, frames, participant=participant, task=task,
                                start_time_ns=start_time_ns, extra=extra,
                                intrinsics=intrinsics, warnings=warnings, progress=progress)
        else:
            plan, stats = _ingest_file(source, tmp, participant, task, start_time_ns,
                                       intrinsics, salvage, warnings, progress, extra, clip)
    return IngestResult(
        path=out_path, participant=participant, task=task, frames=stats.frames,
        duration_s=stats.duration_s, codec=plan.codec, source_codec=plan.source_codec,
        width=plan.width, height=plan.height, transcoded=plan.transcode_reason is not None,
        transcode_reason=plan.transcode_reason, source_bytes=source_bytes(source),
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


def _ingest_file(source: Path, tmp: Path, participant: str, task: str, start_time_ns: int,
                 intrinsics: Intrinsics | None, salvage: bool, warnings: list[str],
                 progress: Progress | None, extra: dict[str, dict[str, str]],
                 clip: tuple[float, float] | None) -> tuple[Plan, WriteStats]:
    """Remux if possible; fall back to one transcode when B-frames appear mid-stream."""
    with _open_container(source) as container:
        plan = _plan_file(source, container)
        plan.salvage = salvage
        _apply_clip(plan, clip)
        if plan.transcode_reason is None:
            try:
                frames = _remux_frames(source, container, plan, salvage, warnings)
                stats = write_mcap(tmp, plan, frames, participant=participant, task=task,
                                    start_time_ns=start_time_ns, extra=extra,
                                    intrinsics=intrinsics, warnings=warnings, progress=progress)
                return plan, stats
            except _NeedsTranscode as reason:
                plan.transcode_reason = str(reason)
                plan.codec, plan.damage, plan.head_transcoded = "h264", None, 0
    warnings.clear()
    # The decoder runs a few frames ahead in a thread of its own, beside the encoder. Its
    # warnings end its frames (it stops at the first it cannot read), so they are passed on
    # when its frames end: where they would have come without the thread.
    decoder_warnings: list[str] = []
    with _open_container(source) as container, read_ahead(
            _in_clip(_decode_frames(source, container, salvage, decoder_warnings), plan.clip_ns),
            depth=DECODE_AHEAD, on_end=lambda: warnings.extend(decoder_warnings)) as decoded:
        frames = _encode_h264(decoded, plan)
        stats = write_mcap(tmp, plan, frames, participant=participant, task=task,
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


def _plan_file(source: Path, container: av.container.InputContainer) -> Plan:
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
    return Plan(source=source, source_codec=name,
                 codec=REMUX_CODECS.get(name, "h264") if reason is None else "h264",
                 width=ctx.width, height=ctx.height,
                 expected_frames=stream.frames or None, expected_duration_s=duration,
                 bytes_per_s=(bitrate or 8_000_000) / 8, transcode_reason=reason)


def _apply_clip(plan: Plan, clip: tuple[float, float] | None) -> None:
    """Check a clip against the video's length; what the container says now applies to it."""
    if clip is None:
        return
    start, end = clip
    length = plan.expected_duration_s
    frame = 1 / nominal_fps(plan)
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


def _remux_frames(source: Path, container: av.container.InputContainer, plan: Plan,
                  salvage: bool, warnings: list[str]) -> Iterator[Frame]:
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
    damage = plan.damage = Damage(source, salvage, warnings)
    clip_in, clip_out = plan.clip_ns or (0, math.inf)
    head = ClipHead(plan.codec, plan.width, plan.height) if plan.clip_ns else None
    first: int | None = None
    last = -math.inf
    for index, packet, problem in _demux(source, container, stream, salvage, warnings):
        ticks = packet.pts if packet.pts is not None else packet.dts
        if ticks is None:
            fail_or_warn(source, f"frame {index}", "packet without timestamp", salvage,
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
        yield Frame(t_ns, data, key, duration)
    if head is not None and head.frames:
        yield from _head_frames(head, plan, damage, index + 1 - len(head.frames))
    damage.finish()


def _head_frames(head: ClipHead, plan: Plan, damage: Damage, first: int) -> Iterator[Frame]:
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
        yield Frame(t, data, is_keyframe(data, plan.codec))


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
            fail_or_warn(source, f"frame {index}", f"unreadable packet ({exc})", salvage,
                          warnings)
            return
        if packet.size == 0:
            continue
        yield index, packet, "corrupt or cut-off packet" if packet.is_corrupt else None
        index += 1


def _decode_frames(source: Path, container: av.container.InputContainer, salvage: bool,
                   warnings: list[str]) -> Iterator[tuple[int, av.VideoFrame]]:
    """Decoded frames in presentation order with time since the first frame (ns)."""
    stream = container.streams.video[0]
    stream.thread_type = "AUTO"
    first: int | None = None
    index = 0
    for _, packet, problem in _demux(source, container, stream, salvage, warnings):
        if problem is not None:
            fail_or_warn(source, f"frame {index}", problem, salvage, warnings)
            return
        try:
            frames = packet.decode()
        except av.error.FFmpegError as exc:
            fail_or_warn(source, f"frame {index}", f"undecodable ({exc})", salvage, warnings)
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
        fail_or_warn(source, "end of stream", f"undecodable ({exc})", salvage, warnings)


def _encode_h264(frames: Iterator[tuple[int, av.VideoFrame]], plan: Plan,
                 fps: float | None = None) -> Iterator[Frame]:
    """Encode to H.264 (libx264, no B-frames, keyframe each second, SPS/PPS on each)."""
    rate = Fraction(fps or nominal_fps(plan)).limit_denominator(1001)
    width, height = plan.width - plan.width % 2, plan.height - plan.height % 2
    encoder = av.CodecContext.create("libx264", "w")
    encoder.width, encoder.height, encoder.pix_fmt = width, height, "yuv420p"
    encoder.time_base = 1 / rate
    encoder.framerate = rate
    keyint = max(1, round(rate))
    # ultrafast at CRF 23 (the simulator's own settings): veryfast took 3.5x the CPU of decoding
    # a 4K source and, with its lookahead and 3 frame threads, 600 MB; this is ~1.4x, ~350 MB
    # (docs/ingest.md#transcoding). Frame threads by the frame size alone: their count
    # changes x264's bytes (io/encoder_threads.py).
    encoder.thread_type, encoder.thread_count = transcode_threads(width, height)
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
                 params: ParamSets) -> Iterator[Frame]:
    for packet in packets:
        data = bytes(packet)
        yield Frame(pending.popleft(), params.ensure(data) if packet.is_keyframe else data,
                     packet.is_keyframe)


def _image_source(folder: Path, fps: float, salvage: bool, warnings: list[str],
                  clip: tuple[float, float] | None) -> tuple[Plan, Iterator[Frame]]:
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(folder, None, f"image frame rate must be positive, got {fps}")
    numbered = numbered_image_frames(folder)
    files = [path for _, path in numbered]
    first = read_image(files[0])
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
                        f"({frame_ranges(gaps)}): later frames keep their times (frame n at "
                        f"{'n' if not numbered[0][0] else f'(n - {numbered[0][0]})'} / fps)")
    plan = Plan(source=folder, source_codec=f"images/{files[0].suffix.lower().lstrip('.')}",
                 codec="h264", width=width, height=height, expected_frames=len(files),
                 expected_duration_s=span / fps, bytes_per_s=source_bytes(folder) /
                 max(span / fps, 1e-9), transcode_reason="image sequence",
                 salvage=salvage, image_gaps=gaps)
    _apply_clip(plan, clip)
    frames = _in_clip(read_images(numbered, width, height, fps, salvage, warnings), plan.clip_ns)
    return plan, _encode_h264(frames, plan, fps)
