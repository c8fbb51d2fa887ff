"""Agent I/O logs: the MCAP and Parquet writers, and streaming readers for MCAP, Parquet, CSV.

The one module that imports ``mcap`` and ``pyarrow`` for logs. Layouts, the mapping file
and the error classes are documented in docs/files.md.

Readers yield :class:`LogStep` objects, one time step of every agent, in log-time order,
holding at most one chunk (MCAP) or one record batch (Parquet, CSV) in memory. A reader
that meets damage raises :class:`LogError` *after* yielding every step before it, so the
caller can finish its outputs for the part of the log that was sound.
"""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import math
import os
import re
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
import orjson
from numpy.typing import NDArray

from mfdiag import __version__
from mfdiag._config import ConfigError, load_toml
from mfdiag.datasets.scenario import Scenario, SimStep
from mfdiag.exits import EXIT_BAD_INPUT, EXIT_DAMAGED_LOG
from mfdiag.pipeline.topology import Topology

__all__ = [
    "TOPIC_IO",
    "TOPIC_TRUTH",
    "LogError",
    "LogStep",
    "LogWriter",
    "Mapping",
    "Source",
    "TimeUnit",
    "open_log",
]

Array = NDArray[np.float64]


TOPIC_IO = "/mfdiag/io"
TOPIC_TRUTH = "/mfdiag/truth"
PROFILE = "mfdiag"
METADATA_NAME = "mfdiag"
MCAP_MAGIC = b"\x89MCAP0\r\n"
PARQUET_MAGIC = b"PAR1"
#: default MCAP chunk size; a log cut mid-file loses at most the chunk being written
CHUNK_SIZE = 256 * 1024
#: a chunk or record claiming more than this is treated as corrupt
RECORD_LIMIT = 1 << 30


def _dumps(msg: dict[str, Any]) -> bytes:
    """A JSON message body. orjson writes the shortest repr that round-trips each float (as
    Python's json does), so replay reads back the very doubles; NaN would become null."""
    return orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)


class LogError(Exception):
    """A log that cannot be read (further). ``str()`` is the one-line message for users."""

    def __init__(self, message: str, exit_code: int = EXIT_DAMAGED_LOG) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass(slots=True)
class LogStep:
    """One time step of every agent as read from a log, arrays ``(n_agents,)``.

    ``reference`` is NaN and the truth fields are None where the log has none.
    """

    k: int
    t_ns: int
    u: Array
    y: Array
    reference: float = float("nan")
    fault: Array | None = None
    faulty: NDArray[np.bool_] | None = None
    output: Array | None = None


# ----- JSON schemas of the mfdiag topics (Foxglove reads them) ----------------------------
def _array(desc: str, kind: str = "number") -> dict[str, Any]:
    return {"type": "array", "items": {"type": kind}, "description": desc}


IO_SCHEMA = {
    "title": "mfdiag.AgentIO",
    "type": "object",
    "properties": {
        "k": {"type": "integer", "description": "time step"},
        "u": _array("input u_i(k) of each agent"),
        "y": _array("measured output y_i(k) of each agent"),
        "reference": {"type": "number", "description": "reference O_d(k)"},
    },
    "required": ["k", "u", "y"],
}
TRUTH_SCHEMA = {
    "title": "mfdiag.Truth",
    "type": "object",
    "properties": {
        "k": {"type": "integer"},
        "fault": _array("true fault F_i(k)"),
        "faulty": _array("the fault is active on agent i", "boolean"),
        "output": _array("true plant output O_i(k)"),
    },
    "required": ["k", "fault", "faulty"],
}


def _parquet_schema(extra: dict[bytes, bytes]) -> Any:
    import pyarrow as pa

    return pa.schema(
        [
            pa.field("k", pa.int64(), nullable=False),
            pa.field("t_ns", pa.int64(), nullable=False),
            pa.field("agent", pa.int32(), nullable=False),
            pa.field("u", pa.float64(), nullable=False),
            pa.field("y", pa.float64(), nullable=False),
            pa.field("reference", pa.float64(), nullable=False),
            pa.field("true_fault", pa.float64(), nullable=False),
            pa.field("faulty", pa.bool_(), nullable=False),
            pa.field("true_output", pa.float64(), nullable=False),
        ],
        metadata=extra,
    )


# ----- writer -----------------------------------------------------------------------------
class LogWriter:
    """Write a closed-loop run to ``DIR/log.mcap`` and ``DIR/log.parquet`` step by step
    (``parquet=False``: the MCAP log only).

    Both files are written under ``.tmp`` names and renamed by :meth:`close`, except that
    with ``live=True`` the MCAP file is written under its final name and flushed after
    every step, so that ``mfdiag replay --follow`` can read it as it grows.
    """

    def __init__(
        self,
        out_dir: Path,
        scenario: Scenario,
        controller: str,
        *,
        live: bool = False,
        chunk_size: int = CHUNK_SIZE,
        batch_steps: int | None = None,
        parquet: bool = True,
    ) -> None:
        import pyarrow.parquet as pq
        from mcap.writer import CompressionType, Writer

        out_dir.mkdir(parents=True, exist_ok=True)
        self.mcap_path = out_dir / "log.mcap"
        self.parquet_path = out_dir / "log.parquet"
        self._live = live
        self._mcap_tmp = self.mcap_path if live else out_dir / "log.mcap.tmp"
        self._pq_tmp = out_dir / "log.parquet.tmp"
        self.metadata = {
            "mfdiag_version": __version__,
            "scenario": json.dumps(scenario.to_dict(), separators=(",", ":")),
            "controller": controller,
            "seed": str(scenario.seed),
            "period_ns": str(scenario.period_ns),
            "n_agents": str(scenario.topology.n_agents),
        }
        # MCAP metadata records carry no CRC: the digest covers scenario and topology
        self.metadata["digest"] = _metadata_digest(self.metadata)
        self._n = scenario.topology.n_agents
        self._period_ns = scenario.period_ns
        self._file: IO[bytes] = open(self._mcap_tmp, "wb")
        self._mcap = Writer(
            self._file, chunk_size=1 if live else chunk_size, compression=CompressionType.ZSTD
        )
        self._mcap.start(profile=PROFILE, library=f"mfdiag {__version__}")
        self._mcap.add_metadata(METADATA_NAME, self.metadata)
        enc = "jsonschema"
        io_schema = self._mcap.register_schema(
            "mfdiag.AgentIO", enc, json.dumps(IO_SCHEMA).encode()
        )
        truth_schema = self._mcap.register_schema(
            "mfdiag.Truth", enc, json.dumps(TRUTH_SCHEMA).encode()
        )
        self._io = self._mcap.register_channel(TOPIC_IO, "json", io_schema)
        self._truth = self._mcap.register_channel(TOPIC_TRUTH, "json", truth_schema)
        meta = {b"mfdiag": json.dumps(self.metadata).encode()}
        self._schema = _parquet_schema(meta)
        self._pq = (
            pq.ParquetWriter(
                self._pq_tmp, self._schema, compression="zstd", write_page_checksum=True
            )
            if parquet
            else None
        )
        self._batch_steps = batch_steps or max(1, 65536 // self._n)
        self._rows: list[SimStep] = []

    def write(self, s: SimStep) -> None:
        t_ns = s.k * self._period_ns
        io = {"k": s.k, "u": s.u, "y": s.y, "reference": s.reference}
        truth = {"k": s.k, "fault": s.fault, "faulty": s.faulty, "output": s.o}
        self._mcap.add_message(self._io, t_ns, _dumps(io), t_ns, s.k)
        self._mcap.add_message(self._truth, t_ns, _dumps(truth), t_ns, s.k)
        if self._live:
            self._mcap.flush()
        if self._pq is not None:
            self._rows.append(s)
            if len(self._rows) >= self._batch_steps:
                self._flush_parquet()

    def _flush_parquet(self) -> None:
        import pyarrow as pa

        if not self._rows or self._pq is None:
            return
        rows, n = self._rows, self._n
        k = np.repeat(np.array([s.k for s in rows], dtype=np.int64), n)
        cols = {
            "k": k,
            "t_ns": k * self._period_ns,
            "agent": np.tile(np.arange(n, dtype=np.int32), len(rows)),
            "u": np.concatenate([s.u for s in rows]),
            "y": np.concatenate([s.y for s in rows]),
            "reference": np.repeat([s.reference for s in rows], n),
            "true_fault": np.concatenate([s.fault for s in rows]),
            "faulty": np.concatenate([s.faulty for s in rows]),
            "true_output": np.concatenate([s.o for s in rows]),
        }
        self._pq.write_table(pa.table(cols, schema=self._schema))
        self._rows = []

    def close(self) -> None:
        """Finish both files and give them their final names."""
        self._flush_parquet()
        self._mcap.finish()
        self._file.close()
        if self._pq is not None:
            self._pq.close()
            os.replace(self._pq_tmp, self.parquet_path)
        if not self._live:
            os.replace(self._mcap_tmp, self.mcap_path)

    def abort(self) -> None:
        """Close without finishing: remove temporary files (a live MCAP stays, unfinished)."""
        if self._pq is not None:
            self._pq.close()
        self._file.close()
        self._pq_tmp.unlink(missing_ok=True)
        if not self._live:
            self._mcap_tmp.unlink(missing_ok=True)


# ----- mapping of logs mfdiag did not write -----------------------------------------------
TimeUnit = Literal["ns", "us", "ms", "s"]
_UNIT_NS = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": 1_000_000_000}


@dataclass(frozen=True, kw_only=True)
class Mapping:
    """Where each agent's u and y are in a log (docs/files.md, "Mapping").

    MCAP: ``u`` and ``y`` are ``"TOPIC:FIELD"`` strings, either one per agent (the field
    holds a number) or a single one whose field holds an array of every agent's values.
    FIELD is a dotted path with optional indexes, ``state.y`` or ``data[0]``.
    Parquet and CSV: column names; rows are (time, agent, u, y), one per step and agent.
    """

    n_agents: int | None = None
    u: tuple[str, ...] = ()
    y: tuple[str, ...] = ()
    reference: str | None = None
    time_column: str = "t_ns"
    time_unit: TimeUnit = "ns"
    agent_column: str = "agent"
    u_column: str = "u"
    y_column: str = "y"
    reference_column: str | None = None
    fault_column: str | None = None
    """Parquet/CSV ground truth (optional): the true fault per row, and whether the agent
    is faulty; with ``faulty_column`` the metrics score the log as one of mfdiag's."""
    faulty_column: str | None = None
    topology: Topology | None = None

    def __post_init__(self) -> None:
        if self.time_unit not in _UNIT_NS:
            raise ConfigError(
                f"time_unit must be one of {sorted(_UNIT_NS)}, got {self.time_unit!r}"
            )
        if len(self.u) != len(self.y):
            raise ConfigError(f"mapping gives {len(self.u)} u fields but {len(self.y)} y fields")
        if self.n_agents is not None and self.n_agents < 1:
            raise ConfigError(f"agents must be >= 1, got {self.n_agents}")

    @property
    def has_mcap_fields(self) -> bool:
        return bool(self.u)

    @classmethod
    def load(cls, path: Path) -> Mapping:
        """Read a mapping TOML file; problems raise ConfigError naming the file."""
        data = load_toml(path, "mapping")
        known = {"agents", "mcap", "columns", "topology"}
        bad = sorted(set(data) - known)
        if bad:
            raise ConfigError(f"{path}: unknown key {bad[0]!r}; known: {sorted(known)}")
        mc, co = data.get("mcap", {}), data.get("columns", {})
        for name, table, keys in (
            ("mcap", mc, {"u", "y", "reference"}),
            (
                "columns",
                co,
                {"time", "time_unit", "agent", "u", "y", "reference", "fault", "faulty"},
            ),
        ):
            bad = sorted(set(table) - keys)
            if bad:
                raise ConfigError(f"{path}: [{name}] unknown key {bad[0]!r}; known: {sorted(keys)}")
        topo = None
        if "topology" in data:
            topo = Topology.from_dict(data["topology"], f"{path}: [topology]")
        try:
            return cls(
                n_agents=data.get("agents"),
                u=_fields(mc.get("u", ()), path, "u"),
                y=_fields(mc.get("y", ()), path, "y"),
                reference=mc.get("reference"),
                time_column=co.get("time", "t_ns"),
                time_unit=co.get("time_unit", "ns"),
                agent_column=co.get("agent", "agent"),
                u_column=co.get("u", "u"),
                y_column=co.get("y", "y"),
                reference_column=co.get("reference"),
                fault_column=co.get("fault"),
                faulty_column=co.get("faulty"),
                topology=topo,
            )
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None


def _fields(value: Any, path: Path, key: str) -> tuple[str, ...]:
    """[mcap] u or y of a mapping file: one "TOPIC:FIELD" string (a fleet field) or a list
    of them (one per agent); a string is one field, not a list of its characters."""
    if isinstance(value, str):
        return (value,)
    if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
        return tuple(value)
    raise ConfigError(f'{path}: [mcap] {key} must be "TOPIC:FIELD" or a list of them')


def default_topology(n: int) -> Topology:
    """The documented default for logs without a topology: every agent hears every other,
    agent 0 hears the reference (for N = 3 this is the paper's (65))."""
    b = np.zeros(n)
    b[0] = 1.0
    return Topology(np.ones((n, n)) - np.eye(n), b)


# ----- sources ----------------------------------------------------------------------------
@dataclass
class Source:
    """An opened log: what it is, its agents and topology, and its steps."""

    path: Path
    kind: Literal["mcap", "parquet", "csv"]
    n_agents: int
    topology: Topology
    metadata: dict[str, Any]
    """The mfdiag metadata of the log (``scenario`` decoded), empty for foreign logs."""
    steps: Iterator[LogStep]
    progress: Callable[[], tuple[int, int]] = field(repr=False)
    """(done, total) in bytes (MCAP) or rows (Parquet, CSV), for progress bars."""
    has_truth: bool = False
    topology_source: Literal["log", "mapping", "default"] = "log"
    """Where the topology came from: the log's metadata, the mapping or ``--topology``,
    or :func:`default_topology` (said in metrics.json: it changes the paper's methods)."""


def open_log(
    path: Path,
    mapping: Mapping | None = None,
    *,
    follow: bool = False,
    poll: float = 0.05,
    idle: float | None = None,
) -> Source:
    """Open an MCAP, Parquet or CSV log for replay; errors raise :class:`LogError`.

    ``follow`` (MCAP only) waits for data at the end of the file until the writer
    finishes it, or, with ``idle`` seconds, until the file has not grown for that long (a
    writer that died). Metadata, agents and topology are known on return; steps are read
    lazily.
    """
    mapping = mapping or Mapping()
    since = time.monotonic()
    while follow and not path.exists():  # the writer has not created it yet
        if idle is not None and time.monotonic() - since > idle:
            raise LogError(f"{path}: no such file after {idle:g} s of waiting", EXIT_BAD_INPUT)
        time.sleep(poll)
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except FileNotFoundError:
        raise LogError(
            f"{path}: no such file; give the path of an MCAP or Parquet log", EXIT_BAD_INPUT
        ) from None
    except OSError as exc:
        raise LogError(f"{path}: cannot open: {exc.strerror or exc}", EXIT_BAD_INPUT) from None
    if head == MCAP_MAGIC or (follow and MCAP_MAGIC.startswith(head)):
        return _open_mcap(path, mapping, follow, poll, idle)
    if follow:
        raise LogError(f"{path}: --follow needs an MCAP log, this is not one", EXIT_BAD_INPUT)
    if head[:4] == PARQUET_MAGIC:
        return _open_tidy(path, "parquet", mapping)
    if path.suffix.lower() == ".csv":
        return _open_tidy(path, "csv", mapping)
    raise LogError(
        f"{path}: not an MCAP, Parquet or .csv file (first bytes {head[:8]!r}); "
        "give an mfdiag log or a CSV with a mapping",
        EXIT_BAD_INPUT,
    )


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


def _open_mcap(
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
    metadata = _decode_metadata(path, meta)
    native = bool(metadata) and not mapping.has_mcap_fields
    if native:
        n = int(metadata["n_agents"])
        topo = Topology.from_dict(metadata["scenario"]["topology"])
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
        topology_source=topo_from,
    )


def _metadata_digest(meta: dict[str, str]) -> str:
    """SHA-256 of the metadata's other keys, canonically encoded."""
    body = {k: v for k, v in meta.items() if k != "digest"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _decode_metadata(path: Path, meta: dict[str, str]) -> dict[str, Any]:
    if not meta:
        return {}
    if "digest" in meta and meta["digest"] != _metadata_digest(meta):
        raise LogError(
            f"{path}: the mfdiag metadata is damaged (its digest does not match): its "
            "scenario and topology cannot be trusted; use an undamaged copy of the log",
            EXIT_DAMAGED_LOG,
        )
    try:
        out: dict[str, Any] = dict(meta)
        out["scenario"] = json.loads(meta["scenario"])
        int(meta["n_agents"])
        return out
    except (KeyError, ValueError) as exc:
        raise LogError(f"{path}: mfdiag metadata unreadable ({exc})", EXIT_BAD_INPUT) from None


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


# ----- Parquet and CSV --------------------------------------------------------------------
_NATIVE_TRUTH = {"true_fault": "fault", "faulty": "faulty", "true_output": "output"}


def _open_tidy(path: Path, kind: Literal["parquet", "csv"], mapping: Mapping) -> Source:
    import pyarrow as pa

    try:
        if kind == "parquet":
            import pyarrow.parquet as pq

            # a page whose CRC does not match is an error (exit 4), not wrong numbers; pages
            # written without a CRC (other writers' default) cannot be checked
            pf = pq.ParquetFile(path, page_checksum_verification=True)
            schema = pf.schema_arrow
            total = pf.metadata.num_rows
            raw_meta = (schema.metadata or {}).get(b"mfdiag")
            batches: Iterator[Any] = pf.iter_batches(batch_size=65536)
        else:
            import pyarrow.csv as pcsv

            total = os.path.getsize(path)
            # a row is whole only once its newline is written: read up to the last one,
            # and say at the end that the log was cut inside a row (never a short number)
            whole_to = _last_newline(path, total)
            reader = pcsv.open_csv(_Prefix(path, whole_to))
            schema = reader.schema
            raw_meta = None
            batches = iter(reader)
    except (pa.ArrowException, OSError) as exc:
        hint = "it has no footer (cut while written?); re-export it" if kind == "parquet" else ""
        raise LogError(
            f"{path}: cannot read as {kind}: {exc}; {hint}".rstrip("; "), EXIT_BAD_INPUT
        ) from None
    try:
        meta = json.loads(raw_meta) if raw_meta else {}
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
    except ValueError as exc:
        raise LogError(f"{path}: mfdiag metadata unreadable ({exc})", EXIT_DAMAGED_LOG) from None
    metadata = _decode_metadata(path, meta)
    cols = {
        "time": mapping.time_column,
        "agent": mapping.agent_column,
        "u": mapping.u_column,
        "y": mapping.y_column,
    }
    if mapping.reference_column or "reference" in schema.names:
        cols["reference"] = mapping.reference_column or "reference"
    native = bool(metadata)
    if native:
        cols.update({"k": "k", **{v: c for c, v in _NATIVE_TRUTH.items()}})
    elif mapping.faulty_column:  # the user's own truth
        cols["faulty"] = mapping.faulty_column
        if mapping.fault_column:
            cols["fault"] = mapping.fault_column
    elif mapping.fault_column:
        raise LogError(
            f"{path}: a fault column needs a faulty column too (--faulty-col): which agent is "
            "faulty when is the truth every metric scores",
            EXIT_BAD_INPUT,
        )
    truth = native or "faulty" in cols
    missing = [c for c in cols.values() if c not in schema.names]
    if missing:
        raise LogError(
            f"{path}: no column {missing[0]!r} (columns: {', '.join(schema.names)}); "
            "name the columns with --time-col/--agent-col/--u-col/--y-col or a mapping",
            EXIT_BAD_INPUT,
        )
    scale = _UNIT_NS[mapping.time_unit]
    done = [0]
    first = _first_batch(path, batches, kind)
    if first is None:
        raise LogError(f"{path}: the log has no rows", EXIT_BAD_INPUT)
    t0 = first.column(cols["time"]).to_numpy(zero_copy_only=False)
    a0 = first.column(cols["agent"]).to_numpy(zero_copy_only=False)
    labels = _natural_order(np.unique(a0[t0 == t0[0]]))
    n = int(mapping.n_agents or (int(metadata["n_agents"]) if native else len(labels)))
    if len(labels) != n:
        raise LogError(
            f"{path}: the first step has {len(labels)} agents, expected {n}", EXIT_DAMAGED_LOG
        )
    topo_from: Literal["log", "mapping", "default"]
    if mapping.topology is not None:
        topo, topo_from = mapping.topology, "mapping"
    elif native:
        topo, topo_from = Topology.from_dict(metadata["scenario"]["topology"]), "log"
    else:
        topo, topo_from = default_topology(n), "default"
    if topo.n_agents != n:
        raise LogError(f"{path}: topology has {topo.n_agents} agents, the log {n}", EXIT_BAD_INPUT)

    def chained() -> Iterator[Any]:
        yield first
        yield from batches

    cut_at = whole_to if kind == "csv" and whole_to < total else None
    steps = _tidy_steps(path, kind, chained(), cols, labels, scale, native, done, cut_at)
    return Source(path, kind, n, topo, metadata, steps, lambda: (done[0], total), truth,
                  topo_from)  # fmt: skip


def _first_batch(path: Path, batches: Iterator[Any], kind: str) -> Any:
    import pyarrow as pa

    try:
        for b in batches:
            if b.num_rows:
                return b
    except (pa.ArrowException, OSError) as exc:
        raise LogError(f"{path}: cannot read as {kind}: {exc}", EXIT_DAMAGED_LOG) from None
    return None


def _tidy_steps(
    path: Path,
    kind: str,
    batches: Iterator[Any],
    cols: dict[str, str],
    labels: NDArray[Any],
    scale: int,
    native: bool,
    done: list[int],
    cut_at: int | None = None,
) -> Iterator[LogStep]:
    """Group (time, agent) rows into steps, a record batch at a time (vectorised).

    The rows of the batch's last log time are carried into the next batch: that step
    may continue there. ``cut_at``: the CSV ends inside a row after that byte (the rows
    before it are read); raise once every step before it is out.
    """
    import pyarrow as pa

    carry: dict[str, NDArray[Any]] | None = None
    row0, k, t_last = 0, 0, None  # file row of carry's first row; next step; last time
    it = iter(batches)
    while True:
        try:
            batch = next(it, None)
        except (pa.ArrowException, OSError) as exc:
            raise LogError(
                f"{path}: unreadable after row {row0} ({exc}); everything before was replayed"
            ) from None
        if batch is None and carry is None:
            return
        if batch is not None:
            part = {
                c: batch.column(name).to_numpy(zero_copy_only=False) for c, name in cols.items()
            }
            if part["time"].dtype.kind == "f" or scale != 1:
                part["time"] = np.round(part["time"].astype(np.float64) * scale)
            part["time"] = part["time"].astype(np.int64)
            data = part if carry is None else {c: np.concatenate([carry[c], part[c]]) for c in part}
            done[0] += batch.num_rows if kind == "parquet" else int(batch.nbytes)
            t = data["time"]
            tail = np.flatnonzero(t != t[-1])
            cut = int(tail[-1]) + 1 if len(tail) else 0
        else:
            assert carry is not None
            data, cut = carry, len(carry["time"])
        rows = {c: v[:cut] for c, v in data.items()}
        steps, err = _tidy_check(path, rows, labels, row0, k, t_last, native)
        yield from steps
        k += len(steps)
        if err is not None and batch is None and cut_at is not None:
            err = None  # the last step is short because the file was cut inside it
        if err is not None:
            raise err
        if steps:
            t_last = steps[-1].t_ns
        row0 += cut
        carry = {c: v[cut:] for c, v in data.items()}
        if batch is None:
            if cut_at is not None:
                raise LogError(
                    f"{path}: cut inside its last row (no newline after byte {cut_at}); the "
                    f"{k} whole steps before it were diagnosed; a whole CSV ends with a newline"
                )
            return


def _last_newline(path: Path, size: int) -> int:
    """The offset just after the last newline of the file (0 if it has none)."""
    with open(path, "rb") as fh:
        end = size
        while end > 0:
            start = max(0, end - 65536)
            fh.seek(start)
            hit = fh.read(end - start).rfind(b"\n")
            if hit >= 0:
                return start + hit + 1
            end = start
    return 0


class _Prefix(io.RawIOBase):
    """The first ``limit`` bytes of a file, as a readable stream."""

    def __init__(self, path: Path, limit: int) -> None:
        self._fh = open(path, "rb")  # closed with the stream
        self._left = limit

    def readable(self) -> bool:
        return True

    def readinto(self, buf: Any) -> int:
        view = memoryview(buf)[: self._left]
        n = self._fh.readinto(view)
        self._left -= n
        return n

    def close(self) -> None:
        self._fh.close()
        super().close()


def _numbers(values: NDArray[Any]) -> NDArray[np.float64]:
    """``values`` as floats; a value that is not a number becomes NaN, so the check for
    finite samples stops at its step with one line (a text column would raise)."""
    try:
        return values.astype(np.float64)
    except (TypeError, ValueError):
        out = np.full(values.shape, np.nan)
        for idx, v in np.ndenumerate(values):
            try:
                out[idx] = float(v)
            except (TypeError, ValueError):
                pass
        return out


def _natural_order(labels: NDArray[Any]) -> NDArray[Any]:
    """Agent labels in natural order: numbers by value, and text with its runs of digits
    compared as numbers (robot2 before robot10), so agent i is the i-th robot of the fleet
    and the topology's row i lands on it."""
    if labels.dtype.kind in "iuf":
        return labels  # np.unique already sorted them by value

    def key(label: Any) -> tuple[tuple[int, int | str], ...]:
        parts = re.split(r"(\d+)", str(label))
        return tuple((0, int(p)) if p.isdigit() else (1, p) for p in parts if p)

    return np.array(sorted(labels.tolist(), key=key), dtype=labels.dtype)


def _rank(labels: NDArray[Any], agents: NDArray[Any]) -> NDArray[np.int64]:
    """The index in ``labels`` of every row's agent (len(labels) for an unknown one)."""
    lex = np.argsort(labels, kind="stable")
    ordered = labels[lex]
    pos = np.minimum(np.searchsorted(ordered, agents), len(labels) - 1)
    known = ordered[pos] == agents
    return np.where(known, lex[pos], len(labels))


def _tidy_check(
    path: Path,
    rows: dict[str, NDArray[Any]],
    labels: NDArray[Any],
    row0: int,
    k: int,
    t_last: int | None,
    native: bool,
) -> tuple[list[LogStep], LogError | None]:
    """The steps of ``rows`` up to the first bad one, and the error it raises (or None)."""
    n = len(labels)
    t = rows["time"]
    if not len(t):
        return [], None
    starts = np.r_[0, np.flatnonzero(np.diff(t)) + 1]
    sizes = np.diff(np.r_[starts, len(t)])
    gt = t[starts]
    problems: list[tuple[int, str]] = []

    def first(mask: Any, msg: Callable[[int], str]) -> None:
        hit = np.flatnonzero(mask)
        if len(hit):
            problems.append((int(hit[0]), msg(int(hit[0]))))

    prev = np.r_[t_last if t_last is not None else gt[0] - 1, gt[:-1]]
    first(
        gt <= prev,
        lambda g: (
            f"log time {gt[g]} after {prev[g]}: steps must be in time order, each once; "
            "sort the rows by time"
        ),
    )
    first(sizes != n, lambda g: (
        f"{sizes[g]} rows for {n} agents; every step needs each agent once, its rows "
        "together (sort the rows by time, then agent; a float time column in seconds needs "
        "--time-unit s)"))  # fmt: skip
    n_ok = min([g for g, _ in problems], default=len(starts))
    m = int(starts[n_ok]) if n_ok < len(starts) else len(t)
    gid = np.repeat(np.arange(n_ok), n)
    order = np.lexsort((_rank(labels, rows["agent"][:m]), gid))
    shaped = {c: v[:m][order].reshape(n_ok, n) for c, v in rows.items()}
    first(
        ~(shaped["agent"] == labels).all(axis=1),
        lambda g: (
            f"agents {shaped['agent'][g].tolist()} are not the log's {labels.tolist()} each once"
        ),
    )
    u, y = _numbers(shaped["u"]), _numbers(shaped["y"])  # NaN where a field is no number
    first(
        ~(np.isfinite(u).all(axis=1) & np.isfinite(y).all(axis=1)),
        lambda g: (
            "u or y is NaN, infinite or not a number; the monitor needs finite samples "
            f"(u={u[g].tolist()}, y={y[g].tolist()})"[:160]
        ),
    )
    if native:
        first(
            shaped["k"][:, 0] != np.arange(k, k + n_ok),
            lambda g: f"row says k={shaped['k'][g, 0]}; steps are missing or out of order",
        )
    err = None
    if problems:
        g, msg = min(problems)
        n_ok = min(n_ok, g)
        err = LogError(f"{path}: step {k + g} at row {row0 + int(starts[g])}: {msg}")
    ref = shaped.get("reference")
    # the true fault: the user's own column may be absent (faulty alone), then NaN, so the
    # estimation metrics are left out rather than scored against zeros
    fault = _numbers(shaped["fault"]) if "fault" in shaped else None
    if fault is None and "faulty" in shaped:
        fault = np.full(shaped["faulty"].shape, np.nan)
    steps = [
        LogStep(
            k + g,
            int(shaped["time"][g, 0]),
            u[g],
            y[g],
            float(ref[g, 0]) if ref is not None else float("nan"),
            fault[g] if fault is not None else None,
            shaped["faulty"][g].astype(bool) if "faulty" in shaped else None,
            shaped["output"][g].astype(np.float64) if native else None,
        )
        for g in range(n_ok)
    ]
    return steps, err


# ----- diagnosis outputs ------------------------------------------------------------------
TOPIC_DIAGNOSIS = "/mfdiag/diagnosis"
TOPIC_ALARMS = "/mfdiag/alarms"
DIAGNOSIS_FILES = ("estimates.parquet", "alarms.parquet", "diagnosis.mcap")

#: foxglove.Log (https://docs.foxglove.dev/docs/visualization/message-schemas/log)
FOXGLOVE_LOG_SCHEMA = {
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "level": {
            "type": "integer",
            "oneOf": [
                {"title": t, "const": i}
                for i, t in enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))
            ],
        },
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
}
DIAGNOSIS_SCHEMA = {
    "title": "mfdiag.Diagnosis",
    "type": "object",
    "properties": {
        "k": {"type": "integer"},
        "residual": _array("r_i(k) (42)"),
        "threshold": {"type": "number", "description": "δ(k) (7)"},
        "alarm": _array("|r_i(k)| > δ(k) (43)", "boolean"),
        "fault_estimate": _array("F̂_i(k)"),
        "ready": {"type": "boolean"},
    },
}

#: the arrays of a block of diagnosed steps, as :meth:`DiagnosisWriter.write` takes them
Block = dict[str, NDArray[Any]]


class DiagnosisWriter:
    """``estimates.parquet``, ``alarms.parquet`` and ``diagnosis.mcap``, block by block.

    A block holds consecutive steps: ``k``, ``t_ns``, ``threshold``, ``ready`` of shape
    ``(B,)`` and ``residual``, ``alarm``, ``fault_estimate`` of shape ``(B, N)``. Files are
    written under ``.tmp`` names and renamed by :meth:`close`.
    """

    def __init__(self, out: Path, n: int, method: str, meta: dict[str, str]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq
        from mcap.writer import CompressionType, Writer

        out.mkdir(parents=True, exist_ok=True)
        self.out, self.n, self.method = out, n, method
        pmeta = {b"mfdiag": json.dumps(meta).encode()}
        f64, i64, flag = pa.float64(), pa.int64(), pa.bool_()
        self.est_schema = pa.schema(
            [
                pa.field(name, kind, nullable=False)
                for name, kind in (
                    ("k", i64), ("t_ns", i64), ("agent", pa.int32()), ("residual", f64),
                    ("threshold", f64), ("alarm", flag), ("fault_estimate", f64),
                    ("ready", flag),
                )
            ],
            metadata=pmeta,
        )  # fmt: skip
        self.alarm_schema = pa.schema(
            [
                pa.field(name, kind, nullable=False)
                for name, kind in (
                    ("k", i64), ("t_ns", i64), ("agent", pa.int32()), ("event", pa.string()),
                    ("residual", f64), ("threshold", f64), ("method", pa.string()),
                )
            ],
            metadata=pmeta,
        )  # fmt: skip
        self.tmp = {name: out / f"{name}.tmp" for name in DIAGNOSIS_FILES}
        # page CRCs, verified by every reader that asks (pyarrow: page_checksum_verification)
        self.est_pq = pq.ParquetWriter(
            self.tmp["estimates.parquet"], self.est_schema, write_page_checksum=True
        )
        self.alarm_pq = pq.ParquetWriter(
            self.tmp["alarms.parquet"], self.alarm_schema, write_page_checksum=True
        )
        self.mcap_file: IO[bytes] = open(self.tmp["diagnosis.mcap"], "wb")
        w = Writer(self.mcap_file, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library=f"mfdiag {__version__}")
        w.add_metadata(METADATA_NAME, meta)
        diag = w.register_schema(
            "mfdiag.Diagnosis", "jsonschema", json.dumps(DIAGNOSIS_SCHEMA).encode()
        )
        log = w.register_schema(
            "foxglove.Log", "jsonschema", json.dumps(FOXGLOVE_LOG_SCHEMA).encode()
        )
        self.diag_ch = w.register_channel(TOPIC_DIAGNOSIS, "json", diag)
        self.alarm_ch = w.register_channel(TOPIC_ALARMS, "json", log)
        self.mcap = w
        self._alarm_prev = np.zeros(n, dtype=bool)

    def write(self, b: Block) -> None:
        """Write one block: a Parquet row group, its MCAP messages and its alarm events."""
        import pyarrow as pa

        n, m = self.n, len(b["k"])
        if not m:
            return
        cols = {
            "k": np.repeat(b["k"], n),
            "t_ns": np.repeat(b["t_ns"], n),
            "agent": np.tile(np.arange(n, dtype=np.int32), m),
            "residual": b["residual"].ravel(),
            "threshold": np.repeat(b["threshold"], n),
            "alarm": b["alarm"].ravel(),
            "fault_estimate": b["fault_estimate"].ravel(),
            "ready": np.repeat(b["ready"], n),
        }
        self.est_pq.write_table(pa.table(cols, schema=self.est_schema))
        # an event wherever an agent's alarm flag changes
        alarm = b["alarm"]
        rows, agents = np.nonzero(alarm != np.vstack([self._alarm_prev, alarm[:-1]]))
        self._alarm_prev = alarm[-1].copy()
        if len(rows):
            ev = {
                "k": b["k"][rows],
                "t_ns": b["t_ns"][rows],
                "agent": agents.astype(np.int32),
                "event": np.where(alarm[rows, agents], "raised", "cleared"),
                "residual": b["residual"][rows, agents],
                "threshold": b["threshold"][rows],
                "method": np.full(len(rows), self.method),
            }
            self.alarm_pq.write_table(pa.table(ev, schema=self.alarm_schema))
        # MCAP: one diagnosis message per step, then that step's alarm events
        ks, ts = b["k"].tolist(), b["t_ns"].tolist()
        thr, rdy = b["threshold"].tolist(), b["ready"].tolist()
        res, al, est = b["residual"].tolist(), alarm.tolist(), b["fault_estimate"].tolist()
        events: dict[int, list[int]] = {}
        for r, a in zip(rows.tolist(), agents.tolist(), strict=True):
            events.setdefault(r, []).append(a)
        dumps, add, diag = _dumps, self.mcap.add_message, self.diag_ch
        for i in range(m):
            msg = {"k": ks[i], "residual": res[i], "threshold": thr[i], "alarm": al[i],
                   "fault_estimate": est[i], "ready": rdy[i]}  # fmt: skip
            add(diag, ts[i], dumps(msg), ts[i], ks[i])  # sequence = k
            for a in events.get(i, ()):
                self._log(ks[i], ts[i], a, al[i][a], res[i][a], thr[i])

    def _log(self, k: int, t_ns: int, agent: int, raised: bool, r: float, thr: float) -> None:
        sec, nsec = divmod(t_ns, 1_000_000_000)
        text = f"|r|={abs(r):.4g} > {thr:.4g}" if raised else f"|r|={abs(r):.4g} <= {thr:.4g}"
        log = {
            "timestamp": {"sec": sec, "nsec": nsec},
            "level": 3 if raised else 2,  # WARNING, INFO
            "message": f"agent {agent}: alarm {'raised' if raised else 'cleared'} at k={k}, {text}",
            "name": f"mfdiag.{self.method}",
            "file": "",
            "line": 0,
        }
        self.mcap.add_message(self.alarm_ch, t_ns, _dumps(log), t_ns, k)

    def close(self) -> tuple[Path, ...]:
        """Finish every file and give it its final name."""
        self.est_pq.close()
        self.alarm_pq.close()
        self.mcap.finish()
        self.mcap_file.close()
        for name in DIAGNOSIS_FILES:
            os.replace(self.tmp[name], self.out / name)
        return tuple(self.out / name for name in DIAGNOSIS_FILES)


class BackgroundWriter:
    """A :class:`DiagnosisWriter` in a forked process, so that encoding and writing the
    outputs runs on a second core beside reading and diagnosing.

    Blocks go through a bounded queue (back-pressure: at most ``depth`` blocks in flight,
    so memory stays bounded). The child ignores SIGINT: on Ctrl-C the parent sends what it
    has and the child finishes the files. Errors in the child come back from :meth:`close`.
    """

    def __init__(
        self, out: Path, n: int, method: str, meta: dict[str, str], depth: int = 4
    ) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        self._queue: Any = ctx.Queue(maxsize=depth)
        self._reply: Any = ctx.Queue()
        self._proc = ctx.Process(
            target=_writer_main, args=(out, n, method, meta, self._queue, self._reply), daemon=True
        )
        self._proc.start()

    def write(self, b: Block) -> None:
        import queue

        while True:
            try:
                self._queue.put(b, timeout=0.5)
                return
            except queue.Full:
                if not self._proc.is_alive():
                    raise OSError("the output writer process died") from None

    def close(self) -> tuple[Path, ...]:
        self.write({})  # the sentinel: finish the files
        ok, value = self._reply.get()
        self._proc.join()
        if not ok:
            raise OSError(value)
        return tuple(value)

    @staticmethod
    def available() -> bool:
        import multiprocessing as mp
        import sys

        return sys.platform == "linux" and "fork" in mp.get_all_start_methods()


def _writer_main(
    out: Path, n: int, method: str, meta: dict[str, str], blocks: Any, reply: Any
) -> None:
    import ctypes
    import signal

    # the parent decides when to stop: Ctrl-C, TERM and HUP go to it, and it closes us
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    try:  # and if the parent is killed outright, we die with it (Linux prctl PDEATHSIG)
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))
    except (OSError, AttributeError):
        pass
    try:
        w = DiagnosisWriter(out, n, method, meta)
        while True:
            b = blocks.get()
            if not b:
                break
            w.write(b)
        reply.put((True, w.close()))
    except Exception as exc:  # reported to the parent, which prints one line
        reply.put((False, f"{type(exc).__name__}: {exc}"))
