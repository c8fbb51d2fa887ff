"""Thresholds for a requested exceedance rate: the empirical quantile where the data
resolve the rate, the peaks-over-threshold tail fit of SPOT (Siffer et al., KDD 2017,
§3.2) where they do not. LFD's threshold h and the calibrated Kalman gate use it.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["threshold_for"]

Array = NDArray[np.float64]


def threshold_for(values: Array, rate: float) -> float:
    """The level exceeded by ``values`` with probability ``rate``.

    The empirical (1 - rate) quantile where at least 10 samples lie above it; else the
    peaks-over-threshold fit of SPOT (Siffer et al. 2017, §3.2): a generalised Pareto
    distribution (shape γ, scale σ) fitted by maximum likelihood to the N_t excesses over
    the initial threshold t (the 98 % quantile, or the 90 % one for short logs), and

        z_q = t + (σ / γ) ((q n / N_t)^(-γ) - 1)     (γ → 0: t - σ ln(q n / N_t))

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> x = rng.exponential(1.0, 20000)
    >>> round(threshold_for(x, 0.01), 1), round(threshold_for(x, 1e-5), 0)
    (4.5, 12.0)
    """
    v = np.sort(np.asarray(values, dtype=np.float64))
    n = len(v)
    if n < 20:
        raise ValueError(f"need at least 20 samples to set a threshold, got {n}")
    if n * rate >= 10:
        return float(np.quantile(v, 1.0 - rate))
    t = float(np.quantile(v, 0.98 if n >= 1000 else 0.9))
    exc = v[v > t] - t
    n_t = len(exc)
    if n_t < 5 or float(exc.max()) <= 0:
        return float(v[-1])
    ratio = rate * n / n_t
    gamma, sigma = _gpd_fit(exc)
    if abs(gamma) < 1e-6:
        return t - sigma * math.log(ratio)
    return t + sigma / gamma * (ratio ** (-gamma) - 1.0)


def _gpd_fit(exc: Array) -> tuple[float, float]:
    """(γ, σ) of a generalised Pareto fit to the excesses, by maximum likelihood; the
    exponential tail (γ = 0, σ = mean excess) where the fit fails or leaves (-0.5, 1)."""
    import warnings

    from scipy.stats import genpareto

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gamma, _, sigma = genpareto.fit(exc, floc=0.0)
    except (ValueError, RuntimeError, FloatingPointError):
        return 0.0, float(exc.mean())
    if not (math.isfinite(gamma) and math.isfinite(sigma) and -0.5 < gamma < 1 and sigma > 0):
        return 0.0, float(exc.mean())
    return float(gamma), float(sigma)
