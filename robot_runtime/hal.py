"""Hardware abstraction layer: the contract between the loop and any body.

Sensors and actuators are different types: a :class:`ServoBus` reads joint states and writes
goal positions; a :class:`ForceTorqueSensor` only reads (it has no write path).  Values are SI
at this boundary (rad, rad/s, N·m, °C, V, N, s); a value never read is NaN, never zero.

Lifecycle of every device (:class:`Lifecycle`)::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
         ^                           ^  <--deactivate()--     |
         +------- close() ----------+                         |
    any state --(a fault)--> FAULT --recover()--> INACTIVE   -+

``INACTIVE``: communication up, states readable, commands refused.  ``ACTIVE``: commands
honoured (servo torque on).  Public methods do the shared work (state checks, NaN handling,
copying) and call one private hook that a backend overrides (``_configure``, ``_read``...).
Every error a device raises is a :class:`~robot_runtime.errors.HalError`.
"""

from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from robot_runtime.errors import DeviceFaultError, HalError, LifecycleError

FloatArray = NDArray[np.float64]


class Lifecycle(enum.Enum):
    """Lifecycle state of a device (see the module docstring)."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"


def _nan(n: int) -> FloatArray:
    return np.full(n, math.nan)


@dataclass(slots=True)
class JointStates:
    """Joint-space readings of a servo bus, one entry per joint in the bus's joint order.

    Attributes:
        position_rad, velocity_radps, effort_nm: joint position, velocity, effort (torque).
        temperature_c, voltage_v: servo temperature and input voltage.
        load_ratio: effort as a fraction of the servo's rated stall torque (dimensionless).
        error_flags: hardware-error bits as the servo reports them (0: none); see the backend.
        stamp_s: time of the read (s), on the clock the loop uses.
    """

    position_rad: FloatArray
    velocity_radps: FloatArray
    effort_nm: FloatArray
    temperature_c: FloatArray
    voltage_v: FloatArray
    load_ratio: FloatArray
    error_flags: NDArray[np.uint32]
    stamp_s: float = math.nan

    @classmethod
    def empty(cls, n: int) -> JointStates:
        """All-NaN readings for ``n`` joints (never read)."""
        return cls(
            _nan(n), _nan(n), _nan(n), _nan(n), _nan(n), _nan(n), np.zeros(n, dtype=np.uint32)
        )

    def copy_from(self, other: JointStates) -> None:
        """Overwrite these readings with ``other``'s (no allocation)."""
        self.position_rad[:] = other.position_rad
        self.velocity_radps[:] = other.velocity_radps
        self.effort_nm[:] = other.effort_nm
        self.temperature_c[:] = other.temperature_c
        self.voltage_v[:] = other.voltage_v
        self.load_ratio[:] = other.load_ratio
        self.error_flags[:] = other.error_flags
        self.stamp_s = other.stamp_s


@dataclass(slots=True)
class Wrench:
    """A force/torque reading in the sensor (bar) frame.

    Attributes:
        force_n: (Fx, Fy, Fz) in N.
        torque_nm: (Tx, Ty, Tz) in N·m.
        stamp_s: time of the sample (s); NaN if never read.
    """

    force_n: FloatArray = field(default_factory=lambda: _nan(3))
    torque_nm: FloatArray = field(default_factory=lambda: _nan(3))
    stamp_s: float = math.nan


class _Device(ABC):
    """Lifecycle bookkeeping shared by every device."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._state = Lifecycle.UNCONFIGURED
        self.fault_reason: str | None = None
        #: The joint of the last device fault that named one (a latched servo), kept after
        #: close so the operator can be told which servo to reboot; cleared by recover.
        self.fault_joint: str | None = None

    @property
    def state(self) -> Lifecycle:
        """Current lifecycle state."""
        return self._state

    def _require(self, *allowed: Lifecycle, action: str) -> None:
        if self._state not in allowed:
            raise LifecycleError(self.name, f"cannot {action} while {self._state.value}")

    def _fail(self, exc: HalError) -> HalError:
        """Enter FAULT keeping the reason; returns the exception for ``raise``."""
        self._state = Lifecycle.FAULT
        self.fault_reason = str(exc)
        if isinstance(exc, DeviceFaultError) and exc.joint is not None:
            self.fault_joint = exc.joint
        return exc

    def configure(self) -> None:
        """Bring communication up: UNCONFIGURED -> INACTIVE.

        Raises:
            HalError: the device cannot be reached or is not the expected one.
        """
        self._require(Lifecycle.UNCONFIGURED, action="configure")
        try:
            self._configure()
        except HalError as exc:
            raise self._fail(exc) from exc
        self._state = Lifecycle.INACTIVE

    def recover(self) -> None:
        """Leave FAULT after the cause is cleared: FAULT -> INACTIVE (re-arming is explicit)."""
        self._require(Lifecycle.FAULT, action="recover")
        self._recover()
        self.fault_reason = None
        self.fault_joint = None
        self._state = Lifecycle.INACTIVE

    def close(self) -> None:
        """Release the device from any state: -> UNCONFIGURED.  Idempotent."""
        if self._state is Lifecycle.UNCONFIGURED:
            return
        try:
            self._close()
        finally:
            self._state = Lifecycle.UNCONFIGURED

    @abstractmethod
    def _configure(self) -> None: ...

    def _recover(self) -> None:
        """Backend hook of :meth:`recover` (default: nothing to do)."""
        return None

    def _close(self) -> None:
        """Backend hook of :meth:`close` (default: nothing to do)."""
        return None


class ServoBus(_Device):
    """A chain of position-controlled servos, addressed by joint name.

    Args:
        name: device name for messages (e.g. ``"dynamixel /dev/ttyUSB0"``).
        joint_names: the joints on this bus, in the order of every array it takes and returns.
    """

    def __init__(self, name: str, joint_names: tuple[str, ...]) -> None:
        super().__init__(name)
        self.joint_names = joint_names
        self._states = JointStates.empty(len(joint_names))
        self._sent = _nan(len(joint_names))

    def activate(self) -> None:
        """Torque on: INACTIVE -> ACTIVE.  The servos hold their present position."""
        self._require(Lifecycle.INACTIVE, action="activate")
        try:
            self._activate()
        except HalError as exc:
            raise self._fail(exc) from exc
        self._state = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        """Torque off: ACTIVE -> INACTIVE.  Also allowed in FAULT (torque off stays off)."""
        self._require(Lifecycle.ACTIVE, Lifecycle.INACTIVE, Lifecycle.FAULT, action="deactivate")
        was_fault = self._state is Lifecycle.FAULT
        try:
            self._deactivate()
        except HalError as exc:
            raise self._fail(exc) from exc
        if not was_fault:
            self._state = Lifecycle.INACTIVE

    def read(self) -> JointStates:
        """Read every joint (INACTIVE or ACTIVE).  Returns a buffer the bus overwrites on the
        next read: copy what you keep.  Fields the backend cannot read stay NaN.

        Raises:
            LifecycleError: not configured, or in FAULT.
            HalError: the read failed (the bus goes to FAULT).
        """
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE, action="read")
        try:
            self._read(self._states)
        except HalError as exc:
            raise self._fail(exc) from exc
        return self._states

    def write(self, goal_rad: FloatArray) -> FloatArray:
        """Send goal positions (rad), one per joint; returns what was actually sent.

        Raises:
            LifecycleError: the bus is not ACTIVE.
            ValueError: wrong length or a non-finite goal (nothing is sent).
            HalError: the write failed (the bus goes to FAULT).
        """
        self._require(Lifecycle.ACTIVE, action="write")
        goal = np.asarray(goal_rad, dtype=float)
        if goal.shape != self._sent.shape:
            raise ValueError(
                f"{self.name}: {goal.shape[0] if goal.ndim else 0} goals for "
                f"{self._sent.shape[0]} joints"
            )
        if not np.all(np.isfinite(goal)):
            bad = [self.joint_names[i] for i in np.flatnonzero(~np.isfinite(goal))]
            raise ValueError(f"{self.name}: non-finite goal for {', '.join(bad)}")
        try:
            sent = self._write(goal)
        except HalError as exc:
            raise self._fail(exc) from exc
        self._sent[:] = sent
        return self._sent

    @abstractmethod
    def _activate(self) -> None: ...

    @abstractmethod
    def _deactivate(self) -> None: ...

    @abstractmethod
    def _read(self, out: JointStates) -> None:
        """Fill ``out`` with fresh readings (leave unreadable fields NaN)."""

    @abstractmethod
    def _write(self, goal_rad: FloatArray) -> FloatArray:
        """Send finite goals; return what was sent (after any device-side quantisation)."""


class ForceTorqueSensor(_Device):
    """A six-axis force/torque sensor.  No write path; :meth:`tare` sets the bias.

    :meth:`read` returns the tared wrench (raw minus bias) in the sensor frame;
    :meth:`read_raw` the untared one.
    """

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self._raw = Wrench()
        self._tared = Wrench()
        self.bias_force_n = np.zeros(3)
        self.bias_torque_nm = np.zeros(3)

    def _sample(self) -> Wrench:
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE, action="read")
        try:
            self._read(self._raw)
        except HalError as exc:
            raise self._fail(exc) from exc
        return self._raw

    def read_raw(self) -> Wrench:
        """The latest untared wrench (N, N·m) in the sensor frame."""
        return self._sample()

    def read(self) -> Wrench:
        """The latest tared wrench (N, N·m) in the sensor frame: raw minus the bias."""
        return self.read_pair()[0]

    def read_pair(self) -> tuple[Wrench, Wrench]:
        """One sample as ``(tared, raw)``; both buffers are overwritten by the next read."""
        raw = self._sample()
        np.subtract(raw.force_n, self.bias_force_n, out=self._tared.force_n)
        np.subtract(raw.torque_nm, self.bias_torque_nm, out=self._tared.torque_nm)
        self._tared.stamp_s = raw.stamp_s
        return self._tared, raw

    def tare(self, samples: int = 1) -> tuple[FloatArray, FloatArray]:
        """Set the bias to the mean of ``samples`` raw readings (bar unloaded); returns it.

        Raises:
            ValueError: ``samples`` < 1.
            HalError: a reading failed or was not finite (the bias is unchanged).
        """
        if samples < 1:
            raise ValueError(f"{self.name}: tare needs at least one sample, got {samples}")
        f = np.zeros(3)
        t = np.zeros(3)
        for _ in range(samples):
            raw = self._sample()
            f += raw.force_n
            t += raw.torque_nm
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(t))):
            raise HalError(self.name, "tare failed: the sensor returned non-finite values")
        self.bias_force_n[:] = f / samples
        self.bias_torque_nm[:] = t / samples
        return self.bias_force_n.copy(), self.bias_torque_nm.copy()

    def activate(self) -> None:
        """Sensors have no torque: ACTIVE only marks that the loop relies on the stream."""
        self._require(Lifecycle.INACTIVE, action="activate")
        self._state = Lifecycle.ACTIVE

    @abstractmethod
    def _read(self, out: Wrench) -> None:
        """Fill ``out`` with the newest raw sample (leave it NaN if none ever arrived)."""
