"""Dynamixel X-series control tables (Protocol 2.0) as data.

One :class:`ModelSpec` per supported model: its model number, its control table (a mapping of
item name to :class:`ControlItem`: address, size, access, EEPROM/RAM area, signedness, range,
factory default, unit) and the figures the driver needs to turn register values into SI
(:attr:`ModelSpec.units`).  Nothing here does I/O; the codec and the bus read these tables.

Sources: the ROBOTIS e-manual pages of the XL330-M288, XL430-W250 and XM430-W350 as restated
in ``protocols/README.md`` section 1.8.  Figures marked [U] there (stall torque, torque
constant) are nominal catalogue values: a robot description's ``[servo]`` table overrides them.

Notes on the models:

* The XL430-W250 has no current sensing: address 126 is Present *Load* in 0.1 % of the
  maximum torque, it has no Current Limit (38) and no Goal Current (102), and no operating
  modes 0 (current) and 5 (current-based position).
* The XL330-M288 has PWM Slope (62) and only 20 indirect items (168-206 / 208-227).
* The XM430-W350 of older firmware has an Acceleration Limit at 40; it is left out (newer
  firmware follows the XL430 layout, Startup Configuration included).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType


class Access(enum.Enum):
    """Who may write an item."""

    R = "R"
    RW = "RW"


class Area(enum.Enum):
    """EEPROM items (addresses 0-63) are writable only while Torque Enable is 0."""

    EEPROM = "EEPROM"
    RAM = "RAM"


@dataclass(frozen=True, slots=True)
class ControlItem:
    """One item of a control table.

    Attributes:
        name: item name, e.g. ``"goal_position"``.
        address: first byte's address.
        size: bytes (1, 2 or 4), little-endian on the wire.
        access: read-only or read-write.
        area: EEPROM or RAM.
        signed: two's complement when True.
        lo, hi: the accepted range of a write (register units); for read-only items the
            range of the reported value where known.
        default: factory value (``None``: measured, not a setting).
        unit: what one count means, in words (``"0.229 rpm"``).
        si_per_unit: SI value of one count (rad, rad/s, A, V, degC, s...); NaN when the count
            has no physical unit (ids, flags, modes).
    """

    name: str
    address: int
    size: int
    access: Access
    area: Area
    signed: bool
    lo: int
    hi: int
    default: int | None
    unit: str = ""
    si_per_unit: float = math.nan

    @property
    def end(self) -> int:
        """One past the last byte's address."""
        return self.address + self.size


@dataclass(frozen=True, slots=True)
class Units:
    """SI conversions of a model's status registers.

    Attributes:
        ticks_per_rev: position pulses per revolution.
        centre_ticks: the pulse taken as 0 rad (the SDK's convention: 2048).
        velocity_radps: rad/s per Present Velocity count (0.229 rpm).
        current_a: A per Present Current count, or NaN when address 126 is Present Load.
        load_ratio: fraction of maximum torque per Present Load count, or NaN (current model).
        voltage_v: V per Present Input Voltage count.
        temperature_c: degC per Present Temperature count.
        return_delay_s: s per Return Delay Time count.
        stall_torque_nm: nominal stall torque (N·m) at ``nominal_voltage_v`` [U].
        torque_constant_nm_per_a: nominal output torque per A (N·m/A) [U]; NaN if unknown.
        nominal_voltage_v: supply voltage of the nominal figures (V).
    """

    ticks_per_rev: int
    centre_ticks: int
    velocity_radps: float
    current_a: float
    load_ratio: float
    voltage_v: float
    temperature_c: float
    return_delay_s: float
    stall_torque_nm: float
    torque_constant_nm_per_a: float
    nominal_voltage_v: float

    @property
    def rad_per_tick(self) -> float:
        """Radians per position pulse."""
        return 2.0 * math.pi / self.ticks_per_rev

    @property
    def has_current(self) -> bool:
        """Whether address 126 is Present Current (else Present Load)."""
        return not math.isnan(self.current_a)


@dataclass(frozen=True, slots=True)
class ModelSpec:
    """One servo model.

    Attributes:
        name: model name, e.g. ``"XL430-W250"``.
        number: the Model Number register's value.
        items: control table by item name.
        units: SI conversions.
        baud_rates: Baud Rate register value -> bits per second.
        operating_modes: accepted Operating Mode values.
    """

    name: str
    number: int
    items: Mapping[str, ControlItem]
    units: Units
    baud_rates: Mapping[int, int]
    operating_modes: frozenset[int]

    def item(self, name: str) -> ControlItem:
        """The item ``name``.

        Raises:
            KeyError: this model has no such item (the message names the model).
        """
        try:
            return self.items[name]
        except KeyError:
            raise KeyError(f"{self.name} has no control-table item {name!r}") from None

    def item_at(self, address: int) -> ControlItem | None:
        """The item starting at ``address``, or ``None``."""
        for it in self.items.values():
            if it.address == address:
                return it
        return None

    def baud_code(self, baud: int) -> int:
        """The Baud Rate register value for ``baud`` bit/s.

        Raises:
            ValueError: this model cannot run at that rate (the rates it can are listed).
        """
        for code, rate in self.baud_rates.items():
            if rate == baud:
                return code
        known = ", ".join(str(b) for b in self.baud_rates.values())
        raise ValueError(f"{self.name} cannot run at {baud} baud; it can: {known}")


#: Velocity unit: 0.229 rev/min in rad/s.  (protocols/README.md 1.8 quotes 0.0239691 rad/s,
#: which is 0.2289 rpm; 0.229 rpm is the e-manual's figure.)
VELOCITY_RADPS_PER_UNIT = 0.229 * 2.0 * math.pi / 60.0
RPM_UNIT = "0.229 rpm"
#: Baud Rate register (address 8) of the X430/X540 family; the X330 stops at 6.
BAUD_RATES_X430: Mapping[int, int] = MappingProxyType(
    {
        0: 9_600,
        1: 57_600,
        2: 115_200,
        3: 1_000_000,
        4: 2_000_000,
        5: 3_000_000,
        6: 4_000_000,
        7: 4_500_000,
    }
)
BAUD_RATES_X330: Mapping[int, int] = MappingProxyType(
    {k: v for k, v in BAUD_RATES_X430.items() if k <= 6}
)
#: Every rate any supported model can run at, slowest first (what ``scan --all-bauds`` tries).
ALL_BAUD_RATES: tuple[int, ...] = tuple(sorted(set(BAUD_RATES_X430.values())))

_R, _RW = Access.R, Access.RW
_E, _M = Area.EEPROM, Area.RAM
_POS = 2.0 * math.pi / 4096.0


def _it(
    name: str,
    address: int,
    size: int,
    access: Access,
    default: int | None,
    lo: int,
    hi: int,
    *,
    signed: bool = False,
    unit: str = "",
    si: float = math.nan,
) -> ControlItem:
    area = _E if address < 64 else _M
    return ControlItem(name, address, size, access, area, signed, lo, hi, default, unit, si)


def _x_table(
    *,
    number: int,
    temperature_limit: int,
    max_voltage: int,
    min_voltage: int,
    voltage_range: tuple[int, int],
    velocity_limit: int,
    velocity_limit_max: int,
    current_limit: int | None,
    current_unit: str,
    current_si: float,
    shutdown: int,
    gains: tuple[int, int, int, int, int],
    pwm_slope: bool,
    indirect: tuple[tuple[int, int, int], ...],
) -> dict[str, ControlItem]:
    """The common X-series layout with one model's defaults and deltas.

    ``gains``: velocity I, velocity P, position D, position I, position P.
    ``indirect``: banks of (first address item, first data item, count).
    """
    vlo, vhi = voltage_range
    items = [
        _it("model_number", 0, 2, _R, number, 0, 0xFFFF),
        _it("model_information", 2, 4, _R, None, 0, 0xFFFFFFFF),
        _it("firmware_version", 6, 1, _R, None, 0, 255),
        _it("id", 7, 1, _RW, 1, 0, 252),
        _it("baud_rate", 8, 1, _RW, 1, 0, 6 if pwm_slope else 7),
        _it("return_delay_time", 9, 1, _RW, 250, 0, 254, unit="2 us", si=2e-6),
        _it("drive_mode", 10, 1, _RW, 0, 0, 13),
        _it("operating_mode", 11, 1, _RW, 3, 0, 16),
        _it("secondary_id", 12, 1, _RW, 255, 0, 255),
        _it("protocol_type", 13, 1, _RW, 2, 1, 2),
        _it(
            "homing_offset",
            20,
            4,
            _RW,
            0,
            -1_044_479,
            1_044_479,
            signed=True,
            unit="pulse",
            si=_POS,
        ),
        _it("moving_threshold", 24, 4, _RW, 10, 0, 1023, unit=RPM_UNIT, si=VELOCITY_RADPS_PER_UNIT),
        _it("temperature_limit", 31, 1, _RW, temperature_limit, 0, 100, unit="1 degC", si=1.0),
        _it("max_voltage_limit", 32, 2, _RW, max_voltage, vlo, vhi, unit="0.1 V", si=0.1),
        _it("min_voltage_limit", 34, 2, _RW, min_voltage, vlo, vhi, unit="0.1 V", si=0.1),
        _it("pwm_limit", 36, 2, _RW, 885, 0, 885, unit="0.113 %"),
    ]
    if current_limit is not None:
        items.append(
            _it(
                "current_limit",
                38,
                2,
                _RW,
                current_limit,
                0,
                current_limit,
                unit=current_unit,
                si=current_si,
            )
        )
    items += [
        _it(
            "velocity_limit",
            44,
            4,
            _RW,
            velocity_limit,
            0,
            velocity_limit_max,
            unit=RPM_UNIT,
            si=VELOCITY_RADPS_PER_UNIT,
        ),
        _it("max_position_limit", 48, 4, _RW, 4095, 0, 4095, unit="pulse", si=_POS),
        _it("min_position_limit", 52, 4, _RW, 0, 0, 4095, unit="pulse", si=_POS),
        _it("startup_configuration", 60, 1, _RW, 0, 0, 3),
    ]
    if pwm_slope:
        items.append(_it("pwm_slope", 62, 1, _RW, 140, 1, 255))
    vi, vp, pd, pi, pp = gains
    items += [
        _it("shutdown", 63, 1, _RW, shutdown, 0, 255),
        _it("torque_enable", 64, 1, _RW, 0, 0, 1),
        _it("led", 65, 1, _RW, 0, 0, 1),
        _it("status_return_level", 68, 1, _RW, 2, 0, 2),
        _it("registered_instruction", 69, 1, _R, 0, 0, 1),
        _it("hardware_error_status", 70, 1, _R, 0, 0, 255),
        _it("velocity_i_gain", 76, 2, _RW, vi, 0, 16383),
        _it("velocity_p_gain", 78, 2, _RW, vp, 0, 16383),
        _it("position_d_gain", 80, 2, _RW, pd, 0, 16383),
        _it("position_i_gain", 82, 2, _RW, pi, 0, 16383),
        _it("position_p_gain", 84, 2, _RW, pp, 0, 16383),
        _it("feedforward_2nd_gain", 88, 2, _RW, 0, 0, 16383),
        _it("feedforward_1st_gain", 90, 2, _RW, 0, 0, 16383),
        _it("bus_watchdog", 98, 1, _RW, 0, 0, 127, unit="20 ms", si=0.02),
        _it("goal_pwm", 100, 2, _RW, 885, -885, 885, signed=True, unit="0.113 %"),
    ]
    if current_limit is not None:
        items.append(
            _it(
                "goal_current",
                102,
                2,
                _RW,
                current_limit,
                -current_limit,
                current_limit,
                signed=True,
                unit=current_unit,
                si=current_si,
            )
        )
    present_126 = (
        _it(
            "present_current",
            126,
            2,
            _R,
            None,
            -32768,
            32767,
            signed=True,
            unit=current_unit,
            si=current_si,
        )
        if current_limit is not None
        else _it("present_load", 126, 2, _R, None, -1000, 1000, signed=True, unit="0.1 %", si=0.001)
    )
    items += [
        _it(
            "goal_velocity",
            104,
            4,
            _RW,
            0,
            -velocity_limit_max,
            velocity_limit_max,
            signed=True,
            unit=RPM_UNIT,
            si=VELOCITY_RADPS_PER_UNIT,
        ),
        _it("profile_acceleration", 108, 4, _RW, 0, 0, 32767, unit="214.577 rev/min^2"),
        _it(
            "profile_velocity", 112, 4, _RW, 0, 0, 32767, unit=RPM_UNIT, si=VELOCITY_RADPS_PER_UNIT
        ),
        _it(
            "goal_position",
            116,
            4,
            _RW,
            None,
            -1_048_575,
            1_048_575,
            signed=True,
            unit="pulse",
            si=_POS,
        ),
        _it("realtime_tick", 120, 2, _R, None, 0, 32767, unit="1 ms", si=1e-3),
        _it("moving", 122, 1, _R, None, 0, 1),
        _it("moving_status", 123, 1, _R, None, 0, 255),
        _it("present_pwm", 124, 2, _R, None, -885, 885, signed=True, unit="0.113 %"),
        present_126,
        _it(
            "present_velocity",
            128,
            4,
            _R,
            None,
            -(2**31),
            2**31 - 1,
            signed=True,
            unit=RPM_UNIT,
            si=VELOCITY_RADPS_PER_UNIT,
        ),
        _it(
            "present_position",
            132,
            4,
            _R,
            None,
            -(2**31),
            2**31 - 1,
            signed=True,
            unit="pulse",
            si=_POS,
        ),
        _it(
            "velocity_trajectory",
            136,
            4,
            _R,
            None,
            -(2**31),
            2**31 - 1,
            signed=True,
            unit=RPM_UNIT,
            si=VELOCITY_RADPS_PER_UNIT,
        ),
        _it(
            "position_trajectory",
            140,
            4,
            _R,
            None,
            -(2**31),
            2**31 - 1,
            signed=True,
            unit="pulse",
            si=_POS,
        ),
        _it("present_input_voltage", 144, 2, _R, None, 0, 0xFFFF, unit="0.1 V", si=0.1),
        _it("present_temperature", 146, 1, _R, None, 0, 255, unit="1 degC", si=1.0),
        _it("backup_ready", 147, 1, _R, None, 0, 1),
    ]
    n = 0
    top = max(data0 + count - 1 for _, data0, count in indirect)
    for addr0, data0, count in indirect:
        for k in range(count):
            n += 1
            items.append(_it(f"indirect_address_{n}", addr0 + 2 * k, 2, _RW, data0 + k, 64, top))
            items.append(_it(f"indirect_data_{n}", data0 + k, 1, _RW, 0, 0, 255))
    return {it.name: it for it in items}


def _spec(
    name: str,
    number: int,
    items: dict[str, ControlItem],
    units: Units,
    bauds: Mapping[int, int],
    modes: frozenset[int],
) -> ModelSpec:
    return ModelSpec(name, number, MappingProxyType(items), units, bauds, modes)


XL330_M288 = _spec(
    "XL330-M288",
    1200,
    _x_table(
        number=1200,
        temperature_limit=70,
        max_voltage=70,
        min_voltage=35,
        voltage_range=(31, 70),
        velocity_limit=445,
        velocity_limit_max=2047,
        current_limit=1750,
        current_unit="1 mA",
        current_si=0.001,
        shutdown=0x35,
        gains=(1600, 180, 0, 0, 400),
        pwm_slope=True,
        indirect=((168, 208, 20),),
    ),
    Units(
        4096, 2048, VELOCITY_RADPS_PER_UNIT, 0.001, math.nan, 0.1, 1.0, 2e-6, 0.52, 0.52 / 1.47, 5.0
    ),
    BAUD_RATES_X330,
    frozenset({0, 1, 3, 4, 5, 16}),
)

XL430_W250 = _spec(
    "XL430-W250",
    1060,
    _x_table(
        number=1060,
        temperature_limit=72,
        max_voltage=140,
        min_voltage=60,
        voltage_range=(60, 140),
        velocity_limit=265,
        velocity_limit_max=1023,
        current_limit=None,
        current_unit="",
        current_si=math.nan,
        shutdown=0x34,
        gains=(1000, 100, 4000, 0, 640),
        pwm_slope=False,
        indirect=((168, 224, 28), (578, 634, 28)),
    ),
    Units(4096, 2048, VELOCITY_RADPS_PER_UNIT, math.nan, 0.001, 0.1, 1.0, 2e-6, 1.4, 1.077, 11.1),
    BAUD_RATES_X430,
    frozenset({1, 3, 4, 16}),
)

XM430_W350 = _spec(
    "XM430-W350",
    1020,
    _x_table(
        number=1020,
        temperature_limit=80,
        max_voltage=160,
        min_voltage=95,
        voltage_range=(95, 160),
        velocity_limit=350,
        velocity_limit_max=1023,
        current_limit=1193,
        current_unit="2.69 mA",
        current_si=0.00269,
        shutdown=0x34,
        gains=(1920, 100, 0, 0, 800),
        pwm_slope=False,
        indirect=((168, 224, 28), (578, 634, 28)),
    ),
    Units(
        4096, 2048, VELOCITY_RADPS_PER_UNIT, 0.00269, math.nan, 0.1, 1.0, 2e-6, 4.1, 4.1 / 2.3, 12.0
    ),
    BAUD_RATES_X430,
    frozenset({0, 1, 3, 4, 5, 16}),
)

#: Supported models by name.
MODELS: Mapping[str, ModelSpec] = MappingProxyType(
    {m.name: m for m in (XL330_M288, XL430_W250, XM430_W350)}
)
#: Model names of every Model Number we know (supported or not), for messages.
MODEL_NAMES: Mapping[int, str] = MappingProxyType(
    {
        1020: "XM430-W350",
        1030: "XM430-W210",
        1060: "XL430-W250",
        1090: "2XL430-W250",
        1190: "XL330-M077",
        1200: "XL330-M288",
        1210: "XC330-T181",
        1220: "XC330-T288",
        1230: "XC330-M181",
        1240: "XC330-M288",
    }
)

#: Hardware Error Status (address 70) bits and their words.
HARDWARE_ERROR_BITS: Mapping[int, str] = MappingProxyType(
    {
        0x01: "input voltage error",
        0x04: "overheating",
        0x08: "motor encoder error",
        0x10: "electrical shock",
        0x20: "overload",
    }
)

#: The contiguous status block the driver reads every cycle: Present Current/Load (126, 2),
#: Present Velocity (128, 4), Present Position (132, 4): one sync read of 10 bytes.
STATE_BLOCK_ADDRESS = XL430_W250.item("present_load").address
STATE_BLOCK_SIZE = XL430_W250.item("present_position").end - STATE_BLOCK_ADDRESS
#: Polled block: Present Input Voltage (144, 2) and Present Temperature (146, 1).
SUPPLY_BLOCK_ADDRESS = XL430_W250.item("present_input_voltage").address
SUPPLY_BLOCK_SIZE = XL430_W250.item("present_temperature").end - SUPPLY_BLOCK_ADDRESS


def model_spec(name: str) -> ModelSpec:
    """The spec of model ``name``.

    Raises:
        KeyError: not a supported model (the supported ones are listed).
    """
    try:
        return MODELS[name]
    except KeyError:
        known = ", ".join(MODELS)
        raise KeyError(f"unsupported Dynamixel model {name!r}; supported: {known}") from None


def model_name(number: int) -> str:
    """A readable name for a Model Number (``"model 1234"`` when unknown)."""
    return MODEL_NAMES.get(number, f"model {number}")


def describe_hardware_error(flags: int) -> str:
    """Hardware Error Status bits in words, e.g. ``"overheating, overload"``."""
    words = [w for bit, w in HARDWARE_ERROR_BITS.items() if flags & bit]
    unknown = flags & ~sum(HARDWARE_ERROR_BITS)
    if unknown:
        words.append(f"bits 0x{unknown:02x}")
    return ", ".join(words) or "no error"
