"""The ``mfdiag`` command line. Thin typer commands; heavy imports inside each command.

Exit codes: 0 success; 2 usage error (typer); 3 an input that cannot be read or used.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)

EXIT_BAD_INPUT = 3


@app.callback()
def _root() -> None:
    """mfdiag: model-free distributed control and fault diagnosis of multi-agent systems."""


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option(help="Directory for table1.json and Figures 2-6.")] = Path(
        "reproduce-out"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="Print table1.json on stdout.")] = False,
) -> None:
    """Run the paper's Section 6 setup and print Table I beside the paper's values."""
    from mfdiag.reproduce import format_table, reproduce, write_figures, write_table

    rep = reproduce()
    try:
        path = write_table(rep.table, out)
        figs = write_figures(rep, out)
    except OSError as exc:
        typer.echo(
            f"mfdiag reproduce: cannot write to {out}: {exc.strerror or exc}; choose another --out",
            err=True,
        )
        raise typer.Exit(EXIT_BAD_INPUT) from None
    if as_json:
        sys.stdout.write(json.dumps(rep.table, indent=2) + "\n")
    else:
        typer.echo(format_table(rep.table))
        typer.echo(f"\nwrote {path} and {len(figs)} figures in {out}")


def main() -> None:
    app()
