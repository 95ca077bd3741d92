"""Clocks: the loop asks a clock for each tick's time; the controller never reads one.

:class:`LockstepClock` gives ``t_k = k * dt`` exactly (bit-reproducible runs).  Wall time for
measuring compute cost is read only by the runner, never by algorithms.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class LockstepClock:
    """Simulated time advancing by exactly ``dt_s`` per tick."""

    dt_s: float

    def time(self, tick: int) -> float:
        """Time (s) of tick number ``tick``."""
        return tick * self.dt_s

    def period(self, tick: int) -> float:
        """Period (s) from tick ``tick`` to the next."""
        return self.dt_s
