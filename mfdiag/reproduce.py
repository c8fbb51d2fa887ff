"""``mfdiag reproduce``: the Section 6 experiment, Table I and Figures 2–6.

Definitions (docs/metrics.md): tracking RMSE is taken over every step k = 0 … K-1 and
every agent of O_d(k) - O_i(k), O the true plant output; estimation RMSE over every step
and agent of F̂_i(k) - F_i(k), with F̂ = 0 wherever the estimator gives zero.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from mfdiag import __version__
from mfdiag._io import write_text
from mfdiag.datasets.scenario import Scenario, SimResult, simulate
from mfdiag.pipeline.monitor import Monitor, MonitorParams, MonitorTrace, run_monitor
from mfdiag.replay.metrics import first_alarm_steps, rmse

__all__ = ["PAPER_TABLE1", "reproduce", "write_figures"]

#: Table I of the paper
PAPER_TABLE1 = {
    "tracking_rmse": {"mf_dsmc": 0.1272, "mfac": 0.1517},
    "estimation_rmse": {"mf_dfosme": 0.0039, "ref28": 0.0053},
}
#: the paper's healthy window for "no false alarm", and the detection deadline
HEALTHY_WINDOW = (10, 150)
DETECTION_DEADLINE = 5


@dataclasses.dataclass(frozen=True)
class Reproduction:
    scenario: Scenario
    runs: dict[str, SimResult]
    traces: dict[str, MonitorTrace]
    table: dict[str, Any]


def reproduce(
    scenario: Scenario | None = None, monitor: MonitorParams | None = None
) -> Reproduction:
    """Run both controllers, then both estimators on the MF-DSMC run's data."""
    sc = scenario or Scenario.paper()
    mp = monitor or MonitorParams()
    runs = {c: simulate(sc, c) for c in ("mf-dsmc", "mfac")}
    data = runs["mf-dsmc"]
    traces = {
        est: run_monitor(
            Monitor(dataclasses.replace(mp, estimator=est), sc.topology), data.u, data.y
        )
        for est in ("mf-dfosme", "ref28")
    }
    alarm = traces["mf-dfosme"].alarm
    onset = sc.fault.onset if sc.fault is not None else None
    lo, hi = HEALTHY_WINDOW
    first = first_alarm_steps(alarm, onset) if onset is not None else []
    detection: dict[str, Any] = {
        "onset": onset,
        "first_alarm_step": first,
        "delay_steps": [None if f is None else f - onset for f in first] if onset else [],
        "alarms_in_healthy_window": [int(v) for v in alarm[lo : hi + 1].sum(axis=0)],
        "healthy_window": [lo, hi],
        "alarms_before_onset": [int(v) for v in alarm[: onset or len(alarm)].sum(axis=0)],
        "alarm_rate_after_onset": (
            [round(float(v), 4) for v in alarm[onset:].mean(axis=0)] if onset else []
        ),
    }
    detection["all_detected_within_deadline"] = bool(
        onset is not None
        and all(d is not None and d <= DETECTION_DEADLINE for d in detection["delay_steps"])
    )
    ref = data.reference[:, None]
    table = {
        "mfdiag_version": __version__,
        "scenario": sc.name,
        "fault_entry": sc.fault.entry if sc.fault is not None else None,
        "n_steps": sc.n_steps,
        "tracking_rmse": {
            "mf_dsmc": rmse(runs["mf-dsmc"].o, ref),
            "mfac": rmse(runs["mfac"].o, ref),
        },
        "estimation_rmse": {
            "mf_dfosme": rmse(traces["mf-dfosme"].fault_estimate, data.fault),
            "ref28": rmse(traces["ref28"].fault_estimate, data.fault),
            "zero_estimate": rmse(np.zeros_like(data.fault), data.fault),
        },
        "detection": detection,
        "paper": PAPER_TABLE1,
    }
    return Reproduction(sc, runs, traces, table)


def format_table(table: dict[str, Any]) -> str:
    """Table I beside the paper's values, and the detection figures, as text."""
    tr, er, det = table["tracking_rmse"], table["estimation_rmse"], table["detection"]
    paper = table["paper"]
    rows = [
        f"Table I (RMSE), scenario {table['scenario']!r}, {table['fault_entry']} fault",
        f"{'method':<22}{'mfdiag':>10}{'paper':>10}",
        f"{'MF-DSMC':<22}{tr['mf_dsmc']:>10.4f}{paper['tracking_rmse']['mf_dsmc']:>10.4f}",
        f"{'MFAC (66)':<22}{tr['mfac']:>10.4f}{paper['tracking_rmse']['mfac']:>10.4f}",
        f"{'MF-DFOSME':<22}{er['mf_dfosme']:>10.4f}{paper['estimation_rmse']['mf_dfosme']:>10.4f}",
        f"{'method [28] (69)':<22}{er['ref28']:>10.4f}{paper['estimation_rmse']['ref28']:>10.4f}",
        f"{'zero estimate':<22}{er['zero_estimate']:>10.4f}{'-':>10}",
        "",
        f"MF-DSMO detection (onset k={det['onset']}):",
        f"  first alarm step per agent: {det['first_alarm_step']}",
        f"  delay (steps):              {det['delay_steps']}",
        f"  alarms in k={det['healthy_window']}: {det['alarms_in_healthy_window']}",
        f"  alarms before onset:        {det['alarms_before_onset']}",
        f"  alarm rate after onset:     {det['alarm_rate_after_onset']}",
        f"  every agent within {DETECTION_DEADLINE} steps: {det['all_detected_within_deadline']}",
    ]
    return "\n".join(rows)


FORMATS = ("png", "svg", "pdf")


def write_figures(rep: Reproduction, out: Path, fmt: str = "png") -> list[Path]:
    """Figures 2–6 in ``out`` as ``fmt`` (png at 150 dpi, svg or pdf): legends, axis labels
    with units (outputs, inputs and faults are in the plant's output units, time in steps
    k of the sampling period) and the scenario in every title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    out.mkdir(parents=True, exist_ok=True)
    sc = rep.scenario
    k = np.arange(sc.n_steps)
    n = sc.topology.n_agents
    names = {"mf-dsmc": "MF-DSMC", "mfac": "MFAC (66)"}
    agents = [f"agent {i + 1}" for i in range(n)]
    where = f"scenario '{sc.name}', {sc.fault.entry if sc.fault else 'no'} fault"
    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = out / f"{name}.{fmt}"
        fig.tight_layout()
        fig.savefig(path, dpi=150, format=fmt)
        plt.close(fig)
        paths.append(path)

    for fname, title, ylabel, series in (
        ("fig2_outputs", "Fig. 2: outputs O and reference O_d", "output O", lambda r: r.o),
        ("fig3_tracking_errors", "Fig. 3: tracking errors", "O_d − O",
         lambda r: r.reference[:, None] - r.o),
        ("fig4_control", "Fig. 4: control inputs", "input u", lambda r: r.u),
    ):  # fmt: skip
        fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
        for ax, (key, run) in zip(axes, rep.runs.items(), strict=True):
            ax.plot(k, series(run), lw=1, label=agents)
            if fname == "fig2_outputs":
                ax.plot(k, run.reference, "k--", lw=1.2, label="reference O_d")
            ax.set_title(names[key])
            ax.set_xlabel("step k")
            ax.legend(fontsize=8)
        axes[0].set_ylabel(ylabel)
        fig.suptitle(f"{title} ({where})")
        save(fig, fname)

    tr = rep.traces["mf-dfosme"]
    fig, axes = plt.subplots(n, 1, figsize=(9, 7), sharex=True)
    for i, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(k, np.abs(tr.residual[:, i]), lw=1, label="|r| (42)")
        ax.plot(k, tr.threshold, "r--", lw=1, label="threshold δ (7)")
        ax.set_ylim(0, 0.3)
        ax.set_ylabel(f"agent {i + 1}")
        ax.legend(fontsize=8, loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("step k")
    fig.suptitle(f"Fig. 5: MF-DSMO residual against its threshold ({where})")
    save(fig, "fig5_residuals")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    truth = rep.runs["mf-dsmc"].fault
    for ax, (key, label) in zip(
        axes, (("mf-dfosme", "MF-DFOSME"), ("ref28", "method [28]")), strict=True
    ):
        ax.plot(k, rep.traces[key].fault_estimate, lw=1, label=[f"F̂, {a}" for a in agents])
        ax.plot(k, truth[:, 0], "k--", lw=1.2, label="true fault F")
        ax.set_title(label)
        ax.set_xlabel("step k")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("sensor fault (output units)")
    fig.suptitle(f"Fig. 6: fault estimates ({where})")
    save(fig, "fig6_fault_estimates")
    return paths


def write_table(table: dict[str, Any], out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "table1.json"
    write_text(path, json.dumps(table, indent=2) + "\n")
    return path


def reproduce_tuned(
    method: str = "cmaes", budget: int = 200, seed: int = 0, workers: int = 1
) -> tuple[dict[str, Any], Any, dict[str, Any]]:
    """Equal tuning: every method, baselines included, tuned by ``method`` with ``budget``
    evaluations; Table I with the paper's and the tuned parameters.

    Out of sample: the tuning runs are the Section 6 system with sensor noise σ =
    :data:`mfdiag.fair.TRAIN_NOISE` and seeds :data:`mfdiag.fair.TRAIN_SEEDS` (CMA-ES: the
    objective summed over them; DDPG, which tunes on one run: the first), never the scored
    noise-free Section 6 run. The controllers (MF-DSMC with its PPD, MFAC's ξ with its PPD)
    are tuned on tracking; the estimators (MF-DFOSME, [28], the Kalman filter's Q and R) on
    the training runs of the tuned MF-DSMC, and scored on its Section 6 run. Returns
    (comparison, tuned Params, per-target tuning summaries).
    """
    from mfdiag.fair import TRAIN_NOISE, TRAIN_SEEDS
    from mfdiag.params import Params
    from mfdiag.tune import tune

    sc = Scenario.paper()
    train = [dataclasses.replace(sc, noise_std=TRAIN_NOISE, seed=s) for s in TRAIN_SEEDS]
    runs: dict[str, Any] = {}
    params = Params()

    def tune_on(target: str, m: str, data: list[SimResult | None]) -> Any:
        if m == "cmaes":
            return tune(target, sc, base=params, budget=budget, seed=seed, workers=workers,
                        train=list(zip(train, data, strict=True)))  # fmt: skip
        return tune(target, train[0], base=params, budget=budget, seed=seed, method=m,
                    data=data[0])  # fmt: skip

    for target in ("mf-dsmc", "mfac"):
        runs[target] = tune_on(target, method, [None] * len(train))
        params = dataclasses.replace(
            params,
            **{target.replace("-", "_"): getattr(runs[target].params, target.replace("-", "_"))},
        )
    train_data: list[SimResult | None] = [simulate(params.apply(t), "mf-dsmc") for t in train]
    data = simulate(params.apply(sc), "mf-dsmc")
    for target in ("mf-dfosme", "ref28", "kf"):
        m = "cmaes" if target == "kf" else method  # DDPG cannot tune once-per-run Q, R
        runs[target] = tune_on(target, m, train_data)
        params = dataclasses.replace(params, monitor=runs[target].params.monitor)
    paper, tuned = reproduce().table, reproduce(params.apply(sc), params.monitor).table
    kf = {
        label: rmse(run_monitor(Monitor(dataclasses.replace(mp, detector="kf", estimator="kf"),
                                        sc.topology), d.u, d.y).fault_estimate, d.fault)
        for label, mp, d in (("paper", MonitorParams(), simulate(sc, "mf-dsmc")),
                             ("tuned", params.monitor, data))
    }  # fmt: skip

    def both(table: str, key: str) -> dict[str, Any]:
        return {"paper_params": paper[table][key], "tuned": tuned[table][key]}

    comparison = {
        "method": method,
        "budget": budget,
        "seed": seed,
        "train": {
            "noise_std": TRAIN_NOISE,
            "seeds": list(TRAIN_SEEDS) if method == "cmaes" else [TRAIN_SEEDS[0]],
        },
        "test": "the noise-free Section 6 run (scenario 'paper'), not tuned on",
        "tracking_rmse": {k: both("tracking_rmse", k) for k in ("mf_dsmc", "mfac")},
        "estimation_rmse": {
            **{k: both("estimation_rmse", k) for k in ("mf_dfosme", "ref28")},
            "kf": {"paper_params": kf["paper"], "tuned": kf["tuned"]},
        },
        "first_alarm_step": both("detection", "first_alarm_step"),
        "paper_table1": PAPER_TABLE1,
    }
    return comparison, params, {t: r.summary() for t, r in runs.items()}
