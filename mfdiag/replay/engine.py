"""The replay loop: a log in, sample by sample through the monitor, diagnosis files out.

Everything is streamed: a step is read, diagnosed, scored and buffered for writing, so
memory does not grow with the log (output buffers are flushed every ``FLUSH_ROWS`` rows).
Outputs are written under ``.tmp`` names and renamed when closed, which happens on
success, on damage met part-way through the log and on Ctrl-C alike: whatever was
diagnosed is in finished, valid files.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from mfdiag import __version__
from mfdiag._config import to_dict
from mfdiag._io import write_text
from mfdiag.exits import EXIT_BAD_INPUT
from mfdiag.logs import LogError, LogStep, Source
from mfdiag.logs.records import check_encoding
from mfdiag.pipeline.lfd import LFDParams, calibration_of, same_period
from mfdiag.pipeline.monitor import (
    DetectorName,
    EstimatorName,
    Monitor,
    MonitorParams,
    MonitorResult,
    MonitorTrace,
    lanes,
    run_monitor,
)
from mfdiag.pipeline.narx import LMAX
from mfdiag.pipeline.registry import Uncalibrable, get
from mfdiag.replay.metrics import StreamScore
from mfdiag.replay.outputs import BackgroundWriter, Block, DiagnosisWriter

__all__ = [
    "ReplayOptions",
    "ReplayResult",
    "Sink",
    "replay",
    "replay_all",
    "replay_into",
    "replay_many",
    "replay_runs",
]

Array = NDArray[np.float64]

#: rows (steps × agents) per output block
FLUSH_ROWS = 65536
#: the most runs :func:`replay_many` reads and steps side by side at once (their steps are
#: held in memory)
LANES = 256


#: the --rate range: slower or faster than this, a step's sleep is not representable
RATES = (1e-6, 1e6)


@dataclass(frozen=True, kw_only=True)
class ReplayOptions:
    """What to run on the log, over which steps, how fast.

    ``start`` and ``end`` are step indices of the log (``end`` exclusive); the monitor
    starts fresh at ``start``. ``rate`` paces the replay at that multiple of log time
    (None: as fast as possible).
    """

    detector: DetectorName = "lfd"
    estimator: EstimatorName = "lfd"
    start: int = 0
    end: int | None = None
    rate: float | None = None
    score_from: int = 0
    """Metrics count steps k >= this only (every step is still diagnosed and written)."""
    background_writer: bool = True
    """Write the outputs from a second process (Linux), beside reading and diagnosing."""
    encoding: str = "json"
    """diagnosis.mcap's diagnosis topic as ``json`` or ROS 2 ``cdr`` (docs/files.md)."""
    monitor: MonitorParams = field(default_factory=MonitorParams)

    def __post_init__(self) -> None:
        self.monitor_params  # noqa: B018 - MonitorParams checks the detector and estimator
        if self.start < 0 or (self.end is not None and self.end <= self.start):
            raise ValueError(f"need 0 <= start < end, got start={self.start}, end={self.end}")
        check_encoding(self.encoding)
        if self.rate is not None and not (RATES[0] <= self.rate <= RATES[1]):
            raise ValueError(
                f"rate must be a multiple of log time from {RATES[0]:g} to {RATES[1]:g}, "
                f"got {self.rate}"
            )

    @property
    def monitor_params(self) -> MonitorParams:
        """``monitor`` with this replay's detector and estimator."""
        return dataclasses.replace(self.monitor, detector=self.detector, estimator=self.estimator)


@dataclass(frozen=True)
class ReplayResult:
    metrics: dict[str, Any]
    """The content of metrics.json."""
    steps: int
    """Steps diagnosed."""
    error: LogError | None
    """The damage that stopped the replay early, if any."""
    interrupted: bool
    """Stopped by Ctrl-C."""
    files: tuple[Path, ...]


class _Block:
    """Up to ``cap`` consecutive steps of monitor results and truth, as arrays."""

    def __init__(self, cap: int, n: int) -> None:
        self.cap, self.rows = cap, 0
        self.k = np.empty(cap, np.int64)
        self.t_ns = np.empty(cap, np.int64)
        self.threshold = np.empty(cap)
        self.ready = np.empty(cap, bool)
        self.reference = np.empty(cap)
        self.residual = np.empty((cap, n))
        self.alarm = np.empty((cap, n), bool)
        self.fault_estimate = np.empty((cap, n))
        self.u = np.empty((cap, n))
        self.y = np.empty((cap, n))
        self.output = np.empty((cap, n))  # true output where known, else y
        self.fault = np.empty((cap, n))
        self.faulty = np.empty((cap, n), bool)
        # the samples not diagnosed: an agent silent, or not ready on its own after it
        self.muted = np.zeros((cap, n), bool)
        self.silent = np.zeros((cap, n), bool)  # the agents silent (LogStep.silent)
        self.any_muted = False  # in the rows so far

    def add(self, step: LogStep, res: MonitorResult) -> None:
        i = self.rows
        ready, muted = res.ready, step.silent
        if isinstance(ready, np.ndarray):  # per agent, once an agent has been silent
            muted = ~ready if muted is None else muted | ~ready
            ready = bool(ready.any())
        self.k[i], self.t_ns[i], self.threshold[i], self.ready[i] = (
            step.k, step.t_ns, res.threshold, ready
        )  # fmt: skip
        self.residual[i], self.alarm[i], self.fault_estimate[i] = (
            res.residual, res.alarm, res.fault_estimate
        )  # fmt: skip
        if step.silent is not None:
            self.silent[i] = step.silent
        if muted is not None and muted.any():  # no alarm, residual or estimate there
            self.muted[i], self.any_muted = muted, True
            self.residual[i, muted], self.alarm[i, muted], self.fault_estimate[i, muted] = (
                0.0, False, 0.0
            )  # fmt: skip
        self.reference[i] = step.reference
        self.u[i], self.y[i] = step.u, step.y
        self.output[i] = step.y if step.output is None else step.output
        if step.faulty is not None:  # a mapping may give faulty alone: the true fault is
            self.faulty[i] = step.faulty  # then NaN, as the tidy reader's
            self.fault[i] = np.nan if step.fault is None else step.fault
        self.rows = i + 1

    def arrays(self) -> Block:
        """Copies of the filled rows of what the output files hold."""
        m = self.rows
        names = ("k", "t_ns", "threshold", "ready", "residual", "alarm", "fault_estimate")
        out = {name: getattr(self, name)[:m].copy() for name in names}
        if self.any_muted:
            out["muted"], out["silent"] = self.muted[:m].copy(), self.silent[:m].copy()
        return out

    def score(self, score: StreamScore, truth: bool, start: int) -> None:
        """Add the rows with k >= ``start`` to ``score``."""
        m = self.rows
        _score_rows(score, truth, start, self.k[:m], self.alarm[:m], self.ready[:m],
                    self.fault_estimate[:m], self.output[:m], self.reference[:m],
                    self.fault[:m], self.faulty[:m], self.u[:m], self.y[:m],
                    self.muted[:m] if self.any_muted else None)  # fmt: skip

    def clear(self) -> None:
        """Empty, for the next rows."""
        self.rows = 0
        if self.any_muted:
            self.muted[:] = self.silent[:] = False
            self.any_muted = False


def _score_rows(
    score: StreamScore, truth: bool, start: int, k: NDArray[np.int64], alarm: NDArray[np.bool_],
    ready: NDArray[np.bool_], estimate: Array, output: Array, reference: Array,
    fault: Array | None, faulty: NDArray[np.bool_] | None, u: Array, y: Array,
    muted: NDArray[np.bool_] | None = None,
) -> None:  # fmt: skip
    """Add consecutive rows (steps) with k >= ``start`` to ``score``: the truth (``fault``,
    ``faulty``) counts where ``truth``; the inputs ``u`` and outputs ``y`` against the
    calibration's range (:func:`_envelope`). ``muted`` ``(B, N)``: samples not diagnosed
    (a silent agent's), which count in no figure."""
    i, m = int(np.searchsorted(k, start)), len(k)
    if i >= m:
        return
    keep = None if muted is None else ~muted[i:m]
    r = ready[i:m] if keep is None else ready[i:m, None] & keep  # per sample
    score.update(int(k[i]), alarm[i:m], r, faulty[i:m] if truth and faulty is not None
                 else None)  # fmt: skip
    if truth and fault is not None:
        score.update_estimate(estimate[i:m], fault[i:m], keep)
    score.update_tracking(output[i:m], reference[i:m], keep)
    score.update_envelope(int(k[i]), u[i:m], y[i:m], alarm[i:m], r)


def _envelope(
    score: StreamScore, params: MonitorParams, runs: int, monitor: Monitor | None = None
) -> StreamScore:
    """``score`` told the range of u and y in the calibration data where there is one: LFD's
    file calibration (``mfdiag calibrate`` writes it whatever the methods), repeated for
    ``runs`` side by side, or, without one, the online calibration of the ``monitor``'s LFD
    once it is done; an alarm near it counts when the agent was outside at most ``LMAX``
    steps before (the longest input lag of (L1))."""
    lfd: LFDParams | None = params.lfd.tiled(runs)
    if monitor is not None and not params.lfd.calibrated:
        lfd = next(filter(None, (calibration_of(monitor.state(role))
                                 for role in ("detector", "estimator"))), None)  # fmt: skip
    if lfd is not None and lfd.calibrated and len(lfd.u_low) == score.n:  # else another system's
        how = "file" if params.lfd.calibrated else "online"
        score.set_envelope(lfd.u_low, lfd.u_high, lfd.y_low, lfd.y_high, LMAX, how)
    return score


class _Pacer:
    """Sleep so that step times follow log time at ``rate``× on a monotonic clock.

    Each target is computed from the first step, never from the previous one, so
    sleeping late does not accumulate drift (ros2 bag play's convention).
    """

    def __init__(self, rate: float) -> None:
        self.rate = rate
        self.origin: tuple[int, float] | None = None

    def wait(self, t_ns: int) -> None:
        if self.origin is None:
            self.origin = (t_ns, time.monotonic())
            return
        t0, m0 = self.origin
        delay = m0 + (t_ns - t0) / 1e9 / self.rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)


class Sink(Protocol):
    """Where a replay's blocks go (:class:`DiagnosisWriter`, or a dataset's collector)."""

    def write(self, b: Block) -> None: ...

    def close(self) -> tuple[Path, ...]: ...


def replay(
    source: Source,
    out: Path,
    options: ReplayOptions | None = None,
    on_progress: Callable[[int], None] | None = None,
) -> ReplayResult:
    """Diagnose ``source`` sample by sample and write the outputs of docs/files.md to ``out``.

    Damage in the log (:class:`LogError`) and Ctrl-C stop the replay; the outputs and
    metrics then cover every step before it, and the result says why it stopped.
    """
    opts = options or ReplayOptions()
    try:
        monitor = _monitor(source, opts)  # parameters that do not fit the log: no output
        if opts.monitor_params.lfd.period_ns:  # nor a calibration of another rate
            head, error = _read(source, PERIOD_STEPS + 1)
            if error is None and len(head) > PERIOD_STEPS:
                if (late := _period_error(source.path, [st.t_ns for st in head], opts)) is not None:
                    raise late
    except LogError:
        close = getattr(source.steps, "close", None)
        if close is not None:
            close()  # the steps read so far: the reader's file
        source.close()  # and if none was
        raise
    if opts.monitor_params.lfd.period_ns:
        rest = source.steps if error is None else iter(())
        source = dataclasses.replace(source, steps=itertools.chain(_again(head, error), rest))
    background = opts.background_writer and BackgroundWriter.available()
    writer = (BackgroundWriter if background else DiagnosisWriter)(
        out, source.n_agents, opts.detector, _meta(source, opts), opts.encoding
    )
    return _with_metrics(replay_into(source, writer, opts, on_progress, monitor), out)


def _monitor(source: Source, opts: ReplayOptions) -> Monitor:
    """The monitor of ``opts`` for ``source``'s graph; raises LogError (exit 3) naming the
    log where the parameters do not fit it (a calibration of another system, or of other
    agents)."""
    lfd = opts.monitor_params.lfd
    if lfd.agents and source.labels and tuple(source.labels) != lfd.agents:
        order = " (the same, in another order)" if set(source.labels) == set(lfd.agents) else ""
        raise LogError(
            f"{source.path}: its agents are {list(source.labels)[:6]}, the calibration's "
            f"{list(lfd.agents)[:6]}{order}: map the log's agents in the calibration's "
            "order, or calibrate on logs of this system",
            EXIT_BAD_INPUT,
        )
    try:
        return Monitor(opts.monitor_params, source.topology)
    except ValueError as exc:
        raise LogError(f"{source.path}: {exc}", EXIT_BAD_INPUT) from None


#: steps whose median interval is held against the calibration's period (before LFD is
#: ready: nothing is diagnosed by then)
PERIOD_STEPS = 16


def _period_error(path: Path, t_ns: Sequence[int], opts: ReplayOptions) -> LogError | None:
    """A LogError if the first steps' times ``t_ns`` step at another rate than the
    calibration's data (``[monitor.lfd] period_ns``), else None."""
    want = opts.monitor_params.lfd.period_ns
    got = int(np.median(np.diff(np.asarray(t_ns, dtype=np.int64)).astype(np.float64)))
    if same_period(want, got):
        return None
    return LogError(
        f"{path}: its first {len(t_ns)} steps are {got / 1e6:g} ms apart, the calibration's "
        f"logs {want / 1e6:g} ms ([monitor.lfd] period_ns): its data models are for that "
        "rate; calibrate on logs of this rate",
        EXIT_BAD_INPUT,
    )


def replay_all(
    sources: Sequence[Source], outs: Sequence[Path], options: ReplayOptions | None = None
) -> list[ReplayResult]:
    """:func:`replay` of every source into its directory, through :func:`replay_many` (runs
    side by side where the methods allow it), the outputs written in this process. A
    Ctrl-C propagates, its runs not yet written leaving no ``.tmp`` file behind (those done
    are complete, without metrics.json)."""
    opts = options or ReplayOptions()
    sinks = [DiagnosisWriter(out, s.n_agents, opts.detector, _meta(s, opts), opts.encoding)
             for s, out in zip(sources, outs, strict=True)]  # fmt: skip
    try:
        results = replay_many(sources, sinks, opts)
    except BaseException:
        for sink in sinks:
            sink.abort()
        raise
    return [_with_metrics(r, out) for r, out in zip(results, outs, strict=True)]


def _meta(source: Source, opts: ReplayOptions) -> dict[str, str]:
    return {
        "mfdiag_version": __version__,
        "log": str(source.path),
        "detector": opts.detector,
        "estimator": opts.estimator,
        "monitor": json.dumps(to_dict(opts.monitor)),
    }


def _with_metrics(result: ReplayResult, out: Path) -> ReplayResult:
    path = out / "metrics.json"
    write_text(path, json.dumps(result.metrics, indent=2, allow_nan=False) + "\n")
    return dataclasses.replace(result, files=(*result.files, path))


def replay_into(
    source: Source,
    outputs: Sink,
    options: ReplayOptions | None = None,
    on_progress: Callable[[int], None] | None = None,
    monitor: Monitor | None = None,
) -> ReplayResult:
    """:func:`replay` with the blocks going to ``outputs`` and no metrics.json; ``monitor``:
    one built for it already (:func:`_monitor`)."""
    opts = options or ReplayOptions()
    n = source.n_agents
    monitor = monitor if monitor is not None else _monitor(source, opts)
    score = StreamScore(n)
    block = _Block(max(1, FLUSH_ROWS // n), n)

    def flush() -> None:
        try:
            if block.rows:
                if score.window < 0:  # a file's range, or an online calibration's once done
                    _envelope(score, opts.monitor_params, 1, monitor)
                block.score(score, source.has_truth, opts.score_from)
                outputs.write(block.arrays())
        finally:  # never write a block twice, even if Ctrl-C lands mid-write
            block.clear()

    pacer = _Pacer(opts.rate) if opts.rate else None
    times: list[int] | None = [] if opts.monitor_params.lfd.period_ns else None
    error: LogError | None = None
    interrupted = False
    done = gaps = silent = 0
    # overflow in a stage gives a non-finite diagnosis, which stops the replay below with
    # one line; numpy's warnings would only add noise to stderr
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            for step in source.steps:
                if step.k < opts.start:
                    continue
                if opts.end is not None and step.k >= opts.end:
                    break
                if pacer is not None:
                    pacer.wait(step.t_ns)
                if times is not None:  # a calibration of another rate: stop before any alarm
                    times.append(step.t_ns)
                    if len(times) > PERIOD_STEPS:
                        if (late := _period_error(source.path, times, opts)) is not None:
                            raise late
                        times = None
                if step.gap:  # steps were lost: no lag spans the gap
                    monitor.restart()
                    gaps += 1
                if step.silent is not None:  # agents whose messages stopped
                    monitor.silence(step.silent)
                    silent += int(step.silent.sum())
                try:
                    res = monitor.step(step.k - opts.start, step.u, step.y)
                except ValueError as exc:  # e.g. an online calibration the data cannot support
                    raise LogError(f"{source.path}: step {step.k}: {exc}", EXIT_BAD_INPUT) from None
                # one dot product (~1 µs): NaN and ±inf in either, or absurd sizes, show
                if not math.isfinite(res.residual.dot(res.fault_estimate)):
                    raise LogError(  # a result that may be wrong is never written as one
                        f"{source.path}: step {step.k}: the diagnosis is not finite (|y| up to "
                        f"{float(np.abs(step.y).max()):.3g}); rescale the log's units",
                        EXIT_BAD_INPUT,
                    )
                block.add(step, res)
                done += 1
                if block.rows == block.cap:
                    flush()
                if on_progress is not None and done % 256 == 0:
                    on_progress(done)
    except LogError as exc:
        error = exc
    except KeyboardInterrupt:
        interrupted = True
    finally:
        try:
            flush()
        finally:
            files = outputs.close()
    if done == 0 and error is None and not interrupted:
        # nothing diagnosed is never a success: a mapping that binds no message of the
        # log, a --start past its end, or a tolerance that groups no step
        dropped = source.unaligned()
        hint = (
            f"every step was dropped ({dropped} messages): a step needs more than half of its "
            "fields within --tolerance of its first message; check --tolerance (or "
            "--time-field)"
            if dropped
            else "check that the mapping's topics and fields are in the log and that --start "
            "is before its end"
        )
        error = LogError(
            f"{source.path}: no step to diagnose (from step {opts.start}); {hint}", EXIT_BAD_INPUT
        )
    metrics = _metrics(source, opts, calibration(opts.monitor_params), score, done, error,
                       interrupted, gaps, silent)  # fmt: skip
    return ReplayResult(metrics, done, error, interrupted, files)


def _metrics(
    source: Source, opts: ReplayOptions, cal: dict[str, str], score: StreamScore, done: int,
    error: LogError | None, interrupted: bool, gaps: int = 0, silent: int = 0,
) -> dict[str, Any]:  # fmt: skip
    """The content of metrics.json (docs/files.md); ``cal``: :func:`calibration`."""
    n = source.n_agents
    return {
        "mfdiag_version": __version__,
        "log": str(source.path),
        "steps": done,
        "n_agents": n,
        "agent_labels": list(source.labels) or [str(i) for i in range(n)],
        "complete": error is None and not interrupted,
        "stopped_by": str(error) if error else ("interrupted" if interrupted else None),
        "has_truth": source.has_truth,
        "topology": source.topology_source,
        "integrity": source.integrity,
        "unaligned_messages": source.unaligned(),
        "filled_messages": source.filled(),
        "gaps": gaps,
        "silent_samples": silent,
        "calibration": cal,
        "envelope": score.envelope(),
        "detector": opts.detector,
        "estimator": opts.estimator,
        "methods": _merge(
            {opts.detector: score.detection()},
            {
                opts.estimator: {
                    "estimation_rmse": _round(score.estimation_rmse()),
                    "fault_rms": _round(score.fault_rms()),
                }
            },
        ),
        "tracking_rmse": _round(score.tracking_rmse()),
    }


def replay_many(
    sources: Sequence[Source], outputs: Sequence[Sink], options: ReplayOptions | None = None
) -> list[ReplayResult]:
    """:func:`replay_into` of every source into its sink, with the same results bit for bit.

    Where the detector and estimator treat each agent alone (:func:`lanes`: they read no
    graph), runs with the same number of agents and steps are diagnosed side by side by one
    monitor (its ``runs``), a step of all of them at a time (LFD: the whole run in one
    compiled call, :meth:`Monitor.run`): the cost of a step barely grows
    with the number of agents, so many short runs (a dataset's scenarios) go many times
    faster than one by one. The steps of up to ``LANES`` runs are held in memory until they
    are done, so this is for short runs; a run whose log is damaged, whose calibration
    fails or whose diagnosis is not finite is replayed alone, so it stops and says so as
    :func:`replay` does.
    """
    opts = options or ReplayOptions()
    if _plain(opts) or len(sources) < 2:
        return [replay_into(s, o, opts) for s, o in zip(sources, outputs, strict=True)]
    results: list[ReplayResult] = []
    for first in range(0, len(sources), LANES):  # at most LANES runs' steps held at once
        part = range(first, min(first + LANES, len(sources)))
        read = [_read(sources[r]) for r in part]
        runs = [_run_of(steps, sources[r].has_truth) if error is None else None
                for r, (steps, error) in zip(part, read, strict=True)]  # fmt: skip
        again = [dataclasses.replace(sources[r], steps=_again(*read[i]))
                 for i, r in enumerate(part)]  # fmt: skip
        results += _replay_runs(again, runs, [outputs[r] for r in part], opts)
    return results


@dataclass(frozen=True, slots=True)
class Run:
    """A whole run's steps k = 0 … T-1 as arrays: what :func:`replay_runs` diagnoses."""

    t_ns: NDArray[np.int64]
    u: Array
    """(T, n), as ``y``."""
    y: Array
    reference: Array
    """(T,), NaN where the log has none."""
    output: Array
    """(T, n): the true output where known, else y (what tracking is scored on)."""
    fault: Array | None = None
    """(T, n), NaN where only ``faulty`` is known; None without truth, as ``faulty``."""
    faulty: NDArray[np.bool_] | None = None

    def steps(self) -> Iterator[LogStep]:
        """The run as a reader gives it."""
        for k in range(len(self.t_ns)):
            st = LogStep(k, int(self.t_ns[k]), self.u[k], self.y[k], float(self.reference[k]))
            st.output = self.output[k]
            if self.faulty is not None and self.fault is not None:
                st.fault, st.faulty = self.fault[k], self.faulty[k]
            yield st


def replay_runs(
    sources: Sequence[Source], runs: Sequence[Run], outputs: Sequence[Sink],
    options: ReplayOptions | None = None,
) -> list[ReplayResult]:  # fmt: skip
    """:func:`replay_many` of runs already in memory as arrays (a dataset's scenarios):
    ``sources`` say what each run is (their ``steps`` are not read)."""
    opts = options or ReplayOptions()
    again = [dataclasses.replace(s, steps=r.steps()) for s, r in zip(sources, runs, strict=True)]
    if _plain(opts):
        return [replay_into(s, o, opts) for s, o in zip(again, outputs, strict=True)]
    return _replay_runs(again, list(runs), outputs, opts)


def _plain(opts: ReplayOptions) -> bool:
    """Whether runs must be replayed one by one (a window, pacing, or methods that read
    the graph)."""
    return bool(opts.start or opts.end is not None or opts.rate) or not lanes(opts.monitor_params)


def _replay_runs(
    sources: Sequence[Source], runs: Sequence[Run | None], outputs: Sequence[Sink],
    opts: ReplayOptions,
) -> list[ReplayResult]:  # fmt: skip
    """Runs of equal size side by side, the rest (None, or left out) alone from their
    sources' steps."""
    results: dict[int, ReplayResult] = {}
    groups: dict[tuple[int, int, bool], dict[int, Run]] = {}  # by size: run id -> run
    checked = bool(opts.monitor_params.lfd.period_ns)  # a calibration's period
    for r, run in enumerate(runs):
        head = [] if run is None or not checked else run.t_ns[: PERIOD_STEPS + 1].tolist()
        if len(head) > PERIOD_STEPS and _period_error(sources[r].path, head, opts) is not None:
            continue  # alone, where it stops and says so
        if run is not None and len(run.t_ns):
            key = (sources[r].n_agents, len(run.t_ns), sources[r].has_truth)
            groups.setdefault(key, {})[r] = run
    cal = calibration(opts.monitor_params)
    for side in groups.values():
        ids = list(side)
        shared = _lanes(list(side.values()), sources[ids[0]], opts, ids)
        if shared is not None:
            kept, trace, monitor = shared
            results.update(_emit([sources[r] for r in kept], [side[r] for r in kept], trace,
                                 [outputs[r] for r in kept], opts, cal, kept, monitor))  # fmt: skip
    return [results[r] if r in results else replay_into(sources[r], outputs[r], opts)
            for r in range(len(sources))]  # fmt: skip


def _read(source: Source, most: int | None = None) -> tuple[list[LogStep], LogError | None]:
    """The source's steps (at most ``most``), and the LogError that ended them, if any."""
    steps: list[LogStep] = []
    try:
        steps.extend(itertools.islice(source.steps, most))
    except LogError as exc:
        return steps, exc
    return steps, None


def _again(steps: list[LogStep], error: LogError | None) -> Iterator[LogStep]:
    yield from steps
    if error is not None:
        raise error


def _run_of(steps: list[LogStep], truth: bool) -> Run | None:
    """The steps as a :class:`Run`, or None if they are not k = 0, 1, …, carry the truth
    on some steps only or follow a gap (such a log is replayed alone)."""
    if not steps or any(st.k != k or st.gap for k, st in enumerate(steps)):
        return None
    has = [st.faulty is not None for st in steps]
    if truth and not all(has):
        return None
    u, y = np.array([st.u for st in steps]), np.array([st.y for st in steps])
    output = np.array([st.y if st.output is None else st.output for st in steps])
    fault = faulty = None
    if truth:
        nan = np.full(u.shape[1], np.nan)
        fault = np.array([nan if st.fault is None else st.fault for st in steps])
        faulty = np.array([st.faulty for st in steps], dtype=bool)
    t_ns = np.array([st.t_ns for st in steps], np.int64)
    reference = np.array([st.reference for st in steps], np.float64)
    return Run(t_ns, u, y, reference, output, fault, faulty)


def _lanes(
    runs: list[Run], first: Source, opts: ReplayOptions, ids: list[int]
) -> tuple[list[int], MonitorTrace, Monitor] | None:
    """The ids of the runs of equal size stepped side by side (run i's agents are the
    columns i·n …), their trace and the monitor at its end; runs whose calibration fails or
    whose diagnosis is not finite are left out (replayed alone). None: no two runs share."""
    while len(ids) > 1:
        try:
            return ids, *_side_by_side(runs, first, opts)
        except _LeaveOut as exc:
            keep = [i for i in range(len(ids)) if i not in exc.runs]
            runs, ids = [runs[i] for i in keep], [ids[i] for i in keep]
        except ValueError:  # a failure not tied to one run: every run alone
            return None
    return None


class _LeaveOut(Exception):
    def __init__(self, runs: set[int]) -> None:
        self.runs = runs


#: above this a diagnosis may overflow where replay's check (a dot product) would say so
_HUGE = 1e150


def _side_by_side(
    runs: list[Run], first: Source, opts: ReplayOptions
) -> tuple[MonitorTrace, Monitor]:
    n = first.n_agents
    monitor = Monitor(opts.monitor_params, first.topology, runs=len(runs))
    u = np.concatenate([r.u for r in runs], axis=1)
    y = np.concatenate([r.y for r in runs], axis=1)
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            trace = run_monitor(monitor, u, y)
    except Uncalibrable as exc:
        raise _LeaveOut(set(exc.systems)) from None
    size = np.maximum(np.abs(trace.residual), np.abs(trace.fault_estimate))
    bad = ~(size <= _HUGE).all(axis=0)  # NaN too
    if bad.any():
        raise _LeaveOut({int(i) // n for i in np.flatnonzero(bad)})
    return trace, monitor


def _emit(
    sources: list[Source], runs: list[Run], trace: MonitorTrace, outputs: list[Sink],
    opts: ReplayOptions, cal: dict[str, str], ids: list[int], monitor: Monitor,
) -> dict[int, ReplayResult]:  # fmt: skip
    """What :func:`replay_into` makes of each run (``ids``) from its columns of the runs'
    trace (``monitor`` at its end): the same blocks (``FLUSH_ROWS`` rows of one run each)
    and the same scores, all runs scored as one set of agents (:meth:`StreamScore.part`
    splits them)."""
    n, steps = sources[0].n_agents, len(runs[0].t_ns)
    truth = sources[0].has_truth
    cols = [slice(i * n, (i + 1) * n) for i in range(len(runs))]
    output = np.concatenate([r.output for r in runs], axis=1)
    reference = np.repeat(np.stack([r.reference for r in runs], axis=1), n, axis=1)
    fault = faulty = None
    if truth:
        fault = np.concatenate([r.fault for r in runs], axis=1)
        faulty = np.concatenate([r.faulty for r in runs], axis=1)
    u = np.concatenate([r.u for r in runs], axis=1)
    y = np.concatenate([r.y for r in runs], axis=1)
    score = _envelope(StreamScore(n * len(runs)), opts.monitor_params, len(runs), monitor)
    cap = max(1, FLUSH_ROWS // n)
    try:
        for i in range(0, steps, cap):
            rows = slice(i, min(i + cap, steps))
            k = np.arange(rows.start, rows.stop, dtype=np.int64)
            _score_rows(score, truth, opts.score_from, k, trace.alarm[rows], trace.ready[rows],
                        trace.fault_estimate[rows], output[rows], reference[rows],
                        None if fault is None else fault[rows],
                        None if faulty is None else faulty[rows], u[rows], y[rows])  # fmt: skip
            for run, out, c in zip(runs, outputs, cols, strict=True):
                out.write({"k": k.copy(), "t_ns": run.t_ns[rows].copy(),
                           "threshold": trace.threshold[rows].copy(),
                           "ready": trace.ready[rows].copy(),
                           "residual": trace.residual[rows, c].copy(),
                           "alarm": trace.alarm[rows, c].copy(),
                           "fault_estimate": trace.fault_estimate[rows, c].copy()})  # fmt: skip
    finally:
        files = [out.close() for out in outputs]
    return {r: ReplayResult(_metrics(src, opts, cal, score.part(c), steps, None, False), steps,
                            None, False, f)
            for r, src, c, f in zip(ids, sources, cols, files, strict=True)}  # fmt: skip


def calibration(params: MonitorParams) -> dict[str, str]:
    """How each method of ``params`` that learns from normal operation was calibrated:
    ``file`` (a calibration in its parameters) or ``online`` (on the log's own first steps)."""
    out = {}
    for role, name in (("detector", params.detector), ("estimator", params.estimator)):
        m = get(role, name)  # type: ignore[arg-type]
        if m.calibrated is not None:
            out[name] = "file" if m.calibrated(params.tables(m)) else "online"
    return out


def _merge(*per_method: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """One entry per method: the Kalman filter can be both detector and estimator."""
    out: dict[str, dict[str, Any]] = {}
    for d in per_method:
        for name, figures in d.items():
            out.setdefault(name, {}).update(figures)
    return out


def _round(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else round(v, 6)
