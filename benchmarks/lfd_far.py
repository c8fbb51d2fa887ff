"""Measured false-alarm rate of LFD against the requested one, on healthy runs it was not
calibrated on: a 10-agent ring (the standard suite's) at sensor noise σ, calibrated on one
fault-free run with ``--far``, then scored on ``--runs`` other seeds (k >= 101). One run of
400 steps resolves a rate of 0.001 only through the tail fit, so the measured rate depends
on which run was the calibration: the table gives it for each of ``--cal`` calibration
seeds (500, 501, …) and their median.

    python benchmarks/lfd_far.py [--far 0.001] [--runs 10] [--cal 5] [--system ring10]

``--system paper`` or ``random20``: another system of the suite (a check on a system the tail fit's
shape was not chosen on: docs/methods.md).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from mfdiag.datasets.scenario import simulate
from mfdiag.pipeline.lfd import LFD, LFDParams, calibrate
from mfdiag.score import load_suite


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--far", type=float, default=0.001)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--cal", type=int, default=5)
    ap.add_argument("--system", choices=("ring10", "paper", "random20"), default="ring10")
    args = ap.parse_args()
    ring = next(s for s in load_suite()[2] if s.base == args.system).scenario
    cal_seeds = range(500, 500 + args.cal)
    print(f"requested false-alarm rate {args.far:g}; {args.system}; {args.runs} scored runs")
    print("| σ | measured false-alarm rate per calibration seed | median | within 2× |")
    print("|---|---|---|---|")
    for sigma in (0.005, 0.02, 0.05):
        base = dataclasses.replace(ring, fault=None, noise_std=sigma)
        scored = [simulate(dataclasses.replace(base, seed=seed)) for seed in range(args.runs)]
        rates = []
        for cal_seed in cal_seeds:
            cal_run = simulate(dataclasses.replace(base, seed=cal_seed))
            cal = calibrate([(cal_run.u, cal_run.y)], LFDParams(far=args.far))
            alarms = samples = 0
            for r in scored:
                det = LFD(cal, r.u.shape[1])
                a = np.array([det.step(r.u[k], r.y[k]).alarm for k in range(len(r.u))])[101:]
                alarms += int(a.sum())
                samples += a.size
            rates.append(alarms / samples)
        within = sum(args.far / 2 <= v <= 2 * args.far for v in rates)
        cells = " ".join(f"{v:.5f}" for v in rates)
        print(f"| {sigma:g} | {cells} | {np.median(rates):.5f} | {within}/{len(rates)} |")


if __name__ == "__main__":
    main()
