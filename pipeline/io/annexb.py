"""H.264 / H.265 Annex B byte streams: the one NAL-unit parser of the package.

A sample is a run of NAL units, each behind a 3- or 4-byte start code. The NAL
type is `header & 0x1F` for H.264 and `(header >> 1) & 0x3F` for H.265.
"""

from __future__ import annotations

from collections.abc import Iterator

START_CODE = b"\x00\x00\x01"
# Parameter sets that must precede every keyframe.
PARAM_SETS = {"h264": (7, 8), "h265": (32, 33, 34)}          # SPS, PPS / VPS, SPS, PPS
# Random-access pictures: IDR (H.264); BLA, IDR, CRA and reserved IRAP types (H.265).
RANDOM_ACCESS = {"h264": frozenset({5}), "h265": frozenset(range(16, 24))}
# Coded slices (VCL units): the first one decides whether a sample is a keyframe.
CODED_SLICES = {"h264": frozenset(range(1, 6)), "h265": frozenset(range(0, 32))}


def nal_type(header: int, codec: str) -> int:
    return (header >> 1) & 0x3F if codec == "h265" else header & 0x1F


def nal_units(data: bytes, codec: str) -> Iterator[tuple[int, bytes]]:
    """Split Annex B bytes into (nal_type, nal_unit_without_start_code), lazily: a caller
    that stops at the first slice does not scan the rest of the sample."""
    start = data.find(START_CODE)
    while start >= 0:
        start += 3
        following = data.find(START_CODE, start)
        nal = data[start:] if following < 0 else data[start:following]
        # A 4-byte start code leaves a trailing zero on the previous unit.
        if following >= 0 and nal.endswith(b"\x00"):
            nal = nal[:-1]
        if nal:
            yield nal_type(nal[0], codec), nal
        start = following


def is_keyframe(data: bytes, codec: str) -> bool:
    """True if the sample's first coded slice is a random-access picture (IDR / IRAP).

    Parameter sets and SEI come before the slice; a plain I-slice (an x264 scene cut
    that a container calls a keyframe) is not one.
    """
    for kind, _ in nal_units(data, codec):
        if kind in CODED_SLICES[codec]:
            return kind in RANDOM_ACCESS[codec]
    return False


class ParamSets:
    """Remember the latest parameter-set NAL units; prepend them to keyframes lacking them.

    The mp4toannexb filter inserts them from mp4/mkv extradata, but Annex B sources
    (e.g. AVI) carry them only once, in the extradata or the first keyframe.
    """

    def __init__(self, codec: str, extradata: bytes | None) -> None:
        self.codec = codec
        self.required = PARAM_SETS[codec]
        self.random_access = RANDOM_ACCESS[codec]
        self.latest: dict[int, bytes] = {}
        if extradata and extradata.startswith((START_CODE, b"\x00" + START_CODE)):
            self._remember(extradata)

    def ensure(self, data: bytes) -> bytes:
        """`data` with any missing parameter sets prepended, if it starts a decodable run.

        Only IDR/IRAP pictures qualify, so that players do not seek to a plain I-slice.
        """
        types = self._remember(data)
        if not types & self.random_access:
            return data
        missing = [t for t in self.required if t not in types]
        if missing and all(t in self.latest for t in missing):
            return b"".join(self.latest[t] for t in missing) + data
        return data

    def _remember(self, data: bytes) -> set[int]:
        """NAL types present in `data`; parameter sets among them are kept for later."""
        found = set()
        for kind, nal in nal_units(data, self.codec):
            if kind in self.required:
                self.latest[kind] = b"\x00\x00\x00\x01" + nal
            found.add(kind)
        return found
