"""The shell shared by the distributed controllers MF-DSMC (``mfdiag.pipeline.dsmc``,
(19)–(25)) and the distributed MFAC baseline (``mfdiag.pipeline.mfac``, (66)).

Both act on the distributed tracking error E_i(k) (16)–(17), which agent *i* computes from
its own output, its neighbours' outputs and, only where B_i > 0, the reference. Both run
their own PPD estimator (3) on the agent's own input/output data.

The MF-DSMC law is the paper's sliding surface (19) with Gao's reaching law in place of
σ(k+1) = σ(k) (21), solved per agent with the neighbours' outputs held at their current
values; docs/paper.md, decisions D3 and D4, says why and what changes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline.ppd import PPDParams, PPDState, ppd_init, ppd_step
from mfdiag.pipeline.registry import Method
from mfdiag.pipeline.topology import Topology

__all__ = [
    "ControlResult",
    "ControlSample",
    "Controller",
    "LoopState",
    "loop_init",
    "loop_step",
    "method_init",
    "method_step",
]

Array = NDArray[np.float64]


class LoopParams(Protocol):
    @property
    def u0(self) -> float: ...
    @property
    def ppd(self) -> PPDParams: ...


@dataclass(slots=True)
class ControlSample:
    """What a controller sees at step k: y(k), O_d(k) and O_d(k+1)."""

    y: Array
    reference: float
    reference_next: float


@dataclass(slots=True)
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
class LoopState:
    topology: Topology
    ppd: PPDState
    u: Array  # u(k-1)
    du: Array  # Δu(k-1)
    e1: Array  # E(k-1)
    e2: Array  # E(k-2)
    started: bool


#: law(params, state, E(k), θ̂(k), ΔO_d(k+1)) -> Δu(k)
Law = Callable[[Any, LoopState, Array, Array, float], Array]


def loop_init(params: LoopParams, topology: Topology) -> LoopState:
    z = np.zeros(topology.n_agents)
    return LoopState(topology, ppd_init(params.ppd, topology.n_agents), z, z, z, z, False)


def loop_step(
    p: LoopParams, s: LoopState, x: ControlSample, law: Law
) -> tuple[LoopState, ControlResult]:
    """One step: the PPD (3), the distributed error (16), Δu(k) from ``law``, u(k)."""
    ppd, _ = ppd_step(p.ppd, s.ppd, x.y, s.du)
    e = s.topology.distributed_error(x.y, x.reference)
    if s.started:
        du = law(p, s, e, ppd.theta, x.reference_next - x.reference)
        u = s.u + du
    else:
        # k = 0: no data yet, the initial input is applied
        u = np.full(x.y.shape, p.u0)
        du = u - s.u
    return LoopState(s.topology, ppd, u, du, e, s.e1, True), ControlResult(u, du, ppd.theta, e)


def method_init(params: tuple[Any], topology: Topology) -> LoopState:
    """The registry's init of a controller on this shell (its one table's params)."""
    return loop_init(params[0], topology)


def method_step(law: Law) -> Callable[[tuple[Any], LoopState, ControlSample], tuple[Any, Any]]:
    """The registry's step of a controller on this shell with ``law``."""

    def step(params: tuple[Any], state: LoopState, x: ControlSample) -> tuple[Any, Any]:
        return loop_step(params[0], state, x, law)

    return step


class Controller:
    """The stage of a registered controller: holds its state; ``params`` may be swapped
    between steps (``mfdiag.rl`` does) and the next step uses them."""

    def __init__(self, method: Method, params: Any, topology: Topology) -> None:
        self.method = method
        self.params = params
        self.topology = topology
        self.reset()

    def reset(self) -> None:
        self.state = self.method.init((self.params,), self.topology)

    def step(self, y: Array, reference: float, reference_next: float) -> ControlResult:
        """Take y(k), O_d(k) and O_d(k+1); return u(k)."""
        sample = ControlSample(y, reference, reference_next)
        self.state, out = self.method.step((self.params,), self.state, sample)
        return out
