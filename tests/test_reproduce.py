"""Section 6 pinned: Table I and the detection figures (docs/paper.md, "Results")."""

import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mfdiag.cli import app
from mfdiag.datasets.faults import Fault
from mfdiag.datasets.scenario import Scenario, simulate
from mfdiag.pipeline.dsmc import MFDSMC, MFDSMCParams
from mfdiag.pipeline.topology import Topology
from mfdiag.replay.metrics import rmse
from mfdiag.reproduce import reproduce


@pytest.fixture(scope="module")
def table():
    return reproduce().table


def test_table1_pinned(table):
    assert table["tracking_rmse"]["mf_dsmc"] == pytest.approx(0.1367, abs=5e-4)
    assert table["tracking_rmse"]["mfac"] == pytest.approx(0.1700, abs=5e-4)
    assert table["estimation_rmse"]["mf_dfosme"] == pytest.approx(0.0234, abs=5e-4)
    assert table["estimation_rmse"]["ref28"] == pytest.approx(0.0649, abs=5e-4)
    assert table["estimation_rmse"]["zero_estimate"] == pytest.approx(0.0787, abs=5e-4)


def test_orderings_the_paper_claims(table):
    assert table["tracking_rmse"]["mf_dsmc"] < table["tracking_rmse"]["mfac"]
    assert table["estimation_rmse"]["mf_dfosme"] < table["estimation_rmse"]["ref28"]


def test_detection_pinned(table):
    det = table["detection"]
    assert det["alarms_in_healthy_window"] == [0, 0, 0]
    assert det["first_alarm_step"] == [162, 151, 151]
    # the paper's "every agent within 5 steps" is missed by agent 1: reported, not bent
    assert det["all_detected_within_deadline"] is False


def test_paper_reaching_law_does_not_track_D3():
    # q -> 0 is the printed σ(k+1) = σ(k) (21): the outputs never converge
    sc = dataclasses.replace(Scenario.paper(), mf_dsmc=MFDSMCParams(reach=1e-9))
    run = simulate(sc, "mf-dsmc")
    assert rmse(run.o, run.reference[:, None]) > 0.4


def test_switching_term_drives_sigma_to_band_D4():
    # one pinned agent on a linear plant y(k+1) = y(k) + θ Δu(k) with θ̂ = θ:
    # σ(k+1) = -λ1 λ3 sign σ(k), so |σ| settles at λ1 λ3 and alternates in sign
    topo = Topology(np.zeros((1, 1)), [1.0])
    p = MFDSMCParams(lam3=0.01)
    ctl = MFDSMC(p, topo)
    y, u_prev = np.array([0.3]), np.array([0.0])
    sigmas = []
    e_hist = []
    for _ in range(30):
        res = ctl.step(y, 1.0, 1.0)
        e_hist.append(res.error[0])
        # θ = θ0 = 1.5 and the PPD only resets when its estimate is exact
        y = y + 1.5 * (res.u - u_prev)
        u_prev = res.u
    e = np.array(e_hist)
    sigmas = p.lam1 * e[2:] + p.lam2 * (e[1:-1] - e[:-2])
    assert np.abs(sigmas[-5:]) == pytest.approx(p.lam1 * p.lam3, rel=1e-6)
    assert np.all(np.sign(sigmas[-5:-1]) == -np.sign(sigmas[-4:]))


def test_plant_entry_variant_runs_and_keeps_orderings():
    sc = dataclasses.replace(Scenario.paper(), fault=Fault(entry="plant"))
    t = reproduce(sc).table
    assert t["tracking_rmse"]["mf_dsmc"] < t["tracking_rmse"]["mfac"]
    assert t["estimation_rmse"]["mf_dfosme"] < t["estimation_rmse"]["ref28"]


def test_cli_reproduce_json_and_files(tmp_path):
    result = CliRunner().invoke(app, ["reproduce", "--out", str(tmp_path), "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert set(out["tracking_rmse"]) >= {"mf_dsmc", "mfac"}
    assert set(out["estimation_rmse"]) >= {"mf_dfosme", "ref28"}
    assert len(out["detection"]["first_alarm_step"]) == 3
    assert json.loads((tmp_path / "table1.json").read_text()) == out
    for name in (
        "fig2_outputs",
        "fig3_tracking_errors",
        "fig4_control",
        "fig5_residuals",
        "fig6_fault_estimates",
    ):
        assert (tmp_path / f"{name}.png").stat().st_size > 10_000


def test_figures_as_svg_with_legends_and_units(tmp_path):
    """--format svg: every figure, each with a legend and axis labels (issue 15); a bad
    format is a usage error."""
    res = CliRunner().invoke(app, ["reproduce", "--out", str(tmp_path), "--format", "svg"])
    assert res.exit_code == 0, res.output
    fig6 = (tmp_path / "fig6_fault_estimates.svg").read_text()
    assert "true fault F" in fig6 and "step k" in fig6 and "sensor fault (output units)" in fig6
    assert len(list(tmp_path.glob("fig*.svg"))) == 5 and not list(tmp_path.glob("fig*.png"))
    bad = CliRunner().invoke(app, ["reproduce", "--out", str(tmp_path), "--format", "gif"])
    assert bad.exit_code == 2


def test_cli_reproduce_unwritable_out(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = CliRunner().invoke(app, ["reproduce", "--out", str(blocker / "sub")])
    assert result.exit_code == 3
    assert "cannot write" in result.output
    assert "Traceback" not in result.output
