"""Metrics of a run: tracking and estimation RMSE, detection figures (docs/metrics.md)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["first_alarm_steps", "rmse"]


def rmse(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    """Root mean square of ``a - b`` over every step and agent."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return float(np.sqrt(np.mean(d * d)))


def first_alarm_steps(alarm: NDArray[np.bool_], start: int) -> list[int | None]:
    """Per agent, the first step k >= ``start`` with an alarm, or None if there is none."""
    after = np.asarray(alarm)[start:]
    hit: list[bool] = np.asarray(after.any(axis=0)).tolist()
    first: list[int] = (np.asarray(after.argmax(axis=0)) + start).tolist()
    return [f if h else None for f, h in zip(first, hit, strict=True)]
