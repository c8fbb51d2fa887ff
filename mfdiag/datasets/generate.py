"""``mfdiag datasets generate``: labelled closed-loop runs over a grid, as one Parquet dataset.

A grid spec (TOML, docs/datasets.md) sweeps axes; every combination × seed is one
scenario with a stable id (a hash of its parameters). Scenarios that can share a
:class:`~mfdiag.datasets.scenario.BatchLoop` (same graph, controller, reach) are cut into
tasks of ``batch_size`` runs, in an order fixed by the spec alone. A task simulates its
batch at once, writes one Parquet file per partition it touches under temporary names,
renames them, then writes its done-marker ``tasks/ID.json`` holding its manifest rows.
Serial, process-pool and Dask runs execute the same tasks, so they write the same bytes; a
rerun skips tasks with a marker, which makes an interrupted run resumable.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mfdiag import __version__
from mfdiag._config import ConfigError, check_keys, load_toml
from mfdiag._io import atomic, marker_holds, sha256_of, write_text
from mfdiag._proc import run_jobs
from mfdiag.datasets.faults import FAULT_KINDS, Fault, FaultEntry
from mfdiag.datasets.plant import PlantParams
from mfdiag.datasets.scenario import CONTROLLERS, BatchLoop, Scenario
from mfdiag.pipeline.dsmc import MFDSMCParams
from mfdiag.pipeline.topology import Topology

__all__ = ["AXES", "GridSpec", "Task", "generate", "info", "load_spec", "validate"]

#: axis: default values
AXES: dict[str, list[Any]] = {
    "fault_kind": ["paper"],
    "magnitude": [0.1],
    "onset": [151],
    "fault_agent": [0],
    "noise_std": [0.0],
    "topology": ["paper"],
    "n_agents": [3],
    "controller": ["mf-dsmc"],
    "reach": [1.0],
    "reference": ["paper"],
}
#: the parameters that force scenarios into different batches
BATCH_KEYS = ("topology", "n_agents", "controller", "reach", "reference")
TOP_KEYS = {"name", "n_steps", "seeds", "partition_by", "batch_size", "axes", "topology_seed"}
#: bytes of memory per run, step and agent in a task (tables, loop state, output columns)
BYTES_PER_SAMPLE = 160
MAX_SCENARIOS = 10_000_000
#: imported before a process pool forks (``run_jobs``), which the parent needs anyway; no
#: process imports pandas: the tables are built from their buffers (mfdiag._arrow)
PRELOAD = ("pyarrow.parquet",)


@dataclass(frozen=True)
class GridSpec:
    name: str
    n_steps: int
    seeds: int
    partition_by: tuple[str, ...]
    batch_size: int
    axes: dict[str, list[Any]]
    topology_seed: int

    def as_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "partition_by": list(self.partition_by)}

    @property
    def digest(self) -> str:
        blob = json.dumps(self.as_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()

    def scenarios(self) -> list[dict[str, Any]]:
        """Every combination × seed, as parameter dicts with their ``id``, sorted by id."""
        names = list(AXES)
        out = []
        for combo in itertools.product(*(self.axes[a] for a in names), range(self.seeds)):
            p = dict(zip([*names, "seed"], combo, strict=True))
            p["id"] = hashlib.sha256(json.dumps(p, sort_keys=True).encode()).hexdigest()[:16]
            out.append(p)
        return sorted(out, key=lambda p: p["id"])


def load_spec(path: Path, memory_mb: float = 2048.0) -> GridSpec:
    """Read and check a grid spec; every problem is refused here, before any work."""
    data = load_toml(path, "grid spec")
    check_keys(data, sorted(TOP_KEYS), str(path))
    axes_in = data.get("axes", {})
    check_keys(axes_in, sorted(AXES), f"{path}: [axes]", what="axis")
    axes = {}
    for name, default in AXES.items():
        vals = axes_in.get(name, default)
        vals = vals if isinstance(vals, list) else [vals]
        if not vals:
            raise ConfigError(f"{path}: axis {name!r} is empty; give at least one value")
        axes[name] = vals
    spec = GridSpec(
        name=str(data.get("name", path.stem)),
        n_steps=_int(path, data, "n_steps", 400, 2),
        seeds=_int(path, data, "seeds", 1, 1),
        partition_by=tuple(data.get("partition_by", ["fault_kind"])),
        batch_size=_int(path, data, "batch_size", 2048, 1),
        axes=axes,
        topology_seed=_int(path, data, "topology_seed", 0, 0),
    )
    for key in spec.partition_by:
        if key not in AXES and key != "seed":
            raise ConfigError(f"{path}: partition_by {key!r} is not an axis")
    _check(path, spec, memory_mb)
    return spec


def _int(path: Path, data: dict[str, Any], key: str, default: int, low: int) -> int:
    v = data.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ConfigError(f"{path}: {key} must be an integer >= {low}, got {v!r}")
    return v


def _check(path: Path, spec: GridSpec, memory_mb: float) -> None:
    ax = spec.axes
    count = spec.seeds * int(np.prod([len(v) for v in ax.values()]))
    if count > MAX_SCENARIOS:
        sizes = ", ".join(f"{k}={len(v)}" for k, v in ax.items() if len(v) > 1)
        raise ConfigError(
            f"{path}: the grid has {count:,} scenarios (> {MAX_SCENARIOS:,}): {sizes}"
        )
    for kind in ax["fault_kind"]:
        if kind not in FAULT_KINDS and kind != "none":
            raise ConfigError(
                f"{path}: axis fault_kind: unknown {kind!r}; use {FAULT_KINDS} or none"
            )
    for c in ax["controller"]:
        if c not in CONTROLLERS:
            raise ConfigError(f"{path}: axis controller: unknown {c!r}; use {CONTROLLERS}")
    if ax["reference"] != ["paper"]:
        raise ConfigError(f"{path}: axis reference: only 'paper' (64) is available")
    for name in ("n_agents", "magnitude", "onset"):
        for v in ax[name]:  # numbers, not text or true/false (TOML keeps them apart)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ConfigError(f"{path}: axis {name}: {v!r} is not a number")
    for n in ax["n_agents"]:
        if not (isinstance(n, int) and n >= 1):
            raise ConfigError(f"{path}: axis n_agents: {n!r} is not a whole number >= 1")
    for topo, n in itertools.product(ax["topology"], ax["n_agents"]):
        try:
            Topology.named(topo, int(n), seed=spec.topology_seed)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{path}: axes topology={topo!r}, n_agents={n!r}: {exc}") from None
        for a in ax["fault_agent"]:
            if a != "all" and not (isinstance(a, int) and 0 <= a < int(n)):
                raise ConfigError(
                    f"{path}: axis fault_agent: {a!r} is not an agent of n_agents={n} ('all' "
                    "or 0 … N-1)"
                )
    for kind, m, onset in itertools.product(ax["fault_kind"], ax["magnitude"], ax["onset"]):
        if kind == "none":
            continue
        try:
            _fault({"fault_kind": kind, "magnitude": m, "onset": onset, "fault_agent": "all"})
        except (ValueError, TypeError) as exc:
            raise ConfigError(
                f"{path}: axes fault_kind={kind}, magnitude={m}, onset={onset}: {exc}"
            ) from None
        if onset >= spec.n_steps:
            raise ConfigError(f"{path}: axis onset: {onset} is not before n_steps={spec.n_steps}")
    for sigma in ax["noise_std"]:
        if isinstance(sigma, bool) or not isinstance(sigma, int | float) or not sigma >= 0:
            raise ConfigError(f"{path}: axis noise_std: {sigma!r} is not a σ >= 0")
    for reach in ax["reach"]:
        try:
            MFDSMCParams(reach=float(reach))
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{path}: axis reach: {exc}") from None
    need = spec.batch_size * spec.n_steps * max(ax["n_agents"]) * BYTES_PER_SAMPLE / 2**20
    if need > memory_mb:
        raise ConfigError(
            f"{path}: a task needs about {need:,.0f} MB (batch_size {spec.batch_size} × n_steps "
            f"{spec.n_steps} × n_agents {max(ax['n_agents'])}), more than the {memory_mb:,.0f} MB "
            "given; lower batch_size or raise --memory-mb"
        )


def _fault(p: dict[str, Any]) -> Fault | None:
    kind = p["fault_kind"]
    if kind == "none":
        return None
    agents = () if p["fault_agent"] == "all" else (int(p["fault_agent"]),)
    entry: FaultEntry = "actuator" if kind == "actuator_loss" else "sensor"
    return Fault(
        kind=kind,
        onset=int(p["onset"]),
        agents=agents,
        entry=entry,
        magnitude=float(p["magnitude"]),
    )


@functools.lru_cache(maxsize=64)
def _topology(name: str, n: int, seed: int) -> Topology:
    """One shared (immutable) topology object per graph, so a batch sees one graph."""
    return Topology.named(name, n, seed=seed)


@functools.lru_cache(maxsize=64)
def _plant(n: int) -> PlantParams:
    return PlantParams(vartheta=(1.0,) * n, beta=(2.0,) * n)


@functools.lru_cache(maxsize=64)
def _mf_dsmc(reach: float) -> MFDSMCParams:
    return MFDSMCParams(reach=reach)


def scenario_of(spec: GridSpec, p: dict[str, Any]) -> Scenario:
    """The :class:`Scenario` of one grid point."""
    n = int(p["n_agents"])
    o0 = (-1.0, 1.0, 2.0) if n == 3 else tuple(0.1 * ((i % 7) - 3) for i in range(n))
    return Scenario(
        name=p["id"],
        topology=_topology(p["topology"], n, spec.topology_seed),
        plant=_plant(n),
        o0=o0,
        n_steps=spec.n_steps,
        fault=_fault(p),
        noise_std=float(p["noise_std"]),
        seed=int(p["seed"]),
        mf_dsmc=_mf_dsmc(float(p["reach"])),
    )


@dataclass(frozen=True)
class Task:
    id: str
    params: list[dict[str, Any]]


def tasks(spec: GridSpec) -> list[Task]:
    """The spec's tasks, in an order and with contents that depend on the spec alone."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for p in spec.scenarios():
        groups.setdefault(tuple(p[k] for k in BATCH_KEYS), []).append(p)
    out = []
    for _, ps in sorted(groups.items(), key=lambda kv: json.dumps(kv[0])):
        for i in range(0, len(ps), spec.batch_size):
            chunk = ps[i : i + spec.batch_size]
            tid = hashlib.sha256("".join(p["id"] for p in chunk).encode()).hexdigest()[:16]
            out.append(Task(tid, chunk))
    return out


def part_name(task_id: str) -> str:
    """The name of a data file of task ``task_id`` (one per partition it has rows in)."""
    return f"part-{task_id}.parquet"


def task_of(path: str) -> str:
    """The id of the task that wrote the data file ``path`` (:func:`part_name`)."""
    return Path(path).name.removeprefix("part-").removesuffix(".parquet")


def run_task(spec_dict: dict[str, Any], task: Task, out: Path, mcap: bool,
             encoding: str = "json") -> dict[str, Any]:  # fmt: skip
    """Simulate one task's batch and write its files (with ``mcap``, a log per scenario,
    its messages in ``encoding``); returns its manifest rows."""
    import pyarrow.parquet as pq

    from mfdiag import _arrow

    spec = GridSpec(**{**spec_dict, "partition_by": tuple(spec_dict["partition_by"])})
    scs = [scenario_of(spec, p) for p in task.params]
    loop = BatchLoop(scs, task.params[0]["controller"])
    cols: dict[str, list[Any]] = {c: [] for c in ("u", "y", "o", "fault", "faulty")}
    ref = []
    for s in loop:
        for c, v in cols.items():
            v.append(getattr(s, c))
        ref.append(s.reference)
    arr = {c: np.stack(v, axis=1) for c, v in cols.items()}  # (B, K, N)
    _, k_n, n = arr["u"].shape
    files, rows = [], []
    parts: dict[tuple[Any, ...], list[int]] = {}
    for i, p in enumerate(task.params):
        if loop.diverged_at[i] < 0:
            parts.setdefault(tuple(p[key] for key in spec.partition_by), []).append(i)
        rows.append({**p, "status": "ok" if loop.diverged_at[i] < 0 else "diverged",
                     "diverged_at": int(loop.diverged_at[i]) if loop.diverged_at[i] >= 0 else None,
                     "rows": k_n * n if loop.diverged_at[i] < 0 else 0})  # fmt: skip
    ref_col = np.repeat(np.array(ref), n)
    for values, idx in sorted(parts.items(), key=lambda kv: json.dumps(kv[0])):
        # the directory key is KEY_part, text; the typed value is a column of the rows, so
        # pyarrow, DuckDB and polars all filter on the same float (a hive key read as text
        # made DuckDB's noise_std = 0 match 0.01 too)
        rel = Path(
            "data", *(f"{k}_part={v}" for k, v in zip(spec.partition_by, values, strict=True))
        )
        (out / rel).mkdir(parents=True, exist_ok=True)
        m = len(idx)
        table = _arrow.table(
            {
                "scenario_id": _arrow.labels([task.params[i]["id"] for i in idx], k_n * n),
                "k": np.tile(np.repeat(np.arange(k_n, dtype=np.int32), n), m),
                "agent": np.tile(np.arange(n, dtype=np.int32), m * k_n),
                "u": arr["u"][idx].ravel(),
                "y": arr["y"][idx].ravel(),
                "reference": np.tile(ref_col, m),
                "true_fault": arr["fault"][idx].ravel(),
                "faulty": arr["faulty"][idx].ravel(),
                "true_output": arr["o"][idx].ravel(),
                **{  # not from np.full: a unicode array made a text column 40× slower
                    key: _arrow.repeat(value, m * k_n * n)
                    for key, value in zip(spec.partition_by, values, strict=True)
                },
            }
        )
        name = rel / part_name(task.id)
        # dictionary-encode the ids only: trying it on the float columns costs time for nothing
        with atomic(out / name) as tmp:
            pq.write_table(table, tmp, compression="zstd", use_dictionary=["scenario_id"],
                           write_page_checksum=True)  # fmt: skip
        files.append({"path": str(name), "rows": table.num_rows, "sha256": sha256_of(out / name)})
        for i in idx:
            rows[i]["file"] = str(name)
    if mcap:
        _write_mcap(out, scs, task, arr, ref, loop.diverged_at, encoding)
    marker = {"task": task.id, "files": files, "scenarios": rows}
    (out / "tasks").mkdir(parents=True, exist_ok=True)
    write_text(out / "tasks" / f"{task.id}.json", json.dumps(marker, sort_keys=True) + "\n")
    return marker


def _write_mcap(out: Path, scs: list[Scenario], task: Task, arr: dict[str, Any], ref: list[float],
                diverged: Any, encoding: str) -> None:  # fmt: skip
    from mfdiag.logs import LogWriter, Row

    for i, sc in enumerate(scs):
        if diverged[i] >= 0:
            continue
        meta = sc.log_meta(task.params[i]["controller"])
        w = LogWriter(out / "mcap" / sc.name, meta, parquet=False, encoding=encoding)
        for k in range(sc.n_steps):
            a = {c: v[i, k] for c, v in arr.items()}
            w.write(Row(k, a["u"], a["y"], a["o"], ref[k], a["fault"], a["faulty"]))
        w.close()


def generate(
    spec: GridSpec,
    out: Path,
    *,
    workers: int = 1,
    client: Any = None,
    mcap: bool = False,
    encoding: str = "json",
    on_task: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Run every task not yet done (serially, on ``workers`` processes, or on a Dask
    ``client``), then write ``manifest.json`` and ``scenarios.parquet``; returns the manifest.
    ``mcap``: a log per scenario too, its messages as ``encoding`` (``json`` or ``cdr``).

    Raises ConfigError if ``out`` holds a run of a different spec.
    """
    out = out.resolve()  # Dask workers run elsewhere: a relative path would be theirs
    out.mkdir(parents=True, exist_ok=True)
    spec_file = out / "spec.json"
    if spec_file.exists():
        old = read_json(spec_file, "the run's spec")
        if old.get("spec_hash") != spec.digest:
            raise ConfigError(
                f"{out}: holds a run of another spec (hash {str(old.get('spec_hash'))[:12]}, this "
                f"one {spec.digest[:12]}); resume it with its own spec, or choose a new --out"
            )
    else:
        _write_json(spec_file, {"spec_hash": spec.digest, "spec": spec.as_dict()})
    for tmp in out.rglob("*.tmp"):  # leftovers of an interrupted run
        tmp.unlink()
    every = tasks(spec)  # once, for the run and the manifest
    todo = [t for t in every if not task_done(out, out / "tasks" / f"{t.id}.json")]
    sd = spec.as_dict()
    for n_done in _execute(todo, sd, out, mcap, encoding, workers, client):
        if on_task is not None:
            on_task(n_done)
    return _finish(spec, out, every)


def _execute(todo: list[Task], sd: dict[str, Any], out: Path, mcap: bool, encoding: str,
             workers: int, client: Any) -> Iterable[int]:  # fmt: skip
    """Run the tasks; yields the number of scenarios of each task as it completes."""
    jobs = [(sd, t, out, mcap, encoding) for t in todo]
    for _, marker in run_jobs(run_task, jobs, workers, client, preload=PRELOAD):
        yield len(marker["scenarios"])


def read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(
            f"{path}: {what} is unreadable ({exc}); the directory is damaged: choose a new "
            "--out, or delete it to start over"
        ) from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: {what} is not a JSON object; choose a new --out")
    return data


def task_done(out: Path, marker: Path, required: tuple[str, ...] = ()) -> bool:
    """Whether the task of ``marker`` (``out/tasks/ID.json``) is done: it reads, names its
    task ID, holds the ``required`` keys, and every file it lists is there with its
    checksum. A task whose marker or files are damaged or gone is run again (it writes the
    same bytes); its marker is removed first."""
    return marker_holds(out, marker, {"task": marker.stem}, required)


def _finish(spec: GridSpec, out: Path, every: list[Task]) -> dict[str, Any]:
    import pyarrow.parquet as pq

    from mfdiag import _arrow

    markers = [read_json(out / "tasks" / f"{t.id}.json", "a task marker") for t in every]
    scenarios = sorted((s for m in markers for s in m["scenarios"]), key=lambda s: s["id"])
    files = sorted((f for m in markers for f in m["files"]), key=lambda f: f["path"])
    manifest = {
        "mfdiag_version": __version__,
        "spec_hash": spec.digest,
        "spec": spec.as_dict(),
        "scenarios": len(scenarios),
        "rows": sum(s["rows"] for s in scenarios),
        "diverged": sum(s["status"] == "diverged" for s in scenarios),
        "files": files,
        "per_scenario": [
            {k: s.get(k) for k in ("id", "status", "rows", "file")} for s in scenarios
        ],
    }
    table = _arrow.table_of_rows(
        [
            {k: (str(v) if k == "fault_agent" else v) for k, v in s.items() if k != "file"}
            for s in scenarios
        ]
    )
    with atomic(out / "scenarios.parquet") as tmp:
        pq.write_table(table, tmp, write_page_checksum=True)
    _write_json(out / "manifest.json", manifest)
    return manifest


def _write_json(path: Path, data: dict[str, Any]) -> None:
    write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def info(out: Path) -> dict[str, Any]:
    """A summary of a finished dataset, from its manifest."""
    manifest = read_manifest(out)
    by_status: dict[str, int] = {}
    for s in manifest["per_scenario"]:
        by_status[s["status"]] = by_status.get(s["status"], 0) + 1
    return {
        "name": manifest["spec"]["name"],
        "spec_hash": manifest["spec_hash"],
        "mfdiag_version": manifest["mfdiag_version"],
        "scenarios": manifest["scenarios"],
        "status": by_status,
        "rows": manifest["rows"],
        "files": len(manifest["files"]),
        "bytes": sum((out / f["path"]).stat().st_size for f in manifest["files"]),
        "partition_by": manifest["spec"]["partition_by"],
        "axes": {k: v for k, v in manifest["spec"]["axes"].items() if len(v) > 1},
    }


def validate(out: Path) -> list[str]:
    """Problems of a dataset against its manifest (empty: it is whole)."""
    import pyarrow.parquet as pq

    manifest = read_manifest(out)
    problems = []
    listed = {f["path"] for f in manifest["files"]}
    for f in manifest["files"]:
        p = out / f["path"]
        if not p.exists():
            problems.append(f"{p}: missing")
            continue
        if sha256_of(p) != f["sha256"]:
            problems.append(f"{p}: checksum differs from the manifest")
        elif pq.ParquetFile(p).metadata.num_rows != f["rows"]:
            problems.append(
                f"{p}: {pq.ParquetFile(p).metadata.num_rows} rows, manifest says {f['rows']}"
            )
    for p in sorted((out / "data").rglob("*.parquet")) if (out / "data").exists() else []:
        if str(p.relative_to(out)) not in listed:
            problems.append(f"{p}: not in the manifest")
    total = sum(f["rows"] for f in manifest["files"])
    if total != manifest["rows"]:
        problems.append(f"{out}: files hold {total} rows, manifest says {manifest['rows']}")
    if pq.ParquetFile(out / "scenarios.parquet").metadata.num_rows != manifest["scenarios"]:
        problems.append(f"{out / 'scenarios.parquet'}: scenario count differs from the manifest")
    try:
        spec_hash = read_json(out / "spec.json", "the run's spec").get("spec_hash")
    except ConfigError as exc:
        problems.append(str(exc))
    else:
        if spec_hash != manifest["spec_hash"]:
            problems.append(f"{out / 'spec.json'}: spec hash differs from the manifest")
    return problems


#: what a manifest must hold, and of which type
_MANIFEST = {"mfdiag_version": str, "spec_hash": str, "spec": dict, "scenarios": int,
             "rows": int, "files": list, "per_scenario": list}  # fmt: skip


def read_manifest(out: Path) -> dict[str, Any]:
    if not (out / "manifest.json").exists():
        raise ConfigError(f"{out}: no manifest.json; the run is unfinished (rerun it to resume)")
    manifest = read_json(out / "manifest.json", "the manifest")
    for key, kind in _MANIFEST.items():
        if not isinstance(manifest.get(key), kind):
            raise ConfigError(
                f"{out / 'manifest.json'}: {key!r} is missing or not a {kind.__name__}; "
                "the dataset is damaged (rerun datasets generate to rebuild it)"
            )
    return manifest
