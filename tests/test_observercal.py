"""The calibrated MF-DSMO (``mf-dsmo-cal``): MF-DSMO's residual, unchanged, against a level
set for the requested false-alarm rate on fault-free runs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mfdiag.calibrate import calibrate_monitor
from mfdiag.datasets.scenario import simulate
from mfdiag.pipeline.monitor import Monitor, MonitorParams, run_monitor
from mfdiag.pipeline.observercal import MFDSMOCalParams, calibrate_level
from mfdiag.pipeline.tail import threshold_for
from mfdiag.score import load_suite

RING = next(s for s in load_suite()[2] if s.base == "ring10").scenario


def _healthy(seed: int, sigma: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    r = simulate(dataclasses.replace(RING, fault=None, noise_std=sigma, seed=seed))
    return r.u, r.y


def test_residual_is_mf_dsmo_s_and_the_level_its_tail() -> None:
    """Online: not ready for skip + warmup steps, then h is the far-quantile (or tail fit)
    of |r| over the warm-up, and an alarm is |r| > h."""
    u, y = _healthy(7)
    paper = run_monitor(Monitor(MonitorParams(), RING.topology), u, y)
    p = MonitorParams(detector="mf-dsmo-cal", mf_dsmo_cal=MFDSMOCalParams(far=0.01))
    mon = Monitor(p, RING.topology)
    out = [mon.step(k, u[k], y[k]) for k in range(len(u))]
    first = 10 + 140
    assert not any(o.ready for o in out[:first]) and all(o.ready for o in out[first:])
    h = threshold_for(np.abs(paper.residual[10:first]).ravel(), 0.01)
    for k in range(first, len(u)):
        np.testing.assert_array_equal(out[k].residual, paper.residual[k])
        assert out[k].threshold == h
        np.testing.assert_array_equal(out[k].alarm, np.abs(paper.residual[k]) > h)
    with pytest.raises(ValueError, match="at least 20 samples"):
        calibrate_level([paper.residual[:12, :1]], MFDSMOCalParams())


def test_calibrated_level_holds_the_rate_on_other_seeds() -> None:
    """Calibrated on two fault-free runs, the level's false-alarm rate on three runs of other
    seeds (σ = 0.01, far = 0.01, k >= 101) is within 3× of the request; the paper's fixed
    threshold on the same runs alarms several times more often."""
    mp = MonitorParams(lfd=dataclasses.replace(MonitorParams().lfd, far=0.01))
    cal = calibrate_monitor([_healthy(s) for s in (100, 101)], mp, RING.topology)
    assert cal.mf_dsmo_cal.far == 0.01 and cal.mf_dsmo_cal.level > 0
    rates = []
    for seed in (1, 2, 3):
        u, y = _healthy(seed)
        ours = run_monitor(Monitor(dataclasses.replace(cal, detector="mf-dsmo-cal"),
                                   RING.topology), u, y)  # fmt: skip
        paper = run_monitor(Monitor(cal, RING.topology), u, y)
        rates.append((ours.alarm[101:].mean(), paper.alarm[101:].mean()))
    ours_rate, paper_rate = np.mean(rates, axis=0)
    assert 0.01 / 3 <= ours_rate <= 0.03, rates
    assert paper_rate > 3 * ours_rate, rates
