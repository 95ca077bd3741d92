"""ROBOTIS Dynamixel X-series servos over Protocol 2.0.

* :mod:`drivers.dynamixel.tables`: control tables and units as data.
* :mod:`drivers.dynamixel.codec`: pure packet building and parsing (no I/O).
* :mod:`drivers.dynamixel.bus`: :class:`DynamixelBus`, the HAL servo bus on a serial port, and
  :func:`scan`.
"""

from drivers.dynamixel.bus import BusStats, DynamixelBus, FoundServo, scan

__all__ = ["BusStats", "DynamixelBus", "FoundServo", "scan"]
