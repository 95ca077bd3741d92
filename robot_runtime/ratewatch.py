"""Is a real-time loop keeping its rate *now*?  The watch every loop feeds once a tick.

:mod:`robot_runtime.pacing` judges a run once it is over; :class:`RateMonitor` tells while it
runs (issue 13, item 6).  A loop gives it each tick's time on a monotonic clock (s) and, when
it knows them, why a tick may have been late: the servo bus's retries during the tick, the
newest link round trip (s), whether the tick overran its deadline.  The monitor counts the
ticks of the last :data:`WINDOW_S` (a sliding window) and reports:

- ``rate_low``: the achieved rate over the window fell below :data:`LOW_FRACTION` of the
  target; once per episode, with the achieved rate, the target and the likely cause, and
  again within the episode only when a more specific cause appears (checked four times a
  window: a loop slowed by a loaded host that then loses its bus replies says so);
- ``rate_ok``: the episode is over, the rate is back to :data:`OK_FRACTION` of the target;
- ``rate_floor``: the achieved rate has stayed below the floor (:data:`FLOOR_FRACTION` of the
  target unless configured) for :data:`FLOOR_S`: the loop must make a controlled stop (its
  own: a hold, then its usual stop path); once per episode.

The likely cause comes from what the window's ticks were fed, most specific first: ``bus
retries`` (any retry in the window), ``link round trip`` (the window's mean round trip longer
than one control period: the mean, so that the slow ticks count while the window is still
mostly the fast ones before them), else ``overruns`` (the loop's own work, or a host that did
not run it in time; a stretch of :data:`STALL_PERIODS` periods or more without a tick is named,
with its length: the process itself was not run).  A stretch the loop spent waiting for its input
over the link (the brain's wait for STATE, ``waited_s``) is the link's: ``link round trip``,
"the link was silent".

Pure: no clock, no I/O; the times are the caller's (the tests feed synthetic ones).  A tick
costs O(1) (deques); the cause is worked out when an event is made, and four times a window
while a low episode lasts.
"""

from __future__ import annotations

import collections
import math
import statistics
from dataclasses import dataclass

#: Below this fraction of the target over the window: ``rate_low``.
LOW_FRACTION = 0.9
#: At or above this fraction of the target over the window, a low episode ends (``rate_ok``).
OK_FRACTION = 0.95
#: Below this fraction of the target for :data:`FLOOR_S`: a controlled stop (0: never).
FLOOR_FRACTION = 0.5
#: The sliding window the rate is measured over (s).
WINDOW_S = 1.0
#: How long the windowed rate must stay below the floor before the stop (s).
FLOOR_S = 1.0

#: The causes a :class:`RateEvent` names, most specific first.
BUS_RETRIES = "bus retries"
LINK_ROUND_TRIP = "link round trip"
OVERRUNS = "overruns"
CAUSES = (BUS_RETRIES, LINK_ROUND_TRIP, OVERRUNS)
#: A stretch this many periods long without a tick is named in the ``overruns`` cause: the
#: process itself was not run (a stop, a host that did not schedule it).
STALL_PERIODS = 10.0

RATE_LOW = "rate_low"
RATE_OK = "rate_ok"
RATE_FLOOR = "rate_floor"


@dataclass(frozen=True, slots=True)
class RateEvent:
    """What the monitor reports.

    Attributes:
        event: ``rate_low``, ``rate_ok`` or ``rate_floor``.
        now_s: the tick's time (s, the caller's monotonic clock).
        achieved_hz: ticks over the last window per second (Hz).
        target_hz: the loop's configured rate (Hz).
        cause: one of :data:`CAUSES` (``None`` for ``rate_ok``).
        detail: the counters behind the cause, in words (e.g. ``37 bus retries in the last
            1.0 s``).
        floor_hz: the floor (Hz; 0: no floor).
    """

    event: str
    now_s: float
    achieved_hz: float
    target_hz: float
    cause: str | None
    detail: str
    floor_hz: float

    @property
    def words(self) -> str:
        """One line for an event log, a status line or an exit message."""
        rate = (
            f"{self.achieved_hz:.0f} Hz of {self.target_hz:.0f} Hz, "
            f"{self.achieved_hz / self.target_hz:.2f} of the target"
        )
        if self.event == RATE_OK:
            return f"rate back: {rate}"
        if self.event == RATE_FLOOR:
            return (
                f"rate below floor ({rate}; floor {self.floor_hz:.0f} Hz; cause: {self.cause}: "
                f"{self.detail})"
            )
        return f"rate low: {rate}; likely cause: {self.cause}: {self.detail}"


def check_floor(fraction: float, where: str = "rate floor") -> float:
    """``fraction`` if it is a usable floor (0 <= it < :data:`LOW_FRACTION`; 0: none).

    Raises:
        ValueError: not finite or out of range, the message naming ``where`` and the value.
    """
    if not (math.isfinite(fraction) and 0.0 <= fraction < LOW_FRACTION):
        raise ValueError(
            f"{where}: {fraction!r} is not a fraction of the target rate in [0, "
            f"{LOW_FRACTION:g}) (0: no floor stop; the default {FLOOR_FRACTION:g})"
        )
    return fraction


class RateMonitor:
    """The achieved rate of one loop over a sliding window, and its events (module docs).

    Args:
        target_hz: the loop's configured rate (Hz, > 0).
        floor_fraction: the floor as a fraction of ``target_hz`` (0 <= it < 0.9; 0: never
            request a stop).
        window_s: the window the rate is measured over (s, > 0); nothing is reported before
            the first tick is this old.
        floor_s: how long the rate must stay below the floor before the stop (s, >= 0).

    Raises:
        ValueError: a value out of range, named.
    """

    def __init__(
        self,
        target_hz: float,
        *,
        floor_fraction: float = FLOOR_FRACTION,
        window_s: float = WINDOW_S,
        floor_s: float = FLOOR_S,
    ) -> None:
        if not (math.isfinite(target_hz) and target_hz > 0.0):
            raise ValueError(f"rate monitor: target_hz must be finite and > 0, got {target_hz}")
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"rate monitor: window_s must be finite and > 0, got {window_s}")
        if not (math.isfinite(floor_s) and floor_s >= 0.0):
            raise ValueError(f"rate monitor: floor_s must be finite and >= 0, got {floor_s}")
        self.target_hz = target_hz
        self.floor_fraction = check_floor(floor_fraction)
        self.window_s = window_s
        self.floor_s = floor_s
        self._period_s = 1.0 / target_hz
        # per tick of the window: time, retries, round trip, overrun
        self._times: collections.deque[float] = collections.deque()
        self._retries: collections.deque[int] = collections.deque()
        self._rtts: collections.deque[float] = collections.deque()
        self._overruns: collections.deque[bool] = collections.deque()
        self._waits: collections.deque[float] = collections.deque()
        self._sum_retries = 0
        self._sum_overruns = 0
        self._first = math.nan
        self._below_floor_since = math.nan
        self._checked_s = math.nan  # when the cause of the episode was last checked
        #: the newest ``rate_low`` of the episode under way (``None``: the rate is kept)
        self.low: RateEvent | None = None
        #: the ``rate_floor`` of this episode (``None``: no stop requested)
        self.stop: RateEvent | None = None
        #: ``rate_low`` episodes so far
        self.episodes = 0
        self._events: list[RateEvent] = []

    @property
    def floor_hz(self) -> float:
        """The floor (Hz; 0: no floor)."""
        return self.floor_fraction * self.target_hz

    @property
    def achieved_hz(self) -> float:
        """Ticks of the last window per second (Hz); NaN before the window is full."""
        if not self._times or self._times[-1] - self._first < self.window_s:
            return math.nan
        return len(self._times) / self.window_s

    def warning(self) -> str | None:
        """For a status line while a low episode lasts: the window's rate now and the cause
        the episode started with (``None``: the rate is kept)."""
        if self.low is None:
            return None
        now = self.achieved_hz
        hz = now if math.isfinite(now) else self.low.achieved_hz
        return f"⚠ rate low: {hz:.0f} of {self.target_hz:.0f} Hz ({self.low.cause})"

    def reset(self) -> None:
        """Forget the window and the episode (the loop paused on purpose); counts stay."""
        for q in (self._times, self._retries, self._rtts, self._overruns, self._waits):
            q.clear()
        self._sum_retries = self._sum_overruns = 0
        self._first = self._below_floor_since = math.nan
        self.low = self.stop = None

    def tick(
        self,
        now_s: float,
        *,
        retries: int = 0,
        rtt_s: float = math.nan,
        overrun: bool = False,
        waited_s: float = 0.0,
    ) -> list[RateEvent]:
        """One tick of the loop at ``now_s`` (s, monotonic, not before the previous tick's).

        Args:
            retries: transactions the servo bus sent again during this tick (>= 0).
            rtt_s: the newest link round trip (s; NaN: unknown or no link).
            overrun: the tick ended past its deadline.
            waited_s: how long the tick waited for its input over the link (s; the brain's
                wait for STATE): a stretch without a tick spent waiting is the link's.

        Returns:
            The events of this tick (usually none; the list is reused by the next call).

        Raises:
            ValueError: ``now_s`` is not finite or goes back in time.
        """
        events = self._events
        events.clear()
        times = self._times
        if not math.isfinite(now_s) or (times and now_s < times[-1]):
            raise ValueError(
                f"rate monitor: tick time {now_s!r} is not finite or before the previous one"
            )
        if not times and math.isnan(self._first):
            self._first = now_s
        n_retries = max(0, int(retries))
        times.append(now_s)
        self._retries.append(n_retries)
        self._rtts.append(rtt_s)
        self._overruns.append(bool(overrun))
        self._waits.append(waited_s if math.isfinite(waited_s) else 0.0)
        self._sum_retries += n_retries
        self._sum_overruns += bool(overrun)
        edge = now_s - self.window_s
        while times[0] <= edge:
            times.popleft()
            self._sum_retries -= self._retries.popleft()
            self._rtts.popleft()
            self._sum_overruns -= self._overruns.popleft()
            self._waits.popleft()
        if now_s - self._first < self.window_s:
            return events  # the window is not full yet: nothing to judge
        achieved = len(times) / self.window_s
        target = self.target_hz
        if self.low is None:
            if achieved < LOW_FRACTION * target:
                self.low = self._event(RATE_LOW, now_s, achieved)
                self.episodes += 1
                self._checked_s = now_s
                events.append(self.low)
        elif achieved < OK_FRACTION * target:
            if now_s - self._checked_s >= 0.25 * self.window_s:
                self._checked_s = now_s
                # a more specific cause only (a cause that leaves the window as the rate
                # recovers is no news)
                if CAUSES.index(self.cause()[0]) < CAUSES.index(self.low.cause or OVERRUNS):
                    self.low = self._event(RATE_LOW, now_s, achieved)
                    events.append(self.low)
        else:
            events.append(self._event(RATE_OK, now_s, achieved))
            self.low = self.stop = None
            self._below_floor_since = math.nan
        if achieved < self.floor_hz:
            if math.isnan(self._below_floor_since):
                self._below_floor_since = now_s
            if self.stop is None and now_s - self._below_floor_since >= self.floor_s:
                self.stop = self._event(RATE_FLOOR, now_s, achieved)
                events.append(self.stop)
        else:
            self._below_floor_since = math.nan
        return events

    def cause(self) -> tuple[str, str]:
        """The likely cause of the window's rate and its counters in words."""
        w = f"in the last {self.window_s:g} s"
        if self._sum_retries > 0:
            return BUS_RETRIES, f"{self._sum_retries} bus retries {w}"
        rtts = [r for r in self._rtts if math.isfinite(r)]
        if rtts:
            rtt = statistics.fmean(rtts)
            if rtt > self._period_s:
                return (
                    LINK_ROUND_TRIP,
                    f"link round trip {rtt * 1e3:.1f} ms on average {w}, longer than the "
                    f"{self._period_s * 1e3:.1f} ms period",
                )
        gap = self._longest_gap_s()
        waited = max(self._waits, default=0.0)
        if gap > STALL_PERIODS * self._period_s and waited >= 0.5 * gap:
            return (
                LINK_ROUND_TRIP,
                f"no input for {waited * 1e3:.0f} ms {w}: the link was silent (an outage, or "
                "the other side stopped)",
            )
        if gap > STALL_PERIODS * self._period_s:
            return (
                OVERRUNS,
                f"no tick for {gap * 1e3:.0f} ms {w}: the process did not run (stopped, or a "
                f"host that did not schedule it); {self._sum_overruns} of {len(self._times)} "
                "ticks overran",
            )
        return (
            OVERRUNS,
            f"{self._sum_overruns} of {len(self._times)} ticks overran {w} (the loop's own "
            "work, or a host that did not run it in time)",
        )

    def _longest_gap_s(self) -> float:
        """The longest time without a tick in the window ending at the newest tick (s), the
        stretch before its first tick included (O(window), only when a cause is asked)."""
        times = self._times
        if not times:
            return 0.0
        longest = times[0] - (times[-1] - self.window_s)
        prev = times[0]
        for t in times:
            longest = max(longest, t - prev)
            prev = t
        return longest

    def _event(self, event: str, now_s: float, achieved: float) -> RateEvent:
        cause, detail = self.cause() if event != RATE_OK else (None, "")
        return RateEvent(event, now_s, achieved, self.target_hz, cause, detail, self.floor_hz)


def floor_argument(text: str) -> float:
    """``--rate-floor``'s type: a fraction of the target rate in [0, 0.9) (0: no stop).

    Raises:
        argparse.ArgumentTypeError: not a number, or out of range (the message says which).
    """
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a number (a fraction of the target rate, e.g. 0.5)"
        ) from None
    try:
        return check_floor(value, "rate floor")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


#: ``--rate-floor``'s help.
FLOOR_HELP = (
    "stop (hold, then the usual stop path) when the loop's achieved rate stays below this "
    f"fraction of its control rate for {FLOOR_S:g} s (default {FLOOR_FRACTION:g}; 0: never; "
    f"below {LOW_FRACTION:g} of the rate over {WINDOW_S:g} s is only a rate_low warning)"
)
