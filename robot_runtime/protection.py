"""Thermal and overload protection: servo temperatures, loads and error flags to a decision.

Pure (no clock, no I/O): :meth:`Protection.update` takes the time as an argument and the joint
states of one bus read, and returns a :class:`ProtectionState`: per joint a :class:`Level`
(``ok`` / ``warn`` / ``derate`` / ``stop``), a speed factor in [0, 1] for the safety stage's
speed limit, and the events of this update in plain words.  Thresholds and their sources are
in ``docs/protection.md``.

* Temperature (°C) is used as read; the load ratio (effort / rated stall torque) is low-pass
  filtered over ``load_filter_s``, from zero at the first read (a step's peak is not an
  overload; the servo's own overload shutdown also needs the load to persist).
* The speed factor is 1 below the derate threshold and falls linearly to 0 at the stop
  threshold; it recovers only once the value is ``hysteresis`` below what set it, and a level
  drops only ``hysteresis`` below its threshold, so a value hovering at a threshold does not
  chatter.
* ``stop`` latches (until :meth:`Protection.reset`): the caller holds the robot, then turns
  torque off.  A non-zero hardware error flag is a ``stop`` too: the servo has already latched
  its own shutdown (its torque is off) and only a reboot clears it.
* A NaN reading (a backend that cannot read the value) gives no information: it changes
  nothing.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.config import Table
from robot_runtime.hal import JointStates

if TYPE_CHECKING:
    from robot_runtime.description import RobotDescription

FloatArray = NDArray[np.float64]


class Level(enum.IntEnum):
    """Protection level of a joint, in increasing severity."""

    OK = 0
    WARN = 1
    DERATE = 2
    STOP = 3

    @property
    def word(self) -> str:
        """Lower-case name (``"derate"``), as in events."""
        return self.name.lower()


#: The servo's own over-temperature shutdown (°C), by model family: the default of the
#: "Temperature Limit" control-table item (address 31) in the ROBOTIS e-Manual of each model.
SHUTDOWN_C_BY_FAMILY: dict[str, float] = {"XL330": 70.0, "XL430": 72.0}
#: For a model not in the table (or no servo model at all): the lower of the known limits.
GENERIC_SHUTDOWN_C = 70.0
#: Margins below the servo's shutdown temperature (°C) of the default thresholds.
WARN_MARGIN_C = 15.0
DERATE_MARGIN_C = 8.0
STOP_MARGIN_C = 3.0

#: Dynamixel "Hardware Error Status" bits (address 70) and their words.
ERROR_BITS: tuple[tuple[int, str], ...] = (
    (0x01, "input voltage error"),
    (0x04, "overheating"),
    (0x08, "motor encoder error"),
    (0x10, "electrical shock"),
    (0x20, "overload"),
)


def family_of(model: str) -> str | None:
    """The model family (``"XL430"`` of ``"XL430-W250-T"``) if its limits are tabulated."""
    up = model.upper()
    for family in SHUTDOWN_C_BY_FAMILY:
        if up.startswith(family):
            return family
    return None


@dataclass(frozen=True, slots=True)
class ProtectionLimits:
    """Thresholds of one servo model.

    Attributes:
        model: the servo model they are for (``"generic"`` if unknown).
        shutdown_c: temperature at which the servo shuts itself down (°C; for messages and as
            the upper bound of ``temp_stop_c``).
        temp_warn_c, temp_derate_c, temp_stop_c: temperature thresholds (°C), increasing.
        temp_hysteresis_c: how far below a threshold the temperature must fall to leave it.
        load_warn, load_derate, load_stop: thresholds of the filtered load ratio, increasing.
        load_hysteresis: the same for the load ratio.
        load_filter_s: time constant of the load ratio's low-pass filter (s; 0: unfiltered).
    """

    model: str = "generic"
    shutdown_c: float = GENERIC_SHUTDOWN_C
    temp_warn_c: float = GENERIC_SHUTDOWN_C - WARN_MARGIN_C
    temp_derate_c: float = GENERIC_SHUTDOWN_C - DERATE_MARGIN_C
    temp_stop_c: float = GENERIC_SHUTDOWN_C - STOP_MARGIN_C
    temp_hysteresis_c: float = 2.0
    load_warn: float = 0.6
    load_derate: float = 0.75
    load_stop: float = 0.95
    load_hysteresis: float = 0.05
    load_filter_s: float = 1.0

    def __post_init__(self) -> None:
        problem = self.problem()
        if problem is not None:
            raise ValueError(f"protection limits of {self.model}: {problem}")

    def problem(self) -> str | None:
        """Why these limits are inconsistent, or ``None``."""
        values = (
            self.shutdown_c, self.temp_warn_c, self.temp_derate_c, self.temp_stop_c,
            self.temp_hysteresis_c, self.load_warn, self.load_derate, self.load_stop,
            self.load_hysteresis, self.load_filter_s,
        )  # fmt: skip
        if not all(math.isfinite(v) for v in values):
            return "every threshold must be finite"
        if not self.temp_warn_c < self.temp_derate_c < self.temp_stop_c <= self.shutdown_c:
            return (
                f"need temp_warn_c ({self.temp_warn_c}) < temp_derate_c ({self.temp_derate_c})"
                f" < temp_stop_c ({self.temp_stop_c}) <= shutdown_c ({self.shutdown_c})"
            )
        if not 0.0 < self.load_warn < self.load_derate < self.load_stop:
            return (
                f"need 0 < load_warn ({self.load_warn}) < load_derate ({self.load_derate})"
                f" < load_stop ({self.load_stop})"
            )
        if self.temp_hysteresis_c < 0.0 or self.load_hysteresis < 0.0 or self.load_filter_s < 0:
            return "hysteresis and load_filter_s must be >= 0"
        return None

    @classmethod
    def for_model(cls, model: str | None) -> ProtectionLimits:
        """Defaults for a servo model: warn, derate and stop 15, 8 and 3 °C below its own
        shutdown temperature (:data:`SHUTDOWN_C_BY_FAMILY`, else :data:`GENERIC_SHUTDOWN_C`)."""
        family = family_of(model) if model else None
        limit = SHUTDOWN_C_BY_FAMILY[family] if family else GENERIC_SHUTDOWN_C
        return cls(
            model=model or "generic",
            shutdown_c=limit,
            temp_warn_c=limit - WARN_MARGIN_C,
            temp_derate_c=limit - DERATE_MARGIN_C,
            temp_stop_c=limit - STOP_MARGIN_C,
        )


_NUMBER_KEYS = (
    "shutdown_c", "temp_warn_c", "temp_derate_c", "temp_stop_c", "temp_hysteresis_c",
    "load_warn", "load_derate", "load_stop", "load_hysteresis", "load_filter_s",
)  # fmt: skip


def parse_protection(t: Table, servo_model: str | None) -> ProtectionLimits:
    """Limits from a ``[protection]`` table: every key optional, on top of the defaults of
    ``model`` (default: the description's servo model).  The caller's ``finish()`` refuses
    unknown keys.

    Raises:
        ConfigError: a value is not a finite number, negative, or the thresholds are not in
            order; the message names the file, the key and the value.
    """
    model = t.text("model", servo_model or "generic")
    base = ProtectionLimits.for_model(model)
    values: dict[str, Any] = {}  # float, for dataclasses.replace
    for key in _NUMBER_KEYS:
        if t.has(key):
            values[key] = t.number(key, nonnegative=True)
    try:
        limits = replace(base, **values)
    except ValueError as exc:
        # name the first key the file gave that the complaint is about
        key = next((k for k in values if k in str(exc)), next(iter(values), "model"))
        raise t.error(key, values.get(key, model), str(exc)) from None
    return limits


@dataclass(slots=True)
class ProtectionEvent:
    """A change of one joint's protection: time (s), joint, new level, what triggered it
    (``"temperature"``, ``"load"`` or ``"error"``), its value (°C, ratio or the flags), and
    the message in words."""

    t: float
    joint: str
    level: Level
    quantity: str
    value: float
    message: str

    @property
    def event(self) -> str:
        """Event name for the loop's event list: ``protection_<level>``, or ``servo_error``."""
        return "servo_error" if self.quantity == "error" else f"protection_{self.level.word}"


@dataclass(slots=True)
class ProtectionState:
    """Result of one :meth:`Protection.update` (arrays reused by the next update).

    Attributes:
        levels: per joint, the worst of its temperature, load and error levels (``Level``).
        speed_scale: per joint factor in [0, 1] on the safety stage's speed limit.
        events: the changes of this update.
        stop: some joint is at ``stop`` (latched): hold the robot, then torque off.
        stop_reason: the message of the first stop, naming the joint.
    """

    levels: NDArray[np.int8]
    speed_scale: FloatArray
    events: list[ProtectionEvent] = field(default_factory=list)
    stop: bool = False
    stop_reason: str | None = None


def _ramp(value: float, lo: float, hi: float) -> float:
    """1 at or below ``lo``, 0 at or above ``hi``, linear in between."""
    if value <= lo:
        return 1.0
    if value >= hi:
        return 0.0
    return (hi - value) / (hi - lo)


def _level(value: float, warn: float, derate: float, stop: float) -> Level:
    if value >= stop:
        return Level.STOP
    if value >= derate:
        return Level.DERATE
    if value >= warn:
        return Level.WARN
    return Level.OK


def describe_flags(flags: int) -> str:
    """The hardware-error bits in words (``"overheating, overload"``)."""
    words = [w for bit, w in ERROR_BITS if flags & bit]
    return ", ".join(words) or "hardware error"


class Protection:
    """Evaluates each read of a bus against per-joint :class:`ProtectionLimits`.

    Args:
        joint_names: the bus's joints, in the order of its arrays.
        limits: one set for every joint, or one per joint.
        labels: a plain name per joint for messages (``"left knee"``); default none.
    """

    def __init__(
        self,
        joint_names: Sequence[str],
        limits: ProtectionLimits | Sequence[ProtectionLimits],
        labels: Sequence[str] | None = None,
    ) -> None:
        n = len(joint_names)
        self.joint_names = tuple(joint_names)
        if isinstance(limits, ProtectionLimits):
            self.limits: tuple[ProtectionLimits, ...] = (limits,) * n
        else:
            self.limits = tuple(limits)
        if len(self.limits) != n:
            raise ValueError(f"protection: {len(self.limits)} limits for {n} joints")
        if labels is not None and len(labels) != n:
            raise ValueError(f"protection: {len(labels)} labels for {n} joints")
        self.labels = tuple(labels) if labels is not None else ("",) * n
        self._temp_scale = np.ones(n)
        self._load_scale = np.ones(n)
        self._temp_level = [Level.OK] * n
        self._load_level = [Level.OK] * n
        self._error_level = [Level.OK] * n
        self._load = np.full(n, math.nan)
        self._t_last = math.nan
        self.state = ProtectionState(np.zeros(n, dtype=np.int8), np.ones(n))

    @classmethod
    def from_description(cls, d: RobotDescription) -> Protection:
        """Every joint of a robot, with its ``[protection]`` limits if it has them, else the
        defaults of its servo model; joints are labelled by side and role."""
        limits = d.protection
        if limits is None:
            limits = ProtectionLimits.for_model(d.servo.model if d.servo else None)
        labels = [f"{j.side} {j.role.replace('_', ' ')}" for j in d.joints]
        return cls(d.joint_names, limits, labels)

    def reset(self) -> None:
        """Forget everything (after the cause is cleared and the servos rebooted)."""
        self._temp_scale[:] = 1.0
        self._load_scale[:] = 1.0
        n = len(self.joint_names)
        self._temp_level = [Level.OK] * n
        self._load_level = [Level.OK] * n
        self._error_level = [Level.OK] * n
        self._load[:] = math.nan
        self._t_last = math.nan
        s = self.state
        s.levels[:] = 0
        s.speed_scale[:] = 1.0
        s.events.clear()
        s.stop = False
        s.stop_reason = None

    def name(self, i: int) -> str:
        """``"J3 (left knee)"``, or the bare joint name without a label."""
        label = self.labels[i]
        return f"{self.joint_names[i]} ({label})" if label else self.joint_names[i]

    def update(self, t: float, joints: JointStates) -> ProtectionState:
        """Evaluate one read taken at time ``t`` (s); returns the state (reused buffers).

        Raises:
            ValueError: ``joints`` is not one entry per joint.
        """
        n = len(self.joint_names)
        if joints.temperature_c.shape != (n,):
            raise ValueError(
                f"protection: readings of {joints.temperature_c.shape} joints, not ({n},)"
            )
        dt = t - self._t_last if math.isfinite(self._t_last) else math.nan
        self._t_last = t
        s = self.state
        s.events.clear()
        for i in range(n):
            lim = self.limits[i]
            self._update_error(t, i, int(joints.error_flags[i]), lim)
            temp = float(joints.temperature_c[i])
            if math.isfinite(temp):
                self._update_temp(t, i, temp, lim)
            load = float(joints.load_ratio[i])
            if math.isfinite(load):
                self._update_load(t, i, load, dt, lim)
            level = max(self._temp_level[i], self._load_level[i], self._error_level[i])
            s.levels[i] = level
            s.speed_scale[i] = min(self._temp_scale[i], self._load_scale[i])
            if level is Level.STOP:
                s.speed_scale[i] = 0.0
        for ev in s.events:
            if ev.level is Level.STOP and not s.stop:
                s.stop = True
                s.stop_reason = ev.message
        return s

    def _emit(self, t: float, i: int, level: Level, quantity: str, value: float, msg: str) -> None:
        self.state.events.append(
            ProtectionEvent(t, self.joint_names[i], level, quantity, value, msg)
        )

    def _update_error(self, t: float, i: int, flags: int, lim: ProtectionLimits) -> None:
        if flags == 0 or self._error_level[i] is Level.STOP:
            return
        self._error_level[i] = Level.STOP
        self._emit(
            t,
            i,
            Level.STOP,
            "error",
            float(flags),
            f"{self.name(i)} reports a hardware error ({describe_flags(flags)}, "
            f"0x{flags:02x}): the servo latched its shutdown and its torque is off; reboot "
            "the servo (power-cycle, or the Dynamixel Reboot instruction) once the cause is "
            "cleared",
        )

    def _update_temp(self, t: float, i: int, temp: float, lim: ProtectionLimits) -> None:
        h = lim.temp_hysteresis_c
        old = self._temp_level[i]
        new = (
            old
            if old is Level.STOP
            else self._next_level(old, temp, h, lim.temp_warn_c, lim.temp_derate_c, lim.temp_stop_c)
        )
        self._temp_scale[i] = _banded(
            self._temp_scale[i], temp, h, lim.temp_derate_c, lim.temp_stop_c
        )
        self._temp_level[i] = new
        if new == old:
            return
        where = f"{self.name(i)} at {temp:.1f} °C"
        shut = f"the servo shuts itself down at {lim.shutdown_c:.0f} °C"
        if new is Level.STOP:
            msg = (
                f"{where}, at or above the stop threshold {lim.temp_stop_c:.1f} °C: holding, "
                f"then torque off ({shut}); let it cool before enabling again"
            )
        elif new is Level.DERATE:
            msg = f"{where}: derating to {self._temp_scale[i] * 100:.0f} % speed; {shut}"
        elif new is Level.WARN:
            msg = f"{where}: warm (warning from {lim.temp_warn_c:.1f} °C); {shut}"
        else:
            msg = f"{where}: back to normal"
        self._emit(t, i, new, "temperature", temp, msg)

    def _update_load(self, t: float, i: int, load: float, dt: float, lim: ProtectionLimits) -> None:
        prev = float(self._load[i])
        if lim.load_filter_s == 0.0:
            filtered = load
        elif math.isnan(prev) or not dt > 0.0:
            # the filter starts from no load at the first read (one spike is no overload)
            filtered = 0.0 if math.isnan(prev) else prev
        else:
            filtered = prev + -math.expm1(-dt / lim.load_filter_s) * (load - prev)
        self._load[i] = filtered
        h = lim.load_hysteresis
        old = self._load_level[i]
        new = (
            old
            if old is Level.STOP
            else self._next_level(old, filtered, h, lim.load_warn, lim.load_derate, lim.load_stop)
        )
        self._load_scale[i] = _banded(
            self._load_scale[i], filtered, h, lim.load_derate, lim.load_stop
        )
        self._load_level[i] = new
        if new == old:
            return
        where = (
            f"{self.name(i)} at {filtered * 100:.0f} % of its stall torque "
            f"(mean over {lim.load_filter_s:g} s)"
        )
        if new is Level.STOP:
            msg = (
                f"{where}, at or above the stop threshold {lim.load_stop * 100:.0f} %: holding, "
                "then torque off (a sustained overload makes the servo shut itself down)"
            )
        elif new is Level.DERATE:
            msg = f"{where}: derating to {self._load_scale[i] * 100:.0f} % speed"
        elif new is Level.WARN:
            msg = f"{where}: heavily loaded (warning from {lim.load_warn * 100:.0f} %)"
        else:
            msg = f"{where}: back to normal"
        self._emit(t, i, new, "load", filtered, msg)

    @staticmethod
    def _next_level(
        old: Level, value: float, h: float, warn: float, derate: float, stop: float
    ) -> Level:
        """Up at once when a threshold is reached, down only ``h`` below it."""
        up = _level(value, warn, derate, stop)
        down = _level(value + h, warn, derate, stop)
        return max(up, min(old, down))


def _banded(scale: float, value: float, h: float, lo: float, hi: float) -> float:
    """The speed factor with hysteresis: it falls at once with the value, and rises only to the
    factor of a value ``h`` higher than the present one."""
    return min(max(scale, _ramp(value + h, lo, hi)), _ramp(value, lo, hi))
