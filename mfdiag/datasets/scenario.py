"""Scenarios and the closed-loop simulator.

Axis convention (docs/conventions.md): one step of all agents is an array of shape
``(n_agents,)``; a run is ``(n_steps, n_agents)``, step k in row k.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mfdiag._config import ConfigError, from_dict, load_toml, to_dict
from mfdiag.datasets.faults import Fault
from mfdiag.datasets.plant import PlantParams, paper_reference, plant_step
from mfdiag.pipeline.controller import MFAC, MFDSMC, MFACParams, MFDSMCParams
from mfdiag.pipeline.topology import Topology

__all__ = [
    "CONTROLLERS",
    "Scenario",
    "SimResult",
    "SimStep",
    "closed_loop",
    "load_scenario",
    "simulate",
]

Array = NDArray[np.float64]
ControllerName = Literal["mf-dsmc", "mfac"]
CONTROLLERS: tuple[ControllerName, ...] = ("mf-dsmc", "mfac")
#: a plant output beyond this (or not finite) means the closed loop has diverged
DIVERGED = 1e6


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A closed-loop experiment: topology, plant, initial outputs, horizon and fault.

    ``fault`` is one :class:`~mfdiag.datasets.faults.Fault` (None: healthy); the default is
    the paper's (67) from k = 151 on every agent as a sensor fault, y = O + F (D11).
    ``noise_std`` adds Gaussian sensor noise of that σ to y, drawn from
    ``numpy.random.default_rng(seed)``. ``period`` is the sampling period in seconds: log
    time of step k is ``k * period``. The file form is in docs/files.md.
    """

    name: str
    topology: Topology
    plant: PlantParams
    o0: tuple[float, ...]
    n_steps: int = 400
    fault: Fault | None = field(default_factory=Fault)
    noise_std: float = 0.0
    seed: int = 0
    period: float = 0.01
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
        if not (np.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"noise_std must be finite and >= 0, got {self.noise_std}")
        if not (np.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period must be finite and > 0 seconds, got {self.period}")
        if self.fault is not None:
            self.fault.mask(n)  # raises if an agent index is out of range

    @classmethod
    def paper(cls) -> Scenario:
        """Section 6: three agents on (65), ϑ = 1, β = 2, O(0) = [-1, 1, 2], K = 400, (67)."""
        return cls(
            name="paper",
            topology=Topology.paper(),
            plant=PlantParams(),
            o0=(-1.0, 1.0, 2.0),
        )

    @property
    def period_ns(self) -> int:
        return round(self.period * 1e9)

    def to_dict(self) -> dict[str, Any]:
        """The scenario as a plain dict, the inverse of :meth:`from_dict`."""
        return {
            "name": self.name,
            "n_steps": self.n_steps,
            "o0": list(self.o0),
            "noise_std": self.noise_std,
            "seed": self.seed,
            "period": self.period,
            "topology": self.topology.to_dict(),
            "plant": to_dict(self.plant),
            "fault": None if self.fault is None else to_dict(self.fault),
            "mf_dsmc": to_dict(self.mf_dsmc),
            "mfac": to_dict(self.mfac),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "scenario") -> Scenario:
        """A scenario from the table of docs/files.md; a bad key or value raises
        :class:`~mfdiag._config.ConfigError` naming it. ``fault.onset`` absent or
        ``false`` means no fault."""
        known = {"name", "n_steps", "o0", "noise_std", "seed", "period"}
        known |= {"topology", "plant", "fault", "mf_dsmc", "mfac"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown key {unknown[0]!r}; known: {sorted(known)}")
        topo = Topology.from_dict(data.get("topology", {"preset": "paper"}), f"{where}.topology")
        n = topo.n_agents
        plant = dict(data.get("plant", {}))
        for key in ("vartheta", "beta"):  # a scalar applies to every agent
            if isinstance(plant.get(key), int | float):
                plant[key] = [plant[key]] * n
        plant.setdefault("vartheta", [1.0] * n)
        plant.setdefault("beta", [2.0] * n)
        fault_table = data.get("fault", {})
        if not isinstance(fault_table, dict | type(None)):
            raise ConfigError(f"{where}.fault: expected a table, got {fault_table!r}")
        healthy = fault_table is None or fault_table.get("onset") is False
        fault = None if healthy else from_dict(Fault, fault_table, f"{where}.fault")
        if "o0" not in data:
            raise ConfigError(f"{where}: missing key 'o0' (initial output of each agent)")
        checks = {"name": str, "n_steps": int, "seed": int, "noise_std": float, "period": float}
        scalars = {
            k: _check_scalar(f"{where}.{k}", data[k], t) for k, t in checks.items() if k in data
        }
        try:
            return cls(
                name=scalars.pop("name", "scenario"),
                topology=topo,
                plant=from_dict(PlantParams, plant, f"{where}.plant"),
                o0=tuple(float(v) for v in data["o0"]),
                fault=fault,
                mf_dsmc=from_dict(MFDSMCParams, data.get("mf_dsmc", {}), f"{where}.mf_dsmc"),
                mfac=from_dict(MFACParams, data.get("mfac", {}), f"{where}.mfac"),
                **scalars,
            )
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"{where}: {exc}") from None

    def reference(self) -> Array:
        """O_d(0) … O_d(K) (one beyond the horizon, for the controller's O_d(k+1))."""
        return paper_reference(np.arange(self.n_steps + 1))


def _check_scalar(where: str, v: Any, kind: type) -> Any:
    ok = isinstance(v, kind) or (kind is float and isinstance(v, int))
    if not ok or isinstance(v, bool):
        raise ConfigError(f"{where}: expected {kind.__name__}, got {v!r}")
    return float(v) if kind is float else v


def load_scenario(path: Path | str) -> Scenario:
    """Read a scenario TOML file (docs/files.md); problems raise ConfigError naming the file."""
    p = Path(path)
    return Scenario.from_dict(load_toml(p, "scenario file"), where=str(p))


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
    """Ground truth: the fault's deviation at its entry point."""
    faulty: NDArray[np.bool_]
    """Ground truth: the fault is active."""
    theta: Array
    """The controller's PPD θ̂(k)."""


@dataclass(frozen=True, slots=True)
class SimStep:
    """One step of the closed loop, every array ``(n_agents,)``."""

    k: int
    u: Array
    y: Array
    """Measured output, noise and sensor fault included: what the monitor sees."""
    o: Array
    """True plant output O(k)."""
    reference: float
    fault: Array
    """Ground truth: the fault's deviation at its entry point (module faults)."""
    faulty: NDArray[np.bool_]
    """Ground truth: the fault is active on the agent (even where its value is 0)."""
    theta: Array


def closed_loop(scenario: Scenario, controller: ControllerName = "mf-dsmc") -> Iterator[SimStep]:
    """Run the closed loop of ``scenario`` under ``controller`` one step at a time.

    Deterministic: the only randomness is the sensor noise, from ``default_rng(seed)``.
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    topo = scenario.topology
    ctl: MFDSMC | MFAC = (
        MFDSMC(scenario.mf_dsmc, topo) if controller == "mf-dsmc" else MFAC(scenario.mfac, topo)
    )
    n = topo.n_agents
    k_n = scenario.n_steps
    ref = scenario.reference()
    # independent streams for the sensor noise and a noise-burst fault
    seeds = np.random.SeedSequence(scenario.seed).spawn(2)
    noise_rng, fault_rng = (np.random.default_rng(s) for s in seeds)
    flt = scenario.fault
    if flt is None:
        signal, faulty = np.zeros((k_n, n)), np.zeros((k_n, n), dtype=bool)
    else:
        signal, faulty = flt.signal(k_n, n, fault_rng), flt.faulty(k_n, n)
    entry = flt.entry if flt is not None else "sensor"
    kind = flt.kind if flt is not None else None
    o_k = np.asarray(scenario.o0, dtype=np.float64)
    y_last = o_k.copy()  # last measured output before a stuck sensor freezes
    for k in range(k_n):
        noise = noise_rng.normal(0.0, scenario.noise_std, n) if scenario.noise_std > 0 else 0.0
        healthy_y = o_k + noise
        if kind == "stuck":
            y_k = np.where(faulty[k], y_last, healthy_y)
        elif entry == "sensor":
            y_k = healthy_y + signal[k]
        else:
            y_k = healthy_y
        y_last = y_k
        res = ctl.step(y_k, float(ref[k]), float(ref[k + 1]))
        if entry == "actuator":
            loss = flt.magnitude if kind == "actuator_loss" and flt is not None else 0.0
            applied = np.where(faulty[k], (1.0 - loss) * res.u, res.u) + signal[k]
            truth = applied - res.u
        else:
            applied = res.u
            truth = y_k - healthy_y if kind == "stuck" else signal[k]
        yield SimStep(k, res.u, y_k, o_k, float(ref[k]), truth, faulty[k], res.theta)
        o_k = plant_step(scenario.plant, o_k, applied, signal[k] if entry == "plant" else 0.0)
        if not np.all(np.abs(o_k) < DIVERGED):
            worst = int(np.argmax(~(np.abs(o_k) < DIVERGED)))
            raise ValueError(
                f"scenario {scenario.name!r}: the closed loop under {controller} diverged at "
                f"step {k + 1} (agent {worst}: O = {o_k[worst]:.3g}); this controller's "
                "parameters do not stabilise this plant and graph (try a smaller reach)"
            )


def simulate(scenario: Scenario, controller: ControllerName = "mf-dsmc") -> SimResult:
    """The whole closed-loop run of ``scenario`` under ``controller`` as arrays."""
    steps = list(closed_loop(scenario, controller))
    u, y, o, theta = (np.array([getattr(s, f) for s in steps]) for f in ("u", "y", "o", "theta"))
    ref = np.array([s.reference for s in steps])
    fault, faulty = (np.array([getattr(s, f) for s in steps]) for f in ("fault", "faulty"))
    return SimResult(u, y, o, ref, fault, faulty, theta)
