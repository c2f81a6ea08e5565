"""``exo recover``: a complete MCAP from a recording cut off by a crash or SIGKILL.

The recorder finishes a chunk every flush period, so a killed recorder leaves a
file that is valid up to its last whole chunk but lacks the summary, the chunk
index and the footer. Recovery reads it as far as it is valid (tolerant
:func:`~exolink.recording.reading.iter_records`) and writes every schema, channel,
message and metadata record into a new, fully indexed file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from deploy.recording.core import SequenceBook
from exolink.recording.reading import ReadState, iter_records
from exolink.recording.schemas import CAN_FRAME_SCHEMA_NAME, RAW_SCHEMA_NAME, classify_payload


@dataclass
class RecoveryResult:
    source: Path
    output: Path
    messages: int = 0
    was_complete: bool = False
    stopped_at: str | None = None
    sequences: SequenceBook = field(default_factory=SequenceBook)
    last_log_time_ns: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "source": str(self.source),
            "output": str(self.output),
            "messages": self.messages,
            "source_was_complete": self.was_complete,
            "stopped_at": self.stopped_at,
            "sequence_gaps": self.sequences.total_gaps,
            "last_log_time_ns": self.last_log_time_ns,
            "topics": self.sequences.as_dict(),
        }


def recover(source: Path, output: Path, chunk_size: int = 1024 * 1024) -> RecoveryResult:
    if source.resolve() == output.resolve():
        raise ValueError("recover writes a new file; choose an output other than the source")
    result = RecoveryResult(source, output)
    state = ReadState()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, tuple[int, Channel]] = {}
    with output.open("wb") as stream:
        writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.LZ4)
        writer.start(profile="exo", library="exo-middleware recover")
        for record in iter_records(source, tolerant=True, state=state):
            if isinstance(record, Schema):
                schema_ids[record.id] = writer.register_schema(
                    record.name, record.encoding, record.data
                )
            elif isinstance(record, Channel):
                channel_ids[record.id] = (
                    writer.register_channel(
                        record.topic,
                        record.message_encoding,
                        schema_ids.get(record.schema_id, 0),
                        dict(record.metadata),
                    ),
                    record,
                )
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Message):
                known = channel_ids.get(record.channel_id)
                if known is None:
                    # A message on a channel never defined: corruption; what came
                    # before it is kept, as after a cut (exo fuzz found it).
                    state.error = (
                        f"message on channel {record.channel_id}, which the recording never defined"
                    )
                    break
                new_id, channel = known
                writer.add_message(
                    new_id, record.log_time, record.data, record.publish_time, record.sequence
                )
                result.messages += 1
                result.last_log_time_ns = record.log_time
                schema = state.schemas.get(channel.schema_id)
                if schema is not None and schema.name not in (
                    RAW_SCHEMA_NAME,
                    CAN_FRAME_SCHEMA_NAME,
                ):
                    _, seq, _ = classify_payload(channel.topic, record.data)
                    result.sequences.observe(channel.topic, seq)
        writer.finish()
    result.was_complete = state.complete
    result.stopped_at = state.error
    return result
