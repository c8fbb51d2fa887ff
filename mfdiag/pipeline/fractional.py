"""Grünwald–Letnikov (GL) fractional difference, equations (11)–(13) and Assumption 4.

``Δ^α G(k) = d^(-α) Σ_{m=0}^{k} w_m G(k-m)`` with ``w_m = (-1)^m binom(α, m)`` (11)–(12),
computed by the recursion ``w_0 = 1, w_m = w_{m-1} (1 - (α+1)/m)``. The printed (13)
omits the ``(-1)^m`` (docs/paper.md, D2). With a memory ``L`` (short-memory principle,
Assumption 4) only the last ``L`` samples enter the sum.

Order 1 gives the backward difference, order -1 the cumulative sum (times d).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["GLDifference", "gl_difference", "gl_weights"]

Array = NDArray[np.float64]


def gl_weights(alpha: float, n: int) -> Array:
    """The first ``n`` GL weights ``w_0 … w_{n-1}`` of order ``alpha``.

    Examples
    --------
    >>> gl_weights(0.14, 5).round(8).tolist()
    [1.0, -0.14, -0.0602, -0.037324, -0.02668666]
    """
    if not math.isfinite(alpha):
        raise ValueError(f"alpha must be finite, got {alpha!r}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    w = np.empty(n)
    if n:
        w[0] = 1.0
        m = np.arange(1, n)
        # (12)-(13) as a recursion: w_m = w_{m-1} (1 - (α + 1)/m)
        w[1:] = np.cumprod(1.0 - (alpha + 1.0) / m)
    return w


def gl_difference(x: ArrayLike, alpha: float, memory: int | None = None, d: float = 1.0) -> Array:
    """GL difference (11) of every sample of ``x`` along axis 0.

    Parameters
    ----------
    x
        Samples ``G(0), G(1), …`` along axis 0; other axes (agents) are independent.
    alpha
        Order; any real number (negative orders are fractional sums).
    memory
        Short memory ``L`` >= 1: only ``G(k-L+1) … G(k)`` enter; ``None`` keeps the full
        history, as (11) prints it.
    d
        Sampling interval ``d > 0``.

    Examples
    --------
    >>> gl_difference([1.0, 2.0, 4.0], 1.0).tolist()
    [1.0, 1.0, 2.0]
    >>> gl_difference([1.0, 2.0, 4.0], -1.0).tolist()
    [1.0, 3.0, 7.0]
    """
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 0:
        raise ValueError("x must have at least one axis")
    if not (math.isfinite(d) and d > 0):
        raise ValueError(f"d must be finite and > 0, got {d!r}")
    n = arr.shape[0]
    if memory is not None and memory < 1:
        raise ValueError(f"memory must be >= 1 or None, got {memory}")
    lag = n if memory is None else min(memory, n)
    w = gl_weights(alpha, lag)
    out = np.zeros_like(arr)
    # Σ_m w_m G(k - m): one shifted multiply-add per lag, vectorized over k.
    for m in range(lag):
        out[m:] += w[m] * arr[: n - m]
    return out * d ** (-alpha)


class GLDifference:
    """Streaming short-memory GL difference: O(L) work and memory per agent per step.

    A ring buffer of ``2L`` rows holds each sample twice, so the last ``L`` samples are
    always one contiguous slice and the sum is a single matrix-vector product.

    Examples
    --------
    >>> op = GLDifference(alpha=1.0, memory=4, n_agents=1)
    >>> [float(op.step(np.array([v]))[0]) for v in (1.0, 2.0, 4.0)]
    [1.0, 1.0, 2.0]
    """

    def __init__(self, alpha: float, memory: int, n_agents: int, d: float = 1.0) -> None:
        if memory < 1:
            raise ValueError(f"memory must be >= 1, got {memory}")
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"d must be finite and > 0, got {d!r}")
        self.alpha = alpha
        self.memory = memory
        self.n_agents = n_agents
        # newest sample first in the slice, so reverse the weights once
        self._w_rev = gl_weights(alpha, memory)[::-1].copy() * d ** (-alpha)
        self.reset()

    def reset(self) -> None:
        self._buf = np.zeros((2 * self.memory, self.n_agents))
        self._pos = 0  # slot of the next sample in the lower half

    def step(self, g: NDArray[np.float64]) -> Array:
        """Push ``G(k)`` and return ``Δ^α G(k)``; samples before the first count as zero."""
        L = self.memory
        p = self._pos
        self._buf[p] = g
        self._buf[p + L] = g
        self._pos = (p + 1) % L
        # rows p+1 … p+L hold G(k-L+1) … G(k), oldest first
        return self._w_rev @ self._buf[p + 1 : p + L + 1]
