"""``open_log``: an MCAP, Parquet or CSV log opened for replay, by its first bytes."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mfdiag.exits import EXIT_BAD_INPUT
from mfdiag.logs.mapping import Mapping
from mfdiag.logs.mcap import open_mcap
from mfdiag.logs.records import MCAP_MAGIC, PARQUET_MAGIC, LogError, Source
from mfdiag.logs.tidy import open_tidy

Array = NDArray[np.float64]


def open_log(
    path: Path,
    mapping: Mapping | None = None,
    *,
    follow: bool = False,
    poll: float = 0.05,
    idle: float | None = None,
) -> Source:
    """Open an MCAP, Parquet or CSV log for replay; errors raise :class:`LogError`.

    ``follow`` (MCAP only) waits for data at the end of the file until the writer
    finishes it, or, with ``idle`` seconds, until the file has not grown for that long (a
    writer that died). Metadata, agents and topology are known on return; steps are read
    lazily.
    """
    mapping = mapping or Mapping()
    since = time.monotonic()
    while follow and not path.exists():  # the writer has not created it yet
        if idle is not None and time.monotonic() - since > idle:
            raise LogError(f"{path}: no such file after {idle:g} s of waiting", EXIT_BAD_INPUT)
        time.sleep(poll)
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except FileNotFoundError:
        raise LogError(
            f"{path}: no such file; give the path of an MCAP or Parquet log", EXIT_BAD_INPUT
        ) from None
    except OSError as exc:
        raise LogError(f"{path}: cannot open: {exc.strerror or exc}", EXIT_BAD_INPUT) from None
    if head == MCAP_MAGIC or (follow and MCAP_MAGIC.startswith(head)):
        return open_mcap(path, mapping, follow, poll, idle)
    if follow:
        raise LogError(f"{path}: --follow needs an MCAP log, this is not one", EXIT_BAD_INPUT)
    if head[:4] == PARQUET_MAGIC:
        return open_tidy(path, "parquet", mapping)
    if path.suffix.lower() == ".csv":
        return open_tidy(path, "csv", mapping)
    raise LogError(
        f"{path}: not an MCAP, Parquet or .csv file (first bytes {head[:8]!r}); "
        "give an mfdiag log or a CSV with a mapping",
        EXIT_BAD_INPUT,
    )
