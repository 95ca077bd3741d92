"""Driver factories with one signature per device kind, for :mod:`robot_runtime.registry`.

``open_<kind>_bus(config, description, calibration) -> ServoBus`` and
``open_<kind>_sensor(config, calibration) -> ForceTorqueSensor``: the registry finds them by the
``kind`` of a hardware config (``configs/hardware/*.toml``).  Adding a device family is its own
folder here plus one line in the registry.
"""

from __future__ import annotations

from calib.model import FtCalibration, RobotCalibration
from robot_runtime.description import RobotDescription
from robot_runtime.hal import ForceTorqueSensor, ServoBus
from robot_runtime.hardware import FtSensorConfig, ServoBusConfig


def _ft_calibration(calibration: RobotCalibration | None, model: str) -> FtCalibration | None:
    if calibration is None:
        return None
    for ft in calibration.ft:
        if ft.model.lower().replace(" ", "") == model:
            return ft
    return None


def open_dynamixel_bus(
    config: ServoBusConfig, description: RobotDescription, calibration: RobotCalibration | None
) -> ServoBus:
    """A Dynamixel Protocol 2.0 bus on ``config.port`` (a pyserial URL) at ``config.baud``."""
    from drivers.dynamixel.bus import DynamixelBus

    return DynamixelBus(
        config.port,
        description,
        calibration=calibration,
        baud=config.baud,
        timeout_s=config.timeout_ms / 1000.0,
        retries=config.retries,
    )


def open_mitcan_bus(
    config: ServoBusConfig, description: RobotDescription, calibration: RobotCalibration | None
) -> ServoBus:
    """MIT-protocol actuators on a python-can ``config.interface``/``config.channel``; CAN ids
    from the calibration, else from the description's ``servo_id``; ranges and gains from
    ``config.mit`` (the hardware file).

    Raises:
        ConfigError: the hardware file names a joint that is not on the bus, or a gain
            outside its actuator's range.
    """
    from drivers.mitcan.bus import MitCanBus
    from drivers.mitcan.config import MitBusSettings

    if calibration is not None:
        ids = {j.joint: j.servo_id for j in calibration.joints}
    else:
        ids = {j.name: j.servo_id for j in description.joints if j.servo_id is not None}
    settings = config.mit or MitBusSettings()
    cfg = settings.config(
        config.interface,
        config.channel,
        ids,
        bitrate=config.bitrate,
        reply_timeout_ms=config.timeout_ms,
        retries=config.retries,
    )
    return MitCanBus(cfg, calibration=None if calibration is None else calibration.joints)


def open_ft300_sensor(
    config: FtSensorConfig, calibration: RobotCalibration | None
) -> ForceTorqueSensor:
    """A Robotiq FT 300 on ``config.port``."""
    from drivers.ft300.sensor import Ft300Sensor

    cal = _ft_calibration(calibration, "ft300")
    return Ft300Sensor(
        config.port,
        baud=config.baud,
        calibration=cal,
        stale_timeout_s=config.stale_timeout_ms * 1e-3,
    )


def open_dynpick_sensor(
    config: FtSensorConfig, calibration: RobotCalibration | None
) -> ForceTorqueSensor:
    """A Wacoh DynPick on ``config.port``."""
    from drivers.dynpick.sensor import DynPickSensor

    cal = _ft_calibration(calibration, "dynpick")
    return DynPickSensor(
        config.port,
        baud=config.baud,
        calibration=cal,
        stale_timeout_s=config.stale_timeout_ms * 1e-3,
    )
