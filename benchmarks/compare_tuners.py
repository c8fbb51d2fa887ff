"""CMA-ES versus DDPG at an equal budget of closed-loop evaluations, from one run.

Run: python benchmarks/compare_tuners.py [--budget 100] [--seed 0]. Needs the rl extra.
For each target, the same budget: CMA-ES evaluations, or DDPG episodes (one episode is one
closed-loop run). Prints the objective (Σ|error|) of each tuner's final constant parameter
set and its wall time; asserts nothing.
"""

from __future__ import annotations

import argparse

from mfdiag.datasets.scenario import Scenario
from mfdiag.tune import tune


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sc = Scenario.paper()
    print(f"| target | start | CMA-ES ({args.budget} evaluations) | time | "
          f"DDPG ({args.budget} episodes) | time |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for target in ("mf-dsmc", "mfac", "mf-dsmo", "mf-dfosme", "ref28"):
        c = tune(target, sc, budget=args.budget, seed=args.seed, method="cmaes")
        d = tune(target, sc, budget=args.budget, seed=args.seed, method="ddpg")
        print(f"| {target} | {c.start_objective:.4f} | {c.found_objective:.4f} | "
              f"{c.seconds:.1f} s | {d.found_objective:.4f} | {d.seconds:.1f} s |")  # fmt: skip


if __name__ == "__main__":
    main()
