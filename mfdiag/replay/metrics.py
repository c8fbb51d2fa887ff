"""Metrics of a run: tracking and estimation RMSE, detection figures (docs/metrics.md).

:func:`rmse` and :func:`first_alarm_steps` work on whole arrays; :class:`StreamScore`
accumulates the same figures one step at a time, in memory that does not grow with the log.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["StreamScore", "first_alarm_steps", "rmse"]


def rmse(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    """Root mean square of ``a - b`` over every step and agent."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return float(np.sqrt(np.mean(d * d)))


def first_alarm_steps(alarm: NDArray[np.bool_], start: int) -> list[int | None]:
    """Per agent, the first step k >= ``start`` with an alarm, or None if there is none."""
    after = np.asarray(alarm)[start:]
    hit: list[bool] = np.asarray(after.any(axis=0)).tolist()
    first: list[int] = (np.asarray(after.argmax(axis=0)) + start).tolist()
    return [f if h else None for f, h in zip(first, hit, strict=True)]


class StreamScore:
    """Detection, estimation and tracking figures accumulated block by block.

    Per sample (step and agent) with ground truth, in the manner of fddbenchmark:
    false-alarm rate = alarms on healthy samples / healthy samples; missed-detection
    rate = samples under fault without alarm / samples under fault. Only samples where
    the detector is ready count. A *fault episode* is a maximal run of steps under fault
    on one agent; its detection delay is the first alarm in it minus its first step.
    Blocks are consecutive steps; memory does not grow with the number of blocks.

    Examples
    --------
    >>> import numpy as np
    >>> sc = StreamScore(1)
    >>> faulty = np.array([[0], [0], [1], [1], [1]], bool)
    >>> alarm = np.array([[0], [1], [0], [1], [1]], bool)
    >>> sc.update(0, alarm[:3], np.ones(3, bool), faulty[:3])
    >>> sc.update(3, alarm[3:], np.ones(2, bool), faulty[3:])
    >>> d = sc.detection()
    >>> d["false_alarm_rate"], d["missed_detection_rate"], d["first_alarm_step"]
    (0.5, 0.333333, [3])
    >>> d["detection_delay_steps"], d["fault_episodes"], d["detected_episodes"]
    (1.0, 1, 1)
    """

    def __init__(self, n_agents: int) -> None:
        n = n_agents
        self.n = n
        self.steps = 0
        self.alarms = np.zeros(n, dtype=np.int64)
        self.healthy = np.zeros(n, dtype=np.int64)
        self.false = np.zeros(n, dtype=np.int64)
        self.under_fault = np.zeros(n, dtype=np.int64)
        self.missed = np.zeros(n, dtype=np.int64)
        self.was_faulty = np.zeros(n, dtype=bool)
        self.episode_start = np.zeros(n, dtype=np.int64)
        self.episode_detected = np.zeros(n, dtype=bool)
        self.episodes = np.zeros(n, dtype=np.int64)
        self.detected = np.zeros(n, dtype=np.int64)
        self.delay_sum = np.zeros(n, dtype=np.int64)
        self.first_onset = np.full(n, -1, dtype=np.int64)
        self.first_alarm = np.full(n, -1, dtype=np.int64)
        self.truth = False
        # sums of squares per agent, each summed over time along a contiguous axis
        # (:func:`_over_time`), so an agent's sums do not depend on which agents are scored
        # with it (:meth:`part`)
        self.est_sq = np.zeros(n)
        self.fault_sq = np.zeros(n)
        self.est_count = np.zeros(n, dtype=np.int64)
        self.track_sq = np.zeros(n)
        self.track_count = np.zeros(n, dtype=np.int64)
        # the calibration data's range of u and y per agent (set_envelope), and what the
        # log did beyond it
        self.window = -1  # -1: no envelope
        self.envelope_from = ""  # "file" or "online": the calibration that gave it
        self.u_low = self.u_high = self.y_low = self.y_high = np.zeros(n)
        self.outside = np.zeros(n, dtype=np.int64)
        self.beyond = np.zeros(n)
        self.alarms_outside = np.zeros(n, dtype=np.int64)
        self.last_outside = np.full(n, _NEVER, dtype=np.int64)

    def part(self, agents: slice) -> StreamScore:
        """The figures of some of the agents alone: what a score of those agents' columns
        only would hold, bit for bit (a dataset's scenarios scored side by side)."""
        out = StreamScore.__new__(StreamScore)
        for name, value in vars(self).items():
            setattr(out, name, value[agents].copy() if isinstance(value, np.ndarray) else value)
        out.n = len(out.alarms)
        return out

    def update(
        self,
        k0: int,
        alarm: NDArray[np.bool_],
        ready: NDArray[np.bool_],
        faulty: NDArray[np.bool_] | None,
    ) -> None:
        """Steps ``k0 …``: alarms ``(B, N)``, ready ``(B,)`` or per sample ``(B, N)``, truth
        flags ``(B, N)`` or None."""
        b = len(alarm)
        self.steps += b
        self.alarms += alarm.sum(axis=0)
        if faulty is None:
            return
        self.truth = True
        r = ready if ready.ndim == 2 else ready[:, None]
        self.healthy += (~faulty & r).sum(axis=0)
        self.false += (alarm & ~faulty & r).sum(axis=0)
        self.under_fault += (faulty & r).sum(axis=0)
        self.missed += (faulty & ~alarm & r).sum(axis=0)
        new = faulty & ~np.vstack([self.was_faulty, faulty[:-1]])
        hit = faulty & alarm
        busy = new.any(axis=0) | (hit.any(axis=0) & ~self.episode_detected)
        for a in np.flatnonzero(busy).tolist():
            self._episodes(a, k0, np.flatnonzero(new[:, a]), np.flatnonzero(hit[:, a]))
        self.was_faulty = faulty[-1].copy()
        onset = self.first_onset
        ks = np.arange(k0, k0 + b)[:, None]
        late = alarm & (onset >= 0) & (ks >= onset) & (self.first_alarm < 0)
        has = late.any(axis=0)
        self.first_alarm[has] = k0 + late.argmax(axis=0)[has]

    def _episodes(self, a: int, k0: int, starts: NDArray[np.intp], hits: NDArray[np.intp]) -> None:
        """Episode bookkeeping of agent ``a`` over one block (rows ``starts`` open one)."""
        bounds = [*starts.tolist(), None]
        segments = [(0, bounds[0]), *itertools.pairwise(bounds)]
        for i, (lo, hi) in enumerate(segments):
            assert lo is not None  # only the last segment has no end, never one without start
            if i > 0:  # a new episode opens at row lo
                self.episodes[a] += 1
                self.episode_start[a] = k0 + lo
                self.episode_detected[a] = False
                if self.first_onset[a] < 0:
                    self.first_onset[a] = k0 + lo
            if self.episode_detected[a]:
                continue
            j = np.searchsorted(hits, lo)
            if j < len(hits) and (hi is None or hits[j] < hi):
                self.episode_detected[a] = True
                self.detected[a] += 1
                self.delay_sum[a] += k0 + int(hits[j]) - self.episode_start[a]

    def update_estimate(
        self, estimate: NDArray[np.float64], fault: NDArray[np.float64],
        keep: NDArray[np.bool_] | None = None,
    ) -> None:  # fmt: skip
        """Estimates against the true fault, both ``(B, N)``; ``keep``: the samples that
        count ``(B, N)``, None: all."""
        if keep is not None:  # adding 0 leaves a sum as it was
            estimate, fault = np.where(keep, estimate, 0.0), np.where(keep, fault, 0.0)
        d = estimate - fault
        self.est_sq += _over_time(d * d)
        self.fault_sq += _over_time(fault * fault)
        self.est_count += len(d) if keep is None else keep.sum(axis=0)

    def update_tracking(
        self, output: NDArray[np.float64], reference: NDArray[np.float64],
        keep: NDArray[np.bool_] | None = None,
    ) -> None:  # fmt: skip
        """Outputs ``(B, N)`` against the reference, ``(B,)`` or one per agent ``(B, N)``;
        samples without one, or not in ``keep`` ``(B, N)``, are skipped."""
        ref = reference if reference.ndim == 2 else reference[:, None]
        has = np.broadcast_to(np.isfinite(ref), output.shape)
        if keep is not None:
            has = has & keep
        d = np.where(has, output - ref, 0.0)  # adding 0 leaves a sum as it was
        self.track_sq += _over_time(d * d)
        self.track_count += has.sum(axis=0)

    def set_envelope(
        self, u_low: Any, u_high: Any, y_low: Any, y_high: Any, window: int, calibration: str
    ) -> None:
        """Per agent, the range of u and y in the calibration data (of a ``calibration``
        "file" or "online"); an alarm sample counts as near the edge when the agent was
        outside at most ``window`` steps before it."""
        self.envelope_from = calibration
        self.u_low, self.u_high, self.y_low, self.y_high = (
            np.array(v, dtype=np.float64) for v in (u_low, u_high, y_low, y_high)
        )  # fmt: skip
        self.window = window

    def update_envelope(
        self, k0: int, u: NDArray[np.float64], y: NDArray[np.float64],
        alarm: NDArray[np.bool_], ready: NDArray[np.bool_],
    ) -> None:  # fmt: skip
        """Steps ``k0 …``: inputs, outputs and alarms ``(B, N)`` against the envelope, where
        the detector is ready (``(B,)`` or per sample ``(B, N)``: a run's first transient,
        which a calibration skips too, does not count)."""
        if self.window < 0:
            return
        gap = np.maximum(
            _beyond(np.maximum(self.u_low - u, u - self.u_high), self.u_high - self.u_low),
            _beyond(np.maximum(self.y_low - y, y - self.y_high), self.y_high - self.y_low),
        )
        gap = np.where(ready if ready.ndim == 2 else ready[:, None], gap, 0.0)
        out = gap > 0
        self.outside += out.sum(axis=0)
        self.beyond = np.maximum(self.beyond, gap.max(axis=0))
        ks = np.arange(k0, k0 + len(u))[:, None]
        last = np.maximum.accumulate(np.where(out, ks, _NEVER), axis=0)
        last = np.maximum(last, self.last_outside)
        self.alarms_outside += (alarm & (ks - last <= self.window)).sum(axis=0)
        self.last_outside = last[-1].copy()

    def envelope(self) -> dict[str, Any] | None:
        """What the log did beyond the calibration data's range (docs/metrics.md); None
        without one."""
        if self.window < 0:
            return None
        return {
            "outside_samples": self.outside.tolist(),
            "max_beyond": [round(v, 4) if math.isfinite(v) else None for v in self.beyond.tolist()],
            "alarm_samples_outside": self.alarms_outside.tolist(),
            "window_steps": self.window,
            "calibration": self.envelope_from,
        }

    def detection(self) -> dict[str, Any]:
        """The detector's figures (docs/metrics.md); None where undefined."""
        out: dict[str, Any] = {"alarm_samples": int(self.alarms.sum())}
        if not self.truth:
            return out
        det = self.detected.sum()
        per_agent = [
            round(float(s / d), 4) if d else None
            for s, d in zip(self.delay_sum, self.detected, strict=True)
        ]
        out.update(
            detection_delay_steps=round(float(self.delay_sum.sum() / det), 4) if det else None,
            detection_delay_steps_per_agent=per_agent,
            false_alarm_rate=_ratio(self.false.sum(), self.healthy.sum()),
            missed_detection_rate=_ratio(self.missed.sum(), self.under_fault.sum()),
            first_alarm_step=[int(v) if v >= 0 else None for v in self.first_alarm],
            fault_episodes=int(self.episodes.sum()),
            detected_episodes=int(det),
        )
        return out

    def estimation_rmse(self) -> float | None:
        return _root_mean(self.est_sq, self.est_count)

    def fault_rms(self) -> float | None:
        """RMS of the true fault over the same samples: the RMSE of estimating zero."""
        return _root_mean(self.fault_sq, self.est_count)

    def tracking_rmse(self) -> float | None:
        return _root_mean(self.track_sq, self.track_count)


def _over_time(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per agent, the sum over the steps of ``v`` (B, N): each agent's values summed as
    one contiguous run (numpy's pairwise sum), whatever N is."""
    return np.ascontiguousarray(v.T).sum(axis=1)


#: the step of an agent that was never outside its envelope
_NEVER = np.iinfo(np.int64).min // 2


def _beyond(d: NDArray[np.float64], width: NDArray[np.float64]) -> NDArray[np.float64]:
    """How far past an edge a value is, ``d`` > 0, in widths of its range (inf for a range
    of zero width); 0 inside."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d > 0, d / width, 0.0)


def _root_mean(sq: NDArray[np.float64], count: NDArray[np.int64]) -> float | None:
    total = int(count.sum())
    return float(np.sqrt(sq.sum() / total)) if total else None


def _ratio(a: int, b: int) -> float | None:
    return round(float(a / b), 6) if b else None
