"""``python -m mfdiag``: the ``mfdiag`` command."""

from mfdiag.cli import main

if __name__ == "__main__":
    main()
