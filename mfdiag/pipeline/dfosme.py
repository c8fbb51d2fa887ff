"""MF-DFOSME, the paper's fractional-order sliding mode fault estimator (47)–(61), D8–D10.

On the fault-free output model (47'), (52') of :mod:`mfdiag.pipeline.estimator`, F̂
follows Q with a fractional memory D = Δ^α Q of length L (11):

    σ_F(k) = M [λ7 Q(k) + λ8 D(k-1)]                                   (55)
    F̂(k) = F̂(k-1) + Q(k) + (λ8/λ7)(D(k) - D(k-1)) + λ9 sign(σ_F(k))      (61')

(61') is the printed (61) made incremental (D10); it does not solve the reaching law (57)
for any rate (σ_F(k+1)/σ_F(k) runs from -0.49 to -1.04 on a perfect model). ``reach`` = q
in (0, 1] gives the law that does, from σ_F(k+1) = (1 - q) σ_F(k) with a constant fault
and a perfect data model (D3):

    F̂(k) = F̂(k-1) + q Q(k) + (λ8/λ7)(D(k) - (1 - q) D(k-1)) + λ9 sign(σ_F(k))  (61-q)

The default ``reach`` = 0 keeps (61'), so Table I stays the paper's method as D10 reads it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_positive, check_range
from mfdiag.pipeline.estimator import (
    DEFAULT_ANCHOR,
    DEFAULT_WARMUP,
    EstimateResult,
    EstimatorStage,
    EstimatorState,
    check_common,
    estimator_init,
    estimator_step,
    method_step,
)
from mfdiag.pipeline.fractional import GLDifference
from mfdiag.pipeline.registry import Knob, Method
from mfdiag.pipeline.topology import Topology

__all__ = ["METHODS", "MFDFOSME", "MFDFOSMEParams", "dfosme_init", "dfosme_step"]

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True, slots=True)
class MFDFOSMEParams:
    """MF-DFOSME parameters (Section 6.2: λ7 = 0.98, λ8 = 0.34, λ9 = 0.001, α = 0.14, L = 100).

    ``anchor`` is η of (47'), in [0, 1); for the first ``warmup`` steps the estimate is
    held at zero and x̂ follows the measurement (D13). ``reach``: 0 for (61'), q in (0, 1]
    for the law (61-q) derived from the reaching law (57) (module docstring).
    """

    lam7: float = 0.98
    lam8: float = 0.34
    lam9: float = 0.001
    alpha: float = 0.14
    memory: int = 100
    anchor: float = DEFAULT_ANCHOR
    warmup: int = DEFAULT_WARMUP
    reach: float = 0.0

    def __post_init__(self) -> None:
        check_range("reach", self.reach, 0.0, 1.0, open_low=False)
        check_positive("lam7", self.lam7)
        check_positive("lam8", self.lam8, allow_zero=True)  # 0: no fractional term
        check_positive("lam9", self.lam9, allow_zero=True)
        check_range("alpha", self.alpha, 0.0, 1.0, open_low=True)
        if not (isinstance(self.memory, int) and self.memory >= 1):
            raise ValueError(f"memory must be an integer >= 1, got {self.memory!r}")
        check_common(self.anchor, self.warmup)


def dfosme_init(params: MFDFOSMEParams, topology: Topology) -> EstimatorState:
    n = topology.n_agents
    # own state: the GL difference of Q (its ring buffer is updated in place) and D(k-1)
    return estimator_init(topology, (GLDifference(params.alpha, params.memory, n), np.zeros(n)))


def _update(p: MFDFOSMEParams, s: EstimatorState, q: Array, theta: Array) -> tuple[Array, object]:
    gl, d_prev = s.own
    if (gl.alpha, gl.memory) != (p.alpha, p.memory):  # its weights hold α and L
        raise ValueError("alpha and memory of MF-DFOSME cannot change during a run; reset it")
    d = gl.step(q)
    # (55): σ_F(k) = M [λ7 Q(k) + λ8 Δ^α Q(k-1)]
    sigma = s.m @ (p.lam7 * q + p.lam8 * d_prev)
    if p.reach == 0.0:
        # (61'): the fault estimate moves by the error plus the fractional memory term
        f_hat = s.f_hat + q + (p.lam8 / p.lam7) * (d - d_prev) + p.lam9 * np.sign(sigma)
    else:
        # (61-q): solves σ_F(k+1) = (1 - q) σ_F(k) of (57), q = reach
        c = p.reach
        memory = (p.lam8 / p.lam7) * (d - (1.0 - c) * d_prev)
        f_hat = s.f_hat + c * q + memory + p.lam9 * np.sign(sigma)
    return f_hat, (gl, d)


def dfosme_step(
    params: MFDFOSMEParams, state: EstimatorState, y: Array, theta: Array, du: Array
) -> tuple[EstimatorState, EstimateResult]:
    """One step from y(k), θ̂(k), Δu(k); the result holds F̂(k)."""
    return estimator_step(params, state, y, theta, du, _update)


class MFDFOSME(EstimatorStage):
    """Streaming MF-DFOSME. ``step`` takes y(k), θ̂(k), Δu(k).

    Examples
    --------
    >>> import numpy as np
    >>> est = MFDFOSME(MFDFOSMEParams(warmup=1), Topology.paper())
    >>> est.step(np.zeros(3), np.full(3, 1.5), np.zeros(3)).fault_estimate.tolist()
    [0.0, 0.0, 0.0]
    >>> est.step(np.full(3, 0.1), np.full(3, 1.5), np.zeros(3)).fault_estimate.round(4).tolist()
    [0.1357, 0.1357, 0.1357]
    """

    init = staticmethod(dfosme_init)
    step_fn = staticmethod(dfosme_step)


METHODS = (
    Method(
        name="mf-dfosme",
        role="estimator",
        tables=("mf_dfosme",),
        params=(MFDFOSMEParams,),
        init=lambda params, topology: dfosme_init(params[0], topology),
        step=method_step(_update),
        summary="the paper's model-free distributed fractional-order sliding mode estimator",
        equations="(47')/(52') output model, (55) surface, (61') update, (11) GL difference; "
        "D8-D10, D13",
        knobs=(
            Knob(("monitor", "mf_dfosme", "lam7"), 1e-3, 2.0),
            Knob(("monitor", "mf_dfosme", "lam8"), 1e-3, 2.0),
            Knob(("monitor", "mf_dfosme", "lam9"), 0.0, 0.05),
            Knob(("monitor", "mf_dfosme", "alpha"), 0.01, 1.0),
        ),
    ),
)
