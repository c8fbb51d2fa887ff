"""The composed diagnosis monitor: PPD (3), a detector and an estimator of the registry.

Any registered detector and estimator (:mod:`mfdiag.pipeline.registry`, ``mfdiag
methods``): MF-DSMO (29)–(43) with the threshold (7)/(68), the Kalman baseline's χ² test,
or mfdiag's own LFD (L1)–(L6); MF-DFOSME (47)–(61), the [28] baseline (69), the Kalman
filter's fault state, or LFD's (L7). The CFDL-based stages share the monitor's one PPD
estimate θ̂(k); LFD uses a data model learnt from normal operation.

The monitor sees one sample of every agent at a time, (k, u(k), y(k)), and nothing else:
no reference, no ground truth. Per step it returns each agent's residual, threshold, alarm
flag and fault estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mfdiag.pipeline.dfosme import MFDFOSMEParams
from mfdiag.pipeline.kalman import KFParams
from mfdiag.pipeline.lfd import LFDParams
from mfdiag.pipeline.observer import MFDSMOParams
from mfdiag.pipeline.observercal import MFDSMOCalParams
from mfdiag.pipeline.ppd import PPDParams, PPDState, ppd_init, ppd_step
from mfdiag.pipeline.ref28 import Ref28Params
from mfdiag.pipeline.registry import Detection, Method, Sample, get, names
from mfdiag.pipeline.threshold import FDTParams
from mfdiag.pipeline.topology import Topology

__all__ = [
    "Monitor",
    "MonitorParams",
    "MonitorResult",
    "MonitorTrace",
    "lanes",
    "run_monitor",
]

Array = NDArray[np.float64]
#: a registered detector's name (``mfdiag methods``)
DetectorName = str
#: a registered estimator's name
EstimatorName = str


@dataclass(frozen=True, kw_only=True, slots=True)
class MonitorParams:
    """Everything the monitor needs; defaults are the paper's Section 6 values (the paper's
    detector and estimator; ``mfdiag replay`` defaults to LFD instead)."""

    ppd: PPDParams = field(default_factory=PPDParams)
    observer: MFDSMOParams = field(default_factory=MFDSMOParams)
    threshold: FDTParams = field(default_factory=FDTParams)
    mf_dsmo_cal: MFDSMOCalParams = field(default_factory=MFDSMOCalParams)
    detector: DetectorName = "mf-dsmo"
    estimator: EstimatorName = "mf-dfosme"
    mf_dfosme: MFDFOSMEParams = field(default_factory=MFDFOSMEParams)
    ref28: Ref28Params = field(default_factory=Ref28Params)
    kf: KFParams = field(default_factory=KFParams)
    lfd: LFDParams = field(default_factory=LFDParams)

    def __post_init__(self) -> None:
        for role, name in (("detector", self.detector), ("estimator", self.estimator)):
            if name not in names(role):  # type: ignore[arg-type]
                raise ValueError(f"{role} must be one of {names(role)}, got {name!r}")  # type: ignore[arg-type]

    def tables(self, method: Method) -> tuple[Any, ...]:
        """The parameter tables ``method`` reads, from these params."""
        return tuple(getattr(self, t) for t in method.tables)


@dataclass(slots=True)
class MonitorResult:
    k: int
    residual: Array
    """r(k) = y(k) - Ô(k) (42); for the Kalman detector, the normalized innovation ν/√S;
    for LFD the score S(k)/h (L5)."""
    threshold: float
    """δ(k) (7), common to all agents; for the Kalman detector √χ²₁(1 - α); for LFD 1."""
    alarm: NDArray[np.bool_]
    """|r(k)| > δ(k) (43); for LFD the latched alarm (L6), which may stay on below the
    threshold while the fault model explains the data better; always False while not
    ready."""
    fault_estimate: Array
    """F̂(k)."""
    ready: bool | NDArray[np.bool_]
    """Whether the detector is ready: False for MF-DSMO's first sample (nothing was
    predicted for it yet), during the Kalman filter's calibration window and LFD's
    ``skip`` steps (and its online calibration when it has no calibration file); per agent
    (N,) once an agent has been silent (:meth:`Monitor.silence`)."""


def lanes(params: MonitorParams) -> bool:
    """Whether the detector and estimator of ``params`` can step several runs side by side
    (:attr:`mfdiag.pipeline.registry.Method.init_lanes`)."""
    pair = (("detector", params.detector), ("estimator", params.estimator))
    return all(get(role, name).init_lanes is not None for role, name in pair)  # type: ignore[arg-type]


class Monitor:
    """Streaming fault detector and estimator for all agents.

    With ``runs`` > 1 (methods that treat each agent alone, :func:`lanes`) it diagnoses
    that many runs of the topology's system at once: every step takes the runs' samples
    side by side (run r's agent i at r·n + i) and each run's results equal those of a
    monitor of its own, bit for bit. The PPD (3) is per agent too.

    Examples
    --------
    >>> import numpy as np
    >>> mon = Monitor(MonitorParams(), Topology.paper())
    >>> res = mon.step(0, np.zeros(3), np.array([-1.0, 1.0, 2.0]))
    >>> res.ready, res.alarm.tolist()
    (False, [False, False, False])
    """

    def __init__(self, params: MonitorParams, topology: Topology, runs: int = 1) -> None:
        self.params = params
        self.topology = topology
        self.runs = runs
        self.reset()

    @property
    def n_agents(self) -> int:
        """Agents per step: ``runs`` copies of the topology's side by side."""
        return self.topology.n_agents * self.runs

    def reset(self) -> None:
        """Back to the initial state, for the detector and estimator of ``params`` now."""
        p, n = self.params, self.n_agents
        if self.runs > 1 and not lanes(p):
            raise ValueError(f"{p.detector} and {p.estimator} cannot step several runs as one")
        self._ppd: PPDState = ppd_init(p.ppd, n)
        self._u_prev = np.zeros(n)  # u(k-1); u(-1) = 0
        self._du_prev = np.zeros(n)  # Δu(k-1)
        self._k = 0
        self._det, self._est = get("detector", p.detector), get("estimator", p.estimator)
        # a detector and an estimator of one engine share one state, stepped once
        self._shared = self._det.engine == self._est.engine
        self._det_state = self._init(self._det)
        self._est_state = None if self._shared else self._init(self._est)
        # the PPD (3) runs only where a method reads θ̂(k); else θ̂ is NaN, so a method
        # that declared wrongly shows at once
        uses_theta = self._det.uses_theta or self._est.uses_theta
        self._theta = None if uses_theta else np.full(n, np.nan)

    def _init(self, m: Method) -> Any:
        if self.runs == 1:
            return m.init(self.params.tables(m), self.topology)
        assert m.init_lanes is not None  # checked by lanes() in reset
        return m.init_lanes(self.params.tables(m), self.topology, self.runs)

    def state(self, role: str) -> Any:
        """The current state of the detector's or estimator's engine (for inspection)."""
        return self._est_state if role == "estimator" and not self._shared else self._det_state

    def restart(self) -> None:
        """Steps were lost before the next one: each method that can (``Method.restart``)
        empties its lags and waits to refill them; the others run on across the gap."""
        p = self.params
        if self._det.restart is not None:
            self._det_state = self._det.restart(p.tables(self._det), self._det_state)
        if not self._shared and self._est.restart is not None:
            self._est_state = self._est.restart(p.tables(self._est), self._est_state)

    def silence(self, agents: NDArray[np.bool_]) -> None:
        """The agents of the mask ``agents`` have no data at the next step (their messages
        stopped): each method that can (``Method.silence``) empties their lags and waits to
        refill them once they are back; the others run on their last values."""
        p = self.params
        if self._det.silence is not None:
            self._det_state = self._det.silence(p.tables(self._det), self._det_state, agents)
        if not self._shared and self._est.silence is not None:
            self._est_state = self._est.silence(p.tables(self._est), self._est_state, agents)

    def step(self, k: int, u: ArrayLike, y: ArrayLike) -> MonitorResult:
        """Feed (k, u(k), y(k)) of every agent; k must be the next step, from 0.

        Every stage gets the parameters of ``self.params`` at this step (a tuner may
        replace them between steps); changing the detector or estimator needs ``reset``.
        """
        if k != self._k:
            raise ValueError(f"expected step k={self._k}, got k={k}")
        p = self.params
        if (p.detector, p.estimator) != (self._det.name, self._est.name):
            raise ValueError("the detector or estimator changed: reset the monitor first")
        u_k = np.asarray(u, dtype=np.float64)
        y_k = np.asarray(y, dtype=np.float64)
        if self._theta is None:
            self._ppd, ppd = ppd_step(p.ppd, self._ppd, y_k, self._du_prev)
            theta = ppd.theta
        else:
            theta = self._theta
        du = u_k - self._u_prev
        sample = Sample(k, u_k, y_k, du, self._du_prev, theta)
        self._det_state, det_out = self._det.step(p.tables(self._det), self._det_state, sample)
        if self._shared:
            est_out = det_out
        else:
            self._est_state, est_out = self._est.step(p.tables(self._est), self._est_state, sample)
        det: Detection = self._det.read(det_out)
        f_hat = self._est.read(est_out)
        self._u_prev = u_k
        self._du_prev = du
        self._k = k + 1
        return MonitorResult(k, det.residual, det.threshold, det.alarm, f_hat, det.ready)

    def run(self, u: ArrayLike, y: ArrayLike) -> MonitorTrace | None:
        """Feed a whole run u, y (n_steps, n_agents) at once to the initial state, where the
        detector and estimator are one engine that can (``Method.run``) and read no θ̂: the
        trace of as many calls of :meth:`step`, bit for bit. None, nothing fed, where not."""
        m, p = self._det, self.params
        if (p.detector, p.estimator) != (m.name, self._est.name):
            raise ValueError("the detector or estimator changed: reset the monitor first")
        if self._k or not self._shared or m.run is None or self._theta is None:
            return None
        u_k = np.asarray(u, dtype=np.float64)
        y_k = np.asarray(y, dtype=np.float64)
        if not len(u_k):
            return None
        fed = m.run(p.tables(m), self._det_state, u_k, y_k)
        if fed is None:
            return None
        self._det_state, out = fed
        det: Detection = m.read(out)
        prev = u_k[-2] if len(u_k) > 1 else np.zeros(u_k.shape[1])
        self._u_prev, self._du_prev, self._k = u_k[-1], u_k[-1] - prev, len(u_k)
        threshold = np.full(len(u_k), det.threshold, dtype=np.float64)
        ready = np.asarray(det.ready, dtype=bool)  # (n_steps,), as the method's run stacks it
        return MonitorTrace(det.residual, threshold, det.alarm, self._est.read(out), ready)


@dataclass(frozen=True, slots=True)
class MonitorTrace:
    """A whole run of the monitor, arrays of shape (n_steps, n_agents)."""

    residual: Array
    threshold: Array
    """δ(k), shape (n_steps,)."""
    alarm: NDArray[np.bool_]
    fault_estimate: Array
    ready: NDArray[np.bool_]
    """Whether the detector was ready, shape (n_steps,)."""


def run_monitor(monitor: Monitor, u: Array, y: Array) -> MonitorTrace:
    """Reset ``monitor`` and feed it ``u``, ``y`` (n_steps, n_agents): at once where its
    methods can (:meth:`Monitor.run`), else sample by sample; the same trace either way."""
    monitor.reset()
    whole = monitor.run(u, y)
    if whole is not None:
        return whole
    n_steps = u.shape[0]
    res = np.empty((n_steps, monitor.n_agents))
    est = np.empty_like(res)
    alarm = np.empty(res.shape, dtype=bool)
    delta = np.empty(n_steps)
    ready = np.empty(n_steps, dtype=bool)
    for k in range(n_steps):
        out = monitor.step(k, u[k], y[k])
        res[k], est[k], alarm[k], delta[k], ready[k] = (
            out.residual, out.fault_estimate, out.alarm, out.threshold, out.ready
        )  # fmt: skip
    return MonitorTrace(res, delta, alarm, est, ready)
