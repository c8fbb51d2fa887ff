"""mfdiag's MCAP writer against mcap.writer.Writer: the same messages, metadata, schemas,
channels and statistics, through mcap's indexed and streaming readers with CRCs checked."""

from __future__ import annotations

import io
import zlib
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from mfdiag.logs.mcapwrite import McapWriter


def _write(writer: Writer | McapWriter) -> None:
    writer.start(profile="mfdiag", library="test")
    writer.add_metadata("mfdiag", {"a": "1", "b": "two"})
    s1 = writer.register_schema("A", "jsonschema", b'{"type": "object"}')
    s2 = writer.register_schema("B", "jsonschema", b"{}")
    c1 = writer.register_channel("/a", "json", s1)
    c2 = writer.register_channel("/b", "json", s2)
    for k in range(3000):  # several chunks; /b only now and then, times not all increasing
        t = 1_000 + 10 * k - (5 if k % 7 == 3 else 0)
        writer.add_message(c1, t, b'{"k": %d, "x": [1.5, 2.5]}' % k, t, k)
        if k % 11 == 0:
            writer.add_message(c2, t, b'{"event": %d}' % k, t + 1, k)
    writer.finish()


def _files(tmp_path: Path) -> tuple[bytes, bytes]:
    theirs, ours = tmp_path / "mcap.mcap", tmp_path / "ours.mcap"
    with open(theirs, "wb") as f:
        _write(Writer(f, chunk_size=8192, compression=CompressionType.ZSTD))
    with open(ours, "wb") as f:
        _write(McapWriter(f, chunk_size=8192))
    return theirs.read_bytes(), ours.read_bytes()


def _messages(data: bytes, seekable: bool) -> list[tuple[str, int, int, int, bytes]]:
    f = io.BytesIO(data) if seekable else _Stream(data)
    return [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, ch, m in make_reader(f, validate_crcs=True).iter_messages()]  # fmt: skip


class _Stream(io.RawIOBase):
    """A non-seekable stream: mcap's reader then reads every record in order."""

    def __init__(self, data: bytes) -> None:
        self._f = io.BytesIO(data)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, b: bytearray) -> int:  # type: ignore[override]
        chunk = self._f.read(len(b))
        b[: len(chunk)] = chunk
        return len(chunk)


@pytest.mark.parametrize("seekable", [True, False], ids=["indexed", "streamed"])
def test_same_messages_as_mcaps_writer(tmp_path: Path, seekable: bool) -> None:
    theirs, ours = _files(tmp_path)
    got = _messages(ours, seekable)
    assert len(got) == 3000 + 273
    assert got == _messages(theirs, seekable)


def test_same_summary_and_metadata(tmp_path: Path) -> None:
    theirs, ours = _files(tmp_path)
    a, b = (make_reader(io.BytesIO(d), validate_crcs=True) for d in (theirs, ours))
    sa, sb = a.get_summary(), b.get_summary()
    assert sa is not None and sb is not None and sa.statistics and sb.statistics
    assert sb.statistics == sa.statistics
    assert sb.statistics.chunk_count > 3
    assert sb.schemas == sa.schemas and sb.channels == sa.channels
    # chunk boundaries may differ (mcap's chunks also hold the schemas and channels); the
    # chunk indexes span the messages (the indexed reader above finds them all through them)
    spans = [(c.message_start_time, c.message_end_time) for c in sb.chunk_indexes]
    assert spans[0][0] == sb.statistics.message_start_time
    assert max(e for _, e in spans) == sb.statistics.message_end_time
    assert [m.metadata for m in b.iter_metadata()] == [{"a": "1", "b": "two"}]
    assert b.get_header().profile == "mfdiag"


def test_every_record_checks_out_in_order(tmp_path: Path) -> None:
    """The streaming reader validates every chunk's CRC and the data section's CRC
    against the data-end record; a flipped byte inside a chunk is caught."""
    _, ours = _files(tmp_path)
    kinds = [type(r).__name__ for r in StreamReader(io.BytesIO(ours), validate_crcs=True).records]
    assert kinds[0] == "Header" and kinds[-1] == "Footer" and "DataEnd" in kinds
    assert kinds.count("Message") == 3273 and kinds.count("ChunkIndex") > 3  # chunks opened
    assert "MessageIndex" in kinds and "Statistics" in kinds
    # the data-end record's CRC is of every byte before it, magic included (as mcap's)
    records = list(StreamReader(io.BytesIO(ours)).records)
    end = next(r for r in records if type(r).__name__ == "DataEnd")
    at_end = ours.rindex(bytes([0x0F]) + (4).to_bytes(8, "little"))
    assert end.data_section_crc == zlib.crc32(ours[:at_end]) != 0
    bad = bytearray(ours)
    at = ours.index(b"zstd") + 40  # inside the first chunk's compressed records
    bad[at] ^= 0xFF
    with pytest.raises(Exception):  # noqa: B017 - zstd's or the CRC's error, either will do
        list(StreamReader(io.BytesIO(bytes(bad)), validate_crcs=True).records)
