"""MIT ("mini-cheetah") protocol CAN actuators: config, pure codec, HAL servo bus.

* :mod:`drivers.mitcan.config`: per-actuator field ranges, gains and CAN ids, from TOML.
* :mod:`drivers.mitcan.codec`: payload bytes <-> values, exactly as the firmware packs them.
* :mod:`drivers.mitcan.bus`: :class:`MitCanBus`, the HAL :class:`~robot_runtime.hal.ServoBus`
  over any python-can interface (``virtual``, ``slcan``, ``socketcan``...).
"""

from drivers.mitcan.bus import MitCanBus, MitCanStats
from drivers.mitcan.config import (
    PRESETS,
    MitActuator,
    MitCanConfig,
    MitRanges,
    load_mitcan_config,
    parse_mitcan_config,
)

__all__ = [
    "PRESETS",
    "MitActuator",
    "MitCanBus",
    "MitCanConfig",
    "MitCanStats",
    "MitRanges",
    "load_mitcan_config",
    "parse_mitcan_config",
]
