"""The Section 6 benchmark: plant (62), reference (64) and the paper's fault (67).

Plant (62), with the denominator guarded (D1):

    O_i(k+1) = ϑ_i u_i(k) + O_i(k) u_i(k) / (1 + |O_i(k)|^β_i) + f_i(k)

``f`` is the plant-additive fault (62) prints; a sensor fault is added to the measured
output instead (D11). For even integer β, ``|O|^β = O^β``, so this is (62) with the public
benchmark's ``1 + O^β``; for other β it stays defined and >= 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["PlantParams", "paper_fault", "paper_reference", "plant_step"]

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True, slots=True)
class PlantParams:
    """ϑ_i and β_i of (62), one per agent (Section 6: ϑ = 1, β = 2 for all three)."""

    vartheta: tuple[float, ...] = (1.0, 1.0, 1.0)
    beta: tuple[float, ...] = (2.0, 2.0, 2.0)

    def __post_init__(self) -> None:
        if len(self.vartheta) != len(self.beta) or not self.vartheta:
            raise ValueError("vartheta and beta must be non-empty and of equal length")
        if not all(np.isfinite(v) for v in self.vartheta):
            raise ValueError("vartheta must be finite")
        if not all(np.isfinite(b) and b > 0 for b in self.beta):
            raise ValueError("beta must be finite and > 0")

    @property
    def n_agents(self) -> int:
        return len(self.vartheta)


def plant_step(params: PlantParams, o: Array, u: Array, fault: Array | float = 0.0) -> Array:
    """O(k+1) from O(k), u(k) and the plant-additive fault f(k) (62)."""
    # one β for every agent: |O|^β with a scalar exponent, and O·O for β = 2 (the same
    # value, |O|² = O², and several times faster than an exponent array); likewise skip
    # ϑ = 1 and a zero fault. The batch simulator calls this once per step on (B, N).
    betas, vts = set(params.beta), set(params.vartheta)
    if betas == {2.0}:
        power = o * o
    else:
        power = np.abs(o) ** (betas.pop() if len(betas) == 1 else np.asarray(params.beta))
    drive = u if vts == {1.0} else np.asarray(params.vartheta) * u
    # (62) with the guarded denominator 1 + |O|^β >= 1 (D1)
    out = drive + o * u / (1.0 + power)
    return out if isinstance(fault, float) and fault == 0.0 else out + fault


def paper_reference(k: ArrayLike) -> Array:
    """(64): O_d(k) = 0.5 + 0.25 sin(0.0314 k) + 0.3 cos(0.0628 k)."""
    kk = np.asarray(k, dtype=np.float64)
    return 0.5 + 0.25 * np.sin(0.0314 * kk) + 0.3 * np.cos(0.0628 * kk)


def paper_fault(n_steps: int, onset: int = 151) -> Array:
    """(67) read as a recursion (D12): F(k) = 0 for k < onset, then
    F(k) = F(k-1) / (1 + F(k-1)²) + 0.08 cos(0.6 k).

    Examples
    --------
    >>> f = paper_fault(153)
    >>> float(f[150]), round(float(f[151]), 6), round(float(f[152]), 6)
    (0.0, -0.069968, -0.149275)
    """
    f = np.zeros(n_steps)
    for k in range(max(onset, 1), n_steps):
        prev = f[k - 1]
        f[k] = prev / (1.0 + prev * prev) + 0.08 * np.cos(0.6 * k)
    return f
