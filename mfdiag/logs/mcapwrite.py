"""An MCAP writer for many small messages: mcap.writer.Writer's file, written faster.

The layout is the one ``mcap.writer.Writer`` writes with its defaults (MCAP spec,
https://mcap.dev/spec): magic, header, then schemas, channels and metadata records and
zstd chunks, each chunk followed by its message indexes; a data-end record with the data
section's CRC; a summary of schemas, channels, statistics, chunk indexes and metadata
indexes with summary offsets; the footer with the summary's CRC. Every record but one is
encoded by the mcap package's own record classes. The exception is the message record,
the per-message cost of a replay's diagnosis.mcap (100k of them in a 100k-step replay):
here it is one ``struct.pack`` of its fixed fields, where mcap's writer builds a record
object and writes its fields one by one (about a third of the cost, measured in
docs/files.md). Schemas and channels are written to the data section before the
chunks that use them (the spec allows either place).
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import IO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

__all__ = ["MAGIC", "McapWriter"]

MAGIC = b"\x89MCAP0\r\n"
#: opcode, record length, channel id, sequence, log time, publish time
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = _MESSAGE.size - 9
#: opcode, record length, channel id, byte length of the (log time, offset) pairs
_INDEX = struct.Struct("<BQHI")
#: uncompressed bytes of messages per chunk (mcap.writer's default)
CHUNK_SIZE = 1024 * 1024


class McapWriter:
    """Write an MCAP file to ``f`` (opened for binary writing; not closed by ``finish``)."""

    def __init__(self, f: IO[bytes], chunk_size: int = CHUNK_SIZE) -> None:
        self.f, self.chunk_size = f, chunk_size
        self.pos, self.crc = 0, 0  # bytes written, CRC of the data section so far
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.stats = Statistics(
            attachment_count=0, channel_count=0, channel_message_counts=defaultdict(int),
            chunk_count=0, message_count=0, message_end_time=0, message_start_time=0,
            metadata_count=0, schema_count=0,
        )  # fmt: skip
        # the open chunk: its message records and their index by channel
        self.parts: list[bytes] = []
        self.size = 0
        self.index: dict[int, list[tuple[int, int]]] = {}

    def _write(self, data: bytes) -> None:
        self.f.write(data)
        self.crc = zlib.crc32(data, self.crc)
        self.pos += len(data)

    def _record(self, record: McapRecord) -> int:
        """Write one record; its length in bytes."""
        b = RecordBuilder()
        record.write(b)
        data = b.end()
        self._write(data)
        return len(data)

    def start(self, profile: str, library: str) -> None:
        self._write(MAGIC)
        self._record(Header(profile=profile, library=library))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._chunk()
        offset = self.pos
        length = self._record(Metadata(name=name, metadata=data))
        self.metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self.stats.metadata_count += 1

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self.schemas) + 1, data=data, encoding=encoding, name=name)
        self.schemas.append(schema)
        self.stats.schema_count += 1
        self._chunk()
        self._record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(id=len(self.channels) + 1, topic=topic, metadata={},
                          message_encoding=message_encoding, schema_id=schema_id)  # fmt: skip
        self.channels.append(channel)
        self.stats.channel_count += 1
        self._chunk()
        self._record(channel)
        return channel.id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        """mcap.writer.Writer.add_message."""
        self.parts.append(_MESSAGE.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id,
                                        sequence, log_time, publish_time))  # fmt: skip
        self.parts.append(data)
        entries = self.index.get(channel_id)
        if entries is None:
            entries = self.index[channel_id] = []
        entries.append((log_time, self.size))
        self.size += _MESSAGE.size + len(data)
        if self.size >= self.chunk_size:
            self._chunk()

    def flush(self) -> None:
        """Close the open chunk and flush the file: every message so far is readable."""
        self._chunk()
        self.f.flush()

    def _chunk(self) -> None:
        """Write the open chunk, then its message indexes (one per channel, by id)."""
        if not self.index:
            return
        data = b"".join(self.parts)
        compressed = zstandard.compress(data)
        start = self.pos
        times = [t for entries in self.index.values() for t, _ in entries]
        first, last = min(times), max(times)
        length = self._record(Chunk(compression="zstd", data=compressed, message_start_time=first,
                                    message_end_time=last, uncompressed_crc=zlib.crc32(data),
                                    uncompressed_size=len(data)))  # fmt: skip
        offsets, index_start = {}, self.pos
        for cid in sorted(self.index):
            offsets[cid] = self.pos
            entries = self.index[cid]
            self.stats.channel_message_counts[cid] += len(entries)
            # MessageIndex: channel id, then (log time, offset) pairs, as one array
            pairs = np.array(entries, dtype="<u8").tobytes()
            self._write(_INDEX.pack(Opcode.MESSAGE_INDEX, 6 + len(pairs), cid, len(pairs)) + pairs)
        self.chunk_indexes.append(ChunkIndex(
            chunk_length=length, chunk_start_offset=start, compression="zstd",
            compressed_size=len(compressed), message_end_time=last,
            message_index_length=self.pos - index_start, message_index_offsets=offsets,
            message_start_time=first, uncompressed_size=len(data),
        ))  # fmt: skip
        st = self.stats
        if st.message_count == 0:
            st.message_start_time = first
        st.message_start_time = min(st.message_start_time, first)
        st.message_end_time = max(st.message_end_time, last)
        st.message_count += len(times)
        st.chunk_count += 1
        self.parts, self.size, self.index = [], 0, {}

    def finish(self) -> None:
        """The last chunk, the data end, the summary and the footer."""
        self._chunk()
        self._record(DataEnd(data_section_crc=self.crc))
        summary_start = self.pos
        b = RecordBuilder()
        offsets = []
        groups: tuple[tuple[int, list[McapRecord]], ...] = (
            (Opcode.SCHEMA, list(self.schemas)),
            (Opcode.CHANNEL, list(self.channels)),
            (Opcode.STATISTICS, [self.stats]),
            (Opcode.CHUNK_INDEX, list(self.chunk_indexes)),
            (Opcode.METADATA_INDEX, list(self.metadata_indexes)),
        )
        for opcode, records in groups:
            first = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + first,
                                         group_length=b.count - first))  # fmt: skip
        offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start),
                         zlib.crc32(summary))  # fmt: skip
        self.f.write(summary)
        fb = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=offset_start,
               summary_crc=crc).write(fb)  # fmt: skip
        self.f.write(fb.end())
        self.f.write(MAGIC)
