"""The ``mfdiag`` command line: thin typer commands, heavy imports inside each command.

The app, its shared options and the exit codes are in ``_app``; the commands on one log in
``run``, the studies of the methods in ``study``, the ``datasets`` group in ``data``.
"""

from __future__ import annotations

import sys
from typing import Any

from mfdiag.cli import data, run, study  # noqa: F401 - each registers its commands
from mfdiag.cli._app import app

__all__ = ["app", "main"]


def _stop(signum: int, _frame: object) -> None:
    """SIGTERM and SIGHUP stop a command as Ctrl-C does: valid outputs, exit 130."""
    raise KeyboardInterrupt


def _unraisable(hook: Any) -> None:
    """A stop (Ctrl-C, SIGTERM, SIGHUP) that lands while a finalizer runs (``__del__``:
    LLVM's, while numba loads machine code) ends that finalizer only, and Python would
    print it as an ignored exception: deliver it again instead, quietly, as a SIGTERM
    (always :func:`_stop` here, where SIGINT may be ignored) from a helper thread 50 ms
    later, so that it reaches the command once the finalizer is over (should it land in
    another, this runs again)."""
    if isinstance(hook.exc_value, KeyboardInterrupt):
        import _thread
        import signal
        import threading

        again = threading.Timer(0.05, _thread.interrupt_main, (signal.SIGTERM,))
        again.daemon = True  # never holds up an exit
        again.start()
        return
    sys.__unraisablehook__(hook)


def main() -> None:
    import signal

    for name in ("SIGTERM", "SIGHUP"):  # SIGHUP is not on every platform
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), _stop)
    sys.unraisablehook = _unraisable
    app()
