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
from collections.abc import Callable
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
from mfdiag.pipeline.registry import loads, names, rank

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
    seeded: bool = False
    """Whether the suite runs this scenario over several seeds (its noise or noise burst
    depend on the seed); its outputs then go under ``NAME_seedS``."""

    @property
    def seed(self) -> int:
        return self.scenario.seed

    @property
    def label(self) -> str:
        """The scenario's directory name under logs/ and replays/."""
        base = self.name.replace("/", "_")
        return f"{base}_seed{self.seed}" if self.seeded else base


def load_suite(
    path: Path | None = None, seeds: int | None = None
) -> tuple[str, int, list[SuiteScenario]]:
    """(suite name, score_from, scenarios) of a suite file (default: the standard suite);
    ``seeds`` overrides the file's ``seeds``."""
    if path is None:
        text = (files("mfdiag") / "datasets" / "suites" / "standard.toml").read_text("utf-8")
        import tomllib

        data, where = tomllib.loads(text), "standard suite"
    else:
        data, where = load_toml(path, "suite"), str(path)
    known = {"name", "noise_std", "seed", "seeds", "score_from", "base", "fault",
             "calibration_runs", "calibration_seed"}  # fmt: skip
    check_keys(data, sorted(known), where)
    n_seeds, seed0 = seeds if seeds is not None else data.get("seeds", 1), data.get("seed", 0)
    if isinstance(n_seeds, bool) or not isinstance(n_seeds, int) or not 1 <= n_seeds <= 100:
        raise ConfigError(f"{where}: seeds must be a whole number in 1 … 100, got {n_seeds!r}")
    scored_seeds = list(range(int(seed0), int(seed0) + n_seeds))
    bases, faults = data.get("base", {}), data.get("fault", {})
    if not bases or not faults:
        raise ConfigError(f"{where}: a suite needs at least one [base.NAME] and [fault.NAME]")
    n_cal, cal_seed = int(data.get("calibration_runs", 4)), int(data.get("calibration_seed", 1000))
    cal_seeds = tuple(range(cal_seed, cal_seed + n_cal))
    if n_cal < 1 or set(scored_seeds) & set(cal_seeds):
        raise ConfigError(
            f"{where}: need calibration_runs >= 1 and calibration seeds {list(cal_seeds)} "
            f"apart from the scored seeds {scored_seeds}"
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
                table = {**btable, "name": name, "noise_std": sigma, "seed": seed0}
                sc = Scenario.from_dict({**table, "fault": {}}, f"{where}: base.{bname}")
                sc = dataclasses.replace(sc, fault=fault)
                # a run that no seed changes is run once; the others once per seed
                seeded = n_seeds > 1 and (sigma > 0 or fault.kind == "noise_burst")
                for seed in scored_seeds if seeded else scored_seeds[:1]:
                    run = dataclasses.replace(sc, seed=seed)
                    out.append(SuiteScenario(name, fault.kind, bname, float(sigma), run,
                                             cal_seeds, seeded))  # fmt: skip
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
    progress: Callable[[int, int, str], None] | None = None,
    monitor: MonitorParams | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Simulate and replay every scenario; the scorecard as a dict (docs/score.md).

    ``monitor`` is the one parameter set of every method (default: ``MonitorParams()``).
    ``workers`` processes run the scenarios, each with all its seeds (and first the
    calibrations); the scorecard does not depend on how many (a test). ``progress`` is
    called as each scenario finishes.
    """
    base_monitor = monitor or MonitorParams()
    first: dict[tuple[str, float], SuiteScenario] = {}
    for s in scenarios:
        first.setdefault((s.base, s.noise_std), s)
    jobs = [(s, base_monitor) for s in first.values()]
    calibrations = dict(zip(first, _ordered(calibrated, jobs, workers), strict=True))
    groups: dict[str, list[SuiteScenario]] = {}  # a scenario's seeds, in suite order
    for s in scenarios:
        groups.setdefault(s.name, []).append(s)
    tasks = [(g, out, score_from, calibrations[(g[0].base, g[0].noise_std)])
             for g in groups.values()]  # fmt: skip
    labels = [g[0].label if len(g) == 1 else f"{g[0].name} ({len(g)} seeds)"
              for g in groups.values()]  # fmt: skip
    # the longest first, so that no worker is left with one at the end
    cost = [len(g) * (g[0].scenario.topology.n_agents + 5) * g[0].scenario.n_steps
            for g in groups.values()]  # fmt: skip
    order = sorted(range(len(tasks)), key=lambda i: -cost[i])
    done = _ordered(_score_scenario, [tasks[i] for i in order], workers, progress,
                    [labels[i] for i in order])  # fmt: skip
    by_task = dict(zip(order, done, strict=True))
    rows = [r for i in range(len(tasks)) for r in by_task[i]]
    return {
        "mfdiag_version": __version__,
        "score_from": score_from,
        "recommended": dict(RECOMMENDED),
        "methods": list(METHODS),
        "metrics": list(METRICS),
        "table": _aggregate(rows, [s.fault for s in scenarios]),
        "scenarios": rows,
    }


def _ordered(
    fn: Callable[..., Any],
    jobs: list[tuple[Any, ...]],
    workers: int,
    progress: Callable[[int, int, str], None] | None = None,
    labels: list[str] | None = None,
) -> list[Any]:
    """``fn(*job)`` of every job in order (:func:`mfdiag._proc.run_jobs`); ``progress``
    as each finishes: (jobs done - 1, jobs, its label)."""
    from mfdiag._proc import run_jobs

    preload = loads(x for d, e in RUNS for x in (("detector", d), ("estimator", e)))
    out: list[Any] = [None] * len(jobs)
    for done, (i, result) in enumerate(run_jobs(fn, jobs, workers, preload=preload)):
        out[i] = result
        if progress is not None:
            progress(done, len(jobs), labels[i] if labels else "")
    return out


def _score_scenario(
    runs: list[SuiteScenario], out: Path, score_from: int, monitor: MonitorParams
) -> list[dict[str, Any]]:
    """One scenario over its seeds: their logs, every pair's replays, their rows of the
    scorecard. Each pair replays the seeds' logs through :func:`replay_all`, so a pair that
    treats each agent alone (LFD) diagnoses the seeds side by side; each log is read once."""
    from mfdiag.logs import LogWriter, open_log
    from mfdiag.replay.engine import ReplayOptions, replay_all

    logs, steps = [], []
    for s in runs:
        w = LogWriter(out / "logs" / s.label, s.scenario.log_meta("mf-dsmc"))
        for step in closed_loop(s.scenario):
            w.write(step)
        w.close()
        logs.append(open_log(out / "logs" / s.label / "log.mcap"))
        steps.append(list(logs[-1].steps))  # every pair replays the same steps
    figures: list[dict[str, dict[str, Any]]] = [{} for _ in runs]
    for det, est in RUNS:
        dirs = [out / "replays" / s.label / f"{det}+{est}" for s in runs]
        opts = ReplayOptions(detector=det, estimator=est, score_from=score_from,
                             background_writer=False, monitor=monitor)  # fmt: skip
        sources = [
            dataclasses.replace(g, steps=iter(st)) for g, st in zip(logs, steps, strict=True)
        ]
        results = replay_all(sources, dirs, opts)
        for s, fig, rep_dir, res in zip(runs, figures, dirs, results, strict=True):
            if res.interrupted:  # a cut-short replay's metrics must never reach a scorecard
                raise KeyboardInterrupt
            if res.error is not None:
                raise ValueError(f"{s.name}: {res.error}")
            m = res.metrics["methods"]
            if det not in fig:
                d = m[det]
                fig[det] = {k: d.get(k) for k in DETECTION if k != "isolation"}
                fig[det]["isolation"] = _isolation(rep_dir / "estimates.parquet",
                                                   out / "logs" / s.label / "log.parquet",
                                                   s.scenario, score_from)  # fmt: skip
            # an actuator fault is not in output units: no estimator is scored against it
            actuator = s.scenario.fault is not None and s.scenario.fault.entry == "actuator"
            rmse, rms = m[est]["estimation_rmse"], m[est]["fault_rms"]
            fig.setdefault(est, {}).update(
                estimation_rmse=None if actuator else rmse,
                relative_rmse=None if actuator or not rms else round(rmse / rms, 4),
            )
    rows = []
    for s, fig in zip(runs, figures, strict=True):
        info = {"scenario": s.name, "seed": s.seed, "fault": s.fault, "base": s.base,
                "noise_std": s.noise_std}  # fmt: skip
        rows += [{**info, "method": method, **fig[method]} for method in METHODS]
    return rows


def calibrated(s: SuiteScenario, monitor: MonitorParams) -> MonitorParams:
    """``monitor`` with LFD and the Kalman filter calibrated on fault-free runs of ``s``'s
    system (:func:`mfdiag.calibrate.calibrate_monitor`)."""
    from mfdiag.calibrate import calibrate_monitor

    runs = []
    for seed in s.calibration_seeds:
        healthy = dataclasses.replace(s.scenario, fault=None, seed=seed)
        r = simulate(healthy)
        runs.append((r.u, r.y))
    return calibrate_monitor(runs, monitor, s.scenario.topology)


#: resamples of the bootstrap interval of a table mean, and its generator's seed
BOOTSTRAP = 2000
BOOTSTRAP_SEED = 0


def interval(groups: list[list[float]]) -> list[float]:
    """The 95 % bootstrap interval of the mean over scenarios of each scenario's mean over
    its seeds: a two-stage (cluster) percentile bootstrap that resamples the scenarios,
    then each drawn scenario's seeds, with replacement; a fixed generator, so a scorecard
    is reproducible. Rounded as the means are.

    >>> interval([[1.0], [1.0, 1.0]])
    [1.0, 1.0]
    """
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    counts = np.array([len(g) for g in groups])
    values = np.zeros((len(groups), counts.max()))
    for i, g in enumerate(groups):
        values[i, : len(g)] = g
    picked = rng.integers(0, len(groups), (BOOTSTRAP, len(groups)))  # scenarios
    n = counts[picked][..., None]  # each drawn scenario's number of seeds
    seeds = (rng.random((BOOTSTRAP, len(groups), counts.max())) * n).astype(int)  # < n
    used = np.arange(counts.max()) < n
    draws = np.where(used, values[picked[..., None], seeds], 0.0)
    means = (draws.sum(axis=2) / n[..., 0]).mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return [round(float(lo), 4), round(float(hi), 4)]


def _aggregate(rows: list[dict[str, Any]], kinds: list[str]) -> dict[str, Any]:
    """table[fault kind or "overall"][method][metric]: the mean over scenarios of each
    scenario's mean over its seeds, where defined (every scenario weighs the same, run
    once or over seeds), and ``METRIC_ci95``, its bootstrap interval (:func:`interval`).

    ``detected_scenarios`` counts the scenarios × seeds with a delay (a detected fault
    episode) among all of them.
    """
    table: dict[str, Any] = {}
    for g in [*dict.fromkeys(kinds), "overall"]:
        table[g] = {}
        for method in METHODS:
            sel = [r for r in rows if r["method"] == method and g in (r["fault"], "overall")]
            cell: dict[str, Any] = {}
            for metric in APPLIES[method]:
                by: dict[str, list[float]] = {}
                for r in sel:
                    if r[metric] is not None:
                        by.setdefault(r["scenario"], []).append(r[metric])
                groups = list(by.values())
                mean = float(np.mean([np.mean(v) for v in groups])) if groups else None
                cell[metric] = None if mean is None else round(mean, 4)
                cell[f"{metric}_ci95"] = interval(groups) if groups else None
                if metric == "detection_delay_steps":
                    cell["detected_scenarios"] = f"{sum(map(len, groups))}/{len(sel)}"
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
            vals = [_with_ci(cell, k) if k in cell else "" for k in keys]
            lines.append(f"| {group} | {method} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def _with_ci(cell: dict[str, Any], key: str) -> str:
    ci = cell.get(f"{key}_ci95")
    text = _fmt(cell[key])
    return f"{text} [{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci and ci[0] != ci[1] else text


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
            cells = [card["table"][g][method] for g in groups]
            vals = [math.nan if c.get(metric) is None else c[metric] for c in cells]
            cis = [c.get(f"{metric}_ci95") or [v, v] for c, v in zip(cells, vals, strict=True)]
            err = np.array([[v - lo, hi - v] for v, (lo, hi) in zip(vals, cis, strict=True)]).T
            x = np.arange(len(groups)) + (j - (len(methods) - 1) / 2) * width
            color = f"C{METHODS.index(method)}"  # one colour per method in every panel
            ax.bar(x, vals, width, label=method, color=color, yerr=np.maximum(err, 0),
                   error_kw={"elinewidth": 0.6, "capsize": 1.5})  # fmt: skip
        if metric == "estimation_rmse":  # a stuck sensor's deviation dwarfs the others
            ax.set_yscale("log")
        ax.set_ylabel(metric.replace("_", " "), fontsize=8)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xticks(np.arange(len(groups)), groups, rotation=20)
    fig.suptitle("mfdiag score: per fault kind and overall (means over scenarios × seeds, "
                 "95 % bootstrap intervals)")  # fmt: skip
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
