"""The ``mfdiag`` command line. Thin typer commands; heavy imports inside each command.

Exit codes: 0 success; 1 (``regress`` only) a metric regressed; 2 usage error (typer); 3 an
input that cannot be read or used at all (missing file, not a log, bad scenario, mapping,
spec, parameter file or baseline); 4 a log damaged part-way (cut, bad CRC, steps out of
order or repeated, NaN, missing samples; the outputs hold every step before the damage) or
a dataset that fails ``validate``; 130 interrupted by Ctrl-C (the outputs are valid).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from mfdiag.exits import EXIT_BAD_INPUT, EXIT_DAMAGED_LOG, EXIT_INTERRUPTED, EXIT_USAGE

if TYPE_CHECKING:
    from mfdiag.datasets.scenario import Scenario
    from mfdiag.params import Params
    from mfdiag.replay.engine import ReplayResult
    from mfdiag.replay.logs import Mapping

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)


ParamsOption = Annotated[
    Path | None, typer.Option("--params", help="A parameter file, e.g. from mfdiag tune.")
]
# the mapping options of every command that reads logs mfdiag did not write (docs/files.md)
MappingFileOption = Annotated[
    Path | None, typer.Option("--mapping", help="Mapping TOML for logs mfdiag did not write.")
]
UOption = Annotated[
    list[str] | None, typer.Option("--u", help="MCAP TOPIC:FIELD of u (repeat per agent).")
]
YOption = Annotated[
    list[str] | None, typer.Option("--y", help="MCAP TOPIC:FIELD of y (repeat per agent).")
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
    list[int] | None,
    typer.Option("--pinned", help="With a CSV --topology: an agent that hears the reference "
                 "(repeat it; default 0)."),
]  # fmt: skip
TimeColOption = Annotated[str | None, typer.Option("--time-col", help="Parquet/CSV time column.")]
TimeUnitOption = Annotated[
    str | None, typer.Option("--time-unit", help="Unit of the time column: ns, us, ms, s.")
]
AgentColOption = Annotated[
    str | None, typer.Option("--agent-col", help="Parquet/CSV agent column.")
]
UColOption = Annotated[str | None, typer.Option("--u-col", help="Parquet/CSV input column.")]
YColOption = Annotated[str | None, typer.Option("--y-col", help="Parquet/CSV output column.")]
FaultColOption = Annotated[
    str | None, typer.Option("--fault-col", help="Parquet/CSV true fault column (truth).")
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


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option(help="Directory for table1.json and Figures 2-6.")] = Path(
        "reproduce-out"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="Print table1.json on stdout.")] = False,
    params: ParamsOption = None,
    tuned: Annotated[
        bool, typer.Option(help="Tune every method with the same tuner and budget first.")
    ] = False,
    method: Annotated[str, typer.Option(help="With --tuned: cmaes or ddpg.")] = "cmaes",
    budget: Annotated[int, typer.Option(help="With --tuned: evaluations per method.")] = 200,
    seed: Annotated[int, typer.Option(help="With --tuned: the tuner's seed.")] = 0,
) -> None:
    """Run the paper's Section 6 setup and print Table I beside the paper's values."""
    from mfdiag.datasets.scenario import Scenario
    from mfdiag.reproduce import (
        format_table,
        reproduce,
        reproduce_tuned,
        write_figures,
        write_table,
    )

    if tuned:
        from mfdiag.params import write_params

        try:
            comparison, best, runs = reproduce_tuned(method, budget, seed)
        except ValueError as exc:
            raise _fail("reproduce", str(exc)) from None
        out.mkdir(parents=True, exist_ok=True)
        write_params(
            best,
            out / "tuned-params.toml",
            f"mfdiag reproduce --tuned --method {method} --budget {budget}",
        )
        result = {**comparison, "tuning": runs}
        (out / "table1-tuned.json").write_text(json.dumps(result, indent=2) + "\n")
        if as_json:
            sys.stdout.write(json.dumps(result, indent=2) + "\n")
        else:
            for table in ("tracking_rmse", "estimation_rmse"):
                for name, v in comparison[table].items():
                    pair = f"paper params {v['paper_params']:.5f}  tuned {v['tuned']:.5f}"
                    typer.echo(f"{table:<16} {name:<10} {pair}")
            typer.echo(f"\nwrote {out / 'table1-tuned.json'} and {out / 'tuned-params.toml'}")
        return
    p = _params("reproduce", params)
    rep = reproduce(p.apply(Scenario.paper()), p.monitor)
    try:
        path = write_table(rep.table, out)
        figs = write_figures(rep, out)
    except OSError as exc:
        raise _fail(
            "reproduce", f"cannot write to {out}: {exc.strerror or exc}; choose another --out"
        ) from None
    if as_json:
        sys.stdout.write(json.dumps(rep.table, indent=2) + "\n")
    else:
        typer.echo(format_table(rep.table))
        typer.echo(f"\nwrote {path} and {len(figs)} figures in {out}")


@app.command()
def tune(
    target: Annotated[
        str,
        typer.Option(
            help="controller|detector|estimator, or mf-dsmc, mfac, mf-dsmo, mf-dfosme, ref28, kf."
        ),
    ] = "controller",
    method: Annotated[
        str, typer.Option(help="cmaes (default) or ddpg (needs mfdiag[rl]).")
    ] = "cmaes",
    scenario: Annotated[str, typer.Option(help="'paper' or a scenario TOML file.")] = "paper",
    budget: Annotated[int, typer.Option(help="Objective evaluations (DDPG: episodes).")] = 200,
    seed: Annotated[int, typer.Option(help="Seed of the tuner.")] = 0,
    workers: Annotated[
        int, typer.Option(help="Processes evaluating CMA-ES candidates (0: all cores).")
    ] = 0,
    params: ParamsOption = None,
    out: Annotated[Path, typer.Option(help="Directory for params.toml and the plot.")] = Path(
        "tune-out"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="Print tuning.json on stdout.")] = False,
) -> None:
    """Tune one stage's parameters (reward -Σ|error|, the paper's objective)."""
    import os

    from mfdiag.knobs import ALIASES, TARGETS
    from mfdiag.tune import tune as run_tune
    from mfdiag.tune import write_outputs

    if target not in (*ALIASES, *TARGETS):  # an option value: exit 2, like --detector
        raise _fail("tune", f"--target must be one of {(*ALIASES, *TARGETS)}, got {target!r}",
                    EXIT_USAGE)  # fmt: skip
    sc = _scenario(scenario, None, None, None)
    base = _params("tune", params)
    workers = workers or os.cpu_count() or 1
    try:
        result = run_tune(
            target, sc, base=base, budget=budget, seed=seed, workers=workers, method=method
        )
    except ValueError as exc:
        raise _fail("tune", str(exc)) from None
    paths = write_outputs(result, out)
    s = result.summary()
    if as_json:
        sys.stdout.write(json.dumps({**s, "history": result.history}, indent=2) + "\n")
    else:
        change = f"{result.start_objective:.6g} -> {result.best_objective:.6g}"
        typer.echo(
            f"{result.target} by {result.method}: Σ|error| {change} in "
            f"{result.evaluations} evaluations ({s['seconds']} s)"
        )
        for k, v in s["best"].items():
            typer.echo(f"  {k} = {v:.6g}")
        typer.echo(f"wrote {', '.join(str(p) for p in paths)}")


def _scenario(spec: str, steps: int | None, seed: int | None, period: float | None) -> Scenario:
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
        raise _fail("simulate", str(exc)) from None


@app.command()
def simulate(
    out: Annotated[Path, typer.Option(help="Directory for log.mcap and log.parquet.")],
    scenario: Annotated[
        str, typer.Option(help="'paper' or a scenario TOML file (docs/files.md).")
    ] = "paper",
    controller: Annotated[str, typer.Option(help="mf-dsmc or mfac.")] = "mf-dsmc",
    steps: Annotated[
        int | None, typer.Option(help="Number of steps K (default: the scenario's).")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the sensor noise.")] = None,
    period: Annotated[float | None, typer.Option(help="Sampling period in seconds.")] = None,
    realtime: Annotated[
        bool, typer.Option(help="Write one step per period, flushing the MCAP log as it goes.")
    ] = False,
    chunk_size: Annotated[
        int, typer.Option(help="MCAP chunk size in bytes (a cut log loses at most one chunk).")
    ] = 256 * 1024,
    params: ParamsOption = None,
) -> None:
    """Run the closed loop and write its log as MCAP and Parquet, ground truth included."""
    import time

    from mfdiag.datasets.scenario import CONTROLLERS, closed_loop
    from mfdiag.replay.logs import LogWriter

    if controller not in CONTROLLERS:
        raise _fail(
            "simulate", f"unknown controller {controller!r}; use one of {', '.join(CONTROLLERS)}", 2
        )
    sc = _params("simulate", params).apply(_scenario(scenario, steps, seed, period))
    try:
        writer = LogWriter(out, sc, controller, live=realtime, chunk_size=chunk_size)
    except OSError as exc:
        raise _fail(
            "simulate", f"cannot write to {out}: {exc.strerror or exc}; choose another --out"
        ) from None
    t0 = time.monotonic()
    try:
        for s in closed_loop(sc, controller):
            if realtime:
                delay = t0 + s.k * sc.period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            writer.write(s)
        writer.close()
    except KeyboardInterrupt:
        writer.abort()
        raise _fail("simulate", "interrupted; no log written", EXIT_INTERRUPTED) from None
    except OSError as exc:
        writer.abort()
        raise _fail("simulate", f"cannot write to {out}: {exc.strerror or exc}") from None
    except ValueError as exc:  # the closed loop diverged
        writer.abort()
        raise _fail("simulate", f"{exc}; no log written") from None
    typer.echo(
        f"wrote {writer.mcap_path} and {writer.parquet_path} "
        f"({sc.n_steps} steps, {sc.topology.n_agents} agents)",
        err=True,
    )


def _mapping(
    command: str,
    mapping: Path | None,
    u: list[str] | None,
    y: list[str] | None,
    reference: str | None,
    agents: int | None,
    graph: tuple[Path | None, list[int] | None],
    columns: dict[str, str | None],
) -> Mapping:
    """The mapping of ``--mapping`` and the mapping options; errors exit 3 naming
    ``command``. ``columns``: the tidy-log column options by Mapping field."""
    import dataclasses
    from typing import get_args

    from mfdiag._config import ConfigError, load_toml
    from mfdiag.pipeline.topology import Topology
    from mfdiag.replay.logs import Mapping, TimeUnit

    unit = columns.get("time_unit")
    if unit is not None and unit not in get_args(TimeUnit):  # an option value: exit 2
        raise _fail(command, f"--time-unit must be one of {get_args(TimeUnit)}, got {unit!r}",
                    EXIT_USAGE)  # fmt: skip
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
        if topology is not None and topology.suffix.lower() == ".csv":
            changes["topology"] = Topology.from_csv(str(topology), tuple(pinned or (0,)))
        elif topology is not None:
            if pinned:
                raise _fail(command, "--pinned goes with a CSV --topology; a TOML topology "
                            "says its own pinning", EXIT_USAGE)  # fmt: skip
            data = load_toml(topology, "topology")
            changes["topology"] = Topology.from_dict(data.get("topology", data), str(topology))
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
) -> dict[str, str | None]:
    """The tidy-log column options as Mapping fields."""
    return {"time_column": time_col, "time_unit": time_unit, "agent_column": agent_col,
            "u_column": u_col, "y_column": y_col, "fault_column": fault_col,
            "faulty_column": faulty_col}  # fmt: skip


@app.command()
def replay(
    log: Annotated[Path, typer.Argument(help="An MCAP, Parquet or CSV log.")],
    out: Annotated[Path, typer.Option(help="Directory for the diagnosis files.")] = Path(
        "replay-out"
    ),
    detector: Annotated[
        str, typer.Option(help="lfd (mfdiag's own), mf-dsmo (the paper's) or kf.")
    ] = "lfd",
    estimator: Annotated[
        str, typer.Option(help="lfd (mfdiag's own), mf-dfosme (the paper's), ref28 or kf.")
    ] = "lfd",
    start: Annotated[int, typer.Option(help="First step of the log to diagnose.")] = 0,
    end: Annotated[int | None, typer.Option(help="Stop before this step.")] = None,
    rate: Annotated[
        float | None, typer.Option(help="Pace at R x log time (default: as fast as possible).")
    ] = None,
    follow: Annotated[bool, typer.Option(help="Diagnose an MCAP log still being written.")] = False,
    idle_timeout: Annotated[
        float | None,
        typer.Option(help="With --follow: stop (exit 4) when the log has not grown for S s."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print metrics.json on stdout.")] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar or summary.")] = False,
    mapping: MappingFileOption = None,
    u: UOption = None,
    y: YOption = None,
    reference: Annotated[
        str | None, typer.Option(help="MCAP TOPIC:FIELD of the reference.")
    ] = None,
    agents: AgentsOption = None,
    topology: TopologyOption = None,
    pinned: PinnedOption = None,
    time_col: TimeColOption = None,
    time_unit: TimeUnitOption = None,
    agent_col: AgentColOption = None,
    u_col: UColOption = None,
    y_col: YColOption = None,
    fault_col: FaultColOption = None,
    faulty_col: FaultyColOption = None,
    params: ParamsOption = None,
) -> None:
    """Diagnose a log sample by sample: alarms, fault estimates and metrics."""
    from mfdiag.replay.engine import ReplayOptions
    from mfdiag.replay.engine import replay as run_replay
    from mfdiag.replay.logs import LogError, open_log

    try:
        opts = ReplayOptions(
            detector=detector,  # type: ignore[arg-type]  # checked by ReplayOptions
            estimator=estimator,  # type: ignore[arg-type]
            start=start,
            end=end,
            rate=rate,
            monitor=_params("replay", params).monitor,
        )
    except ValueError as exc:
        raise _fail("replay", str(exc), EXIT_USAGE) from None
    mp = _mapping("replay", mapping, u, y, reference, agents, (topology, pinned), _columns(
        time_col, time_unit, agent_col, u_col, y_col, fault_col, faulty_col))  # fmt: skip
    show = not quiet and sys.stderr.isatty()
    try:
        source = open_log(log, mp, follow=follow, idle=idle_timeout)
    except LogError as exc:
        raise _fail("replay", str(exc), exc.exit_code) from None
    except KeyboardInterrupt:
        raise _fail("replay", "interrupted before the first step", EXIT_INTERRUPTED) from None
    try:
        if show:
            from rich.console import Console
            from rich.progress import Progress

            with Progress(console=Console(stderr=True), transient=True) as bar:
                task = bar.add_task(f"replay {log.name}", total=source.progress()[1])

                def tick(_: int) -> None:
                    done, total = source.progress()
                    bar.update(task, completed=done, total=total)

                result = run_replay(source, out, opts, tick)
        else:
            result = run_replay(source, out, opts)
    except OSError as exc:
        raise _fail(
            "replay", f"cannot write to {out}: {exc.strerror or exc}; choose another --out"
        ) from None
    if show:
        _summary(result)
    uses_graph = opts.detector == "mf-dsmo" or opts.estimator in ("mf-dfosme", "ref28")
    if source.topology_source == "default" and uses_graph:
        typer.echo(
            "mfdiag replay: note: the log names no topology; the paper's methods used the "
            "default (every agent hears every other, agent 0 pinned; metrics.json: "
            '"topology": "default"); give the real one with --topology FILE',
            err=True,
        )
    if as_json:
        sys.stdout.write(json.dumps(result.metrics, indent=2) + "\n")
    if result.error is not None:
        raise _fail(
            "replay",
            f"{result.error} (outputs in {out} cover steps before it)",
            result.error.exit_code,
        )
    if result.interrupted:
        raise _fail(
            "replay",
            f"interrupted after {result.steps} steps; outputs in {out} are complete up to there",
            EXIT_INTERRUPTED,
        )


@app.command()
def calibrate(
    logs: Annotated[
        list[Path], typer.Argument(help="Logs of normal operation (MCAP, Parquet, CSV).")
    ],
    out: Annotated[Path, typer.Option(help="The parameter file to write.")] = Path("calib.toml"),
    far: Annotated[
        float, typer.Option(help="Requested per-sample false-alarm probability.")
    ] = 0.001,
    mapping: MappingFileOption = None,
    u: UOption = None,
    y: YOption = None,
    agents: AgentsOption = None,
    topology: TopologyOption = None,
    pinned: PinnedOption = None,
    time_col: TimeColOption = None,
    time_unit: TimeUnitOption = None,
    agent_col: AgentColOption = None,
    u_col: UColOption = None,
    y_col: YColOption = None,
    fault_col: FaultColOption = None,
    faulty_col: FaultyColOption = None,
    params: ParamsOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Learn LFD's data model and threshold and the Kalman filter's Q, R and gate from
    fault-free logs; write a parameter file."""
    import dataclasses

    from mfdiag.calibrate import CalibrationError, calibrate_logs
    from mfdiag.params import write_params

    base = _params("calibrate", params)
    try:
        lfd = dataclasses.replace(base.monitor.lfd, far=far)
    except ValueError as exc:
        raise _fail("calibrate", str(exc), EXIT_USAGE) from None
    mp = _mapping("calibrate", mapping, u, y, None, agents, (topology, pinned), _columns(
        time_col, time_unit, agent_col, u_col, y_col, fault_col, faulty_col))  # fmt: skip
    try:
        cal, summary = calibrate_logs(logs, mp, dataclasses.replace(base.monitor, lfd=lfd))
    except CalibrationError as exc:
        raise _fail("calibrate", str(exc), exc.exit_code) from None
    except KeyboardInterrupt:
        raise _fail("calibrate", "interrupted; nothing written", EXIT_INTERRUPTED) from None
    merged = dataclasses.replace(base, monitor=cal)
    try:
        write_params(merged, out, "mfdiag calibrate " + " ".join(str(p) for p in logs))
    except OSError as exc:
        raise _fail("calibrate", f"cannot write {out}: {exc.strerror or exc}") from None
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
    else:
        typer.echo(
            f"calibrated {summary['n_agents']} agents on {sum(summary['steps'])} steps "
            f"for a false-alarm rate of {far:g}; wrote {out}",
            err=True,
        )


@app.command()
def score(
    suite: Annotated[
        Path | None, typer.Argument(help="A suite TOML file (default: the standard suite).")
    ] = None,
    out: Annotated[
        Path, typer.Option(help="Directory for logs, replays and the scorecard.")
    ] = Path("score-out"),
    as_json: Annotated[
        bool, typer.Option("--json", help="Print scorecard.json on stdout.")
    ] = False,
    params: ParamsOption = None,
) -> None:
    """Run every detector and estimator on every scenario of a suite: one scorecard."""
    import dataclasses

    from mfdiag._config import ConfigError
    from mfdiag.score import format_markdown, load_suite, write_card
    from mfdiag.score import score as run_score

    try:
        name, score_from, scenarios = load_suite(suite)
    except (ConfigError, ValueError) as exc:
        raise _fail("score", str(exc)) from None
    try:
        p = _params("score", params)
        scenarios = [dataclasses.replace(s, scenario=p.apply(s.scenario)) for s in scenarios]
        card = run_score(scenarios, out, score_from, progress=not as_json, monitor=p.monitor)
        card["suite"] = name
        paths = write_card(card, out)
    except KeyboardInterrupt:
        raise _fail("score", "interrupted; no scorecard written", EXIT_INTERRUPTED) from None
    except OSError as exc:
        raise _fail(
            "score", f"cannot write to {out}: {exc.strerror or exc}; choose another --out"
        ) from None
    except ValueError as exc:  # a scenario whose closed loop diverged
        raise _fail("score", str(exc)) from None
    if as_json:
        sys.stdout.write(json.dumps(card, indent=2) + "\n")
    else:
        typer.echo(format_markdown(card))
        typer.echo(f"\nwrote {', '.join(str(p) for p in paths)}")


@app.command()
def regress(
    suite: Annotated[
        Path | None, typer.Argument(help="A suite TOML file (default: the standard suite).")
    ] = None,
    baseline: Annotated[Path, typer.Option(help="The committed baseline.")] = Path(
        "baselines/metrics.json"
    ),
    out: Annotated[Path, typer.Option(help="Directory for logs and the reports.")] = Path(
        "regress-out"
    ),
    update_baseline: Annotated[
        bool, typer.Option(help="Rewrite the baseline from this run, keeping its tolerances.")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print report.json on stdout.")] = False,
    params: ParamsOption = None,
) -> None:
    """Gate on the diagnosis metrics: exit 1 if any moved towards worse beyond tolerance.

    Exit codes: 0 all within tolerance; 1 a regression; 2 usage error; 3 a baseline or suite
    that cannot be read or does not match (a metric missing on either side, a changed suite).
    """
    from mfdiag.regress import RegressError, run_regress

    try:
        code, findings, _ = run_regress(
            suite, baseline, out, update_baseline, params=_params("regress", params)
        )
    except KeyboardInterrupt:
        raise _fail(
            "regress", "interrupted; no report and no baseline written", EXIT_INTERRUPTED
        ) from None
    except RegressError as exc:
        raise _fail("regress", str(exc)) from None
    except OSError as exc:
        raise _fail("regress", f"cannot write to {out}: {exc.strerror or exc}") from None
    bad = [f for f in findings if f.status in ("missing", "regression")]
    better = [f for f in findings if f.status == "improvement"]
    for f in [*bad, *better]:
        typer.echo(
            f"{f.status:<11} {f.scenario:<34} {f.method:<9} {f.metric:<22} "
            f"{f.baseline} -> {f.current} {f.note}",
            err=True,
        )
    verdict = "baseline updated" if update_baseline else f"{len(bad)} problems"
    typer.echo(
        f"mfdiag regress: {len(findings)} metrics, {verdict}, {len(better)} improvements; "
        f"reports in {out}",
        err=True,
    )
    if as_json:
        sys.stdout.write((out / "report.json").read_text(encoding="utf-8"))
    if code:
        raise typer.Exit(code)


datasets_app = typer.Typer(no_args_is_help=True, help="Labelled datasets over a grid of runs.")
app.add_typer(datasets_app, name="datasets")


@datasets_app.command("generate")
def datasets_generate(
    spec: Annotated[Path, typer.Argument(help="A grid spec TOML (docs/datasets.md).")],
    out: Annotated[Path, typer.Option(help="Dataset directory (rerun the same to resume).")],
    workers: Annotated[
        int, typer.Option(help="Worker processes (default: all cores; 1: serial).")
    ] = 0,
    scheduler: Annotated[
        str | None, typer.Option(help="Dask scheduler address (needs mfdiag[dask]).")
    ] = None,
    mcap: Annotated[bool, typer.Option(help="Also write one MCAP log per scenario.")] = False,
    memory_mb: Annotated[float, typer.Option(help="Memory one task may use.")] = 2048.0,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Simulate every scenario of a grid into one partitioned Parquet dataset."""
    import os

    from mfdiag._config import ConfigError
    from mfdiag.datasets.generate import generate, load_spec, tasks

    try:
        grid = load_spec(spec, memory_mb)
    except ConfigError as exc:
        raise _fail("datasets generate", str(exc)) from None
    client = None
    if scheduler is not None:
        try:
            from distributed import Client
        except ImportError:
            raise _fail(
                "datasets generate", "--scheduler needs the dask extra: pip install 'mfdiag[dask]'"
            ) from None
        try:
            client = Client(scheduler, timeout=10)
        except OSError as exc:
            raise _fail(
                "datasets generate", f"cannot reach the Dask scheduler {scheduler}: {exc}"
            ) from None
    n_workers = workers or os.cpu_count() or 1
    total = sum(len(t.params) for t in tasks(grid))
    show = not quiet and sys.stderr.isatty()
    try:
        if show:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )

            columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                       TextColumn("{task.speed} scenarios/s"), TimeRemainingColumn())  # fmt: skip
            with Progress(*columns, console=Console(stderr=True)) as bar:
                job = bar.add_task("scenarios", total=total)
                manifest = generate(grid, out, workers=n_workers, client=client, mcap=mcap,
                                    on_task=lambda k: bar.advance(job, k))  # fmt: skip
        else:
            manifest = generate(grid, out, workers=n_workers, client=client, mcap=mcap)
    except ConfigError as exc:
        raise _fail("datasets generate", str(exc)) from None
    except KeyboardInterrupt:
        raise _fail(
            "datasets generate",
            f"interrupted; rerun the same command to resume {out}",
            EXIT_INTERRUPTED,
        ) from None
    except OSError as exc:
        raise _fail("datasets generate", f"cannot write to {out}: {exc.strerror or exc}") from None
    finally:
        if client is not None:
            client.close()
    typer.echo(
        f"{manifest['scenarios']} scenarios ({manifest['diverged']} diverged), "
        f"{manifest['rows']:,} rows in {len(manifest['files'])} files under {out}",
        err=True,
    )


@datasets_app.command("info")
def datasets_info(
    path: Annotated[Path, typer.Argument(help="A dataset directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Summarise a dataset from its manifest."""
    from mfdiag._config import ConfigError
    from mfdiag.datasets.generate import info

    try:
        summary = info(path)
    except ConfigError as exc:
        raise _fail("datasets info", str(exc)) from None
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
    else:
        for key, value in summary.items():
            typer.echo(f"{key:>15}: {value}")


@datasets_app.command("validate")
def datasets_validate(path: Annotated[Path, typer.Argument(help="A dataset directory.")]) -> None:
    """Check every file of a dataset against its manifest (exit 4 on any problem)."""
    from mfdiag._config import ConfigError
    from mfdiag.datasets.generate import validate

    try:
        problems = validate(path)
    except ConfigError as exc:
        raise _fail("datasets validate", str(exc)) from None
    for p in problems:
        typer.echo(p, err=True)
    if problems:
        raise typer.Exit(EXIT_DAMAGED_LOG)
    typer.echo(f"{path}: every file matches the manifest", err=True)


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


def _stop(signum: int, _frame: object) -> None:
    """SIGTERM and SIGHUP stop a command as Ctrl-C does: valid outputs, exit 130."""
    raise KeyboardInterrupt


def main() -> None:
    import signal

    for name in ("SIGTERM", "SIGHUP"):  # SIGHUP is not on every platform
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), _stop)
    app()
