"""Scenarios and the closed-loop simulator.

Axis convention (docs/conventions.md): one step of all agents is an array of shape
``(n_agents,)``; a run is ``(n_steps, n_agents)``, step k in row k.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from mfdiag.datasets.plant import PlantParams, paper_fault, paper_reference, plant_step
from mfdiag.pipeline.controller import MFAC, MFDSMC, MFACParams, MFDSMCParams
from mfdiag.pipeline.topology import Topology

__all__ = ["CONTROLLERS", "Scenario", "SimResult", "simulate"]

Array = NDArray[np.float64]
FaultEntry = Literal["sensor", "plant"]
ControllerName = Literal["mf-dsmc", "mfac"]
CONTROLLERS: tuple[ControllerName, ...] = ("mf-dsmc", "mfac")


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A closed-loop experiment: topology, plant, initial outputs, horizon and fault.

    The fault is (67) from ``fault_onset`` on every agent listed in ``fault_agents``
    (all agents when empty), entering at ``fault_entry``: ``"sensor"`` adds it to the
    measured output (y = O + F), ``"plant"`` inside the recursion as (62) prints it (D11).
    """

    name: str
    topology: Topology
    plant: PlantParams
    o0: tuple[float, ...]
    n_steps: int = 400
    fault_onset: int | None = 151
    fault_entry: FaultEntry = "sensor"
    fault_agents: tuple[int, ...] = ()
    mf_dsmc: MFDSMCParams = field(default_factory=MFDSMCParams)
    mfac: MFACParams = field(default_factory=MFACParams)

    def __post_init__(self) -> None:
        n = self.topology.n_agents
        if self.plant.n_agents != n or len(self.o0) != n:
            raise ValueError(
                f"scenario {self.name!r}: topology has {n} agents, plant "
                f"{self.plant.n_agents}, o0 {len(self.o0)}"
            )
        if self.n_steps < 2:
            raise ValueError(f"n_steps must be >= 2, got {self.n_steps}")
        if self.fault_entry not in ("sensor", "plant"):
            raise ValueError(f"fault_entry must be 'sensor' or 'plant', got {self.fault_entry!r}")
        if self.fault_onset is not None and self.fault_onset < 1:
            raise ValueError(f"fault_onset must be >= 1 or None, got {self.fault_onset}")
        if any(not 0 <= a < n for a in self.fault_agents):
            raise ValueError(
                f"fault_agents must be agent indices in [0, {n}), got {self.fault_agents}"
            )

    @classmethod
    def paper(cls) -> Scenario:
        """Section 6: three agents on (65), ϑ = 1, β = 2, O(0) = [-1, 1, 2], K = 400, (67)."""
        return cls(
            name="paper",
            topology=Topology.paper(),
            plant=PlantParams(),
            o0=(-1.0, 1.0, 2.0),
        )

    def reference(self) -> Array:
        """O_d(0) … O_d(K) (one beyond the horizon, for the controller's O_d(k+1))."""
        return paper_reference(np.arange(self.n_steps + 1))

    def fault(self) -> Array:
        """True fault F(k), shape (n_steps, n_agents)."""
        n = self.topology.n_agents
        f = np.zeros((self.n_steps, n))
        if self.fault_onset is not None:
            agents = list(self.fault_agents) if self.fault_agents else list(range(n))
            f[:, agents] = paper_fault(self.n_steps, self.fault_onset)[:, None]
        return f


@dataclass(frozen=True, slots=True)
class SimResult:
    """One closed-loop run; every array is (n_steps, n_agents) except ``reference``."""

    u: Array
    y: Array
    """Measured output: what the monitor sees."""
    o: Array
    """True plant output O(k), for tracking errors."""
    reference: Array
    """O_d(k), shape (n_steps,)."""
    fault: Array
    """Ground truth F(k)."""
    theta: Array
    """The controller's PPD θ̂(k)."""


def simulate(scenario: Scenario, controller: ControllerName = "mf-dsmc") -> SimResult:
    """Run the closed loop of ``scenario`` under ``controller``; deterministic."""
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    topo = scenario.topology
    ctl: MFDSMC | MFAC = (
        MFDSMC(scenario.mf_dsmc, topo) if controller == "mf-dsmc" else MFAC(scenario.mfac, topo)
    )
    k_n, n = scenario.n_steps, topo.n_agents
    ref = scenario.reference()
    fault = scenario.fault()
    sensor = scenario.fault_entry == "sensor"
    u = np.zeros((k_n, n))
    y = np.zeros((k_n, n))
    o = np.zeros((k_n, n))
    theta = np.zeros((k_n, n))
    o_k = np.asarray(scenario.o0, dtype=np.float64)
    for k in range(k_n):
        o[k] = o_k
        y[k] = o_k + fault[k] if sensor else o_k
        res = ctl.step(y[k], float(ref[k]), float(ref[k + 1]))
        u[k] = res.u
        theta[k] = res.theta
        o_k = plant_step(scenario.plant, o_k, res.u, 0.0 if sensor else fault[k])
    return SimResult(u, y, o, ref[:k_n], fault, theta)
