"""LFD against the Kalman filter over several noise seeds, with intervals: the standard
suite's noisy scenarios (σ > 0; without noise every seed gives the same run) scored with
seeds 1 … ``--seeds``, the methods calibrated as in ``mfdiag score`` (fault-free runs of
seeds 1000-1003, never scored).

Per fault kind: each method's mean over scenarios × seeds, and a 95 % interval from a
bootstrap over seeds (2,000 resamples of the seed set, the scenarios fixed: the spread a
different noise draw would give), for each metric and for the paired difference LFD − KF.
The scorecard's own intervals (``mfdiag score``) resample the scenarios too; this one asks
only whether another noise draw could reverse the difference.

    python benchmarks/score_seeds.py [--seeds 5] [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from mfdiag.score import load_suite, score

METRICS = ("false_alarm_rate", "missed_detection_rate")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    _, start, suite = load_suite(seeds=args.seeds)  # the suite's own seeds, 1 … --seeds
    noisy = [s for s in suite if s.noise_std > 0]
    seeds = sorted({s.seed for s in noisy})
    out = args.out or Path(tempfile.mkdtemp(prefix="score-seeds-"))
    rows = score(noisy, out, start)["scenarios"]
    kinds = sorted({r["fault"] for r in rows})
    rng = np.random.default_rng(0)
    boot = rng.integers(0, len(seeds), size=(2000, len(seeds)))
    print(f"{len(noisy)} noisy scenarios × seeds {seeds[0]}-{seeds[-1]}; 95 % bootstrap over seeds")
    for metric in METRICS:
        print(f"\n{metric}\n")
        print("| kind | LFD | KF | LFD − KF |")
        print("|---|---|---|---|")
        for kind in [*kinds, "all"]:
            cells = {}
            for m in ("lfd", "kf"):
                # (seed, scenario) table of this kind's values
                per_seed = np.array([
                    [r[metric] for r in rows
                     if r["method"] == m and r["seed"] == sd and kind in (r["fault"], "all")]
                    for sd in seeds
                ], dtype=float)  # fmt: skip
                cells[m] = per_seed
            diff = cells["lfd"] - cells["kf"]
            text = []
            for v in (cells["lfd"], cells["kf"], diff):
                means = np.nanmean(v[boot].reshape(len(boot), -1), axis=1)
                lo, hi = np.percentile(means, [2.5, 97.5])
                text.append(f"{np.nanmean(v):.4f} [{lo:.4f}, {hi:.4f}]")
            print(f"| {kind} | " + " | ".join(text) + " |")


if __name__ == "__main__":
    main()
