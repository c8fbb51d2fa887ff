"""A large fleet on a lossy link: many robots, each on its own topic, some messages lost, one
robot offline for a while (docs/files.md, lost messages and silent agents).

Each robot i is a first-order plant, y(k+1) = 0.8 y(k) + 0.3 u(k) + noise (σ = 0.01),
under u(k) = 0.5 (r(k) - y(k)) + 0.5 u(k-1) with a sine reference; its JSON message
(``/robotI/state``: ``cmd``, ``meas``) is logged with up to 1 ms of clock jitter at 100 Hz,
and a fraction ``--lose`` of the messages is left out at random; robot 3's messages of
steps 500-699 are left out too (offline). The log is replayed (``mfdiag replay
--tolerance 0.003``, LFD calibrated online) and the figures of its metrics.json printed:
steps diagnosed, gaps, messages filled and dropped, the silent agent-samples, LFD's alarm
samples (every one false: no robot is faulty), and the replay's wall time. Against another
version of mfdiag, run it with that version first on PYTHONPATH, from outside this checkout.

Run: python benchmarks/lossy_fleet.py [--agents 200] [--steps 1000] [--lose 0.01]
[--out DIR]. Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OFFLINE = (3, 500, 700)  # robot, first step, end step


def write_log(out: Path, n: int, steps: int, lose: float, seed: int = 0) -> None:
    """``out/log.mcap`` and ``out/mapping.toml`` of the fleet."""
    from mcap.writer import Writer

    rng = np.random.default_rng(seed)
    robot, first, end = OFFLINE
    with open(out / "log.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("RobotState", "jsonschema", b"{}")
        ch = [w.register_channel(f"/robot{i}/state", "json", schema) for i in range(n)]
        x, u = np.zeros(n), np.zeros(n)
        for k in range(steps):
            y = x + 0.01 * rng.standard_normal(n)
            u = 0.5 * (np.sin(2 * np.pi * k / 200) - y) + 0.5 * u
            keep = rng.random(n) >= lose
            if first <= k < end:
                keep[robot] = False
            for i in np.flatnonzero(keep).tolist():
                t = k * 10_000_000 + int(rng.integers(0, 1_000_000))
                w.add_message(ch[i], t, json.dumps({"cmd": u[i], "meas": y[i]}).encode(), t)
            x = 0.8 * x + 0.3 * u
        w.finish()
    topics = [f'"/robot{i}/state' for i in range(n)]
    (out / "mapping.toml").write_text(f"""agents = {n}
[mcap]
u = [{", ".join(t + ':cmd"' for t in topics)}]
y = [{", ".join(t + ':meas"' for t in topics)}]
tolerance = 0.003
""")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=200)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--lose", type=float, default=0.01)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    d = args.out or Path(tempfile.mkdtemp(prefix="mfdiag-lossy-"))
    d.mkdir(parents=True, exist_ok=True)
    write_log(d, args.agents, args.steps, args.lose)
    t = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-m", "mfdiag", "replay", str(d / "log.mcap"), "--mapping",
         str(d / "mapping.toml"), "--out", str(d / "r"), "--quiet", "--json"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    wall = time.perf_counter() - t
    if res.returncode:
        print(res.stderr.strip())
    m = json.loads(res.stdout)
    robot, first, end = OFFLINE
    print(f"{args.agents} robots, {args.steps} steps, {args.lose:.0%} of messages lost, robot "
          f"{robot} offline over steps {first}-{end - 1}; replay exit {res.returncode}, "
          f"{wall:.1f} s")  # fmt: skip
    for key in ("steps", "gaps", "silent_samples", "filled_messages", "unaligned_messages"):
        print(f"  {key}: {m.get(key, '(not in this version)')}")
    # every robot is healthy: each alarm is a false one (LFD calibrated online, docs/methods.md)
    alarms = m["methods"]["lfd"]["alarm_samples"]
    print(
        f"  LFD alarm samples (all false: no robot is faulty): {alarms}, "
        f"{alarms / (args.agents * m['steps']):.2%} of all agent-samples (the warm-up and "
        "silent ones included)"
    )
    print(f"(logs in {d})")


if __name__ == "__main__":
    main()
