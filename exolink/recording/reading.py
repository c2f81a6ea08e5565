"""Reading recordings back: file-order iteration that also works on a truncated file.

Every tool (replay, trace, convert, recover) reads through :func:`iter_records`,
which walks the MCAP records in the order the recorder wrote them (that is, in
receive order). With ``tolerant=True`` it stops quietly at the first record that is
cut off or corrupt, which is what a SIGKILLed recorder leaves behind, and reports
where through :class:`ReadState`.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from exolink.messages import Message as ExoMessage
from exolink.messages import decode_any
from exolink.recording.schemas import (
    CAN_FRAME_SCHEMA_NAME,
    JSON,
    MESSAGE_TYPE_BY_SCHEMA,
    original_payload,
)

try:
    from zstandard import ZstdError
except ImportError:  # zstandard comes with mcap; without it no chunk is zstd-compressed
    ZstdError = RuntimeError

# What a cut-off or corrupt tail raises inside the mcap reader (EndOfFile is an
# McapError; lz4 raises RuntimeError on a torn frame, zstandard its own error; struct
# on short fields). A corrupt length field can ask for more memory than exists: that
# MemoryError or OverflowError is the file's fault too (exo fuzz found all three).
TRUNCATION_ERRORS = (
    McapError,
    EOFError,
    ValueError,
    struct.error,
    RuntimeError,
    ZstdError,
    MemoryError,
    OverflowError,
)


class UndefinedChannel(ValueError):
    """A message refers to a channel the recording has not defined: the file is corrupt."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    topic: str
    schema: str
    message_encoding: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes

    @property
    def is_can(self) -> bool:
        return self.schema == CAN_FRAME_SCHEMA_NAME

    @property
    def is_exo_message(self) -> bool:
        return self.schema in MESSAGE_TYPE_BY_SCHEMA

    def payload(self) -> bytes:
        """The bytes that crossed Zenoh (bit-identical)."""
        return original_payload(self.schema, self.data)

    def message(self) -> ExoMessage:
        return decode_any(self.data)

    def json(self) -> dict[str, Any]:
        if self.message_encoding != JSON:
            raise ValueError(f"{self.topic} is not JSON-encoded")
        return json.loads(self.data)


@dataclass
class ReadState:
    records: int = 0
    complete: bool = False  # the footer was reached
    error: str | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)


def iter_records(
    path: Path, *, tolerant: bool = False, state: ReadState | None = None
) -> Iterator[Schema | Channel | Message | Metadata]:
    """Schema, Channel, Message and Metadata records in file order."""
    state = state if state is not None else ReadState()
    with path.open("rb") as stream:
        reader = StreamReader(stream, validate_crcs=True)
        try:
            for record in reader.records:
                state.records += 1
                if isinstance(record, Schema):
                    state.schemas[record.id] = record
                    yield record
                elif isinstance(record, Channel):
                    state.channels[record.id] = record
                    yield record
                elif isinstance(record, Message | Metadata):
                    yield record
                elif isinstance(record, Footer):
                    state.complete = True
        except TRUNCATION_ERRORS as exc:
            if not tolerant:
                raise
            state.error = f"{type(exc).__name__}: {exc}"


def iter_messages(
    path: Path, *, tolerant: bool = False, state: ReadState | None = None
) -> Iterator[RecordedMessage]:
    state = state if state is not None else ReadState()
    for record in iter_records(path, tolerant=tolerant, state=state):
        if not isinstance(record, Message):
            continue
        channel = state.channels.get(record.channel_id)
        if channel is None:
            # Only corruption puts a message before (or without) its channel record.
            error = UndefinedChannel(
                f"message on channel {record.channel_id}, which the recording never defined"
            )
            if not tolerant:
                raise error
            state.error = f"{type(error).__name__}: {error}"
            return
        schema = state.schemas.get(channel.schema_id)
        yield RecordedMessage(
            channel.topic,
            schema.name if schema else "",
            channel.message_encoding,
            record.log_time,
            record.publish_time,
            record.sequence,
            record.data,
        )
