"""Calibration: per-unit data that turns servo angles into joint angles and sensor counts into
newtons, applied only at the HAL boundary (inside the drivers).

:mod:`calib.model` holds the frozen dataclasses and the pure conversions; :mod:`calib.fileio`
(when present) the versioned TOML file format; :mod:`calib.procedures` the procedures.
"""

from calib.model import (
    CalibrationError,
    FtCalibration,
    JointCalibration,
    RobotCalibration,
    apply_ft_matrix,
    joint_to_servo,
    servo_to_joint,
)

__all__ = [
    "CalibrationError",
    "FtCalibration",
    "JointCalibration",
    "RobotCalibration",
    "apply_ft_matrix",
    "joint_to_servo",
    "servo_to_joint",
]
