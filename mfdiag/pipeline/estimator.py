"""Fault estimators: MF-DFOSME (47)–(61) and the baseline of reference [28], (69).

Both estimate a sensor fault F (measured y = O + F) from input/output data only, and
share one fault-free output model (47'), (52') (D8–D9):

    x̂(k) = x̂(k-1) + θ̂(k-1) Δu(k-1) + η (y(k-1) - x̂(k-1))            (47')
    Q(k) = y(k) - x̂(k) - F̂(k-1)                                      (52')

x̂ propagates the CFDL model (4); η is a slow anchor to the measurement, a forgetting
factor needed because a constant sensor offset is not observable through an integrating
data model (D9): F̂ forgets an offset with time constant 1/η steps. They differ in how F̂ follows Q:

    MF-DFOSME, D = Δ^α Q with memory L (11):
        σ_F(k) = M [λ7 Q(k) + λ8 D(k-1)]                               (55)
        F̂(k) = F̂(k-1) + Q(k) + (λ8/λ7)(D(k) - D(k-1)) + λ9 sign(σ_F(k))  (61')
    Reference [28]:
        F̂(k) = F̂(k-1) + ℓ θ̂(k)² / (φ + θ̂(k)) (M Q)(k)                 (69')
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_positive, check_range
from mfdiag.pipeline.fractional import GLDifference
from mfdiag.pipeline.topology import Topology, step_operator

__all__ = ["MFDFOSME", "EstimateResult", "MFDFOSMEParams", "Ref28", "Ref28Params"]

Array = NDArray[np.float64]

#: default anchor η of (47'): the forgetting horizon equals the GL memory L = 100 (D9)
DEFAULT_ANCHOR = 0.01
#: default warm-up: the time constant 1/0.1 of the threshold's (68) (D13)
DEFAULT_WARMUP = 10


@dataclass(frozen=True, kw_only=True, slots=True)
class MFDFOSMEParams:
    """MF-DFOSME parameters (Section 6.2: λ7 = 0.98, λ8 = 0.34, λ9 = 0.001, α = 0.14, L = 100).

    ``anchor`` is η of (47'), in [0, 1); for the first ``warmup`` steps the estimate is
    held at zero and x̂ follows the measurement (D13).
    """

    lam7: float = 0.98
    lam8: float = 0.34
    lam9: float = 0.001
    alpha: float = 0.14
    memory: int = 100
    anchor: float = DEFAULT_ANCHOR
    warmup: int = DEFAULT_WARMUP

    def __post_init__(self) -> None:
        check_positive("lam7", self.lam7)
        check_positive("lam8", self.lam8)
        check_positive("lam9", self.lam9, allow_zero=True)
        check_range("alpha", self.alpha, 0.0, 1.0, open_low=True)
        if not (isinstance(self.memory, int) and self.memory >= 1):
            raise ValueError(f"memory must be an integer >= 1, got {self.memory!r}")
        _check_common(self.anchor, self.warmup)


@dataclass(frozen=True, kw_only=True, slots=True)
class Ref28Params:
    """Parameters of (69): ℓ = 0.25, φ = 1 (Section 6.2); anchor and warm-up as MF-DFOSME's."""

    ell: float = 0.25
    phi: float = 1.0
    anchor: float = DEFAULT_ANCHOR
    warmup: int = DEFAULT_WARMUP

    def __post_init__(self) -> None:
        check_positive("ell", self.ell)
        check_positive("phi", self.phi)
        _check_common(self.anchor, self.warmup)


def _check_common(anchor: float, warmup: int) -> None:
    if not (np.isfinite(anchor) and 0.0 <= anchor < 1.0):
        raise ValueError(f"anchor must lie in [0, 1), got {anchor!r}")
    if not (isinstance(warmup, int) and warmup >= 1):
        raise ValueError(f"warmup must be an integer >= 1, got {warmup!r}")


@dataclass(frozen=True, slots=True)
class EstimateResult:
    fault_estimate: Array
    """F̂(k); zero during warm-up."""
    error: Array
    """Q(k) (52'), what F̂(k-1) and the data model did not explain."""
    ready: bool
    """False during warm-up (D13)."""


class _FaultEstimator:
    """Fault-free output model (47'), (52') shared by both estimators."""

    params: MFDFOSMEParams | Ref28Params

    def __init__(self, params: MFDFOSMEParams | Ref28Params, topology: Topology) -> None:
        self.params = params
        self.topology = topology
        self._m = step_operator(topology.observer_matrix())
        self.reset()

    def reset(self) -> None:
        n = self.topology.n_agents
        self._x_hat = np.zeros(n)  # x̂(k) predicted at k-1
        self._f_hat = np.zeros(n)  # F̂(k-1)
        self._k = 0

    def _update(self, q: Array, theta: Array) -> Array:
        raise NotImplementedError

    def step(self, y: Array, theta: Array, du: Array) -> EstimateResult:
        """Take y(k), θ̂(k), Δu(k); the result holds F̂(k)."""
        warm = self._k < self.params.warmup
        self._k += 1
        # during warm-up the data model is still being identified (D13): x̂ follows y
        x_hat = y if warm else self._x_hat
        # (52'): Q(k) = y(k) - x̂(k) - F̂(k-1)
        q = y - x_hat - self._f_hat
        f_hat = self._update(q, theta)
        # (47') for k+1: CFDL propagation, slowly anchored to y(k)
        self._x_hat = x_hat + theta * du + self.params.anchor * (y - x_hat)
        self._f_hat = f_hat
        return EstimateResult(f_hat, q, not warm)


class MFDFOSME(_FaultEstimator):
    """Model-free distributed fractional-order sliding mode estimator (47)–(61), D8–D10.

    Examples
    --------
    >>> import numpy as np
    >>> est = MFDFOSME(MFDFOSMEParams(warmup=1), Topology.paper())
    >>> est.step(np.zeros(3), np.full(3, 1.5), np.zeros(3)).fault_estimate.tolist()
    [0.0, 0.0, 0.0]
    >>> est.step(np.full(3, 0.1), np.full(3, 1.5), np.zeros(3)).fault_estimate.round(4).tolist()
    [0.1357, 0.1357, 0.1357]
    """

    params: MFDFOSMEParams

    def reset(self) -> None:
        super().reset()
        p = self.params
        self._gl = GLDifference(p.alpha, p.memory, self.topology.n_agents)
        self._d_prev = np.zeros(self.topology.n_agents)

    def _update(self, q: Array, theta: Array) -> Array:
        p = self.params
        d = self._gl.step(q)
        # (55): σ_F(k) = M [λ7 Q(k) + λ8 Δ^α Q(k-1)]
        sigma = self._m @ (p.lam7 * q + p.lam8 * self._d_prev)
        # (61'): the fault estimate moves by the error plus the fractional memory term
        f_hat = self._f_hat + q + (p.lam8 / p.lam7) * (d - self._d_prev) + p.lam9 * np.sign(sigma)
        self._d_prev = d
        return f_hat


class Ref28(_FaultEstimator):
    """Baseline estimator of reference [28], (69), in incremental form (D10).

    Examples
    --------
    >>> import numpy as np
    >>> est = Ref28(Ref28Params(warmup=1), Topology.paper())
    >>> est.step(np.zeros(3), np.full(3, 1.5), np.zeros(3)).fault_estimate.tolist()
    [0.0, 0.0, 0.0]
    >>> est.step(np.full(3, 0.1), np.full(3, 1.5), np.zeros(3)).fault_estimate.round(4).tolist()
    [0.0225, 0.0225, 0.0225]
    """

    params: Ref28Params

    def _update(self, q: Array, theta: Array) -> Array:
        p = self.params
        # (69'), causal θ̂(k) in place of the printed θ̂(k+1)
        return self._f_hat + p.ell * theta * theta / (p.phi + theta) * (self._m @ q)
