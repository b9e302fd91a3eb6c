"""Small synthetic videos made on the fly with PyAV, for the ingest tests."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

WIDTH, HEIGHT, FPS = 320, 240, 30


def pattern(index: int, width: int = WIDTH, height: int = HEIGHT, noise: int = 24,
            seed: int = 0) -> np.ndarray:
    """An RGB frame: a moving gradient and square plus fixed-seed noise (so bitrate is real)."""
    y, x = np.mgrid[0:height, 0:width]
    base = np.stack([(x + 4 * index) % 256, (y + 2 * index) % 256,
                     (x + y + 3 * index) % 256], axis=-1).astype(np.int16)
    side = max(8, height // 6)
    left = (index * 7) % max(1, width - side)
    base[height // 3: height // 3 + side, left:left + side] = (255, 255, 255)
    if noise:
        rng = np.random.default_rng(seed + index)
        base += rng.integers(-noise, noise + 1, size=base.shape, dtype=np.int16)
    return np.clip(base, 0, 255).astype(np.uint8)


def write_video(path: Path, *, codec: str = "libx264", frames: int = 72, fps: int = FPS,
                bframes: int = 0, pts: Sequence[int] | None = None,
                time_base: Fraction | None = None, width: int = WIDTH, height: int = HEIGHT,
                noise: int = 24, crf: int = 23, options: dict[str, str] | None = None,
                container_options: dict[str, str] | None = None) -> Path:
    """Encode `frames` pattern frames into `path` (container from the suffix).

    `pts` (in `time_base` units) gives explicit, possibly irregular, timestamps.
    """
    with av.open(str(path), "w", options=container_options or {}) as out:
        stream = out.add_stream(codec, rate=fps)
        stream.width, stream.height = width, height
        if codec == "mjpeg":
            stream.pix_fmt = "yuvj420p"
            stream.codec_context.qmin = stream.codec_context.qmax = 4
        else:
            stream.pix_fmt = "yuv420p"
            stream.options = _encoder_options(codec, bframes, crf, fps) | (options or {})
        if time_base is not None:
            stream.codec_context.time_base = time_base
            stream.time_base = time_base
        for i in range(frames):
            frame = av.VideoFrame.from_ndarray(pattern(i, width, height, noise), format="rgb24")
            if pts is not None:
                frame.pts = pts[i]
                frame.time_base = time_base
            out.mux(stream.encode(frame))
        out.mux(stream.encode(None))
    return path


def _encoder_options(codec: str, bframes: int, crf: int, fps: int) -> dict[str, str]:
    if codec in ("libx265", "hevc"):
        return {"crf": str(crf), "preset": "ultrafast",
                "x265-params": f"log-level=none:bframes={bframes}:keyint={fps}"}
    return {"crf": str(crf), "preset": "veryfast", "bf": str(bframes), "g": str(fps)}


def write_image_folder(folder: Path, frames: int = 24, ext: str = "png",
                       prefix: str = "frame_") -> Path:
    """Numbered images without zero padding, so a lexical sort would be wrong."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        bgr = cv2.cvtColor(pattern(i, noise=8), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(folder / f"{prefix}{i + 1}.{ext}"), bgr)
    return folder


def truncate(source: Path, target: Path, fraction: float = 0.5) -> Path:
    data = source.read_bytes()
    target.write_bytes(data[: int(len(data) * fraction)])
    return target


def garbage(target: Path, size: int = 50_000, seed: int = 1) -> Path:
    target.write_bytes(np.random.default_rng(seed).bytes(size))
    return target


def vfr_pts(frames: int, time_base: Fraction = Fraction(1, 90_000)) -> list[int]:
    """Irregular but increasing PTS: frame gaps alternate between ~20 ms and ~50 ms."""
    gaps_s = [0.020 if i % 3 else 0.050 for i in range(frames)]
    pts, t = [], 0.0
    for gap in gaps_s:
        pts.append(round(t / time_base))
        t += gap
    return pts


# A Matroska source whose packets carry given timestamps (a camera with a glitching clock).
FRAMES, FPS = 100, 30


@functools.cache
def source_frames() -> list[np.ndarray]:
    """The RGB pictures of frames 0..FRAMES-1 (made once: every test encodes them)."""
    return [pattern(i) for i in range(FRAMES)]


def true_ms(i: int) -> int:
    return round(i * 1000 / FPS)


def write_mkv(path: Path, stamps_ms: list[int]) -> Path:
    """A Matroska file whose packets carry `stamps_ms` as they are (no B-frames), as a camera
    with a glitching clock writes them: the muxer keeps them, out of order or repeated."""
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        stream.options = {"bf": "0", "g": str(FPS), "preset": "veryfast", "crf": "23"}
        written = 0

        def mux(packets: list[av.Packet]) -> None:
            nonlocal written
            for packet in packets:
                # dts: the smallest stamp still to come, which never decreases (the muxer needs that)
                packet.pts, packet.dts = stamps_ms[written], min(stamps_ms[written:])
                packet.time_base = Fraction(1, 1000)
                written += 1
                out.mux(packet)

        for i in range(len(stamps_ms)):
            frame = av.VideoFrame.from_ndarray(source_frames()[i], format="rgb24")
            frame.pts = i
            mux(stream.encode(frame))
        mux(stream.encode(None))
    return path


def stamps(shift_ms: dict[int, int]) -> list[int]:
    return [true_ms(i) + shift_ms.get(i, 0) for i in range(FRAMES)]


def annexb_source_packets(path: Path) -> list[tuple[int, bytes, bool]]:
    """Independent reference: (pts ns from first frame, Annex B bytes, keyframe) per packet."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        bsf = av.BitStreamFilterContext(f"{stream.codec_context.name}_mp4toannexb", stream)
        out, first = [], None
        for packet in container.demux(stream):
            if packet.size == 0 or packet.is_corrupt:
                continue
            first = packet.pts if first is None else first
            # Read the pts first: filtering hands the packet's buffer to the filter.
            ns = round((packet.pts - first) * stream.time_base * 1_000_000_000)
            for filtered in bsf.filter(packet):
                out.append((ns, bytes(filtered), filtered.is_keyframe))
    return out


def decode_h264(samples: list[bytes], codec: str = "h264") -> list[av.VideoFrame]:
    """Decode Annex B samples in order, feeding pts = index; returns output frames."""
    decoder = av.CodecContext.create(codec, "r")
    frames = []
    for index, sample in enumerate(samples):
        packet = av.Packet(sample)
        packet.pts = packet.dts = index
        frames.extend(decoder.decode(packet))
    frames.extend(decoder.decode(None))
    return frames
