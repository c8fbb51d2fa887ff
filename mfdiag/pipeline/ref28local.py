"""The [28] baseline on each agent's own error, for a fair comparison (issue 13).

The printed (69) multiplies the distributed error ε_F = (M Q)(k), M = L + I (D6): its
stable gain ℓ is capped by M's largest eigenvalue, so on the paper graph [28] can only
move slowly. Here each agent uses its own error Q_i(k) of (52'), on [28]'s parameters
([ref28] table):

    F̂(k) = F̂(k-1) + ℓ θ̂(k)² / (φ + θ̂(k)) Q(k)                         (69-local)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline.estimator import EstimatorState, estimator_init, method_step
from mfdiag.pipeline.ref28 import METHODS as REF28_METHODS
from mfdiag.pipeline.ref28 import Ref28Params, ref28_gain
from mfdiag.pipeline.registry import Method

__all__ = ["METHODS"]

Array = NDArray[np.float64]


def _update(p: Ref28Params, s: EstimatorState, q: Array, theta: Array) -> tuple[Array, Any]:
    # (69-local): (69') on the agent's own Q(k), not the distributed (M Q)(k)
    return s.f_hat + ref28_gain(p, theta) * q, None


METHODS = (
    Method(
        name="ref28-local",
        role="estimator",
        tables=("ref28",),
        params=(Ref28Params,),
        init=lambda params, topology: estimator_init(topology),
        step=method_step(_update),
        summary="the [28] baseline on each agent's own error (equal information), on "
        "[28]'s parameters",
        equations="(47')/(52') output model, (69-local) update",
        knobs=REF28_METHODS[0].knobs,
        uses_graph=False,
    ),
)
