"""The methods registry: every controller, detector and estimator declares itself once.

A method module (any module of :mod:`mfdiag.pipeline`) holds a tuple ``METHODS`` of
:class:`Method` declarations: name, role, the parameter tables it reads, its pure
``init(params, topology) -> state`` and ``step(params, state, sample) -> (state, result)``,
how its result reads as the role's output, its tuning knobs and its equations. The monitor,
parameter files, ``tune``, ``rl``, ``score``, the CLI's checks of its choices, and ``mfdiag
methods`` all read the declarations here; adding a method is one new module plus its tests
(docs/conventions.md).

``params`` passed to ``init`` and ``step`` is a tuple with one frozen dataclass per table in
``Method.tables``, taken from the parameter file at every step, so a tuner that swaps
parameters on a running stage reaches the very next step (nothing derived from them may be
cached without the values it was derived from).

Examples
--------
>>> [m.name for m in methods("detector")]
['mf-dsmo', 'mf-dsmo-cal', 'kf', 'lfd']
>>> get("estimator", "ref28").tables
('ref28',)
"""

from __future__ import annotations

import importlib
import math
import pkgutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields, is_dataclass
from functools import cache
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ROLES",
    "Detection",
    "Knob",
    "Method",
    "Role",
    "Sample",
    "Uncalibrable",
    "describe",
    "get",
    "loads",
    "methods",
    "names",
    "rank",
]

Array = NDArray[np.float64]
Role = Literal["controller", "detector", "estimator"]
ROLES: tuple[Role, ...] = ("controller", "detector", "estimator")


@dataclass(frozen=True)
class Knob:
    """One tuned parameter: where it lives in a parameter file, and its bounds.

    ``path`` is (table, key) for a controller, (table, "ppd", key) for its PPD, and
    ("monitor", table, key) for a detector or estimator.
    """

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


@dataclass(slots=True)
class Sample:
    """What a monitor stage sees at step k: the agents' own data and the shared θ̂(k)."""

    k: int
    u: Array
    y: Array
    du: Array
    """Δu(k) = u(k) - u(k-1)."""
    du_prev: Array
    """Δu(k-1)."""
    theta: Array
    """θ̂(k) of the monitor's PPD (3), shared by the CFDL-based stages."""


@dataclass(slots=True)
class Detection:
    """A detector's output at one step."""

    residual: Array
    threshold: float
    alarm: NDArray[np.bool_]
    ready: bool | NDArray[np.bool_]
    """The step's, or per agent (N,) once an agent has been silent (:attr:`Method.silence`)."""


class Uncalibrable(ValueError):
    """Data a method cannot calibrate on; ``systems`` names the failing ones among systems
    side by side (:attr:`Method.init_lanes`), so the others still run."""

    def __init__(self, message: str, systems: tuple[int, ...] = (0,)) -> None:
        super().__init__(message)
        self.systems = systems


@dataclass(frozen=True)
class Method:
    """One registered method (see the module docstring).

    ``read`` turns ``step``'s result into the role's output: a :class:`Detection` for a
    detector, the fault estimate F̂(k) for an estimator (controllers return theirs as is).
    Two methods with the same ``tables``, ``init`` and ``step`` (the Kalman filter's
    χ² test and fault state; LFD's detector and estimator) share one state in a monitor.
    """

    name: str
    role: Role
    tables: tuple[str, ...]
    params: tuple[type, ...]
    init: Callable[[Any, Any], Any]
    step: Callable[[Any, Any, Any], tuple[Any, Any]]
    summary: str
    equations: str
    read: Callable[[Any], Any] = field(default=lambda result: result)
    knobs: tuple[Knob, ...] = ()
    uses_graph: bool = True
    """Whether the method reads the communication graph (else only each agent's data)."""
    uses_theta: bool = True
    """Whether the method reads θ̂(k) (``Sample.theta``): a monitor none of whose methods
    does runs no PPD (3)."""
    per_step: bool = True
    """Whether its parameters act from step to step (DDPG can tune them per step)."""
    calibrated: Callable[[Any], bool] | None = None
    """For a method that learns from normal operation: whether its parameter tables hold a
    calibration (from ``mfdiag calibrate``); if not, it calibrates online over a warm-up of
    the log itself (said in metrics.json ``calibration`` and by ``replay``)."""
    init_lanes: Callable[[Any, Any, int], Any] | None = None
    """For a method whose every step treats each agent alone: ``init_lanes(params,
    topology, runs)``, the state of ``runs`` runs of the topology's system side by side as
    one system of runs × n agents (run r's agent i is agent r·n + i), each run still
    learning from its own data alone; with ``runs`` = 1 the state of ``init``. Many runs
    then step as one, bit for bit as one by one (:class:`mfdiag.pipeline.monitor.Monitor`)."""
    run: Callable[[Any, Any, Any, Any], tuple[Any, Any] | None] | None = None
    """``run(params, state, u, y)``: a whole run u, y (K, N) fed at once to the initial
    state, bit for bit K calls of ``step`` (their results' arrays stacked, a leading axis of
    K); None, the state untouched, where it cannot be (:func:`run_monitor` then steps)."""
    restart: Callable[[Any, Any], Any] | None = None
    """``restart(params, state)``: the state after a gap in the data (steps lost), with the
    lags of the samples before it emptied, so the method waits to refill them rather than
    compare samples across the gap; None: the method runs on across it."""
    silence: Callable[[Any, Any, Any], Any] | None = None
    """``silence(params, state, agents)``: the state when the agents of the mask ``agents``
    (N,) have no data at the next step (their messages stopped, :attr:`LogStep.silent`):
    their lags emptied, each ready again once refilled after it is back, its readiness then
    per agent in ``Detection.ready``; None: the method runs on the silent agents' last
    values (their outputs are not diagnosed)."""
    load: Callable[[], None] | None = None
    """What the method loads at its first use (compiled code), called ahead: by a process
    pool's parent before it forks, so that its workers inherit it (:func:`loads`); None:
    nothing slow to load."""

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"method {self.name!r}: role must be one of {ROLES}")
        if len(self.tables) != len(self.params):
            raise ValueError(f"method {self.name!r}: one params class per table")

    @property
    def engine(self) -> tuple[Any, ...]:
        """Methods with one engine share their state in a monitor."""
        return (self.tables, self.init, self.step)


@cache
def _registry() -> tuple[Method, ...]:
    """Every ``METHODS`` declared in a module of mfdiag.pipeline, by role (:data:`ROLES`),
    then by :func:`rank` (the paper's methods first)."""
    import mfdiag.pipeline as pkg

    found: list[Method] = []
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name):
        if info.name.startswith("_") or info.name == "registry":
            continue
        module = importlib.import_module(f"{pkg.__name__}.{info.name}")
        found.extend(getattr(module, "METHODS", ()))
    seen: set[tuple[str, str]] = set()
    for m in found:
        if (m.role, m.name) in seen:
            raise ValueError(f"two {m.role}s are named {m.name!r}")
        seen.add((m.role, m.name))
    return tuple(sorted(found, key=lambda m: (ROLES.index(m.role), *rank(m.name))))


#: the listing order: the paper's methods, its baselines, then mfdiag's own; a new
#: method not named here is listed after these, by name
ORDER = (
    "mf-dsmc",
    "mfac",
    "mfac-fair",
    "mf-dsmo",
    "mf-dsmo-cal",
    "kf",
    "mf-dfosme",
    "ref28",
    "ref28-local",
    "lfd",
)


def rank(name: str) -> tuple[int, str]:
    """A name's place in listings: by :data:`ORDER`, then by name."""
    return (ORDER.index(name) if name in ORDER else len(ORDER), name)


def methods(role: Role | None = None) -> tuple[Method, ...]:
    """The registered methods, of one role or all."""
    return tuple(m for m in _registry() if role is None or m.role == role)


def names(role: Role) -> tuple[str, ...]:
    return tuple(m.name for m in methods(role))


def loads(chosen: Iterable[tuple[Role, str]]) -> tuple[Callable[[], None], ...]:
    """The distinct :attr:`Method.load` of the chosen (role, name) methods, in their order."""
    found = (get(role, name).load for role, name in chosen)
    return tuple(dict.fromkeys(f for f in found if f is not None))


def describe() -> list[dict[str, Any]]:
    """Every method as plain data (``mfdiag methods --json``): name, role, summary,
    equations, tables, uses_graph, per_step, and params: one entry per parameter with its
    table, name (a nested table's as ``ppd.nu``), default and, for a tuning knob, bounds."""
    return [
        {
            "name": m.name,
            "role": m.role,
            "summary": m.summary,
            "equations": m.equations,
            "tables": list(m.tables),
            "uses_graph": m.uses_graph,
            "per_step": m.per_step,
            "params": _describe_params(m),
        }
        for m in methods()
    ]


def _describe_params(m: Method) -> list[dict[str, Any]]:
    # a knob's place: (table, key) or (table, "ppd", key)
    knobs = {k.path[1:] if k.path[0] == "monitor" else k.path: k for k in m.knobs}
    rows: list[tuple[str, tuple[str, ...], Any]] = []
    for table, cls in zip(m.tables, m.params, strict=True):
        defaults = cls()
        for f in fields(cls):
            v = getattr(defaults, f.name)
            if is_dataclass(v) and not isinstance(v, type):  # a nested table (its PPD)
                rows += [(table, (f.name, g.name), getattr(v, g.name)) for g in fields(v)]
            else:
                rows.append((table, (f.name,), v))
    out = []
    for table, path, default in rows:
        entry: dict[str, Any] = {"table": table, "name": ".".join(path), "default": _plain(default)}
        if (knob := knobs.get((table, *path))) is not None:
            entry["bounds"] = {"low": knob.low, "high": knob.high, "log": knob.log}
        out.append(entry)
    return out


def _plain(v: Any) -> Any:
    return [_plain(x) for x in v] if isinstance(v, tuple | list) else v


def get(role: Role, name: str) -> Method:
    """The method ``name`` of ``role``; ValueError listing the known ones otherwise."""
    for m in methods(role):
        if m.name == name:
            return m
    raise ValueError(f"{role} must be one of {names(role)}, got {name!r}")
