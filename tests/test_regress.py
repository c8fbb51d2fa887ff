"""`mfdiag regress`: determinism, a deliberate degradation caught, mismatches blocked."""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from conftest import small_suite
from typer.testing import CliRunner

from mfdiag.cli import app
from mfdiag.pipeline.monitor import MonitorParams
from mfdiag.pipeline.threshold import FDTParams
from mfdiag.regress import RegressError, collect, run_regress
from mfdiag.score import load_suite

ROOT = Path(__file__).resolve().parents[1]
SMALL = small_suite(seed=2, n_steps=250)


@pytest.fixture()
def small(tmp_path: Path) -> tuple[Path, Path]:
    suite = tmp_path / "small.toml"
    suite.write_text(SMALL)
    baseline = tmp_path / "baseline.json"
    code, _, _ = run_regress(suite, baseline, tmp_path / "u", update=True)
    assert code == 0 and baseline.exists()
    return suite, baseline


def test_two_runs_give_identical_metrics(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(SMALL)
    _, start, scenarios = load_suite(tmp_path / "s.toml")
    a = collect(scenarios, start, tmp_path / "a", None)
    b = collect(scenarios, start, tmp_path / "b", None)
    assert a == b
    assert set(a) == {"bias/paper/sigma=0.01", "table1/paper"}


def test_unchanged_code_passes(small: tuple[Path, Path], tmp_path: Path) -> None:
    suite, baseline = small
    code, findings, _ = run_regress(suite, baseline, tmp_path / "r")
    assert code == 0 and findings and all(f.status == "ok" for f in findings)
    junit = ET.parse(tmp_path / "r" / "junit.xml").getroot()[0]
    assert junit.get("failures") == "0" and len(junit) == len(findings)


def test_halving_the_threshold_floor_is_a_regression(small: tuple[Path, Path], tmp_path: Path):
    """A degradation made through a parameter override, not in the code."""
    suite, baseline = small
    worse = MonitorParams(threshold=FDTParams(floor=0.025))  # half the paper's 0.05
    code, findings, _ = run_regress(suite, baseline, tmp_path / "r", monitor=worse)
    assert code == 1
    reg = {(f.scenario, f.method, f.metric) for f in findings if f.status == "regression"}
    assert ("bias/paper/sigma=0.01", "mf-dsmo", "false_alarm_rate") in reg
    # the Kalman filter does not use that threshold: nothing of it moved
    assert not any(m == "kf" for _, m, _ in reg)
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["findings"][0]["status"] == "regression", "regressions first"
    junit = ET.parse(tmp_path / "r" / "junit.xml").getroot()[0]
    assert int(junit.get("failures")) == len(reg)
    assert "false_alarm_rate" in (tmp_path / "r" / "report.md").read_text()


def test_mismatches_block_with_exit_3(small: tuple[Path, Path], tmp_path: Path) -> None:
    suite, baseline = small
    data = json.loads(baseline.read_text())
    del data["metrics"]["table1/paper"]["mfac"]
    (tmp_path / "missing.json").write_text(json.dumps(data))
    code, findings, _ = run_regress(suite, tmp_path / "missing.json", tmp_path / "r")
    assert code == 3
    assert [f.method for f in findings if f.status == "missing"] == ["mfac"]
    changed = tmp_path / "changed.toml"
    changed.write_text(SMALL.replace("magnitude = 0.1", "magnitude = 0.2"))
    with pytest.raises(RegressError, match="changed since this baseline"):
        run_regress(changed, baseline, tmp_path / "r")
    for text in ("{not json", "[1, 2, 3]"):  # the list raised AttributeError before
        (tmp_path / "bad.json").write_text(text)
        with pytest.raises(RegressError, match="not a baseline file"):
            run_regress(suite, tmp_path / "bad.json", tmp_path / "r")


def test_a_nan_in_the_baseline_is_refused(small: tuple[Path, Path], tmp_path: Path) -> None:
    """A NaN value never regresses (every comparison with it is false): exit 3 naming it."""
    suite, baseline = small
    data = json.loads(baseline.read_text())
    data["metrics"]["table1/paper"]["mfac"]["tracking_rmse"]["value"] = float("nan")
    (tmp_path / "nan.json").write_text(json.dumps(data))
    with pytest.raises(RegressError, match="mfac / tracking_rmse: value nan is not a number"):
        run_regress(suite, tmp_path / "nan.json", tmp_path / "r")
    data["metrics"]["table1/paper"]["mfac"]["tracking_rmse"] = {"value": 0.1, "better": "up",
                                                                "abs": 0.0, "rel": 0.0}  # fmt: skip
    (tmp_path / "dir.json").write_text(json.dumps(data))
    with pytest.raises(RegressError, match="better must be"):
        run_regress(suite, tmp_path / "dir.json", tmp_path / "r")


def test_sigterm_during_update_leaves_the_baseline(small: tuple[Path, Path], tmp_path: Path):
    """SIGTERM to `mfdiag regress --update-baseline` while it scores: exit 130, the old
    baseline byte for byte, no report, and no process of it left running."""
    import os
    import signal
    import subprocess
    import sys
    import time

    suite, baseline = small
    copy = tmp_path / "baseline.json"
    copy.write_bytes(baseline.read_bytes())
    out = tmp_path / "r"
    exe = [sys.executable, "-c", "from mfdiag.cli import main; main()"]
    proc = subprocess.Popen(
        [*exe, "regress", str(suite), "--baseline", str(copy), "--out", str(out),
         "--update-baseline"],
        env={**os.environ, "TERM": "dumb"}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while not (out / "replays").exists() and time.monotonic() < deadline:
        time.sleep(0.02)  # wait until it is replaying
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted; no report and no baseline written" in err and "Traceback" not in err
    assert copy.read_bytes() == baseline.read_bytes()
    assert not (out / "report.json").exists()
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout
    assert left.strip() == "", f"processes left: {left}"


def test_cli_exit_codes(small: tuple[Path, Path], tmp_path: Path) -> None:
    suite, baseline = small
    runner = CliRunner()
    ok = runner.invoke(app, ["regress", str(suite), "--baseline", str(baseline), "--out",
                             str(tmp_path / "r"), "--json"])  # fmt: skip
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["counts"]["regression"] == 0
    gone = runner.invoke(app, ["regress", str(suite), "--baseline", str(tmp_path / "none.json")])
    assert gone.exit_code == 3 and "--update-baseline" in gone.stderr


@pytest.mark.slow
def test_committed_baseline_passes(tmp_path: Path) -> None:
    code, findings, _ = run_regress(None, ROOT / "baselines" / "metrics.json", tmp_path,
                                    workers=os.cpu_count() or 1)  # fmt: skip
    assert code == 0, [f for f in findings if f.status != "ok"][:5]


def test_a_change_within_the_seeds_interval_is_not_a_regression() -> None:
    """A baseline mean over seeds carries its interval's half-width `ci`: a later run may
    move by that much (other seeds, or code that reorders the noise) without a finding."""
    from mfdiag.regress import compare

    entry = {"value": 0.010, "better": "lower", "abs": 0.002, "rel": 0.02, "ci": 0.004}
    baseline = {"s": {"lfd": {"false_alarm_rate": entry}}}
    within = compare(baseline, {"s": {"lfd": {"false_alarm_rate": 0.0135}}})
    beyond = compare(baseline, {"s": {"lfd": {"false_alarm_rate": 0.0145}}})
    assert within[0].status == "ok" and within[0].tolerance == 0.004
    assert beyond[0].status == "regression"
