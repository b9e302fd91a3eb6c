"""Numbered-image folders as a source: their frames by number (a gap keeps later frames' times),
read as video frames, and a source's size and SHA-256 (a folder's: its manifest in frame order)."""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np

from pipeline.ingest.frames import NS, fail_or_warn
from pipeline.io.provenance import sha256_file
from pipeline.model.errors import InputError
from pipeline.model.inputs import require_regular

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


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


def frame_ranges(ranges: list[tuple[int, int]]) -> str:
    return ", ".join(f"frame {a}" if a == b else f"frames {a}-{b}" for a, b in ranges)


def read_image(path: Path) -> np.ndarray | None:
    """(H, W, 3) BGR, or None where OpenCV cannot read it. OpenCV is imported here, not with
    the module: a video's ingest never needs it (15 MB of a 4K transcode's peak RSS)."""
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_COLOR)


def read_images(numbered: list[tuple[int, Path]], width: int, height: int, fps: float,
                 salvage: bool, warnings: list[str]) -> Iterator[tuple[int, av.VideoFrame]]:
    origin = numbered[0][0]
    for number, path in numbered:
        bgr = read_image(path)
        if bgr is None or bgr.shape[:2] != (height, width):
            problem = ("unreadable image" if bgr is None
                       else f"image is {bgr.shape[1]}x{bgr.shape[0]}, expected {width}x{height}")
            fail_or_warn(path, f"frame {number - origin}", problem, salvage, warnings)
            return
        yield round((number - origin) * NS / fps), av.VideoFrame.from_ndarray(bgr, format="bgr24")


def source_bytes(source: Path) -> int:
    if source.is_dir():
        return sum(p.stat().st_size for p in numbered_images(source))
    return source.stat().st_size


def source_sha256(source: Path) -> str:
    """SHA-256 of the file; for a folder, of its 'name sha256' manifest in frame order."""
    if not source.is_dir():
        return sha256_file(source)
    manifest = "".join(f"{p.name} {sha256_file(p)}\n" for p in numbered_images(source))
    return hashlib.sha256(manifest.encode()).hexdigest()
