"""The ``Body`` the loop talks to: a servo bus and a force/torque sensor behind the safety stage.

``read()`` returns an :class:`Observation` (joint states and the bar wrench, SI, NaN where never
read); ``write()`` passes the requested goals through the :class:`SafetyStage` and returns what
was actually sent.  ``enable()`` turns torque on holding the present positions and re-syncs the
safety stage to them, so re-arming never jumps; ``estop()`` turns torque off at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robot_runtime.errors import HalError, LifecycleError
from robot_runtime.hal import ForceTorqueSensor, JointStates, Lifecycle, ServoBus, Wrench
from robot_runtime.safety import SafetyStage

FloatArray = NDArray[np.float64]


@dataclass(slots=True)
class Observation:
    """One read of the body: joint states, the tared and raw bar wrench (sensor frame)."""

    joints: JointStates
    wrench: Wrench
    wrench_raw: Wrench
    t: float = math.nan


@dataclass(slots=True)
class BodyEvent:
    """A lifecycle or safety transition: time (s), event name, reason in words."""

    t: float
    event: str
    reason: str


class Body:
    """A servo bus plus an F/T sensor, with every command through a safety stage.

    Args:
        bus: the joints, in the robot description's joint order.
        sensor: the bar's force/torque sensor.
        safety: the command limiter for these joints.
    """

    def __init__(self, bus: ServoBus, sensor: ForceTorqueSensor, safety: SafetyStage) -> None:
        if bus.joint_names != safety.limits.joint_names:
            raise ValueError("the safety limits are not for this bus's joints")
        self.bus = bus
        self.sensor = sensor
        self.safety = safety
        self.events: list[BodyEvent] = []
        self._obs = Observation(JointStates.empty(len(bus.joint_names)), Wrench(), Wrench())
        self.estopped = False

    def _event(self, t: float, event: str, reason: str) -> None:
        self.events.append(BodyEvent(t, event, reason))

    def configure(self, t: float = math.nan) -> None:
        """Bring both devices up (INACTIVE: readable, commands refused)."""
        self.bus.configure()
        self.sensor.configure()
        self._event(t, "configured", f"{self.bus.name} and {self.sensor.name} up")

    def read(self, t: float = math.nan) -> Observation:
        """Read the joints and the wrench; the buffers are reused: copy what you keep.

        Raises:
            HalError: a device failed (it is in FAULT; the caller goes to its safe state).
        """
        obs = self._obs
        obs.joints.copy_from(self.bus.read())
        tared, raw = self.sensor.read_pair()
        obs.wrench.force_n[:] = tared.force_n
        obs.wrench.torque_nm[:] = tared.torque_nm
        obs.wrench.stamp_s = tared.stamp_s
        obs.wrench_raw.force_n[:] = raw.force_n
        obs.wrench_raw.torque_nm[:] = raw.torque_nm
        obs.wrench_raw.stamp_s = raw.stamp_s
        obs.t = t
        return obs

    def enable(self, t: float = math.nan) -> None:
        """Torque on, holding the measured positions; the safety stage restarts from them."""
        if self.estopped:
            raise LifecycleError(self.bus.name, "e-stop is latched: clear it before enabling")
        measured = self.bus.read().position_rad
        self.safety.resync(measured)
        self.bus.activate()
        self.sensor.activate()
        self._event(t, "enabled", "torque on at the measured positions")

    def write(self, requested_rad: FloatArray, dt: float) -> FloatArray:
        """Limit and send goal positions (rad); returns what was sent.

        Raises:
            LifecycleError: the bus is not active (disabled, e-stopped or faulted).
            HalError: the write failed.
        """
        sent = self.safety.apply(requested_rad, dt)
        return self.bus.write(sent)

    def hold(self, t: float, reason: str) -> None:
        """Hold the measured positions (safe state of a stale command or a soft fault)."""
        if self.bus.state is Lifecycle.ACTIVE:
            measured = self.bus.read().position_rad
            self.safety.resync(measured)
            self.bus.write(self.safety.last_sent)
        self._event(t, "hold", reason)

    def disable(self, t: float = math.nan, reason: str = "disabled") -> None:
        """Torque off (the robot relaxes)."""
        try:
            self.bus.deactivate()
        except HalError as exc:
            self._event(t, "torque_off_failed", str(exc))
            raise
        self._event(t, "torque_off", reason)

    def estop(self, t: float = math.nan, reason: str = "e-stop") -> None:
        """Torque off at once and latch: :meth:`enable` is refused until :meth:`clear_estop`."""
        self.estopped = True
        self._event(t, "estop", reason)
        try:
            self.bus.deactivate()
        except HalError as exc:
            self._event(t, "torque_off_failed", str(exc))

    def clear_estop(self, t: float = math.nan) -> None:
        """Unlatch the e-stop (torque stays off until :meth:`enable`)."""
        self.estopped = False
        self._event(t, "estop_cleared", "operator cleared the e-stop")

    def close_quietly(self, t: float = math.nan) -> list[tuple[float, str, str]]:
        """:meth:`close`, reporting device errors as events instead of raising (after a
        fault, when a dead bus cannot confirm torque-off); returns the events it added."""
        before = len(self.events)
        for action, what in (
            (self.bus.deactivate, "torque_off"),
            (self.bus.close, "close"),
            (self.sensor.close, "close"),
        ):
            try:
                if action == self.bus.deactivate and self.bus.state is not Lifecycle.ACTIVE:
                    continue
                action()
            except HalError as exc:
                self._event(t, f"{what}_failed", str(exc))
        return [(e.t, e.event, e.reason) for e in self.events[before:]]

    def close(self) -> None:
        """Torque off if possible, then release both devices."""
        try:
            if self.bus.state is Lifecycle.ACTIVE:
                self.bus.deactivate()
        finally:
            self.bus.close()
            self.sensor.close()
