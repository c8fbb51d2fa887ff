"""Runs side by side (Monitor's ``runs``, ``calibrate(systems=…)``, ``replay_many``): every
run's calibration, diagnosis and metrics equal those of the run alone, bit for bit; runs
that cannot share (a failed calibration, a diagnosis that is not finite, a damaged log)
are replayed alone and stop as ``replay`` does."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from mfdiag.batch_diagnose import _Collect as _Keep  # a sink that keeps the blocks
from mfdiag.datasets.scenario import Scenario, simulate
from mfdiag.exits import EXIT_DAMAGED_LOG
from mfdiag.logs import LogError, LogStep, Source
from mfdiag.pipeline.lfd import LFDParams, calibrate
from mfdiag.pipeline.monitor import Monitor, MonitorParams, lanes
from mfdiag.pipeline.registry import Uncalibrable
from mfdiag.pipeline.topology import Topology
from mfdiag.replay import engine
from mfdiag.replay.engine import ReplayOptions, replay_all, replay_into, replay_many
from mfdiag.replay.metrics import StreamScore

PAPER = Scenario.paper()
STEPS = 260


@pytest.fixture(scope="module")
def runs() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(u, y, true fault) of five runs of the paper's system: other seeds and noise."""
    out = []
    for seed, sigma in ((0, 0.0), (1, 0.01), (2, 0.02), (3, 0.01), (4, 0.05)):
        r = simulate(dataclasses.replace(PAPER, n_steps=STEPS, seed=seed, noise_std=sigma))
        out.append((r.u, r.y, r.fault))
    return out


def _part(cal: LFDParams, g: int, n: int) -> LFDParams:
    fields = ("structure", "coef", "u_low", "u_high", "y_low", "y_high", "scale", "sim_scale",
              "channel_scale", "threshold")  # fmt: skip
    return dataclasses.replace(cal, **{f: getattr(cal, f)[g * n : (g + 1) * n] for f in fields})


@pytest.mark.parametrize("agents", [3, 1])
def test_systems_side_by_side_calibrate_as_alone(runs: list, agents: int) -> None:
    us = [u[:, :agents] for u, _, _ in runs]
    ys = [y[:, :agents] for _, y, _ in runs]
    p = LFDParams(skip=10)
    alone = [calibrate([(u[:150], y[:150])], p) for u, y in zip(us, ys, strict=True)]
    together = calibrate([(np.hstack([u[:150] for u in us]), np.hstack([y[:150] for y in ys]))],
                         p, systems=len(us))  # fmt: skip
    assert [_part(together, g, agents) for g in range(len(us))] == alone
    with pytest.raises(ValueError, match="systems of equal size"):
        calibrate([(us[0], ys[0])], p, systems=2 * agents)


def test_systems_with_the_same_data_calibrate_once(
    runs: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Systems side by side whose data are the same bytes (a dataset's scenarios that
    differ only after their warm-up) are calibrated once, each copy getting that
    calibration, and a system calibrated before in the process is not fitted again; a
    failing system fails with all its copies, the error naming the first. Every part
    still equals the system calibrated alone."""
    from mfdiag.pipeline import lfd

    p = LFDParams(skip=10)
    order = [0, 1, 0, 2, 1, 0]  # six systems, three distinct
    u = np.hstack([runs[i][0][:150] for i in order])
    y = np.hstack([runs[i][1][:150] for i in order])
    sizes: list[int] = []
    real = lfd._fit

    def spy(runs_: list, params: object, systems: int, *args: object) -> object:
        sizes.append(systems)
        return real(runs_, params, systems, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(lfd, "_SEEN", {})  # none calibrated before
    monkeypatch.setattr(lfd, "_fit", spy)
    together = calibrate([(u, y)], p, systems=len(order))
    assert sizes == [3]  # the distinct three, once each
    assert calibrate([(u, y)], p, systems=len(order)) == together and sizes == [3]
    with_new = [
        (np.hstack([u[:, 3:6], runs[3][0][:150]]), np.hstack([y[:, 3:6], runs[3][1][:150]]))
    ]
    both = calibrate(with_new, p, systems=2)
    assert sizes == [3, 1]  # run 3's system only
    assert calibrate(with_new, dataclasses.replace(p, far=0.002), systems=2) != both
    assert sizes == [3, 1, 2]  # other settings: calibrated afresh
    monkeypatch.setattr(lfd, "_fit", real)
    monkeypatch.setattr(lfd, "_SEEN", {})
    alone = {i: calibrate([(runs[i][0][:150], runs[i][1][:150])], p) for i in (*order, 3)}
    assert [_part(together, g, 3) for g in range(len(order))] == [alone[i] for i in order]
    assert [_part(both, g, 3) for g in range(2)] == [alone[1], alone[3]]
    bad = y.copy()
    for g in (1, 4):  # system 1 and its copy 4 (both run 1): data no model fits, alike
        bad[40:60, 3 * g + 1] = 1e300
    for _ in range(2):  # a failure is not remembered: the second call fails as the first
        with pytest.raises(Uncalibrable, match="system 1, agent 1") as exc:
            calibrate([(u, bad)], p, systems=len(order))
        assert exc.value.systems == (1, 4)
    copies = [(np.hstack([runs[0][0][:150]] * 3), np.hstack([bad[:, 3:6]] * 3))]
    with pytest.raises(Uncalibrable, match="system 0, agent 1") as exc:  # one distinct
        calibrate(copies, p, systems=3)
    assert exc.value.systems == (0, 1, 2)


def test_calibrations_remembered_are_bounded(runs: list, monkeypatch: pytest.MonkeyPatch) -> None:
    """The process keeps at most ``SEEN_AGENTS`` agents' calibrations, the oldest let go,
    whatever the systems' sizes."""
    from mfdiag.pipeline import lfd

    monkeypatch.setattr(lfd, "_SEEN", {})
    monkeypatch.setattr(lfd, "SEEN_AGENTS", 6)
    p = LFDParams(skip=10)
    for i in range(4):
        calibrate([(runs[i][0][:150], runs[i][1][:150])], p)
    assert len(lfd._SEEN) == 2  # two systems of three agents
    zero = np.zeros(3, np.int64)
    last = [lfd._system_key(p, [(runs[i][0][:150], runs[i][1][:150])], zero, slice(0, 3))[1]
            for i in (2, 3)]  # fmt: skip
    assert {key[1] for key in lfd._SEEN} == set(last)
    one = [(runs[4][0][:150, :1], runs[4][1][:150, :1])]  # a system of one agent
    calibrate(one, p)
    assert len(lfd._SEEN) == 2 and sum(len(c.structure) for c, _ in lfd._SEEN.values()) == 4
    monkeypatch.setattr(lfd, "SEEN_AGENTS", 2)
    calibrate([(runs[4][0][:150, 1:2], runs[4][1][:150, 1:2])], p)
    assert [len(c.structure) for c, _ in lfd._SEEN.values()] == [1, 1]
    u, y = runs[0][0][:250], runs[0][1][:250]  # the same bytes end to end, other runs
    keys = [lfd._system_key(p, [(u[:cut], y[:cut]), (u[cut:], y[cut:])], zero, slice(0, 3))
            for cut in (100, 150)]  # fmt: skip
    assert keys[0] != keys[1]


def test_monitor_runs_equal_monitors_alone(runs: list) -> None:
    """Online calibration (the default LFD) and a file calibration, tiled over the runs."""
    topo = Topology.paper()
    u = np.hstack([r[0] for r in runs])
    y = np.hstack([r[1] for r in runs])
    cal = calibrate([(runs[0][0], runs[0][1])])
    for lfd in (LFDParams(), cal):
        p = MonitorParams(detector="lfd", estimator="lfd", lfd=lfd)
        many = Monitor(p, topo, runs=len(runs))
        assert many.n_agents == 3 * len(runs)
        res = [many.step(k, u[k], y[k]) for k in range(STEPS)]
        assert res[-1].ready and res[-1].alarm.any()  # a diagnosis, not zeros
        for r, (ur, yr, _) in enumerate(runs):
            one, c = Monitor(p, topo), slice(3 * r, 3 * r + 3)
            for k in range(STEPS):
                a, b = one.step(k, ur[k], yr[k]), res[k]
                assert (a.ready, a.threshold) == (b.ready, b.threshold)
                for f in ("residual", "alarm", "fault_estimate"):
                    np.testing.assert_array_equal(getattr(a, f), getattr(b, f)[c])


def test_methods_that_read_the_graph_cannot_share() -> None:
    paper = MonitorParams()
    assert not lanes(paper) and lanes(MonitorParams(detector="lfd", estimator="lfd"))
    with pytest.raises(ValueError, match="cannot step several runs"):
        Monitor(paper, Topology.paper(), runs=2)


def _source(u: np.ndarray, y: np.ndarray, fault: np.ndarray, damaged_at: int | None) -> Source:
    def steps() -> Iterator[LogStep]:
        for k in range(len(u)):
            if k == damaged_at:
                raise LogError("log.mcap: chunk 3: CRC mismatch", EXIT_DAMAGED_LOG)
            st = LogStep(k, k * 10**7, u[k], y[k], 0.0)
            st.fault, st.faulty, st.output = fault[k], fault[k] != 0, y[k]
            yield st

    return Source(path=Path("log.mcap"), kind="mcap", n_agents=3, topology=Topology.paper(),
                  metadata={}, steps=steps(), progress=lambda: (0, 0), has_truth=True)  # fmt: skip


@pytest.mark.parametrize("detector", ["lfd", "mf-dsmo"])
def test_replay_many_equals_replay_alone(
    runs: list, detector: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Five healthy-to-faulty runs plus one whose calibration window overflows, one that
    turns non-finite after it, and one damaged part-way: each result and each block is
    replay_into's of that source alone (LFD steps the rest side by side; the paper's
    detector replays every run alone)."""
    u0, y0, f0 = runs[0]
    bad_cal, bad_late = y0.copy(), y0.copy()
    bad_cal[40:60, 1] = 1e300  # the online calibration fits no model to this
    bad_late[200, 2] = np.nan
    cases = [(u, y, f, None) for u, y, f in runs]
    cases += [(u0, bad_cal, f0, None), (u0, bad_late, f0, None), (u0, y0, f0, 220)]
    opts = ReplayOptions(detector=detector, estimator=detector if detector == "lfd" else "ref28",
                         score_from=101)  # fmt: skip
    sinks, shared = [_Keep() for _ in cases], []
    real = engine._side_by_side

    def spy(steps: list, *args: object) -> object:
        shared.append(len(steps))
        return real(steps, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(engine, "_side_by_side", spy)
    got = replay_many([_source(*c) for c in cases], sinks, opts)
    monkeypatch.undo()
    for c, sink, res in zip(cases, sinks, got, strict=True):
        alone = _Keep()
        want = replay_into(_source(*c), alone, opts)
        assert (res.metrics, res.steps) == (want.metrics, want.steps)
        assert str(res.error) == str(want.error)
        assert len(sink.blocks) == len(alone.blocks) == 1
        for key, v in alone.blocks[0].items():
            np.testing.assert_array_equal(sink.blocks[0][key], v)
    assert all(r.error is None and r.metrics["complete"] for r in got[:5])
    errors = [str(r.error) for r in got[-3:]]
    assert "CRC" in errors[2]
    if detector == "lfd":  # the damaged log is never shared; the other two are left out
        assert shared == [7, 6, 5]
        assert "no data model fits" in errors[0] and "not finite" in errors[1]
    else:
        assert shared == []


def test_replay_many_reads_lanes_runs_at_a_time(
    runs: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With LANES = 2 the five runs are read and stepped two (then one) at a time, and each
    result is still its replay alone."""
    monkeypatch.setattr(engine, "LANES", 2)
    opts = ReplayOptions(score_from=101)
    sinks = [_Keep() for _ in runs]
    got = replay_many([_source(u, y, f, None) for u, y, f in runs], sinks, opts)
    for (u, y, f), sink, res in zip(runs, sinks, got, strict=True):
        alone = _Keep()
        assert res.metrics == replay_into(_source(u, y, f, None), alone, opts).metrics
        for key, v in alone.blocks[0].items():
            np.testing.assert_array_equal(sink.blocks[0][key], v)


@pytest.mark.parametrize("how", ["file", "online"])
def test_the_envelope_side_by_side_is_each_runs_own(
    runs: list, how: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With a calibration of run 0's fault-free first 150 steps, or each run's online one,
    the runs stepped side by side (a spy says they are) score the envelope of the
    calibration's range as each alone does, in blocks of 20 steps (so a run alone flushes
    blocks before its online calibration is done); the faults take the outputs past that
    range, with alarms there. Without LFD there is no range."""
    lfd = calibrate([(runs[0][0][:150], runs[0][1][:150])]) if how == "file" else LFDParams()
    opts = ReplayOptions(monitor=MonitorParams(lfd=lfd), score_from=101)
    monkeypatch.setattr(engine, "FLUSH_ROWS", 60)
    shared: list[int] = []
    real = engine._side_by_side

    def spy(steps: list, *args: object) -> object:
        shared.append(len(steps))
        return real(steps, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(engine, "_side_by_side", spy)
    got = replay_many([_source(u, y, f, None) for u, y, f in runs], [_Keep() for _ in runs], opts)
    assert shared == [len(runs)]
    for (u, y, f), res in zip(runs, got, strict=True):
        assert res.metrics == replay_into(_source(u, y, f, None), _Keep(), opts).metrics
    envs = [r.metrics["envelope"] for r in got]
    assert all(e["window_steps"] == 8 and e["calibration"] == how for e in envs)
    assert any(sum(e["alarm_samples_outside"]) for e in envs)
    plain = ReplayOptions(detector="mf-dsmo", estimator="ref28", score_from=101)
    assert replay_into(_source(*runs[0], None), _Keep(), plain).metrics["envelope"] is None


def test_replay_many_cuts_blocks_as_replay_does(
    runs: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Runs longer than a block (FLUSH_ROWS = 90 rows: 30 steps of 3 agents): the side-by-
    side path writes the same blocks, block for block, and scores them into the same
    metrics as the replay alone, with scoring starting inside a later block."""
    monkeypatch.setattr(engine, "FLUSH_ROWS", 90)
    shared, real = [], engine._side_by_side
    monkeypatch.setattr(engine, "_side_by_side", lambda r, *a: shared.append(len(r)) or real(r, *a))
    opts = ReplayOptions(score_from=157)
    cases = [(u, y, f, None) for u, y, f in runs[:3]]
    sinks = [_Keep() for _ in cases]
    got = replay_many([_source(*c) for c in cases], sinks, opts)
    assert shared == [3]  # the three stepped side by side
    for c, sink, res in zip(cases, sinks, got, strict=True):
        alone = _Keep()
        want = replay_into(_source(*c), alone, opts)
        assert res.metrics == want.metrics and res.metrics["complete"]
        assert len(sink.blocks) == len(alone.blocks) == -(-STEPS // 30)
        for mine, theirs in zip(sink.blocks, alone.blocks, strict=True):
            assert mine.keys() == theirs.keys()
            for key, v in theirs.items():
                np.testing.assert_array_equal(mine[key], v)
                assert mine[key].dtype == v.dtype


@pytest.mark.parametrize("n", [1, 3])
def test_a_score_of_runs_side_by_side_splits_into_their_own(n: int) -> None:
    """StreamScore of four runs' columns at once, two blocks, split by ``part``: each run's
    figures equal, bit for bit, those of a score of its columns alone (its reference
    missing on one step), for one agent a run and three."""
    rng = np.random.default_rng(2)
    b, runs_n = 50, 4
    alarm, faulty = rng.random((2, b, runs_n * n)) < np.array([[[0.3]], [[0.4]]])
    ready = np.arange(b) >= 5
    est, fault, out = rng.standard_normal((3, b, runs_n * n))
    ref = rng.standard_normal((b, runs_n))
    ref[7] = np.nan
    together = StreamScore(runs_n * n)
    for rows in (slice(0, 20), slice(20, b)):
        together.update(rows.start, alarm[rows], ready[rows], faulty[rows])
        together.update_estimate(est[rows], fault[rows])
        together.update_tracking(out[rows], np.repeat(ref[rows], n, axis=1))
    for r in range(runs_n):
        c = slice(r * n, (r + 1) * n)
        alone = StreamScore(n)
        for rows in (slice(0, 20), slice(20, b)):
            alone.update(rows.start, alarm[rows, c], ready[rows], faulty[rows, c])
            alone.update_estimate(est[rows, c], fault[rows, c])
            alone.update_tracking(out[rows, c], ref[rows, r])
        part = together.part(c)
        assert part.detection() == alone.detection() and part.truth
        assert part.detection()["fault_episodes"] > 0
        figures = (part.estimation_rmse(), part.fault_rms(), part.tracking_rmse())
        assert figures == (alone.estimation_rmse(), alone.fault_rms(), alone.tracking_rmse())
        assert alone.track_count.sum() == (b - 1) * n  # the step without a reference


def test_replay_all_interrupted_side_by_side_leaves_no_tmp_file(
    runs: list, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A Ctrl-C while the runs are stepped side by side propagates, and no output of the
    runs is left half-written under a .tmp name (score's work directory stays clean)."""

    def stop(*args: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(engine, "_side_by_side", stop)
    outs = [tmp_path / f"r{i}" for i in range(3)]
    with pytest.raises(KeyboardInterrupt):
        replay_all([_source(u, y, f, None) for u, y, f in runs[:3]], outs, ReplayOptions())
    assert all(out.is_dir() for out in outs)  # the writers had opened their files
    assert not list(tmp_path.rglob("*.tmp")) and not list(tmp_path.rglob("*.parquet"))
