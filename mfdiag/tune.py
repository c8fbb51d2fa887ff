"""``mfdiag tune``: tune one stage's parameters on a scenario, by CMA-ES (default) or DDPG.

Objectives are the paper's (Section 5): the reward is -Σ|error| over a run, so the tuner
minimises Σ_k Σ_i |error_i(k)| with

- the tracking error O_d - O for a controller (MF-DSMC, MFAC);
- the output-estimation error y - Ô, i.e. the residual (42), for the observer (MF-DSMO);
- the fault-estimation error F̂ - F for an estimator (MF-DFOSME, [28], the Kalman filter).

Parameters stay inside the bounds of :data:`mfdiag.knobs.KNOBS` (all λ > 0, 0 < α ≤ 1). A
closed loop that diverges, or a point the stage refuses (λ4 ≥ 2 λ5), scores :data:`PENALTY`.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mfdiag._io import write_text
from mfdiag._proc import die_with_parent
from mfdiag.datasets.scenario import BatchLoop, Scenario, SimResult, simulate
from mfdiag.knobs import (
    ALIASES,
    KNOBS,
    ROLE,
    TARGETS,
    Knob,
    monitor_roles,
    values_of,
    with_values,
)
from mfdiag.params import Params
from mfdiag.pipeline.monitor import Monitor, run_monitor

__all__ = ["PENALTY", "TuneResult", "objective", "total_objective", "tune"]

PENALTY = 1e9


def objective(target: str, scenario: Scenario, params: Params, data: SimResult | None) -> float:
    """Σ_k Σ_i |error| of ``target`` with ``params`` (module docstring); lower is better.

    ``data`` is the closed-loop run the monitor stages are scored on.
    """
    role = ROLE[target]
    if role == "controller":
        loop = BatchLoop([params.apply(scenario)], target)
        err = 0.0
        for s in loop:
            err += float(np.abs(s.reference - s.o).sum())
        k_div = int(loop.diverged_at[0])
        if k_div >= 0 or not math.isfinite(err):
            # graded: a loop that diverges later is better, so the search has a slope
            return PENALTY * (2.0 - max(k_div, 0) / scenario.n_steps)
        return err
    assert data is not None
    mp = monitor_roles(params.monitor, target)
    if role == "detector":
        return float(
            np.abs(run_monitor(Monitor(mp, scenario.topology), data.u, data.y).residual).sum()
        )
    est = run_monitor(Monitor(mp, scenario.topology), data.u, data.y).fault_estimate
    err = float(np.abs(est - data.fault).sum())
    return err if math.isfinite(err) else PENALTY


@dataclass(frozen=True)
class TuneResult:
    target: str
    method: str
    knobs: list[Knob]
    best_values: list[float]
    best_objective: float
    start_objective: float
    history: list[float]
    """The objective of each evaluation, in order."""
    evaluations: int
    seconds: float
    params: Params
    found_objective: float
    """The objective of the method's own final point (``best_objective`` falls back to the
    start if that is better)."""

    def summary(self) -> dict[str, Any]:
        return {
            "target": self.target,
            "method": self.method,
            "best": dict(zip([k.name for k in self.knobs], self.best_values, strict=True)),
            "best_objective": self.best_objective,
            "found_objective": self.found_objective,
            "start_objective": self.start_objective,
            "evaluations": self.evaluations,
            "seconds": round(self.seconds, 2),
            "bounds": {k.name: [k.low, k.high] for k in self.knobs},
        }


_CONTEXT: dict[str, Any] = {}


#: (scenario, run) pairs tuned on: the run is None for a controller (it makes its own)
Runs = Sequence[tuple[Scenario, SimResult | None]]


def _init(target: str, runs: Runs, base: Params, worker: bool = False) -> None:
    if worker:  # a pool worker dies with the tuner, even by kill -9
        die_with_parent()
    _CONTEXT.update(target=target, runs=runs, base=base)


def total_objective(target: str, runs: Runs, params: Params) -> float:
    """The objective summed over the runs (each at most :data:`PENALTY`-graded)."""
    return sum(objective(target, sc, params, data) for sc, data in runs)


def _evaluate(x: Sequence[float]) -> float:
    with np.errstate(all="ignore"):  # a diverging candidate overflows: it scores PENALTY
        return _evaluate_point(x)


def _evaluate_point(x: Sequence[float]) -> float:
    c = _CONTEXT
    knobs = KNOBS[c["target"]]
    try:
        params = with_values(c["base"], knobs, [k.value(v) for k, v in zip(knobs, x, strict=True)])
    except ValueError:  # a point the stage refuses (e.g. λ4 >= 2 λ5)
        return PENALTY
    return total_objective(c["target"], c["runs"], params)


def tune(
    target: str,
    scenario: Scenario,
    *,
    base: Params | None = None,
    budget: int = 200,
    seed: int = 0,
    workers: int = 1,
    start: Sequence[float] | None = None,
    method: str = "cmaes",
    data: SimResult | None = None,
    train: Runs | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> TuneResult:
    """Tune ``target`` on ``scenario`` with ``budget`` objective evaluations.

    ``start`` (parameter values) defaults to ``base``'s; ``data`` (monitor targets) to the
    MF-DSMC run of ``scenario`` under ``base``. ``train``: tune on these (scenario, run)
    pairs instead, the objective summed over them (a run of None for a monitor target is
    the MF-DSMC run of its scenario under ``base``); ``scenario`` is then not used.
    ``progress(evaluations done - 1, budget, best so far)`` is called after each CMA-ES
    generation.
    """
    target = ALIASES.get(target, target)
    if target not in KNOBS:
        raise ValueError(f"unknown target {target!r}; use one of {(*ALIASES, *TARGETS)}")
    if budget < 1:
        raise ValueError(f"budget must be >= 1 evaluation, got {budget}")
    base = base or Params()
    knobs = KNOBS[target]
    monitor_target = ROLE[target] != "controller"
    if train is not None and method != "cmaes":
        raise ValueError("tuning on a training set needs --method cmaes")
    runs = list(train) if train is not None else [(scenario, data)]
    runs = [
        (sc, simulate(base.apply(sc), "mf-dsmc") if d is None and monitor_target else d)
        for sc, d in runs
    ]
    data = runs[0][1]
    x0 = [k.coordinate(v) for k, v in zip(knobs, start or values_of(base, knobs), strict=True)]
    _init(target, runs, base)
    t0 = time.perf_counter()
    start_obj = _evaluate(x0)
    if method == "cmaes":
        history, best_x = _cmaes(x0, budget, seed, workers, (target, runs, base), progress)
    elif method == "ddpg":
        from mfdiag.rl import ddpg_tune

        history, best_x = ddpg_tune(target, scenario, base, data, budget, seed)
    else:
        raise ValueError(f"unknown method {method!r}; use cmaes or ddpg")
    found = _evaluate(best_x)
    best_obj = found
    if start_obj <= best_obj:  # never return worse than the start
        best_x, best_obj = list(x0), start_obj
    values = [float(k.value(v)) for k, v in zip(knobs, best_x, strict=True)]
    dt = time.perf_counter() - t0
    tuned = with_values(base, knobs, values)
    return TuneResult(
        target, method, knobs, values, best_obj, start_obj, history, len(history), dt, tuned, found
    )


def _cmaes(
    x0: list[float],
    budget: int,
    seed: int,
    workers: int,
    context: tuple[str, Runs, Params],
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[list[float], list[float]]:
    """CMA-ES (Hansen's ``cma``) in the unit cube; candidates evaluated over ``workers``."""
    import cma

    history: list[float] = []
    best_x, best_f = list(x0), math.inf
    pool = (
        ProcessPoolExecutor(workers, initializer=functools.partial(_init, *context, True))
        if workers > 1
        else None
    )
    restart = 0
    try:
        while len(history) < budget:
            # restart from the best point when a run stops early (flat or converged)
            es = cma.CMAEvolutionStrategy(
                np.clip(best_x, 0.0, 1.0), 0.25,
                {"bounds": [0.0, 1.0], "seed": seed + 1 + restart, "verbose": -9},
            )  # fmt: skip
            while not es.stop() and len(history) < budget:
                xs = es.ask()
                fs = list(pool.map(_evaluate, xs)) if pool else [_evaluate(x) for x in xs]
                es.tell(xs, fs)
                for x, f in zip(xs, fs, strict=True):
                    if len(history) < budget:
                        history.append(f)
                        if f < best_f:
                            best_x, best_f = list(x), f
                if progress is not None:
                    progress(len(history) - 1, budget, f"best Σ|error| {best_f:.6g}")
            restart += 1
    finally:
        if pool:
            pool.shutdown()
    return history, best_x


def write_outputs(result: TuneResult, out: Path, extra: dict[str, Any] | None = None) -> list[Path]:
    """params.toml, tuning.json (with ``extra``: train and test objectives) and
    convergence.png in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mfdiag.params import write_params

    out.mkdir(parents=True, exist_ok=True)
    s = {**result.summary(), **(extra or {})}
    write_params(result.params, out / "params.toml",
                 f"mfdiag tune --target {result.target} --method {result.method}: "
                 f"objective {result.start_objective:.6g} -> {result.best_objective:.6g} "
                 f"in {result.evaluations} evaluations")  # fmt: skip
    write_text(out / "tuning.json", json.dumps({**s, "history": result.history}, indent=2) + "\n")
    best = np.minimum.accumulate(np.minimum(result.history, PENALTY))
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.semilogy(np.arange(1, len(best) + 1), best, label="best so far")
    ax.axhline(result.start_objective, color="grey", ls="--", label="start")
    ax.set_xlabel("objective evaluations (closed-loop runs)")
    ax.set_ylabel("Σ|error|")
    ax.set_title(f"mfdiag tune: {result.target}, {result.method}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "convergence.png", dpi=110)
    plt.close(fig)
    return [out / "params.toml", out / "tuning.json", out / "convergence.png"]
