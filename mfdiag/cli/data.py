"""The ``datasets`` command group."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from mfdiag.cli._app import (
    DETECTOR_HELP,
    ESTIMATOR_HELP,
    Detector,
    Encoding,
    Estimator,
    ParamsOption,
    WorkersOption,
    _fail,
    _params,
    _runs_progress,
    _workers,
    app,
)
from mfdiag.exits import EXIT_DAMAGED_LOG, EXIT_INTERRUPTED, EXIT_USAGE

if TYPE_CHECKING:
    pass


datasets_app = typer.Typer(
    no_args_is_help=True, help="Labelled datasets over a grid of runs.", rich_markup_mode=None
)
app.add_typer(datasets_app, name="datasets")


@datasets_app.command("generate")
def datasets_generate(
    spec: Annotated[Path, typer.Argument(help="A grid spec TOML (docs/datasets.md).")],
    out: Annotated[Path, typer.Option(help="Dataset directory (rerun the same to resume).")],
    workers: WorkersOption = 0,
    scheduler: Annotated[
        str | None, typer.Option(help="Dask scheduler address (needs mfdiag[dask]).")
    ] = None,
    mcap: Annotated[bool, typer.Option(help="Also write one MCAP log per scenario.")] = False,
    encoding: Annotated[
        Encoding, typer.Option(help="With --mcap: the logs' messages as JSON or ROS 2 CDR.")
    ] = "json",
    memory_mb: Annotated[float, typer.Option(help="Memory one task may use.")] = 2048.0,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Simulate every scenario of a grid into one partitioned Parquet dataset."""

    from mfdiag._config import ConfigError
    from mfdiag.datasets.generate import generate, load_spec, tasks

    try:
        grid = load_spec(spec, memory_mb)
    except ConfigError as exc:
        raise _fail("datasets generate", str(exc)) from None
    n_workers = _workers(workers)
    total = sum(len(t.params) for t in tasks(grid))
    show = not quiet and sys.stderr.isatty()
    with _dataset_job("datasets generate", out, scheduler) as client:
        if show:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                ProgressColumn,
                TextColumn,
                TimeRemainingColumn,
            )
            from rich.text import Text

            class Rate(ProgressColumn):
                """Scenarios per second, whole ("–" until rich has measured it)."""

                def render(self, task: Any) -> Text:
                    speed = task.speed
                    return Text("– scenarios/s" if speed is None else f"{speed:,.0f} scenarios/s")

            columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                       Rate(), TimeRemainingColumn())  # fmt: skip
            with Progress(*columns, console=Console(stderr=True)) as bar:
                job = bar.add_task("scenarios", total=total)
                manifest = generate(grid, out, workers=n_workers, client=client, mcap=mcap,
                                    encoding=encoding,
                                    on_task=lambda k: bar.advance(job, k))  # fmt: skip
        else:
            manifest = generate(
                grid, out, workers=n_workers, client=client, mcap=mcap, encoding=encoding
            )
    typer.echo(
        f"{manifest['scenarios']} scenarios ({manifest['diverged']} diverged), "
        f"{manifest['rows']:,} rows in {len(manifest['files'])} files under {out}",
        err=True,
    )


@contextmanager
def _dataset_job(command: str, out: Path, scheduler: str | None) -> Iterator[Any]:
    """A dataset command's run: the Dask client of ``--scheduler`` (or None), and its
    errors as one line and an exit code (a damaged file 4, other bad input 3, Ctrl-C 130:
    rerun to resume)."""
    from mfdiag._config import ConfigError
    from mfdiag.batch_diagnose import DamagedDataset
    from mfdiag.logs import LogError

    client = _client(command, scheduler)
    try:
        yield client
    except DamagedDataset as exc:
        raise _fail(command, str(exc), EXIT_DAMAGED_LOG) from None
    except ConfigError as exc:
        raise _fail(command, str(exc)) from None
    except LogError as exc:  # e.g. --params calibrated on another system
        raise _fail(command, str(exc), exc.exit_code) from None
    except KeyboardInterrupt:
        raise _fail(command, f"interrupted; rerun the same command to resume {out}",
                    EXIT_INTERRUPTED) from None  # fmt: skip
    except OSError as exc:
        raise _fail(command, f"cannot write to {out}: {exc.strerror or exc}") from None
    finally:
        if client is not None:
            client.close()


def _client(command: str, scheduler: str | None) -> Any:
    """A Dask client of ``--scheduler``, or None."""
    if scheduler is None:
        return None
    try:
        from distributed import Client
    except ImportError:
        raise _fail(
            command, "--scheduler needs the dask extra: pip install 'mfdiag[dask]'"
        ) from None
    try:
        return Client(scheduler, timeout=10)
    except (OSError, ValueError, TypeError) as exc:  # unreachable, or not an address
        raise _fail(
            command,
            f"cannot reach the Dask scheduler {scheduler!r}: {exc} (give HOST:PORT, "
            "e.g. tcp://127.0.0.1:8786)",
        ) from None


@datasets_app.command("diagnose")
def datasets_diagnose(
    dataset: Annotated[Path, typer.Argument(help="A dataset of 'mfdiag datasets generate'.")],
    out: Annotated[Path, typer.Option(help="Output directory (rerun the same to resume).")],
    detector: Annotated[Detector, typer.Option(help=DETECTOR_HELP)] = "lfd",
    estimator: Annotated[Estimator, typer.Option(help=ESTIMATOR_HELP)] = "lfd",
    params: ParamsOption = None,
    score_from: Annotated[
        int, typer.Option(help="Metrics count steps k >= this (every step is diagnosed).")
    ] = 0,
    workers: WorkersOption = 0,
    scheduler: Annotated[
        str | None, typer.Option(help="Dask scheduler address (needs mfdiag[dask]).")
    ] = None,
    quiet: Annotated[bool, typer.Option(help="No progress on stderr.")] = False,
) -> None:
    """Diagnose every scenario of a dataset, as 'mfdiag replay' would its log: estimates,
    per-scenario metrics and a scorecard over the dataset's axes."""

    from mfdiag.batch_diagnose import diagnose_dataset
    from mfdiag.replay.engine import ReplayOptions

    command = "datasets diagnose"
    try:
        opts = ReplayOptions(detector=detector, estimator=estimator, score_from=score_from,
                             monitor=_params(command, params).monitor)  # fmt: skip
    except ValueError as exc:
        raise _fail(command, str(exc), EXIT_USAGE) from None
    with _dataset_job(command, out, scheduler) as client:
        with _runs_progress("diagnose", quiet) as tick:
            card = diagnose_dataset(
                dataset, out, opts, workers=_workers(workers), client=client,
                on_task=None if tick is None else lambda i, n: tick(i - 1, n, "data files"),
            )  # fmt: skip
    typer.echo(
        f"diagnosed {card['complete']}/{card['scenarios']} scenarios completely; "
        f"metrics.parquet and scorecard.json in {out}",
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
