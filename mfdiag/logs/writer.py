"""The log writer: a run to ``log.mcap`` and ``log.parquet``, step by step.

It takes plain steps and metadata (:class:`LogMeta`, :class:`RunStep`), so the simulator
and the dataset generator write logs without knowing how they are read.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from mfdiag import __version__
from mfdiag.logs.records import (
    CHUNK_SIZE,
    IO_FIELDS,
    IO_SCHEMA,
    METADATA_NAME,
    PROFILE,
    TOPIC_IO,
    TOPIC_TRUTH,
    TRUTH_FIELDS,
    TRUTH_SCHEMA,
    metadata_digest,
    parquet_schema,
    topic_format,
)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LogMeta:
    """What a log's metadata says of its run (docs/files.md)."""

    scenario: dict[str, Any]
    """The scenario as a table (``Scenario.to_dict``), topology included."""
    controller: str
    seed: int
    period_ns: int
    n_agents: int
    reach: float | None = None
    """The reaching rate MF-DSMC ran with (its default resolved for the graph, D14)."""


class RunStep(Protocol):
    """One step of a run, arrays (n_agents,): what the writer logs (a ``SimStep`` is one)."""

    @property
    def k(self) -> int: ...
    @property
    def u(self) -> Array: ...
    @property
    def y(self) -> Array: ...
    @property
    def o(self) -> Array:
        """The true output."""

    @property
    def reference(self) -> float: ...
    @property
    def fault(self) -> Array: ...
    @property
    def faulty(self) -> NDArray[np.bool_]: ...


@dataclass(frozen=True, slots=True)
class Row:
    """A :class:`RunStep` built from arrays (a batch's row)."""

    k: int
    u: Array
    y: Array
    o: Array
    reference: float
    fault: Array
    faulty: NDArray[np.bool_]


class LogWriter:
    """Write a closed-loop run to ``DIR/log.mcap`` and ``DIR/log.parquet`` step by step
    (``parquet=False``: the MCAP log only).

    Both files are written under ``.tmp`` names and renamed by :meth:`close`, except that
    with ``live=True`` the MCAP file is written under its final name and flushed after
    every step, so that ``mfdiag replay --follow`` can read it as it grows.

    ``encoding``: the MCAP messages as JSON (``json``, the default) or as ROS 2 CDR
    (``cdr``: ros2msg schemas, the same fields; smaller and far faster to read at fleet
    scale, docs/files.md).
    """

    def __init__(
        self,
        out_dir: Path,
        meta: LogMeta,
        *,
        live: bool = False,
        chunk_size: int = CHUNK_SIZE,
        batch_steps: int | None = None,
        parquet: bool = True,
        encoding: str = "json",
    ) -> None:
        import pyarrow.parquet as pq
        from mcap.writer import CompressionType, Writer

        formats = [topic_format(encoding, IO_SCHEMA, IO_FIELDS),
                   topic_format(encoding, TRUTH_SCHEMA, TRUTH_FIELDS)]  # fmt: skip
        out_dir.mkdir(parents=True, exist_ok=True)
        self.mcap_path = out_dir / "log.mcap"
        self.parquet_path = out_dir / "log.parquet"
        self._live = live
        self._mcap_tmp = self.mcap_path if live else out_dir / "log.mcap.tmp"
        self._pq_tmp = out_dir / "log.parquet.tmp"
        self.metadata = {
            "mfdiag_version": __version__,
            "scenario": json.dumps(meta.scenario, separators=(",", ":")),
            "controller": meta.controller,
            "seed": str(meta.seed),
            "period_ns": str(meta.period_ns),
            "n_agents": str(meta.n_agents),
            **({} if meta.reach is None else {"reach": repr(meta.reach)}),
        }
        # MCAP metadata records carry no CRC: the digest covers scenario and topology
        self.metadata["digest"] = metadata_digest(self.metadata)
        self._n = meta.n_agents
        self._period_ns = meta.period_ns
        self._file: IO[bytes] = open(self._mcap_tmp, "wb")
        self._mcap = Writer(
            self._file, chunk_size=1 if live else chunk_size, compression=CompressionType.ZSTD
        )
        self._mcap.start(profile=PROFILE, library=f"mfdiag {__version__}")
        self._mcap.add_metadata(METADATA_NAME, self.metadata)
        io_schema, truth_schema = (self._mcap.register_schema(*f[0]) for f in formats)
        (_, io_enc, self._dump_io), (_, truth_enc, self._dump_truth) = formats
        self._io = self._mcap.register_channel(TOPIC_IO, io_enc, io_schema)
        self._truth = self._mcap.register_channel(TOPIC_TRUTH, truth_enc, truth_schema)
        self._schema = parquet_schema({b"mfdiag": json.dumps(self.metadata).encode()})
        self._pq = (
            pq.ParquetWriter(
                self._pq_tmp, self._schema, compression="zstd", write_page_checksum=True
            )
            if parquet
            else None
        )
        self._batch_steps = batch_steps or max(1, 65536 // self._n)
        self._rows: list[RunStep] = []

    def write(self, s: RunStep) -> None:
        t_ns = s.k * self._period_ns
        io = {"k": s.k, "u": s.u, "y": s.y, "reference": s.reference}
        truth = {"k": s.k, "fault": s.fault, "faulty": s.faulty, "output": s.o}
        self._mcap.add_message(self._io, t_ns, self._dump_io(io), t_ns, s.k)
        self._mcap.add_message(self._truth, t_ns, self._dump_truth(truth), t_ns, s.k)
        if self._live:
            self._mcap.flush()
        if self._pq is not None:
            self._rows.append(s)
            if len(self._rows) >= self._batch_steps:
                self._flush_parquet()

    def _flush_parquet(self) -> None:
        from mfdiag import _arrow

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
        self._pq.write_table(_arrow.table(cols, self._schema))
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
