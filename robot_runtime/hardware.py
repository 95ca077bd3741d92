"""Hardware configuration: which servo bus and which F/T sensor a body is made of.

``configs/hardware/NAME.toml``::

    [hardware]
    summary = "..."

    [servo_bus]
    kind = "dynamixel"              # or "mitcan"
    port = "/dev/ttyUSB0"           # dynamixel: a pyserial URL
    baud = 1000000
    # mitcan: interface = "slcan" | "socketcan" | "virtual", channel = "...", bitrate = 1000000
    timeout_ms = 20                 # per transaction
    retries = 2
    # mitcan only, all optional: the actuators' firmware ranges and gains (default AK80-9,
    # kp 40, kd 0.8), reply handling, can.Bus options, and per joint overrides:
    # model = "AK60-6"  kp = 30.0  kd = 1.0  max_reply_age_ms = 20  reply_can_id = 0
    # temperature_offset_c = 0.0
    # [servo_bus.ranges]  p_max_rad, v_max_radps, kp_max, kd_max, t_max_nm (over the model)
    # [servo_bus.options] sleep_after_open, tty_baudrate, rtscts, timeout
    # [[servo_bus.actuators]]  joint = "J7"  model = "AK80-64"  (and kp, kd, [ranges])

    [ft_sensor]
    kind = "ft300"                  # or "dynpick"
    port = "/dev/ttyUSB1"
    baud = 19200
    stale_timeout_ms = 200          # a silent stream fails the read after this long

Joints map to servo ids through the robot description (``servo_id``) and the calibration file.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from robot_runtime import registry
from robot_runtime.config import Table, load_toml, resolve
from robot_runtime.ratewatch import FLOOR_FRACTION, LOW_FRACTION

SERVO_BUS_KINDS = ("dynamixel", "mitcan")
FT_KINDS = ("ft300", "dynpick")
CAN_INTERFACES = ("slcan", "socketcan", "virtual", "pcan", "kvaser", "serial")
#: The port (and CAN channel) of an emulated hardware config: a running ``robot-runtime
#: emulate`` gives the real ones (``--emulated PORTS.json``).
EMULATED_PORT = "emulated"


@dataclass(frozen=True, slots=True)
class ServoBusConfig:
    """A servo bus: ``kind``; serial ``port`` (URL) and ``baud`` for Dynamixel; CAN
    ``interface``, ``channel`` and ``bitrate`` for MIT actuators, with ``mit``, what the file
    says of their firmware ranges, gains and replies (a
    :class:`drivers.mitcan.config.MitBusSettings`; ``None`` on Dynamixel); per-transaction
    timeout (ms) and bounded retries."""

    kind: str
    port: str
    baud: int
    interface: str
    channel: str
    bitrate: int
    timeout_ms: float
    retries: int
    mit: Any = None


@dataclass(frozen=True, slots=True)
class FtSensorConfig:
    """The bar's F/T sensor: ``kind``, serial ``port`` (URL), ``baud``, and how long its
    stream may stay silent before a read fails (``stale_timeout_ms``, ms)."""

    kind: str
    port: str
    baud: int
    stale_timeout_ms: float = 200.0


@dataclass(frozen=True, slots=True)
class HardwareConfig:
    """A body's hardware: one servo bus and one F/T sensor; ``rate_floor``: the fraction
    of the control rate below which ``run`` stops (:mod:`robot_runtime.ratewatch`; 0: never)."""

    name: str
    source: str
    servo_bus: ServoBusConfig
    ft_sensor: FtSensorConfig
    rate_floor: float = 0.5

    def with_ports(
        self,
        servo_port: str | None = None,
        can_channel: str | None = None,
        ft_port: str | None = None,
    ) -> HardwareConfig:
        """A copy with other port paths or CAN channel (e.g. an emulator's ptys)."""
        bus = self.servo_bus
        if servo_port is not None:
            bus = replace(bus, port=servo_port)
        if can_channel is not None:
            bus = replace(bus, channel=can_channel)
        ft = self.ft_sensor if ft_port is None else replace(self.ft_sensor, port=ft_port)
        return replace(self, servo_bus=bus, ft_sensor=ft)

    def emulated_placeholders(self) -> list[tuple[str, str]]:
        """``(key, value)`` of every port still :data:`EMULATED_PORT` (the emulator's to
        give), e.g. ``[("servo_bus.port", "emulated")]``."""
        sb = self.servo_bus
        keys = [("servo_bus.port", sb.port)] if sb.kind == "dynamixel" else []
        keys += [("servo_bus.channel", sb.channel)] if sb.kind != "dynamixel" else []
        keys.append(("ft_sensor.port", self.ft_sensor.port))
        return [(k, v) for k, v in keys if v == EMULATED_PORT]


def load_hardware(name_or_path: str) -> HardwareConfig:
    """Load ``configs/hardware/NAME.toml`` (or a path).

    Raises:
        ConfigError: missing, malformed or invalid; the message names file, key and value.
    """
    path = resolve("hardware", name_or_path)
    return parse_hardware(load_toml(path), str(path))


def parse_hardware(root: Table, source: str) -> HardwareConfig:
    """Build a :class:`HardwareConfig` from a parsed TOML table."""
    hw = root.table("hardware", required=False)
    hw.text("summary", "")
    rate_floor = hw.number("rate_floor", FLOOR_FRACTION, lo=0.0)
    if rate_floor >= LOW_FRACTION:
        raise hw.error(
            "rate_floor", rate_floor, f"must be < {LOW_FRACTION:g} (a fraction of the control rate)"
        )
    sb = root.table("servo_bus")
    kind = sb.text("kind", choices=SERVO_BUS_KINDS)
    if kind == "dynamixel":
        port = sb.text("port")
        baud = sb.integer("baud", 1_000_000, lo=9600)
        interface = channel = ""
        bitrate = 0
    else:
        port = ""
        baud = 0
        interface = sb.text("interface", choices=CAN_INTERFACES)
        channel = sb.text("channel")
        bitrate = sb.integer("bitrate", 1_000_000, lo=10_000)
    timeout = sb.number("timeout_ms", 20.0, positive=True, hi=10_000.0)
    retries = sb.integer("retries", 2, lo=0)
    parse_settings = registry.servo_bus_settings(kind)
    mit = parse_settings(sb) if parse_settings is not None else None
    ft = root.table("ft_sensor")
    ft_kind = ft.text("kind", choices=FT_KINDS)
    ft_port = ft.text("port")
    ft_baud = ft.integer("baud", 19200 if ft_kind == "ft300" else 921600, lo=9600)
    ft_stale = ft.number("stale_timeout_ms", 200.0, positive=True, hi=10_000.0)
    root.finish()
    name = source.rsplit("/", 1)[-1].removesuffix(".toml")
    return HardwareConfig(
        name=name,
        source=source,
        servo_bus=ServoBusConfig(
            kind, port, baud, interface, channel, bitrate, timeout, retries, mit
        ),
        ft_sensor=FtSensorConfig(ft_kind, ft_port, ft_baud, ft_stale),
        rate_floor=rate_floor,
    )
