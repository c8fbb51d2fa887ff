"""LFD's per-sample recursions (L1)-(L7), compiled (numba): the streaming step and the
evidence channels over a run (``mfdiag.pipeline.lfd``, docs/methods.md).

Every agent's step is its own, a loop over agents of scalar arithmetic written in the
order of the array expressions it replaced (each ``*``, ``+`` and ``/`` as numpy's
elementwise ufuncs do it, wᵀφ summed as numpy sums 17 terms), so a run's diagnosis does
not depend on how many agents or runs are stepped together. numba compiles these
functions on first use and caches the machine code (:func:`_compiled`); importing this
module imports numba, which :mod:`mfdiag.pipeline.lfd` defers to its first use.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit

from mfdiag.pipeline.narx import EXTRAPOLATE, LMAX


def _compiled(f: Callable[..., Any]) -> Any:
    """``numba.njit``, its machine code cached where numba finds a writable place
    (``NUMBA_CACHE_DIR``, beside this file, or the user's cache directory); with none,
    compiled afresh in each process (a few seconds) instead of failing at import."""
    try:
        return njit(cache=True)(f)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return njit(f)


# columns of an agent's state row
U_LAGS = 0  # u(k-1) … u(k-8)
X_LAGS = 8  # x(k-1) … x(k-3) of (L2)
M, E, ON, G, MU, VAR = 11, 12, 13, 14, 15, 16  # (L3), (L4), the alarm, (L6)'s g, μ_f, σ_f²
STATE = 17
# columns of an agent's model row: w over narx.TERMS (0-16), the ranges, s, s_sim, q_1..q_3, h
ULO, UHI, YLO, YHI, S, S_SIM, Q, H = 17, 18, 19, 20, 21, 22, 23, 26
MODEL = 27
#: the model rows of a step that is not ready (the step reads none)
IDLE = np.empty((0, MODEL))


@njit(inline="always")
def _max(a: float, b: float) -> float:
    """np.maximum(a, b): a NaN in either wins."""
    return a if (a >= b or a != a) else b


@njit(inline="always")
def _min(a: float, b: float) -> float:
    """np.minimum(a, b): a NaN in either wins."""
    return a if (a <= b or a != a) else b


@njit(inline="always")
def _clip(v: float, lo: float, hi: float) -> float:
    return _min(_max(v, lo), hi)


@njit(inline="always")
def _predict(x: np.ndarray, w: np.ndarray) -> float:  # pragma: no cover - compiled
    """ŷ(k) = wᵀφ (L1) of one agent, its state row ``x`` and model row ``w``: the terms of
    narx.phi, summed as numpy sums 17 values (eight running sums, combined pairwise,
    then the last)."""
    ulo, uhi, ylo, yhi = w[ULO], w[UHI], w[YLO], w[YHI]
    margin = EXTRAPOLATE * (yhi - ylo)
    xlo, xhi = ylo - margin, yhi + margin
    x1, x2 = _clip(x[X_LAGS], xlo, xhi), _clip(x[X_LAGS + 1], xlo, xhi)
    x3 = _clip(x[X_LAGS + 2], xlo, xhi)
    u1, u2 = x[U_LAGS], x[U_LAGS + 1]
    a, b, c = _clip(u1, ulo, uhi), _clip(u2, ulo, uhi), _clip(x1, ylo, yhi)
    da, dc = u1 - a, x1 - c
    r0 = 1.0 * w[0] + x[U_LAGS + 4] * w[8]
    r1 = x1 * w[1] + x[U_LAGS + 5] * w[9]
    r2 = x2 * w[2] + x[U_LAGS + 6] * w[10]
    r3 = x3 * w[3] + x[U_LAGS + 7] * w[11]
    r4 = u1 * w[4] + (a * a + 2 * a * da) * w[12]
    r5 = u2 * w[5] + (b * b + 2 * b * (u2 - b)) * w[13]
    r6 = x[U_LAGS + 2] * w[6] + (a * c + c * da + a * dc) * w[14]
    r7 = x[U_LAGS + 3] * w[7] + (c * c + 2 * c * dc) * w[15]
    last = (a * c * c + c * c * da + 2 * a * c * dc) * w[16]
    return ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)) + last


@njit(inline="always")
def _evidence(
    x: np.ndarray, d: float, w: np.ndarray, c: tuple[float, ...]
) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """One step of (L3)-(L6) for one agent, its state row ``x`` updated in place, with s,
    s_sim, q and h from its model row ``w`` and the constants ``c`` of lfd._constants:
    S / h and the channels a_c / q_c.

    s is the spread of healthy one-step deviations, s_sim that of simulated ones: while
    an alarm is on, (L1) runs as a simulation, so (L6) judges d against N(0, s_sim²)."""
    lam, clip2, sd_m, forget, exit_ = c
    s, s_sim, thr = w[S], w[S_SIM], w[H]
    z = d / s
    m = (1.0 - lam) * x[M] + lam * z
    e = (1.0 - lam) * x[E] + lam * _min(z * z, clip2)
    a0, a1, a2 = abs(z) / w[Q], abs(m) / sd_m / w[Q + 1], e / w[Q + 2]
    score = _max(_max(a0, a1), a2) / thr
    s2 = s_sim * s_sim
    if x[ON] == 0.0:  # no alarm to hold or clear; a new one's fault model starts at d
        x[M], x[E], x[G], x[MU], x[VAR] = m, e, 0.0, d, s2
        x[ON] = 1.0 if score > 1.0 else 0.0
        return score, a0, a1, a2
    # (L6): ℓ = ln N(d; 0, s²) - ln N(d; μ_f, σ_f²), judged by the fault model so far
    mu, var = x[MU], x[VAR]
    fvar = _max(var, s2)
    ratio = fvar / s2
    log_ratio = math.log(ratio)
    dm = d - mu
    llr = 0.5 * (dm * dm / fvar - d * d / s2 + log_ratio)
    # the instant channel alone above h resets the CUSUM; the smoothed channels still
    # remember a fault that has just ended, so they may raise an alarm but not hold one
    strong = abs(d) / (s_sim * w[Q]) > thr
    g = 0.0 if strong else _max(0.0, x[G] + llr)
    # a fault model that has drifted back to "healthy" explains nothing: the alarm also
    # ends when its Kullback-Leibler divergence from N(0, s²) is below ½ (|μ_f| < s)
    kl = 0.5 * (mu * mu / s2 + ratio - 1.0 - log_ratio)
    # the fault model: started at the first alarmed sample, then exponential forgetting
    x[MU] = (1 - forget) * mu + forget * d
    x[VAR] = (1 - forget) * var + forget * (dm * dm)
    if g <= exit_ and (strong or kl >= 0.5):  # the alarm holds
        x[M], x[E], x[G] = m, e, g
    else:  # a cleared alarm's evidence is spent: the EWMAs restart from 0, as at the
        # start (not from E[z²] = 1: the clipped energy of healthy data is below it)
        x[M], x[E], x[G], x[ON] = 0.0, 0.0, 0.0, 0.0
    return score, a0, a1, a2


@njit(inline="always")
def _push(x: np.ndarray, u: float, x_k: float) -> None:  # pragma: no cover - compiled
    """u(k) and x(k) of (L2) into the lags of a state row ``x``."""
    for j in range(LMAX - 1, 0, -1):
        x[U_LAGS + j] = x[U_LAGS + j - 1]
    x[U_LAGS] = u
    x[X_LAGS + 2], x[X_LAGS + 1], x[X_LAGS] = x[X_LAGS + 1], x[X_LAGS], x_k


@_compiled
def step(
    st: np.ndarray,
    mo: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    ready: np.ndarray,
    c: tuple[float, ...],
    out: np.ndarray,
    alarm: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """One sample of (L1)-(L7) for every agent: state rows ``st`` (N, STATE) updated,
    S / h, d and F̂ into ``out`` (3, N), the alarms into ``alarm`` (N,). An agent not
    ``ready`` (N,): its lags take u and y, its outputs are 0."""
    for i in range(st.shape[0]):
        x = st[i]
        if not ready[i]:
            out[0, i], out[1, i], out[2, i], alarm[i] = 0.0, 0.0, 0.0, False
            _push(x, u[i], y[i])
            continue
        d = y[i] - _predict(x, mo[i])
        score = _evidence(x, d, mo[i], c)[0]
        on = x[ON] != 0.0
        f_hat = d if on else 0.0  # (L7)
        out[0, i], out[1, i], out[2, i], alarm[i] = score, d, f_hat, on
        _push(x, u[i], y[i] - f_hat)  # x(k) = y(k) - F̂(k)


@_compiled
def channels(
    d: np.ndarray, s: np.ndarray, c: tuple[float, ...]
) -> np.ndarray:  # pragma: no cover - compiled
    """The channels a_c of (L3)-(L4) over a run d (K, N), scaled by s (as s_sim too) and
    free of the latch (h = ∞: no alarm restarts them): (K, 3, N)."""
    k_n, n = d.shape
    x, w = np.zeros(STATE), np.zeros(MODEL)
    w[Q : Q + 3], w[H] = 1.0, np.inf
    out = np.empty((k_n, 3, n))
    for i in range(n):
        x[:] = 0.0
        w[S], w[S_SIM] = s[i], s[i]
        for k in range(k_n):
            _, out[k, 0, i], out[k, 1, i], out[k, 2, i] = _evidence(x, d[k, i], w, c)
    return out


@_compiled
def simulate(mo: np.ndarray, u: np.ndarray, y: np.ndarray) -> np.ndarray:  # pragma: no cover
    """d = y - ŷ of (L1) run as a simulation (x = ŷ, held as the step holds it) from sample
    LMAX on, x starting at y, for M lanes of model rows ``mo`` (M, MODEL) and data u, y
    (M, K): (M, K - LMAX). Each lane's ŷ is :func:`_predict`'s, as a step's."""
    n, k_n = y.shape
    out = np.empty((n, k_n - LMAX))
    x = np.zeros(STATE)
    for i in range(n):
        x[:] = 0.0
        for k in range(k_n):
            if k < LMAX:
                _push(x, u[i, k], y[i, k])
                continue
            pred = _predict(x, mo[i])
            out[i, k - LMAX] = y[i, k] - pred
            _push(x, u[i, k], pred)
    return out


@_compiled
def run(
    st: np.ndarray,
    mo: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    ready_from: int,
    c: tuple[float, ...],
    out: np.ndarray,
    alarm: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """:func:`step` over a whole run u, y (K, N), state rows ``st`` updated, every agent
    ready from step ``ready_from``: step k's S / h, d and F̂ into ``out[:, k]`` (3, K, N),
    its alarms into ``alarm[k]`` (K, N)."""
    k_n, n = u.shape
    ready = np.zeros(n, dtype=np.bool_)
    one = np.empty((3, n))
    for k in range(k_n):
        ready[:] = k >= ready_from
        step(st, mo, u[k], y[k], ready, c, one, alarm[k])
        out[:, k] = one


def load() -> None:
    """Load (or compile) every function's machine code now, on one tiny input each, with
    the argument types of their real calls: so no loading happens mid-stream (the online
    calibration used to load three of them at its step, about 10 ms each from the cache
    in a scratch timing, and a Ctrl-C could land inside LLVM's finalizers there)."""
    c = (0.2, 16.0, 0.3, 0.3, 4.0)
    st, mo = np.zeros((1, STATE)), np.zeros((1, MODEL))
    u = np.zeros((1, LMAX + 1))
    off = np.zeros(1, dtype=np.bool_)
    step(st, IDLE, u[:, 0], u[:, 0], off, c, np.empty((3, 1)), np.empty(1, dtype=np.bool_))
    channels(np.zeros((2, 1)), np.ones(1), c)
    simulate(mo, u, u)
    run(
        st,
        mo,
        np.zeros((2, 1)),
        np.zeros((2, 1)),
        LMAX,
        c,
        np.empty((3, 2, 1)),
        np.empty((2, 1), dtype=np.bool_),
    )
