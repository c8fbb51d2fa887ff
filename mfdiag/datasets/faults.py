"""The fault library: what goes wrong, where it enters the loop, and its ground truth.

A :class:`Fault` is active from ``onset`` to ``end`` (exclusive; None: to the horizon) on
the listed agents (all when empty), and enters at one point of the loop:

- ``sensor``: the measured output is y = O + noise + f (for ``stuck``, y holds its last
  value before the onset);
- ``actuator``: the applied input is u + f (for ``actuator_loss``, (1 - η) u);
- ``plant``: f is added inside the recursion, as (62) prints it.

The ground truth ``fault`` is the deviation the fault causes at its entry point (measured
minus healthy measurement, applied minus commanded input, or the plant term), in that
entry's units; ``faulty`` is True wherever the fault is active.

Kinds (``magnitude`` is m):

| kind | f(k) while active |
|---|---|
| ``paper`` | (67) as a recursion from the onset (D12) |
| ``bias`` | m |
| ``drift`` | m · (k - onset + 1), a ramp |
| ``intermittent`` | m in the first ``duty · period`` steps of each ``period``, else inactive |
| ``noise_burst`` | Gaussian, σ = m, from the scenario's seeded generator |
| ``stuck`` | (sensor) y frozen at y(onset - 1) |
| ``actuator_loss`` | (actuator) u applied = (1 - m) u, m ∈ (0, 1] the loss of effectiveness |
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from mfdiag.datasets.plant import paper_fault
from mfdiag.pipeline._check import check_fraction

__all__ = ["ENTRIES", "FAULT_KINDS", "Fault"]

FaultKind = Literal[
    "paper", "bias", "drift", "intermittent", "noise_burst", "stuck", "actuator_loss"
]
FaultEntry = Literal["sensor", "actuator", "plant"]
FAULT_KINDS: tuple[FaultKind, ...] = (
    "paper", "bias", "drift", "intermittent", "noise_burst", "stuck", "actuator_loss",
)  # fmt: skip
ENTRIES: tuple[FaultEntry, ...] = ("sensor", "actuator", "plant")
#: the entry each non-additive kind needs
_ONLY = {"stuck": "sensor", "actuator_loss": "actuator"}


@dataclass(frozen=True, kw_only=True)
class Fault:
    """One fault; see the module docstring for the kinds and entries.

    Examples
    --------
    >>> f = Fault(kind="intermittent", onset=4, end=12, magnitude=0.5, period=4, duty=0.5)
    >>> f.active(14).astype(int).tolist()
    [0, 0, 0, 0, 1, 1, 0, 0, 1, 1, 0, 0, 0, 0]
    >>> f.signal(14, 1, None)[:8, 0].tolist()
    [0.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0]
    """

    kind: FaultKind = "paper"
    onset: int = 151
    end: int | None = None
    agents: tuple[int, ...] = ()
    entry: FaultEntry = "sensor"
    magnitude: float = 0.1
    period: int = 20
    duty: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {FAULT_KINDS}, got {self.kind!r}")
        if self.entry not in ENTRIES:
            raise ValueError(f"fault entry must be one of {ENTRIES}, got {self.entry!r}")
        need = _ONLY.get(self.kind)
        if need is not None and self.entry != need:
            raise ValueError(f"a {self.kind} fault enters at the {need}, not the {self.entry}")
        if self.onset < 1:
            raise ValueError(f"fault onset must be >= 1, got {self.onset}")
        if self.end is not None and self.end <= self.onset:
            raise ValueError(f"fault end must be after its onset, got {self.end} <= {self.onset}")
        if not np.isfinite(self.magnitude):
            raise ValueError(f"fault magnitude must be finite, got {self.magnitude}")
        if self.kind == "noise_burst" and self.magnitude < 0:
            raise ValueError(f"a noise burst's magnitude is a σ >= 0, got {self.magnitude}")
        if self.kind == "actuator_loss" and not 0 < self.magnitude <= 1:
            raise ValueError(f"actuator loss must be in (0, 1], got {self.magnitude}")
        if self.period < 1:
            raise ValueError(f"period must be >= 1 step, got {self.period}")
        check_fraction("duty", self.duty)

    def mask(self, n_agents: int) -> NDArray[np.bool_]:
        """Which agents the fault hits."""
        if any(not 0 <= a < n_agents for a in self.agents):
            raise ValueError(f"fault agents must be in [0, {n_agents}), got {self.agents}")
        m = np.zeros(n_agents, dtype=bool)
        m[list(self.agents) if self.agents else slice(None)] = True
        return m

    def active(self, n_steps: int) -> NDArray[np.bool_]:
        """Per step, whether the fault is active (shape ``(n_steps,)``)."""
        k = np.arange(n_steps)
        on = (k >= self.onset) & (k < (self.end if self.end is not None else n_steps))
        if self.kind == "intermittent":
            on &= (k - self.onset) % self.period < self.duty * self.period
        return on

    def signal(
        self, n_steps: int, n_agents: int, rng: np.random.Generator | None
    ) -> NDArray[np.float64]:
        """The additive f(k) of the additive kinds, ``(n_steps, n_agents)``, zero where
        inactive or on agents it does not hit. ``stuck`` and ``actuator_loss`` depend on the
        loop and have no signal (zeros)."""
        k = np.arange(n_steps)[:, None]
        m = self.magnitude
        if self.kind == "paper":
            f = paper_fault(n_steps, self.onset)[:, None]
        elif self.kind in ("bias", "intermittent"):
            f = np.full((n_steps, 1), m)
        elif self.kind == "drift":
            f = m * (k - self.onset + 1.0).astype(np.float64)
        elif self.kind == "noise_burst":
            if rng is None:
                raise ValueError("a noise burst needs a random generator")
            f = rng.normal(0.0, m, (n_steps, n_agents))
        else:
            f = np.zeros((n_steps, 1))
        return np.where(self.faulty(n_steps, n_agents), f, 0.0)

    def faulty(self, n_steps: int, n_agents: int) -> NDArray[np.bool_]:
        """Ground-truth flags ``(n_steps, n_agents)``: the fault is active on the agent."""
        return self.active(n_steps)[:, None] & self.mask(n_agents)[None, :]
