"""`mfdiag datasets diagnose`: each scenario's diagnoses equal `mfdiag replay` of its MCAP
log bit for bit; serial, pool and Dask give the same bytes; resume; damage is exit 4."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from mfdiag.batch_diagnose import DamagedDataset, diagnose_dataset
from mfdiag.cli import app
from mfdiag.datasets.generate import generate, load_spec
from mfdiag.logs import open_log
from mfdiag.replay.engine import ReplayOptions, replay

GRID = """
name = "d"
n_steps = 250
seeds = 2
partition_by = ["fault_kind"]
batch_size = 4
[axes]
fault_kind = ["bias", "intermittent"]
onset = [151]
fault_agent = [0, "all"]
noise_std = [0.0, 0.02]
"""
PAIRS = [ReplayOptions(), ReplayOptions(detector="mf-dsmo", estimator="mf-dfosme", score_from=101)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("ds")
    (d / "grid.toml").write_text(GRID)
    generate(load_spec(d / "grid.toml"), d / "ds", workers=1, mcap=True)
    return d / "ds"


def _tree(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("opts", PAIRS, ids=["lfd", "paper"])
def test_each_scenario_equals_its_replay(
    dataset: Path, tmp_path: Path, opts: ReplayOptions
) -> None:
    card = diagnose_dataset(dataset, tmp_path / "diag", opts)
    assert card["scenarios"] == card["complete"] == 16
    est = pd.read_parquet(tmp_path / "diag" / "estimates")
    metrics = pd.read_parquet(tmp_path / "diag" / "metrics.parquet").set_index("scenario_id")
    assert len(metrics) == 16 and set(est["scenario_id"].astype(str)) == set(metrics.index)
    for log in sorted((dataset / "mcap").glob("*/log.mcap")):
        sid = log.parent.name
        res = replay(open_log(log), tmp_path / "r" / sid, opts)
        want = pd.read_parquet(tmp_path / "r" / sid / "estimates.parquet")
        got = est[est["scenario_id"] == sid].drop(columns=["scenario_id", "fault_kind_part"])
        pd.testing.assert_frame_equal(got.reset_index(drop=True), want, check_exact=True)
        for method, figures in res.metrics["methods"].items():
            for name, value in figures.items():
                cell = metrics.loc[sid, f"{method}.{name}"]
                assert (json.loads(cell) if isinstance(value, list) else cell) == value or (
                    value is None and pd.isna(cell)
                )
    # the scorecard's means and medians are those of the rows
    det = opts.detector
    far = metrics[f"{det}.false_alarm_rate"].dropna()
    assert card["overall"][det]["false_alarm_rate"] == pytest.approx(far.mean(), abs=1e-6)
    assert card["overall"][det]["false_alarm_rate_median"] == pytest.approx(far.median(), abs=1e-6)
    rmse = metrics[f"{opts.estimator}.estimation_rmse"].dropna()
    assert rmse.mean() != pytest.approx(rmse.median(), rel=1e-3)  # the check can tell them apart
    assert card["overall"][opts.estimator]["estimation_rmse_median"] == pytest.approx(
        rmse.median(), abs=1e-6
    )
    bias = metrics.loc[metrics["fault_kind"] == "bias", f"{det}.missed_detection_rate"]
    assert card["by_axis"]["fault_kind"]["bias"][det]["missed_detection_rate"] == (
        pytest.approx(bias.mean(), abs=1e-6)
    )


def test_pool_and_dask_write_the_same_bytes_and_resume(dataset: Path, tmp_path: Path) -> None:
    diagnose_dataset(dataset, tmp_path / "serial", workers=1)
    diagnose_dataset(dataset, tmp_path / "pool", workers=2)
    assert _tree(tmp_path / "serial") == _tree(tmp_path / "pool")
    # resume: a lost estimates file and a lost marker are redone, the rest is kept
    victim = next((tmp_path / "pool" / "estimates").rglob("*.parquet"))
    victim.unlink()
    marker = sorted((tmp_path / "pool" / "tasks").glob("*.json"))[-1]
    marker.unlink()
    diagnose_dataset(dataset, tmp_path / "pool", workers=1)
    assert _tree(tmp_path / "serial") == _tree(tmp_path / "pool")
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:  # fmt: skip
        with distributed.Client(cluster) as client:
            diagnose_dataset(dataset, tmp_path / "dask", client=client)
    assert _tree(tmp_path / "serial") == _tree(tmp_path / "dask")


def test_damage_and_other_options_are_refused(dataset: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    victim = next((bad / "data").rglob("*.parquet"))
    victim.write_bytes(victim.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(DamagedDataset, match="SHA-256 is not the manifest's"):
        diagnose_dataset(bad, tmp_path / "o", workers=1)
    res = CliRunner().invoke(app, ["datasets", "diagnose", str(bad), "--out", str(tmp_path / "c"),
                                   "--workers", "1", "--quiet"])  # fmt: skip
    assert res.exit_code == 4 and victim.name in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    diagnose_dataset(dataset, tmp_path / "d", workers=1)
    res = CliRunner().invoke(app, ["datasets", "diagnose", str(dataset), "--out",
                                   str(tmp_path / "d"), "--detector", "kf", "--quiet"])  # fmt: skip
    assert res.exit_code == 3 and "other options" in res.stderr
    # the table has the rows' types: one per axis, and the metrics
    t = pq.read_table(tmp_path / "d" / "metrics.parquet")
    assert t.schema.field("fault_agent").type == "string"
    assert np.issubdtype(t.schema.field("noise_std").type.to_pandas_dtype(), np.floating)


def test_an_interrupted_run_resumes_to_the_same_bytes(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C inside a scenario's replay: the task writes no marker, and a rerun gives the
    bytes of an uninterrupted run."""
    import dataclasses

    import mfdiag.batch_diagnose as bd

    real, calls = bd.replay_runs, []

    def cut(*args: object, **kw: object) -> object:
        res = real(*args, **kw)  # type: ignore[arg-type]
        calls.append(1)  # the second task's second scenario is cut short
        return [dataclasses.replace(r, interrupted=i == 1 and len(calls) == 2)
                for i, r in enumerate(res)]  # fmt: skip

    monkeypatch.setattr(bd, "replay_runs", cut)
    with pytest.raises(KeyboardInterrupt):
        diagnose_dataset(dataset, tmp_path / "cut", workers=1)
    monkeypatch.undo()
    done = len(list((tmp_path / "cut" / "tasks").glob("*.json")))
    assert done < len(json.loads((dataset / "manifest.json").read_text())["files"])
    diagnose_dataset(dataset, tmp_path / "cut", workers=1)
    diagnose_dataset(dataset, tmp_path / "whole", workers=1)
    assert _tree(tmp_path / "cut") == _tree(tmp_path / "whole")


def test_no_pandas_in_dataset_jobs_or_a_parquet_replay(tmp_path: Path) -> None:
    """pyarrow imports pandas at its first conversion; generate, diagnose and the replay of
    one of mfdiag's Parquet logs convert with mfdiag._arrow, so none imports it (0.4 s a
    process). Nor scipy.sparse (0.2-0.5 s): the paper's 3-agent graph is held dense, and
    the default methods (LFD) do not read the graph."""
    (tmp_path / "grid.toml").write_text(GRID)
    code = f"""
import dataclasses, sys
from pathlib import Path
from mfdiag.batch_diagnose import diagnose_dataset
from mfdiag.datasets.generate import generate, load_spec
from mfdiag.datasets.scenario import Scenario, closed_loop
from mfdiag.logs import LogWriter, open_log
from mfdiag.replay.engine import replay
d = Path({str(tmp_path)!r})
generate(load_spec(d / "grid.toml"), d / "ds", workers=1)
diagnose_dataset(d / "ds", d / "diag", workers=1)
sc = dataclasses.replace(Scenario.paper(), n_steps=250)
w = LogWriter(d / "log", sc.log_meta("mf-dsmc"))
for s in closed_loop(sc):
    w.write(s)
w.close()
steps = [replay(open_log(d / "log" / f"log.{{x}}"), d / x).steps for x in ("parquet", "mcap")]
print(*steps, "pandas" in sys.modules, "scipy.sparse" in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["250", "250", "False", "False"]
    assert (tmp_path / "diag" / "metrics.parquet").is_file()
