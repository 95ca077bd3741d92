"""Calibration data and its pure conversions.

A servo reports an angle in its own frame (``servo_rad``: the driver turns ticks or packed
integers into radians with the model's resolution and centre).  The joint angle of the robot
description is ``direction * (servo_rad - zero_offset_rad)``: ``zero_offset_rad`` is the servo
angle at the joint's zero pose, ``direction`` +1 or -1 says whether the servo turns with the
joint's axis.  Errors name the joint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robot_runtime.errors import RobotRuntimeError


class CalibrationError(RobotRuntimeError):
    """Calibration data is missing, invalid, or does not match the hardware."""


@dataclass(frozen=True, slots=True)
class JointCalibration:
    """Calibration of one joint's servo.

    Attributes:
        joint: joint name in the robot description (e.g. ``"J3"``).
        bus: name of the bus it is on (a key of the hardware config).
        servo_id: its id on that bus.
        model: servo model name (e.g. ``"XL430-W250"``).
        direction: +1 when the servo turns with the joint's axis, -1 otherwise.
        zero_offset_rad: servo angle (rad, servo frame) at the joint's zero.
        lower_rad, upper_rad: the joint's range (rad, joint frame) found by the range sweep.
    """

    joint: str
    bus: str
    servo_id: int
    model: str
    direction: int
    zero_offset_rad: float
    lower_rad: float
    upper_rad: float

    def __post_init__(self) -> None:
        if self.direction not in (1, -1):
            raise CalibrationError(
                f"joint {self.joint}: direction must be +1 or -1, got {self.direction!r}"
            )
        if not (
            math.isfinite(self.zero_offset_rad)
            and math.isfinite(self.lower_rad)
            and math.isfinite(self.upper_rad)
        ):
            raise CalibrationError(f"joint {self.joint}: offsets and range must be finite")
        if not self.lower_rad < self.upper_rad:
            raise CalibrationError(
                f"joint {self.joint}: lower_rad {self.lower_rad} must be "
                f"below upper_rad {self.upper_rad}"
            )


def servo_to_joint(cal: JointCalibration, servo_rad: float) -> float:
    """Joint angle (rad, description frame) from the servo's angle (rad, servo frame)."""
    return cal.direction * (servo_rad - cal.zero_offset_rad)


def joint_to_servo(cal: JointCalibration, joint_rad: float) -> float:
    """Servo angle (rad, servo frame) for a joint angle (rad, description frame)."""
    return cal.zero_offset_rad + cal.direction * joint_rad


@dataclass(frozen=True, slots=True)
class FtCalibration:
    """Calibration of a six-axis force/torque sensor.

    Attributes:
        serial: the sensor's serial number (checked against the device at bring-up).
        model: ``"FT300"`` or ``"DynPick"``...
        bias: raw offsets subtracted before the matrix (6 values, sensor units).
        matrix: 6x6 matrix from bias-free raw values to (Fx, Fy, Fz, Tx, Ty, Tz) in N and N·m.
    """

    serial: str
    model: str
    bias: tuple[float, ...]
    matrix: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        if len(self.bias) != 6 or len(self.matrix) != 6 or any(len(r) != 6 for r in self.matrix):
            raise CalibrationError(
                f"F/T sensor {self.serial}: bias must have 6 values and the matrix 6 rows of 6"
            )
        flat = list(self.bias) + [v for r in self.matrix for v in r]
        if not all(math.isfinite(v) for v in flat):
            raise CalibrationError(f"F/T sensor {self.serial}: non-finite calibration value")


def apply_ft_matrix(
    cal: FtCalibration, raw: NDArray[np.float64], out: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``out = matrix @ (raw - bias)``: six raw values to (N, N, N, N·m, N·m, N·m)."""
    np.subtract(raw, cal.bias, out=out)
    out[:] = np.asarray(cal.matrix) @ out
    return out


@dataclass(frozen=True, slots=True)
class RobotCalibration:
    """All calibration of one robot unit (by its id), as one versioned file holds it."""

    robot_id: str
    version: int
    joints: tuple[JointCalibration, ...]
    ft: tuple[FtCalibration, ...]

    def joint(self, name: str) -> JointCalibration:
        """The calibration of joint ``name``.

        Raises:
            CalibrationError: the file has no entry for that joint.
        """
        for j in self.joints:
            if j.joint == name:
                return j
        raise CalibrationError(f"the calibration of {self.robot_id} has no joint {name}")
