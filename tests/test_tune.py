"""Tuning: CMA-ES improves a bad start within bounds, reproducibly; parameter files round-trip
and every command takes them; DDPG where the rl extra is installed."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mfdiag.cli import app
from mfdiag.datasets.scenario import Scenario
from mfdiag.knobs import KNOBS
from mfdiag.params import Params, load_params, write_params
from mfdiag.pipeline.dsmc import MFDSMCParams
from mfdiag.pipeline.monitor import MonitorParams
from mfdiag.pipeline.ref28 import Ref28Params
from mfdiag.tune import objective, tune

SHORT = dataclasses.replace(Scenario.paper(), n_steps=250)


@pytest.mark.parametrize(
    ("target", "bad"),
    [
        ("mf-dsmc", [0.2, 2.0, 0.04, 0.2, 4.0]),
        ("ref28", [1.8, 4.5]),
        ("mf-dsmo", [0.05, 1.9, 0.04]),
    ],
)
def test_cmaes_improves_a_bad_start_within_bounds(target: str, bad: list[float]) -> None:
    r = tune(target, SHORT, budget=40, seed=3, start=bad)
    assert r.evaluations == 40 and len(r.history) == 40
    assert r.best_objective < 0.9 * r.start_objective, (r.start_objective, r.best_objective)
    for knob, v in zip(KNOBS[target], r.best_values, strict=True):
        assert knob.low <= v <= knob.high, knob.name
    # reproducible: same seed, same result
    again = tune(target, SHORT, budget=40, seed=3, start=bad, workers=2)  # and over 2 processes
    assert again.best_values == r.best_values and again.history == r.history
    # the objective of the returned parameters is the reported one
    data = None
    if target != "mf-dsmc":
        from mfdiag.datasets.scenario import simulate

        data = simulate(SHORT, "mf-dsmc")
    assert objective(target, SHORT, r.params, data) == pytest.approx(r.best_objective)


def test_params_file_round_trips(tmp_path: Path) -> None:
    p = Params(
        mf_dsmc=MFDSMCParams(lam1=1.7, lam2=0.2),
        monitor=MonitorParams(ref28=Ref28Params(ell=0.4, phi=2.0)),
    )
    write_params(p, tmp_path / "p.toml", "a header")
    back = load_params(tmp_path / "p.toml")
    assert back == p
    assert (tmp_path / "p.toml").read_text().startswith("# a header")


def test_every_command_takes_params(tmp_path: Path) -> None:
    f = tmp_path / "p.toml"
    f.write_text("[mf_dsmc]\nlam1 = 1.5\n[monitor.ref28]\nell = 0.5\n")
    runner = CliRunner()
    assert (
        runner.invoke(app, ["simulate", "--out", str(tmp_path / "s"), "--params", str(f)]).exit_code
        == 0
    )
    from mfdiag.logs import open_log

    src = open_log(tmp_path / "s" / "log.mcap")
    assert src.metadata["scenario"]["mf_dsmc"]["lam1"] == 1.5
    assert len(list(src.steps)) == 400
    log = str(tmp_path / "s" / "log.mcap")
    rep = runner.invoke(app, ["replay", log, "--out", str(tmp_path / "r"), "--estimator", "ref28",
                              "--params", str(f), "--json"])  # fmt: skip
    plain = runner.invoke(app, ["replay", log, "--out", str(tmp_path / "r2"), "--estimator",
                                "ref28", "--json"])  # fmt: skip
    assert rep.exit_code == plain.exit_code == 0
    e1 = json.loads(rep.stdout)["methods"]["ref28"]["estimation_rmse"]
    e2 = json.loads(plain.stdout)["methods"]["ref28"]["estimation_rmse"]
    assert e1 != e2, "the file's ℓ was used"
    res = runner.invoke(
        app, ["reproduce", "--out", str(tmp_path / "t"), "--params", str(f), "--json"]
    )
    assert res.exit_code == 0
    assert json.loads(res.stdout)["tracking_rmse"]["mf_dsmc"] != pytest.approx(0.13673, abs=1e-5)
    bad = tmp_path / "bad.toml"
    bad.write_text("[mf_dsmc]\nlam1 = -1\n")
    res = runner.invoke(app, ["simulate", "--out", str(tmp_path / "x"), "--params", str(bad)])
    assert res.exit_code == 3 and "lam1" in res.stderr


def test_tune_cli_writes_params_and_plot(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["tune", "--target", "estimator", "--budget", "12",
                                   "--out", str(tmp_path), "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["target"] == "mf-dfosme" and s["best_objective"] <= s["start_objective"]
    assert load_params(tmp_path / "params.toml").monitor.mf_dfosme.lam7 == pytest.approx(
        s["best"]["monitor.mf_dfosme.lam7"]
    )
    assert (tmp_path / "convergence.png").stat().st_size > 0


def test_ddpg_runs_where_installed() -> None:
    pytest.importorskip("stable_baselines3")
    r = tune("mf-dsmc", SHORT, budget=3, seed=0, method="ddpg")
    assert r.method == "ddpg" and len(r.history) == 3
    for knob, v in zip(KNOBS["mf-dsmc"], r.best_values, strict=True):
        assert knob.low <= v <= knob.high
    with pytest.raises(ValueError, match="use cmaes"):
        tune("kf", SHORT, budget=2, method="ddpg")


def test_ddpg_swap_reaches_the_observer_at_once() -> None:
    """The DDPG environment swaps new λ4/λ5 onto its running monitor at every step
    (``mon.params = …``, rl.py). After the first step (which uses no λ) the residuals
    must be those of a monitor built with the new λ from the start: a constant derived
    from the old λ and kept would show here (the stale-c bug: 0.787 against 0.667)."""
    import numpy as np

    from mfdiag.datasets.scenario import simulate
    from mfdiag.knobs import monitor_roles, with_values
    from mfdiag.pipeline.monitor import Monitor

    data = simulate(SHORT)
    base = Params()
    new = with_values(base, KNOBS["mf-dsmo"][:2], [0.75, 0.45])
    swapped = Monitor(monitor_roles(base.monitor, "mf-dsmo"), SHORT.topology)
    fresh = Monitor(monitor_roles(new.monitor, "mf-dsmo"), SHORT.topology)
    a = [swapped.step(0, data.u[0], data.y[0]).residual]
    b = [fresh.step(0, data.u[0], data.y[0]).residual]
    for k in range(1, 120):
        swapped.params = monitor_roles(new.monitor, "mf-dsmo")  # what the environment does
        a.append(swapped.step(k, data.u[k], data.y[k]).residual)
        b.append(fresh.step(k, data.u[k], data.y[k]).residual)
    np.testing.assert_array_equal(np.array(a), np.array(b))
    kept = Monitor(monitor_roles(base.monitor, "mf-dsmo"), SHORT.topology)
    old = [kept.step(k, data.u[k], data.y[k]).residual for k in range(120)]
    assert not np.array_equal(np.array(old), np.array(b))  # the λ do change the residuals


def test_ddpg_environment_swaps_observer_params() -> None:
    """The environment itself (rl extra): a constant action is one λ point; its episode's
    residuals are a fresh monitor's with that point's λ."""
    pytest.importorskip("gymnasium")
    import numpy as np

    from mfdiag.datasets.scenario import simulate
    from mfdiag.knobs import monitor_roles, with_values
    from mfdiag.pipeline.monitor import Monitor
    from mfdiag.rl import _action_knobs, _make_env

    data = simulate(SHORT)
    env = _make_env("mf-dsmo", SHORT, Params(), data)
    env.reset(seed=0)
    action = np.array([-0.6, 0.1, -1.0], dtype=np.float32)  # λ4 0.4, λ5 1.1, λ6 0
    knobs = _action_knobs("mf-dsmo")
    x = (np.clip(action.astype(np.float64), -1, 1) + 1) / 2
    point = with_values(Params(), knobs, [k.value(v) for k, v in zip(knobs, x, strict=True)])
    fresh = Monitor(monitor_roles(point.monitor, "mf-dsmo"), SHORT.topology)
    for k in range(60):
        obs, *_ = env.step(action)
        r = fresh.step(k, data.u[k], data.y[k]).residual
        np.testing.assert_array_equal(obs[: len(r)], r.astype(np.float32))


def test_reproduce_tuned_never_tunes_on_the_scored_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """`reproduce --tuned`: every target is tuned on the noisy training runs of
    mfdiag.fair (CMA-ES on all of them), never on the noise-free Section 6 run it scores."""
    import mfdiag.tune
    from mfdiag.fair import TRAIN_NOISE, TRAIN_SEEDS
    from mfdiag.reproduce import reproduce_tuned

    seen: list[tuple[str, list[tuple[float, int]]]] = []
    real = mfdiag.tune.tune

    def spy(target: str, scenario: Scenario, **kw: object) -> object:
        train = kw.get("train")
        assert train is not None  # CMA-ES: the training set, not --scenario
        seen.append((target, [(sc.noise_std, sc.seed) for sc, _ in train]))  # type: ignore[attr-defined]
        return real(target, scenario, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(mfdiag.tune, "tune", spy)
    comparison, _, _ = reproduce_tuned("cmaes", budget=2)
    assert [t for t, _ in seen] == ["mf-dsmc", "mfac", "mf-dfosme", "ref28", "kf"]
    assert all(runs == [(TRAIN_NOISE, s) for s in TRAIN_SEEDS] for _, runs in seen)
    assert comparison["train"] == {"noise_std": TRAIN_NOISE, "seeds": list(TRAIN_SEEDS)}
    assert Scenario.paper().noise_std == 0.0 and TRAIN_NOISE > 0
