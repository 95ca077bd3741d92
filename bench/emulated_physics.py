"""CPU of one control period of emulated physics, against the 5 ms budget and bare MuJoCo.

The emulated robot of ``robot-runtime emulate`` (:func:`sim_backend.emulated.start_emulated`:
robot ``small14``, 200 Hz control, 1 ms physics, the operator profile at rest) with the
servos' torque on, as in a run (the real Dynamixel driver configures and enables them through
the pty, then stays idle: no bus traffic during the measurement).  One period is
``plant.advance(0.005)``: 5 physics steps through the servo emulator, which runs the 14
emulated servos' position loops (every 2 ms, and at both ends of the period), their thermal
models and latches, and polls them.  The figure is the CPU time of the stepping thread
(``time.thread_time``) per period, printed

* as a share of the 5 ms real-time budget (1.0: the physics alone would take a whole core);
* against bare ``mj_step`` of the same 5 substeps on the same model (torque-on gains), a copy
  of the robot's data, measured in the same run: the peer, MuJoCo's own cost;
* against the per-servo loop the emulator ran before its servos were batched
  (:class:`~sim_backend.devices.SimServoGroup`): one ``SimServoBus.write`` / ``read`` Python
  call per servo per loop, put back on the same emulator for the measurement (the code of the
  emulator's former ``_servo_loop`` / ``_poll_buses``); target: the batched period at least
  3x cheaper.

The MIT CAN emulator (hardware ``emulated-mitcan``) runs no servo loop in its physics step: its
period should cost what bare MuJoCo does.  Its servos work when a frame arrives (state reply,
then the command to the sim servo), so the CPU of one control cycle's 14 command frames on the
emulator's side (its frame handler called directly, under its lock, replies not sent) is
printed beside it.

The machine is shared and noisy: each figure is the best of ``--repeat`` runs of
``--periods`` periods, the kinds interleaved in each run.

``--markdown`` prints the header line and the figures as a Markdown table.

    .venv/bin/python bench/emulated_physics.py [--periods 2000] [--repeat 3] [--no-mitcan]
                                               [--markdown]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import math
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import mujoco
import numpy as np
from benchtable import header, print_markdown

from drivers.dynamixel import DynamixelBus
from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import load_params
from robot_runtime.control.whole_body import initial_pose
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.errors import HalError
from robot_runtime.hal import Lifecycle
from robot_runtime.hardware import load_hardware
from robot_runtime.model.sagittal import SagittalModel
from sim_backend.devices import ERROR_OVERLOAD
from sim_backend.emulated import EmulatedRobot, start_emulated
from sim_backend.emulators.dynamixel import _RADPS_PER_VELOCITY_UNIT, DynamixelEmulator
from sim_backend.emulators.mitcan import MitCanEmulator, encode_command
from sim_backend.operator import OperatorProfile

ROBOT = "small14"
CONTROL_DT_S = 0.005
TARGET_SPEEDUP = 3.0


def emulated_robot(description: RobotDescription, hardware: str) -> EmulatedRobot:
    """The emulated robot as ``robot-runtime emulate`` builds it, in the controller's pose."""
    controller = PaperController(SagittalModel.from_description(description), load_params(ROBOT))
    hip, q0 = initial_pose(description, controller)
    return start_emulated(
        description, load_hardware(hardware), OperatorProfile(), CONTROL_DT_S, hip, q0
    )


def cpu_per_call_s(fn: Callable[[], None], calls: int) -> float:
    """CPU time (s) of this thread per call of ``fn``."""
    t0 = time.thread_time()
    for _ in range(calls):
        fn()
    return (time.thread_time() - t0) / calls


def bare_stepper(robot: EmulatedRobot) -> Callable[[], None]:
    """One period of bare ``mj_step`` on the robot's model and a copy of its data."""
    model = robot.world.model
    data = copy.copy(robot.world.data)
    substeps = robot.plant.substeps

    def step() -> None:
        mujoco.mj_step(model, data, nstep=substeps)

    return step


# ---------------------------------------------------------------------- the per-servo peer


def _lone_servo_loop(emu: DynamixelEmulator) -> None:
    """The emulator's servo loop before the batch: a ``SimServoBus.write`` per servo."""
    now = emu.world.time_s
    for sched in [f for f in emu._faults.scheduled if f.at_s <= now]:
        emu._faults.scheduled.remove(sched)
        bus = emu.servo_bus(sched.joint)
        if sched.kind == "overheat":
            bus.inject_overheat(sched.joint)
        else:
            bus.inject_error(sched.joint, ERROR_OVERLOAD)
    dt = emu._period_steps * emu.world.timestep_s
    cmd = np.zeros(1)
    for s in emu._servos:
        bus = s.bus
        if bus.state is Lifecycle.ACTIVE and not math.isnan(s.goal_joint):
            profile = s.get("profile_velocity")
            if profile > 0 and not math.isnan(s.setpoint_joint):
                step = profile * _RADPS_PER_VELOCITY_UNIT * dt
                delta = s.goal_joint - s.setpoint_joint
                s.setpoint_joint += max(-step, min(step, delta))
            else:
                s.setpoint_joint = s.goal_joint
            cmd[0] = s.setpoint_joint
            with contextlib.suppress(HalError):
                bus.write(cmd)
        _lone_latch(s)


def _lone_poll(emu: DynamixelEmulator) -> None:
    for s in emu._servos:
        if s.bus.state in (Lifecycle.INACTIVE, Lifecycle.ACTIVE):
            with contextlib.suppress(HalError):
                s.bus.read()
        _lone_latch(s)


def _lone_latch(s: Any) -> None:
    s.temperature_c = float(s.bus.temperatures_c[0])
    flags = int(s.bus.latched_flags[0]) & 0xFF
    if flags and flags & ~s.hw_error:
        s.mem[70] = s.hw_error | flags
        s.mem[64] = 0


@contextlib.contextmanager
def per_servo(emu: DynamixelEmulator) -> Iterator[None]:
    """Run ``emu``'s servos one Python call each (the peer) inside the block."""
    emu._servo_loop = lambda: _lone_servo_loop(emu)  # type: ignore[method-assign]
    emu._poll_buses = lambda: _lone_poll(emu)  # type: ignore[method-assign]
    try:
        yield
    finally:
        del emu._servo_loop, emu._poll_buses


# ---------------------------------------------------------------------- measurements


def dynamixel(description: RobotDescription, periods: int, repeat: int) -> dict[str, float]:
    """Best CPU per period (s) of: ``batched`` (the emulator), ``per_servo`` (the peer),
    ``bare`` (mj_step)."""
    robot = emulated_robot(description, "emulated-dynamixel")
    emu = robot.servo_emulator
    assert isinstance(emu, DynamixelEmulator)
    bus = DynamixelBus(emu.port, description, baud=robot.hardware.servo_bus.baud)
    try:
        bus.configure()
        bus.activate()
        if not all(emu.torque_enabled(i) for i in emu.servo_ids()):
            raise RuntimeError("the driver did not enable every servo's torque")

        def advance() -> None:
            robot.plant.advance(CONTROL_DT_S)

        bare = bare_stepper(robot)
        best = {"batched": math.inf, "per_servo": math.inf, "bare": math.inf}
        cpu_per_call_s(advance, 50)  # warm up
        for _ in range(repeat):
            best["batched"] = min(best["batched"], cpu_per_call_s(advance, periods))
            with per_servo(emu):
                best["per_servo"] = min(best["per_servo"], cpu_per_call_s(advance, periods))
            best["bare"] = min(best["bare"], cpu_per_call_s(bare, periods))
        return best
    finally:
        bus.close()
        robot.close()


def mitcan(description: RobotDescription, periods: int, repeat: int) -> dict[str, float]:
    """Best CPU per period (s) of: ``advance`` (the emulator's physics), ``bare``
    (mj_step), ``frames`` (one cycle of 14 command frames through the emulator's handler)."""
    robot = emulated_robot(description, "emulated-mitcan")
    emu = robot.servo_emulator
    assert isinstance(emu, MitCanEmulator)
    try:
        enter = b"\xff" * 7 + b"\xfc"
        with emu.lock:
            q = robot.world.data.qpos
            actuators = emu._actuators
            for a in actuators:
                emu._handle(can.Message(arbitration_id=a.can_id, data=enter, is_extended_id=False))
            commands = [
                can.Message(
                    arbitration_id=a.can_id,
                    data=encode_command(float(q[a.qadr]), 0.0, 20.0, 0.5, 0.0, a.ranges),
                    is_extended_id=False,
                )
                for a in actuators
            ]
            emu._pending.clear()
        if not all(emu.motor_mode(a.joint) for a in actuators):
            raise RuntimeError("an emulated MIT actuator did not enter motor mode")

        def advance() -> None:
            robot.plant.advance(CONTROL_DT_S)

        def frames() -> None:
            with emu.lock:
                for m in commands:
                    emu._handle(m)
                emu._pending.clear()  # the replies are not sent

        bare = bare_stepper(robot)
        best = {"advance": math.inf, "bare": math.inf, "frames": math.inf}
        cpu_per_call_s(advance, 50)
        for _ in range(repeat):
            best["advance"] = min(best["advance"], cpu_per_call_s(advance, periods))
            best["bare"] = min(best["bare"], cpu_per_call_s(bare, periods))
            best["frames"] = min(best["frames"], cpu_per_call_s(frames, max(1, periods // 4)))
        return best
    finally:
        robot.close()


def _cells(label: str, cpu_s: float, bare_s: float | None = None) -> tuple[str, str, str, str]:
    """``label``, CPU per period (ms), its share of the period, its ratio to bare mj_step."""
    return (
        label,
        f"{cpu_s * 1e3:.3f}",
        f"{cpu_s / CONTROL_DT_S:.3f}",
        "-" if bare_s is None else f"{cpu_s / bare_s:.1f}x",
    )


def _row(cells: tuple[str, str, str, str]) -> str:
    """One line of the plain report from :func:`_cells`."""
    label, ms, share, ratio = cells
    text = f"{label:<46} {ms:>6} ms = {share} of the budget"
    return text if ratio == "-" else f"{text}, {ratio:>6} bare mj_step"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--periods", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    parser.add_argument("--no-mitcan", action="store_true", help="skip the MIT CAN emulator")
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and a Markdown table"
    )
    args = parser.parse_args(argv)
    if args.periods < 4 or args.repeat < 1:
        parser.error(f"--periods must be >= 4, --repeat >= 1 (got {args.periods}, {args.repeat})")
    first_line = header(None if argv is None else ["emulated_physics.py", *argv])
    description = load_description(ROBOT)
    title = (
        f"emulated physics per control period: {ROBOT}, 14 servos, "
        f"{CONTROL_DT_S * 1e3:.0f} ms period = 5 x 1 ms physics steps, torque on; CPU of the "
        f"stepping thread, best of {args.repeat} x {args.periods} periods"
    )
    d = dynamixel(description, args.periods, args.repeat)
    speedup = d["per_servo"] / d["batched"]
    verdict = "ok" if speedup >= TARGET_SPEEDUP else f"below target {TARGET_SPEEDUP:.0f}x"
    rows = [
        _cells("bare mj_step x 5 (same model, same run)", d["bare"]),
        _cells("dynamixel, servos batched (the emulator)", d["batched"], d["bare"]),
        _cells("dynamixel, one call per servo (before, peer)", d["per_servo"], d["bare"]),
    ]
    notes = [
        f"batched / per servo: {speedup:.1f}x cheaper (target >= {TARGET_SPEEDUP:.0f}x) [{verdict}]"
    ]
    if not args.no_mitcan:
        m = mitcan(description, args.periods, args.repeat)
        rows += [
            _cells("bare mj_step x 5 (same model, same run, MIT)", m["bare"]),
            _cells("mitcan, physics step (no servo loop in it)", m["advance"], m["bare"]),
            _cells("mitcan, 14 command frames (emulator side)", m["frames"]),
        ]
        notes.append(
            f"mitcan: {m['frames'] / 14 * 1e6:.0f} us a command frame (the servos' work "
            "happens there)"
        )
    if args.markdown:
        head = ("per control period", "CPU ms", "of the 5 ms budget", "vs bare mj_step")
        print_markdown(first_line, [(head, rows)], [title, *notes])
        return 0
    print(title)
    for cells in rows:
        print(_row(cells))
    for note in notes:
        print("  " + note)
    return 0


if __name__ == "__main__":
    sys.exit(main())
