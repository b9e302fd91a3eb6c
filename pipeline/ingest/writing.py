"""Writing a recording's MCAP: frames streamed in order (a timestamp that went back is re-stamped
between its neighbours), a chunk about every second of video, the camera's calibration, and the
recording's metadata (source, codec, clip, damage, re-stamped frames)."""

from __future__ import annotations

import json
import math
import statistics
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from pipeline import __version__
from pipeline.ingest.frames import (
    FRAME_ID,
    NS,
    SALVAGE_NOTE,
    Damage,
    Frame,
    Plan,
    Progress,
    Restamp,
    fail_or_warn,
    nominal_fps,
)
from pipeline.ingest.images import source_bytes, source_sha256
from pipeline.io.faults import checkpoint
from pipeline.io.layout import CALIBRATION_TOPIC, RECORDING_METADATA, VIDEO_TOPIC
from pipeline.model.errors import InputError
from pipeline.model.session import Intrinsics

PROGRESS_EVERY = 10
MIN_CHUNK_BYTES = 32 * 1024
MAX_CHUNK_BYTES = 8 * 1024 * 1024
JUMP_FRAMES, JUMP_MIN_S = 8, 0.25  # a timestamp jump worth a warning


@dataclass
class WriteStats:
    frames: int
    duration_s: float
    salvaged: bool


def write_mcap(tmp: Path, plan: Plan, frames: Iterator[Frame], *, participant: str,
                task: str, start_time_ns: int, intrinsics: Intrinsics | None,
                warnings: list[str], progress: Progress | None,
                extra: dict[str, dict[str, str]] | None = None) -> WriteStats:
    """Stream frames into an MCAP at `tmp`, flushing a chunk about every second of video."""
    frames = _in_order(frames, plan, warnings)
    with open(tmp, "wb") as handle:
        # Chunks stored as they are: H.264 does not compress further, and zstd over a 4K
        # transcode's chunks took 2.9 s of a 31 s ingest, in the thread that feeds the encoder.
        writer = Writer(handle, chunk_size=_chunk_bytes(plan), compression=CompressionType.NONE)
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
        salvaged = any(SALVAGE_NOTE in w for w in warnings)
        writer.add_metadata(RECORDING_METADATA, _metadata(plan, participant, task, count,
                                                     duration_s, salvaged, start_time_ns, first_t))
        for name, record in (extra or {}).items():
            writer.add_metadata(name, record)
        writer.finish()
    if progress is not None:
        progress(count, plan.expected_frames)
    return WriteStats(count, duration_s, salvaged)


MAX_HELD_FRAMES = 600  # how long a run of backward timestamps may be and still be repaired


def _in_order(frames: Iterator[Frame], plan: Plan, warnings: list[str]) -> Iterator[Frame]:
    """Frames (in the order they are presented) with strictly increasing times.

    A frame whose time is not after the last one written (a timestamp that went back, or
    repeated), and a lone frame stamped later than the frame after it, is held and re-stamped
    evenly between the frames around it once time moves on: frames 40-49 stamped 1.2 s early
    come back to where 39 and 50 put them. A run whose neighbours leave less than half a
    frame gap for each of its frames (a forward jump, not a backward one) cannot be placed
    honestly, and neither can one longer than MAX_HELD_FRAMES: an InputError naming the frame.
    Each repair is a warning and the `restamped_frames` metadata."""
    plan.restamped = []
    held: list[tuple[int, Frame]] = []  # (index, frame) waiting for time to move past them
    recent: deque[int] = deque(maxlen=32)  # the last in-order frame gaps
    nominal = round(NS / nominal_fps(plan))
    last: int | None = None  # time of the last frame written
    ahead: tuple[int, Frame] | None = None  # one frame of lookahead (a lone frame stamped late)

    def typical() -> int:
        return int(statistics.median(recent)) if recent else nominal

    def release(until: int | None) -> Iterator[Frame]:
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
        plan.restamped.append(Restamp(first, held[-1][0], (stamped - frame.t_ns) / NS, stamped == last))
        for _, one in held:
            yield one
        held.clear()

    def place(index: int, frame: Frame) -> Iterator[Frame]:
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


def _chunk_bytes(plan: Plan) -> int:
    """About one second of video per chunk (the time-based flush is the primary bound)."""
    return int(min(MAX_CHUNK_BYTES, max(MIN_CHUNK_BYTES, plan.bytes_per_s)))


def _typical_gap(gaps: list[int]) -> int:
    return int(statistics.median(gaps)) if gaps else 0


def _jumps(plan: Plan, first_t: int, gaps: list[int]) -> list[str]:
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


def _check_against_container(plan: Plan, count: int, duration_s: float,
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
        fail_or_warn(plan.source, f"frame {count}", f"file ends early ({message})",
                      plan.salvage, warnings)
    else:
        warnings.append(f"{plan.source.name}: {message}")


def _write_calibration(writer: Writer, intrinsics: Intrinsics, plan: Plan,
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


def _metadata(plan: Plan, participant: str, task: str, frames: int, duration_s: float,
              salvaged: bool, start_time_ns: int, first_t: int) -> dict[str, str]:
    return {
        "participant": participant, "task": task, "source_file": plan.source.name,
        "source_bytes": str(source_bytes(plan.source)),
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


def _clip_metadata(plan: Plan, first_t: int) -> dict[str, str]:
    """The span kept: as asked ([in, out) s from the video's first frame), the first frame's
    time, and how many frames were re-encoded to start it on a keyframe."""
    if plan.clip_ns is None:
        return {}
    start, end = plan.clip_ns
    return {"clip_s": f"[{start / NS:.6f}, {end / NS:.6f}]", "clip_first_frame_s": f"{first_t / NS:.6f}",
            "clip_head_transcoded": str(plan.head_transcoded)}


def _damage_metadata(damage: Damage | None) -> dict[str, str]:
    """What salvage dropped: the damaged ranges (s from the first frame; null = to the end)."""
    if damage is None or not damage.ranges:
        return {}
    ranges = ", ".join(f"[{a:.6f}, {'null' if b is None else f'{b:.6f}'}]" for a, b in damage.ranges)
    return {"damaged_s": f"[{ranges}]", "dropped_frames": str(damage.dropped)}
