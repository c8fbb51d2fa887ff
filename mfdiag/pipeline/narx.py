"""The data model (L1)-(L2) of LFD (``mfdiag.pipeline.lfd``, docs/methods.md).

    ŷ(k) = wᵀ φ(x(k-1), …, x(k-na), u(k-1), …, u(k-nb))                        (L1)

A polynomial NARX or Hammerstein FIR model (Ljung 1999, System Identification, §5.2):
the regressors φ, their continuation outside the calibration range and the ridge fit (the
model run as a simulation is compiled: ``mfdiag.pipeline._lfdjit.simulate``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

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
    "combine",
    "fit",
    "lag_matrix",
    "moments",
    "phi",
    "predict",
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
    np.clip's cost on small arrays."""
    return np.minimum(np.maximum(v, lo), hi)


def held(v: Array, lo: Array | float, hi: Array | float) -> Array:
    """The fed-back regressor x held inside its calibration range [lo, hi] widened by
    ``EXTRAPOLATE`` of its width on each side, so a simulation of (L1) whose slope in x at
    the edge of the data exceeds 1 cannot diverge; the inputs are not held (no feedback)."""
    margin = EXTRAPOLATE * (np.asarray(hi) - np.asarray(lo))
    return clip(v, lo - margin, hi + margin)


def phi(x_lags: Array, u_lags: Array, lo: Array, hi: Array, ylo: Array, yhi: Array) -> Array:
    """φ of (L1) for every agent (or sample): x_lags (XMAX, …) and u_lags (LMAX, …), row
    j-1 holding lag j, the ranges broadcasting against the rest -> (…, len(TERMS)), the
    terms along the last axis.

    The nonlinear terms are as written inside the calibration range and continued along
    their tangent at its edge outside it, f(ū, x̄) + ∇f(ū, x̄)·(u - ū, x - x̄) with ū, x̄ the
    values clipped to the range (v² so is c² + 2c(v - c), c = v clipped). So (L1)
    extrapolates linearly with the slope it has at the edge of its data (continuous with
    its first derivative there)."""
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


@dataclass(frozen=True, slots=True)
class Moments:
    """What :func:`fit` needs of regressor rows and targets, per agent: the count, and the
    means and co-moments Σ (v - v̄)(v - v̄)ᵀ of v = (the terms but the constant, the
    target)."""

    n: int
    mean: Array
    """(M, T): T - 1 terms, then the target."""
    comoment: Array
    """(M, T, T)."""


def moments(rows: Array, target: Array) -> Moments:
    """The :class:`Moments` of regressor rows (M, K, T) and targets (M, K). Every figure is
    one agent's alone (the same for any M)."""
    v = np.concatenate([rows[:, :, 1:], target[:, :, None]], axis=2)
    mean = v.mean(axis=1)
    c = v - mean[:, None, :]
    return Moments(v.shape[1], mean, c.transpose(0, 2, 1) @ c)


def combine(parts: Sequence[Moments]) -> Moments:
    """The :class:`Moments` of several segments' data together, from theirs: the pairwise
    update of Chan, Golub & LeVeque (1979, "Updating formulae and a pairwise algorithm for
    computing sample variances", eq. 2.1), C = C_a + C_b + δδᵀ n_a n_b / n with δ the
    difference of the means, which stays accurate where the data's mean is far from 0 (no
    raw second moments). So a calibration's folds share one pass over the data."""
    n, mean, com = parts[0].n, parts[0].mean, parts[0].comoment
    for p in parts[1:]:
        total = n + p.n
        delta = p.mean - mean
        com = com + p.comoment + (n * p.n / total) * (delta[:, :, None] * delta[:, None, :])
        mean = mean + delta * (p.n / total)
        n = total
    return Moments(n, mean, com)


def fit(
    data: Moments, mask: NDArray[np.bool_], agents: slice | NDArray[np.intp] = slice(None)
) -> Array:
    """Ridge least squares of (L1) on the terms in ``mask`` (the constant always among them)
    for the ``agents`` of ``data`` at once, on standardised regressors z = (x - x̄)/σ_x
    (the constant not penalised): with Σz = 0 the constant is the target's mean and the
    rest solves (ZᵀZ + λK I) w = Zᵀt, ZᵀZ and Zᵀt the co-moments scaled by the σ's. Each
    agent's fit is its own (a batched solve): the full-length coefficient vectors
    (len(agents), len(TERMS))."""
    com, mean = data.comoment[agents], data.mean[agents]
    last = com.shape[-1] - 1  # the target's column
    sel = np.flatnonzero(mask[1:])  # the terms but the constant
    sd = np.sqrt(np.diagonal(com, axis1=1, axis2=2)[:, :last] / data.n)[:, sel]
    sd = np.where(sd > 0, sd, 1.0)
    gram = com[:, sel][:, :, sel] / (sd[:, :, None] * sd[:, None, :])
    gram = gram + RIDGE * data.n * np.eye(len(sel))
    b = np.linalg.solve(gram, (com[:, sel, last] / sd)[:, :, None])[:, :, 0] / sd
    out = np.zeros((len(com), len(mask)))
    out[:, 0] = mean[:, last] - (mean[:, sel] * b).sum(axis=-1)
    out[:, 1 + sel] = b
    return out
