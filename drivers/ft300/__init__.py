"""Robotiq FT 300 six-axis force/torque sensor: Modbus RTU set-up and the 100 Hz stream.

:mod:`drivers.ft300.codec` is the pure protocol (CRC, framing, register map, stream parser);
:class:`Ft300Sensor` is the HAL sensor on a serial port.
"""

from drivers.ft300.sensor import Ft300Sensor

__all__ = ["Ft300Sensor"]
