"""Focused unit tests that a mutation run showed missing: each pins one sign, root or
index that before only the pinned golden outputs caught."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from mfdiag.pipeline.dfosme import MFDFOSMEParams
from mfdiag.pipeline.kalman import KFParams
from mfdiag.pipeline.monitor import Monitor, MonitorParams
from mfdiag.pipeline.ref28 import Ref28, Ref28Params
from mfdiag.pipeline.topology import Topology
from mfdiag.replay.metrics import StreamScore


def test_missed_detection_rate_counts_only_ready_samples() -> None:
    """Faulty samples where the detector is not ready are neither missed nor healthy."""
    sc = StreamScore(1)
    faulty = np.array([[1], [1], [1], [1], [0], [0]], bool)
    alarm = np.array([[0], [0], [1], [0], [1], [0]], bool)
    ready = np.array([False, False, True, True, True, True])
    sc.update(0, alarm, ready, faulty)
    d = sc.detection()
    assert d["missed_detection_rate"] == 0.5  # of the 2 ready faulty samples, 1 missed
    assert d["false_alarm_rate"] == 0.5  # of the 2 ready healthy samples, 1 alarmed


def test_anchor_pulls_the_output_model_towards_the_measurement() -> None:
    """(47'): x̂(k+1) = x̂(k) + θ̂Δu + η (y(k) - x̂(k)): with η > 0 a constant offset between
    y and x̂ shrinks by (1 - η) per step, so F̂ forgets it at that rate (D9), not grows."""
    p = Ref28Params(warmup=1, anchor=0.1)
    est = Ref28(p, Topology.paper())
    z = np.zeros(3)
    est.step(z, np.full(3, 1.5), z)  # warm-up: x̂ follows y = 0
    est.step(np.ones(3), np.full(3, 1.5), z)  # y jumps to 1: x̂(2) = 0 + 0.1 · (1 - 0)
    x_hat = est.state.x_hat
    np.testing.assert_allclose(x_hat, 0.1 * np.ones(3), rtol=1e-12)


def test_chi2_gate_is_the_square_root_of_the_quantile() -> None:
    """The bound is on |ν|/√S, so it is √χ²₁(1 - α): 3.29 for α = 0.001, not 10.83."""
    from scipy.stats import chi2

    gate = KFParams(alpha=0.001).threshold
    assert gate == pytest.approx(math.sqrt(chi2.ppf(0.999, 1)), rel=1e-12)
    assert gate == pytest.approx(3.2905, abs=1e-4)


def test_the_estimator_gets_this_steps_input_increment() -> None:
    """The monitor feeds MF-DFOSME Δu(k) = u(k) - u(k-1) (its model propagates x̂(k+1) with
    it), and the Kalman filter Δu(k-1): a constant u after a step moves neither again."""
    p = MonitorParams(mf_dfosme=MFDFOSMEParams(warmup=1, lam9=0.0, anchor=0.0))
    mon = Monitor(p, Topology.paper())
    theta0 = p.ppd.theta0
    mon.step(0, np.zeros(3), np.zeros(3))
    mon.step(1, np.ones(3), np.zeros(3))  # Δu(1) = 1 enters x̂(2) = θ̂(1) · 1
    est = mon.state("estimator")
    np.testing.assert_allclose(est.x_hat, theta0 * np.ones(3), rtol=1e-9)
    mon.step(2, np.ones(3), np.full(3, theta0))  # y follows: Q(2) = 0, F̂ stays 0
    res = mon.step(3, np.ones(3), np.full(3, theta0))
    np.testing.assert_allclose(res.fault_estimate, 0.0, atol=1e-12)


def _score_by_definition(alarm: np.ndarray, ready: np.ndarray, faulty: np.ndarray) -> dict:
    """docs/metrics.md's detection figures, sample by sample and episode by episode."""
    r = ready[:, None]
    delays: list[list[int]] = [[] for _ in range(alarm.shape[1])]
    first_alarm, episodes = [], 0
    for a in range(alarm.shape[1]):
        k, steps = 0, len(alarm)
        while k < steps:
            if not faulty[k, a]:
                k += 1
                continue
            start = k
            while k < steps and faulty[k, a]:
                k += 1
            episodes += 1
            hit = np.flatnonzero(alarm[start:k, a])
            if len(hit):
                delays[a].append(int(hit[0]))
        onset = np.flatnonzero(faulty[:, a])
        late = np.flatnonzero(alarm[:, a])
        late = late[late >= onset[0]] if len(onset) else late[:0]
        first_alarm.append(int(late[0]) if len(late) else None)
    every = [d for ds in delays for d in ds]
    return {
        "false_alarm_rate": round(float((alarm & ~faulty & r).sum() / (~faulty & r).sum()), 6),
        "missed_detection_rate": round(float((faulty & ~alarm & r).sum() / (faulty & r).sum()), 6),
        "fault_episodes": episodes,
        "detected_episodes": len(every),
        "detection_delay_steps": round(sum(every) / len(every), 4) if every else None,
        "detection_delay_steps_per_agent": [
            round(sum(d) / len(d), 4) if d else None for d in delays
        ],
        "first_alarm_step": first_alarm,
        "alarm_samples": int(alarm.sum()),
    }


@pytest.mark.parametrize("seed", range(40))
def test_detection_figures_follow_their_definition_in_any_blocks(seed: int) -> None:
    """StreamScore fed random flickering alarms and fault episodes of 7 agents in random
    blocks gives docs/metrics.md's figures, counted sample by sample."""
    rng = np.random.default_rng(seed)
    steps, n = int(rng.integers(5, 90)), 7
    faulty = rng.random((steps, n)) < rng.uniform(0.1, 0.9, n)
    faulty[:, 0] = False  # an agent never faulty
    alarm = rng.random((steps, n)) < rng.uniform(0.05, 0.7, n)
    ready = np.arange(steps) >= rng.integers(0, 4)
    alarm &= ready[:, None]  # a detector not ready raises none
    faulty[-1, 1] = True  # some healthy and some faulty samples are ready
    faulty[-1, 2] = False
    sc = StreamScore(n)
    cuts = np.unique(np.r_[0, rng.integers(0, steps, 3), steps])
    for a, b in itertools.pairwise(cuts.tolist()):
        sc.update(a, alarm[a:b], ready[a:b], faulty[a:b])
    got = sc.detection()
    for key, want in _score_by_definition(alarm, ready, faulty).items():
        assert got[key] == want, key


@pytest.mark.parametrize("seed", range(20))
def test_envelope_figures_follow_their_definition_in_any_blocks(seed: int) -> None:
    """StreamScore's envelope (docs/metrics.md) fed random u, y and alarms of 6 agents in
    random blocks, one agent with a range of zero width, gives the figures counted sample by
    sample: outside where ready and u or y is past its range, the farthest excursion in
    range widths, and the alarms at most ``window`` steps after a step outside."""
    rng = np.random.default_rng(seed)
    steps, n, window = int(rng.integers(5, 80)), 6, int(rng.integers(0, 9))
    lo, hi = rng.uniform(-1, 0, (2, n)), rng.uniform(0, 1, (2, n))
    lo[:, 5] = hi[:, 5] = 0.25  # a constant calibration: any change is outside
    u, y = rng.uniform(-1.3, 1.3, (2, steps, n))
    u[:, 5] = y[:, 5] = 0.25
    u[rng.random(steps) < 0.2, 5] = 0.5
    alarm = rng.random((steps, n)) < 0.3
    ready = np.arange(steps) >= rng.integers(0, 4)
    alarm &= ready[:, None]
    sc = StreamScore(n)
    sc.set_envelope(lo[0], hi[0], lo[1], hi[1], window, "file")
    cuts = np.unique(np.r_[0, rng.integers(0, steps, 3), steps])
    for a, b in itertools.pairwise(cuts.tolist()):
        sc.update_envelope(a, u[a:b], y[a:b], alarm[a:b], ready[a:b])
    got = sc.envelope()
    assert got is not None

    def widths(d: float, width: float) -> float:  # how far past the range, in its widths
        return 0.0 if d <= 0 else (d / width if width else math.inf)

    outside, beyond, near = [], [], []
    for i in range(n):
        past = []
        for k in range(steps):
            g = max(widths(max(lo[j, i] - v[k, i], v[k, i] - hi[j, i]), hi[j, i] - lo[j, i])
                    for j, v in enumerate((u, y)))  # fmt: skip
            past.append(bool(ready[k] and g > 0))
            beyond.append((i, g if ready[k] else 0.0))
        outside.append(sum(past))
        near.append(sum(bool(alarm[k, i] and any(past[max(0, k - window) : k + 1]))
                        for k in range(steps)))  # fmt: skip
    assert got["outside_samples"] == outside
    assert got["alarm_samples_outside"] == near
    assert (got["window_steps"], got["calibration"]) == (window, "file")
    for i in range(n):
        want = max(g for a, g in beyond if a == i)
        assert got["max_beyond"][i] == (round(want, 4) if math.isfinite(want) else None)
    assert got["max_beyond"][5] is None or outside[5] == 0  # a zero-width range: null
    assert StreamScore(n).envelope() is None  # no calibration range: no envelope
