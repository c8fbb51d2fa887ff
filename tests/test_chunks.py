"""The MCAP reader assembles a chunk's whole steps at once (``Assembler.chunk``): the steps,
and the error that stops a damaged log where it stops, must be those of assembling the same
messages one at a time (``Assembler.message``), bit for bit, on logs that are fine and on
logs with a bad value, a lost, repeated or late message, in mfdiag's layout and in a
foreign one of a topic per agent, as JSON and as CDR (whose runs of one layout are read as
columns, ``mfdiag.logs.cdr.Decoder.columns``)."""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mfdiag.datasets.scenario import Scenario, closed_loop
from mfdiag.logs import LogError, LogWriter, Mapping, open_log
from mfdiag.logs.assemble import Assembler

STEPS = 40
Msg = tuple[str, int, bytes]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A native log of the paper's scenario with a fault, as JSON and as CDR."""
    out = tmp_path_factory.mktemp("chunks")
    sc = dataclasses.replace(Scenario.paper(), n_steps=STEPS, noise_std=0.01)
    paths = {}
    for enc in ("json", "cdr"):
        w = LogWriter(out / enc, sc.log_meta("mf-dsmc"), parquet=False, encoding=enc)
        for s in closed_loop(sc):
            w.write(s)
        w.close()
        paths[enc] = out / enc / "log.mcap"
    return paths


def test_a_cdr_log_with_a_nan_stops_where_it_did(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A non-finite u or y reaches the reader only in CDR (JSON's parser refuses NaN)."""
    from mfdiag.logs.writer import Row

    sc = dataclasses.replace(Scenario.paper(), n_steps=STEPS)
    w = LogWriter(tmp_path, sc.log_meta("mf-dsmc"), parquet=False, encoding="cdr")
    for s in closed_loop(sc):
        u = np.where(np.arange(3) == 1, np.nan, s.u) if s.k == 10 else s.u
        w.write(Row(s.k, u, s.y, s.o, s.reference, s.fault, s.faulty))
    w.close()
    assert _both_ways(tmp_path / "log.mcap", None, monkeypatch) == 10


def _one_at_a_time(self: Assembler, messages: list[tuple[int, int, bytes]]) -> Any:
    for m in messages:
        yield from self.message(*m)


def _read(path: Path, mapping: Mapping | None) -> tuple[list[Any], tuple[str, int] | None]:
    """The steps of the log, and the error that stopped them (message, exit code)."""
    steps: list[Any] = []
    try:
        for s in open_log(path, mapping).steps:
            steps.append(s)
    except LogError as exc:
        return steps, (str(exc), exc.exit_code)
    return steps, None


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and a.tobytes() == b.tobytes())  # fmt: skip
    if isinstance(a, float) and a != a:
        return isinstance(b, float) and b != b
    return type(a) is type(b) and a == b


def _both_ways(path: Path, mapping: Mapping | None, monkeypatch: pytest.MonkeyPatch) -> int:
    """Reads the log at once and one message at a time; asserts the same; the step count."""
    fast = _read(path, mapping)
    with monkeypatch.context() as m:
        m.setattr(Assembler, "chunk", _one_at_a_time)
        slow = _read(path, mapping)
    assert fast[1] == slow[1]
    assert len(fast[0]) == len(slow[0])
    for a, b in zip(fast[0], slow[0], strict=True):
        for f in a.__slots__:
            assert _same(getattr(a, f), getattr(b, f)), (a.k, f, getattr(a, f), getattr(b, f))
    return len(fast[0])


def _messages(path: Path) -> tuple[list[Msg], list[Any], list[Any], list[Any]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None
        metas = list(r.iter_metadata())
        msgs = [(ch.topic, m.log_time, m.data) for _, ch, m in r.iter_messages()]
    return msgs, metas, list(summary.schemas.values()), list(summary.channels.values())


def _write(path: Path, msgs: list[Msg], metas: list[Any], schemas: list[Any],
           topics: list[str], chunk_size: int, encoding: str = "json") -> None:  # fmt: skip
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        w.start()
        for md in metas:
            w.add_metadata(md.name, md.metadata)
        sid = [w.register_schema(s.name, s.encoding, s.data) for s in schemas]
        # each topic its own schema, in order (an mfdiag log's io and truth), else the first
        cid = {t: w.register_channel(t, encoding, sid[min(i, len(sid) - 1)])
               for i, t in enumerate(topics)}  # fmt: skip
        for topic, t, data in msgs:
            w.add_message(cid[topic], t, data, t)
        w.finish()


def _per_agent(msgs: list[Msg]) -> tuple[list[Msg], list[str], dict[str, Any]]:
    """The io messages as a topic per agent (u and y numbers), an unmapped topic beside;
    the topics and the mapping's fields."""
    out = []
    for topic, t, data in msgs:
        if topic != "/mfdiag/io":
            continue
        m = json.loads(data)
        for i in range(3):
            out.append((f"/robot{i}/io", t, json.dumps({"u": m["u"][i], "y": m["y"][i]}).encode()))
        out.append(("/other", t, b'{"note": 1}'))
    topics = [*(f"/robot{i}/io" for i in range(3)), "/other"]
    fields = {c: tuple(f"/robot{i}/io:{c}" for i in range(3)) for c in ("u", "y")}
    return out, topics, fields


def _jittered(msgs: list[Msg], seed: int) -> list[Msg]:
    """Each message's clock off by up to 0.8 ms (steps are 10 ms apart)."""
    rng = np.random.default_rng(seed)
    return [(m[0], m[1] + int(rng.integers(0, 800_000)), m[2]) for m in msgs]


def _set(field: str, index: int | None, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(m: dict[str, Any]) -> None:
        if field not in m:
            return
        if index is None or not isinstance(m[field], list):
            m[field] = value
        else:
            m[field][index] = value

    return edit


def _delete(field: str) -> Callable[[dict[str, Any]], None]:
    return lambda m: m.pop(field, None)


#: a change to one message's JSON, by what it does to the log
VALUES: dict[str, Callable[[dict[str, Any]], None]] = {
    "nan": _set("u", 0, float("nan")),
    "text": _set("y", 1, "1.5"),
    "null": _set("u", 2, None),
    "flag": _set("u", 0, True),
    "whole": _set("y", 0, 2),
    "huge": _set("y", 0, 10**30),
    "big": _set("u", 1, 1e308),
    "nested": _set("u", 0, [1.0]),
    "short": lambda m: m.update(u=m["u"][:2]) if isinstance(m.get("u"), list) else None,
    "no-y": _delete("y"),
    "k": lambda m: m.update(k=m["k"] + 1) if "k" in m else None,
    "k-float": lambda m: m.update(k=float(m["k"])) if "k" in m else None,
    "reference-text": _set("reference", None, "0.8"),
    "reference-null": _set("reference", None, None),
    "faulty-int": _set("faulty", 1, 1),
    "faulty-text": _set("faulty", 1, "yes"),
    "fault-nan": _set("fault", 0, float("nan")),
    "fault-text": _set("fault", 0, "1.5"),
}
#: a change to the messages around one
ORDER = ("lost", "repeated", "late", "same-time", "step-again", "step-back", "swapped", "not-json",
         "none")  # fmt: skip


def _damage(msgs: list[Msg], kind: str, at: int) -> list[Msg]:
    msgs = list(msgs)
    at = min(at, len(msgs) - 1)
    topic, t, data = msgs[at]
    if kind in VALUES:
        m = json.loads(data)
        VALUES[kind](m)
        msgs[at] = (topic, t, json.dumps(m).encode())
    elif kind == "lost":
        del msgs[at]
    elif kind == "repeated":
        msgs.insert(at, msgs[at])
    elif kind == "late" and at > 0:
        msgs[at] = (topic, max(msgs[at - 1][1] - 1, 0), data)
    elif kind == "same-time" and at + 1 < len(msgs):
        nxt = msgs[at + 1]
        msgs[at + 1] = (nxt[0], t, nxt[2])
    elif kind in ("step-again", "step-back") and 2 < at + 3 < len(msgs):
        k = at - at % 2  # the step's io message, then its truth message
        t_new = max(msgs[k - 1][1] - (kind == "step-back"), 0)
        msgs[k : k + 2] = [(m[0], t_new, m[2]) for m in msgs[k : k + 2]]
    elif kind == "swapped" and at + 1 < len(msgs):
        msgs[at], msgs[at + 1] = msgs[at + 1], msgs[at]
    elif kind == "not-json":
        msgs[at] = (topic, t, data[:-1])
    return msgs


def test_a_native_log_reads_the_same_at_once(
    logs: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    at_once = []
    whole = Assembler._at_once

    def spy(self: Assembler, run: list[tuple[int, int, bytes]], ids: list[int]) -> Any:
        steps = whole(self, run, ids)
        at_once.append(0 if steps is None else len(steps))
        return steps

    from mfdiag.logs.cdr import Decoder

    columns = []
    as_columns = Decoder.columns

    def column_spy(self: Decoder, messages: Any) -> Any:
        table = as_columns(self, messages)
        columns.append(table is not None)
        return table

    monkeypatch.setattr(Decoder, "columns", column_spy)
    for enc in ("json", "cdr"):
        at_once.clear()
        monkeypatch.setattr(Assembler, "_at_once", spy)
        assert _both_ways(logs[enc], None, monkeypatch) == STEPS
        assert sum(at_once) == STEPS  # every step by the fast path (one chunk)
    assert columns == [True, True]  # the CDR log's two topics, each as columns
    # with a tolerance, messages within it of their step's first: the fast path too
    msgs, metas, schemas, channels = _messages(logs["json"])
    msgs = _jittered(msgs, 0)
    _write(path := logs["json"].with_name("jitter.mcap"), msgs, metas, schemas,
           [c.topic for c in channels], 1 << 20)  # fmt: skip
    at_once.clear()
    assert _both_ways(path, Mapping(tolerance=1e-3), monkeypatch) == STEPS
    assert sum(at_once) == STEPS


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(
    kind=st.sampled_from([*VALUES, *ORDER]),
    at=st.integers(0, 2 * STEPS - 1),
    chunk=st.sampled_from([300, 1500, 1 << 20]),
    foreign=st.booleans(),
    jitter=st.booleans(),
)
def test_a_damaged_log_stops_where_it_did_one_message_at_a_time(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    kind: str, at: int, chunk: int, foreign: bool, jitter: bool,
) -> None:  # fmt: skip
    """``jitter``: each message's clock off by up to 0.8 ms, read with a 1 ms tolerance
    (the steps are 10 ms apart): a lost, null or NaN sample is then filled."""
    msgs, metas, schemas, channels = _messages(logs["json"])
    topics = [c.topic for c in channels]
    fields: dict[str, Any] = {}
    if foreign:
        (msgs, topics, fields), metas = _per_agent(msgs), []
    if jitter:
        msgs = _jittered(msgs, at)
        fields["tolerance"] = 1e-3
    path = tmp_path / f"{kind}-{at}-{chunk}-{foreign}-{jitter}.mcap"
    _write(path, _damage(msgs, kind, at), metas, schemas, topics, chunk)
    _both_ways(path, Mapping(**fields) if fields else None, monkeypatch)


@pytest.mark.parametrize("kind", ORDER)
def test_damaged_order_at_every_chunk_boundary(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    """Chunks of one to three steps: the damage falls on either side of a boundary."""
    msgs, metas, schemas, channels = _messages(logs["json"])
    for at, chunk in itertools.product(range(16, 32), (300, 450, 600, 750)):
        path = tmp_path / f"{kind}-{at}-{chunk}.mcap"
        _write(path, _damage(msgs, kind, at), metas, schemas, [c.topic for c in channels], chunk)
        _both_ways(path, None, monkeypatch)


def _cdr(kind: str) -> Callable[[bytes], bytes]:
    """A change to one CDR io message (k, u[], y[], reference) of an mfdiag log."""
    from mfdiag.logs.cdr import Encoder, compile_decoder
    from mfdiag.logs.records import IO_FIELDS, ros2msg

    decode = compile_decoder("mfdiag/msg/Io", ros2msg(IO_FIELDS).decode())
    encode = Encoder(IO_FIELDS)
    assert decode is not None

    def edit(data: bytes) -> bytes:
        if kind == "cut":
            return data[:-3]
        if kind == "xcdr2":
            return b"\x00\x07" + data[2:]
        m = decode(data)
        if kind == "short":
            m["u"] = m["u"][:2]
        elif kind == "long":
            m["y"] = np.append(m["y"], 1.0)
        elif kind == "nan":
            m["y"] = np.where(np.arange(3) == 2, np.nan, m["y"])
        elif kind == "k":
            m["k"] += 1
        return encode(m)

    return edit


@pytest.mark.parametrize("kind", ["short", "long", "nan", "k", "cut", "xcdr2", "none"])
def test_damaged_cdr_stops_where_it_did_one_message_at_a_time(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    """A CDR run of one layout is read as columns; a message of another layout (a sequence
    of another length, another encapsulation) or cut short sends the run back."""
    msgs, metas, schemas, channels = _messages(logs["cdr"])
    assert [c.topic for c in channels] == ["/mfdiag/io", "/mfdiag/truth"]
    edit = _cdr(kind)
    stops = set()
    for at, chunk in itertools.product((0, 12, 20, 38), (600, 1 << 20)):
        damaged = [(t, k, edit(d) if i == at else d) for i, (t, k, d) in enumerate(msgs)]
        path = tmp_path / f"{kind}-{at}-{chunk}.mcap"
        _write(path, damaged, metas, schemas, ["/mfdiag/io", "/mfdiag/truth"], chunk, "cdr")
        stops.add(_both_ways(path, None, monkeypatch))
    assert (stops == {STEPS}) == (kind == "none")  # the damage is seen


@pytest.mark.parametrize("field", ["header.frame_id", "header", "header.stamp.sec", "u[0]"])
def test_a_ros2_field_that_is_not_a_number_is_the_same_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, field: str
) -> None:
    """A mapping onto a text, a message, a whole number or an element of a number: CDR
    columns give what each message gives, an error (at the same step) or the same steps."""
    from test_ros2 import _write as write_ros2

    from mfdiag.datasets.scenario import simulate

    r = simulate(dataclasses.replace(Scenario.paper(), n_steps=STEPS))
    write_ros2(tmp_path / "ros.mcap", {"u": r.u, "y": r.y}, fleet=False)
    mapping = Mapping(u=(f"/robot0/io:{field}", "/robot1/io:u", "/robot2/io:u"),
                      y=tuple(f"/robot{i}/io:y" for i in range(3)))  # fmt: skip
    steps = _both_ways(tmp_path / "ros.mcap", mapping, monkeypatch)
    assert steps == (STEPS if field == "header.stamp.sec" else 0)


@pytest.mark.parametrize("kind", ["nan", "text", "k", "lost", "late", "step-again", "none"])
def test_a_chunk_read_in_slices_reads_the_same(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    """A chunk's whole steps go AT_ONCE at a time (memory bounded whatever the chunk's
    size): damage in any slice, or at a slice's edge, stops the log where it did."""
    from mfdiag.logs import assemble

    monkeypatch.setattr(assemble, "AT_ONCE", 3)
    msgs, metas, schemas, channels = _messages(logs["json"])
    for at in range(12, 26):
        path = tmp_path / f"{kind}-{at}.mcap"
        _write(path, _damage(msgs, kind, at), metas, schemas, [c.topic for c in channels],
               1 << 20)  # fmt: skip
        _both_ways(path, None, monkeypatch)


@pytest.mark.parametrize("kind", ["lost", "null", "nan", "late", "repeated", "none"])
@pytest.mark.parametrize("foreign", [False, True])
def test_with_a_tolerance_a_lost_sample_after_a_run_is_filled_alike(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str,
    foreign: bool,
) -> None:  # fmt: skip
    """Under a tolerance a step missing a sample waits for it and is filled, from the last
    step of the run assembled at once (what it kept of that step) and the next one; a step
    with half its fields lost is filled only if a step just before had them all."""
    msgs, metas, schemas, channels = _messages(logs["json"])
    topics, fields = [c.topic for c in channels], {}
    if foreign:
        (msgs, topics, fields), metas = _per_agent(msgs), []
    msgs = _jittered(msgs, 1)
    for at in (40, 41, 42):  # the messages of step 20 (and 21) or robots'
        path = tmp_path / f"{kind}-{at}.mcap"
        _write(path, _damage(msgs, kind, at), metas, schemas, topics, 1 << 20)
        assert _both_ways(path, Mapping(**fields, tolerance=1e-3), monkeypatch) > 0


def test_a_tolerance_of_half_the_period_is_the_same_error(
    logs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Steps 10 ms apart, a tolerance of 6 ms: steps would merge (refused at step 1), in
    a chunk or at a chunk's first step (chunk sizes that end one after step 0)."""
    msgs, metas, schemas, channels = _messages(logs["json"])
    for chunk in [*range(120, 420, 20), 1 << 20]:
        path = tmp_path / f"log-{chunk}.mcap"
        _write(path, msgs, metas, schemas, [c.topic for c in channels], chunk)
        assert _both_ways(path, Mapping(tolerance=6e-3), monkeypatch) == 1


def test_a_nan_reference_under_a_tolerance_is_filled_alike(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A CDR number that is NaN (the reference) is a lost sample under a tolerance, filled
    from the step before: the last of a run assembled at once (AT_ONCE = 5: steps 5-9),
    as its message gave it (a Python number, not numpy's)."""
    from mfdiag.logs import assemble
    from mfdiag.logs.writer import Row

    monkeypatch.setattr(assemble, "AT_ONCE", 5)
    sc = dataclasses.replace(Scenario.paper(), n_steps=STEPS)
    w = LogWriter(tmp_path, sc.log_meta("mf-dsmc"), parquet=False, encoding="cdr")
    for s in closed_loop(sc):
        ref = float("nan") if s.k == 10 else s.reference
        w.write(Row(s.k, s.u, s.y, s.o, ref, s.fault, s.faulty))
    w.close()
    assert _both_ways(tmp_path / "log.mcap", Mapping(tolerance=1e-3), monkeypatch) == STEPS


def test_a_nan_truth_of_a_robot_under_a_tolerance_is_filled_alike(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A robot's own CDR numbers (a topic per robot, its true fault mapped per robot): a
    NaN among them is a lost sample under a tolerance, as a NaN reference is."""
    from mcap_ros2.writer import Writer

    from mfdiag.datasets.scenario import simulate
    from mfdiag.logs import assemble

    monkeypatch.setattr(assemble, "AT_ONCE", 5)
    r = simulate(dataclasses.replace(Scenario.paper(), n_steps=STEPS))
    path = tmp_path / "ros.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20)
        schema = w.register_msgdef("fleet_msgs/State", "float64 u\nfloat64 y\nfloat64 f\nbool on\n")
        for k in range(STEPS):
            for i in range(3):
                fault = float("nan") if (k, i) == (10, 1) else float(r.fault[k, i])
                msg = {"u": float(r.u[k, i]), "y": float(r.y[k, i]), "f": fault,
                       "on": bool(r.faulty[k, i])}  # fmt: skip
                w.write_message(f"/robot{i}/s", schema, msg, log_time=k * 10**7 + 1000 * i)
        w.finish()
    spec = {c: tuple(f"/robot{i}/s:{c if c in 'uy' else f}" for i in range(3))
            for c, f in (("u", "u"), ("y", "y"), ("fault", "f"), ("faulty", "on"))}  # fmt: skip
    assert _both_ways(path, Mapping(**spec, tolerance=1e-3), monkeypatch) == STEPS


def test_the_checks_see_every_kind_of_damage(logs: dict[str, Path], tmp_path: Path) -> None:
    """The damage the test above draws is damage to the reader (or, for the values it
    takes, none): each kind, in step 10's io message, stops the native log or reads on."""
    msgs, metas, schemas, channels = _messages(logs["json"])
    topics = [c.topic for c in channels]
    stops, errors = {}, {}
    for kind in [*VALUES, *ORDER]:
        # step 10's truth message (the step's last), or its io message (its first)
        at = 21 if kind.startswith("fault") or kind == "same-time" else 20
        path = tmp_path / f"{kind}.mcap"
        _write(path, _damage(msgs, kind, at), metas, schemas, topics, 1500)
        steps, error = _read(path, None)
        stops[kind] = len(steps) if error is not None else None
        errors[kind] = error
    # a flag or a whole number for a number, a number for a flag, as numpy reads them
    reads_on = {"flag", "whole", "huge", "big", "k-float", "reference-null", "faulty-int",
                "fault-nan", "none", "swapped"}  # fmt: skip
    assert {k for k, v in stops.items() if v is None} == reads_on
    assert {k: v for k, v in stops.items() if v not in (None, 9, 10, 11)} == {}  # near step 10
    # a text flag is refused (it had read as faulty, whatever it said)
    assert errors["faulty-text"] is not None
    assert "faulty must be flags (true/false or 0/1)" in errors["faulty-text"][0]
    # and a text fault (numpy would read "1.5" as 1.5)
    assert "unreadable (fault ['1.5'" in errors["fault-text"][0]
