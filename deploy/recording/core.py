"""The recorder's core: payloads in, MCAP records out, sequence gaps counted. No I/O.

The core is handed an MCAP ``Writer`` (anything with ``register_schema``,
``register_channel``, ``add_message``) and is fed ``(key, payload, receive_ns)``
and CAN frames by the node shell (:mod:`deploy.recording.recorder`), which owns
the sockets, the threads and the clock.

Sequence numbers prove completeness: every exo payload carries its publisher's
``seq`` (from 1, +1 per message), so a hole inside a key's stream is a lost message.
A key first seen at ``seq > 1`` started before the recorder subscribed; that is
reported as ``first_seq``, not as a gap. A restart (seq back to 1) is not loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from exolink import keys
from exolink.errors import DecodeError
from exolink.messages import is_batch, split_batch
from exolink.recording.schemas import (
    CAN_SCHEMA,
    CAN_TOPIC,
    RAW_SCHEMA,
    STATUS_SCHEMA,
    SchemaDef,
    can_frame_json,
    classify_payload,
    raw_message,
)


class McapSink(Protocol):
    def register_schema(self, name: str, encoding: str, data: bytes) -> int: ...

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str] = ...
    ) -> int: ...

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None: ...


@dataclass
class KeySequence:
    """Per-key sequence bookkeeping.

    Missing messages are counted per run of the publisher (a restart at seq 1 starts
    a new run) as ``span − received``, so a message that arrives late (two threads of
    one publisher racing, as a node's final status does) is reordered, not lost.
    """

    count: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    restarts: int = 0
    out_of_order: int = 0
    _run_first: int = 0
    _run_max: int = 0
    _run_count: int = 0
    _closed_missing: int = 0

    def observe(self, seq: int) -> None:
        self.count += 1
        last = self.last_seq
        if last is None:
            self.first_seq = seq
            self._run_first = self._run_max = seq
        elif seq == 1 and last != 0 and self._run_max > 1:
            self.restarts += 1
            self._closed_missing += self._missing()
            self._run_first = self._run_max = seq
            self._run_count = 0
        elif seq <= last:
            self.out_of_order += 1
        self._run_count += 1
        if seq > self._run_max:
            self._run_max = seq
        self.last_seq = seq

    def _missing(self) -> int:
        return max(0, self._run_max - self._run_first + 1 - self._run_count)

    @property
    def gaps(self) -> int:
        return self._closed_missing + self._missing()

    def as_dict(self) -> dict[str, Any]:
        return {
            "messages": self.count,
            "first_seq": self.first_seq,
            "last_seq": self.last_seq,
            "gaps": self.gaps,
            "restarts": self.restarts,
            "out_of_order": self.out_of_order,
        }


class SequenceBook:
    """Sequence accounting for many keys (used by the recorder and by the readers)."""

    def __init__(self) -> None:
        self.keys: dict[str, KeySequence] = {}

    def observe(self, key: str, seq: int) -> None:
        entry = self.keys.get(key)
        if entry is None:
            entry = self.keys[key] = KeySequence()
        entry.observe(seq)

    @property
    def total_gaps(self) -> int:
        return sum(k.gaps for k in self.keys.values())

    def as_dict(self) -> dict[str, dict[str, Any]]:
        return {key: self.keys[key].as_dict() for key in sorted(self.keys)}


@dataclass
class CanFrameIn:
    """A CAN frame as the shell read it (python-can objects stay in the shell)."""

    timestamp_ns: int
    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_remote_frame: bool = False
    is_error_frame: bool = False
    bus_timestamp_s: float = 0.0


def _zenoh_channel_metadata(key: str) -> dict[str, str]:
    device = keys.split_device(key)[0]
    return {"source": "zenoh", **({"device": device} if device else {})}


@dataclass
class RecordingCore:
    sink: McapSink
    can_channel: str = ""
    # The exoskeleton whose CAN bus is recorded (a bus belongs to one device).
    can_device: str | None = None
    can_names: dict[int, str] = field(default_factory=dict)
    sequences: SequenceBook = field(default_factory=SequenceBook)
    bytes_in: int = 0
    can_frames: int = 0
    can_error_frames: int = 0
    raw_payloads: int = 0
    _schemas: dict[str, int] = field(default_factory=dict)
    _channels: dict[str, tuple[int, SchemaDef]] = field(default_factory=dict)
    _last_log_ns: int = 0

    def _schema_id(self, schema: SchemaDef) -> int:
        sid = self._schemas.get(schema.name)
        if sid is None:
            sid = self._schemas[schema.name] = self.sink.register_schema(
                schema.name, schema.encoding, schema.data
            )
        return sid

    def _channel(self, topic: str, schema: SchemaDef, metadata: dict[str, str]) -> int:
        # A key's channel follows its first payload's schema; a payload of another
        # schema on the same key (a bug somewhere) gets a channel of its own.
        name = topic
        entry = self._channels.get(name)
        if entry is not None and entry[1] is schema:
            return entry[0]
        if entry is not None:
            name = f"{topic}#{schema.name}"
            entry = self._channels.get(name)
            if entry is not None:
                return entry[0]
        cid = self.sink.register_channel(
            topic, schema.message_encoding, self._schema_id(schema), metadata
        )
        self._channels[name] = (cid, schema)
        return cid

    def _log_time(self, receive_ns: int) -> int:
        # log_time never goes backwards: CAN frames and Zenoh samples arrive on
        # different threads, and MCAP tools expect non-decreasing log times.
        if receive_ns < self._last_log_ns:
            receive_ns = self._last_log_ns
        self._last_log_ns = receive_ns
        return receive_ns

    def on_payload(self, key: str, payload: bytes, receive_ns: int) -> None:
        if is_batch(payload):
            # A batch is stored as its items, so a recording holds the messages the
            # publisher made, whatever way they travelled (exolink/messages.py).
            try:
                items = split_batch(payload)
            except DecodeError:
                items = [payload]  # kept whole, as raw bytes, rather than lost
            for item in items:
                self._on_message_payload(key, item, receive_ns)
            return
        self._on_message_payload(key, payload, receive_ns)

    def _on_message_payload(self, key: str, payload: bytes, receive_ns: int) -> None:
        schema, seq, stamp_ns = classify_payload(key, payload)
        entry = self._channels.get(key)
        cid = (
            entry[0]
            if entry is not None and entry[1] is schema
            else self._channel(key, schema, _zenoh_channel_metadata(key))
        )
        data = payload
        if schema is RAW_SCHEMA:
            self.raw_payloads += 1
            data = raw_message(payload)
        else:
            self.sequences.observe(key, seq)
        self.bytes_in += len(payload)
        log_time = self._log_time(receive_ns)
        # Status JSON keeps its own stamp inside; its publish_time is the receive time
        # because a node's final status can race its periodic one (out of stamp order).
        publish_time = stamp_ns if schema is not STATUS_SCHEMA and stamp_ns else log_time
        self.sink.add_message(cid, log_time, data, publish_time, seq)

    def on_can(self, frame: CanFrameIn, signals: dict[str, Any] | None = None) -> None:
        self.can_frames += 1
        if frame.is_error_frame:
            self.can_error_frames += 1
        cid = self._channel(
            CAN_TOPIC,
            CAN_SCHEMA,
            {
                "source": "can",
                "channel": self.can_channel,
                **({"device": self.can_device} if self.can_device else {}),
            },
        )
        data = can_frame_json(
            self.can_frames,
            frame.timestamp_ns,
            self.can_channel,
            frame.arbitration_id,
            frame.data,
            is_extended_id=frame.is_extended_id,
            is_remote_frame=frame.is_remote_frame,
            is_error_frame=frame.is_error_frame,
            bus_timestamp_s=frame.bus_timestamp_s,
            name=self.can_names.get(frame.arbitration_id, "UNKNOWN"),
            signals=signals,
        )
        self.bytes_in += len(frame.data)
        self.sink.add_message(
            cid, self._log_time(frame.timestamp_ns), data, frame.timestamp_ns, self.can_frames
        )

    def summary(self) -> dict[str, Any]:
        return {
            "topics": self.sequences.as_dict(),
            "sequence_gaps": self.sequences.total_gaps,
            "can_frames": self.can_frames,
            "can_error_frames": self.can_error_frames,
            "raw_payloads": self.raw_payloads,
            "payload_bytes": self.bytes_in,
        }
