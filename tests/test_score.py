"""The scorecard on a small seeded suite, pinned; `mfdiag score` and `replay --detector kf`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import small_suite
from typer.testing import CliRunner

from mfdiag.cli import app
from mfdiag.score import METHODS, format_markdown, load_suite, score

SMALL = small_suite(
    seed=5,
    n_steps=300,
    extra_faults="""[fault.stuck]
kind = "stuck"
onset = 151
end = 250
""",
)


@pytest.fixture(scope="module")
def card(tmp_path_factory: pytest.TempPathFactory) -> dict:
    d = tmp_path_factory.mktemp("suite")
    (d / "small.toml").write_text(SMALL)
    name, start, scenarios = load_suite(d / "small.toml")
    assert name == "small" and start == 101
    assert [s.name for s in scenarios] == ["bias/paper/sigma=0.01", "stuck/paper/sigma=0.01"]
    return score(scenarios, d / "out", start)


def test_standard_suite_expands() -> None:
    _, start, scenarios = load_suite()
    assert start == 101 and len({s.name for s in scenarios}) == 7 * 3 * 3
    # 42 noisy scenarios and the 3 noise-free noise bursts run over seeds 1-5
    assert len(scenarios) == 18 + 45 * 5 and {s.seed for s in scenarios} == {1, 2, 3, 4, 5}
    kinds = {s.fault for s in scenarios}
    assert kinds == {"paper", "bias", "drift", "intermittent", "noise_burst", "stuck",
                     "actuator_loss"}  # fmt: skip
    assert {s.scenario.topology.n_agents for s in scenarios} == {3, 10, 20}
    assert {s.noise_std for s in scenarios} == {0.0, 0.01, 0.05}


def test_small_suite_scorecard_pinned(card: dict) -> None:
    t = card["table"]
    assert list(t) == ["bias", "stuck", "overall"]
    assert list(t["overall"]) == list(METHODS)
    dsmo, kf = t["bias"]["mf-dsmo"], t["bias"]["kf"]
    # figures of this seeded suite (mfdiag 0.1.0); tolerances cover BLAS summation order
    assert dsmo["detection_delay_steps"] == pytest.approx(PINNED["dsmo_delay"], abs=1e-9)
    assert dsmo["false_alarm_rate"] == pytest.approx(PINNED["dsmo_far"], abs=2e-3)
    assert kf["false_alarm_rate"] == pytest.approx(PINNED["kf_far"], abs=2e-3)
    assert kf["missed_detection_rate"] == pytest.approx(PINNED["kf_mdr"], abs=2e-3)
    for est in ("mf-dfosme", "ref28", "kf"):
        assert t["bias"][est]["estimation_rmse"] == pytest.approx(PINNED[est], rel=1e-3)
    # overall is the mean over the two scenarios
    for m in ("mf-dfosme", "ref28"):
        a, b = t["bias"][m]["relative_rmse"], t["stuck"][m]["relative_rmse"]
        assert t["overall"][m]["relative_rmse"] == pytest.approx((a + b) / 2, abs=1e-4)
    assert "| bias | mf-dsmo |" in format_markdown(card)


# the Kalman filter's figures are those of its calibration on the suite's fault-free runs
# (seeds 1000-1003; with its window on the scored run's own steps 10-99 they were FAR 0.0,
# MDR 0.9866, RMSE 0.0491)
PINNED = {
    "dsmo_delay": 0.0,
    "dsmo_far": 0.1094,
    "kf_far": 0.0022,
    "kf_mdr": 0.9799,
    "mf-dfosme": 0.0387,
    "ref28": 0.0346,
    "kf": 0.0479,
}


def test_score_cli_writes_json_markdown_png(tmp_path: Path) -> None:
    (tmp_path / "bias.toml").write_text(small_suite(seed=5, n_steps=300))
    argv = ["score", str(tmp_path / "bias.toml"), "--out", str(tmp_path / "o"), "--json"]
    res = CliRunner().invoke(app, argv)
    assert res.exit_code == 0, res.output
    card = json.loads(res.stdout)
    assert card["suite"] == "small" and list(card["table"]) == ["bias", "overall"]
    for name in ("scorecard.json", "scorecard.md", "scorecard.png"):
        assert (tmp_path / "o" / name).stat().st_size > 0


def test_replay_with_the_kalman_baseline(tmp_path: Path) -> None:
    runner = CliRunner()
    assert runner.invoke(app, ["simulate", "--out", str(tmp_path / "s")]).exit_code == 0
    res = runner.invoke(app, ["replay", str(tmp_path / "s" / "log.mcap"), "--out",
                              str(tmp_path / "r"), "--detector", "kf", "--estimator", "kf",
                              "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    kf = json.loads(res.stdout)["methods"]["kf"]
    assert kf["first_alarm_step"] == [151, 151, 151] and "estimation_rmse" in kf


def test_interrupted_score_writes_no_scorecard(tmp_path: Path) -> None:
    """SIGTERM (handled as Ctrl-C) stops `mfdiag score`: exit 130, one line, and no
    scorecard built from cut-short replays."""
    import os
    import signal
    import subprocess
    import sys
    import time

    (tmp_path / "s.toml").write_text(small_suite(seed=5, n_steps=3000))
    exe = [sys.executable, "-c", "from mfdiag.cli import main; main()"]
    proc = subprocess.Popen(
        [*exe, "score", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"), "--json"],
        env={**os.environ, "TERM": "dumb"}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while not (tmp_path / "o" / "replays").exists() and time.monotonic() < deadline:
        time.sleep(0.05)  # wait until it is replaying
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted; no scorecard written" in err and "Traceback" not in err
    assert not (tmp_path / "o" / "scorecard.json").exists() and out == ""


def test_seeds_change_the_noise_and_nothing_else(tmp_path: Path) -> None:
    """`seeds = 3`: a noisy scenario runs with seeds 5, 6, 7 and differs only in its seed;
    the fault and the plant are those of seed 5, the measured noise is not."""
    from mfdiag.datasets.scenario import simulate
    from mfdiag.score import load_suite

    text = small_suite(seed=5, n_steps=250).replace("seed = 5", "seed = 5\nseeds = 3")
    (tmp_path / "s.toml").write_text(text)
    _, _, scenarios = load_suite(tmp_path / "s.toml")
    assert [s.seed for s in scenarios] == [5, 6, 7] and all(s.seeded for s in scenarios)
    tables = [s.scenario.to_dict() for s in scenarios]
    assert all({k: v for k, v in t.items() if k != "seed"} == {
        k: v for k, v in tables[0].items() if k != "seed"} for t in tables)  # fmt: skip
    runs = [simulate(s.scenario) for s in scenarios]
    assert all(np.array_equal(r.fault, runs[0].fault) for r in runs)
    assert not np.array_equal(runs[0].y - runs[0].o, runs[1].y - runs[1].o)


def test_a_calibration_seed_is_never_scored(tmp_path: Path) -> None:
    from mfdiag._config import ConfigError
    from mfdiag.score import load_suite

    text = small_suite(seed=998, n_steps=250).replace("seed = 998", "seed = 998\nseeds = 3")
    (tmp_path / "s.toml").write_text(text)  # scores 998, 999, 1000; calibrates on 1000-1003
    with pytest.raises(ConfigError, match="apart from the scored seeds"):
        load_suite(tmp_path / "s.toml")


def test_every_interval_covers_its_mean(tmp_path: Path) -> None:
    """scorecard.json: every table cell's METRIC_ci95 holds its mean; markdown shows it."""
    from mfdiag.score import format_markdown, load_suite, score

    text = small_suite(seed=5, n_steps=250).replace("seed = 5", "seed = 5\nseeds = 3")
    (tmp_path / "s.toml").write_text(text)
    _, score_from, scenarios = load_suite(tmp_path / "s.toml")
    card = score(scenarios, tmp_path / "o", score_from)
    assert {r["seed"] for r in card["scenarios"]} == {5, 6, 7}
    cells = [c for g in card["table"].values() for c in g.values()]
    checked = 0
    for cell in cells:
        for key, value in cell.items():
            if key.endswith("_ci95") and value is not None:
                mean = cell[key.removesuffix("_ci95")]
                assert value[0] <= mean + 1e-4 and mean - 1e-4 <= value[1], (key, value, mean)
                checked += 1
    assert checked > 10
    assert "[" in format_markdown(card)  # intervals beside the means


def test_scorecard_does_not_depend_on_workers(card: dict, tmp_path: Path) -> None:
    """The scenarios (and their calibrations) run on two processes: the same scorecard."""
    (tmp_path / "small.toml").write_text(SMALL)
    _, start, scenarios = load_suite(tmp_path / "small.toml")
    ticks: list[tuple[int, int, str]] = []
    pooled = score(scenarios, tmp_path / "out", start, workers=2,
                   progress=lambda i, n, label: ticks.append((i, n, label)))  # fmt: skip
    assert pooled == card
    assert sorted(t[0] for t in ticks) == [0, 1] and {t[2] for t in ticks} == {
        s.label for s in scenarios
    }
