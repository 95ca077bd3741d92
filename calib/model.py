"""Calibration data and its pure conversions.

A servo reports an angle in its own frame (``servo_rad``: the driver turns ticks or packed
integers into radians with the model's resolution and centre).  The joint angle of the robot
description is ``direction * (servo_rad - zero_offset_rad)``: ``zero_offset_rad`` is the servo
angle at the joint's zero pose, ``direction`` +1 or -1 says whether the servo turns with the
joint's axis.  Errors name the joint.

A force/torque sensor's driver turns its raw values (sensor units) into a wrench with
:func:`apply_ft_matrix`; :func:`wrench_to_ft_raw` is its inverse (what raw values a wrench
read through a calibration came from), used by the tare procedure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from datetime import datetime

import numpy as np
from numpy.typing import NDArray

from robot_runtime.description import RobotDescription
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
        if not self.joint:
            raise CalibrationError("a joint calibration needs a joint name")
        if isinstance(self.servo_id, bool) or self.servo_id < 0:
            raise CalibrationError(
                f"joint {self.joint}: servo_id must be an integer >= 0, got {self.servo_id!r}"
            )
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


def wrench_to_ft_raw(
    cal: FtCalibration, wrench: NDArray[np.float64], out: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Inverse of :func:`apply_ft_matrix`: ``out = bias + matrix⁻¹ @ wrench``, the raw values
    (sensor units) a wrench (N, N, N, N·m, N·m, N·m) was computed from.

    Raises:
        CalibrationError: the matrix is singular (the message names the sensor).
    """
    try:
        solved = np.linalg.solve(np.asarray(cal.matrix, dtype=np.float64), wrench)
    except np.linalg.LinAlgError as exc:
        raise CalibrationError(f"F/T sensor {cal.serial}: the matrix is singular") from exc
    np.add(solved, cal.bias, out=out)
    return out


#: The 6x6 identity, the matrix of a sensor whose raw values already are N and N·m.
IDENTITY_6 = tuple(tuple(1.0 if r == c else 0.0 for c in range(6)) for r in range(6))


@dataclass(frozen=True, slots=True)
class RobotCalibration:
    """All calibration of one robot unit (by its id), as one versioned file holds it.

    Attributes:
        robot_id: the unit (one physical robot, or one simulated one), e.g. ``"small14-sim"``.
        version: the file format version it was read from or will be written as
            (:data:`calib.fileio.FORMAT_VERSION`).
        joints: one entry per joint.
        ft: one entry per force/torque sensor (possibly none).
        robot: name of the robot description it calibrates (``""``: not said).
        created: when the calibration was made (timezone-aware); ``None`` for one changed by
            a procedure and not saved yet (:func:`calib.fileio.save_calibration` stamps it).

    Uniqueness of joints and ids and agreement with a description are checked by
    :mod:`calib.fileio` when the calibration is loaded or saved.
    """

    robot_id: str
    version: int
    joints: tuple[JointCalibration, ...]
    ft: tuple[FtCalibration, ...]
    robot: str = ""
    created: datetime | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in file order."""
        return tuple(j.joint for j in self.joints)

    def joint(self, name: str) -> JointCalibration:
        """The calibration of joint ``name``.

        Raises:
            CalibrationError: the file has no entry for that joint.
        """
        for j in self.joints:
            if j.joint == name:
                return j
        raise CalibrationError(f"the calibration of {self.robot_id} has no joint {name}")

    def ft_sensor(self, serial: str) -> FtCalibration:
        """The calibration of the F/T sensor with this serial number.

        Raises:
            CalibrationError: the file has no entry for that sensor.
        """
        for f in self.ft:
            if f.serial == serial:
                return f
        raise CalibrationError(f"the calibration of {self.robot_id} has no F/T sensor {serial}")

    def with_joint(self, cal: JointCalibration) -> RobotCalibration:
        """A copy in which the entry of ``cal.joint`` is replaced by ``cal`` (same place);
        ``created`` becomes ``None`` (changed, not saved yet).

        Raises:
            CalibrationError: there is no entry for that joint.
        """
        self.joint(cal.joint)
        joints = tuple(cal if j.joint == cal.joint else j for j in self.joints)
        return replace(self, joints=joints, created=None)

    def with_ft(self, cal: FtCalibration) -> RobotCalibration:
        """A copy in which the entry of sensor ``cal.serial`` is replaced by ``cal``;
        ``created`` becomes ``None``.

        Raises:
            CalibrationError: there is no entry for that sensor.
        """
        self.ft_sensor(cal.serial)
        ft = tuple(cal if f.serial == cal.serial else f for f in self.ft)
        return replace(self, ft=ft, created=None)


def calibration_from_description(
    description: RobotDescription,
    robot_id: str,
    *,
    bus: str = "servo",
    model: str | None = None,
    ft: tuple[FtCalibration, ...] = (),
    version: int = 1,
    created: datetime | None = None,
) -> RobotCalibration:
    """The calibration of a unit whose servo frame is the joint frame: direction +1, zero
    offset 0, range the description's limits, servo ids the description's (a simulated robot,
    or the starting point of a real one's calibration).

    Args:
        description: the robot description.
        robot_id: the unit's id.
        bus: name of the bus every joint is on.
        model: servo model of every joint (default: the description's ``[servo]`` model).
        ft: the F/T sensors' calibrations.
        version: file format version.
        created: creation time (``None``: stamped when saved).

    Raises:
        CalibrationError: a joint has no ``servo_id`` in the description, or no model is
            given and the description has no ``[servo]`` table.
    """
    servo_model = model
    if servo_model is None and description.servo is not None:
        servo_model = description.servo.model
    if not servo_model:
        raise CalibrationError(
            f"{description.name}: no servo model given and the description has no [servo] table"
        )
    joints: list[JointCalibration] = []
    for j in description.joints:
        if j.servo_id is None:
            raise CalibrationError(
                f"joint {j.name}: the description {description.name} gives no servo_id"
            )
        joints.append(
            JointCalibration(j.name, bus, j.servo_id, servo_model, 1, 0.0, j.lower_rad, j.upper_rad)
        )
    return RobotCalibration(robot_id, version, tuple(joints), ft, description.name, created)
