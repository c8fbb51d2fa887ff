"""The fault-free output model shared by MF-DFOSME (``mfdiag.pipeline.dfosme``) and the
baseline of reference [28] (``mfdiag.pipeline.ref28``).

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

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline.registry import Sample
from mfdiag.pipeline.topology import Operator, Topology, step_operator

__all__ = [
    "DEFAULT_ANCHOR",
    "DEFAULT_WARMUP",
    "EstimateResult",
    "EstimatorStage",
    "EstimatorState",
    "check_common",
    "estimator_init",
    "estimator_step",
]

Array = NDArray[np.float64]

#: default anchor η of (47'): the forgetting horizon equals the GL memory L = 100 (D9)
DEFAULT_ANCHOR = 0.01
#: default warm-up: the time constant 1/0.1 of the threshold's (68) (D13)
DEFAULT_WARMUP = 10


class AnchoredParams(Protocol):
    @property
    def anchor(self) -> float: ...
    @property
    def warmup(self) -> int: ...


def check_common(anchor: float, warmup: int) -> None:
    if not (np.isfinite(anchor) and 0.0 <= anchor < 1.0):
        raise ValueError(f"anchor must lie in [0, 1), got {anchor!r}")
    if not (isinstance(warmup, int) and warmup >= 1):
        raise ValueError(f"warmup must be an integer >= 1, got {warmup!r}")


@dataclass(slots=True)
class EstimateResult:
    fault_estimate: Array
    """F̂(k); zero during warm-up."""
    error: Array
    """Q(k) (52'), what F̂(k-1) and the data model did not explain."""
    ready: bool
    """False during warm-up (D13)."""


@dataclass(frozen=True, slots=True)
class EstimatorState:
    m: Operator
    """M = L + I (D6), in its per-step form."""
    x_hat: Array
    """x̂(k) predicted at k-1."""
    f_hat: Array
    """F̂(k-1)."""
    k: int
    own: Any
    """The estimator's own state (MF-DFOSME's fractional difference; none for [28])."""


def estimator_init(topology: Topology, own: Any = None) -> EstimatorState:
    n = topology.n_agents
    m = step_operator(topology.observer_matrix())
    return EstimatorState(m, np.zeros(n), np.zeros(n), 0, own)


#: update(params, state, Q(k), θ̂(k)) -> (F̂(k), the estimator's own new state)
Update = Callable[[Any, EstimatorState, Array, Array], tuple[Array, Any]]


def estimator_step(
    p: AnchoredParams, s: EstimatorState, y: Array, theta: Array, du: Array, update: Update
) -> tuple[EstimatorState, EstimateResult]:
    """Take y(k), θ̂(k), Δu(k); the result holds F̂(k) from ``update``."""
    warm = s.k < p.warmup
    # during warm-up the data model is still being identified (D13): x̂ follows y
    x_hat = y if warm else s.x_hat
    # (52'): Q(k) = y(k) - x̂(k) - F̂(k-1)
    q = y - x_hat - s.f_hat
    f_hat, own = update(p, s, q, theta)
    # (47') for k+1: CFDL propagation, slowly anchored to y(k)
    x_next = x_hat + theta * du + p.anchor * (y - x_hat)
    return EstimatorState(s.m, x_next, f_hat, s.k + 1, own), EstimateResult(f_hat, q, not warm)


def method_step(update: Update) -> Callable[..., tuple[EstimatorState, Array]]:
    """The registry's step for an estimator built on this model; its result is F̂(k)."""

    def step(params: tuple[Any], state: EstimatorState, x: Sample) -> tuple[EstimatorState, Array]:
        state, out = estimator_step(params[0], state, x.y, x.theta, x.du, update)
        return state, out.fault_estimate

    return step


class EstimatorStage:
    """The thin stage of an estimator on this model: holds the state; ``step`` takes y(k),
    θ̂(k), Δu(k) and returns the :class:`EstimateResult`. Subclasses name their pure
    ``init`` and ``step`` functions."""

    init: Callable[[Any, Topology], EstimatorState]
    step_fn: Callable[..., tuple[EstimatorState, EstimateResult]]

    def __init__(self, params: Any, topology: Topology) -> None:
        self.params = params
        self.topology = topology
        self.reset()

    def reset(self) -> None:
        self.state = type(self).init(self.params, self.topology)

    def step(self, y: Array, theta: Array, du: Array) -> EstimateResult:
        self.state, out = type(self).step_fn(self.params, self.state, y, theta, du)
        return out
