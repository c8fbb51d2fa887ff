"""MFAC given MF-DSMC's information: the paper's baseline (66) with the reference preview
and the normalisation of MF-DSMC's law (D4), for a fair comparison (issue 13).

MF-DSMC's law uses B_i ΔO_d(k+1) (the reference one step ahead, where agent i is pinned)
and divides by d_i + B_i, the sensitivity of E_i to Δu_i; the printed (66) has neither and
so always lags a step. With the same two, on MFAC's own parameters ([mfac] table):

    Δu_i(k) = ξ θ̂_i(k) / (μ + θ̂_i(k)²) · [E_i(k) + B_i ΔO_d(k+1)] / (d_i + B_i)   (66-fair)

With ξ = 1 and μ → 0 this is MF-DSMC's equivalent control without its surface terms.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline.controller import Controller, LoopState, method_init, method_step
from mfdiag.pipeline.mfac import METHODS as MFAC_METHODS
from mfdiag.pipeline.mfac import MFACParams, mfac_law
from mfdiag.pipeline.registry import Method
from mfdiag.pipeline.topology import Topology

__all__ = ["METHODS", "MFACFair", "mfac_fair_law"]

Array = NDArray[np.float64]


def mfac_fair_law(p: MFACParams, s: LoopState, e: Array, theta: Array, d_ref: float) -> Array:
    """Δu(k) of (66-fair) from E(k), θ̂(k) and ΔO_d(k+1)."""
    # (66) with MF-DSMC's preview B_i ΔO_d(k+1) and normalisation 1/(d_i + B_i) (D4)
    previewed = (e + s.topology.pinning * d_ref) / s.topology.diagonal_pinned
    return mfac_law(p, s, previewed, theta, d_ref)


class MFACFair(Controller):
    """MFAC with MF-DSMC's reference preview and normalisation (66-fair).

    Examples
    --------
    >>> import numpy as np
    >>> ctl = MFACFair(MFACParams(), Topology.paper())
    >>> ctl.step(np.zeros(3), 0.8, 0.8).u.tolist()
    [0.0, 0.0, 0.0]
    """

    def __init__(self, params: MFACParams, topology: Topology) -> None:
        super().__init__(METHODS[0], params, topology)


METHODS = (
    Method(
        name="mfac-fair",
        role="controller",
        tables=("mfac",),
        params=(MFACParams,),
        init=method_init,
        step=method_step(mfac_fair_law),
        summary="MFAC (66) with MF-DSMC's reference preview and normalisation (equal "
        "information), on MFAC's parameters",
        equations="(66-fair): (66) with B_i ΔO_d(k+1) and 1/(d_i + B_i) of D4; (3) PPD",
        knobs=MFAC_METHODS[0].knobs,
    ),
)
