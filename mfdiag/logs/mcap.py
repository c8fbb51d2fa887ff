"""The streaming MCAP reader: records checked one chunk at a time, steps assembled per agent."""

from __future__ import annotations

import itertools
import json
import math
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
import orjson
from numpy.typing import NDArray

from mfdiag.exits import EXIT_BAD_INPUT
from mfdiag.logs.mapping import Mapping, default_topology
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


@dataclass
class _Binding:
    kind: str  # "u", "y", "reference", "k", "fault", "faulty", "output"
    get: Callable[[Any], Any]
    agents: slice | int | None  # slice: an array field; int: one agent; None: a scalar
    label: str


def _getter(path: str) -> Callable[[Any], Any]:
    """A function reading ``a.b[2].c`` from a decoded JSON message."""
    keys: list[str | int] = []
    for part in path.split("."):
        name, _, rest = part.partition("[")
        if name:
            keys.append(name)
        while rest:
            idx, _, rest = rest.partition("]")
            keys.append(int(idx))
            rest = rest.lstrip("[")
    if len(keys) == 1:
        key = keys[0]
        return lambda m: m[key]

    def get(m: Any) -> Any:
        for key in keys:
            m = m[key]
        return m

    return get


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
    if mapping.topology is not None:
        topo, topo_from = mapping.topology, "mapping"
    if topo.n_agents != n:
        raise LogError(f"{path}: topology has {topo.n_agents} agents, the log {n}", EXIT_BAD_INPUT)
    bindings: dict[str, list[_Binding]] = {}

    def bind(spec: str, kind: str, agents: slice | int | None) -> None:
        topic, fld = _split_field(spec, str(path))
        try:
            get = _getter(fld)
        except ValueError:
            raise LogError(
                f"{path}: {spec!r}: an index in [ ] must be a whole number, as in y[2]",
                EXIT_BAD_INPUT,
            ) from None
        bindings.setdefault(topic, []).append(_Binding(kind, get, agents, spec))

    for kind, specs in (("u", u_specs), ("y", y_specs)):
        for i, spec in enumerate(specs):
            bind(spec, kind, slice(0, n) if len(specs) == 1 else i)
    if ref_spec:
        bind(ref_spec, "reference", None)
    if native:
        bind(f"{TOPIC_IO}:k", "k", None)
        for kind in ("fault", "faulty", "output"):
            bind(f"{TOPIC_TRUTH}:{kind}", kind, slice(0, n))
    expected = int(metadata["scenario"].get("n_steps", 0)) if native else 0
    steps = _mcap_steps(path, records, pending, it, bindings, n, native, deferred, expected)
    return Source(
        path=path,
        kind="mcap",
        n_agents=n,
        topology=topo,
        metadata=metadata,
        steps=steps,
        progress=lambda: (records.offset, max(path.stat().st_size, records.offset)),
        has_truth=native,
        labels=tuple(spec.split(":")[0] for spec in u_specs) if len(u_specs) > 1 else (),
        integrity="checksums" if metadata else "partial",
        topology_source=topo_from,
    )


class _Assembler:
    """Collects the messages of one log time into a step; checks order and completeness.

    Values are kept as decoded JSON until the step is complete, then turned into arrays
    once; the hot path of a replay, so it avoids per-value numpy calls.
    """

    def __init__(self, path: Path, n: int, bindings: dict[str, list[_Binding]], native: bool):
        self.path, self.n, self.native = path, n, native
        self.order = [b for bs in bindings.values() for b in bs]
        index = {id(b): i for i, b in enumerate(self.order)}
        self.bindings = {t: [(index[id(b)], b) for b in bs] for t, bs in bindings.items()}
        self.channels: dict[int, list[tuple[int, _Binding]]] = {}
        self.seen: set[int] = set()  # bindings on channels seen so far: a step needs them all
        self.topics: set[str] = set()  # every channel's topic, for the hint on a typo
        self.of_kind: dict[str, list[int]] = {}
        for i, b in enumerate(self.order):
            self.of_kind.setdefault(b.kind, []).append(i)
        self.k = 0
        self.t: int | None = None  # log time of the step being assembled
        self.t_done: int | None = None  # log time of the last step emitted
        self.slots: list[Any] = [None] * len(self.order)
        self.filled = 0

    def channel(self, cid: int, topic: str) -> None:
        self.topics.add(topic)
        bs = self.bindings.get(topic, [])
        self.channels[cid] = bs
        self.seen |= {i for i, _ in bs}

    def where(self, t: int) -> str:
        return f"{self.path}: step {self.k} (log time {t} ns)"

    def _missing(self) -> str:
        return ", ".join(sorted(self.order[i].label for i in self.seen if self.slots[i] is None))

    def message(self, cid: int, t: int, data: bytes) -> LogStep | None:
        bs = self.channels.get(cid)
        if bs is None and self.native:  # mfdiag declares every channel first
            raise LogError(
                f"{self.path}: step {self.k}: a message on channel {cid}, which no channel "
                "record declared: the log is damaged"
            )
        if not bs:
            return None
        if self.t != t:
            if self.t_done is not None and t <= self.t_done:
                what = "repeats" if t == self.t_done else "goes back before"
                topic = bs[0][1].label.rpartition(":")[0]
                raise LogError(
                    f"{self.path}: step {self.k}: a message on {topic} at {t} ns {what} step "
                    f"{self.k - 1} at {self.t_done} ns; steps must be in log-time order, each once"
                )
            if self.t is not None:
                raise LogError(
                    f"{self.where(self.t)}: missing samples {self._missing()} before the next "
                    "step; every step needs every agent's u and y"
                )
            self.t = t
        try:
            msg = orjson.loads(data)
        except orjson.JSONDecodeError:
            try:  # Python's json writes NaN and Infinity, which the NaN check below reports
                msg = json.loads(data)
            except (ValueError, UnicodeDecodeError) as exc:
                raise LogError(f"{self.where(t)}: message is not JSON ({exc})") from None
        slots = self.slots
        for i, b in bs:
            if slots[i] is not None:
                raise LogError(f"{self.where(t)}: {b.label} given twice for one step")
            try:
                slots[i] = b.get(msg)
            except (KeyError, IndexError, TypeError):
                raise LogError(
                    f"{self.where(t)}: field {b.label} not in the message; fix the mapping",
                    EXIT_BAD_INPUT,
                ) from None
            self.filled += 1
        if self.filled == len(self.seen):
            return self._emit(t)
        return None

    def _values(self, kind: str, t: int) -> list[Any] | None:
        """The values of one kind for all agents, as a list of n, or None if not mapped."""
        idx = self.of_kind.get(kind)
        if not idx:
            return None
        slots = self.slots
        v = (
            slots[idx[0]]
            if isinstance(self.order[idx[0]].agents, slice)
            else [slots[i] for i in idx]
        )
        if type(v) is not list or len(v) != self.n:
            label = self.order[idx[0]].label
            topic = label.rpartition(":")[0]
            if v is None and topic not in self.topics:  # a typo in the mapping, most often
                known = ", ".join(sorted(self.topics)) or "none"
                raise LogError(
                    f"{self.where(t)}: no topic {topic!r} in the log up to here (its topics: "
                    f"{known}); "
                    "fix the mapping",
                    EXIT_BAD_INPUT,
                )
            raise LogError(
                f"{self.where(t)}: {label} is {str(v)[:40]!r}, expected "
                f"{self.n} numbers; fix the mapping or the log"
            )
        return v

    def _emit(self, t: int) -> LogStep:
        u, y = self._values("u", t), self._values("y", t)
        assert u is not None and y is not None
        try:
            finite = math.isfinite(sum(u) + sum(y))
            u_arr, y_arr = np.array(u, dtype=np.float64), np.array(y, dtype=np.float64)
        except (TypeError, ValueError):
            bad = next(str(v) for v in [*u, *y] if not isinstance(v, int | float))
            raise LogError(
                f"{self.where(t)}: a u or y value is {bad[:40]!r}, expected a number; "
                "fix the mapping or the log"
            ) from None
        if not finite:  # a sum of huge finite values may overflow: check one by one
            for name, arr in (("u", u_arr), ("y", y_arr)):
                if not np.isfinite(arr).all():
                    a = int(np.flatnonzero(~np.isfinite(arr))[0])
                    raise LogError(
                        f"{self.where(t)}: {name} of agent {a} is {arr[a]}; "
                        "the monitor needs finite samples"
                    )
        step = LogStep(self.k, t, u_arr, y_arr)
        slots = self.slots
        for kind in ("reference", "k"):
            idx = self.of_kind.get(kind)
            if idx and slots[idx[0]] is not None:
                v = slots[idx[0]]
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise LogError(f"{self.where(t)}: {kind} is {str(v)[:40]!r}, expected a number")
                if kind == "reference":
                    step.reference = float(v)
                elif v != self.k:
                    raise LogError(
                        f"{self.where(t)}: message says k={v}, expected {self.k}; "
                        "steps are missing or out of order"
                    )
        if self.native:
            truth = [self._values(kind, t) for kind in ("fault", "faulty", "output")]
            try:
                step.fault = np.array(truth[0], dtype=np.float64)
                step.faulty = np.array(truth[1], dtype=bool)
                step.output = np.array(truth[2], dtype=np.float64)
            except (TypeError, ValueError):
                raise LogError(f"{self.where(t)}: ground truth unreadable") from None
        self.k += 1
        self.t_done, self.t = t, None
        self.slots = [None] * len(self.order)
        self.filled = 0
        return step

    def finish(self) -> None:
        if self.t is not None:
            raise LogError(
                f"{self.where(self.t)}: log ends inside a step; missing {self._missing()}"
            )


_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, len(compression)
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time


def _fleet_size(path: Path, pending: list[tuple[int, int, bytes]], spec: str) -> int:
    """The length of the array in the first message of ``spec``'s topic, if the records
    read so far (up to the first chunk) hold one; else 0."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message

    topic, fld = _split_field(spec, str(path))
    ids: set[int] = set()

    def on_channel(cid: int, t: str) -> None:
        if t == topic:
            ids.add(cid)

    try:
        get = _getter(fld)
        for _, opcode, body in pending:
            if opcode == _OP_CHANNEL:
                ch = Channel.read(ReadDataStream(BytesIO(body)))
                on_channel(ch.id, ch.topic)
            elif opcode == _OP_MESSAGE:
                m = Message.read(ReadDataStream(BytesIO(body)), len(body))
                found = [(m.channel_id, m.log_time, m.data)]
            elif opcode == _OP_CHUNK:
                found = _chunk_messages(body, on_channel)
            else:
                continue
            if opcode != _OP_CHANNEL:
                for cid, _, data in found:
                    if cid in ids:
                        value = get(orjson.loads(data))
                        return len(value) if isinstance(value, list) else 0
    except Exception:  # a peek only: the replay itself reports a damaged record
        return 0
    return 0


def _chunk_messages(
    body: bytes, on_channel: Callable[[int, str], None]
) -> list[tuple[int, int, bytes]]:
    """(channel id, log time, data) of every message in a chunk record's body.

    The chunk is decompressed and its CRC checked as the MCAP spec says; its records are
    then split with ``struct`` directly, several times faster than decoding each message
    through ``mcap.records`` (that per-message cost is most of the mcap reader's own time).
    Channel records inside the chunk go to ``on_channel``.
    """
    import zlib

    import zstandard
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel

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
            ch = Channel.read(ReadDataStream(BytesIO(buf[pos : pos + length])))
            on_channel(ch.id, ch.topic)
        pos += length
    return out


def _mcap_steps(
    path: Path,
    records: _Records,
    pending: list[tuple[int, int, bytes]],
    it: Iterator[tuple[int, int, bytes]],
    bindings: dict[str, list[_Binding]],
    n: int,
    native: bool,
    deferred: LogError | None,
    expected: int = 0,
) -> Iterator[LogStep]:
    """The steps of the MCAP records; ``expected``: the steps an mfdiag log's scenario
    says it holds (0: unknown), checked at its data end."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message

    asm = _Assembler(path, n, bindings, native)

    def all_records() -> Iterator[tuple[int, int, bytes]]:
        yield from pending
        yield from it

    try:
        if deferred is not None:
            raise deferred
        for offset, opcode, body in all_records():
            stream = ReadDataStream(BytesIO(body))
            if opcode == _OP_CHANNEL:
                ch = _parse(path, offset, "channel", Channel.read, stream)
                asm.channel(ch.id, ch.topic)
            elif opcode == _OP_MESSAGE:
                m = _parse(path, offset, "message", Message.read, stream, len(body))
                step = asm.message(m.channel_id, m.log_time, m.data)
                if step is not None:
                    yield step
            elif opcode == _OP_CHUNK:
                messages = _parse(path, offset, "chunk", _chunk_messages, body, asm.channel)
                # MCAP orders messages by log time, not by position inside a chunk
                if any(a[1] > b[1] for a, b in itertools.pairwise(messages)):
                    messages.sort(key=lambda m: m[1])
                for cid, t, data in messages:
                    step = asm.message(cid, t, data)
                    if step is not None:
                        yield step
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
        asm.finish()
        if expected and asm.k != expected:
            raise LogError(
                f"{path}: the log ends after {asm.k} steps, its scenario has {expected}: "
                "steps are lost (a damaged chunk, or a run stopped early)"
            )
    finally:
        records.close()
