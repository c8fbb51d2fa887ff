"""Scenarios and the closed-loop simulator.

Axis convention (docs/conventions.md): one step of all agents is an array of shape
``(n_agents,)``; a run is ``(n_steps, n_agents)``, step k in row k.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mfdiag._config import ConfigError, check_keys, from_dict, load_toml, to_dict
from mfdiag.datasets.faults import ENTRIES, Fault
from mfdiag.datasets.plant import PlantParams, paper_reference, plant_step
from mfdiag.logs import LogMeta
from mfdiag.pipeline.controller import Controller
from mfdiag.pipeline.dsmc import MFDSMCParams, effective_reach
from mfdiag.pipeline.mfac import MFACParams
from mfdiag.pipeline.registry import get, names
from mfdiag.pipeline.topology import Topology

__all__ = [
    "CONTROLLERS",
    "BatchLoop",
    "Scenario",
    "SimResult",
    "SimStep",
    "closed_loop",
    "load_scenario",
    "simulate",
]

Array = NDArray[np.float64]
#: a registered controller's name (``mfdiag methods``)
ControllerName = str
CONTROLLERS: tuple[ControllerName, ...] = names("controller")
#: a plant output beyond this (or not finite) means the closed loop has diverged
DIVERGED = 1e6
#: the longest run: its reference (64) is precomputed, 8 bytes a step
MAX_STEPS = 10**8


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
        if not 2 <= self.n_steps <= MAX_STEPS:
            raise ValueError(
                f"n_steps must be from 2 to {MAX_STEPS:,} (the reference is built whole: "
                f"{MAX_STEPS * 8 / 2**30:.1f} GiB at most), got {self.n_steps:,}"
            )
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

    def log_meta(self, controller: str) -> LogMeta:
        """What a log of this scenario's run under ``controller`` says of it."""
        n = self.topology.n_agents
        reach = effective_reach(self.mf_dsmc, self.topology) if controller == "mf-dsmc" else None
        return LogMeta(self.to_dict(), controller, self.seed, self.period_ns, n, reach)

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
        :class:`~mfdiag._config.ConfigError` naming it. ``fault.onset = false`` means no
        fault; without a ``[fault]`` table the paper's fault (67) applies (docs/files.md)."""
        known = {"name", "n_steps", "o0", "noise_std", "seed", "period"}
        known |= {"topology", "plant", "fault", "mf_dsmc", "mfac"}
        check_keys(data, sorted(known), where)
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

    The batch of one of :class:`BatchLoop`; raises ValueError if the loop diverges.
    """
    loop = BatchLoop([scenario], controller)
    for s in loop:
        if loop.diverged_at[0] >= 0:
            o = s.o[0]
            worst = int(np.argmax(~(np.abs(o) < DIVERGED)))
            raise ValueError(
                f"scenario {scenario.name!r}: the closed loop under {controller} diverged at "
                f"step {s.k} (agent {worst}: O = {o[worst]:.3g}); this controller's "
                "parameters do not stabilise this plant and graph (try a smaller reach)"
            )
        yield SimStep(s.k, s.u[0], s.y[0], s.o[0], s.reference, s.fault[0], s.faulty[0], s.theta[0])


def _same(a: object, b: object) -> bool:
    return a is b or a == b


def _stream(seed: int, which: int) -> np.random.Generator:
    """A run's independent streams: 0 its sensor noise, 1 its noise-burst fault."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[which])


class BatchLoop:
    """B closed loops at once, as arrays ``(B, N)`` (a batch axis before the agent axis).

    The scenarios must share topology, plant, horizon, period and controller parameters;
    they may differ in initial outputs, fault, noise σ and seed. Each scenario's noise and
    fault streams come from its own ``SeedSequence(seed)``, drawn whole before the loop, so
    a scenario's run does not depend on the batch it is in: row b equals the batch of one.

    Iterating yields one :class:`SimStep` of arrays ``(B, N)`` per step. A run whose output
    leaves ±``DIVERGED`` is marked in ``diverged_at`` (the step, else -1) and its row is
    held at zero from then on, so it cannot disturb the other rows (each row only sees its
    own agents).
    """

    def __init__(self, scenarios: Sequence[Scenario], controller: ControllerName = "mf-dsmc"):
        self.method = get("controller", controller)  # ValueError naming the known ones
        if not scenarios:
            raise ValueError("a batch needs at least one scenario")
        first = scenarios[0]
        shared = ("plant", "n_steps", "period", "mf_dsmc", "mfac")
        for sc in scenarios[1:]:
            diff = [f for f in shared if not _same(getattr(sc, f), getattr(first, f))]
            if (
                sc.topology is not first.topology
                and sc.topology.to_dict() != first.topology.to_dict()
            ):
                diff.append("topology")
            if diff:
                raise ValueError(f"scenario {sc.name!r} differs from {first.name!r} in {diff}")
        self.scenarios = list(scenarios)
        self.controller = controller
        self.diverged_at = np.full(len(scenarios), -1, dtype=np.int64)

    def __iter__(self) -> Iterator[SimStep]:
        scs, first = self.scenarios, self.scenarios[0]
        topo = first.topology
        # the controller's parameters: the scenario's table of the same name
        ctl = Controller(self.method, getattr(first, self.method.tables[0]), topo)
        self.ctl = ctl  # a tuner may change ctl.params between steps (mfdiag.rl)
        n, k_n = topo.n_agents, first.n_steps
        ref = first.reference()
        # A grid repeats seeds and faults across its runs: each distinct stream is drawn
        # once per batch, into a table, and each step gathers the rows its runs need.
        # normal(0, σ) is 0 + σ·z, so one standard-normal draw per seed serves every σ.
        seeds = sorted({sc.seed for sc in scs if sc.noise_std > 0})
        z = np.zeros((len(seeds) + 1, k_n, n))  # row 0: no noise
        for j, seed in enumerate(seeds, start=1):
            z[j] = _stream(seed, 0).standard_normal((k_n, n))
        row_of = {seed: j for j, seed in enumerate(seeds, start=1)}
        seed_row = np.array([row_of[sc.seed] if sc.noise_std > 0 else 0 for sc in scs])
        sigma = np.repeat(np.array([[sc.noise_std] for sc in scs]), n, axis=1)
        keys = list(dict.fromkeys(
            (sc.fault, sc.seed if sc.fault.kind == "noise_burst" else 0)
            for sc in scs if sc.fault is not None
        ))  # fmt: skip
        draws = np.zeros((len(keys) + 1, k_n, n))  # row 0: no fault
        active = np.zeros((len(keys) + 1, k_n, n), dtype=bool)
        entry = np.zeros((len(keys) + 1, 5))  # sensor, actuator, plant, stuck, loss
        for j, (f, seed) in enumerate(keys, start=1):
            draws[j] = f.signal(k_n, n, _stream(seed, 1) if f.kind == "noise_burst" else None)
            active[j] = f.faulty(k_n, n)
            entry[j, ENTRIES.index(f.entry)] = 1.0
            entry[j, 3] = f.kind == "stuck"
            entry[j, 4] = f.magnitude if f.kind == "actuator_loss" else 0.0
        index = {key: j for j, key in enumerate(keys, start=1)}
        fault_row = np.array([
            0 if sc.fault is None
            else index[(sc.fault, sc.seed if sc.fault.kind == "noise_burst" else 0)]
            for sc in scs
        ])  # fmt: skip
        # per-run masks, full (B, N) (same-shape operations are faster than broadcasting)
        sensor, actuator, plant, stuck_f, loss = (
            np.repeat(entry[fault_row, c : c + 1], n, axis=1) for c in range(5)
        )
        stuck = stuck_f > 0
        keep, act_mask = 1.0 - loss, actuator > 0
        o_k = np.array([sc.o0 for sc in scs], dtype=np.float64)
        y_last = o_k.copy()  # last measured output before a stuck sensor freezes
        # skip the masks no run of this batch needs (the result is the same)
        any_stuck, any_act, any_plant = bool(stuck.any()), bool(actuator.any()), bool(plant.any())
        any_loss, any_noise = bool(loss.any()), bool(seeds)
        for k in range(k_n):
            signal_k, faulty_k = draws[fault_row, k], active[fault_row, k]
            healthy_y = o_k + sigma * z[seed_row, k] if any_noise else o_k
            y_k = healthy_y + sensor * signal_k
            if any_stuck:
                y_k = np.where(stuck & faulty_k, y_last, y_k)
                y_last = y_k
            res = ctl.step(y_k, float(ref[k]), float(ref[k + 1]))
            applied, truth = res.u, signal_k
            if any_loss:
                applied = np.where(faulty_k, keep * res.u, res.u)
            if any_act:
                applied = applied + actuator * signal_k
                truth = np.where(act_mask, applied - res.u, truth)
            if any_stuck:  # the deviation at the entry point; else the signal itself
                truth = np.where(stuck, y_k - healthy_y, truth)
            yield SimStep(k, res.u, y_k, o_k, float(ref[k]), truth, faulty_k, res.theta)
            o_k = plant_step(first.plant, o_k, applied, plant * signal_k if any_plant else 0.0)
            if not np.abs(o_k).max() < DIVERGED:  # then find the rows
                bad = ~(np.abs(o_k) < DIVERGED).all(axis=1)
                new = bad & (self.diverged_at < 0)
                self.diverged_at[new] = k + 1
                o_k[bad] = 0.0


def simulate(scenario: Scenario, controller: ControllerName = "mf-dsmc") -> SimResult:
    """The whole closed-loop run of ``scenario`` under ``controller`` as arrays."""
    steps = list(closed_loop(scenario, controller))
    u, y, o, theta = (np.array([getattr(s, f) for s in steps]) for f in ("u", "y", "o", "theta"))
    ref = np.array([s.reference for s in steps])
    fault, faulty = (np.array([getattr(s, f) for s in steps]) for f in ("fault", "faulty"))
    return SimResult(u, y, o, ref, fault, faulty, theta)
