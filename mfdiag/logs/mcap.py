"""The streaming MCAP reader: records checked one chunk at a time, steps assembled per agent."""

from __future__ import annotations

import itertools
import struct
import time
from collections.abc import Callable, Iterator
from io import BytesIO
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
import orjson
from numpy.typing import NDArray

from mfdiag.exits import EXIT_BAD_INPUT
from mfdiag.logs.assemble import Assembler, Binding
from mfdiag.logs.cdr import Encapsulation
from mfdiag.logs.decode import Decoders, column_getter, getter
from mfdiag.logs.mapping import UNIT_NS, Mapping, default_topology, mapped_topology
from mfdiag.logs.records import (
    METADATA_NAME,
    RECORD_LIMIT,
    TOPIC_IO,
    TOPIC_TRUTH,
    LogError,
    LogStep,
    Source,
    decode_metadata,
)

Array = NDArray[np.float64]


# ----- MCAP -------------------------------------------------------------------------------
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
_OP_CHUNK, _OP_METADATA, _OP_DATA_END = 0x06, 0x0C, 0x0F


class _Records:
    """The top-level records of an MCAP file, read by hand so that a cut or a growing
    file is detected at a record boundary and reported with its byte offset."""

    def __init__(self, path: Path, follow: bool, poll: float, idle: float | None = None) -> None:
        self.path = path
        self.follow = follow
        self.poll = poll
        self.idle = idle
        self.f: IO[bytes] = open(path, "rb")
        self.offset = 0
        try:
            self._read_exact(8, 0, "the magic")
        except BaseException:
            self.f.close()
            raise
        self.offset = 8

    def close(self) -> None:
        self.f.close()

    def _read_exact(self, n: int, at: int, what: str) -> bytes:
        """``n`` bytes from byte ``at`` (the current position); waits for them in follow mode."""
        buf = self.f.read(n)
        grew = time.monotonic()
        while len(buf) < n:
            if not self.follow:
                raise LogError(
                    f"{self.path}: log cut at byte {at + len(buf)} inside {what}; every "
                    "complete chunk before it was replayed; re-copy the file if it should "
                    "be whole"
                )
            if self.idle is not None and time.monotonic() - grew > self.idle:
                raise LogError(
                    f"{self.path}: the log has not grown for {self.idle:g} s (at byte "
                    f"{at + len(buf)}, inside {what}): its writer stopped? every complete "
                    "chunk before it was replayed"
                )
            time.sleep(self.poll)
            more = self.f.read(n - len(buf))
            if more:
                buf, grew = buf + more, time.monotonic()
        return buf

    def __iter__(self) -> Iterator[tuple[int, int, bytes]]:
        while True:
            start = self.offset
            what = f"the record at byte {start}"
            opcode, length = struct.unpack("<BQ", self._read_exact(9, start, what))
            if length > RECORD_LIMIT:
                raise LogError(
                    f"{self.path}: corrupt record at byte {start} (length {length}); "
                    "everything before it was replayed"
                )
            # a length running past the end of the file reads as a cut: the two look alike
            body = self._read_exact(length, start + 9, f"{what} ({length} bytes)")
            self.offset = start + 9 + length
            yield start, opcode, body
            if opcode == _OP_FOOTER:
                return


def _parse(path: Path, offset: int, what: str, fn: Callable[..., Any], *args: Any) -> Any:
    """Run a record decoder; any failure of the bytes is a one-line LogError."""
    import zstandard
    from mcap.exceptions import McapError

    try:
        return fn(*args)
    except (McapError, struct.error, ValueError, UnicodeDecodeError, zstandard.ZstdError,
            RuntimeError, MemoryError) as exc:  # fmt: skip
        raise LogError(
            f"{path}: corrupt {what} at byte {offset} ({exc}); everything before it was replayed"
        ) from None


def _split_field(spec: str, where: str) -> tuple[str, str]:
    topic, sep, fld = spec.rpartition(":")
    if not sep or not topic or not fld:
        raise LogError(f"{where}: {spec!r} is not TOPIC:FIELD", EXIT_BAD_INPUT)
    return topic, fld


def open_mcap(
    path: Path, mapping: Mapping, follow: bool, poll: float, idle: float | None = None
) -> Source:
    records = _Records(path, follow, poll, idle)
    try:
        return _mcap_source(path, records, mapping)
    except BaseException:
        records.close()
        raise


def _mcap_source(path: Path, records: _Records, mapping: Mapping) -> Source:
    from mcap.data_stream import ReadDataStream
    from mcap.records import Header, Metadata

    it = iter(records)
    meta: dict[str, str] = {}
    pending: list[tuple[int, int, bytes]] = []
    deferred: LogError | None = None
    # read up to the first chunk or message: the header, metadata, schemas, channels
    try:
        for offset, opcode, body in it:
            stream = ReadDataStream(BytesIO(body))
            if opcode == _OP_HEADER:
                _parse(path, offset, "header", Header.read, stream)
            elif opcode == _OP_METADATA:
                rec = _parse(path, offset, "metadata", Metadata.read, stream)
                if rec.name == METADATA_NAME:
                    meta = rec.metadata
            elif opcode in (_OP_SCHEMA, _OP_CHANNEL):
                pending.append((offset, opcode, body))
            elif opcode in (_OP_CHUNK, _OP_MESSAGE, _OP_DATA_END, _OP_FOOTER):
                pending.append((offset, opcode, body))
                break
    except LogError as exc:
        if not meta and not mapping.has_mcap_fields:
            raise
        deferred = exc  # the log is cut in its first chunk: replay diagnoses zero steps
    metadata = decode_metadata(path, meta)
    native = bool(metadata) and not mapping.has_mcap_fields
    if native:
        n = int(metadata["n_agents"])
        topo = metadata["topology"]
        u_specs: tuple[str, ...] = (f"{TOPIC_IO}:u",)
        y_specs: tuple[str, ...] = (f"{TOPIC_IO}:y",)
        ref_spec: str | None = f"{TOPIC_IO}:reference"
    else:
        if not mapping.has_mcap_fields:
            raise LogError(
                f"{path}: not an mfdiag log (no mfdiag metadata); say where u and y are "
                "with --u/--y TOPIC:FIELD or a --mapping file",
                EXIT_BAD_INPUT,
            )
        u_specs, y_specs, ref_spec = mapping.u, mapping.y, mapping.reference
        n = mapping.n_agents or (len(u_specs) if len(u_specs) > 1 else 0)
        if n == 0 and u_specs:  # one fleet field: its first message says how many agents
            n = _fleet_size(path, pending, u_specs[0])
        if n == 0:
            raise LogError(
                f"{path}: one u field for all agents and no message of it in the first "
                "chunk: say how many with --agents N",
                EXIT_BAD_INPUT,
            )
        if len(u_specs) not in (1, n):
            raise LogError(
                f"{path}: {len(u_specs)} u fields for {n} agents: give one per agent or one "
                "array field",
                EXIT_BAD_INPUT,
            )
        topo = default_topology(n)
    topo_from: Literal["log", "mapping", "default"] = "log" if native else "default"
    labels = tuple(spec.split(":")[0] for spec in u_specs) if len(u_specs) > 1 else ()
    mapped = mapped_topology(mapping, labels)
    if mapped is not None:
        topo, topo_from = mapped, "mapping"
    if topo.n_agents != n:
        raise LogError(f"{path}: topology has {topo.n_agents} agents, the log {n}", EXIT_BAD_INPUT)
    bindings: dict[str, list[Binding]] = {}

    def bind(spec: str, kind: str, agents: slice | int | None) -> None:
        topic, fld = _split_field(spec, str(path))
        try:
            get = getter(fld)
        except ValueError:
            raise LogError(
                f"{path}: {spec!r}: an index in [ ] must be a whole number, as in y[2]",
                EXIT_BAD_INPUT,
            ) from None
        binding = Binding(kind, get, agents, spec, column_getter(fld))
        bindings.setdefault(topic, []).append(binding)

    for kind, specs in (("u", u_specs), ("y", y_specs)):
        for i, spec in enumerate(specs):
            bind(spec, kind, slice(0, n) if len(specs) == 1 else i)
    if ref_spec:
        bind(ref_spec, "reference", None)
    if native:
        bind(f"{TOPIC_IO}:k", "k", None)
        for kind in ("fault", "faulty", "output"):
            bind(f"{TOPIC_TRUTH}:{kind}", kind, slice(0, n))
    else:  # the user's own truth, if mapped
        for kind, specs in (("faulty", mapping.faulty), ("fault", mapping.fault)):
            if len(specs) not in (0, 1, n):
                raise LogError(f"{path}: {len(specs)} {kind} fields for {n} agents: give one "
                               "per agent or one array field", EXIT_BAD_INPUT)  # fmt: skip
            for i, spec in enumerate(specs):
                bind(spec, kind, slice(0, n) if len(specs) == 1 else i)
    expected = int(metadata["scenario"].get("n_steps", 0)) if native else 0
    asm = Assembler(
        path, n, bindings, native, round(mapping.tolerance * 1e9), _stamp(path, mapping)
    )
    steps = _mcap_steps(path, records, pending, it, asm, deferred, expected)
    return Source(
        path=path,
        kind="mcap",
        n_agents=n,
        topology=topo,
        metadata=metadata,
        steps=steps,
        progress=lambda: (records.offset, max(path.stat().st_size, records.offset)),
        has_truth=native or bool(mapping.faulty),
        labels=labels,
        integrity="checksums" if metadata else "partial",
        topology_source=topo_from,
        unaligned=lambda: asm.unaligned,
        filled=lambda: asm.fills,
        close=records.close,
    )


def _stamp(path: Path, mapping: Mapping) -> tuple[str, Callable[[Any], Any], int] | None:
    """--time-field as the assembler takes it: (the path, its getter, ns per unit)."""
    if mapping.time_field is None:
        return None
    try:
        return mapping.time_field, getter(mapping.time_field), UNIT_NS[mapping.time_unit]
    except ValueError:
        raise LogError(
            f"{path}: --time-field {mapping.time_field!r}: an index in [ ] must be a whole number",
            EXIT_BAD_INPUT,
        ) from None


_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, len(compression)
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time


def _fleet_size(path: Path, pending: list[tuple[int, int, bytes]], spec: str) -> int:
    """The length of the array in the first message of ``spec``'s topic, if the records
    read so far (up to the first chunk) hold one; else 0."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message, Schema

    topic, fld = _split_field(spec, str(path))
    decoders = Decoders()
    ids: dict[int, Any] = {}

    def on_channel(ch: Any) -> None:
        if ch.topic == topic:
            ids[ch.id] = decoders.for_channel(ch) or orjson.loads

    try:
        get = getter(fld)
        for _, opcode, body in pending:
            if opcode == _OP_SCHEMA:
                decoders.schema(Schema.read(ReadDataStream(BytesIO(body))))
                continue
            if opcode == _OP_CHANNEL:
                on_channel(Channel.read(ReadDataStream(BytesIO(body))))
                continue
            if opcode == _OP_MESSAGE:
                m = Message.read(ReadDataStream(BytesIO(body)), len(body))
                found = [(m.channel_id, m.log_time, m.data)]
            elif opcode == _OP_CHUNK:
                found = _chunk_messages(body, on_channel, decoders.schema)
            else:
                continue
            for cid, _, data in found:
                if cid in ids:
                    value = get(ids[cid](data))
                    return len(value) if isinstance(value, list | tuple | np.ndarray) else 0
    except Encapsulation as exc:  # not damage: what the replay would say at this message
        raise LogError(f"{path}: {spec}: {exc}", EXIT_BAD_INPUT) from None
    except Exception:  # a peek only: the replay itself reports a damaged record
        return 0
    return 0


def _chunk_messages(
    body: bytes, on_channel: Callable[[Any], None], on_schema: Callable[[Any], None]
) -> list[tuple[int, int, bytes]]:
    """(channel id, log time, data) of every message in a chunk record's body.

    The chunk is decompressed and its CRC checked as the MCAP spec says; its records are
    then split with ``struct`` directly, several times faster than decoding each message
    through ``mcap.records`` (that per-message cost is most of the mcap reader's own time).
    Channel and schema records inside the chunk go to ``on_channel`` and ``on_schema``.
    """
    import zlib

    import zstandard
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    _, _, size, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    pos = _CHUNK_HEAD.size
    compression = body[pos : pos + clen].decode()
    pos += clen
    (dlen,) = struct.unpack_from("<Q", body, pos)
    data = body[pos + 8 : pos + 8 + dlen]
    if size > RECORD_LIMIT or len(data) != dlen:
        raise ValueError("chunk size fields do not fit")
    if compression == "zstd":
        buf = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    elif compression == "lz4":
        import lz4.frame

        buf = lz4.frame.decompress(data)
    elif compression == "":
        buf = data
    else:
        raise ValueError(f"unknown compression {compression!r}")
    if len(buf) != size or (crc and zlib.crc32(buf) != crc):
        raise ValueError("CRC or size mismatch: the chunk's bytes are damaged")
    out: list[tuple[int, int, bytes]] = []
    pos, end = 0, len(buf)
    unpack_record, unpack_message = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    while pos < end:
        opcode, length = unpack_record(buf, pos)
        pos += 9
        if pos + length > end:
            raise ValueError("a record runs past the end of its chunk")
        if opcode == _OP_MESSAGE:
            cid, _, t, _ = unpack_message(buf, pos)
            out.append((cid, t, buf[pos + 22 : pos + length]))
        elif opcode == _OP_CHANNEL:
            on_channel(Channel.read(ReadDataStream(BytesIO(buf[pos : pos + length]))))
        elif opcode == _OP_SCHEMA:
            on_schema(Schema.read(ReadDataStream(BytesIO(buf[pos : pos + length]))))
        pos += length
    return out


def _mcap_steps(
    path: Path,
    records: _Records,
    pending: list[tuple[int, int, bytes]],
    it: Iterator[tuple[int, int, bytes]],
    asm: Assembler,
    deferred: LogError | None,
    expected: int = 0,
) -> Iterator[LogStep]:
    """The steps of the MCAP records; ``expected``: the steps an mfdiag log's scenario
    says it holds (0: unknown), checked at its data end."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message, Schema

    native = asm.native

    def all_records() -> Iterator[tuple[int, int, bytes]]:
        yield from pending
        yield from it

    try:
        if deferred is not None:
            raise deferred
        for offset, opcode, body in all_records():
            stream = ReadDataStream(BytesIO(body))
            if opcode == _OP_SCHEMA:
                asm.decoders.schema(_parse(path, offset, "schema", Schema.read, stream))
            elif opcode == _OP_CHANNEL:
                asm.channel(_parse(path, offset, "channel", Channel.read, stream))
            elif opcode == _OP_MESSAGE:
                m = _parse(path, offset, "message", Message.read, stream, len(body))
                yield from asm.message(m.channel_id, m.log_time, m.data)
            elif opcode == _OP_CHUNK:
                messages = _parse(path, offset, "chunk", _chunk_messages, body, asm.channel,
                                  asm.decoders.schema)  # fmt: skip
                # MCAP orders messages by log time, not by position inside a chunk
                if any(a[1] > b[1] for a, b in itertools.pairwise(messages)):
                    messages.sort(key=lambda m: m[1])
                yield from asm.chunk(messages)
            elif opcode in (_OP_DATA_END, _OP_FOOTER):
                break
            elif native and not _OP_HEADER <= opcode <= _OP_DATA_END:
                # other writers may add records of their own (MCAP says skip them);
                # mfdiag writes none, so here a chunk's opcode byte was damaged
                raise LogError(
                    f"{path}: byte {offset}: record opcode {opcode:#04x} is not MCAP's and "
                    "mfdiag writes none: the log is damaged (a chunk is lost)"
                )
        else:
            raise LogError(f"{path}: log ends without its data-end record (cut?); "
                           "every complete chunk was replayed")  # fmt: skip
        yield from asm.finish()
        if expected and asm.k != expected:
            raise LogError(
                f"{path}: the log ends after {asm.k} steps, its scenario has {expected}: "
                "steps are lost (a damaged chunk, or a run stopped early)"
            )
    finally:
        records.close()
