"""The fair comparison (issue 13): the baselines' equal-information variants, the reaching
law (57) of MF-DFOSME, tuning on training runs, and ``mfdiag reproduce --fair``."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from mfdiag.cli import app
from mfdiag.datasets.scenario import Scenario, simulate
from mfdiag.pipeline.dfosme import MFDFOSME, MFDFOSMEParams
from mfdiag.pipeline.fractional import gl_difference
from mfdiag.pipeline.mfac import MFACParams
from mfdiag.pipeline.mfacfair import MFACFair
from mfdiag.pipeline.ref28 import Ref28, Ref28Params
from mfdiag.pipeline.registry import get
from mfdiag.pipeline.topology import Topology


@pytest.mark.parametrize("q", [0.3, 0.5, 0.8])
def test_reaching_law_57_holds_with_reach(q: float) -> None:
    """(61-q) makes σ_F(k+1) = (1 - q) σ_F(k) on a perfect data model after a fault step;
    the default (61') does not (its ratio wanders, D10)."""
    ratios = {}
    for reach in (q, 0.0):
        p = MFDFOSMEParams(warmup=1, reach=reach, lam9=0.0, anchor=0.0)
        est = MFDFOSME(p, Topology.paper())
        qs = []
        for k in range(30):
            y = np.ones(3) + (0.1 if k >= 5 else 0.0)  # x constant: θ̂ Δu = 0 explains it
            qs.append(est.step(y, np.full(3, 1.5), np.zeros(3)).error[0])
        err = np.array(qs)
        d = gl_difference(err, p.alpha, p.memory)
        sigma = p.lam7 * err[1:] + p.lam8 * d[:-1]  # σ_F(k) for k >= 1 (M q = q here)
        ratios[reach] = sigma[5:12] / sigma[4:11]
    np.testing.assert_allclose(ratios[q], 1.0 - q, rtol=1e-9)
    assert np.ptp(ratios[0.0][2:]) > 0.3  # (61'): -0.49 … -1.04, no constant rate


def test_mfac_fair_is_66_with_preview_and_normalisation() -> None:
    topo = Topology.paper()
    p = MFACParams(xi=0.7)
    ctl = MFACFair(p, topo)
    y0, y1 = np.array([-1.0, 1.0, 2.0]), np.array([-0.5, 0.8, 1.5])
    ctl.step(y0, 0.8, 0.9)  # k = 0 applies u0
    res = ctl.step(y1, 0.9, 1.1)
    e = topo.distributed_error(y1, 0.9)
    theta = res.theta
    want = 0.7 * theta / (1 + theta**2) * (e + topo.pinning * 0.2) / topo.diagonal_pinned
    np.testing.assert_allclose(res.du, want, rtol=1e-12)
    assert get("controller", "mfac-fair").tables == ("mfac",)  # MFAC's own parameters


def test_ref28_local_uses_each_agents_own_error() -> None:
    """(69-local) moves agent i by its own Q_i; the printed (69') by (M Q)_i."""
    topo = Topology.paper()
    m = get("estimator", "ref28-local")
    params = (Ref28Params(warmup=1),)
    from mfdiag.pipeline.registry import Sample

    z = np.zeros(3)
    state = m.init(params, topo)
    out = []
    for y in (z, np.array([0.1, 0.0, 0.0])):
        state, f_hat = m.step(params, state, Sample(0, z, y, z, z, np.full(3, 1.5)))
        out.append(f_hat)
    gain = 0.25 * 1.5**2 / (1.0 + 1.5)
    np.testing.assert_allclose(out[1], [gain * 0.1, 0.0, 0.0], rtol=1e-12)
    printed = Ref28(Ref28Params(warmup=1), topo)
    printed.step(z, np.full(3, 1.5), z)
    f = printed.step(np.array([0.1, 0.0, 0.0]), np.full(3, 1.5), z).fault_estimate
    assert f[1] != 0.0 or f[2] != 0.0  # the distributed error reaches the neighbours


def test_tuning_on_training_runs_sums_their_objectives() -> None:
    from mfdiag.params import Params
    from mfdiag.tune import objective, total_objective, tune

    base = dataclasses.replace(Scenario.paper(), n_steps=200)
    train = [dataclasses.replace(base, noise_std=0.01, seed=s) for s in (2000, 2001)]
    runs = [(sc, simulate(sc)) for sc in train]
    total = total_objective("ref28", runs, Params())
    assert total == pytest.approx(sum(objective("ref28", sc, Params(), d) for sc, d in runs))
    r = tune("ref28", base, budget=6, seed=0, train=runs)
    assert r.start_objective == pytest.approx(total)
    assert r.best_objective <= r.start_objective
    with pytest.raises(ValueError, match="needs --method cmaes"):
        tune("ref28", base, budget=2, method="ddpg", train=runs)


@pytest.fixture(scope="module")
def fair() -> dict[str, Any]:
    from mfdiag.fair import reproduce_fair

    return reproduce_fair(budget=3, seeds=(0,))


def test_reproduce_fair_three_ways(fair: dict[str, Any]) -> None:
    assert {"paper_parameters", "equal_tuning", "equal_information", "ablations"} <= set(fair)
    p = fair["paper_parameters"]
    a = fair["ablations"]
    # the ablations' full rows are the paper-parameter rows, computed separately
    assert a["mf_dfosme_estimation_rmse"]["full"] == p["estimation_rmse"]["mf-dfosme"]
    assert a["mf_dsmc_tracking_rmse"]["full"] == p["tracking_rmse"]["mf-dsmc"]
    assert p["tracking_rmse"]["mf-dsmc"] == pytest.approx(0.136726, abs=1e-6)  # Table I
    assert set(fair["equal_information"]["tracking_rmse"]) == {"mfac-fair"}
    assert set(fair["equal_information"]["estimation_rmse"]) == {"ref28-local"}
    cell = fair["equal_tuning"]["estimation_rmse"]["kf"]
    assert cell["range"][0] <= cell["mean"] <= cell["range"][1]
    claims = fair["claims"]["mf_dfosme_beats_ref28"]
    assert claims["paper_parameters"] == "yes"  # 0.0234 < 0.0649
    assert fair["train"]["seeds"] == [2000, 2001]  # never the scored noise-free run


def test_reproduce_fair_cli_writes_its_json(
    fair: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mfdiag.fair

    monkeypatch.setattr(mfdiag.fair, "reproduce_fair", lambda **_: fair)
    res = CliRunner().invoke(app, ["reproduce", "--fair", "--out", str(tmp_path), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "table1-fair.json").read_text()) == fair
    text = CliRunner().invoke(app, ["reproduce", "--fair", "--out", str(tmp_path)]).output
    assert "equal information" in text and "ablations" in text


def test_a_claim_holds_only_when_the_ranges_do_not_overlap() -> None:
    from mfdiag.fair import _verdict

    def cell(lo: float, hi: float) -> dict[str, Any]:
        return {"mean": (lo + hi) / 2, "range": [lo, hi]}

    assert _verdict(cell(0.10, 0.11), cell(0.12, 0.13)) == "yes"
    assert _verdict(cell(0.12, 0.13), cell(0.10, 0.11)) == "no"
    assert _verdict(cell(0.10, 0.125), cell(0.12, 0.13)) == "overlap"
    assert _verdict(0.1, 0.2) == "yes"


def test_tune_train_test_suites_report_both_objectives(tmp_path: Path) -> None:
    """`mfdiag tune --train A --test B`: tuned on suite A's runs, scored on suite B's
    (another noise seed), tuning.json with train_objective and test_objective."""
    from conftest import small_suite

    from mfdiag.params import load_params
    from mfdiag.tune import total_objective

    (tmp_path / "train.toml").write_text(small_suite(seed=11, n_steps=250))
    (tmp_path / "test.toml").write_text(small_suite(seed=12, n_steps=250))
    res = CliRunner().invoke(app, [
        "tune", "--target", "ref28", "--budget", "6", "--workers", "1", "--out",
        str(tmp_path / "o"), "--train", str(tmp_path / "train.toml"), "--test",
        str(tmp_path / "test.toml"), "--json",
    ])  # fmt: skip
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert report["train_objective"] <= report["start_objective"]
    assert (
        json.loads((tmp_path / "o" / "tuning.json").read_text())["test_objective"]
        == (report["test_objective"])
    )
    from mfdiag.score import load_suite

    _, _, scenarios = load_suite(tmp_path / "test.toml")
    tuned = load_params(tmp_path / "o" / "params.toml")
    runs = [(tuned.apply(s.scenario), simulate(tuned.apply(s.scenario))) for s in scenarios]
    assert report["test_objective"] == pytest.approx(total_objective("ref28", runs, tuned))
    assert report["test_objective"] != report["train_objective"]  # other noise: other runs
