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

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_fraction, check_positive
from mfdiag.pipeline.tail import threshold_for

__all__ = ["LFD", "STRUCTURES", "TERMS", "LFDParams", "LFDResult", "calibrate"]

Array = NDArray[np.float64]

#: the longest input memory of any structure
LMAX = 8
#: the longest output memory of any structure (na of (L1))
XMAX = 3
#: the regressors φ of (L1); a bar marks a term continued linearly outside the calibration
#: range (:func:`_nonlinear`)
TERMS: tuple[str, ...] = (
    "1", *(f"x{j}" for j in range(1, XMAX + 1)), *(f"u{j}" for j in range(1, LMAX + 1)),
    "ū1²", "ū2²", "ū1·x̄1", "x̄1²", "ū1·x̄1²",
)  # fmt: skip
_T = {t: i for i, t in enumerate(TERMS)}
_FIR = ("1", "u1", "u2", "u3", "u4", "u5", "u6", "u7", "u8")
_NL = ("ū1·x̄1", "x̄1²", "ū1²", "ū1·x̄1²")
#: candidate structures of (L1), by name (fir<nb>, [n]arx<na><nb>, q: squared inputs):
#: the terms each uses
STRUCTURES: dict[str, tuple[str, ...]] = {
    "fir2": _FIR[:3],
    "fir3": _FIR[:4],
    "fir5": _FIR[:6],
    "fir3q": (*_FIR[:4], "ū1²", "ū2²"),
    "fir8q": (*_FIR, "ū1²", "ū2²"),
    "arx11": ("1", "x1", "u1"),
    "arx12": ("1", "x1", "u1", "u2"),
    "arx22": ("1", "x1", "x2", "u1", "u2"),
    "arx33": ("1", "x1", "x2", "x3", "u1", "u2", "u3"),
    "narx11": ("1", "x1", "u1", *_NL),
    "narx12": ("1", "x1", "u1", "u2", *_NL),
    "narx22": ("1", "x1", "x2", "u1", "u2", *_NL),
}
#: the quantile of each channel that normalises it in (L5)
CHANNEL_QUANTILE = 0.95
#: ridge penalty on standardised regressors, relative to the number of samples
RIDGE = 1e-6
#: contiguous time blocks of each calibration run used as cross-validation folds
FOLDS = 5
#: the fewest samples a calibration run needs after ``skip``: two per input lag in each fold
MIN_SAMPLES = FOLDS * 2 * LMAX
#: how far, in widths of its calibration range, x extrapolates in (L1) (:func:`_held`)
EXTRAPOLATE = 1.0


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
        for i in range(n):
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

    @property
    def calibrated(self) -> bool:
        return bool(self.structure)

    def uncalibrated(self) -> LFDParams:
        """These settings without the calibration."""
        empty: dict[str, Any] = {k: () for k in _CALIBRATION}
        return replace(self, **empty)


_CALIBRATION = ("structure", "coef", "u_low", "u_high", "y_low", "y_high", "scale",
                "sim_scale", "channel_scale", "threshold")  # fmt: skip


@dataclass(frozen=True, slots=True)
class LFDResult:
    score: Array
    """S(k) / h (L5): the alarm is raised above 1; 0 while not ready."""
    deviation: Array
    """d(k) (L2); 0 while not ready."""
    alarm: NDArray[np.bool_]
    fault_estimate: Array
    """F̂(k) (L7)."""
    ready: bool
    """False until calibrated (online: during the warm-up) and the input lags are filled."""


# ----- the data model (L1)-(L2) -------------------------------------------------------
def _held(v: Array, lo: Array | float, hi: Array | float) -> Array:
    """The fed-back regressor x held inside its calibration range [lo, hi] widened by
    ``EXTRAPOLATE`` of its width on each side, so a simulation of (L1) whose slope in x at
    the edge of the data exceeds 1 cannot diverge; the inputs are not held (no feedback)."""
    margin = EXTRAPOLATE * (np.asarray(hi) - np.asarray(lo))
    return np.clip(v, lo - margin, hi + margin)


def _square(v: Array, lo: Array | float, hi: Array | float) -> Array:
    """v² inside [lo, hi], continued along its tangent outside: c² + 2c(v - c), c = v clipped."""
    c = np.clip(v, lo, hi)
    return c * c + 2 * c * (v - c)


def _nonlinear(u1: Array, u2: Array, x: Array, lo: Array, hi: Array, ylo: Array, yhi: Array,
               ) -> tuple[Array, ...]:  # fmt: skip
    """The nonlinear terms of φ: inside the calibration range as written, outside it
    continued along their tangent at its edge, f(ū, x̄) + ∇f(ū, x̄)·(u - ū, x - x̄) with ū,
    x̄ the values clipped to the range. So (L1) extrapolates linearly with the slope it has
    at the edge of its data (continuous with its first derivative there)."""
    a, c = np.clip(u1, lo, hi), np.clip(x, ylo, yhi)
    da, dc = u1 - a, x - c
    return (
        _square(u1, lo, hi),  # ū1²
        _square(u2, lo, hi),  # ū2²
        a * c + c * da + a * dc,  # ū1·x̄1
        _square(x, ylo, yhi),  # x̄1²
        a * c * c + c * c * da + 2 * a * c * dc,  # ū1·x̄1²
    )


def _phi(x_lags: Array, u_lags: Array, lo: Array, hi: Array, ylo: Array, yhi: Array) -> Array:
    """φ of (L1) for every agent (or row): x_lags (XMAX, M) and u_lags (LMAX, M), row j-1
    holding lag j -> (len(TERMS), M)."""
    x_lags = _held(x_lags, ylo, yhi)
    nl = _nonlinear(u_lags[0], u_lags[1], x_lags[0], lo, hi, ylo, yhi)
    return np.vstack([np.ones_like(x_lags[0]), x_lags, u_lags, *nl])


def _lags(u: Array) -> Array:
    """(LMAX, K): row j-1 holds u(k-j) at column k (0 before the run starts)."""
    k_n = len(u)
    return np.stack([np.concatenate([np.zeros(j), u[: k_n - j]]) for j in range(1, LMAX + 1)])


def _fit(xs: Sequence[Array], ts: Sequence[Array], mask: NDArray[np.bool_]) -> Array:
    """Ridge least squares of (L1) on the terms in ``mask`` (regressor rows (K, T)),
    standardised (the constant is not penalised); the full-length coefficient vector."""
    x, t = np.vstack(xs)[:, mask], np.concatenate(ts)
    mu, sd = x[:, 1:].mean(axis=0), x[:, 1:].std(axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    xs_ = np.column_stack([np.ones(len(x)), (x[:, 1:] - mu) / sd])
    pen = RIDGE * len(t) * np.eye(x.shape[1])
    pen[0, 0] = 0.0
    w = np.linalg.solve(xs_.T @ xs_ + pen, xs_.T @ t)
    b = w[1:] / sd
    out = np.zeros(len(mask))
    out[mask] = np.concatenate([[w[0] - float(mu @ b)], b])
    return out


def _simulate(w: Array, y: Array, lags: Array, rng: tuple[float, float, float, float]) -> Array:
    """d = y - ŷ of (L1) run as a simulation (x = ŷ) from row LMAX on, x starting at y:
    the terms in x of :func:`_phi` written out for one agent, for speed."""
    lo, hi, ylo, yhi = rng
    # the terms that do not involve x, for every row at once
    sq1, sq2 = _square(lags[0], lo, hi), _square(lags[1], lo, hi)
    base = w[0] + w[_T["u1"] : _T["u1"] + LMAX] @ lags + w[_T["ū1²"]] * sq1 + w[_T["ū2²"]] * sq2
    w1, w2, w3, wux, wxx, wuxx = (
        float(w[_T[t]]) for t in ("x1", "x2", "x3", "ū1·x̄1", "x̄1²", "ū1·x̄1²")
    )
    a_ = np.clip(lags[0], lo, hi)
    ua, du, b = a_.tolist(), (lags[0] - a_).tolist(), base.tolist()
    margin = EXTRAPOLATE * (yhi - ylo)
    xlo, xhi = ylo - margin, yhi + margin
    # x(k-1), x(k-2), x(k-3), held
    x1, x2, x3 = (min(max(float(y[LMAX - j]), xlo), xhi) for j in (1, 2, 3))
    out = []
    for k in range(LMAX, len(y)):
        a, c = ua[k], min(max(x1, ylo), yhi)
        dc = x1 - c
        x = (b[k] + w1 * x1 + w2 * x2 + w3 * x3 + wux * (a * c + c * du[k] + a * dc)
             + wxx * (c * c + 2 * c * dc)
             + wuxx * (a * c * c + c * c * du[k] + 2 * a * c * dc))  # fmt: skip
        out.append(x)
        x1, x2, x3 = min(max(x, xlo), xhi), x1, x2
    return y[LMAX:] - np.array(out)


@dataclass(frozen=True, slots=True)
class _Evidence:
    """Per-agent state of (L3)-(L6): the EWMAs, the alarm and its fault model."""

    m: Array
    e: Array
    on: NDArray[np.bool_]
    g: Array
    mu: Array
    var: Array

    @classmethod
    def start(cls, n: int) -> _Evidence:
        z = np.zeros(n)
        return cls(z, z, np.zeros(n, dtype=bool), z, z, z)


def _evidence_step(
    st: _Evidence, d: Array, s: Array, s_sim: Array, q: Array, thr: Array, p: LFDParams
) -> tuple[_Evidence, Array, Array]:
    """One step of (L3)-(L6) for every agent: (state, a / q of shape (3, N), S / h).

    s is the spread of healthy one-step deviations, s_sim that of simulated ones: while
    an alarm is on, (L1) runs as a simulation, so (L6) judges d against N(0, s_sim²)."""
    z = d / s
    lam = p.lam
    # (L3)-(L4)
    m = (1.0 - lam) * st.m + lam * z
    e = (1.0 - lam) * st.e + lam * np.minimum(z * z, p.clip * p.clip)
    a = np.stack([np.abs(z), np.abs(m) / math.sqrt(lam / (2.0 - lam)), e]) / q
    # (L5)
    score = a.max(axis=0) / thr
    on = st.on
    # (L6): ℓ = ln N(d; 0, s²) - ln N(d; μ_f, σ_f²), judged by the fault model so far
    s2 = s_sim * s_sim
    fvar = np.maximum(st.var, s2)
    ratio = fvar / s2
    log_ratio = np.log(ratio)
    llr = 0.5 * ((d - st.mu) ** 2 / fvar - d * d / s2 + log_ratio)
    # the instant channel alone above h resets the CUSUM; the smoothed channels still
    # remember a fault that has just ended, so they may raise an alarm but not hold one
    strong = np.abs(d) / (s_sim * q[0]) > thr
    g = np.where(on & ~strong, np.maximum(0.0, st.g + llr), 0.0)
    # a fault model that has drifted back to "healthy" explains nothing: the alarm also
    # ends when its Kullback-Leibler divergence from N(0, s²) is below ½ (|μ_f| < s)
    kl = 0.5 * (st.mu * st.mu / s2 + ratio - 1.0 - log_ratio)
    still = on & (g <= p.exit) & (strong | (kl >= 0.5))
    new_on = (~on & (score > 1.0)) | still
    # the fault model: started at the first alarmed sample, then exponential forgetting
    lf = p.forget
    mu = np.where(on, (1 - lf) * st.mu + lf * d, d)
    var = np.where(on, (1 - lf) * st.var + lf * (d - st.mu) ** 2, s2)
    # a cleared alarm's evidence is spent: the EWMAs restart from 0, as at the start
    # (not from E[z²] = 1: the clipped energy of healthy data is below it)
    cleared = on & ~new_on
    m = np.where(cleared, 0.0, m)
    e = np.where(cleared, 0.0, e)
    g = np.where(new_on, g, 0.0)
    return _Evidence(m, e, new_on, g, mu, var), a, score


def _run_evidence(
    d: Array, s: Array, s_sim: Array, q: Array, thr: Array, p: LFDParams
) -> tuple[Array, Array, NDArray[np.bool_]]:
    """(L3)-(L6) over a run d (K, N): (a / q (K, 3, N), S / h (K, N), alarms (K, N))."""
    k_n, n = d.shape
    st = _Evidence.start(n)
    chans, scores = np.empty((k_n, 3, n)), np.empty((k_n, n))
    alarms = np.empty((k_n, n), dtype=bool)
    for k in range(k_n):
        st, chans[k], scores[k] = _evidence_step(st, d[k], s, s_sim, q, thr, p)
        alarms[k] = st.on
    return chans, scores, alarms


# ----- calibration ------------------------------------------------------------------------
def calibrate(runs: Sequence[tuple[Array, Array]], params: LFDParams | None = None) -> LFDParams:
    """Learn the data model and the threshold of every agent from fault-free runs.

    ``runs`` holds (u, y) pairs of shape (K, N), each a contiguous run of normal operation;
    samples before ``params.skip`` are left out. Each run is cut into ``FOLDS`` time blocks
    and fold j is block j of every run (runs of one system under one reference can be
    identical when there is no noise; time blocks still differ in operating point). Per
    agent, the structure of :data:`STRUCTURES` with the least held-out *simulation* error
    is chosen (the alarm runs (L1) as a simulation); s, the channel scales and h come from
    the held-out one-step deviations, so in-sample optimism does not lower them; the
    final model is refitted on all the data. Raises ValueError on unusable runs.
    """
    # data that overflow are refused by the checks ("no data model fits"), not by warnings
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _calibrate(runs, params)


def _calibrate(runs: Sequence[tuple[Array, Array]], params: LFDParams | None) -> LFDParams:
    p = (params or LFDParams()).uncalibrated()
    if not runs:
        raise ValueError("calibration needs at least one run")
    n = runs[0][0].shape[1]
    if any(u.shape != y.shape or u.ndim != 2 or u.shape[1] != n for u, y in runs):
        raise ValueError("every calibration run needs u and y of the same shape (K, N)")
    lengths = [max(len(u) - p.skip, 0) for u, _ in runs]
    if min(lengths) < MIN_SAMPLES:
        raise ValueError(
            f"calibration needs at least {MIN_SAMPLES} samples per run after the first {p.skip}, "
            f"got {min(lengths)}"
        )
    segs, fold = [], []
    for u, y in runs:
        u, y = u[p.skip :], y[p.skip :]
        cut = [j * len(u) // FOLDS for j in range(FOLDS + 1)]
        for j in range(FOLDS):
            segs.append((u[cut[j] : cut[j + 1]], y[cut[j] : cut[j + 1]]))
            fold.append(j)
    cal: dict[str, list[Any]] = {k: [] for k in _CALIBRATION}
    held = [np.empty((len(u) - LMAX, n)) for u, _ in segs]  # one-step d per segment
    fold_coef: list[list[tuple[float, ...]]] = [[] for _ in range(FOLDS)]  # w per fold
    for i in range(n):
        ui = [u[:, i] for u, _ in segs]
        yi = [y[:, i] for _, y in segs]
        rng = (min(float(v.min()) for v in ui), max(float(v.max()) for v in ui),
               min(float(v.min()) for v in yi), max(float(v.max()) for v in yi))  # fmt: skip
        lags = [_lags(v) for v in ui]
        lo, hi, ylo, yhi = (np.array([v]) for v in rng)
        rows = [_phi(_lags(v)[:XMAX, LMAX:], lg[:, LMAX:], lo, hi, ylo, yhi).T
                for v, lg in zip(yi, lags, strict=True)]  # fmt: skip
        targets = [v[LMAX:] for v in yi]
        best: tuple[float, str, list[Array], list[Array]] | None = None
        for name, terms in STRUCTURES.items():
            mask = np.isin(np.array(TERMS), terms)
            one_step: list[Array] = [np.empty(0)] * len(segs)
            sim, ws = [], []
            for j in range(FOLDS):
                rest = [s for s, f in enumerate(fold) if f != j]
                ws.append(_fit([rows[s] for s in rest], [targets[s] for s in rest], mask))
                for s in (s for s, f in enumerate(fold) if f == j):
                    one_step[s] = targets[s] - rows[s] @ ws[j]
                    sim.append(_simulate(ws[j], yi[s], lags[s], rng))
            err = float(np.mean(np.concatenate(sim) ** 2))
            if not math.isfinite(err):
                continue
            if best is None or err < best[0] * (1 - 1e-2):  # a bigger model must earn it
                best = (err, name, one_step, ws)
        if best is None:
            raise ValueError(f"agent {i}: no data model fits the calibration data")
        err, name, ds, ws = best
        for s, dd in enumerate(ds):
            held[s][:, i] = dd
        for j in range(FOLDS):
            fold_coef[j].append(tuple(ws[j].tolist()))
        mask = np.isin(np.array(TERMS), STRUCTURES[name])
        w = _fit(rows, targets, mask)
        for key, val in (("structure", name), ("coef", tuple(w.tolist())),
                         ("u_low", rng[0]), ("u_high", rng[1]),
                         ("y_low", rng[2]), ("y_high", rng[3]),
                         ("sim_scale", math.sqrt(err))):  # fmt: skip
            cal[key].append(val)
    d_all = np.vstack(held)
    y_all = np.vstack([y for _, y in segs])
    # s of (L2), no smaller than ``resolution`` of the output's spread: noise-free data
    # let the model fit to 1e-4 of it, and a healthy agent whose neighbours' fault moves
    # it off the calibrated trajectory then deviates by many s (docs/methods.md)
    floor = np.maximum(p.resolution * y_all.std(axis=0), 1e-12)
    s = np.maximum(np.sqrt(np.mean(d_all * d_all, axis=0)), floor)
    cal["scale"] = s.tolist()
    cal["sim_scale"] = np.maximum(cal["sim_scale"], s).tolist()
    # the channels of (L3)-(L4) free of the latch (h = ∞: no alarm restarts them)
    ones, never = np.ones(n), np.full(n, np.inf)
    chans = np.concatenate([_run_evidence(d, s, s, ones, never, p)[0] for d in held])
    q = np.maximum(np.quantile(chans, CHANNEL_QUANTILE, axis=0), 1e-12)  # (3, N)
    cal["channel_scale"] = [tuple(c) for c in q.T.tolist()]
    scores = (chans / q).max(axis=1).ravel()
    # the latch lengthens a false alarm beyond the sample that raised it: the rate asked
    # of S is far / D, D the mean false-alarm length of the held-out folds' own models
    # run as the stream does, at a lower threshold (the 99 % quantile of S)
    cal["threshold"] = [float(np.quantile(scores, 0.99))] * n
    probe = replace(p, skip=0, **_fields(cal))
    alarmed = entries = 0
    for (u, y), j in zip(segs, fold, strict=True):
        det = LFD(replace(probe, coef=tuple(fold_coef[j])), n)
        a = np.array([det.step(u[k], y[k]).alarm for k in range(len(u))])[LMAX:]
        alarmed += int(a.sum())
        entries += int((a[1:] & ~a[:-1]).sum() + a[0].sum())
    length = max(alarmed / entries, 1.0) if entries else 1.0
    h = max(threshold_for(scores, p.far / length), 1e-9)
    # no channel alarms on a deviation below the resolution: its level in units of d is
    # h q_c s (the energy's h q_3 s²), held at or above the floor
    level = np.stack([floor / s, floor / s, (floor / s) ** 2]) / h
    cal["channel_scale"] = [tuple(c) for c in np.maximum(q, level).T.tolist()]
    cal["threshold"] = [h] * n
    return replace(p, **_fields(cal))


def _fields(cal: dict[str, list[Any]]) -> dict[str, Any]:
    """The calibration fields of LFDParams from per-agent lists."""
    return {k: tuple(v) for k, v in cal.items()}


# ----- the streaming stage ----------------------------------------------------------------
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
        if params.calibrated and len(params.structure) != n_agents:
            raise ValueError(
                f"the LFD calibration is for {len(params.structure)} agents, the system has "
                f"{n_agents}: calibrate on logs of this system"
            )
        self.params = params
        self.n_agents = n_agents
        self.reset()

    def reset(self) -> None:
        n = self.n_agents
        self._k = 0
        self._u_lags = np.zeros((LMAX, n))  # row j: u(k-1-j)
        self._x_lags = np.zeros((XMAX, n))  # row j: x(k-1-j) of (L2)
        self._warm: list[tuple[Array, Array]] = []  # online calibration samples
        self._ev = _Evidence.start(n)
        self._set(self.params if self.params.calibrated else None)

    def _set(self, c: LFDParams | None) -> None:
        """Per-agent arrays of calibration ``c``."""
        self.calibration = c
        if c is None:
            return
        self._w = np.array(c.coef).T  # (len(TERMS), N)
        self._rng = tuple(np.array(v) for v in (c.u_low, c.u_high, c.y_low, c.y_high))
        self._s, self._s_sim = np.array(c.scale), np.array(c.sim_scale)
        self._q = np.array(c.channel_scale).T  # (3, N)
        self._thr = np.array(c.threshold)
        # a calibration file: ready where calibration data start (skip + LMAX, as in
        # calibrate); online: from the next sample
        self._ready_from = self.params.skip + LMAX if self._k == 0 else self._k

    def step(self, u: Array, y: Array) -> LFDResult:
        """Feed u(k), y(k); the result holds the decision and F̂(k)."""
        p, k = self.params, self._k
        self._k += 1
        u = np.asarray(u, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if self.calibration is None:
            if k >= p.skip:
                self._warm.append((u, y))
            if len(self._warm) == p.warmup:
                us, ys = (np.array(v) for v in zip(*self._warm, strict=True))
                self._warm = []
                self._set(calibrate([(us, ys)], replace(p, skip=0)))
            return self._not_ready(u, y)
        # (L1)-(L2): d(k) = y(k) - ŷ(k) from x(k-1) and the inputs before k
        y_hat = (self._w * _phi(self._x_lags, self._u_lags, *self._rng)).sum(axis=0)
        d = y - y_hat
        if k < self._ready_from:
            return self._not_ready(u, y)
        self._ev, _, score = _evidence_step(
            self._ev, d, self._s, self._s_sim, self._q, self._thr, p
        )
        on = self._ev.on
        # (L7); x(k) = y(k) - F̂(k): the simulated output while the alarm is on
        f_hat = np.where(on, d, 0.0)
        self._push(u, y - f_hat)
        return LFDResult(score, d, on, f_hat, True)  # on is a new array every step

    def _not_ready(self, u: Array, y: Array) -> LFDResult:
        self._push(u, y)
        z = np.zeros(self.n_agents)
        return LFDResult(z, z, np.zeros(self.n_agents, dtype=bool), z, False)

    def _push(self, u: Array, x: Array) -> None:
        for lags, v in ((self._u_lags, u), (self._x_lags, x)):
            lags[1:] = lags[:-1]
            lags[0] = v
