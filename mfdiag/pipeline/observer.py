"""Model-free distributed sliding mode observer MF-DSMO (29)–(41) and residual (42).

Each agent predicts its next output from its own data and the CFDL model (4), corrected by
the sliding surface (34) of the distributed estimation error (32):

    q(k) = y(k) - Ô(k)                                      (30), (42)
    σ_p(k) = M [λ5 q(k) + (λ4 - λ5) q(k-1)]                 (32)–(34), M = L + I (D6)
    Ô(k+1) = y(k) + θ̂(k) Δu(k) + c q(k)
             - (1 - q_r) [q(k) + c q(k-1)] + λ6 sign(σ_p(k))  (38), (41), c = (λ4 - λ5)/λ5

The equivalent part solves (35) for the reaching law σ_p(k+1) = (1 - q_r) σ_p(k) (D3,
``reach`` = q_r, default 1; the paper prints σ_p(k+1) = σ_p(k), q_r = 0). The switching
term is added to the prediction with the printed magnitude λ6 and the derived sign (D7),
so in σ-space it acts as M λ5 λ6 sign(σ_p), not as the -λ6 sign(σ_p) of Gao's law. With a
perfect model the error obeys q(k+1) = -c q(k) for q_r = 1 (|c| < 1: it converges), while
the paper's q_r = 0 leaves a unit root (D7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_positive, check_range
from mfdiag.pipeline.registry import Detection, Knob, Method, Sample
from mfdiag.pipeline.threshold import FDTParams, FDTState, fdt_init, fdt_step
from mfdiag.pipeline.topology import Operator, Topology, step_operator

__all__ = [
    "METHODS",
    "MFDSMO",
    "MFDSMOParams",
    "ObserverResult",
    "ObserverState",
    "observer_init",
    "observer_step",
]

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True, slots=True)
class MFDSMOParams:
    """Observer parameters (Section 6.2: λ4 = 0.84, λ5 = 0.47, λ6 = 0.005).

    ``lam4`` and ``lam5`` must satisfy |λ4 - λ5| < λ5 (that is 0 < λ4 < 2 λ5) so that the
    error recursion q(k+1) = -(λ4 - λ5)/λ5 q(k) is stable.
    """

    lam4: float = 0.84
    lam5: float = 0.47
    lam6: float = 0.005
    reach: float = 1.0

    def __post_init__(self) -> None:
        check_positive("lam4", self.lam4)
        check_positive("lam5", self.lam5)
        check_positive("lam6", self.lam6, allow_zero=True)
        check_range("reach", self.reach, 0.0, 1.0, open_low=True)
        if not self.lam4 < 2 * self.lam5:
            raise ValueError(
                f"lam4 must be < 2*lam5 for a stable observer, got lam4={self.lam4}, "
                f"lam5={self.lam5}"
            )


@dataclass(frozen=True, slots=True)
class ObserverState:
    m: Operator
    """M = L + I (D6), in its per-step form."""
    o_hat: Array
    """Ô(k) predicted at k-1 (NaN before the first sample)."""
    q_prev: Array
    """q(k-1)."""


@dataclass(slots=True)
class ObserverResult:
    residual: Array
    """r(k) = y(k) - Ô(k) (42); zero for the first sample."""
    sigma: Array
    """σ_p(k) (34)."""
    prediction: Array
    """Ô(k+1) (41')."""


def observer_init(params: MFDSMOParams, topology: Topology) -> ObserverState:
    n = topology.n_agents
    return ObserverState(step_operator(topology.observer_matrix()), np.full(n, np.nan), np.zeros(n))


def observer_step(
    p: MFDSMOParams, s: ObserverState, y: Array, theta: Array, du: Array
) -> tuple[ObserverState, ObserverResult]:
    """One step from y(k), θ̂(k), Δu(k); the result holds r(k)."""
    # c from the params of this step (never cached: a tuner may swap them between steps)
    c = (p.lam4 - p.lam5) / p.lam5
    o_hat = s.o_hat if not math.isnan(s.o_hat.flat[0]) else y
    # (42): r(k) = y(k) - Ô(k)
    q = y - o_hat
    # (34) with (32)-(33): σ_p(k) = M [λ4 q(k-1) + λ5 Δq(k)]
    sigma = s.m @ (p.lam5 * q + (p.lam4 - p.lam5) * s.q_prev)
    # (38)/(41) as derived (D3, D7): one-step CFDL prediction plus sliding correction
    nxt = y + theta * du + c * q + p.lam6 * np.sign(sigma)
    if p.reach != 1.0:  # vanishes at the default q_r = 1 (the paper prints q_r = 0, D3)
        nxt -= (1.0 - p.reach) * (q + c * s.q_prev)
    return ObserverState(s.m, nxt, q), ObserverResult(q, sigma, nxt)


class MFDSMO:
    """Streaming MF-DSMO. ``step`` takes y(k), θ̂(k), Δu(k); its result holds r(k).

    The residual of the first sample is 0 and not ready: nothing was predicted for it.

    Examples
    --------
    >>> import numpy as np
    >>> obs = MFDSMO(MFDSMOParams(), Topology.paper())
    >>> obs.step(np.ones(3), np.full(3, 1.5), np.zeros(3)).residual.tolist()
    [0.0, 0.0, 0.0]
    >>> obs.step(np.full(3, 1.1), np.full(3, 1.5), np.zeros(3)).residual.round(6).tolist()
    [0.1, 0.1, 0.1]
    """

    def __init__(self, params: MFDSMOParams, topology: Topology) -> None:
        self.params = params
        self.topology = topology
        self.reset()

    def reset(self) -> None:
        self.state = observer_init(self.params, self.topology)

    def step(self, y: Array, theta: Array, du: Array) -> ObserverResult:
        self.state, out = observer_step(self.params, self.state, y, theta, du)
        return out


# ----- the detector: residual (42) against the threshold (7)/(68), decision (43) ----------
Params = tuple[MFDSMOParams, FDTParams]
State = tuple[ObserverState, FDTState]


def _init(params: Params, topology: Topology) -> State:
    return observer_init(params[0], topology), fdt_init(params[1])


def _step(params: Params, state: State, x: Sample) -> tuple[State, Detection]:
    obs, fdt = state
    obs, out = observer_step(params[0], obs, x.y, x.theta, x.du)
    fdt, delta = fdt_step(params[1], fdt)
    ready = x.k > 0  # nothing was predicted for the first sample
    # (43): an alarm where |r(k)| > δ(k)
    alarm = (np.abs(out.residual) > delta) & ready
    return (obs, fdt), Detection(out.residual, delta, alarm, ready)


METHODS = (
    Method(
        name="mf-dsmo",
        role="detector",
        tables=("observer", "threshold"),
        params=(MFDSMOParams, FDTParams),
        init=_init,
        step=_step,
        summary="the paper's model-free distributed sliding mode observer and adaptive threshold",
        equations="(29)-(42) residual, (7)/(68) threshold, (43) decision; D3, D7",
        knobs=(
            Knob(("monitor", "observer", "lam4"), 1e-3, 2.0),
            Knob(("monitor", "observer", "lam5"), 1e-3, 2.0),
            Knob(("monitor", "observer", "lam6"), 0.0, 0.05),
        ),
    ),
)
