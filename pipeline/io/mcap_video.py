"""Reading back the video MCAPs written by `pipeline.ingest.stage`."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pipeline.io.layout import RECORDING_METADATA, VIDEO_TOPIC


def iter_video_messages(mcap_path: str | Path) -> Iterator[tuple[int, CompressedVideo]]:
    """Yield (log_time_ns, foxglove.CompressedVideo) for each frame, in log-time order."""
    with open(mcap_path, "rb") as handle:
        reader = make_reader(handle)
        for _schema, _channel, message in reader.iter_messages(topics=[VIDEO_TOPIC],
                                                               log_time_order=True):
            yield message.log_time, CompressedVideo.FromString(message.data)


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
    with open(mcap_path, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        for _schema, _channel, message, decoded in reader.iter_decoded_messages(topics=[topic]):
            yield message.log_time, decoded


def read_recording_metadata(mcap_path: str | Path, name: str = RECORDING_METADATA) -> dict[str, str]:
    """The key/value metadata record `name` (empty dict if the file has none)."""
    with open(mcap_path, "rb") as handle:
        reader = make_reader(handle)
        for record in reader.iter_metadata():
            if record.name == name:
                return dict(record.metadata)
    return {}
