"""A lean MCAP writer for the recorder's hot path.

Why not ``mcap.writer.Writer``: it builds a record object and makes several small
writes per message (~15 µs each on our 2-core VMs), which at 10-15 k messages/s
costs a fifth of a core the control chain needs. Here a message is one
``struct.pack`` into the open chunk and its index entry two integers in an array;
everything written per chunk or per file (chunk, message indexes, summary, footer)
uses the ``mcap`` package's own record classes, so the format is the library's.

Schemas, channels and metadata go into the data section at once (outside chunks,
which the spec allows), so a file cut anywhere still declares every channel whose
messages it holds. ``flush()`` closes the open chunk and hands it to the OS.
"""

from __future__ import annotations

import struct
import zlib
from array import array
from typing import IO

import lz4.frame
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel, byte length of entries


class FastMcapWriter:
    """Chunked, LZ4-compressed MCAP with message and chunk indexes and statistics."""

    def __init__(
        self, stream: IO[bytes], chunk_size: int = 512 * 1024, compression: str = "lz4"
    ) -> None:
        if compression not in ("lz4", ""):
            raise ValueError(f"compression must be 'lz4' or '', got {compression!r}")
        self._stream = stream
        self._offset = 0
        self._chunk_size = chunk_size
        self._compression = compression
        self._chunk = bytearray()
        self._index: dict[int, array] = {}
        self._chunk_start = 0
        self._chunk_end = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time: int | None = None
        self._end_time = 0
        self._finished = False

    # --- plumbing ---------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._offset += len(data)

    def _write_record(self, record: object) -> int:
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        data = builder.end()
        offset = self._offset
        self._write(data)
        return offset

    # --- API (the subset of mcap.writer.Writer the recorder uses) -----------------------
    def start(self, profile: str = "", library: str = "exo-middleware") -> None:
        self._write(MCAP0_MAGIC)
        self._write_record(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._write_record(schema)
        return schema.id

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels.append(channel)
        self._write_record(channel)
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        builder = RecordBuilder()
        Metadata(name=name, metadata=data).write(builder)
        record = builder.end()
        self._metadata_indexes.append(
            MetadataIndex(offset=self._offset, length=len(record), name=name)
        )
        self._write(record)

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        chunk = self._chunk
        if not chunk:
            self._chunk_start = log_time
            self._chunk_end = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = array("Q")
        index.append(log_time)
        index.append(len(chunk))
        chunk += _MESSAGE.pack(
            Opcode.MESSAGE,
            _MESSAGE_FIXED + len(data),
            channel_id,
            sequence & 0xFFFFFFFF,
            log_time,
            publish_time,
        )
        chunk += data
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        if len(chunk) >= self._chunk_size:
            self._finish_chunk()

    def _finish_chunk(self) -> None:
        if not self._chunk:
            return
        raw = bytes(self._chunk)
        data = lz4.frame.compress(raw) if self._compression == "lz4" else raw
        chunk = Chunk(
            compression=self._compression,
            data=data,
            message_start_time=self._chunk_start,
            message_end_time=self._chunk_end,
            uncompressed_crc=zlib.crc32(raw),
            uncompressed_size=len(raw),
        )
        builder = RecordBuilder()
        chunk.write(builder)
        chunk_record = builder.end()
        chunk_offset = self._offset
        index_offsets: dict[int, int] = {}
        parts = [chunk_record]
        position = chunk_offset + len(chunk_record)
        for channel_id, entries in self._index.items():
            body = entries.tobytes()
            if array("Q").itemsize != 8 or struct.pack("=H", 1) != struct.pack("<H", 1):
                raise RuntimeError("the fast MCAP writer needs a little-endian host")
            head = _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(body), channel_id, len(body))
            index_offsets[channel_id] = position
            parts += (head, body)
            position += len(head) + len(body)
        self._write(b"".join(parts))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start,
                message_end_time=self._chunk_end,
                chunk_start_offset=chunk_offset,
                chunk_length=len(chunk_record),
                message_index_offsets=index_offsets,
                message_index_length=position - chunk_offset - len(chunk_record),
                compression=self._compression,
                compressed_size=len(data),
                uncompressed_size=len(raw),
            )
        )
        self._message_count += sum(len(e) // 2 for e in self._index.values())
        if self._start_time is None or self._chunk_start < self._start_time:
            self._start_time = self._chunk_start
        self._end_time = max(self._end_time, self._chunk_end)
        self._chunk = bytearray()
        self._index = {}

    def flush(self) -> None:
        """Close the open chunk and push everything to the OS (no fsync)."""
        self._finish_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Data end, summary (schemas, channels, statistics, indexes) and footer."""
        if self._finished:
            return
        self._finished = True
        self._finish_chunk()
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self._offset
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list) -> None:
            start = builder.count
            for record in records:
                record.write(builder)
            if records:
                offsets.append(
                    SummaryOffset(
                        group_opcode=opcode,
                        group_start=summary_start + start,
                        group_length=builder.count - start,
                    )
                )

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(
            Opcode.STATISTICS,
            [
                Statistics(
                    message_count=self._message_count,
                    schema_count=len(self._schemas),
                    channel_count=len(self._channels),
                    attachment_count=0,
                    metadata_count=len(self._metadata_indexes),
                    chunk_count=len(self._chunk_indexes),
                    message_start_time=self._start_time or 0,
                    message_end_time=self._end_time,
                    channel_message_counts=dict(self._counts),
                )
            ],
        )
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc
        )
        self._write(summary)
        self._write_record(
            Footer(
                summary_start=summary_start,
                summary_offset_start=summary_offset_start,
                summary_crc=crc,
            )
        )
        self._write(MCAP0_MAGIC)
        self._stream.flush()
