"""Commands that study the methods: ``reproduce``, ``tune``, ``score``, ``regress``, ``methods``."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from mfdiag.cli._app import (
    FigureFormat,
    ParamsOption,
    Target,
    Tuner,
    WorkersOption,
    _fail,
    _params,
    _runs_progress,
    _scenario,
    _workers,
    app,
)
from mfdiag.exits import EXIT_INTERRUPTED

if TYPE_CHECKING:
    pass


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option(help="Directory for table1.json and Figures 2-6.")] = Path(
        "reproduce-out"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="Print table1.json on stdout.")] = False,
    params: ParamsOption = None,
    tuned: Annotated[
        bool,
        typer.Option(
            help="Tune every method with the same tuner and budget first, on noisy "
            "training runs (out of sample: the scored run is not tuned on)."
        ),
    ] = False,
    method: Annotated[Tuner, typer.Option(help="With --tuned: the tuner.")] = "cmaes",
    budget: Annotated[
        int | None,
        typer.Option(help="With --tuned or --fair: evaluations per method (200; --fair: 100)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="With --tuned: the tuner's seed.")] = 0,
    fmt: Annotated[
        FigureFormat, typer.Option("--format", help="Figures as png (150 dpi), svg or pdf.")
    ] = "png",
    fair: Annotated[
        bool,
        typer.Option(
            help="Table I three ways (paper parameters, equal tuning, equal information; "
            "tuned out of sample over tuner seeds 0-2) and ablations: table1-fair.json."
        ),
    ] = False,
) -> None:
    """Run the paper's Section 6 setup and print Table I beside the paper's values."""
    if fair:
        _reproduce_fair(out, as_json, budget or 100)
        return
    from mfdiag.datasets.scenario import Scenario
    from mfdiag.reproduce import (
        format_table,
        reproduce,
        reproduce_tuned,
        write_figures,
        write_table,
    )

    if tuned:
        from mfdiag._io import write_text
        from mfdiag.params import write_params

        try:
            with _interruptible("reproduce", "nothing written"):
                comparison, best, runs = reproduce_tuned(method, budget or 200, seed)
        except ValueError as exc:
            raise _fail("reproduce", str(exc)) from None
        out.mkdir(parents=True, exist_ok=True)
        write_params(
            best,
            out / "tuned-params.toml",
            f"mfdiag reproduce --tuned --method {method} --budget {budget or 200}",
        )
        result = {**comparison, "tuning": runs}
        write_text(out / "table1-tuned.json", json.dumps(result, indent=2) + "\n")
        if as_json:
            sys.stdout.write(json.dumps(result, indent=2) + "\n")
        else:
            tr = comparison["train"]
            typer.echo(f"tuned on σ = {tr['noise_std']} runs of seeds {tr['seeds']}; scored on "
                       f"{comparison['test']}")  # fmt: skip
            for table in ("tracking_rmse", "estimation_rmse"):
                for name, v in comparison[table].items():
                    pair = f"paper params {v['paper_params']:.5f}  tuned {v['tuned']:.5f}"
                    typer.echo(f"{table:<16} {name:<10} {pair}")
            typer.echo(f"\nwrote {out / 'table1-tuned.json'} and {out / 'tuned-params.toml'}")
        return
    p = _params("reproduce", params)
    with _interruptible("reproduce", "nothing written"):
        rep = reproduce(p.apply(Scenario.paper()), p.monitor)
    try:
        with _interruptible("reproduce", f"while writing {out}: rerun for every file"):
            path = write_table(rep.table, out)
            figs = write_figures(rep, out, fmt)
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
        Target,
        typer.Option(
            help="A role (its paper method: controller is mf-dsmc, detector mf-dsmo, "
            "estimator mf-dfosme) or any method with knobs in 'mfdiag methods'."
        ),
    ] = "controller",
    method: Annotated[Tuner, typer.Option(help="The tuner (ddpg needs mfdiag[rl]).")] = "cmaes",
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
    train: Annotated[
        Path | None,
        typer.Option(help="Tune on every scenario of this suite TOML (instead of --scenario)."),
    ] = None,
    test: Annotated[
        Path | None,
        typer.Option(help="Report the tuned parameters' objective on this suite too."),
    ] = None,
    quiet: Annotated[bool, typer.Option(help="No progress on stderr.")] = False,
) -> None:
    """Tune one stage's parameters (reward -Σ|error|, the paper's objective)."""

    from mfdiag.tune import total_objective, write_outputs
    from mfdiag.tune import tune as run_tune

    sc = _scenario(scenario, None, None, None, "tune")
    base = _params("tune", params)
    workers = _workers(workers)
    train_runs = _suite_runs("tune", train) if train is not None else None
    try:
        with (
            _interruptible("tune", "nothing written"),
            _runs_progress("tune", quiet or as_json) as tick,
        ):
            result = run_tune(target, sc, base=base, budget=budget, seed=seed, workers=workers,
                              method=method, train=train_runs, progress=tick)  # fmt: skip
        extra: dict[str, Any] = {}
        if train is not None or test is not None:
            extra["train_objective"] = result.best_objective
            extra["train"] = str(train) if train is not None else f"scenario {scenario}"
        if test is not None:
            test_runs = _suite_runs("tune", test, result.params)
            with _interruptible("tune", "nothing written"):
                extra["test_objective"] = total_objective(result.target, test_runs, result.params)
            extra["test"] = str(test)
    except ValueError as exc:
        raise _fail("tune", str(exc)) from None
    with _interruptible("tune", f"while writing {out}: rerun for every file"):
        paths = write_outputs(result, out, extra)
    s = {**result.summary(), **extra}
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
        if "test_objective" in s:
            typer.echo(f"  out of sample ({test}): Σ|error| {s['test_objective']:.6g}")
        typer.echo(f"wrote {', '.join(str(p) for p in paths)}")


@contextmanager
def _interruptible(command: str, what: str) -> Iterator[None]:
    """A Ctrl-C or SIGTERM in the block: one line saying ``what`` of the outputs, exit 130."""
    try:
        yield
    except KeyboardInterrupt:
        raise _fail(command, f"interrupted; {what}", EXIT_INTERRUPTED) from None


def _suite_runs(command: str, path: Path, params: Any = None) -> list[Any]:
    """(scenario, run) pairs of a suite file's scenarios: the run of a monitor target is
    the MF-DSMC run of its scenario under ``params`` (made by ``tune``; here for --test)."""
    from mfdiag._config import ConfigError
    from mfdiag.datasets.scenario import simulate
    from mfdiag.score import load_suite

    try:
        _, _, scenarios = load_suite(path)
    except (ConfigError, ValueError) as exc:
        raise _fail(command, str(exc)) from None
    if params is None:
        return [(s.scenario, None) for s in scenarios]
    runs = []
    for s in scenarios:
        sc = params.apply(s.scenario)
        runs.append((sc, simulate(sc, "mf-dsmc")))
    return runs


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
    quiet: Annotated[bool, typer.Option(help="No progress on stderr.")] = False,
    workers: WorkersOption = 0,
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
        with _runs_progress("score", quiet or as_json) as tick:
            card = run_score(scenarios, out, score_from, progress=tick, monitor=p.monitor,
                             workers=_workers(workers))  # fmt: skip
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
    quiet: Annotated[bool, typer.Option(help="No progress on stderr.")] = False,
    params: ParamsOption = None,
    workers: WorkersOption = 0,
) -> None:
    """Gate on the diagnosis metrics: exit 1 if any moved towards worse beyond tolerance.

    Exit codes: 0 all within tolerance; 1 a regression; 2 usage error; 3 a baseline or suite
    that cannot be read or does not match (a metric missing on either side, a changed suite).
    """

    from mfdiag.regress import RegressError, run_regress

    try:
        p = _params("regress", params)
        with _runs_progress("regress", quiet or as_json) as tick:
            code, findings, _ = run_regress(suite, baseline, out, update_baseline, params=p,
                                            progress=tick, workers=_workers(workers))  # fmt: skip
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


@app.command()
def methods(
    as_json: Annotated[bool, typer.Option("--json", help="Print the list as JSON.")] = False,
) -> None:
    """List every registered method: role, parameters (tunable bounds) and equations."""
    from mfdiag.pipeline.registry import describe

    listing = describe()
    if as_json:
        sys.stdout.write(json.dumps(listing, indent=2) + "\n")
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="mfdiag methods (--json: defaults, bounds, summaries)")
    for col in ("name", "role", "tuned parameters", "equations"):
        table.add_column(col)
    for m in listing:
        tuned = ", ".join(p["name"] for p in m["params"] if "bounds" in p) or "-"
        table.add_row(m["name"], m["role"], tuned, m["equations"])
    Console().print(table)


def _reproduce_fair(out: Path, as_json: bool, budget: int) -> None:

    from mfdiag._io import write_text
    from mfdiag.fair import format_fair, reproduce_fair

    try:
        with _interruptible("reproduce", "nothing written"):
            table = reproduce_fair(budget=budget, workers=_workers(0))
    except ValueError as exc:
        raise _fail("reproduce", str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "table1-fair.json", json.dumps(table, indent=2) + "\n")
    if as_json:
        sys.stdout.write(json.dumps(table, indent=2) + "\n")
    else:
        typer.echo(format_fair(table))
        typer.echo(f"\nwrote {out / 'table1-fair.json'}")
