"""Did a real-time run keep its control rate?  The verdict ``robot-runtime run`` prints last.

A run paced to wall-clock deadlines that falls behind still does what it was asked (the
controller sees the measured period), but its figures are not those of the configured rate,
so it must not end with ``ok``.  The rule (issue 12): the run did not keep its rate when its
achieved mean rate is below :data:`MIN_RATE_FRACTION` of the configured rate, or when more
than :data:`MAX_OVERRUN_FRACTION` of its ticks overran their deadline.  The exit status stays
0.  While the run goes on, :mod:`robot_runtime.ratewatch` watches the rate over the last second
(``rate_low``, ``rate_ok``) and stops a run that stays below its floor (``rate_floor``): this
verdict is the whole run's, that watch the moment's.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from robot_runtime.loop import LoopResult

#: Below this fraction of the configured rate (achieved mean), the rate was not kept.
MIN_RATE_FRACTION = 0.9
#: Above this fraction of ticks past their deadline, the rate was not kept.
MAX_OVERRUN_FRACTION = 0.10


@dataclass(frozen=True, slots=True)
class RateReport:
    """How a real-time run kept its rate.

    Attributes:
        target_hz: the configured control rate (Hz), ``1 / dt``.
        achieved_hz: ticks per second of wall-clock time over the run (Hz, the mean; NaN
            without a measured period).
        ticks: ticks run.
        overruns: ticks that ended past their deadline.
        median_tick_ms: wall-clock time (ms) of a tick's own work (read, controller, write),
            the median; NaN without ticks.
        bus_retries: transactions the servo bus sent again during the run (``None``: the bus
            does not count them).
    """

    target_hz: float
    achieved_hz: float
    ticks: int
    overruns: int
    median_tick_ms: float
    bus_retries: int | None = None

    @property
    def overrun_fraction(self) -> float:
        """Overruns per tick (0 without ticks)."""
        return self.overruns / self.ticks if self.ticks else 0.0

    @property
    def kept(self) -> bool:
        """True when the run kept its rate (no ticks at all counts as kept: nothing to judge)."""
        if self.ticks == 0:
            return True
        slow = math.isfinite(self.achieved_hz) and (
            self.achieved_hz < MIN_RATE_FRACTION * self.target_hz
        )
        return not slow and self.overrun_fraction <= MAX_OVERRUN_FRACTION

    def causes(self) -> list[str]:
        """The likely reasons the rate was not kept, most specific first."""
        period_ms = 1e3 / self.target_hz
        found = []
        if self.bus_retries:
            found.append(
                f"the servo bus sent {self.bus_retries} transactions again (replies lost or "
                "late: the cable, its termination, the bit rate, or a loaded host)"
            )
        if math.isfinite(self.median_tick_ms) and self.median_tick_ms >= 0.9 * period_ms:
            found.append(
                f"a tick's own work takes a median {self.median_tick_ms:.1f} ms of the "
                f"{period_ms:.1f} ms period, mostly the bus's read and write (`robot-runtime "
                "bus-doctor` measures the bus's cycle)"
            )
        if not found:
            found.append(
                f"the ticks themselves are short (median {self.median_tick_ms:.1f} ms of "
                f"{period_ms:.1f} ms): the host did not run the loop in time (a loaded machine?)"
            )
        return found

    def words(self) -> str:
        """For the operator, in one line: achieved rate, target, overruns, likely cause."""
        return (
            f"{self.achieved_hz:.0f} Hz achieved of {self.target_hz:.0f} Hz "
            f"({self.achieved_hz / self.target_hz:.2f} of the target), "
            f"{self.overruns} of {self.ticks} ticks overran; likely cause: "
            + "; ".join(self.causes())
        )

    def as_dict(self) -> dict[str, float | int | bool | None]:
        """For ``summary.json`` (``rate``): the fields and ``kept``; NaN as ``None``."""
        out: dict[str, float | int | bool | None] = {}
        for key, value in asdict(self).items():
            finite = not isinstance(value, float) or math.isfinite(value)
            out[key] = value if finite else None
        out["kept"] = self.kept
        return out


def rate_report(result: LoopResult, dt: float, bus_retries: int | None = None) -> RateReport:
    """Judge ``result`` of a real-time run at control period ``dt`` (s).

    The achieved rate is the inverse of the mean wall-clock period between ticks
    (``period_us``), so a few long stalls weigh as much as many small delays.
    """
    ticks = len(result.trace)
    achieved = math.nan
    tick_ms = math.nan
    if ticks:
        period = result.column("period_us")
        period = period[np.isfinite(period) & (period > 0)]
        if period.size:
            achieved = 1e6 / float(np.mean(period))
        work = result.column("tick_us")
        work = work[np.isfinite(work)]
        if work.size:
            tick_ms = float(np.median(work)) * 1e-3
    return RateReport(1.0 / dt, achieved, ticks, result.overruns, tick_ms, bus_retries)
