"""Kalman-filter baseline: a ``filterpy.kalman.KalmanFilter`` per agent on the CFDL model.

Model of agent i, state z = [x, f]ᵀ (fault-free output x, sensor fault f), input Δu(k-1):

    z(k) = F z(k-1) + B(k) Δu(k-1) + w(k),   F = [[1, 0], [0, φ]],   B(k) = [θ̂(k), 0]ᵀ
    y(k) = H z(k) + v(k),                     H = [1, 1]
    w ~ N(0, diag(q, q_f)),   v ~ N(0, r)

x follows the CFDL data model (1) with the same PPD estimate θ̂(k) of (3) as the
model-free stages. Not strictly a one-step predictor: θ̂(k) has already been updated with
y(k) when the filter predicts y(k) from it (the monitor steps the PPD first). The
innovation is then slightly smaller than a causal one; we keep the order so that every
CFDL-based stage sees the same θ̂(k), and say so here.

**Observability.** [H; HF] = [[1, 1], [1, φ]] has determinant φ - 1: the pair is observable
iff φ ≠ 1. With φ = 1 (F = I, "an output bias") x and f only ever appear as their sum, and
no filter can split them. φ < 1 says a persistent offset fades into the output model with
time constant 1/(1 - φ); it is the assumption MF-DFOSME's anchor η makes (D9), and the
default φ = 1 - η = 0.99 makes it the same one.

**Q and R** come from healthy data: with f = 0 the model gives
e(k) = Δy(k) - θ̂(k) Δu(k-1) = w_x(k) + v(k) - v(k-1), so var e = q + 2r and
cov(e(k), e(k-1)) = -r. Hence r = max(-cov, floor), q = max(var e - 2r, floor), and
q_f = ``fault_q`` · q. ``floor`` is a sensor-resolution variance: on noise-free data the
lag-1 covariance of the model mismatch is positive and would give r = 0. The healthy data
are either a window at the start of the log itself (the default) or separate fault-free
runs (:func:`calibrate_kf`, what ``mfdiag calibrate`` and the scorecard use).

**Blocks.** The agents' filters are independent; up to ``BLOCK`` of them run as one filterpy
filter with block-diagonal F, B, Q, H, R and P (P stays block-diagonal, S diagonal), which
is the same filters with one call per block instead of one per agent (a test compares
them with one filter per agent).

**Detection**: the normalized innovation ν/√S against a gate: √χ²₁(1 - α) by default; after
:func:`calibrate_kf`, the level |ν|/√S exceeds with probability α on the fault-free runs
(the same empirical-quantile / tail-fit rule as LFD's threshold), since the CFDL model's
innovations are not Gaussian. **Estimation**: the filtered fault state f̂(k).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_fraction, check_positive
from mfdiag.pipeline.ppd import PPDParams, ppd_init, ppd_step
from mfdiag.pipeline.registry import Detection, Knob, Method, Sample
from mfdiag.pipeline.tail import threshold_for

if TYPE_CHECKING:  # filterpy and scipy.stats load only when a filter is built
    from filterpy.kalman import KalmanFilter

__all__ = [
    "METHODS",
    "KFParams",
    "KFResult",
    "KFState",
    "KalmanBank",
    "calibrate_kf",
    "kf_init",
    "kf_step",
    "make_filter",
    "min_run",
]

Array = NDArray[np.float64]
#: steps after the filters start that the calibrated gate leaves out (their start-up)
SETTLE = 10
#: agents per filterpy filter (block-diagonal, see the module docstring): dense 2·BLOCK
#: matrices cost little next to a Python call per agent
BLOCK = 32


@dataclass(frozen=True, kw_only=True, slots=True)
class KFParams:
    """Kalman baseline parameters; one set for every scenario (docs/paper.md, "Baselines").

    Parameters
    ----------
    skip
        Steps ignored at the start (the PPD's own transient) before calibration.
    window
        Length of the healthy calibration window that sets Q and R; the filter is ready
        from step ``skip + window + 1`` on. The window must end before any fault.
    persistence
        φ of the fault state, in [0, 1): the model is observable only for φ < 1.
    fault_q
        q_f / q, how fast the fault state may move relative to the output. 0.1 keeps the
        fault-free mean NIS near 1 on a system that matches the model (0.96; 1.0 gives
        0.79: the filter then explains too much of the output's motion as fault).
    alpha
        False-alarm probability per sample of the χ² test.
    floor
        Lower bound of r and q (a sensor-resolution variance).
    q_scale, r_scale
        Factors on the calibrated q and r (1: as calibrated; ``mfdiag tune`` sets them).
    q, r, gate
        A calibration on separate fault-free runs (:func:`calibrate_kf`): q and r per agent
        and the gate on |ν|/√S. Empty: q and r from the log's own first ``window`` steps
        and the χ² gate.
    """

    skip: int = 10
    window: int = 90
    persistence: float = 0.99
    fault_q: float = 0.1
    alpha: float = 0.001
    floor: float = 1e-6
    q_scale: float = 1.0
    r_scale: float = 1.0
    q: tuple[float, ...] = ()
    r: tuple[float, ...] = ()
    gate: float = 0.0

    def __post_init__(self) -> None:
        if self.skip < 1 or self.window < 3:
            raise ValueError(f"need skip >= 1 and window >= 3, got {self.skip}, {self.window}")
        if not 0 <= self.persistence < 1:
            raise ValueError(f"persistence must be in [0, 1), got {self.persistence}")
        check_positive("fault_q", self.fault_q)
        check_fraction("alpha", self.alpha)
        check_positive("floor", self.floor)
        check_positive("q_scale", self.q_scale)
        check_positive("r_scale", self.r_scale)
        if len(self.q) != len(self.r) or min((*self.q, *self.r), default=1.0) <= 0:
            raise ValueError("a Kalman calibration needs q and r > 0 for every agent")
        if self.q and not self.gate > 0:
            raise ValueError(f"a Kalman calibration needs a gate > 0, got {self.gate!r}")
        check_positive("gate", self.gate, allow_zero=True)

    @property
    def calibrated(self) -> bool:
        return bool(self.q)

    @property
    def threshold(self) -> float:
        """The bound on |ν|/√S: the calibrated gate, else √χ²₁(1 - α)."""
        if self.calibrated:
            return self.gate
        from scipy.stats import chi2

        return math.sqrt(float(chi2.ppf(1.0 - self.alpha, 1)))


@dataclass(slots=True)
class KFResult:
    score: Array
    """ν(k)/√S(k), the normalized innovation; 0 while not ready."""
    fault_estimate: Array
    """f̂(k); 0 while not ready."""
    ready: bool
    """False during the calibration window."""
    threshold: float
    """The bound on |ν|/√S (:attr:`KFParams.threshold`)."""


@dataclass(eq=False, slots=True)
class KFState:
    """The bank's state; ``kf_step`` updates it in place (filterpy's filters are mutable)."""

    n_agents: int
    source: KFParams
    """The params ``gate`` was computed from (recomputed when others are passed)."""
    gate: float
    """The bound on |ν|/√S (:attr:`KFParams.threshold`) of ``source``."""
    k: int
    y_prev: Array | None
    e_prev: Array
    sums: Array
    """count, Σe, Σe², Σe(k)e(k-1) over the calibration window."""
    filters: list[KalmanFilter]
    q: Array
    r: Array


def kf_init(params: KFParams, n_agents: int) -> KFState:
    if params.calibrated and len(params.q) != n_agents:
        raise ValueError(
            f"the Kalman calibration is for {len(params.q)} agents, the system has "
            f"{n_agents}: calibrate on logs of this system"
        )
    n = n_agents
    z = np.zeros(n)
    return KFState(n, params, params.threshold, 0, None, z, np.zeros((4, n)), [], z, z)


def kf_step(
    p: KFParams, s: KFState, y: Array, theta: Array, du_prev: Array
) -> tuple[KFState, KFResult]:
    """One step from y(k), θ̂(k), Δu(k-1)."""
    k, n = s.k, s.n_agents
    s.k += 1
    if p is not s.source:  # params swapped on a running bank: the gate follows them
        s.source, s.gate = p, p.threshold
    zeros = np.zeros(n)
    if s.filters:
        score, f_hat = np.empty(n), np.empty(n)
        for a, kf in zip(range(0, n, BLOCK), s.filters, strict=True):
            c, g = slice(a, a + kf.dim_z), kf.dim_z
            b = np.zeros((2 * g, g))
            b[2 * np.arange(g), np.arange(g)] = theta[c]  # B(k) = [θ̂(k), 0]ᵀ per agent
            kf.predict(u=du_prev[c].reshape(-1, 1), B=b)
            kf.update(y[c].reshape(-1, 1))
            score[c] = kf.y[:, 0] / np.sqrt(np.diag(kf.S))
            f_hat[c] = kf.x[1::2, 0]
        return s, KFResult(score, f_hat, True, s.gate)
    if p.calibrated:
        if k == p.skip:
            _start(p, s, y, np.array(p.q), np.array(p.r))
        return s, KFResult(zeros, zeros, False, s.gate)
    if s.y_prev is not None and p.skip <= k < p.skip + p.window:
        e = (y - s.y_prev) - theta * du_prev
        first = k == p.skip
        s.sums += [np.ones(n), e, e * e, zeros if first else e * s.e_prev]
        s.e_prev = e
    if k == p.skip + p.window:
        _start(p, s, y, *_noise(s.sums, p.floor))
    s.y_prev = y
    return s, KFResult(zeros, zeros, False, s.gate)


def _start(p: KFParams, s: KFState, y: Array, q0: Array, r0: Array) -> None:
    """Set Q and R from calibrated q0, r0 and start the filters at z = [y, 0]."""
    s.r, s.q = p.r_scale * r0, p.q_scale * q0
    f_mat = np.array([[1.0, 0.0], [0.0, p.persistence]])
    h_mat = np.array([[1.0, 1.0]])
    for a in range(0, s.n_agents, BLOCK):
        c = slice(a, min(a + BLOCK, s.n_agents))
        q, r, g = s.q[c], s.r[c], len(s.q[c])
        # x starts at the measurement, f at zero: both with the measurement's variance
        x0 = np.column_stack([y[c], np.zeros(g)]).ravel()
        p0 = np.diag(np.repeat(r, 2))
        q_mat = np.diag(np.column_stack([q, p.fault_q * q]).ravel())
        eye = np.eye(g)
        s.filters.append(make_filter(np.kron(eye, f_mat), np.kron(eye, h_mat), q_mat,
                                     np.diag(r), x0, p0))  # fmt: skip


class KalmanBank:
    """The agents' filters. ``step`` takes y(k), θ̂(k), Δu(k-1).

    Examples
    --------
    >>> import numpy as np
    >>> bank = KalmanBank(KFParams(skip=1, window=3), n_agents=1)
    >>> [bank.step(np.array([v]), np.ones(1), np.zeros(1)).ready for v in (0, .1, 0, .1, 0, .1)]
    [False, False, False, False, False, True]
    >>> bank.state.r.round(6).tolist(), bank.state.q.round(6).tolist()
    ([0.011111], [1e-06])
    """

    def __init__(self, params: KFParams, n_agents: int) -> None:
        self.params = params
        self.n_agents = n_agents
        self.reset()

    def reset(self) -> None:
        self.state = kf_init(self.params, self.n_agents)

    def step(self, y: Array, theta: Array, du_prev: Array) -> KFResult:
        self.state, out = kf_step(self.params, self.state, y, theta, du_prev)
        return out


def _noise(sums: Array, floor: float) -> tuple[Array, Array]:
    """(q, r) per agent from the moments (count, Σe, Σe², Σe(k)e(k-1)) of e(k)."""
    c, s1, s2, s12 = sums
    mean = s1 / c
    var = s2 / c - mean * mean
    cov1 = s12 / (c - 1) - mean * mean
    r = np.maximum(-cov1, floor)
    return np.maximum(var - 2 * r, floor), r


def min_run(p: KFParams) -> int:
    """The fewest steps a run of :func:`calibrate_kf` needs: ``skip``, then five times the
    ``SETTLE`` steps of the filters' start-up."""
    return p.skip + 5 * SETTLE


def calibrate_kf(runs: Sequence[tuple[Array, Array]], params: KFParams, ppd: PPDParams) -> KFParams:
    """``params`` with q, r and the gate learnt from fault-free runs (u, y of shape (K, N)).

    q and r come from the moments of e(k) pooled over the runs (from step ``skip`` on); the
    gate is the level |ν|/√S of the calibrated filters exceeds with probability ``alpha``
    on the same runs, every agent pooled (ν/√S is already normalised). The filters'
    first ``SETTLE`` steps after ``skip`` are left out of the gate: their start-up.

    Raises ValueError if the runs are too short.
    """
    p = dataclasses.replace(params, q=(), r=(), gate=0.0)
    n = runs[0][0].shape[1]
    sums = np.zeros((4, n))
    inputs = []  # per run: y, θ̂(k) and Δu(k-1), as the monitor feeds the filters
    for u, y in runs:
        if len(u) < min_run(p):
            raise ValueError(
                f"the Kalman calibration needs {min_run(p)} steps per run, got {len(u)}"
            )
        # Δu(k-1), with u(-1) = 0 and Δu(-1) = 0 as in the monitor
        du_prev = np.vstack([np.zeros((1, n)), np.diff(u, axis=0, prepend=0.0)[:-1]])
        state, theta = ppd_init(ppd, n), np.empty_like(y)
        for k in range(len(y)):
            state, res = ppd_step(ppd, state, y[k], du_prev[k])
            theta[k] = res.theta
        inputs.append((y, theta, du_prev))
        # e(k) = Δy(k) - θ̂(k) Δu(k-1) for k >= skip, as the window of the bank sums it
        e = np.diff(y, axis=0)[p.skip - 1 :] - theta[p.skip :] * du_prev[p.skip :]
        sums += [np.full(n, len(e)), e.sum(0), (e * e).sum(0), (e[1:] * e[:-1]).sum(0)]
    q, r = _noise(sums, p.floor)
    cal = dataclasses.replace(p, q=tuple(q.tolist()), r=tuple(r.tolist()), gate=1.0)
    scores = []
    for y, theta, du_prev in inputs:
        st = kf_init(cal, n)
        for k in range(len(y)):
            st, out = kf_step(cal, st, y[k], theta[k], du_prev[k])
            if k > p.skip + SETTLE:
                scores.append(np.abs(out.score))
    gate = threshold_for(np.concatenate(scores), p.alpha)
    return dataclasses.replace(cal, gate=max(gate, 1e-9))


def make_filter(
    f: Array, h: Array, q: Array, r: Array | float, x0: Array, p0: Array
) -> KalmanFilter:
    """A filterpy ``KalmanFilter`` with every matrix given (none left at its default); ``r``
    is R, or its one entry.

    Examples
    --------
    The steady-state gain of a scalar random walk with q = r = 1 is 1/φ² = 0.618…:

    >>> import numpy as np
    >>> kf = make_filter(np.eye(1), np.eye(1), np.eye(1), 1.0, np.zeros(1), np.eye(1))
    >>> for _ in range(40):
    ...     kf.predict(); kf.update(0.0)
    >>> round(float(kf.K[0, 0]), 10)
    0.6180339887
    """
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=len(x0), dim_z=h.shape[0])
    kf.F, kf.H, kf.Q = f, h, q
    kf.R = np.atleast_2d(np.asarray(r, dtype=np.float64))
    kf.x = x0.reshape(-1, 1).copy()
    kf.P = p0.copy()
    return kf


# ----- the registry: one filter bank, two methods (χ² test and fault state) ---------------
def _init(params: tuple[KFParams], topology: Any) -> KFState:
    return kf_init(params[0], topology.n_agents)


def _step(params: tuple[KFParams], state: KFState, x: Sample) -> tuple[KFState, KFResult]:
    return kf_step(params[0], state, x.y, x.theta, x.du_prev)


def _detection(r: KFResult) -> Detection:
    # the χ² test (or the calibrated gate) on the normalized innovation
    return Detection(r.score, r.threshold, (np.abs(r.score) > r.threshold) & r.ready, r.ready)


def _fault(r: KFResult) -> Array:
    return r.fault_estimate


_COMMON: dict[str, Any] = dict(
    tables=("kf",),
    params=(KFParams,),
    init=_init,
    step=_step,
    uses_graph=False,
    per_step=False,
    calibrated=lambda p: p[0].calibrated,
)
METHODS = (
    Method(
        name="kf",
        role="detector",
        summary="Kalman-filter baseline: χ² test on the normalized innovation (filterpy)",
        equations="CFDL state model (1) with θ̂ of (3); gate √χ²₁(1-α) or calibrated",
        read=_detection,
        **_COMMON,
    ),
    Method(
        name="kf",
        role="estimator",
        summary="Kalman-filter baseline: the filtered sensor-fault state f̂(k)",
        equations="CFDL state model (1) with θ̂ of (3), fault state z = [x, f]",
        read=_fault,
        knobs=(
            Knob(("monitor", "kf", "q_scale"), 1e-2, 1e2, log=True),
            Knob(("monitor", "kf", "r_scale"), 1e-2, 1e2, log=True),
            # q_f / q: how fast the fault state may move (equal tuning, issue 13)
            Knob(("monitor", "kf", "fault_q"), 1e-2, 1e2, log=True),
        ),
        **_COMMON,
    ),
)
