"""LFD, mfdiag's own detector and estimator: calibration, requested false-alarm rate,
alarms that follow a fault's level, and the `mfdiag calibrate` command."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from mfdiag.cli import app
from mfdiag.datasets.faults import Fault
from mfdiag.datasets.scenario import Scenario, simulate
from mfdiag.params import Params, load_params, write_params
from mfdiag.pipeline import lfd, narx
from mfdiag.pipeline.lfd import (
    LFD,
    TERMS,
    LFDParams,
    _constants,
    _jit,
    calibrate,
    lfd_init,
)
from mfdiag.pipeline.monitor import Monitor, MonitorParams, run_monitor
from mfdiag.pipeline.narx import phi, predict
from mfdiag.pipeline.tail import threshold_for, thresholds_for
from mfdiag.pipeline.topology import Topology
from mfdiag.replay.metrics import first_alarm_steps, rmse
from mfdiag.score import load_suite

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _ring(sigma: float, fault: Fault | None, seed: int) -> Scenario:
    """The standard suite's 10-agent ring with this fault, noise and seed."""
    ring = next(s for s in load_suite()[2] if s.base == "ring10").scenario
    return dataclasses.replace(ring, fault=fault, noise_std=sigma, seed=seed)


@pytest.fixture(scope="module")
def ring_calibration() -> LFDParams:
    runs = [simulate(_ring(0.01, None, seed)) for seed in (500, 501)]
    return calibrate([(r.u, r.y) for r in runs])


def test_threshold_known_values() -> None:
    """Empirical quantile where resolvable; the POT fit of an exponential tail matches
    its closed form -ln(rate) where it is not."""
    rng = np.random.default_rng(3)
    x = rng.exponential(1.0, 50_000)
    assert threshold_for(x, 0.01) == pytest.approx(-np.log(0.01), rel=0.03)
    assert threshold_for(x, 1e-6) == pytest.approx(-np.log(1e-6), rel=0.1)
    with pytest.raises(ValueError, match="at least 20"):
        threshold_for(x[:5], 0.01)


def test_thresholds_of_many_rows_are_each_rows_own() -> None:
    """thresholds_for, many systems' scores at once: each row's threshold is
    threshold_for's of the row alone, bit for bit, on both branches (an empirical quantile
    where the rate is resolved, the tail fit where it is not) and for a row without
    enough excesses."""
    rng = np.random.default_rng(8)
    rows = rng.exponential(1.0, (5, 1500))
    rows[4, :] = 1.0  # no excess over its 98 % quantile: the largest value
    rates = np.array([0.01, 1e-5, 0.02, 1e-4, 1e-5])  # 1500 × rate >= 10 for the first and third
    got = thresholds_for(rows, rates)
    assert got.tolist() == [threshold_for(r, q) for r, q in zip(rows, rates, strict=True)]
    assert got[4] == 1.0 and got[1] > got[0]


def test_calibration_round_trip(ring_calibration: LFDParams, tmp_path: Path) -> None:
    path = tmp_path / "calib.toml"
    params = Params(monitor=MonitorParams(lfd=ring_calibration))
    write_params(params, path, "test")
    back = load_params(path).monitor.lfd
    assert back == ring_calibration
    assert back.calibrated and len(back.structure) == 10


def test_requested_far_on_healthy_runs(ring_calibration: LFDParams) -> None:
    """Healthy runs of other seeds alarm at about the requested rate (0.001 per sample)."""
    alarms = samples = 0
    for seed in range(6):
        r = simulate(_ring(0.01, None, seed))
        trace = run_monitor(
            Monitor(MonitorParams(detector="lfd", estimator="lfd", lfd=ring_calibration),
                    Topology.ring(10)), r.u, r.y)  # fmt: skip
        alarms += int(trace.alarm[101:].sum())
        samples += trace.alarm[101:].size
    assert alarms / samples <= 0.003, (alarms, samples)


def test_alarm_held_through_bias_and_cleared(ring_calibration: LFDParams) -> None:
    fault = Fault(kind="bias", onset=151, end=251, agents=(4,), magnitude=0.1)
    r = simulate(_ring(0.01, fault, 7))
    det = LFD(ring_calibration, 10)
    out = [det.step(r.u[k], r.y[k]) for k in range(len(r.u))]
    alarm = np.array([o.alarm for o in out])
    est = np.array([o.fault_estimate for o in out])
    assert alarm[151:251, 4].mean() >= 0.98  # the whole bias, not its first step only
    assert not alarm[254:, 4].any()  # cleared within 3 steps of its end
    assert alarm[151:, [3, 5]].sum() <= 2  # the healthy neighbours stay quiet
    # the estimate follows the level (0.1) while the alarm is on, and is 0 after
    assert abs(float(np.median(est[160:251, 4])) - 0.1) < 0.01
    assert not est[254:, 4].any()


def test_ready_only_after_online_warmup() -> None:
    """Without a calibration LFD calibrates on its warm-up, reporting ready = False
    (and no alarm) until then, never 'healthy'."""
    sc = Scenario.paper()
    r = simulate(sc)
    det = LFD(LFDParams(), 3)
    ready = [det.step(r.u[k], r.y[k]).ready for k in range(160)]
    assert not any(ready[:150]) and all(ready[150:])


def test_a_silence_in_the_warmup_cuts_it_into_stretches() -> None:
    """Agent 1 silent at steps 100-103 of the online warm-up: those steps are left out, the
    90 samples before are kept as a run of their own, and the warm-up ends once the
    stretch after holds MIN_SAMPLES = 80 (170 samples in all, 140 asked): ready from step
    184 (starting over, as at 17be153, 243), calibrated as on the two stretches; agent 1's
    lags refilled long before."""
    sc = Scenario.paper()
    r = simulate(sc)
    det = LFD(LFDParams(), 3)
    silent = np.array([False, True, False])
    ready = []
    for k in range(200):
        if 100 <= k <= 103:
            det.state = lfd.lfd_silence(det.params, det.state, silent)
        ready.append(bool(np.all(det.step(r.u[k], r.y[k]).ready)))
    assert ready.index(True) == 184 and all(ready[184:])
    want = calibrate([(r.u[10:100], r.y[10:100]), (r.u[104:184], r.y[104:184])],
                     dataclasses.replace(LFDParams(), skip=0))  # fmt: skip
    assert det.calibration == want


def test_paper_setup_defaults() -> None:
    """The paper's setup with the defaults: alarms within 5 steps, none before, and half
    of MF-DFOSME's estimation RMSE (0.0234) at most."""
    sc = Scenario.paper()
    r = simulate(sc)
    mp = MonitorParams(detector="lfd", estimator="lfd")
    trace = run_monitor(Monitor(mp, sc.topology), r.u, r.y)
    first = first_alarm_steps(trace.alarm, 151)
    assert all(f is not None and f - 151 <= 5 for f in first)
    assert not trace.alarm[:151].any()
    assert rmse(trace.fault_estimate, r.fault) <= 0.0117


def test_terms_continue_along_their_tangent_outside_the_range() -> None:
    """Outside the calibration range the nonlinear terms of (L1) follow their tangent at
    the edge (value and slope continuous), and x is held one range width beyond it."""
    lo, hi, ylo, yhi = (np.array([v]) for v in (0.0, 1.0, 0.0, 2.0))
    lags = np.zeros((8, 1))
    lags[:2] = 1.25  # u(k-1), u(k-2) a quarter of the range above it
    x_lags = np.full((3, 1), 2.5)
    row = phi(x_lags, lags, lo, hi, ylo, yhi)[0]
    t = dict(zip(TERMS, row, strict=True))
    assert t["u1"] == 1.25  # linear terms are not clipped
    assert t["ū1²"] == pytest.approx(1.0 + 2 * 1.0 * 0.25)  # f(1) + f'(1)·0.25
    assert t["x̄1²"] == pytest.approx(4.0 + 2 * 2.0 * 0.5)
    assert t["ū1·x̄1"] == pytest.approx(2.0 + 2.0 * 0.25 + 1.0 * 0.5)
    # inside the range the terms are the plain products
    inside = dict(zip(TERMS, phi(x_lags * 0.6, lags * 0.4, lo, hi, ylo, yhi)[0], strict=True))
    assert inside["ū1·x̄1²"] == pytest.approx(0.5 * 1.5**2)
    # x beyond the range plus one width (2.0) is held there, at every lag
    far = dict(zip(TERMS, phi(x_lags * 3.6, lags, lo, hi, ylo, yhi)[0], strict=True))
    assert far["x1"] == far["x3"] == 4.0


def test_compiled_step_predicts_as_the_calibration_does() -> None:
    """The compiled step's ŷ of (L1) equals narx's phi and predict (the calibration's
    form) bit for bit, inside and outside the calibration ranges, for any agent count."""
    jit, rng = _jit(), np.random.default_rng(7)
    n = 500
    lo, hi = rng.uniform(-1, 0, n), rng.uniform(0, 1, n)
    ylo, yhi = rng.uniform(-2, 0, n), rng.uniform(0, 2, n)
    u_lags = rng.uniform(-3, 3, (8, n)) * rng.choice([1e-3, 1.0, 1e3], (8, n))
    x_lags = rng.uniform(-6, 6, (3, n))
    w = rng.standard_normal((n, len(TERMS))) * rng.choice([0.0, 1e-4, 1.0, 1e4], (n, len(TERMS)))
    expected = predict(phi(x_lags, u_lags, lo, hi, ylo, yhi), w)
    st = np.zeros((n, jit.STATE))
    st[:, jit.U_LAGS : jit.U_LAGS + 8], st[:, jit.X_LAGS : jit.X_LAGS + 3] = u_lags.T, x_lags.T
    model = np.zeros((n, jit.MODEL))
    model[:, : len(TERMS)] = w
    model[:, [jit.ULO, jit.UHI, jit.YLO, jit.YHI]] = np.column_stack([lo, hi, ylo, yhi])
    model[:, [jit.S, jit.S_SIM, jit.Q, jit.Q + 1, jit.Q + 2, jit.H]] = 1.0
    out, alarm = np.empty((3, n)), np.empty(n, dtype=bool)
    for agents in (slice(None), slice(0, 3), slice(499, 500)):
        part = st[agents].copy()  # the step pushes the lags along
        m = part.shape[0]
        o, a = out[:, :m].copy(), alarm[:m].copy()
        jit.step(part, np.ascontiguousarray(model[agents]), np.zeros(m), np.zeros(m),
                 np.ones(m, dtype=bool), _constants(LFDParams()), o, a)  # fmt: skip
        assert np.array_equal(o[1], -expected[agents])  # d = y - ŷ with y = 0


def test_fit_from_combined_moments_is_the_ridge_fit_of_all_the_data() -> None:
    """fit on moments combined from segments (Chan et al.'s update) equals the ridge fit
    on the concatenated, standardised data, even for a term with an offset of 1e6 (raw
    second moments would lose it); a subset of agents fits as alone."""
    rng = np.random.default_rng(5)
    m, k_n, t_n = 4, 300, len(TERMS)
    rows = rng.standard_normal((m, k_n, t_n))
    rows[:, :, 0] = 1.0
    rows[:, :, 3] += 1e6
    mask = np.zeros(t_n, bool)
    mask[[0, 1, 3, 5, 9]] = True
    w_true = rng.standard_normal((m, t_n)) * mask
    target = (rows * w_true[:, None, :]).sum(axis=-1) + 0.1 * rng.standard_normal((m, k_n))
    cuts = [0, 70, 71, 200, 300]
    parts = [narx.moments(rows[:, a:b], target[:, a:b]) for a, b in itertools.pairwise(cuts)]
    got = narx.fit(narx.combine(parts), mask)
    for i in range(m):
        x = rows[i][:, mask]
        mu, sd = x[:, 1:].mean(axis=0), x[:, 1:].std(axis=0)
        z = np.column_stack([np.ones(k_n), (x[:, 1:] - mu) / sd])
        pen = narx.RIDGE * k_n * np.eye(mask.sum())
        pen[0, 0] = 0.0
        w = np.linalg.solve(z.T @ z + pen, z.T @ target[i])
        b = w[1:] / sd
        np.testing.assert_allclose(got[i, mask][1:], b, rtol=1e-9)
        # the constant is t̄ - Σ x̄ b: the 1e6 offset cancels there, in either computation
        scale = float(np.abs(mu * b).sum())
        assert abs(got[i, 0] - (w[0] - (mu * b).sum())) <= 1e-12 * scale * k_n
        assert not got[i, ~mask].any()
    np.testing.assert_allclose(got[:, [1, 5, 9]], w_true[:, [1, 5, 9]], atol=0.05)
    alone = narx.fit(narx.combine(parts), mask, np.array([2]))
    assert np.array_equal(alone[0], got[2])


def test_compiled_simulation_feeds_back_its_own_prediction() -> None:
    """The calibration's simulation of (L1): from sample 8 on, x is the model's own ŷ
    (held one range width beyond the output range), the inputs are the data's; each
    step is phi and predict of those lags, bit for bit, lanes apart."""
    jit, rng = _jit(), np.random.default_rng(11)
    n, k_n = 40, 60
    u, y = rng.standard_normal((n, k_n)), rng.standard_normal((n, k_n))
    lo, hi, ylo, yhi = -np.ones(n), np.ones(n), -np.ones(n), np.ones(n)
    w = rng.standard_normal((n, len(TERMS))) * 0.4
    model = np.zeros((n, jit.MODEL))
    model[:, : len(TERMS)] = w
    model[:, [jit.ULO, jit.UHI, jit.YLO, jit.YHI]] = np.column_stack([lo, hi, ylo, yhi])
    got = jit.simulate(model, u, y)
    x = y.copy()  # x(k) = y(k) before sample 8, then ŷ(k)
    for k in range(8, k_n):
        u_lags = np.stack([u[:, k - j] for j in range(1, 9)])
        x_lags = np.stack([x[:, k - j] for j in range(1, 4)])
        x[:, k] = predict(phi(x_lags, u_lags, lo, hi, ylo, yhi), w)
    assert np.array_equal(got, y[:, 8:] - x[:, 8:])
    assert np.abs(x).max() > 3.0  # ŷ beyond ±(1 + one width of 2): the hold is exercised
    x_lags = np.stack([y[:, 7:-1], y[:, 6:-2], y[:, 5:-3]])
    u_lags = np.stack([u[:, 8 - j : k_n - j] for j in range(1, 9)])
    ranges = (lo[:, None], hi[:, None], ylo[:, None], yhi[:, None])
    one_step = predict(phi(x_lags, u_lags, *ranges), w[:, None, :])
    assert not np.allclose(got, y[:, 8:] - one_step)  # a simulation, not one-step ahead
    assert np.array_equal(jit.simulate(model[5:6], u[5:6], y[5:6]), got[5:6])


def test_compiled_step_runs_where_numba_cannot_cache() -> None:
    """With no writable cache directory numba would refuse ``cache=True`` at import; the
    step is then compiled in the process instead (here: no cache locator applies)."""
    code = (
        "import numpy as np; from mfdiag.pipeline.lfd import LFD, LFDParams\n"
        "d = LFD(LFDParams(warmup=100), 2); r = np.random.default_rng(0)\n"
        "out = [d.step(r.standard_normal(2), r.standard_normal(2)) for _ in range(200)][-1]\n"
        "print(out.ready, len(d.calibration.structure))"
    )
    env = {**os.environ, "NUMBA_CACHE_LOCATOR_CLASSES": "IPythonCacheLocator"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "2"]


def test_cleared_alarm_restarts_the_evidence_at_zero() -> None:
    """A cleared alarm restarts the EWMAs of (L3)-(L4) at 0, as at the start; restarting
    the energy at E[z²] = 1 raised an alarm at every restart on noise-free data."""
    jit = _jit()
    st = np.zeros((1, jit.STATE))  # an alarm on, its CUSUM g = 9 past h_exit = 4
    st[0, [jit.M, jit.E, jit.ON, jit.G, jit.MU, jit.VAR]] = 3.0, 9.0, 1.0, 9.0, 0.0, 1.0
    model = np.zeros((1, jit.MODEL))  # w = 0: ŷ = 0, so d = y = 0
    model[0, [jit.S, jit.S_SIM, jit.Q, jit.Q + 1, jit.Q + 2, jit.H]] = 1.0, 1.0, 1, 1, 1, 5.0
    out, alarm = np.empty((3, 1)), np.empty(1, dtype=bool)
    zero = np.zeros(1)
    jit.step(st, model, zero, zero, np.ones(1, dtype=bool), _constants(LFDParams()), out, alarm)
    assert not alarm[0] and st[0, jit.ON] == 0.0 and st[0, jit.M] == 0.0 and st[0, jit.E] == 0.0
    assert out[0, 0] > 1.0  # the EWMAs before the restart were still above h
    fresh = lfd_init(LFDParams(), 1).lanes
    assert fresh[0, jit.M] == 0.0 and fresh[0, jit.E] == 0.0


def test_noise_free_calibration_floors_every_level() -> None:
    """On noise-free data no channel alarms below ``resolution`` of the output's spread:
    each level h q_c s (the energy's h q_3 s²) is at least that floor."""
    runs = [simulate(_ring(0.0, None, seed)) for seed in (500, 501)]
    cal = calibrate([(r.u[10:], r.y[10:]) for r in runs], LFDParams(skip=0))
    floor = cal.resolution * np.vstack([r.y[10:] for r in runs]).std(axis=0)
    s, h = np.array(cal.scale), np.array(cal.threshold)
    q = np.array(cal.channel_scale)
    assert np.all(h * q[:, 0] * s >= floor * (1 - 1e-9))
    assert np.all(h * q[:, 1] * s >= floor * (1 - 1e-9))
    assert np.all(h * q[:, 2] * s * s >= floor**2 * (1 - 1e-9))


def _second_order_loop(seed: int, bias: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(u, y) of a closed loop that is not mfdiag's: six resonant second-order plants
    (poles 0.85∠±0.33 rad) on a ring, tracking a sine and square-wave reference under PI
    control with neighbour coupling, sensor noise 0.01; a sensor bias on agent 2 over
    steps 300-399."""
    rng = np.random.default_rng(seed)
    n, k_n = 6, 600
    x, y, u = np.zeros((k_n, n)), np.zeros((k_n, n)), np.zeros((k_n, n))
    integ = np.zeros(n)
    t = np.arange(k_n)
    ref = 2.0 + np.sin(2 * np.pi * t / 150) + 0.5 * np.sign(np.sin(2 * np.pi * t / 230))
    for k in range(2, k_n):
        x[k] = 1.6 * x[k - 1] - 0.72 * x[k - 2] + 0.08 * u[k - 1] + 0.04 * u[k - 2]
        y[k] = x[k] + 0.01 * rng.standard_normal(n)
        if 300 <= k < 400:
            y[k, 2] += bias
        e = ref[k] - y[k] + 0.3 * (np.roll(y[k], 1) + np.roll(y[k], -1) - 2 * y[k])
        integ += 0.05 * e
        u[k] = 2.0 * e + integ
    return u, y


def test_second_order_plant_gets_output_lags() -> None:
    """A resonant plant needs two output lags: the calibration picks a structure with
    them, a bias of 10 σ is followed for as long as it lasts, and healthy runs of other
    seeds stay within 10× of the requested rate. With one output lag at most the best model left
    5.5 σ of error and the bias went unseen (missed-detection rate 1.0)."""
    cal = calibrate([_second_order_loop(seed) for seed in (100, 101)])
    assert all(name in ("arx22", "arx33", "narx22") for name in cal.structure)
    alarms = samples = 0
    for seed in range(4):
        u, y = _second_order_loop(seed)
        det = LFD(cal, 6)
        a = np.array([det.step(u[k], y[k]).alarm for k in range(len(u))])[100:]
        alarms, samples = alarms + int(a.sum()), samples + a.size
    # measured 0.0054 against the requested 0.001: least squares fits of a resonant ARX
    # to noisy outputs are biased, and a false alarm's simulation drifts in the
    # reference's transients (docs/methods.md, "Where LFD loses")
    assert alarms / samples <= 0.01, (alarms, samples)
    u, y = _second_order_loop(7, bias=0.1)
    det = LFD(cal, 6)
    out = [det.step(u[k], y[k]) for k in range(len(u))]
    alarm = np.array([o.alarm for o in out])
    est = np.array([o.fault_estimate for o in out])
    assert alarm[300:400, 2].mean() >= 0.98
    assert not alarm[400:405, 2].any()  # cleared when the bias ends
    assert abs(float(np.median(est[310:400, 2])) - 0.1) < 0.01


def test_calibration_rejects_wrong_agent_count(ring_calibration: LFDParams) -> None:
    with pytest.raises(ValueError, match="for 10 agents"):
        LFD(ring_calibration, 3)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("structure", "narx99", "unknown structure 'narx99'"),
        ("coef", (float("nan"),) * len(TERMS), "coef needs"),
        ("coef", (0.0,) * 3, "coef needs"),
        ("scale", 0.0, "must be > 0"),
        ("threshold", float("nan"), "must be > 0"),
        ("u_low", 1e9, "low end is above"),
        ("channel_scale", (1.0, 0.0, 1.0), "three values > 0"),
        ("channel_scale", (1.0, 1.0), "three values > 0"),
    ],
)
def test_a_damaged_calibration_names_its_first_bad_agent(
    ring_calibration: LFDParams, field: str, value: object, message: str
) -> None:
    """All agents are checked at once; the error names the first bad one and its field,
    agent 7 here, though agent 9 is damaged too."""
    entries = list(getattr(ring_calibration, field))
    entries[7] = entries[9] = value
    with pytest.raises(ValueError, match=f"agent 7: .*{message}") as err:
        dataclasses.replace(ring_calibration, **{field: tuple(entries)})
    assert len(str(err.value).splitlines()) == 1
    dataclasses.replace(ring_calibration)  # the calibration itself passes


def _cli(*args: str) -> tuple[int, str, str]:
    res = CliRunner(env={"TERM": "dumb"}).invoke(app, list(args))
    return res.exit_code, res.stdout, res.stderr


def test_calibrate_command(tmp_path: Path) -> None:
    for seed in (101, 102):
        code, _, err = _cli(
            "simulate",
            "--out",
            str(tmp_path / f"h{seed}"),
            "--seed",
            str(seed),
            "--scenario",
            str(EXAMPLES / "paper-healthy.toml"),
        )
        assert code == 0, err
    out = tmp_path / "calib.toml"
    code, _, err = _cli("calibrate", str(tmp_path / "h101" / "log.mcap"),
                        str(tmp_path / "h102" / "log.parquet"), "--out", str(out))  # fmt: skip
    assert code == 0, err
    mon = load_params(out).monitor
    assert mon.lfd.calibrated and mon.lfd.far == 0.001
    # the Kalman filter is calibrated too, with LFD's rate as its α
    assert mon.kf.calibrated and len(mon.kf.q) == 3 and mon.kf.alpha == 0.001
    for flags in ((), ("--detector", "kf", "--estimator", "kf")):
        code, _, err = _cli("replay", str(tmp_path / "h101" / "log.mcap"), "--params", str(out),
                            "--out", str(tmp_path / "rep"), "--quiet", *flags)  # fmt: skip
        assert code == 0, err
        metrics = json.loads((tmp_path / "rep" / "metrics.json").read_text())
        assert metrics["calibration"] == {flags[1] if flags else "lfd": "file"}
        # a log of the calibration never leaves its range (its first transient, which the
        # calibration skips, is not counted)
        assert metrics["envelope"]["outside_samples"] == [0, 0, 0]
        assert "range of the calibration data" not in err
    # the paper's faults take u and y past it, with alarms there: replay says so
    code, _, err = _cli("simulate", "--out", str(tmp_path / "f"))
    assert code == 0, err
    code, text, err = _cli("replay", str(tmp_path / "f" / "log.mcap"), "--params", str(out),
                           "--json", "--out", str(tmp_path / "frep"))  # fmt: skip
    assert code == 0, err
    env = json.loads(text)["envelope"]
    assert min(env["outside_samples"]) > 0 and 0 < min(env["max_beyond"]) < 1
    near = sum(env["alarm_samples_outside"])
    assert near > 0 and f"note: {near} of the " in err and "range of the calibration data" in err
    # without a calibration file the default calibrates online, and replay says so
    code, text, err = _cli("replay", str(tmp_path / "h101" / "log.mcap"), "--json",
                           "--out", str(tmp_path / "online"))  # fmt: skip
    assert code == 0, err
    assert json.loads(text)["calibration"] == {"lfd": "online"}
    assert json.loads(text)["envelope"]["calibration"] == "online"
    assert "lfd calibrated online" in err and "mfdiag calibrate" in err


def test_calibrate_refuses_faulty_or_short_logs(tmp_path: Path) -> None:
    code, _, err = _cli("simulate", "--out", str(tmp_path / "f"))
    assert code == 0
    out = tmp_path / "calib.toml"
    code, _, err = _cli("calibrate", str(tmp_path / "f" / "log.mcap"), "--out", str(out))
    assert code == 3 and not out.exists()
    assert len(err.strip().splitlines()) == 1 and "step 151" in err and "fault" in err
    code, _, err = _cli("simulate", "--out", str(tmp_path / "s"), "--steps", "30",
                        "--scenario", str(EXAMPLES / "paper-healthy.toml"))  # fmt: skip
    assert code == 0
    code, _, err = _cli("calibrate", str(tmp_path / "s" / "log.mcap"), "--out", str(out))
    assert code == 3 and not out.exists()
    assert len(err.strip().splitlines()) == 1 and "at least" in err


def test_a_constant_channel_calibrates_and_flags_any_change() -> None:
    """An output that never moves in the calibration data (a dead sensor) is calibrated
    at the resolution floor, not refused with a message about thresholds: it stays quiet
    while constant and alarms on a later change of 0.01 for as long as it lasts."""
    u, y = np.zeros((300, 1)), np.ones((300, 1))
    cal = calibrate([(u, y)])
    det = LFD(cal, 1)
    y2 = y.copy()
    y2[200:] += 0.01
    alarms = np.array([det.step(u[k], y2[k]).alarm[0] for k in range(300)])
    assert not alarms[:200].any() and alarms[200:].all()


def test_a_gap_restarts_the_lags_and_they_refill_before_an_alarm() -> None:
    """A healthy run of the resonant loop with steps 250-329 lost (an outage): fed across
    the gap, LFD compares samples 80 steps apart and raises false alarms; restarted at the
    gap (Monitor.restart, as replay does after dropped steps), it is not ready for LMAX = 8
    steps while its lags refill, raises none, and follows a later 10 σ bias as before."""
    cal = calibrate([_second_order_loop(seed) for seed in (100, 101)])
    u, y = _second_order_loop(9, bias=0.1)  # the bias on agent 2 over steps 300-399
    keep = np.r_[0:250, 330:600]  # the bias is then over rows 250-319 of what is left
    u, y = u[keep], y[keep]
    params = MonitorParams(detector="lfd", estimator="lfd", lfd=cal)
    results = {}
    for restart in (False, True):
        mon = Monitor(params, Topology.ring(6))
        out = []
        for k in range(len(u)):
            if restart and k == 250:
                mon.restart()
            out.append(mon.step(k, u[k], y[k]))
        results[restart] = out
    across = np.array([r.alarm for r in results[False]])
    assert across[250:258, [0, 1, 3, 4, 5]].any()  # the healthy agents, right after the gap
    alarm = np.array([r.alarm for r in results[True]])
    ready = np.array([r.ready for r in results[True]])
    assert ready[249] and not ready[250:258].any() and ready[258:].all()
    assert not alarm[:, [0, 1, 3, 4, 5]].any()
    assert alarm[260:320, 2].mean() >= 0.98 and not alarm[:250].any()


def _dead_time_runs(seed: int, bias: float = 0.0, lag: int = 13) -> tuple[np.ndarray, np.ndarray]:
    """Two open-loop agents under white inputs: agent 0's input acts ``lag`` steps late
    (13: beyond the 8 lags of (L1)), agent 1's one step late; a ``bias`` on agent 0's
    sensor from step 400."""
    r = np.random.default_rng(seed)
    u = r.standard_normal((700, 2))
    x = np.zeros((700, 2))
    for k in range(lag, 700):
        x[k, 0] = 0.6 * x[k - 1, 0] + u[k - lag, 0]
        x[k, 1] = 0.6 * x[k - 1, 1] + u[k - 1, 1]
    y = x + 0.05 * r.standard_normal((700, 2))
    y[400:, 0] += bias
    return u, y


def test_an_input_delay_beyond_the_lags_is_found_and_streamed(tmp_path: Path) -> None:
    """docs/methods.md, "Input delay": the calibration of `mfdiag calibrate` finds a dead
    time beyond LMAX (the u lags of (L1) then cover lag 13) and keeps d = 0 where the input
    acts within them; the stream's delay line gives, bit for bit, the alarms of the
    compiled run on the delayed inputs, ready max d steps later; the delay survives a
    parameter file; a 10 σ bias on the delayed agent is followed."""
    runs = [_dead_time_runs(s) for s in (1, 2, 3)]
    d = lfd.input_delays(runs, 10)
    assert 5 <= d[0] <= 12 and d[1] == 0  # lags d+1 … d+8 hold lag 13
    cal = calibrate(runs, LFDParams(), search_delay=True)
    assert cal.delay == tuple(d.tolist())
    plain = calibrate(runs, LFDParams())
    assert plain.delay == () and cal.scale[0] < 0.5 * plain.scale[0]  # the input explains y
    u, y = _dead_time_runs(7, bias=0.5)
    det = LFD(cal, 2)
    got = np.array([det.step(u[k], y[k]).alarm for k in range(len(u))])
    ready = cal.skip + narx.LMAX + int(d.max())
    mo = lfd_init(dataclasses.replace(cal, delay=()), 2).model
    want = lfd._alarms(mo, lfd.delayed(u, d), y, _constants(cal), ready)
    assert np.array_equal(got, want)
    assert got[420:, 0].mean() > 0.95 and got[ready:400].mean() < 0.01
    state = lfd_init(cal, 2)  # after a gap the delay line is emptied too
    for k in range(100):
        state, _ = lfd.lfd_step(cal, state, u[k], y[k])
    state = lfd.lfd_restart(cal, state)
    assert state.history is not None and not state.history.any()
    assert state.ready_from == 100 + narx.LMAX + int(d.max())
    write_params(Params(monitor=MonitorParams(lfd=cal)), tmp_path / "p.toml", "test")
    assert load_params(tmp_path / "p.toml").monitor.lfd == cal
    with pytest.raises(ValueError, match="delay needs one whole number"):
        dataclasses.replace(cal, delay=(3,))
    with pytest.raises(ValueError, match="one system's runs only"):
        calibrate([(np.hstack([u, u]), np.hstack([y, y]))], LFDParams(), 2, search_delay=True)


def _csv(path: Path, u: np.ndarray, y: np.ndarray, ms: int = 10, names: str = "01") -> None:
    """Two agents' u and y as a tidy CSV log, a step every ``ms`` ms, agents ``names``."""
    rows = ["t_ns,agent,u,y"] + [
        f"{k * ms * 1_000_000},{names[i]},{float(u[k, i])!r},{float(y[k, i])!r}"
        for k in range(len(u))
        for i in range(2)
    ]
    path.write_text("\n".join(rows) + "\n")


def test_calibrate_command_says_the_input_delay(tmp_path: Path) -> None:
    """`mfdiag calibrate` on CSV logs of the dead-time plant writes the delay the library
    finds, says it on stderr and in --json; `replay --params` follows the delayed agent's
    bias, and refuses the file on a log of another system. A delay at the most looked for
    is said to be perhaps longer."""
    runs = [_dead_time_runs(s) for s in (1, 2, 3)]
    for s, (u, y) in enumerate(runs):
        _csv(tmp_path / f"h{s}.csv", u, y)
    out = tmp_path / "calib.toml"
    logs = [str(tmp_path / f"h{s}.csv") for s in range(3)]
    code, text, err = _cli("calibrate", *logs, "--out", str(out), "--json")
    assert code == 0, err
    want = calibrate(runs, LFDParams(), search_delay=True).delay
    assert load_params(out).monitor.lfd.delay == want and want[0] > 0
    assert json.loads(text)["input_delay"] == list(want)
    assert f"input delay d per agent, {list(want)}" in err
    _csv(tmp_path / "f.csv", *_dead_time_runs(7, bias=0.5))
    code, _, err = _cli("replay", str(tmp_path / "f.csv"), "--params", str(out), "--quiet",
                        "--out", str(tmp_path / "rep"))  # fmt: skip
    assert code == 0, err
    est = pq.read_table(tmp_path / "rep" / "estimates.parquet").to_pandas()
    assert est[(est.agent == 0) & (est.k >= 420)].alarm.mean() > 0.95
    # the same file on a log of another system: one line, exit 3, nothing written (the
    # error used to come as a traceback, after the output writer had started: a hang)
    code, _, err = _cli("simulate", "--out", str(tmp_path / "paper"), "--steps", "200")
    assert code == 0, err
    code, _, err = _cli("replay", str(tmp_path / "paper" / "log.mcap"), "--params", str(out),
                        "--out", str(tmp_path / "other"))  # fmt: skip
    assert code == 3 and len(err.strip().splitlines()) == 1, err
    assert "the LFD calibration is for 2 agents, the system has 3" in err
    assert not (tmp_path / "other").exists()
    # what the calibration data were: their step period and their agents, in order
    cal = load_params(out).monitor.lfd
    assert cal.period_ns == 10_000_000 and cal.agents == ("0", "1")
    (tmp_path / "swap.toml").write_text('agents = ["1", "0"]\n')  # agent 0 is "1"
    for name, kw, what, more in (
        ("slow", {"ms": 20}, "first 17 steps are 20 ms apart, the calibration's logs 10 ms", ()),
        ("swapped", {}, "['1', '0'], the calibration's ['0', '1'] (the same, in",
         ("--mapping", str(tmp_path / "swap.toml"))),
        ("other", {"names": "ab"}, "its agents are ['a', 'b'], the calibration's ['0', '1']:", ()),
    ):  # fmt: skip
        _csv(tmp_path / f"{name}.csv", *_dead_time_runs(8), **kw)
        code, _, err = _cli("replay", str(tmp_path / f"{name}.csv"), "--params", str(out),
                            "--quiet", "--out", str(tmp_path / name), *more)  # fmt: skip
        assert code == 3 and len(err.strip().splitlines()) == 1 and what in err, (name, err)
        assert not (tmp_path / name).exists()  # refused before any output
    code, _, err = _cli("calibrate", logs[0], str(tmp_path / "slow.csv"), "--out",
                        str(tmp_path / "mixed.toml"))  # fmt: skip
    assert code == 3 and "steps every 20 ms" in err and "every 10 ms" in err, err
    for s in range(3):  # a dead time of 30 steps: d = 24 covers it, at the search's edge
        _csv(tmp_path / f"far{s}.csv", *_dead_time_runs(s + 1, lag=30))
    far = [str(tmp_path / f"far{s}.csv") for s in range(3)]
    code, _, err = _cli("calibrate", *far, "--out", str(tmp_path / "far.toml"))
    assert code == 0 and load_params(tmp_path / "far.toml").monitor.lfd.delay == (24, 0), err
    assert "agent(s) [0] at the most looked for, 24: their dead time may be longer" in err


def test_runs_side_by_side_hold_the_calibration_period() -> None:
    """The batch path (datasets diagnose, replay_runs) diagnoses the runs of the
    calibration's period side by side and stops a run of another one before its first
    ready step, as `replay` refuses it."""
    from mfdiag.batch_diagnose import _Collect
    from mfdiag.logs import Source
    from mfdiag.replay.engine import ReplayOptions, Run, replay_runs

    runs = [_dead_time_runs(s) for s in (1, 2, 3)]
    cal = dataclasses.replace(calibrate(runs, LFDParams()), period_ns=10_000_000)
    u, y = _dead_time_runs(9)
    k = np.arange(len(u), dtype=np.int64)
    batch = [Run(k * ms * 1_000_000, u, y, np.full(len(u), np.nan), y) for ms in (10, 10, 20)]
    sources = [Source(Path(f"run{i}"), "parquet", 2, Topology.line(2), {}, iter(()),
                      lambda: (0, 0)) for i in range(3)]  # fmt: skip
    sinks = [_Collect() for _ in sources]
    opts = ReplayOptions(monitor=MonitorParams(lfd=cal), background_writer=False)
    res = replay_runs(sources, batch, sinks, opts)
    assert res[0].error is None and res[1].error is None and res[0].steps == len(u)
    assert {**res[0].metrics, "log": ""} == {**res[1].metrics, "log": ""}
    assert res[2].error is not None and "20 ms apart" in str(res[2].error)
    assert res[2].steps == 16 and not sum(b["ready"].any() for b in sinks[2].blocks)


def _stepwise(mon: Monitor, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
    mon.reset()
    res = [mon.step(k, u[k], y[k]) for k in range(len(u))]
    fields = ("residual", "threshold", "alarm", "fault_estimate", "ready")
    return tuple(np.array([getattr(r, f) for r in res]) for f in fields)


def test_a_whole_run_at_once_is_the_run_step_by_step(ring_calibration: LFDParams) -> None:
    """``run_monitor`` feeds LFD a whole run in one compiled call (``Monitor.run``,
    ``lfd_run``): the trace and the state at its end are those of stepping it sample by
    sample, bit for bit, calibrated online (one system, or five side by side), from a
    file, or from a file with an input delay; a run that ends within the online warm-up
    is stepped (``run`` says None)."""
    fault = Fault(kind="bias", onset=250, agents=(4,), magnitude=0.5)
    ring = [simulate(_ring(0.01, fault, s)) for s in (7, 8)]
    delayed_cal = calibrate([_dead_time_runs(s) for s in (1, 2, 3)], search_delay=True)
    assert delayed_cal.delay and any(delayed_cal.delay)
    wide = np.hstack([r.u for r in ring] * 3)[:, :50], np.hstack([r.y for r in ring] * 3)[:, :50]
    cases = [
        (LFDParams(), ring[0].u, ring[0].y, 1, True),
        (LFDParams(), wide[0], wide[1], 5, True),
        (ring_calibration, ring[1].u, ring[1].y, 1, True),
        (delayed_cal, *_dead_time_runs(7, bias=0.5), 1, True),
        (LFDParams(), ring[0].u[:120], ring[0].y[:120], 1, False),  # warm-up unfinished
    ]
    topo = {10: _ring(0.0, None, 0).topology, 2: Topology.line(2)}
    for p, u, y, runs, at_once in cases:
        n = u.shape[1] // runs
        mp = MonitorParams(detector="lfd", estimator="lfd", lfd=p)
        one, other = Monitor(mp, topo[n], runs=runs), Monitor(mp, topo[n], runs=runs)
        want = _stepwise(one, u, y)
        other.reset()
        assert (other.run(u, y) is not None) == at_once
        got = run_monitor(other, u, y)
        for w, g in zip(want, dataclasses.astuple(got), strict=True):
            assert w.shape == g.shape and w.dtype == g.dtype
            np.testing.assert_array_equal(w, g)
        assert not at_once or (want[2].any() and want[4].any())  # alarms, ready: not zeros
        a, b = one.state("detector"), other.state("detector")
        np.testing.assert_array_equal(a.lanes, b.lanes)
        assert (a.k, a.ready_from, a.calibration) == (b.k, b.ready_from, b.calibration)
        assert (a.history is None) == (b.history is None)
        if a.history is not None:
            np.testing.assert_array_equal(a.history, b.history)
        nxt = [m.step(len(u), u[-1] + 1.0, y[-1]) for m in (one, other)]  # they step on alike
        for f in ("residual", "alarm", "fault_estimate", "ready"):
            np.testing.assert_array_equal(getattr(nxt[0], f), getattr(nxt[1], f))


def test_commands_load_numba_without_scipy_linalg(tmp_path: Path) -> None:
    """numba imports scipy.linalg as it loads, only to see whether BLAS is there for np.dot
    in compiled code (about 0.12 s); mfdiag's commands (``mfdiag.cli.main``) let that import
    fail, so a replay's process has none, and scipy.linalg (the Kalman filter's) imports
    afterwards as usual; as a library, numba keeps its check and its np.dot."""
    log = tmp_path / "log"
    assert _cli("simulate", "--steps", "200", "--out", str(log), "--quiet")[0] == 0
    command = f"""
import atexit, sys
sys.argv = ["mfdiag", "replay", {str(log / "log.mcap")!r}, "--out", {str(tmp_path / "r")!r}]
def after():
    from mfdiag.pipeline import lfd
    had = "scipy.linalg" in sys.modules
    import scipy.linalg
    print(lfd._jit.cache_info().currsize, had, scipy.linalg.solve([[2.0]], [4.0])[0])
atexit.register(after)
from mfdiag.cli import main
main()
"""
    out = subprocess.run([sys.executable, "-c", command], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-3:] == ["1", "False", "2.0"]
    library = """
import numpy as np
from numba import njit
from mfdiag.pipeline import lfd
lfd.preload()
print(njit(lambda a: np.dot(a, a))(np.ones(3)))
"""
    out = subprocess.run([sys.executable, "-c", library], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.split() == ["3.0"], out.stderr
