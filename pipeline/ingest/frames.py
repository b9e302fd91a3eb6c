"""What ingest passes between its parts: a source's plan, its encoded frames, the damage a
remux found and the frames it re-stamped; one rule for bad input (fail, or warn with --salvage)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipeline.model.errors import InputError

FRAME_ID = "overhead"
NS = 1_000_000_000
SALVAGE_NOTE = "kept the readable"
Progress = Callable[[int, int | None], None]


@dataclass
class Frame:
    """One encoded frame: time since the first frame, Annex B bytes, keyframe flag."""

    t_ns: int
    data: bytes
    key: bool
    duration_ns: int | None = None


@dataclass
class Plan:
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
    damage: Damage | None = None  # remux: what was dropped
    clip_ns: tuple[int, int] | None = None  # [in, out) in ns from the video's first frame
    head_transcoded: int = 0  # clip: frames re-encoded from the in-point to the next keyframe
    image_gaps: list[tuple[int, int]] | None = None  # image folder: missing frame numbers
    restamped: list[Restamp] | None = None  # frames whose timestamps went back or repeated


@dataclass(frozen=True)
class Restamp:
    """A run of frames (write order, inclusive) re-stamped between their neighbours' times."""

    first: int
    last: int
    offset_s: float  # the first one's stamp minus its new time (< 0: it was early)
    repeated: bool  # the first one repeated the time of the frame before


class Damage:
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
            f"{t_ns / NS:.3f} s; {SALVAGE_NOTE} parts")
        self.ranges.append((start / NS, t_ns / NS))
        self.open = None
        return True

    def finish(self) -> None:
        if self.open is None:
            return
        first, start, problem = self.open
        self.warnings.append(f"{self.source.name}: frames {first}- ({start / NS:.3f} s to the end) damaged "
                             f"({problem}): dropped {self.dropped} frames; {SALVAGE_NOTE} prefix")
        self.ranges.append((start / NS, None))
        self.open = None


def fail_or_warn(source: Path, where: str, message: str, salvage: bool,
                  warnings: list[str]) -> None:
    if not salvage:
        raise InputError(source, where, message)
    warnings.append(f"{source.name}: {where}: {message}; {SALVAGE_NOTE} prefix")


def nominal_fps(plan: Plan) -> float:
    """Frame rate for the encoder's rate control only; timestamps come from PTS."""
    if plan.expected_frames and plan.expected_duration_s:
        return max(1.0, plan.expected_frames / plan.expected_duration_s)
    return 30.0
