"""``mfdiag datasets diagnose``: every scenario of a dataset through the replay engine.

A task is one data file of the dataset (``data/…/part-TASK.parquet``): its checksum is
checked against the manifest, its scenarios are replayed from their rows by
:func:`mfdiag.replay.engine.replay_runs` (the code of ``mfdiag replay``, stepping the
scenarios side by side where the methods allow it, so a scenario's diagnoses equal the
replay of its MCAP log bit for bit), and the task writes
``estimates/…/part-TASK.parquet`` and a done-marker holding its scenarios' metrics. A rerun
resumes: a task whose marker and files check out is not run again. Tasks run serially, on
a process pool, or on a Dask cluster, with the same bytes out (docs/datasets.md).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mfdiag import __version__
from mfdiag._config import ConfigError, to_dict
from mfdiag._io import atomic, sha256_of, write_text
from mfdiag._proc import run_jobs
from mfdiag.datasets.generate import (
    PRELOAD,
    GridSpec,
    read_json,
    read_manifest,
    scenario_of,
    task_done,
    task_of,
)
from mfdiag.logs import Source
from mfdiag.pipeline.registry import loads
from mfdiag.replay.engine import ReplayOptions, Run, replay_runs
from mfdiag.replay.outputs import ESTIMATE_DICTIONARY, Block, estimate_columns

__all__ = ["DamagedDataset", "diagnose_dataset"]

#: the dataset's columns a replay reads
COLUMNS = ("scenario_id", "k", "agent", "u", "y", "reference", "true_fault", "faulty",
           "true_output")  # fmt: skip
#: the metrics of metrics.parquet and scorecard.json, per method
DETECTION = ("false_alarm_rate", "missed_detection_rate", "detection_delay_steps")
ESTIMATION = ("estimation_rmse", "fault_rms")


class DamagedDataset(ConfigError):
    """A data file whose bytes are not the manifest's (exit 4, as ``validate``)."""


class _Collect:
    """A replay sink that keeps the blocks (one scenario's, a few MB at most)."""

    def __init__(self) -> None:
        self.blocks: list[Block] = []

    def write(self, b: Block) -> None:
        self.blocks.append(b)

    def close(self) -> tuple[Path, ...]:
        return ()


def run_file(
    dataset: Path, entry: dict[str, Any], spec_dict: dict[str, Any],
    params: dict[str, dict[str, Any]], opts: ReplayOptions, out: Path,
) -> dict[str, Any]:  # fmt: skip
    """Diagnose every scenario of one data file; writes its estimates and its marker."""
    import pyarrow.parquet as pq

    from mfdiag import _arrow

    path = dataset / entry["path"]
    if sha256_of(path) != entry["sha256"]:
        raise DamagedDataset(
            f"{path}: its SHA-256 is not the manifest's: the file is damaged; regenerate it "
            "(mfdiag datasets generate resumes and rewrites it); tasks done so far are kept"
        )
    spec = GridSpec(**{**spec_dict, "partition_by": tuple(spec_dict["partition_by"])})
    # ParquetFile, not read_table: that imports pyarrow.dataset and pandas (0.7 s a worker)
    table = pq.ParquetFile(path).read(columns=list(COLUMNS)).combine_chunks()
    ids = table["scenario_id"].chunk(0)
    codes = _arrow.numpy(ids.indices)
    names = ids.dictionary.to_pylist()
    cols = {c: _arrow.numpy(table[c]) for c in COLUMNS[1:]}
    starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]])
    ends = np.r_[starts[1:], len(codes)]
    sids, sources, runs = [], [], []
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        sid = names[codes[a]]
        sc = scenario_of(spec, params[sid])
        n = sc.topology.n_agents
        part = {c: v[a:b].reshape(-1, n) for c, v in cols.items()}
        sids.append(sid)
        sources.append(Source(path=path, kind="parquet", n_agents=n, topology=sc.topology,
                              metadata={}, steps=iter(()), progress=lambda: (0, 0),
                              has_truth=True))  # fmt: skip
        runs.append(_run(part, sc.period_ns))
    sinks = [_Collect() for _ in sources]
    est: list[dict[str, Any]] = []
    est_ids: list[str] = []
    rows: list[dict[str, Any]] = []
    results = replay_runs(sources, runs, sinks, opts)
    for sid, source, sink, res in zip(sids, sources, sinks, results, strict=True):
        if res.interrupted:  # never a marker for a task cut short: a rerun redoes it
            raise KeyboardInterrupt
        if sink.blocks:
            blocks = {key: np.concatenate([blk[key] for blk in sink.blocks])
                      for key in sink.blocks[0]}  # fmt: skip
            est.append(estimate_columns(blocks, source.n_agents))
            est_ids.append(sid)
        rows.append({"scenario_id": sid, **_flat(res.metrics)})
    rel = Path(entry["path"]).parent.relative_to("data")
    name = Path("estimates", rel, Path(entry["path"]).name)
    files = []
    if est:
        # scenario_id dictionary-encoded, its dictionary in the scenarios' order
        ids = _arrow.labels(est_ids, [len(c["k"]) for c in est])
        t = _arrow.table({"scenario_id": ids,
                          **{f: np.concatenate([c[f] for c in est]) for f in est[0]}})  # fmt: skip
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        with atomic(out / name) as tmp:
            pq.write_table(t, tmp, compression="zstd",
                           use_dictionary=["scenario_id", *ESTIMATE_DICTIONARY],
                           write_page_checksum=True)  # fmt: skip
        files.append({"path": str(name), "rows": t.num_rows, "sha256": sha256_of(out / name)})
    marker = {"task": _task(entry), "files": files, "metrics": rows}
    (out / "tasks").mkdir(parents=True, exist_ok=True)
    write_text(out / "tasks" / f"{_task(entry)}.json", json.dumps(marker, sort_keys=True) + "\n")
    return marker


def _run(part: dict[str, Any], period_ns: int) -> Run:
    """One scenario's rows (sorted by step, then agent) as the run its MCAP log holds."""
    return Run(np.arange(len(part["u"]), dtype=np.int64) * period_ns, part["u"], part["y"],
               part["reference"][:, 0].astype(np.float64), part["true_output"],
               part["true_fault"], part["faulty"])  # fmt: skip


def _flat(metrics: dict[str, Any]) -> dict[str, Any]:
    """metrics.json as one row: ``METHOD.METRIC`` for the methods' figures; lists of
    agents (first alarms, delays per agent) as JSON text."""
    row: dict[str, Any] = {}
    for key, value in metrics.items():
        if key == "methods":
            for method, figures in value.items():
                for metric, v in figures.items():
                    row[f"{method}.{metric}"] = json.dumps(v) if isinstance(v, list) else v
        elif key not in ("log", "mfdiag_version"):
            row[key] = json.dumps(value) if isinstance(value, list | dict) else value
    return row


def _task(entry: dict[str, Any]) -> str:
    return hashlib.sha256(entry["path"].encode()).hexdigest()[:16]


def diagnose_dataset(
    dataset: Path,
    out: Path,
    options: ReplayOptions | None = None,
    *,
    workers: int = 1,
    client: Any = None,
    on_task: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Diagnose every scenario of ``dataset`` (written by ``datasets generate``) into
    ``out``: ``estimates/`` (hive Parquet), ``metrics.parquet`` and ``scorecard.json``;
    returns the scorecard. ``on_task(done, tasks)`` after each task. Raises ConfigError
    for a dataset that is not complete or whose files fail their checksum, and for an
    ``out`` holding a run of another dataset or other options."""
    opts = dataclasses.replace(options or ReplayOptions(), background_writer=False)
    dataset, out = dataset.resolve(), out.resolve()  # Dask workers resolve nothing of ours
    manifest = read_manifest(dataset)
    spec_dict, files = manifest["spec"], manifest["files"]
    try:
        by_task = _scenario_params(spec_dict)
        # a job carries its own file's scenarios only: all of them in every job would make
        # the pickling grow with files × scenarios
        params = [by_task[task_of(f["path"])] for f in files]
    except (KeyError, TypeError) as exc:
        raise ConfigError(f"{dataset}: not a dataset of mfdiag datasets generate ({exc})") from None
    scenarios = {sid: p for ps in by_task.values() for sid, p in ps.items()}
    opts_dict = {"detector": opts.detector, "estimator": opts.estimator,
                 "score_from": opts.score_from, "monitor": to_dict(opts.monitor)}  # fmt: skip
    run = {"dataset_spec_hash": manifest["spec_hash"], "options": opts_dict}
    digest = hashlib.sha256(json.dumps(run, sort_keys=True).encode()).hexdigest()
    out.mkdir(parents=True, exist_ok=True)
    run_file_path = out / "run.json"
    if run_file_path.exists():
        old = read_json(run_file_path, "the run's options")
        if old.get("digest") != digest:
            raise ConfigError(
                f"{out}: holds a diagnosis of another dataset or with other options; "
                "resume it with its own, or choose a new --out"
            )
    else:
        write_text(run_file_path, json.dumps({**run, "digest": digest}, indent=2) + "\n")
    for tmp in out.rglob("*.tmp"):  # leftovers of an interrupted run
        tmp.unlink()
    # the largest files first, so that no worker is left with one at the end
    todo = sorted((i for i, f in enumerate(files)
                   if not task_done(out, out / "tasks" / f"{_task(f)}.json", ("metrics",))),
                  key=lambda i: -int(files[i]["rows"]))  # fmt: skip
    jobs = [(dataset, files[i], spec_dict, params[i], opts, out) for i in todo]
    done = len(files) - len(jobs)
    # the methods' compiled code loaded once, before the fork (LFD's kernels)
    preload: tuple[str | Callable[[], object], ...] = (
        *PRELOAD,
        *loads([("detector", opts.detector), ("estimator", opts.estimator)]),
    )
    for _ in run_jobs(run_file, jobs, workers, client, preload=preload):
        done += 1
        if on_task is not None:
            on_task(done, len(files))
    return _finish(out, files, scenarios, opts, manifest)


def _scenario_params(spec_dict: dict[str, Any]) -> dict[str, dict[str, dict[str, Any]]]:
    """Each generate task's scenarios (their grid points by id), by task id."""
    from mfdiag.datasets.generate import tasks

    spec = GridSpec(**{**spec_dict, "partition_by": tuple(spec_dict["partition_by"])})
    return {t.id: {p["id"]: p for p in t.params} for t in tasks(spec)}


def _finish(
    out: Path,
    files: list[dict[str, Any]],
    scenarios: dict[str, dict[str, Any]],
    opts: ReplayOptions,
    manifest: dict[str, Any],
) -> dict[str, Any]:
    import pyarrow.parquet as pq

    from mfdiag import _arrow

    rows = sorted(
        (r for f in files for r in read_json(out / "tasks" / f"{_task(f)}.json",
                                              "a task marker")["metrics"]),
        key=lambda r: r["scenario_id"],
    )  # fmt: skip
    axes = sorted(manifest["spec"]["axes"])
    table = [{**{a: _axis(a, scenarios[r["scenario_id"]][a]) for a in (*axes, "seed")}, **r}
             for r in rows]  # fmt: skip
    with atomic(out / "metrics.parquet") as tmp:
        pq.write_table(_arrow.table_of_rows(table), tmp, write_page_checksum=True)
    card = {
        "mfdiag_version": __version__,
        "dataset_spec_hash": manifest["spec_hash"],
        "detector": opts.detector,
        "estimator": opts.estimator,
        "score_from": opts.score_from,
        "scenarios": len(rows),
        "complete": sum(bool(r["complete"]) for r in rows),
        "overall": _means(table, opts),
        "by_axis": {
            a: {v: _means([r for r in table if r[a] == v], opts)
                for v in sorted({r[a] for r in table})}
            for a in axes if len({r[a] for r in table}) > 1
        },
    }  # fmt: skip
    write_text(out / "scorecard.json", json.dumps(card, indent=2, sort_keys=True) + "\n")
    return card


def _axis(name: str, v: Any) -> Any:
    """An axis value as a column of one type (fault_agent: an index or "all", as text)."""
    return str(v) if name == "fault_agent" else v


def _means(rows: list[dict[str, Any]], opts: ReplayOptions) -> dict[str, Any]:
    """Each method's mean and median of each metric over the rows where it is defined, and
    the count of rows it is defined on. The median beside the mean: a few runs far off (a
    stuck sensor's closed loop running away, its fault in the hundreds) move a mean over
    every fault kind by orders of magnitude, not the median."""
    out: dict[str, Any] = {}
    for method, metrics in ((opts.detector, DETECTION), (opts.estimator, ESTIMATION)):
        for m in metrics:
            vals = [r.get(f"{method}.{m}") for r in rows]
            got = [float(v) for v in vals if v is not None]
            out.setdefault(method, {})[m] = round(float(np.mean(got)), 6) if got else None
            out[method][f"{m}_median"] = round(float(np.median(got)), 6) if got else None
            out[method][f"{m}_n"] = len(got)
    return out
