"""The exit codes of every ``mfdiag`` command, defined once (docs/files.md, "Errors and
exit codes")."""

from __future__ import annotations

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_DAMAGED_LOG",
    "EXIT_INTERRUPTED",
    "EXIT_MISMATCH",
    "EXIT_OK",
    "EXIT_REGRESSION",
    "EXIT_USAGE",
    "INTERRUPTED_LINE",
    "stop_as_interrupt",
]

EXIT_OK = 0
#: ``mfdiag regress``: a metric moved towards worse beyond its tolerance
EXIT_REGRESSION = 1
#: a bad option or option value (typer's own usage errors use it too)
EXIT_USAGE = 2
#: a file that cannot be used at all: missing, not a log, a mapping or schema that does
#: not fit, a calibration log that is too short or flags a fault
EXIT_BAD_INPUT = 3
#: ``mfdiag regress``: a baseline or suite that cannot be read or does not match
EXIT_MISMATCH = EXIT_BAD_INPUT
#: a log damaged part-way (cut, bad CRC, steps out of order, NaN, missing samples); the
#: outputs hold everything before the damage
EXIT_DAMAGED_LOG = 4
#: stopped by Ctrl-C or SIGTERM; the outputs are valid and hold every step replayed
EXIT_INTERRUPTED = 130
#: what a command says of a stop that lands before it runs (while it starts up)
INTERRUPTED_LINE = "mfdiag: interrupted; rerun the command"


def _stop(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def stop_as_interrupt() -> None:
    """SIGTERM and SIGHUP stop a command as Ctrl-C does (KeyboardInterrupt: valid outputs,
    exit 130). Standard library only, so that the ``mfdiag`` command sets it before its
    first heavy import."""
    import signal

    for name in ("SIGTERM", "SIGHUP"):  # SIGHUP is not on every platform
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), _stop)
