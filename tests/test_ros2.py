"""Logs mfdiag did not write, as robot fleets write them: ROS 2 MCAP (CDR messages with
ros2msg schemas, written with ``mcap_ros2.writer``), per agent and as one fleet topic; each
replays to the same diagnoses as the Parquet log of the same data."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mfdiag.datasets.scenario import Scenario, simulate
from mfdiag.logs import LogError, Mapping, open_log
from mfdiag.replay.engine import ReplayOptions, replay

PAIR = ReplayOptions(detector="mf-dsmo", estimator="mf-dfosme")
LFD = ReplayOptions()  # the default pair: lfd, lfd
PERIOD_NS = 100_000_000
TIME = """
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
AGENT_IO = "std_msgs/Header header\nfloat64 u\nfloat64 y\n" + TIME
FLEET_IO = "std_msgs/Header header\nfloat64[] u\nfloat64[] y\n" + TIME


@pytest.fixture(scope="module")
def run() -> dict[str, np.ndarray]:
    r = simulate(Scenario.paper())
    return {"u": r.u, "y": r.y}


def _header(k: int, frame: str, offset_ns: int = 0) -> dict:
    t = k * PERIOD_NS + offset_ns
    return {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": frame}


def _write(
    path: Path,
    run: dict[str, np.ndarray],
    fleet: bool,
    jitter_ns: int = 0,
    latency_ns: int = 0,
    skip: frozenset[tuple[int, int]] = frozenset(),
) -> None:
    """A ROS 2 MCAP of ``run``. Per agent: each message's clock is off by up to
    ``jitter_ns``; with ``latency_ns`` that offset is its header.stamp's, and its log time
    (the time it was received) is later by up to ``latency_ns`` more. ``skip``: (step,
    agent) messages left out."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4096)
        schema = w.register_msgdef("fleet_msgs/FleetIO" if fleet else "fleet_msgs/AgentIO",
                                   FLEET_IO if fleet else AGENT_IO)  # fmt: skip
        for k in range(len(run["u"])):
            t = k * PERIOD_NS
            if fleet:
                msg = {"header": _header(k, "fleet"), "u": run["u"][k].tolist(),
                       "y": run["y"][k].tolist()}  # fmt: skip
                w.write_message("/fleet/io", schema, msg, log_time=t)
                continue
            rng = np.random.default_rng(k)  # per-agent clocks: each message off by a jitter
            offsets = rng.integers(0, jitter_ns + 1, run["u"].shape[1])
            received = offsets + rng.integers(0, latency_ns + 1, run["u"].shape[1])
            if latency_ns:  # the clock offset is in the stamp, the delay in the log time
                stamps = offsets
            else:
                stamps, received = np.zeros_like(offsets), offsets
            for i in np.argsort(received, kind="stable"):  # MCAP is in log-time order
                if (k, int(i)) in skip:
                    continue
                msg = {"header": _header(k, f"robot{i}", int(stamps[i])),
                       "u": float(run["u"][k, i]), "y": float(run["y"][k, i])}  # fmt: skip
                w.write_message(f"/robot{i}/io", schema, msg, log_time=t + int(received[i]))
        w.finish()


def _parquet(path: Path, run: dict[str, np.ndarray]) -> Path:
    k, n = run["u"].shape
    pd.DataFrame({"t_ns": np.repeat(np.arange(k) * PERIOD_NS, n),
                  "agent": np.tile(np.arange(n), k), "u": run["u"].ravel(),
                  "y": run["y"].ravel()}).to_parquet(path)  # fmt: skip
    return path


def _diagnoses(out: Path) -> dict[str, pd.DataFrame]:
    return {t: pd.read_parquet(out / f"{t}.parquet") for t in ("estimates", "alarms")}


@pytest.mark.parametrize("fleet", [False, True])
def test_ros2_mcap_replays_as_the_parquet_log(
    fleet: bool, run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    log = tmp_path / "ros2.mcap"
    _write(log, run, fleet)
    if fleet:  # one topic of arrays: N from its first message
        mapping = Mapping(u=("/fleet/io:u",), y=("/fleet/io:y",))
    else:
        mapping = Mapping(u=tuple(f"/robot{i}/io:u" for i in range(3)),
                          y=tuple(f"/robot{i}/io:y" for i in range(3)))  # fmt: skip
    res = replay(open_log(log, mapping), tmp_path / "ros2", PAIR)
    assert res.error is None and res.steps == 400
    ref = replay(open_log(_parquet(tmp_path / "log.parquet", run)), tmp_path / "pq", PAIR)
    assert ref.error is None
    got, want = _diagnoses(tmp_path / "ros2"), _diagnoses(tmp_path / "pq")
    for table in want:
        pd.testing.assert_frame_equal(got[table], want[table])
    assert res.metrics["methods"] == ref.metrics["methods"]


def test_ros2_field_typo_names_the_field(run: dict[str, np.ndarray], tmp_path: Path) -> None:
    small = {k: v[:5] for k, v in run.items()}
    log = tmp_path / "ros2.mcap"
    _write(log, small, fleet=False)
    mapping = Mapping(u=tuple(f"/robot{i}/io:u" for i in range(3)),
                      y=tuple(f"/robot{i}/io:state.y" for i in range(3)))  # fmt: skip
    src = open_log(log, mapping)
    with pytest.raises(LogError, match=r"field /robot0/io:state\.y not in the message"):
        list(src.steps)


def test_per_agent_clocks_align_within_the_tolerance(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """Messages of one step 0-50 µs apart (per-agent clocks): exit 4 "missing samples"
    with a hint at --tolerance; with a 100 µs tolerance, the Parquet log's diagnoses."""
    log = tmp_path / "jitter.mcap"
    _write(log, run, fleet=False, jitter_ns=50_000)
    fields = {"u": tuple(f"/robot{i}/io:u" for i in range(3)),
              "y": tuple(f"/robot{i}/io:y" for i in range(3))}  # fmt: skip
    res = replay(open_log(log, Mapping(**fields)), tmp_path / "strict", PAIR)
    assert res.error is not None and res.error.exit_code == 4
    assert "missing samples" in str(res.error) and "--tolerance" in str(res.error)
    res = replay(open_log(log, Mapping(**fields, tolerance=1e-4)), tmp_path / "tol", PAIR)
    assert res.error is None and res.steps == 400
    ref = replay(open_log(_parquet(tmp_path / "log.parquet", run)), tmp_path / "pq", PAIR)
    got, want = _diagnoses(tmp_path / "tol"), _diagnoses(tmp_path / "pq")
    for table in ("estimates", "alarms"):  # the step's time is its first message's
        cols = [c for c in want[table].columns if c != "t_ns"]
        pd.testing.assert_frame_equal(got[table][cols], want[table][cols])
    assert res.metrics["methods"] == ref.metrics["methods"]


AGENTS = {"u": tuple(f"/robot{i}/io:u" for i in range(3)),
          "y": tuple(f"/robot{i}/io:y" for i in range(3))}  # fmt: skip


def _json_log(path: Path, messages: Iterable[tuple[int, int, int, dict[str, float]]]) -> Path:
    """An MCAP log of JSON messages on /robot0/io … /robot2/io, each (agent, log time,
    publish time, message), written in the order given."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("AgentIO", "jsonschema", b"{}")
        ch = [w.register_channel(f"/robot{i}/io", "json", sid) for i in range(3)]
        for i, log_time, publish_time, msg in messages:
            w.add_message(ch[i], log_time, json.dumps(msg).encode(), publish_time)
        w.finish()
    return path


def _same_diagnoses(got: Path, want: Path) -> None:
    a, b = _diagnoses(got), _diagnoses(want)
    for table in ("estimates", "alarms"):  # the step's time is its first message's
        cols = [c for c in b[table].columns if c != "t_ns"]
        pd.testing.assert_frame_equal(a[table][cols], b[table][cols])


def test_header_stamp_aligns_what_log_time_cannot(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """Clocks 0-50 µs apart in header.stamp, messages received 0-3 ms later (log time):
    log time with a 100 µs tolerance cannot group a step (every sample is dropped); with
    --time-field header.stamp the replay is the Parquet log's, nothing dropped."""
    log = tmp_path / "stamped.mcap"
    _write(log, run, fleet=False, jitter_ns=50_000, latency_ns=3_000_000)
    res = replay(open_log(log, Mapping(**AGENTS, tolerance=1e-4)), tmp_path / "logtime", PAIR)
    assert res.metrics["unaligned_messages"] > 600 and res.steps < 200
    res = replay(open_log(log, Mapping(**AGENTS, tolerance=1e-9)), tmp_path / "none", PAIR)
    assert res.steps == 0 and res.error is not None and res.error.exit_code == 3
    assert "every step was dropped" in str(res.error) and "check --tolerance" in str(res.error)
    mapping = Mapping(**AGENTS, tolerance=1e-4, time_field="header.stamp")
    res = replay(open_log(log, mapping), tmp_path / "stamp", PAIR)
    assert res.error is None and res.steps == 400 and res.metrics["unaligned_messages"] == 0
    ref = replay(open_log(_parquet(tmp_path / "log.parquet", run)), tmp_path / "pq", PAIR)
    _same_diagnoses(tmp_path / "stamp", tmp_path / "pq")
    assert res.metrics["methods"] == ref.metrics["methods"]
    t_ns = pd.read_parquet(tmp_path / "stamp" / "estimates.parquet")["t_ns"].unique()
    assert np.all(np.abs(t_ns - np.arange(400) * PERIOD_NS) <= 50_000)  # stamps, not log time


def test_lost_messages_are_filled_in_time_and_counted(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """Lost messages: agent 1's of step 50; agent 0's of step 120 and agent 2's of 121; agent
    2's of steps 200-202; agent 1's of 300-305, more than MAX_WAIT = 4 steps (its messages
    stopped). Without a tolerance: exit 4 ("missing samples"). With one, each lost u and y
    is interpolated in time between the agent's samples before and after; agent 1 is silent
    at steps 300-305, not interpolated across: the other agents' steps go on, its values
    are held at step 299's and it is not diagnosed there (nor, LFD refilling its lags,
    for 8 steps after); every other value is the log's."""
    from mfdiag.logs.assemble import MAX_WAIT

    assert MAX_WAIT == 4
    lost = {(50, 1), (120, 0), (121, 2), *((k, 2) for k in range(200, 203)),
            *((k, 1) for k in range(300, 306))}  # fmt: skip
    log = tmp_path / "gap.mcap"
    _write(log, run, fleet=False, jitter_ns=50_000, skip=frozenset(lost))
    res = replay(open_log(log, Mapping(**AGENTS)), tmp_path / "strict", PAIR)
    assert res.error is not None and res.error.exit_code == 4 and res.steps == 0
    mapping = Mapping(**AGENTS, tolerance=1e-4)
    steps = list(open_log(log, mapping).steps)
    assert [st.k for st in steps] == list(range(400))
    silent = {k for k, st in enumerate(steps) if st.silent is not None}
    assert silent == set(range(300, 306))
    assert all(steps[k].silent.tolist() == [False, True, False] for k in silent)  # type: ignore[union-attr]
    t = {k: st.t_ns for k, st in enumerate(steps)}
    for k, st in enumerate(steps):
        for i in range(3):
            if (k, i) not in lost:
                assert (st.u[i], st.y[i]) == (run["u"][k, i], run["y"][k, i])
                continue
            if k in silent:  # held, not interpolated
                assert (st.u[i], st.y[i]) == (run["u"][299, i], run["y"][299, i])
                continue
            k0 = max(j for j in range(k) if (j, i) not in lost)
            k1 = min(j for j in range(k + 1, 400) if (j, i) not in lost)
            w = (t[k] - t[k0]) / (t[k1] - t[k0])
            for f in ("u", "y"):
                v0, v1 = run[f][k0, i], run[f][k1, i]
                np.testing.assert_allclose(getattr(st, f)[i], v0 + (v1 - v0) * w, rtol=1e-12)
    assert not any(st.gap for st in steps)
    from mfdiag.calibrate import read_healthy  # a calibration leaves the silent steps out

    healthy = read_healthy(log, mapping)
    assert [len(u) for u, _ in healthy.stretches] == [300, 94] and healthy.silent_steps == 6
    assert np.array_equal(healthy.stretches[1][1], run["y"][306:])
    res = replay(open_log(log, mapping), tmp_path / "tol", LFD)
    assert res.error is None and res.steps == 400
    assert (res.metrics["unaligned_messages"], res.metrics["filled_messages"]) == (0, 6)
    assert (res.metrics["gaps"], res.metrics["silent_samples"]) == (0, 6)
    est = pd.read_parquet(tmp_path / "tol" / "estimates.parquet")
    off = est[(est.agent == 1) & ~est.ready].k.tolist()
    # silent, then refilling LFD's 8 lags on its own after it is back; the others go on
    assert off[-14:] == list(range(300, 314))
    assert est[(est.agent != 1) & est.k.between(300, 313)].ready.all()
    assert not est[~est.ready].alarm.any()
    # Foxglove's log topic says when it fell silent and when it was back
    from mcap.reader import make_reader

    with open(tmp_path / "tol" / "diagnosis.mcap", "rb") as f:
        said = [json.loads(m.data)["message"] for _, _, m in
                make_reader(f).iter_messages(topics=["/mfdiag/alarms"])]  # fmt: skip
    edges = [m.split(": its")[0] for m in said if "silent from" in m or "back at" in m]
    assert edges == ["agent 1: silent from k=300", "agent 1: back at k=306"]


def test_a_tolerance_of_half_the_period_is_refused(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    log = tmp_path / "jitter.mcap"
    _write(log, {k: v[:10] for k, v in run.items()}, fleet=False, jitter_ns=50_000)
    res = replay(open_log(log, Mapping(**AGENTS, tolerance=0.05)), tmp_path / "out", PAIR)
    assert res.error is not None and res.error.exit_code == 3
    assert "under half the period" in str(res.error)


TRUTH_IO = "std_msgs/Header header\nfloat64 u\nfloat64 y\nfloat64 fault\nbool faulty\n" + TIME


def test_mcap_truth_fields_score_as_truth_columns(tmp_path: Path) -> None:
    """A ROS 2 log with the user's own truth (``fault``, ``faulty`` fields, mapped with
    --fault/--faulty): the metrics equal those of the Parquet log with truth columns."""
    from mcap_ros2.writer import Writer

    r = simulate(Scenario.paper())
    k_n, n = r.u.shape
    log = tmp_path / "truth.mcap"
    with open(log, "wb") as f:
        w = Writer(f, chunk_size=4096)
        schema = w.register_msgdef("fleet_msgs/AgentTruth", TRUTH_IO)
        for k in range(k_n):
            for i in range(n):
                msg = {"header": _header(k, f"robot{i}"), "u": float(r.u[k, i]),
                       "y": float(r.y[k, i]), "fault": float(r.fault[k, i]),
                       "faulty": bool(r.faulty[k, i])}  # fmt: skip
                w.write_message(f"/robot{i}/io", schema, msg, log_time=k * PERIOD_NS)
        w.finish()
    per = {key: tuple(f"/robot{i}/io:{key}" for i in range(n)) for key in ("u", "y", "fault",
                                                                            "faulty")}  # fmt: skip
    res = replay(open_log(log, Mapping(**per)), tmp_path / "mcap", PAIR)
    assert res.error is None and res.metrics["has_truth"]
    pq_log = tmp_path / "truth.parquet"
    pd.DataFrame({"t_ns": np.repeat(np.arange(k_n) * PERIOD_NS, n),
                  "agent": np.tile(np.arange(n), k_n), "u": r.u.ravel(), "y": r.y.ravel(),
                  "f": r.fault.ravel(), "on": r.faulty.ravel()}).to_parquet(pq_log)  # fmt: skip
    ref = replay(open_log(pq_log, Mapping(fault_column="f", faulty_column="on")),
                 tmp_path / "pq", PAIR)  # fmt: skip
    assert ref.error is None
    assert res.metrics["methods"] == ref.metrics["methods"]
    assert res.metrics["methods"]["mf-dsmo"]["false_alarm_rate"] is not None
    with pytest.raises(Exception, match="needs a faulty field"):
        Mapping(u=per["u"], y=per["y"], fault=per["fault"])


def test_cli_time_field_and_mapping_file(run: dict[str, np.ndarray], tmp_path: Path) -> None:
    """`--time-field` and `--tolerance` on the command line, and the same keys in a mapping
    file, replay alike; a lost message, filled, is a note on stderr, exit 0."""
    from typer.testing import CliRunner

    from mfdiag.cli import app

    log = tmp_path / "stamped.mcap"
    small = {k: v[:60] for k, v in run.items()}
    _write(log, small, fleet=False, jitter_ns=50_000, latency_ns=3_000_000,
           skip=frozenset({(20, 2)}))  # fmt: skip
    fields = [a for i in range(3) for a in ("--u", f"/robot{i}/io:u", "--y", f"/robot{i}/io:y")]
    opts = ["--time-field", "header.stamp", "--tolerance", "1e-4", "--json"]
    res = CliRunner().invoke(app, ["replay", str(log), "--out", str(tmp_path / "a"),
                                   *fields, *opts])  # fmt: skip
    assert res.exit_code == 0, res.output
    got = json.loads(res.stdout)
    assert (got["unaligned_messages"], got["filled_messages"], got["steps"]) == (0, 1, 60)
    assert "1 lost message was filled" in res.stderr
    mapping = tmp_path / "mapping.toml"
    mapping.write_text(
        '[mcap]\nu = ["/robot0/io:u", "/robot1/io:u", "/robot2/io:u"]\n'
        'y = ["/robot0/io:y", "/robot1/io:y", "/robot2/io:y"]\n'
        'time_field = "header.stamp"\ntolerance = 1e-4\n'
    )
    res = CliRunner().invoke(app, ["replay", str(log), "--out", str(tmp_path / "b"),
                                   "--mapping", str(mapping), "--quiet"])  # fmt: skip
    assert res.exit_code == 0, res.output
    for t in ("estimates", "alarms"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "a" / f"{t}.parquet"),
                                      pd.read_parquet(tmp_path / "b" / f"{t}.parquet"))  # fmt: skip
    res = CliRunner().invoke(app, ["replay", str(log), "--out", str(tmp_path / "c"), *fields,
                                   "--time-field", "header.when"])  # fmt: skip
    assert res.exit_code == 3 and "--time-field header.when" in res.stderr


def test_numeric_time_field_in_seconds(run: dict[str, np.ndarray], tmp_path: Path) -> None:
    """A JSON log whose messages carry their own time as float seconds (`--time-field t
    --time-unit s`), received late and out of agent order: the Parquet log's diagnoses."""
    rng = np.random.default_rng(0)

    def messages() -> Iterator[tuple[int, int, int, dict[str, float]]]:
        for k in range(len(run["u"])):
            late = rng.integers(0, 2_000_000, 3)  # up to 2 ms after the sample time
            for i in np.argsort(late, kind="stable"):
                t = k * PERIOD_NS + int(late[i])
                yield int(i), t, t, {"t": k * 0.1, "u": float(run["u"][k, i]),
                                     "y": float(run["y"][k, i])}  # fmt: skip

    log = _json_log(tmp_path / "json.mcap", messages())
    mapping = Mapping(**AGENTS, tolerance=1e-6, time_field="t", time_unit="s")
    res = replay(open_log(log, mapping), tmp_path / "s", PAIR)
    assert res.error is None and res.steps == 400 and res.metrics["unaligned_messages"] == 0
    replay(open_log(_parquet(tmp_path / "log.parquet", run)), tmp_path / "pq", PAIR)
    _same_diagnoses(tmp_path / "s", tmp_path / "pq")
    t_ns = pd.read_parquet(tmp_path / "s" / "estimates.parquet")["t_ns"].unique()
    assert (t_ns == np.arange(400) * PERIOD_NS).all()


def test_a_repeated_message_within_the_tolerance_opens_a_new_step(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """Agent 0's message of step 5 is logged twice before the others arrive: with a
    tolerance, the first copy is dropped and counted and the step is completed with the
    second; every step is diagnosed as in the Parquet log."""
    log = _json_log(tmp_path / "twice.mcap", (
        (i, k * PERIOD_NS + i, k * PERIOD_NS, {"u": float(run["u"][k, i]),
                                                "y": float(run["y"][k, i])})
        for k in range(len(run["u"])) for i in ((0, 0, 1, 2) if k == 5 else (0, 1, 2))
    ))  # fmt: skip
    res = replay(open_log(log, Mapping(**AGENTS, tolerance=1e-6)), tmp_path / "t", PAIR)
    assert res.error is None and res.steps == 400 and res.metrics["unaligned_messages"] == 1
    replay(open_log(_parquet(tmp_path / "log.parquet", run)), tmp_path / "pq", PAIR)
    _same_diagnoses(tmp_path / "t", tmp_path / "pq")


def test_a_fleet_with_lost_messages_goes_on_at_every_step(tmp_path: Path) -> None:
    """60 robots on their own topics, 2 % of their messages lost at random, and robot 7
    silent over steps 250-279: a step with every robot's message is rare (0.98⁶⁰ = 0.3),
    yet every step is assembled, each lost value interpolated, robot 7 silent (held,
    not diagnosed, and refilling LFD's lags for 8 steps after) while the others go on."""
    from mcap.writer import Writer

    n, k_n = 60, 400
    rng = np.random.default_rng(4)
    u = rng.standard_normal((k_n, n))
    y = np.zeros((k_n, n))
    for k in range(1, k_n):
        y[k] = 0.6 * y[k - 1] + 0.5 * u[k - 1]
    y += 0.02 * rng.standard_normal((k_n, n))
    lost = rng.random((k_n, n)) < 0.02
    lost[250:280, 7] = True
    log = tmp_path / "fleet.mcap"
    with open(log, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("AgentIO", "jsonschema", b"{}")
        ch = [w.register_channel(f"/robot{i}/io", "json", sid) for i in range(n)]
        for k in range(k_n):
            for i in np.flatnonzero(~lost[k]).tolist():
                t = k * PERIOD_NS + int(rng.integers(0, 50_000))
                w.add_message(ch[i], t, json.dumps({"u": u[k, i], "y": y[k, i]}).encode(), t)
        w.finish()
    mapping = Mapping(u=tuple(f"/robot{i}/io:u" for i in range(n)),
                      y=tuple(f"/robot{i}/io:y" for i in range(n)), tolerance=1e-4)  # fmt: skip
    steps = list(open_log(log, mapping).steps)
    assert [st.k for st in steps] == list(range(k_n)) and not any(st.gap for st in steps)
    silent = {(st.k, int(i)) for st in steps if st.silent is not None
              for i in np.flatnonzero(st.silent)}  # fmt: skip
    edges = {(k, i) for k in (0, k_n - 1) for i in np.flatnonzero(lost[k]).tolist()}
    assert silent == {(k, 7) for k in range(250, 280)} | edges
    got_u = np.array([st.u for st in steps])
    assert np.array_equal(got_u[~lost], u[~lost])  # every value the log has is its own
    inner = lost.copy()
    inner[[0, -1]], inner[250:280, 7] = False, False
    assert 0 < inner.sum() and np.isfinite(got_u[inner]).all()  # the lost ones filled
    res = replay(open_log(log, mapping), tmp_path / "r", LFD)
    assert res.error is None and res.steps == k_n and res.metrics["gaps"] == 0
    assert res.metrics["silent_samples"] == len(silent)
    assert res.metrics["filled_messages"] == inner.sum()
    est = pd.read_parquet(tmp_path / "r" / "estimates.parquet")
    window = est[est.k.between(250, 287)]
    assert not window[window.agent == 7].ready.any()
    assert window[window.agent != 7].ready.all()


def test_a_step_with_half_its_fields_is_an_outage_unless_one_had_all_of_them_just_before(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """Two agents, agent 1's message of step 10 lost: step 10 has half its fields, but step
    9 had all of them, so the lost one is filled. With agent 1's messages 3 ms late and a
    tolerance of 0.1 ms, every step holds one agent's message and none had both: the
    tolerance cannot group the log, and every step is dropped (not filled into steps of
    one agent each)."""
    two = Mapping(u=AGENTS["u"][:2], y=AGENTS["y"][:2], tolerance=1e-4)

    def log(name: str, late_ns: int, lost: set[tuple[int, int]]) -> Path:
        return _json_log(tmp_path / name, (
            (i, k * PERIOD_NS + i * late_ns, k * PERIOD_NS,
             {"u": float(run["u"][k, i]), "y": float(run["y"][k, i])})
            for k in range(30) for i in range(2) if (k, i) not in lost
        ))  # fmt: skip

    steps = list(open_log(log("lost.mcap", 1, {(10, 1)}), two).steps)
    assert len(steps) == 30 and not any(st.gap or st.silent is not None for st in steps)
    assert steps[10].y[1] == pytest.approx((run["y"][9, 1] + run["y"][11, 1]) / 2)
    res = replay(open_log(log("late.mcap", 3_000_000, set()), two), tmp_path / "late", PAIR)
    assert res.steps == 0 and "check --tolerance" in str(res.error)


def test_a_lost_message_at_either_end_of_the_log_makes_its_agent_silent_there(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """Agent 1's message of step 0 (nothing before it to interpolate from) and agent 2's of
    the last step (nothing after it): those agents are silent at those steps (held values:
    0 before a first one, else the last), not diagnosed there, and the other agents' steps
    go on; the fill's rule keeps a flag's and a text's value before, rounds a step counter
    and fills arrays element by element."""
    from mfdiag.logs.assemble import _between

    k_n = 30
    log = _json_log(tmp_path / "ends.mcap", (
        (i, k * PERIOD_NS + i, k * PERIOD_NS, {"u": float(run["u"][k, i]),
                                                "y": float(run["y"][k, i])})
        for k in range(k_n) for i in range(3) if (k, i) not in {(0, 1), (k_n - 1, 2)}
    ))  # fmt: skip
    steps = list(open_log(log, Mapping(**AGENTS, tolerance=1e-6)).steps)
    assert len(steps) == k_n
    silent = [(st.k, np.flatnonzero(st.silent).tolist()) for st in steps if st.silent is not None]
    assert silent == [(0, [1]), (k_n - 1, [2])]
    assert (steps[0].u[1], steps[0].y[1]) == (0.0, 0.0)
    assert (steps[-1].u[2], steps[-1].y[2]) == (run["u"][k_n - 2, 2], run["y"][k_n - 2, 2])
    res = replay(open_log(log, Mapping(**AGENTS, tolerance=1e-6)), tmp_path / "t", PAIR)
    assert res.error is None and res.steps == k_n
    assert (res.metrics["unaligned_messages"], res.metrics["filled_messages"]) == (0, 0)
    assert res.metrics["silent_samples"] == 2
    est = pd.read_parquet(tmp_path / "t" / "estimates.parquet")
    off = est[~est.ready & (est.k > 0)][["k", "agent"]].values.tolist()
    assert off == [[k_n - 1, 2]]  # step 0 is MF-DSMO's first: no agent is ready there
    assert _between(True, False, 0.5, False) is True and _between("a", "b", 0.9, False) == "a"
    assert _between(4, 6, 0.4, True) == 5 and _between(4, 6, 0.25, False) == 4.5
    assert _between([0.0, 1.0], [2.0, 3.0], 0.5, False) == [1.0, 2.0]
    assert _between(None, 7.0, 0.5, False) == 7.0


def test_a_message_received_after_the_next_step_began_is_late_and_its_field_filled(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """By its own time (`--time-field t`) agent 1's message of step 10 belongs to step 10,
    but it was received after step 11's first message: it is counted as late, step 10's u
    and y of agent 1 are interpolated between steps 9 and 11, and the steps stay in order."""

    def messages() -> Iterator[tuple[int, int, int, dict[str, float]]]:
        for k in range(40):
            for i in range(3):
                if (k, i) == (10, 1):
                    continue
                t = k * PERIOD_NS + i
                yield i, t, t, {"t": k * 0.1, "u": float(run["u"][k, i]),
                                "y": float(run["y"][k, i])}  # fmt: skip
                if (k, i) == (11, 0):  # agent 1's of step 10, received now
                    yield 1, t + 1, t + 1, {"t": 1.0, "u": float(run["u"][10, 1]),
                                            "y": float(run["y"][10, 1])}  # fmt: skip

    log = _json_log(tmp_path / "late.mcap", messages())
    mapping = Mapping(**AGENTS, tolerance=1e-6, time_field="t", time_unit="s")
    source = open_log(log, mapping)
    steps = list(source.steps)
    assert [st.k for st in steps] == list(range(40)) and (source.unaligned(), source.filled()) == (
        1,
        1,
    )
    assert [st.t_ns for st in steps] == [k * PERIOD_NS for k in range(40)]
    for f in ("u", "y"):
        want = (run[f][9, 1] + run[f][11, 1]) / 2
        assert getattr(steps[10], f)[1] == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("array", [False, True])
def test_one_agent_field_holds_a_number_or_an_array_of_one(
    run: dict[str, np.ndarray], array: bool, tmp_path: Path
) -> None:
    """A fleet of one: its one u and one y field may hold the agent's number (as a field
    per agent does) or an array of one (as a field of all agents does); both replay to
    the Parquet log's diagnoses."""
    one = {k: v[:, :1] for k, v in run.items()}
    wrap = (lambda v: [v]) if array else (lambda v: v)
    log = _json_log(tmp_path / "one.mcap", (
        (0, k * PERIOD_NS, k * PERIOD_NS, {"u": wrap(float(one["u"][k, 0])),
                                            "y": wrap(float(one["y"][k, 0]))})
        for k in range(len(one["u"]))
    ))  # fmt: skip
    res = replay(open_log(log, Mapping(u=("/robot0/io:u",), y=("/robot0/io:y",), n_agents=1)),
                 tmp_path / "m", PAIR)  # fmt: skip
    assert res.error is None and res.steps == len(one["u"])
    replay(open_log(_parquet(tmp_path / "log.parquet", one)), tmp_path / "pq", PAIR)
    _same_diagnoses(tmp_path / "m", tmp_path / "pq")


def test_a_tidy_log_with_a_tolerance_aligns_and_fills_as_mcap_does(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """The same per-agent samples, each off its step's time by up to 50 µs, with lost
    samples (agent 1 at step 50, agent 2 at 120-121), as a JSON MCAP log and as a CSV with
    a time column in seconds: without a tolerance the CSV stops at once (exit 4: each row
    is a time of its own); with --tolerance both replay to the same diagnoses, with the same lost
    samples filled, the CSV's rows assembled as the MCAP's messages are."""
    lost = {(50, 1), (120, 2), (121, 2)}
    rng = np.random.default_rng(3)
    rows = [(k * PERIOD_NS + int(rng.integers(0, 50_000)), i, float(run["u"][k, i]),
             float(run["y"][k, i])) for k in range(len(run["u"])) for i in range(3)
            if (k, i) not in lost]  # fmt: skip
    rows.sort()
    log = _json_log(tmp_path / "lossy.mcap", ((i, t, t, {"u": u, "y": y}) for t, i, u, y in rows))
    csv = tmp_path / "lossy.csv"
    table = {"t": [r[0] / 1e9 for r in rows], "agent": [f"robot{r[1]}" for r in rows],
             "u": [r[2] for r in rows], "y": [r[3] for r in rows]}  # fmt: skip
    pd.DataFrame(table).to_csv(csv, index=False)
    cols = {"time_column": "t", "time_unit": "s"}
    res = replay(open_log(csv, Mapping(**cols)), tmp_path / "strict", PAIR)
    assert res.error is not None and res.error.exit_code == 4 and res.steps <= 1
    a = replay(open_log(log, Mapping(**AGENTS, tolerance=1e-4)), tmp_path / "m", PAIR)
    b = replay(open_log(csv, Mapping(**cols, tolerance=1e-4)), tmp_path / "c", PAIR)
    assert a.error is None and b.error is None and a.steps == b.steps == len(run["u"])
    for r in (a, b):
        assert (r.metrics["filled_messages"], r.metrics["unaligned_messages"]) == (3, 0)
    want, got = _diagnoses(tmp_path / "m"), _diagnoses(tmp_path / "c")
    for table in ("estimates", "alarms"):  # t_ns: the CSV's seconds, rounded
        cols_ = [c for c in want[table].columns if c != "t_ns"]
        pd.testing.assert_frame_equal(got[table][cols_], want[table][cols_])


def test_a_log_with_an_outage_calibrates_on_the_stretches_between(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """Agent 1 silent over steps 200-205 (more than MAX_WAIT: an outage) and agent 2 over
    330-339 of a 400-step log: calibrate fits the stretches 0-199 and 206-329 as runs of
    their own, bit for bit, and leaves out 340-399, shorter than the 90 steps LFD's folds
    need after its skip."""
    from mfdiag.calibrate import calibrate_logs, calibrate_monitor
    from mfdiag.logs.mapping import default_topology
    from mfdiag.pipeline.monitor import MonitorParams

    lost = {*((k, 1) for k in range(200, 206)), *((k, 2) for k in range(330, 340))}
    log = tmp_path / "outage.mcap"
    _write(log, run, fleet=False, jitter_ns=50_000, skip=frozenset(lost))
    cal, summary = calibrate_logs([log], Mapping(**AGENTS, tolerance=1e-4))
    assert (summary["gaps"], summary["steps_left_out"], summary["steps"]) == (2, 60, [200, 124])
    runs = [(run["u"][a:b], run["y"][a:b]) for a, b in ((0, 200), (206, 330))]
    want = calibrate_monitor(runs, MonitorParams(), default_topology(3))
    # and what the data were: their period (clock jitter aside) and agents (the u topics)
    assert abs(cal.lfd.period_ns - PERIOD_NS) <= 50_000 and len(cal.lfd.agents) == 3
    source = {"period_ns": cal.lfd.period_ns, "agents": cal.lfd.agents}
    assert cal == dataclasses.replace(want, lfd=dataclasses.replace(want.lfd, **source))


def test_a_tidy_log_whose_first_step_lost_a_row_needs_its_agents_named(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """With a tolerance, a CSV whose first step lost agent 0's row: the agents found there
    are two, so agent 0's next row is refused (exit 4) with the way round, naming the agents
    in the mapping; named, agent 0 is silent at the first step (nothing before it to fill
    from) and all 400 steps are diagnosed."""
    rows = [(k * PERIOD_NS + i, f"robot{i}", float(run["u"][k, i]), float(run["y"][k, i]))
            for k in range(len(run["u"])) for i in range(3) if (k, i) != (0, 0)]  # fmt: skip
    csv = tmp_path / "first.csv"
    pd.DataFrame(rows, columns=["t_ns", "agent", "u", "y"]).to_csv(csv, index=False)
    res = replay(open_log(csv, Mapping(tolerance=1e-4)), tmp_path / "a", PAIR)
    assert res.error is not None and res.error.exit_code == 4
    assert "agent 'robot0' is not one of the first step's" in str(res.error)
    assert "agents = [...]" in str(res.error)
    named = Mapping(tolerance=1e-4, agent_labels=("robot0", "robot1", "robot2"))
    res = replay(open_log(csv, named), tmp_path / "b", PAIR)
    assert res.error is None and res.steps == 400 and res.metrics["unaligned_messages"] == 0
    assert res.metrics["silent_samples"] == 1
    assert res.metrics["agent_labels"] == ["robot0", "robot1", "robot2"]
    strict = Mapping(agent_labels=("robot0", "robot1", "robot2"))  # exactly those, untolerant
    with pytest.raises(LogError, match="are not the mapping's"):
        open_log(csv, strict)


def test_a_null_or_nan_field_is_a_lost_sample_with_a_tolerance(
    run: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """Agent 1's y is NaN at step 50 and agent 2's u null at step 60 (a sensor's empty
    reading): without a tolerance that is an error (exit 4, "nan"); with one, both are
    filled as lost samples are, counted, and the rest is the log's."""

    def messages() -> Iterator[tuple[int, int, int, dict[str, float | None]]]:
        for k in range(len(run["u"])):
            for i in range(3):
                msg: dict[str, float | None] = {"u": float(run["u"][k, i]),
                                                "y": float(run["y"][k, i])}  # fmt: skip
                if (k, i) == (50, 1):
                    msg["y"] = float("nan")
                if (k, i) == (60, 2):
                    msg["u"] = None
                yield i, k * PERIOD_NS, k * PERIOD_NS, msg

    log = _json_log(tmp_path / "empty.mcap", messages())  # type: ignore[arg-type]
    res = replay(open_log(log, Mapping(**AGENTS)), tmp_path / "strict", PAIR)
    assert res.error is not None and res.error.exit_code == 4 and res.steps == 50
    steps = list(open_log(log, Mapping(**AGENTS, tolerance=1e-6)).steps)
    assert len(steps) == len(run["u"])
    assert steps[50].y[1] == pytest.approx((run["y"][49, 1] + run["y"][51, 1]) / 2, rel=1e-9)
    assert steps[60].u[2] == pytest.approx((run["u"][59, 2] + run["u"][61, 2]) / 2, rel=1e-9)
    assert steps[50].u[1] == run["u"][50, 1] and steps[60].y[2] == run["y"][60, 2]
    res = replay(open_log(log, Mapping(**AGENTS, tolerance=1e-6)), tmp_path / "t", PAIR)
    assert res.error is None and res.metrics["filled_messages"] == 2
