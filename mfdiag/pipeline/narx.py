"""The data model (L1)-(L2) of LFD (``mfdiag.pipeline.lfd``, docs/methods.md).

    ŷ(k) = wᵀ φ(x(k-1), …, x(k-na), u(k-1), …, u(k-nb))                        (L1)

A polynomial NARX or Hammerstein FIR model (Ljung 1999, System Identification, §5.2):
the regressors φ, their continuation outside the calibration range, the ridge fit and
the model run as a simulation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "EXTRAPOLATE",
    "LMAX",
    "RIDGE",
    "STRUCTURES",
    "TERMS",
    "TERM_INDEX",
    "XMAX",
    "fit",
    "lag_matrix",
    "phi",
    "predict",
    "simulate",
    "standardise",
]

Array = NDArray[np.float64]

#: the longest input memory of any structure
LMAX = 8
#: the longest output memory of any structure (na of (L1))
XMAX = 3
#: the regressors φ of (L1); a bar marks a term continued linearly outside the calibration
#: range (:func:`phi`)
TERMS: tuple[str, ...] = (
    "1", *(f"x{j}" for j in range(1, XMAX + 1)), *(f"u{j}" for j in range(1, LMAX + 1)),
    "ū1²", "ū2²", "ū1·x̄1", "x̄1²", "ū1·x̄1²",
)  # fmt: skip
TERM_INDEX = {t: i for i, t in enumerate(TERMS)}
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
#: ridge penalty on standardised regressors, relative to the number of samples
RIDGE = 1e-6
#: how far, in widths of its calibration range, x extrapolates in (L1) (:func:`held`)
EXTRAPOLATE = 1.0


def clip(v: Array, lo: Array | float, hi: Array | float) -> Array:
    """``np.clip(v, lo, hi)`` (the same values, NaN kept) as two ufunc calls, a third of
    np.clip's cost on small arrays (the calibration's simulation, a step at a time)."""
    return np.minimum(np.maximum(v, lo), hi)


def held(v: Array, lo: Array | float, hi: Array | float) -> Array:
    """The fed-back regressor x held inside its calibration range [lo, hi] widened by
    ``EXTRAPOLATE`` of its width on each side, so a simulation of (L1) whose slope in x at
    the edge of the data exceeds 1 cannot diverge; the inputs are not held (no feedback)."""
    margin = EXTRAPOLATE * (np.asarray(hi) - np.asarray(lo))
    return clip(v, lo - margin, hi + margin)


def square(v: Array, lo: Array | float, hi: Array | float) -> Array:
    """v² inside [lo, hi], continued along its tangent outside: c² + 2c(v - c), c = v clipped."""
    c = clip(v, lo, hi)
    return c * c + 2 * c * (v - c)


def phi(x_lags: Array, u_lags: Array, lo: Array, hi: Array, ylo: Array, yhi: Array) -> Array:
    """φ of (L1) for every agent (or sample): x_lags (XMAX, …) and u_lags (LMAX, …), row
    j-1 holding lag j, the ranges broadcasting against the rest -> (…, len(TERMS)), the
    terms along the last axis.

    The nonlinear terms are as written inside the calibration range and continued along
    their tangent at its edge outside it, f(ū, x̄) + ∇f(ū, x̄)·(u - ū, x - x̄) with ū, x̄ the
    values clipped to the range (v² so is :func:`square`). So (L1) extrapolates linearly
    with the slope it has at the edge of its data (continuous with its first derivative
    there)."""
    x = held(x_lags, ylo, yhi)
    u1, u2 = u_lags[0], u_lags[1]
    a, b, c = clip(u1, lo, hi), clip(u2, lo, hi), clip(x[0], ylo, yhi)
    da, dc = u1 - a, x[0] - c
    out = np.empty((*np.broadcast_shapes(x.shape[1:], u1.shape), len(TERMS)))
    t = TERM_INDEX
    out[..., t["1"]] = 1.0
    last = (*range(1, x.ndim), 0)  # the lag axis last
    out[..., t["x1"] : t["x1"] + XMAX] = x.transpose(last)
    out[..., t["u1"] : t["u1"] + LMAX] = u_lags.transpose(last)
    out[..., t["ū1²"]] = a * a + 2 * a * da
    out[..., t["ū2²"]] = b * b + 2 * b * (u2 - b)
    out[..., t["ū1·x̄1"]] = a * c + c * da + a * dc
    out[..., t["x̄1²"]] = c * c + 2 * c * dc
    out[..., t["ū1·x̄1²"]] = a * c * c + c * c * da + 2 * a * c * dc
    return out


def lag_matrix(u: Array) -> Array:
    """u (…, K) -> (LMAX, …, K): row j-1 holds u(k-j) at k (0 before the run starts)."""
    k_n = u.shape[-1]
    pad = np.zeros((*u.shape[:-1], LMAX))
    return np.stack([np.concatenate([pad[..., :j], u[..., : k_n - j]], axis=-1)
                     for j in range(1, LMAX + 1)])  # fmt: skip


def predict(rows: Array, w: Array) -> Array:
    """wᵀφ of (L1): regressor rows (…, T) and coefficients broadcasting against them ->
    (…), summed along the contiguous last axis (the same sums for any number of agents)."""
    return (rows * w).sum(axis=-1)


def standardise(xs: Sequence[Array], ts: Sequence[Array]) -> tuple[Array, Array, Array, Array]:
    """The data of :func:`fit`, prepared once for any number of fits on subsets of its agents
    and terms: regressor rows (M, K, T) and targets (M, K) per segment, concatenated along
    K -> (rows standardised, the constant first; targets; each term's mean and spread over
    time, (M, T - 1)). Every statistic is one agent's and one term's alone, so a fit on a
    subset is bit for bit the fit of that subset's data prepared on its own."""
    x, t = np.concatenate(xs, axis=1), np.concatenate(ts, axis=1)
    # statistics over time along the last, contiguous axis: the same sums for any M
    xt = np.ascontiguousarray(x[:, :, 1:].transpose(0, 2, 1))
    mu, sd = xt.mean(axis=-1), xt.std(axis=-1)  # (M, T - 1)
    sd = np.where(sd > 0, sd, 1.0)
    m, k_n, _ = x.shape
    xs_ = np.concatenate([np.ones((m, k_n, 1)), (x[:, :, 1:] - mu[:, None, :]) / sd[:, None, :]],
                         axis=2)  # fmt: skip
    return xs_, t, mu, sd


def fit(
    data: tuple[Array, Array, Array, Array],
    mask: NDArray[np.bool_],
    agents: slice | NDArray[np.intp] = slice(None),
) -> Array:
    """Ridge least squares of (L1) on the terms in ``mask`` (the constant always among them)
    for the ``agents`` of ``data`` (:func:`standardise`) at once, on standardised
    regressors (the constant not penalised). Each agent's fit is its own (a batched
    solve): the full-length coefficient vectors (len(agents), len(TERMS))."""
    xs_all, t_all, mu_all, sd_all = data
    xs_ = xs_all[agents][:, :, mask]
    t, mu, sd = t_all[agents], mu_all[agents][:, mask[1:]], sd_all[agents][:, mask[1:]]
    m, k_n, n_t = xs_.shape
    pen = RIDGE * k_n * np.eye(n_t)
    pen[0, 0] = 0.0
    xt_ = xs_.transpose(0, 2, 1)
    w = np.linalg.solve(xt_ @ xs_ + pen, xt_ @ t[:, :, None])[:, :, 0]
    b = w[:, 1:] / sd
    out = np.zeros((m, len(mask)))
    out[:, mask] = np.concatenate([w[:, :1] - (mu * b).sum(axis=-1, keepdims=True), b], axis=1)
    return out


def simulate(w: Array, y: Array, lags: Array, rng: tuple[Array, Array, Array, Array]) -> Array:
    """d = y - ŷ of (L1) run as a simulation (x = ŷ) from sample LMAX on, x starting at y,
    for M agents at once: w (M, T), y (M, K), lags (LMAX, M, K), the ranges (M,) ->
    (M, K - LMAX). The terms in x of :func:`phi` written out, one time step at a time."""
    lo, hi, ylo, yhi = (v[:, None] for v in rng)
    # the terms that do not involve x, for every sample at once
    t = TERM_INDEX
    base = w[:, t["1"], None] + w[:, t["ū1²"], None] * square(lags[0], lo, hi)
    base = base + w[:, t["ū2²"], None] * square(lags[1], lo, hi)
    for j in range(LMAX):
        base = base + w[:, t["u1"] + j, None] * lags[j]
    w1, w2, w3, wux, wxx, wuxx = (
        w[:, t[name]] for name in ("x1", "x2", "x3", "ū1·x̄1", "x̄1²", "ū1·x̄1²")
    )
    ua = clip(lags[0], lo, hi)
    du = lags[0] - ua
    ua, du, base = (np.ascontiguousarray(v.T) for v in (ua, du, base))  # (K, M)
    ylo, yhi = ylo[:, 0], yhi[:, 0]
    margin = EXTRAPOLATE * (yhi - ylo)
    xlo, xhi = ylo - margin, yhi + margin
    # x(k-1), x(k-2), x(k-3), held
    x1, x2, x3 = (clip(y[:, LMAX - j], xlo, xhi) for j in (1, 2, 3))
    out = np.empty((y.shape[1] - LMAX, y.shape[0]))
    for k in range(LMAX, y.shape[1]):
        a, c, dk = ua[k], clip(x1, ylo, yhi), du[k]
        dc = x1 - c
        x = (base[k] + w1 * x1 + w2 * x2 + w3 * x3 + wux * (a * c + c * dk + a * dc)
             + wxx * (c * c + 2 * c * dc)
             + wuxx * (a * c * c + c * c * dk + 2 * a * c * dc))  # fmt: skip
        out[k - LMAX] = x
        x1, x2, x3 = clip(x, xlo, xhi), x1, x2
    return y[:, LMAX:] - out.T
