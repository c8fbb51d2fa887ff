"""The ``mfdiag`` command line: thin typer commands, heavy imports inside each command.

The app, its shared options and the exit codes are in ``_app``; the commands on one log in
``run``, the studies of the methods in ``study``, the ``datasets`` group in ``data``.
"""

from __future__ import annotations

import sys
from typing import Any

from mfdiag.cli import data, run, study  # noqa: F401 - each registers its commands
from mfdiag.cli._app import app
from mfdiag.exits import EXIT_INTERRUPTED, INTERRUPTED_LINE, stop_as_interrupt

__all__ = ["app", "main"]


def _unraisable(hook: Any) -> None:
    """A stop (Ctrl-C, SIGTERM, SIGHUP) that lands while a finalizer runs (``__del__``:
    LLVM's, while numba loads machine code) ends that finalizer only, and Python would
    print it as an ignored exception: deliver it again instead, quietly, as a SIGTERM
    (always a stop here, :func:`mfdiag.exits.stop_as_interrupt`, where SIGINT may be
    ignored) from a helper thread 50 ms later, so that it reaches the command once the
    finalizer is over (should it land in another, this runs again)."""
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
    from mfdiag.pipeline import lfd

    lfd.NUMBA_BLAS = False  # this process compiles LFD's kernels only
    stop_as_interrupt()  # set already by the command's entry (mfdiag.__main__)
    sys.unraisablehook = _unraisable
    try:
        app()
    except SystemExit as exc:
        # typer ends an interrupt no command caught (one before the command began, or in
        # a command that does not catch it) with a silent 130; the commands that catch it
        # say theirs (an Exit raised from None)
        if isinstance(getattr(exc.__context__, "__cause__", None), KeyboardInterrupt):
            _interrupted()
        _exit(exc.code)
    except KeyboardInterrupt:  # before typer itself ran
        _interrupted()
        _exit(EXIT_INTERRUPTED)
    _exit(0)


def _interrupted() -> None:
    print(INTERRUPTED_LINE, file=sys.stderr)


def _exit(code: object) -> None:
    """End the process as Python's own exit would (threads joined, atexit handlers run:
    child processes, temporary files, logging; streams flushed) but without tearing down
    every module's objects one by one: with numba loaded that teardown took 0.35-0.45 s
    of every command (README, "Speed"). Everything mfdiag writes is closed before this
    point."""
    import atexit
    import os
    import threading

    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # sys.exit("message"): Python prints it and exits 1
        print(code, file=sys.stderr)
        status = 1
    for t in threading.enumerate():
        if t is not threading.main_thread() and not t.daemon:
            t.join()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more to say
            pass
    os._exit(status)
