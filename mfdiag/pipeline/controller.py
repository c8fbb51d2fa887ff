"""Distributed controllers: MF-DSMC (19)–(25) and the distributed MFAC baseline (66).

Both act on the distributed tracking error E_i(k) (16)–(17), which agent *i* computes from
its own output, its neighbours' outputs and, only where B_i > 0, the reference. Both run
their own PPD estimator (3) on the agent's own input/output data.

The MF-DSMC law is the paper's sliding surface (19) with Gao's reaching law in place of
σ(k+1) = σ(k) (21), solved per agent with the neighbours' outputs held at their current
values; docs/paper.md, decisions D3 and D4, says why and what changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_positive, check_range
from mfdiag.pipeline.ppd import PPDParams, PPDState, ppd_init, ppd_step
from mfdiag.pipeline.topology import Topology

__all__ = ["MFAC", "MFDSMC", "ControlResult", "MFACParams", "MFDSMCParams"]

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True, slots=True)
class MFDSMCParams:
    """MF-DSMC parameters (Section 6.1: λ1 = 1, λ2 = 0.13, λ3 = 0.002).

    Parameters
    ----------
    lam1, lam2
        Sliding surface σ(k) = λ1 E(k) + λ2 ΔE(k-1) (19), both > 0.
    lam3
        Switching gain (24) >= 0, in output units.
    reach
        Reaching rate q in (0, 1] of σ(k+1) = (1 - q) σ(k) (D3); 1 drives the surface to
        zero in one step. q = 0 would be the paper's (21) and holds σ where it is.
    u0
        The input applied at k = 0, before any data (Section 6: 0).
    ppd
        Parameters of the controller's own PPD estimator (3).
    """

    lam1: float = 1.0
    lam2: float = 0.13
    lam3: float = 0.002
    reach: float = 1.0
    u0: float = 0.0
    ppd: PPDParams = field(default_factory=PPDParams)

    def __post_init__(self) -> None:
        check_positive("lam1", self.lam1)
        check_positive("lam2", self.lam2)
        check_positive("lam3", self.lam3, allow_zero=True)
        check_range("reach", self.reach, 0.0, 1.0, open_low=True)
        if not np.isfinite(self.u0):
            raise ValueError(f"u0 must be finite, got {self.u0!r}")


@dataclass(frozen=True, kw_only=True, slots=True)
class MFACParams:
    """Distributed MFAC (66): Δu_i(k) = ξ θ̂_i / (μ + θ̂_i²) E_i(k); Section 6.1: ξ = 0.5.

    ``mu`` is the printed ``1`` of (66), Hou's λ.
    """

    xi: float = 0.5
    mu: float = 1.0
    u0: float = 0.0
    ppd: PPDParams = field(default_factory=PPDParams)

    def __post_init__(self) -> None:
        check_positive("xi", self.xi)
        check_positive("mu", self.mu)
        if not np.isfinite(self.u0):
            raise ValueError(f"u0 must be finite, got {self.u0!r}")


@dataclass(frozen=True, slots=True)
class ControlResult:
    u: Array
    """u(k), the input applied at step k."""
    du: Array
    """Δu(k) = u(k) - u(k-1)."""
    theta: Array
    """θ̂(k) used by the law."""
    error: Array
    """The distributed tracking error E(k) (16)."""


@dataclass(frozen=True, slots=True)
class _LoopState:
    ppd: PPDState
    u: Array  # u(k-1)
    du: Array  # Δu(k-1)
    e1: Array  # E(k-1)
    e2: Array  # E(k-2)
    started: bool


class _DistributedController:
    """Shared shell: PPD, input integration, error history. Subclasses give the law."""

    params: MFDSMCParams | MFACParams

    def __init__(self, params: MFDSMCParams | MFACParams, topology: Topology) -> None:
        self.params = params
        self.topology = topology
        self._diag = topology.diagonal_pinned
        self.reset()

    def reset(self) -> None:
        n = self.topology.n_agents
        z = np.zeros(n)
        self.state = _LoopState(ppd_init(self.params.ppd, n), z, z, z, z, False)

    def _law(self, s: _LoopState, e: Array, theta: Array, d_ref: float) -> Array:
        raise NotImplementedError

    def step(self, y: Array, reference: float, reference_next: float) -> ControlResult:
        """Take y(k), O_d(k) and O_d(k+1); return u(k)."""
        s = self.state
        ppd, _ = ppd_step(self.params.ppd, s.ppd, y, s.du)
        e = self.topology.distributed_error(y, reference)
        if s.started:
            du = self._law(s, e, ppd.theta, reference_next - reference)
            u = s.u + du
        else:
            # k = 0: no data yet, the initial input is applied
            u = np.full(y.shape, self.params.u0)
            du = u - s.u
        self.state = _LoopState(ppd, u, du, e, s.e1, True)
        return ControlResult(u, du, ppd.theta, e)


class MFDSMC(_DistributedController):
    """Model-free distributed sliding mode controller (19)–(25), as decided in D3–D4.

    Examples
    --------
    >>> import numpy as np
    >>> ctl = MFDSMC(MFDSMCParams(), Topology.paper())
    >>> ctl.step(np.array([-1.0, 1.0, 2.0]), 0.8, 0.8).u.tolist()
    [0.0, 0.0, 0.0]
    """

    params: MFDSMCParams

    def _law(self, s: _LoopState, e: Array, theta: Array, d_ref: float) -> Array:
        p = self.params
        # (19): σ(k) = λ1 E(k) + λ2 ΔE(k-1)
        sigma = p.lam1 * e + p.lam2 * (s.e1 - s.e2)
        # (20)+(23), D3/D4: agent i predicts E_i(k+1) = E_i(k) + B_i ΔO_d(k+1)
        #   - (d_i + B_i) θ̂_i Δu_i(k) and sets σ_i(k+1) = (1 - q) σ_i(k)
        eq = e + self.topology.pinning * d_ref + (p.lam2 / p.lam1) * (e - s.e1)
        if p.reach != 1.0:  # the reaching term vanishes at q = 1 (D3)
            eq = eq - (1.0 - p.reach) * sigma / p.lam1
        eq = eq / self._diag
        # (24), sign as derived (D4): the switching term pushes σ towards zero
        return (eq + p.lam3 * np.sign(sigma)) / theta


class MFAC(_DistributedController):
    """Distributed model-free adaptive control (66), the paper's baseline.

    Examples
    --------
    >>> import numpy as np
    >>> ctl = MFAC(MFACParams(), Topology.paper())
    >>> ctl.step(np.zeros(3), 0.8, 0.8).u.tolist()
    [0.0, 0.0, 0.0]
    """

    params: MFACParams

    def _law(self, s: _LoopState, e: Array, theta: Array, d_ref: float) -> Array:
        p = self.params
        # (66): Δu_i(k) = ξ θ̂_i(k) / (1 + θ̂_i(k)²) ε_ci(k)
        return p.xi * theta / (p.mu + theta * theta) * e
