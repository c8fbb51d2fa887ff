"""The baseline estimator of the paper's reference [28], (69), in incremental form (D10).

On the fault-free output model (47'), (52') of :mod:`mfdiag.pipeline.estimator`:

    F̂(k) = F̂(k-1) + ℓ θ̂(k)² / (φ + θ̂(k)) (M Q)(k)                     (69')
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_positive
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
from mfdiag.pipeline.registry import Knob, Method
from mfdiag.pipeline.topology import Topology

__all__ = ["METHODS", "Ref28", "Ref28Params", "ref28_gain", "ref28_init", "ref28_step"]

Array = NDArray[np.float64]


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
        check_common(self.anchor, self.warmup)


def ref28_gain(p: Ref28Params, theta: Array) -> Array:
    """ℓ θ̂(k)² / (φ + θ̂(k)) of (69'), causal θ̂(k) in place of the printed θ̂(k+1)."""
    return p.ell * theta * theta / (p.phi + theta)


def _update(p: Ref28Params, s: EstimatorState, q: Array, theta: Array) -> tuple[Array, None]:
    # (69'): F̂(k) = F̂(k-1) + gain · (M Q)(k)
    return s.f_hat + ref28_gain(p, theta) * (s.m @ q), None


def ref28_step(
    params: Ref28Params, state: EstimatorState, y: Array, theta: Array, du: Array
) -> tuple[EstimatorState, EstimateResult]:
    """One step from y(k), θ̂(k), Δu(k); the result holds F̂(k)."""
    return estimator_step(params, state, y, theta, du, _update)


def ref28_init(params: Ref28Params, topology: Topology) -> EstimatorState:
    return estimator_init(topology)


class Ref28(EstimatorStage):
    """Streaming [28] estimator. ``step`` takes y(k), θ̂(k), Δu(k).

    Examples
    --------
    >>> import numpy as np
    >>> est = Ref28(Ref28Params(warmup=1), Topology.paper())
    >>> est.step(np.zeros(3), np.full(3, 1.5), np.zeros(3)).fault_estimate.tolist()
    [0.0, 0.0, 0.0]
    >>> est.step(np.full(3, 0.1), np.full(3, 1.5), np.zeros(3)).fault_estimate.round(4).tolist()
    [0.0225, 0.0225, 0.0225]
    """

    init = staticmethod(ref28_init)
    step_fn = staticmethod(ref28_step)


METHODS = (
    Method(
        name="ref28",
        role="estimator",
        tables=("ref28",),
        params=(Ref28Params,),
        init=lambda params, topology: ref28_init(params[0], topology),
        step=method_step(_update),
        summary="the baseline estimator of the paper's reference [28]",
        equations="(47')/(52') output model, (69') update; D10",
        knobs=(
            Knob(("monitor", "ref28", "ell"), 1e-3, 2.0),
            Knob(("monitor", "ref28", "phi"), 1e-3, 5.0),
        ),
    ),
)
