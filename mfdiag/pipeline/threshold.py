"""Adaptive fault detection threshold (7) with the final value (68), and decision (43).

δ(k+1) = (1 - γ) δ(k) + γ δ∞(k),  δ∞(k) = floor + amplitude · exp(-rate · k)   (7), (68)

With δ(0) = 0.9, γ = 0.2 and (68)'s 0.05 + exp(-0.1 k): δ(1) = 0.93, δ(2) = 0.93497, …
An alarm is raised when |r(k)| > δ(k): (43) with its labels swapped back (D5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mfdiag.pipeline._check import check_fraction, check_positive

__all__ = ["FDT", "FDTParams", "FDTState", "fdt_init", "fdt_sequence", "fdt_step"]


@dataclass(frozen=True, kw_only=True, slots=True)
class FDTParams:
    """Threshold parameters; defaults are Section 6's δ(0) = 0.9, γ = 0.2 and (68)."""

    delta0: float = 0.9
    gamma: float = 0.2
    floor: float = 0.05
    amplitude: float = 1.0
    rate: float = 0.1

    def __post_init__(self) -> None:
        check_positive("delta0", self.delta0)
        check_fraction("gamma", self.gamma)
        check_positive("floor", self.floor)
        check_positive("amplitude", self.amplitude, allow_zero=True)
        check_positive("rate", self.rate, allow_zero=True)

    def final_value(self, k: int) -> float:
        """δ∞(k) of (68)."""
        return self.floor + self.amplitude * math.exp(-self.rate * k)


@dataclass(frozen=True, slots=True)
class FDTState:
    k: int
    delta: float
    """δ(k), returned by the next step."""


def fdt_init(params: FDTParams) -> FDTState:
    return FDTState(0, params.delta0)


def fdt_step(params: FDTParams, state: FDTState) -> tuple[FDTState, float]:
    """δ(k), and the state holding δ(k+1)."""
    out = state.delta
    # (7): δ(k+1) = (1 - γ) δ(k) + γ δ∞(k)
    nxt = (1.0 - params.gamma) * out + params.gamma * params.final_value(state.k)
    return FDTState(state.k + 1, nxt), out


class FDT:
    """Streaming threshold: ``step()`` returns δ(k) for k = 0, 1, 2, …

    Examples
    --------
    >>> fdt = FDT(FDTParams())
    >>> [round(fdt.step(), 5) for _ in range(5)]
    [0.9, 0.93, 0.93497, 0.92172, 0.89554]
    """

    def __init__(self, params: FDTParams) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.state = fdt_init(self.params)

    def step(self) -> float:
        self.state, out = fdt_step(self.params, self.state)
        return out


def fdt_sequence(params: FDTParams, n: int) -> NDArray[np.float64]:
    """δ(0) … δ(n-1) as an array (the same recursion as :class:`FDT`)."""
    fdt = FDT(params)
    return np.array([fdt.step() for _ in range(n)])
