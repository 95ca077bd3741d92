"""The brain: the paper's closed loop on a body that lives in another process, over zenoh.

The body process (``robot_runtime.remote.body_node``) owns the HAL, the safety stage and, in
simulation, the physics; it publishes a STATE each cycle, paced in real time, and applies the
newest valid COMMAND.  The brain runs :func:`robot_runtime.loop.run_closed_loop` unchanged on
two stand-ins:

- :class:`RemoteBody`, the body interface of the loop over the link: ``read`` gives the
  newest STATE as an :class:`~robot_runtime.body.Observation`, ``write`` limits the goals
  with a mirror :class:`~robot_runtime.safety.SafetyStage` (the body's own limits, so the
  trace shows what the body will send) and publishes a COMMAND; ``hold``/``disable``/``estop``
  call the body's services with short timeouts and never hang;
- :class:`RemotePlant`: time is the newest STATE's body time, ``advance`` waits for the next
  STATE (the body paces), ``truth`` copies the simulator's truth block (NaN on hardware).

Failure detection (the acceptance figure: the brain stops commanding and reports within
200 ms of the body's death): the body's liveliness token going away wakes the brain at once
(zenoh notices a killed process in a few ms).  The body owns the safe state (docs/body.md,
"The safe-state ladder"): a brain that misses STATE never e-stops it.

- No STATE for ``state_timeout_s`` (0.3 s; counted from the brain's wake-up when the host
  stalled the brain itself: ``LinkStats.stalls``) while the token stays (hung, link cut): the
  brain stops commanding at once (event ``state_timeout``; the body's watchdog holds) and
  waits up to ``ride_through_s`` for STATE; when it comes back the brain commands again from
  the measured positions (``state_resumed``), else the body is lost.
- A body in ``hold`` is commanded on for up to ``ride_through_s`` (event ``body_hold``): a
  watchdog hold resumes by itself on those fresh commands (``body_resumed``).
- A body whose mode leaves ``active``/``rearm`` otherwise (relaxed, e-stop, fault, disabled,
  a hold longer than that) is reported with the mode and the body's words.

Each loss is a :class:`~robot_runtime.errors.CommunicationError` of device ``"body <prefix>"``,
which the loop catches in its one place: no COMMAND is published after it, and the loop's
e-stop after a lost body is not sent (``estop_not_sent``): the body's watchdog holds and
relaxes by its ladder.  Service calls carry their deadline on the body's clock, learned from
STATE stamps (:meth:`StateFeed.body_clock`); a call the body takes late is not executed, so
``<service>_not_delivered`` means the body did not do it.

Every STATE payload is decoded on the brain's thread (zenoh's callback only queues it); a
malformed, truncated, oversized, wrong-version, wrong-robot, out-of-order or non-finite one is
counted and dropped, never used (:class:`LinkStats`).

Clocks: body time (STATE ``t``, s) is the plant's clock; round trips and the loop's timing are
measured on the brain's ``time.monotonic`` (s), and the round trip of a command is the brain's
clock when the STATE echoing it arrives minus the stamp the brain put on it, so it is valid
across hosts.  Joint values are in the robot description's joint order (rad, rad/s, N·m, °C);
the wrench is in the sensor frame (N, N·m).
"""

from __future__ import annotations

import json
import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.body import BodyEvent, Observation
from robot_runtime.control.params import ControllerParams
from robot_runtime.description import RobotDescription
from robot_runtime.errors import CommunicationError, LifecycleError, LinkError, MessageError
from robot_runtime.hal import JointStates, Wrench
from robot_runtime.loop import LoopResult, SensorMount, TruthSample, trace_columns
from robot_runtime.ratewatch import RateMonitor
from robot_runtime.safety import SafetyLimits, SafetyStage
from robot_runtime.transport import messages as msg
from robot_runtime.transport.keys import ANY_BODY_PRESENCE, Keys, prefix_of_presence
from robot_runtime.transport.link import HEALTH, REALTIME, TELEMETRY, FifoBox, Link, LinkSettings

FloatArray = NDArray[np.float64]

#: A wait for a STATE that returns this much past its deadline (s) was a stall of the
#: brain's own process (the host descheduled it), not a silence of the body.
STALL_S = 0.05
#: Body modes in which it follows the brain's commands.
FOLLOWING = ("active", "rearm")
#: The timeouts :func:`derive_timeouts` derives unless given.
DERIVED = ("state_timeout_s", "ride_through_s", "service_timeout_s")
#: A loaded host's stall the brain's state timeout allows beyond the body's watchdog (s).
STATE_MARGIN_S = 0.05
#: TCP's minimum retransmission timeout (s, Linux): a service call rides on the reliable link.
TCP_MIN_RTO_S = 0.2
#: The shortest service timeout (s).
SERVICE_FLOOR_S = 1.0
#: Service calls that measure the round trip at connect (their median counts).
RTT_PROBES = 3
_MODE_WORDS = {
    "inactive": "is disabled (torque off): someone called disable, or a relaxed hold timed out",
    "hold": "holds the robot at its measured pose and did not resume on the brain's commands "
    "(a sensor fault, a protection stop, or a hold longer than the ride-through): "
    "`robot-runtime enable` re-arms",
    "relaxed": "relaxed the robot after a hold (its relax action: compliant by default); only "
    "`robot-runtime enable` resumes",
    "estop": "is e-stopped (latched: `robot-runtime clear-estop`, then enable)",
    "fault": "reports a device fault",
}


@dataclass(frozen=True, slots=True)
class BrainSettings:
    """Timeouts of the brain (all s).

    The timeouts named in ``derive`` are replaced at connect by :func:`derive_timeouts`,
    from the body's watchdog settings (its ``status``) and the round trip measured then; the
    values here are what a body that does not say keeps.  The command line derives all three
    (:data:`DERIVED`) but those given; settings made here derive none unless told.

    Attributes:
        state_timeout_s: no valid STATE for this long and the body is lost (0.3 s: over
            TCP's 200 ms minimum retransmission timeout, so one lost segment or a short stall
            of a loaded host is not a lost body; a killed body is noticed at once by its token).
        connect_timeout_s: how long to wait for the body's presence and first STATE.
        enable_timeout_s: how long to wait for the body to become active (after our enable
            call, or for someone else's when the brain does not enable); ``None``: forever.
        call_timeout_s: timeout of the enable and status calls.
        service_timeout_s: timeout of the hold, disable and e-stop calls (the body may be
            gone: record it and go on).
        health_period_s: period of the brain's HEALTH messages.
        ride_through_s: after a state timeout, how long to wait for STATE to come back
            before the body counts as lost; also how long a body in ``hold`` is commanded
            on so that it can resume (1 s: the body's default ``relax_after_ms``); 0: a state
            timeout or a hold ends the run at once.
        reply_share: the share of a call's timeout left for the reply's flight: the body
            must take the call within ``(1 - reply_share) * timeout`` of its sending.
        rate_floor: below this fraction of the control rate for 1 s (ticks: STATEs the brain
            answered) the brain stops commanding, the body's watchdog holds
            (:mod:`robot_runtime.ratewatch`; 0: never).
        derive: the timeouts derived at connect (names of these fields among
            ``state_timeout_s``, ``ride_through_s``, ``service_timeout_s``; empty: all as
            given).
    """

    state_timeout_s: float = 0.3
    connect_timeout_s: float = 3.0
    enable_timeout_s: float | None = 5.0
    call_timeout_s: float = 2.0
    # a deadline half of it away covers one of TCP's retransmissions (200 ms at least) and a
    # round trip: at 10 % loss a 0.3 s timeout let the closing disable arrive late (dropped)
    service_timeout_s: float = 1.0
    health_period_s: float = 0.2
    ride_through_s: float = 1.0
    reply_share: float = 0.5
    rate_floor: float = 0.5
    derive: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        unknown = sorted(set(self.derive) - set(DERIVED))
        if unknown:
            raise ValueError(f"BrainSettings.derive: unknown {', '.join(unknown)}")


def derive_timeouts(
    settings: BrainSettings, watchdog: dict[str, Any] | None, rtt_s: float
) -> tuple[BrainSettings, str]:
    """The brain's timeouts from the body's watchdog and the measured round trip.

    Rules (each only for a field in ``settings.derive``; the others stay as given):

    * ``state_timeout_s = cmd_timeout + 2 rtt + STATE_MARGIN_S``: the brain stops commanding
      on a silence only after the body's own watchdog would have held (``cmd_timeout_ms``,
      body time), a round trip for what was in flight, twice for jitter, and a margin for a
      loaded host's stall (250 ms + 2 x 1 ms + 50 ms = 0.3 s with the body's defaults on one
      host: the value it had before it was derived);
    * ``ride_through_s = relax_after``: the brain waits for STATE (or commands a holding body
      on) as long as the body can still resume by itself; after the relax only ``enable``
      resumes, so waiting longer drives nothing;
    * ``service_timeout_s = max(SERVICE_FLOOR_S, 2 (TCP_MIN_RTO_S + 2 rtt))``: half of it is
      the call's deadline at the body (``reply_share``), which then covers one of TCP's
      retransmissions and a round trip each way.

    Args:
        settings: the brain's settings (their values are the fallbacks).
        watchdog: the body's ``status`` ``watchdog`` block (``cmd_timeout_ms``,
            ``relax_after_ms``), or ``None`` when the body did not say.
        rtt_s: the measured round trip of a service call (s); NaN: not measured.

    Returns:
        The settings to run with, and one line saying what was derived from what.
    """
    rtt = rtt_s if math.isfinite(rtt_s) and rtt_s > 0.0 else 0.0
    wd = watchdog if isinstance(watchdog, dict) else {}
    changes: dict[str, float] = {}
    words: list[str] = []

    def ms_of(key: str) -> float | None:
        value = wd.get(key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            return None
        return float(value) if math.isfinite(value) and value >= 0.0 else None

    cmd_ms = ms_of("cmd_timeout_ms")
    if "state_timeout_s" in settings.derive and cmd_ms is not None and cmd_ms > 0.0:
        changes["state_timeout_s"] = cmd_ms * 1e-3 + 2.0 * rtt + STATE_MARGIN_S
        words.append(
            f"state timeout {changes['state_timeout_s'] * 1e3:.0f} ms (body watchdog "
            f"{cmd_ms:g} ms + 2 x round trip + {STATE_MARGIN_S * 1e3:.0f} ms)"
        )
    relax_ms = ms_of("relax_after_ms")
    if "ride_through_s" in settings.derive and relax_ms is not None:
        changes["ride_through_s"] = relax_ms * 1e-3
        words.append(f"ride-through {relax_ms:g} ms (the body's relax_after_ms)")
    if "service_timeout_s" in settings.derive:
        changes["service_timeout_s"] = max(SERVICE_FLOOR_S, 2.0 * (TCP_MIN_RTO_S + 2.0 * rtt))
        words.append(f"service timeout {changes['service_timeout_s'] * 1e3:.0f} ms")
    measured = f"round trip {rtt_s * 1e3:.1f} ms" if math.isfinite(rtt_s) else "no round trip"
    said = "" if wd else "; the body did not give its watchdog: those stay as given"
    line = f"{measured}: " + (", ".join(words) if words else "nothing derived") + said
    derived = replace(
        settings,
        state_timeout_s=changes.get("state_timeout_s", settings.state_timeout_s),
        ride_through_s=changes.get("ride_through_s", settings.ride_through_s),
        service_timeout_s=changes.get("service_timeout_s", settings.service_timeout_s),
    )
    return derived, line


class _StateQueue(FifoBox):
    """Every STATE payload in arrival order (so each bad one is counted, and a bad newest one
    never hides a good one before it), with a wake-up for the brain's thread."""

    def __init__(self) -> None:
        super().__init__(capacity=256)
        self.ready = threading.Event()

    def put(self, payload: bytes) -> None:
        """Queue ``payload`` and wake the waiter (zenoh's thread)."""
        super().put(payload)
        self.ready.set()


_VARYING = re.compile(r"b'[^']*'|b\"[^\"]*\"|\d+")


def _percentile(values: FloatArray, q: float) -> float | None:
    v = values[np.isfinite(values)]
    return float(np.percentile(v, q)) if v.size else None


@dataclass(slots=True)
class LinkStats:
    """What the brain measured on the link (monotonic times in s, brain clock).

    Attributes:
        rx_ok, rx_bad, rx_stale: STATE payloads used, dropped as malformed (any
            :class:`MessageError` or a non-finite joint position), dropped as not newer than
            the one in hand.
        bad_reasons: the first words of each kind of malformed payload, with counts.
        state_gaps: STATEs taken whose seq skipped one or more (``states_missed`` in all).
        max_state_interval_ms: the largest time between two STATEs taken.
        rtt_ms: per new echo: arrival of the STATE echoing a command minus its stamp (ms).
        response_ms: per command: arrival of the STATE it answers to its publication (ms).
        deadline_misses: commands published later than one control period after their STATE
            arrived (the body had moved on to its next cycle).
        commands, telemetry, health: messages published.
        body_lost_s: when the brain noticed the body was gone (``None``: it was not).
        last_command_s: when the brain published its last COMMAND.
        stalls: waits for a STATE that woke more than :data:`STALL_S` late (the host
            descheduled the brain): the state timeout restarted at the wake-up.
        outages, outages_resumed: state timeouts ridden through; those after which STATE
            came back and the brain commanded again.
        body_holds, body_resumed: holds of the body seen while commanding; those it resumed.
    """

    capacity: int
    rx_ok: int = 0
    rx_bad: int = 0
    rx_stale: int = 0
    bad_reasons: dict[str, int] = field(default_factory=dict)
    state_gaps: int = 0
    states_missed: int = 0
    max_state_interval_ms: float = 0.0
    rtt_ms: FloatArray = field(init=False)
    n_rtt: int = 0
    response_ms: FloatArray = field(init=False)
    n_response: int = 0
    deadline_misses: int = 0
    commands: int = 0
    telemetry: int = 0
    health: int = 0
    body_lost_s: float | None = None
    last_command_s: float | None = None
    stalls: int = 0
    outages: int = 0
    outages_resumed: int = 0
    body_holds: int = 0
    body_resumed: int = 0

    def __post_init__(self) -> None:
        self.rtt_ms = np.full(self.capacity, math.nan)
        self.response_ms = np.full(self.capacity, math.nan)

    def add_rtt(self, ms: float) -> None:
        """Record one round trip (ms); beyond the capacity the newest overwrite a ring."""
        self.rtt_ms[self.n_rtt % self.capacity] = ms
        self.n_rtt += 1

    def add_response(self, ms: float, dt_s: float) -> None:
        """Record one STATE-to-COMMAND time (ms) against the control period ``dt_s`` (s)."""
        self.response_ms[self.n_response % self.capacity] = ms
        self.n_response += 1
        if ms > dt_s * 1e3:
            self.deadline_misses += 1

    def bad(self, reason: str) -> None:
        """Count one dropped payload under the first words of ``reason``."""
        self.rx_bad += 1
        # one kind per cause, whatever the bytes: "bad magic b'XX'" and "bad magic b'\x01y'"
        kind = _VARYING.sub("#", reason.split(":", 1)[0])[:60]
        self.bad_reasons[kind] = self.bad_reasons.get(kind, 0) + 1

    def summary(self) -> dict[str, Any]:
        """The ``link`` section of ``summary.json`` (ms, counts; monotonic s for the times)."""
        rtt = self.rtt_ms[: min(self.n_rtt, self.capacity)]
        resp = self.response_ms[: min(self.n_response, self.capacity)]
        return {
            "rtt_ms": {
                "p50": _percentile(rtt, 50),
                "p99": _percentile(rtt, 99),
                "max": _percentile(rtt, 100),
                "samples": int(rtt.size),
            },
            "response_ms": {"p50": _percentile(resp, 50), "p99": _percentile(resp, 99)},
            "deadline_misses": self.deadline_misses,
            "state_gaps": {
                "count": self.state_gaps,
                "states_missed": self.states_missed,
                "max_interval_ms": self.max_state_interval_ms,
            },
            "rx_ok": self.rx_ok,
            "rx_bad": self.rx_bad,
            "rx_stale": self.rx_stale,
            "bad_reasons": dict(self.bad_reasons),
            "commands": self.commands,
            "telemetry": self.telemetry,
            "health": self.health,
            "body_lost_monotonic_s": self.body_lost_s,
            "last_command_monotonic_s": self.last_command_s,
            "brain_stalls": self.stalls,
            "outages": self.outages,
            "outages_resumed": self.outages_resumed,
            "body_holds": self.body_holds,
            "body_resumed": self.body_resumed,
        }


def _newer(seq: int, than: int) -> bool:
    """Whether STATE seq ``seq`` comes after ``than`` (seq wraps at 2**32)."""
    return 0 < ((seq - than) & 0xFFFFFFFF) < 0x80000000


class StateFeed:
    """The body's STATE stream as the brain sees it: the newest valid STATE and its arrival
    time, the body's presence, and the counters of :class:`LinkStats`."""

    def __init__(self, link: Link, n_joints: int, stats: LinkStats) -> None:
        self.link = link
        self.n = n_joints
        self.stats = stats
        self.header: msg.Header | None = None
        self.state: msg.State | None = None
        self.arrival_s = math.nan
        self.resumed_s = -math.inf
        self.last_rejected: str | None = None
        self.present = False
        self.ever_present = False
        self.lost_s: float | None = None
        self._echo_seq: int | None = None
        # arrival (brain clock) minus stamp (body clock) of recent STATEs: their minimum is
        # the clock offset plus the fastest one-way trip
        self._offsets = np.full(256, math.inf)
        self._n_offsets = 0
        self._queue = _StateQueue()
        self._lock = threading.Lock()
        link.subscribe(link.keys.state, self._queue)
        link.watch_presence(self._on_presence, link.keys.presence("body"))

    def _on_presence(self, key: str, alive: bool) -> None:
        # zenoh's thread: record and wake the brain, nothing else
        with self._lock:
            self.present = alive
            if alive:
                self.ever_present = True
                self.lost_s = None
            elif self.ever_present and self.lost_s is None:
                self.lost_s = time.monotonic()
        self._queue.ready.set()

    @property
    def gone(self) -> bool:
        """The body's presence token went away after it was seen."""
        with self._lock:
            return self.ever_present and not self.present

    def _take(self) -> bool:
        """Decode everything queued; keep the newest valid STATE.  ``True`` if it changed."""
        changed = False
        for payload, arrival in self._queue.drain():
            try:
                h, state = msg.decode_state(payload, self.n)
            except MessageError as exc:
                self.stats.bad(str(exc))
                self.last_rejected = str(exc)
                continue
            if not np.all(np.isfinite(state.position_rad)):
                reason = "state: non-finite joint position"
                self.stats.bad(reason)
                self.last_rejected = reason
                continue
            if self.header is not None and not _newer(h.seq, self.header.seq):
                self.stats.rx_stale += 1
                continue
            if self.header is not None:
                skipped = ((h.seq - self.header.seq) & 0xFFFFFFFF) - 1
                if skipped > 0:
                    self.stats.state_gaps += 1
                    self.stats.states_missed += skipped
                gap_ms = (arrival - self.arrival_s) * 1e3
                self.stats.max_state_interval_ms = max(self.stats.max_state_interval_ms, gap_ms)
            if state.cmd_seq != self._echo_seq and math.isfinite(state.cmd_stamp):
                if self._echo_seq is not None or state.cmd_seq != 0:
                    self.stats.add_rtt((arrival - state.cmd_stamp) * 1e3)
                self._echo_seq = state.cmd_seq
            self.header, self.state, self.arrival_s = h, state, arrival
            self._offsets[self._n_offsets % self._offsets.size] = arrival - h.stamp
            self._n_offsets += 1
            self.stats.rx_ok += 1
            changed = True
        return changed

    def wait_next(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` (s) for a STATE newer than the one in hand; ``True`` if
        one came.  Returns early (``False``) when the body's presence goes."""
        deadline = time.monotonic() + timeout_s
        graced = False
        while True:
            self._queue.ready.clear()
            if self._take():
                return True
            if self.gone:
                return False
            now = time.monotonic()
            left = deadline - now
            if left <= 0.0:
                if graced or now - deadline <= STALL_S or self.resumed_s > self.arrival_s:
                    return False
                # this thread woke far past its deadline: the host stalled it, and the
                # STATEs sent meanwhile may still be on their way; the count restarts now
                # (once until a STATE comes: stalls in a row do not hide a hung body)
                graced = True
                self.stats.stalls += 1
                self.resumed_s = now
                deadline = now + timeout_s
                left = timeout_s
            self._queue.ready.wait(left)

    def body_clock(self, now: float) -> float:
        """The body's monotonic clock (s) at the brain's ``now`` (s), from the STATE stamps of
        the last 256 STATEs (it lags the true one by the fastest one-way trip); NaN before a
        STATE came."""
        if self._n_offsets == 0:
            return math.nan
        return now - float(self._offsets.min())

    def age_s(self) -> float:
        """Time since the STATE in hand arrived, or since the brain resumed from a stall of
        its own if that is later (s; infinite when no STATE came)."""
        if not math.isfinite(self.arrival_s):
            return math.inf
        return time.monotonic() - max(self.arrival_s, self.resumed_s)


class RemoteSensor:
    """Stands for the body's F/T sensor in the loop (its name tells its errors apart)."""

    def __init__(self, name: str) -> None:
        self.name = name


class RemoteBody:
    """The body interface :func:`~robot_runtime.loop.run_closed_loop` uses, over the link.

    Args:
        link: the brain's session (keys of the robot).
        description: the robot (joint order and safety limits).
        feed: the STATE stream.
        settings: timeouts.
        enable: call the body's enable service in :meth:`enable`; else wait for someone else
            (``robot-runtime enable``) to enable it.
        control_dt_s: the control period (s), for deadline misses.
        on_report: called once, on the brain's thread, with a line saying why the body is
            lost (to print it the moment it is known).
    """

    def __init__(
        self,
        link: Link,
        description: RobotDescription,
        feed: StateFeed,
        settings: BrainSettings,
        enable: bool,
        control_dt_s: float,
        on_report: Callable[[str], None] | None = None,
    ) -> None:
        self.link = link
        self.feed = feed
        self.settings = settings
        self.do_enable = enable
        self.dt = control_dt_s
        self.on_report = on_report
        self.name = f"body {link.keys.prefix}"
        self.sensor = RemoteSensor(f"F/T sensor of {self.name}")
        self.safety = SafetyStage(SafetyLimits.from_description(description))
        self.events: list[BodyEvent] = []
        self.lost: str | None = None
        #: the mode the body left following for (its own safe state), if that ended the run
        self.left_mode: str | None = None
        self._held_since = math.nan  # when the brain first saw the body in hold (monotonic s)
        #: the brain loop's rate watch, restarted when commanding resumes after an outage or
        #: a hold: the ladder owns those (the outage has its own events), and the ticks it
        #: missed must not then count as a rate below the floor
        self.rate_watch: RateMonitor | None = None
        self._commanding = False
        self._connected = False
        self._seq = 0
        n = len(description.joints)
        self._obs = Observation(JointStates.empty(n), Wrench(), Wrench())
        self._cmd = msg.Command(np.zeros(n))
        self._pub = link.publisher(link.keys.command, REALTIME)

    def _event(self, t: float, event: str, reason: str) -> None:
        self.events.append(BodyEvent(t, event, reason))

    # ------------------------------------------------------------------- bring-up

    def connect(self) -> None:
        """Wait for the body's presence and its first valid STATE.

        Raises:
            LinkError: none within ``connect_timeout_s``, naming the prefix and the prefixes
                on which a body is present (the "wrong robot prefix" error).
            LifecycleError: the body is a simulated robot that has fallen (the words say how
                to reset it).
        """
        if self._connected:
            return
        prefix = self.link.keys.prefix
        deadline = time.monotonic() + self.settings.connect_timeout_s
        while self.feed.state is None or not self.feed.present:
            left = deadline - time.monotonic()
            if left <= 0.0:
                break
            self.feed.wait_next(min(left, 0.05))
        if self.feed.state is not None and self.feed.present:
            self._refuse_fallen(self.feed.state)
            self._derive()
            self._connected = True
            return
        try:
            seen = sorted({prefix_of_presence(k) for k in self.link.present(ANY_BODY_PRESENCE)})
        except Exception:  # the query itself failed: say what we know
            seen = []
        if not self.feed.present:
            where = (
                f"bodies are present on: {', '.join(seen)} (give --robot or --prefix)"
                if seen
                else "no body is present on any prefix there"
            )
            raise LinkError(
                prefix,
                f"no body on this prefix within {self.settings.connect_timeout_s:.1f} s; {where}",
            )
        why = f" (last one dropped: {self.feed.last_rejected})" if self.feed.last_rejected else ""
        raise LinkError(
            prefix,
            f"a body is present but sent no valid STATE within "
            f"{self.settings.connect_timeout_s:.1f} s{why}",
        )

    def _derive(self) -> None:
        """Measure the round trip with ``status`` calls and derive the timeouts from it
        and the body's watchdog (:func:`derive_timeouts`); event ``timeouts``."""
        if not self.settings.derive:
            return
        rtts: list[float] = []
        watchdog: dict[str, Any] | None = None
        for _ in range(RTT_PROBES):
            start = time.monotonic()
            try:
                ok, text = self.link.call("status", "", self.settings.service_timeout_s)
            except LinkError:
                break
            rtts.append(time.monotonic() - start)
            try:
                status = json.loads(text) if ok else None
            except ValueError:
                status = None
            if isinstance(status, dict) and isinstance(status.get("watchdog"), dict):
                watchdog = status["watchdog"]
        # the median: one probe that met a retransmission is not the link's round trip
        rtt = sorted(rtts)[len(rtts) // 2] if rtts else math.nan
        self.settings, line = derive_timeouts(self.settings, watchdog, rtt)
        self._event(math.nan, "timeouts", line)

    def reset_hint(self) -> str:
        """The command that resets this body (its endpoint, zenoh file and prefix)."""
        from robot_runtime.transport.keys import default_prefix

        s = self.link.settings
        words = ["robot-runtime reset"]
        words += [f"--connect {e}" for e in s.connect]
        if s.config_file is not None:
            words.append(f"--zenoh-config {s.config_file}")
        elif not s.connect:  # the endpoint the brain connected to by default
            words += [f"--connect {e}" for e in s.default_connect]
        if self.link.keys.prefix != default_prefix("small14"):
            words.append(f"--prefix {self.link.keys.prefix}")
        return " ".join(words)

    def _refuse_fallen(self, state: msg.State) -> None:
        """A simulated robot lying on the floor is no start for a run: say how to reset it.

        Raises:
            LifecycleError: the STATE's truth says the robot has fallen.
        """
        fell = state.truth.fell if state.truth is not None else None
        if fell is None:
            return
        when = ""
        backend = "sim"
        try:
            _ok, text = self.link.call("status", "", self.settings.service_timeout_s)
            status = json.loads(text)
            fallen = status.get("fallen")
            if isinstance(fallen, dict) and isinstance(fallen.get("t_s"), int | float):
                when = f"at {float(fallen['t_s']):.2f} s: "
            backend = str(status.get("backend") or "sim")
        except (LinkError, ValueError, AttributeError):
            pass
        if backend == "sim":
            todo = f"run `{self.reset_hint()}` then enable"
        else:  # the emulated robot has no reset: its emulators keep their own state
            todo = f"the {backend} body cannot reset it: restart the body process, then enable"
        raise LifecycleError(self.name, f"the simulated robot has fallen ({when}{fell}); {todo}")

    def configure(self, t: float = math.nan) -> None:
        """Connect (see :meth:`connect`); the body's devices are already up."""
        self.connect()
        self._event(t, "configured", f"{self.name} present, STATE flowing")

    def _wait_mode(self, modes: tuple[str, ...], timeout_s: float | None) -> msg.State:
        """The first STATE whose mode is in ``modes``.

        Raises:
            CommunicationError: the body went away, or it did not get there in time.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            state = self.feed.state
            if state is not None and state.mode in modes:
                return state
            self._bring_up_gap()
            if deadline is not None and time.monotonic() > deadline:
                mode = state.mode if state is not None else "unknown"
                # a timeout: the body keeps its own safe state (no e-stop for it)
                raise self._lose(
                    f"still {mode} after {timeout_s:.1f} s (expected {' or '.join(modes)})"
                )
            if not self.feed.wait_next(self.settings.state_timeout_s):
                self._bring_up_gap()

    def _bring_up_gap(self) -> None:
        """No STATE for a state timeout while bringing the body up: nothing is commanded yet,
        so the gap (a datagram link still opening, a burst lost) is waited out as a running
        brain rides one out, up to ``ride_through_s``.

        Raises:
            CommunicationError: the body's presence went, or no STATE for that long.
        """
        if self.feed.gone:
            self._check_alive()
        s = self.settings
        age, limit = self.feed.age_s(), max(s.state_timeout_s, s.ride_through_s)
        if age > limit:
            raise self._lose(
                f"no valid STATE for {age * 1e3:.0f} ms while bringing the body up (limit "
                f"{limit * 1e3:.0f} ms, the ride-through): the body is hung or the link is cut"
            )

    def enable(self, t: float = math.nan) -> None:
        """Enable the body and start commanding from its measured positions.

        With ``enable`` the body's enable service is called; otherwise this waits (up to
        ``enable_timeout_s``) for someone else to enable it.  The mirror safety stage then
        restarts from the positions of the first active STATE, as the body's does.

        Raises:
            LifecycleError: the body refused (its words: e.g. e-stop latched).
            CommunicationError: the body went away or never became active.
        """
        if self.do_enable:
            try:
                ok, text = self.link.call("enable", "", self.settings.call_timeout_s)
            except LinkError as exc:
                raise CommunicationError(self.name, f"enable: {exc}") from None
            if not ok:
                raise LifecycleError(self.name, f"refused to enable: {msg.ack_words(text)}")
            state = self._wait_mode(FOLLOWING, self.settings.call_timeout_s)
        else:
            self._event(t, "waiting", "for the body to be enabled (robot-runtime enable)")
            state = self._wait_mode(FOLLOWING, self.settings.enable_timeout_s)
        self.safety.resync(state.position_rad)
        self._commanding = True
        self._event(t, "enabled", f"{self.name} {state.mode}; commanding from measured positions")

    # ----------------------------------------------------------------------- tick

    def _lose(self, reason: str) -> CommunicationError:
        """Stop commanding, keep the reason, report it once; the error to raise."""
        self._commanding = False
        if self.lost is None:
            self.lost = reason
            if self.feed.stats.body_lost_s is None:
                self.feed.stats.body_lost_s = time.monotonic()
            if self.on_report is not None:
                self.on_report(f"{self.name}: {reason}")
        return CommunicationError(self.name, reason)

    def _check_alive(self, t: float = math.nan) -> None:
        if self.feed.gone:
            lost = self.feed.lost_s
            ago = (time.monotonic() - lost) * 1e3 if lost is not None else math.nan
            raise self._lose(
                f"the body's presence token is gone ({ago:.0f} ms ago): the body process "
                "died or closed its session, or nothing came through the link for the "
                f"liveliness lease ({self.link.settings.lease_ms} ms: a stopped body, an "
                "outage); the brain stopped commanding"
            )
        age = self.feed.age_s()
        if age > self.settings.state_timeout_s and self._commanding:
            if self.settings.ride_through_s > 0.0 and self._ride_out(age, t):
                return
            if self.feed.gone:
                self._check_alive()  # not commanding any more: says the token went
            age = self.feed.age_s()
        if age > self.settings.state_timeout_s:
            dropped = self.feed.last_rejected
            why = f"; last payload dropped: {dropped}" if dropped else ""
            raise self._lose(
                f"no valid STATE for {age * 1e3:.0f} ms (limit "
                f"{self.settings.state_timeout_s * 1e3:.0f} ms){why}: the body is hung or the "
                "link is cut; the brain stopped commanding"
            )

    def _ride_out(self, age: float, t: float) -> bool:
        """No STATE for ``age`` (s) while commanding: stop commanding (the body's watchdog
        holds) and wait up to ``ride_through_s`` for STATE; ``True`` when it came back and
        the brain commands again from the measured positions."""
        feed, s = self.feed, self.settings
        self._commanding = False
        feed.stats.outages += 1
        self._event(
            t,
            "state_timeout",
            f"no valid STATE for {age * 1e3:.0f} ms (limit {s.state_timeout_s * 1e3:.0f} ms): "
            f"stopped commanding, the body's watchdog holds; waiting up to "
            f"{s.ride_through_s:g} s for it (no e-stop)",
        )
        end = time.monotonic() + s.ride_through_s
        while feed.age_s() > s.state_timeout_s:
            left = end - time.monotonic()
            if left <= 0.0 or feed.gone:
                return False
            feed.wait_next(min(left, s.state_timeout_s))
        state = feed.state
        assert state is not None
        self.safety.resync(state.position_rad)
        self._commanding = True
        feed.stats.outages_resumed += 1
        if self.rate_watch is not None:
            self.rate_watch.reset()
        self._event(
            t,
            "state_resumed",
            f"STATE back (body {state.mode}): commanding again from the measured positions",
        )
        return True

    def _ride_hold(self, t: float) -> bool:
        """The body holds while the brain commands: ``True`` to command on (within
        ``ride_through_s`` of the first STATE in hold), so a watchdog hold can resume."""
        now = time.monotonic()
        if not math.isfinite(self._held_since):
            self._held_since = now
            self.feed.stats.body_holds += 1
            if self.settings.ride_through_s > 0.0:
                self._event(
                    t,
                    "body_hold",
                    f"the body holds: commanding on for up to {self.settings.ride_through_s:g} "
                    "s so that it can resume",
                )
        return now - self._held_since < self.settings.ride_through_s

    def _mode_reason(self, mode: str) -> str:
        """The body's own words on why it is in ``mode`` (its ``status`` service: the
        e-stop or fault reason, else the reason of its newest event into that mode), or ''."""
        try:
            _ok, text = self.link.call("status", "", self.settings.service_timeout_s)
            status = json.loads(text)
        except (LinkError, ValueError):
            return ""
        if not isinstance(status, dict):
            return ""
        for key in (f"{mode}_reason", "reason"):
            value = status.get(key)
            if isinstance(value, str) and value:
                return value
        events = status.get("events")
        if isinstance(events, list):
            for event in reversed(events):
                if isinstance(event, dict) and event.get("mode") == mode and event.get("reason"):
                    return str(event["reason"])
        return ""

    def read(self, t: float = math.nan) -> Observation:
        """The newest STATE as an observation (buffers reused: copy what you keep).

        Raises:
            CommunicationError: the body's presence is gone, no STATE for
                ``state_timeout_s``, or its mode says it no longer follows.
        """
        self._check_alive(t)
        state = self.feed.state
        assert state is not None  # connect() waited for one
        if self._commanding and state.mode == "hold" and self._ride_hold(t):
            return msg.fill_observation(self._obs, state, t)
        if self._commanding and state.mode in FOLLOWING and math.isfinite(self._held_since):
            held = (time.monotonic() - self._held_since) * 1e3
            self._held_since = math.nan
            self.feed.stats.body_resumed += 1
            self.safety.resync(state.position_rad)
            if self.rate_watch is not None:
                self.rate_watch.reset()
            self._event(t, "body_resumed", f"the body resumed ({state.mode}) after {held:.0f} ms")
        if self._commanding and state.mode not in FOLLOWING:
            words = _MODE_WORDS.get(state.mode, "stopped following")
            why = self._mode_reason(state.mode)
            self.left_mode = state.mode
            raise self._lose(
                f"the body {words} (mode {state.mode}"
                + (f": {why})" if why else ")")
                + "; the brain stopped commanding"
            )
        return msg.fill_observation(self._obs, state, t)

    def _publish(self, goal_rad: FloatArray) -> None:
        h = self.feed.header
        cmd = self._cmd
        cmd.goal_rad[:] = goal_rad
        cmd.state_seq = h.seq if h is not None else 0
        cmd.state_stamp = h.stamp if h is not None else math.nan
        self._seq += 1
        now = time.monotonic()
        self._pub.put(msg.encode_command(cmd, self._seq, now))
        stats = self.feed.stats
        stats.commands += 1
        stats.last_command_s = now
        stats.add_response((now - self.feed.arrival_s) * 1e3, self.dt)

    def write(self, requested_rad: FloatArray, dt: float) -> FloatArray:
        """Limit ``requested_rad`` (rad) with the mirror safety stage and publish it as the
        COMMAND answering the STATE in hand; returns what the body will send.

        Raises:
            LifecycleError: the brain is not commanding (not enabled, or the body was lost).
        """
        if not self._commanding:
            raise LifecycleError(self.name, "not enabled: commands are not sent")
        sent = self.safety.apply(requested_rad, dt)
        self._publish(sent)
        return sent

    # ---------------------------------------------------------------- safe states

    def _service(self, t: float, name: str, reason: str) -> None:
        """Call ``name`` with a short timeout; an unanswered call is an event, never a hang."""
        if self.feed.gone:
            self._event(t, f"{name}_not_delivered", "the body is gone")
            return
        timeout = self.settings.service_timeout_s
        now = time.monotonic()
        # the body executes it only if it takes it by then (its own clock): the rest of the
        # timeout is for the reply, so no reply means it was not done
        deadline = self.feed.body_clock(now) + (1.0 - self.settings.reply_share) * timeout
        try:
            # the body logs its own reason for the call; the brain's is in its events
            ok, text = self.link.call(name, "", timeout, deadline_s=deadline)
        except LinkError as exc:
            self._event(
                t,
                f"{name}_not_delivered",
                f"{exc}; its deadline passed, so the body drops it (service_late): not executed",
            )
            return
        if not ok:
            self._event(t, f"{name}_refused", text)

    def hold(self, t: float, reason: str) -> None:
        """Hold the measured pose: one last COMMAND at the newest STATE's positions, then no
        more (the body's watchdog holds; a hold never resumes by itself)."""
        state = self.feed.state
        # not into a body that already holds: a fresh command would resume its watchdog hold
        if (
            self._commanding
            and state is not None
            and state.mode in FOLLOWING
            and not self.feed.gone
        ):
            self.safety.resync(state.position_rad)
            self._publish(self.safety.last_sent)
        self._commanding = False
        self._event(t, "hold", reason)

    def disable(self, t: float = math.nan, reason: str = "disabled") -> None:
        """Stop commanding and ask the body to turn torque off."""
        self._commanding = False
        self._service(t, "disable", reason)
        self._event(t, "torque_off", reason)

    def estop(self, t: float = math.nan, reason: str = "e-stop") -> None:
        """Stop commanding and ask the body to e-stop (torque off, latched).

        When the run ended because the body itself left following (hold, relaxed, e-stop,
        fault, disabled), or because the brain lost the body (no STATE, presence gone), the
        body's own safe state stands and is not escalated: turning torque off under a holding
        humanoid would drop it, and a timeout is the body watchdog's to act on.  The event
        says so.  (An operator's ``robot-runtime estop`` calls the service itself: it latches.)
        """
        self._commanding = False
        self._event(t, "estop", reason)
        if self.lost is not None and self.left_mode is None:
            self._event(
                t,
                "estop_not_sent",
                f"the brain lost the body ({self.lost}); its watchdog holds, then relaxes "
                "(stop, not limp): not escalated to a torque-off",
            )
            return
        if self.left_mode is not None:
            self._event(
                t,
                "estop_not_sent",
                f"the body is in its own safe state (mode {self.left_mode}); not escalated",
            )
            return
        self._service(t, "estop", reason)


class RemotePlant:
    """Time on the body's side: the plant's clock is the newest STATE's body time (s).

    The body paces the loop; a STATE lost on the link, or several arriving at once (jitter),
    moves this clock more than one period between two ticks, so control time follows it
    (``follows_time``: the loop catches the controller up, and a run lasts its duration of
    body time).
    """

    follows_time = True

    def __init__(self, feed: StateFeed, state_timeout_s: float) -> None:
        self.feed = feed
        self.state_timeout_s = state_timeout_s

    @property
    def time_s(self) -> float:
        """Body time of the newest STATE (s); NaN before the first."""
        state = self.feed.state
        return state.t if state is not None else math.nan

    def advance(self, dt: float) -> None:
        """Wait for the body's next STATE (it paces the loop), at most the state timeout;
        a missing STATE is reported by the next :meth:`RemoteBody.read`, never here."""
        self.feed.wait_next(self.state_timeout_s)

    def truth(self, out: TruthSample) -> None:
        """Copy the STATE's simulator truth block into ``out`` (NaN, ``None`` on hardware)."""
        state = self.feed.state
        tr = state.truth if state is not None else None
        if tr is None:
            out.cop_x = out.cop_y = out.normal_force_n = out.cop_margin_m = math.nan
            out.trunk_tilt_deg = out.bar_internal_n = out.tip_x = out.tip_z = math.nan
            out.push_n[:] = math.nan
            out.support = 0
            out.fell = None
            return
        out.cop_x, out.cop_y = tr.cop_x, tr.cop_y
        out.normal_force_n, out.cop_margin_m = tr.normal_force_n, tr.cop_margin_m
        out.support = tr.support
        out.trunk_tilt_deg, out.bar_internal_n = tr.trunk_tilt_deg, tr.bar_internal_n
        out.push_n[:] = tr.push_n
        out.tip_x, out.tip_z = tr.tip_x, tr.tip_z
        out.fell = tr.fell


@dataclass(slots=True)
class BrainResult:
    """A brain run: the loop's result, the link's figures, why the body was lost (if)."""

    result: LoopResult
    stats: LinkStats
    lost: str | None

    def link_summary(self) -> dict[str, Any]:
        """The ``link`` section of ``summary.json``."""
        out = self.stats.summary()
        out["body_lost"] = self.lost
        return out


class _Telemetry:
    """Publishes each trace row (TELEMETRY) and the brain's HEALTH about every
    ``period_s``."""

    def __init__(
        self, link: Link, columns: tuple[str, ...], stats: LinkStats, period_s: float
    ) -> None:
        self.stats = stats
        self.crc = msg.columns_crc(columns)
        self.period_s = period_s
        self._tel = link.publisher(link.keys.telemetry, TELEMETRY)
        self._health = link.publisher(link.keys.health("brain"), HEALTH)
        self._seq = 0
        self._hseq = 0
        self._start = time.monotonic()
        self._next = self._start
        self._last = math.nan
        self._periods = np.full(256, math.nan)
        self._k = 0
        self._i_rtt = columns.index("rtt_ms")
        self._i_drops = columns.index("link_drops")

    def tick(self, row: FloatArray) -> None:
        now = time.monotonic()
        s = self.stats
        # link health into the row (kept in the trace too): the newest round trip, and the
        # STATEs lost or dropped so far
        row[self._i_rtt] = s.rtt_ms[(s.n_rtt - 1) % s.capacity] if s.n_rtt else math.nan
        row[self._i_drops] = s.states_missed + s.rx_bad
        self._seq += 1
        self._tel.put(msg.encode_telemetry(row, self.crc, self._seq, now))
        self.stats.telemetry += 1
        if math.isfinite(self._last):
            self._periods[self._k % self._periods.size] = (now - self._last) * 1e3
            self._k += 1
        self._last = now
        if now >= self._next:
            self._next = now + self.period_s
            self.health(now, "active")

    def health(self, now: float, mode: str) -> None:
        s = self.stats
        n_rtt = min(s.n_rtt, s.capacity)
        recent = s.rtt_ms[max(0, n_rtt - 200) : n_rtt] if s.n_rtt <= s.capacity else s.rtt_ms
        values = {
            "uptime_s": now - self._start,
            "cycles": float(s.commands),
            "overruns": float(s.deadline_misses),
            "rx_ok": float(s.rx_ok),
            "rx_bad": float(s.rx_bad),
            "rx_stale": float(s.rx_stale),
            "rtt_p50_ms": _percentile(recent, 50) or math.nan,
            "rtt_p99_ms": _percentile(recent, 99) or math.nan,
            "period_p50_ms": _percentile(self._periods, 50) or math.nan,
            "period_p99_ms": _percentile(self._periods, 99) or math.nan,
        }
        self._hseq += 1
        self._health.put(msg.encode_health("brain", mode, values, self._hseq, now))
        self.stats.health += 1


def run_brain(
    description: RobotDescription,
    params: ControllerParams,
    link_settings: LinkSettings,
    keys: Keys,
    duration_s: float,
    control_dt_s: float,
    *,
    enable: bool = True,
    settings: BrainSettings | None = None,
    on_report: Callable[[str], None] | None = None,
    on_connected: Callable[[], None] | None = None,
    progress: Callable[[float], None] | None = None,
    info: dict[str, Any] | None = None,
) -> BrainResult:
    """Connect to the body under ``keys``, run the paper's closed loop on it for
    ``duration_s`` (s) at ``control_dt_s`` (s), end with the body disabled (or e-stopped on a
    fault, as the in-process loop does).

    Publishes each tick's trace row (TELEMETRY), HEALTH about 5 times a second, and the
    presence token ``brain``.  The body paces the loop (one tick per STATE).

    Args:
        on_report: called with one line the moment the body is found lost.
        on_connected: called once the body is present and its STATE flows.
        info: what this run is, as JSON values (the keys of a recording's header that replay
            needs: :func:`robot_runtime.recording.run_info`), served on ``P/info/brain``
            for a recorder; ``None``: not served.

    Raises:
        ConfigError: a bad zenoh file or endpoint.
        LinkError: the endpoint cannot be reached, or no body on the prefix (names the
            prefixes that have one); raised before anything is commanded.
        LifecycleError: the body is a fallen simulated robot (reset it first).
    """
    from robot_runtime.control.paper import PaperController
    from robot_runtime.loop import run_closed_loop
    from robot_runtime.model.sagittal import SagittalModel

    s = settings or BrainSettings(derive=DERIVED)
    controller = PaperController(SagittalModel.from_description(description), params)
    ticks = round(duration_s / control_dt_s) + 64
    stats = LinkStats(capacity=ticks)
    link = Link(link_settings, keys, "brain")
    try:
        if info is not None:
            # before the presence token: a recorder that sees the token can ask at once
            link.offer(link.keys.info("brain"), msg.encode_ack(True, json.dumps(info)))
        link.announce("brain")
        feed = StateFeed(link, len(description.joints), stats)
        body = RemoteBody(link, description, feed, s, enable, control_dt_s, on_report)
        body.connect()
        s = body.settings  # the timeouts derived at connect
        plant = RemotePlant(feed, s.state_timeout_s)
        if on_connected is not None:
            on_connected()
        tel = _Telemetry(link, trace_columns(description.joint_names), stats, s.health_period_s)
        # the brain's tick rate (the STATEs it answers, the round trip in the row): below the
        # floor it stops commanding and the body's watchdog holds (no torque off)
        body.rate_watch = RateMonitor(1.0 / control_dt_s, floor_fraction=s.rate_floor)
        result = run_closed_loop(
            description,
            params,
            body,
            plant,
            SensorMount.for_description(description),
            duration_s,
            control_dt_s,
            controller=controller,
            realtime=False,  # the body paces: one tick per STATE
            progress=progress,
            on_tick=tel.tick,
            rate=body.rate_watch,
            on_rate=(lambda t, ev: on_report(f"{ev.event}: {ev.words}")) if on_report else None,
            rate_hold_only=True,
        )
        tel.health(time.monotonic(), "inactive")
        return BrainResult(result, stats, body.lost)
    finally:
        link.close()
