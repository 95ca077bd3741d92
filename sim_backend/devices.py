"""Simulated devices implementing the HAL directly on a :class:`~sim_backend.world.SimWorld`.

:class:`SimServoBus` drives the model's position actuators and reads its joints;
:class:`SimForceTorqueSensor` reads the model's force/torque sensors at the bar centre.  Both
follow the HAL lifecycle of :mod:`robot_runtime.hal` and add fault injection for tests
(``inject_*``, :meth:`SimServoBus.set_temperature`).

Model names relied on (``sim_backend.mjcf`` builds them; constants in :mod:`sim_backend.model`):
one hinge joint per robot joint, named like the description's joint, and one position actuator
of the same name driving it; sensors ``"ft_force"`` (force) and ``"ft_torque"`` (torque) at
site ``"ft_site"``.

:class:`SimServoGroup` makes one one-joint :class:`SimServoBus` per joint, separate servos as
the emulators have them, whose models it advances in one batch (a few numpy operations for all
of them instead of a Python call per servo).

Servo electrical and thermal figures come from ``description.servo`` when the description has
one (its fields are read one by one with :func:`getattr`; an absent or NaN figure, the
description's "not modelled", takes the default of :class:`SimServoParams`).  Each joint's
speed limit is its ``max_velocity_radps``, else the servo's no-load speed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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
        # One-element arrays, not floats, so that a SimServoGroup can share them.
        self._t_thermal = np.full(1, math.nan)
        self._t_write = np.full(1, math.nan)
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
        self._t_thermal[0] = self.world.time_s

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
        self._t_write[0] = self.world.time_s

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
        np.multiply(self.max_velocity_radps, max(0.0, now - float(self._t_write[0])), out=step)
        np.subtract(self._last_goal, step, out=self._tmp)
        np.maximum(sent, self._tmp, out=sent)
        np.add(self._last_goal, step, out=self._tmp)
        np.minimum(sent, self._tmp, out=sent)
        self.world.data.ctrl[self._act] = sent
        self._last_goal[:] = sent
        self._t_write[0] = now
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
        dt = float(now - self._t_thermal[0])
        self._t_thermal[0] = now
        if dt > 0.0:  # not NaN (never configured), nor a reset world (time went back), nor
            # zero (a write right after a read: nothing advanced, skip the model's cost)
            self._advance_models(dt)
        # .any() first: the search for the joints costs more than the check, and finds none
        hot = self._temperature >= self.overheat_c
        if hot.any():
            for i in np.flatnonzero(hot):
                self._latched[i] |= np.uint32(ERROR_OVERHEATING)
                self._torque_off(int(i))
        tired = self._overload_timer >= self.overload_time_s
        if tired.any():
            for i in np.flatnonzero(tired):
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
        fresh = self._latched & ~self._reported
        if fresh.any():
            new = np.flatnonzero(fresh)
            self._reported[:] = self._latched
            raise DeviceFaultError(
                self.name,
                f"hardware error on {self._describe(new)}: torque off until reboot",
                joint=self.joint_names[int(new[0])],
            )


#: The per-joint state a :class:`SimServoGroup` shares with its buses (SimServoBus attributes).
_SHARED = (
    "_lower",
    "_upper",
    "max_velocity_radps",
    "_qadr",
    "_dadr",
    "_act",
    "_torque_on",
    "_temperature",
    "_overload_timer",
    "_latched",
    "_reported",
    "_last_goal",
    "_t_thermal",
    "_t_write",
)


class SimServoGroup:
    """One one-joint :class:`SimServoBus` per joint, run in batches: separate servos (as the
    emulators have) at the cost of one bus.

    Each bus of :attr:`buses` is a servo of its own, and alone it behaves exactly as a lone
    one-joint bus: its own lifecycle, torque, thermal model, latch and fault injection, so one
    servo latched, failing or off touches none of the others.  The group keeps the buses'
    per-joint state in shared arrays (element ``i`` is ``buses[i]``'s), so that :meth:`write`
    and :meth:`read` do what a ``write`` / ``read`` of each member bus would do, in a few numpy
    operations for all of them (a bus that would fail, or whose fault injection is armed, goes
    through its own ``write`` / ``read``).

    The figures (``servo``, ``overheat_c``, ``overload_ratio``, ``overload_time_s``) are
    given here, one set per group (``overheat_c`` may be per bus), and the batches use them as
    given: set the buses' attributes of the same names only through a new group.

    Args:
        world: the simulated world; the buses must be the only writers of these actuators.
        description: the robot description (joint limits, speed limits, servo figures).
        joint_names: one joint per bus, in the order of :attr:`buses`.
        names: each bus's device name (default ``"sim servo <joint>"``).
        servo: servo figures of every bus (default: :meth:`SimServoParams.from_description`).
        overheat_c: temperature (°C) at or above which the overheating bit latches: one for
            all, or one per bus.
        overload_ratio, overload_time_s: as for :class:`SimServoBus` (ratio, s).

    Raises:
        ValueError: a joint is not in the description or repeated, a count does not match
            the joints, or a limit is not positive.
    """

    def __init__(
        self,
        world: SimWorld,
        description: RobotDescription,
        joint_names: Sequence[str],
        *,
        names: Sequence[str] | None = None,
        servo: SimServoParams | None = None,
        overheat_c: float | Sequence[float] = 70.0,
        overload_ratio: float = 1.0,
        overload_time_s: float = 1.0,
    ) -> None:
        joints = tuple(joint_names)
        n = len(joints)
        if len(set(joints)) != n:
            raise ValueError(f"servo group: repeated joint in {joints}")
        labels = tuple(names) if names is not None else tuple(f"sim servo {j}" for j in joints)
        heat = [float(overheat_c)] * n if isinstance(overheat_c, float | int) else overheat_c
        if len(labels) != n or len(heat) != n:
            raise ValueError(f"servo group: {n} joints, {len(labels)} names, {len(heat)} limits")
        figures = SimServoParams.from_description(description) if servo is None else servo
        self.world = world
        self.servo = figures
        self.overheat_c = np.array(heat, dtype=float)
        self.overload_ratio = overload_ratio
        self.overload_time_s = overload_time_s
        self.buses = tuple(
            SimServoBus(
                world,
                description,
                (joint,),
                name=label,
                servo=figures,
                overheat_c=limit,
                overload_ratio=overload_ratio,
                overload_time_s=overload_time_s,
            )
            for joint, label, limit in zip(joints, labels, self.overheat_c.tolist(), strict=True)
        )
        # The shared arrays take each bus's initial values, then the bus works on its element.
        self._lower = np.zeros(n)
        self._upper = np.zeros(n)
        self.max_velocity_radps = np.zeros(n)
        self._qadr = np.zeros(n, dtype=np.intp)
        self._dadr = np.zeros(n, dtype=np.intp)
        self._act = np.zeros(n, dtype=np.intp)
        self._torque_on = np.zeros(n, dtype=bool)
        self._temperature = np.zeros(n)
        self._overload_timer = np.zeros(n)
        self._latched = np.zeros(n, dtype=np.uint32)
        self._reported = np.zeros(n, dtype=np.uint32)
        self._last_goal = np.zeros(n)
        self._t_thermal = np.zeros(n)
        self._t_write = np.zeros(n)
        # What each bus's HAL read() and write() return: JointStates fields and sent goals.
        self._out = JointStates.empty(n)
        self._sent = np.full(n, math.nan)
        for i, bus in enumerate(self.buses):
            for attr in _SHARED:
                shared = getattr(self, attr)
                shared[i] = getattr(bus, attr)[0]
                setattr(bus, attr, shared[i : i + 1])
            o = self._out
            bus._states = JointStates(
                o.position_rad[i : i + 1],
                o.velocity_radps[i : i + 1],
                o.effort_nm[i : i + 1],
                o.temperature_c[i : i + 1],
                o.voltage_v[i : i + 1],
                o.load_ratio[i : i + 1],
                o.error_flags[i : i + 1],
            )
            bus._sent = self._sent[i : i + 1]

    @property
    def temperatures_c(self) -> FloatArray:
        """Modelled temperature of each bus's servo (°C), a copy."""
        return self._temperature.copy()

    @property
    def latched_flags(self) -> NDArray[np.uint32]:
        """Latched hardware-error bits of each bus, a copy."""
        return self._latched.copy()

    def write(self, members: NDArray[np.intp], goal_rad: FloatArray) -> list[int]:
        """``buses[members[k]].write(goal_rad[k:k + 1])`` for every ``k`` (distinct members),
        each independent of the others: a bus whose write raises a
        :class:`~robot_runtime.errors.HalError` does as it would alone (a latch or an injected
        error puts it in FAULT; a bus not ACTIVE is left as it is), and the others still write.

        Returns:
            The members whose write raised a HalError.

        Raises:
            ValueError: ``goal_rad`` does not match ``members`` (nothing is written), or a
                goal is not finite (raised by that bus's write once the batch has written;
                the buses written one by one after it are not).
        """
        goals = np.asarray(goal_rad, dtype=float)
        idx = np.asarray(members, dtype=np.intp)
        if goals.shape != idx.shape:
            raise ValueError(f"servo group: {goals.size} goals for {idx.size} members")
        buses = self.buses
        finite = np.isfinite(goals).tolist()
        alone = [
            k
            for k, i in enumerate(idx.tolist())
            if buses[i].state is not Lifecycle.ACTIVE
            or buses[i]._fail_next_write is not None
            or not finite[k]
        ]
        if alone:
            keep = np.ones(idx.size, dtype=bool)
            keep[alone] = False
            b, g = idx[keep], goals[keep]
        else:
            b, g = idx, goals
        now = self.world.time_s
        failed: list[int] = []
        if b.size:
            self._update(b, now)
            new = (self._latched[b] & ~self._reported[b]) != 0
            if new.any():
                # The bus raises its new latch itself (its model is already at ``now``).
                failed += self._alone_write(b[new], g[new])
                b, g = b[~new], g[~new]
            step = self.max_velocity_radps[b] * np.maximum(now - self._t_write[b], 0.0)
            last = self._last_goal[b]
            sent = np.clip(g, self._lower[b], self._upper[b])
            np.maximum(sent, last - step, out=sent)
            np.minimum(sent, last + step, out=sent)
            self.world.data.ctrl[self._act[b]] = sent
            self._last_goal[b] = sent
            self._t_write[b] = now
            self._sent[b] = sent
        if alone:
            # last: a non-finite goal raises ValueError, as the bus's own write does
            failed += self._alone_write(idx[alone], goals[alone])
        return failed

    def read(self, members: NDArray[np.intp]) -> list[int]:
        """``buses[i].read()`` for every ``i`` in ``members`` (distinct), each independent of
        the others (see :meth:`write`); each bus's readings are in what its ``read()``
        returns.

        Returns:
            The members whose read raised a HalError.
        """
        idx = np.asarray(members, dtype=np.intp)
        buses = self.buses
        alone = [
            i
            for i in idx.tolist()
            if buses[i].state not in (Lifecycle.INACTIVE, Lifecycle.ACTIVE)
            or buses[i]._fail_next_read is not None
        ]
        b = np.setdiff1d(idx, alone, assume_unique=True) if alone else idx
        failed: list[int] = []
        if b.size:
            now = self.world.time_s
            self._update(b, now)
            data, out = self.world.data, self._out
            out.position_rad[b] = data.qpos[self._qadr[b]]
            out.velocity_radps[b] = data.qvel[self._dadr[b]]
            effort = data.actuator_force[self._act[b]]
            out.effort_nm[b] = effort
            out.temperature_c[b] = self._temperature[b]
            out.voltage_v[b] = self.servo.nominal_voltage_v
            np.abs(effort, out=effort)
            effort /= self.servo.stall_torque_nm
            out.load_ratio[b] = effort
            out.error_flags[b] = self._latched[b]
            for i in b.tolist():
                buses[i]._states.stamp_s = now
            new = b[(self._latched[b] & ~self._reported[b]) != 0]
            alone += new.tolist()  # the bus raises its new latch itself
        for i in alone:
            try:
                buses[i].read()
            except HalError:
                failed.append(i)
        return failed

    def _alone_write(self, idx: NDArray[np.intp], goals: FloatArray) -> list[int]:
        failed = []
        for i, goal in zip(idx.tolist(), goals.tolist(), strict=True):
            try:
                self.buses[i].write(np.array([goal]))
            except HalError:
                failed.append(i)
        return failed

    def _update(self, b: NDArray[np.intp], now: float) -> None:
        """:meth:`SimServoBus._update` of the buses ``b`` at time ``now`` (s)."""
        dt = now - self._t_thermal[b]
        self._t_thermal[b] = now
        moved = dt > 0.0  # as a lone bus: not NaN, time not gone back, not zero
        if moved.all():
            self._advance_models(b, dt)
        elif moved.any():
            self._advance_models(b[moved], dt[moved])
        hot = b[self._temperature[b] >= self.overheat_c[b]]
        tired = b[self._overload_timer[b] >= self.overload_time_s]
        for i in hot.tolist():
            self._latched[i] |= np.uint32(ERROR_OVERHEATING)
            self.buses[i]._torque_off(0)
        for i in tired.tolist():
            self._latched[i] |= np.uint32(ERROR_OVERLOAD)
            self.buses[i]._torque_off(0)

    def _advance_models(self, b: NDArray[np.intp], dt: FloatArray) -> None:
        """:meth:`SimServoBus._advance_models` of the buses ``b``, each by its ``dt`` (s);
        the same operations in the same order, element by element."""
        s = self.servo
        effort = np.abs(self.world.data.actuator_force[self._act[b]])
        loaded = effort >= self.overload_ratio * s.stall_torque_nm
        self._overload_timer[b] = np.where(loaded, self._overload_timer[b] + dt, 0.0)
        effort /= s.torque_constant_nm_per_a
        np.square(effort, out=effort)
        effort *= s.winding_resistance_ohm * s.thermal_resistance_c_per_w
        effort += s.ambient_c
        alpha = -np.expm1(-dt / s.thermal_time_constant_s)
        temperature = self._temperature[b]
        self._temperature[b] = temperature + alpha * (effort - temperature)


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
