"""CMA-ES versus DDPG at an equal budget of closed-loop evaluations, out of sample, over
tuner seeds.

Run: python benchmarks/compare_tuners.py [--budget 100] [--seeds 3]. Needs the rl extra.
For each target and tuner seed, both tuners get the same budget (CMA-ES evaluations, or
DDPG episodes; one episode is one closed-loop run) on a training run: the Section 6 system
with sensor noise σ = 0.01 and seed 2000 (``mfdiag.fair``'s first training run). Each
tuner's final constant parameter set is then scored (Σ|error|) on that training run (in
sample) and on the noise-free Section 6 run it never saw (out of sample). Prints the mean
and [min, max] over tuner seeds and the mean wall time; asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from mfdiag.datasets.scenario import Scenario, SimResult, simulate
from mfdiag.fair import TRAIN_NOISE, TRAIN_SEEDS
from mfdiag.knobs import ROLE
from mfdiag.params import Params
from mfdiag.tune import objective, tune


def score(target: str, params: Params, sc: Scenario, data: SimResult) -> float:
    """Σ|error| of ``target`` with ``params`` on ``sc`` (a monitor stage on ``data``)."""
    return objective(target, sc, params, data if ROLE[target] != "controller" else None)


def spread(v: list[float]) -> str:
    return f"{np.mean(v):.2f} [{min(v):.2f}, {max(v):.2f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=int, default=100)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    test = Scenario.paper()
    train = dataclasses.replace(test, noise_std=TRAIN_NOISE, seed=TRAIN_SEEDS[0])
    data = {"train": simulate(train), "test": simulate(test)}  # the monitor stages' runs
    print(f"tuned on σ = {TRAIN_NOISE} seed {TRAIN_SEEDS[0]}, scored on the Section 6 run; "
          f"budget {args.budget}; tuner seeds 0-{args.seeds - 1}; mean [min, max]")  # fmt: skip
    print("| target | tuner | start: train / test | tuned, in sample (train) | "
          "tuned, out of sample (test) | time |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for target in ("mf-dsmc", "mfac", "mf-dsmo", "mf-dfosme", "ref28"):
        monitor = ROLE[target] != "controller"
        runs = {"train": (train, data["train"]), "test": (test, data["test"])}
        start = " / ".join(f"{score(target, Params(), *runs[w]):.2f}" for w in ("train", "test"))
        for method in ("cmaes", "ddpg"):
            results = [
                tune(target, train, budget=args.budget, seed=s, method=method,
                     data=data["train"] if monitor else None)
                for s in range(args.seeds)
            ]  # fmt: skip
            inside = [score(target, r.params, *runs["train"]) for r in results]
            outside = [score(target, r.params, *runs["test"]) for r in results]
            secs = float(np.mean([r.seconds for r in results]))
            print(f"| {target} | {method} | {start} | {spread(inside)} | {spread(outside)} | "
                  f"{secs:.1f} s |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
