"""The body node: the HAL next to the robot, served over zenoh to a remote brain.

One thread does everything, once per cycle, paced to wall-clock deadlines::

    presence of the brain  -> watchdog
    service calls          -> ACK (enable, disable, estop, clear_estop, tare, status, reset);
                              one taken past its deadline is not executed (service_late)
    Body.read              -> joint states, bar wrench (sensor frame)
    newest COMMAND         -> decode (bad: rx_bad), order (older seq: rx_stale) -> watchdog
    watchdog.step          -> event log, device actions of the new mode
    Body.write / hold / disable / estop, as the mode says (every joint move: safety stage)
    STATE                  -> keys.state (mode, lifecycle, sent_rad, command echo, truth)
    plant.advance(dt)      -> sim / emulated: the physics lives in this process (it stands
                              still until the first enable: the robot hangs on its "stand")
    HEALTH (~5 Hz)         -> keys.health("body")

Times: ``now`` is the host's monotonic clock (s), the one zenoh hand-overs are stamped with
and STATE stamps carry; ``t`` is body time (s): the plant's time in simulation, time since
start on hardware.  Joint values are rad in the description's joint order; the wrench is in
the F/T sensor's frame (N, N·m).

A simulated robot that fell stays where it fell (the node latches the body time and the
reason: ``status``'s ``fallen``, event ``fell``) until ``reset`` puts it back in its initial
standing pose: simulated time 0, devices re-configured, torque off, mode ``inactive``, the
physics standing still until the next enable, as after start.  A body without a reset (the
emulated robot, hardware) refuses the call and says why.

Nothing a peer sends can stop the loop: a message that does not decode is counted and
dropped, a bus fault turns torque off (mode ``fault``) and the node keeps serving STATE and
``status``; an F/T sensor fault holds the robot (``sensor_fault``).  On stop: torque off,
event ``stopped``, the link closed within its timeout, the devices closed.
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.body import Body
from robot_runtime.errors import ConfigError, HalError, MessageError
from robot_runtime.hal import JointStates, Lifecycle
from robot_runtime.loop import FT_TIMEOUT_S, Plant, TruthSample
from robot_runtime.protection import Protection
from robot_runtime.ratewatch import FLOOR_FRACTION, RATE_FLOOR, RateMonitor
from robot_runtime.remote.events import EventLog
from robot_runtime.remote.watchdog import (
    ACTIVE,
    DRIVEN,
    ESTOP,
    FAULT,
    HOLD,
    INACTIVE,
    REARM,
    RELAXED,
    Transition,
    Watchdog,
    WatchdogConfig,
)
from robot_runtime.transport import messages as msg
from robot_runtime.transport.keys import SERVICES, Keys
from robot_runtime.transport.link import (
    HEALTH,
    REALTIME,
    FifoBox,
    Link,
    LinkSettings,
    ServiceCall,
    ServiceQueue,
)

if TYPE_CHECKING:
    from robot_runtime.control.params import ControllerParams
    from robot_runtime.description import RobotDescription
    from robot_runtime.hardware import HardwareConfig
    from robot_runtime.scenario import Scenario

FloatArray = NDArray[np.float64]

#: Backends of :func:`build_backend`.
BACKENDS = ("sim", "emulated", "hardware")
#: How often HEALTH is published (s).
HEALTH_PERIOD_S = 0.2
#: Joint speed under which the robot counts as still for a tare (rad/s).
STILL_RADPS = 0.05
#: Samples of a tare unless the call asks for another number.
TARE_SAMPLES = 10
#: Samples kept for the period and round-trip percentiles.
WINDOW = 1024
#: A round trip longer than this (s) is not a round trip (another host's clock).
RTT_MAX_S = 10.0
#: Commands kept between two cycles (a brain sends one a tick; more is a burst, dropped oldest).
COMMAND_QUEUE = 256


@dataclass(slots=True)
class NodeCounters:
    """What the node counted since it started.

    Attributes:
        cycles, overruns: cycles run; cycles that started more than one period late.
        rx_ok, rx_bad, rx_stale: commands decoded and in order; that did not decode (and
            malformed service requests); older than the newest seen.
        svc_calls, svc_bad, svc_refused: service calls; malformed ones; refusals.
        svc_late: service calls taken past their deadline, not executed (``service_late``).
        tx_errors: STATE or HEALTH that zenoh refused to send.
        hal_errors: device errors caught.
    """

    cycles: int = 0
    overruns: int = 0
    rx_ok: int = 0
    rx_bad: int = 0
    rx_stale: int = 0
    svc_calls: int = 0
    svc_bad: int = 0
    svc_refused: int = 0
    svc_late: int = 0
    tx_errors: int = 0
    hal_errors: int = 0


class _Ring:
    """The newest ``size`` samples (NaN: not yet), without allocation per sample."""

    def __init__(self, size: int = WINDOW) -> None:
        self.values = np.full(size, math.nan)
        self._i = 0

    def add(self, value: float) -> None:
        self.values[self._i] = value
        self._i = (self._i + 1) % len(self.values)

    def percentiles_ms(self) -> tuple[float, float]:
        v = self.values[np.isfinite(self.values)]
        if v.size == 0:
            return math.nan, math.nan
        p50, p99 = np.percentile(v, (50.0, 99.0))
        return float(p50) * 1e3, float(p99) * 1e3


@dataclass(slots=True)
class _Presence:
    """Presence changes of the brain, handed over from zenoh's thread."""

    changes: collections.deque[bool] = field(default_factory=collections.deque)

    def __call__(self, key: str, alive: bool) -> None:
        self.changes.append(alive)


class BodyNode:
    """Serve ``body`` over zenoh (see the module docstring).

    Args:
        description: the robot (joint order of every array).
        body: the devices behind the safety stage (UNCONFIGURED: :meth:`run` configures them).
        plant: where time passes in this process (sim, emulated), or ``None`` on hardware.
        keys: the robot's key expressions.
        settings: where the link listens (the body listens; brains connect).
        cycle_dt_s: the cycle period (s); also the ``dt`` of the safety stage's step limit.
        watchdog: watchdog settings.
        events: the event log (the caller closes it).
        on_close: called after the devices are closed (e.g. stop the emulators).
        still_radps: joint speed under which a tare is allowed (rad/s).
        hang_until_enabled: with a plant, its time stands still until the first successful
            enable: the simulated robot hangs at its initial pose, as a real one hangs on its
            stand, instead of collapsing with torque off before anyone enabled it.
        reset_plant: puts the simulated robot back in its initial pose at time 0 (the
            devices closed meanwhile); ``None``: the ``reset`` service is refused.
        backend: the backend's name, for the words of a refused reset.
        rate_floor: below this fraction of the cycle rate for 1 s the body holds the robot
            itself (:mod:`robot_runtime.ratewatch`; 0: never).
    """

    def __init__(
        self,
        description: RobotDescription,
        body: Body,
        plant: Plant | None,
        keys: Keys,
        settings: LinkSettings,
        cycle_dt_s: float,
        watchdog: WatchdogConfig,
        events: EventLog,
        *,
        on_close: Sequence[Callable[[], None]] = (),
        still_radps: float = STILL_RADPS,
        hang_until_enabled: bool = True,
        reset_plant: Callable[[], None] | None = None,
        backend: str | None = None,
        rate_floor: float = FLOOR_FRACTION,
    ) -> None:
        if not (math.isfinite(cycle_dt_s) and cycle_dt_s > 0.0):
            raise ValueError(f"body node: cycle_dt_s must be finite and > 0, got {cycle_dt_s}")
        if body.bus.joint_names != description.joint_names:
            raise ValueError("body node: the body's joints are not the description's")
        self.description = description
        self.body = body
        self.plant = plant
        #: Thermal and overload protection of the servos, on every read (docs/protection.md).
        self.protection = Protection.from_description(description)
        self._protection_stop: str | None = None
        self.keys = keys
        self.settings = settings
        self.dt = cycle_dt_s
        self.config = watchdog
        self.wd = Watchdog(watchdog)
        self.events = events
        self.on_close = tuple(on_close)
        self.still_radps = still_radps
        self.counters = NodeCounters()
        self.link: Link | None = None
        n = len(description.joint_names)
        self.n = n
        self.state = msg.State.empty(n, truth=plant is not None)
        self._truth = TruthSample()
        self._goal = np.zeros(n)  # the brain's newest applied goal (rad)
        self._hold = np.zeros(n)  # the positions re-synced at enable or hold (rad)
        self._target = np.zeros(n)  # what goes into the safety stage this cycle (rad)
        self._nan = np.full(n, math.nan)
        # every command in order (not latest-wins): a burst of malformed messages must never
        # hide the good command behind it
        self._commands = FifoBox(COMMAND_QUEUE)
        self._calls = ServiceQueue()
        self._presence = _Presence()
        self._periods = _Ring()
        self._rtts = _Ring()
        self._state_pub: Any = None
        self._health_pub: Any = None
        self._state_seq = 0
        self._health_seq = 0
        self._last_seq: int | None = None
        self._sensor_ok = True
        self._readable = False
        self._wrench_stamp = math.nan
        self._wrench_fresh_t = math.nan
        # a gap between cycles this long (s) is a stall of the body's own loop (see
        # Watchdog.stalled): half the command timeout, and never under four periods
        self._stall_s = max(0.5e-3 * watchdog.cmd_timeout_ms, 4.0 * cycle_dt_s)
        self._last_cycle = math.nan
        self._mono0 = time.monotonic()
        self._t0 = plant.time_s if plant is not None else 0.0
        self._last_rx_bad = ""
        self.period_stats_ms = (math.nan, math.nan)
        self.stopped = threading.Event()
        self.hang_until_enabled = hang_until_enabled
        self._hanging = plant is not None and hang_until_enabled
        self.reset_plant = reset_plant
        self.backend = backend or ("sim" if plant is not None else "hardware")
        #: when (body time, s) and why the simulated robot fell; ``None``: standing
        self.fallen: tuple[float, str] | None = None
        #: the achieved cycle rate (robot_runtime.ratewatch): rate_low / rate_ok events; below
        #: ``rate_floor`` of the rate for 1 s, a hold the body decides itself (then the ladder)
        self.rate = RateMonitor(1.0 / cycle_dt_s, floor_fraction=rate_floor)
        self._rate_seen: tuple[int, int | None] = (self.counters.overruns, None)

    # ------------------------------------------------------------------------ set-up

    def open(self) -> None:
        """Open the link: publishers, the command mailbox, the services, presence.

        Raises:
            ConfigError: a bad zenoh config file or endpoint.
            LinkError: the endpoint cannot be bound (in use, no such address).
        """
        if self.link is not None:
            return
        link = Link(self.settings, self.keys, "body")
        try:
            self._state_pub = link.publisher(self.keys.state, REALTIME)
            self._health_pub = link.publisher(self.keys.health("body"), HEALTH)
            link.subscribe(self.keys.command, self._commands)
            link.serve(SERVICES, self._calls)
            link.announce("body")
            link.watch_presence(self._presence, key=self.keys.presence("brain"))
        except BaseException:
            link.close()
            raise
        self.link = link

    def body_time(self) -> float:
        """Body time (s): the plant's time since start, or the host's since start."""
        if self.plant is not None:
            return self.plant.time_s - self._t0
        return time.monotonic() - self._mono0

    def _record(self, event: str, reason: str, mode: str | None = None) -> None:
        self.events.record(self.body_time(), event, reason, mode or self.wd.mode)

    # -------------------------------------------------------------------------- run

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Configure the devices, serve until ``stop`` is set or ``duration_s`` (s) of wall
        time passed, then shut down (torque off, link and devices closed).

        Raises:
            ConfigError, LinkError: the link could not be opened (nothing was started).
        """
        self.open()
        try:
            self._start()
            period = self.dt
            wall0 = time.perf_counter()
            deadline = wall0
            last = wall0
            end = math.inf if duration_s is None else wall0 + duration_s
            while not stop.is_set():
                self.cycle()
                self._watch_rate(time.monotonic())  # the paced loop only (not a test's steps)
                deadline += period
                now = time.perf_counter()
                if now >= end:
                    break
                if now < deadline:
                    stop.wait(deadline - now)
                    now = time.perf_counter()
                else:
                    self.counters.overruns += 1
                    if now > deadline + period:
                        deadline = now
                self._periods.add(now - last)
                last = now
        finally:
            self._shutdown("stop requested" if stop.is_set() else "duration reached")

    def _listening(self) -> tuple[str, ...]:
        if self.link is not None:
            return self.link.listening
        return self.settings.listen

    def _start(self) -> None:
        t = self.body_time()
        self.events.record(
            t,
            "started",
            f"body node up: {self.description.name}, {1.0 / self.dt:g} Hz, "
            f"prefix {self.keys.prefix}, listening on {', '.join(self._listening()) or '-'}",
            self.wd.mode,
            cmd_timeout_ms=self.config.cmd_timeout_ms,
            relax_after_ms=self.config.relax_after_ms,
            relax_action=self.config.relax_action,
            rearm_ramp_s=self.config.rearm_ramp_s,
            stall_grace=self.config.stall_grace,
            compliant_gain=self.config.compliant_gain,
            torque_off_after_ms=self.config.torque_off_after_ms,
            hold_resume=self.config.hold_resume,
        )
        try:
            self.body.configure(t)
            self._readable = True
        except HalError as exc:
            self.counters.hal_errors += 1
            self.wd.fault(time.monotonic(), f"bring-up: {exc}")
            self._apply_transitions(time.monotonic())

    def cycle(self) -> None:
        """One cycle (see the module docstring); public for tests that step the node."""
        now = time.monotonic()
        c = self.counters
        c.cycles += 1
        gap = now - self._last_cycle
        self._last_cycle = now
        if gap > self._stall_s:
            # the host descheduled this loop: what queued behind the stall is read before
            # anyone is blamed for silence (the brain's commands, the F/T stream); of the
            # gap, one period counts (stalls in a row still add up)
            self.wd.stalled(now, gap, self.dt)
            if self.plant is None:  # body time is the host's (a plant's stands still)
                self._wrench_fresh_t += gap - self.dt  # NaN (no sample yet) stays NaN
        while self._presence.changes:
            alive = self._presence.changes.popleft()
            self._last_seq = None  # a new brain numbers its commands afresh
            self.wd.brain(alive, now)
        for call in self._calls.drain():
            self._serve(call, now)
        self._apply_transitions(now)
        self._read(now)
        self._take_command(now)
        self._apply_transitions(now)
        self._act(now)
        self._apply_transitions(now)
        self._publish_state()
        if self.plant is not None and not self._hanging:
            self.plant.advance(self.dt)
        every = max(1, round(HEALTH_PERIOD_S / self.dt))
        if c.cycles % every == 1 or every == 1:
            self._publish_health(now)

    def _watch_rate(self, now: float) -> None:
        """Feed the rate watch with this cycle's end (s, monotonic), the bus retries and
        the overrun since the last cycle (not the link's round trip: the body's cycle never
        waits for the brain); its events go to the log, and a ``rate_floor`` is a hold the
        body decides itself (the watchdog's, applied by the next cycle)."""
        overruns, retries0 = self._rate_seen
        retries = getattr(getattr(self.body.bus, "stats", None), "retries", None)
        retries = retries if isinstance(retries, int) else None
        self._rate_seen = (self.counters.overruns, retries)
        new = retries - retries0 if retries is not None and retries0 is not None else 0
        late = self.counters.overruns != overruns
        for ev in self.rate.tick(now, retries=new, overrun=late):
            self._record(ev.event, ev.words)
            if ev.event == RATE_FLOOR:
                self.wd.device_hold(now, "rate_floor_hold", ev.words)

    # ------------------------------------------------------------------------ reading

    def _read(self, now: float) -> None:
        st = self.state
        body = self.body
        if not self._readable or body.bus.state not in (Lifecycle.INACTIVE, Lifecycle.ACTIVE):
            self._clear_readings()
            return
        t = self.body_time()
        try:
            if self._sensor_ok:
                obs = body.read(t)
                js = obs.joints
                st.force_n[:] = obs.wrench.force_n
                st.torque_nm[:] = obs.wrench.torque_nm
                st.raw_force_n[:] = obs.wrench_raw.force_n
                st.raw_torque_nm[:] = obs.wrench_raw.torque_nm
                st.wrench_stamp = obs.wrench.stamp_s
                self._check_wrench_fresh(now, t, obs.wrench.stamp_s)
            else:
                js = body.bus.read()
                self._clear_wrench()
        except HalError as exc:
            self.counters.hal_errors += 1
            if exc.device == body.sensor.name:
                self._sensor_ok = False
                self._clear_wrench()
                self.wd.sensor_fault(now, f"F/T sensor: {exc}")
            else:
                self._clear_readings()
                self.wd.fault(now, f"servo bus: {exc}")
            return
        st.position_rad[:] = js.position_rad
        st.velocity_radps[:] = js.velocity_radps
        st.effort_nm[:] = js.effort_nm
        st.temperature_c[:] = js.temperature_c
        st.error_flags[:] = js.error_flags
        self._protect(now, t, js)

    def _protect(self, now: float, t: float, js: JointStates) -> None:
        """Protection on this cycle's readings: its events into the log, its speed scale into
        the safety stage; a stop holds the robot, then turns torque off (whatever the relax
        action), and no enable is taken until the joint has cooled."""
        ps = self.protection.update(t, js)
        for ev in ps.events:
            self._record(ev.event, ev.message)
        self.body.safety.set_speed_scale(ps.speed_scale)
        if ps.stop and self._protection_stop is None:
            self._protection_stop = ps.stop_reason or "protection stop"
            self.wd.device_hold(now, "protection_hold", f"protection: {self._protection_stop}")

    def _still_hot(self) -> str | None:
        """Why an enable must wait after a protection stop (None: cooled, protection reset)."""
        if self._protection_stop is None:
            return None
        temps = self.state.temperature_c
        hot = [
            f"{self.protection.name(i)} at {temps[i]:.1f} °C (enable below "
            f"{lim.temp_warn_c - lim.temp_hysteresis_c:.0f} °C)"
            for i, lim in enumerate(self.protection.limits)
            if math.isfinite(temps[i]) and temps[i] >= lim.temp_warn_c - lim.temp_hysteresis_c
        ]
        if hot:
            return (
                f"refused: protection stop ({self._protection_stop}); still hot: "
                + ", ".join(hot)
                + "; let it cool"
            )
        self.protection.reset()
        self._protection_stop = None
        return None

    def _check_wrench_fresh(self, now: float, t: float, stamp: float) -> None:
        if stamp != self._wrench_stamp or not math.isfinite(self._wrench_fresh_t):
            self._wrench_stamp = stamp
            self._wrench_fresh_t = t
        elif t - self._wrench_fresh_t > FT_TIMEOUT_S:
            self._sensor_ok = False
            self._clear_wrench()
            self.wd.sensor_fault(
                now,
                f"F/T sensor {self.body.sensor.name}: no new sample for "
                f"{(t - self._wrench_fresh_t) * 1e3:.0f} ms (stopped streaming)",
            )

    def _clear_wrench(self) -> None:
        st = self.state
        for a in (st.force_n, st.torque_nm, st.raw_force_n, st.raw_torque_nm):
            a.fill(math.nan)
        st.wrench_stamp = math.nan

    def _clear_readings(self) -> None:
        st = self.state
        for a in (st.position_rad, st.velocity_radps, st.effort_nm, st.temperature_c):
            a.fill(math.nan)
        self._clear_wrench()

    # ----------------------------------------------------------------------- commands

    def _take_command(self, now: float) -> None:
        """Decode every command that came since the last cycle, oldest first; the newest
        valid one is the goal."""
        for payload, arrival in self._commands.drain():
            self._one_command(now, payload, arrival)

    def _one_command(self, now: float, payload: bytes, arrival: float) -> None:
        c = self.counters
        try:
            h, cmd = msg.decode_command(payload, self.n)
        except MessageError as exc:
            c.rx_bad += 1
            self._last_rx_bad = str(exc)
            return
        if self._last_seq is not None:
            ahead = (h.seq - self._last_seq) & 0xFFFFFFFF
            if ahead == 0 or ahead >= 0x80000000:
                c.rx_stale += 1
                return
        self._last_seq = h.seq
        c.rx_ok += 1
        if math.isfinite(cmd.state_stamp):
            rtt = now - cmd.state_stamp
            if 0.0 <= rtt < RTT_MAX_S:
                self._rtts.add(rtt)
        if self.wd.command(arrival, cmd.state_stamp):
            self._goal[:] = cmd.goal_rad
            self.state.cmd_seq = h.seq
            self.state.cmd_stamp = h.stamp

    # -------------------------------------------------------------------------- modes

    def _apply_transitions(self, now: float) -> None:
        for tr in self.wd.step(now):
            self._enter(tr)

    def _enter(self, tr: Transition) -> None:
        """Log a transition and do the device action of the mode it entered."""
        t = self.body_time()
        self.events.record(t, tr.event, tr.reason, tr.mode)
        if not tr.changed:
            return
        body = self.body
        try:
            if tr.mode == HOLD:
                body.hold(t, tr.reason)
                self._hold[:] = body.safety.last_sent
            elif tr.mode == REARM and tr.event == "hold_resumed":
                # the ramp starts where the robot is now (torque stayed on in the hold)
                body.safety.resync(self.state.position_rad)
                self._hold[:] = body.safety.last_sent
            elif tr.mode == RELAXED and (
                self.config.relax_action == "torque_off" or self._protection_stop is not None
            ):
                body.disable(t, tr.reason)
            elif tr.mode == INACTIVE:
                if body.bus.state is Lifecycle.ACTIVE:
                    body.disable(t, tr.reason)
            elif tr.mode == ESTOP:
                body.estop(t, tr.reason)
            elif tr.mode == FAULT:
                body.estop(t, f"device fault: {tr.reason}")
        except HalError as exc:
            self.counters.hal_errors += 1
            self.wd.fault(time.monotonic(), f"{tr.event}: {exc}")
        except ValueError as exc:  # a hold with no finite measured position
            self.counters.hal_errors += 1
            self.wd.fault(time.monotonic(), f"{tr.event}: {exc}")

    def _act(self, now: float) -> None:
        """Send this cycle's goals through the safety stage, as the mode says."""
        mode = self.wd.mode
        body = self.body
        sent_out = self.state.sent_rad
        if body.bus.state is not Lifecycle.ACTIVE:
            sent_out[:] = self._nan
            return
        target = self._target
        if mode == REARM:
            if self.wd.has_goal:
                a = self.wd.ramp(now)
                np.subtract(self._goal, self._hold, out=target)
                target *= a
                target += self._hold
            else:
                target[:] = self._hold
        elif mode == ACTIVE:
            target[:] = self._goal
        elif mode == HOLD:
            target[:] = self._hold
        elif (
            mode == RELAXED
            and self.config.relax_action != "torque_off"
            and not self._protection_stop
        ):
            pos = self.state.position_rad
            if not np.all(np.isfinite(pos)):
                sent_out[:] = self._nan
                return
            if self.config.relax_action == "compliant":
                # no gain control in the HAL: a position servo's torque is kp * (goal - q),
                # so the goal q + g * (hold - q) acts as a spring of stiffness g * kp pulling
                # towards the held pose (the servo's own damping unchanged)
                np.subtract(self._hold, pos, out=target)
                target *= self.config.compliant_gain
                target += pos
            else:
                target[:] = pos
        else:
            sent_out[:] = self._nan
            return
        try:
            sent = body.write(target, self.dt)
        except HalError as exc:
            self.counters.hal_errors += 1
            sent_out[:] = self._nan
            self.wd.fault(now, f"servo bus write: {exc}")
            return
        sent_out[:] = sent

    # ----------------------------------------------------------------------- services

    def _serve(self, call: ServiceCall, now: float) -> None:
        c = self.counters
        c.svc_calls += 1
        try:
            req = msg.decode_call(call.payload)
            args = _parse_args(call.name, req.text)
        except (MessageError, ValueError) as exc:
            c.rx_bad += 1
            c.svc_bad += 1
            self._reply(call, False, f"refused: malformed {call.name} request: {exc}")
            return
        late = req.late_by_s(now, call.received_s)
        if late > 0.0:
            # its caller has given up (or is about to): executing it now would make the two
            # sides disagree; nothing is done, the refusal is for a caller still listening
            c.svc_late += 1
            words = (
                f"{call.name} call dropped, not executed: taken {late * 1e3:.0f} ms past its "
                f"deadline ({_deadline_words(req, now, call.received_s)})"
            )
            self._record("service_late", words)
            self._reply(call, False, f"refused: late: {words}")
            return
        try:
            ok, words = self._handle(call.name, args, now)
        except Exception as exc:  # a service must never kill the loop
            ok, words = False, f"refused: {call.name} failed: {type(exc).__name__}: {exc}"
        self._reply(call, ok, words)

    def _reply(self, call: ServiceCall, ok: bool, words: str) -> None:
        if not ok:
            self.counters.svc_refused += 1
        if self.link is None:
            return
        try:
            self.link.answer(call, msg.encode_ack(ok, words))
        except Exception:  # the caller went away: nothing to answer
            self.counters.tx_errors += 1

    def _handle(self, name: str, args: dict[str, Any], now: float) -> tuple[bool, str]:
        wd = self.wd
        t = self.body_time()
        if name == "status":
            return True, json.dumps(self.status(), default=str)
        if name == "enable":
            return self._enable(now, t)
        if name == "disable":
            return wd.disable(now, "operator disabled (service)")
        if name == "estop":
            return wd.estop(now, "operator e-stop (service)")
        if name == "clear_estop":
            was = wd.mode
            ok, words = wd.clear_estop(now)
            if was == ESTOP:
                self.body.clear_estop(t)
            return ok, words
        if name == "tare":
            return self._tare(int(args.get("samples", TARE_SAMPLES)), now)
        if name == "reset":
            return self._reset(now, t)
        return False, f"refused: unknown service {name!r}"

    def _enable(self, now: float, t: float) -> tuple[bool, str]:
        wd = self.wd
        ok, why = wd.can_enable()
        if not ok:
            return False, why
        hot = self._still_hot()
        if hot is not None:
            return False, hot
        if wd.mode in DRIVEN:
            return True, f"already enabled ({wd.mode})"
        body = self.body
        bus, sensor = body.bus, body.sensor
        try:
            if body.estopped:  # latched by a fault (an operator e-stop is refused above)
                body.clear_estop(t)
            for dev in (bus, sensor):
                if dev.state is Lifecycle.FAULT:
                    dev.recover()
                if dev.state is Lifecycle.UNCONFIGURED:
                    dev.configure()
            self._readable = True
            measured = bus.read().position_rad
            body.safety.resync(measured)
            if bus.state is Lifecycle.INACTIVE:
                bus.activate()
            if sensor.state is Lifecycle.INACTIVE:
                sensor.activate()
        except (HalError, ValueError) as exc:
            self.counters.hal_errors += 1
            if wd.mode != FAULT and isinstance(exc, HalError):
                wd.fault(now, f"enable failed: {exc}")
            return False, f"refused: enable failed: {exc}"
        self._hold[:] = body.safety.last_sent
        self._sensor_ok = True
        self._wrench_fresh_t = math.nan
        self._last_seq = None
        self._hanging = False
        return wd.enable(now)

    def _reset(self, now: float, t: float) -> tuple[bool, str]:
        """The ``reset`` service (see the module docstring)."""
        if self.reset_plant is None or self.plant is None:
            if self.backend == "emulated":
                why = (
                    "the emulated robot lives behind its emulators, which keep their own state: "
                    "restart `robot-runtime body --backend emulated` to start it afresh"
                )
            else:
                why = (
                    "a real robot's pose cannot be reset from here: stand it up (or put it on "
                    "its stand) by hand, then enable"
                )
            return False, (
                f"refused: reset is for the simulated body; this body is {self.backend}: {why}"
            )
        ok, why = self.wd.reset(now, "operator reset (service)")
        if not ok:
            return False, why
        body = self.body
        # torque off and the devices closed while the world is put back; configured again
        # afterwards, so the servos' and the sensor's state is that of a fresh start
        for t_e, event, words in body.close_quietly(t):
            self.events.record(t_e, event, words, self.wd.mode)
        self.reset_plant()
        self._t0 = self.plant.time_s
        t0 = self.body_time()
        if body.estopped:
            body.clear_estop(t0)
        body.sensor.bias_force_n[:] = 0.0  # untared, as at start: the next brain tares
        body.sensor.bias_torque_nm[:] = 0.0
        self.protection.reset()
        self._protection_stop = None
        self._sensor_ok = True
        self._wrench_fresh_t = math.nan
        self._wrench_stamp = math.nan
        self._last_seq = None
        self._hanging = self.hang_until_enabled
        self.fallen = None
        try:
            body.configure(t0)
            self._readable = True
        except HalError as exc:
            self.counters.hal_errors += 1
            self._readable = False
            self.wd.fault(now, f"reset: {exc}")
            return False, f"refused: the devices did not come back up after the reset: {exc}"
        return True, (
            "the simulated robot is back in its initial standing pose (body time 0); torque "
            f"off{why}: enable to re-arm"
        )

    def _tare(self, samples: int, now: float) -> tuple[bool, str]:
        mode = self.wd.mode
        if mode in DRIVEN:
            return False, (
                f"refused: the body is {mode}, following the brain: tare needs the robot still "
                "and the bar unloaded (disable, or wait for a hold)"
            )
        if not self._sensor_ok:
            return False, "refused: the F/T sensor is faulted (enable recovers it)"
        vel = self.state.velocity_radps
        if not np.all(np.isfinite(vel)):
            return False, "refused: no joint velocity reading yet (is the servo bus up?)"
        i = int(np.argmax(np.abs(vel)))
        if abs(vel[i]) > self.still_radps:
            return False, (
                f"refused: the robot is moving: {self.description.joint_names[i]} at "
                f"{vel[i]:+.3f} rad/s (tare needs every joint under {self.still_radps:g} rad/s)"
            )
        try:
            f0, t0 = self.body.sensor.tare(samples)
        except HalError as exc:
            self.counters.hal_errors += 1
            self._sensor_ok = False
            self.wd.sensor_fault(now, f"F/T sensor tare: {exc}")
            return False, f"refused: tare failed: {exc}"
        words = (
            f"tared over {samples} samples: bias force {np.round(f0, 4).tolist()} N, "
            f"torque {np.round(t0, 5).tolist()} N·m"
        )
        self._record("tared", words)
        return True, words

    def status(self) -> dict[str, Any]:
        """The ``status`` reply: mode, lifecycle, robot, counters, the newest events."""
        body = self.body
        now = time.monotonic()
        age = self.wd.command_age_s(now)
        rtt = self._rtts.percentiles_ms()
        period = self._periods.percentiles_ms()
        c = self.counters
        return {
            "robot": self.description.name,
            "prefix": self.keys.prefix,
            "mode": self.wd.mode,
            "lifecycle": body.bus.state.value,
            "sensor_lifecycle": body.sensor.state.value,
            "sensor_ok": self._sensor_ok,
            "brain_present": self.wd.brain_present,
            "estop_reason": self.wd.estop_reason,
            "fault_reason": self.wd.fault_reason,
            "protection_stop": self._protection_stop,
            "backend": self.backend,
            "fallen": None
            if self.fallen is None
            else {"t_s": self.fallen[0], "reason": self.fallen[1]},
            "speed_scale": [float(v) for v in self.body.safety.speed_scale],
            "t": self.body_time(),
            "rate_hz": 1.0 / self.dt,
            "watchdog": {
                "cmd_timeout_ms": self.config.cmd_timeout_ms,
                "relax_after_ms": self.config.relax_after_ms,
                "relax_action": self.config.relax_action,
                "rearm_ramp_s": self.config.rearm_ramp_s,
                "stall_grace": self.config.stall_grace,
                "compliant_gain": self.config.compliant_gain,
                "torque_off_after_ms": self.config.torque_off_after_ms,
                "hold_resume": self.config.hold_resume,
            },
            "counters": {
                "cycles": c.cycles,
                "overruns": c.overruns,
                "rx_ok": c.rx_ok,
                "rx_bad": c.rx_bad,
                "rx_stale": c.rx_stale,
                "command_ignored": self.wd.ignored,
                "queue_dropped": self._commands.dropped,
                "watchdog_holds": self.wd.holds,
                "relaxes": self.wd.relaxes,
                "hold_resumes": self.wd.hold_resumes,
                "torque_off_timeouts": self.wd.torque_offs,
                "body_stalls": self.wd.stalls,
                "svc_calls": c.svc_calls,
                "svc_bad": c.svc_bad,
                "svc_refused": c.svc_refused,
                "svc_late": c.svc_late,
                "tx_errors": c.tx_errors,
                "hal_errors": c.hal_errors,
                "safety_clamped_step": body.safety.counters.clamped_step,
                "safety_clamped_limit": body.safety.counters.clamped_limit,
            },
            "last_rx_bad": self._last_rx_bad or None,
            "cmd_age_ms": age * 1e3 if math.isfinite(age) else None,
            "rtt_ms": {"p50": _none(rtt[0]), "p99": _none(rtt[1])},
            "period_ms": {"p50": _none(period[0]), "p99": _none(period[1])},
            "events": self.events.last(10),
            "event_log_error": self.events.error,
        }

    # ---------------------------------------------------------------------- publishing

    def _publish_state(self) -> None:
        st = self.state
        st.t = self.body_time()
        st.mode = self.wd.mode
        st.lifecycle = self.body.bus.state.value
        if self.plant is not None and st.truth is not None:
            tr = self._truth
            self.plant.truth(tr)
            out = st.truth
            out.push_n[:] = tr.push_n
            out.tip_x, out.tip_z = tr.tip_x, tr.tip_z
            out.cop_x, out.cop_y = tr.cop_x, tr.cop_y
            out.normal_force_n = tr.normal_force_n
            out.cop_margin_m = tr.cop_margin_m
            out.trunk_tilt_deg = tr.trunk_tilt_deg
            out.bar_internal_n = tr.bar_internal_n
            out.support = tr.support
            out.fell = tr.fell
            if tr.fell is not None and self.fallen is None:
                self.fallen = (st.t, tr.fell)
                how = (
                    "robot-runtime reset puts it back on its feet"
                    if self.reset_plant is not None
                    else "restart the body to start it afresh"
                )
                self._record("fell", f"the simulated robot has fallen: {tr.fell} ({how})")
        self._state_seq += 1
        if self._state_pub is None:
            return
        try:
            self._state_pub.put(
                msg.encode_state(st, self._state_seq, time.monotonic(), msg.STATE_WIRE_VERSION)
            )
        except Exception:
            self.counters.tx_errors += 1

    def health_values(self, now: float) -> dict[str, float]:
        """The HEALTH values (:data:`robot_runtime.transport.messages.HEALTH_FIELDS`)."""
        c = self.counters
        rtt = self._rtts.percentiles_ms()
        period = self._periods.percentiles_ms()
        self.period_stats_ms = period
        age = self.wd.command_age_s(now)
        return {
            "uptime_s": now - self._mono0,
            "cycles": float(c.cycles),
            "overruns": float(c.overruns),
            "rx_ok": float(c.rx_ok),
            "rx_bad": float(c.rx_bad),
            "rx_stale": float(c.rx_stale),
            "watchdog_holds": float(self.wd.holds),
            "relaxes": float(self.wd.relaxes),
            "rtt_p50_ms": rtt[0],
            "rtt_p99_ms": rtt[1],
            "period_p50_ms": period[0],
            "period_p99_ms": period[1],
            "cmd_age_ms": age * 1e3 if math.isfinite(age) else math.nan,
        }

    def _publish_health(self, now: float) -> None:
        self._health_seq += 1
        if self._health_pub is None:
            return
        try:
            payload = msg.encode_health(
                "body", self.wd.mode, self.health_values(now), self._health_seq, now
            )
            self._health_pub.put(payload)
        except Exception:
            self.counters.tx_errors += 1

    # ------------------------------------------------------------------------ closing

    def _shutdown(self, reason: str) -> None:
        t = self.body_time()
        body = self.body
        words = f"{reason}: torque off"
        try:
            if body.bus.state is Lifecycle.ACTIVE:
                body.disable(t, "body node stopped")
        except HalError as exc:
            words = f"{reason}: torque off failed: {exc}"
        mode = ESTOP if self.wd.mode == ESTOP else INACTIVE
        self.events.record(t, "stopped", words, mode)
        if self.link is not None and not self.link.close():
            self.events.record(t, "link_close_timeout", "zenoh did not close in time", mode)
        for t_e, event, why in body.close_quietly(t):
            self.events.record(t_e, event, why, mode)
        for close in self.on_close:
            try:
                close()
            except Exception as exc:
                self.events.record(t, "close_failed", f"{exc}", mode)
        self.stopped.set()


def _deadline_words(req: msg.Request, now: float, received_s: float) -> str:
    parts = []
    if math.isfinite(req.ttl_ms):
        parts.append(
            f"budget {req.ttl_ms:.0f} ms, received {(now - received_s) * 1e3:.0f} ms before"
        )
    if math.isfinite(req.deadline_s):
        parts.append("the caller's deadline on the body's clock")
    return "; ".join(parts)


def _none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _parse_args(name: str, text: str) -> dict[str, Any]:
    """The arguments of a service call: empty, or a JSON object with the keys it knows.

    Raises:
        ValueError: not a JSON object, an unknown key, or a value out of range.
    """
    if not text.strip():
        return {}
    try:
        args = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"arguments are not JSON: {exc}") from None
    if not isinstance(args, dict):
        raise ValueError("arguments must be a JSON object")
    allowed = {"tare": {"samples"}}.get(name, set())
    unknown = sorted(set(args) - allowed)
    if unknown:
        raise ValueError(f"unknown argument(s) {unknown} (known: {sorted(allowed) or 'none'})")
    if "samples" in args:
        s = args["samples"]
        if isinstance(s, bool) or not isinstance(s, int) or not 1 <= s <= 1000:
            raise ValueError(f"samples must be an integer 1..1000, got {s!r}")
    return args


# -------------------------------------------------------------------------- composition


@dataclass(slots=True)
class BackendParts:
    """A body backend ready for :class:`BodyNode`: the body, the plant (``None`` on
    hardware), what to close after the devices, and what puts the simulated robot back in its
    initial pose (``None``: no reset, emulated and hardware)."""

    body: Body
    plant: Plant | None
    on_close: tuple[Callable[[], None], ...] = ()
    reset: Callable[[], None] | None = None


def _operator(scenario: Scenario, params: ControllerParams) -> object:
    """The operator profile of ``scenario`` (it pushes the simulated bar); the parser lives
    with the sim backend and comes through the registry."""
    from robot_runtime.config import Table
    from robot_runtime.registry import operator_parser

    table = scenario.operator or Table({}, scenario.source, "operator")
    parse = operator_parser()
    return parse(table, seed=scenario.seed, envelope_n=params.push_envelope_n)


def build_backend(
    backend: str,
    description: RobotDescription,
    cycle_dt_s: float,
    *,
    scenario: Scenario | None = None,
    params: ControllerParams | None = None,
    hardware: HardwareConfig | None = None,
) -> BackendParts:
    """Compose a body backend by name.

    * ``sim``: simulated devices on MuJoCo (registry ``sim``), the robot placed at the
      controller's initial pose, the scenario's operator pushing the bar;
    * ``emulated``: the emulated robot (MuJoCo behind byte-exact emulators of ``hardware``)
      and the real drivers through the wires;
    * ``hardware``: the real drivers of ``hardware``; no plant.

    Raises:
        ConfigError: unknown backend, a missing scenario/params/hardware, a period that is
            not a whole number of physics steps, or the registry's errors.
    """
    from robot_runtime.registry import body_backend, body_options
    from robot_runtime.session import make_hardware_body

    if backend not in BACKENDS:
        raise ConfigError("<backend>", "", backend, f"unknown body backend; known: {BACKENDS}")
    if backend == "hardware":
        if hardware is None:
            raise ConfigError("--hardware", "", None, "the hardware backend needs --hardware")
        return BackendParts(make_hardware_body(description, hardware), None)
    if scenario is None or params is None:
        raise ConfigError("<backend>", "", backend, "needs a scenario and controller params")
    from robot_runtime.control.paper import PaperController
    from robot_runtime.control.whole_body import initial_pose
    from robot_runtime.model.sagittal import SagittalModel

    controller = PaperController(SagittalModel.from_description(description), params)
    operator = _operator(scenario, params)
    opts = body_options(backend)(physics_dt_s=scenario.physics_dt_s, seed=scenario.seed)
    try:
        if backend == "sim":
            robot = body_backend("sim")(description, controller, operator, cycle_dt_s, opts)
            return BackendParts(robot.body, robot.plant, reset=robot.reset)
        if hardware is None:
            raise ConfigError("--hardware", "", None, "the emulated backend needs --hardware")
        hip, q0 = initial_pose(description, controller)
        emu = body_backend("emulated")(description, hardware, operator, cycle_dt_s, hip, q0, opts)
    except ValueError as exc:
        raise ConfigError("--rate", "", 1.0 / cycle_dt_s, str(exc)) from None
    try:
        body = make_hardware_body(description, emu.hardware_for_drivers())
    except BaseException:
        emu.close()
        raise
    return BackendParts(body, emu.plant, (emu.close,))


def make_body_node(
    description: RobotDescription,
    backend: str,
    keys: Keys,
    settings: LinkSettings,
    cycle_dt_s: float,
    watchdog: WatchdogConfig,
    events: EventLog,
    *,
    scenario: Scenario | None = None,
    params: ControllerParams | None = None,
    hardware: HardwareConfig | None = None,
    rate_floor: float = FLOOR_FRACTION,
) -> BodyNode:
    """A :class:`BodyNode` on the backend ``backend`` (see :func:`build_backend`);
    ``rate_floor``: see :class:`robot_runtime.ratewatch.RateMonitor`."""
    parts = build_backend(
        backend, description, cycle_dt_s, scenario=scenario, params=params, hardware=hardware
    )
    try:
        return BodyNode(
            description,
            parts.body,
            parts.plant,
            keys,
            settings,
            cycle_dt_s,
            watchdog,
            events,
            on_close=parts.on_close,
            reset_plant=parts.reset,
            backend=backend,
            rate_floor=rate_floor,
        )
    except BaseException:
        parts.body.close_quietly()
        for close in parts.on_close:
            close()
        raise
