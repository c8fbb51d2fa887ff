"""MF-DSMC at its default reach (D14) on every preset graph: bounded or not, and tracking.

Run: python benchmarks/bench_closed_loop.py [--sizes 10,100,1000]. For ring, line, star and
random (p = min(0.2, 8/N)), agent 0 pinned, no fault, no noise, 400 steps, initial outputs
0.1·((i mod 7) - 3): the reach used, whether the loop stayed bounded, and the tracking RMSE
over the last 100 steps (of O against the reference) overall and by hop distance to the
nearest pinned agent; then a ring and a line of the largest size with ``pin_every`` = 10.
Also the same graphs at q = 1 (the reach before D14). Prints a table; asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from scipy.sparse.csgraph import dijkstra

from mfdiag.datasets.scenario import Scenario, simulate
from mfdiag.pipeline.dsmc import MFDSMCParams, effective_reach

BANDS = ((0, 0), (1, 1), (2, 4), (5, 9), (10, 49), (50, 10**9))


def run(table: dict[str, object], reach: float = 0.0) -> tuple[str, float, str, list[str]]:
    sc = Scenario.from_dict(table)
    sc = dataclasses.replace(sc, mf_dsmc=MFDSMCParams(reach=reach))
    q = effective_reach(sc.mf_dsmc, sc.topology)
    try:
        r = simulate(sc)
    except ValueError as exc:
        return f"{q:.3f}", float("nan"), "diverged " + str(exc).split("diverged ")[1][:12], []
    err = r.o[-100:] - r.reference[-100:, None]
    per_agent = np.sqrt(np.mean(err**2, axis=0))
    pinned = np.flatnonzero(sc.topology.pinning > 0)
    # hops along the information flow: agent i hears j, so paths run j -> i
    hops = dijkstra(sc.topology.adjacency.T, indices=pinned, unweighted=True, min_only=True)
    bands = []
    for lo, hi in BANDS:
        sel = (hops >= lo) & (hops <= hi)
        bands.append(f"{per_agent[sel].mean():.3f}" if sel.any() else "")
    return f"{q:.3f}", float(np.sqrt(np.mean(err**2))), "bounded", bands


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10,100,1000")
    args = ap.parse_args()
    sizes = [int(v) for v in args.sizes.split(",")]
    head = " | ".join(
        (f"hops {lo}" + (f"-{hi}" if hi != lo else "")) if hi < 10**9 else f"hops ≥ {lo}"
        for lo, hi in BANDS
    )
    print(f"| graph | N | default reach | at q = 1 | at the default | RMSE | {head} | time |")
    print("|---|---|---|---|---|---|" + "---|" * len(BANDS) + "---|")
    cases = [(name, n, {}) for name in ("ring", "line", "star", "random") for n in sizes]
    cases += [(name, max(sizes), {"pin_every": 10}) for name in ("ring", "line")]
    for name, n, extra in cases:
        topo = {"preset": name, "n": n, "p": min(0.2, 8 / n), **extra}
        table = {"o0": [0.1 * ((i % 7) - 3) for i in range(n)], "fault": {"onset": False},
                 "topology": topo}  # fmt: skip
        t0 = time.perf_counter()
        q, total, status, bands = run(table)
        dt = time.perf_counter() - t0
        _, _, at_one, _ = run(table, 1.0)
        label = name + (f", pin_every {extra['pin_every']}" if extra else "")
        cells = " | ".join(bands) if bands else " | ".join("" for _ in BANDS)
        print(f"| {label} | {n} | {q} | {at_one} | {status} | {total:.3f} | {cells} | "
              f"{dt:.1f} s |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
