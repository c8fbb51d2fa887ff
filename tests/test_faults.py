"""The fault library's ground truth against its definitions, noise statistics, the Kalman
baseline's filter mechanics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mfdiag.datasets.faults import FAULT_KINDS, Fault
from mfdiag.datasets.plant import paper_fault, plant_step
from mfdiag.datasets.scenario import Scenario, simulate
from mfdiag.pipeline.kalman import KalmanBank, KFParams, make_filter

ONSET, END = 151, 300


def run(fault: Fault | None, noise: float = 0.0, seed: int = 0):
    sc = dataclasses.replace(Scenario.paper(), fault=fault, noise_std=noise, seed=seed)
    return sc, simulate(sc)


def window(kind_mask: np.ndarray) -> np.ndarray:
    return np.flatnonzero(kind_mask)


@pytest.mark.parametrize("kind", ["paper", "bias", "drift", "intermittent"])
def test_additive_sensor_faults_follow_their_definition(kind: str) -> None:
    f = Fault(kind=kind, onset=ONSET, end=END, agents=(1,), magnitude=0.2, period=10, duty=0.3)
    _, r = run(f)
    k = np.arange(400)
    active = (k >= ONSET) & (k < END)
    if kind == "intermittent":
        active &= (k - ONSET) % 10 < 3
    want = {
        "paper": np.where(active, paper_fault(400, ONSET), 0.0),
        "bias": np.where(active, 0.2, 0.0),
        "drift": np.where(active, 0.2 * (k - ONSET + 1), 0.0),
        "intermittent": np.where(active, 0.2, 0.0),
    }[kind]
    assert np.array_equal(r.fault[:, 1], want)
    assert np.array_equal(r.faulty[:, 1], active)
    assert not r.fault[:, [0, 2]].any() and not r.faulty[:, [0, 2]].any()
    # a sensor fault: y = O + f exactly (no noise here)
    assert np.array_equal(r.y, r.o + r.fault)


def test_noise_burst_statistics() -> None:
    f = Fault(kind="noise_burst", onset=ONSET, end=END, agents=(0, 2), magnitude=0.05)
    _, r = run(f, seed=3)
    burst = r.fault[ONSET:END][:, [0, 2]]
    assert abs(burst.std() - 0.05) < 0.005 and abs(burst.mean()) < 0.006
    assert not r.fault[:ONSET].any() and not r.fault[END:].any() and not r.fault[:, 1].any()
    _, r2 = run(f, seed=3)
    assert np.array_equal(r.fault, r2.fault), "same seed, same burst"
    assert not np.array_equal(r.fault, run(f, seed=4)[1].fault)


def test_stuck_sensor_holds_its_last_value() -> None:
    _, r = run(Fault(kind="stuck", onset=ONSET, end=END, agents=(2,)))
    held = r.y[ONSET - 1, 2]
    assert (r.y[ONSET:END, 2] == held).all()
    assert r.y[END, 2] == r.o[END, 2], "released after the end"
    assert np.array_equal(r.fault[:, 2], r.y[:, 2] - r.o[:, 2])
    assert r.fault[ONSET - 1, 2] == 0 and r.faulty[ONSET:END, 2].all()


def test_actuator_loss_scales_the_applied_input() -> None:
    sc, r = run(Fault(kind="actuator_loss", entry="actuator", onset=ONSET, magnitude=0.4))
    # truth: applied - commanded = -0.4 u while active
    assert np.allclose(r.fault[ONSET:], -0.4 * r.u[ONSET:], rtol=0, atol=1e-15)
    assert not r.fault[:ONSET].any()
    # the plant really received 0.6 u
    for k in (ONSET, ONSET + 50, 398):
        nxt = plant_step(sc.plant, r.o[k], 0.6 * r.u[k])
        assert np.allclose(r.o[k + 1], nxt, rtol=0, atol=1e-12)
    assert np.array_equal(r.y, r.o), "the sensor is healthy"


def test_plant_entry_adds_inside_62() -> None:
    sc, r = run(Fault(kind="bias", entry="plant", onset=ONSET, magnitude=0.05))
    k = 200
    assert np.allclose(r.o[k + 1], plant_step(sc.plant, r.o[k], r.u[k], 0.05), atol=1e-15)
    assert np.array_equal(r.y, r.o) and (r.fault[ONSET:] == 0.05).all()


def test_fault_validation() -> None:
    with pytest.raises(ValueError, match="enters at the sensor"):
        Fault(kind="stuck", entry="actuator")
    with pytest.raises(ValueError, match=r"in \(0, 1\]"):
        Fault(kind="actuator_loss", entry="actuator", magnitude=1.5)
    with pytest.raises(ValueError, match="after its onset"):
        Fault(onset=100, end=90)
    with pytest.raises(ValueError, match="agents must be in"):
        dataclasses.replace(Scenario.paper(), fault=Fault(agents=(5,)))
    assert set(FAULT_KINDS) == {
        "paper", "bias", "drift", "intermittent", "noise_burst", "stuck", "actuator_loss",
    }  # fmt: skip


def test_sensor_noise_statistics_for_a_seed() -> None:
    _, r = run(None, noise=0.01, seed=11)
    n = r.y - r.o
    assert abs(n.std() - 0.01) < 0.0005 and abs(n.mean()) < 0.0006
    assert not r.fault.any() and not r.faulty.any()
    assert np.array_equal(n, run(None, noise=0.01, seed=11)[1].y - run(None, 0.01, 11)[1].o)


# ----- Kalman baseline ------------------------------------------------------------------
def test_scalar_random_walk_steady_state_gain() -> None:
    kf = make_filter(np.eye(1), np.eye(1), np.eye(1), 1.0, np.zeros(1), np.eye(1))
    for _ in range(60):
        kf.predict()
        kf.update(0.0)
    assert kf.K[0, 0] == pytest.approx((np.sqrt(5) - 1) / 2, abs=1e-10)  # 0.6180339887


def test_kalman_blocks_are_one_filter_per_agent() -> None:
    """40 agents (blocks of 32 and 8) give the scores and fault states of 40 independent
    two-state filters, each built and stepped on its own as the module docstring writes
    the model."""
    from mfdiag.pipeline.kalman import BLOCK

    rng = np.random.default_rng(5)
    n, steps, p = BLOCK + 8, 300, KFParams()
    du = rng.normal(0, 0.05, (steps, n))
    theta = 1.0 + 0.5 * rng.random((steps, n))
    y = np.cumsum(theta * du, axis=0) + rng.normal(0, 0.01, (steps, n))
    y[200:, 3] += 0.3  # a bias on one agent moves only its own filter
    bank = KalmanBank(p, n)
    out = [bank.step(y[k], theta[k], du[k]) for k in range(steps)]
    start = p.skip + p.window
    q, r = bank.state.q, bank.state.r
    for i in range(n):
        kf = make_filter(np.array([[1.0, 0.0], [0.0, p.persistence]]), np.array([[1.0, 1.0]]),
                         np.diag([q[i], p.fault_q * q[i]]), r[i], np.array([y[start, i], 0.0]),
                         np.diag([r[i], r[i]]))  # fmt: skip
        for k in range(start + 1, steps):
            kf.predict(u=du[k, i], B=np.array([[theta[k, i]], [0.0]]))
            kf.update(y[k, i])
            assert out[k].score[i] == pytest.approx(kf.y[0, 0] / np.sqrt(kf.S[0, 0]), rel=1e-9)
            assert out[k].fault_estimate[i] == pytest.approx(kf.x[1, 0], rel=1e-9, abs=1e-15)
    assert len(bank.state.filters) == 2


def test_kalman_fault_free_nis_near_one() -> None:
    """On a system that is the filter's model with f = 0, calibrated Q, R give NIS ≈ 1."""
    rng = np.random.default_rng(0)
    steps, q, r, theta = 20_000, 1e-4, 4e-4, 1.3
    du = rng.normal(0, 0.05, steps)
    x = np.cumsum(theta * np.r_[0, du[:-1]] + rng.normal(0, np.sqrt(q), steps))
    y = x + rng.normal(0, np.sqrt(r), steps)
    bank = KalmanBank(KFParams(), 1)
    nis = []
    for k in range(steps):
        res = bank.step(y[k : k + 1], np.array([theta]), np.array([du[k - 1] if k else 0.0]))
        if res.ready:
            nis.append(res.score[0] ** 2)
    assert len(nis) == steps - 101
    assert 0.85 < np.mean(nis) < 1.15
    assert 0.5 * r < bank.state.r[0] < 2 * r and 0.5 * q < bank.state.q[0] < 2 * q
    assert np.mean(np.array(nis) > bank.state.gate**2) < 0.005  # α = 0.001


def test_kalman_fault_state_tracks_a_bias() -> None:
    """The same system with a sensor bias from step 2000: f̂ moves towards it."""
    rng = np.random.default_rng(1)
    steps, q, r = 4000, 1e-4, 1e-4
    du = rng.normal(0, 0.05, steps)
    x = np.cumsum(np.r_[0, du[:-1]] + rng.normal(0, np.sqrt(q), steps))
    y = x + rng.normal(0, np.sqrt(r), steps) + np.where(np.arange(steps) >= 2000, 0.2, 0.0)
    bank = KalmanBank(KFParams(fault_q=1.0), 1)
    est = [
        bank.step(y[k : k + 1], np.ones(1), np.array([du[k - 1] if k else 0.0]))
        for k in range(steps)
    ]
    f = np.array([e.fault_estimate[0] for e in est])
    assert abs(f[1990]) < 0.05 and f[2005] > 0.05
    assert est[2000].score[0] > bank.state.gate, "the step is detected at once"


def test_kalman_calibration_on_separate_runs() -> None:
    """calibrate_kf's q and r are the window estimate's formulas: on the same samples they
    agree to rounding; its gate holds the requested α on healthy runs of other seeds,
    where the χ² gate of a Gaussian innovation does not."""
    from mfdiag.pipeline.kalman import calibrate_kf
    from mfdiag.pipeline.monitor import Monitor, MonitorParams, run_monitor

    sc, r = run(None, noise=0.01, seed=3)
    mp = MonitorParams(detector="kf", estimator="kf")
    mon = Monitor(mp, sc.topology)
    run_monitor(mon, r.u, r.y)
    bank = mon.state("detector")
    n = mp.kf.skip + mp.kf.window  # the window covers steps skip … skip + window - 1
    cal = calibrate_kf([(r.u[:n], r.y[:n])], mp.kf, mp.ppd)
    np.testing.assert_allclose(cal.q, bank.q, rtol=1e-9)
    np.testing.assert_allclose(cal.r, bank.r, rtol=1e-9)
    runs = [run(None, noise=0.01, seed=s)[1] for s in (1000, 1001, 1002, 1003)]
    cal = calibrate_kf([(x.u, x.y) for x in runs], mp.kf, mp.ppd)
    assert cal.calibrated and cal.gate > 0
    rates = {}
    for name, kf in (("calibrated", cal), ("window", mp.kf)):
        params = dataclasses.replace(mp, kf=kf)
        alarms = samples = 0
        for seed in range(6):
            x = run(None, noise=0.01, seed=seed)[1]
            trace = run_monitor(Monitor(params, sc.topology), x.u, x.y)
            alarms += int(trace.alarm[101:].sum())
            samples += trace.alarm[101:].size
        rates[name] = alarms / samples
    assert rates["calibrated"] <= 0.003, rates
    assert rates["window"] > rates["calibrated"], rates
