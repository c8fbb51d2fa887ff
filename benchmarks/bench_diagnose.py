"""Dataset diagnosis against single-log replay: agent-steps per second of whole commands.

`mfdiag datasets diagnose` of a --scenarios grid (3 agents, 400 steps; bench_datasets.py's
grid) serially and on all cores, against `mfdiag replay` of one 100,000-step log of the
paper's system; then the same dataset on a two-worker Dask LocalCluster, checked
byte-identical to the serial output. Pairs of the default detector and estimator (lfd).

That grid sweeps faults over 10 seeds, so its scenarios share 11 healthy warm-ups, and
LFD calibrates each distinct one once (docs/methods.md). The same number of scenarios
with a seed each (one fault, every warm-up its own) is diagnosed too, on all cores: the
general case, with nothing shared.

The machine's speed drifts between runs, so each diagnosis runs in pairs with the replay,
one after the other, ``--repeat`` times (output directories removed before each run):
the ratio of throughputs is taken pair by pair and its median and range printed, with the
median wall times.

mfdiag's modules are compiled to bytecode first (``bench_datasets.bytecode``), as a user's
``pip install`` does.

Run: python benchmarks/bench_diagnose.py [--scenarios 1080] [--replay-steps 100000]
[--repeat 5]. Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_datasets import bytecode, grid_text, same_tree

MFDIAG = [sys.executable, "-m", "mfdiag"]
#: the general case: as many scenarios, one fault, each with its own seed (so its own
#: warm-up); tasks of 64, about as many as the grid's data files
OWN_SEEDS = """
name = "own-seeds"
n_steps = 400
seeds = {seeds}
partition_by = ["fault_kind"]
batch_size = 64
[axes]
fault_kind = ["bias"]
onset = [201]
fault_agent = [1]
noise_std = [0.01]
"""


def wall(out: Path, *args: str) -> float:
    """The wall time of one ``mfdiag ARGS --out OUT``, OUT removed before."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    subprocess.run([*MFDIAG, *args, "--out", str(out)], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)  # fmt: skip
    return time.perf_counter() - t0


def paired(d: Path, repeat: int, replay: list[str], diagnose: list[str],
           work: tuple[int, int]) -> str:  # fmt: skip
    """``repeat`` pairs of the replay and a diagnosis, ``work`` their agent-steps: the
    diagnosis' throughput over the replay's, pair by pair (median and range), and the
    median wall times."""
    walls = [(wall(d / "r", *replay), wall(d / "diag", *diagnose)) for _ in range(repeat)]
    ratios = sorted(work[1] / b / (work[0] / a) for a, b in walls)
    a, b = (statistics.median(w[i] for w in walls) for i in (0, 1))
    mid = statistics.median(ratios)
    return (f"{b:.1f} s against the replay's {a:.1f} s (medians); {mid:.2f}× replay's "
            f"throughput [{ratios[0]:.2f}–{ratios[-1]:.2f}] over {repeat} pairs")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=1080)
    ap.add_argument("--replay-steps", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    bytecode()
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        import json

        def dataset(name: str, spec: str) -> tuple[int, int]:
            """Generate it; its agent-steps and scenarios."""
            (d / f"{name}.toml").write_text(spec)
            subprocess.run([*MFDIAG, "datasets", "generate", str(d / f"{name}.toml"), "--out",
                            str(d / name), "--quiet"], check=True)  # fmt: skip
            m = json.loads((d / name / "manifest.json").read_text())
            return int(m["rows"]), int(m["scenarios"])

        agent_steps, scenarios = dataset("ds", grid_text(args.scenarios))
        subprocess.run([*MFDIAG, "simulate", "--out", str(d / "log"), "--steps",
                        str(args.replay_steps), "--quiet"], check=True)  # fmt: skip
        replay = ["replay", str(d / "log" / "log.mcap"), "--quiet"]
        work = args.replay_steps * 3
        print(f"mfdiag datasets diagnose of {scenarios:,} scenarios ({agent_steps:,} "
              f"agent-steps) against mfdiag replay of 1 log of {args.replay_steps:,} steps × 3 "
              "agents:")  # fmt: skip
        for workers in sorted({1, cores}):
            diag = ["datasets", "diagnose", str(d / "ds"), "--workers", str(workers), "--quiet"]
            pairs = paired(d, args.repeat, replay, diag, (work, agent_steps))
            print(f"  {workers} worker(s): {pairs}")
        own, _ = dataset("own", OWN_SEEDS.format(seeds=scenarios))
        diag = ["datasets", "diagnose", str(d / "own"), "--workers", str(cores), "--quiet"]
        print(
            f"  a seed per scenario (no warm-up shared), {cores} worker(s): "
            f"{paired(d, args.repeat, replay, diag, (work, own))}"
        )
        shutil.rmtree(d / "diag")
        wall(d / "diag1", "datasets", "diagnose", str(d / "ds"), "--workers", "1", "--quiet")
        try:
            import distributed
        except ImportError:
            print("  Dask: not installed (pip install 'mfdiag[dask]')")
            return
        from mfdiag.batch_diagnose import diagnose_dataset

        with distributed.LocalCluster(n_workers=2, threads_per_worker=1,
                                      dashboard_address=None) as cluster:  # fmt: skip
            with distributed.Client(cluster) as client:
                t0 = time.perf_counter()
                diagnose_dataset(d / "ds", d / "dask", client=client)
                t = time.perf_counter() - t0
        same = same_tree(d / "diag1", d / "dask")
        print(
            f"  Dask LocalCluster, 2 workers (in-process timing): {t:.1f} s, "
            f"{agent_steps / t / 1e6:.3f} M agent-steps/s; byte-identical to serial: {same}"
        )


if __name__ == "__main__":
    main()
