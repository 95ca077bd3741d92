"""Calibration: per-unit data that turns servo angles into joint angles and sensor counts into
newtons, applied only at the HAL boundary (inside the drivers).

:mod:`calib.model` holds the frozen dataclasses and the pure conversions; :mod:`calib.fileio`
the versioned TOML file format (load, validate, atomic save with backups);
:mod:`calib.procedures` the procedures (zero capture, range sweep, F/T tare, verify,
per-joint recalibration), written against the HAL only.  See ``docs/calibration.md``.
"""

from calib.fileio import (
    FORMAT_VERSION,
    CalibrationFileError,
    SaveResult,
    format_calibration,
    list_backups,
    load_calibration,
    parse_calibration,
    resolve_calibration,
    save_calibration,
    validate_calibration,
)
from calib.model import (
    IDENTITY_6,
    CalibrationError,
    FtCalibration,
    JointCalibration,
    RobotCalibration,
    apply_ft_matrix,
    calibration_from_description,
    joint_to_servo,
    servo_to_joint,
    wrench_to_ft_raw,
)
from calib.procedures import (
    CalibrationAbortedError,
    JointCheck,
    Progress,
    ServoScanner,
    VerifyReport,
    calibrate_ft,
    capture_zero,
    recalibrate_joint,
    sweep_ranges,
    verify,
)

__all__ = [
    "FORMAT_VERSION",
    "IDENTITY_6",
    "CalibrationAbortedError",
    "CalibrationError",
    "CalibrationFileError",
    "FtCalibration",
    "JointCalibration",
    "JointCheck",
    "Progress",
    "RobotCalibration",
    "SaveResult",
    "ServoScanner",
    "VerifyReport",
    "apply_ft_matrix",
    "calibrate_ft",
    "calibration_from_description",
    "capture_zero",
    "format_calibration",
    "joint_to_servo",
    "list_backups",
    "load_calibration",
    "parse_calibration",
    "recalibrate_joint",
    "resolve_calibration",
    "save_calibration",
    "servo_to_joint",
    "sweep_ranges",
    "validate_calibration",
    "verify",
    "wrench_to_ft_raw",
]
