"""Thresholds for a requested exceedance rate: the empirical quantile where the data
resolve the rate, a peaks-over-threshold tail fit (SPOT, Siffer et al., KDD 2017, §3.2,
with the shape γ held at 0) where they do not. LFD's threshold h and the calibrated Kalman
gate use it.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["threshold_for", "thresholds_for"]

Array = NDArray[np.float64]


def threshold_for(values: Array, rate: float) -> float:
    """The level exceeded by ``values`` with probability ``rate``.

    The empirical (1 - rate) quantile where at least 10 samples lie above it; else the
    peaks-over-threshold extrapolation of SPOT (Siffer et al. 2017, §3.2): the N_t excesses
    over the initial threshold t (the 98 % quantile, or the 90 % one for short logs) follow
    a generalised Pareto distribution, here with shape γ = 0 (the exponential excesses of
    the Gumbel domain, which holds the light-tailed statistics calibrated with it: LFD's
    normalised deviations and the Kalman filter's χ² innovations), scale σ the mean
    excess (its maximum-likelihood estimate), and

        z_q = t - σ ln(q n / N_t)                     (SPOT's z_q at γ → 0)

    SPOT fits γ too. The maximum-likelihood γ of N_t excesses has an asymptotic standard
    error of (1 + γ)/√N_t (Smith 1987): 0.13 for the ~60 excesses (2 % of ~3,000 scores)
    of a 400-step calibration run of ten agents, which the extrapolation from N_t/n down
    to the requested rate turns into rates off by several times. With γ = 0 the measured
    false-alarm rate of LFD came closer to the requested one (docs/methods.md,
    "Calibration").

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> x = rng.exponential(1.0, 20000)
    >>> round(threshold_for(x, 0.01), 1), round(threshold_for(x, 1e-5), 1)
    (4.5, 11.5)
    """
    return float(thresholds_for(np.asarray(values, dtype=np.float64)[None], np.array([rate]))[0])


def thresholds_for(values: Array, rates: Array) -> Array:
    """:func:`threshold_for` of each row of ``values`` (G, n) at its rate in ``rates``
    (G,), the sorting and the initial thresholds done for all rows at once; each row's
    figure is that of the row alone, bit for bit (a calibration of many systems)."""
    v = np.sort(values, axis=1)
    n = v.shape[1]
    if n < 20:
        raise ValueError(f"need at least 20 samples to set a threshold, got {n}")
    out = np.empty(len(v))
    empirical = n * rates >= 10
    for g in np.flatnonzero(empirical).tolist():
        out[g] = np.quantile(v[g], 1.0 - rates[g])
    tail = np.flatnonzero(~empirical)
    if not len(tail):
        return out
    t = np.quantile(v[tail], 0.98 if n >= 1000 else 0.9, axis=1)
    for g, t_g in zip(tail.tolist(), t.tolist(), strict=True):
        exc = v[g][v[g] > t_g] - t_g
        n_t = len(exc)
        if n_t < 5 or float(exc.max()) <= 0:
            out[g] = v[g, -1]
        else:
            out[g] = t_g - float(exc.mean()) * math.log(rates[g] * n / n_t)
    return out
