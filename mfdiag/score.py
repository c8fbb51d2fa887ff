"""``mfdiag score``: every detector and estimator on the same logs, one scorecard.

A suite (``mfdiag/datasets/suites/standard.toml``; format in docs/score.md) expands into
scenarios = base × fault × noise σ. Each scenario is simulated once into a log; the log is
replayed by every method with one parameter set for the whole suite (the defaults of
``MonitorParams``); the replays' metrics are averaged per fault kind and overall.

LFD, which needs a calibration, is calibrated once per system (base and σ) on
``calibration_runs`` fault-free runs of it, with seeds ``calibration_seed`` + j that are
never a scored seed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from mfdiag import __version__
from mfdiag._config import ConfigError, check_keys, from_dict, load_toml
from mfdiag._io import atomic, write_text
from mfdiag.datasets.faults import Fault
from mfdiag.datasets.scenario import Scenario, closed_loop, simulate
from mfdiag.pipeline.monitor import DetectorName, EstimatorName, MonitorParams
from mfdiag.pipeline.registry import names, rank

__all__ = ["METHODS", "SuiteScenario", "format_markdown", "load_suite", "score", "write_chart"]


def _runs() -> tuple[tuple[DetectorName, EstimatorName], ...]:
    """Every registered estimator with the detector of its own engine where it has one,
    else with the paper's MF-DSMO; then any detector not in a pair yet, with the paper's
    estimator: so every detector and estimator of the registry is scored."""
    paper = MonitorParams()
    runs = [(e if e in names("detector") else paper.detector, e) for e in names("estimator")]
    runs += [(d, paper.estimator) for d in names("detector") if d not in {r[0] for r in runs}]
    return tuple(runs)


#: (detector, estimator) pairs replayed on every log
RUNS = _runs()
#: every scored method, in the registry's listing order
METHODS = tuple(sorted({name for pair in RUNS for name in pair}, key=rank))
#: the pair ``mfdiag replay`` runs by default, and the scorecard's recommendation
RECOMMENDED = {"detector": "lfd", "estimator": "lfd"}
DETECTION = ("detection_delay_steps", "false_alarm_rate", "missed_detection_rate", "isolation")
ESTIMATION = ("estimation_rmse", "relative_rmse")
METRICS = DETECTION + ESTIMATION
#: method: the metrics it is scored on (a detector's, an estimator's, or both)
APPLIES = {
    name: (DETECTION if name in names("detector") else ())
    + (ESTIMATION if name in names("estimator") else ())
    for name in METHODS
}


@dataclass(frozen=True)
class SuiteScenario:
    name: str
    fault: str
    base: str
    noise_std: float
    scenario: Scenario
    calibration_seeds: tuple[int, ...] = ()
    """Seeds of the fault-free runs LFD is calibrated on (never the scored seed)."""


def load_suite(path: Path | None = None) -> tuple[str, int, list[SuiteScenario]]:
    """(suite name, score_from, scenarios) of a suite file (default: the standard suite)."""
    if path is None:
        text = (files("mfdiag") / "datasets" / "suites" / "standard.toml").read_text("utf-8")
        import tomllib

        data, where = tomllib.loads(text), "standard suite"
    else:
        data, where = load_toml(path, "suite"), str(path)
    known = {"name", "noise_std", "seed", "score_from", "base", "fault", "calibration_runs",
             "calibration_seed"}  # fmt: skip
    check_keys(data, sorted(known), where)
    bases, faults = data.get("base", {}), data.get("fault", {})
    if not bases or not faults:
        raise ConfigError(f"{where}: a suite needs at least one [base.NAME] and [fault.NAME]")
    n_cal, cal_seed = int(data.get("calibration_runs", 4)), int(data.get("calibration_seed", 1000))
    cal_seeds = tuple(range(cal_seed, cal_seed + n_cal))
    if n_cal < 1 or int(data.get("seed", 0)) in cal_seeds:
        raise ConfigError(
            f"{where}: need calibration_runs >= 1 and calibration seeds {list(cal_seeds)} "
            f"apart from the scored seed {data.get('seed', 0)}"
        )
    sigmas = data.get("noise_std", [0.0])
    sigmas = sigmas if isinstance(sigmas, list) else [sigmas]
    out = []
    for bname, btable in bases.items():
        btable = dict(btable)
        agents = btable.pop("fault_agents", [])
        for fname, ftable in faults.items():
            fault = from_dict(Fault, {**ftable, "agents": agents}, f"{where}: fault.{fname}")
            for sigma in sigmas:
                name = f"{fname}/{bname}/sigma={sigma:g}"
                table = {**btable, "name": name, "noise_std": sigma, "seed": data.get("seed", 0)}
                sc = Scenario.from_dict({**table, "fault": {}}, f"{where}: base.{bname}")
                sc = dataclasses.replace(sc, fault=fault)
                out.append(SuiteScenario(name, fault.kind, bname, float(sigma), sc, cal_seeds))
    return str(data.get("name", where)), int(data.get("score_from", 0)), out


def _isolation(est_path: Path, log_path: Path, sc: Scenario, start: int) -> float | None:
    """Alarms on faulty agents / alarms on faulty agents and their healthy neighbours,
    over the steps k >= ``start`` where the fault is active."""
    import pandas as pd

    est = pd.read_parquet(est_path, columns=["k", "agent", "alarm"])
    log = pd.read_parquet(log_path, columns=["k", "agent", "faulty"])
    n = sc.topology.n_agents
    alarm = est["alarm"].to_numpy().reshape(-1, n)
    faulty = log["faulty"].to_numpy().reshape(-1, n)[: len(alarm)]
    a = sc.topology.adjacency.toarray() > 0
    hit = faulty.any(axis=0)
    neighbours = (a[hit].any(axis=0) | a[:, hit].any(axis=1)) & ~hit
    rows = faulty.any(axis=1) & (np.arange(len(alarm)) >= start)
    on_faulty = int((alarm[rows] & faulty[rows]).sum())
    on_neighbours = int(alarm[rows][:, neighbours].sum())
    total = on_faulty + on_neighbours
    return round(on_faulty / total, 4) if total else None


def score(
    scenarios: list[SuiteScenario],
    out: Path,
    score_from: int = 0,
    progress: bool = False,
    monitor: MonitorParams | None = None,
) -> dict[str, Any]:
    """Simulate and replay every scenario; the scorecard as a dict (docs/score.md).

    ``monitor`` is the one parameter set of every method (default: ``MonitorParams()``).
    """
    from mfdiag.logs import LogWriter, open_log
    from mfdiag.replay.engine import ReplayOptions, replay

    rows: list[dict[str, Any]] = []
    base_monitor = monitor or MonitorParams()
    calibrations: dict[tuple[str, float], MonitorParams] = {}
    for i, s in enumerate(scenarios):
        if progress:
            print(f"[{i + 1}/{len(scenarios)}] {s.name}", file=sys.stderr)
        logdir = out / "logs" / s.name.replace("/", "_")
        w = LogWriter(logdir, s.scenario.log_meta("mf-dsmc"))
        for step in closed_loop(s.scenario):
            w.write(step)
        w.close()
        figures: dict[str, dict[str, Any]] = {}
        key = (s.base, s.noise_std)
        if key not in calibrations:
            calibrations[key] = calibrated(s, base_monitor)
        for det, est in RUNS:
            rep_dir = out / "replays" / s.name.replace("/", "_") / f"{det}+{est}"
            opts = ReplayOptions(
                detector=det,
                estimator=est,
                score_from=score_from,
                background_writer=False,
                monitor=calibrations[key],
            )
            res = replay(open_log(logdir / "log.mcap"), rep_dir, opts)
            if res.interrupted:  # a cut-short replay's metrics must never reach a scorecard
                raise KeyboardInterrupt
            if res.error is not None:
                raise ValueError(f"{s.name}: {res.error}")
            m = res.metrics["methods"]
            if det not in figures:
                d = m[det]
                figures[det] = {k: d.get(k) for k in DETECTION if k != "isolation"}
                figures[det]["isolation"] = _isolation(
                    rep_dir / "estimates.parquet", logdir / "log.parquet", s.scenario, score_from
                )
            # an actuator fault is not in output units: no estimator is scored against it
            actuator = s.scenario.fault is not None and s.scenario.fault.entry == "actuator"
            rmse, rms = m[est]["estimation_rmse"], m[est]["fault_rms"]
            figures.setdefault(est, {}).update(
                estimation_rmse=None if actuator else rmse,
                relative_rmse=None if actuator or not rms else round(rmse / rms, 4),
            )
        info = {"scenario": s.name, "fault": s.fault, "base": s.base, "noise_std": s.noise_std}
        rows += [{**info, "method": method, **figures[method]} for method in METHODS]
    return {
        "mfdiag_version": __version__,
        "score_from": score_from,
        "recommended": dict(RECOMMENDED),
        "methods": list(METHODS),
        "metrics": list(METRICS),
        "table": _aggregate(rows, [s.fault for s in scenarios]),
        "scenarios": rows,
    }


def calibrated(s: SuiteScenario, monitor: MonitorParams) -> MonitorParams:
    """``monitor`` with LFD and the Kalman filter calibrated on fault-free runs of ``s``'s
    system (:func:`mfdiag.calibrate.calibrate_monitor`)."""
    from mfdiag.calibrate import calibrate_monitor

    runs = []
    for seed in s.calibration_seeds:
        healthy = dataclasses.replace(s.scenario, fault=None, seed=seed)
        r = simulate(healthy)
        runs.append((r.u, r.y))
    return calibrate_monitor(runs, monitor)


def _aggregate(rows: list[dict[str, Any]], kinds: list[str]) -> dict[str, Any]:
    """table[fault kind or "overall"][method][metric]: mean over scenarios where defined.

    ``detected_scenarios`` counts the scenarios with a delay (a detected fault episode).
    """
    table: dict[str, Any] = {}
    for g in [*dict.fromkeys(kinds), "overall"]:
        table[g] = {}
        for method in METHODS:
            sel = [r for r in rows if r["method"] == method and g in (r["fault"], "overall")]
            cell: dict[str, Any] = {}
            for metric in APPLIES[method]:
                vals = [r[metric] for r in sel if r[metric] is not None]
                cell[metric] = round(float(np.mean(vals)), 4) if vals else None
                if metric == "detection_delay_steps":
                    cell["detected_scenarios"] = f"{len(vals)}/{len(sel)}"
            table[g][method] = cell
    return table


def format_markdown(card: dict[str, Any]) -> str:
    """The scorecard as one Markdown table: (fault kind, method) × metrics."""
    head = ["fault", "method", "delay (steps)", "detected", "false-alarm rate"]
    head += ["missed-detection rate", "isolation", "estimation RMSE", "RMSE / RMS fault"]
    keys = ["detection_delay_steps", "detected_scenarios", "false_alarm_rate"]
    keys += ["missed_detection_rate", "isolation", "estimation_rmse", "relative_rmse"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for group, methods in card["table"].items():
        for method, cell in methods.items():
            vals = [_fmt(cell[k]) if k in cell else "" for k in keys]
            lines.append(f"| {group} | {method} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_chart(card: dict[str, Any], path: Path) -> None:
    """One bar chart per metric: fault kinds on the x axis, a bar per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(card["table"])
    fig, axes = plt.subplots(len(METRICS), 1, figsize=(11, 2.4 * len(METRICS)), sharex=True)
    for ax, metric in zip(axes, METRICS, strict=True):
        methods = [m for m in METHODS if metric in APPLIES[m]]
        width = 0.8 / len(methods)
        for j, method in enumerate(methods):
            vals = [card["table"][g][method].get(metric) for g in groups]
            x = np.arange(len(groups)) + (j - (len(methods) - 1) / 2) * width
            color = f"C{METHODS.index(method)}"  # one colour per method in every panel
            ax.bar(
                x, [math.nan if v is None else v for v in vals], width, label=method, color=color
            )
        if metric == "estimation_rmse":  # a stuck sensor's deviation dwarfs the others
            ax.set_yscale("log")
        ax.set_ylabel(metric.replace("_", " "), fontsize=8)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xticks(np.arange(len(groups)), groups, rotation=20)
    fig.suptitle("mfdiag score: per fault kind and overall (means over scenarios)")
    fig.tight_layout()
    with atomic(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def write_card(card: dict[str, Any], out: Path) -> list[Path]:
    """scorecard.json, scorecard.md and scorecard.png in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "scorecard.json", out / "scorecard.md", out / "scorecard.png"]
    texts = (json.dumps(card, indent=2) + "\n", format_markdown(card) + "\n")
    for p, text in zip(paths[:2], texts, strict=True):
        write_text(p, text)
    write_chart(card, paths[2])
    return paths
