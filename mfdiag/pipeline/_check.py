"""Parameter validation shared by every stage: each failure names the parameter."""

from __future__ import annotations

import math

__all__ = ["check_fraction", "check_positive", "check_range"]


def check_positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    """Raise ``ValueError`` unless ``value`` is finite and > 0 (>= 0 with ``allow_zero``)."""
    ok = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")


def check_range(name: str, value: float, low: float, high: float, *, open_low: bool) -> None:
    """Raise ``ValueError`` unless ``low < value <= high`` (``low <= value`` if not open)."""
    above = value > low if open_low else value >= low
    if not (math.isfinite(value) and above and value <= high):
        left = "(" if open_low else "["
        raise ValueError(f"{name} must lie in {left}{low}, {high}], got {value!r}")


def check_fraction(name: str, value: float) -> None:
    """Raise ``ValueError`` unless ``0 < value < 1``."""
    if not (math.isfinite(value) and 0 < value < 1):
        raise ValueError(f"{name} must lie in (0, 1), got {value!r}")
