"""mfdiag's numpy CDR decoder and encoder against mcap-ros2-support, the maintained one:
the same values on every primitive type, nested and array kind, in both byte orders; the
same bytes written; and an mfdiag log written as CDR replays to the JSON log's diagnoses."""

from __future__ import annotations

import dataclasses
import json
import struct
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_ros2 import TIME  # std_msgs/Header and builtin_interfaces/Time

from mfdiag.logs.cdr import Encoder, compile_decoder
from mfdiag.logs.records import IO_FIELDS, TRUTH_FIELDS, ros2msg

RICH = (
    """std_msgs/Header header
bool flag
byte b
char c
int8 i8
uint8 u8
int16 i16
uint16 u16
int32 i32
uint32 u32
int64 i64
uint64 u64
float32 f32
float64 f64
string s
string<=10 bounded_s
float64[] seq
float32[3] fixed
int16[<=4] bounded
bool[] flags
uint8[] raw
int64[] longs
string[] names
geometry/Point[] points
geometry/Point origin
Empty nothing
int32 CONST=5
float64 with_default 1.5
"""
    + TIME.rstrip("\n")
    + """
================================================================================
MSG: geometry/Point
float64 x
float64 y
float64 z
================================================================================
MSG: pkg/Empty
"""
)
NAME = "pkg/msg/Rich"


def _message(rng: np.random.Generator, n: int) -> dict[str, Any]:
    """A message of RICH; ``n`` sets the sequences' lengths (0: all empty)."""
    f = lambda: float(rng.normal())  # noqa: E731
    return {
        "header": {"stamp": {"sec": int(rng.integers(-5, 5)), "nanosec": 7}, "frame_id": "a" * n},
        "flag": bool(n % 2), "b": 200, "c": -3, "i8": -100, "u8": 250, "i16": -30000,
        "u16": 60000, "i32": -(2**31), "u32": 2**32 - 1, "i64": -(2**63), "u64": 2**64 - 1,
        "f32": 0.5, "f64": f(), "s": "é" * n, "bounded_s": "",
        "seq": [f() for _ in range(n)], "fixed": [0.25, -1.0, 3.0],
        "bounded": [1, -2, 3][: min(n, 3)], "flags": [bool(i % 2) for i in range(n)],
        "raw": bytes(range(n)), "longs": [int(x) for x in rng.integers(-9, 9, n)],
        "names": ["x" * i for i in range(n)],
        "points": [{"x": f(), "y": f(), "z": f()} for _ in range(n)],
        "origin": {"x": f(), "y": f(), "z": f()}, "nothing": {}, "with_default": f(),
    }  # fmt: skip


def _plain(v: Any) -> Any:
    """A decoded value as plain Python: mcap-ros2-support's message objects, and our
    dicts and numpy arrays, alike."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, bytes):
        return list(v)
    if isinstance(v, list):
        return [_plain(x) for x in v]
    if hasattr(v, "__slots__"):
        return {k: _plain(getattr(v, k)) for k in v.__slots__}
    return v


def _encode(msg: dict[str, Any], little: bool, text: str = RICH) -> bytes:
    """The message (of the schema ``text``) written by mcap-ros2-support's own CDR writer,
    in either byte order."""
    from mcap_ros2._cdr import CdrWriter, EncapsulationKind
    from mcap_ros2._dynamic import _for_each_msgdef, _write_complex_type

    defs: dict[str, Any] = {}
    _for_each_msgdef(NAME, text, lambda full, short, d: defs.update({full: d, short: d}))
    out = BytesIO()
    kind = EncapsulationKind.CDR_LE if little else EncapsulationKind.CDR_BE
    top = defs[NAME]
    _write_complex_type(top.msg_name, top.fields, defs, msg, CdrWriter(out, kind))
    return out.getvalue()


@pytest.mark.parametrize("little", [True, False])
def test_decoder_reads_what_mcap_ros2_reads(little: bool) -> None:
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    schema = Schema(id=1, name=NAME, encoding="ros2msg", data=RICH.encode())
    theirs = DecoderFactory().decoder_for("cdr", schema)
    ours = compile_decoder(NAME, RICH)
    assert theirs is not None and ours is not None
    rng = np.random.default_rng(3)
    for n in (0, 1, 2, 3, 5):  # lengths that leave every alignment case
        data = _encode(_message(rng, n), little)
        assert data[1] == (1 if little else 0)
        got, want = _plain(ours(data)), _plain(theirs(data))
        want.pop("structure_needs_at_least_one_member", None)
        want["nothing"].pop("structure_needs_at_least_one_member", None)
        assert got == want
        assert type(ours(data)["seq"]) is np.ndarray  # an array of numbers: numpy


def test_damaged_message_is_an_error_not_garbage() -> None:
    ours = compile_decoder(NAME, RICH)
    assert ours is not None
    data = _encode(_message(np.random.default_rng(0), 3), True)
    for cut in (2, 10, len(data) // 2, len(data) - 1):
        with pytest.raises((ValueError, struct.error)):
            ours(data[:cut])


def test_other_encapsulations_are_refused() -> None:
    """XCDR2 aligns 8-byte values to 4 and a parameter list has another layout: read as
    plain CDR their numbers would be wrong, so they are an error."""
    ours = compile_decoder(NAME, RICH)
    assert ours is not None
    data = _encode(_message(np.random.default_rng(0), 3), True)
    for kind, name in ((b"\x00\x07", "XCDR2"), (b"\x00\x03", "PL_CDR_LE"),
                       (b"\x01\x00", "not a known CDR")):  # fmt: skip
        with pytest.raises(ValueError, match=name):
            ours(kind + data[2:])


#: RICH without its arrays of strings and of messages, which have no columns
FLAT = RICH.replace("string[] names\n", "").replace("geometry/Point[] points\n", "")


def _flat(rng: np.random.Generator, n: int) -> dict[str, Any]:
    msg = _message(rng, n)
    del msg["names"], msg["points"]
    return msg


def _same_columns(columns: Any, decoded: list[Any]) -> None:
    """Every number and array of the message of columns holds the messages' own values,
    in the types a message decodes to; a string is None."""
    first = decoded[0]
    if isinstance(first, dict):
        assert set(columns) == set(first)
        for key in first:
            _same_columns(columns[key], [d[key] for d in decoded])
    elif isinstance(first, str):
        assert columns is None
    else:
        want = np.array(decoded)
        assert isinstance(columns, np.ndarray) and columns.shape == want.shape
        assert columns.tolist() == want.tolist()
        if isinstance(first, np.ndarray):
            assert columns.dtype == first.dtype  # the types of a message's arrays
        else:  # a number in each message: the Python type a message gives it
            assert type(columns[0].item()) is type(first)


@pytest.mark.parametrize("little", [True, False])
def test_columns_hold_each_messages_values(little: bool) -> None:
    """A run of messages of one layout decodes at once to each field's values in every
    message, as decoding each gives them; a run of several layouts (a sequence or string
    of another length, another byte order) or a schema with arrays of strings or messages
    has no columns, and each message is then decoded alone."""
    ours = compile_decoder(NAME, FLAT)
    assert ours is not None
    rng = np.random.default_rng(4)
    for n in (0, 1, 2, 3, 5):
        datas = []
        for _ in range(4):  # the same lengths, other values
            msg = _flat(rng, n)
            msg["header"]["frame_id"] = "b" * n
            datas.append(_encode(msg, little, FLAT))
        assert len({len(d) for d in datas}) == 1
        columns = ours.columns(datas)
        assert columns is not None
        _same_columns(columns, [ours(d) for d in datas])
        other = _encode(_flat(rng, n + 1), little, FLAT)  # its sequences one longer
        assert ours.columns([*datas, other]) is None
        longer = _flat(rng, n)
        longer["header"]["frame_id"] = "b" * n
        longer["bounded_s"] = "x"  # a string one byte longer, the sequences as before
        assert ours.columns([*datas, _encode(longer, little, FLAT)]) is None
        flipped = _encode(_flat(rng, n), not little, FLAT)
        assert ours.columns([*datas, flipped]) is None
    # the same length, another layout: a sequence 8 bytes longer, another 8 shorter
    same = [_flat(rng, 9) for _ in range(2)]
    same[1]["seq"].append(0.5)
    same[1]["flags"] = same[1]["flags"][:1]
    pair = [_encode(m, little, FLAT) for m in same]
    assert len(pair[0]) == len(pair[1])
    assert ours.columns(pair) is None
    rich = compile_decoder(NAME, RICH)
    assert rich is not None
    assert rich.columns([_encode(_message(rng, 2), little)] * 2) is None


def test_unsupported_type_falls_back() -> None:
    assert compile_decoder("a/msg/W", "wstring w\n") is None


def test_encoder_writes_mcap_ros2s_bytes() -> None:
    from mcap_ros2._dynamic import serialize_dynamic

    from mfdiag.replay.outputs import DIAGNOSIS_FIELDS

    rng = np.random.default_rng(1)
    for fields, name in ((IO_FIELDS, "mfdiag/msg/AgentIO"), (TRUTH_FIELDS, "mfdiag/msg/Truth"),
                         (DIAGNOSIS_FIELDS, "mfdiag/msg/Diagnosis")):  # fmt: skip
        theirs = serialize_dynamic(name, ros2msg(fields).decode())[name]
        for n in (1, 2, 3, 1000):
            msg: dict[str, Any] = {}
            for kind, field in fields:
                if kind == "bool[]":
                    msg[field] = rng.random(n) < 0.5
                elif kind == "bool":
                    msg[field] = bool(n % 2)
                elif kind.endswith("[]"):
                    msg[field] = rng.normal(size=n)
                else:
                    msg[field] = 7 if kind.startswith("int") else float(rng.normal())
            plain = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in msg.items()}
            assert Encoder(fields)(msg) == theirs(plain)


def test_many_messages_encode_as_each_alone() -> None:
    """``Encoder.many``: a block of messages, each field's values as a column, gives each
    message's bytes as mcap-ros2-support writes it alone, for every alignment (mixed
    sizes, sequences of 0, 1 and 5, before and after scalars)."""
    from mcap_ros2._dynamic import serialize_dynamic

    fields = (("uint8", "a"), ("float64[]", "b"), ("int16", "c"), ("float32[]", "d"),
              ("bool", "e"), ("int32[]", "f"), ("uint64", "g"), ("bool[]", "h"),
              ("float64", "i"))  # fmt: skip
    name = "mfdiag/msg/Mixed"
    theirs = serialize_dynamic(name, ros2msg(fields).decode())[name]
    rng = np.random.default_rng(2)
    m = 7
    for n in (0, 1, 5):
        cols: dict[str, Any] = {}
        for kind, field in fields:
            code = kind.removesuffix("[]")
            shape = (m, n) if kind.endswith("[]") else (m,)
            if code == "bool":
                cols[field] = rng.random(shape) < 0.5
            elif code.startswith(("uint", "int")):
                cols[field] = rng.integers(0, 100, shape)
            else:
                v = rng.normal(size=shape)
                cols[field] = v.astype(np.float32).astype(float) if code == "float32" else v
        got = Encoder(fields).many(cols)
        for j in range(m):
            plain = {f: cols[f][j].tolist() for _, f in fields}
            assert got[j] == theirs(plain) == Encoder(fields)({f: cols[f][j] for _, f in fields})


def test_cdr_log_replays_to_the_json_logs_diagnoses(tmp_path: Path) -> None:
    """A log written as CDR holds the very doubles of the JSON log: replay gives the same
    estimates, alarms and metrics, bit for bit; and it is smaller."""
    import pandas as pd

    from mfdiag.datasets.scenario import Scenario, closed_loop
    from mfdiag.logs import LogWriter, open_log
    from mfdiag.replay.engine import replay

    sc = dataclasses.replace(Scenario.paper(), n_steps=1500)
    for enc in ("json", "cdr"):
        w = LogWriter(tmp_path / enc, sc.log_meta("mf-dsmc"), encoding=enc, parquet=False)
        for s in closed_loop(sc):
            w.write(s)
        w.close()
        res = replay(open_log(tmp_path / enc / "log.mcap"), tmp_path / f"out-{enc}")
        assert res.error is None and res.steps == 1500
    for name in ("estimates.parquet", "alarms.parquet"):
        a, b = (pd.read_parquet(tmp_path / f"out-{e}" / name) for e in ("json", "cdr"))
        pd.testing.assert_frame_equal(a, b)
    m = {e: json.loads((tmp_path / f"out-{e}" / "metrics.json").read_text())
         for e in ("json", "cdr")}  # fmt: skip
    assert m["json"].pop("log").endswith("json/log.mcap")  # the one difference: its path
    assert m["cdr"].pop("log").endswith("cdr/log.mcap")
    assert m["json"] == m["cdr"] and m["json"]["methods"]["lfd"]["detected_episodes"] == 3
    size = {e: (tmp_path / e / "log.mcap").stat().st_size for e in ("json", "cdr")}
    assert size["cdr"] < size["json"]


def test_cli_encoding_cdr_end_to_end(tmp_path: Path) -> None:
    """``simulate --encoding cdr`` and ``replay --encoding cdr``: ROS 2 channels that the
    maintained decoder reads, the diagnosis topic holding the estimates rows; a bad
    encoding is a usage error."""
    import pandas as pd
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from typer.testing import CliRunner

    from mfdiag.cli import app

    run = CliRunner(env={"TERM": "dumb"})
    res = run.invoke(app, ["simulate", "--out", str(tmp_path / "s"), "--steps", "300",
                           "--encoding", "cdr", "--quiet"])  # fmt: skip
    assert res.exit_code == 0, res.output
    out = tmp_path / "r"
    res = run.invoke(app, ["replay", str(tmp_path / "s" / "log.mcap"), "--out", str(out),
                           "--encoding", "cdr", "--quiet"])  # fmt: skip
    assert res.exit_code == 0, res.output
    est = pd.read_parquet(out / "estimates.parquet")
    with open(tmp_path / "s" / "log.mcap", "rb") as f:
        encodings = {ch.topic: ch.message_encoding
                     for ch in make_reader(f).get_summary().channels.values()}  # fmt: skip
    assert encodings == {"/mfdiag/io": "cdr", "/mfdiag/truth": "cdr"}
    seen = 0
    with open(out / "diagnosis.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, ch, _, msg in reader.iter_decoded_messages(topics=["/mfdiag/diagnosis"]):
            assert ch.message_encoding == "cdr"
            rows = est[est.k == msg.k]
            assert np.array_equal(msg.residual, rows.residual.to_numpy())
            assert np.array_equal(msg.fault_estimate, rows.fault_estimate.to_numpy())
            assert msg.alarm == rows.alarm.tolist() and msg.ready == bool(rows.ready.iloc[0])
            seen += 1
    assert seen == 300
    res = run.invoke(app, ["replay", str(tmp_path / "s" / "log.mcap"), "--out", str(out),
                           "--encoding", "xml"])  # fmt: skip
    assert res.exit_code == 2


def test_lost_fleet_messages_fill_alike_from_cdr_and_json(tmp_path: Path) -> None:
    """Fleet topics (arrays of all agents) with lost messages: the numpy arrays of a CDR
    log are interpolated as the JSON log's lists are, to the same steps and values (a
    float32 array in doubles), with the flags held."""
    from mcap.writer import Writer
    from mcap_ros2.writer import Writer as Ros2Writer

    from mfdiag.logs import Mapping, open_log

    rng = np.random.default_rng(5)
    n, steps, period = 6, 60, 100_000_000
    lost = {(7, "/meas"), (20, "/meas"), (21, "/meas"), (40, "/cmd")}
    single = rng.normal(size=(steps, n)).astype(np.float32).astype(float)
    data = {"/cmd": {"u": rng.normal(size=(steps, n)), "bad": rng.random((steps, n)) < 0.5},
            "/meas": {"y": single}}  # fmt: skip
    # y as float32 (a sensor's single precision): filled in doubles, as the JSON numbers are
    msgdef = {"/cmd": "float64[] u\nbool[] bad\n", "/meas": "float32[] y\n"}

    def messages() -> list[tuple[int, str, dict[str, Any]]]:
        return [(k, topic, {f: v[k].tolist() for f, v in fields.items()})
                for k in range(steps) for topic, fields in data.items()
                if (k, topic) not in lost]  # fmt: skip

    with open(tmp_path / "cdr.mcap", "wb") as f:
        w = Ros2Writer(f)
        schemas = {
            t: w.register_msgdef(f"fleet/M{i}", d) for i, (t, d) in enumerate(msgdef.items())
        }
        for k, topic, msg in messages():
            w.write_message(topic, schemas[topic], msg, log_time=k * period)
        w.finish()
    with open(tmp_path / "json.mcap", "wb") as f:
        jw = Writer(f)
        jw.start()
        sid = jw.register_schema("M", "jsonschema", b"{}")
        chans = {t: jw.register_channel(t, "json", sid) for t in msgdef}
        for k, topic, msg in messages():
            jw.add_message(chans[topic], k * period, json.dumps(msg).encode(), k * period)
        jw.finish()
    mapping = Mapping(u=("/cmd:u",), y=("/meas:y",), faulty=("/cmd:bad",), tolerance=1e-4)
    got = {e: list(open_log(tmp_path / f"{e}.mcap", mapping).steps) for e in ("cdr", "json")}
    assert len(got["cdr"]) == len(got["json"]) == steps
    for a, b in zip(got["cdr"], got["json"], strict=True):
        assert a.k == b.k and a.t_ns == b.t_ns and a.silent is None and b.silent is None
        assert np.array_equal(a.u, b.u) and np.array_equal(a.y, b.y)
        assert np.array_equal(a.faulty, b.faulty)
    y, u, bad = data["/meas"]["y"], data["/cmd"]["u"], data["/cmd"]["bad"]
    assert np.allclose(got["cdr"][20].y, y[19] + (y[22] - y[19]) / 3)  # 20, 21 lost
    assert np.allclose(got["cdr"][40].u, (u[39] + u[41]) / 2)
    assert np.array_equal(got["cdr"][40].faulty, bad[39])  # a flag keeps the value before


def test_an_xcdr2_log_is_exit_3_naming_it(tmp_path: Path) -> None:
    """A ROS 2 log recorded in XCDR2: ``replay`` stops at its first message with exit 3,
    naming the encapsulation and what to do, and no traceback."""
    from mcap.writer import Writer
    from typer.testing import CliRunner

    from mfdiag.cli import app

    fields = (("float64[]", "u"), ("float64[]", "y"))
    plain = Encoder(fields)
    with open(tmp_path / "x.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/fleet", "cdr", w.register_schema("f/msg/F", "ros2msg",
                                                                    ros2msg(fields)))  # fmt: skip
        for k in range(5):
            body = plain({"u": np.ones(3), "y": np.zeros(3)})
            w.add_message(ch, k * 10**8, b"\x00\x07" + body[2:], k * 10**8)
        w.finish()
    base = ["replay", str(tmp_path / "x.mcap"), "--u", "/fleet:u", "--y", "/fleet:y"]
    for extra in ([], ["--agents", "3"]):  # the fleet's size read from it, or given
        res = CliRunner(env={"TERM": "dumb"}).invoke(
            app, [*base, *extra, "--out", str(tmp_path / "o")]
        )
        assert res.exit_code == 3, res.output
        assert "XCDR2" in res.stderr and "plain CDR" in res.stderr
        assert "Traceback" not in res.output


def test_a_bad_ros2msg_schema_is_one_line_exit_3(tmp_path: Path) -> None:
    """A schema the ROS parser rejects: exit 3 naming the channel and the parser's reason,
    and nothing else on stderr (the parser prints its errors before raising)."""
    from mcap.writer import Writer
    from typer.testing import CliRunner

    from mfdiag.cli import app

    with open(tmp_path / "b.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("f/msg/F", "ros2msg", b"float64[ u\nfloat64 y\n")
        ch = w.register_channel("/fleet", "cdr", schema)
        for k in range(3):
            w.add_message(ch, k * 10**8, b"\x00\x01\x00\x00" + bytes(16), k * 10**8)
        w.finish()
    res = CliRunner(env={"TERM": "dumb"}).invoke(
        app, ["replay", str(tmp_path / "b.mcap"), "--u", "/fleet:u", "--y", "/fleet:y",
              "--agents", "1", "--out", str(tmp_path / "o")])  # fmt: skip
    assert res.exit_code == 3
    errors = [line for line in res.stderr.splitlines() if "note:" not in line]
    assert len(errors) == 1 and "channel '/fleet'" in errors[0] and "cannot be read" in errors[0]
