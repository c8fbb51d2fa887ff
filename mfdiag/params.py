"""Parameter files (``--params FILE``): tuned or hand-set parameters for every command.

A TOML file with any of the tables ``[mf_dsmc]``, ``[mfac]`` (controller parameters, with
their ``[….ppd]``) and ``[monitor.ppd]``, ``[monitor.observer]``, ``[monitor.threshold]``,
``[monitor.mf_dsmo_cal]``, ``[monitor.mf_dfosme]``, ``[monitor.ref28]``, ``[monitor.kf]``,
``[monitor.lfd]``. Missing
keys keep their defaults. ``mfdiag tune`` and ``mfdiag calibrate`` write this format;
``simulate``, ``replay``, ``score``, ``regress`` and ``reproduce`` read it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from mfdiag._config import check_keys, from_dict, load_toml, to_dict
from mfdiag._io import write_text
from mfdiag.datasets.scenario import Scenario
from mfdiag.pipeline.dsmc import MFDSMCParams
from mfdiag.pipeline.mfac import MFACParams
from mfdiag.pipeline.monitor import MonitorParams
from mfdiag.pipeline.registry import methods

__all__ = ["Params", "load_params", "write_params"]

#: the [monitor] tables: the monitor's PPD and every registered detector's and estimator's
_MONITOR_TABLES = tuple(
    dict.fromkeys(["ppd", *(t for m in methods() if m.role != "controller" for t in m.tables)])
)
#: the controllers' tables
_CONTROLLER_TABLES = tuple(m.tables[0] for m in methods("controller"))


@dataclass(frozen=True)
class Params:
    """Controller parameters (None: the scenario's own) and the monitor's parameters."""

    mf_dsmc: MFDSMCParams | None = None
    mfac: MFACParams | None = None
    monitor: MonitorParams = field(default_factory=MonitorParams)

    def apply(self, scenario: Scenario) -> Scenario:
        """``scenario`` with these controller parameters where the file gives them."""
        pairs = ((t, getattr(self, t)) for t in _CONTROLLER_TABLES)
        changes: dict[str, Any] = {k: v for k, v in pairs if v is not None}
        return dataclasses.replace(scenario, **changes) if changes else scenario


def load_params(path: Path) -> Params:
    """Read a parameter file; problems raise ConfigError naming the file and key."""
    data = load_toml(path, "parameter file")
    check_keys(data, (*_CONTROLLER_TABLES, "monitor"), str(path), what="table")
    mon = data.get("monitor", {})
    check_keys(mon, _MONITOR_TABLES, f"{path}: monitor", what="table")
    where = str(path)
    controllers: dict[str, Any] = {
        m.tables[0]: from_dict(m.params[0], data[m.tables[0]], f"{where}: {m.tables[0]}")
        for m in methods("controller")
        if m.tables[0] in data
    }
    return Params(**controllers, monitor=from_dict(MonitorParams, mon, f"{where}: monitor"))


def write_params(params: Params, path: Path, header: str = "") -> None:
    """Write ``params`` as a parameter file (only what differs from the defaults)."""
    doc: dict[str, Any] = {}
    for name in _CONTROLLER_TABLES:
        if (value := getattr(params, name)) is not None:
            doc[name] = to_dict(value)
    mon, base = to_dict(params.monitor), to_dict(MonitorParams())
    changed = {name: mon[name] for name in _MONITOR_TABLES if mon[name] != base[name]}
    if changed:
        doc["monitor"] = changed
    lines = [f"# {line}" for line in header.splitlines()]
    text = "\n".join(lines) + ("\n" if lines else "") + tomli_w.dumps(doc)
    write_text(path, text)
