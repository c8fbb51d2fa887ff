"""``mfdiag calibrate``: learn, from logs of normal operation, what LFD, the Kalman filter
and the calibrated MF-DSMO need (LFD's data model and threshold; the filter's Q, R and
gate; the level h of ``mf-dsmo-cal``).

Each log is read through the same mapping as ``mfdiag replay`` and must be fault-free:
a log whose ground truth flags a fault anywhere is refused, as is one too short to
calibrate on. A log with outages (steps dropped under ``--tolerance``) is calibrated on
the stretches between them, as runs of their own, so no model is fitted across a gap;
a stretch too short to calibrate on is left out. The result is a parameter file
(``[monitor.lfd]``, ``[monitor.kf]``, ``[monitor.mf_dsmo_cal]``) that ``replay``, ``score``
and ``regress`` accept as ``--params`` (docs/methods.md).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mfdiag.exits import EXIT_BAD_INPUT
from mfdiag.logs import LogError, Mapping, open_log
from mfdiag.pipeline.kalman import calibrate_kf
from mfdiag.pipeline.kalman import min_run as kf_min_run
from mfdiag.pipeline.lfd import calibrate, same_period
from mfdiag.pipeline.lfd import min_run as lfd_min_run
from mfdiag.pipeline.monitor import Monitor, MonitorParams, run_monitor
from mfdiag.pipeline.observercal import calibrate_level
from mfdiag.pipeline.topology import Topology

__all__ = [
    "CalibrationError",
    "Healthy",
    "calibrate_logs",
    "calibrate_monitor",
    "read_healthy",
]


class CalibrationError(Exception):
    """A calibration input that cannot be used; ``str()`` is the one-line message."""

    def __init__(self, message: str, exit_code: int = EXIT_BAD_INPUT) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclasses.dataclass(frozen=True)
class Healthy:
    """A fault-free log as :func:`read_healthy` reads it."""

    stretches: list[tuple[np.ndarray, np.ndarray]]
    """(u, y) of shape (K, N) of each stretch between the log's outages (one without)."""
    topology: Topology
    labels: tuple[str, ...]
    """The agents' labels in agent order (empty: 0 … N-1)."""
    period_ns: int
    """The median interval between its steps (0 if it has one step)."""
    silent_steps: int = 0
    """Steps left out because an agent was silent (its messages stopped): no stretch spans
    them."""


def read_healthy(
    path: Path, mapping: Mapping | None = None, dropped: list[tuple[int, int]] | None = None
) -> Healthy:
    """A fault-free log's stretches, graph, agents and step period; raises
    CalibrationError otherwise. ``dropped`` gets the log's counts of unaligned and of
    filled messages (with a tolerance)."""
    us: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    ts: list[int] = []
    cuts = [0]  # where each stretch starts
    silent, cut = 0, False
    try:
        source = open_log(path, mapping)
        try:
            for step in source.steps:
                if step.faulty is not None and bool(np.any(step.faulty)):
                    agents = np.flatnonzero(step.faulty).tolist()
                    raise CalibrationError(
                        f"{path}: step {step.k}: the log's ground truth flags a fault on "
                        f"agent(s) {agents}; calibrate on logs of normal operation only"
                    )
                if step.silent is not None:  # an agent's messages stopped: its values are
                    silent, cut = silent + 1, True  # held ones, not data; a stretch ends
                    continue
                if step.gap or (cut and len(us) > cuts[-1]):
                    cuts.append(len(us))
                cut = False
                us.append(step.u)
                ys.append(step.y)
                ts.append(step.t_ns)
            if dropped is not None:
                dropped.append((source.unaligned(), source.filled()))
        finally:
            close = getattr(source.steps, "close", None)
            if close is not None:
                close()  # the reader's file, also when we stop early
    except LogError as exc:
        raise CalibrationError(str(exc), exc.exit_code) from None
    if not us:
        raise CalibrationError(f"{path}: no steps to calibrate on")
    u, y = np.array(us), np.array(ys)
    bounds = [*cuts, len(us)]
    t = np.array(ts, dtype=np.int64)
    steps = np.concatenate([np.diff(t[a:b]) for a, b in itertools.pairwise(bounds)])
    period = int(np.median(steps)) if len(steps) else 0
    return Healthy([(u[a:b], y[a:b]) for a, b in itertools.pairwise(bounds)], source.topology,
                   source.labels, period, silent)  # fmt: skip


def calibrate_monitor(
    runs: Sequence[tuple[np.ndarray, np.ndarray]], monitor: MonitorParams, topology: Topology
) -> MonitorParams:
    """``monitor`` with every method that learns from normal operation calibrated on
    ``runs`` ((u, y) of shape (K, N)) of the system of ``topology``: LFD
    (:func:`mfdiag.pipeline.lfd.calibrate`), the Kalman filter
    (:func:`mfdiag.pipeline.kalman.calibrate_kf`, its α set to LFD's far) and the level of
    the calibrated MF-DSMO (:func:`mfdiag.pipeline.observercal.calibrate_level`, its far
    LFD's). MF-DSMO itself keeps the paper's threshold (7)/(68). Raises ValueError on
    unusable runs."""
    lfd = calibrate(runs, monitor.lfd, search_delay=True)
    kf = calibrate_kf(runs, dataclasses.replace(monitor.kf, alpha=lfd.far), monitor.ppd)
    observer = Monitor(dataclasses.replace(monitor, detector="mf-dsmo"), topology)
    residuals = [run_monitor(observer, u, y).residual for u, y in runs]
    level = calibrate_level(residuals, dataclasses.replace(monitor.mf_dsmo_cal, far=lfd.far))
    return dataclasses.replace(monitor, lfd=lfd, kf=kf, mf_dsmo_cal=level)


def calibrate_logs(
    paths: Sequence[Path],
    mapping: Mapping | None = None,
    settings: MonitorParams | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[MonitorParams, dict[str, Any]]:
    """``settings`` (default: MonitorParams()) with LFD, the Kalman filter and the
    calibrated MF-DSMO's level calibrated on ``paths`` (on the first log's graph), and a
    summary. ``progress(i, logs, name)`` before reading log i."""
    settings = settings or MonitorParams()
    # the least a stretch between outages needs: LFD's folds and the Kalman filter's window
    need = max(lfd_min_run(settings.lfd), kf_min_run(settings.kf))
    dropped: list[tuple[int, int]] = []
    runs, logs, gaps, left_out = [], [], 0, 0
    for i, p in enumerate(paths):
        if progress is not None:
            progress(i, len(paths), p.name)
        log = read_healthy(p, mapping, dropped)
        stretches = log.stretches
        if len(stretches) > 1:  # a log without outages keeps its methods' own errors
            gaps += len(stretches) - 1
            left_out += sum(len(u) for u, _ in stretches if len(u) < need)
            stretches = [(u, y) for u, y in stretches if len(u) >= need]
        runs.extend(stretches)
        logs.append(log)
        _same_system(paths[0], logs[0], p, log)
    if not runs:
        raise CalibrationError(
            f"no stretch between the logs' outages has the {need} steps a calibration needs; "
            "calibrate on logs with longer stretches of normal operation"
        )
    n = {u.shape[1] for u, _ in runs}
    if len(n) != 1:
        raise CalibrationError(
            f"the logs have different numbers of agents ({sorted(n)}); calibrate each "
            "system on its own logs"
        )
    try:
        cal = calibrate_monitor(runs, settings, logs[0].topology)
    except ValueError as exc:
        raise CalibrationError(f"{paths[0]}: {exc}") from None
    lfd = dataclasses.replace(cal.lfd, period_ns=logs[0].period_ns, agents=logs[0].labels)
    cal = dataclasses.replace(cal, lfd=lfd)
    summary: dict[str, Any] = {
        "logs": [str(p) for p in paths],
        "steps": [len(u) for u, _ in runs],
        "n_agents": n.pop(),
        "far": cal.lfd.far,
        "structure": list(cal.lfd.structure),
        "input_delay": list(cal.lfd.delay) or [0] * len(cal.lfd.structure),
        "scale": [round(v, 6) for v in cal.lfd.scale],
        "threshold": round(cal.lfd.threshold[0], 6),
        "kf_gate": round(cal.kf.gate, 6),
        "mf_dsmo_cal_level": round(cal.mf_dsmo_cal.level, 6),
        "unaligned_messages": sum(d for d, _ in dropped),
        "filled_messages": sum(f for _, f in dropped),
        "gaps": gaps,
        "steps_left_out": left_out,
        "silent_steps": sum(log.silent_steps for log in logs),
        "period_ns": logs[0].period_ns,
        "agents": list(logs[0].labels),
    }
    return cal, summary


def _same_system(first: Path, a: Healthy, path: Path, b: Healthy) -> None:
    """Raise CalibrationError if log ``b`` has other agents than ``a`` or another rate."""
    if a.labels != b.labels:
        raise CalibrationError(
            f"{path}: its agents are {list(b.labels)[:6]}, {first.name}'s "
            f"{list(a.labels)[:6]}: calibrate each system on its own logs, its agents in "
            "one order"
        )
    if not same_period(a.period_ns, b.period_ns):
        raise CalibrationError(
            f"{path}: it steps every {b.period_ns / 1e6:g} ms, {first.name} every "
            f"{a.period_ns / 1e6:g} ms: a data model is for one rate; calibrate on logs of "
            "one rate"
        )
