"""``mfdiag reproduce --fair``: Table I three ways, and ablations (docs/paper.md).

1. **paper_parameters**: every method at its printed (or default) parameters on the
   Section 6 run, the fair variants included.
2. **equal_tuning**: the paper's methods and baselines as printed, each tuned by CMA-ES
   with the same budget and tuner seeds, the Kalman filter's q_f/q among its knobs.
3. **equal_information**: the baselines given what the proposed methods get (MFAC with the
   reference preview and normalisation, ``mfac-fair``; [28] on each agent's own error,
   ``ref28-local``), tuned the same way.

Tuning is out of sample: every method is tuned on training runs of the Section 6 system
that are not the scored run (sensor noise σ = :data:`TRAIN_NOISE`, seeds
:data:`TRAIN_SEEDS`) and scored on the noise-free Section 6 run. Estimators are tuned and
scored on runs of MF-DSMC at its paper parameters, so the controller's tuning does not move
their data. With several tuner seeds the figures are the mean and the [min, max] over them.

``ablations``: at the paper's parameters on the Section 6 run, MF-DFOSME without its
fractional term (λ8 = 0), without its switching term (λ9 = 0), without both, and with the
law derived from its reaching law (``reach`` = 1, (61-q)); MF-DSMC without its switching
term (λ3 = 0).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from mfdiag import __version__
from mfdiag.datasets.scenario import Scenario, SimResult, simulate
from mfdiag.params import Params
from mfdiag.pipeline.monitor import Monitor, MonitorParams, run_monitor
from mfdiag.replay.metrics import rmse

__all__ = [
    "CONTROLLERS",
    "ESTIMATORS",
    "TRAIN_NOISE",
    "TRAIN_SEEDS",
    "format_fair",
    "reproduce_fair",
]

#: the training runs: the Section 6 system with sensor noise, other seeds than any scored
TRAIN_NOISE = 0.01
TRAIN_SEEDS = (2000, 2001)
#: (row, target) per table: the printed methods, then the equal-information variants
CONTROLLERS = {"equal_tuning": ("mf-dsmc", "mfac"), "equal_information": ("mfac-fair",)}
ESTIMATORS = {"equal_tuning": ("mf-dfosme", "ref28", "kf"), "equal_information": ("ref28-local",)}


def _tracking(sc: Scenario, params: Params, controller: str) -> float:
    run = simulate(params.apply(sc), controller)
    return rmse(run.o, run.reference[:, None])


def _estimation(sc: Scenario, mp: MonitorParams, estimator: str, data: SimResult) -> float:
    from mfdiag.knobs import monitor_roles

    trace = run_monitor(Monitor(monitor_roles(mp, estimator), sc.topology), data.u, data.y)
    return rmse(trace.fault_estimate, data.fault)


def _spread(values: list[float]) -> dict[str, Any]:
    return {
        "mean": round(float(np.mean(values)), 6),
        "range": [round(min(values), 6), round(max(values), 6)],
        "per_seed": [round(v, 6) for v in values],
    }


def reproduce_fair(
    budget: int = 100, seeds: Sequence[int] = (0, 1, 2), workers: int = 1
) -> dict[str, Any]:
    """The three-way Table I and the ablations as a dict (module docstring)."""
    from mfdiag.tune import tune

    test = Scenario.paper()
    train = [dataclasses.replace(test, noise_std=TRAIN_NOISE, seed=s) for s in TRAIN_SEEDS]
    paper = Params()
    data = simulate(test, "mf-dsmc")  # the scored run of the estimators
    train_runs: list[tuple[Scenario, SimResult | None]] = [
        (sc, simulate(sc, "mf-dsmc")) for sc in train
    ]
    controllers = [t for ts in CONTROLLERS.values() for t in ts]
    estimators = [t for ts in ESTIMATORS.values() for t in ts]
    out: dict[str, Any] = {
        "mfdiag_version": __version__,
        "test": "the noise-free Section 6 run (scenario 'paper')",
        "train": {"noise_std": TRAIN_NOISE, "seeds": list(TRAIN_SEEDS)},
        "tuner": {"method": "cmaes", "budget": budget, "seeds": list(seeds)},
        "paper_parameters": {
            "tracking_rmse": {c: round(_tracking(test, paper, c), 6) for c in controllers},
            "estimation_rmse": {
                e: round(_estimation(test, paper.monitor, e, data), 6) for e in estimators
            },
        },
    }
    tuned: dict[str, dict[str, list[float]]] = {"tracking_rmse": {}, "estimation_rmse": {}}
    params_of: dict[str, list[dict[str, float]]] = {}
    for target in controllers + estimators:
        is_ctl = target in controllers
        runs = [(sc, None) for sc in train] if is_ctl else train_runs
        results = [
            tune(target, test, budget=budget, seed=s, workers=workers, train=runs) for s in seeds
        ]
        params_of[target] = [r.summary()["best"] for r in results]
        if is_ctl:
            tuned["tracking_rmse"][target] = [_tracking(test, r.params, target) for r in results]
        else:
            tuned["estimation_rmse"][target] = [
                _estimation(test, r.params.monitor, target, data) for r in results
            ]
    for table in ("equal_tuning", "equal_information"):
        out[table] = {
            "tracking_rmse": {t: _spread(tuned["tracking_rmse"][t]) for t in CONTROLLERS[table]},
            "estimation_rmse": {t: _spread(tuned["estimation_rmse"][t]) for t in ESTIMATORS[table]},
            "tuned_parameters": {
                t: params_of[t] for t in (*CONTROLLERS[table], *ESTIMATORS[table])
            },
        }
    out["ablations"] = _ablations(test, data)
    out["claims"] = _claims(out)
    return out


def _ablations(test: Scenario, data: SimResult) -> dict[str, Any]:
    from mfdiag.pipeline.dfosme import MFDFOSMEParams
    from mfdiag.pipeline.dsmc import MFDSMCParams

    variants: dict[str, dict[str, Any]] = {
        "full": {},
        "no_fractional": {"lam8": 0.0},
        "no_switching": {"lam9": 0.0},
        "no_fractional_no_switching": {"lam8": 0.0, "lam9": 0.0},
        "reaching_law_q1": {"reach": 1.0},
    }
    est = {}
    for name, change in variants.items():
        mp = MonitorParams(mf_dfosme=dataclasses.replace(MFDFOSMEParams(), **change))
        est[name] = round(_estimation(test, mp, "mf-dfosme", data), 6)
    ctl = {
        name: round(_tracking(test, Params(mf_dsmc=MFDSMCParams(lam3=lam3)), "mf-dsmc"), 6)
        for name, lam3 in (("full", MFDSMCParams().lam3), ("no_switching", 0.0))
    }
    return {"mf_dfosme_estimation_rmse": est, "mf_dsmc_tracking_rmse": ctl}


def _verdict(ours: dict[str, Any] | float, theirs: dict[str, Any] | float) -> str:
    """ "yes" if every tuner seed's RMSE of the proposed method is below every one of the
    baseline's, "no" if above, else "overlap" (a single figure is its own range)."""

    def span(c: dict[str, Any] | float) -> tuple[float, float]:
        return (c, c) if isinstance(c, float) else (c["range"][0], c["range"][1])

    (lo, hi), (blo, bhi) = span(ours), span(theirs)
    return "yes" if hi < blo else "no" if lo > bhi else "overlap"


def _claims(t: dict[str, Any]) -> dict[str, Any]:
    """The paper's two orderings under each reading: does the proposed method win?"""
    p = t["paper_parameters"]
    eq, info = t["equal_tuning"], t["equal_information"]
    tr, er = "tracking_rmse", "estimation_rmse"
    return {
        "mf_dsmc_beats_mfac": {
            "paper_parameters": _verdict(p[tr]["mf-dsmc"], p[tr]["mfac"]),
            "equal_tuning": _verdict(eq[tr]["mf-dsmc"], eq[tr]["mfac"]),
            "equal_information": _verdict(eq[tr]["mf-dsmc"], info[tr]["mfac-fair"]),
        },
        "mf_dfosme_beats_ref28": {
            "paper_parameters": _verdict(p[er]["mf-dfosme"], p[er]["ref28"]),
            "equal_tuning": _verdict(eq[er]["mf-dfosme"], eq[er]["ref28"]),
            "equal_information": _verdict(eq[er]["mf-dfosme"], info[er]["ref28-local"]),
        },
        "note": "yes/no: the proposed method's RMSE is below/above the baseline's for every "
        "tuner seed; overlap: the ranges over tuner seeds overlap",
    }


def format_fair(t: dict[str, Any]) -> str:
    """The three-way Table I, the ablations and the claims as text."""
    p, eq, info = t["paper_parameters"], t["equal_tuning"], t["equal_information"]
    tuner = t["tuner"]
    rows = [
        f"Table I three ways (RMSE on the Section 6 run; tuned by CMA-ES, budget "
        f"{tuner['budget']}, on σ = {t['train']['noise_std']} runs of seeds "
        f"{t['train']['seeds']}; mean [min, max] over tuner seeds {tuner['seeds']})",
        f"{'method':<14}{'paper params':>14}{'equal tuning':>33}{'equal information':>33}",
    ]

    def cell(table: dict[str, Any], kind: str, name: str) -> str:
        if name not in table[kind]:
            return "-"
        c = table[kind][name]
        return f"{c['mean']:.5f} [{c['range'][0]:.5f}, {c['range'][1]:.5f}]"

    for kind, names in (
        ("tracking_rmse", ("mf-dsmc", "mfac", "mfac-fair")),
        ("estimation_rmse", ("mf-dfosme", "ref28", "ref28-local", "kf")),
    ):
        for name in names:
            rows.append(
                f"{name:<14}{p[kind][name]:>14.5f}{cell(eq, kind, name):>33}"
                f"{cell(info, kind, name):>33}"
            )
    a = t["ablations"]
    rows.append("")
    rows.append("ablations at the paper's parameters (RMSE on the Section 6 run):")
    for name, v in a["mf_dfosme_estimation_rmse"].items():
        rows.append(f"  MF-DFOSME {name:<28}{v:.5f}")
    for name, v in a["mf_dsmc_tracking_rmse"].items():
        rows.append(f"  MF-DSMC   {name:<28}{v:.5f}")
    rows.append("")
    for claim, by in t["claims"].items():
        if isinstance(by, dict):
            rows.append(f"{claim}: " + ", ".join(f"{k} {v}" for k, v in by.items()))
    return "\n".join(rows)
