"""Monitor throughput in agent-steps per second, beside filterpy's KalmanFilter step.

Run: python benchmarks/bench_monitor.py [--steps S]. Prints figures; asserts nothing.
The full monitor is PPD (3) + MF-DSMO (29)-(42) + FDT (7) + MF-DFOSME (47)-(61), L = 100.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from filterpy.kalman import KalmanFilter

from mfdiag.pipeline.monitor import Monitor, MonitorParams
from mfdiag.pipeline.topology import Topology


def monitor_rate(n_agents: int, n_steps: int) -> float:
    topo = Topology.paper() if n_agents == 3 else Topology.ring(n_agents)
    rng = np.random.default_rng(0)
    u = np.cumsum(0.01 * rng.standard_normal((n_steps, n_agents)), axis=0)
    y = 0.5 + 0.01 * rng.standard_normal((n_steps, n_agents))
    mon = Monitor(MonitorParams(), topo)
    t0 = time.perf_counter()
    for k in range(n_steps):
        mon.step(k, u[k], y[k])
    return n_agents * n_steps / (time.perf_counter() - t0)


def filterpy_rate(n_steps: int) -> float:
    """One scalar-output, two-state filterpy KalmanFilter predict()+update() per agent-step."""
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, 1.0], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q *= 1e-4
    kf.R *= 1e-2
    zs = np.random.default_rng(0).standard_normal(n_steps)
    t0 = time.perf_counter()
    for z in zs:
        kf.predict()
        kf.update(z)
    return n_steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=20_000, help="steps at N = 3")
    args = ap.parse_args()
    kf = filterpy_rate(args.steps)
    print(f"filterpy KalmanFilter predict+update: {kf:>14,.0f} agent-steps/s")
    for n in (3, 100, 1_000, 10_000):
        steps = max(200, args.steps * 3 // n) if n > 3 else args.steps
        rate = monitor_rate(n, steps)
        print(
            f"monitor N={n:>6,} ({steps:>6,} steps): {rate:>14,.0f} agent-steps/s"
            f"   ({rate / kf:6.2f}x filterpy per agent-step)"
        )


if __name__ == "__main__":
    main()
