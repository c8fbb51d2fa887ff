"""The streaming reader of tidy Parquet and CSV logs (one row per agent and step).

Rows of one time are a step, checked and grouped a record batch at a time; with a
tolerance (foreign logs: per-agent clocks, lost rows) the rows go one by one through the
MCAP reader's step assembler instead, each agent a channel, with its alignment and its
filling of lost samples (:mod:`mfdiag.logs.assemble`)."""

from __future__ import annotations

import io
import json
import math
import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mfdiag.exits import EXIT_BAD_INPUT, EXIT_DAMAGED_LOG
from mfdiag.logs.assemble import Assembler, Binding
from mfdiag.logs.mapping import UNIT_NS, Mapping, default_topology, mapped_topology
from mfdiag.logs.records import LogError, LogStep, Source, decode_metadata

Array = NDArray[np.float64]


# ----- Parquet and CSV --------------------------------------------------------------------
_NATIVE_TRUTH = {"true_fault": "fault", "faulty": "faulty", "true_output": "output"}
#: rows of a Parquet record batch, and bytes of a CSV block, read at a time (a step's rows
#: may straddle two: the last time's rows are carried into the next)
BATCH_ROWS = 65536
CSV_BLOCK = 1 << 20


def open_tidy(path: Path, kind: Literal["parquet", "csv"], mapping: Mapping) -> Source:
    import pyarrow as pa

    from mfdiag import _arrow  # imports pyarrow: not with mfdiag

    try:
        if kind == "parquet":
            import pyarrow.parquet as pq

            # a page whose CRC does not match is an error (exit 4), not wrong numbers; pages
            # written without a CRC (other writers' default) cannot be checked. pre_buffer
            # (pyarrow's default) buffers each row group's reads ahead for the whole
            # iteration: reading a 1M-step log, pyarrow's allocation rose to 121 MB against
            # 11 MB without it (a scratch check), so the replay's memory grew with the log
            pf = pq.ParquetFile(path, page_checksum_verification=True, pre_buffer=False)
            schema = pf.schema_arrow
            total = pf.metadata.num_rows
            raw_meta = (schema.metadata or {}).get(b"mfdiag")
            batches: Iterator[Any] = pf.iter_batches(batch_size=BATCH_ROWS)
        else:
            import pyarrow.csv as pcsv

            total = os.path.getsize(path)
            # a row is whole only once its newline is written: read up to the last one,
            # and say at the end that the log was cut inside a row (never a short number)
            whole_to = _last_newline(path, total)
            reader = pcsv.open_csv(
                _Prefix(path, whole_to),
                read_options=pcsv.ReadOptions(block_size=CSV_BLOCK),
                parse_options=pcsv.ParseOptions(delimiter=_delimiter(path)),
            )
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
    metadata = decode_metadata(path, meta)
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
    scale = UNIT_NS[mapping.time_unit]
    done = [0]
    first = _first_batch(path, batches, kind)
    if first is None:
        raise LogError(f"{path}: the log has no rows", EXIT_BAD_INPUT)
    t0 = _arrow.numpy(first.column(cols["time"]))
    a0 = _arrow.numpy(first.column(cols["agent"]))
    tol = round(mapping.tolerance * 1e9) if not native else 0  # mfdiag's rows share a time
    t0 = t0.astype(np.float64) * scale if t0.dtype.kind == "f" or scale != 1 else t0
    labels = _natural_order(np.unique(a0[np.abs(t0 - t0[0]) <= tol]))
    if mapping.agent_labels:  # the mapping's order; the log must have exactly these (with
        given = [str(v) for v in labels.tolist()]  # a tolerance a lost row may be missing)
        mine = set(mapping.agent_labels)
        if not (set(given) <= mine if tol else sorted(given) == sorted(mine)):
            raise LogError(
                f"{path}: the first step's agents {given[:6]} are not the mapping's "
                f"{list(mapping.agent_labels)[:6]}; fix agents = [...] in the mapping",
                EXIT_BAD_INPUT,
            )
        by_text = {str(v): v for v in labels.tolist()}
        named = [by_text.get(a, a) for a in mapping.agent_labels]
        labels = np.array(named, dtype=labels.dtype if labels.dtype.kind in "iuf" else None)
    n = int(mapping.n_agents or (int(metadata["n_agents"]) if native else len(labels)))
    if len(labels) != n:
        raise LogError(
            f"{path}: the first step has {len(labels)} agents, expected {n}", EXIT_DAMAGED_LOG
        )
    topo_from: Literal["log", "mapping", "default"]
    text = tuple(str(v) for v in labels.tolist())
    mapped = mapped_topology(mapping, text)
    if mapped is not None:
        topo, topo_from = mapped, "mapping"
    elif native:
        topo, topo_from = metadata["topology"], "log"
    else:
        topo, topo_from = default_topology(n), "default"
    if topo.n_agents != n:
        raise LogError(f"{path}: topology has {topo.n_agents} agents, the log {n}", EXIT_BAD_INPUT)

    def chained() -> Iterator[Any]:
        yield first
        yield from batches

    cut_at = whole_to if kind == "csv" and whole_to < total else None
    asm = _assembler(path, cols, labels, tol) if tol else None
    if asm is None:
        steps = _tidy_steps(path, kind, chained(), cols, labels, scale, native, done, cut_at)
    else:
        steps = _assembled(path, kind, chained(), cols, labels, scale, done, cut_at, asm)
    integrity: Literal["checksums", "partial", "none"] = (
        "none" if kind == "csv" else "checksums" if metadata else "partial"
    )
    return Source(path, kind, n, topo, metadata, steps, lambda: (done[0], total), truth,
                  () if native else text, integrity, topo_from,
                  unaligned=lambda: asm.unaligned if asm else 0,
                  filled=lambda: asm.fills if asm else 0)  # fmt: skip


def _assembler(path: Path, cols: dict[str, str], labels: NDArray[Any], tol: int) -> Assembler:
    """The step assembler of a tidy log with a tolerance: agent i's rows are channel i,
    its u, y and truth columns that agent's fields; the reference is agent 0's."""
    from operator import itemgetter
    from types import SimpleNamespace

    bindings: dict[str, list[Binding]] = {}
    for i, label in enumerate(labels.tolist()):
        for kind in ("u", "y", "reference", "faulty", "fault"):
            if kind in cols and (kind != "reference" or i == 0):
                where = None if kind == "reference" else i
                bindings.setdefault(str(label), []).append(
                    Binding(kind, itemgetter(kind), where, f"{label}:{cols[kind]}")
                )
    asm = Assembler(path, len(labels), bindings, False, tol)
    for i, label in enumerate(labels.tolist()):
        asm.channel(SimpleNamespace(id=i, topic=str(label), message_encoding="json"))
    return asm


def _assembled(
    path: Path, kind: str, batches: Iterator[Any], cols: dict[str, str], labels: NDArray[Any],
    scale: int, done: list[int], cut_at: int | None, asm: Assembler,
) -> Iterator[LogStep]:  # fmt: skip
    """The steps of the rows taken one by one, in file order, by ``asm``; a row of an agent
    the first step did not have is an error."""
    fields = [c for c in ("u", "y", "reference", "faulty", "fault") if c in cols]
    channel = {label: asm.channels[i] for i, label in enumerate(labels.tolist())}
    rows = [0]  # rows taken so far
    wanted = {c: cols[c] for c in ("time", "agent", *fields)}
    for part in _parts(path, kind, batches, wanted, scale, done, lambda: rows[0]):
        values: dict[str, Any] = {}
        wrong: list[tuple[int, str]] = []  # each field's first row that is no value of it
        for c in fields:
            vals, bad = _flags(part[c]) if c == "faulty" else _numbers(part[c])
            if bad.any():
                j = int(np.flatnonzero(bad)[0])
                v = part[c][j]
                wrong.append((j, f"faulty is {v!r}; {_FLAGS}" if c == "faulty"
                              else _not_a_number(c, v)))  # fmt: skip
            values[c] = vals.tolist()
        stop, why = min(wrong, default=(-1, ""))
        agents = part["agent"].tolist()
        for j, (ts, agent) in enumerate(zip(part["time"].tolist(), agents, strict=True)):
            if j == stop:  # the rows before it are taken
                raise LogError(f"{path}: row {rows[0] + j}: {why}")
            bs = channel.get(agent)
            if bs is None:
                raise LogError(
                    f"{path}: row {rows[0] + j}: agent {agent!r} is not one of the first step's "
                    f"{labels.tolist()[:6]}; name them all with agents = [...] in a mapping"
                )
            yield from asm.take(bs, ts, {c: values[c][j] for c in fields})
        rows[0] += len(agents)
    yield from asm.finish()
    if cut_at is not None:
        raise _cut(path, cut_at, asm.k)


def _parts(
    path: Path, kind: str, batches: Iterator[Any], cols: dict[str, str], scale: int,
    done: list[int], replayed: Callable[[], int],
) -> Iterator[dict[str, NDArray[Any]]]:  # fmt: skip
    """Each record batch's ``cols`` as arrays, the time in int64 ns; ``done`` counts the
    progress. A batch that cannot be read stops with the row ``replayed`` says."""
    import pyarrow as pa

    from mfdiag import _arrow

    it = iter(batches)
    while True:
        try:
            batch = next(it, None)
        except (pa.ArrowException, OSError) as exc:
            raise LogError(
                f"{path}: unreadable after row {replayed()} ({exc}); everything before was replayed"
            ) from None
        if batch is None:
            return
        part = {c: _arrow.numpy(batch.column(name)) for c, name in cols.items()}
        if part["time"].dtype.kind == "f" or scale != 1:
            part["time"] = np.round(part["time"].astype(np.float64) * scale)
        part["time"] = part["time"].astype(np.int64)
        done[0] += batch.num_rows if kind == "parquet" else int(batch.nbytes)
        yield part


def _cut(path: Path, cut_at: int, steps: int) -> LogError:
    return LogError(
        f"{path}: cut inside its last row (no newline after byte {cut_at}); the {steps} "
        "whole steps before it were diagnosed; a whole CSV ends with a newline"
    )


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
    carry: dict[str, NDArray[Any]] | None = None
    row0, k, t_last = 0, 0, None  # file row of carry's first row; next step; last time
    parts = _parts(path, kind, batches, cols, scale, done, lambda: row0)
    while True:
        part = next(parts, None)
        if part is None and carry is None:
            return
        if part is not None:
            data = part if carry is None else {c: np.concatenate([carry[c], part[c]]) for c in part}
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
        if err is not None and part is None and cut_at is not None:
            err = None  # the last step is short because the file was cut inside it
        if err is not None:
            raise err
        if steps:
            t_last = steps[-1].t_ns
        row0 += cut
        carry = {c: v[cut:] for c, v in data.items()}
        if part is None:
            if cut_at is not None:
                raise _cut(path, cut_at, k)
            return


def _delimiter(path: Path) -> str:
    """The CSV's field separator: a comma, unless its header line holds none and a
    semicolon or a tab (the header names the columns, so it has one between each)."""
    with open(path, "rb") as fh:
        header = fh.readline(65536)
    if b"," not in header:
        for sep in (b";", b"\t"):
            if sep in header:
                return sep.decode()
    return ","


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


def _flags(values: NDArray[Any]) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """A faulty column as flags, and where it holds none. A flag is a bool, a finite number
    (nonzero: faulty) or, in a text column, the text of one (a CSV's "1", "0.0", "true");
    any other text ("no" would read as faulty), a null or a NaN is none."""
    if values.dtype.kind in "biu":
        return values.astype(bool), np.zeros(values.shape, dtype=bool)
    if values.dtype.kind == "f":
        return values != 0, ~np.isfinite(values)
    read = [_flag(v) for v in values.ravel().tolist()]
    flags = np.array([bool(f) for f in read], dtype=bool).reshape(values.shape)
    return flags, np.array([f is None for f in read], dtype=bool).reshape(values.shape)


def _flag(v: Any) -> bool | None:
    """One value of a faulty column as a flag, None if it is none (:func:`_flags`)."""
    if isinstance(v, str):
        text = v.strip().lower()
        if text in ("true", "false"):
            return text == "true"
        try:
            v = float(text)
        except ValueError:
            return None
    if isinstance(v, bool | int | float) and math.isfinite(v):
        return bool(v)
    return None


_FLAGS = "faulty must be flags (true/false or 0/1); fix the --faulty-col column or the log"


def _numbers(values: NDArray[Any]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """``values`` as floats, and where a value is no number: a text that reads as none (a
    null or an empty text is NaN, a missing value; a text column's "1.5" is 1.5)."""
    try:
        return values.astype(np.float64), np.zeros(values.shape, dtype=bool)
    except (TypeError, ValueError):
        out, bad = np.full(values.shape, np.nan), np.zeros(values.shape, dtype=bool)
        for idx, v in np.ndenumerate(values):
            if v is None or (isinstance(v, str) and not v.strip()):
                continue
            try:
                out[idx] = float(v)
            except (TypeError, ValueError):
                bad[idx] = True
        return out, bad


def _not_a_number(kind: str, v: Any) -> str:
    return f"{kind} is {str(v)[:40]!r}, not a number; fix the log or the mapping's columns"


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
    if (rows["agent"][:m].reshape(n_ok, n) == labels).all():  # in agent order (mfdiag's)
        shaped = {c: v[:m].reshape(n_ok, n) for c, v in rows.items()}
    else:  # each step's rows sorted into the order of labels
        gid = np.repeat(np.arange(n_ok), n)
        order = np.lexsort((_rank(labels, rows["agent"][:m]), gid))
        shaped = {c: v[:m][order].reshape(n_ok, n) for c, v in rows.items()}
    first(
        ~(shaped["agent"] == labels).all(axis=1),
        lambda g: (
            f"agents {shaped['agent'][g].tolist()} are not the log's {labels.tolist()} each once"
        ),
    )
    numbers = {c: _numbers(shaped[c]) for c in ("u", "y", "reference", "fault") if c in shaped}
    for c, (_, bad) in numbers.items():  # a text that is no number, at its first step
        col = shaped[c]
        first(bad.any(axis=1), lambda g: _not_a_number(c, col[g][bad[g]][0]))  # noqa: B023
    u, y = numbers["u"][0], numbers["y"][0]  # NaN where a field is missing
    first(
        ~(np.isfinite(u).all(axis=1) & np.isfinite(y).all(axis=1)),
        lambda g: (
            "u or y is NaN, infinite or not a number; the monitor needs finite samples "
            "(with --tolerance a NaN or empty reading is a lost sample, filled; "
            f"u={u[g].tolist()}, y={y[g].tolist()})"[:220]
        ),
    )
    flags = None
    if "faulty" in shaped:
        flags, bad = _flags(shaped["faulty"])
        first(
            bad.any(axis=1),
            lambda g: f"faulty is {shaped['faulty'][g].tolist()}; {_FLAGS}"[:220],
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
    ref = numbers["reference"][0] if "reference" in numbers else None
    # the true fault: the user's own column may be absent (faulty alone), then NaN, so the
    # estimation metrics are left out rather than scored against zeros
    fault = numbers["fault"][0] if "fault" in numbers else None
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
            flags[g] if flags is not None else None,
            shaped["output"][g].astype(np.float64) if native else None,
        )
        for g in range(n_ok)
    ]
    return steps, err
