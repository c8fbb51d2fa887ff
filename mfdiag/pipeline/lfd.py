"""LFD, mfdiag's own level-following fault detector and estimator (docs/methods.md).

The paper's MF-DSMO and MF-DFOSME look at output *increments* through the CFDL model (4),
so a closed loop that compensates a sensor fault hides its level after one step. LFD
instead learns, from normal operation, what each agent's output is for the inputs it was
given and its own fault-free past, and follows the difference for as long as it lasts.
Per agent i, from its own data only:

    ŷ(k) = wᵀ φ(x(k-1), …, x(k-na), u(k-1), …, u(k-nb))                        (L1)
    d(k) = y(k) - ŷ(k),   z(k) = d(k) / s,   x(k) = y(k) - F̂(k)                 (L2)

φ holds a constant, up to three lagged x, the lagged inputs and, in the nonlinear
structures, products of the first lags, continued along their tangent outside the
calibration range (so the model extrapolates linearly with the slope it has at the edge
of its data): a polynomial NARX or Hammerstein FIR data model (Ljung 1999, System Identification,
§5.2), fitted by ridge least squares on fault-free data, its structure chosen per agent
by held-out simulation error. Only past inputs enter: in a closed loop u(k) already
reacts to y(k). x is the output with the current fault estimate removed: while healthy,
x = y and (L1) is a one-step predictor (equation error); while an alarm is on, x = ŷ and
(L1) runs as a simulation from the inputs (output error), so a sensor fault's level stays
in d instead of being absorbed (the two residual forms of parity equations: Isermann
2006, Fault-Diagnosis Systems, §10.2). Three channels of evidence, each divided by its
calibration quantile q_c:

    a1(k) = |z(k)|                                           instant level (Shewhart)
    m(k) = (1 - λ) m(k-1) + λ z(k),  a2 = |m| / √(λ/(2-λ))   EWMA mean (Roberts 1959)  (L3)
    e(k) = (1 - λ) e(k-1) + λ min(z², c²),  a3 = e            EWMA energy, clipped      (L4)
    S(k) = max_c a_c(k) / q_c                                                          (L5)

An alarm is raised when S(k) > h. While it is on, a fault model N(μ_f, σ_f²) follows d by
exponential forgetting (λ_f), and a CUSUM (Page 1954; Basseville & Nikiforov 1993, §2.2)
of the log-likelihood ratio (their (2.0.1)) of "healthy" against that fault model,

    ℓ(k) = ln N(d(k); 0, s²) - ln N(d(k); μ_f, σ_f²),   g(k) = max(0, g(k-1) + ℓ(k))   (L6)

clears it when g(k) > h_exit, or when the fault model itself has come back to "healthy"
(its Kullback-Leibler divergence from N(0, s²) below ½); a sample whose instant channel
alone is above h resets g to 0. So a bias keeps its alarm while it lasts and a pulse's
alarm ends with the pulse. The fault estimate is F̂(k) = d(k) while the alarm is on and 0
otherwise (L7): the output's deviation from what the fault-free data model predicts, the
sensor fault's definition (D11).

The threshold h is set for a requested per-sample false-alarm probability on fault-free
calibration data (:func:`calibrate`): empirical quantiles where the data resolve the rate,
else the peaks-over-threshold tail fit of SPOT (Siffer et al., KDD 2017, §3.2). Without a
calibration the detector calibrates itself on the first ``warmup`` samples after ``skip``
and is not ready until then.
"""

from __future__ import annotations

import hashlib
import math
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_fraction, check_positive
from mfdiag.pipeline.narx import (
    LMAX,
    STRUCTURES,
    TERMS,
    XMAX,
    combine,
    fit,
    lag_matrix,
    moments,
    phi,
    predict,
)
from mfdiag.pipeline.registry import Detection, Method, Sample, Uncalibrable
from mfdiag.pipeline.tail import thresholds_for

__all__ = [
    "DMAX",
    "LFD",
    "METHODS",
    "STRUCTURES",
    "TERMS",
    "LFDParams",
    "LFDResult",
    "LFDState",
    "calibrate",
    "calibration_of",
    "delayed",
    "input_delays",
    "lfd_init",
    "lfd_restart",
    "lfd_run",
    "lfd_step",
    "min_run",
    "preload",
    "same_period",
]

Array = NDArray[np.float64]

#: the quantile of each channel that normalises it in (L5)
CHANNEL_QUANTILE = 0.95
#: contiguous time blocks of each calibration run used as cross-validation folds
FOLDS = 5
#: the fewest samples a calibration run needs after ``skip``: two per input lag in each fold
MIN_SAMPLES = FOLDS * 2 * LMAX
#: the longest input delay d of (L1) a calibration looks for: u(k-d-1) … u(k-d-LMAX)
DMAX = 24


@dataclass(frozen=True, kw_only=True, slots=True)
class LFDParams:
    """LFD parameters; the tuples hold one calibration per agent (empty: calibrate online).

    Parameters
    ----------
    far
        Requested per-sample false-alarm probability of the calibrated threshold.
    skip
        Samples ignored at the start of every run (the loop's initial transient).
    warmup
        Without a calibration: samples after ``skip`` used to calibrate online (140: the
        paper's fault-free steps 10–149; on any other log, calibrate instead).
    lam, clip
        EWMA factor λ of (L3)-(L4) and the clip c of the energy channel (L4).
    forget, exit
        λ_f of the fault model and h_exit of the clearing CUSUM (L6).
    resolution
        The least deviation reported, as a fraction of the output's standard deviation
        in the calibration data: s of (L2) and every channel's alarm level in units of d
        are at least this floor (only noise-free data reach it).
    structure, coef, u_low, u_high, y_low, y_high, scale, sim_scale, channel_scale, threshold
        A calibration (:func:`calibrate`), per agent: the structure's name, w of (L1)
        over every term of :data:`TERMS` (0 where the structure has none), the input and
        output ranges of the nonlinear terms, s of (L2), the spread s_sim of (L1) run as
        a simulation (the healthy model of (L6)), q_1…q_3 of (L5), and h.
    delay
        Per agent, the input delay d of (L1), 0 … :data:`DMAX`: its input lags are
        u(k-d-1) … u(k-d-LMAX) (:func:`input_delays`). Empty: 0 for every agent (a
        calibration of mfdiag before delays, or one with none).
    period_ns, agents
        What the calibration data were (``mfdiag calibrate`` writes them, for every table
        of its file): their step period, the median interval between steps in ns, and
        their agents' labels in agent order (a tidy log's agent column, an MCAP log's u
        topics). A replay refuses a log of another period or other agents (0, empty:
        not known, not checked).
    """

    far: float = 0.001
    skip: int = 10
    warmup: int = 140
    lam: float = 0.2
    clip: float = 4.0
    forget: float = 0.3
    exit: float = 4.0
    resolution: float = 0.01
    structure: tuple[str, ...] = ()
    coef: tuple[tuple[float, ...], ...] = ()
    u_low: tuple[float, ...] = ()
    u_high: tuple[float, ...] = ()
    y_low: tuple[float, ...] = ()
    y_high: tuple[float, ...] = ()
    scale: tuple[float, ...] = ()
    sim_scale: tuple[float, ...] = ()
    channel_scale: tuple[tuple[float, ...], ...] = ()
    threshold: tuple[float, ...] = ()
    delay: tuple[int, ...] = ()
    period_ns: int = 0
    agents: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_fraction("far", self.far)
        if not (isinstance(self.skip, int) and self.skip >= 0):
            raise ValueError(f"skip must be an integer >= 0, got {self.skip!r}")
        if not (isinstance(self.warmup, int) and self.warmup >= MIN_SAMPLES):
            raise ValueError(f"warmup must be an integer >= {MIN_SAMPLES}, got {self.warmup!r}")
        check_fraction("lam", self.lam)
        check_positive("clip", self.clip)
        check_fraction("forget", self.forget)
        check_positive("exit", self.exit)
        check_positive("resolution", self.resolution, allow_zero=True)
        n = len(self.structure)
        short = [k for k in _CALIBRATION if len(getattr(self, k)) != n]
        if short:
            raise ValueError(
                f"a calibration needs one entry per agent in every field; {short[0]} has "
                f"{len(getattr(self, short[0]))} for {n} agents (a file from another "
                "mfdiag version? run mfdiag calibrate again)"
            )
        if not (isinstance(self.period_ns, int) and self.period_ns >= 0):
            raise ValueError(f"period_ns must be a whole number >= 0, got {self.period_ns!r}")
        if self.agents and len(self.agents) != n:
            raise ValueError(f"agents names {len(self.agents)} agents, the calibration has {n}")
        if self.delay and (
            len(self.delay) != n
            or not all(isinstance(d, int) and 0 <= d <= DMAX for d in self.delay)
        ):
            raise ValueError(
                f"delay needs one whole number in [0, {DMAX}] per agent ({n}), got "
                f"{list(self.delay)}"
            )
        if n:  # every agent's checks at once; the first failing agent says what failed
            ok = np.array([s in STRUCTURES and len(c) == len(TERMS) and len(q) == 3
                           for s, c, q in zip(self.structure, self.coef, self.channel_scale,
                                              strict=True)])  # fmt: skip
            if ok.all():
                coef, q = np.array(self.coef, dtype=float), np.array(self.channel_scale, float)
                fields = ("scale", "sim_scale", "threshold", "u_low", "u_high", "y_low", "y_high")
                sc, ss, th, ul, uh, yl, yh = (np.array(getattr(self, k), float) for k in fields)
                ok = (np.isfinite(coef).all(axis=1) & (sc > 0) & (ss > 0) & (th > 0)
                      & (ul <= uh) & (yl <= yh) & (q.min(axis=1) > 0))  # fmt: skip
            for i in np.flatnonzero(~ok)[:1].tolist():
                self._check_agent(i)

    def _check_agent(self, i: int) -> None:
        """Raise ValueError saying what is wrong with agent ``i``'s calibration."""
        if self.structure[i] not in STRUCTURES:
            raise ValueError(
                f"agent {i}: unknown structure {self.structure[i]!r}; "
                f"known: {', '.join(STRUCTURES)}"
            )
        if len(self.coef[i]) != len(TERMS) or not all(math.isfinite(v) for v in self.coef[i]):
            raise ValueError(
                f"agent {i}: coef needs {len(TERMS)} finite values, one per term of (L1) "
                "(a file from another mfdiag version? run mfdiag calibrate again)"
            )
        if not (self.scale[i] > 0 and self.sim_scale[i] > 0 and self.threshold[i] > 0):
            raise ValueError(f"agent {i}: scale, sim_scale and threshold must be > 0")
        if not (self.u_low[i] <= self.u_high[i] and self.y_low[i] <= self.y_high[i]):
            raise ValueError(f"agent {i}: a range's low end is above its high end")
        if len(self.channel_scale[i]) != 3 or min(self.channel_scale[i]) <= 0:
            raise ValueError(f"agent {i}: channel_scale needs three values > 0")
        raise AssertionError(f"agent {i}: the checks of all agents and of one disagree")

    @property
    def calibrated(self) -> bool:
        return bool(self.structure)

    def tiled(self, systems: int) -> LFDParams:
        """This calibration repeated for ``systems`` copies of its system side by side."""
        if systems == 1 or not self.calibrated:
            return self
        return self.picked(list(range(len(self.structure))) * systems)

    def picked(self, agents: Sequence[int]) -> LFDParams:
        """This calibration's ``agents``, in that order (an agent's entries repeated where
        it is named twice)."""
        picked: dict[str, Any] = {k: tuple(v[i] for i in agents)
                                  for k in _PER_AGENT if (v := getattr(self, k))}  # fmt: skip
        return replace(self, **picked)

    def uncalibrated(self) -> LFDParams:
        """These settings without the calibration."""
        empty: dict[str, Any] = {k: () for k in _PER_AGENT}
        return replace(self, period_ns=0, **empty)

    @property
    def delays(self) -> NDArray[np.int64] | None:
        """``delay`` as an array, None where every agent's is 0 (the stream then reads
        u(k) as it comes)."""
        return np.array(self.delay, dtype=np.int64) if any(self.delay) else None


#: how far two step periods may differ and still be one rate (clock jitter, rounding)
PERIOD_TOLERANCE = 0.05


def same_period(a: int, b: int) -> bool:
    """Whether two step periods (ns) are one rate, within ``PERIOD_TOLERANCE``; 0 (not
    known) matches any."""
    return not a or not b or abs(a - b) <= PERIOD_TOLERANCE * max(a, b)


#: the fields of a calibration with one entry per agent
_CALIBRATION = ("structure", "coef", "u_low", "u_high", "y_low", "y_high", "scale",
                "sim_scale", "channel_scale", "threshold")  # fmt: skip
#: and those with one per agent or none
_PER_AGENT = (*_CALIBRATION, "delay", "agents")


@dataclass(slots=True)
class LFDResult:
    score: Array
    """S(k) / h (L5): the alarm is raised above 1; 0 while not ready."""
    deviation: Array
    """d(k) (L2); 0 while not ready."""
    alarm: NDArray[np.bool_]
    fault_estimate: Array
    """F̂(k) (L7)."""
    ready: bool | NDArray[np.bool_]
    """False until calibrated (online: during the warm-up) and the input lags are filled;
    per agent (N,) once an agent has been silent (:func:`lfd_silence`)."""


# ----- calibration ------------------------------------------------------------------------
def calibrate(
    runs: Sequence[tuple[Array, Array]],
    params: LFDParams | None = None,
    systems: int = 1,
    search_delay: bool = False,
) -> LFDParams:
    """Learn the data model and the threshold of every agent from fault-free runs.

    ``runs`` holds (u, y) pairs of shape (K, M), each a contiguous run of normal operation;
    samples before ``params.skip`` are left out. Each run is cut into ``FOLDS`` time blocks
    and fold j is block j of every run (runs of one system under one reference can be
    identical when there is no noise; time blocks still differ in operating point). Per
    agent, the structure of :data:`STRUCTURES` with the least held-out *simulation* error
    is chosen (the alarm runs (L1) as a simulation); s, the channel scales and h come from
    the held-out one-step deviations, so in-sample optimism does not lower them; the
    final model is refitted on all the data. Raises ValueError on unusable runs.

    The M columns may hold ``systems`` systems of n = M / systems agents side by side
    (column g·n + i is agent i of system g): each is calibrated exactly as on its own,
    every step of the computation being one agent's alone but for h, which pools the
    agents of one system. So many runs of a dataset calibrate at once, bit for bit as one
    by one (:class:`mfdiag.pipeline.monitor.Monitor`'s ``runs``).

    With ``search_delay`` (one system's runs only) each agent's input delay d of (L1) is
    estimated (:func:`input_delays`), everything above is run again on the inputs so
    delayed (from ``skip`` + max d on), and an agent keeps its d > 0 only if the held-out
    simulation error of its best structure is then 1 % below that with d = 0 (so a delay
    earns its place as a bigger structure does). Without it (the online warm-up: 140
    samples do not tell a dead time) d = 0.
    """
    # data that overflow are refused by the checks ("no data model fits"), not by warnings
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        m = runs[0][0].shape[1] if runs else 0
        cal, err = _calibrate(runs, params, systems, np.zeros(m, dtype=np.int64))
        if not search_delay:
            return cal
        if systems > 1:  # one ready step for all lanes: one delay line each
            raise ValueError("an input delay is looked for on one system's runs only")
        # a delay must earn its place as a structure does: 1 % less held-out simulation
        # error of the agent's best structure on the delayed inputs
        late = input_delays(runs, cal.skip)
        if not late.any():
            return cal
        late_cal, late_err = _calibrate(runs, params, systems, late)
        delay = np.where(late_err < err * (1 - 1e-2), late, 0)
        if not delay.any():
            return cal
        if np.array_equal(delay, late):
            return late_cal
        return _calibrate(runs, params, systems, delay)[0]


def _calibrate(
    runs: Sequence[tuple[Array, Array]],
    params: LFDParams | None,
    systems: int,
    delay: NDArray[np.int64],
    ids: Sequence[int] = (),
) -> tuple[LFDParams, Array]:
    """:func:`calibrate` with the agents' inputs delayed by ``delay``: the calibration and
    each agent's held-out simulation error of its structure.

    Systems side by side whose data (and delays) are the same bytes are calibrated once,
    and not again in this process with the same settings (:data:`_SEEN`): each system's
    calibration is its own, so a copy's would be the same bits. A dataset's scenarios that
    differ only in their fault share the healthy warm-up of their seed (the 1,080 of
    docs/datasets.md's benchmark have 11 distinct ones, spread over 18 data files). ``ids``:
    the systems' numbers in the caller's order, for the error (default 0, 1, …)."""
    p = (params or LFDParams()).uncalibrated()
    if not runs:
        raise ValueError("calibration needs at least one run")
    m = runs[0][0].shape[1]
    if any(u.shape != y.shape or u.ndim != 2 or u.shape[1] != m for u, y in runs):
        raise ValueError("every calibration run needs u and y of the same shape (K, N)")
    if systems < 1 or m % systems:
        raise ValueError(f"{m} agents cannot be {systems} systems of equal size")
    n = m // systems
    lengths = [max(len(u) - p.skip, 0) for u, _ in runs]
    if min(len(u) for u, _ in runs) < min_run(p):
        raise ValueError(
            f"calibration needs at least {MIN_SAMPLES} samples per run after the first {p.skip}, "
            f"got {min(lengths)}"
        )
    named, ids = bool(ids) or systems > 1, ids or range(systems)
    if systems > 1 and delay.any():  # the data would start at the largest delay of all
        raise ValueError("systems side by side are calibrated without input delays")
    keys = [_system_key(p, runs, delay, slice(g * n, (g + 1) * n)) for g in range(systems)]
    with _SEEN_LOCK:
        done = {k: c for k in keys if (c := _SEEN.get(k)) is not None}
    first: dict[tuple[LFDParams, bytes], int] = {}  # each new system's data -> its first system
    for g, k in enumerate(keys):
        if k not in done:
            first.setdefault(k, g)
    if first:
        todo = list(first.values())
        cols = [g * n + i for g in todo for i in range(n)]
        some = runs if len(todo) == systems else [(u[:, cols], y[:, cols]) for u, y in runs]
        try:
            cal, err = _fit(some, p, len(todo), delay[cols], [ids[g] for g in todo], named)
        except Uncalibrable as exc:  # every copy of a failing system fails
            failed = {keys[g] for g in todo if ids[g] in exc.systems}
            raise Uncalibrable(str(exc), tuple(sorted(ids[g] for g in range(systems)
                                                      if keys[g] in failed))) from None  # fmt: skip
        for j, g in enumerate(todo):
            part = range(j * n, (j + 1) * n)
            done[keys[g]] = (cal, err) if len(todo) == 1 else (cal.picked(part), err[part])
        _remember({keys[g]: done[keys[g]] for g in todo})
    if systems == 1:
        return done[keys[0]]
    parts = [done[k] for k in keys]
    return _joined([c for c, _ in parts]), np.concatenate([e for _, e in parts])


#: systems' calibrations by their settings and data (:func:`_system_key`), first in first
#: out, at most ``SEEN_AGENTS`` agents in all: a dataset's scenarios that differ only in
#: their fault share the healthy warm-up of their seed, in one data file and across files
_SEEN: dict[tuple[LFDParams, bytes], tuple[LFDParams, Array]] = {}
_SEEN_LOCK = threading.Lock()
SEEN_AGENTS = 4096


def _system_key(
    p: LFDParams, runs: Sequence[tuple[Array, Array]], delay: NDArray[np.int64], cols: slice
) -> tuple[LFDParams, bytes]:
    """The settings and a digest (BLAKE2b) of one system's data: its columns ``cols`` of
    every run's u and y (with the runs' lengths and types), and its delays."""
    h = hashlib.blake2b(delay[cols].tobytes(), digest_size=32)
    for u, y in runs:
        us, ys = np.ascontiguousarray(u[:, cols]), np.ascontiguousarray(y[:, cols])
        h.update(repr((us.shape, us.dtype.str, ys.dtype.str)).encode())
        h.update(us.data)
        h.update(ys.data)
    return p, h.digest()


def _remember(new: dict[tuple[LFDParams, bytes], tuple[LFDParams, Array]]) -> None:
    """Keep these systems' calibrations, the oldest let go beyond ``SEEN_AGENTS`` agents
    in all."""
    with _SEEN_LOCK:
        _SEEN.update(new)
        agents = sum(len(err) for _, err in _SEEN.values())
        while agents > SEEN_AGENTS:
            agents -= len(_SEEN.pop(next(iter(_SEEN)))[1])


def _joined(parts: Sequence[LFDParams]) -> LFDParams:
    """Calibrations of systems side by side as one: each per-agent field the systems' in
    turn (each system calibrated alone, without input delays)."""
    per_agent: dict[str, Any] = {k: tuple(v for c in parts for v in getattr(c, k))
                                 for k in _PER_AGENT if getattr(parts[0], k)}  # fmt: skip
    return replace(parts[0], **per_agent)


def _fit(
    runs: Sequence[tuple[Array, Array]],
    p: LFDParams,
    systems: int,
    delay: NDArray[np.int64],
    ids: Sequence[int],
    named: bool,
) -> tuple[LFDParams, Array]:
    """:func:`_calibrate` of ``systems`` systems side by side, each fitted on its own data
    (no two alike needed); ``named``: an error names the system (its number in ``ids``)."""
    m = runs[0][0].shape[1]
    n = m // systems
    dmax = int(delay.max())
    # agent-first (M, K) segments: every statistic over time runs along the last axis
    us, ys, fold = [], [], []
    for u, y in runs:
        u, y = delayed(u, delay)[p.skip + dmax :], y[p.skip + dmax :]
        cut = [j * len(u) // FOLDS for j in range(FOLDS + 1)]
        for j in range(FOLDS):
            us.append(np.ascontiguousarray(u[cut[j] : cut[j + 1]].T))
            ys.append(np.ascontiguousarray(y[cut[j] : cut[j + 1]].T))
            fold.append(j)
    y_all = np.concatenate(ys, axis=1)
    u_all = np.concatenate(us, axis=1)
    rng = (u_all.min(axis=1), u_all.max(axis=1), y_all.min(axis=1), y_all.max(axis=1))
    lo, hi, ylo, yhi = (v[:, None] for v in rng)
    rows = [phi(lag_matrix(y)[:XMAX, :, LMAX:], lag_matrix(u)[:, :, LMAX:], lo, hi, ylo, yhi)
            for u, y in zip(us, ys, strict=True)]  # (M, K - LMAX, T)  # fmt: skip
    targets = [v[:, LMAX:] for v in ys]
    in_fold = [[s for s, f in enumerate(fold) if f == j] for j in range(FOLDS)]
    # w of every structure and fold, fitted on the other folds: (S, FOLDS, M, T)
    names = list(STRUCTURES)
    masks = [np.isin(np.array(TERMS), STRUCTURES[name]) for name in names]
    # one pass over the data: each segment's moments, combined per fold
    seg = [moments(r, t) for r, t in zip(rows, targets, strict=True)]
    train = (combine([seg[s] for s in range(len(seg)) if fold[s] != j]) for j in range(FOLDS))
    ws = np.stack([np.stack([fit(tr, mask) for mask in masks]) for tr in train], axis=1)
    n_s = len(names)
    # held-out simulation error of every structure: all structures as one set of lanes
    # (each lane's simulation is its own)
    sims = []
    for j in range(FOLDS):
        model = np.zeros((n_s, m, _jit().MODEL))
        model[:, :, : len(TERMS)] = ws[:, j]
        model[:, :, _jit().ULO : _jit().YHI + 1] = np.column_stack(rng)
        for s in in_fold[j]:
            lanes = (model.reshape(n_s * m, -1), np.tile(us[s], (n_s, 1)), np.tile(ys[s], (n_s, 1)))
            sims.append(_jit().simulate(*lanes).reshape(n_s, m, -1))
    sim = np.concatenate(sims, axis=2)
    errs = (sim * sim).mean(axis=2)  # (S, M)
    best, best_err = np.full(m, -1), np.full(m, np.inf)
    for k in range(n_s):  # in order; a bigger model must earn its place by 1 %
        take = np.isfinite(errs[k]) & (errs[k] < best_err * (1 - 1e-2))
        best, best_err = np.where(take, k, best), np.where(take, errs[k], best_err)
    if (best < 0).any():
        bad = np.flatnonzero(best < 0)
        failing = tuple(sorted({ids[int(i) // n] for i in bad}))
        where = f"agent {bad[0] % n}"
        where = f"system {ids[bad[0] // n]}, {where}" if named else where
        raise Uncalibrable(f"{where}: no data model fits the calibration data", failing)
    # (FOLDS, M, T): each agent's own structure
    fold_w = ws[best, :, np.arange(m)].transpose(1, 0, 2)
    held = [np.empty(0)] * len(rows)  # one-step d per segment, (M, K - LMAX)
    for j in range(FOLDS):
        for s in in_fold[j]:
            held[s] = targets[s] - predict(rows[s], fold_w[j][:, None, :])
    coef = np.empty((m, len(TERMS)))
    everything = combine(seg)
    for k, mask in enumerate(masks):
        pick = np.flatnonzero(best == k)
        if len(pick):
            coef[pick] = fit(everything, mask, pick)
    d_all = np.concatenate(held, axis=1)
    # s of (L2), no smaller than ``resolution`` of the output's spread: noise-free data
    # let the model fit to 1e-4 of it, and a healthy agent whose neighbours' fault moves
    # it off the calibrated trajectory then deviates by many s (docs/methods.md)
    floor = np.maximum(p.resolution * y_all.std(axis=1), 1e-12)
    s_ = np.maximum(np.sqrt((d_all * d_all).mean(axis=1)), floor)
    sim_scale = np.maximum(np.sqrt(best_err), s_)
    # the channels of (L3)-(L4) free of the latch (no alarm restarts them)
    chans = np.concatenate([_jit().channels(np.ascontiguousarray(d.T), s_, _constants(p))
                            for d in held])  # (K, 3, M)  # fmt: skip
    q = np.maximum(np.quantile(chans, CHANNEL_QUANTILE, axis=0), 1e-12)  # (3, M)
    scores = (chans / q).max(axis=1)  # (K, M)
    # each system's scores, (systems, K n): its block of agents, step by step
    group = scores.reshape(len(scores), systems, n).transpose(1, 0, 2).reshape(systems, -1)
    cal: dict[str, list[Any]] = {
        "structure": [names[k] for k in best.tolist()],
        "coef": [tuple(c) for c in coef.tolist()],
        "u_low": rng[0].tolist(), "u_high": rng[1].tolist(),
        "y_low": rng[2].tolist(), "y_high": rng[3].tolist(),
        "scale": s_.tolist(), "sim_scale": sim_scale.tolist(),
        "channel_scale": [tuple(c) for c in q.T.tolist()],
        # the latch lengthens a false alarm beyond the sample that raised it: the rate
        # asked of S is far / D, D the mean false-alarm length of the held-out folds' own
        # models run as the stream does, at a lower threshold (the 99 % quantile of S)
        "threshold": np.repeat(np.maximum(np.quantile(group, 0.99, axis=1), 1e-9), n).tolist(),
        "delay": delay.tolist() if dmax else [],
    }  # fmt: skip
    probe = replace(p, skip=0, **_fields({k: v for k, v in cal.items() if k != "delay"}))
    alarmed, entries = np.zeros(systems, np.int64), np.zeros(systems, np.int64)
    stream = lfd_init(probe, m).model  # the stream's model rows, each fold its own w
    assert stream is not None
    for s, j in enumerate(fold):
        mo = stream.copy()
        mo[:, : len(TERMS)] = fold_w[j]
        uk, yk = (np.ascontiguousarray(v.T) for v in (us[s], ys[s]))
        a = _alarms(mo, uk, yk, _constants(p), LMAX)[LMAX:]  # as LFD(probe) streams
        a = a.reshape(len(a), systems, n)
        alarmed += a.sum(axis=(0, 2))
        entries += (a[1:] & ~a[:-1]).sum(axis=(0, 2)) + a[0].sum(axis=1)
    length = np.where(entries > 0, alarmed / np.maximum(entries, 1), 1.0)
    h = np.maximum(thresholds_for(group, p.far / np.maximum(length, 1.0)), 1e-9).repeat(n)
    # no channel alarms on a deviation below the resolution: its level in units of d is
    # h q_c s (the energy's h q_3 s²), held at or above the floor
    level = np.stack([floor / s_, floor / s_, (floor / s_) ** 2]) / h
    cal["channel_scale"] = [tuple(c) for c in np.maximum(q, level).T.tolist()]
    cal["threshold"] = h.tolist()
    return replace(p, **_fields(cal)), best_err


def _fields(cal: dict[str, list[Any]]) -> dict[str, Any]:
    """The calibration fields of LFDParams from per-agent lists."""
    return {k: tuple(v) for k, v in cal.items()}


def _alarms(
    mo: Array, u: Array, y: Array, c: tuple[float, ...], ready_from: int
) -> NDArray[np.bool_]:
    """The alarms (K, N) of the stream of u, y (K, N) from fresh state rows, with model rows
    ``mo``, every agent ready from step ``ready_from`` (as a calibrated stream is)."""
    out, alarm = np.empty((3, *u.shape)), np.empty(u.shape, dtype=bool)
    _jit().run(np.zeros((u.shape[1], _jit().STATE)), mo, u, y, ready_from, c, out, alarm)
    return alarm


def delayed(u: Array, delay: NDArray[np.int64]) -> Array:
    """u (K, M) with column i delayed by ``delay[i]`` steps, 0 before the run starts (as the
    stream's delay line holds it): ũ_i(k) = u_i(k - d_i)."""
    if not delay.any():
        return u
    out = np.zeros_like(u)
    for i, d in enumerate(delay.tolist()):
        out[d:, i] = u[: len(u) - d, i]
    return out


def input_delays(runs: Sequence[tuple[Array, Array]], skip: int) -> NDArray[np.int64]:
    """Each agent's input delay d of (L1), from runs (u, y) of shape (K, M), samples before
    ``skip`` left out; 0 unless the data say otherwise.

    For every d in 0 … DMAX (as many as the runs' length allows) a linear ARX(3, 8) on
    u(k-d-1) … u(k-d-8) (x1…x3, u1…u8 of :data:`TERMS`, the input delayed by d) is
    fitted by least squares to all the runs and run as a simulation, as the structures
    are (:func:`calibrate`). A d > 0 is taken only if the least squared simulation error
    is 1 % below d = 0's (as a bigger structure must earn its place), and then the
    largest d within 1 % of the least: every d whose 8 lags cover the dead time fits
    alike, and the largest puts u1 of :data:`TERMS` at it, so that the structures with
    one or two input lags see the input. This is the loss-function estimate of the dead
    time nk of an ARX model (Ljung 1999, System Identification, §16.3 on model structure
    selection; MATLAB's ``delayest`` compares ARX losses over nk the same way, on
    one-step errors). The simulation error is used, not the one-step one: in a closed
    loop the outputs' own lags predict one step ahead without the input (docs/methods.md,
    "Input delay": on a plant with a 13-step dead time, the one-step errors of every d
    whose lags hold it were above d = 0's). Every agent's figures are its own."""
    m = runs[0][0].shape[1]
    reach = min(DMAX, min(len(u) for u, _ in runs) - skip - LMAX - MIN_SAMPLES)
    if reach < 1:
        return np.zeros(m, dtype=np.int64)
    start = LMAX + reach  # the rows every candidate delay has lags for
    linear = np.isin(np.array(TERMS), ("1", *(f"x{j}" for j in (1, 2, 3)),
                                       *(f"u{j}" for j in range(1, LMAX + 1))))  # fmt: skip
    segs = [(u[skip:], y[skip:]) for u, y in runs]  # (K, M)
    u_all = np.concatenate([u for u, _ in segs])
    y_all = np.concatenate([y for _, y in segs])
    rng = np.column_stack([u_all.min(axis=0), u_all.max(axis=0), y_all.min(axis=0),
                           y_all.max(axis=0)])  # fmt: skip
    lo, hi, ylo, yhi = (v[:, None] for v in rng.T)
    # agent-first (M, K) from the first row every candidate has lags for, on: y, its lags
    ys = [np.ascontiguousarray(y[start - LMAX :].T) for _, y in segs]
    y_lags = [lag_matrix(y)[:XMAX, :, LMAX:] for y in ys]
    losses = []
    for d in range(reach + 1):
        us = [np.ascontiguousarray(delayed(u, np.full(m, d))[start - LMAX :].T) for u, _ in segs]
        parts = [moments(phi(x, lag_matrix(u)[:, :, LMAX:], lo, hi, ylo, yhi), y[:, LMAX:])
                 for x, u, y in zip(y_lags, us, ys, strict=True)]  # fmt: skip
        model = np.zeros((m, _jit().MODEL))
        model[:, : len(TERMS)] = fit(combine(parts), linear)
        model[:, _jit().ULO : _jit().YHI + 1] = rng
        err = np.concatenate([_jit().simulate(model, u, y) for u, y in zip(us, ys, strict=True)],
                             axis=1)  # fmt: skip
        loss = (err * err).mean(axis=1)
        losses.append(np.where(np.isfinite(loss), loss, np.inf))
    loss = np.array(losses)  # (d, M)
    least = loss.min(axis=0)
    near = loss <= least * (1 + 1e-2)  # as good as the best, within 1 %
    latest = len(loss) - 1 - np.argmax(near[::-1], axis=0)
    return np.where(least < loss[0] * (1 - 1e-2), latest, 0).astype(np.int64)


# ----- the streaming stage ----------------------------------------------------------------
@dataclass(eq=False, slots=True)
class LFDState:
    """The stage's state; ``lfd_step`` updates it in place (its ``lanes``)."""

    n_agents: int
    source: LFDParams
    """The params this state was built for (a run cannot change them)."""
    k: int
    lanes: Array
    """One row per agent: its lags of u and of x (L2), and the evidence of (L3)-(L6)
    (the columns of :mod:`mfdiag.pipeline._lfdjit`)."""
    warm: list[tuple[Array, Array]]
    """Online calibration samples since the last gap or silence."""
    calibration: LFDParams | None = None
    """The calibration in force: the file's, or the one learnt online."""
    model: Array | None = None
    """``calibration`` as one row per agent: w, the four ranges, s, s_sim, q_1…q_3, h."""
    ready_from: int = 0
    systems: int = 1
    """Systems side by side (:func:`lfd_init`)."""
    constants: tuple[float, ...] = ()
    """:func:`_constants` of ``source``."""
    delays: NDArray[np.int64] | None = None
    """The calibration's input delays (:attr:`LFDParams.delays`), None: all 0."""
    history: Array | None = None
    """With delays: the last DMAX + 1 inputs, (N, DMAX + 1), u(k) at column k mod (DMAX+1)."""
    agent_from: NDArray[np.int64] | None = None
    """The step each agent is ready from after a silence (:func:`lfd_silence`); None: no
    agent has been silent, every agent is ready from ``ready_from``."""
    flags: tuple[NDArray[np.bool_], NDArray[np.bool_]] = (np.zeros(0, bool), np.zeros(0, bool))
    """Every agent not ready, and every agent ready: the step's flags while no agent has
    been silent."""
    warm_runs: list[tuple[Array, Array]] = field(default_factory=list)
    """The online calibration's stretches before the last gap or silence, (K, N) each, K
    at least ``MIN_SAMPLES`` (:func:`_cut_warmup`)."""
    warm_from: int = 0
    """The first step whose sample the warm-up may take (after a silent one)."""


#: whether numba, as it loads, may import scipy.linalg: its check that BLAS is there for
#: np.dot and np.linalg in compiled code (``numba.np.arraymath._check_blas``), about
#: 0.12 s of every process (docs/methods.md). LFD's kernels use neither. mfdiag's
#: commands set it False (``mfdiag.cli.main``): their processes compile nothing else. In a
#: library user's process numba keeps its check, and so its np.dot.
NUMBA_BLAS = True


@cache
def _jit() -> Any:
    """The compiled recursions, imported (with numba) and loaded at first use, not with
    mfdiag."""
    blas = "scipy.linalg.cython_blas"
    probe = NUMBA_BLAS or blas in sys.modules
    if not probe:  # numba's import of it then fails at once (numba: BLAS not available)
        sys.modules[blas] = None  # type: ignore[assignment]
    try:
        from mfdiag.pipeline import _lfdjit

        _lfdjit.load()
    finally:
        if not probe and sys.modules.get(blas, 0) is None:
            del sys.modules[blas]
    return _lfdjit


def preload() -> None:
    """Load the compiled recursions now, not at their first use: a process pool's parent
    before it forks (``mfdiag._proc.run_jobs``), so that its workers inherit them."""
    _jit()


def _constants(p: LFDParams) -> tuple[float, ...]:
    """λ, c², √(λ / (2 - λ)), λ_f and h_exit of (L3)-(L6), as the compiled step takes them."""
    return (p.lam, p.clip * p.clip, math.sqrt(p.lam / (2.0 - p.lam)), p.forget, p.exit)


def lfd_init(params: LFDParams, n_agents: int, systems: int = 1) -> LFDState:
    """The state for ``n_agents`` agents: ``systems`` systems of n_agents / systems agents
    side by side (agent g·n + i is agent i of system g), each calibrated online on its own
    data (:func:`calibrate`) and, with a calibration, each the calibration's system."""
    cal = params.tiled(systems)
    if cal.calibrated and len(cal.structure) != n_agents:
        raise ValueError(
            f"the LFD calibration is for {len(params.structure)} agents, the system has "
            f"{n_agents // systems}: calibrate on logs of this system"
        )
    s = LFDState(n_agents, params, 0, np.zeros((n_agents, _jit().STATE)), [], systems=systems,
                 constants=_constants(params),
                 flags=(np.zeros(n_agents, bool), np.ones(n_agents, bool)))  # fmt: skip
    if cal.calibrated:
        _set(s, cal, params.skip + LMAX)  # ready where calibration data start
    return s


def min_run(p: LFDParams) -> int:
    """The fewest steps a run of :func:`calibrate` needs: ``skip``, then ``MIN_SAMPLES``."""
    return p.skip + MIN_SAMPLES


def calibration_of(state: Any) -> LFDParams | None:
    """The calibration a method's state runs on, if it is LFD's and has one (its file's, or
    its online one once the warm-up is done)."""
    return state.calibration if isinstance(state, LFDState) else None


def _set(s: LFDState, c: LFDParams, ready_from: int) -> None:
    """Put calibration ``c`` in force, ready from step ``ready_from``: with input delays,
    once the lags of (L1) hold delayed inputs only (``DMAX`` steps later at most)."""
    s.delays = c.delays
    if s.delays is not None:
        ready_from += int(s.delays.max())
        s.history = np.zeros((s.n_agents, DMAX + 1))
    s.calibration, s.ready_from = c, ready_from
    ranges = (c.u_low, c.u_high, c.y_low, c.y_high, c.scale, c.sim_scale)
    s.model = np.ascontiguousarray(np.column_stack(
        [np.array(c.coef), *(np.array(v) for v in ranges), np.array(c.channel_scale),
         np.array(c.threshold)]
    ))  # fmt: skip


def _warm_needs(p: LFDParams, held: int) -> int:
    """The samples of the current stretch that end the online warm-up, ``held`` samples
    being kept from stretches before a gap: ``warmup`` in all, and at least ``MIN_SAMPLES``
    in this one."""
    return max(p.warmup - held, MIN_SAMPLES)


def lfd_step(p: LFDParams, s: LFDState, u: Array, y: Array) -> tuple[LFDState, LFDResult]:
    """Feed u(k), y(k); the result holds the decision and F̂(k)."""
    if p is not s.source and p != s.source:
        raise ValueError("LFD's parameters cannot change during a run; reset it")
    k = s.k
    s.k += 1
    u = np.ascontiguousarray(u, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    warming = s.calibration is None  # calibrating online: no sample of it is diagnosed
    if warming and k >= p.skip and k >= s.warm_from:
        s.warm.append((u, y))
        if len(s.warm) >= _warm_needs(p, sum(len(us) for us, _ in s.warm_runs)):
            runs = [*s.warm_runs, _stretch(s.warm)]
            s.warm, s.warm_runs = [], []
            # ready from k + 1 (an online calibration has no input delay)
            _set(s, calibrate(runs, replace(p, skip=0), s.systems), s.k)
    if s.delays is not None and s.history is not None:  # the delay line: ũ_i(k) = u_i(k - d_i)
        s.history[:, k % (DMAX + 1)] = u
        u = s.history[np.arange(s.n_agents), (k - s.delays) % (DMAX + 1)]
    # (L1)-(L7), every agent; not ready, the lags only take u(k) and y(k)
    ready = not warming and k >= s.ready_from
    out, alarm = np.empty((3, s.n_agents)), np.empty(s.n_agents, dtype=bool)
    model = s.model if ready and s.model is not None else _jit().IDLE
    # each agent's flag: all alike until one has been silent, then its own
    flags = s.flags[ready] if s.agent_from is None else (s.agent_from <= k) & ready
    _jit().step(s.lanes, model, u, y, flags, s.constants, out, alarm)
    return s, LFDResult(out[0], out[1], alarm, out[2], ready if s.agent_from is None else flags)


def lfd_run(p: LFDParams, s: LFDState, u: Array, y: Array) -> tuple[LFDState, LFDResult] | None:
    """Feed a whole run u, y (K, N) to a fresh state: bit for bit K calls of
    :func:`lfd_step`, in one compiled call (the online warm-up's calibration first, on the
    samples its step would have). The result's fields are (K, N), ``ready`` (K,). None,
    ``s`` untouched, where the state has been fed or the run ends before the warm-up."""
    if p is not s.source and p != s.source:
        raise ValueError("LFD's parameters cannot change during a run; reset it")
    if s.k or s.warm or s.warm_runs or s.agent_from is not None:
        return None
    u = np.ascontiguousarray(u, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    n_steps = len(u)
    if s.calibration is None:  # lfd_step calibrates at the step whose sample ends the warm-up
        end = p.skip + _warm_needs(p, 0) - 1
        if end >= n_steps:
            return None
        warm = (u[p.skip : end + 1].copy(), y[p.skip : end + 1].copy())
        _set(s, calibrate([warm], replace(p, skip=0), s.systems), end + 1)
    assert s.model is not None
    u_in = u
    if s.delays is not None and s.history is not None:  # the delay line, filled as at its end
        u_in = delayed(u, s.delays)
        for k in range(max(n_steps - DMAX - 1, 0), n_steps):
            s.history[:, k % (DMAX + 1)] = u[k]
    out, alarm = np.empty((3, *u.shape)), np.empty(u.shape, dtype=bool)
    _jit().run(s.lanes, s.model, u_in, y, s.ready_from, s.constants, out, alarm)
    s.k = n_steps
    ready = np.arange(n_steps) >= s.ready_from
    return s, LFDResult(out[0], out[1], alarm, out[2], ready)


class LFD:
    """Streaming LFD for all agents. ``step`` takes u(k) and y(k).

    Examples
    --------
    A bias of 0.5 on agent 0 from step 60 to 80 of a first-order plant, calibrated on two
    healthy runs of other seeds: the alarm follows it.

    >>> def run(seed, bias):
    ...     r = np.random.default_rng(seed)
    ...     u = r.standard_normal((120, 2)); x = np.zeros((120, 2))
    ...     for k in range(1, 120):
    ...         x[k] = 0.5 * x[k - 1] + u[k - 1]
    ...     y = x + 0.05 * r.standard_normal((120, 2))
    ...     y[60:80, 0] += bias
    ...     return u, y
    >>> det = LFD(calibrate([run(2, 0.0), run(3, 0.0)], LFDParams(skip=2)), 2)
    >>> u, y = run(4, 0.5)
    >>> alarms = np.array([det.step(u[k], y[k]).alarm for k in range(120)])
    >>> int(alarms[60:80, 0].sum()), int(alarms[82:, 0].sum())
    (20, 0)
    """

    def __init__(self, params: LFDParams, n_agents: int) -> None:
        self.params = params
        self.n_agents = n_agents
        self.reset()

    def reset(self) -> None:
        self.state = lfd_init(self.params, self.n_agents)

    @property
    def calibration(self) -> LFDParams | None:
        return self.state.calibration

    def step(self, u: Array, y: Array) -> LFDResult:
        self.state, out = lfd_step(self.params, self.state, u, y)
        return out


def _stretch(warm: list[tuple[Array, Array]]) -> tuple[Array, Array]:
    us, ys = (np.array(v) for v in zip(*warm, strict=True))
    return us, ys


def _cut_warmup(s: LFDState) -> None:
    """The online warm-up's stretch ends (a gap, a silence): kept as a calibration run of
    its own if it has ``MIN_SAMPLES`` (so no model is fitted across the cut), else let go;
    the warm-up goes on with the next stretch."""
    if len(s.warm) >= MIN_SAMPLES:
        s.warm_runs.append(_stretch(s.warm))
    s.warm = []


def lfd_restart(p: LFDParams, s: LFDState) -> LFDState:
    """After a gap: the lags, EWMAs and evidence emptied, ready again once the lags of
    (L1) hold samples after the gap only (``LMAX`` steps); an online calibration not yet
    done ends its stretch there (:func:`_cut_warmup`). The calibration is kept."""
    s.lanes = np.zeros_like(s.lanes)
    if s.calibration is None:
        _cut_warmup(s)
    else:
        late = 0 if s.delays is None else int(s.delays.max())
        s.ready_from = max(s.ready_from, s.k + LMAX + late)
    if s.history is not None:
        s.history[:] = 0.0
    return s


def lfd_silence(p: LFDParams, s: LFDState, agents: NDArray[np.bool_]) -> LFDState:
    """``agents`` are silent at the next step (their messages stopped: docs/files.md): their
    lags, EWMAs and evidence emptied, and each ready again once the lags of (L1) hold its
    samples after its silence only (``LMAX`` steps after its last silent step, and its input
    delay). An online calibration not yet done leaves the step out (its sample holds the
    silent agents' last values) and ends its stretch there (:func:`_cut_warmup`)."""
    s.lanes[agents] = 0.0
    if s.history is not None:
        s.history[agents] = 0.0
    if s.calibration is None:
        _cut_warmup(s)
        s.warm_from = s.k + 1
    if s.agent_from is None:
        s.agent_from = np.zeros(s.n_agents, dtype=np.int64)
    late = 0 if s.delays is None else s.delays[agents]
    s.agent_from[agents] = s.k + 1 + LMAX + late
    return s


def _detection(r: LFDResult) -> Detection:
    return Detection(r.score, 1.0, r.alarm, r.ready)


def _common() -> dict[str, Any]:
    def init(params: tuple[LFDParams], topology: Any) -> LFDState:
        return lfd_init(params[0], topology.n_agents)

    def init_lanes(params: tuple[LFDParams], topology: Any, runs: int) -> LFDState:
        return lfd_init(params[0], topology.n_agents * runs, runs)

    def step(params: tuple[LFDParams], state: LFDState, x: Sample) -> tuple[LFDState, LFDResult]:
        return lfd_step(params[0], state, x.u, x.y)

    def run(params: tuple[LFDParams], state: LFDState, u: Array, y: Array) -> Any:
        return lfd_run(params[0], state, u, y)

    def restart(params: tuple[LFDParams], state: LFDState) -> LFDState:
        return lfd_restart(params[0], state)

    def silence(params: tuple[LFDParams], state: LFDState, agents: NDArray[np.bool_]) -> LFDState:
        return lfd_silence(params[0], state, agents)

    return dict(tables=("lfd",), params=(LFDParams,), init=init, step=step, uses_graph=False,
                uses_theta=False, init_lanes=init_lanes, calibrated=lambda p: p[0].calibrated,
                run=run, restart=restart, silence=silence, load=preload,
                per_step=False, equations="(L1)-(L7), docs/methods.md")  # fmt: skip


_ENGINE = _common()
METHODS = (
    Method(name="lfd", role="detector", read=_detection, **_ENGINE,
           summary="mfdiag's level-following detector, calibrated on normal operation"),
    Method(name="lfd", role="estimator", read=lambda r: r.fault_estimate, **_ENGINE,
           summary="mfdiag's level-following estimate: the deviation while the alarm is on"),
)  # fmt: skip
