"""MF-DSMC, the paper's model-free distributed sliding mode controller (19)–(25).

It acts on the distributed tracking error E_i(k) (16)–(17), which agent *i* computes from
its own output, its neighbours' outputs and, only where B_i > 0, the reference, with its
own PPD estimator (3) (the shell in :mod:`mfdiag.pipeline.controller`). The law is the
paper's sliding surface (19) with Gao's reaching law in place of σ(k+1) = σ(k) (21),
solved per agent with the neighbours' outputs held at their current values; docs/paper.md,
decisions D3 and D4, says why and what changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_positive, check_range
from mfdiag.pipeline.controller import Controller, LoopState, method_init, method_step
from mfdiag.pipeline.ppd import PPDParams
from mfdiag.pipeline.registry import Knob, Method
from mfdiag.pipeline.topology import Topology

__all__ = ["METHODS", "MFDSMC", "MFDSMCParams", "auto_reach", "dsmc_law", "effective_reach"]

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
        zero in one step. 0 (the default): the graph's own, :func:`auto_reach` (D14). (The
        paper's (21), σ(k+1) = σ(k), is no rate here: it holds σ where it is.)
    u0
        The input applied at k = 0, before any data (Section 6: 0).
    ppd
        Parameters of the controller's own PPD estimator (3).
    """

    lam1: float = 1.0
    lam2: float = 0.13
    lam3: float = 0.002
    reach: float = 0.0
    u0: float = 0.0
    ppd: PPDParams = field(default_factory=PPDParams)

    def __post_init__(self) -> None:
        check_positive("lam1", self.lam1)
        check_positive("lam2", self.lam2)
        check_positive("lam3", self.lam3, allow_zero=True)
        check_range("reach", self.reach, 0.0, 1.0, open_low=False)
        if not np.isfinite(self.u0):
            raise ValueError(f"u0 must be finite, got {self.u0!r}")


#: the default reach keeps q ρ(D⁻¹ L_B) at or below this (D14): a gain margin of 2 / 1.5,
#: so the loop's fastest mode stays stable while θ̂ underestimates θ by up to a quarter
REACH_MARGIN = 1.5


def auto_reach(topology: Topology) -> float:
    """The default reach of MF-DSMC on ``topology`` (D14): q = min(1, 1.5 / ρ(D⁻¹ L_B)).

    Each agent sets its own E_i(k+1) to (1 - q) σ-worth of zero holding its neighbours
    still; all of them moving at once give E(k+1) ≈ (I - q L_B D⁻¹ Θ Θ̂⁻¹) E(k), which is
    stable only while q ρ(D⁻¹ L_B) θ/θ̂ < 2. On the paper's graph ρ = 1.5 and q = 1 (the
    paper's law); on bipartite graphs ρ → 2 and q → 0.75.

    >>> auto_reach(Topology.paper()), round(auto_reach(Topology.ring(10)), 3)
    (1.0, 0.76)
    """
    return min(1.0, REACH_MARGIN / topology.pinned_radius)


def effective_reach(p: MFDSMCParams, topology: Topology) -> float:
    """The reach MF-DSMC runs with: ``p.reach``, or :func:`auto_reach` for 0."""
    return p.reach if p.reach > 0.0 else auto_reach(topology)


def dsmc_law(p: MFDSMCParams, s: LoopState, e: Array, theta: Array, d_ref: float) -> Array:
    """Δu(k) of MF-DSMC from E(k), θ̂(k) and ΔO_d(k+1)."""
    q = effective_reach(p, s.topology)
    # (19): σ(k) = λ1 E(k) + λ2 ΔE(k-1)
    sigma = p.lam1 * e + p.lam2 * (s.e1 - s.e2)
    # (20)+(23), D3/D4: agent i predicts E_i(k+1) = E_i(k) + B_i ΔO_d(k+1)
    #   - (d_i + B_i) θ̂_i Δu_i(k) and sets σ_i(k+1) = (1 - q) σ_i(k)
    eq = e + s.topology.pinning * d_ref + (p.lam2 / p.lam1) * (e - s.e1)
    if q != 1.0:  # the reaching term vanishes at q = 1 (D3)
        eq = eq - (1.0 - q) * sigma / p.lam1
    eq = eq / s.topology.diagonal_pinned
    # (24), sign as derived (D4): the switching term pushes σ towards zero
    return (eq + p.lam3 * np.sign(sigma)) / theta


class MFDSMC(Controller):
    """Model-free distributed sliding mode controller (19)–(25), as decided in D3–D4.

    Examples
    --------
    >>> import numpy as np
    >>> ctl = MFDSMC(MFDSMCParams(), Topology.paper())
    >>> ctl.step(np.array([-1.0, 1.0, 2.0]), 0.8, 0.8).u.tolist()
    [0.0, 0.0, 0.0]
    """

    def __init__(self, params: MFDSMCParams, topology: Topology) -> None:
        super().__init__(METHODS[0], params, topology)


METHODS = (
    Method(
        name="mf-dsmc",
        role="controller",
        tables=("mf_dsmc",),
        params=(MFDSMCParams,),
        init=method_init,
        step=method_step(dsmc_law),
        summary="the paper's model-free distributed sliding mode controller",
        equations="(16)-(17) distributed error, (19) surface, (20)-(25) law, (3) PPD; D3, D4",
        knobs=(
            Knob(("mf_dsmc", "lam1"), 1e-3, 5.0),
            Knob(("mf_dsmc", "lam2"), 1e-3, 5.0),
            Knob(("mf_dsmc", "lam3"), 0.0, 0.05),
            Knob(("mf_dsmc", "ppd", "nu"), 0.01, 2.0),
            Knob(("mf_dsmc", "ppd", "rho"), 0.01, 5.0),
        ),
    ),
)
