"""The ``mfdiag`` command (its console script, and ``python -m mfdiag``).

Its entry sets what a stop does before the command line's imports (typer, pydantic,
numpy: about 0.3 s), so that Ctrl-C, SIGTERM or SIGHUP there ends with the one line and
exit 130 of a stop anywhere else, not a traceback or a bare death by the signal.
"""

from __future__ import annotations


def main() -> None:
    import sys

    from mfdiag.exits import EXIT_INTERRUPTED, INTERRUPTED_LINE, stop_as_interrupt

    stop_as_interrupt()
    try:
        from mfdiag.cli import main as command
    except KeyboardInterrupt:
        print(INTERRUPTED_LINE, file=sys.stderr)
        raise SystemExit(EXIT_INTERRUPTED) from None
    command()


if __name__ == "__main__":
    main()
