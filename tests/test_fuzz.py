"""Seeded fuzzing of the log readers through the CLI, as a user's bad day would: byte cuts
and single-bit flips of MCAP, Parquet and CSV logs.

For every damaged file: no traceback; the exit code is 0, 3 or 4; an exit 0 has exactly the
clean run's metrics (a flip that changes a diagnosis must be caught: checksums cover every
byte that can), except that a CSV, which carries no checksum, may lose whole trailing steps
to a cut at a row boundary and then reports only the steps it has; an exit 4 leaves valid
outputs holding every complete step before the damage.
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from mfdiag.cli import app
from mfdiag.datasets.scenario import Scenario, closed_loop
from mfdiag.logs import LogWriter

PAIR = ["--detector", "mf-dsmo", "--estimator", "mf-dfosme"]  # fast: no calibration
#: per format and kind of damage; MFDIAG_FUZZ_CASES=500 for a deeper run
CASES = int(os.environ.get("MFDIAG_FUZZ_CASES", "24"))


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("clean")
    w = LogWriter(out, Scenario.paper().log_meta("mf-dsmc"), chunk_size=4096, batch_steps=50)
    for s in closed_loop(Scenario.paper()):
        w.write(s)
    w.close()
    csv = out / "log.csv"
    cols = ["t_ns", "agent", "u", "y"]
    pd.read_parquet(out / "log.parquet", columns=cols).to_csv(csv, index=False)
    return {"mcap": out / "log.mcap", "parquet": out / "log.parquet", "csv": csv}


def _replay(path: Path, out: Path) -> tuple[int, str, dict[str, Any] | None]:
    res = CliRunner().invoke(app, ["replay", str(path), "--out", str(out), *PAIR])
    # a traceback is an exception other than the exit typer raises
    assert res.exception is None or isinstance(res.exception, SystemExit), res.output
    metrics_path = out / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else None
    return res.exit_code, res.output, metrics


def _figures(m: dict[str, Any]) -> dict[str, Any]:
    return {"steps": m["steps"], "methods": m["methods"], "tracking": m["tracking_rmse"]}


@pytest.fixture(scope="module")
def clean(logs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = {}
    for kind, path in logs.items():
        code, text, m = _replay(path, tmp_path_factory.mktemp(f"clean-{kind}"))
        assert code == 0 and m is not None, text
        assert m["integrity"] == ("none" if kind == "csv" else "checksums")
        assert ("carries no checksum" in text) == (kind == "csv")  # said once, for CSV
        out[kind] = m
    return out


def _check_outputs(out: Path, m: dict[str, Any] | None) -> None:
    """Valid outputs: every file reads, and the estimates hold the steps metrics.json says."""
    if m is None:
        return
    est = pq.read_table(out / "estimates.parquet")
    assert est.num_rows == m["steps"] * m["n_agents"]
    if m["steps"]:
        ks = est.column("k").to_pylist()
        assert ks == sorted(ks) and ks[-1] - ks[0] + 1 == m["steps"]  # no step lost between


@pytest.mark.parametrize("kind", ["mcap", "parquet", "csv"])
def test_byte_cuts(kind: str, logs: dict[str, Path], clean: dict[str, Any], tmp_path: Path):
    data = logs[kind].read_bytes()
    rng = random.Random(f"cut-{kind}")
    for i in range(CASES):
        cut = rng.randrange(1, len(data))
        path = tmp_path / f"cut{i}{logs[kind].suffix}"
        path.write_bytes(data[:cut])
        out = tmp_path / f"out{i}"
        code, text, m = _replay(path, out)
        assert code in (0, 3, 4), (cut, text)
        _check_outputs(out, m)
        if code == 0:
            assert m is not None
            if kind == "csv":  # a cut at a row boundary: a shorter log, reported as such
                assert m["steps"] <= clean[kind]["steps"], (cut, text)
            else:
                assert _figures(m) == _figures(clean[kind]), (cut, text)
        if code == 4 and m is not None:
            assert m["complete"] is False


@pytest.mark.parametrize("kind", ["mcap", "parquet"])
def test_bit_flips(kind: str, logs: dict[str, Path], clean: dict[str, Any], tmp_path: Path):
    """A CSV has no checksum: a flipped digit is a different number (docs/files.md)."""
    data = logs[kind].read_bytes()
    rng = random.Random(f"flip-{kind}")
    for i in range(CASES):
        pos, bit = rng.randrange(len(data)), rng.randrange(8)
        flipped = bytearray(data)
        flipped[pos] ^= 1 << bit
        path = tmp_path / f"flip{i}{logs[kind].suffix}"
        path.write_bytes(bytes(flipped))
        out = tmp_path / f"out{i}"
        code, text, m = _replay(path, out)
        assert code in (0, 3, 4), (pos, bit, text)
        _check_outputs(out, m)
        if code == 0:
            assert m is not None
            assert _figures(m) == _figures(clean[kind]), (pos, bit, text)
