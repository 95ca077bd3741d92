"""The emulated robot: the MuJoCo sim behind byte-exact device emulators, for the real drivers.

:class:`EmulatedRobot` builds the world from the robot description, places the robot, and
starts the emulators a hardware config asks for: a Dynamixel chain on a pty or MIT actuators
on a python-can channel (``virtual`` in one process; :meth:`EmulatedRobot.serve_slcan` bridges it
to a pty for another process), and an FT 300 or DynPick on a pty.  :attr:`EmulatedRobot.plant`
steps the physics (through the servo emulator, which runs the servos' own loops) with the
operator's push and the scheduled faults (:mod:`sim_backend.faults`).  :meth:`EmulatedRobot.ports`
is what ``robot-runtime emulate`` prints for the drivers to connect to.

The control start.  The operator's push and every ``--fault ...@T`` count from the moment a run
takes control, not from the emulator's start: the emulator knows only the bytes on its bus, so
that moment is when the last servo (or actuator) still on the bus gets torque on (Torque Enable
writes on a Dynamixel chain, "enter motor mode" frames on MIT CAN), checked at every control
period of the physics.  In ``robot-runtime run`` that is the start of the soft start, which from
the stand's pose ends within a few ticks and is followed at once by the F/T tare and control;
the operator's push of a scenario starts later than that (``push_forward``: 0.5 s).  It works
across processes because it is read from the bus.  Faults without ``@T`` are there from the
emulator's start.  Only the first control start counts (a second run on the same emulator
finds the clocks already running).

The stand.  With ``EmulatedOptions.stand`` (``robot-runtime emulate``'s default) the robot is
held in its starting pose until that control start, as a real robot waits on its stand or in
the operator's hands before torque-on: the physics steps (time, the servos' thermal models) but
the joints and the trunk do not move, so a run started at any time passes its soft start.  The
stand lets go at the control start and does not come back (torque off afterwards: the robot
sags or falls, as a real one would).

This module never imports ``drivers``: the emulators have their own codecs.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.description import RobotDescription
from robot_runtime.hardware import HardwareConfig
from sim_backend.backend import SimPlant, place
from sim_backend.emulators.dynamixel import DynamixelEmulator
from sim_backend.emulators.dynpick import DynPickEmulator
from sim_backend.emulators.ft300 import Ft300Emulator
from sim_backend.emulators.mitcan import AK80_9, ActuatorRanges, MitCanEmulator
from sim_backend.faults import HEAT_RATE_C_PER_S, HEAT_START_C, FaultSpec
from sim_backend.mjcf import build_model
from sim_backend.model import ModelIndex
from sim_backend.operator import ForceSource
from sim_backend.world import SimWorld

FloatArray = NDArray[np.float64]
_channels = itertools.count()


@dataclass(frozen=True, slots=True)
class EmulatedOptions:
    """Options of the emulated robot: physics step (s), seed of the random faults, whether the
    emulators pace wire time, the faults to inject, the factory Return Delay Time the
    Dynamixel servos start with (2 µs units; the driver sets it to 0 at configure), and the
    Dynamixel chain's transport: ``"pty"``, or ``"link"`` (an in-process ``emu://`` port,
    for drivers in this process only: the same wire time without the operating system's
    tty hops, see :mod:`sim_backend.emulators.link`)."""

    physics_dt_s: float = 0.001
    seed: int = 0
    pacing: bool = True
    faults: tuple[FaultSpec, ...] = ()
    return_delay_time: int = 250
    max_tilt_deg: float = 45.0
    servo_transport: str = "pty"
    #: Hold the robot in its starting pose until a run takes control (see the module
    #: docstring): a real robot on its stand.
    stand: bool = False


class OperatorFromControl:
    """The operator's force profile with its clock started at the control start: no force
    before it, ``profile.force_at(t - start_s)`` after (``t``, ``start_s``: s of the plant's
    time)."""

    def __init__(self, profile: ForceSource) -> None:
        self.profile = profile
        #: Plant time (s) of the control start; NaN: not yet.
        self.start_s = math.nan

    def force_at(self, t: float) -> tuple[float, float, float]:
        """The force (N, world frame) on the bar at plant time ``t`` (s)."""
        if not t >= self.start_s:  # also NaN: no run in control yet
            return (0.0, 0.0, 0.0)
        return self.profile.force_at(t - self.start_s)


@dataclass(slots=True)
class _Pending:
    at_s: float
    action: Any
    done: bool = False


@dataclass(slots=True)
class _Heat:
    """A servo heating up from ``at_s``: ``start_c`` is taken when it starts."""

    joint: str
    at_s: float
    start_c: float = float("nan")


@dataclass(slots=True)
class EmulatedRobot:
    """A running emulated robot (see the module docstring); close it with :meth:`close`."""

    description: RobotDescription
    hardware: HardwareConfig
    world: SimWorld
    index: ModelIndex
    plant: SimPlant
    servo_emulator: DynamixelEmulator | MitCanEmulator
    ft_emulator: Ft300Emulator | DynPickEmulator
    can_channel: str = ""
    #: Plant time (s since the emulator's start) at which a run took control (the last
    #: servo on the bus got torque on); NaN: not yet.  See the module docstring.
    control_started_s: float = math.nan
    _pending: list[_Pending] = field(default_factory=list)
    _heating: list[_Heat] = field(default_factory=list)
    _slcan: Any = None
    _operator: OperatorFromControl | None = None
    _at_control: tuple[FaultSpec, ...] = ()
    _stand_qpos: FloatArray | None = None

    def ports(self) -> dict[str, Any]:
        """Where the drivers connect: the JSON line ``robot-runtime emulate`` prints."""
        out: dict[str, Any] = {
            "robot": self.description.name,
            "hardware": self.hardware.name,
            "pid": os.getpid(),
        }
        if isinstance(self.servo_emulator, DynamixelEmulator):
            out["servo_bus"] = {
                "kind": "dynamixel",
                "port": self.servo_emulator.port,
                "baud": self.hardware.servo_bus.baud,
            }
        else:
            out["servo_bus"] = {
                "kind": "mitcan",
                "interface": "virtual",
                "channel": self.can_channel,
            }
            if self._slcan is not None:
                out["servo_bus"].update(interface="slcan", channel=self._slcan.path)
        out["ft_sensor"] = {
            "kind": self.hardware.ft_sensor.kind,
            "port": self.ft_emulator.port,
            "baud": self.hardware.ft_sensor.baud,
        }
        return out

    def hardware_for_drivers(self) -> HardwareConfig:
        """The hardware config with the emulator's ports in place of the real ones."""
        if isinstance(self.servo_emulator, DynamixelEmulator):
            return self.hardware.with_ports(
                servo_port=self.servo_emulator.port, ft_port=self.ft_emulator.port
            )
        hw = self.hardware.with_ports(can_channel=self.can_channel, ft_port=self.ft_emulator.port)
        return replace(hw, servo_bus=replace(hw.servo_bus, interface="virtual"))

    def serve_slcan(self) -> str:
        """Bridge the MIT emulator's channel to an SLCAN pty (for a driver in another
        process); returns the pty path."""
        from sim_backend.emulators.slcan import SlcanEndpoint

        if self._slcan is None:
            self._slcan = SlcanEndpoint("virtual", self.can_channel).start()
        return str(self._slcan.path)

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold every emulator's lock (while touching the world from outside)."""
        with self.servo_emulator.lock, self.ft_emulator.lock:
            yield

    @property
    def on_stand(self) -> bool:
        """Whether the robot is still held in its starting pose (see the module docstring)."""
        return self._stand_qpos is not None

    def _step(self, n: int) -> None:
        with self.ft_emulator.lock, self.servo_emulator.lock:
            self.servo_emulator.step(n)
            stand = self._stand_qpos
            if stand is not None:
                # held: the physics stepped (time, heat), the pose goes back to the stand's
                d = self.world.data
                d.qpos[:] = stand
                d.qvel[:] = 0.0
                self.world.forward()

    def _watch_control(self, t: float) -> None:
        """A plant hook: the first time every servo on the bus has torque on, start the
        clocks of the operator and of the ``@T`` faults at ``t`` and let go of the stand."""
        if not math.isnan(self.control_started_s) or not self.servo_emulator.all_torque_on():
            return
        self.control_started_s = t
        self._stand_qpos = None  # read by _step, in this (the stepping) thread
        if self._operator is not None:
            self._operator.start_s = t
        _schedule_faults(self, self._at_control, offset_s=t)

    def inject(self, fault: FaultSpec) -> None:
        """Schedule ``fault`` with its time counted from now (the plant's present simulated
        time) instead of from the start: e.g. ``at_s=0`` once a run is in control.  The
        stepping thread applies it, as it does the faults scheduled at the start."""
        _schedule_faults(self, (fault,), offset_s=self.plant.elapsed_s)

    def _run_faults(self, t: float) -> None:
        for p in self._pending:
            if not p.done and t >= p.at_s:
                p.done = True
                p.action()
        servo = self.servo_emulator
        for h in self._heating:
            if t < h.at_s:
                continue
            if h.start_c != h.start_c:  # NaN: starts now
                h.start_c = max(HEAT_START_C, servo.temperature_c(h.joint))
            servo.set_temperature(h.joint, h.start_c + HEAT_RATE_C_PER_S * (t - h.at_s))

    def close(self) -> None:
        """Stop every emulator (idempotent)."""
        if self._slcan is not None:
            self._slcan.close()
            self._slcan = None
        self.ft_emulator.close()
        if isinstance(self.servo_emulator, DynamixelEmulator):
            self.servo_emulator.close()
        else:
            self.servo_emulator.stop()


def start_emulated(
    description: RobotDescription,
    hardware: HardwareConfig,
    operator: ForceSource,
    control_dt_s: float,
    hip_xz: tuple[float, float],
    q0: FloatArray,
    options: EmulatedOptions | None = None,
) -> EmulatedRobot:
    """Build the world in pose ``q0`` (rad, description order; hip axis middle at ``hip_xz``),
    start the emulators of ``hardware``, and schedule ``options.faults``.  The ``operator``'s
    time and the faults' ``@T`` count from the control start (see the module docstring);
    ``control_dt_s`` is the period (s) the plant is advanced by.

    Raises:
        ValueError: an emulator refused its settings (the message says which).
    """
    opts = options or EmulatedOptions()
    model = build_model(description, timestep_s=opts.physics_dt_s)
    index = ModelIndex.from_model(model, description)
    world = SimWorld(model, max_tilt_deg=opts.max_tilt_deg)
    place(world, index, hip_xz[0], hip_xz[1], q0)
    rng = np.random.default_rng(opts.seed)
    crc = max((f.rate for f in opts.faults if f.kind == "crc"), default=0.0)
    sb = hardware.servo_bus
    servo: DynamixelEmulator | MitCanEmulator
    channel = ""
    if sb.kind == "dynamixel":
        servo = DynamixelEmulator(
            world,
            description,
            baud=sb.baud,
            pacing=opts.pacing,
            return_delay_time=opts.return_delay_time,
            rng=rng,
            transport=opts.servo_transport,
        )
    else:
        channel = f"emulated-mitcan-{os.getpid()}-{next(_channels)}"
        ranges: ActuatorRanges | dict[str, ActuatorRanges] = AK80_9
        reply_can_id = 0
        if sb.mit is not None:
            # the actuators' firmware holds the ranges the hardware file gives the host
            ranges = {}
            for joint in description.joints:
                r = sb.mit.of(joint.name)[0]
                ranges[joint.name] = ActuatorRanges(
                    r.p_max_rad, r.v_max_radps, r.kp_max, r.kd_max, r.t_max_nm
                )
            if sb.mit.reply_can_id is not None:
                reply_can_id = sb.mit.reply_can_id
        servo = MitCanEmulator(
            world,
            description,
            interface="virtual",
            channel=channel,
            ranges=ranges,
            reply_can_id=reply_can_id,
            bitrate=sb.bitrate if opts.pacing else None,
            rng=rng,
        )
    fs = hardware.ft_sensor
    ft: Ft300Emulator | DynPickEmulator
    if fs.kind == "ft300":
        ft = Ft300Emulator(
            world,
            baud=fs.baud,
            crc_error_rate=crc,
            rng=rng if crc else None,
        )
    else:
        ft = DynPickEmulator(
            world,
            baud=fs.baud,
            garble_rate=crc,
            rng=rng if crc else None,
        )
    robot = EmulatedRobot(
        description,
        hardware,
        world,
        index,
        SimPlant(world, index, operator, control_dt_s),
        servo,
        ft,
        channel,
    )
    robot._operator = OperatorFromControl(operator)
    robot.plant = SimPlant(
        world,
        index,
        robot._operator,
        control_dt_s,
        stepper=robot._step,
        hooks=[robot._watch_control, robot._run_faults],
    )
    if opts.stand:
        robot._stand_qpos = world.data.qpos.copy()
    robot._at_control = tuple(f for f in opts.faults if f.timed)
    _schedule_faults(robot, tuple(f for f in opts.faults if not f.timed))
    servo.start()
    ft.start()
    return robot


def _schedule_faults(
    robot: EmulatedRobot, faults: tuple[FaultSpec, ...], offset_s: float = 0.0
) -> None:
    servo = robot.servo_emulator
    ids = {j.name: j.servo_id for j in robot.description.joints}
    # the Dynamixel emulator's own schedule runs on the world's clock, not the plant's
    world_t0 = robot.plant.time_s - robot.plant.elapsed_s
    for spec in faults:
        f = replace(spec, at_s=spec.at_s + offset_s)
        if f.kind == "heat":
            assert f.joint is not None
            robot._heating.append(_Heat(f.joint, f.at_s))
        elif f.kind in ("overheat", "overload"):
            assert f.joint is not None
            if isinstance(servo, DynamixelEmulator):
                servo.schedule_fault(f.joint, f.kind, world_t0 + f.at_s)
            else:
                joint = f.joint
                hit = servo.inject_overheat if f.kind == "overheat" else servo.inject_overload
                robot._pending.append(_Pending(f.at_s, lambda j=joint, h=hit: h(j)))
        elif f.kind in ("drop", "missing"):
            assert f.joint is not None
            joint = f.joint
            if isinstance(servo, DynamixelEmulator):
                sid = ids[joint]
                assert sid is not None
                robot._pending.append(_Pending(f.at_s, lambda s=sid: servo.remove_servo(s)))
            else:
                robot._pending.append(_Pending(f.at_s, lambda j=joint: servo.set_missing(j, True)))
            if f.kind == "missing":
                robot._pending[-1].action()
                robot._pending[-1].done = True
        elif f.kind == "late":
            assert f.joint is not None
            joint = f.joint
            robot._pending.append(_Pending(f.at_s, lambda j=joint: servo.set_late(j, 0.004)))
        elif f.kind == "crc":
            if isinstance(servo, DynamixelEmulator):
                rate = f.rate
                robot._pending.append(_Pending(f.at_s, lambda r=rate: servo.set_crc_error_rate(r)))
            else:
                rate = f.rate
                robot._pending.append(
                    _Pending(f.at_s, lambda r=rate: servo.set_fault_rates(corrupt=r))
                )
        elif f.kind == "bus_gone":
            if isinstance(servo, DynamixelEmulator):
                robot._pending.append(_Pending(f.at_s, servo.close_port))
            else:
                robot._pending.append(_Pending(f.at_s, servo.bus_gone))
        elif f.kind == "ft_stop":
            ft = robot.ft_emulator
            stop = ft.inject_stream_stop if isinstance(ft, Ft300Emulator) else ft.inject_silence
            robot._pending.append(_Pending(f.at_s, stop))


def wait_forever(
    stop: threading.Event,
    robot: EmulatedRobot,
    period_s: float,
    on_control: Callable[[float], None] | None = None,
) -> None:
    """Step the emulated robot in real time, one ``period_s`` (s) at a time, until ``stop``
    is set (``robot-runtime emulate``); ``on_control`` is called once, with
    :attr:`EmulatedRobot.control_started_s`, when a run takes control."""
    import time

    next_t = time.perf_counter()
    while not stop.is_set():
        robot.plant.advance(period_s)
        if on_control is not None and not math.isnan(robot.control_started_s):
            on_control(robot.control_started_s)
            on_control = None
        next_t += period_s
        delay = next_t - time.perf_counter()
        if delay > 0:
            stop.wait(delay)
        else:
            next_t = time.perf_counter()
