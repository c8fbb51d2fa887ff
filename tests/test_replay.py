"""Logs and replay: equivalence of the three paths, damaged logs, mappings, follow, Ctrl-C."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from mfdiag._config import ConfigError
from mfdiag.datasets.scenario import Scenario, closed_loop
from mfdiag.exits import EXIT_BAD_INPUT, EXIT_DAMAGED_LOG
from mfdiag.logs import (
    LogError,
    LogStep,
    LogWriter,
    Mapping,
    open_log,
)
from mfdiag.pipeline.monitor import Monitor, MonitorParams
from mfdiag.replay import engine
from mfdiag.replay.engine import ReplayOptions, replay
from mfdiag.replay.outputs import OFF_DELAY, DiagnosisWriter

CHUNK = 2048  # small chunks: a cut log keeps many complete ones


@pytest.fixture(scope="module")
def logdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("log")
    w = LogWriter(out, Scenario.paper().log_meta("mf-dsmc"), chunk_size=CHUNK, batch_steps=64)
    for s in closed_loop(Scenario.paper()):
        w.write(s)
    w.close()
    return out


#: the paper's pair (``mfdiag replay`` defaults to LFD); these tests pin its figures
PAPER = ReplayOptions(detector="mf-dsmo", estimator="mf-dfosme")


@pytest.fixture(scope="module")
def full(logdir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, pd.DataFrame]:
    out = tmp_path_factory.mktemp("full")
    res = replay(open_log(logdir / "log.mcap"), out, PAPER)
    assert res.error is None and res.steps == 400
    return _read(out)


def _read(out: Path) -> dict[str, pd.DataFrame]:
    return {
        "estimates": pd.read_parquet(out / "estimates.parquet"),
        "alarms": pd.read_parquet(out / "alarms.parquet"),
        "metrics": json.loads((out / "metrics.json").read_text()),
    }


def _live() -> dict[str, np.ndarray]:
    """The monitor run inside the simulation loop, step by step as the loop produces data."""
    sc = Scenario.paper()
    mon = Monitor(MonitorParams(), sc.topology)
    rows = {"residual": [], "threshold": [], "alarm": [], "fault_estimate": []}
    for s in closed_loop(sc):
        r = mon.step(s.k, s.u, s.y)
        rows["residual"].append(r.residual)
        rows["threshold"].append(np.full(3, r.threshold))
        rows["alarm"].append(r.alarm)
        rows["fault_estimate"].append(r.fault_estimate)
    return {k: np.concatenate(v) for k, v in rows.items()}


# ----- equivalence ----------------------------------------------------------------------
def test_live_mcap_parquet_bit_identical(logdir: Path, full: dict, tmp_path: Path) -> None:
    live = _live()
    replay(open_log(logdir / "log.parquet"), tmp_path, PAPER)
    pq_out = _read(tmp_path)
    for col, want in live.items():
        assert np.array_equal(full["estimates"][col].to_numpy(), want), col
        assert np.array_equal(pq_out["estimates"][col].to_numpy(), want), col
    pd.testing.assert_frame_equal(full["alarms"], pq_out["alarms"])
    m1, m2 = dict(full["metrics"]), dict(pq_out["metrics"])
    assert m1.pop("log") != m2.pop("log")
    assert m1 == m2


def test_log_holds_the_simulation(logdir: Path) -> None:
    steps = list(closed_loop(Scenario.paper()))
    for path in (logdir / "log.mcap", logdir / "log.parquet"):
        src = open_log(path)
        assert src.metadata["scenario"] == Scenario.paper().to_dict()
        assert src.metadata["reach"] == "1.0"  # the default reach, resolved (D14)
        got = list(src.steps)
        assert len(got) == 400
        for g, s in zip(got, steps, strict=True):
            assert g.k == s.k and g.t_ns == s.k * 10_000_000
            assert np.array_equal(g.u, s.u) and np.array_equal(g.y, s.y)
            assert g.reference == s.reference
            assert np.array_equal(g.fault, s.fault) and np.array_equal(g.faulty, s.faulty)
            assert np.array_equal(g.output, s.o)


def test_mcap_layout_opens_with_the_mcap_reader(logdir: Path) -> None:
    with open(logdir / "log.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert {c.topic for c in summary.channels.values()} == {"/mfdiag/io", "/mfdiag/truth"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["mfdiag"]["scenario"])["fault"]["onset"] == 151
        _, _, msg = next(reader.iter_messages(topics=["/mfdiag/io"]))
        assert json.loads(msg.data)["k"] == 0 and msg.log_time == 0


def test_metrics_agree_with_reproduce(full: dict) -> None:
    from mfdiag.reproduce import reproduce

    table = reproduce().table
    m = full["metrics"]
    det = m["methods"]["mf-dsmo"]
    assert det["first_alarm_step"] == table["detection"]["first_alarm_step"] == [162, 151, 151]
    assert m["methods"]["mf-dfosme"]["estimation_rmse"] == pytest.approx(
        table["estimation_rmse"]["mf_dfosme"], abs=1e-5
    )
    assert m["tracking_rmse"] == pytest.approx(table["tracking_rmse"]["mf_dsmc"], abs=1e-5)
    # 5 alarms at k <= 3 (start-up) are the only healthy-sample alarms: 5 / (150 * 3)
    assert det["false_alarm_rate"] == pytest.approx(5 / 450, abs=1e-6)
    assert det["detection_delay_steps_per_agent"] == [11.0, 0.0, 0.0]


def test_alarm_events_and_foxglove_log(full: dict, logdir: Path, tmp_path: Path) -> None:
    est, alarms = full["estimates"], full["alarms"]
    # every change of an agent's alarm flag is one event, and nothing else is
    flags = est.pivot(index="k", columns="agent", values="alarm").to_numpy()
    changes = np.diff(np.vstack([np.zeros(3, bool), flags]).astype(int), axis=0)
    assert len(alarms) == int(np.abs(changes).sum())
    assert set(alarms["event"]) == {"raised", "cleared"}
    replay(open_log(logdir / "log.mcap"), tmp_path, PAPER)
    with open(tmp_path / "diagnosis.mcap", "rb") as f:
        reader = make_reader(f)
        logs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/mfdiag/alarms"])]
        diag = [m for _, _, m in reader.iter_messages(topics=["/mfdiag/diagnosis"])]
    assert len(diag) == 400
    # Foxglove shows a message's sequence: it is the step k
    assert [m.sequence for m in diag] == [json.loads(m.data)["k"] for m in diag]
    assert logs[0]["level"] == 3 and "raised" in logs[0]["message"]
    # one raised/cleared pair per alarm episode, not a message per crossing
    assert [_event(log) for log in logs] == _episodes(flags, OFF_DELAY)
    assert len(logs) < len(alarms)


def _event(log: dict) -> tuple[int, int, bool]:
    words = log["message"].split()  # "agent 2: alarm raised at k=151, ..."
    return int(words[1].rstrip(":")), int(words[5].strip("k=,")), words[3] == "raised"


def _episodes(flags: np.ndarray, off: int) -> list[tuple[int, int, bool]]:
    """(agent, k, raised) of every episode edge, by the definition in docs/files.md: an
    episode opens at a raise outside an episode and clears at its last flip to off once
    the alarm has then stayed off ``off`` steps (said at that step), ordered by that step."""
    said: list[tuple[int, int, int, bool]] = []  # (step said, agent, k, raised)
    for a in range(flags.shape[1]):
        on, off_since = False, None
        for k, f in enumerate(flags[:, a]):
            if f and not on:
                on = True
                said.append((k, a, k, True))
            if f:
                off_since = None
            elif on and off_since is None:
                off_since = k
            if on and off_since is not None and k - off_since + 1 == off:
                on = False
                said.append((k, a, off_since, False))
    return [(a, k, raised) for _, a, k, raised in sorted(said)]


@pytest.mark.parametrize("n", [4, 60])
def test_alarm_episodes_do_not_depend_on_blocks(tmp_path: Path, n: int) -> None:
    """Flickering alarms written in one block or in blocks of 7 steps: the same
    foxglove.Log messages, each at the step it is said (60 agents: many clears pending
    at once, looked at oldest first)."""
    rng = np.random.default_rng(3)
    m = 120
    alarm = rng.random((m, n)) < np.linspace(0.05, 0.6, n)
    b = {"k": np.arange(m), "t_ns": np.arange(m) * 10, "threshold": np.ones(m),
         "ready": np.ones(m, bool), "residual": rng.normal(size=(m, n)), "alarm": alarm,
         "fault_estimate": np.zeros((m, n))}  # fmt: skip
    got = []
    for size in (m, 7):
        w = DiagnosisWriter(tmp_path / str(size), n, "lfd", {})
        for i in range(0, m, size):
            w.write({key: v[i : i + size] for key, v in b.items()})
        w.close()
        with open(tmp_path / str(size) / "diagnosis.mcap", "rb") as f:
            got.append([(json.loads(msg.data), msg.log_time) for _, _, msg in
                        make_reader(f).iter_messages(topics=["/mfdiag/alarms"])])  # fmt: skip
    assert got[0] == got[1]
    assert [_event(log) for log, _ in got[0]] == _episodes(alarm, OFF_DELAY)
    # a clear is said at the step its alarm has been off OFF_DELAY steps
    for log, t in got[0]:
        _, k, raised = _event(log)
        assert t == 10 * (k if raised else k + OFF_DELAY - 1)


@pytest.mark.parametrize("size", [40, 3])
def test_an_alarm_holds_across_samples_not_diagnosed(tmp_path: Path, size: int) -> None:
    """Agent 1 alarmed from step 2, silent over steps 5-9 (muted: alarm false there),
    alarmed again when back and clear from step 13; agent 2 alarmed from step 20 over a
    restart of every agent (steps 22-25 not ready), off from the first ready step. The
    events are those of the diagnosed samples alone, in one block or in blocks of 3: no
    "cleared" at a silence or a restart, no second "raised" after it."""
    m, n = 40, 3
    alarm = np.zeros((m, n), bool)
    alarm[2:13, 1] = True
    alarm[20:22, 2] = True
    muted = np.zeros((m, n), bool)
    muted[5:10, 1] = True
    alarm[muted] = False
    ready = np.ones(m, bool)
    ready[22:26] = False
    b = {"k": np.arange(m), "t_ns": np.arange(m) * 10, "threshold": np.ones(m),
         "ready": ready, "residual": np.where(alarm, 2.0, 0.1), "alarm": alarm,
         "fault_estimate": np.zeros((m, n)), "muted": muted, "silent": muted.copy()}  # fmt: skip
    w = DiagnosisWriter(tmp_path, n, "lfd", {})
    for i in range(0, m, size):
        w.write({key: v[i : i + size] for key, v in b.items()})
    w.close()
    ev = pd.read_parquet(tmp_path / "alarms.parquet")
    assert list(zip(ev.k, ev.agent, ev.event, strict=True)) == [
        (2, 1, "raised"), (13, 1, "cleared"), (20, 2, "raised"), (26, 2, "cleared")
    ]  # fmt: skip
    with open(tmp_path / "diagnosis.mcap", "rb") as f:
        logs = [json.loads(msg.data)["message"] for _, _, msg in
                make_reader(f).iter_messages(topics=["/mfdiag/alarms"])]  # fmt: skip
    assert sum("alarm raised" in t for t in logs) == 2  # one episode each
    assert sum("silent from" in t for t in logs) == sum("back at" in t for t in logs) == 1


def test_diagnosis_messages_are_json_of_the_rows(tmp_path: Path) -> None:
    """Each diagnosis.mcap message is the JSON of its step's rows as lists (the writer
    hands orjson the arrays, not lists): the same bytes, so every double reads back."""
    from mfdiag.logs.records import dump_message

    rng = np.random.default_rng(5)
    m, n = 9, 5
    res = rng.normal(size=(m, n)) * 10.0 ** rng.integers(-300, 300, (m, n))
    res[0] = [0.0, -0.0, 5e-324, 1.7976931348623157e308, 0.1]
    alarm = rng.random((m, n)) < 0.5
    b = {"k": np.arange(m), "t_ns": np.arange(m) * 10, "threshold": rng.random(m),
         "ready": rng.random(m) < 0.5, "residual": res, "alarm": alarm,
         "fault_estimate": np.where(alarm, res, 0.0)}  # fmt: skip
    w = DiagnosisWriter(tmp_path, n, "lfd", {})
    w.write(b)
    w.close()
    with open(tmp_path / "diagnosis.mcap", "rb") as f:
        data = [msg.data for _, _, msg in
                make_reader(f).iter_messages(topics=["/mfdiag/diagnosis"])]  # fmt: skip
    assert len(data) == m
    for i, got in enumerate(data):
        row = {"k": i, "residual": res[i].tolist(), "threshold": float(b["threshold"][i]),
               "alarm": alarm[i].tolist(), "fault_estimate": b["fault_estimate"][i].tolist(),
               "ready": bool(b["ready"][i])}  # fmt: skip
        assert got == dump_message(row)
        assert json.loads(got)["residual"] == res[i].tolist()


def test_samples_not_diagnosed_count_in_no_figure() -> None:
    """Agent 1's samples of steps 10-19 muted (silent): detection, estimation, tracking and
    the envelope leave them out, and count every other sample as without them (estimation
    and tracking every step, detection the ready ones)."""
    from mfdiag.replay.engine import _score_rows
    from mfdiag.replay.metrics import StreamScore

    rng = np.random.default_rng(0)
    b, n = 40, 3
    k, ready = np.arange(b), np.arange(b) >= 5
    alarm, faulty = rng.random((b, n)) < 0.3, rng.random((b, n)) < 0.5
    est, fault, out = (rng.normal(size=(b, n)) for _ in range(3))
    ref = rng.normal(size=b)
    muted = np.zeros((b, n), bool)
    muted[10:20, 1] = True
    got = StreamScore(n)
    _score_rows(got, True, 0, k, alarm, ready, est, out, ref, fault, faulty, out, out, muted)
    keep = ~muted
    assert got.estimation_rmse() == pytest.approx(np.sqrt(((est - fault) ** 2)[keep].mean()))
    assert got.tracking_rmse() == pytest.approx(np.sqrt(((out - ref[:, None]) ** 2)[keep].mean()))
    r = ready[:, None] & keep
    det = got.detection()
    assert det["false_alarm_rate"] == pytest.approx(
        (alarm & ~faulty & r).sum() / (~faulty & r).sum(), abs=1e-6
    )
    assert det["missed_detection_rate"] == pytest.approx(
        (faulty & ~alarm & r).sum() / (faulty & r).sum(), abs=1e-6
    )


def test_start_end_window(logdir: Path, tmp_path: Path) -> None:
    res = replay(
        open_log(logdir / "log.mcap"),
        tmp_path,
        ReplayOptions(start=100, end=200, detector="mf-dsmo", estimator="mf-dfosme"),
    )
    est = pd.read_parquet(tmp_path / "estimates.parquet")
    assert res.steps == 100 and est["k"].min() == 100 and est["k"].max() == 199
    # the monitor starts fresh at the window: its first sample is not ready
    assert not est[est.k == 100]["ready"].any() and est[est.k == 101]["ready"].all()


# ----- damaged logs ---------------------------------------------------------------------
def _chunks(path: Path) -> list[tuple[int, int, int]]:
    """(start offset, end offset, last log time) of every chunk."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [
        (c.chunk_start_offset, c.chunk_start_offset + c.chunk_length, c.message_end_time)
        for c in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    ]


def _data_end(path: Path) -> int:
    """Where the data section ends: the footer's summary_start, after the data-end record."""
    data = path.read_bytes()
    footer = data[-8 - 20 : -8]
    return int.from_bytes(footer[:8], "little")


@pytest.mark.parametrize("frac", np.linspace(0.0, 1.0, 41).tolist())
def test_cut_mcap_keeps_every_complete_chunk(
    logdir: Path, full: dict, tmp_path: Path, frac: float
) -> None:
    data = (logdir / "log.mcap").read_bytes()
    chunks = _chunks(logdir / "log.mcap")
    first, data_end = chunks[0][0], _data_end(logdir / "log.mcap")
    cut = int(first + frac * (data_end + 20 - first))  # up to just past the data section
    cut_log = tmp_path / "cut.mcap"
    cut_log.write_bytes(data[:cut])
    res = replay(open_log(cut_log), tmp_path / "out", PAPER)
    complete = [c for c in chunks if c[1] <= cut]
    if cut >= data_end:  # the data-end record is whole: the log is whole
        assert res.error is None and res.steps == 400
        return
    assert res.error is not None and res.error.exit_code == EXIT_DAMAGED_LOG
    assert str(cut_log) in str(res.error) and "\n" not in str(res.error)
    t_end = complete[-1][2] if complete else -1
    before = sum(1 for k in range(400) if k * 10_000_000 < t_end)
    at_end = sum(1 for k in range(400) if k * 10_000_000 <= t_end)
    assert before <= res.steps <= at_end
    got = _read(tmp_path / "out")
    want = full["estimates"][full["estimates"].k < res.steps].reset_index(drop=True)
    pd.testing.assert_frame_equal(got["estimates"], want)
    want_alarms = full["alarms"][full["alarms"].k < res.steps].reset_index(drop=True)
    pd.testing.assert_frame_equal(got["alarms"], want_alarms)
    assert got["metrics"]["complete"] is False and got["metrics"]["steps"] == res.steps


@pytest.mark.parametrize("chunk_no", [0, 3, 10, 25])
@pytest.mark.parametrize("where", [0.1, 0.5, 0.9])
def test_corrupt_chunk_stops_at_that_chunk(
    logdir: Path, full: dict, tmp_path: Path, chunk_no: int, where: float
) -> None:
    data = bytearray((logdir / "log.mcap").read_bytes())
    chunks = _chunks(logdir / "log.mcap")
    start, end, _ = chunks[chunk_no]
    # the compressed payload: after opcode, length, 3 u64, crc, the compression string, length
    comp_len = int.from_bytes(data[start + 9 + 28 : start + 9 + 32], "little")
    payload = start + 9 + 32 + comp_len + 8
    pos = payload + int(where * (end - payload - 1))
    data[pos] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    res = replay(open_log(bad), tmp_path / "out", PAPER)
    assert res.error is not None and res.error.exit_code == EXIT_DAMAGED_LOG
    assert f"byte {start}" in str(res.error)
    t_prev = chunks[chunk_no - 1][2] if chunk_no else -1
    assert res.steps <= sum(1 for k in range(400) if k * 10_000_000 <= t_prev)
    assert res.steps >= sum(1 for k in range(400) if k * 10_000_000 < t_prev)


def _write_parquet(df: pd.DataFrame, path: Path, like: Path) -> None:
    """Write ``df`` with the schema and metadata of the mfdiag log ``like``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pq.read_schema(like)
    pq.write_table(pa.table({c: df[c].to_numpy() for c in schema.names}, schema=schema), path)


@pytest.mark.parametrize(
    ("damage", "step", "words"),
    [
        ("swap", 200, "out of order"),
        ("repeat", 120, "rows for 3 agents"),
        ("drop", 300, "rows for 3 agents"),
        ("nan", 250, "NaN, infinite or not a number"),
        ("agent", 50, "not the log's"),
    ],
)
def test_damaged_parquet_rows(
    logdir: Path, full: dict, tmp_path: Path, damage: str, step: int, words: str
) -> None:
    df = pd.read_parquet(logdir / "log.parquet")
    rows = df.index[df.k == step]
    if damage == "swap":
        nxt = df.index[df.k == step + 1]
        df = pd.concat([df.iloc[: rows[0]], df.loc[nxt], df.loc[rows], df.iloc[nxt[-1] + 1 :]])
    elif damage == "repeat":
        df = pd.concat([df.iloc[: rows[-1] + 1], df.loc[rows], df.iloc[rows[-1] + 1 :]])
    elif damage == "drop":
        df = df.drop(index=rows[1])
    elif damage == "nan":
        df.loc[rows[2], "y"] = np.nan
    else:
        df.loc[rows[0], "agent"] = 7
    bad = tmp_path / "bad.parquet"
    _write_parquet(df, bad, logdir / "log.parquet")
    res = replay(open_log(bad), tmp_path / "out", PAPER)
    assert res.error is not None and res.error.exit_code == EXIT_DAMAGED_LOG
    assert words in str(res.error) and f"step {step}" in str(res.error)
    assert res.steps == step
    got = pd.read_parquet(tmp_path / "out" / "estimates.parquet")
    want = full["estimates"][full["estimates"].k < step].reset_index(drop=True)
    pd.testing.assert_frame_equal(got, want)


def _foreign_mcap(path: Path, steps: list, *, hook=None, faulty: bool = False) -> None:
    """The paper log in another layout: one topic per agent, {"u": .., "y": ..} each (and
    whether the agent is faulty, with ``faulty``)."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=CHUNK)
        w.start()
        sid = w.register_schema("Agent", "jsonschema", b"{}")
        ch = [w.register_channel(f"/robot{i}/state", "json", sid) for i in range(3)]
        for s in steps:
            for i in range(3):
                msg = {"state": {"u": float(s.u[i]), "y": [float(s.y[i])]}}
                if faulty:
                    msg["faulty"] = bool(s.faulty[i])
                t = s.k * 10_000_000
                if hook is not None:
                    msg, t = hook(s.k, i, msg, t)
                if msg is not None:
                    w.add_message(ch[i], t, json.dumps(msg).encode(), t)
        w.finish()


FOREIGN = Mapping(
    u=tuple(f"/robot{i}/state:state.u" for i in range(3)),
    y=tuple(f"/robot{i}/state:state.y[0]" for i in range(3)),
)


def test_foreign_mcap_with_mapping_matches_native(full: dict, tmp_path: Path) -> None:
    log = tmp_path / "foreign.mcap"
    _foreign_mcap(log, list(closed_loop(Scenario.paper())))
    src = open_log(log, FOREIGN)  # the default topology is the paper's for N = 3
    res = replay(src, tmp_path / "out", PAPER)
    assert res.error is None and res.steps == 400
    got = pd.read_parquet(tmp_path / "out" / "estimates.parquet")
    cols = ["k", "residual", "alarm", "fault_estimate"]
    pd.testing.assert_frame_equal(got[cols], full["estimates"][cols])
    assert res.metrics["has_truth"] is False and res.metrics["tracking_rmse"] is None


def test_foreign_mcap_with_faulty_alone_scores_detection(full: dict, tmp_path: Path) -> None:
    """A mapping with the faulty flags but no true fault scores detection as the native
    log does, and leaves the estimation figures out rather than scoring garbage."""
    log = tmp_path / "foreign.mcap"
    _foreign_mcap(log, list(closed_loop(Scenario.paper())), faulty=True)
    mapping = dataclasses.replace(
        FOREIGN, faulty=tuple(f"/robot{i}/state:faulty" for i in range(3))
    )
    res = replay(open_log(log, mapping), tmp_path / "out", PAPER)
    assert res.error is None and res.metrics["has_truth"] is True
    got, native = res.metrics["methods"], full["metrics"]["methods"]
    assert got["mf-dsmo"] == native["mf-dsmo"]
    assert got["mf-dfosme"]["estimation_rmse"] is None
    assert native["mf-dfosme"]["estimation_rmse"] is not None


@pytest.mark.parametrize(
    ("hook_kind", "step", "words"),
    [
        ("back", 120, "goes back"),
        ("repeat", 60, "repeats"),
        ("missing", 70, "missing samples /robot1/state:state.u"),
        ("nan", 80, "is nan"),
        ("string", 40, "expected a number"),
    ],
)
def test_damaged_foreign_mcap(tmp_path: Path, hook_kind: str, step: int, words: str) -> None:
    def hook(k: int, i: int, msg: dict, t: int) -> tuple[dict | None, int]:
        if k == step and i == 1:
            if hook_kind == "back":
                return msg, t - 1_000_000_000  # into an earlier chunk
            if hook_kind == "repeat":
                return msg, t - 10_000_000
            if hook_kind == "missing":
                return None, t
            if hook_kind == "nan":
                msg["state"]["y"] = [float("nan")]
            if hook_kind == "string":
                msg["state"]["u"] = "oops"
        return msg, t

    log = tmp_path / "bad.mcap"
    _foreign_mcap(log, list(closed_loop(Scenario.paper()))[:150], hook=hook)
    res = replay(open_log(log, FOREIGN), tmp_path / "out", PAPER)
    assert res.error is not None and words in str(res.error), str(res.error)
    # the damaged step is never diagnosed; a message that goes back is found when its chunk
    # is sorted by log time, before that chunk's earlier steps are replayed
    assert res.steps == step if hook_kind != "back" else step - 5 <= res.steps <= step
    assert len(pd.read_parquet(tmp_path / "out" / "estimates.parquet")) == 3 * res.steps


def test_unusable_inputs_fail_before_replay(tmp_path: Path, logdir: Path) -> None:
    (tmp_path / "x.txt").write_text("hello")
    (tmp_path / "short.parquet").write_bytes((logdir / "log.parquet").read_bytes()[:500])
    cases = [
        (tmp_path / "missing.mcap", None, "no such file"),
        (tmp_path / "x.txt", None, "not an MCAP, Parquet or .csv file"),
        (tmp_path / "short.parquet", None, "cannot read as parquet"),
        # a fleet field whose topic has no message to count the agents from
        (logdir / "log.mcap", Mapping(u=("/nope:u",), y=("/nope:y",)), "--agents"),
        (logdir / "log.parquet", Mapping(u_column="cmd"), "no column 'cmd'"),
    ]
    for path, mapping, words in cases:
        with pytest.raises(LogError, match=words) as err:
            open_log(path, mapping)
        assert err.value.exit_code == EXIT_BAD_INPUT and "\n" not in str(err.value)


def test_csv_log_matches_parquet(logdir: Path, full: dict, tmp_path: Path) -> None:
    df = pd.read_parquet(logdir / "log.parquet")
    csv = tmp_path / "log.csv"
    df[["t_ns", "agent", "u", "y", "reference"]].rename(columns={"t_ns": "t"}).assign(
        t=lambda d: d.t / 1e9
    ).to_csv(csv, index=False)
    src = open_log(csv, Mapping(time_column="t", time_unit="s"))
    res = replay(src, tmp_path / "out", PAPER)
    assert res.error is None and res.steps == 400
    got = pd.read_parquet(tmp_path / "out" / "estimates.parquet")
    np.testing.assert_allclose(got["residual"], full["estimates"]["residual"], atol=1e-12)
    assert (got["alarm"] == full["estimates"]["alarm"]).all()


@pytest.mark.parametrize("kind", ["parquet", "csv"])
def test_steps_straddling_reads_replay_the_same(
    logdir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    """Record batches of 7 rows, CSV blocks of 200 bytes: most steps of 3 agents straddle
    two reads (the reader carries the last time's rows over), and the replay is the one
    of whole reads, step for step."""
    from mfdiag.logs import tidy

    path, mapping = logdir / "log.parquet", None
    if kind == "csv":
        path, mapping = tmp_path / "log.csv", Mapping(time_column="t", time_unit="s")
        df = pd.read_parquet(logdir / "log.parquet")
        df[["t_ns", "agent", "u", "y"]].rename(columns={"t_ns": "t"}).assign(
            t=lambda d: d.t / 1e9
        ).to_csv(path, index=False)
    whole = replay(open_log(path, mapping), tmp_path / "whole", PAPER)
    monkeypatch.setattr(tidy, "BATCH_ROWS", 7)
    monkeypatch.setattr(tidy, "CSV_BLOCK", 200)
    cut = replay(open_log(path, mapping), tmp_path / "cut", PAPER)
    assert cut.error is None and cut.steps == whole.steps == 400
    assert cut.metrics == whole.metrics
    for name in ("estimates", "alarms"):
        pd.testing.assert_frame_equal(
            _read(tmp_path / "cut")[name], _read(tmp_path / "whole")[name]
        )


# ----- follow, Ctrl-C, pacing -----------------------------------------------------------
def test_follow_a_growing_log(full: dict, tmp_path: Path) -> None:
    sc = Scenario.paper()
    live = tmp_path / "live"

    def write() -> None:
        w = LogWriter(live, sc.log_meta("mf-dsmc"), live=True)
        for s in closed_loop(sc):
            w.write(s)
            if s.k % 50 == 0:
                time.sleep(0.02)
        w.close()

    writer = threading.Thread(target=write)
    writer.start()  # replay waits for the file to appear, then for its data
    res = replay(open_log(live / "log.mcap", follow=True, poll=0.005), tmp_path / "out", PAPER)
    writer.join()
    assert res.error is None and res.steps == 400
    got = pd.read_parquet(tmp_path / "out" / "estimates.parquet")
    pd.testing.assert_frame_equal(got, full["estimates"])


def test_ctrl_c_leaves_finished_outputs(logdir: Path, full: dict, tmp_path: Path) -> None:
    src = open_log(logdir / "log.mcap")

    def interrupted(steps: Iterator[LogStep]) -> Iterator[LogStep]:
        for s in steps:
            if s.k == 222:
                raise KeyboardInterrupt
            yield s

    src = dataclasses.replace(src, steps=interrupted(src.steps))
    res = replay(src, tmp_path, PAPER)
    assert res.interrupted and res.steps == 222
    got = _read(tmp_path)
    want = full["estimates"][full["estimates"].k < 222].reset_index(drop=True)
    pd.testing.assert_frame_equal(got["estimates"], want)
    assert got["metrics"]["stopped_by"] == "interrupted"
    assert not list(tmp_path.glob("*.tmp"))


def test_pacing_follows_log_time_without_drift(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = [100.0]
    sleeps: list[float] = []

    def sleep(s: float) -> None:
        sleeps.append(s)
        clock[0] += s + 0.003  # every sleep overshoots by 3 ms

    monkeypatch.setattr(engine.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(engine.time, "sleep", sleep)
    pacer = engine._Pacer(rate=2.0)
    for k in range(11):
        pacer.wait(k * 10_000_000)  # 10 ms of log time: 5 ms of wall time at 2x
    # targets are 5 ms apart from the first step; overshoot is absorbed, not accumulated
    assert clock[0] == pytest.approx(100.0 + 0.050 + 0.003, abs=1e-9)
    assert sleeps[0] == pytest.approx(0.005) and sleeps[1] == pytest.approx(0.002)


def test_flipped_parquet_byte_is_damage_not_a_result(logdir: Path, tmp_path: Path) -> None:
    """mfdiag writes page CRCs and checks them on read: a bit flipped anywhere in the data
    pages of log.parquet is exit 4 with one line, never a diagnosis of changed numbers
    (before, most such flips gave exit 0 and moved the first alarms)."""
    src = logdir / "log.parquet"
    data = src.read_bytes()
    footer = int.from_bytes(data[-8:-4], "little")
    pages_end = len(data) - 8 - footer
    rng = np.random.default_rng(1)
    for i, pos in enumerate(rng.integers(4, pages_end, 12)):
        flipped = bytearray(data)
        flipped[pos] ^= 1 << int(rng.integers(0, 8))
        bad = tmp_path / f"flip{i}.parquet"
        bad.write_bytes(bytes(flipped))
        err: LogError | None
        try:  # a flip in the first batch is found when the log is opened
            err = replay(open_log(bad), tmp_path / f"out{i}", PAPER).error
        except LogError as exc:
            err = exc
        assert err is not None and err.exit_code == EXIT_DAMAGED_LOG, (i, pos)
        assert str(bad) in str(err) and "\n" not in str(err)


def test_text_agent_labels_in_natural_order(tmp_path: Path) -> None:
    """robot1, robot2, robot10: agent i is the i-th robot, not the i-th string (robot10
    sorted before robot2 and took its topology row)."""
    labels = ["robot10", "robot2", "robot1"]  # as a foreign log may list them
    rows = [
        {"t": k * 0.1, "agent": a, "u": 0.0, "y": float(a.removeprefix("robot")) + k}
        for k in range(5)
        for a in labels
    ]
    csv = tmp_path / "fleet.csv"
    pd.DataFrame(rows).to_csv(csv, index=False)
    src = open_log(csv, Mapping(time_column="t", time_unit="s"))
    ys = [step.y.tolist() for step in src.steps]
    assert ys[0] == [1.0, 2.0, 10.0] and ys[4] == [5.0, 6.0, 14.0]


def test_nothing_diagnosed_is_an_error_and_defaults_are_said(logdir: Path, tmp_path: Path) -> None:
    """--start past the end diagnoses nothing: exit 3, not a success with 0 steps; a log
    without a topology says in metrics.json that the default one was used."""
    opts = dataclasses.replace(PAPER, start=10_000)
    res = replay(open_log(logdir / "log.mcap"), tmp_path / "late", opts)
    assert res.error is not None and res.error.exit_code == EXIT_BAD_INPUT
    assert "no step to diagnose" in str(res.error) and not res.metrics["complete"]
    assert res.metrics["topology"] == "log"
    csv = tmp_path / "log.csv"
    pd.read_parquet(logdir / "log.parquet", columns=["t_ns", "agent", "u", "y"]).to_csv(
        csv, index=False
    )
    res = replay(open_log(csv), tmp_path / "csv", PAPER)
    assert res.error is None and res.metrics["topology"] == "default"


def test_csv_cut_inside_its_last_row_is_damage(logdir: Path, full: dict, tmp_path: Path) -> None:
    """A CSV cut inside a row: its number is never read short (0.8 for 0.8345); every step
    before it is diagnosed as from the whole log, then exit 4 says where it was cut."""
    df = pd.read_parquet(logdir / "log.parquet", columns=["t_ns", "agent", "u", "y"])
    whole = tmp_path / "log.csv"
    df.to_csv(whole, index=False)
    data = whole.read_bytes()
    last_row = data.rstrip(b"\n").rfind(b"\n") + 1
    cut = tmp_path / "cut.csv"
    cut.write_bytes(data[: last_row + 12])  # inside the last row's y
    res = replay(open_log(cut), tmp_path / "out", PAPER)
    assert res.error is not None and res.error.exit_code == EXIT_DAMAGED_LOG
    assert "cut inside its last row" in str(res.error) and "\n" not in str(res.error)
    assert res.steps == 399 and not res.metrics["complete"]
    got = pd.read_parquet(tmp_path / "out" / "estimates.parquet")
    ref = full["estimates"][full["estimates"]["k"] < 399]
    np.testing.assert_allclose(got["residual"], ref["residual"], atol=1e-12)


def test_flipped_metadata_byte_is_damage(logdir: Path, tmp_path: Path) -> None:
    """The MCAP metadata record has no CRC of its own; its digest covers the scenario and
    the topology, so a byte changed in them is exit 4, never a replay on a changed graph
    (before: exit 0, agent 2's first alarm 151 -> 188)."""
    data = (logdir / "log.mcap").read_bytes()
    start = data.find(b"topology")
    assert start > 0
    for i, off in enumerate(range(start, start + 120, 10)):
        flipped = bytearray(data)
        flipped[off] ^= 0x01
        bad = tmp_path / f"m{i}.mcap"
        bad.write_bytes(bytes(flipped))
        err: LogError | None
        try:
            err = replay(open_log(bad), tmp_path / f"o{i}", PAPER).error
        except LogError as exc:
            err = exc
        assert err is not None and err.exit_code in (EXIT_BAD_INPUT, EXIT_DAMAGED_LOG), off
        assert "\n" not in str(err)


@pytest.mark.parametrize("opcode", [0x00, 0x05, 0x07, 0xFF])
def test_damaged_chunk_opcode_is_never_skipped(logdir: Path, tmp_path: Path, opcode: int) -> None:
    """A chunk whose opcode byte is damaged must not be skipped silently (MCAP lets readers
    skip unknown records; mfdiag writes none, so in its logs it is damage): exit 4 for the
    first, a middle and the last chunk (before: the first gave exit 0 with 0 steps)."""
    data = (logdir / "log.mcap").read_bytes()
    chunks = _chunks(logdir / "log.mcap")
    for idx in (0, len(chunks) // 2, len(chunks) - 1):
        damaged = bytearray(data)
        damaged[chunks[idx][0]] = opcode
        bad = tmp_path / f"c{idx}.mcap"
        bad.write_bytes(bytes(damaged))
        res = replay(open_log(bad), tmp_path / f"o{idx}", PAPER)
        assert res.error is not None and res.error.exit_code == EXIT_DAMAGED_LOG, idx
        assert not res.metrics["complete"] and res.steps < 400


def test_bad_fields_and_options_are_one_line_errors(logdir: Path, tmp_path: Path) -> None:
    """A text value in a number column stops at its step (exit 4); an index that is not a
    number in --u, and a --rate whose sleeps cannot be represented, are refused up front
    (before: tracebacks)."""
    df = pd.read_parquet(logdir / "log.parquet", columns=["t_ns", "agent", "u", "y"])
    df["y"] = df["y"].astype(str)
    df.loc[df.index[df.index // 3 == 7][1], "y"] = "abc"  # step 7, agent 1
    csv = tmp_path / "text.csv"
    df.to_csv(csv, index=False)
    res = replay(open_log(csv), tmp_path / "o", PAPER)
    assert res.error is not None and res.error.exit_code == EXIT_DAMAGED_LOG
    assert res.steps == 7 and "not a number" in str(res.error)
    with pytest.raises(LogError, match="whole number") as err:
        open_log(logdir / "log.mcap", Mapping(u=("/mfdiag/io:u[x]",), y=("/mfdiag/io:y[x]",),
                                              n_agents=3))  # fmt: skip
    assert err.value.exit_code == EXIT_BAD_INPUT
    with pytest.raises(ValueError, match="multiple of log time"):
        ReplayOptions(rate=1e-300)


def test_non_finite_diagnosis_is_an_error(logdir: Path, tmp_path: Path) -> None:
    """Outputs in absurd units overflow a stage: the replay stops with one line at that
    step (exit 3), never writes inf or NaN as a diagnosis, and metrics.json stays JSON."""
    df = pd.read_parquet(logdir / "log.parquet", columns=["t_ns", "agent", "u", "y"])
    df["y"] *= 1e306
    csv = tmp_path / "huge.csv"
    df.to_csv(csv, index=False)
    for det, est in (("kf", "kf"), ("lfd", "lfd")):
        opts = ReplayOptions(detector=det, estimator=est)
        res = replay(open_log(csv), tmp_path / det, opts)
        assert res.error is not None and res.error.exit_code == EXIT_BAD_INPUT, det
        assert "\n" not in str(res.error) and not res.metrics["complete"]
        text = (tmp_path / det / "metrics.json").read_text()
        assert "NaN" not in text and "Infinity" not in text and json.loads(text)
        got = pd.read_parquet(tmp_path / det / "estimates.parquet")
        assert np.isfinite(got[["residual", "fault_estimate"]].to_numpy()).all()


def test_mapping_hints_for_common_mistakes(logdir: Path, tmp_path: Path) -> None:
    """A fleet field given as one string is one field (it was split into characters); rows
    sorted by agent instead of time get a hint to sort them."""
    f = tmp_path / "m.toml"
    f.write_text('[mcap]\nu = "/fleet:u"\ny = "/fleet:y"\n')
    m = Mapping.load(f)
    assert m.u == ("/fleet:u",) and m.y == ("/fleet:y",)
    f.write_text("[mcap]\nu = 3\n")
    with pytest.raises(ConfigError, match="TOPIC:FIELD"):
        Mapping.load(f)
    df = pd.read_parquet(logdir / "log.parquet", columns=["t_ns", "agent", "u", "y"])
    csv = tmp_path / "by_agent.csv"
    df.sort_values(["agent", "t_ns"]).to_csv(csv, index=False)
    res = replay(open_log(csv), tmp_path / "o", PAPER)
    assert res.error is not None and "sort the rows by time" in str(res.error)
    assert "\n" not in str(res.error)


def test_users_own_truth_columns_are_scored(logdir: Path, full: dict, tmp_path: Path) -> None:
    """A foreign table with its own truth columns, named by the mapping, gets the same
    metrics as mfdiag's own log of the same data; a faulty column alone scores detection."""
    df = pd.read_parquet(logdir / "log.parquet")
    csv = tmp_path / "own.csv"
    df[["t_ns", "agent", "u", "y", "true_fault", "faulty"]].rename(
        columns={"true_fault": "f_true", "faulty": "is_bad"}
    ).to_csv(csv, index=False)
    own = replay(open_log(csv, Mapping(fault_column="f_true", faulty_column="is_bad")),
                 tmp_path / "own", PAPER)  # fmt: skip
    assert own.error is None and own.metrics["has_truth"]
    ref = full["metrics"]["methods"]
    for method in ("mf-dsmo", "mf-dfosme"):
        for key, value in ref[method].items():
            if key != "tracking_rmse":
                assert own.metrics["methods"][method][key] == pytest.approx(value), key
    flags = replay(open_log(csv, Mapping(faulty_column="is_bad")), tmp_path / "flags", PAPER)
    assert flags.metrics["methods"]["mf-dsmo"] == own.metrics["methods"]["mf-dsmo"]
    assert flags.metrics["methods"]["mf-dfosme"]["estimation_rmse"] is None
    with pytest.raises(LogError, match="needs a faulty column"):
        open_log(csv, Mapping(fault_column="f_true"))
    # a text flag ("no" would read as faulty) or a null is an error at its step or row,
    # read as one step at a time or row by row (with a tolerance)
    text = df[["t_ns", "agent", "u", "y", "faulty"]].rename(columns={"faulty": "is_bad"})
    text["is_bad"] = np.where(text["is_bad"], "true", "1.0").astype(object)  # flags as text
    text.to_csv(csv, index=False)
    flags_text = replay(open_log(csv, Mapping(faulty_column="is_bad")), tmp_path / "t", PAPER)
    assert flags_text.error is None  # (every step faulty, so no false alarms to count)
    text["is_bad"] = np.where(df["faulty"], "true", "false").astype(object)
    text.to_csv(csv, index=False)
    flags_text = replay(open_log(csv, Mapping(faulty_column="is_bad")), tmp_path / "t", PAPER)
    assert flags_text.metrics["methods"]["mf-dsmo"] == own.metrics["methods"]["mf-dsmo"]
    for bad, shown in (("no", "'no'"), ("", "None")):  # an empty field: a null
        text.loc[300, "is_bad"] = bad
        text.to_csv(csv, index=False)
        for tol in (0.0, 1e-3):
            got = replay(open_log(csv, Mapping(faulty_column="is_bad", tolerance=tol)),
                         tmp_path / "text", PAPER)  # fmt: skip
            assert got.error is not None and "faulty must be flags" in str(got.error)
            assert str(csv) in str(got.error) and shown in str(got.error)
            assert ("step 100 at row 300" if not tol else "row 300") in str(got.error)
    # a word where a number belongs: an error at its row, not a traceback (the reference),
    # a fault "not known" (NaN) or, with a tolerance, a lost sample filled (u)
    for col, mapping in (("reference", {}), ("f_true", {"fault_column": "f_true"}),
                         ("u", {"tolerance": 1e-3})):  # fmt: skip
        words = df[["t_ns", "agent", "u", "y", "reference", "true_fault", "faulty"]].rename(
            columns={"true_fault": "f_true", "faulty": "is_bad"}
        )
        words[col] = words[col].astype(object)
        words.loc[300, col] = "oops"
        words.to_csv(csv, index=False)
        got = replay(open_log(csv, Mapping(faulty_column="is_bad", **mapping)),
                     tmp_path / "words", PAPER)  # fmt: skip
        assert got.error is not None and got.steps == 100, col
        kind = {"f_true": "fault"}.get(col, col)
        assert f"row 300: {kind} is 'oops', not a number" in str(got.error)


def test_a_csv_separated_by_semicolons_or_tabs(logdir: Path, tmp_path: Path) -> None:
    """A CSV whose header has no comma but a semicolon or a tab is read with that separator
    (as Excel writes it in many locales): the same diagnoses as the comma-separated file;
    a decimal comma is then a number mfdiag cannot read, an error at its row."""
    df = pd.read_parquet(logdir / "log.parquet", columns=["t_ns", "agent", "u", "y"])
    got = {}
    for name, sep in (("comma", ","), ("semicolon", ";"), ("tab", "\t")):
        df.to_csv(tmp_path / f"{name}.csv", sep=sep, index=False)
        res = replay(open_log(tmp_path / f"{name}.csv"), tmp_path / name)
        assert res.error is None and res.steps == 400, name
        got[name] = pd.read_parquet(tmp_path / name / "estimates.parquet")
    for name in ("semicolon", "tab"):
        pd.testing.assert_frame_equal(got[name], got["comma"])
    euro = df.astype({"u": str})
    euro["u"] = euro["u"].str.replace(".", ",", regex=False)
    euro.to_csv(tmp_path / "euro.csv", sep=";", index=False)
    res = replay(open_log(tmp_path / "euro.csv"), tmp_path / "euro")
    assert res.error is not None and "row 0: u is '0,0', not a number" in str(res.error)


def test_csv_topology_files(logdir: Path, full: dict, tmp_path: Path) -> None:
    """--topology as CSV: an edge list under a header, or an adjacency matrix; the paper's
    graph either way replays exactly as the log's own topology."""
    from mfdiag.pipeline.topology import Topology

    edges = tmp_path / "edges.csv"
    edges.write_text("source,target\n0,1\n0,2\n1,0\n1,2\n2,0\n2,1\n")
    matrix = tmp_path / "matrix.csv"
    matrix.write_text("0,1,1\n1,0,1\n1,1,0\n")
    paper = Topology.paper()
    for f in (edges, matrix):
        topo = Topology.from_csv(str(f), (0,))
        np.testing.assert_array_equal(topo.adjacency.toarray(), paper.adjacency.toarray())
        np.testing.assert_array_equal(topo.pinning, paper.pinning)
        res = replay(open_log(logdir / "log.mcap", Mapping(topology=topo)), tmp_path / f.stem,
                     PAPER)  # fmt: skip
        assert res.metrics["topology"] == "mapping"
        got = pd.read_parquet(tmp_path / f.stem / "estimates.parquet")
        np.testing.assert_array_equal(got["residual"], full["estimates"]["residual"])
    # the agents by label: an edge list of names and --pinned west, read against the
    # log's labels (a tidy log of robots west, mid, east: agent i is the i-th given)
    named = tmp_path / "named.csv"
    named.write_text("source,target\nwest,mid\nwest,east\nmid,west\nmid,east\neast,west\n"
                     "east,mid\n")  # fmt: skip
    log = pd.read_parquet(logdir / "log.parquet", columns=["t_ns", "agent", "u", "y"])
    log["agent"] = np.array(["west", "mid", "east"])[log["agent"]]
    tidy = tmp_path / "robots.parquet"
    log.to_parquet(tidy)
    order = ("west", "mid", "east")
    for pinned in (("west",), ("0",)):
        m = Mapping(agent_labels=order, topology_csv=(str(named), pinned))
        res = replay(open_log(tidy, m), tmp_path / "named", PAPER)
        assert res.error is None and res.metrics["agent_labels"] == list(order)
        got = pd.read_parquet(tmp_path / "named" / "estimates.parquet")
        np.testing.assert_array_equal(got["residual"], full["estimates"]["residual"])
    with pytest.raises(LogError, match="no agent 'north': the log's agents are west, mid, east"):
        open_log(tidy, Mapping(agent_labels=order, topology_csv=(str(named), ("north",))))
    bad = tmp_path / "bad.csv"
    bad.write_text("0,1\n1,0\n2,2\n")  # 3 rows of 2 numbers, no header
    with pytest.raises(ConfigError, match="not a square adjacency matrix"):
        Topology.from_csv(str(bad))


def test_topic_typo_names_the_topics_of_the_log(logdir: Path, tmp_path: Path) -> None:
    """A mapped topic that is not in the log says so and lists the log's topics (it read
    as "... is 'None'")."""
    m = Mapping(u=("/mfdiag/iox:u",), y=("/mfdiag/io:y",), n_agents=3)
    res = replay(open_log(logdir / "log.mcap", m), tmp_path / "o", PAPER)
    assert res.error is not None and res.error.exit_code == EXIT_BAD_INPUT
    assert "no topic '/mfdiag/iox'" in str(res.error) and "/mfdiag/io," in str(res.error)


def test_fleet_field_infers_the_number_of_agents(logdir: Path, full: dict, tmp_path: Path) -> None:
    """One fleet field of arrays: N comes from its first message (--agents was required)."""
    m = Mapping(u=("/mfdiag/io:u",), y=("/mfdiag/io:y",))
    src = open_log(logdir / "log.mcap", m)
    assert src.n_agents == 3
    res = replay(src, tmp_path / "o", PAPER)
    assert res.error is None and res.steps == 400


def test_follow_gives_up_on_a_log_that_stops_growing(logdir: Path, tmp_path: Path) -> None:
    """--follow with --idle-timeout: a log whose writer died (it stopped growing before its
    end) stops the replay after that long with exit 4; it used to wait forever."""
    data = (logdir / "log.mcap").read_bytes()
    cut = tmp_path / "stalled.mcap"
    cut.write_bytes(data[: len(data) // 2])
    t0 = time.monotonic()
    res = replay(open_log(cut, follow=True, poll=0.01, idle=0.3), tmp_path / "o", PAPER)
    assert time.monotonic() - t0 < 20
    assert res.error is not None and res.error.exit_code == EXIT_DAMAGED_LOG
    assert "has not grown for 0.3 s" in str(res.error) and 0 < res.steps < 400


def test_a_graph_too_large_to_build_is_refused_before_allocating(tmp_path: Path) -> None:
    """Metadata declaring a random graph of 200,000 agents: replay used to allocate 37 GiB
    before its first step; now exit 3 with one line, before any allocation."""
    from typer.testing import CliRunner

    from mfdiag.cli import app
    from mfdiag.logs import LogMeta, Row

    table = Scenario.paper().to_dict()
    table["topology"] = {"preset": "random", "n": 200_000}
    w = LogWriter(tmp_path / "huge", LogMeta(table, "mf-dsmc", 0, 100_000_000, 3))
    z = np.zeros(3)
    for k in range(5):
        w.write(Row(k, z, z, z, 0.0, z, np.zeros(3, dtype=bool)))
    w.close()
    res = CliRunner().invoke(app, ["replay", str(tmp_path / "huge" / "log.mcap"), "--out",
                                   str(tmp_path / "o")])  # fmt: skip
    assert res.exit_code == 3 and "200000 agents" in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_string_labels_on_a_12_ring_diagnose_as_integer_labels(tmp_path: Path) -> None:
    """robot0 … robot11 on a 12-ring (a bias on robot10): the same diagnoses, bit for bit,
    as the integer labels 0 … 11; the outputs keep the labels (metrics.json)."""
    from mfdiag.datasets.scenario import simulate

    sc = Scenario.from_dict({
        "name": "ring12", "topology": {"preset": "ring", "n": 12}, "o0": [0.0] * 12,
        "noise_std": 0.01, "seed": 4, "mf_dsmc": {"reach": 0.7},
        "fault": {"kind": "bias", "agents": [10], "onset": 151, "magnitude": 0.1},
    })  # fmt: skip
    topo = sc.topology
    run = simulate(sc)
    k, n = run.y.shape
    frame = pd.DataFrame({"t": np.repeat(np.arange(k), n) * 0.1, "agent": np.tile(np.arange(n), k),
                          "u": run.u.ravel(), "y": run.y.ravel()})  # fmt: skip
    ints, text = tmp_path / "ints.csv", tmp_path / "text.csv"
    frame.to_csv(ints, index=False)
    frame.assign(agent="robot" + frame["agent"].astype(str)).sample(frac=1.0, random_state=1)\
        .sort_values("t", kind="stable").to_csv(text, index=False)  # fmt: skip
    outs = {}
    for name, path in (("ints", ints), ("text", text)):
        res = replay(open_log(path, Mapping(time_column="t", time_unit="s", topology=topo)),
                     tmp_path / name, PAPER)  # fmt: skip
        assert res.error is None
        outs[name] = (_read(tmp_path / name), res.metrics)
    for table in ("estimates", "alarms"):
        pd.testing.assert_frame_equal(outs["ints"][0][table], outs["text"][0][table])
    assert outs["text"][1]["agent_labels"] == [f"robot{i}" for i in range(12)]
    assert outs["ints"][1]["agent_labels"] == [str(i) for i in range(12)]


def test_mapping_agents_list_orders_the_agents(tmp_path: Path) -> None:
    """agents = [...] in a mapping: agent i is the i-th label listed; labels that are not
    the log's are exit 3, naming both."""
    rows = [{"t": k, "agent": a, "u": 0.0, "y": {"east": 1.0, "west": 2.0}[a] + k}
            for k in range(4) for a in ("west", "east")]  # fmt: skip
    csv = tmp_path / "two.csv"
    pd.DataFrame(rows).to_csv(csv, index=False)
    (tmp_path / "m.toml").write_text(
        'agents = ["west", "east"]\n[columns]\ntime = "t"\ntime_unit = "s"\n'
    )
    src = open_log(csv, Mapping.load(tmp_path / "m.toml"))
    assert next(iter(src.steps)).y.tolist() == [2.0, 1.0] and src.labels == ("west", "east")
    (tmp_path / "bad.toml").write_text(
        'agents = ["west", "north"]\n[columns]\ntime = "t"\ntime_unit = "s"\n'
    )
    with pytest.raises(LogError, match="not the mapping's") as err:
        open_log(csv, Mapping.load(tmp_path / "bad.toml"))
    assert err.value.exit_code == EXIT_BAD_INPUT


def test_diagnose_equals_replay_on_the_same_data(logdir: Path, tmp_path: Path) -> None:
    """mfdiag.diagnose(frame) returns the rows of estimates.parquet of `mfdiag replay` on
    the same data, bit for bit, for LFD and for the paper's pair."""
    import mfdiag
    from mfdiag.pipeline.topology import Topology

    frame = pd.read_parquet(logdir / "log.parquet", columns=["t_ns", "agent", "u", "y"])
    frame = frame.rename(columns={"t_ns": "time", "agent": "robot"})
    topo = Topology.paper()
    for det, est in (("lfd", "lfd"), ("mf-dsmo", "mf-dfosme")):
        got = mfdiag.diagnose(frame, topology=topo, detector=det, estimator=est,
                              columns={"time": "time", "agent": "robot"})  # fmt: skip
        opts = ReplayOptions(detector=det, estimator=est)
        res = replay(open_log(logdir / "log.parquet"), tmp_path / det, opts)
        assert res.error is None
        pd.testing.assert_frame_equal(got, pd.read_parquet(tmp_path / det / "estimates.parquet"))
    with pytest.raises(ValueError, match="no column 'u'"):
        mfdiag.diagnose(frame.drop(columns="u"), columns={"time": "time", "agent": "robot"})
    with pytest.raises(ValueError, match="detector must be one of"):
        mfdiag.diagnose(frame, detector="nope", columns={"time": "time", "agent": "robot"})


def test_parquet_reader_memory_does_not_grow_with_the_log(tmp_path: Path) -> None:
    """Reading a Parquet log holds about one row group's data, not the file's: pyarrow's
    peak allocation reading a log of 24 row groups is within 1.5x that of a log of 4 (8.8 MB
    both; with pyarrow's default pre_buffer, 44.6 MB against 13.5 MB)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    n, group = 3, 65_536
    rng = np.random.default_rng(0)

    def peak(groups: int) -> int:
        steps = groups * group // n
        k = np.repeat(np.arange(steps, dtype=np.int64), n)
        path = tmp_path / f"log{groups}.parquet"
        pq.write_table(pa.table({"t_ns": k * 10_000_000, "agent": np.tile(np.arange(n), steps),
                                 "u": rng.normal(size=n * steps), "y": rng.normal(size=n * steps)}),
                       path, row_group_size=group)  # fmt: skip
        top, i = 0, 0
        for i, _ in enumerate(open_log(path).steps):
            if i % 1000 == 0:
                top = max(top, pa.total_allocated_bytes())
        assert i == steps - 1
        return top

    small, large = peak(4), peak(24)
    assert large < 1.5 * small, (small, large)


def _blocks(n: int, rows: int, count: int) -> list[dict[str, np.ndarray]]:
    """Blocks as a replay hands them to its writer; with four or more, the fourth with muted
    and silent samples and the sixth with an array that is not C-contiguous."""
    rng = np.random.default_rng(3)
    out = []
    for i in range(count):
        k = np.arange(i * rows, (i + 1) * rows, dtype=np.int64)
        out.append({
            "k": k, "t_ns": k * 10_000_000, "threshold": rng.random(rows) + 0.5,
            "ready": k > 2, "residual": rng.standard_normal((rows, n)),
            "alarm": rng.random((rows, n)) > 0.6, "fault_estimate": rng.standard_normal((rows, n)),
        })  # fmt: skip
    if count > 5:
        out[3]["muted"] = out[3]["silent"] = rng.random((rows, n)) > 0.7
        out[5]["residual"] = np.asfortranarray(out[5]["residual"])
    return out


@pytest.mark.parametrize("encoding", ["json", "cdr"])
def test_the_background_writer_writes_the_bytes_of_the_foreground_one(
    tmp_path: Path, encoding: str
) -> None:
    """Seven blocks through the background writer's bounded queue (two in flight) give,
    file for file, the bytes of the writer in this process; an error in the child comes
    back from close() as an OSError naming it."""
    from mfdiag.replay.outputs import DIAGNOSIS_FILES, BackgroundWriter

    n, rows, meta = 4, 6, {"mfdiag_version": "test"}
    blocks = _blocks(n, rows, 7)
    fg = DiagnosisWriter(tmp_path / "fg", n, "lfd", meta, encoding)
    bg = BackgroundWriter(tmp_path / "bg", n, "lfd", meta, encoding, depth=2)
    for b in blocks:
        fg.write(b)
        bg.write(b)
    fg.close()
    bg.close()
    for name in DIAGNOSIS_FILES:
        assert (tmp_path / "bg" / name).read_bytes() == (tmp_path / "fg" / name).read_bytes()
    w = BackgroundWriter(tmp_path / "bad", n, "lfd", meta, depth=2)
    w.write({**blocks[0], "alarm": blocks[0]["alarm"][:, :2]})  # the child's writer fails on it
    with pytest.raises(OSError, match="alarm expected length"):
        w.close()


def test_a_stop_while_the_outputs_open_leaves_none(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stop landing while the diagnosis writer opens its files (the second Parquet file
    here, the first already created) leaves no .tmp file behind."""
    import pyarrow.parquet as pq

    real, opened = pq.ParquetWriter, []

    def second_stops(*args: object, **kwargs: object) -> object:
        opened.append(args[0])
        if len(opened) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(pq, "ParquetWriter", second_stops)
    with pytest.raises(KeyboardInterrupt):
        DiagnosisWriter(tmp_path, 3, "lfd", {"mfdiag_version": "test"})
    assert len(opened) == 2 and list(tmp_path.iterdir()) == []
