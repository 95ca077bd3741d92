"""Configuration of an MIT-protocol CAN actuator bus: per-actuator ranges, gains, CAN ids.

The MIT ("mini-cheetah") protocol packs every value as a fixed-point integer over a range that
is a *firmware* setting of each actuator (README of the protocols, section 2.2): position
``±P_MAX`` (rad), velocity ``±V_MAX`` (rad/s), gains ``0..KP_MAX`` (N·m/rad) and ``0..KD_MAX``
(N·m·s/rad), torque ``±T_MAX`` (N·m).  Host and actuator must agree on them or every value is
scaled wrongly, so they are per-actuator configuration (:class:`MitRanges`), with the typical
CubeMars AK figures as named presets (:data:`PRESETS`, unverified: check the firmware).

TOML layout read by :func:`parse_mitcan_config` (the ``[mitcan]`` table of a hardware file)::

    [mitcan]
    interface = "slcan"            # any python-can interface: virtual, slcan, socketcan, ...
    channel = "/dev/ttyACM0"
    bitrate = 1000000              # bit/s; 0 = leave the adapter's setting alone
    reply_timeout_ms = 10.0        # wait for the replies of one batch of frames
    retries = 2                    # re-sends of the frames still unanswered
    max_reply_age_ms = 20.0        # a read older than this polls the bus
    reply_can_id = 0               # arbitration id of the replies; absent = any
    temperature_offset_c = 0.0     # added to the reply's temperature byte
    model = "AK80-9"               # preset ranges for every actuator (optional)
    kp = 40.0                      # N·m/rad, default of every actuator
    kd = 0.8                       # N·m·s/rad
    [mitcan.ranges]                # overrides of the preset (optional; all five without one)
    t_max_nm = 18.0
    [mitcan.options]               # keyword arguments of can.Bus (optional; BUS_OPTIONS)
    sleep_after_open = 0.0
    [[mitcan.actuators]]
    joint = "J1"
    can_id = 1
    # model, kp, kd and [mitcan.actuators.ranges] may override the defaults per actuator

Errors are :class:`~robot_runtime.errors.ConfigError` naming the file, the key and the value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path

from robot_runtime.config import Table, load_toml
from robot_runtime.errors import ConfigError

#: Largest CAN id an MIT actuator may have: the reply carries it in one byte (byte 0).
MAX_CAN_ID = 0xFF
#: Highest standard (11-bit) arbitration id.
MAX_ARBITRATION_ID = 0x7FF

OptionValue = str | int | float | bool

#: Keyword arguments of ``can.Bus`` a ``[mitcan.options]`` table may give, with their type
#: (``sleep_after_open``, ``tty_baudrate``, ``rtscts`` and ``timeout`` are slcan's).
BUS_OPTIONS: Mapping[str, type] = {
    "sleep_after_open": float,
    "tty_baudrate": int,
    "rtscts": bool,
    "timeout": float,
    "receive_own_messages": bool,
}


@dataclass(frozen=True, slots=True)
class MitRanges:
    """Ranges of the packed fields of one actuator (its firmware configuration).

    Attributes:
        p_max_rad: position spans ``[-p_max_rad, p_max_rad]`` (rad, actuator frame).
        v_max_radps: velocity spans ``[-v_max_radps, v_max_radps]`` (rad/s).
        kp_max: position gain spans ``[0, kp_max]`` (N·m/rad).
        kd_max: velocity gain spans ``[0, kd_max]`` (N·m·s/rad).
        t_max_nm: torque (feed-forward and reply) spans ``[-t_max_nm, t_max_nm]`` (N·m); also
            the figure ``load_ratio`` is a fraction of.

    Raises:
        ValueError: a range is not finite and > 0.
    """

    p_max_rad: float
    v_max_radps: float
    kp_max: float
    kd_max: float
    t_max_nm: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"MIT range {f.name} must be finite and > 0, got {value!r}")


#: Ranges of the CubeMars AK actuators as the TMotorCANControl client uses them (README 2.2,
#: tagged unverified: the ranges are firmware-specific).
PRESETS: Mapping[str, MitRanges] = {
    "AK10-9": MitRanges(12.5, 50.0, 500.0, 5.0, 65.0),
    "AK60-6": MitRanges(12.5, 50.0, 500.0, 5.0, 15.0),
    "AK70-10": MitRanges(12.5, 50.0, 500.0, 5.0, 25.0),
    "AK80-6": MitRanges(12.5, 76.0, 500.0, 5.0, 12.0),
    "AK80-9": MitRanges(12.5, 50.0, 500.0, 5.0, 18.0),
    "AK80-64": MitRanges(12.5, 8.0, 500.0, 5.0, 144.0),
}

_RANGE_KEYS = tuple(f.name for f in fields(MitRanges))
#: What an MIT bus is when its configuration says nothing of its actuators.
DEFAULT_MODEL = "AK80-9"
#: Gains sent with every command when none are given (N·m/rad, N·m·s/rad).
DEFAULT_KP, DEFAULT_KD = 40.0, 0.8


@dataclass(frozen=True, slots=True)
class MitActuator:
    """One actuator on the bus.

    Attributes:
        joint: the joint it drives (a name of the robot description).
        can_id: its CAN id, 1..255 (commands go to this arbitration id; byte 0 of its
            replies carries it).
        ranges: its firmware's field ranges.
        kp: position gain sent with every command (N·m/rad), within ``0..ranges.kp_max``.
        kd: velocity gain sent with every command (N·m·s/rad), within ``0..ranges.kd_max``.

    Raises:
        ValueError: an id or a gain out of range.
    """

    joint: str
    can_id: int
    ranges: MitRanges
    kp: float
    kd: float

    def __post_init__(self) -> None:
        if not 1 <= self.can_id <= MAX_CAN_ID:
            raise ValueError(
                f"joint {self.joint}: CAN id must be 1..{MAX_CAN_ID}, got {self.can_id}"
            )
        if not (math.isfinite(self.kp) and 0.0 <= self.kp <= self.ranges.kp_max):
            raise ValueError(
                f"joint {self.joint}: kp must be in 0..{self.ranges.kp_max}, got {self.kp}"
            )
        if not (math.isfinite(self.kd) and 0.0 <= self.kd <= self.ranges.kd_max):
            raise ValueError(
                f"joint {self.joint}: kd must be in 0..{self.ranges.kd_max}, got {self.kd}"
            )


@dataclass(frozen=True, slots=True)
class MitCanConfig:
    """Everything :class:`~drivers.mitcan.bus.MitCanBus` needs.

    Attributes:
        interface: python-can interface name (``"virtual"``, ``"slcan"``, ``"socketcan"``...).
        channel: its channel (``"bus0"``, ``"/dev/ttyACM0"``, ``"can0"``...).
        actuators: the actuators, in the joint order of the bus's arrays.
        bitrate: CAN bit rate (bit/s) given to the interface; ``None`` leaves it alone.
        reply_timeout_ms: how long to wait for the replies of one batch of frames.
        retries: how many times frames still unanswered are sent again (0: never).
        max_reply_age_ms: a read returns the replies of the last write if they are unread
            and younger than this; otherwise it polls the bus.
        reply_can_id: arbitration id the actuators answer on; ``None`` accepts any (replies
            are matched by byte 0 anyway).
        temperature_offset_c: added to the temperature byte of 8-byte replies (°C).
        options: extra keyword arguments of ``can.Bus`` (e.g. ``sleep_after_open`` of slcan).

    Raises:
        ValueError: duplicate joints or CAN ids, no actuator, or a bad timing figure.
    """

    interface: str
    channel: str
    actuators: tuple[MitActuator, ...]
    bitrate: int | None = 1_000_000
    reply_timeout_ms: float = 10.0
    retries: int = 2
    max_reply_age_ms: float = 20.0
    reply_can_id: int | None = None
    temperature_offset_c: float = 0.0
    options: tuple[tuple[str, OptionValue], ...] = ()

    def __post_init__(self) -> None:
        if not self.interface or not self.channel:
            raise ValueError("an MIT CAN bus needs an interface and a channel")
        if not self.actuators:
            raise ValueError(f"MIT CAN bus {self.channel}: no actuator")
        joints = [a.joint for a in self.actuators]
        ids = [a.can_id for a in self.actuators]
        for label, values in (
            ("joint", [str(j) for j in joints]),
            ("CAN id", [str(i) for i in ids]),
        ):
            dup = sorted({v for v in values if values.count(v) > 1})
            if dup:
                raise ValueError(f"MIT CAN bus {self.channel}: duplicate {label} {', '.join(dup)}")
        if not (math.isfinite(self.reply_timeout_ms) and self.reply_timeout_ms > 0.0):
            raise ValueError(f"reply_timeout_ms must be > 0, got {self.reply_timeout_ms}")
        if not (math.isfinite(self.max_reply_age_ms) and self.max_reply_age_ms >= 0.0):
            raise ValueError(f"max_reply_age_ms must be >= 0, got {self.max_reply_age_ms}")
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")
        if self.reply_can_id is not None and not 0 <= self.reply_can_id <= MAX_ARBITRATION_ID:
            raise ValueError(f"reply_can_id must be 0..0x7FF, got {self.reply_can_id}")
        if self.reply_can_id is not None and self.reply_can_id in ids:
            raise ValueError(f"reply_can_id {self.reply_can_id} is also an actuator's CAN id")

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The joints of the bus, in the order of its arrays."""
        return tuple(a.joint for a in self.actuators)

    @classmethod
    def for_joints(
        cls,
        interface: str,
        channel: str,
        can_ids: Mapping[str, int],
        *,
        ranges: MitRanges | None = None,
        kp: float = DEFAULT_KP,
        kd: float = DEFAULT_KD,
        bitrate: int | None = 1_000_000,
        reply_timeout_ms: float = 10.0,
        retries: int = 2,
        max_reply_age_ms: float = 20.0,
        reply_can_id: int | None = None,
        temperature_offset_c: float = 0.0,
        options: tuple[tuple[str, OptionValue], ...] = (),
    ) -> MitCanConfig:
        """A config with the same ranges (default AK80-9) and gains on every actuator.

        ``can_ids`` maps joint -> CAN id, in the bus's joint order (e.g. built from the robot
        description's ``servo_id``); the other arguments are the fields of this class.
        """
        r = PRESETS[DEFAULT_MODEL] if ranges is None else ranges
        return cls(
            interface,
            channel,
            tuple(MitActuator(j, i, r, kp, kd) for j, i in can_ids.items()),
            bitrate=bitrate,
            reply_timeout_ms=reply_timeout_ms,
            retries=retries,
            max_reply_age_ms=max_reply_age_ms,
            reply_can_id=reply_can_id,
            temperature_offset_c=temperature_offset_c,
            options=options,
        )


def _ranges(t: Table, base: MitRanges | None, what: str) -> MitRanges:
    """Ranges from ``t.ranges`` over ``base`` (a preset or the bus default)."""
    if not t.has("ranges"):
        if base is None:
            raise t.error("ranges", None, f"missing: give {what} a model or a ranges table")
        return base
    rt = t.table("ranges")
    values: dict[str, float] = {}
    for key in _RANGE_KEYS:
        if base is None or rt.has(key):
            values[key] = rt.number(key, positive=True)
        else:
            values[key] = float(getattr(base, key))
    return MitRanges(**values)


def _preset(t: Table, default: MitRanges | None) -> MitRanges | None:
    if not t.has("model"):
        return default
    return PRESETS[t.text("model", choices=tuple(PRESETS))]


def _gain(t: Table, key: str, default: float | None, hi: float, where: str) -> float:
    if default is None and not t.has(key):
        raise t.error(key, None, f"missing (required here or in {where})")
    return t.number(key, default, nonnegative=True, hi=hi)


@dataclass(frozen=True, slots=True)
class _BusKeys:
    """The keys a ``[mitcan]`` table and a hardware file's MIT ``[servo_bus]`` share."""

    ranges: MitRanges | None
    kp: float | None
    kd: float | None
    max_reply_age_ms: float
    reply_can_id: int | None
    temperature_offset_c: float
    options: tuple[tuple[str, OptionValue], ...]


def _bus_keys(t: Table) -> _BusKeys:
    max_age = t.number("max_reply_age_ms", 20.0, nonnegative=True)
    reply_id: int | None = None
    if t.has("reply_can_id"):
        reply_id = t.integer("reply_can_id", lo=0)
        if reply_id > MAX_ARBITRATION_ID:
            raise t.error("reply_can_id", reply_id, "must be a standard id (0..0x7FF)")
    offset = t.number("temperature_offset_c", 0.0)
    default_ranges = _preset(t, None)
    if t.has("ranges"):
        default_ranges = _ranges(t, default_ranges, "the bus")
    kp_max = math.inf if default_ranges is None else default_ranges.kp_max
    kd_max = math.inf if default_ranges is None else default_ranges.kd_max
    kp = t.number("kp", nonnegative=True, hi=kp_max) if t.has("kp") else None
    kd = t.number("kd", nonnegative=True, hi=kd_max) if t.has("kd") else None
    options: list[tuple[str, OptionValue]] = []
    if t.has("options"):
        ot = t.table("options")  # keys not listed in BUS_OPTIONS are left for finish()
        for key, kind in BUS_OPTIONS.items():
            if not ot.has(key):
                continue
            if kind is bool:
                options.append((key, ot.flag(key)))
            elif kind is int:
                options.append((key, ot.integer(key, lo=0)))
            else:
                options.append((key, ot.number(key, nonnegative=True)))
    return _BusKeys(default_ranges, kp, kd, max_age, reply_id, offset, tuple(options))


def _actuator_keys(
    at: Table, keys: _BusKeys, joint: str, where: str
) -> tuple[MitRanges, float, float]:
    """An actuator table's ranges and gains over the bus's defaults."""
    ranges = _ranges(at, _preset(at, keys.ranges), f"joint {joint}")
    kp = _gain(at, "kp", keys.kp, ranges.kp_max, where)
    kd = _gain(at, "kd", keys.kd, ranges.kd_max, where)
    return ranges, kp, kd


def parse_mitcan_config(t: Table) -> MitCanConfig:
    """Build a :class:`MitCanConfig` from the ``[mitcan]`` table (layout in the module
    docstring).  Does not call :meth:`~robot_runtime.config.Table.finish`: the owner of the
    file does.

    Raises:
        ConfigError: a key missing, of the wrong type or out of range, an unknown preset,
            a duplicate joint or CAN id; the message names the file, key and value.
    """
    import can  # python-can's list of interface names; imported here to keep it optional

    interface = t.text("interface")
    if interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise t.error("interface", interface, f"unknown python-can interface; known: {known}")
    channel = t.text("channel")
    if not channel:
        raise t.error("channel", channel, "must not be empty")
    bitrate_raw = t.integer("bitrate", 1_000_000, lo=0)
    timeout = t.number("reply_timeout_ms", 10.0, positive=True)
    retries = t.integer("retries", 2, lo=0)
    keys = _bus_keys(t)
    actuators: list[MitActuator] = []
    joints: dict[str, int] = {}
    ids: dict[int, str] = {}
    for at in t.tables("actuators"):
        joint = at.text("joint")
        if joint in joints:
            raise at.error("joint", joint, "duplicate joint")
        can_id = at.integer("can_id", lo=1)
        if can_id > MAX_CAN_ID:
            raise at.error("can_id", can_id, f"must be <= {MAX_CAN_ID} (the reply's byte 0)")
        if can_id in ids:
            raise at.error("can_id", can_id, f"duplicate CAN id (joint {ids[can_id]})")
        if can_id == keys.reply_can_id:
            raise at.error("can_id", can_id, "equals mitcan.reply_can_id")
        ranges, a_kp, a_kd = _actuator_keys(at, keys, joint, "[mitcan]")
        joints[joint] = can_id
        ids[can_id] = joint
        actuators.append(MitActuator(joint, can_id, ranges, a_kp, a_kd))
    if not actuators:
        raise t.error("actuators", None, "no actuator is listed")
    return MitCanConfig(
        interface=interface,
        channel=channel,
        actuators=tuple(actuators),
        bitrate=bitrate_raw or None,
        reply_timeout_ms=timeout,
        retries=retries,
        max_reply_age_ms=keys.max_reply_age_ms,
        reply_can_id=keys.reply_can_id,
        temperature_offset_c=keys.temperature_offset_c,
        options=keys.options,
    )


@dataclass(frozen=True, slots=True)
class MitBusSettings:
    """What a hardware file's MIT ``[servo_bus]`` says beyond interface, channel, bit rate,
    timeout and retries: the actuators' firmware ranges and gains (a bus default, and per
    joint overrides), reply handling and ``can.Bus`` options.  The CAN ids come from the
    calibration (or the description's ``servo_id``), not from here.

    Attributes:
        ranges, kp, kd: every actuator's, unless ``joints`` says otherwise.
        joints: ``(joint, ranges, kp, kd)`` of the actuators listed in
            ``[[servo_bus.actuators]]``.
        max_reply_age_ms, reply_can_id, temperature_offset_c, options: as in
            :class:`MitCanConfig`.
        source: the file and table they came from (for messages).
    """

    ranges: MitRanges = PRESETS[DEFAULT_MODEL]
    kp: float = DEFAULT_KP
    kd: float = DEFAULT_KD
    joints: tuple[tuple[str, MitRanges, float, float], ...] = ()
    max_reply_age_ms: float = 20.0
    reply_can_id: int | None = None
    temperature_offset_c: float = 0.0
    options: tuple[tuple[str, OptionValue], ...] = ()
    source: str = "<defaults>"

    def of(self, joint: str) -> tuple[MitRanges, float, float]:
        """The ranges, kp and kd of ``joint``'s actuator."""
        for name, ranges, kp, kd in self.joints:
            if name == joint:
                return ranges, kp, kd
        return self.ranges, self.kp, self.kd

    def config(
        self,
        interface: str,
        channel: str,
        can_ids: Mapping[str, int],
        *,
        bitrate: int | None,
        reply_timeout_ms: float,
        retries: int,
    ) -> MitCanConfig:
        """The bus's :class:`MitCanConfig`; ``can_ids`` maps joint -> CAN id, in the bus's
        joint order.

        Raises:
            ConfigError: a joint of ``joints`` is not on the bus, or the bus refuses the
                settings (as :class:`MitCanConfig` and :class:`MitActuator` do).
        """
        unknown = sorted({name for name, *_ in self.joints} - set(can_ids))
        if unknown:
            raise ConfigError(
                self.source,
                "servo_bus.actuators",
                ", ".join(unknown),
                f"not a joint of this bus (its joints: {', '.join(can_ids)})",
            )
        try:
            return MitCanConfig(
                interface,
                channel,
                tuple(MitActuator(j, i, *self.of(j)) for j, i in can_ids.items()),
                bitrate=bitrate,
                reply_timeout_ms=reply_timeout_ms,
                retries=retries,
                max_reply_age_ms=self.max_reply_age_ms,
                reply_can_id=self.reply_can_id,
                temperature_offset_c=self.temperature_offset_c,
                options=self.options,
            )
        except ValueError as exc:
            raise ConfigError(self.source, "servo_bus", None, str(exc)) from None


def parse_bus_settings(t: Table) -> MitBusSettings:
    """The MIT keys of a hardware file's ``[servo_bus]`` (``model``, ``kp``, ``kd``,
    ``[servo_bus.ranges]``, ``max_reply_age_ms``, ``reply_can_id``, ``temperature_offset_c``,
    ``[servo_bus.options]``, and ``[[servo_bus.actuators]]`` of ``joint`` with its own
    ``model``, ``kp``, ``kd`` or ``[ranges]``).  Without a model or ranges the actuators are
    AK80-9s; without gains, kp 40 and kd 0.8.  Does not call ``finish``.

    Raises:
        ConfigError: a key of the wrong type or out of range, an unknown model, a joint
            listed twice; the message names the file, key and value.
    """
    keys = _bus_keys(t)
    ranges = keys.ranges or PRESETS[DEFAULT_MODEL]
    kp = DEFAULT_KP if keys.kp is None else keys.kp
    kd = DEFAULT_KD if keys.kd is None else keys.kd
    if kp > ranges.kp_max or kd > ranges.kd_max:
        raise t.error("kp", kp, f"the default gains exceed the ranges ({ranges})")
    defaults = _BusKeys(ranges, kp, kd, 0.0, None, 0.0, ())
    joints: list[tuple[str, MitRanges, float, float]] = []
    for at in t.tables("actuators") if t.has("actuators") else ():
        joint = at.text("joint")
        if any(joint == name for name, *_ in joints):
            raise at.error("joint", joint, "listed twice")
        joints.append((joint, *_actuator_keys(at, defaults, joint, "[servo_bus]")))
    return MitBusSettings(
        ranges,
        kp,
        kd,
        tuple(joints),
        keys.max_reply_age_ms,
        keys.reply_can_id,
        keys.temperature_offset_c,
        keys.options,
        t.path,
    )


def load_mitcan_config(path: Path) -> MitCanConfig:
    """Read the ``[mitcan]`` table of a TOML file (unknown keys are errors).

    Raises:
        ConfigError: the file cannot be read, or as :func:`parse_mitcan_config`.
    """
    root = load_toml(path)
    config = parse_mitcan_config(root.table("mitcan"))
    root.finish()
    return config
