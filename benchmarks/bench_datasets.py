"""Batch dataset generation: agent-steps per second with and without the batch axis, and a
1,000-scenario grid serially, on a process pool and on a two-worker Dask LocalCluster.

Run: python benchmarks/bench_datasets.py [--scenarios 1000] [--loop-sample 40]. Prints
figures; asserts nothing. The grid: 3 agents, 400 steps, the paper's graph, every fault
kind but the actuator loss, 3 onsets, 3 faulty agents, 2 noise levels, seeds to reach the
requested count. Also kills a serial run part-way and resumes it, and checks that every
backend wrote the same bytes.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def grid_text(n_scenarios: int) -> str:
    combos = 6 * 3 * 3 * 2
    seeds = max(1, -(-n_scenarios // combos))
    return f"""
name = "bench"
n_steps = 400
seeds = {seeds}
partition_by = ["fault_kind"]
batch_size = 512
[axes]
fault_kind = ["paper", "bias", "drift", "intermittent", "noise_burst", "stuck"]
onset = [151, 201, 251]
fault_agent = [0, 1, 2]
noise_std = [0.0, 0.01]
"""


def bytecode() -> None:
    """Compile mfdiag's modules to bytecode, as ``pip install .`` and any first import do,
    so that timed processes run as a user's do. An editable install on a machine that
    sets PYTHONDONTWRITEBYTECODE (as this project's development machines do) keeps none,
    and every process then compiles each module it imports from source (about 0.1 s a
    command)."""
    import compileall

    import mfdiag

    compileall.compile_dir(Path(mfdiag.__file__).parent, quiet=1)


def same_tree(a: Path, b: Path) -> bool:
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    return fa == fb and all(filecmp.cmp(a / f, b / f, shallow=False) for f in fa)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=1000)
    ap.add_argument("--loop-sample", type=int, default=40, help="scenarios run one at a time")
    args = ap.parse_args()

    from distributed import Client, LocalCluster

    from mfdiag.datasets.generate import generate, load_spec, scenario_of, tasks
    from mfdiag.datasets.scenario import BatchLoop, closed_loop

    tmp = Path(tempfile.mkdtemp(prefix="mfdiag-bench-"))
    spec_path = tmp / "grid.toml"
    spec_path.write_text(grid_text(args.scenarios))
    spec = load_spec(spec_path)
    params = spec.scenarios()
    steps = spec.n_steps * 3
    print(f"grid: {len(params)} scenarios × {spec.n_steps} steps × 3 agents, "
          f"{len(tasks(spec))} tasks of <= {spec.batch_size}")  # fmt: skip

    # the simulation alone: one scenario at a time vs the batch axis, in this process
    sample = [scenario_of(spec, p) for p in params[: args.loop_sample]]
    t = time.perf_counter()
    for sc in sample:
        for _ in closed_loop(sc):
            pass
    one = len(sample) * steps / (time.perf_counter() - t)
    print(f"simulation, one scenario at a time: {one:14,.0f} agent-steps/s")
    big_path = tmp / "big.toml"  # the same axes with more seeds: 2,160 distinct scenarios
    big_path.write_text(grid_text(2048))
    big = load_spec(big_path)
    for b in (1024, 2048):
        scs = [scenario_of(big, p) for p in big.scenarios()[:b]]
        t = time.perf_counter()
        for _ in BatchLoop(scs):
            pass
        batch = len(scs) * steps / (time.perf_counter() - t)
        print(f"simulation, batch axis (B = {b}): {batch:12,.0f} agent-steps/s "
              f"({batch / one:.1f}x)")  # fmt: skip

    # the whole job: simulate + write the partitioned dataset and manifest
    results = {}
    for label, kwargs in (("serial", {"workers": 1}), ("process pool, 2 workers", {"workers": 2})):
        t = time.perf_counter()
        generate(spec, tmp / label.split(",")[0].replace(" ", "-"), **kwargs)
        results[label] = time.perf_counter() - t
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            t = time.perf_counter()
            generate(spec, tmp / "dask", client=client)
            results["Dask LocalCluster, 2 workers"] = time.perf_counter() - t
    for label, dt in results.items():
        print(f"generate, {label:<30} {dt:7.2f} s  {len(params) / dt:8.1f} scenarios/s  "
              f"{len(params) * steps / dt:14,.0f} agent-steps/s")  # fmt: skip
    ident = [same_tree(tmp / "serial", tmp / d) for d in ("process-pool", "dask")]
    print(f"byte-identical to serial: process pool {ident[0]}, Dask {ident[1]}")

    # kill a serial run part-way, resume it with the same command
    out = tmp / "killed"
    cmd = [sys.executable, "-c", "from mfdiag.cli import main; main()", "datasets", "generate",
           str(spec_path), "--out", str(out), "--workers", "1"]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
    n_tasks = len(tasks(spec))
    while proc.poll() is None and len(list((out / "tasks").glob("*.json"))) < max(1, n_tasks // 2):
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list((out / "tasks").glob("*.json")))
    subprocess.run(cmd, stderr=subprocess.DEVNULL, check=True)
    import pandas as pd

    rows = len(pd.read_parquet(out / "data")), len(pd.read_parquet(tmp / "serial" / "data"))
    print(f"killed after {done}/{n_tasks} tasks, resumed: {rows[0]:,} rows vs {rows[1]:,} "
          f"uninterrupted; byte-identical {same_tree(tmp / 'serial', out)}")  # fmt: skip
    print(f"(outputs in {tmp})")


if __name__ == "__main__":
    main()
