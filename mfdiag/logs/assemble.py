"""The MCAP reader's step assembler: messages of one time (log time or the messages' own
``--time-field``, within the tolerance) into one step of every agent, with the order,
completeness and decoding checks of docs/files.md.

With a tolerance the alignment is approximate, in the manner of ROS message_filters'
ApproximateTime policy but greedy: a step opens at its first message and takes the messages
within the tolerance of it. A step that the next step's time closes before it is complete
(an agent's message is lost) waits, up to ``MAX_WAIT`` steps, for its lost fields' next
values: then each is interpolated linearly in time between its values before and after
(a number; a flag or text keeps the value before), the waiting steps go on in order and
the lost messages are counted (``fills``); a field that is null or NaN is lost too. An
agent whose own fields stay lost longer is *silent* from the first step it lost them (its
messages have stopped: a robot offline): the other agents' steps go on, the silent agent's
fields hold their last values, the step says which agents are silent
(:attr:`LogStep.silent`), and the agent is back at the first step that has every field of
its own. A field of no one agent (the reference, an array of all agents) lost that long
is an outage of every agent: those steps are dropped until a step is complete again, as are
a message older than the step being assembled and one repeated within a step, and their
messages are counted (``unaligned``).

Without ``--time-field``, the whole steps of an MCAP chunk (each mapped channel's message
once, within the tolerance of the step's first, none lost) are assembled at once, an array
per field over the steps, ``AT_ONCE`` steps at a time (:meth:`Assembler.chunk`, for
speed). They are the steps the messages give one at a time, bit for bit, and a run with
anything the checks might refuse goes message by message, so an error is the same and at
the same step, and a lost sample after the run is filled from the same values
(tests/test_chunks.py).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Container, Iterator
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray

from mfdiag.exits import EXIT_BAD_INPUT
from mfdiag.logs.cdr import Decoder, Encapsulation
from mfdiag.logs.decode import Decoders
from mfdiag.logs.records import LogError, LogStep

__all__ = ["MAX_WAIT", "Assembler", "Binding"]

#: the most steps that wait for their lost fields at once; beyond, they are dropped
MAX_WAIT = 4
#: the most steps of a chunk assembled at once (:meth:`Assembler.chunk`)
AT_ONCE = 1024


@dataclass
class Binding:
    kind: str  # "u", "y", "reference", "k", "fault", "faulty", "output"
    get: Callable[[Any], Any]
    agents: slice | int | None  # slice: an array field; int: one agent; None: a scalar
    label: str
    columns: Callable[[Any], Any] | None = None
    """``get`` of a CDR message of columns (:func:`mfdiag.logs.decode.column_getter`)."""


class Assembler:
    """Collects the messages of one log time into a step; checks order and completeness.

    Values are kept as decoded JSON until the step is complete, then turned into arrays
    once; the hot path of a replay, so it avoids per-value numpy calls.
    """

    def __init__(self, path: Path, n: int, bindings: dict[str, list[Binding]], native: bool,
                 tolerance_ns: int = 0,
                 stamp: tuple[str, Callable[[Any], Any], int] | None = None):  # fmt: skip
        self.path, self.n, self.native = path, n, native
        self.tol = tolerance_ns  # a step's messages lie within tol of its first
        self.stamp = stamp  # --time-field: (its path, its getter, ns per unit of a number)
        self.unaligned = 0  # messages dropped (with a tolerance): no complete step took them
        self.fills = 0  # lost messages whose fields were interpolated (with a tolerance)
        self.gap = False  # steps were dropped since the last step emitted
        self.prev: list[Any] | None = None  # the values of the last step emitted
        # (time, values, messages) of the steps lost messages left open, oldest first
        self.waiting: list[tuple[int, list[Any], int]] = []
        self.held = 0  # messages in the step being assembled
        self.order = [b for bs in bindings.values() for b in bs]
        index = {id(b): i for i, b in enumerate(self.order)}
        self.bindings = {t: [(index[id(b)], b) for b in bs] for t, bs in bindings.items()}
        self.channels: dict[int, list[tuple[int, Binding]]] = {}
        self.decoders = Decoders()
        self.decode: dict[int, Callable[[bytes], Any]] = {}  # channels not JSON
        self.seen: set[int] = set()  # bindings on channels seen so far: a step needs them all
        self.topics: set[str] = set()  # every channel's topic, for the hint on a typo
        self.of_kind: dict[str, list[int]] = {}
        for i, b in enumerate(self.order):
            self.of_kind.setdefault(b.kind, []).append(i)
        # each field's agent (a field of one agent), or None (the reference, an array)
        self.agent_of = [b.agents if type(b.agents) is int else None for b in self.order]
        self.of_agent: dict[int, list[int]] = {}
        for i, a in enumerate(self.agent_of):
            if a is not None:
                self.of_agent.setdefault(a, []).append(i)
        self.silent: set[int] = set()  # agents silent at the last step emitted
        self.closed = 0  # steps closed (complete or not) so far
        self.whole: int | None = None  # the last closed with every field of its agents
        # (time, value) of the last real value of each field whose value in ``prev`` is not
        # real (interpolated or held); every other field's is ``prev``'s
        self.stale: dict[int, tuple[int, Any] | None] = {}
        self.k = 0
        self.t: int | None = None  # log time of the step being assembled
        self.t_done: int | None = None  # log time of the last step emitted
        self.slots: list[Any] = [None] * len(self.order)
        self.filled = 0

    def channel(self, ch: Any) -> None:
        topic = ch.topic
        self.topics.add(topic)
        bs = self.bindings.get(topic, [])
        self.channels[ch.id] = bs
        self.seen |= {i for i, _ in bs}
        if bs:  # a mapped channel must be readable; the others are never decoded
            try:
                decode = self.decoders.for_channel(ch)
            except ValueError as exc:
                raise LogError(f"{self.path}: {exc}", EXIT_BAD_INPUT) from None
            if decode is not None:
                self.decode[ch.id] = decode

    def where(self, t: int) -> str:
        return f"{self.path}: step {self.k} (log time {t} ns)"

    def _missing(self) -> str:
        return ", ".join(sorted(self.order[i].label for i in self.seen if self.slots[i] is None))

    def message(self, cid: int, t: int, data: bytes) -> tuple[LogStep, ...]:
        """The steps this message completes, in order: none, its own, or a step a lost
        message left open (its fields interpolated) and then its own."""
        bs = self.channels.get(cid)
        if bs is None and self.native:  # mfdiag declares every channel first
            raise LogError(
                f"{self.path}: step {self.k}: a message on channel {cid}, which no channel "
                "record declared: the log is damaged"
            )
        if not bs:
            return ()
        msg = self._decode(cid, t, data)
        if self.stamp is not None:  # --time-field: the message's own time, not log time
            t = self._stamped(msg, bs[0][1], t)
        return self.take(bs, t, msg)

    def chunk(self, messages: list[tuple[int, int, bytes]]) -> Iterator[LogStep]:
        """:meth:`message` of each of a chunk's messages (``(channel, time, data)``, in time
        order), the steps of a regular run of them assembled at once (:meth:`_at_once`)."""
        ids = set(map(itemgetter(0), messages))
        if not all(self.channels.get(c) for c in ids):
            if not self.native or all(c in self.channels for c in ids):
                # a message of a channel not mapped is let go, as message() does
                messages = [msg for msg in messages if self.channels.get(msg[0])]
        i, m = 0, len(messages)
        while i < m and not self._clean():  # a step the last chunk began, or no fast path
            yield from self.message(*messages[i])
            i += 1
        bound = sorted(c for c, bs in self.channels.items() if bs)  # a step's channels
        end = self._regular(messages, i, bound) if i < m else i
        size = AT_ONCE * len(bound)  # messages
        while i < end:  # AT_ONCE steps at a time, whatever the chunk's size (memory)
            steps = self._at_once(messages[i : min(end, i + size)], bound)
            if steps is None:  # a value the checks may refuse: one message at a time
                break
            yield from steps
            i = min(end, i + size)
        for cid, t, data in messages[i:]:
            yield from self.message(cid, t, data)

    def _clean(self) -> bool:
        """Whether the next message begins a step and nothing waits or is held: without
        ``--time-field``, with no agent silent and no gap to mark."""
        return (self.t is None and self.stamp is None and not self.waiting
                and not self.silent and not self.gap and bool(self.seen))  # fmt: skip

    def _regular(self, messages: list[tuple[int, int, bytes]], i: int, ids: list[int]) -> int:
        """The end of the run of whole steps from message ``i``: each step one message of
        every mapped channel ``ids`` (in any order) within the tolerance of its first, each
        step's first more than twice the tolerance after the last step's; ``i`` if none.
        A step of such a run is complete at its last message with no error of order or
        completeness, and no message of it is late: :meth:`take` would emit it there."""
        g = len(ids)
        fields = [f for c in ids for f, _ in self.channels[c]]
        if len(fields) != len(set(fields)) or set(fields) != self.seen:
            return i
        rows = (len(messages) - i) // g
        if rows == 0:
            return i
        run = messages[i : i + rows * g]
        cid = np.fromiter(map(itemgetter(0), run), np.int64, len(run)).reshape(rows, g)
        t = np.fromiter(map(itemgetter(1), run), np.int64, len(run)).reshape(rows, g)
        # (sorted by time: a step's first message is its earliest)
        ok = (np.sort(cid, axis=1) == np.array(ids)).all(axis=1)
        ok &= (t - t[:, :1] <= self.tol).all(axis=1)
        ok[1:] &= t[1:, 0] - t[:-1, 0] > 2 * self.tol
        if self.t_done is not None:
            ok[0] &= t[0, 0] - self.t_done > 2 * self.tol
        whole = int(ok.argmin()) if not ok.all() else rows
        return i + whole * g

    def _at_once(self, run: list[tuple[int, int, bytes]], ids: list[int]) -> list[LogStep] | None:
        """The steps of a run that :meth:`_regular` found whole, as :meth:`take` and
        :meth:`_emit` would give them, from one array per field; None if any message or value
        is one their checks might refuse or read otherwise (then each goes through
        :meth:`message`, which says what is wrong at its step)."""
        datas: dict[int, list[bytes]] = {c: [] for c in ids}
        g = len(ids)
        rows = len(run) // g
        for cid, _, data in run:  # channel: its message in each step
            datas[cid].append(data)
        values: list[Any] = [[]] * len(self.order)  # a field's values: a list, or a column
        try:
            for cid, got in datas.items():
                decode = self.decode.get(cid)
                table = decode.columns(got) if isinstance(decode, Decoder) else None
                if table is not None:  # CDR of one layout: each field's values at once
                    for i, b in self.channels[cid]:
                        assert b.columns is not None  # (an MCAP channel's binding)
                        values[i] = b.columns(table)
                        if type(values[i]) is not np.ndarray:  # a text or a message
                            return None
                    continue
                msgs = [orjson.loads(d) if decode is None else decode(d) for d in got]
                for i, b in self.channels[cid]:
                    values[i] = [b.get(msg) for msg in msgs]
        except Exception:
            return None
        arrays = {}
        for kind in ("u", "y", "fault", "faulty", "output"):
            idx = self.of_kind.get(kind)
            if idx:
                agents = self.order[idx[0]].agents
                arr = _stack(values, idx, agents, rows, self.n)
                # a number that is NaN is a lost sample under a tolerance, filled
                if arr is None or (self.tol and not isinstance(agents, slice) and _nan(arr)):
                    return None
                arrays[kind] = arr
        u, y = arrays["u"].astype(np.float64), arrays["y"].astype(np.float64)
        if not (np.isfinite(u).all() and np.isfinite(y).all()):
            return None
        truth = self.native or "faulty" in self.of_kind  # (a native log maps it)
        scalars = {}
        for kind in ("reference", "k"):
            idx = self.of_kind.get(kind)
            if idx:
                vs = values[idx[0]]
                if type(vs) is np.ndarray:  # a CDR column: not a flag, a number each
                    if vs.ndim != 1 or vs.dtype.kind not in "iuf":
                        return None
                    vs = vs.tolist()
                if not all(type(v) in (int, float) for v in vs) or (self.tol and _nan(vs)):
                    return None
                scalars[kind] = vs
        if "k" in scalars and scalars["k"] != list(range(self.k, self.k + rows)):
            return None
        times = [t for _, t, _ in run[::g]]
        ref = scalars.get("reference")
        fault, output = (arrays[c].astype(np.float64) if c in arrays else None
                         for c in ("fault", "output"))  # fmt: skip
        faulty = arrays["faulty"].astype(bool) if truth else None
        steps = []
        for r in range(rows):
            step = LogStep(self.k + r, times[r], u[r], y[r])
            if ref is not None:
                step.reference = float(ref[r])
            if faulty is not None:
                step.faulty = faulty[r]
                step.fault = None if fault is None else fault[r]
                step.output = None if output is None else output[r]
            steps.append(step)
        self.k, self.t_done = self.k + rows, times[-1]
        # what take() keeps of the last step, for a lost field's interpolation after it
        self.whole, self.closed = self.closed + rows - 1, self.closed + rows
        self.prev, self.stale = [_last(v) for v in values], {}
        return steps

    def take(self, bs: list[tuple[int, Binding]], t: int, msg: Any) -> tuple[LogStep, ...]:
        """:meth:`message` of a message already decoded, ``bs`` its channel's bindings (a
        tidy log's row is one, its agent the channel)."""
        out: tuple[LogStep, ...] = ()  # steps that the close of the last one let out
        if self.t is None or abs(t - self.t) > self.tol:  # not the step being assembled
            late = self.t_done is not None and t <= self.t_done + self.tol
            if self.tol and (late or (self.t is not None and t < self.t)):
                self.unaligned += 1  # older than its step: that is gone (approximate alignment)
                return ()
            if late:
                what = "repeats" if t == self.t_done else "goes back before"
                topic = bs[0][1].label.rpartition(":")[0]
                raise LogError(
                    f"{self.path}: step {self.k}: a message on {topic} at {t} ns {what} step "
                    f"{self.k - 1} at {self.t_done} ns; steps must be in {self._clock()} "
                    "order, each once"
                )
            if self.t is not None:
                if not self.tol:
                    raise LogError(
                        f"{self.where(self.t)}: missing samples {self._missing()} before the "
                        "next step; every step needs each mapped field, u and y of every "
                        "agent and the truth if mapped (per-agent clocks? --tolerance "
                        "SECONDS groups a step's messages)"
                    )
                out = self._wait()
            self.t = t
        for i, b in bs:  # a field twice: a sample of the step is missing
            if self.slots[i] is not None:
                if not self.tol:
                    raise LogError(f"{self.where(t)}: {b.label} given twice for one step")
                self._drop()  # the message opens the next step
                self.t = t
                break
        slots = self.slots
        for i, b in bs:
            try:
                v = b.get(msg)
            except (KeyError, IndexError, TypeError, AttributeError):
                raise LogError(
                    f"{self.where(t)}: field {b.label} not in the message; fix the mapping",
                    EXIT_BAD_INPUT,
                ) from None
            if self.tol and (v is None or (type(v) is float and v != v)):
                continue  # null or NaN with a tolerance: lost, filled (without: an error)
            slots[i] = v
            self.filled += 1
        self.held += 1
        if self.filled < len(self.seen):
            return out
        t = t if self.t is None else self.t
        self.whole, self.closed = self.closed, self.closed + 1
        if self.waiting or self.silent:  # the steps before it go first, and who is back
            self.waiting.append((t, self.slots, self.held))
            self.t = None
            self._clear()
            return (*out, *self._flush())
        step = self._emit(t, self.slots)
        self._forget_stale()
        self.t = None
        self._clear()
        return (*out, step)

    def _decode(self, cid: int, t: int, data: bytes) -> Any:
        decode = self.decode.get(cid)
        if decode is not None:  # ROS 2 CDR (mfdiag.logs.decode)
            try:
                return decode(data)
            except Encapsulation as exc:  # not damage: a layout that is not read
                raise LogError(f"{self.where(t)}: {exc}", EXIT_BAD_INPUT) from None
            except Exception as exc:  # the decoder's own errors: a damaged message
                raise LogError(f"{self.where(t)}: message cannot be decoded ({exc})") from None
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError:
            try:  # Python's json writes NaN and Infinity, reported by the NaN check
                return json.loads(data)
            except (ValueError, UnicodeDecodeError) as exc:
                raise LogError(f"{self.where(t)}: message is not JSON ({exc})") from None

    def _stamped(self, msg: Any, b: Binding, t: int) -> int:
        """The message's --time-field in ns: a ROS ``builtin_interfaces/Time`` (sec,
        nanosec), a JSON object of the same keys, or a number in --time-unit."""
        topic = b.label.rpartition(":")[0]
        assert self.stamp is not None
        try:
            v = self.stamp[1](msg)
            if isinstance(v, dict):
                sec, nsec = v["sec"], v.get("nanosec", 0)
            elif hasattr(v, "sec"):
                sec, nsec = v.sec, getattr(v, "nanosec", 0)
            elif isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                return round(v * self.stamp[2])
            else:
                raise TypeError(v)
            if not all(isinstance(x, int) and not isinstance(x, bool) for x in (sec, nsec)):
                raise TypeError(v)
            return int(sec) * 1_000_000_000 + int(nsec)
        except (KeyError, IndexError, TypeError, AttributeError):
            raise LogError(
                f"{self.where(t)}: --time-field {self.stamp[0]} of a message on {topic} is "
                "missing or not a time (sec and nanosec, or a number in --time-unit); fix "
                "--time-field",
                EXIT_BAD_INPUT,
            ) from None

    def _clock(self) -> str:
        return "log-time" if self.stamp is None else f"{self.stamp[0]}"

    def _clear(self) -> None:
        """An empty step to assemble."""
        self.held = self.filled = 0
        self.slots = [None] * len(self.order)

    def _drop(self) -> None:
        """Drops the step being assembled (a sample of it is missing); counts its messages."""
        self.unaligned += self.held
        self._clear()

    def _drop_waiting(self) -> None:
        """Drops the steps waiting for lost fields; counts their messages."""
        self.unaligned += sum(held for _, _, held in self.waiting)
        self.waiting = []

    def _outage(self) -> None:
        """Every agent's messages stopped: the waiting steps dropped, nothing before to
        interpolate from, and the next step emitted says so (``gap``)."""
        self._drop_waiting()
        self.prev, self.silent, self.stale = None, set(), {}
        self.gap = self.gap or self.k > 0

    def _wait(self) -> tuple[LogStep, ...]:
        """The next step's time closes the step being assembled before it is complete: it
        waits for its lost fields (:meth:`_flush`), and the steps that can go, go. A step
        that has no more than half of the fields expected of it (those of the agents not
        silent), with no step that had them all among the ``MAX_WAIT`` closed before it,
        lost no message: every agent's messages stopped at once (an outage), or the
        tolerance cannot group the log's steps. It is dropped, and so are the steps waiting."""
        expected = len(self.seen) - sum(len(self.of_agent[a]) for a in self.silent)
        closed = self.closed
        self.closed += 1
        if all(self.slots[i] is not None for i in self.seen if self.agent_of[i] not in self.silent):
            self.whole = closed
        near = self.whole is not None and closed - self.whole <= MAX_WAIT
        if 2 * self.filled <= expected and not near:
            self._drop()
            self._outage()
            return ()
        self.waiting.append((self.t, self.slots, self.held))  # type: ignore[arg-type]
        self._clear()
        return self._flush()

    def _last(self, i: int) -> tuple[int, Any] | None:
        """(time, value) of field i's last real value, None if none since the last gap."""
        if i in self.stale:
            return self.stale[i]
        if self.prev is None or self.t_done is None:
            return None
        return self.t_done, self.prev[i]

    def _flush(self, final: bool = False) -> tuple[LogStep, ...]:
        """The waiting steps that can go, oldest first. A lost field is interpolated
        linearly in time between its last real value and its next one in a later waiting
        step; a silent agent's fields hold their last values. The oldest step goes once each
        of its lost fields is one or the other. With more than ``MAX_WAIT`` steps waiting
        (or at the end of the log, ``final``) a lost field with no next value makes its
        agent silent from that step; a lost field of no one agent, or every agent silent,
        is an outage: every waiting step is dropped (a value is never interpolated across
        more than ``MAX_WAIT`` steps)."""
        out: list[LogStep] = []
        while self.waiting:
            force = final or len(self.waiting) > MAX_WAIT
            t, slots, _ = self.waiting[0]
            fills: list[tuple[int, int, tuple[int, Any]]] = []  # (field, its next step, last)
            quiet = {a for a in self.silent
                     if any(slots[i] is None for i in self.of_agent[a])}  # fmt: skip
            outage = wait = False
            for i in self.seen:
                if slots[i] is not None or self.agent_of[i] in quiet:
                    continue
                before = self._last(i)
                after = next((j for j in range(1, len(self.waiting))
                              if self.waiting[j][1][i] is not None), None)  # fmt: skip
                agent = self.agent_of[i]
                if before is not None and after is not None:
                    fills.append((i, after, before))
                elif agent is not None and (before is None or force):
                    quiet.add(agent)  # its messages have stopped
                elif before is None or force:
                    outage = True  # a field of every agent: the steps cannot go on
                    break
                else:
                    wait = True  # its next value may still come
            if outage or len(quiet) == len(self.of_agent) > 0:
                self._outage()
                break
            if wait:
                break
            self.waiting.pop(0)
            fills = [f for f in fills if self.agent_of[f[0]] not in quiet]
            for i, j, (t0, v0) in fills:
                t1, later, _ = self.waiting[j - 1]
                slots[i] = _between(v0, later[i], (t - t0) / (t1 - t0), self.order[i].kind == "k")
            self.fills += len({self.order[i].label.rpartition(":")[0] for i, _, _ in fills})
            fake = {i for i, _, _ in fills}
            for a in quiet:  # a silent agent: its lost fields hold their last values
                for i in self.of_agent[a]:
                    if slots[i] is None:
                        slots[i] = self.prev[i] if self.prev is not None else 0.0
                        fake.add(i)
            for i in fake:  # their last real values, kept before ``prev`` moves on
                if i not in self.stale:
                    self.stale[i] = self._last(i)
            self._forget_stale(fake)
            self.silent = quiet
            out.append(self._emit(t, slots))
        return tuple(out)

    def _forget_stale(self, fake: Container[int] = ()) -> None:
        """The fields real in the step just emitted have their last real value there."""
        if self.stale:
            for i in [i for i in self.stale if i not in fake]:
                del self.stale[i]

    def _values(self, kind: str, t: int, slots: list[Any]) -> list[Any] | np.ndarray | None:
        """The values of one kind for all agents, as a list (or a CDR array) of n, or None if
        not mapped."""
        idx = self.of_kind.get(kind)
        if not idx:
            return None
        v = (
            slots[idx[0]]
            if isinstance(self.order[idx[0]].agents, slice)
            else [slots[i] for i in idx]
        )
        if self.n == 1 and type(v) in (int, float, bool):  # one agent's field: its number
            v = [v]  # (the field of all agents would hold an array of one)
        if type(v) is list and len(v) == self.n:
            return v
        if type(v) is not np.ndarray or v.ndim != 1 or len(v) != self.n:  # (a CDR array)
            label = self.order[idx[0]].label
            topic = label.rpartition(":")[0]
            if v is None and topic not in self.topics:  # a typo in the mapping, most often
                known = ", ".join(sorted(self.topics)) or "none"
                raise LogError(
                    f"{self.where(t)}: no topic {topic!r} in the log up to here (its topics: "
                    f"{known}); "
                    "fix the mapping",
                    EXIT_BAD_INPUT,
                )
            raise LogError(
                f"{self.where(t)}: {label} is {str(v)[:40]!r}, expected "
                f"{self.n} numbers; fix the mapping or the log"
            )
        return v

    def _emit(self, t: int, slots: list[Any]) -> LogStep:
        if self.tol and self.t_done is not None and 2 * self.tol >= t - self.t_done:
            raise LogError(
                f"{self.where(t)}: --tolerance {self.tol / 1e9:g} s is half or more of the "
                f"{(t - self.t_done) / 1e9:g} s between this step and the last: steps would "
                "merge; give a tolerance under half the period",
                EXIT_BAD_INPUT,
            )
        u, y = self._values("u", t, slots), self._values("y", t, slots)
        assert u is not None and y is not None
        try:
            u_arr, y_arr = np.array(u, dtype=np.float64), np.array(y, dtype=np.float64)
            if type(u) is list and type(y) is list:  # sum: fast on a short list
                finite = math.isfinite(sum(u) + sum(y))
            else:
                finite = bool(np.isfinite(u_arr).all() and np.isfinite(y_arr).all())
        except (TypeError, ValueError):
            bad = next(str(v) for v in [*u, *y] if not isinstance(v, int | float))
            raise LogError(
                f"{self.where(t)}: a u or y value is {bad[:40]!r}, expected a number; "
                "fix the mapping or the log"
            ) from None
        if not finite:  # a sum of huge finite values may overflow: check one by one
            for name, arr in (("u", u_arr), ("y", y_arr)):
                if not np.isfinite(arr).all():
                    a = int(np.flatnonzero(~np.isfinite(arr))[0])
                    raise LogError(
                        f"{self.where(t)}: {name} of agent {a} is {arr[a]}; "
                        "the monitor needs finite samples (with --tolerance a NaN or null "
                        "reading is a lost sample, filled)"
                    )
        step = LogStep(self.k, t, u_arr, y_arr, gap=self.gap)
        if self.silent:
            step.silent = np.zeros(self.n, dtype=bool)
            step.silent[list(self.silent)] = True
        self.gap = False
        for kind in ("reference", "k"):
            idx = self.of_kind.get(kind)
            if idx and slots[idx[0]] is not None:
                v = slots[idx[0]]
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise LogError(f"{self.where(t)}: {kind} is {str(v)[:40]!r}, expected a number")
                if kind == "reference":
                    step.reference = float(v)
                elif v != self.k:
                    raise LogError(
                        f"{self.where(t)}: message says k={v}, expected {self.k}; "
                        "steps are missing or out of order"
                    )
        if self.native or "faulty" in self.of_kind:  # mfdiag's truth, or the user's mapped
            fault, faulty, output = (self._values(kind, t, slots)
                                     for kind in ("fault", "faulty", "output"))  # fmt: skip
            name, value = "faulty", faulty
            try:
                flags = np.array(faulty)
                if flags.dtype.kind not in "biuf":  # a text "no" or a null is not a flag
                    raise TypeError
                step.faulty = flags.astype(bool)
                name, value = "fault", fault
                step.fault = None if fault is None else _truth_numbers(fault)
                name, value = "output", output
                step.output = None if output is None else _truth_numbers(output)
            except (TypeError, ValueError):
                raise LogError(
                    f"{self.where(t)}: the ground truth is unreadable ({name} "
                    f"{str(value)[:40]}): faulty must be flags (true/false or 0/1), the fault "
                    "and the true output numbers (a null: not known); fix the mapping's "
                    "--faulty/--fault or the log"
                ) from None
        self.k += 1
        self.t_done, self.prev = t, slots
        return step

    def finish(self) -> tuple[LogStep, ...]:
        """The steps still waiting at the end of the log: the step being assembled closes,
        and an agent's fields lost with no value after them make it silent (a field of
        every agent so lost drops them)."""
        out: tuple[LogStep, ...] = ()
        if self.t is not None and self.tol:
            out = self._wait()
            self.t = None
        if self.waiting:
            out = (*out, *self._flush(final=True))
        self._drop_waiting()
        if self.t is not None:
            raise LogError(
                f"{self.where(self.t)}: log ends inside a step; missing {self._missing()}"
            )
        return out


def _nan(values: Any) -> bool:
    """Whether a field's numbers (a list, or a CDR column) hold a NaN."""
    if type(values) is np.ndarray:
        return values.dtype.kind == "f" and bool(np.isnan(values).any())
    return any(type(v) is float and v != v for v in values)


def _last(values: Any) -> Any:
    """A field's value in the last step, as :meth:`Assembler.take` holds it (a CDR column's
    number as the Python number a message gives; None where the field had none)."""
    if type(values) is np.ndarray:
        return values[-1].item() if values.ndim == 1 else values[-1]
    return values[-1] if values else None


def _truth_numbers(v: list[Any] | np.ndarray) -> NDArray[np.float64]:
    """A true fault or output of every agent as doubles, a null NaN (not known); TypeError
    for a text (numpy would read "1.5" as 1.5) or anything else that is not a number."""
    arr = np.array(v)
    if arr.dtype.kind == "O":  # nulls among numbers
        if not all(x is None or type(x) in (bool, int, float) for x in arr.tolist()):
            raise TypeError
    elif arr.dtype.kind not in "biuf":
        raise TypeError
    return arr.astype(np.float64, copy=False)


def _stack(values: list[Any], idx: list[int], agents: slice | int | None, rows: int,
           n: int) -> Any:  # fmt: skip
    """One kind's values over ``rows`` steps as an array ``(rows, n)`` (of any numeric
    dtype), from its one field of every agent (each a list or a CDR array of n numbers, or
    a CDR column of them) or its fields ``idx`` of each agent (each a number, or a CDR
    column of them); None if a value is anything else, which :meth:`Assembler._emit` alone
    checks and reports."""
    if isinstance(agents, slice):
        try:
            arr = np.array(values[idx[0]])
        except ValueError:  # lists of unequal lengths
            return None
    else:
        cols = []
        for i in idx:
            try:  # numbers (or a CDR column): a text, null or list is no number's dtype
                v = np.array(values[i])
            except ValueError:
                return None
            if v.ndim != 1 or v.dtype.kind not in "biuf":
                return None
            cols.append(v)
        arr = np.stack(cols, axis=1)
    if arr.shape != (rows, n) or arr.dtype.kind not in "biuf":
        return None
    return arr


def _between(a: Any, b: Any, w: float, whole: bool) -> Any:
    """A lost field's value at fraction ``w`` of the way from ``a`` (the step before) to
    ``b`` (the step after): linear for numbers (rounded where ``whole``: a step counter),
    element by element for arrays; a flag, text or anything else keeps ``a``."""
    if type(a) in (int, float) and type(b) in (int, float):
        v = a + (b - a) * w
        return round(v) if whole else v
    if type(a) is list and type(b) is list and len(a) == len(b):
        return [_between(x, z, w, whole) for x, z in zip(a, b, strict=True)]
    if type(a) is np.ndarray and type(b) is np.ndarray and a.shape == b.shape:  # CDR arrays
        if a.dtype.kind in "iuf" and b.dtype.kind in "iuf":  # in doubles, as lists of numbers
            a, b = a.astype(np.float64), b.astype(np.float64)
            v = a + (b - a) * w
            return np.round(v) if whole else v
    return b if a is None else a
