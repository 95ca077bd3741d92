"""Robotiq FT 300 wire protocol: pure functions, no I/O (protocol reference §3.2).

Two modes on one RS-485 line at 19 200 Bd, 8N1, slave id 9:

* **Modbus RTU** (after power-up, or after the stream is stopped): FC03 reads holding
  registers, FC16 writes them; registers are 16-bit, high byte first; every frame ends with a
  CRC-16/MODBUS, low byte first.
* **Stream** (after 0x0200 is written to register 410): 16-byte frames at 100 Hz, ``20 4E``,
  six int16 little-endian values (Fx, Fy, Fz in 1/100 N; Mx, My, Mz in 1/1000 N·m), then the
  CRC-16/MODBUS of the first 14 bytes, low byte first.  A run of 50 x 0xFF stops it
  (:data:`STOP_STREAM_SEQUENCE`); the host then waits for :data:`STOP_QUIET_S` of silence and
  :data:`STOP_SETTLE_S` more before it speaks Modbus again.

Every malformed input raises a :class:`Ft300ProtocolError` subclass (a ``ValueError``); the
stream parser never raises: it counts and skips what is not a valid frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from calib.model import FtCalibration

# ---------------------------------------------------------------------- line and ids

BAUD: Final = 19200
SLAVE_ID: Final = 9
FC_READ_HOLDING: Final = 0x03
FC_WRITE_MULTIPLE: Final = 0x10
#: Bit set in the function code of an exception reply.
EXCEPTION_BIT: Final = 0x80
#: Most registers one FC03 request may read / one FC16 request may write (Modbus limits).
MAX_READ_COUNT: Final = 125
MAX_WRITE_COUNT: Final = 123

#: Names of the Modbus exception codes.
EXCEPTION_NAMES: Final = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "slave device failure",
    5: "acknowledge",
    6: "slave device busy",
}

# ---------------------------------------------------------------------- register map


@dataclass(frozen=True, slots=True)
class Register:
    """A block of holding registers.

    Attributes:
        name: key in :data:`REGISTERS`.
        address: first register.
        count: number of registers.
        description: content, with its units.
    """

    name: str
    address: int
    count: int
    description: str


REGISTER_LIST: Final = (
    Register("force", 180, 3, "Fx, Fy, Fz: int16, 100 counts per N"),
    Register("torque", 183, 3, "Mx, My, Mz: int16, 1000 counts per N·m"),
    Register("acceleration", 190, 3, "ax, ay, az: int16, 1000 counts per g"),
    Register("output_mode", 410, 1, "write 0x0200 to start the data stream"),
    Register("firmware", 500, 3, "firmware: 3 ASCII chars then 3 version bytes (ccc-u.u.u)"),
    Register("serial_number", 510, 4, "serial: 3 ASCII chars, 1 spare byte, uint32 (lo word 1st)"),
    Register("production_year", 514, 1, "production year, uint16"),
)
#: The register map by name.
REGISTERS: Final = {r.name: r for r in REGISTER_LIST}
#: Value written to ``output_mode`` (register 410) to start the stream.
START_STREAM_VALUE: Final = 0x0200

# ---------------------------------------------------------------------- stream constants

STREAM_HEADER: Final = b"\x20\x4e"
STREAM_FRAME_LENGTH: Final = 16
STREAM_PERIOD_S: Final = 0.01
#: The stop-stream ("jam") sequence: 50 x 0xFF.
STOP_STREAM_SEQUENCE: Final = b"\xff" * 50
#: After the stop sequence: the line must be quiet this long (the stream has stopped) ...
STOP_QUIET_S: Final = 0.08
#: ... then the host waits this much more before it speaks Modbus again.
STOP_SETTLE_S: Final = 0.1
#: Counts per N (forces) and per N·m (moments), in the stream and in registers 180-185.
FORCE_COUNTS_PER_N: Final = 100.0
TORQUE_COUNTS_PER_NM: Final = 1000.0

# ---------------------------------------------------------------------- errors


class Ft300ProtocolError(ValueError):
    """Bytes that are not a valid FT 300 frame; the message says why."""


class CrcMismatchError(Ft300ProtocolError):
    """The frame's CRC-16/MODBUS does not match its content."""


class MalformedFrameError(Ft300ProtocolError):
    """Wrong length, slave id, function code, byte count, header or echoed field."""


class ModbusExceptionError(Ft300ProtocolError):
    """The slave answered with a Modbus exception (a valid frame refusing the request).

    Attributes:
        function: the function code of the request.
        code: the exception code (:data:`EXCEPTION_NAMES`).
    """

    def __init__(self, function: int, code: int) -> None:
        self.function = function
        self.code = code
        name = EXCEPTION_NAMES.get(code, "unknown exception")
        super().__init__(f"the sensor refused function {function}: exception {code} ({name})")


# ---------------------------------------------------------------------- CRC-16/MODBUS


def _make_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


_CRC_TABLE: Final = _make_table()


def crc16_modbus(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/MODBUS (reflected 0xA001, init 0xFFFF, no final XOR); ``b"123456789"`` -> 0x4B37.

    ``crc`` continues a running CRC.
    """
    table = _CRC_TABLE
    for b in data:
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


def with_crc(frame: bytes | bytearray) -> bytes:
    """``frame`` followed by its CRC-16/MODBUS, low byte first."""
    c = crc16_modbus(frame)
    return bytes(frame) + bytes((c & 0xFF, c >> 8))


def _check_crc(frame: bytes | bytearray | memoryview, what: str) -> None:
    got = frame[-2] | (frame[-1] << 8)
    want = crc16_modbus(frame[:-2])
    if got != want:
        raise CrcMismatchError(f"{what}: CRC {got:04X} does not match the content ({want:04X})")


# ---------------------------------------------------------------------- Modbus requests


def _check_slave(slave: int) -> None:
    if not 1 <= slave <= 247:
        raise ValueError(f"slave id must be in 1..247, got {slave}")


def _check_span(address: int, count: int, limit: int) -> None:
    if not 1 <= count <= limit:
        raise ValueError(f"register count must be in 1..{limit}, got {count}")
    if address < 0 or address + count > 0x10000:
        raise ValueError(f"registers {address}..{address + count - 1} are outside 0..65535")


def read_holding_request(address: int, count: int, slave: int = SLAVE_ID) -> bytes:
    """FC03 request: read ``count`` holding registers from ``address``.

    Raises:
        ValueError: slave, address or count out of range.
    """
    _check_slave(slave)
    _check_span(address, count, MAX_READ_COUNT)
    return with_crc(
        bytes((slave, FC_READ_HOLDING, address >> 8, address & 0xFF, count >> 8, count & 0xFF))
    )


def write_multiple_request(address: int, values: Sequence[int], slave: int = SLAVE_ID) -> bytes:
    """FC16 request: write ``values`` (uint16 each) to consecutive registers from ``address``.

    Raises:
        ValueError: slave, address, count or a value out of range.
    """
    _check_slave(slave)
    count = len(values)
    _check_span(address, count, MAX_WRITE_COUNT)
    body = bytearray((slave, FC_WRITE_MULTIPLE, address >> 8, address & 0xFF, 0, count, 2 * count))
    for v in values:
        if not 0 <= v <= 0xFFFF:
            raise ValueError(f"register value must be in 0..65535, got {v}")
        body += bytes((v >> 8, v & 0xFF))
    return with_crc(body)


def start_stream_request(slave: int = SLAVE_ID) -> bytes:
    """FC16 request writing :data:`START_STREAM_VALUE` to register 410."""
    return write_multiple_request(REGISTERS["output_mode"].address, [START_STREAM_VALUE], slave)


# ---------------------------------------------------------------------- Modbus replies

#: Length of an exception reply: slave, function | 0x80, code, CRC.
EXCEPTION_REPLY_LENGTH: Final = 5
#: Length of an FC16 reply: slave, function, address, count, CRC.
WRITE_REPLY_LENGTH: Final = 8


def read_reply_length(count: int) -> int:
    """Length of the FC03 reply to a read of ``count`` registers."""
    return 5 + 2 * count


def reply_length(head: bytes | bytearray, function: int, count: int) -> int:
    """Length of the reply to a request of ``function`` (``count`` registers), judged from its
    first two bytes ``head``: an exception reply is shorter.

    Raises:
        ValueError: ``head`` has fewer than 2 bytes, or ``function`` is not FC03 / FC16.
    """
    if len(head) < 2:
        raise ValueError("need the first two bytes of the reply")
    if head[1] == function | EXCEPTION_BIT:
        return EXCEPTION_REPLY_LENGTH
    if function == FC_READ_HOLDING:
        return read_reply_length(count)
    if function == FC_WRITE_MULTIPLE:
        return WRITE_REPLY_LENGTH
    raise ValueError(f"unsupported function code {function}")


def _check_reply_head(frame: bytes | bytearray, function: int, slave: int, what: str) -> None:
    if len(frame) < EXCEPTION_REPLY_LENGTH:
        raise MalformedFrameError(f"{what}: {len(frame)} bytes is too short for a reply")
    _check_crc(frame, what)
    if frame[0] != slave:
        raise MalformedFrameError(f"{what}: reply from slave {frame[0]}, expected {slave}")
    if frame[1] == function | EXCEPTION_BIT and len(frame) == EXCEPTION_REPLY_LENGTH:
        raise ModbusExceptionError(function, frame[2])
    if frame[1] != function:
        raise MalformedFrameError(f"{what}: function {frame[1]} in the reply, expected {function}")


def parse_read_reply(frame: bytes | bytearray, count: int, slave: int = SLAVE_ID) -> list[int]:
    """Register values (uint16) of the FC03 reply ``frame`` to a read of ``count`` registers.

    Raises:
        ModbusExceptionError: the sensor refused the read.
        CrcMismatchError, MalformedFrameError: the frame is not a valid reply.
    """
    what = f"reply to a read of {count} registers"
    _check_reply_head(frame, FC_READ_HOLDING, slave, what)
    if len(frame) != read_reply_length(count):
        raise MalformedFrameError(
            f"{what}: {len(frame)} bytes, expected {read_reply_length(count)}"
        )
    if frame[2] != 2 * count:
        raise MalformedFrameError(f"{what}: byte count {frame[2]}, expected {2 * count}")
    return [(frame[3 + 2 * i] << 8) | frame[4 + 2 * i] for i in range(count)]


def parse_write_reply(
    frame: bytes | bytearray, address: int, count: int, slave: int = SLAVE_ID
) -> None:
    """Check the FC16 reply ``frame``: it must echo ``address`` and ``count``.

    Raises:
        ModbusExceptionError: the sensor refused the write.
        CrcMismatchError, MalformedFrameError: the frame is not a valid echo.
    """
    what = f"reply to a write of register {address}"
    _check_reply_head(frame, FC_WRITE_MULTIPLE, slave, what)
    if len(frame) != WRITE_REPLY_LENGTH:
        raise MalformedFrameError(f"{what}: {len(frame)} bytes, expected {WRITE_REPLY_LENGTH}")
    got_address = (frame[2] << 8) | frame[3]
    got_count = (frame[4] << 8) | frame[5]
    if (got_address, got_count) != (address, count):
        raise MalformedFrameError(
            f"{what}: echo of {got_count} registers at {got_address}, expected {count} at {address}"
        )


def read_reply(values: Sequence[int], slave: int = SLAVE_ID) -> bytes:
    """The FC03 reply carrying ``values`` (what a sensor sends; for tests and tools).

    Raises:
        ValueError: too many values, or a value out of 0..65535.
    """
    if not 1 <= len(values) <= MAX_READ_COUNT:
        raise ValueError(f"a reply carries 1..{MAX_READ_COUNT} registers, got {len(values)}")
    body = bytearray((slave, FC_READ_HOLDING, 2 * len(values)))
    for v in values:
        if not 0 <= v <= 0xFFFF:
            raise ValueError(f"register value must be in 0..65535, got {v}")
        body += bytes((v >> 8, v & 0xFF))
    return with_crc(body)


def write_reply(address: int, count: int, slave: int = SLAVE_ID) -> bytes:
    """The FC16 reply echoing ``address`` and ``count`` (what a sensor sends)."""
    return with_crc(
        bytes((slave, FC_WRITE_MULTIPLE, address >> 8, address & 0xFF, count >> 8, count & 0xFF))
    )


def exception_reply(function: int, code: int, slave: int = SLAVE_ID) -> bytes:
    """The exception reply refusing ``function`` with ``code`` (what a sensor sends)."""
    return with_crc(bytes((slave, function | EXCEPTION_BIT, code)))


# ---------------------------------------------------------------------- identity registers


def _char(b: int) -> str:
    return chr(b) if 0x20 <= b < 0x7F else f"\\x{b:02x}"


def decode_firmware(regs: Sequence[int]) -> str:
    """Registers 500-502 as the vendor prints them: ``ccc-u.u.u`` (e.g. ``FTS-3.0.2``).

    Raises:
        ValueError: not 3 registers.
    """
    if len(regs) != 3:
        raise ValueError(f"firmware is 3 registers, got {len(regs)}")
    chars = "".join(_char(b) for b in (regs[0] >> 8, regs[0] & 0xFF, regs[1] >> 8))
    return f"{chars}-{regs[1] & 0xFF}.{regs[2] >> 8}.{regs[2] & 0xFF}"


def is_ft_sensor(firmware_regs: Sequence[int]) -> bool:
    """The vendor's test: a first firmware character of ``'F'`` means a Robotiq F/T sensor."""
    return len(firmware_regs) >= 1 and firmware_regs[0] >> 8 == ord("F")


def decode_serial_number(regs: Sequence[int]) -> str:
    """Registers 510-513 as the vendor prints them: ``ccc-nnnn`` (``UNKNOWN`` when the number
    is 0).

    Raises:
        ValueError: not 4 registers.
    """
    if len(regs) != 4:
        raise ValueError(f"the serial number is 4 registers, got {len(regs)}")
    number = (regs[3] << 16) | regs[2]
    if number == 0:
        return "UNKNOWN"
    chars = "".join(_char(b) for b in (regs[0] >> 8, regs[0] & 0xFF, regs[1] >> 8))
    return f"{chars}-{number:04d}"


# ---------------------------------------------------------------------- stream frames


def _int16(v: int) -> int:
    return v - 0x10000 if v & 0x8000 else v


def encode_stream_frame(counts: Sequence[int]) -> bytes:
    """A 16-byte stream frame carrying six int16 ``counts`` (what the sensor sends).

    Raises:
        ValueError: not six values, or one outside the int16 range.
    """
    if len(counts) != 6:
        raise ValueError(f"a stream frame carries 6 values, got {len(counts)}")
    body = bytearray(STREAM_HEADER)
    for c in counts:
        if not -0x8000 <= c <= 0x7FFF:
            raise ValueError(f"stream value {c} is outside the int16 range")
        u = c & 0xFFFF
        body += bytes((u & 0xFF, u >> 8))
    return with_crc(body)


def decode_stream_frame(frame: bytes | bytearray | memoryview) -> tuple[int, ...]:
    """The six int16 counts of one 16-byte stream frame.

    Raises:
        MalformedFrameError: wrong length or header.
        CrcMismatchError: the CRC does not match.
    """
    if len(frame) != STREAM_FRAME_LENGTH:
        raise MalformedFrameError(
            f"a stream frame is {STREAM_FRAME_LENGTH} bytes, got {len(frame)}"
        )
    if frame[0] != STREAM_HEADER[0] or frame[1] != STREAM_HEADER[1]:
        raise MalformedFrameError(f"stream frame header {bytes(frame[:2]).hex(' ')}, want 20 4e")
    _check_crc(frame, "stream frame")
    return tuple(_int16(frame[2 + 2 * i] | (frame[3 + 2 * i] << 8)) for i in range(6))


class StreamParser:
    """Finds valid stream frames in a byte stream (resynchronising on garbage).

    Search for ``20 4E``; with 16 bytes in hand check the CRC; on a match take the frame and
    go on after it, otherwise skip one byte and search again (the header may occur inside the
    data).  Bytes that can never start a frame are dropped; at most one partial frame is kept.
    No I/O and no clock: the caller stamps what it gets.

    Attributes:
        frames: valid frames found so far.
        crc_errors: candidate frames (right header, 16 bytes) whose CRC did not match.
        discarded: bytes dropped as garbage (including those of rejected candidates).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.crc_errors = 0
        self.discarded = 0

    def reset(self) -> None:
        """Forget any partial frame (the counters stay)."""
        self.discarded += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes | bytearray) -> list[tuple[int, ...]]:
        """Add received bytes; returns the counts of each valid frame completed, in order."""
        buf = self._buf
        buf += data
        out: list[tuple[int, ...]] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(STREAM_HEADER, pos)
            if start < 0:
                # keep a trailing 0x20: it may be the first half of a header
                keep = n - 1 if n > pos and buf[n - 1] == STREAM_HEADER[0] else n
                self.discarded += keep - pos
                pos = keep
                break
            self.discarded += start - pos
            if n - start < STREAM_FRAME_LENGTH:
                pos = start
                break
            frame = memoryview(buf)[start : start + STREAM_FRAME_LENGTH]
            crc = frame[14] | (frame[15] << 8)
            if crc16_modbus(frame[:14]) == crc:
                out.append(
                    tuple(_int16(frame[2 + 2 * i] | (frame[3 + 2 * i] << 8)) for i in range(6))
                )
                self.frames += 1
                pos = start + STREAM_FRAME_LENGTH
            else:
                self.crc_errors += 1
                self.discarded += 1
                pos = start + 1
            frame.release()
        del buf[:pos]
        return out


# ---------------------------------------------------------------------- units


def wrench_to_counts(force_n: Sequence[float], torque_nm: Sequence[float]) -> tuple[int, ...]:
    """Counts of a wrench as the sensor quantises it (rounded, saturated to int16).

    Raises:
        ValueError: a value is not finite.
    """
    out = []
    for values, scale in ((force_n, FORCE_COUNTS_PER_N), (torque_nm, TORQUE_COUNTS_PER_NM)):
        for v in values:
            if not math.isfinite(v):
                raise ValueError(f"non-finite wrench value {v}")
            out.append(max(-0x8000, min(0x7FFF, round(v * scale))))
    return tuple(out)


def counts_to_wrench(counts: Sequence[int]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(force_n, torque_nm)`` of six counts, with the nominal scaling."""
    return (
        tuple(c / FORCE_COUNTS_PER_N for c in counts[:3]),
        tuple(c / TORQUE_COUNTS_PER_NM for c in counts[3:6]),
    )


def nominal_calibration(serial: str) -> FtCalibration:
    """The FT 300's nominal calibration: no bias, 1/100 N and 1/1000 N·m per count."""
    f, t = 1.0 / FORCE_COUNTS_PER_N, 1.0 / TORQUE_COUNTS_PER_NM
    diag = (f, f, f, t, t, t)
    matrix = tuple(tuple(diag[i] if i == j else 0.0 for j in range(6)) for i in range(6))
    return FtCalibration(serial=serial, model="FT300", bias=(0.0,) * 6, matrix=matrix)
