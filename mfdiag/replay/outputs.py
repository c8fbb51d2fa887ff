"""The diagnosis outputs of a replay: estimates, alarms and diagnosis.mcap, written in the
foreground or from a background writer process."""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from mfdiag import __version__
from mfdiag.logs.cdr import Encoder
from mfdiag.logs.records import METADATA_NAME, PROFILE, dump_message, json_array, topic_format

Array = NDArray[np.float64]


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
        "residual": json_array("r_i(k) (42)"),
        "threshold": {"type": "number", "description": "δ(k) (7)"},
        "alarm": json_array("|r_i(k)| > δ(k) (43)", "boolean"),
        "fault_estimate": json_array("F̂_i(k)"),
        "ready": {"type": "boolean"},
    },
}

#: the diagnosis topic as a ROS 2 message (``--encoding cdr``): the fields of
#: DIAGNOSIS_SCHEMA, (type, name), as the ros2msg schema ``mfdiag/msg/Diagnosis`` declares them
DIAGNOSIS_FIELDS = (
    ("int64", "k"), ("float64[]", "residual"), ("float64", "threshold"), ("bool[]", "alarm"),
    ("float64[]", "fault_estimate"), ("bool", "ready"),
)  # fmt: skip

#: the columns of estimates.parquet dictionary-encoded: those that repeat (a step's k, t_ns
#: and threshold over its agents, the agent over steps). The others (residual, F̂, the
#: flags) are written plain: with pyarrow's default, every column a dictionary first, 2 M
#: rows of N = 1,000 took 0.32 s against 0.18 s, into a larger file (a scratch timing)
ESTIMATE_DICTIONARY = ["k", "t_ns", "agent", "threshold"]

#: steps an agent's alarm must stay off before diagnosis.mcap says its episode cleared
OFF_DELAY = 10

#: the arrays of a block of diagnosed steps, as :meth:`DiagnosisWriter.write` takes them
Block = dict[str, NDArray[Any]]


def estimate_columns(b: Block, n: int) -> dict[str, NDArray[Any]]:
    """The columns of estimates.parquet for a block: one row per step and agent; ``ready``
    per sample, False where it was not diagnosed (``muted``: a silent agent's)."""
    m = len(b["k"])
    ready = np.repeat(b["ready"], n)
    if "muted" in b:
        ready &= ~b["muted"].ravel()
    return {
        "k": np.repeat(b["k"], n),
        "t_ns": np.repeat(b["t_ns"], n),
        "agent": np.tile(np.arange(n, dtype=np.int32), m),
        "residual": b["residual"].ravel(),
        "threshold": np.repeat(b["threshold"], n),
        "alarm": b["alarm"].ravel(),
        "fault_estimate": b["fault_estimate"].ravel(),
        "ready": ready,
    }


class DiagnosisWriter:
    """``estimates.parquet``, ``alarms.parquet`` and ``diagnosis.mcap``, block by block.

    A block holds consecutive steps: ``k``, ``t_ns``, ``threshold``, ``ready`` of shape
    ``(B,)`` and ``residual``, ``alarm``, ``fault_estimate`` of shape ``(B, N)``, and, where
    some samples were not diagnosed, ``muted`` ``(B, N)`` and the silent agents ``silent``
    ``(B, N)`` (a silent agent is muted, and so is one refilling its lags after). Files are
    written under ``.tmp`` names and renamed by :meth:`close`. ``encoding``: the diagnosis
    topic of diagnosis.mcap as JSON or as ROS 2 CDR (the alarm log stays JSON).
    """

    def __init__(
        self, out: Path, n: int, method: str, meta: dict[str, str], encoding: str = "json"
    ) -> None:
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
        try:  # a stop (or an error) while the files are opened leaves none of them
            # page CRCs, verified by every reader that asks (pyarrow: page_checksum_verification)
            self.est_pq = pq.ParquetWriter(
                self.tmp["estimates.parquet"], self.est_schema, write_page_checksum=True,
                use_dictionary=ESTIMATE_DICTIONARY,
            )  # fmt: skip
            self.alarm_pq = pq.ParquetWriter(
                self.tmp["alarms.parquet"], self.alarm_schema, write_page_checksum=True
            )
            self.mcap_file: IO[bytes] = open(self.tmp["diagnosis.mcap"], "wb")
            # CDR chunks in LZ4: on 2,600 steps of 1,000 agents (a scratch timing) 0.14 ms a
            # step against zstd's 0.23, into 19.3 MB against 17.3 MB; JSON's text stays zstd
            # (LZ4 made it 1.76x the size)
            lz4 = encoding == "cdr"
            w = Writer(
                self.mcap_file, compression=CompressionType.LZ4 if lz4 else CompressionType.ZSTD
            )
            w.start(profile=PROFILE, library=f"mfdiag {__version__}")
            w.add_metadata(METADATA_NAME, meta)
            diag_schema, diag_enc, self._dump_diag = topic_format(
                encoding, DIAGNOSIS_SCHEMA, DIAGNOSIS_FIELDS
            )
            diag = w.register_schema(*diag_schema)
            log = w.register_schema(
                "foxglove.Log", "jsonschema", json.dumps(FOXGLOVE_LOG_SCHEMA).encode()
            )
            self.diag_ch = w.register_channel(TOPIC_DIAGNOSIS, diag_enc, diag)
            self.alarm_ch = w.register_channel(TOPIC_ALARMS, "json", log)
            self.mcap = w
        except BaseException:
            self._remove_tmp()
            raise
        self._alarm_prev = np.zeros(n, dtype=bool)
        self._silent_prev = np.zeros(n, dtype=bool)
        self.off_delay = OFF_DELAY
        # agent -> (k, t_ns, |r|, threshold) of its last clear, in the order of k
        self._clearing: OrderedDict[int, tuple[int, int, float, float]] = OrderedDict()

    def write(self, b: Block) -> None:
        """Write one block: a Parquet row group, its MCAP messages and its alarm events."""
        from mfdiag import _arrow

        m = len(b["k"])
        if not m:
            return
        self.est_pq.write_table(_arrow.table(estimate_columns(b, self.n), self.est_schema))
        # an event wherever an agent's alarm flag changes
        alarm = b["alarm"]
        # an event only where the agent is diagnosed: across its samples that are not
        # (not ready, silent, refilling its lags) its last diagnosed flag holds, so a
        # silence or a restart is no "cleared"
        off = ~b["ready"][:, None] | b["muted"] if "muted" in b else ~b["ready"][:, None]
        held = _held(alarm, off, self._alarm_prev)
        rows, agents = _changes(held, self._alarm_prev)
        self._alarm_prev = held[-1].copy()
        if len(rows):
            ev = {
                "k": b["k"][rows],
                "t_ns": b["t_ns"][rows],
                "agent": agents.astype(np.int32),
                "event": _arrow.text(np.where(held[rows, agents], "raised", "cleared").tolist()),
                "residual": b["residual"][rows, agents],
                "threshold": b["threshold"][rows],
                "method": _arrow.repeat(self.method, len(rows)),
            }
            self.alarm_pq.write_table(_arrow.table(ev, self.alarm_schema))
        # MCAP: one diagnosis message per step, then that step's alarm episode messages
        ks, ts = b["k"].tolist(), b["t_ns"].tolist()
        thr, rdy = b["threshold"].tolist(), b["ready"].tolist()
        on, r_at = held[rows, agents].tolist(), b["residual"][rows, agents].tolist()
        logs = self._episodes(rows.tolist(), agents.tolist(), ks, ts, on, r_at, thr)
        silent = b.get("silent")
        if silent is not None or self._silent_prev.any():  # an agent falls silent, is back
            now = silent if silent is not None else np.zeros((m, self.n), dtype=bool)
            edges = _changes(now, self._silent_prev)
            self._silent_prev = now[-1].copy()
            for r, a in zip(*(v.tolist() for v in edges), strict=True):
                logs.setdefault(r, []).append(self._silence(ks[r], ts[r], a, bool(now[r, a])))
        # the rows go to orjson as arrays: the same bytes as their lists, without the lists
        res, est = np.ascontiguousarray(b["residual"]), np.ascontiguousarray(b["fault_estimate"])
        al = np.ascontiguousarray(alarm)
        dumps, add, diag = self._dump_diag, self.mcap.add_message, self.diag_ch
        # CDR: the block's messages encoded at once. JSON: each as it is added (orjson's
        # bytes hold about 4 kB each, so a block's 21,845 at N = 3 would hold 90 MB)
        data = None
        if isinstance(dumps, Encoder):
            cols = {"k": b["k"], "residual": res, "threshold": b["threshold"], "alarm": al,
                    "fault_estimate": est, "ready": b["ready"]}  # fmt: skip
            data = dumps.many(cols)
        for i in range(m):
            msg = data[i] if data is not None else dumps(
                {"k": ks[i], "residual": res[i], "threshold": thr[i], "alarm": al[i],
                 "fault_estimate": est[i], "ready": rdy[i]}
            )  # fmt: skip
            add(diag, ts[i], msg, ts[i], ks[i])  # sequence = k
            for log in logs.get(i, ()):
                self.mcap.add_message(self.alarm_ch, ts[i], dump_message(log), ts[i], ks[i])

    def _episodes(
        self,
        rows: list[int],
        agents: list[int],
        ks: list[int],
        ts: list[int],
        on: list[bool],
        r_at: list[float],
        thr: list[float],
    ) -> dict[int, list[dict[str, Any]]]:
        """The foxglove.Log messages of a block, by row: one "raised" when an agent's alarm
        episode opens and one "cleared" once its alarm has stayed off for ``off_delay``
        steps (ISA-18.2's off-delay), so a flickering alarm is one episode, not a message
        per threshold crossing (alarms.parquet keeps every crossing). ``rows``, ``agents``:
        where an agent's flag changed, in row order; ``on``, ``r_at``: its flag and r there."""
        out: dict[int, list[dict[str, Any]]] = {}
        pending = self._clearing

        def expire(upto: int) -> None:  # episodes off for off_delay steps at row ``upto``
            # the clears are in the order of k, so of their expiry: the oldest first, until
            # one that has not expired (each clear looked at once: a fleet of flickering
            # alarms stays linear)
            while pending:
                a, (k0, t0, r0, th0) = next(iter(pending.items()))
                row = k0 + self.off_delay - 1 - ks[0]  # its off_delay-th step off
                if row > upto:
                    return
                del pending[a]
                out.setdefault(max(row, 0), []).append(
                    self._log(k0, t0, a, False, r0, th0, self.off_delay)
                )

        last = -1
        for r, a, raised, res in zip(rows, agents, on, r_at, strict=True):  # row by row
            if r != last:  # a clear due at row r may still be taken back by a rise at r
                expire(r - 1)
                last = r
            if raised:
                if pending.pop(a, None) is None:  # a new episode (not one flickering back)
                    out.setdefault(r, []).append(self._log(ks[r], ts[r], a, True, res, thr[r]))
            else:
                pending[a] = (ks[r], ts[r], abs(res), thr[r])
                pending.move_to_end(a)  # the newest clear last
        expire(len(ks) - 1)
        for row in out.values():  # several agents in one row: in agent order
            row.sort(key=lambda log: int(log["message"].split(":")[0].split()[1]))
        return out

    def _log(self, k: int, t_ns: int, agent: int, raised: bool, r: float, thr: float,
             off: int = 0) -> dict[str, Any]:  # fmt: skip
        text = (
            f"|r|={abs(r):.4g} > {thr:.4g}"
            if raised
            else f"|r|={abs(r):.4g} <= {thr:.4g}, and off for {off} steps since"
        )
        what = "raised" if raised else "cleared"
        return self._foxglove(t_ns, raised, f"agent {agent}: alarm {what} at k={k}, {text}")

    def _silence(self, k: int, t_ns: int, agent: int, silent: bool) -> dict[str, Any]:
        text = (
            f"agent {agent}: silent from k={k}: its messages stopped (lost in more than 4 "
            "steps in a row); not diagnosed until it is back"
            if silent
            else f"agent {agent}: back at k={k}: its messages came again"
        )
        return self._foxglove(t_ns, silent, text)

    def _foxglove(self, t_ns: int, warning: bool, message: str) -> dict[str, Any]:
        """A foxglove.Log message at ``t_ns``: WARNING, or INFO."""
        sec, nsec = divmod(t_ns, 1_000_000_000)
        return {
            "timestamp": {"sec": sec, "nsec": nsec},
            "level": 3 if warning else 2,
            "message": message,
            "name": f"mfdiag.{self.method}",
            "file": "",
            "line": 0,
        }

    def close(self) -> tuple[Path, ...]:
        """Finish every file and give it its final name."""
        self.est_pq.close()
        self.alarm_pq.close()
        self.mcap.finish()
        self.mcap_file.close()
        for name in DIAGNOSIS_FILES:
            os.replace(self.tmp[name], self.out / name)
        return tuple(self.out / name for name in DIAGNOSIS_FILES)

    def abort(self) -> None:
        """Close without finishing, if not closed yet: remove the ``.tmp`` files."""
        if self.mcap_file.closed:
            return
        self.est_pq.close()
        self.alarm_pq.close()
        self.mcap_file.close()
        self._remove_tmp()

    def _remove_tmp(self) -> None:
        for path in self.tmp.values():
            path.unlink(missing_ok=True)


def _held(flags: NDArray[np.bool_], off: NDArray[np.bool_], before: NDArray[np.bool_]) -> Any:
    """A block's flags ``(B, N)`` with each sample where ``off`` is set taking its agent's
    last flag where it is not (``before``: the last row of the block before)."""
    if not off.any():
        return flags
    rows = np.arange(len(flags))[:, None]
    last = np.maximum.accumulate(np.where(off, -1, rows), axis=0)
    taken = flags[np.maximum(last, 0), np.arange(flags.shape[1])]
    return np.where(last >= 0, taken, before)


def _changes(flags: NDArray[np.bool_], before: NDArray[np.bool_]) -> tuple[Any, Any]:
    """(rows, agents) where a block's flags ``(B, N)`` change, ``before`` the last row of
    the block before."""
    rows, agents = np.nonzero(flags != np.vstack([before, flags[:-1]]))
    return rows, agents


class BackgroundWriter:
    """A :class:`DiagnosisWriter` in a forked process, so that encoding and writing the
    outputs runs on a second core beside reading and diagnosing.

    Blocks go through a bounded queue (back-pressure: at most ``depth`` blocks in flight,
    so memory stays bounded). The child ignores SIGINT: on Ctrl-C the parent sends what it
    has and the child finishes the files. Errors in the child come back from :meth:`close`.
    """

    def __init__(
        self, out: Path, n: int, method: str, meta: dict[str, str], encoding: str = "json",
        depth: int = 4,
    ) -> None:  # fmt: skip
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        self._queue: Any = ctx.Queue(maxsize=depth)
        self._reply: Any = ctx.Queue()
        self._proc = ctx.Process(
            target=_writer_main,
            args=(out, n, method, meta, encoding, self._queue, self._reply),
            daemon=True,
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
    out: Path, n: int, method: str, meta: dict[str, str], encoding: str, blocks: Any, reply: Any
) -> None:
    import signal

    from mfdiag._proc import die_with_parent

    # the parent decides when to stop: Ctrl-C, TERM and HUP go to it, and it closes us
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    die_with_parent()  # and if the parent is killed outright, we die with it
    try:
        w = DiagnosisWriter(out, n, method, meta, encoding)
        while True:
            b = blocks.get()
            if not b:
                break
            w.write(b)
        reply.put((True, w.close()))
    except Exception as exc:  # reported to the parent, which prints one line
        reply.put((False, f"{type(exc).__name__}: {exc}"))
