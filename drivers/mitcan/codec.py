"""Pure codec of the MIT ("mini-cheetah") CAN actuator protocol: values <-> payload bytes.

No I/O, no clock.  Byte layouts, the float <-> integer mapping and the error codes follow the
protocol reference (``protocols/README.md`` section 2.2; Ben Katz's ``motorcontrol`` firmware).

Host -> actuator, standard id = the actuator's CAN id, always 8 bytes:

* three special frames, ``FF FF FF FF FF FF FF FC`` (enter motor mode), ``... FD`` (exit
  motor mode), ``... FE`` (set the present position as zero);
* every other frame is an impedance command ``(p_des, v_des, Kp, Kd, τ_ff)``: p 16 bits, the
  others 12 bits, packed big-endian across byte boundaries.

Actuator -> host, one reply to every frame: byte 0 the actuator's id, position 16 bits,
velocity 12, torque 12; the 8-byte variant adds the temperature (byte 6) and an error code
(byte 7, :data:`ERROR_CODES`).

Float <-> integer exactly as the firmware's ``math_ops.c`` computes it, in IEEE single
precision (every intermediate rounded to float32, then truncated toward zero), after clamping
to the range (the firmware's caller does not clamp; the host must).  The position code is also
capped at ``2**16 - 3`` so no command can read as a special frame.

Every malformed payload raises a :class:`FrameError` subclass; nothing else is raised for
bytes of any content.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

from drivers.mitcan.config import MitRanges

P_BITS: Final = 16
V_BITS: Final = 12
KP_BITS: Final = 12
KD_BITS: Final = 12
T_BITS: Final = 12
#: Highest position code a command may carry: 0xFFFE and 0xFFFF (with every other field at
#: its maximum) could make the frame read as a special frame.
P_CODE_MAX: Final = (1 << P_BITS) - 3

COMMAND_LENGTH: Final = 8
REPLY_LENGTHS: Final = (6, 8)

_SPECIAL_PREFIX: Final = b"\xff" * 7


class SpecialFrame(enum.Enum):
    """The three special host frames, by their last byte."""

    ENTER_MOTOR_MODE = 0xFC
    EXIT_MOTOR_MODE = 0xFD
    ZERO_POSITION = 0xFE

    @property
    def payload(self) -> bytes:
        """The frame's 8 data bytes."""
        return _SPECIAL_PREFIX + bytes((self.value,))


ENTER_MOTOR_MODE: Final = SpecialFrame.ENTER_MOTOR_MODE.payload
EXIT_MOTOR_MODE: Final = SpecialFrame.EXIT_MOTOR_MODE.payload
ZERO_POSITION: Final = SpecialFrame.ZERO_POSITION.payload

#: Error codes of the 8-byte reply (as the TMotorCANControl client reads them).
ERROR_CODES: Final[Mapping[int, str]] = {
    0: "no error",
    1: "over-temperature",
    2: "over-current",
    3: "over-voltage",
    4: "under-voltage",
    5: "encoder fault",
    6: "phase-current imbalance",
}
ERROR_NONE: Final = 0
ERROR_OVER_TEMPERATURE: Final = 1
ERROR_OVER_CURRENT: Final = 2


class FrameError(ValueError):
    """A payload that is not a valid frame of the protocol."""


class FrameLengthError(FrameError):
    """A payload of the wrong length."""


class UnknownIdError(FrameError):
    """A reply whose byte 0 is not the id of a configured actuator.

    Attributes:
        motor_id: the id found.
    """

    def __init__(self, motor_id: int) -> None:
        self.motor_id = motor_id
        super().__init__(f"reply from unknown CAN id 0x{motor_id:02X}")


class FieldRangeError(FrameError):
    """A field whose value the protocol does not allow (an unknown error code, a reserved
    position code)."""


def describe_error(code: int) -> str:
    """Words for an error code of the reply."""
    return ERROR_CODES.get(code, f"unknown error code {code}")


# ---------------------------------------------------------------------- float <-> integer

_F32: Final = struct.Struct("<f")


def _f32(x: float) -> float:
    """``x`` rounded to IEEE single precision (exact emulation of one float32 operation when
    applied to the double result of +, -, * or / of float32 operands)."""
    return float(_F32.unpack(_F32.pack(x))[0])


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """The firmware's ``float_to_uint``: ``(int)((x - x_min) * (2^bits - 1) / span)`` in
    float32, truncated, after clamping ``x`` to ``[x_min, x_max]``.

    Raises:
        FieldRangeError: ``x`` is NaN.
    """
    if math.isnan(x):
        raise FieldRangeError("cannot pack NaN")
    lo = _f32(x_min)
    hi = _f32(x_max)
    xc = _f32(min(max(x, x_min), x_max))
    span = _f32(hi - lo)
    scaled = _f32(_f32(xc - lo) * float((1 << bits) - 1))
    code = int(_f32(scaled / span))
    return min(max(code, 0), (1 << bits) - 1)


def uint_to_float(code: int, x_min: float, x_max: float, bits: int) -> float:
    """The firmware's ``uint_to_float``: ``code * span / (2^bits - 1) + x_min`` in float32."""
    lo = _f32(x_min)
    span = _f32(_f32(x_max) - lo)
    return _f32(_f32(_f32(float(code) * span) / float((1 << bits) - 1)) + lo)


# ---------------------------------------------------------------------- commands


@dataclass(frozen=True, slots=True)
class MitCommand:
    """One impedance command, actuator frame: the firmware runs
    ``τ = kp·(p_rad - p) + kd·(v_radps - v) + t_nm``.

    Attributes:
        p_rad: position goal (rad).
        v_radps: velocity goal (rad/s).
        kp: position gain (N·m/rad).
        kd: velocity gain (N·m·s/rad).
        t_nm: feed-forward torque (N·m).
    """

    p_rad: float
    v_radps: float
    kp: float
    kd: float
    t_nm: float


def command_codes(cmd: MitCommand, ranges: MitRanges) -> tuple[int, int, int, int, int]:
    """The five integer fields of ``cmd`` (p capped at :data:`P_CODE_MAX`).

    Raises:
        FieldRangeError: a value is NaN.
    """
    p = min(float_to_uint(cmd.p_rad, -ranges.p_max_rad, ranges.p_max_rad, P_BITS), P_CODE_MAX)
    v = float_to_uint(cmd.v_radps, -ranges.v_max_radps, ranges.v_max_radps, V_BITS)
    kp = float_to_uint(cmd.kp, 0.0, ranges.kp_max, KP_BITS)
    kd = float_to_uint(cmd.kd, 0.0, ranges.kd_max, KD_BITS)
    t = float_to_uint(cmd.t_nm, -ranges.t_max_nm, ranges.t_max_nm, T_BITS)
    return p, v, kp, kd, t


def pack_command_codes(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    """The 8 data bytes of a command from its integer fields.

    Raises:
        FieldRangeError: a field does not fit its width, or p exceeds :data:`P_CODE_MAX`.
    """
    for name, value, bits in (("p", p, P_BITS), ("v", v, V_BITS), ("kp", kp, KP_BITS),
                              ("kd", kd, KD_BITS), ("t", t, T_BITS)):  # fmt: skip
        if not 0 <= value < (1 << bits):
            raise FieldRangeError(f"field {name} = {value} does not fit {bits} bits")
    if p > P_CODE_MAX:
        raise FieldRangeError(f"position code 0x{p:04X} is reserved (> 0x{P_CODE_MAX:04X})")
    return bytes(
        (
            p >> 8,
            p & 0xFF,
            v >> 4,
            ((v & 0xF) << 4) | (kp >> 8),
            kp & 0xFF,
            kd >> 4,
            ((kd & 0xF) << 4) | (t >> 8),
            t & 0xFF,
        )
    )


def pack_command(cmd: MitCommand, ranges: MitRanges) -> bytes:
    """The 8 data bytes of an impedance command (values clamped to ``ranges``).

    Raises:
        FieldRangeError: a value is NaN.
    """
    return pack_command_codes(*command_codes(cmd, ranges))


def special_frame(data: bytes) -> SpecialFrame | None:
    """Which special frame ``data`` is, or ``None`` for anything else."""
    if len(data) == COMMAND_LENGTH and data[:7] == _SPECIAL_PREFIX:
        try:
            return SpecialFrame(data[7])
        except ValueError:
            return None
    return None


def unpack_command_codes(data: bytes) -> tuple[int, int, int, int, int]:
    """The five integer fields of a command payload.

    Raises:
        FrameLengthError: not 8 bytes.
        FieldRangeError: a special frame, or a reserved position code.
    """
    if len(data) != COMMAND_LENGTH:
        raise FrameLengthError(f"a command has {COMMAND_LENGTH} bytes, got {len(data)}")
    if special_frame(data) is not None:
        raise FieldRangeError("a special frame is not an impedance command")
    p = (data[0] << 8) | data[1]
    if p > P_CODE_MAX:
        raise FieldRangeError(f"position code 0x{p:04X} is reserved (> 0x{P_CODE_MAX:04X})")
    v = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return p, v, kp, kd, t


def unpack_command(data: bytes, ranges: MitRanges) -> MitCommand:
    """Decode an impedance command (as the actuator does).

    Raises:
        FrameError: as :func:`unpack_command_codes`.
    """
    p, v, kp, kd, t = unpack_command_codes(data)
    return MitCommand(
        uint_to_float(p, -ranges.p_max_rad, ranges.p_max_rad, P_BITS),
        uint_to_float(v, -ranges.v_max_radps, ranges.v_max_radps, V_BITS),
        uint_to_float(kp, 0.0, ranges.kp_max, KP_BITS),
        uint_to_float(kd, 0.0, ranges.kd_max, KD_BITS),
        uint_to_float(t, -ranges.t_max_nm, ranges.t_max_nm, T_BITS),
    )


# ---------------------------------------------------------------------- replies


@dataclass(frozen=True, slots=True)
class MitReply:
    """One decoded reply, actuator frame.

    Attributes:
        motor_id: the actuator's CAN id (byte 0).
        position_rad, velocity_radps, torque_nm: its state when the frame arrived.
        temperature_c: the temperature byte plus the offset given to :func:`parse_reply`;
            NaN in a 6-byte reply.
        error_code: byte 7 (:data:`ERROR_CODES`); 0 in a 6-byte reply.
        position_code: the raw 16-bit position (a command with this code holds exactly here).
        length: 6 or 8.
    """

    motor_id: int
    position_rad: float
    velocity_radps: float
    torque_nm: float
    temperature_c: float
    error_code: int
    position_code: int
    length: int


def pack_reply_codes(
    motor_id: int, p: int, v: int, t: int, temperature: int | None = None, error: int = 0
) -> bytes:
    """A reply payload from integer fields; 8 bytes when ``temperature`` is given, else 6.

    Raises:
        FieldRangeError: a field does not fit its width, or an unknown error code.
    """
    for name, value, bits in (("id", motor_id, 8), ("p", p, P_BITS), ("v", v, V_BITS),
                              ("t", t, T_BITS), ("error", error, 8)):  # fmt: skip
        if not 0 <= value < (1 << bits):
            raise FieldRangeError(f"field {name} = {value} does not fit {bits} bits")
    head = bytes((motor_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF))
    if temperature is None:
        return head
    if not 0 <= temperature <= 0xFF:
        raise FieldRangeError(f"temperature byte {temperature} does not fit 8 bits")
    if error not in ERROR_CODES:
        raise FieldRangeError(f"unknown error code {error}")
    return head + bytes((temperature, error))


def pack_reply(
    motor_id: int,
    position_rad: float,
    velocity_radps: float,
    torque_nm: float,
    ranges: MitRanges,
    *,
    temperature_c: float | None = None,
    error_code: int = 0,
) -> bytes:
    """A reply payload as the firmware packs it (6 bytes, or 8 with a temperature).

    Raises:
        FieldRangeError: a NaN value, an unknown error code.
    """
    temp = None
    if temperature_c is not None:
        if math.isnan(temperature_c):
            raise FieldRangeError("cannot pack a NaN temperature")
        temp = min(max(int(temperature_c), 0), 0xFF)
    return pack_reply_codes(
        motor_id,
        float_to_uint(position_rad, -ranges.p_max_rad, ranges.p_max_rad, P_BITS),
        float_to_uint(velocity_radps, -ranges.v_max_radps, ranges.v_max_radps, V_BITS),
        float_to_uint(torque_nm, -ranges.t_max_nm, ranges.t_max_nm, T_BITS),
        temp,
        error_code,
    )


def reply_id(data: bytes) -> int:
    """The actuator id of a reply payload (byte 0).

    Raises:
        FrameLengthError: the payload is empty.
    """
    if not data:
        raise FrameLengthError("empty reply")
    return data[0]


def parse_reply(
    data: bytes, ranges_by_id: Mapping[int, MitRanges], temperature_offset_c: float = 0.0
) -> MitReply:
    """Decode a reply, finding the actuator (and so its ranges) by byte 0.

    Raises:
        FrameLengthError: not 6 or 8 bytes.
        UnknownIdError: byte 0 is not a key of ``ranges_by_id``.
        FieldRangeError: an unknown error code (8-byte reply).
    """
    n = len(data)
    if n not in REPLY_LENGTHS:
        raise FrameLengthError(f"a reply has 6 or 8 bytes, got {n}")
    motor_id = data[0]
    ranges = ranges_by_id.get(motor_id)
    if ranges is None:
        raise UnknownIdError(motor_id)
    temperature = math.nan
    error = 0
    if n == 8:
        error = data[7]
        if error not in ERROR_CODES:
            raise FieldRangeError(f"CAN id 0x{motor_id:02X}: unknown error code {error}")
        temperature = float(data[6]) + temperature_offset_c
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    return MitReply(
        motor_id=motor_id,
        position_rad=uint_to_float(p, -ranges.p_max_rad, ranges.p_max_rad, P_BITS),
        velocity_radps=uint_to_float(v, -ranges.v_max_radps, ranges.v_max_radps, V_BITS),
        torque_nm=uint_to_float(t, -ranges.t_max_nm, ranges.t_max_nm, T_BITS),
        temperature_c=temperature,
        error_code=error,
        position_code=p,
        length=n,
    )


def position_lsb_rad(ranges: MitRanges) -> float:
    """One position code step (rad): the goal quantisation."""
    return 2.0 * ranges.p_max_rad / ((1 << P_BITS) - 1)


# ---------------------------------------------------------------------- wire time


def frame_bits(data_bytes: int, *, worst_case: bool = True) -> int:
    """Bits one classical CAN data frame with an 11-bit id occupies on the wire, its 3-bit
    interframe space included: ``8n + 47`` for ``n`` data bytes (SOF, id, RTR, IDE, r0, DLC,
    data, CRC and its delimiter, ACK slot and delimiter, EOF, IFS); with worst-case bit
    stuffing one more bit per four of the ``34 + 8n`` stuffed ones (SOF to CRC):
    ``(34 + 8n - 1) // 4``.  8 bytes: 111 / 135 bits, 6 bytes: 95 / 115
    (``protocols/README.md`` section 5)."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classical CAN frame holds 0..8 data bytes, not {data_bytes}")
    bits = 8 * data_bytes + 47
    if worst_case:
        bits += (34 + 8 * data_bytes - 1) // 4
    return bits


def transaction_wire_s(actuators: int, bitrate: float, reply_bytes: int = 8) -> float:
    """Wire time (s) of one transaction of a bus of ``actuators`` at ``bitrate`` (bit/s): an
    8-byte frame to each actuator and its reply of ``reply_bytes``, worst-case stuffing.
    14 actuators at 1 Mbit/s: 3.78 ms with 8-byte replies, 3.50 ms with 6-byte ones."""
    return actuators * (frame_bits(COMMAND_LENGTH) + frame_bits(reply_bytes)) / bitrate
