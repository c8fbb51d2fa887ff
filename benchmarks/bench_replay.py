"""End-to-end replay throughput and peak memory, beside the mcap reader alone (the I/O floor).

Run: python benchmarks/bench_replay.py [--cache DIR] [--quick]. Prints figures; asserts
nothing. Logs are simulated once into DIR (default .bench-cache/) and reused.

For each log the same file is measured, each measurement in a fresh Python process so that
peak RSS is its own:

- floor: ``mcap.reader.make_reader(f).iter_messages()`` over every message, doing nothing
  with them, in log-time order (the reader's default) and in file order;
- replay: ``mfdiag replay LOG`` as a library call, read + decode + monitor + write all
  outputs (estimates.parquet, alarms.parquet, diagnosis.mcap, metrics.json). Peak RSS is
  given for the replay process (VmHWM) and for its forked output-writer process
  (ru_maxrss, which counts the pages it shares with the replay process).

Each run is simulated once and written twice: with JSON messages (``mfdiag simulate``'s
default) and with ROS 2 CDR ones (``--encoding cdr``), the same data. The CDR log is
replayed with ``--encoding cdr`` (diagnosis.mcap's diagnosis topic as CDR too) and its ratio
is to its own file's floor.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CASES = {
    # name: (agents, steps)
    "N=3, 100k steps": (3, 100_000),
    "N=3, 1M steps": (3, 1_000_000),
    "N=1000, 10k steps": (1000, 10_000),
}
QUICK = {"N=3, 100k steps": (3, 100_000), "N=1000, 2k steps": (1000, 2_000)}


def make_log(cache: Path, n: int, steps: int) -> Path:
    from mfdiag.datasets.faults import Fault
    from mfdiag.datasets.scenario import Scenario, closed_loop
    from mfdiag.logs import LogWriter
    from mfdiag.pipeline.dsmc import MFDSMCParams
    from mfdiag.pipeline.topology import Topology

    out = cache / f"n{n}-k{steps}"
    if (out / "cdr" / "log.mcap").exists():
        return out / "log.mcap"
    if n == 3:
        sc = dataclasses.replace(Scenario.paper(), n_steps=steps)
    else:  # a ring; a reaching rate below 1 as examples/ring10.toml explains (0.7 diverges here)
        o0 = tuple(0.1 * ((i % 7) - 3) for i in range(n))
        sc = dataclasses.replace(
            Scenario.paper(),
            name=f"ring{n}",
            topology=Topology.ring(n),
            plant=dataclasses.replace(Scenario.paper().plant, vartheta=(1.0,) * n, beta=(2.0,) * n),
            o0=o0,
            n_steps=steps,
            fault=Fault(agents=(n // 2,)),
            mf_dsmc=MFDSMCParams(reach=0.5),
        )
    print(f"simulating {sc.name}: {n} agents, {steps} steps ...", file=sys.stderr)
    w = LogWriter(out, sc.log_meta("mf-dsmc"))
    w_cdr = LogWriter(out / "cdr", sc.log_meta("mf-dsmc"), encoding="cdr", parquet=False)
    for s in closed_loop(sc):
        w.write(s)
        w_cdr.write(s)
    w.close()
    w_cdr.close()
    return out / "log.mcap"


#: peak resident memory of this process (VmHWM: unlike ru_maxrss it restarts at exec)
PEAK = """
def peak_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
"""

FLOOR = (
    PEAK
    + """
import json, resource, sys, time
from mcap.reader import make_reader
ordered = sys.argv[2] == "ordered"
t = time.perf_counter(); n = 0
with open(sys.argv[1], "rb") as f:
    for _ in make_reader(f).iter_messages(log_time_order=ordered):
        n += 1
dt = time.perf_counter() - t
print(json.dumps({"seconds": dt, "messages": n, "rss_mb": peak_mb()}))
"""
)

REPLAY = (
    PEAK
    + """
import json, resource, sys, time
from pathlib import Path
from mfdiag.replay.engine import ReplayOptions, replay
from mfdiag.logs import open_log
t = time.perf_counter()
res = replay(open_log(Path(sys.argv[1])), Path(sys.argv[2]), ReplayOptions(encoding=sys.argv[3]))
dt = time.perf_counter() - t
assert res.error is None
# the forked writer's peak counts the pages it shares with this process at fork time
child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
print(json.dumps({"seconds": dt, "steps": res.steps, "rss_mb": peak_mb(), "writer_rss_mb": child}))
"""
)


def run(code: str, *args: str) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", code, *args], check=True, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path(".bench-cache"))
    ap.add_argument("--quick", action="store_true", help="small logs only")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_datasets import bytecode

    bytecode()  # as a user's pip install: no process compiles mfdiag's modules from source
    args.cache.mkdir(exist_ok=True)
    cases = QUICK if args.quick else CASES
    logs = {name: make_log(args.cache, n, k) for name, (n, k) in cases.items()}
    rows = []
    for name, log in logs.items():
        n, k = cases[name]
        for enc, path in (("json", log), ("cdr", log.parent / "cdr" / "log.mcap")):
            ordered = run(FLOOR, str(path), "ordered")
            unordered = run(FLOOR, str(path), "file")
            with tempfile.TemporaryDirectory() as tmp:
                rep = run(REPLAY, str(path), tmp, enc)
            floor = min(ordered["seconds"], unordered["seconds"])
            rows.append(
                (
                    name,
                    enc,
                    f"{path.stat().st_size / 1e6:.0f} MB",
                    f"{ordered['seconds']:.2f} s / {unordered['seconds']:.2f} s",
                    f"{rep['seconds']:.2f} s",
                    f"{rep['seconds'] / floor:.2f}x",
                    f"{n * k / rep['seconds'] / 1e6:.2f} M",
                    f"{rep['rss_mb']:.0f} MB + {rep['writer_rss_mb']:.0f} MB",
                    f"{ordered['rss_mb']:.0f} MB",
                )
            )
        with tempfile.TemporaryDirectory() as tmp:
            rep = run(REPLAY, str(log.with_suffix(".parquet")), tmp, "json")
        rows.append((name, "Parquet", f"{log.with_suffix('.parquet').stat().st_size / 1e6:.0f} MB",
                     "", f"{rep['seconds']:.2f} s", "", f"{n * k / rep['seconds'] / 1e6:.2f} M",
                     f"{rep['rss_mb']:.0f} MB + {rep['writer_rss_mb']:.0f} MB", ""))  # fmt: skip
    head = (
        "log", "messages (and diagnosis.mcap)", "size",
        "floor: mcap reader (log-time / file order)",
        "replay", "replay / fastest floor", "agent-samples/s",
        "peak RSS replay + writer", "peak RSS floor",
    )  # fmt: skip
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
