"""Decoding one ROS 2 CDR message: mfdiag's numpy decoder (mfdiag.logs.cdr) beside
mcap-ros2-support's, on a fleet message (std_msgs/Header, float64[] u, float64[] y) of
3 and of 1,000 agents, and on the per-robot message of tests/test_ros2.py (a header and
two float64s); and mfdiag's decoder on a run of such messages of one layout filling an
MCAP chunk of mfdiag's size (``CHUNK_SIZE``, as a topic's messages in it), one by one and
at once as columns (``Decoder.columns``), each field's values stacked either way.

Run: python benchmarks/bench_cdr.py. Prints µs per message; asserts nothing but that the
decoders give the same values.
"""

from __future__ import annotations

import time

import numpy as np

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
FLEET = "std_msgs/Header header\nfloat64[] u\nfloat64[] y\n" + TIME
AGENT = "std_msgs/Header header\nfloat64 u\nfloat64 y\n" + TIME


def per_message(decode, data: bytes, reps: int) -> float:
    t = time.perf_counter()
    for _ in range(reps):
        decode(data)
    return (time.perf_counter() - t) / reps * 1e6


def main() -> None:
    from mcap.records import Schema
    from mcap_ros2._dynamic import serialize_dynamic
    from mcap_ros2.decoder import DecoderFactory

    from mfdiag.logs.cdr import compile_decoder
    from mfdiag.logs.records import CHUNK_SIZE

    rng = np.random.default_rng(0)
    header = {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "fleet"}
    cases = [
        ("per robot (2 float64)", "robot_msgs/AgentIO", AGENT,
         {"header": header, "u": 0.5, "y": -0.25}),
        *((f"fleet of {n} (2 float64[{n}])", "fleet_msgs/FleetIO", FLEET,
           {"header": header, "u": rng.normal(size=n).tolist(), "y": rng.normal(size=n).tolist()})
          for n in (3, 1000)),
    ]  # fmt: skip
    head = ("message", "mcap-ros2-support", "mfdiag.logs.cdr", "ratio",
            "a chunk's run, one by one", "as columns", "ratio")  # fmt: skip
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for label, name, text, msg in cases:
        data = serialize_dynamic(name, text)[name](msg)
        schema = Schema(id=1, name=name, encoding="ros2msg", data=text.encode())
        theirs = DecoderFactory().decoder_for("cdr", schema)
        ours = compile_decoder(name, text)
        assert theirs is not None and ours is not None
        got, want = ours(data), theirs(data)
        assert np.array_equal(got["u"], want.u) and np.array_equal(got["y"], want.y)
        reps = 300 if "1000" in label else 20_000
        a, b = per_message(theirs, data, reps), per_message(ours, data, reps)
        run = [data] * max(1, CHUNK_SIZE // len(data))
        columns = ours.columns(run)
        assert columns is not None and np.array_equal(columns["u"][-1], got["u"])
        reps_run = max(3, reps // len(run))
        one = per_message(lambda r, dec=ours: _stacked([dec(d) for d in r]), run, reps_run)
        once = per_message(lambda r, dec=ours: _stacked([dec.columns(r)]), run, reps_run)
        one, once = one / len(run), once / len(run)
        print(
            f"| {label} | {a:.1f} µs | {b:.1f} µs | {a / b:.1f}x | {one:.2f} µs | "
            f"{once:.2f} µs | {one / once:.1f}x |"
        )


def _stacked(msgs: list) -> list:
    """u and y of the messages (or of one message of columns) as arrays (G, n), as the
    reader takes them."""
    if len(msgs) == 1:  # columns
        return [np.array(msgs[0][key]) for key in ("u", "y")]
    return [np.array([m[key] for m in msgs]) for key in ("u", "y")]


if __name__ == "__main__":
    main()
