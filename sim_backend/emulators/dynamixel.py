"""A chain of Dynamixel X-series servos (Protocol 2.0) on a pty, byte for byte.

Written independently of ``drivers/``: it has its own control tables, CRC, byte stuffing,
instruction parser and status builder (an emulator sharing the driver's codec would share its
bugs; golden packets from ``protocols/README.md`` pin both).  The servos are backed by the
simulation: each one drives its joint through its own :class:`~sim_backend.devices.SimServoBus`
(torque on/off per servo, rate limit, thermal model, error latch) on a
:class:`~sim_backend.world.SimWorld`, so the simulated joints move and report.  The sim servos
are one :class:`~sim_backend.devices.SimServoGroup`: their position loops run in one batch per
loop period, each servo still on its own (one latched, off or removed leaves the others be).

Behaviour (README 1.5-1.10):

* Instructions: Ping, Read, Write, Reg Write, Action, Factory Reset, Reboot, Clear, Sync Read,
  Sync Write, Fast Sync Read, Bulk Read, Bulk Write, Fast Bulk Read.  Stuffed and (for the
  vendor SDK, which does not stuff) unstuffed instruction packets are both accepted.
* Control table per model (XL330-M288, XL430-W250, XM430-W350): access (read-only items,
  undefined addresses: Access Error), EEPROM writes refused while torque is on (Access Error),
  partial items (Data Length Error), ranges (Data Range Error), position / velocity / current
  / PWM limits (Data Limit Error), Status Return Level, Return Delay Time, Baud Rate (a servo
  ignores a host at another rate: the emulator reads the rate the host set on the pty),
  Drive Mode reverse bit, Homing Offset, Profile Velocity, Moving, Realtime Tick.
* Hardware errors: overheating and overload latch in Hardware Error Status (70), torque goes
  off, every status packet carries the Alert bit, until a Reboot.
* Status packets are stuffed; Fast Sync/Bulk Read replies are not and carry every device's
  running CRC.
* Wire time: a pty moves bytes instantly, so the emulator keeps a model of the half-duplex
  wire at the rate of the host (10 bits per byte) and writes each transaction's replies when
  their last byte would have arrived: instruction time, then per reply its servo's Return
  Delay Time and its own bytes.  Gaps between servos are taken as zero (README 6.1 [U]).

Assumptions where the manual says nothing (README [U]): a servo missing from a Sync Read does
not stop the ones after it from answering (right after the previous reply); in a Fast Sync
Read the pieces stop at the first missing servo (the host sees a truncated packet); Return
Delay Time applies once, before the first piece, in a fast read; a read starting on an
undefined address is an Access Error, undefined bytes inside a read return 0; Torque Enable
sets Goal Position to Present Position (no jump); writing Torque Enable = 1 while an error is
latched gets Result Fail; the status of a Write that changes the ID comes from the old ID, and
that of a Write to Status Return Level follows the new level.
Not emulated: Indirect Address redirection (the items are plain storage), Bus Watchdog, the
secondary (shadow) ID, Protocol 1.0, operating modes other than position (the value is kept,
the servo still holds position), voltage errors.

Transport: a pty by default (:class:`~sim_backend.emulators.pty.PtyPort`); with
``transport="link"`` an in-process ``emu://`` URL (:class:`~sim_backend.emulators.link.
SerialLink`), the same bytes and wire time with no operating system between host and servos.

Threading: the emulator serves the pty from its reader thread (a link: the host's thread, in
its write) while the caller's thread steps the physics.  Every access to the world goes
through :attr:`DynamixelEmulator.lock`; step the world with :meth:`DynamixelEmulator.step`
(which holds it and runs each servo's position loop every ``servo_period_s``), or hold
``emulator.lock`` yourself while calling ``world.step()`` (the servos then only update their
goals at the next :meth:`step`).  Never hold the lock while waiting for the emulator to
answer through a pty (the reader thread needs it).

Fault injection (seeded with the caller's ``numpy.random.Generator``): corrupted CRCs at a
rate, dropped replies (at a rate, or all replies to the next N instructions), late replies,
a missing servo id, an overheat or overload latch on a joint at a chosen simulated time, and
the bus gone (stop answering, or close the pty).
"""

from __future__ import annotations

import contextlib
import math
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from robot_runtime.description import RobotDescription
from robot_runtime.errors import HalError
from robot_runtime.hal import Lifecycle
from sim_backend.devices import ERROR_OVERLOAD, SimServoBus, SimServoGroup
from sim_backend.emulators.link import LinkStats, SerialLink
from sim_backend.emulators.pty import PtyPort
from sim_backend.emulators.timing import fine_timer_slack
from sim_backend.world import SimWorld

#: Something to run once a status packet has gone out (a new id, a reboot...).
_Action = Callable[[], None]

# ====================================================================== wire format (own code)

_SYNC = bytes((0xFF, 0xFF, 0xFD, 0x00))
_BROADCAST = 254
_STATUS_INST = 0x55
_ALERT = 0x80
#: Longest instruction LEN a servo accepts (its receive buffer); longer is a corrupt header.
MAX_INSTRUCTION_LENGTH = 1024
#: A packet still incomplete after this long without new bytes is dropped (s).
RX_TIMEOUT_S = 0.1

# Instruction codes.
PING, READ, WRITE, REG_WRITE, ACTION, FACTORY_RESET, REBOOT, CLEAR = (
    0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x08, 0x10,
)  # fmt: skip
SYNC_READ, SYNC_WRITE, FAST_SYNC_READ = 0x82, 0x83, 0x8A
BULK_READ, BULK_WRITE, FAST_BULK_READ = 0x92, 0x93, 0x9A
# Status error numbers.
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC = 0x01, 0x02, 0x03
ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = 0x04, 0x05, 0x06, 0x07


def _make_crc_table() -> list[int]:
    """Register after clocking each byte value, bit by bit, into a zeroed CRC-16/BUYPASS."""
    table = []
    for value in range(256):
        reg = 0
        for bit in range(7, -1, -1):
            feedback = ((reg >> 15) & 1) ^ ((value >> bit) & 1)
            reg = (reg << 1) & 0xFFFF
            if feedback:
                reg ^= 0x8005
        table.append(reg)
    return table


_CRC = _make_crc_table()


def crc(data: bytes | bytearray, reg: int = 0) -> int:
    """CRC-16 (poly 0x8005, init 0, MSB first) of ``data`` continuing from ``reg``."""
    table = _CRC
    for byte in data:
        reg = (table[((reg >> 8) ^ byte) & 0xFF] ^ (reg << 8)) & 0xFFFF
    return reg


def add_stuffing(body: bytes) -> bytes:
    """Insert 0xFD after each FF FF FD of INST..params (scanned byte by byte)."""
    if b"\xff\xff\xfd" not in body:
        return body
    out = bytearray()
    run = 0  # how much of FF FF FD the tail of ``out`` matches
    for byte in body:
        out.append(byte)
        if byte == 0xFF:
            run = 2 if run >= 1 else 1
        elif byte == 0xFD and run == 2:
            out.append(0xFD)
            run = 0
        else:
            run = 0
    return bytes(out)


def remove_stuffing(body: bytes) -> bytes:
    """Drop the 0xFD that follows each FF FF FD when it is itself 0xFD (lenient: an unstuffed
    FF FF FD from the vendor SDK is kept as it is)."""
    if b"\xff\xff\xfd\xfd" not in body:
        return body
    out = bytearray()
    i, n = 0, len(body)
    while i < n:
        out.append(body[i])
        after_pattern = i >= 2 and body[i] == 0xFD and body[i - 1] == 0xFF and body[i - 2] == 0xFF
        if after_pattern and i + 1 < n and body[i + 1] == 0xFD:
            i += 1  # the inserted byte
        i += 1
    return bytes(out)


def build_packet(dev_id: int, inst: int, params: bytes = b"") -> bytes:
    """A complete packet (stuffed): what a host would send, or a status with inst 0x55."""
    body = add_stuffing(bytes((inst,)) + params)
    size = len(body) + 2
    packet = bytearray(_SYNC)
    packet += bytes((dev_id, size & 0xFF, (size >> 8) & 0xFF))
    packet += body
    reg = crc(packet)
    packet += bytes((reg & 0xFF, reg >> 8))
    return bytes(packet)


def build_status(dev_id: int, error: int, data: bytes = b"") -> bytes:
    """A status packet from servo ``dev_id``: ERR byte then data, stuffed."""
    return build_packet(dev_id, _STATUS_INST, bytes((error,)) + data)


def build_fast_status(pieces: Sequence[tuple[int, int, bytes]]) -> bytes:
    """The combined Fast Sync/Bulk Read reply of ``(id, error, data)`` pieces: not stuffed,
    each piece closed by the running CRC of everything before it."""
    size = 1 + sum(4 + len(d) for _, _, d in pieces)
    packet = bytearray(_SYNC)
    packet += bytes((_BROADCAST, size & 0xFF, (size >> 8) & 0xFF, _STATUS_INST))
    reg = crc(packet)
    for dev_id, error, data in pieces:
        chunk = bytes((error, dev_id)) + data
        reg = crc(chunk, reg)
        packet += chunk
        packet += bytes((reg & 0xFF, reg >> 8))
        reg = crc(packet[-2:], reg)
    return bytes(packet)


class EmulatorPacketError(Exception):
    """Bytes from the host that are not a valid instruction packet (the only errors the
    emulator's parser raises)."""


class InstructionCrcError(EmulatorPacketError):
    """A complete instruction packet whose CRC does not match; ``servo_id`` is its ID byte
    (the addressed servo answers with a CRC Error status)."""

    def __init__(self, servo_id: int, inst: int) -> None:
        self.servo_id = servo_id
        self.inst = inst
        super().__init__(f"instruction packet to id {servo_id} failed its CRC")


class InstructionFrameError(EmulatorPacketError):
    """A header with an impossible ID or LEN (the bytes are skipped)."""


@dataclass(frozen=True, slots=True)
class Received:
    """One instruction packet from the host: ID, instruction, parameters (unstuffed) and its
    size on the wire (bytes)."""

    dev_id: int
    inst: int
    params: bytes
    wire_bytes: int


class InstructionParser:
    """Finds instruction packets in the bytes the host writes.

    :meth:`pop` returns the next valid packet, ``None`` when it needs more bytes, or raises
    :class:`InstructionCrcError` / :class:`InstructionFrameError` for a corrupt candidate
    (consumed, so the next call goes on after it).  Nothing else is raised.
    """

    def __init__(self, max_length: int = MAX_INSTRUCTION_LENGTH) -> None:
        self.max_length = max_length
        self._data = bytearray()

    def feed(self, data: bytes) -> None:
        """Append bytes from the host."""
        self._data.extend(data)

    def reset(self) -> None:
        """Drop everything buffered."""
        self._data = bytearray()

    @property
    def buffered(self) -> int:
        """Bytes waiting for the rest of a packet."""
        return len(self._data)

    def drop_partial(self) -> bool:
        """Give up on an incomplete packet at the front (a servo's receive timeout: its LEN
        may be corrupted), so what follows it can be found.  Returns whether there was one."""
        if self._data[:4] == _SYNC:
            del self._data[:4]
            return True
        return False

    def pop(self) -> Received | None:
        """The next packet (see the class docstring)."""
        data = self._data
        start = data.find(_SYNC)
        if start < 0:
            tail = 0
            for k in (3, 2, 1):
                if data[-k:] == _SYNC[:k]:
                    tail = k
                    break
            self._data = data[len(data) - tail :] if tail else bytearray()
            return None
        if start > 0:
            del data[:start]
        if len(data) < 7:
            return None
        dev_id = data[4]
        size = data[5] + 256 * data[6]
        if dev_id in (253, 255) or size < 3 or size > self.max_length:
            del data[:4]
            raise InstructionFrameError(f"bad header: id {dev_id}, LEN {size}")
        total = 7 + size
        if len(data) < total:
            return None
        packet = bytes(data[:total])
        if crc(packet[:-2]) != packet[-2] + 256 * packet[-1]:
            del data[:4]
            raise InstructionCrcError(dev_id, packet[7])
        del data[:total]
        return Received(dev_id, packet[7], remove_stuffing(packet[8:-2]), total)


# ====================================================================== control tables (own data)

# One row per item: address, size, name, access (R / RW, "s" signed), range, then the factory
# value per model: "-" absent on that model, "*" measured or set at boot, "v[lo:hi]" a value
# with that model's own range.
_TABLE = """
0   2 model_number           R   0        65535      1200           1060          1020
2   4 model_information      R   0        4294967295 0              0             0
6   1 firmware_version       R   0        255        *              *             *
7   1 id                     RW  0        252        1              1             1
8   1 baud_rate              RW  0        7          1[0:6]         1             1
9   1 return_delay_time      RW  0        254        250            250           250
10  1 drive_mode             RW  0        13         0              0             0
11  1 operating_mode         RW  0        16         3              3             3
12  1 secondary_id           RW  0        255        255            255           255
13  1 protocol_type          RW  1        2          2              2             2
20  4 homing_offset          RWs -1044479 1044479    0              0             0
24  4 moving_threshold       RW  0        1023       10             10            10
31  1 temperature_limit      RW  0        100        70             72            80
32  2 max_voltage_limit      RW  0        0          70[31:70]      140[60:140]   160[95:160]
34  2 min_voltage_limit      RW  0        0          35[31:70]      60[60:140]    95[95:160]
36  2 pwm_limit              RW  0        885        885            885           885
38  2 current_limit          RW  0        0          1750[0:1750]   -             1193[0:1193]
44  4 velocity_limit         RW  0        1023       445[0:2047]    265           350
48  4 max_position_limit     RW  0        4095       4095           4095          4095
52  4 min_position_limit     RW  0        4095       0              0             0
60  1 startup_configuration  RW  0        3          0              0             0
62  1 pwm_slope              RW  1        255        140            -             -
63  1 shutdown               RW  0        255        53             52            52
64  1 torque_enable          RW  0        1          0              0             0
65  1 led                    RW  0        1          0              0             0
68  1 status_return_level    RW  0        2          2              2             2
69  1 registered_instruction R   0        1          0              0             0
70  1 hardware_error_status  R   0        255        0              0             0
76  2 velocity_i_gain        RW  0        16383      1600           1000          1920
78  2 velocity_p_gain        RW  0        16383      180            100           100
80  2 position_d_gain        RW  0        16383      0              4000          0
82  2 position_i_gain        RW  0        16383      0              0             0
84  2 position_p_gain        RW  0        16383      400            640           800
88  2 feedforward_2nd_gain   RW  0        16383      0              0             0
90  2 feedforward_1st_gain   RW  0        16383      0              0             0
98  1 bus_watchdog           RW  0        127        0              0             0
100 2 goal_pwm               RWs -885     885        885            885           885
102 2 goal_current           RWs 0        0          1750[-1750:1750] -           1193[-1193:1193]
104 4 goal_velocity          RWs -1023    1023       0[-2047:2047]  0             0
108 4 profile_acceleration   RW  0        32767      0              0             0
112 4 profile_velocity       RW  0        32767      0              0             0
116 4 goal_position          RWs -1048575 1048575    *              *             *
120 2 realtime_tick          R   0        32767      *              *             *
122 1 moving                 R   0        1          *              *             *
123 1 moving_status          R   0        255        *              *             *
124 2 present_pwm            Rs  -885     885        *              *             *
126 2 present_current        Rs  -32768   32767      *              *             *
128 4 present_velocity       Rs  0        0          *              *             *
132 4 present_position       Rs  0        0          *              *             *
136 4 velocity_trajectory    Rs  0        0          *              *             *
140 4 position_trajectory    Rs  0        0          *              *             *
144 2 present_input_voltage  R   0        65535      *              *             *
146 1 present_temperature    R   0        255        *              *             *
147 1 backup_ready           R   0        1          *              *             *
"""
_MODEL_COLUMNS = ("XL330-M288", "XL430-W250", "XM430-W350")
#: Indirect Address / Data banks per model: (first address item, first data item, count).
_INDIRECT = {
    "XL330-M288": ((168, 208, 20),),
    "XL430-W250": ((168, 224, 28), (578, 634, 28)),
    "XM430-W350": ((168, 224, 28), (578, 634, 28)),
}
#: Accepted Operating Mode values per model.
_MODES = {
    "XL330-M288": {0, 1, 3, 4, 5, 16},
    "XL430-W250": {1, 3, 4, 16},
    "XM430-W350": {0, 1, 3, 4, 5, 16},
}
#: Present Current unit (A per count) per model; None: address 126 is Present Load (0.1 %).
_CURRENT_A = {"XL330-M288": 0.001, "XL430-W250": None, "XM430-W350": 0.00269}
#: Baud Rate register -> bit/s.
_BAUDS = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000,
          6: 4_000_000, 7: 4_500_000}  # fmt: skip
_TICKS_PER_REV = 4096
_CENTRE = 2048
_RAD_PER_TICK = 2.0 * math.pi / _TICKS_PER_REV
_RADPS_PER_VELOCITY_UNIT = 0.229 * math.pi / 30.0  # 0.229 rev/min
_EEPROM_END = 64
_PRESENT_FROM = 120  # addresses from here on are measured when read
#: The measured block 120..147: realtime tick, moving, moving status, present PWM, current
#: (or load), velocity, position, velocity and position trajectory, input voltage,
#: temperature, backup ready.
_PRESENT = struct.Struct("<HBBhhiiiiHBB")
_I32 = struct.Struct("<i")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")


@dataclass(frozen=True, slots=True)
class _Item:
    addr: int
    size: int
    name: str
    writable: bool
    signed: bool
    lo: int
    hi: int
    default: int | None  # None: measured, or set at boot

    @property
    def end(self) -> int:
        return self.addr + self.size


@dataclass(frozen=True, slots=True)
class _ModelTable:
    name: str
    number: int
    items: dict[str, _Item]
    owner: list[_Item | None]  # item covering each address
    current_a: float | None
    modes: frozenset[int]


def _parse_tables() -> dict[str, _ModelTable]:
    per_model: dict[str, list[_Item]] = {m: [] for m in _MODEL_COLUMNS}
    for line in _TABLE.strip().splitlines():
        cols = line.split()
        addr, size, name, access, lo, hi = (
            int(cols[0]), int(cols[1]), cols[2], cols[3], int(cols[4]), int(cols[5]),
        )  # fmt: skip
        if hi == 0 and lo == 0 and "s" in access:  # a full signed register
            lo, hi = -(2 ** (8 * size - 1)), 2 ** (8 * size - 1) - 1
        for model, cell in zip(_MODEL_COLUMNS, cols[6:], strict=True):
            if cell == "-":
                continue
            mlo, mhi = lo, hi
            if "[" in cell:
                cell, rng = cell.rstrip("]").split("[")
                lo_text, hi_text = rng.split(":")
                mlo, mhi = int(lo_text), int(hi_text)
            default = None if cell == "*" else int(cell)
            per_model[model].append(
                _Item(addr, size, name, access.startswith("RW"), "s" in access, mlo, mhi, default)
            )
    tables: dict[str, _ModelTable] = {}
    for model, items in per_model.items():
        n = 0
        for addr0, data0, count in _INDIRECT[model]:
            top = max(d + c - 1 for _, d, c in _INDIRECT[model])
            for k in range(count):
                n += 1
                label = f"indirect_address_{n}"
                items.append(_Item(addr0 + 2 * k, 2, label, True, False, 64, top, data0 + k))
                items.append(_Item(data0 + k, 1, f"indirect_data_{n}", True, False, 0, 255, 0))
        table_size = max(it.addr + it.size for it in items)
        owner: list[_Item | None] = [None] * table_size
        for it in items:
            for a in range(it.addr, it.addr + it.size):
                owner[a] = it
        number = next(it.default for it in items if it.name == "model_number")
        assert number is not None
        tables[model] = _ModelTable(
            model,
            number,
            {it.name: it for it in items},
            owner,
            _CURRENT_A[model],
            frozenset(_MODES[model]),
        )
    return tables


_TABLES = _parse_tables()
#: Models this emulator can play.
EMULATED_MODELS = tuple(_TABLES)


# ====================================================================== configuration


@dataclass(frozen=True, slots=True)
class EmulatedServo:
    """One servo of the chain and how it is mounted on its joint.

    The servo's angle is ``zero_offset_rad + direction * joint_angle`` (rad); 0 rad is pulse
    2048.

    Attributes:
        servo_id: its ID at power-on.
        joint: the description's joint it drives.
        model: one of :data:`EMULATED_MODELS`.
        direction: +1 or -1.
        zero_offset_rad: servo angle at the joint's zero.
        firmware: Firmware Version register.
    """

    servo_id: int
    joint: str
    model: str = "XL430-W250"
    direction: int = 1
    zero_offset_rad: float = 0.0
    firmware: int = 46

    def __post_init__(self) -> None:
        if not 0 <= self.servo_id <= 252:
            raise ValueError(f"joint {self.joint}: servo id must be 0..252, got {self.servo_id}")
        if self.model not in _TABLES:
            raise ValueError(
                f"joint {self.joint}: cannot emulate {self.model!r}; "
                f"emulated: {', '.join(EMULATED_MODELS)}"
            )
        if self.direction not in (1, -1):
            raise ValueError(f"joint {self.joint}: direction must be +1 or -1")


def chain_from_description(
    description: RobotDescription,
    *,
    models: Mapping[int, str] | None = None,
    mounting: Mapping[str, tuple[int, float]] | None = None,
) -> tuple[EmulatedServo, ...]:
    """The servos of ``description``: one per joint that has a ``servo_id``, of the model of
    its ``[servo]`` table (XL430-W250 when absent).

    Args:
        models: model per servo id, overriding the description's (e.g. to plant a wrong one).
        mounting: ``(direction, zero_offset_rad)`` per joint name (default ``(1, 0.0)``).
    """
    default_model = description.servo.model if description.servo else "XL430-W250"
    out = []
    for j in description.joints:
        if j.servo_id is None:
            continue
        direction, offset = (mounting or {}).get(j.name, (1, 0.0))
        model = (models or {}).get(j.servo_id, default_model)
        out.append(EmulatedServo(j.servo_id, j.name, model, direction, offset))
    return tuple(out)


@dataclass(slots=True)
class EmulatorStats:
    """Counters of what the emulator saw and did."""

    instructions: int = 0
    status_packets: int = 0
    crc_errors_received: int = 0
    frame_errors_received: int = 0
    wrong_baud_chunks: int = 0
    corrupted_replies: int = 0
    dropped_replies: int = 0
    late_replies: int = 0


# ====================================================================== one servo


class _Servo:
    """Control table and simulation link of one servo."""

    def __init__(
        self, spec: EmulatedServo, index: int, bus: SimServoBus, table: _ModelTable
    ) -> None:
        self.spec = spec
        self.index = index
        self.bus = bus
        self.table = table
        self.mem = bytearray(len(table.owner))
        self.online = True
        self.offline_until = 0.0
        self.pending: tuple[int, bytes] | None = None
        self.turn_offset = 0  # ticks removed by Clear
        self.goal_joint = math.nan
        self.setpoint_joint = math.nan
        figures = bus.servo
        self.stall_torque_nm = figures.stall_torque_nm
        self.torque_constant_nm_per_a = figures.torque_constant_nm_per_a
        self.voltage_units = round(figures.nominal_voltage_v * 10.0)
        self.temperature_c = float(bus.temperatures_c[0])  # refreshed after every sim update
        self.reset(eeprom=True)

    # ---------------------------------------------------------------- registers

    def get(self, name: str) -> int:
        it = self.table.items[name]
        return int.from_bytes(self.mem[it.addr : it.addr + it.size], "little", signed=it.signed)

    def put(self, name: str, value: int) -> None:
        it = self.table.items[name]
        self.mem[it.addr : it.addr + it.size] = value.to_bytes(it.size, "little", signed=it.signed)

    @property
    def sid(self) -> int:
        return self.mem[7]

    @property
    def baud(self) -> int:
        return _BAUDS.get(self.mem[8], 0)

    @property
    def return_delay_s(self) -> float:
        return self.mem[9] * 2e-6

    @property
    def level(self) -> int:
        return self.mem[68]

    @property
    def torque_on(self) -> bool:
        return self.mem[64] == 1

    @property
    def hw_error(self) -> int:
        return self.mem[70]

    def reset(self, *, eeprom: bool, keep: Iterable[str] = (), factory: bool = False) -> None:
        """Factory values: RAM always, EEPROM when ``eeprom`` (except the ``keep`` items); the
        ID becomes the chain's (power-on) or, with ``factory``, the factory ID 1."""
        kept = {name: self.get(name) for name in keep}
        for it in self.table.items.values():
            if not eeprom and it.addr < _EEPROM_END:
                continue
            if it.default is not None:
                self.put(it.name, it.default)
        if eeprom:
            self.put("id", 1 if factory else self.spec.servo_id)
            self.put("firmware_version", self.spec.firmware)
        for name, value in kept.items():
            self.put(name, value)
        self.pending = None
        self.goal_joint = math.nan
        self.setpoint_joint = math.nan


# ====================================================================== the chain


#: Goal items checked against a limit item (Data Limit Error beyond it).
_LIMIT_OF = {
    "goal_velocity": "velocity_limit",
    "goal_current": "current_limit",
    "goal_pwm": "pwm_limit",
    "profile_velocity": "velocity_limit",
}


def _limit_after(s: _Servo, item: str, data: bytes, addr: int) -> int:
    """The limit item's value as it will be after writing ``data`` at ``addr``."""
    it = s.table.items[item]
    if addr <= it.addr and it.end <= addr + len(data):
        off = it.addr - addr
        return int.from_bytes(data[off : off + it.size], "little", signed=it.signed)
    return s.get(item)


@dataclass(slots=True)
class _Schedule:
    joint: str
    kind: str
    at_s: float


@dataclass(slots=True)
class _Faults:
    crc_rate: float = 0.0
    drop_rate: float = 0.0
    drop_transactions: int = 0
    late_s: float = 0.0
    late_count: int = 0
    late_servo: _Servo | None = None
    late_servo_s: float = 0.0
    silent: bool = False
    scheduled: list[_Schedule] = field(default_factory=list)


class DynamixelEmulator:
    """A chain of emulated Dynamixel servos on a pty, driving a simulated robot.

    Args:
        world: the simulated world (its joints and position actuators named like the
            description's joints, as :mod:`sim_backend.mjcf` builds them).
        description: the robot description (joint limits, servo figures).
        servos: the chain (default :func:`chain_from_description`).
        baud: the bus rate every servo starts at (a Baud Rate register value's rate).
        return_delay_time: Return Delay Time register at start (2 µs units; factory 250).
        status_return_level: Status Return Level at start.
        pacing: sleep for the wire time before answering (False: answer at once).
        transport: ``"pty"`` (a pseudo-terminal: any process, any client that opens a
            device path) or ``"link"`` (an in-process ``emu://`` URL for pyserial, answered
            in the host's own thread with no operating system between: see
            :mod:`sim_backend.emulators.link`).
        servo_period_s: how often :meth:`step` runs each servo's position loop (s).
        boot_time_s: how long a servo stays silent after Reboot or Factory Reset (s).
        rng: seeded generator for the random faults (needed for a non-zero rate).
        name: for thread names and messages.

    Raises:
        ValueError: a joint not in the description, a repeated id, a baud rate no servo has.
    """

    def __init__(
        self,
        world: SimWorld,
        description: RobotDescription,
        servos: Sequence[EmulatedServo] | None = None,
        *,
        baud: int = 1_000_000,
        return_delay_time: int = 250,
        status_return_level: int = 2,
        pacing: bool = True,
        transport: str = "pty",
        servo_period_s: float = 0.002,
        boot_time_s: float = 0.05,
        rng: np.random.Generator | None = None,
        name: str = "dynamixel emulator",
    ) -> None:
        chain = tuple(servos) if servos is not None else chain_from_description(description)
        ids = [s.servo_id for s in chain]
        if len(set(ids)) != len(ids):
            raise ValueError(f"{name}: repeated servo id in {ids}")
        by_name = {j.name for j in description.joints}
        unknown = [s.joint for s in chain if s.joint not in by_name]
        if unknown:
            raise ValueError(f"{name}: joints not in {description.name}: {', '.join(unknown)}")
        baud_code = next((k for k, v in _BAUDS.items() if v == baud), None)
        if baud_code is None:
            raise ValueError(
                f"{name}: no Dynamixel baud rate {baud}; known: {list(_BAUDS.values())}"
            )
        if not 0 <= return_delay_time <= 254 or not 0 <= status_return_level <= 2:
            raise ValueError(f"{name}: return_delay_time 0..254, status_return_level 0..2")
        if transport not in ("pty", "link"):
            raise ValueError(f"{name}: transport 'pty' or 'link', got {transport!r}")
        self.world = world
        self.description = description
        self.name = name
        self.pacing = pacing
        self.boot_time_s = boot_time_s
        self.lock = threading.RLock()
        self.stats = EmulatorStats()
        self._rng = rng
        self._faults = _Faults()
        self._period_steps = max(1, round(servo_period_s / world.timestep_s))
        self._parser = InstructionParser()
        self._wire_free = 0.0
        self._last_rx = 0.0
        model = world.model
        self._qadr = np.zeros(len(chain), dtype=np.intp)
        self._dadr = np.zeros(len(chain), dtype=np.intp)
        self._act = np.zeros(len(chain), dtype=np.intp)
        self._servos: list[_Servo] = []
        limits = [_TABLES[spec.model].items["temperature_limit"].default for spec in chain]
        with self.lock:
            # One sim servo per servo, run in batches (the position loops of every physics
            # period in a few numpy operations instead of one Python call per servo).
            self._group = SimServoGroup(
                world,
                description,
                [spec.joint for spec in chain],
                names=[f"{name} id {spec.servo_id} ({spec.joint})" for spec in chain],
                overheat_c=[float(70 if limit is None else limit) for limit in limits],
            )
            for i, (spec, bus) in enumerate(zip(chain, self._group.buses, strict=True)):
                jid = world.id_of(mujoco.mjtObj.mjOBJ_JOINT, spec.joint, name)
                self._qadr[i] = model.jnt_qposadr[jid]
                self._dadr[i] = model.jnt_dofadr[jid]
                self._act[i] = world.id_of(mujoco.mjtObj.mjOBJ_ACTUATOR, spec.joint, name)
                bus.configure()
                servo = _Servo(spec, i, bus, _TABLES[spec.model])
                servo.put("baud_rate", baud_code)
                servo.put("return_delay_time", return_delay_time)
                servo.put("status_return_level", status_return_level)
                self._servos.append(servo)
            self._q = np.zeros(len(chain))
            self._v = np.zeros(len(chain))
            self._f = np.zeros(len(chain))
            self._ql: list[float] = []
            self._vl: list[float] = []
            self._fl: list[float] = []
            self._tick = 0
            self._snapshot()
            for servo in self._servos:
                self._boot_goal(servo)
        self._line: PtyPort | SerialLink
        if transport == "pty":
            self._line = PtyPort(self._on_bytes, name=name)
        else:
            self._line = SerialLink(self._on_bytes, name=name)

    # ------------------------------------------------------------------ life

    @property
    def port(self) -> str:
        """The host's port: the pty slave's path (a pyserial URL or an SDK port name), or
        with ``transport="link"`` the ``emu://`` URL (pyserial in this process only)."""
        return self._line.path

    @property
    def link_stats(self) -> LinkStats | None:
        """What the host's thread spent on the in-process link (None on a pty)."""
        return self._line.stats if isinstance(self._line, SerialLink) else None

    def start(self) -> DynamixelEmulator:
        """Start serving the pty; returns self."""
        self._line.start()
        return self

    def close(self) -> None:
        """Stop serving and close the pty (idempotent).

        Raises:
            BaseException: whatever stopped the serving thread (an emulator bug).
        """
        self._line.close()

    def __enter__(self) -> DynamixelEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ physics

    def step(self, n_substeps: int = 1) -> None:
        """Advance the world ``n_substeps`` physics steps, running each servo's position loop
        (goal -> its sim servo, at most every ``servo_period_s``) and the scheduled faults."""
        with self.lock:
            left = n_substeps
            while left > 0:
                k = min(left, self._period_steps)
                self._servo_loop()
                self.world.step(k)
                left -= k
            self._servo_loop()
            self._poll_buses()

    def wait_idle(self, timeout_s: float = 0.5, quiet_s: float = 0.002) -> bool:
        """Wait until every byte the host wrote has been taken and answered (a Sync Write
        has no reply: call this before looking at what it did).  The kernel hands the host's
        bytes to the pty master asynchronously, so "idle" must hold for ``quiet_s`` (a link
        needs no quiet time).
        Returns False on timeout."""
        now = time.perf_counter()
        deadline = now + timeout_s
        if isinstance(self._line, SerialLink):
            # a link serves each write before it returns: only a host thread still in one
            while not self._line.idle():
                if time.perf_counter() >= deadline:
                    return False
                time.sleep(0.0002)
            return True
        quiet_since = now
        while now < deadline:
            if not self._line.idle():
                quiet_since = now
            elif now - quiet_since >= quiet_s:
                return True
            time.sleep(0.0002)
            now = time.perf_counter()
        return False

    def run_for(self, seconds: float) -> None:
        """:meth:`step` for ``seconds`` of simulated time."""
        self.step(max(1, round(seconds / self.world.timestep_s)))

    # ------------------------------------------------------------------ introspection

    def servo_ids(self) -> list[int]:
        """The present IDs of the chain, in chain order."""
        return [s.sid for s in self._servos]

    def register(self, servo_id: int, item: str) -> int:
        """Read a control-table item (fresh measured values included) without the bus.

        Raises:
            KeyError: no such servo or item.
        """
        with self.lock:
            s = self._by_id(servo_id)
            self._snapshot()
            self._refresh_present(s)
            return s.get(item)

    def set_register(self, servo_id: int, item: str, value: int) -> None:
        """Backdoor write of an item (no checks, no side effects): e.g. a Return Delay Time
        left at its factory value, or a status return level of 0."""
        with self.lock:
            self._by_id(servo_id).put(item, value)

    def goal_rad(self, joints: Sequence[str]) -> np.ndarray:
        """Each joint's goal as its servo received it (rad, joint frame; NaN: none yet)."""
        with self.lock:
            out = np.full(len(joints), math.nan)
            for k, joint in enumerate(joints):
                s = self._by_joint(joint)
                out[k] = self._ticks_to_joint(s, s.get("goal_position"))
            return out

    def servo_bus(self, joint: str) -> SimServoBus:
        """The simulated servo behind ``joint`` (its temperature, latch, torque)."""
        return self._by_joint(joint).bus

    def torque_enabled(self, servo_id: int) -> bool:
        """Torque Enable of a servo."""
        with self.lock:
            return self._by_id(servo_id).torque_on

    def all_torque_on(self) -> bool:
        """Whether every servo still on the bus has Torque Enable 1 (at least one is): the
        moment a host has enabled the whole robot (:class:`sim_backend.emulated.EmulatedRobot`)."""
        with self.lock:
            live = [s for s in self._servos if s.online]
            return bool(live) and all(s.torque_on for s in live)

    # ------------------------------------------------------------------ fault injection

    def set_crc_error_rate(self, rate: float) -> None:
        """Corrupt the CRC of this fraction of status packets (needs ``rng``)."""
        self._need_rng(rate)
        self._faults.crc_rate = rate

    def set_drop_rate(self, rate: float) -> None:
        """Drop this fraction of status packets (needs ``rng``)."""
        self._need_rng(rate)
        self._faults.drop_rate = rate

    def drop_next(self, transactions: int) -> None:
        """Send no reply at all to the next ``transactions`` instructions that expect one."""
        self._faults.drop_transactions = transactions

    def delay_next(self, transactions: int, delay_s: float) -> None:
        """Send the replies to the next ``transactions`` instructions ``delay_s`` late."""
        self._faults.late_count = transactions
        self._faults.late_s = delay_s

    def set_late(self, joint: str, delay_s: float) -> None:
        """From now on the joint's servo answers ``delay_s`` late (0: on time).  The servos
        after it in a group read answer when its reply ends, as on the daisy chain, so they
        are late too; those before it are not.

        Raises:
            ValueError: an unknown joint, or a delay that is negative or not finite.
        """
        if not (math.isfinite(delay_s) and delay_s >= 0.0):
            raise ValueError(f"{self.name}: delay must be >= 0 s, got {delay_s}")
        servo = self._by_joint(joint)
        with self.lock:
            self._faults.late_servo = servo if delay_s > 0.0 else None
            self._faults.late_servo_s = delay_s

    def remove_servo(self, servo_id: int) -> None:
        """The servo stops existing on the bus (unplugged): it never answers."""
        self._by_id(servo_id).online = False

    def restore_servo(self, servo_id: int) -> None:
        """Undo :meth:`remove_servo`."""
        for s in self._servos:
            if s.sid == servo_id or s.spec.servo_id == servo_id:
                s.online = True

    def schedule_fault(self, joint: str, kind: str, at_s: float = 0.0) -> None:
        """Latch ``kind`` (``"overheat"`` or ``"overload"``) on ``joint`` once the simulated
        time reaches ``at_s`` (checked by :meth:`step`; 0: at the next one).  An overheated
        servo stays hot: a reboot trips it again until :meth:`set_temperature` cools it.

        Raises:
            ValueError: an unknown joint or kind.
        """
        if kind not in ("overheat", "overload"):
            raise ValueError(
                f"{self.name}: fault kind must be 'overheat' or 'overload', got {kind}"
            )
        self._by_joint(joint)
        with self.lock:
            self._faults.scheduled.append(_Schedule(joint, kind, at_s))

    def temperature_c(self, joint: str) -> float:
        """The joint's modelled servo temperature (°C).

        Raises:
            ValueError: an unknown joint.
        """
        with self.lock:
            bus = self._by_joint(joint).bus
            return float(bus.temperatures_c[bus.index(joint)])

    def set_temperature(self, joint: str, temperature_c: float) -> None:
        """Set a joint's modelled servo temperature (°C), e.g. to cool it before a reboot."""
        with self.lock:
            servo = self._by_joint(joint)
            servo.bus.set_temperature(joint, temperature_c)
            servo.temperature_c = temperature_c

    def silence(self, silent: bool = True) -> None:
        """Stop answering anything (True) or answer again (False)."""
        self._faults.silent = silent

    def close_port(self) -> None:
        """The bus is gone: close the pty's master (hang the link up); the host's next I/O
        fails."""
        self._line.close_master()

    # ------------------------------------------------------------------ serving

    def _on_bytes(self, data: bytes, t_arrival: float) -> None:
        fine_timer_slack()
        faults = self._faults
        if faults.silent:
            self._parser.reset()
            return
        baud = self._line.host_baud() or 0
        if not any(s.baud == baud for s in self._servos):
            # Framing garbage for every servo: nobody understands a host at this rate.
            self.stats.wrong_baud_chunks += 1
            self._parser.reset()
            return
        if self._parser.buffered and t_arrival - self._last_rx > RX_TIMEOUT_S:
            self._parser.drop_partial()  # the rest of that packet never came
        self._last_rx = t_arrival
        self._parser.feed(data)
        byte_s = 10.0 / baud
        while True:
            try:
                packet = self._parser.pop()
            except InstructionCrcError as exc:
                self.stats.crc_errors_received += 1
                self._crc_error_reply(exc, baud, byte_s, t_arrival)
                continue
            except InstructionFrameError:
                self.stats.frame_errors_received += 1
                continue
            if packet is None:
                return
            self.stats.instructions += 1
            end = max(t_arrival, self._wire_free) + packet.wire_bytes * byte_s
            self._wire_free = end
            with self.lock:
                replies, after = self._execute(packet, baud)
            self._emit(replies, end, byte_s)
            for action in after:
                with self.lock:
                    action()

    def _crc_error_reply(
        self, exc: InstructionCrcError, baud: int, byte_s: float, t_arrival: float
    ) -> None:
        with self.lock:
            s = self._addressed(exc.servo_id, baud)
            if s is None or s.level < 2:
                return
            reply = [(s, build_status(s.sid, ERR_CRC | self._alert(s)))]
        self._emit(reply, max(t_arrival, self._wire_free), byte_s)

    def _emit(self, replies: list[tuple[_Servo, bytes]], end: float, byte_s: float) -> None:
        """Apply the reply faults and write the replies when the wire would deliver them."""
        if not replies:
            return
        faults = self._faults
        if faults.drop_transactions > 0:
            faults.drop_transactions -= 1
            self.stats.dropped_replies += len(replies)
            return
        late = faults.late_count > 0
        if late:
            faults.late_count -= 1
        out = bytearray()
        held = bytearray()  # the late servo's reply and those after it
        on_time_end = t = end
        rng = self._rng
        for servo, packet in replies:
            if rng is not None and faults.drop_rate > 0.0 and rng.random() < faults.drop_rate:
                self.stats.dropped_replies += 1
                continue
            if rng is not None and faults.crc_rate > 0.0 and rng.random() < faults.crc_rate:
                packet = packet[:-1] + bytes((packet[-1] ^ int(rng.integers(1, 256)),))
                self.stats.corrupted_replies += 1
            # each servo waits its Return Delay Time after the wire goes quiet
            t += servo.return_delay_s + len(packet) * byte_s
            if held or servo is faults.late_servo:
                held += packet
            else:
                out += packet
                on_time_end = t
            self.stats.status_packets += 1
        self._wire_free = max(self._wire_free, t)
        if late:
            out += held
            held = bytearray()
            on_time_end = t
        if held:
            self.stats.late_replies += 1
            self._line.send_later(
                bytes(held), max(0.0, t + faults.late_servo_s - time.perf_counter())
            )
        if not out:
            return
        if late:
            self.stats.late_replies += 1
            self._line.send_later(bytes(out), max(0.0, t + faults.late_s - time.perf_counter()))
            return
        self._line.send_at(bytes(out), on_time_end if self.pacing else 0.0)

    # ------------------------------------------------------------------ instructions

    def _addressed(self, dev_id: int, baud: int) -> _Servo | None:
        now = time.perf_counter()
        for s in self._servos:
            if s.sid == dev_id and s.online and s.baud == baud and now >= s.offline_until:
                return s
        return None

    def _listening(self, baud: int) -> list[_Servo]:
        now = time.perf_counter()
        return [s for s in self._servos if s.online and s.baud == baud and now >= s.offline_until]

    @staticmethod
    def _alert(s: _Servo) -> int:
        return _ALERT if s.hw_error else 0

    def _execute(self, p: Received, baud: int) -> tuple[list[tuple[_Servo, bytes]], list[_Action]]:
        """Run one instruction; returns the replies in wire order and actions to run after
        they are sent (baud or id changes, reboots)."""
        replies: list[tuple[_Servo, bytes]] = []
        after: list[_Action] = []
        inst, params = p.inst, p.params
        self._snapshot()
        if p.dev_id == _BROADCAST:
            targets = self._listening(baud)
        else:
            one = self._addressed(p.dev_id, baud)
            targets = [one] if one is not None else []
        if not targets:
            return replies, after
        unicast = p.dev_id != _BROADCAST

        def answer(s: _Servo, error: int, data: bytes = b"", *, read_like: bool = False) -> None:
            if not unicast and inst not in (PING,):
                return
            if s.level == 0 and inst != PING:
                return
            if s.level == 1 and not read_like and inst != PING:
                return
            replies.append((s, build_status(s.sid, error | self._alert(s), data)))

        if inst == PING:
            for s in sorted(targets, key=lambda x: x.sid):
                number = s.table.number
                data = bytes((number & 0xFF, number >> 8, s.mem[6]))
                replies.append((s, build_status(s.sid, self._alert(s), data)))
            return replies, after
        if inst in (SYNC_READ, FAST_SYNC_READ, BULK_READ, FAST_BULK_READ):
            if not unicast:
                replies.extend(self._group_read(inst, params, targets))
            return replies, after
        if inst in (SYNC_WRITE, BULK_WRITE):
            if not unicast:
                for s, addr, data in self._group_write_blocks(inst, params, targets):
                    err, post = self._write(s, addr, data)
                    if post is not None and not err:
                        after.append(post)
            return replies, after
        for s in targets:
            if inst == READ:
                if not unicast:
                    continue
                if len(params) != 4:
                    answer(s, ERR_INSTRUCTION, read_like=True)
                    continue
                addr = params[0] | params[1] << 8
                size = params[2] | params[3] << 8
                err, data = self._read(s, addr, size)
                answer(s, err, data, read_like=True)
            elif inst in (WRITE, REG_WRITE):
                if len(params) < 3:
                    answer(s, ERR_INSTRUCTION)
                    continue
                addr = params[0] | params[1] << 8
                if inst == WRITE:
                    err, post = self._write(s, addr, params[2:])
                    answer(s, err)
                    if post is not None and not err:
                        after.append(post)
                else:
                    err = self._check_write(s, addr, params[2:])
                    if not err:
                        s.pending = (addr, bytes(params[2:]))
                        s.put("registered_instruction", 1)
                    answer(s, err)
            elif inst == ACTION:
                if s.pending is None:
                    answer(s, ERR_INSTRUCTION)
                    continue
                addr, data = s.pending
                s.pending = None
                s.put("registered_instruction", 0)
                err, post = self._write(s, addr, data)
                answer(s, err)
                if post is not None and not err:
                    after.append(post)
            elif inst == REBOOT:
                answer(s, 0)
                after.append(self._rebooter(s))
            elif inst == FACTORY_RESET:
                option = params[0] if len(params) == 1 else -1
                if option not in (0xFF, 0x01, 0x02):
                    answer(s, ERR_DATA_RANGE)
                    continue
                if not unicast and option == 0xFF:
                    continue  # firmware 42+: ignored when broadcast
                answer(s, 0)
                after.append(self._resetter(s, option))
            elif inst == CLEAR:
                if bytes(params) != b"\x01\x44\x58\x4c\x22":
                    answer(s, ERR_INSTRUCTION)
                    continue
                self._refresh_present(s)
                if s.get("moving"):
                    answer(s, ERR_RESULT_FAIL)
                    continue
                present = s.get("present_position")
                s.turn_offset += (present // _TICKS_PER_REV) * _TICKS_PER_REV
                answer(s, 0)
            else:
                answer(s, ERR_INSTRUCTION)
        return replies, after

    def _group_read(
        self, inst: int, params: bytes, targets: list[_Servo]
    ) -> list[tuple[_Servo, bytes]]:
        by_id = {s.sid: s for s in targets}
        wanted: list[tuple[int, int, int]] = []
        if inst in (SYNC_READ, FAST_SYNC_READ):
            if len(params) < 5:
                return []
            addr = params[0] | params[1] << 8
            size = params[2] | params[3] << 8
            wanted = [(i, addr, size) for i in params[4:]]
        else:
            if not params or len(params) % 5:
                return []
            for k in range(0, len(params), 5):
                wanted.append(
                    (
                        params[k],
                        params[k + 1] | params[k + 2] << 8,
                        params[k + 3] | params[k + 4] << 8,
                    )
                )
        out: list[tuple[_Servo, bytes]] = []
        if inst in (SYNC_READ, BULK_READ):
            for dev_id, addr, size in wanted:
                s = by_id.get(dev_id)
                if s is None or s.level == 0:
                    continue
                err, data = self._read(s, addr, size)
                out.append((s, build_status(s.sid, err | self._alert(s), data)))
            return out
        pieces: list[tuple[int, int, bytes]] = []
        first: _Servo | None = None
        for dev_id, addr, size in wanted:
            s = by_id.get(dev_id)
            if s is None or s.level == 0:
                break  # the chain of pieces stops at a missing servo
            err, data = self._read(s, addr, size)
            if err:
                data = bytes(size)
            pieces.append((s.sid, err | self._alert(s), data))
            first = first or s
        if first is not None:
            out.append((first, build_fast_status(pieces)))
        return out

    @staticmethod
    def _group_write_blocks(
        inst: int, params: bytes, targets: list[_Servo]
    ) -> list[tuple[_Servo, int, bytes]]:
        by_id = {s.sid: s for s in targets}
        out: list[tuple[_Servo, int, bytes]] = []
        if inst == SYNC_WRITE:
            if len(params) < 4:
                return out
            addr = params[0] | params[1] << 8
            size = params[2] | params[3] << 8
            block = size + 1
            body = params[4:]
            if size == 0 or len(body) % block:
                return out
            for k in range(0, len(body), block):
                s = by_id.get(body[k])
                if s is not None:
                    out.append((s, addr, body[k + 1 : k + block]))
            return out
        k = 0
        while k + 5 <= len(params):
            addr = params[k + 1] | params[k + 2] << 8
            size = params[k + 3] | params[k + 4] << 8
            data = params[k + 5 : k + 5 + size]
            if len(data) != size or size == 0:
                break
            s = by_id.get(params[k])
            if s is not None:
                out.append((s, addr, data))
            k += 5 + size
        return out

    # ------------------------------------------------------------------ the control table

    def _read(self, s: _Servo, addr: int, size: int) -> tuple[int, bytes]:
        owner = s.table.owner
        if size == 0:
            return ERR_DATA_LENGTH, b""
        if addr >= len(owner) or owner[addr] is None or addr + size > len(owner):
            return ERR_ACCESS, b""
        if addr + size > _PRESENT_FROM and addr < 148:
            self._refresh_present(s)
        return 0, bytes(s.mem[addr : addr + size])

    def _check_write(self, s: _Servo, addr: int, data: bytes) -> int:
        """The error number of writing ``data`` at ``addr`` (0: allowed)."""
        owner = s.table.owner
        end = addr + len(data)
        if not data or end > len(owner):
            return ERR_ACCESS if data else ERR_DATA_LENGTH
        a = addr
        while a < end:
            it = owner[a]
            if it is None:
                return ERR_ACCESS
            if it.addr != a or it.addr + it.size > end:
                return ERR_DATA_LENGTH
            if not it.writable:
                return ERR_ACCESS
            if it.addr < _EEPROM_END and s.torque_on:
                return ERR_ACCESS
            value = int.from_bytes(data[a - addr : a - addr + it.size], "little", signed=it.signed)
            if not it.lo <= value <= it.hi:
                return ERR_DATA_RANGE
            err = self._check_limit(s, it.name, value, data, addr)
            if err:
                return err
            a += it.size
        return 0

    @staticmethod
    def _check_limit(s: _Servo, name: str, value: int, data: bytes, addr: int) -> int:
        if name == "operating_mode":
            return 0 if value in s.table.modes else ERR_DATA_RANGE
        if name == "goal_position":
            if s.mem[11] != 3:  # only single-turn position mode has position limits
                return 0
            lo = _limit_after(s, "min_position_limit", data, addr)
            hi = _limit_after(s, "max_position_limit", data, addr)
            return 0 if lo <= value <= hi else ERR_DATA_LIMIT
        limit = _LIMIT_OF.get(name)
        if limit is not None and abs(value) > _limit_after(s, limit, data, addr):
            return ERR_DATA_LIMIT
        return 0

    def _write(self, s: _Servo, addr: int, data: bytes) -> tuple[int, _Action | None]:
        """Check and apply a write; returns the error number and an action to run once the
        status has gone out (a new id or baud rate takes effect after the reply)."""
        err = self._check_write(s, addr, data)
        if err:
            return err, None
        end = addr + len(data)
        old_torque = s.torque_on
        new_id: int | None = None
        new_baud: int | None = None
        a = addr
        while a < end:
            it = s.table.owner[a]
            assert it is not None
            chunk = bytes(data[a - addr : a - addr + it.size])
            value = int.from_bytes(chunk, "little", signed=it.signed)
            if it.name == "id":
                new_id = value
            elif it.name == "baud_rate":
                new_baud = value
            elif it.name == "torque_enable":
                if value == 1 and s.hw_error:
                    return ERR_RESULT_FAIL, None
                if value == 1 and not old_torque:
                    self._torque_on(s)
                elif value == 0 and old_torque:
                    self._torque_off(s)
                s.mem[it.addr] = value
            elif it.name == "goal_position":
                s.mem[it.addr : it.end] = chunk
                s.goal_joint = self._ticks_to_joint(s, value)
            else:
                s.mem[it.addr : it.end] = chunk
            a += it.size
        if new_id is None and new_baud is None:
            return 0, None

        def apply() -> None:
            if new_id is not None:
                s.put("id", new_id)
            if new_baud is not None:
                s.put("baud_rate", new_baud)

        return 0, apply

    # ------------------------------------------------------------------ servo <-> simulation

    def _torque_on(self, s: _Servo) -> None:
        bus = s.bus
        if bus.state is Lifecycle.INACTIVE:
            with contextlib.suppress(HalError):
                bus.activate()
        self._refresh_present(s)
        s.put("goal_position", s.get("present_position"))
        joint = float(self._q[s.index])
        s.goal_joint = joint
        s.setpoint_joint = joint

    def _torque_off(self, s: _Servo) -> None:
        if s.bus.state is Lifecycle.ACTIVE:
            with contextlib.suppress(HalError):
                s.bus.deactivate()

    def _boot_goal(self, s: _Servo) -> None:
        """At power-on Goal Position reads as Present Position."""
        self._refresh_present(s)
        s.put("goal_position", s.get("present_position"))

    def _rebooter(self, s: _Servo) -> _Action:
        def reboot() -> None:
            self._restart(s)
            s.reset(eeprom=False)
            self._snapshot()
            self._boot_goal(s)

        return reboot

    def _resetter(self, s: _Servo, option: int) -> _Action:
        keep = {0xFF: (), 0x01: ("id",), 0x02: ("id", "baud_rate")}[option]

        def reset() -> None:
            self._restart(s)
            s.reset(eeprom=True, keep=keep, factory=True)
            self._snapshot()
            self._boot_goal(s)

        return reset

    def _restart(self, s: _Servo) -> None:
        bus = s.bus
        joint = s.spec.joint
        with contextlib.suppress(HalError):
            if bus.state is Lifecycle.ACTIVE:
                bus.deactivate()
            if bus.state in (Lifecycle.INACTIVE, Lifecycle.FAULT):
                bus.reboot(joint)
            if bus.state is Lifecycle.FAULT:
                bus.recover()
        s.turn_offset = 0
        s.offline_until = time.perf_counter() + self.boot_time_s

    def _ticks_to_joint(self, s: _Servo, ticks: int) -> float:
        raw = ticks - s.get("homing_offset") + s.turn_offset - _CENTRE
        servo_rad = raw * _RAD_PER_TICK
        if s.mem[10] & 1:
            servo_rad = -servo_rad
        return s.spec.direction * (servo_rad - s.spec.zero_offset_rad)

    def _snapshot(self) -> None:
        """Take the joints' state from the world (under the lock), as plain floats."""
        data = self.world.data
        np.take(data.qpos, self._qadr, out=self._q)
        np.take(data.qvel, self._dadr, out=self._v)
        np.take(data.actuator_force, self._act, out=self._f)
        self._ql = self._q.tolist()
        self._vl = self._v.tolist()
        self._fl = self._f.tolist()
        self._tick = int(self.world.time_s * 1000.0) % 32768

    def _refresh_present(self, s: _Servo) -> None:
        """Write the measured items (120-147) from the simulation into the table."""
        i = s.index
        mem = s.mem
        d = s.spec.direction
        servo_rad = s.spec.zero_offset_rad + d * self._ql[i]
        velocity = d * self._vl[i]
        torque = d * self._fl[i]
        if mem[10] & 1:  # Drive Mode: reverse
            servo_rad, velocity, torque = -servo_rad, -velocity, -torque
        homing = _I32.unpack_from(mem, 20)[0]
        ticks = round(servo_rad / _RAD_PER_TICK) + _CENTRE + homing - s.turn_offset
        vel_units = round(velocity / _RADPS_PER_VELOCITY_UNIT)
        stall = s.stall_torque_nm
        if s.table.current_a is None:
            load = max(-1000, min(1000, round(torque / stall * 1000.0)))
        else:
            amps = torque / s.torque_constant_nm_per_a
            load = max(-32768, min(32767, round(amps / s.table.current_a)))
        pwm_limit = _U16.unpack_from(mem, 36)[0]
        pwm = max(-pwm_limit, min(pwm_limit, round(torque / stall * 885.0)))
        moving = abs(vel_units) > _I32.unpack_from(mem, 24)[0]
        goal = _I32.unpack_from(mem, 116)[0]
        in_position = abs(goal - ticks) <= 11
        ramping = not math.isnan(s.setpoint_joint) and s.setpoint_joint != s.goal_joint
        temperature = max(0, min(255, round(s.temperature_c)))
        _PRESENT.pack_into(
            mem,
            _PRESENT_FROM,
            self._tick,  # realtime tick
            1 if moving else 0,
            (1 if in_position else 0) | (2 if ramping else 0),  # moving status
            pwm,
            load,
            vel_units,
            ticks,
            0,  # velocity trajectory (no profile generator is modelled)
            goal,  # position trajectory
            s.voltage_units,
            temperature,
            0,  # backup ready
        )

    def _servo_loop(self) -> None:
        """One period of every servo's position loop: scheduled faults, goal (with Profile
        Velocity) to the sim servo, latches into Hardware Error Status."""
        now = self.world.time_s
        for sched in [f for f in self._faults.scheduled if f.at_s <= now]:
            self._faults.scheduled.remove(sched)
            bus = self._by_joint(sched.joint).bus
            if sched.kind == "overheat":
                bus.inject_overheat(sched.joint)
            else:
                bus.inject_error(sched.joint, ERROR_OVERLOAD)
        dt = self._period_steps * self.world.timestep_s
        members: list[int] = []
        setpoints: list[float] = []
        for s in self._servos:
            if s.bus.state is Lifecycle.ACTIVE and not math.isnan(s.goal_joint):
                profile = _U32.unpack_from(s.mem, 112)[0]  # Profile Velocity
                if profile > 0 and not math.isnan(s.setpoint_joint):
                    step = profile * _RADPS_PER_VELOCITY_UNIT * dt
                    delta = s.goal_joint - s.setpoint_joint
                    s.setpoint_joint += max(-step, min(step, delta))
                else:
                    s.setpoint_joint = s.goal_joint
                members.append(s.index)
                setpoints.append(s.setpoint_joint)
        if members:
            # each sim servo's write, as its own: a failing one (a latch) goes to FAULT alone
            self._group.write(np.array(members, dtype=np.intp), np.array(setpoints))
        self._latch()

    def _poll_buses(self) -> None:
        live = (Lifecycle.INACTIVE, Lifecycle.ACTIVE)
        members = [s.index for s in self._servos if s.bus.state in live]
        if members:
            # advances the thermal models, latches new errors (each servo on its own)
            self._group.read(np.array(members, dtype=np.intp))
        self._latch()

    def _latch(self) -> None:
        """Each servo's temperature and new latched errors from its sim servo into its
        table (Hardware Error Status; a latch switches Torque Enable off)."""
        temperatures = self._group.temperatures_c.tolist()
        latched = self._group.latched_flags.tolist()
        for s, temperature, flags in zip(self._servos, temperatures, latched, strict=True):
            s.temperature_c = temperature
            flags &= 0xFF
            if flags and flags & ~s.hw_error:
                s.mem[70] = s.hw_error | flags
                s.mem[64] = 0

    # ------------------------------------------------------------------ lookups

    def _by_id(self, servo_id: int) -> _Servo:
        for s in self._servos:
            if s.sid == servo_id:
                return s
        raise KeyError(f"{self.name}: no servo with id {servo_id}")

    def _by_joint(self, joint: str) -> _Servo:
        for s in self._servos:
            if s.spec.joint == joint:
                return s
        raise ValueError(f"{self.name}: no servo on joint {joint!r}")

    def _need_rng(self, rate: float) -> None:
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"{self.name}: a rate must be in [0, 1], got {rate}")
        if rate > 0.0 and self._rng is None:
            raise ValueError(f"{self.name}: random faults need a seeded numpy Generator (rng)")
