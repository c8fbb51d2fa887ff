"""The mapping of logs mfdiag did not write: topics, fields, columns, topology (docs/files.md)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mfdiag._config import ConfigError, check_keys, load_toml
from mfdiag.exits import EXIT_BAD_INPUT
from mfdiag.logs.records import LogError
from mfdiag.pipeline.topology import Topology

Array = NDArray[np.float64]


# ----- mapping of logs mfdiag did not write -----------------------------------------------
TimeUnit = Literal["ns", "us", "ms", "s"]
UNIT_NS = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": 1_000_000_000}


@dataclass(frozen=True, kw_only=True)
class Mapping:
    """Where each agent's u and y are in a log (docs/files.md, "Mapping").

    MCAP: ``u`` and ``y`` are ``"TOPIC:FIELD"`` strings, either one per agent (the field
    holds a number) or a single one whose field holds an array of every agent's values.
    FIELD is a dotted path with optional indexes, ``state.y`` or ``data[0]``.
    Parquet and CSV: column names; rows are (time, agent, u, y), one per step and agent.
    """

    n_agents: int | None = None
    u: tuple[str, ...] = ()
    y: tuple[str, ...] = ()
    reference: str | None = None
    time_column: str = "t_ns"
    time_unit: TimeUnit = "ns"
    agent_column: str = "agent"
    u_column: str = "u"
    y_column: str = "y"
    reference_column: str | None = None
    fault_column: str | None = None
    """Parquet/CSV ground truth (optional): the true fault per row, and whether the agent
    is faulty; with ``faulty_column`` the metrics score the log as one of mfdiag's."""
    faulty_column: str | None = None
    topology: Topology | None = None
    topology_csv: tuple[str, tuple[str, ...]] | None = None
    """A CSV topology file and its pinned agents (indices or labels), read once the log's
    agent labels are known (:func:`mapped_topology`); ``topology`` wins over it."""
    fault: tuple[str, ...] = ()
    """MCAP ground truth (optional): the true fault, ``TOPIC:FIELD`` per agent or one array
    field; it needs ``faulty``."""
    faulty: tuple[str, ...] = ()
    """MCAP ground truth: whether each agent is faulty, as ``fault``; with it the metrics
    score the log as one of mfdiag's."""
    time_field: str | None = None
    """MCAP: the field holding each message's own time (``header.stamp``: a ROS 2
    ``builtin_interfaces/Time``, a JSON ``{sec, nanosec}``, or a number in ``time_unit``);
    None: steps follow log time."""
    tolerance: float = 0.0
    """MCAP: seconds by which the log times of one step's messages may differ (per-agent
    clocks); 0: one step is one log time."""
    agent_labels: tuple[str, ...] = ()
    """Parquet/CSV: the agents' labels in the order of agent 0, 1, … (the topology's rows);
    empty: the labels of the first step in natural order (robot2 before robot10)."""

    def __post_init__(self) -> None:
        if isinstance(self.tolerance, bool) or not (
            isinstance(self.tolerance, int | float) and 0 <= self.tolerance < 3600
        ):
            raise ConfigError(f"tolerance must be seconds in [0, 3600), got {self.tolerance!r}")
        if self.agent_labels:
            if len(set(self.agent_labels)) != len(self.agent_labels):
                raise ConfigError(f"agents lists a label twice: {list(self.agent_labels)}")
            if self.n_agents not in (None, len(self.agent_labels)):
                raise ConfigError(
                    f"agents lists {len(self.agent_labels)} labels for {self.n_agents} agents"
                )
        if self.time_unit not in UNIT_NS:
            raise ConfigError(f"time_unit must be one of {sorted(UNIT_NS)}, got {self.time_unit!r}")
        if len(self.u) != len(self.y):
            raise ConfigError(f"mapping gives {len(self.u)} u fields but {len(self.y)} y fields")
        if self.fault and not self.faulty:
            raise ConfigError(
                "a fault field needs a faulty field too (--faulty): which agent is faulty "
                "when is the truth every metric scores"
            )
        if self.n_agents is not None and self.n_agents < 1:
            raise ConfigError(f"agents must be >= 1, got {self.n_agents}")

    @property
    def has_mcap_fields(self) -> bool:
        return bool(self.u)

    @classmethod
    def load(cls, path: Path) -> Mapping:
        """Read a mapping TOML file; problems raise ConfigError naming the file."""
        data = load_toml(path, "mapping")
        known = {"agents", "mcap", "columns", "topology"}
        check_keys(data, sorted(known), str(path))
        mc, co = data.get("mcap", {}), data.get("columns", {})
        for name, table, keys in (
            ("mcap", mc, {"u", "y", "reference", "tolerance", "time_field", "fault", "faulty"}),
            (
                "columns",
                co,
                {
                    "time",
                    "time_unit",
                    "agent",
                    "u",
                    "y",
                    "reference",
                    "fault",
                    "faulty",
                    "tolerance",
                },
            ),
        ):
            check_keys(table, sorted(keys), f"{path}: [{name}]")
        topo = None
        if "topology" in data:
            topo = Topology.from_dict(data["topology"], f"{path}: [topology]")
        agents = data.get("agents")
        labels: tuple[str, ...] = ()
        if isinstance(agents, list):  # the labels themselves, in agent order
            labels, agents = tuple(str(a) for a in agents), len(agents)
        elif agents is not None and (isinstance(agents, bool) or not isinstance(agents, int)):
            raise ConfigError(f"{path}: agents must be a number or a list of labels")
        try:
            return cls(
                n_agents=agents,
                agent_labels=labels,
                u=_fields(mc.get("u", ()), path, "u"),
                y=_fields(mc.get("y", ()), path, "y"),
                reference=mc.get("reference"),
                fault=_fields(mc.get("fault", ()), path, "fault"),
                faulty=_fields(mc.get("faulty", ()), path, "faulty"),
                tolerance=mc.get("tolerance", co.get("tolerance", 0.0)),
                time_field=mc.get("time_field"),
                time_column=co.get("time", "t_ns"),
                time_unit=co.get("time_unit", "ns"),
                agent_column=co.get("agent", "agent"),
                u_column=co.get("u", "u"),
                y_column=co.get("y", "y"),
                reference_column=co.get("reference"),
                fault_column=co.get("fault"),
                faulty_column=co.get("faulty"),
                topology=topo,
            )
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None


def _fields(value: Any, path: Path, key: str) -> tuple[str, ...]:
    """[mcap] u or y of a mapping file: one "TOPIC:FIELD" string (a fleet field) or a list
    of them (one per agent); a string is one field, not a list of its characters."""
    if isinstance(value, str):
        return (value,)
    if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
        return tuple(value)
    raise ConfigError(f'{path}: [mcap] {key} must be "TOPIC:FIELD" or a list of them')


def mapped_topology(mapping: Mapping, labels: tuple[str, ...]) -> Topology | None:
    """The mapping's topology, a CSV one read against the log's agent ``labels`` (agent i
    is ``labels[i]``; empty: agents by index); None if the mapping gives none. A file
    that does not fit raises LogError (exit 3) naming it."""
    if mapping.topology is not None or mapping.topology_csv is None:
        return mapping.topology
    path, pinned = mapping.topology_csv
    try:
        return Topology.from_csv(path, pinned, labels)
    except ConfigError as exc:
        raise LogError(str(exc), EXIT_BAD_INPUT) from None


def topology_file(path: Path, pinned: tuple[str, ...] = ()) -> dict[str, Any]:
    """The Mapping fields of a topology file (``--topology``): a CSV is read once the log's
    agent labels are known (``pinned`` may name them; default agent 0), a TOML table (at
    top level or under ``[topology]``) now. Raises ConfigError naming the file."""
    if path.suffix.lower() == ".csv":
        return {"topology": None, "topology_csv": (str(path), pinned or ("0",))}
    data = load_toml(path, "topology")
    return {"topology": Topology.from_dict(data.get("topology", data), str(path)),
            "topology_csv": None}  # fmt: skip


def default_topology(n: int) -> Topology:
    """The documented default for logs without a topology: every agent hears every other,
    agent 0 hears the reference (for N = 3 this is the paper's (65))."""
    b = np.zeros(n)
    b[0] = 1.0
    return Topology(np.ones((n, n)) - np.eye(n), b)
