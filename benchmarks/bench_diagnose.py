"""Dataset diagnosis against single-log replay: agent-steps per second of whole commands.

`mfdiag datasets diagnose` of a --scenarios grid (3 agents, 400 steps; bench_datasets.py's
grid) serially and on all cores, against `mfdiag replay` of one 100,000-step log of the
paper's system; then the same dataset on a two-worker Dask LocalCluster, checked
byte-identical to the serial output. Pairs of the default detector and estimator (lfd).

Run: python benchmarks/bench_diagnose.py [--scenarios 1080] [--replay-steps 100000]
[--repeat 3]. Each whole command runs ``--repeat`` times (its output directory removed
before each run) and the median wall time is printed, with the spread. Prints figures;
asserts nothing.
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
from bench_datasets import grid_text, same_tree

MFDIAG = [sys.executable, "-m", "mfdiag"]


def timed(out: Path, repeat: int, *args: str) -> tuple[float, str]:
    """The median wall time of ``repeat`` runs of ``mfdiag ARGS --out OUT`` (OUT removed
    before each), and the runs' range as text."""
    times = []
    for _ in range(repeat):
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        subprocess.run([*MFDIAG, *args, "--out", str(out)], check=True, stdout=subprocess.DEVNULL)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), f"{min(times):.1f}-{max(times):.1f} s over {repeat} runs"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=1080)
    ap.add_argument("--replay-steps", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "grid.toml").write_text(grid_text(args.scenarios))
        subprocess.run([*MFDIAG, "datasets", "generate", str(d / "grid.toml"), "--out",
                        str(d / "ds"), "--quiet"], check=True)  # fmt: skip
        import json

        manifest = json.loads((d / "ds" / "manifest.json").read_text())
        agent_steps = manifest["rows"]
        subprocess.run([*MFDIAG, "simulate", "--out", str(d / "log"), "--steps",
                        str(args.replay_steps), "--quiet"], check=True)  # fmt: skip
        t_replay, spread = timed(d / "r", args.repeat, "replay", str(d / "log" / "log.mcap"),
                                 "--quiet")  # fmt: skip
        replay_rate = args.replay_steps * 3 / t_replay
        print(f"mfdiag replay, 1 log of {args.replay_steps:,} steps × 3 agents: {t_replay:.1f} s "
              f"({spread}), {replay_rate / 1e6:.3f} M agent-steps/s")  # fmt: skip
        print(f"mfdiag datasets diagnose, {manifest['scenarios']:,} scenarios, "
              f"{agent_steps:,} agent-steps:")  # fmt: skip
        for workers in sorted({1, cores}):
            t, spread = timed(d / f"diag{workers}", args.repeat, "datasets", "diagnose",
                              str(d / "ds"), "--workers", str(workers), "--quiet")  # fmt: skip
            rate = agent_steps / t
            print(f"  {workers} worker(s): {t:.1f} s ({spread}), {rate / 1e6:.3f} M "
                  f"agent-steps/s, {rate / replay_rate:.2f}× replay's")  # fmt: skip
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
