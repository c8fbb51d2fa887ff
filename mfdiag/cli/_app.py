"""The ``mfdiag`` command line. Thin typer commands; heavy imports inside each command.

Exit codes: 0 success; 1 (``regress`` only) a metric regressed; 2 usage error (typer); 3 an
input that cannot be read or used at all (missing file, not a log, bad scenario, mapping,
spec, parameter file or baseline); 4 a log damaged part-way (cut, bad CRC, steps out of
order or repeated, NaN, missing samples; the outputs hold every step before the damage) or
a dataset that fails ``validate``; 130 interrupted by Ctrl-C (the outputs are valid).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import typer

from mfdiag.exits import EXIT_BAD_INPUT, EXIT_USAGE
from mfdiag.logs.mapping import TimeUnit

DETECTOR_HELP = "A detector of 'mfdiag methods' (lfd: mfdiag's own; mf-dsmo: the paper's)."
ESTIMATOR_HELP = "An estimator of 'mfdiag methods' (lfd; mf-dfosme: the paper's)."

if TYPE_CHECKING:
    from mfdiag.datasets.scenario import Scenario
    from mfdiag.logs import Mapping
    from mfdiag.params import Params
    from mfdiag.replay.engine import ReplayResult

    Detector = str
    Estimator = str
    Controller = str
    Target = str
    Encoding = str
else:  # the choices --help lists and a bad value is exit 2 for, from the methods registry
    # (loading it costs every command ~0.4 s of imports, which all but --help pay anyway)
    from mfdiag.knobs import ALIASES, TARGETS
    from mfdiag.logs.records import LOG_ENCODINGS
    from mfdiag.pipeline.registry import names

    Detector = Literal[names("detector")]
    Estimator = Literal[names("estimator")]
    Controller = Literal[names("controller")]
    Target = Literal[(*ALIASES, *TARGETS)]
    Encoding = Literal[tuple(LOG_ENCODINGS)]
Tuner = Literal["cmaes", "ddpg"]
FigureFormat = Literal["png", "svg", "pdf"]

HELP = """mfdiag: model-free distributed control and fault diagnosis of multi-agent systems.

Simulate a closed loop into a log, replay a log (yours or mfdiag's) through a detector and
an estimator, calibrate on normal operation, score every method on a suite, and gate
metric regressions. `mfdiag COMMAND --help` for each; `mfdiag methods` lists the methods.

Exit codes: 0 success; 1 a metric regressed (regress); 2 usage error; 3 an input that
cannot be used at all; 4 a log damaged part-way (the outputs hold every step before the
damage) or a dataset file that fails its checksum (datasets validate, diagnose); 130
interrupted (Ctrl-C, SIGTERM, SIGHUP; the outputs are valid)."""

# plain help (no rich markup: it ate "[rl]" in "mfdiag[rl]"); commands live in run, study, data
app = typer.Typer(add_completion=False, no_args_is_help=True, help=HELP, rich_markup_mode=None)


ParamsOption = Annotated[
    Path | None, typer.Option("--params", help="A parameter file, e.g. from mfdiag tune.")
]
# the mapping options of every command that reads logs mfdiag did not write (docs/files.md)
MappingFileOption = Annotated[
    Path | None, typer.Option("--mapping", help="Mapping TOML for logs mfdiag did not write.")
]
UOption = Annotated[
    list[str] | None,
    typer.Option("--u", metavar="TOPIC:FIELD", help="MCAP TOPIC:FIELD of u (repeat per agent)."),
]
YOption = Annotated[
    list[str] | None,
    typer.Option("--y", metavar="TOPIC:FIELD", help="MCAP TOPIC:FIELD of y (repeat per agent)."),
]
AgentsOption = Annotated[
    int | None, typer.Option("--agents", help="Number of agents, where the log does not say.")
]
TopologyOption = Annotated[
    Path | None,
    typer.Option(
        "--topology",
        help="Topology: TOML, or CSV (an adjacency matrix, or an edge list under a header).",
    ),
]
PinnedOption = Annotated[
    list[str] | None,
    typer.Option("--pinned", metavar="AGENT",
                 help="With a CSV --topology: an agent that hears the reference, by index or "
                 "label (repeat it; default 0)."),
]  # fmt: skip
WorkersOption = Annotated[
    int, typer.Option("--workers", help="Worker processes (default 0: all cores; 1: serial).")
]


def _workers(n: int) -> int:
    """A --workers value as a process count: 0 is every core."""
    import os

    return n or os.cpu_count() or 1


TimeColOption = Annotated[str | None, typer.Option("--time-col", help="Parquet/CSV time column.")]
TimeUnitOption = Annotated[
    TimeUnit | None,
    typer.Option("--time-unit", help="Unit of the time column (and of a numeric --time-field)."),
]
AgentColOption = Annotated[
    str | None, typer.Option("--agent-col", help="Parquet/CSV agent column.")
]
UColOption = Annotated[str | None, typer.Option("--u-col", help="Parquet/CSV input column.")]
YColOption = Annotated[str | None, typer.Option("--y-col", help="Parquet/CSV output column.")]
FaultColOption = Annotated[
    str | None, typer.Option("--fault-col", help="Parquet/CSV true fault column (truth).")
]
FaultOption = Annotated[
    list[str] | None,
    typer.Option(
        "--fault",
        metavar="TOPIC:FIELD",
        help="MCAP TOPIC:FIELD of the true fault (truth; repeat per agent).",
    ),
]
FaultyOption = Annotated[
    list[str] | None,
    typer.Option(
        "--faulty",
        metavar="TOPIC:FIELD",
        help="MCAP TOPIC:FIELD: is the agent faulty (truth; repeat).",
    ),
]
ToleranceOption = Annotated[
    float | None,
    typer.Option(
        "--tolerance",
        help="Seconds by which one step's messages (MCAP) or rows (Parquet, CSV) may "
        "differ in time (per-agent clocks; default 0: the same time). A lost sample is "
        "then interpolated from its neighbours in time, and counted.",
    ),
]
TimeFieldOption = Annotated[
    str | None,
    typer.Option(
        "--time-field",
        metavar="FIELD",
        help="MCAP: take each message's time from this field (header.stamp: a ROS 2 time, "
        "or a number in --time-unit) instead of log time.",
    ),
]
FaultyColOption = Annotated[
    str | None,
    typer.Option("--faulty-col", help="Parquet/CSV column: is the agent faulty (truth)."),
]


def _params(command: str, path: Path | None) -> Params:
    from mfdiag._config import ConfigError
    from mfdiag.params import Params, load_params

    try:
        return load_params(path) if path is not None else Params()
    except ConfigError as exc:
        raise _fail(command, str(exc)) from None


def _fail(command: str, message: str, code: int = EXIT_BAD_INPUT) -> typer.Exit:
    typer.echo(f"mfdiag {command}: {message}", err=True)
    return typer.Exit(code)


def _version(value: bool) -> None:
    if value:
        from mfdiag import __version__

        typer.echo(f"mfdiag {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    """mfdiag: model-free distributed control and fault diagnosis of multi-agent systems."""


def _scenario(
    spec: str, steps: int | None, seed: int | None, period: float | None, command: str = "simulate"
) -> Scenario:
    import dataclasses

    from mfdiag._config import ConfigError
    from mfdiag.datasets.scenario import Scenario, load_scenario

    try:
        sc = Scenario.paper() if spec == "paper" else load_scenario(Path(spec))
        changes: dict[str, Any] = {
            k: v
            for k, v in (("n_steps", steps), ("seed", seed), ("period", period))
            if v is not None
        }
        return dataclasses.replace(sc, **changes) if changes else sc
    except (ConfigError, ValueError) as exc:
        raise _fail(command, str(exc)) from None


def _mapping(
    command: str,
    mapping: Path | None,
    u: list[str] | None,
    y: list[str] | None,
    reference: str | None,
    agents: int | None,
    graph: tuple[Path | None, list[str] | None],
    columns: dict[str, Any],
) -> Mapping:
    """The mapping of ``--mapping`` and the mapping options; errors exit 3 naming
    ``command``. ``columns``: the tidy-log column options by Mapping field."""
    import dataclasses

    from mfdiag._config import ConfigError
    from mfdiag.logs import Mapping
    from mfdiag.logs.mapping import topology_file

    try:
        m = Mapping.load(mapping) if mapping else Mapping()
        changes: dict[str, Any] = {k: v for k, v in columns.items() if v is not None}
        if u or y:
            changes.update(u=tuple(u or ()), y=tuple(y or ()))
        if reference:
            changes["reference"] = reference
        if agents is not None:
            changes["n_agents"] = agents
        topology, pinned = graph
        if topology is not None:
            if pinned and topology.suffix.lower() != ".csv":
                raise _fail(command, "--pinned goes with a CSV --topology; a TOML topology "
                            "says its own pinning", EXIT_USAGE)  # fmt: skip
            changes.update(topology_file(topology, tuple(pinned or ())))
        return dataclasses.replace(m, **changes) if changes else m
    except ConfigError as exc:
        raise _fail(command, str(exc)) from None


def _columns(
    time_col: str | None,
    time_unit: str | None,
    agent_col: str | None,
    u_col: str | None,
    y_col: str | None,
    fault_col: str | None = None,
    faulty_col: str | None = None,
    tolerance: float | None = None,
    truth: tuple[list[str] | None, list[str] | None] = (None, None),
    time_field: str | None = None,
) -> dict[str, Any]:
    """The log-reading options (tidy-log columns, the MCAP time field and tolerance) as
    Mapping fields."""
    return {"time_column": time_col, "time_unit": time_unit, "agent_column": agent_col,
            "u_column": u_col, "y_column": y_col, "fault_column": fault_col,
            "faulty_column": faulty_col, "tolerance": tolerance, "time_field": time_field,
            "fault": tuple(truth[0]) if truth[0] else None,
            "faulty": tuple(truth[1]) if truth[1] else None}  # fmt: skip


def _summary(result: ReplayResult) -> None:
    from rich.console import Console
    from rich.table import Table

    m = result.metrics
    table = Table(title=f"mfdiag replay: {m['steps']} steps, {m['n_agents']} agents")
    table.add_column("method")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for method, figures in m["methods"].items():
        for name, value in figures.items():
            table.add_row(method, name, "-" if value is None else str(value))
    table.add_row("log", "tracking_rmse", str(m["tracking_rmse"]))
    Console(stderr=True).print(table)


@contextmanager
def _runs_progress(title: str, quiet: bool) -> Iterator[Callable[[int, int, str], None] | None]:
    """A callback showing (runs done, runs, the run starting) on stderr: a rich bar on a
    terminal, a line per run otherwise (CI logs), nothing when ``quiet``."""
    if quiet:
        yield None
        return
    if not sys.stderr.isatty():
        yield lambda i, n, label: print(f"[{i + 1}/{n}] {label}", file=sys.stderr)
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    columns = (TextColumn(title), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.description}"))  # fmt: skip
    with Progress(*columns, console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task("", total=None)

        def tick(i: int, n: int, label: str) -> None:
            bar.update(task, completed=i, total=n, description=label)

        yield tick
