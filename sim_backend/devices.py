"""Simulated devices implementing the HAL directly on a :class:`~sim_backend.world.SimWorld`.

:class:`SimServoBus` drives the model's position actuators and reads its joints;
:class:`SimForceTorqueSensor` reads the model's force/torque sensors at the bar centre.  Both
follow the HAL lifecycle of :mod:`robot_runtime.hal` and add fault injection for tests
(``inject_*``, :meth:`SimServoBus.set_temperature`).

Model names relied on (``sim_backend.mjcf`` builds them; constants in :mod:`sim_backend.model`):
one hinge joint per robot joint, named like the description's joint, and one position actuator
of the same name driving it; sensors ``"ft_force"`` (force) and ``"ft_torque"`` (torque) at
site ``"ft_site"``.

Servo electrical and thermal figures come from ``description.servo`` when the description has
one (its fields are read one by one with :func:`getattr`; an absent or NaN figure, the
description's "not modelled", takes the default of :class:`SimServoParams`).  Each joint's
speed limit is its ``max_velocity_radps``, else the servo's no-load speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import mujoco
import numpy as np
from numpy.typing import NDArray

from robot_runtime.description import RobotDescription
from robot_runtime.errors import CommunicationError, DeviceFaultError, HalError
from robot_runtime.hal import (
    FloatArray,
    ForceTorqueSensor,
    JointStates,
    Lifecycle,
    ServoBus,
    Wrench,
)
from sim_backend.model import FT_FORCE_SENSOR, FT_TORQUE_SENSOR
from sim_backend.world import SimWorld

#: Hardware-error bits (Dynamixel "Hardware Error Status" layout).
ERROR_OVERHEATING = 0x04
ERROR_OVERLOAD = 0x20


@dataclass(frozen=True, slots=True)
class SimServoParams:
    """Electrical and thermal figures of one simulated servo (all SI).

    The defaults are assumptions of the order of a small smart servo (about 12 V, 1.5 N·m
    stall, 6 rad/s no load); a robot description's ``servo`` table overrides them.

    Attributes:
        stall_torque_nm: rated stall torque; ``load_ratio = |effort| / stall_torque_nm``.
        no_load_speed_radps: speed limit of a joint whose description gives none.
        thermal_resistance_c_per_w: winding-to-ambient thermal resistance (°C/W).
        thermal_time_constant_s: first-order thermal time constant.
        winding_resistance_ohm: winding resistance R (the I²R losses heat the servo).
        torque_constant_nm_per_a: torque constant k_t (current I = |effort| / k_t).
        nominal_voltage_v: supply voltage the servo reports.
        ambient_c: ambient temperature, the starting temperature.
    """

    stall_torque_nm: float = 1.5
    no_load_speed_radps: float = 6.0
    thermal_resistance_c_per_w: float = 5.0
    thermal_time_constant_s: float = 300.0
    winding_resistance_ohm: float = 9.0
    torque_constant_nm_per_a: float = 1.0
    nominal_voltage_v: float = 12.0
    ambient_c: float = 25.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value) or (f.name != "ambient_c" and value <= 0.0):
                raise ValueError(f"servo parameter {f.name} must be finite and > 0, got {value}")

    @classmethod
    def from_description(cls, description: object) -> SimServoParams:
        """The figures of ``description.servo`` where it has them (a missing attribute,
        ``None`` or NaN, the description's mark of "not modelled", takes the default)."""
        servo = getattr(description, "servo", None)
        defaults = cls()
        values: dict[str, float] = {}
        for f in fields(cls):
            raw = getattr(servo, f.name, None)
            value = math.nan if raw is None else float(raw)
            values[f.name] = value if math.isfinite(value) else float(getattr(defaults, f.name))
        return cls(**values)


def _zero_gain(model: mujoco.MjModel, actuator: int) -> None:
    # force = gain * ctrl + bias0 + bias1 * q + bias2 * qdot: all terms zero -> exactly 0 N·m.
    model.actuator_gainprm[actuator, :] = 0.0
    model.actuator_biasprm[actuator, :] = 0.0


class SimServoBus(ServoBus):
    """Position servos on the model's actuators (HAL :class:`~robot_runtime.hal.ServoBus`).

    Readings: position and velocity of each hinge (``qpos``, ``qvel``), effort = the
    actuator's force (N·m), temperature from a first-order thermal model heated by the I²R
    losses of that effort (advanced at each read or write over the physics time since the
    previous one, effort held in between), voltage = nominal, ``load_ratio = |effort| /
    stall``, error flags :data:`ERROR_OVERHEATING` / :data:`ERROR_OVERLOAD`.

    An error flag latches: the joint's torque goes off, the next read or write raises
    :class:`~robot_runtime.errors.DeviceFaultError` naming the joint (the bus enters FAULT),
    and only :meth:`reboot` of that joint clears it; :meth:`recover` refuses while any joint
    is latched.

    Writing: each goal is clamped to the joint's limits (description, and the actuator's
    ``ctrlrange`` when limited), then to ``max_velocity * (physics time since the last
    write)`` from the last goal; the result goes to ``data.ctrl`` and is returned.  Torque off
    zeroes the actuator's gain and bias, so it produces exactly zero force.  Until
    :meth:`configure` the model's actuators are left as built; configure() switches every
    joint's torque off (INACTIVE), :meth:`activate` on (holding the present position).

    Args:
        world: the simulated world; this bus must be the only writer of these actuators.
        description: the robot description (joint limits, speed limits, servo figures).
        joint_names: the joints on this bus, in the order of every array (default: all the
            description's joints, in its order).
        name: device name for messages.
        servo: servo figures (default: :meth:`SimServoParams.from_description`).
        overheat_c: temperature (°C) at or above which the overheating bit latches.
        overload_ratio: ``load_ratio`` at or above which the overload timer runs.
        overload_time_s: how long the load must stay that high before the overload bit latches.

    Raises:
        ValueError: a joint is not in the description, or a limit is not positive.
    """

    def __init__(
        self,
        world: SimWorld,
        description: RobotDescription,
        joint_names: tuple[str, ...] | None = None,
        *,
        name: str = "sim servo bus",
        servo: SimServoParams | None = None,
        overheat_c: float = 70.0,
        overload_ratio: float = 1.0,
        overload_time_s: float = 1.0,
    ) -> None:
        names = description.joint_names if joint_names is None else tuple(joint_names)
        super().__init__(name, names)
        by_name = {j.name: j for j in description.joints}
        missing = [j for j in names if j not in by_name]
        if missing:
            raise ValueError(f"{name}: joints not in {description.name}: {', '.join(missing)}")
        if not overload_ratio > 0.0 or not overload_time_s > 0.0:
            raise ValueError(f"{name}: overload_ratio and overload_time_s must be > 0")
        self.world = world
        self.servo = SimServoParams.from_description(description) if servo is None else servo
        self.overheat_c = overheat_c
        self.overload_ratio = overload_ratio
        self.overload_time_s = overload_time_s
        n = len(names)
        self._lower = np.array([by_name[j].lower_rad for j in names])
        self._upper = np.array([by_name[j].upper_rad for j in names])
        vmax = [getattr(by_name[j], "max_velocity_radps", None) for j in names]
        self.max_velocity_radps = np.array(
            [self.servo.no_load_speed_radps if v is None else float(v) for v in vmax]
        )
        if not np.all(self.max_velocity_radps > 0.0):
            raise ValueError(f"{name}: every max velocity must be > 0")
        self._qadr = np.zeros(n, dtype=np.intp)
        self._dadr = np.zeros(n, dtype=np.intp)
        self._act = np.zeros(n, dtype=np.intp)
        self._gain0 = np.zeros((n, 0))
        self._bias0 = np.zeros((n, 0))
        self._resolved = False
        self._torque_on = np.zeros(n, dtype=bool)
        self._temperature = np.full(n, self.servo.ambient_c)
        self._overload_timer = np.zeros(n)
        self._latched = np.zeros(n, dtype=np.uint32)
        self._reported = np.zeros(n, dtype=np.uint32)
        self._last_goal = np.zeros(n)
        self._sent_buf = np.zeros(n)
        self._step = np.zeros(n)
        self._tmp = np.zeros(n)
        self._t_thermal = math.nan
        self._t_write = math.nan
        self._fail_next_read: str | None = None
        self._fail_next_write: str | None = None

    # ------------------------------------------------------------------ beyond the HAL

    def index(self, joint: str) -> int:
        """Position of ``joint`` in the bus's arrays.

        Raises:
            ValueError: the joint is not on this bus.
        """
        try:
            return self.joint_names.index(joint)
        except ValueError:
            raise ValueError(f"{self.name}: no joint {joint!r} on this bus") from None

    @property
    def temperatures_c(self) -> FloatArray:
        """Modelled servo temperatures (°C), a copy; readable in any state."""
        return self._temperature.copy()

    @property
    def latched_flags(self) -> NDArray[np.uint32]:
        """Latched hardware-error bits per joint, a copy; readable in any state."""
        return self._latched.copy()

    @property
    def torque_enabled(self) -> NDArray[np.bool_]:
        """Whether each joint's torque is on, a copy."""
        return self._torque_on.copy()

    def reboot(self, joint: str) -> None:
        """Clear a joint's latched error bits, as a servo reboot does; its torque stays off
        until the next :meth:`activate`.  Allowed while INACTIVE or in FAULT.

        Raises:
            LifecycleError: the bus is ACTIVE (deactivate first) or not configured.
            ValueError: the joint is not on this bus.
        """
        self._require(Lifecycle.INACTIVE, Lifecycle.FAULT, action=f"reboot {joint}")
        i = self.index(joint)
        self._latched[i] = 0
        self._reported[i] = 0
        self._overload_timer[i] = 0.0

    def set_temperature(self, joint: str, temperature_c: float) -> None:
        """Fault injection: set a joint's modelled temperature (°C); the overheating check
        runs at the next read or write."""
        self._temperature[self.index(joint)] = temperature_c

    def inject_overheat(self, joint: str) -> None:
        """Fault injection: heat a joint 5 °C past the overheating threshold."""
        self.set_temperature(joint, self.overheat_c + 5.0)

    def inject_error(self, joint: str, flags: int) -> None:
        """Fault injection: latch hardware-error ``flags`` on a joint now (torque off); the
        next read or write reports it."""
        if flags <= 0:
            raise ValueError(f"{self.name}: error flags must be non-zero, got {flags}")
        i = self.index(joint)
        self._latched[i] |= np.uint32(flags)
        self._torque_off(i)

    def inject_read_error(self, message: str = "no status packet (timeout)") -> None:
        """Fault injection: the next read raises :class:`CommunicationError`."""
        self._fail_next_read = message

    def inject_write_error(self, message: str = "write not acknowledged (timeout)") -> None:
        """Fault injection: the next write raises :class:`CommunicationError`."""
        self._fail_next_write = message

    # ------------------------------------------------------------------ hooks

    def _configure(self) -> None:
        model = self.world.model
        if not self._resolved:
            for i, jname in enumerate(self.joint_names):
                jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jname)
                if jid < 0:
                    raise HalError(self.name, f"model has no joint {jname!r}")
                if model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
                    raise HalError(self.name, f"joint {jname!r} is not a hinge")
                aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, jname)
                if aid < 0:
                    raise HalError(self.name, f"model has no actuator {jname!r}")
                if (
                    model.actuator_trntype[aid] != mujoco.mjtTrn.mjTRN_JOINT
                    or model.actuator_trnid[aid, 0] != jid
                ):
                    raise HalError(self.name, f"actuator {jname!r} does not drive joint {jname!r}")
                self._qadr[i] = model.jnt_qposadr[jid]
                self._dadr[i] = model.jnt_dofadr[jid]
                self._act[i] = aid
                if model.actuator_ctrllimited[aid]:
                    lo, hi = model.actuator_ctrlrange[aid]
                    self._lower[i] = max(self._lower[i], float(lo))
                    self._upper[i] = min(self._upper[i], float(hi))
            # Kept once: close() zeroes the gains, a later configure() must not save zeros.
            self._gain0 = model.actuator_gainprm[self._act].copy()
            self._bias0 = model.actuator_biasprm[self._act].copy()
            self._resolved = True
        for i in range(len(self.joint_names)):
            self._torque_off(i)
        self._temperature[:] = self.servo.ambient_c
        self._overload_timer[:] = 0.0
        self._latched[:] = 0
        self._reported[:] = 0
        self._t_thermal = self.world.time_s

    def _recover(self) -> None:
        if not self._resolved:
            self._configure()  # the fault came from configure(): try it again
            return
        bad = np.flatnonzero(self._latched)
        if bad.size:
            raise DeviceFaultError(
                self.name,
                f"{self._describe(bad)} still latched: reboot the joint first",
                joint=self.joint_names[int(bad[0])],
            )

    def _close(self) -> None:
        if self._resolved:
            for i in range(len(self.joint_names)):
                self._torque_off(i)

    def _activate(self) -> None:
        bad = np.flatnonzero(self._latched)
        if bad.size:
            raise DeviceFaultError(
                self.name,
                f"cannot enable torque: {self._describe(bad)} latched",
                joint=self.joint_names[int(bad[0])],
            )
        data, model = self.world.data, self.world.model
        np.take(data.qpos, self._qadr, out=self._last_goal)
        data.ctrl[self._act] = self._last_goal  # hold the present position: no jump
        model.actuator_gainprm[self._act] = self._gain0
        model.actuator_biasprm[self._act] = self._bias0
        self._torque_on[:] = True
        self._t_write = self.world.time_s

    def _deactivate(self) -> None:
        for i in range(len(self.joint_names)):
            self._torque_off(i)

    def _read(self, out: JointStates) -> None:
        if self._fail_next_read is not None:
            message, self._fail_next_read = self._fail_next_read, None
            raise CommunicationError(self.name, message)
        self._update()
        data = self.world.data
        np.take(data.qpos, self._qadr, out=out.position_rad)
        np.take(data.qvel, self._dadr, out=out.velocity_radps)
        np.take(data.actuator_force, self._act, out=out.effort_nm)
        out.temperature_c[:] = self._temperature
        out.voltage_v[:] = self.servo.nominal_voltage_v
        np.abs(out.effort_nm, out=out.load_ratio)
        out.load_ratio /= self.servo.stall_torque_nm
        out.error_flags[:] = self._latched
        out.stamp_s = self.world.time_s
        self._report_new_latches()

    def _write(self, goal_rad: FloatArray) -> FloatArray:
        if self._fail_next_write is not None:
            message, self._fail_next_write = self._fail_next_write, None
            raise CommunicationError(self.name, message)
        self._update()
        self._report_new_latches()
        now = self.world.time_s
        sent, step = self._sent_buf, self._step
        np.clip(goal_rad, self._lower, self._upper, out=sent)
        np.multiply(self.max_velocity_radps, max(0.0, now - self._t_write), out=step)
        np.subtract(self._last_goal, step, out=self._tmp)
        np.maximum(sent, self._tmp, out=sent)
        np.add(self._last_goal, step, out=self._tmp)
        np.minimum(sent, self._tmp, out=sent)
        self.world.data.ctrl[self._act] = sent
        self._last_goal[:] = sent
        self._t_write = now
        return sent

    # ------------------------------------------------------------------ internals

    def _torque_off(self, i: int) -> None:
        if self._resolved:
            _zero_gain(self.world.model, int(self._act[i]))
        self._torque_on[i] = False

    def _describe(self, idx: NDArray[np.intp]) -> str:
        parts = []
        for i in idx:
            flags = int(self._latched[i])
            words = []
            if flags & ERROR_OVERHEATING:
                words.append(f"overheating {self._temperature[i]:.1f} °C")
            if flags & ERROR_OVERLOAD:
                words.append("overload")
            parts.append(f"{self.joint_names[i]} ({', '.join(words) or 'error'}, 0x{flags:02x})")
        return "; ".join(parts)

    def _update(self) -> None:
        """Advance the thermal and overload models to now and latch new errors."""
        now = self.world.time_s
        dt = now - self._t_thermal
        self._t_thermal = now
        if dt > 0.0:  # not NaN (never configured), nor a reset world (time went back), nor
            # zero (a write right after a read: nothing advanced, skip the model's cost)
            self._advance_models(dt)
        for i in np.flatnonzero(self._temperature >= self.overheat_c):
            self._latched[i] |= np.uint32(ERROR_OVERHEATING)
            self._torque_off(int(i))
        for i in np.flatnonzero(self._overload_timer >= self.overload_time_s):
            self._latched[i] |= np.uint32(ERROR_OVERLOAD)
            self._torque_off(int(i))

    def _advance_models(self, dt: float) -> None:
        """Advance the thermal and overload timers by ``dt`` seconds of held effort."""
        s = self.servo
        effort = self._tmp
        np.take(self.world.data.actuator_force, self._act, out=effort)
        np.abs(effort, out=effort)
        loaded = effort >= self.overload_ratio * s.stall_torque_nm
        self._overload_timer[loaded] += dt
        self._overload_timer[~loaded] = 0.0
        # First-order model: T -> ambient + R_th * I² R with time constant tau, exact for a
        # held effort.  effort becomes the steady-state temperature in place.
        effort /= s.torque_constant_nm_per_a
        np.square(effort, out=effort)
        effort *= s.winding_resistance_ohm * s.thermal_resistance_c_per_w
        effort += s.ambient_c
        alpha = -math.expm1(-dt / s.thermal_time_constant_s)
        self._temperature += alpha * (effort - self._temperature)

    def _report_new_latches(self) -> None:
        new = np.flatnonzero(self._latched & ~self._reported)
        if new.size:
            self._reported[:] = self._latched
            raise DeviceFaultError(
                self.name,
                f"hardware error on {self._describe(new)}: torque off until reboot",
                joint=self.joint_names[int(new[0])],
            )


class SimForceTorqueSensor(ForceTorqueSensor):
    """The bar's F/T sensor on the model's ``"ft_force"`` / ``"ft_torque"`` sensors (HAL
    :class:`~robot_runtime.hal.ForceTorqueSensor`).

    Frame and sign: expressed in the ``"ft_site"`` frame, torque about the site; the reading
    is the wrench applied to the sensor's tool side (the sensor body and everything it
    carries) by the rest of the world through the sensor, i.e. minus MuJoCo's force/torque
    sensor output (which is the parent's action on the child).  A static push of +F N on the
    bar centre reads +F (plus the tool's weight: tare it away).  Stamp: :attr:`SimWorld.time_s`
    of the read.

    Args:
        world: the simulated world.
        name: device name for messages.
        noise_force_n, noise_torque_nm: standard deviation of Gaussian noise added to each
            axis (N, N·m); needs ``rng``.
        rng: generator for the noise (the caller seeds it; no global random state is used).
        stopped_after_s: from this simulated time on (strictly after it) the sensor stops
            streaming: the value and its stamp stay those of the last sample (NaN if none).

    Raises:
        ValueError: noise is negative or not finite, or noise without ``rng``.
    """

    def __init__(
        self,
        world: SimWorld,
        *,
        name: str = "sim F/T sensor",
        noise_force_n: float = 0.0,
        noise_torque_nm: float = 0.0,
        rng: np.random.Generator | None = None,
        stopped_after_s: float | None = None,
    ) -> None:
        super().__init__(name)
        for label, sigma in (
            ("noise_force_n", noise_force_n),
            ("noise_torque_nm", noise_torque_nm),
        ):
            if not (math.isfinite(sigma) and sigma >= 0.0):
                raise ValueError(f"{name}: {label} must be finite and >= 0, got {sigma}")
        if (noise_force_n > 0.0 or noise_torque_nm > 0.0) and rng is None:
            raise ValueError(f"{name}: noise needs a seeded numpy Generator (rng)")
        self.world = world
        self.noise_force_n = noise_force_n
        self.noise_torque_nm = noise_torque_nm
        self.stopped_after_s = stopped_after_s
        self._rng = rng
        self._noise = np.zeros(3)
        self._adr_force = -1
        self._adr_torque = -1
        self._fail_next_read: str | None = None

    def inject_read_error(self, message: str = "no frame from the sensor (timeout)") -> None:
        """Fault injection: the next read raises :class:`CommunicationError`."""
        self._fail_next_read = message

    def _configure(self) -> None:
        model = self.world.model
        for label, kind in (
            (FT_FORCE_SENSOR, mujoco.mjtSensor.mjSENS_FORCE),
            (FT_TORQUE_SENSOR, mujoco.mjtSensor.mjSENS_TORQUE),
        ):
            sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, label)
            if sid < 0:
                raise HalError(self.name, f"model has no sensor {label!r}")
            if model.sensor_type[sid] != kind:
                raise HalError(self.name, f"sensor {label!r} is not a {kind.name} sensor")
            adr = int(model.sensor_adr[sid])
            if label == FT_FORCE_SENSOR:
                self._adr_force = adr
            else:
                self._adr_torque = adr

    def _recover(self) -> None:
        if self._adr_force < 0 or self._adr_torque < 0:
            self._configure()  # the fault came from configure(): try it again

    def _read(self, out: Wrench) -> None:
        if self._fail_next_read is not None:
            message, self._fail_next_read = self._fail_next_read, None
            raise CommunicationError(self.name, message)
        now = self.world.time_s
        if self.stopped_after_s is not None and now > self.stopped_after_s:
            return  # the stream stopped: the last sample and its stamp stay
        data = self.world.data.sensordata
        np.negative(data[self._adr_force : self._adr_force + 3], out=out.force_n)
        np.negative(data[self._adr_torque : self._adr_torque + 3], out=out.torque_nm)
        if self._rng is not None:
            if self.noise_force_n > 0.0:
                self._rng.standard_normal(out=self._noise)
                self._noise *= self.noise_force_n
                out.force_n += self._noise
            if self.noise_torque_nm > 0.0:
                self._rng.standard_normal(out=self._noise)
                self._noise *= self.noise_torque_nm
                out.torque_nm += self._noise
        out.stamp_s = now
