"""What every log reader and writer shares: topics, records, schemas, errors, metadata."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import orjson
from numpy.typing import NDArray

from mfdiag._config import ConfigError
from mfdiag.exits import EXIT_BAD_INPUT, EXIT_DAMAGED_LOG
from mfdiag.pipeline.topology import Topology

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


def dump_message(msg: dict[str, Any]) -> bytes:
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
    gap: bool = False
    """Whether steps were dropped just before this one (an outage under --tolerance): the
    monitor's methods restart their lags here (:meth:`Monitor.restart`)."""
    silent: NDArray[np.bool_] | None = None
    """The agents whose own messages have stopped (under --tolerance: lost in more than
    ``MAX_WAIT`` steps in a row, or before their first), or None: they are not diagnosed at
    this step, their u and y are their last values (0 before their first) and the monitor
    restarts them when they are back (:meth:`Monitor.silence`)."""


# ----- JSON schemas of the mfdiag topics (Foxglove reads them) ----------------------------
def json_array(desc: str, kind: str = "number") -> dict[str, Any]:
    return {"type": "array", "items": {"type": kind}, "description": desc}


IO_SCHEMA = {
    "title": "mfdiag.AgentIO",
    "type": "object",
    "properties": {
        "k": {"type": "integer", "description": "time step"},
        "u": json_array("input u_i(k) of each agent"),
        "y": json_array("measured output y_i(k) of each agent"),
        "reference": {"type": "number", "description": "reference O_d(k)"},
    },
    "required": ["k", "u", "y"],
}
TRUTH_SCHEMA = {
    "title": "mfdiag.Truth",
    "type": "object",
    "properties": {
        "k": {"type": "integer"},
        "fault": json_array("true fault F_i(k)"),
        "faulty": json_array("the fault is active on agent i", "boolean"),
        "output": json_array("true plant output O_i(k)"),
    },
    "required": ["k", "fault", "faulty"],
}
#: the same two topics as ROS 2 messages (``--encoding cdr``): (type, name) of each field,
#: as the ros2msg schemas ``mfdiag/msg/AgentIO`` and ``mfdiag/msg/Truth`` declare them
IO_FIELDS = (("int64", "k"), ("float64[]", "u"), ("float64[]", "y"), ("float64", "reference"))
TRUTH_FIELDS = (("int64", "k"), ("float64[]", "fault"), ("bool[]", "faulty"),
                ("float64[]", "output"))  # fmt: skip
#: log message encodings: the MCAP schema and message encodings of each (docs/files.md)
LOG_ENCODINGS = {"json": ("jsonschema", "json"), "cdr": ("ros2msg", "cdr")}


def ros2msg(fields: tuple[tuple[str, str], ...]) -> bytes:
    """A ros2msg schema's text for ``fields``."""
    return "".join(f"{kind} {name}\n" for kind, name in fields).encode()


def check_encoding(encoding: str) -> None:
    """A ValueError naming the known encodings, for any other."""
    if encoding not in LOG_ENCODINGS:
        raise ValueError(f"encoding must be one of {', '.join(LOG_ENCODINGS)}, got {encoding!r}")


def topic_format(
    encoding: str, schema: dict[str, Any], fields: tuple[tuple[str, str], ...]
) -> tuple[tuple[str, str, bytes], str, Callable[[dict[str, Any]], bytes]]:
    """How one of mfdiag's topics is written in ``encoding``: its schema record (name,
    encoding, data), its message encoding, and the function encoding a message. JSON: the
    JSON schema ``schema`` (its title ``mfdiag.X`` the name); CDR: the ros2msg schema
    ``mfdiag/msg/X`` of ``fields``."""
    check_encoding(encoding)
    schema_enc, msg_enc = LOG_ENCODINGS[encoding]
    if encoding == "cdr":
        from mfdiag.logs.cdr import Encoder

        pkg, _, msg = schema["title"].partition(".")
        return (f"{pkg}/msg/{msg}", schema_enc, ros2msg(fields)), msg_enc, Encoder(fields)
    return (schema["title"], schema_enc, json.dumps(schema).encode()), msg_enc, dump_message


def parquet_schema(extra: dict[bytes, bytes]) -> Any:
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


def metadata_digest(meta: dict[str, str]) -> str:
    """SHA-256 of the metadata's other keys, canonically encoded."""
    body = {k: v for k, v in meta.items() if k != "digest"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def decode_metadata(path: Path, meta: dict[str, str]) -> dict[str, Any]:
    if not meta:
        return {}
    if "digest" in meta and meta["digest"] != metadata_digest(meta):
        raise LogError(
            f"{path}: the mfdiag metadata is damaged (its digest does not match): its "
            "scenario and topology cannot be trusted; use an undamaged copy of the log",
            EXIT_DAMAGED_LOG,
        )
    try:
        out: dict[str, Any] = dict(meta)
        out["scenario"] = json.loads(meta["scenario"])
        int(meta["n_agents"])
        # the topology is built here, once, so a graph the metadata cannot give (one too
        # large to build, a bad table) is refused before any step
        out["topology"] = Topology.from_dict(out["scenario"]["topology"], "its topology")
        return out
    except ConfigError as exc:
        raise LogError(f"{path}: the log's metadata: {exc}", EXIT_BAD_INPUT) from None
    except (KeyError, ValueError, TypeError) as exc:
        raise LogError(f"{path}: mfdiag metadata unreadable ({exc})", EXIT_BAD_INPUT) from None


# ----- an opened log ----------------------------------------------------------------------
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
    labels: tuple[str, ...] = ()
    """The agents' labels in agent order (a tidy log's agent column, an MCAP log's u
    topics); empty: the agents are 0 … N-1."""
    integrity: Literal["checksums", "partial", "none"] = "checksums"
    """What guards the log's bytes: ``checksums`` (an mfdiag log: MCAP chunk CRCs or
    Parquet page CRCs, and the metadata digest), ``partial`` (another writer's MCAP or
    Parquet: only the CRCs it chose to write), ``none`` (CSV: damage that still decodes is
    read as data). Said in metrics.json and, when not ``checksums``, once on stderr."""
    topology_source: Literal["log", "mapping", "default"] = "log"
    """Where the topology came from: the log's metadata, the mapping or ``--topology``,
    or :func:`default_topology` (said in metrics.json: it changes the paper's methods)."""
    unaligned: Callable[[], int] = field(default=lambda: 0, repr=False)
    """Messages dropped so far because no step could take them (with --tolerance: the
    steps of an outage, or a message older than its step); said in metrics.json and on
    stderr."""
    filled: Callable[[], int] = field(default=lambda: 0, repr=False)
    """Lost messages whose fields were interpolated between the steps before and after
    (with --tolerance); said in metrics.json and on stderr."""
    close: Callable[[], None] = field(default=lambda: None, repr=False)
    """Release the log's file when its steps are not to be read at all (once started, the
    steps close it themselves when they end or are closed)."""
