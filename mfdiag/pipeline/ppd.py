"""Pseudo partial derivative (PPD) estimator of the CFDL data model, equation (3).

Vectorized over agents. At step k the estimator receives the measured output y(k) and
the previous input increment Δu(k-1) = u(k-1) - u(k-2), and returns θ̂(k), which the
controller and the observer use to predict ΔO(k+1) = θ̂(k) Δu(k) (4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_positive

__all__ = ["PPD", "PPDParams", "PPDResult", "PPDState", "ppd_init", "ppd_step"]

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True, slots=True)
class PPDParams:
    """Parameters of (3) and of the standard MFAC reset.

    Parameters
    ----------
    nu, rho
        Step size ν > 0 and regularisation ρ > 0 of (3). Section 6: ν = ρ = 1.
    theta0
        θ̂(0), non-zero; its sign is the one the estimate must keep. Section 6: 1.5.
    eps
        Reset level ε >= 0: θ̂(k) goes back to θ̂(0) when |θ̂(k)| <= ε, when
        |Δu(k-1)| <= ε, or when the sign of θ̂(k) differs from that of θ̂(0).
    """

    nu: float = 1.0
    rho: float = 1.0
    theta0: float = 1.5
    eps: float = 1e-5

    def __post_init__(self) -> None:
        check_positive("nu", self.nu)
        check_positive("rho", self.rho)
        check_positive("eps", self.eps, allow_zero=True)
        if not np.isfinite(self.theta0) or self.theta0 == 0:
            raise ValueError(f"theta0 must be finite and non-zero, got {self.theta0!r}")
        if abs(self.theta0) <= self.eps:
            raise ValueError(f"|theta0| must exceed eps, got theta0={self.theta0!r}")


@dataclass(frozen=True, slots=True)
class PPDState:
    theta: Array
    """θ̂(k-1) before the step, θ̂(k) after it."""
    y_prev: Array
    """y(k-1); NaN before the first sample."""


@dataclass(slots=True)
class PPDResult:
    theta: Array
    """θ̂(k)."""
    reset: NDArray[np.bool_]
    """Where θ̂(k) was reset to θ̂(0) at this step."""


def ppd_init(params: PPDParams, n_agents: int) -> PPDState:
    return PPDState(np.full(n_agents, params.theta0), np.full(n_agents, np.nan))


def ppd_step(
    params: PPDParams, state: PPDState, y: Array, du_prev: Array
) -> tuple[PPDState, PPDResult]:
    """One step of (3) with the MFAC reset; the new state holds θ̂(k)."""
    th = state.theta
    if math.isnan(state.y_prev.flat[0]):
        th = np.broadcast_to(th, np.shape(y)).copy()  # a batch (B, N) gets one θ̂ per run
        return PPDState(th, y), PPDResult(th, np.zeros(th.shape, dtype=bool))
    dy = y - state.y_prev
    # (3): θ̂(k) = θ̂(k-1) + ν Δu(k-1) / (ρ + Δu(k-1)²) · [ΔO(k) - θ̂(k-1) Δu(k-1)]
    new = th + params.nu * du_prev / (params.rho + du_prev * du_prev) * (dy - th * du_prev)
    # reset unless |θ̂| > ε with the sign of θ̂(0), and |Δu(k-1)| > ε; as two comparisons
    # (new · sign θ̂(0) > ε covers both conditions on θ̂), NaN resets
    keep = (new * math.copysign(1.0, params.theta0) > params.eps) & (np.abs(du_prev) > params.eps)
    theta = np.where(keep, new, params.theta0)
    return PPDState(theta, y), PPDResult(theta, ~keep)


class PPD:
    """Streaming PPD estimator.

    Examples
    --------
    >>> import numpy as np
    >>> est = PPD(PPDParams(), n_agents=2)
    >>> est.step(np.array([0.0, 0.0]), np.zeros(2)).theta.tolist()
    [1.5, 1.5]
    >>> res = est.step(np.array([0.2, 0.2]), np.array([0.1, 0.0]))
    >>> res.theta.round(4).tolist(), res.reset.tolist()
    ([1.505, 1.5], [False, True])
    """

    def __init__(self, params: PPDParams, n_agents: int) -> None:
        self.params = params
        self.n_agents = n_agents
        self.reset()

    def reset(self) -> None:
        self.state = ppd_init(self.params, self.n_agents)

    def step(self, y: Array, du_prev: Array) -> PPDResult:
        """Take y(k) and Δu(k-1); the result holds θ̂(k)."""
        self.state, out = ppd_step(self.params, self.state, y, du_prev)
        return out
