"""The tuning knobs of every target, from the methods registry: where each tuned parameter
lives in a parameter file (:class:`mfdiag.params.Params`) and its bounds. ``mfdiag tune``
(CMA-ES, ``mfdiag.tune``) and its DDPG mode (``mfdiag.rl``) both read them here.

A target is a registered method with knobs (its :attr:`~mfdiag.pipeline.registry.Method.knobs`);
its role says what tuning minimises (module docstring of ``mfdiag.tune``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from mfdiag.params import Params
from mfdiag.pipeline.monitor import MonitorParams
from mfdiag.pipeline.registry import Knob, Method, Role, methods, names

__all__ = [
    "ALIASES",
    "KNOBS",
    "ROLE",
    "TARGETS",
    "Knob",
    "monitor_roles",
    "values_of",
    "with_values",
]

#: target: the parameters it tunes (a λ > 0 lower bound is 1e-3; a switching gain may be 0)
KNOBS: dict[str, list[Knob]] = {m.name: list(m.knobs) for m in methods() if m.knobs}
TARGETS = tuple(KNOBS)
#: target: its role
ROLE: dict[str, Role] = {m.name: m.role for m in methods() if m.knobs}
ALIASES = {"controller": "mf-dsmc", "detector": "mf-dsmo", "estimator": "mf-dfosme"}


def monitor_roles(mp: MonitorParams, target: str) -> MonitorParams:
    """``mp`` set up to tune ``target``: a detector target as the detector; an estimator
    target as the estimator, with the detector of its own engine where there is one (one
    state, stepped once), else the paper's."""
    if ROLE[target] == "detector":
        return dataclasses.replace(mp, detector=target)
    det = target if target in names("detector") else MonitorParams().detector
    return dataclasses.replace(mp, estimator=target, detector=det)


def _controller(table: str) -> Method:
    return next(m for m in methods("controller") if m.tables == (table,))


def _controller_params(params: Params, table: str) -> Any:
    """The controller parameters of ``table`` in ``params`` (its defaults if the file has none)."""
    return getattr(params, table) or _controller(table).params[0]()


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
            ctl = _controller_params(out, top)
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
    out = []
    for knob in knobs:
        if knob.path[0] == "monitor":
            out.append(float(getattr(getattr(params.monitor, knob.path[1]), knob.path[2])))
            continue
        ctl = _controller_params(params, knob.path[0])
        obj = ctl.ppd if len(knob.path) == 3 else ctl
        out.append(float(getattr(obj, knob.path[-1])))
    return out
