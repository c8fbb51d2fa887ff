"""The paper's baseline controller: distributed model-free adaptive control (66).

It acts on the distributed tracking error E_i(k) (16)–(17) with its own PPD estimator (3)
(the shell in :mod:`mfdiag.pipeline.controller`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_positive
from mfdiag.pipeline.controller import Controller, LoopState, method_init, method_step
from mfdiag.pipeline.ppd import PPDParams
from mfdiag.pipeline.registry import Knob, Method
from mfdiag.pipeline.topology import Topology

__all__ = ["METHODS", "MFAC", "MFACParams", "mfac_law"]

Array = NDArray[np.float64]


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


def mfac_law(p: MFACParams, s: LoopState, e: Array, theta: Array, d_ref: float) -> Array:
    """Δu(k) of the distributed MFAC from E(k) and θ̂(k)."""
    # (66): Δu_i(k) = ξ θ̂_i(k) / (1 + θ̂_i(k)²) ε_ci(k)
    return p.xi * theta / (p.mu + theta * theta) * e


class MFAC(Controller):
    """Distributed model-free adaptive control (66), the paper's baseline.

    Examples
    --------
    >>> import numpy as np
    >>> ctl = MFAC(MFACParams(), Topology.paper())
    >>> ctl.step(np.zeros(3), 0.8, 0.8).u.tolist()
    [0.0, 0.0, 0.0]
    """

    def __init__(self, params: MFACParams, topology: Topology) -> None:
        super().__init__(METHODS[0], params, topology)


METHODS = (
    Method(
        name="mfac",
        role="controller",
        tables=("mfac",),
        params=(MFACParams,),
        init=method_init,
        step=method_step(mfac_law),
        summary="the paper's baseline: distributed model-free adaptive control",
        equations="(16)-(17) distributed error, (66) law, (3) PPD",
        knobs=(
            Knob(("mfac", "xi"), 1e-3, 2.0),
            # μ, Hou's λ: MFAC's own weight on Δu (equal tuning, issue 13)
            Knob(("mfac", "mu"), 1e-3, 10.0, log=True),
            Knob(("mfac", "ppd", "nu"), 0.01, 2.0),
            Knob(("mfac", "ppd", "rho"), 0.01, 5.0),
        ),
    ),
)
