"""A Parquet file's ARROW:schema entry read without pyarrow (~0.3 s to import), for `pipeline query`.

The entry is a base64 Arrow IPC Schema message (format/Message.fbs, Schema.fbs): a flatbuffer.
Read from it: each top-level field's name, whether it is a dictionary of strings (or a list of
them), a duration, and its metadata (the pipeline's writer puts a categorical's declared values,
in order, under `categories`, and each column's description under `description`).
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass

# Schema.fbs Type union ids
_UTF8, _LARGE_UTF8, _UTF8_VIEW, _LIST, _DURATION = 5, 20, 24, 12, 18
_STRINGS = (_UTF8, _LARGE_UTF8, _UTF8_VIEW)
# What a damaged or foreign entry raises while it is decoded.
DECODE_ERRORS = (ValueError, IndexError, struct.error, UnicodeDecodeError)


@dataclass(frozen=True)
class FieldInfo:
    name: str
    kind: str  # "dictionary" (of strings), "list<dictionary>", "duration" or ""
    metadata: dict[str, str]

    @property
    def categories(self) -> list[str] | None:
        """The declared values of a categorical, in order (from the pipeline's writer)."""
        try:
            values = json.loads(self.metadata["categories"])
        except (KeyError, ValueError):
            return None
        return [str(v) for v in values] if isinstance(values, list) else None


def _u32(data: bytes, at: int) -> int:
    return int(struct.unpack_from("<I", data, at)[0])


def _slot(data: bytes, table: int, slot: int) -> int | None:
    """Where a flatbuffer table's field `slot` is, or None when it is absent."""
    vtable = table - int(struct.unpack_from("<i", data, table)[0])
    at = 4 + 2 * slot
    if at + 2 > struct.unpack_from("<H", data, vtable)[0]:
        return None
    offset = int(struct.unpack_from("<H", data, vtable + at)[0])
    return table + offset if offset else None


def _follow(data: bytes, at: int | None) -> int:
    if at is None:
        raise ValueError("a required flatbuffer field is absent")
    return at + _u32(data, at)


def _string(data: bytes, at: int | None) -> str:
    if at is None:
        return ""
    text = _follow(data, at)
    return data[text + 4:text + 4 + _u32(data, text)].decode()


def _vector(data: bytes, at: int | None) -> list[int]:
    """The tables of a vector of tables (none when the slot is absent)."""
    if at is None:
        return []
    vector = _follow(data, at)
    return [_follow(data, vector + 4 + 4 * i) for i in range(_u32(data, vector))]


def _type(data: bytes, field_at: int) -> int:
    at = _slot(data, field_at, 2)  # for a dictionary field, the type of its values
    return data[at] if at is not None else 0


def _is_string_dictionary(data: bytes, field_at: int) -> bool:
    return _type(data, field_at) in _STRINGS and _slot(data, field_at, 4) is not None  # 4: dictionary


def field_infos(value: bytes) -> list[FieldInfo]:
    """Each top-level field of an ARROW:schema entry (see the module docstring)."""
    data = base64.b64decode(value)
    start = 8 if data[:4] == b"\xff\xff\xff\xff" else 4  # continuation marker, then the length
    message = start + _u32(data, start)
    header_type = _slot(data, message, 1)
    if header_type is None or data[header_type] != 1:  # MessageHeader.Schema
        raise ValueError("not an Arrow schema message")
    found = []
    for field_at in _vector(data, _slot(data, _follow(data, _slot(data, message, 2)), 1)):
        kind = ""
        if _is_string_dictionary(data, field_at):
            kind = "dictionary"
        elif _type(data, field_at) == _LIST:
            children = _vector(data, _slot(data, field_at, 5))
            if len(children) == 1 and _is_string_dictionary(data, children[0]):
                kind = "list<dictionary>"
        elif _type(data, field_at) == _DURATION:
            kind = "duration"
        metadata = {_string(data, _slot(data, kv, 0)): _string(data, _slot(data, kv, 1))
                    for kv in _vector(data, _slot(data, field_at, 6))}
        found.append(FieldInfo(_string(data, _slot(data, field_at, 0)), kind, metadata))
    return found


def arrow_fields(value: bytes) -> list[tuple[str, bool]]:
    """(name, is a dictionary of strings) of each field of an ARROW:schema entry."""
    return [(f.name, f.kind == "dictionary") for f in field_infos(value)]
