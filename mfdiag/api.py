"""``mfdiag.diagnose``: a notebook's entry point (docs/api.md).

It runs the very path of ``mfdiag replay`` on a tidy DataFrame: the frame is written to a
temporary Parquet log, read back by the log reader (the same checks: time order, whole
steps, NaN) and diagnosed by the streaming replay engine, so the rows it returns are
those ``estimates.parquet`` would hold for the same data, bit for bit (a test).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd

    from mfdiag.params import Params
    from mfdiag.pipeline.topology import Topology

__all__ = ["diagnose"]

#: the column roles of ``columns`` and their defaults (``mfdiag replay``'s)
COLUMNS = {"time": "t_ns", "time_unit": "ns", "agent": "agent", "u": "u", "y": "y"}


def diagnose(
    frame: pd.DataFrame,
    *,
    topology: Topology | str | Path | None = None,
    params: Params | str | Path | None = None,
    detector: str | None = None,
    estimator: str | None = None,
    columns: dict[str, str] | None = None,
) -> pd.DataFrame:
    """Diagnose a tidy frame (one row per step and agent) and return the estimates rows.

    Parameters
    ----------
    frame
        Rows of (time, agent, u, y), sorted by time; more columns are ignored.
    topology
        A :class:`~mfdiag.pipeline.topology.Topology`, a topology file (TOML or CSV, as
        ``--topology``), or None for ``replay``'s default (every agent hears every other).
    params
        A :class:`~mfdiag.params.Params` or a parameter file (``--params``); None: defaults.
    detector, estimator
        Registered names (``mfdiag methods``); None: ``replay``'s defaults, LFD.
    columns
        Column names by role, ``time``, ``agent``, ``u``, ``y``, and ``time_unit`` (ns, us,
        ms, s): defaults ``t_ns``, ``agent``, ``u``, ``y``, ``ns``.

    Returns
    -------
    pandas.DataFrame
        The rows of ``estimates.parquet``: k, t_ns, agent, residual, threshold, alarm,
        fault_estimate, ready.

    Raises
    ------
    ValueError
        Bad arguments, or data the log reader refuses (the message of ``replay``'s error).
    """
    import pandas as pd

    from mfdiag._config import ConfigError
    from mfdiag.logs import LogError, Mapping, open_log
    from mfdiag.logs.mapping import topology_file
    from mfdiag.params import Params, load_params
    from mfdiag.replay.engine import ReplayOptions, replay

    cols = {**COLUMNS, **(columns or {})}
    unknown = sorted(set(cols) - set(COLUMNS))
    if unknown:
        raise ValueError(f"columns: unknown role {unknown[0]!r}; known: {', '.join(COLUMNS)}")
    graph = (
        topology_file(Path(topology))
        if isinstance(topology, str | Path)
        else {"topology": topology}
    )
    if isinstance(params, str | Path):
        params = load_params(Path(params))
    p = params or Params()
    choice: dict[str, Any] = {}
    if detector is not None:
        choice["detector"] = detector
    if estimator is not None:
        choice["estimator"] = estimator
    try:
        opts = ReplayOptions(monitor=p.monitor, background_writer=False, **choice)
        mapping = Mapping(
            time_column=cols["time"],
            time_unit=cols["time_unit"],  # type: ignore[arg-type]  # checked by Mapping
            agent_column=cols["agent"],
            u_column=cols["u"],
            y_column=cols["y"],
            **graph,
        )
    except (ConfigError, ValueError) as exc:
        raise ValueError(str(exc)) from None
    import tempfile

    with tempfile.TemporaryDirectory(prefix="mfdiag-") as tmp:
        log = Path(tmp) / "frame.parquet"
        keep = [cols[r] for r in ("time", "agent", "u", "y")]
        missing = [c for c in keep if c not in frame.columns]
        if missing:
            raise ValueError(f"frame has no column {missing[0]!r}; name it with columns=")
        frame[keep].to_parquet(log, index=False)
        try:
            result = replay(open_log(log, mapping), Path(tmp) / "out", opts)
        except LogError as exc:
            raise ValueError(str(exc).replace(str(log), "frame")) from None
        if result.error is not None:
            raise ValueError(str(result.error).replace(str(log), "frame"))
        return pd.read_parquet(Path(tmp) / "out" / "estimates.parquet")
