"""The body's watchdog: which mode the body is in, as a pure function of requests and time.

No clock is read here and nothing is sent: every input carries its time ``now`` (s, one
monotonic clock, the one the caller stamps command arrivals with), and the body node turns
the mode into device actions.  Modes (:data:`robot_runtime.transport.messages.MODES`)::

    inactive --enable--> rearm --ramp done--> active
        ^                 ^ |  \\                 |
        |                 | |   +--- no command for cmd_timeout, brain lost, sensor fault
        |     hold_resumed| v                    v
        +---disable---- hold --relax_after--> relaxed --torque_off_after--> inactive
    any --estop--> estop (latched) --clear_estop--> inactive
    any but estop --device fault--> fault --enable (the node recovers the devices first)--> rearm
    any but rearm/active --reset (simulated body: back on its feet)--> inactive

* Not enabled (inactive, hold, relaxed, estop, fault): commands are ignored and counted
  (but for the one that resumes a hold, below).
* ``enable`` re-arms from the measured positions: the goal sent is
  ``hold + a * (cmd - hold)`` with ``a`` rising linearly from 0 (first command after the
  enable) to 1 over ``rearm_ramp_s``; then ``active`` (event ``rearmed``).
* The safe-state ladder after a hold (times from the start of the hold)::

      0                  hold: the measured positions, full stiffness
      < relax_after_ms   a fresh command of the same brain resumes by itself (hold_resumed)
      relax_after_ms     relaxed: relax_action (default compliant: the measured pose at
                         compliant_gain of the servo stiffness); only enable resumes
      torque_off_after_ms  torque off (torque_off_timeout, mode inactive); 0 = never

  Only a hold of the command watchdog (``watchdog_hold``: the brain fell silent, its presence
  token still there) resumes by itself, and only on a command that is *fresh*: it answers a
  STATE the body published after the hold began (``answers_s`` of :meth:`Watchdog.command`,
  the echoed STATE stamp on the body's own clock) and comes before ``relax_after_ms``; the
  brain's presence token going or coming (another session: not the same brain) forfeits it,
  as does any other cause of the hold (sensor fault, protection stop, brain lost).  The
  resume re-arms through the same ramp as ``enable``, from the positions measured then
  (``hold_resumes`` counts them; ``hold_resume = False`` turns it off).
* The brain's silence is measured over time the body was running to hear it: when the
  caller reports that its own loop stalled (:meth:`Watchdog.stalled`: the host descheduled
  it longer than half ``cmd_timeout_ms``), only about one period of the gap counts, so a
  command that was queued behind the stall is not taken for a lost brain (event
  ``body_stalled``; ``stall_grace = False`` counts the whole gap).  Stalls in a row still
  add up: a brain that went silent is held after ``cmd_timeout_ms`` of listening, whatever
  the stalls; its presence token going away holds at once, stall or not.
* In ``relaxed``, ``relax_action`` says what the body does: ``compliant`` (the default:
  "stop, not limp", standing is a biped's safe state; the measured pose held at
  ``compliant_gain`` of the servos' stiffness, see the body node), ``torque_off`` (limp) or
  ``relax`` (torque on, goals following the measured positions: no stiffness at all).
* Torque goes off only by an e-stop, a disable, a latched device fault, a protection stop's
  relax, the ``torque_off`` relax action, or ``torque_off_after_ms`` in the ladder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

INACTIVE = "inactive"
ACTIVE = "active"
HOLD = "hold"
RELAXED = "relaxed"
ESTOP = "estop"
FAULT = "fault"
REARM = "rearm"

#: Modes in which the brain's commands drive the joints.
DRIVEN = (REARM, ACTIVE)
#: Modes in which the servos' torque is off.
TORQUE_OFF_MODES = (INACTIVE, ESTOP, FAULT)
RELAX_ACTIONS = ("compliant", "torque_off", "relax")
#: Every event name the watchdog emits (``started``/``stopped`` come from the node).
EVENTS = (
    "enabled",
    "rearmed",
    "watchdog_hold",
    "hold_resumed",
    "brain_lost",
    "brain_present",
    "relaxed",
    "torque_off_timeout",
    "disabled",
    "estop",
    "estop_cleared",
    "fault",
    "sensor_fault",
    "body_stalled",
    "reset",
)


@dataclass(frozen=True, slots=True)
class WatchdogConfig:
    """Watchdog settings.

    Attributes:
        cmd_timeout_ms: a driven body holds when no fresh valid command came for this long
            (ms, > 0).
        relax_after_ms: a hold becomes ``relaxed`` after this long (ms, >= 0).
        relax_action: ``"compliant"`` (default), ``"torque_off"`` or ``"relax"`` (see the
            module docstring).
        compliant_gain: the fraction of the servos' stiffness kept by the ``compliant``
            relax (0 < g <= 1): the goal is ``measured + g * (hold - measured)``.
        torque_off_after_ms: torque off this long after a hold began (ms, from the hold, so
            it comes after ``relax_after_ms``); 0: never (the relaxed state stays).
        hold_resume: a watchdog hold resumes by itself on the same brain's fresh commands
            before ``relax_after_ms``.
        rearm_ramp_s: duration of the ramp from the measured positions to the brain's goals
            after an enable (s, > 0).
        stall_grace: a stall of the body's own loop restarts the command timeout at the
            resume (see the module docstring); ``False`` counts the stall against the brain.
    """

    # over TCP's 200 ms minimum retransmission timeout: one lost segment must not hold the robot
    cmd_timeout_ms: float = 250.0
    relax_after_ms: float = 1000.0
    relax_action: str = "compliant"
    rearm_ramp_s: float = 1.0
    stall_grace: bool = True
    compliant_gain: float = 0.3
    torque_off_after_ms: float = 10000.0
    hold_resume: bool = True

    def __post_init__(self) -> None:
        _check("cmd_timeout_ms", self.cmd_timeout_ms, strict=True)
        _check("relax_after_ms", self.relax_after_ms, strict=False)
        _check("rearm_ramp_s", self.rearm_ramp_s, strict=True)
        _check("torque_off_after_ms", self.torque_off_after_ms, strict=False)
        for name in ("stall_grace", "hold_resume"):
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise ValueError(f"watchdog: {name} must be true or false, got {value!r}")
        g = self.compliant_gain
        if isinstance(g, bool) or not isinstance(g, int | float) or not 0.0 < g <= 1.0:
            raise ValueError(f"watchdog: compliant_gain must be a number in (0, 1], got {g!r}")
        if 0.0 < self.torque_off_after_ms <= self.relax_after_ms:
            raise ValueError(
                f"watchdog: torque_off_after_ms ({self.torque_off_after_ms:g}) must be longer "
                f"than relax_after_ms ({self.relax_after_ms:g}), or 0 (never)"
            )
        if self.relax_action not in RELAX_ACTIONS:
            raise ValueError(
                f"watchdog: relax_action must be one of {', '.join(RELAX_ACTIONS)}, "
                f"got {self.relax_action!r}"
            )


def _check(name: str, value: float, strict: bool) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"watchdog: {name} must be a number, got {value!r}")
    if not math.isfinite(value) or value < 0.0 or (strict and value == 0.0):
        bound = "> 0" if strict else ">= 0"
        raise ValueError(f"watchdog: {name} must be finite and {bound}, got {value!r}")


@dataclass(frozen=True, slots=True)
class Transition:
    """One thing the watchdog did: event name, reason in words, the mode after it, the mode
    before it (equal when the event changed no mode), and when (s)."""

    event: str
    reason: str
    mode: str
    previous: str
    now: float

    @property
    def changed(self) -> bool:
        """The event changed the mode."""
        return self.mode != self.previous


class Watchdog:
    """The mode state machine (see the module docstring).

    Requests (:meth:`enable`, :meth:`disable`, :meth:`estop`, :meth:`clear_estop`) return
    ``(ok, words)`` for the service's reply.  Every change is queued as a :class:`Transition`
    and handed out by the next :meth:`step`.

    Attributes:
        mode: the current mode.
        ignored: commands that arrived while not enabled (``command_ignored``).
        holds: holds entered from a driven mode (``watchdog_hold`` and ``brain_lost``).
        relaxes: holds that became ``relaxed``.
        hold_resumes: watchdog holds that resumed by themselves (``hold_resumed``).
        torque_offs: relaxed holds whose torque went off at ``torque_off_after_ms``.
        stalls: stalls of the body's own loop reported (:meth:`stalled`).
        estop_reason, fault_reason: why the e-stop or the fault was entered (``None``: not).
    """

    def __init__(self, config: WatchdogConfig) -> None:
        self.config = config
        self.mode = INACTIVE
        self.ignored = 0
        self.holds = 0
        self.relaxes = 0
        self.hold_resumes = 0
        self.torque_offs = 0
        self.stalls = 0
        self.estop_reason: str | None = None
        self.fault_reason: str | None = None
        self.brain_present = False
        self._timeout_s = config.cmd_timeout_ms * 1e-3
        self._relax_s = config.relax_after_ms * 1e-3
        self._enabled_at = -math.inf
        self._last_cmd = -math.inf
        self._forgiven_s = 0.0  # stalled time not counted since the last command or enable
        self._stalled_at = -math.inf  # when the last stall ended (the caller's resume)
        self._ramp_start = math.nan
        self._hold_since = math.nan
        self._resumable = False  # the hold in hand may resume on a fresh command
        self._pending: list[Transition] = []
        self._out: list[Transition] = []

    # ------------------------------------------------------------------------- queries

    @property
    def has_goal(self) -> bool:
        """A command arrived since the last enable (the ramp has started)."""
        return math.isfinite(self._ramp_start)

    def ramp(self, now: float) -> float:
        """The fraction ``a`` of the re-arm ramp at ``now`` (0 before the first command after
        an enable, 1 once ``active``)."""
        if self.mode == ACTIVE:
            return 1.0
        if self.mode != REARM or not self.has_goal:
            return 0.0
        return min(1.0, max(0.0, (now - self._ramp_start) / self.config.rearm_ramp_s))

    def command_age_s(self, now: float) -> float:
        """Seconds since the last command applied (inf: none)."""
        return now - self._last_cmd

    def can_enable(self) -> tuple[bool, str]:
        """Whether :meth:`enable` would be accepted, with the reason if not."""
        if self.mode == ESTOP:
            return False, (
                f"refused: the e-stop is latched ({self.estop_reason}); call clear_estop first"
            )
        return True, ""

    # ------------------------------------------------------------------------ requests

    def enable(self, now: float, reason: str = "operator enabled") -> tuple[bool, str]:
        """Re-arm from the measured positions (the caller has re-synced to them)."""
        ok, why = self.can_enable()
        if not ok:
            return ok, why
        if self.mode in DRIVEN:
            return True, f"already enabled ({self.mode})"
        self.fault_reason = None
        self._rearm(
            now,
            "enabled",
            f"{reason} (from {self.mode}): ramping from the measured positions to the brain's "
            f"goals over {self.config.rearm_ramp_s:g} s",
        )
        return True, (
            f"enabled: re-arming from the measured positions over {self.config.rearm_ramp_s:g} s"
        )

    def disable(self, now: float, reason: str = "operator disabled") -> tuple[bool, str]:
        """Torque off; commands ignored until the next enable.  The e-stop stays latched."""
        if self.mode == ESTOP:
            return True, "torque is off; the e-stop stays latched (clear_estop to unlatch)"
        if self.mode == INACTIVE:
            return True, "already disabled"
        self._to(INACTIVE, "disabled", f"{reason} (from {self.mode}): torque off", now)
        return True, "disabled: torque off"

    def estop(self, now: float, reason: str = "operator e-stop") -> tuple[bool, str]:
        """Torque off at once, latched until :meth:`clear_estop`."""
        if self.mode == ESTOP:
            return True, f"the e-stop was already latched ({self.estop_reason})"
        self.estop_reason = reason
        self._to(ESTOP, "estop", f"{reason} (from {self.mode}): torque off, latched", now)
        return True, "e-stop latched: torque off"

    def clear_estop(self, now: float) -> tuple[bool, str]:
        """Unlatch the e-stop: ``inactive`` (torque stays off until an enable)."""
        if self.mode != ESTOP:
            return True, f"no e-stop latched (mode {self.mode})"
        was = self.estop_reason
        self.estop_reason = None
        self._to(INACTIVE, "estop_cleared", f"e-stop cleared (was: {was}); torque stays off", now)
        return True, "e-stop cleared: inactive, enable to re-arm"

    def reset(self, now: float, reason: str) -> tuple[bool, str]:
        """Back to the state after start (``inactive``, torque off, no e-stop or fault
        latched): the simulated robot was put back in its initial pose.  Refused while a
        brain drives the body (rearm, active): disable first."""
        if self.mode in DRIVEN:
            return False, (
                f"refused: the body is {self.mode}, following a brain: disable it (or stop the "
                "brain) before a reset"
            )
        was = self.mode
        cleared = f"; e-stop unlatched (was: {self.estop_reason})" if was == ESTOP else ""
        self.estop_reason = None
        self.fault_reason = None
        self._ramp_start = math.nan
        self._hold_since = math.nan
        self._to(INACTIVE, "reset", f"{reason} (from {was}){cleared}; torque off", now)
        return True, cleared

    # -------------------------------------------------------------------------- inputs

    def command(self, now: float, answers_s: float = math.nan) -> bool:
        """A fresh valid command arrived at ``now``; ``True`` if it is to be applied (rearm,
        active, or the command that resumes a hold), else it is counted as ignored.

        ``answers_s`` is the stamp of the STATE the command answers, on the caller's clock
        (s; NaN: unknown): in a resumable hold, a command answering a STATE sent after the
        hold began, before ``relax_after_ms``, resumes it (see the module docstring)."""
        if self.mode == HOLD and self._may_resume(now, answers_s):
            self._resume(now)
        if self.mode not in DRIVEN:
            self.ignored += 1
            return False
        if now >= self._last_cmd:
            self._last_cmd = now
            if now >= self._stalled_at:
                # a command that came after the stall: nothing since it was a stall; one
                # that came before it (taken only now) leaves the stall forgiven
                self._forgiven_s = 0.0
        if not self.has_goal:
            self._ramp_start = max(now, self._enabled_at)
        return True

    def _may_resume(self, now: float, answers_s: float) -> bool:
        return (
            self._resumable
            and self.config.hold_resume
            and self.brain_present
            and answers_s >= self._hold_since  # NaN: False
            and now - self._hold_since < self._relax_s
        )

    def _resume(self, now: float) -> None:
        held = (now - self._hold_since) * 1e3
        self.hold_resumes += 1
        self._rearm(
            now,
            "hold_resumed",
            f"the brain's fresh commands came back after a {held:.0f} ms hold (before "
            f"relax_after {self.config.relax_after_ms:g} ms): ramping from the measured "
            f"positions to its goals over {self.config.rearm_ramp_s:g} s",
        )

    def _rearm(self, now: float, event: str, reason: str) -> None:
        """Into ``rearm`` at ``now``: the ramp starts at the next command, the command
        timeout counts from here."""
        self._enabled_at = now
        self._forgiven_s = 0.0
        self._ramp_start = math.nan
        self._to(REARM, event, reason, now)

    def brain(self, alive: bool, now: float) -> None:
        """The brain's presence token appeared (``alive``) or went away."""
        if alive == self.brain_present:
            return
        self.brain_present = alive
        self._resumable = False  # another session: not the brain whose silence held it
        if alive:
            self._event("brain_present", "the brain's presence token appeared", now)
        elif self.mode in DRIVEN:
            self._hold(now, "brain_lost", "the brain's presence token went away")
        else:
            self._event("brain_lost", f"the brain's presence token went away ({self.mode})", now)

    def stalled(self, now: float, gap_s: float, counted_s: float) -> None:
        """The caller's own loop did not run for ``gap_s`` (s) before ``now``: with
        ``stall_grace``, a driven body counts only ``counted_s`` of it (about one period: the
        time it was listening) towards the brain's silence."""
        self.stalls += 1
        if self.mode not in DRIVEN:
            return
        if self.config.stall_grace:
            self._forgiven_s += max(0.0, gap_s - counted_s)
            self._stalled_at = now
            words = f"{counted_s * 1e3:.0f} ms of it count towards the command timeout"
        else:
            words = "counted against the brain (stall_grace off)"
        self._event(
            "body_stalled",
            f"the body's loop did not run for {gap_s * 1e3:.0f} ms (host stall): {words}",
            now,
        )

    def fault(self, now: float, reason: str) -> None:
        """A servo-bus fault: torque off, ``fault`` until an enable recovers the devices."""
        if self.mode == FAULT:
            return
        self.fault_reason = reason
        if self.mode == ESTOP:
            self._event("fault", f"{reason} (while e-stopped)", now)
            return
        self._to(FAULT, "fault", f"{reason} (from {self.mode}): torque off", now)

    def sensor_fault(self, now: float, reason: str) -> None:
        """An F/T sensor fault: a driven body holds (the servos are fine)."""
        self.device_hold(now, "sensor_fault", reason)

    def device_hold(self, now: float, event: str, reason: str) -> None:
        """A stop the body decides itself (an F/T fault, a protection stop): a driven body
        holds, and relaxes after ``relax_after_ms`` as after a lost brain; otherwise only
        the event is logged (and a hold in hand no longer resumes by itself)."""
        if self.mode in DRIVEN:
            self._hold(now, event, reason)
        else:
            self._resumable = False
            self._event(event, f"{reason} ({self.mode})", now)

    # ---------------------------------------------------------------------------- time

    def step(self, now: float) -> list[Transition]:
        """Apply the timeouts at ``now``; returns the transitions since the last step (the
        list is reused by the next call: read it before)."""
        mode = self.mode
        if mode in DRIVEN:
            ref = max(self._last_cmd, self._enabled_at)
            silent = now - ref - self._forgiven_s  # the time the body listened in vain
            if silent > self._timeout_s:
                what = "since the enable" if self._last_cmd < self._enabled_at else ""
                stalls = (
                    f", {self._forgiven_s * 1e3:.0f} ms of host stalls not counted"
                    if self._forgiven_s
                    else ""
                )
                self._hold(
                    now,
                    "watchdog_hold",
                    f"no valid command for {silent * 1e3:.0f} ms {what}".rstrip()
                    + f" (timeout {self.config.cmd_timeout_ms:g} ms{stalls}): holding the "
                    "measured positions",
                )
            elif (
                mode == REARM
                and self.has_goal
                and now - self._ramp_start >= self.config.rearm_ramp_s
            ):
                self._to(ACTIVE, "rearmed", "ramp done: following the brain's goals", now)
        elif mode == HOLD and now - self._hold_since >= self._relax_s:
            self.relaxes += 1
            action = {
                "compliant": "torque on, the measured pose held at "
                f"{self.config.compliant_gain:g} of the servos' stiffness (relax_action "
                "compliant)",
                "torque_off": "torque off (relax_action torque_off)",
                "relax": "torque on, goals follow the measured positions: no stiffness "
                "(relax_action relax)",
            }[self.config.relax_action]
            self._to(
                RELAXED,
                "relaxed",
                f"held {(now - self._hold_since) * 1e3:.0f} ms "
                f"(relax_after {self.config.relax_after_ms:g} ms): {action}; enable resumes",
                now,
            )
        elif (
            mode == RELAXED
            and self.config.torque_off_after_ms > 0.0
            and self.config.relax_action != "torque_off"
            and (now - self._hold_since) * 1e3 >= self.config.torque_off_after_ms
        ):
            self.torque_offs += 1
            self._to(
                INACTIVE,
                "torque_off_timeout",
                f"no enable {(now - self._hold_since) * 1e3:.0f} ms after the hold "
                f"(torque_off_after {self.config.torque_off_after_ms:g} ms): torque off",
                now,
            )
        out = self._out
        out.clear()
        if self._pending:
            out.extend(self._pending)
            self._pending.clear()
        return out

    # ------------------------------------------------------------------------ internal

    def _hold(self, now: float, event: str, reason: str) -> None:
        self.holds += 1
        self._hold_since = now
        self._to(HOLD, event, reason, now)
        self._resumable = event == "watchdog_hold"

    def _to(self, mode: str, event: str, reason: str, now: float) -> None:
        previous, self.mode = self.mode, mode
        self._resumable = False
        self._pending.append(Transition(event, reason, mode, previous, now))

    def _event(self, event: str, reason: str, now: float) -> None:
        self._pending.append(Transition(event, reason, self.mode, self.mode, now))
