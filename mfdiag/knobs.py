"""The tuning knobs of every target: where each tuned parameter lives in a parameter file
(:class:`mfdiag.params.Params`) and its bounds. ``mfdiag tune`` (CMA-ES, ``mfdiag.tune``)
and its DDPG mode (``mfdiag.rl``) both read them here.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from mfdiag.params import Params

__all__ = ["ALIASES", "KNOBS", "TARGETS", "Knob", "values_of", "with_values"]


@dataclass(frozen=True)
class Knob:
    """One tuned parameter: where it lives in :class:`Params`, and its bounds."""

    path: tuple[str, ...]
    low: float
    high: float
    log: bool = False

    @property
    def name(self) -> str:
        return ".".join(self.path)

    def value(self, x: float) -> float:
        """The parameter at the normalised coordinate x ∈ [0, 1]."""
        x = min(max(x, 0.0), 1.0)
        if self.log:
            return float(
                math.exp(math.log(self.low) + x * (math.log(self.high) - math.log(self.low)))
            )
        return self.low + x * (self.high - self.low)

    def coordinate(self, v: float) -> float:
        if self.log:
            return (math.log(v) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        return (v - self.low) / (self.high - self.low)


def _ppd(stage: str) -> list[Knob]:
    return [Knob((stage, "ppd", "nu"), 0.01, 2.0), Knob((stage, "ppd", "rho"), 0.01, 5.0)]


#: target: the parameters it tunes (a λ > 0 lower bound is 1e-3; a switching gain may be 0)
KNOBS: dict[str, list[Knob]] = {
    "mf-dsmc": [
        Knob(("mf_dsmc", "lam1"), 1e-3, 5.0),
        Knob(("mf_dsmc", "lam2"), 1e-3, 5.0),
        Knob(("mf_dsmc", "lam3"), 0.0, 0.05),
        *_ppd("mf_dsmc"),
    ],
    "mfac": [Knob(("mfac", "xi"), 1e-3, 2.0), *_ppd("mfac")],
    "mf-dsmo": [
        Knob(("monitor", "observer", "lam4"), 1e-3, 2.0),
        Knob(("monitor", "observer", "lam5"), 1e-3, 2.0),
        Knob(("monitor", "observer", "lam6"), 0.0, 0.05),
    ],
    "mf-dfosme": [
        Knob(("monitor", "mf_dfosme", "lam7"), 1e-3, 2.0),
        Knob(("monitor", "mf_dfosme", "lam8"), 1e-3, 2.0),
        Knob(("monitor", "mf_dfosme", "lam9"), 0.0, 0.05),
        Knob(("monitor", "mf_dfosme", "alpha"), 0.01, 1.0),
    ],
    "ref28": [
        Knob(("monitor", "ref28", "ell"), 1e-3, 2.0),
        Knob(("monitor", "ref28", "phi"), 1e-3, 5.0),
    ],
    "kf": [
        Knob(("monitor", "kf", "q_scale"), 1e-2, 1e2, log=True),
        Knob(("monitor", "kf", "r_scale"), 1e-2, 1e2, log=True),
    ],
}
TARGETS = tuple(KNOBS)
ALIASES = {"controller": "mf-dsmc", "detector": "mf-dsmo", "estimator": "mf-dfosme"}


def with_values(params: Params, knobs: Sequence[Knob], values: Sequence[float]) -> Params:
    """``params`` with each knob set to its value (raises ValueError if a stage refuses)."""
    out = params
    for knob, v in zip(knobs, values, strict=True):
        top = knob.path[0]
        if top == "monitor":
            table, key = knob.path[1], knob.path[2]
            sub = getattr(out.monitor, table)
            mon = dataclasses.replace(out.monitor, **{table: dataclasses.replace(sub, **{key: v})})
            out = dataclasses.replace(out, monitor=mon)
        else:
            from mfdiag.pipeline.controller import MFACParams, MFDSMCParams

            ctl = getattr(out, top) or (MFDSMCParams() if top == "mf_dsmc" else MFACParams())
            if len(knob.path) == 3:
                ctl = dataclasses.replace(
                    ctl, ppd=dataclasses.replace(ctl.ppd, **{knob.path[2]: v})
                )
            else:
                ctl = dataclasses.replace(ctl, **{knob.path[1]: v})
            change: dict[str, Any] = {top: ctl}
            out = dataclasses.replace(out, **change)
    return out


def values_of(params: Params, knobs: Sequence[Knob]) -> list[float]:
    """The current value of each knob in ``params`` (defaults where the file has none)."""
    from mfdiag.pipeline.controller import MFACParams, MFDSMCParams

    out = []
    for knob in knobs:
        if knob.path[0] == "monitor":
            out.append(float(getattr(getattr(params.monitor, knob.path[1]), knob.path[2])))
            continue
        top = knob.path[0]
        ctl = getattr(params, top) or (MFDSMCParams() if top == "mf_dsmc" else MFACParams())
        obj = ctl.ppd if len(knob.path) == 3 else ctl
        out.append(float(getattr(obj, knob.path[-1])))
    return out
