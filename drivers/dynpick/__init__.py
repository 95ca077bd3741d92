"""Wacoh-tech DynPick six-axis force/torque sensor over its ASCII serial protocol.

:mod:`drivers.dynpick.codec` is the pure protocol (requests, record and sensitivity parsing);
:class:`DynPickSensor` is the HAL sensor on a serial port.
"""

from drivers.dynpick.sensor import DynPickSensor

__all__ = ["DynPickSensor"]
