"""``mfdiag regress``: today's diagnosis metrics against a committed baseline.

The suite (default: the standard suite) is scored by every method (``mfdiag.score``) and the
paper's Table I setup is reproduced; every (scenario, method, metric) value is compared
with ``baselines/metrics.json``. Definitions, tolerances and exit codes: docs/regress.md.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mfdiag import __version__
from mfdiag._io import write_text
from mfdiag.exits import EXIT_MISMATCH, EXIT_OK, EXIT_REGRESSION
from mfdiag.params import Params
from mfdiag.pipeline.monitor import MonitorParams
from mfdiag.score import APPLIES, SuiteScenario, score

__all__ = [
    "DIRECTION",
    "TOLERANCE",
    "Finding",
    "RegressError",
    "collect",
    "compare",
    "run_regress",
    "suite_hash",
]

#: which way is better, per metric
DIRECTION = {
    "detection_delay_steps": "lower",
    "false_alarm_rate": "lower",
    "missed_detection_rate": "lower",
    "isolation": "higher",
    "estimation_rmse": "lower",
    "relative_rmse": "lower",
    "tracking_rmse": "lower",
    "alarms_in_healthy_window": "lower",
}
#: default (absolute, relative) tolerance per metric; a metric regresses when it moves
#: towards worse by more than max(absolute, relative × |baseline|)
TOLERANCE = {
    "detection_delay_steps": (0.5, 0.0),
    "false_alarm_rate": (0.002, 0.02),
    "missed_detection_rate": (0.005, 0.02),
    "isolation": (0.01, 0.0),
    "estimation_rmse": (1e-5, 0.01),
    "relative_rmse": (0.001, 0.01),
    "tracking_rmse": (1e-5, 0.01),
    "alarms_in_healthy_window": (0.0, 0.0),
}
TABLE1 = "table1/paper"


class RegressError(Exception):
    """A baseline or suite that cannot be read or does not match: exit code 3."""


def run_regress(
    suite: Path | None,
    baseline_path: Path,
    out: Path,
    update: bool = False,
    monitor: MonitorParams | None = None,
    params: Params | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    workers: int = 1,
) -> tuple[int, list[Finding], dict[str, Any]]:
    """Run the gate: (exit code, findings, report header). Raises RegressError (exit 3)
    for a baseline or suite that cannot be used; ``update`` rewrites the baseline.
    ``params`` (a parameter file's) sets the controllers and, unless ``monitor`` is given,
    the monitor."""
    from mfdiag._config import ConfigError
    from mfdiag.score import load_suite

    try:
        name, score_from, scenarios = load_suite(suite)
    except (ConfigError, ValueError) as exc:
        raise RegressError(str(exc)) from None
    digest = suite_hash(name, score_from, scenarios)
    old = None
    if baseline_path.exists() or not update:
        try:
            old = json.loads(baseline_path.read_text(encoding="utf-8"))
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
            if not isinstance(old.get("metrics"), dict) or "suite_hash" not in old:
                raise ValueError("no 'metrics' table or 'suite_hash'")
        except FileNotFoundError:
            raise RegressError(
                f"{baseline_path}: no baseline (the default is the mfdiag checkout's; from "
                "elsewhere give --baseline FILE, or create one with --update-baseline)"
            ) from None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise RegressError(f"{baseline_path}: not a baseline file ({exc})") from None
        _check_entries(old["metrics"], baseline_path)
        if old["suite_hash"] != digest and not update:
            raise RegressError(
                f"{baseline_path}: the suite {name!r} changed since this baseline was written "
                f"(spec hash {digest[:12]} vs {old['suite_hash'][:12]}); if that is intended, "
                "rerun with --update-baseline"
            )
    if params is not None:
        scenarios = [dataclasses.replace(s, scenario=params.apply(s.scenario)) for s in scenarios]
        monitor = monitor or params.monitor
    current = collect(scenarios, score_from, out, monitor, progress, workers)
    header = {"mfdiag_version": __version__, "suite": name, "suite_hash": digest,
              "baseline": str(baseline_path)}  # fmt: skip
    if update:
        fresh = new_baseline(current, old, name, digest)
        baseline_path.parent.mkdir(parents=True, exist_ok=True)
        write_text(baseline_path, json.dumps(fresh, indent=2) + "\n")
        findings = compare(fresh["metrics"], current)
    else:
        assert old is not None
        findings = compare(old["metrics"], current)
    write_reports(findings, out, header)
    if any(f.status == "missing" for f in findings):
        return EXIT_MISMATCH, findings, header
    if any(f.status == "regression" for f in findings):
        return EXIT_REGRESSION, findings, header
    return EXIT_OK, findings, header


def _number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _check_entries(metrics: dict[str, Any], path: Path) -> None:
    """Every baseline entry: a finite value or null, finite tolerances >= 0, a direction.
    A NaN would never regress (every comparison with it is false)."""
    for sc, methods in metrics.items():
        if not isinstance(methods, dict):
            raise RegressError(f"{path}: {sc}: not a table of methods")
        for method, entries in methods.items():
            if not isinstance(entries, dict):
                raise RegressError(f"{path}: {sc} / {method}: not a table of metrics")
            for metric, e in entries.items():
                where = f"{path}: {sc} / {method} / {metric}"
                if not isinstance(e, dict):
                    raise RegressError(f"{where}: not a baseline entry")
                if e.get("value") is not None and not _number(e.get("value")):
                    raise RegressError(f"{where}: value {e.get('value')!r} is not a number")
                if (
                    not (_number(e.get("abs")) and _number(e.get("rel")))
                    or min(e["abs"], e["rel"]) < 0
                ):
                    raise RegressError(f"{where}: tolerances abs and rel must be numbers >= 0")
                if e.get("better") not in ("lower", "higher"):
                    raise RegressError(f"{where}: better must be 'lower' or 'higher'")
                if "ci" in e and not (_number(e["ci"]) and e["ci"] >= 0):
                    raise RegressError(f"{where}: ci must be a number >= 0")


def suite_hash(name: str, score_from: int, scenarios: list[SuiteScenario]) -> str:
    """SHA-256 of the suite's specification: what is run, not how well it goes."""
    spec = {
        "name": name,
        "score_from": score_from,
        "scenarios": [s.scenario.to_dict() for s in scenarios],
        "calibration_seeds": sorted({seed for s in scenarios for seed in s.calibration_seeds}),
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()


def _half_width(v: list[float]) -> float:
    """Half-width of the 95 % t-interval of the mean of ``v`` (over a scenario's seeds)."""
    from scipy.stats import t

    return round(float(t.ppf(0.975, len(v) - 1) * np.std(v, ddof=1) / math.sqrt(len(v))), 6)


def collect(
    scenarios: list[SuiteScenario],
    score_from: int,
    out: Path,
    monitor: MonitorParams | None,
    progress: Callable[[int, int, str], None] | None = None,
    workers: int = 1,
) -> dict[str, dict[str, dict[str, Any]]]:
    """values[scenario][method][metric] of the suite and of the Table I setup: a scenario
    run over several seeds gives the mean over them and, as ``METRIC_ci``, the half-width
    of its 95 % t-interval (which widens that metric's tolerance, :func:`compare`)."""
    from mfdiag.reproduce import reproduce

    card = score(scenarios, out, score_from, monitor=monitor, progress=progress, workers=workers)
    runs: dict[str, dict[str, dict[str, list[float]]]] = {}
    for r in card["scenarios"]:
        per = runs.setdefault(r["scenario"], {}).setdefault(r["method"], {})
        for m in APPLIES[r["method"]]:
            per.setdefault(m, [])
            if r[m] is not None:
                per[m].append(r[m])
    values: dict[str, dict[str, dict[str, Any]]] = {}
    for sc, methods in runs.items():
        for method, metrics in methods.items():
            cell = values.setdefault(sc, {}).setdefault(method, {})
            for m, v in metrics.items():
                cell[m] = (round(float(np.mean(v)), 6) if len(v) > 1 else v[0]) if v else None
                if len(v) > 1:
                    cell[f"{m}_ci"] = _half_width(v)
    t = reproduce(monitor=monitor).table
    det = t["detection"]
    delays = [d for d in det["delay_steps"] if d is not None]
    values[TABLE1] = {
        "mf-dsmc": {"tracking_rmse": round(t["tracking_rmse"]["mf_dsmc"], 6)},
        "mfac": {"tracking_rmse": round(t["tracking_rmse"]["mfac"], 6)},
        "mf-dfosme": {"estimation_rmse": round(t["estimation_rmse"]["mf_dfosme"], 6)},
        "ref28": {"estimation_rmse": round(t["estimation_rmse"]["ref28"], 6)},
        "mf-dsmo": {
            "detection_delay_steps": sum(delays) / len(delays) if delays else None,
            "alarms_in_healthy_window": sum(det["alarms_in_healthy_window"]),
        },
    }
    return values


@dataclass(frozen=True)
class Finding:
    scenario: str
    method: str
    metric: str
    baseline: float | None
    current: float | None
    tolerance: float | None
    status: str
    """ok, regression, improvement, or missing (on one side: blocks with exit code 3)."""
    note: str = ""


def compare(baseline: dict[str, Any], current: dict[str, Any]) -> list[Finding]:
    """Every (scenario, method, metric) of either side, judged (docs/regress.md)."""
    out: list[Finding] = []
    keys = _keys(baseline) | _keys(current)
    for sc, method, metric in sorted(keys):
        b = baseline.get(sc, {}).get(method, {}).get(metric)
        has_c = metric in current.get(sc, {}).get(method, {})
        if b is None or not has_c:
            side = "baseline" if b is None else "current run"
            out.append(
                Finding(sc, method, metric, None, None, None, "missing", f"not in the {side}")
            )
            continue
        cur = current[sc][method][metric]
        base = b["value"]
        # the seeds' own spread: a change within the interval of the mean is not a regression
        ci = b.get("ci", 0.0)
        tol = max(b["abs"], b["rel"] * abs(base), ci) if base is not None else 0.0
        status, note = _judge(metric, b["better"], base, cur, tol)
        out.append(Finding(sc, method, metric, base, cur, tol, status, note))
    return out


def _judge(metric: str, better: str, base: Any, cur: Any, tol: float) -> tuple[str, str]:
    if base is None or cur is None:
        if base is None and cur is None:
            return "ok", ""
        # a delay becoming undefined means the fault is no longer detected
        if metric == "detection_delay_steps":
            return (
                ("regression", "no longer detected")
                if cur is None
                else ("improvement", "now detected")
            )
        return "regression", "became undefined" if cur is None else "became defined"
    worse = (cur - base) if better == "lower" else (base - cur)
    if worse > tol:
        return "regression", f"worse by {worse:.4g} > tolerance {tol:.4g}"
    if -worse > tol:
        return "improvement", f"better by {-worse:.4g}"
    return "ok", ""


def _keys(d: dict[str, Any]) -> set[tuple[str, str, str]]:
    """(scenario, method, metric) of a values table; a metric's ``_ci`` is not a metric."""
    return {
        (s, m, k) for s, ms in d.items() for m, ks in ms.items() for k in ks
        if not k.endswith("_ci")
    }  # fmt: skip


def new_baseline(
    current: dict[str, Any], old: dict[str, Any] | None, suite: str, digest: str
) -> dict[str, Any]:
    """A baseline of the current values, keeping the tolerances of ``old`` where it has one."""
    prev = (old or {}).get("metrics", {})
    metrics: dict[str, Any] = {}
    for sc, method, metric in sorted(_keys(current)):
        kept = prev.get(sc, {}).get(method, {}).get(metric)
        a, r = (kept["abs"], kept["rel"]) if kept else TOLERANCE[metric]
        entry = {"value": current[sc][method][metric], "better": DIRECTION[metric], "abs": a,
                 "rel": r}  # fmt: skip
        ci = current[sc][method].get(f"{metric}_ci")
        if ci:
            entry["ci"] = ci
        metrics.setdefault(sc, {}).setdefault(method, {})[metric] = entry
    return {"suite": suite, "suite_hash": digest, "mfdiag_version": __version__, "metrics": metrics}


def write_reports(findings: list[Finding], out: Path, header: dict[str, Any]) -> list[Path]:
    """report.json, report.md and junit.xml in ``out``, regressions first."""
    out.mkdir(parents=True, exist_ok=True)
    order = {"missing": 0, "regression": 1, "improvement": 2, "ok": 3}
    ranked = sorted(findings, key=lambda f: order[f.status])
    counts = {s: sum(f.status == s for f in findings) for s in order}
    report = {**header, "counts": counts, "findings": [asdict(f) for f in ranked]}
    md = [f"# mfdiag regress: {counts['regression']} regressions, {counts['missing']} missing, "
          f"{counts['improvement']} improvements, {counts['ok']} ok", "",
          "| status | scenario | method | metric | baseline | current | tolerance | note |",
          "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    md += [
        f"| {f.status} | {f.scenario} | {f.method} | {f.metric} | {_fmt(f.baseline)} | "
        f"{_fmt(f.current)} | {_fmt(f.tolerance)} | {f.note} |"
        for f in ranked
    ]
    suite = ET.Element(
        "testsuite", name="mfdiag regress", tests=str(len(findings)),
        failures=str(counts["regression"]), errors=str(counts["missing"]),
    )  # fmt: skip
    for f in ranked:
        case = ET.SubElement(suite, "testcase", classname=f.scenario, name=f"{f.method}.{f.metric}")
        if f.status in ("regression", "missing"):
            tag = "failure" if f.status == "regression" else "error"
            msg = f"{f.metric}: baseline {_fmt(f.baseline)}, current {_fmt(f.current)}; {f.note}"
            ET.SubElement(case, tag, message=msg)
    root = ET.Element("testsuites")
    root.append(suite)
    files = {
        "report.json": json.dumps(report, indent=2) + "\n",
        "report.md": "\n".join(md) + "\n",
        "junit.xml": ET.tostring(root, encoding="unicode", xml_declaration=True) + "\n",
    }
    paths = []
    for name, text in files.items():
        write_text(out / name, text)
        paths.append(out / name)
    return paths


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(v)
