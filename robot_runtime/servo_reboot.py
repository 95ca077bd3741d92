"""``robot-runtime reboot``: clear a servo's latched shutdown (docs/operator.md).

A Dynamixel servo that latched a hardware error (overheating, overload, electrical shock...)
keeps its torque off until it is rebooted.  This command opens the servo bus (torque stays
off), sends the Reboot instruction to each joint named with ``--joint`` (or every joint with
``--all``), waits for it to answer, and checks that the error is gone; a cause that persists
(the servo is still too hot) latches again at once and is reported, with what to do.

MIT actuators have no reboot over CAN: the command says so and how to clear them (a power
cycle of the actuator's supply).

Exit codes: 0 every servo cleared; 1 a servo still latched or did not come back; 2 bad input.
"""

from __future__ import annotations

import argparse

import numpy as np

from robot_runtime.errors import ConfigError, DeviceFaultError, HalError
from robot_runtime.hal import Lifecycle

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2

#: What clears a latched MIT actuator (there is no reboot frame).
MIT_POWER_CYCLE = (
    "MIT actuators clear a latched error only by a power cycle: switch the actuators' supply "
    "off and on (they come back out of motor mode, torque off), then run again"
)


def recovery_hint(hardware_kind: str, hardware_name: str, joints: list[str]) -> str:
    """The words that tell the operator how to clear the latched ``joints``."""
    if hardware_kind != "dynamixel":
        return MIT_POWER_CYCLE
    flags = " ".join(f"--joint {j}" for j in joints)
    return (
        "clear the cause (let a hot servo cool), then reboot the servo: "
        f"`robot-runtime reboot --hardware {hardware_name} {flags}` (or power-cycle it)"
    )


def add_reboot_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``robot-runtime reboot``."""
    from robot_runtime.argtypes import add_hardware_arguments

    add_hardware_arguments(parser)
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument(
        "--joint", action="append", metavar="J", help="the joint whose servo to reboot (repeat)"
    )
    which.add_argument("--all", action="store_true", help="reboot every servo of the robot")


def run_reboot(args: argparse.Namespace) -> int:
    """``robot-runtime reboot``; returns the exit status (see the module docstring)."""
    from robot_runtime.cli import _hardware_from
    from robot_runtime.description import load_description
    from robot_runtime.hardware import load_hardware
    from robot_runtime.session import make_hardware_body

    description = load_description(args.robot)
    # what needs no port first: the bus kind, the joints; then the ports
    if load_hardware(args.hardware).servo_bus.kind != "dynamixel":
        print(f"✗ reboot: {MIT_POWER_CYCLE}")
        return EXIT_FAULT
    joints = list(description.joint_names) if args.all else list(args.joint)
    unknown = [j for j in joints if j not in description.joint_names]
    if unknown:
        raise ConfigError(
            "--joint",
            "",
            ", ".join(unknown),
            f"unknown joint; {description.name} has {', '.join(description.joint_names)}",
        )
    hardware = _hardware_from(args)
    body = make_hardware_body(description, hardware)
    bus = body.bus
    status = EXIT_OK
    try:
        try:
            bus.configure()
            print(f"  the bus on {hardware.servo_bus.port} is up: no servo reports an error")
        except DeviceFaultError as exc:
            print(f"  latched: {exc}")
        if bus.state is Lifecycle.UNCONFIGURED:
            print(f"✗ reboot: the servo bus on {hardware.servo_bus.port} did not come up")
            return EXIT_FAULT
        for joint in joints:
            try:
                bus.reboot(joint)  # type: ignore[attr-defined]
                print(f"✓ reboot {joint}: the servo answers again, torque off")
            except HalError as exc:
                print(f"✗ reboot {joint}: {exc}")
                status = EXIT_FAULT
        if status != EXIT_OK:
            print("  clear the cause first (a hot servo: let it cool), then reboot again")
            return status
        if bus.state is Lifecycle.FAULT:
            try:
                bus.recover()
            except HalError as exc:
                print(f"✗ still latched: {exc}; clear the cause (let it cool) and reboot again")
                return EXIT_FAULT
        temps = bus.read().temperature_c
        words = "every servo clear of errors, torque off"
        if np.isfinite(temps).any():
            hot = int(np.nanargmax(temps))
            words += f" (hottest {bus.joint_names[hot]} {temps[hot]:.0f} °C)"
        print(("✓ " if status == EXIT_OK else "✗ ") + words)
    finally:
        body.close_quietly()
    return status
