"""Add channels to a recording's MCAP: later stages put their results beside the video.

MCAP files are written once, so adding a channel means streaming every record
into a new file (raw bytes, nothing decoded) merged in log-time order with the
new messages, then renaming it over the old one. Re-running a stage replaces
its own topics.
"""

from __future__ import annotations

import heapq
import json
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pipeline.io.atomic import atomic_path
from pipeline.io.faults import checkpoint
from pipeline.io.mcap_video import MCAP_READ_ERRORS, open_mcap, reading, unreadable
from pipeline.model.schemas import schema_dir

CHUNK_BYTES = 1 << 20


@dataclass(frozen=True)
class NewChannel:
    topic: str
    schema_name: str
    schema_encoding: str  # "jsonschema" | "protobuf"
    schema_data: bytes
    message_encoding: str  # "json" | "protobuf"
    messages: Iterable[tuple[int, bytes]]  # (log_time_ns, payload), in time order


@cache
def _mcap_schema(name: str) -> bytes:
    return (schema_dir() / "mcap" / f"{name}.schema.json").read_bytes()


def encode_json(message: Mapping[str, Any]) -> bytes:
    """A JSON channel's payload: compact, as every JSON channel here writes it."""
    return json.dumps(message, separators=(",", ":")).encode()


def json_channel(topic: str, schema: str, messages: Iterable[tuple[int, Mapping[str, Any]]]) -> NewChannel:
    """A JSON channel whose JSON Schema is `schemas/mcap/<schema>.schema.json`."""
    return encoded_json_channel(topic, schema, ((t, encode_json(m)) for t, m in messages))


def encoded_json_channel(topic: str, schema: str, payloads: Iterable[tuple[int, bytes]]) -> NewChannel:
    """`json_channel` of messages already encoded (`encode_json`)."""
    return NewChannel(topic, schema, "jsonschema", _mcap_schema(schema), "json", payloads)


def protobuf_channel(topic: str, message_type: type,
                     messages: Iterable[tuple[int, Any]]) -> NewChannel:
    """A protobuf channel (e.g. foxglove.ImageAnnotations) with its file-descriptor set."""
    return encoded_protobuf_channel(topic, message_type,
                                    ((t, m.SerializeToString()) for t, m in messages))


def encoded_protobuf_channel(topic: str, message_type: type,
                             payloads: Iterable[tuple[int, bytes]]) -> NewChannel:
    """`protobuf_channel` of messages already serialized."""
    from mcap_protobuf.schema import build_file_descriptor_set

    descriptor = build_file_descriptor_set(message_type).SerializeToString()
    return NewChannel(topic, message_type.DESCRIPTOR.full_name, "protobuf", descriptor, "protobuf",
                      payloads)


def _existing(path: Path, reader: Any, drop: set[str]) -> Iterator[tuple[int, int, str, Any, Any, Any]]:
    """The file's messages; the reader's errors become InputError (not the new channels')."""
    messages = reading(path, reader.iter_messages(log_time_order=True))
    for order, (schema, channel, message) in enumerate(messages):
        if channel.topic not in drop:
            yield message.log_time, 0, str(order), schema, channel, message


def _added(index: int, channel: NewChannel) -> Iterator[tuple[int, int, str, Any, Any, Any]]:
    for order, (t, payload) in enumerate(channel.messages):
        yield t, 1 + index, str(order), channel, None, payload


def rewrite_mcap(path: str | Path, add: Iterable[NewChannel] = (),
                 replace_topics: Iterable[str] = (),
                 *, metadata: Mapping[str, Mapping[str, str]] | None = None) -> None:
    """Copy `path` with `add` merged in; topics in `replace_topics` and metadata records of the
    same names are dropped from the copy first. Atomic: on failure `path` is untouched."""
    path = Path(path)
    add = list(add)
    drop = set(replace_topics) | {c.topic for c in add}
    metadata = dict(metadata or {})
    source = open_mcap(path)
    with source, atomic_path(path) as tmp, tmp.open("wb") as sink:
        try:
            reader = make_reader(source)
            header = reader.get_header()
            old_metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        except MCAP_READ_ERRORS as exc:
            raise unreadable(path, exc) from None
        writer = Writer(sink, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        writer.start(profile=header.profile, library=header.library)
        schema_ids: dict[Any, int] = {}
        channel_ids: dict[Any, int] = {}
        new_channel_ids = []
        for channel in add:
            sid = writer.register_schema(channel.schema_name, channel.schema_encoding,
                                         channel.schema_data)
            new_channel_ids.append(writer.register_channel(channel.topic, channel.message_encoding,
                                                           sid))
        # A damaged file raises InputError from `_existing`; an error of a new channel's
        # messages (the stage that made them) keeps its type and traceback.
        streams = [_existing(path, reader, drop)] + [_added(i, c) for i, c in enumerate(add)]
        for t, origin, _, a, b, c in heapq.merge(*streams, key=lambda r: (r[0], r[1])):
            checkpoint("mcap.message", path.name)
            if origin:
                writer.add_message(new_channel_ids[origin - 1], t, c, t)
                continue
            schema, channel, message = a, b, c
            if channel.id not in channel_ids:
                sid = 0
                if schema is not None:
                    if schema.id not in schema_ids:
                        schema_ids[schema.id] = writer.register_schema(
                            schema.name, schema.encoding, schema.data)
                    sid = schema_ids[schema.id]
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, sid, dict(channel.metadata))
            writer.add_message(channel_ids[channel.id], message.log_time, message.data,
                               message.publish_time, message.sequence)
        for name, record in old_metadata:
            if name not in metadata:
                writer.add_metadata(name, record)
        for name, record in metadata.items():
            writer.add_metadata(name, dict(record))
        writer.finish()


def topics(path: str | Path) -> set[str]:
    """The topics of an MCAP's channels (from its summary)."""
    with Path(path).open("rb") as handle:
        summary = make_reader(handle).get_summary()
    return {c.topic for c in summary.channels.values()} if summary else set()
