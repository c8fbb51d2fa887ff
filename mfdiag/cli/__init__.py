"""The ``mfdiag`` command line: thin typer commands, heavy imports inside each command.

The app, its shared options and the exit codes are in ``_app``; the commands on one log in
``run``, the studies of the methods in ``study``, the ``datasets`` group in ``data``.
"""

from __future__ import annotations

from mfdiag.cli import data, run, study  # noqa: F401 - each registers its commands
from mfdiag.cli._app import app

__all__ = ["app", "main"]


def _stop(signum: int, _frame: object) -> None:
    """SIGTERM and SIGHUP stop a command as Ctrl-C does: valid outputs, exit 130."""
    raise KeyboardInterrupt


def main() -> None:
    import signal

    for name in ("SIGTERM", "SIGHUP"):  # SIGHUP is not on every platform
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), _stop)
    app()
