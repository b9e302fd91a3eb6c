"""A span (clip) of a longer video, cut at packets by PTS: one video can hold several tasks.

The out-point is simple (no B-frames on the remux path, so nothing after it is needed). The
in-point rarely falls on a keyframe. Choice made here: the frames from the in-point up to the
next keyframe (less than one GOP) are decoded, from the keyframe before the in-point, and
re-encoded, so the clip starts with a keyframe at its first frame and everything after the
next keyframe stays remuxed byte for byte. The alternative, starting at the previous keyframe
and marking the frames before the in-point, would leave frames before `video_time` 0 in the
MCAP for every later stage (detect, segment, review, Foxglove, Rerun) to skip; re-encoding at
most one GOP costs a fraction of a second per clip and changes nothing downstream. The price:
those few frames are re-encoded once (CRF 18), and the stream's parameter sets change at the
first remuxed keyframe (which carries its own, as every keyframe of an ingested MCAP does).
"""

from __future__ import annotations

from fractions import Fraction

import av
import av.error

from pipeline.io.annexb import is_keyframe
from pipeline.io.encoder_threads import SLICE_THREADS, X265_PARAMS

DECODERS = {"h264": "h264", "h265": "hevc"}
ENCODERS = {"h264": "libx264", "h265": "libx265"}


class HeadUndecodable(Exception):
    """The frames before the next keyframe could not all be decoded (damage in their GOP)."""


class ClipHead:
    """The clip's first frames when its in-point is not a keyframe (Annex B samples in)."""

    def __init__(self, codec: str, width: int, height: int) -> None:
        self.codec, self.width, self.height = codec, width, height
        self.preroll: list[bytes] = []   # from the last keyframe before the in-point
        self.intact = False              # the pre-roll starts at a keyframe and has no damage
        self.frames: list[tuple[int, bytes]] = []  # (t_ns, sample) from the in-point on

    def before_in(self, data: bytes, keyframe: bool) -> None:
        """A frame before the in-point: kept from the last keyframe on (the decoder needs it)."""
        if keyframe:
            self.preroll, self.intact = [], True
        self.preroll.append(data)

    def damaged_before_in(self) -> None:
        self.preroll, self.intact = [], False

    def add(self, t_ns: int, data: bytes) -> None:
        self.frames.append((t_ns, data))

    def encode(self) -> list[tuple[int, bytes]]:
        """The collected frames decoded and re-encoded, the first as a keyframe: (t_ns, sample)."""
        if not self.frames:
            return []
        if not self.intact:
            raise HeadUndecodable("the clip's in-point follows damage in its GOP")
        pictures = self._decode()
        n = len(pictures)
        encoder = av.CodecContext.create(ENCODERS[self.codec], "w")
        encoder.width, encoder.height, encoder.pix_fmt = self.width, self.height, "yuv420p"
        encoder.time_base = Fraction(1, 1000)
        encoder.framerate = Fraction(30)
        if self.codec == "h264":  # threads fixed, not counted from the cores (io/encoder_threads.py)
            encoder.thread_type, encoder.thread_count = SLICE_THREADS
            encoder.options = {"preset": "veryfast", "crf": "18", "bf": "0", "g": str(n + 1),
                               "x264-params": f"repeat-headers=1:keyint={n + 1}:scenecut=0:bframes=0"}
        else:
            encoder.options = {"preset": "ultrafast", "crf": "18",
                               "x265-params": f"log-level=none:bframes=0:keyint={n + 1}:scenecut=0:"
                                              f"repeat-headers=1:{X265_PARAMS}"}
        packets = []
        for index, picture in enumerate(pictures):
            image = picture.reformat(format="yuv420p")
            image.pts, image.time_base = index, encoder.time_base
            packets.extend(encoder.encode(image))
        packets.extend(encoder.encode(None))
        samples = [bytes(p) for p in packets]
        assert len(samples) == n and is_keyframe(samples[0], self.codec)
        return [(t_ns, sample) for (t_ns, _), sample in zip(self.frames, samples, strict=True)]

    def _decode(self) -> list[av.VideoFrame]:
        decoder = av.CodecContext.create(DECODERS[self.codec], "r")
        out: dict[int, av.VideoFrame] = {}
        samples = [*self.preroll, *(data for _, data in self.frames)]
        try:
            for index, data in enumerate([*samples, None]):
                packet = None
                if data is not None:
                    packet = av.Packet(data)
                    packet.pts = packet.dts = index
                for frame in decoder.decode(packet):
                    out[frame.pts] = frame
        except av.error.FFmpegError as exc:
            raise HeadUndecodable(f"undecodable frame before the next keyframe ({exc})") from None
        wanted = range(len(self.preroll), len(samples))
        if any(i not in out or out[i].is_corrupt for i in wanted):
            raise HeadUndecodable("a frame before the next keyframe did not decode cleanly")
        return [out[i] for i in wanted]
