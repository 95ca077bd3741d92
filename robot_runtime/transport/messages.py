"""Versioned binary messages of the link (layout in ``docs/protocol.md``).

Every message is a 20-byte header and a fixed little-endian body::

    offset size  field
    0      2     magic  b"RR"
    2      1     schema (STATE 1, COMMAND 2, TELEMETRY 3, HEALTH 4, ACK 5, REQUEST 6)
    3      1     version of that schema's body (1; REQUEST 2: it carries its deadline; STATE 1,
                 every value in f64, or 2, the link's compact form in f32)
    4      2     flags (bit 0: STATE carries a simulator truth block; any other bit is unknown)
    6      2     count: joints (STATE, COMMAND), values (TELEMETRY, HEALTH), bytes (ACK, REQUEST)
    8      4     seq: the sender's sequence number of this key (wraps at 2**32)
    12     8     stamp: the sender's monotonic clock when it sent (s; comparable only on one host)

The body's size is a function of the schema, the count and the flags, and decoding checks it
exactly, then the magic, schema, version and flags, the count against what the receiver expects,
and that every value that will be applied is finite.  Anything else raises :class:`MessageError`:
the receiver counts it and drops it, it is never applied.

Encoding packs with :mod:`struct` and numpy views into one buffer per message (a STATE of 14
joints with the simulator's truth is 916 B in version 1, 482 B in version 2, and takes
15-25 µs); decoding copies the arrays out, so nothing keeps a
reference to zenoh's payload.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from robot_runtime.body import Observation
from robot_runtime.errors import MessageError

FloatArray = NDArray[np.float64]

MAGIC = b"RR"
HEADER = struct.Struct("<2sBBHHId")
HEADER_SIZE = HEADER.size  # 20

STATE, COMMAND, TELEMETRY, HEALTH, ACK, REQUEST = 1, 2, 3, 4, 5, 6
SCHEMA_NAMES = {
    STATE: "state",
    COMMAND: "command",
    TELEMETRY: "telemetry",
    HEALTH: "health",
    ACK: "ack",
    REQUEST: "request",
}
VERSION = 1
#: REQUEST's version: 2 carries the call's deadline (1, without one, is still read).
REQUEST_VERSION = 2
#: STATE's versions: 1 carries every value in f64 (recordings: lossless); 2, the compact form
#: the body publishes on the link, carries readings in f32 (times in f64) and only the bytes of
#: the truth text: 482 B instead of 916 B for small14 in the simulator, so that 200 Hz of state
#: fits a congestion-controlled datagram link (QUIC) on a lossy, long-delay network.
STATE_VERSIONS = (1, 2)
#: The version the body publishes on the link.
STATE_WIRE_VERSION = 2
FLAG_TRUTH = 0x0001

#: Most joints a STATE or COMMAND may carry; most values of TELEMETRY; most text bytes.
MAX_JOINTS = 64
MAX_VALUES = 1024
MAX_TEXT = 8192

#: What the body is doing, as STATE and HEALTH carry it.
MODES = ("inactive", "active", "hold", "relaxed", "estop", "fault", "rearm")
MODE_CODE = {name: i for i, name in enumerate(MODES)}

#: STATE fixed part after the header: t, mode, lifecycle, reserved, cmd_seq, cmd_stamp,
#: wrench (6), raw wrench (6), wrench stamp.
_STATE_FIXED = struct.Struct("<dBBHId6d6dd")
#: per joint: position, velocity, effort, temperature, sent (f64 each) + error flags (u32)
_STATE_PER_JOINT = 5 * 8 + 4
#: simulator truth: push (3), tip x z, cop x y, normal force, cop margin, trunk tilt,
#: bar internal force, support (u8), fell (u8 length) + 62 bytes of text.
_TRUTH = struct.Struct("<11dBB62s")
#: STATE version 2 (compact, the link's): t, mode, lifecycle, reserved, cmd_seq, cmd_stamp,
#: wrench stamp (f64 each: times keep their precision), then the four wrench triples in f32.
_STATE2_FIXED = struct.Struct("<dBBHIdd12f")
#: version 2 per joint: position, velocity, effort, temperature, sent (f32 each) + flags (u32)
_STATE2_PER_JOINT = 5 * 4 + 4
#: version 2 truth: the 11 values in f32, support, fell length, then only the text's bytes.
_TRUTH2 = struct.Struct("<11fBB")
_COMMAND_FIXED = struct.Struct("<IId")
_TELEMETRY_FIXED = struct.Struct("<II")
_ACK_FIXED = struct.Struct("<BBH")
#: REQUEST version 2, after the ok/reserved bytes: deadline on the body's clock (s), budget (ms)
_DEADLINE = struct.Struct("<dd")
#: Longest budget a call may carry (ms): ten minutes.
MAX_TTL_MS = 600_000.0

LIFECYCLES = ("unconfigured", "inactive", "active", "fault")

#: HEALTH values, in order (units in the names: _s seconds, _ms milliseconds, counts bare).
HEALTH_FIELDS = (
    "uptime_s",
    "cycles",
    "overruns",
    "rx_ok",
    "rx_bad",
    "rx_stale",
    "watchdog_holds",
    "relaxes",
    "rtt_p50_ms",
    "rtt_p99_ms",
    "period_p50_ms",
    "period_p99_ms",
    "cmd_age_ms",
)


@dataclass(frozen=True, slots=True)
class Header:
    """A decoded header (see the module docstring)."""

    schema: int
    version: int
    flags: int
    count: int
    seq: int
    stamp: float


def _header(
    buf: bytes | bytearray | memoryview, schema: int, versions: tuple[int, ...] = (VERSION,)
) -> Header:
    if len(buf) < HEADER_SIZE:
        raise MessageError(f"{len(buf)} bytes: shorter than the {HEADER_SIZE}-byte header")
    magic, got_schema, version, flags, count, seq, stamp = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise MessageError(f"bad magic {bytes(magic)!r} (expected {MAGIC!r})")
    if got_schema != schema:
        name = SCHEMA_NAMES.get(got_schema, f"unknown schema {got_schema}")
        raise MessageError(f"a {name} message where a {SCHEMA_NAMES[schema]} was expected")
    if version not in versions:
        raise MessageError(
            f"{SCHEMA_NAMES[schema]} version {version}; this build reads version "
            + " or ".join(str(v) for v in versions)
        )
    return Header(got_schema, version, flags, count, seq, stamp)


def peek_header(buf: bytes | bytearray | memoryview) -> Header:
    """The header of any message, checking only its size and magic (for recorders)."""
    if len(buf) < HEADER_SIZE:
        raise MessageError(f"{len(buf)} bytes: shorter than the {HEADER_SIZE}-byte header")
    magic, schema, version, flags, count, seq, stamp = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise MessageError(f"bad magic {bytes(magic)!r} (expected {MAGIC!r})")
    return Header(schema, version, flags, count, seq, stamp)


def _expect_size(buf: bytes | bytearray | memoryview, size: int, what: str) -> None:
    if len(buf) != size:
        raise MessageError(f"{what}: {len(buf)} bytes, expected {size}")


def _expect_no_flags(h: Header) -> None:
    # A flag this build does not know may change the body's meaning: drop the message.
    if h.flags:
        raise MessageError(f"{SCHEMA_NAMES[h.schema]}: unknown flags 0x{h.flags:04x}")


def _utf8_prefix(text: str, limit: int) -> bytes:
    """The UTF-8 bytes of ``text``, cut to at most ``limit`` bytes at a character boundary
    (a cut inside a multi-byte character would make the receiver drop the message)."""
    data = text.encode("utf-8")
    if len(data) <= limit:
        return data
    return data[:limit].decode("utf-8", "ignore").encode("utf-8")


# ----------------------------------------------------------------------------------- STATE


@dataclass(slots=True)
class Truth:
    """What only a simulator knows (see :class:`robot_runtime.loop.TruthSample`)."""

    push_n: FloatArray = field(default_factory=lambda: np.full(3, math.nan))
    tip_x: float = math.nan
    tip_z: float = math.nan
    cop_x: float = math.nan
    cop_y: float = math.nan
    normal_force_n: float = math.nan
    cop_margin_m: float = math.nan
    trunk_tilt_deg: float = math.nan
    bar_internal_n: float = math.nan
    support: int = 0
    fell: str | None = None


@dataclass(slots=True)
class State:
    """One STATE message: the body's readings at body time ``t`` (s).

    Attributes:
        t: body time (s): the plant's time in simulation, time since start on hardware.
        mode: one of :data:`MODES`.
        lifecycle: the servo bus's lifecycle (one of :data:`LIFECYCLES`).
        cmd_seq, cmd_stamp: seq and stamp of the last command the body applied (0, NaN: none);
            the brain's round trip is its clock now minus ``cmd_stamp``.
        force_n, torque_nm: tared wrench, sensor frame (N, N·m); raw_*: untared.
        wrench_stamp: time of the wrench sample (s, body clock).
        position_rad, velocity_radps, effort_nm, temperature_c: per joint, description order.
        sent_rad: the goals last sent to the servos after the safety stage (NaN: none yet).
        error_flags: hardware error bits per joint.
        truth: the simulator's truth (``None`` on hardware).
    """

    n: int
    t: float = math.nan
    mode: str = "inactive"
    lifecycle: str = "unconfigured"
    cmd_seq: int = 0
    cmd_stamp: float = math.nan
    force_n: FloatArray = field(default_factory=lambda: np.full(3, math.nan))
    torque_nm: FloatArray = field(default_factory=lambda: np.full(3, math.nan))
    raw_force_n: FloatArray = field(default_factory=lambda: np.full(3, math.nan))
    raw_torque_nm: FloatArray = field(default_factory=lambda: np.full(3, math.nan))
    wrench_stamp: float = math.nan
    position_rad: FloatArray = field(default_factory=lambda: np.zeros(0))
    velocity_radps: FloatArray = field(default_factory=lambda: np.zeros(0))
    effort_nm: FloatArray = field(default_factory=lambda: np.zeros(0))
    temperature_c: FloatArray = field(default_factory=lambda: np.zeros(0))
    sent_rad: FloatArray = field(default_factory=lambda: np.zeros(0))
    error_flags: NDArray[np.uint32] = field(default_factory=lambda: np.zeros(0, np.uint32))
    truth: Truth | None = None

    @classmethod
    def empty(cls, n: int, truth: bool = False) -> State:
        """A state of ``n`` joints, every reading NaN."""
        nan = math.nan
        return cls(
            n,
            position_rad=np.full(n, nan),
            velocity_radps=np.full(n, nan),
            effort_nm=np.full(n, nan),
            temperature_c=np.full(n, nan),
            sent_rad=np.full(n, nan),
            error_flags=np.zeros(n, np.uint32),
            truth=Truth() if truth else None,
        )


_STATE_ARRAYS = (
    "position_rad",
    "velocity_radps",
    "effort_nm",
    "temperature_c",
    "sent_rad",
    "error_flags",
)


def fill_observation(obs: Observation, msg: State, t: float) -> Observation:
    """Copy a STATE's readings into the loop's ``obs`` (no allocation); returns ``obs``."""
    j = obs.joints
    j.position_rad[:] = msg.position_rad
    j.velocity_radps[:] = msg.velocity_radps
    j.effort_nm[:] = msg.effort_nm
    j.temperature_c[:] = msg.temperature_c
    j.error_flags[:] = msg.error_flags
    j.stamp_s = msg.t
    obs.wrench.force_n[:] = msg.force_n
    obs.wrench.torque_nm[:] = msg.torque_nm
    obs.wrench.stamp_s = msg.wrench_stamp
    obs.wrench_raw.force_n[:] = msg.raw_force_n
    obs.wrench_raw.torque_nm[:] = msg.raw_torque_nm
    obs.wrench_raw.stamp_s = msg.wrench_stamp
    obs.t = t
    return obs


def state_size(n: int, truth: bool, version: int = VERSION, text_bytes: int = 0) -> int:
    """Bytes of a STATE message of ``n`` joints in ``version`` (1 or 2).

    ``text_bytes`` is the length of the truth text in UTF-8 (version 2 carries only those
    bytes; version 1 always 62).
    """
    if version == 1:
        return (
            HEADER_SIZE + _STATE_FIXED.size + n * _STATE_PER_JOINT + (_TRUTH.size if truth else 0)
        )
    if version == 2:
        extra = _TRUTH2.size + text_bytes if truth else 0
        return HEADER_SIZE + _STATE2_FIXED.size + n * _STATE2_PER_JOINT + extra
    raise ValueError(f"state version {version}; versions are {STATE_VERSIONS}")


def encode_state(msg: State, seq: int, stamp: float, version: int = VERSION) -> bytes:
    """The bytes of ``msg`` with header ``seq`` and ``stamp`` (sender's monotonic s).

    ``version`` 1 keeps every value in f64 (what recordings store); 2 is the link's compact
    form (readings in f32, times in f64: :data:`STATE_VERSIONS`). ``truth.fell`` longer than 62
    UTF-8 bytes is cut at a character boundary.

    Raises:
        ValueError: more than :data:`MAX_JOINTS` joints, a per-joint array whose shape is not
            ``(n,)``, or an unknown version.
    """
    n = msg.n
    if not 0 <= n <= MAX_JOINTS:
        raise ValueError(f"state of {n} joints; at most {MAX_JOINTS}")
    if version not in STATE_VERSIONS:
        raise ValueError(f"state version {version}; versions are {STATE_VERSIONS}")
    arrays: tuple[NDArray[np.generic], ...] = (
        msg.position_rad, msg.velocity_radps, msg.effort_nm, msg.temperature_c, msg.sent_rad,
        msg.error_flags,
    )  # fmt: skip
    for name, a in zip(_STATE_ARRAYS, arrays, strict=True):
        # numpy would silently broadcast a 1-element array over every joint
        if a.shape != (n,):
            raise ValueError(f"state.{name}: shape {a.shape}, expected ({n},)")
    truth = msg.truth
    fell = _utf8_prefix(truth.fell or "", 62) if truth is not None else b""
    buf = bytearray(state_size(n, truth is not None, version, len(fell)))
    HEADER.pack_into(
        buf, 0, MAGIC, STATE, version, FLAG_TRUTH if truth is not None else 0, n,
        seq & 0xFFFFFFFF, stamp,
    )  # fmt: skip
    with np.errstate(over="ignore"):  # version 2: a reading beyond f32's range travels as inf
        _pack_state(buf, msg, version, fell)
    return bytes(buf)


def _pack_state(buf: bytearray, msg: State, version: int, fell: bytes) -> None:
    n, truth = msg.n, msg.truth
    mode, lifecycle = MODE_CODE[msg.mode], LIFECYCLES.index(msg.lifecycle)
    wrench = (*msg.force_n, *msg.torque_nm, *msg.raw_force_n, *msg.raw_torque_nm)
    if version == 1:
        _STATE_FIXED.pack_into(
            buf, HEADER_SIZE, msg.t, mode, lifecycle, 0, msg.cmd_seq & 0xFFFFFFFF,
            msg.cmd_stamp, *wrench, msg.wrench_stamp,
        )  # fmt: skip
        off, dtype, size = HEADER_SIZE + _STATE_FIXED.size, "<f8", 8
    else:
        _STATE2_FIXED.pack_into(
            buf, HEADER_SIZE, msg.t, mode, lifecycle, 0, msg.cmd_seq & 0xFFFFFFFF,
            msg.cmd_stamp, msg.wrench_stamp, *np.asarray(wrench, np.float32).tolist(),
        )  # fmt: skip
        off, dtype, size = HEADER_SIZE + _STATE2_FIXED.size, "<f4", 4
    block = np.frombuffer(buf, dtype=dtype, count=5 * n, offset=off).reshape(5, n)
    block[0] = msg.position_rad
    block[1] = msg.velocity_radps
    block[2] = msg.effort_nm
    block[3] = msg.temperature_c
    block[4] = msg.sent_rad
    off += 5 * size * n
    np.frombuffer(buf, dtype="<u4", count=n, offset=off)[:] = msg.error_flags
    off += 4 * n
    if truth is None:
        return
    values = (
        *truth.push_n, truth.tip_x, truth.tip_z, truth.cop_x, truth.cop_y, truth.normal_force_n,
        truth.cop_margin_m, truth.trunk_tilt_deg, truth.bar_internal_n,
    )  # fmt: skip
    length = len(fell) if truth.fell is not None else 255
    if version == 1:
        _TRUTH.pack_into(buf, off, *values, truth.support & 0xFF, length, fell)
    else:
        values32 = np.asarray(values, np.float32).tolist()
        _TRUTH2.pack_into(buf, off, *values32, truth.support & 0xFF, length)
        off += _TRUTH2.size
        buf[off : off + len(fell)] = fell


def decode_state(buf: bytes | bytearray | memoryview, n: int) -> tuple[Header, State]:
    """Header and body of a STATE message of ``n`` joints, version 1 or 2 (values in f64).

    Raises:
        MessageError: wrong size, magic, schema, version or joint count (more than
            :data:`MAX_JOINTS`, or not ``n``); unknown flags; an unknown mode or lifecycle
            code; a truth text longer than 62 bytes or not UTF-8.
    """
    h = _header(buf, STATE, STATE_VERSIONS)
    if h.count > MAX_JOINTS:
        raise MessageError(f"state of {h.count} joints; at most {MAX_JOINTS}")
    if h.count != n:
        raise MessageError(f"state of {h.count} joints; this robot has {n}")
    truth = bool(h.flags & FLAG_TRUTH)
    if h.flags & ~FLAG_TRUTH:
        raise MessageError(f"state: unknown flags 0x{h.flags:04x}")
    if h.version == 1:
        _expect_size(buf, state_size(n, truth), "state")
        v = _STATE_FIXED.unpack_from(buf, HEADER_SIZE)
        t, mode, lifecycle, cmd_seq, cmd_stamp = v[0], v[1], v[2], v[4], v[5]
        wrench, wrench_stamp = v[6:18], v[18]
        off, dtype, size = HEADER_SIZE + _STATE_FIXED.size, "<f8", 8
    else:
        text_bytes = 0
        if truth:
            at = HEADER_SIZE + _STATE2_FIXED.size + n * _STATE2_PER_JOINT + _TRUTH2.size - 1
            if len(buf) > at:
                length = buf[at]
                if length != 255 and length > 62:
                    raise MessageError(f"state: truth text length {length} > 62")
                text_bytes = 0 if length == 255 else length
        _expect_size(buf, state_size(n, truth, 2, text_bytes), "state")
        v = _STATE2_FIXED.unpack_from(buf, HEADER_SIZE)
        t, mode, lifecycle, cmd_seq, cmd_stamp = v[0], v[1], v[2], v[4], v[5]
        wrench, wrench_stamp = v[7:19], v[6]
        off, dtype, size = HEADER_SIZE + _STATE2_FIXED.size, "<f4", 4
    if mode >= len(MODES) or lifecycle >= len(LIFECYCLES):
        raise MessageError(f"state: unknown mode {mode} or lifecycle {lifecycle}")
    block = np.frombuffer(buf, dtype=dtype, count=5 * n, offset=off).reshape(5, n)
    off += 5 * size * n
    flags = np.frombuffer(buf, dtype="<u4", count=n, offset=off).astype(np.uint32)
    off += 4 * n
    msg = State(
        n, t, MODES[mode], LIFECYCLES[lifecycle], cmd_seq, cmd_stamp,
        np.array(wrench[0:3], np.float64), np.array(wrench[3:6], np.float64),
        np.array(wrench[6:9], np.float64), np.array(wrench[9:12], np.float64), wrench_stamp,
        block[0].astype(np.float64), block[1].astype(np.float64),
        block[2].astype(np.float64), block[3].astype(np.float64),
        block[4].astype(np.float64), flags,
    )  # fmt: skip
    if truth:
        if h.version == 1:
            tv = _TRUTH.unpack_from(buf, off)
            fell_len, text = tv[12], bytes(tv[13])
        else:
            tv = _TRUTH2.unpack_from(buf, off)
            fell_len, text = tv[12], bytes(buf[off + _TRUTH2.size :])
        if fell_len != 255 and fell_len > 62:
            raise MessageError(f"state: truth text length {fell_len} > 62")
        try:
            fell = None if fell_len == 255 else text[:fell_len].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MessageError(f"state: truth text is not UTF-8: {exc}") from None
        msg.truth = Truth(
            np.array(tv[0:3], np.float64), tip_x=tv[3], tip_z=tv[4], cop_x=tv[5], cop_y=tv[6],
            normal_force_n=tv[7], cop_margin_m=tv[8], trunk_tilt_deg=tv[9],
            bar_internal_n=tv[10], support=tv[11], fell=fell,
        )  # fmt: skip
    return h, msg


# --------------------------------------------------------------------------------- COMMAND


@dataclass(slots=True)
class Command:
    """One COMMAND message: joint goals (rad, description order).

    Attributes:
        goal_rad: the goals the brain asks for (the body's safety stage limits them).
        state_seq, state_stamp: seq and stamp of the STATE this answers (the body's round
            trip is its clock now minus ``state_stamp``).
    """

    goal_rad: FloatArray
    state_seq: int = 0
    state_stamp: float = math.nan


def command_size(n: int) -> int:
    """Bytes of a COMMAND message of ``n`` joints."""
    return HEADER_SIZE + _COMMAND_FIXED.size + 8 * n


def encode_command(msg: Command, seq: int, stamp: float) -> bytes:
    """The bytes of ``msg`` (goals are not checked here: the receiver drops a non-finite one).

    Raises:
        ValueError: more than :data:`MAX_JOINTS` goals.
    """
    n = len(msg.goal_rad)
    if n > MAX_JOINTS:
        raise ValueError(f"command of {n} joints; at most {MAX_JOINTS}")
    buf = bytearray(command_size(n))
    HEADER.pack_into(buf, 0, MAGIC, COMMAND, VERSION, 0, n, seq & 0xFFFFFFFF, stamp)
    _COMMAND_FIXED.pack_into(buf, HEADER_SIZE, msg.state_seq & 0xFFFFFFFF, 0, msg.state_stamp)
    off = HEADER_SIZE + _COMMAND_FIXED.size
    np.frombuffer(buf, dtype="<f8", count=n, offset=off)[:] = msg.goal_rad
    return bytes(buf)


def decode_command(buf: bytes | bytearray | memoryview, n: int) -> tuple[Header, Command]:
    """Header and body of a COMMAND of ``n`` joints.

    Raises:
        MessageError: wrong size, magic, schema, version or joint count (more than
            :data:`MAX_JOINTS`, or not ``n``), unknown flags, or a goal that is not finite.
    """
    h = _header(buf, COMMAND)
    if h.count > MAX_JOINTS:
        raise MessageError(f"command of {h.count} joints; at most {MAX_JOINTS}")
    if h.count != n:
        raise MessageError(f"command of {h.count} joints; this robot has {n}")
    _expect_no_flags(h)
    _expect_size(buf, command_size(n), "command")
    state_seq, _reserved, state_stamp = _COMMAND_FIXED.unpack_from(buf, HEADER_SIZE)
    off = HEADER_SIZE + _COMMAND_FIXED.size
    goal = np.frombuffer(buf, dtype="<f8", count=n, offset=off).astype(np.float64)
    if not np.all(np.isfinite(goal)):
        bad = np.flatnonzero(~np.isfinite(goal)).tolist()
        raise MessageError(f"command: non-finite goal at joint index {bad}")
    return h, Command(goal, state_seq, state_stamp)


# ------------------------------------------------------------------------------- TELEMETRY


def columns_crc(columns: tuple[str, ...]) -> int:
    """CRC-32 of the column names (comma-joined UTF-8): a receiver checks it knows the layout."""
    return zlib.crc32(",".join(columns).encode("utf-8"))


def encode_telemetry(values: FloatArray, crc: int, seq: int, stamp: float) -> bytes:
    """A TELEMETRY message: one trace row ``values`` of the layout whose CRC is ``crc``."""
    n = len(values)
    if n > MAX_VALUES:
        raise ValueError(f"telemetry of {n} values; at most {MAX_VALUES}")
    buf = bytearray(HEADER_SIZE + _TELEMETRY_FIXED.size + 8 * n)
    HEADER.pack_into(buf, 0, MAGIC, TELEMETRY, VERSION, 0, n, seq & 0xFFFFFFFF, stamp)
    _TELEMETRY_FIXED.pack_into(buf, HEADER_SIZE, crc, 0)
    off = HEADER_SIZE + _TELEMETRY_FIXED.size
    np.frombuffer(buf, dtype="<f8", count=n, offset=off)[:] = values
    return bytes(buf)


def decode_telemetry(
    buf: bytes | bytearray | memoryview, crc: int | None = None
) -> tuple[Header, int, FloatArray]:
    """Header, column CRC and values of a TELEMETRY message (values may be NaN).

    Raises:
        MessageError: wrong size, magic, schema or version; unknown flags; more than
            :data:`MAX_VALUES`; a column CRC other than ``crc`` (when given).
    """
    h = _header(buf, TELEMETRY)
    _expect_no_flags(h)
    if h.count > MAX_VALUES:
        raise MessageError(f"telemetry of {h.count} values; at most {MAX_VALUES}")
    _expect_size(buf, HEADER_SIZE + _TELEMETRY_FIXED.size + 8 * h.count, "telemetry")
    got_crc, _ = _TELEMETRY_FIXED.unpack_from(buf, HEADER_SIZE)
    if crc is not None and got_crc != crc:
        raise MessageError(f"telemetry columns 0x{got_crc:08x}, expected 0x{crc:08x}")
    off = HEADER_SIZE + _TELEMETRY_FIXED.size
    values = np.frombuffer(buf, dtype="<f8", count=h.count, offset=off).astype(np.float64)
    return h, got_crc, values


# ---------------------------------------------------------------------------------- HEALTH


def encode_health(role: str, mode: str, values: dict[str, float], seq: int, stamp: float) -> bytes:
    """A HEALTH message of ``role`` (index in keys.ROLES) with :data:`HEALTH_FIELDS` values
    (missing ones NaN)."""
    from robot_runtime.transport.keys import ROLES

    n = len(HEALTH_FIELDS)
    buf = bytearray(HEADER_SIZE + _ACK_FIXED.size + 8 * n)
    HEADER.pack_into(buf, 0, MAGIC, HEALTH, VERSION, 0, n, seq & 0xFFFFFFFF, stamp)
    _ACK_FIXED.pack_into(buf, HEADER_SIZE, ROLES.index(role), MODE_CODE[mode], 0)
    off = HEADER_SIZE + _ACK_FIXED.size
    arr = np.frombuffer(buf, dtype="<f8", count=n, offset=off)
    for i, name in enumerate(HEALTH_FIELDS):
        arr[i] = float(values.get(name, math.nan))
    return bytes(buf)


def decode_health(buf: bytes | bytearray | memoryview) -> tuple[Header, str, str, dict[str, float]]:
    """Header, role, mode and values of a HEALTH message.

    Raises:
        MessageError: wrong size, magic, schema, version, field count, role or mode; unknown
            flags.
    """
    from robot_runtime.transport.keys import ROLES

    h = _header(buf, HEALTH)
    _expect_no_flags(h)
    n = len(HEALTH_FIELDS)
    if h.count != n:
        raise MessageError(f"health of {h.count} values; version {VERSION} has {n}")
    _expect_size(buf, HEADER_SIZE + _ACK_FIXED.size + 8 * n, "health")
    role, mode, _ = _ACK_FIXED.unpack_from(buf, HEADER_SIZE)
    if role >= len(ROLES) or mode >= len(MODES):
        raise MessageError(f"health: unknown role {role} or mode {mode}")
    off = HEADER_SIZE + _ACK_FIXED.size
    arr = np.frombuffer(buf, dtype="<f8", count=n, offset=off)
    return h, ROLES[role], MODES[mode], dict(zip(HEALTH_FIELDS, arr.tolist(), strict=True))


# ------------------------------------------------------------------------ ACK and REQUEST


def _encode_text(
    schema: int,
    ok: bool,
    text: str,
    seq: int,
    stamp: float,
    deadline: tuple[float, float] | None = None,
) -> bytes:
    data = text.encode("utf-8")
    if len(data) > MAX_TEXT:
        data = _utf8_prefix(text, MAX_TEXT - 3) + b"..."
    extra = 0 if deadline is None else _DEADLINE.size
    version = VERSION if deadline is None else REQUEST_VERSION
    off = HEADER_SIZE + _ACK_FIXED.size
    buf = bytearray(off + extra + len(data))
    HEADER.pack_into(buf, 0, MAGIC, schema, version, 0, len(data), seq & 0xFFFFFFFF, stamp)
    _ACK_FIXED.pack_into(buf, HEADER_SIZE, 1 if ok else 0, 0, 0)
    if deadline is not None:
        _DEADLINE.pack_into(buf, off, *deadline)
    buf[off + extra :] = data
    return bytes(buf)


def _decode_text(
    buf: bytes | bytearray | memoryview, schema: int, versions: tuple[int, ...] = (VERSION,)
) -> tuple[Header, bool, str]:
    h = _header(buf, schema, versions)
    _expect_no_flags(h)
    if h.count > MAX_TEXT:
        raise MessageError(f"{SCHEMA_NAMES[schema]}: {h.count} text bytes; at most {MAX_TEXT}")
    off = HEADER_SIZE + _ACK_FIXED.size + (_DEADLINE.size if h.version == 2 else 0)
    _expect_size(buf, off + h.count, SCHEMA_NAMES[schema])
    ok, _, _ = _ACK_FIXED.unpack_from(buf, HEADER_SIZE)
    if ok > 1:
        raise MessageError(f"{SCHEMA_NAMES[schema]}: ok flag {ok}")
    try:
        text = bytes(buf[off:]).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MessageError(f"{SCHEMA_NAMES[schema]}: text is not UTF-8: {exc}") from None
    return h, bool(ok), text


def encode_ack(ok: bool, text: str, seq: int = 0, stamp: float = 0.0) -> bytes:
    """A service's reply: ``ok`` and words (a JSON object for ``status``)."""
    return _encode_text(ACK, ok, text, seq, stamp)


def decode_ack(buf: bytes | bytearray | memoryview) -> tuple[Header, bool, str]:
    """Header, ok flag and text of an ACK.

    Raises:
        MessageError: wrong size, magic, schema or version; unknown flags; more than
            :data:`MAX_TEXT` bytes; an ok byte other than 0 or 1; text that is not UTF-8.
    """
    return _decode_text(buf, ACK)


def ack_words(text: str) -> str:
    """The words of an ACK without a leading verdict (``"refused: "``, ``"ok: "``), for a
    caller that states the verdict itself (``enable: refused: the e-stop is latched``)."""
    words = text.strip()
    head, sep, rest = words.partition(":")
    if sep and head.strip().lower() in ("ok", "refused"):
        return rest.strip()
    return words


@dataclass(frozen=True, slots=True)
class Request:
    """A decoded service call (REQUEST).

    Attributes:
        header: its header (``stamp``: the caller's monotonic clock when it sent, s).
        text: the arguments (a JSON object, or empty).
        deadline_s: the latest time the body may execute it, on the body's monotonic clock
            (s), as the caller estimated it from STATE stamps; NaN: not given.
        ttl_ms: the caller's budget from the body's receipt (ms); NaN: not given (a
            version 1 REQUEST gives neither: it never expires).
    """

    header: Header
    text: str
    deadline_s: float = math.nan
    ttl_ms: float = math.nan

    def late_by_s(self, now: float, received_s: float) -> float:
        """How late (s, > 0) a call taken at ``now`` is, the body having received it at
        ``received_s`` (both the body's monotonic clock); <= 0 or NaN: in time."""
        late = math.nan
        if math.isfinite(self.deadline_s):
            late = now - self.deadline_s
        if math.isfinite(self.ttl_ms):
            by_ttl = now - (received_s + self.ttl_ms * 1e-3)
            late = by_ttl if not math.isfinite(late) else max(late, by_ttl)
        return late


def encode_request(
    args: str = "",
    seq: int = 0,
    stamp: float = 0.0,
    *,
    deadline_s: float = math.nan,
    ttl_ms: float = math.nan,
) -> bytes:
    """A service call's payload (REQUEST version 2): arguments as text (a JSON object, or
    empty), the deadline on the body's clock (s) and the budget from its receipt (ms), each
    NaN when not known (see :class:`Request`).

    Raises:
        MessageError: a deadline or budget that is infinite, or a budget out of
            (0, :data:`MAX_TTL_MS`].
    """
    _check_deadline(deadline_s, ttl_ms)
    return _encode_text(REQUEST, True, args, seq, stamp, (deadline_s, ttl_ms))


def _check_deadline(deadline_s: float, ttl_ms: float) -> None:
    if math.isinf(deadline_s):
        raise MessageError(f"request: deadline_s {deadline_s} is not finite (NaN: none)")
    if not math.isnan(ttl_ms) and not 0.0 < ttl_ms <= MAX_TTL_MS:
        raise MessageError(f"request: ttl_ms {ttl_ms} out of (0, {MAX_TTL_MS:g}] (NaN: none)")


def decode_call(buf: bytes | bytearray | memoryview) -> Request:
    """A REQUEST of version 2 (with its deadline) or 1 (without: it never expires).

    Raises:
        MessageError: as :func:`decode_ack`, another version, or a deadline that is infinite
            or a budget out of (0, :data:`MAX_TTL_MS`] ms.
    """
    h, _ok, text = _decode_text(buf, REQUEST, (REQUEST_VERSION, 1))
    if h.version == 1:
        return Request(h, text)
    deadline_s, ttl_ms = _DEADLINE.unpack_from(buf, HEADER_SIZE + _ACK_FIXED.size)
    _check_deadline(deadline_s, ttl_ms)
    return Request(h, text, deadline_s, ttl_ms)


def decode_request(buf: bytes | bytearray | memoryview) -> tuple[Header, str]:
    """Header and argument text of a REQUEST (version 2 or 1; :func:`decode_call` gives the
    deadline too).

    Raises:
        MessageError: as :func:`decode_call`.
    """
    req = decode_call(buf)
    return req.header, req.text
