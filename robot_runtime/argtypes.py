"""Argument types of the command lines (``argparse`` ``type=``): one clear message each.

Every command (``robot-runtime``, ``body``, ``brain``, ``dashboard``, ``record``) parses its
numbers with these, so a bad value reads the same everywhere.
"""

from __future__ import annotations

import argparse
import math


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def positive(text: str) -> float:
    """A finite number > 0."""
    value = _number(text)
    if not math.isfinite(value) or value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text)
    if not math.isfinite(value) or value < 0.0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return value


def duration(text: str) -> float:
    """A finite number of seconds > 0."""
    value = _number(text)
    if not math.isfinite(value) or value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return value


def positive_ms(text: str) -> float:
    """A finite number of milliseconds > 0 (below 10^7: under three hours)."""
    value = _number(text)
    if not (value > 0.0 and value < 1e7):
        raise argparse.ArgumentTypeError(f"must be > 0 and finite (ms), got {text!r}")
    return value


def add_hardware_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that name the robot's hardware and its ports, for every command that
    opens them: ``--robot``, ``--hardware`` (required), ``--emulated FILE`` (the ports of a
    running ``robot-runtime emulate``), and overrides of the hardware config's ports
    (``--servo-port``, ``--can-channel``, ``--can-interface``, ``--ft-port``).  Read them back
    with ``robot_runtime.cli._hardware_from``."""
    from pathlib import Path

    from robot_runtime.hardware import CAN_INTERFACES

    parser.add_argument("--robot", default="small14", help="robot name or TOML path")
    parser.add_argument("--hardware", required=True, help="hardware config name or TOML path")
    parser.add_argument(
        "--emulated",
        type=Path,
        metavar="FILE",
        help="take the ports from the JSON line `robot-runtime emulate` wrote",
    )
    parser.add_argument(
        "--servo-port",
        metavar="PORT",
        help="servo bus serial port or pyserial URL (overrides the hardware config's)",
    )
    parser.add_argument(
        "--can-channel",
        metavar="CHANNEL",
        help="CAN channel of the MIT bus (overrides the hardware config's)",
    )
    parser.add_argument(
        "--can-interface",
        choices=CAN_INTERFACES,
        help="python-can interface of the MIT bus (overrides the hardware config's)",
    )
    parser.add_argument(
        "--ft-port", metavar="PORT", help="F/T sensor serial port (overrides the hardware config's)"
    )
