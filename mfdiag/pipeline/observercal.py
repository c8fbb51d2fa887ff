"""MF-DSMO with a calibrated threshold: the ablation of the paper's fixed threshold (7)/(68).

The residual is MF-DSMO's r(k) = y(k) - Ô(k) of (29)-(42) (:mod:`mfdiag.pipeline.observer`),
unchanged. The paper compares it with δ(k) of (7)/(68), whose floor 0.05 is the same for
every system and noise level. Here it is compared with one level h for all agents (δ is
common to the agents in the paper too), set from normal operation as LFD's h and the
Kalman filter's gate are: the level |r| exceeds with probability ``far`` on fault-free
data (:func:`mfdiag.pipeline.tail.threshold_for`), every agent pooled. So the scorecard
can tell how much of MF-DSMO's result is its threshold and how much its residual.

With a calibration (``mfdiag calibrate`` and the scorecard: :func:`calibrate_level` on the
residuals of separate fault-free runs) the detector is ready from step ``skip``; without
one it learns h online from |r(k)| over the ``warmup`` steps after ``skip`` and is not
ready until then.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_fraction, check_positive
from mfdiag.pipeline.observer import MFDSMOParams, ObserverState, observer_init, observer_step
from mfdiag.pipeline.registry import Detection, Method, Sample
from mfdiag.pipeline.tail import threshold_for
from mfdiag.pipeline.topology import Topology

__all__ = ["METHODS", "MFDSMOCalParams", "calibrate_level"]

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True, slots=True)
class MFDSMOCalParams:
    """Parameters of the calibrated threshold.

    Parameters
    ----------
    far
        Requested per-sample false-alarm probability of h.
    skip
        Steps left out at the start of every run (the observer's start-up).
    warmup
        Without a calibration: steps after ``skip`` whose |r| set h online (140: the
        paper's fault-free steps 10-149, as LFD's).
    level
        A calibration, h (0: none, learn it online).
    """

    far: float = 0.001
    skip: int = 10
    warmup: int = 140
    level: float = 0.0

    def __post_init__(self) -> None:
        check_fraction("far", self.far)
        if not (isinstance(self.skip, int) and self.skip >= 1):
            raise ValueError(f"skip must be an integer >= 1, got {self.skip!r}")
        if not (isinstance(self.warmup, int) and self.warmup >= 1):
            raise ValueError(f"warmup must be an integer >= 1, got {self.warmup!r}")
        check_positive("level", self.level, allow_zero=True)


@dataclass(eq=False, slots=True)
class _State:
    observer: ObserverState
    level: float
    """h in force (0 until known)."""
    warm: list[Array]
    """|r(k)| of the online warm-up."""


Params = tuple[MFDSMOParams, MFDSMOCalParams]


def _init(params: Params, topology: Topology) -> _State:
    return _State(observer_init(params[0], topology), params[1].level, [])


def _step(params: Params, state: _State, x: Sample) -> tuple[_State, Detection]:
    p = params[1]
    state.observer, out = observer_step(params[0], state.observer, x.y, x.theta, x.du)
    r = out.residual
    if not state.level and x.k >= p.skip:
        state.warm.append(np.abs(r))
        if len(state.warm) == p.warmup:  # ready from the next step
            state.level = _level(np.concatenate(state.warm), p.far)
            state.warm = []
        r = np.zeros_like(r)
        return state, Detection(r, 0.0, np.zeros(r.shape, dtype=bool), False)
    ready = bool(state.level) and x.k >= p.skip
    alarm = (np.abs(r) > state.level) & ready
    return state, Detection(r, state.level, alarm, ready)


def _level(values: Array, far: float) -> float:
    return max(threshold_for(values, far), 1e-12)


def calibrate_level(residuals: Sequence[Array], params: MFDSMOCalParams) -> MFDSMOCalParams:
    """``params`` with h learnt from MF-DSMO's residuals r(k) (K, N) on fault-free runs
    (:func:`mfdiag.calibrate.calibrate_monitor` runs the observer): |r(k)| for k >=
    ``skip`` of every run and agent, pooled."""
    values = [np.abs(r[params.skip :]).ravel() for r in residuals]
    if sum(map(len, values)) < 20:
        raise ValueError(f"MF-DSMO's level needs at least 20 samples after step {params.skip}")
    return replace(params, level=_level(np.concatenate(values), params.far))


METHODS = (
    Method(
        name="mf-dsmo-cal",
        role="detector",
        tables=("observer", "mf_dsmo_cal"),
        params=(MFDSMOParams, MFDSMOCalParams),
        init=_init,
        step=_step,
        summary="ablation: MF-DSMO's residual against a level calibrated on normal operation",
        equations="(29)-(42) residual, (43) against h for far on fault-free data",
        per_step=False,
        calibrated=lambda p: p[1].level > 0,
    ),
)
