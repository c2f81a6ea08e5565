"""MCAP schemas: the project's fixed-struct messages as ``ros1``, CAN frames as JSON.

Why ``ros1`` for the hot-path messages: ROS 1 serialisation is little-endian, packed,
without padding, and writes fixed-size arrays without a length prefix. That is exactly
the layout of :mod:`exolink.messages`, so every payload that crossed Zenoh *is* a valid
ROS 1 message of the ``ros1msg`` schema generated below from the same struct format.
The recorder therefore stores the payload unchanged: zero encoding cost at 10-15 k
messages/s, replay is bit-exact by construction, and Foxglove (and every MCAP reader
with ROS 1 support) decodes the fields by name. Enumerations become uint8 fields with
named constants in the schema text.

Low-rate JSON topics (``exo/{device}/status/*``) are stored as the JSON they are
(``json`` + ``jsonschema``). CAN frames use the documented JSON schema
:data:`CAN_FRAME_SCHEMA` (``exo.CanFrame``). A payload that matches no known message
keeps its bytes under the ``exo.RawPayload`` schema (``ros1``: ``uint8[] data``).
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any

from exolink import keys
from exolink.messages import (
    HEADER,
    HEADER_SIZE,
    MESSAGE_TYPES,
    SEGMENTS,
    SIDES,
    AssistState,
    GaitState,
    Message,
)

ROS1 = "ros1"
ROS1_SCHEMA = "ros1msg"
JSON = "json"
JSON_SCHEMA = "jsonschema"

RAW_SCHEMA_NAME = "exo/RawPayload"
STATUS_SCHEMA_NAME = "exo.StatusReport"
CAN_FRAME_SCHEMA_NAME = "exo.CanFrame"
CAN_TOPIC = "can/frames"

_ROS1_TYPES = {
    "B": "uint8",
    "b": "int8",
    "H": "uint16",
    "h": "int16",
    "I": "uint32",
    "i": "int32",
    "Q": "uint64",
    "q": "int64",
    "f": "float32",
    "d": "float64",
    "?": "bool",
}
_HEADER_FIELDS = ("schema_id", "version", "flags", "seq", "stamp_ns", "origin_ns")
# Names of the enumerated uint8 fields, documented as ROS 1 constants in the schema.
_CONSTANTS: dict[str, dict[str, int]] = {
    "side": {f"SIDE_{name.upper()}": i for i, name in enumerate(SIDES)},
    "segment": {f"SEGMENT_{name.upper()}": i for i, name in enumerate(SEGMENTS)},
    "state": {f"STATE_{m.name}": int(m) for m in GaitState},
    "assist_state": {f"ASSIST_{m.name}": int(m) for m in AssistState},
}


def _format_tokens(fmt: str) -> list[tuple[int, str]]:
    return [(int(n) if n else 1, code) for n, code in re.findall(r"(\d*)([A-Za-z?])", fmt)]


def _field_names(msg_type: type[Message]) -> list[str]:
    # Body fields in declaration order are the struct's fields in order (messages.py).
    header = {"seq", "stamp_ns", "origin_ns", "flags"}
    return [f.name for f in fields(msg_type) if f.name not in header]


def ros1_schema_text(msg_type: type[Message]) -> str:
    """The ``ros1msg`` definition whose serialisation equals ``msg_type``'s payload."""
    lines = [
        f"# exo {msg_type.__name__} v{msg_type.VERSION}: exolink/messages.py, docs/recording.md",
        "# 24-byte header, common to every exo message",
    ]
    for name, (_count, code) in zip(_HEADER_FIELDS, _format_tokens(HEADER.format), strict=True):
        lines.append(f"{_ROS1_TYPES[code]} {name}")
    lines.append("# body")
    names = _field_names(msg_type)
    tokens = _format_tokens(msg_type._BODY.format)
    if len(names) != len(tokens):
        raise TypeError(f"{msg_type.__name__}: fields and struct format disagree")
    for name, (count, code) in zip(names, tokens, strict=True):
        array = f"[{count}]" if count > 1 else ""
        lines.append(f"{_ROS1_TYPES[code]}{array} {name}")
        for constant, value in _CONSTANTS.get(name, {}).items():
            lines.append(f"{_ROS1_TYPES[code]} {constant}={value}")
    return "\n".join(lines) + "\n"


def schema_name(msg_type: type[Message]) -> str:
    return f"exo/{msg_type.__name__}"


@dataclass(frozen=True, slots=True)
class SchemaDef:
    name: str
    encoding: str  # schema encoding
    data: bytes
    message_encoding: str


STRUCT_SCHEMAS: dict[int, SchemaDef] = {
    sid: SchemaDef(schema_name(cls), ROS1_SCHEMA, ros1_schema_text(cls).encode(), ROS1)
    for sid, cls in MESSAGE_TYPES.items()
}
MESSAGE_TYPE_BY_SCHEMA: dict[str, type[Message]] = {
    schema_name(cls): cls for cls in MESSAGE_TYPES.values()
}

RAW_SCHEMA = SchemaDef(
    RAW_SCHEMA_NAME,
    ROS1_SCHEMA,
    b"# a payload that matched no exo message, unchanged\nuint8[] data\n",
    ROS1,
)

STATUS_JSON_SCHEMA: dict[str, Any] = {
    "title": STATUS_SCHEMA_NAME,
    "type": "object",
    "description": "exo/{device}/status/{service}: the service's own JSON, stored unchanged",
    "properties": {
        "schema": {"type": "string"},
        "version": {"type": "integer"},
        "service": {"type": "string"},
        "state": {"type": "string"},
        "seq": {"type": "integer"},
        "stamp_ns": {"type": "integer"},
        "counters": {"type": "object"},
    },
    "required": ["service", "state", "seq", "stamp_ns"],
}
STATUS_SCHEMA = SchemaDef(
    STATUS_SCHEMA_NAME, JSON_SCHEMA, json.dumps(STATUS_JSON_SCHEMA, sort_keys=True).encode(), JSON
)

CAN_FRAME_SCHEMA: dict[str, Any] = {
    "title": CAN_FRAME_SCHEMA_NAME,
    "type": "object",
    "description": "One CAN frame as read by the recorder's bus client (docs/recording.md).",
    "properties": {
        "seq": {"type": "integer", "description": "recorder's frame counter, from 1"},
        "timestamp_ns": {
            "type": "integer",
            "description": "recorder wall clock (time.time_ns) at reading, ns",
        },
        "bus_timestamp_s": {
            "type": "number",
            "description": "python-can Message.timestamp (backend's clock)",
        },
        "channel": {"type": "string", "description": "the bus the frame was read from"},
        "arbitration_id": {"type": "integer"},
        "is_extended_id": {"type": "boolean"},
        "is_remote_frame": {"type": "boolean"},
        "is_error_frame": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data_hex": {"type": "string", "description": "payload bytes, lowercase hex"},
        "name": {"type": "string", "description": "DBC message name, UNKNOWN if none"},
        "signals": {
            "type": "object",
            "description": "DBC-decoded signals (only with exo record --decode-can)",
        },
    },
    "required": [
        "seq",
        "timestamp_ns",
        "arbitration_id",
        "is_extended_id",
        "is_remote_frame",
        "is_error_frame",
        "dlc",
        "data_hex",
    ],
}
CAN_SCHEMA = SchemaDef(
    CAN_FRAME_SCHEMA_NAME, JSON_SCHEMA, json.dumps(CAN_FRAME_SCHEMA, sort_keys=True).encode(), JSON
)

_SCHEMA_ID = struct.Struct("<H")


def classify_payload(key: str, payload: bytes) -> tuple[SchemaDef, int, int]:
    """(schema, seq, stamp_ns) for a Zenoh payload; cheap, never raises.

    Only the header is read: the recorder stores payloads unchanged, and a payload
    whose length does not match its schema is kept as raw bytes rather than lost.
    """
    if keys.is_status(key):
        try:
            tree = json.loads(payload)
            return STATUS_SCHEMA, int(tree["seq"]), int(tree["stamp_ns"])
        except (ValueError, KeyError, TypeError):
            return RAW_SCHEMA, 0, 0
    if len(payload) >= HEADER_SIZE:
        schema = STRUCT_SCHEMAS.get(_SCHEMA_ID.unpack_from(payload)[0])
        if (
            schema is not None
            and len(payload)
            == HEADER_SIZE + MESSAGE_TYPES[_SCHEMA_ID.unpack_from(payload)[0]]._BODY.size
        ):
            _, _, _, seq, stamp_ns, _ = HEADER.unpack_from(payload)
            return schema, seq, stamp_ns
    return RAW_SCHEMA, 0, 0


def raw_message(payload: bytes) -> bytes:
    """``exo/RawPayload`` serialisation: ROS 1 ``uint8[]`` is a uint32 length + bytes."""
    return struct.pack("<I", len(payload)) + payload


def original_payload(schema: str, data: bytes) -> bytes:
    """The bytes that were published, from a recorded message of ``schema``."""
    if schema == RAW_SCHEMA_NAME:
        (length,) = struct.unpack_from("<I", data)
        return data[4 : 4 + length]
    return data


def can_frame_json(
    seq: int,
    timestamp_ns: int,
    channel: str,
    arbitration_id: int,
    data: bytes,
    *,
    is_extended_id: bool = False,
    is_remote_frame: bool = False,
    is_error_frame: bool = False,
    bus_timestamp_s: float = 0.0,
    name: str | None = None,
    signals: dict[str, Any] | None = None,
) -> bytes:
    """One ``exo.CanFrame`` JSON object.

    Formatted by hand: it runs for every frame (~3 k/s) and is 4x cheaper than
    ``json.dumps``; the strings are JSON-escaped by ``json.dumps`` (cached per value).
    """
    text = (
        f'{{"seq":{seq},"timestamp_ns":{timestamp_ns},'
        f'"bus_timestamp_s":{float(bus_timestamp_s)!r},"channel":{_json_str(channel)},'
        f'"arbitration_id":{arbitration_id},"is_extended_id":{_BOOL[is_extended_id]},'
        f'"is_remote_frame":{_BOOL[is_remote_frame]},'
        f'"is_error_frame":{_BOOL[is_error_frame]},"dlc":{len(data)},'
        f'"data_hex":"{data.hex()}"'
    )
    if name is not None:
        text += f',"name":{_json_str(name)}'
    if signals:
        text += f',"signals":{json.dumps(signals, allow_nan=False, default=str)}'
    return (text + "}").encode()


_BOOL = {False: "false", True: "true"}


@lru_cache(maxsize=1024)
def _json_str(value: str) -> str:
    return json.dumps(value)
