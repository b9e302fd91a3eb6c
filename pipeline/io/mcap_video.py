"""Reading back the video MCAPs written by `pipeline.ingest.stage`."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, TypeVar

from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import CRCValidationError
from mcap_protobuf.decoder import DecoderFactory
from zstandard import ZstdError

from pipeline.io.layout import CALIBRATION_TOPIC, RECORDING_METADATA, VIDEO_TOPIC
from pipeline.model.errors import InputError
from pipeline.model.inputs import open_regular
from pipeline.model.session import Intrinsics

# What reading a damaged or foreign MCAP raises: the mcap reader's own errors and those of
# the record parsing, decompression and protobuf decoding under it (found by truncating and
# overwriting bytes of real recordings). Anything else is a bug and keeps its traceback.
# OSError: an offset past what the file system can hold (the footer's summary start set to
# 2**62) makes the reader's seek fail with EINVAL.
MCAP_READ_ERRORS: tuple[type[Exception], ...] = (
    McapError, CRCValidationError, ZstdError, DecodeError, struct.error, EOFError, OverflowError,
    UnicodeDecodeError, KeyError, OSError)

T = TypeVar("T")


def unreadable(mcap_path: str | Path, exc: BaseException) -> InputError:
    name = type(exc).__name__
    name = f"{type(exc).__module__}.{name}" if name == "error" else name  # struct.error
    detail = f"{name}: {exc}" if str(exc) else name
    return InputError(mcap_path, None, f"not a readable MCAP file ({detail})")


def open_mcap(mcap_path: str | Path) -> IO[bytes]:
    try:
        return open_regular(mcap_path)
    except OSError as exc:
        raise InputError(mcap_path, None, f"cannot read MCAP ({exc.strerror})") from None


def mcap_reader(mcap_path: str | Path, handle: IO[bytes], **options: Any) -> Any:
    """`make_reader`, which already reads the magic, and the header record: a foreign file or
    a damaged header is an InputError here, before any work (the seeking reader reads the
    summary at the end and would only meet the header when the file is rewritten)."""
    try:
        reader = make_reader(handle, **options)
        reader.get_header()
    except MCAP_READ_ERRORS as exc:
        raise unreadable(mcap_path, exc) from None
    return reader


def reading(mcap_path: str | Path, records: Iterator[T]) -> Iterator[T]:
    """`records` (from an mcap reader) with the reader's errors, and only those, as InputError:
    what the caller does with each record runs outside the `try`."""
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except MCAP_READ_ERRORS as exc:
            raise unreadable(mcap_path, exc) from None
        yield record


def iter_video_messages(mcap_path: str | Path) -> Iterator[tuple[int, CompressedVideo]]:
    """Yield (log_time_ns, foxglove.CompressedVideo) for each frame, in log-time order."""
    with open_mcap(mcap_path) as handle:
        reader = mcap_reader(mcap_path, handle)
        for _schema, _channel, message in reading(mcap_path, reader.iter_messages(
                topics=[VIDEO_TOPIC], log_time_order=True)):
            try:
                video = CompressedVideo.FromString(message.data)
            except DecodeError as exc:
                raise unreadable(mcap_path, exc) from None
            yield message.log_time, video


def iter_video_window(mcap_path: str | Path, start_ns: int,
                      stop_ns: int) -> Iterator[tuple[int, CompressedVideo]]:
    """The frames logged in [start_ns, stop_ns), in log-time order; the MCAP's chunk index
    lets the reader skip (not decompress) everything before `start_ns`."""
    with open(mcap_path, "rb") as handle:
        reader = make_reader(handle)
        for _schema, _channel, message in reader.iter_messages(
                topics=[VIDEO_TOPIC], log_time_order=True, starting_at=start_ns, ending_before=stop_ns):
            yield message.log_time, CompressedVideo.FromString(message.data)


def iter_decoded_messages(mcap_path: str | Path, topic: str) -> Iterator[tuple[int, Any]]:
    """Yield (log_time_ns, decoded message) of any protobuf channel, e.g. the calibration."""
    with open_mcap(mcap_path) as handle:
        reader = mcap_reader(mcap_path, handle, decoder_factories=[DecoderFactory()])
        for _schema, _channel, message, decoded in reading(
                mcap_path, reader.iter_decoded_messages(topics=[topic])):
            yield message.log_time, decoded


def read_calibration(mcap_path: str | Path) -> Intrinsics | None:
    """The camera's intrinsics as ingest recorded them (the manifest's `[camera]`), or None."""
    for _t, message in iter_decoded_messages(mcap_path, CALIBRATION_TOPIC):
        k = list(message.K)
        return Intrinsics(fx=k[0], fy=k[4], cx=k[2], cy=k[5], distortion=tuple(message.D),
                          distortion_model=message.distortion_model or "plumb_bob")
    return None


def read_recording_metadata(mcap_path: str | Path, name: str = RECORDING_METADATA) -> dict[str, str]:
    """The key/value metadata record `name` (empty dict if the file has none)."""
    with open_mcap(mcap_path) as handle:
        reader = mcap_reader(mcap_path, handle)
        for record in reading(mcap_path, reader.iter_metadata()):
            if record.name == name:
                return dict(record.metadata)
    return {}
