"""Dynamixel Protocol 2.0 codec: bytes <-> values, pure (no I/O, no clock, no state but the
stream parser's buffer).

Packet layout (``protocols/README.md`` 1.2)::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | params... | CRC_L CRC_H

``LEN`` counts INST, params and the CRC after byte stuffing; a status packet has INST 0x55
and an ERR byte as its first parameter.  The CRC is CRC-16/BUYPASS (polynomial 0x8005, init 0,
MSB first) over every byte from the first 0xFF to the last parameter, stuffing included.
Byte stuffing inserts 0xFD after every ``FF FF FD`` in INST..last param; Fast Sync/Bulk Read
replies (status packets of ID 0xFE) are not stuffed.

Builders return complete instruction packets (``bytes``); parsers raise only the
:class:`ProtocolError` subclasses below (:class:`CrcError`, :class:`FrameError`), never anything
else, whatever bytes they are given.  Builders raise :class:`ValueError` for arguments outside
the protocol (an id above 252, data of the wrong length...): those are caller bugs.

Unstuffing is lenient, like the vendor's parser: only ``FF FF FD FD`` is folded back, so a
packet from a sender that does not stuff (the vendor's Python SDK, section 1.4) still decodes
when its LEN and CRC agree.
"""

from __future__ import annotations

import enum
import functools
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from robot_runtime.errors import RobotRuntimeError

HEADER = b"\xff\xff\xfd\x00"
#: ``FF FF FD``: the pattern byte stuffing escapes.
STUFF_PATTERN = b"\xff\xff\xfd"
_STUFFED = b"\xff\xff\xfd\xfd"
BROADCAST_ID = 0xFE
MAX_ID = 252
#: Status packet instruction code.
STATUS = 0x55
#: Alert flag of the status ERR byte: the device has a hardware fault (see address 70).
ALERT_BIT = 0x80
#: Bytes of a packet around its parameters: header 4, ID, LEN 2, INST, CRC 2.
OVERHEAD = 10
#: Bytes of a status packet around its data: OVERHEAD + the ERR byte.
STATUS_OVERHEAD = 11
#: Default largest LEN the stream parser accepts (a larger one is a corrupted header).
DEFAULT_MAX_LENGTH = 4096
#: Parameters of the Clear instruction (reset the multi-turn count), after the option 0x01.
CLEAR_MULTI_TURN = b"\x01\x44\x58\x4c\x22"


class Instruction(enum.IntEnum):
    """Instruction codes (README 1.5)."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


class ErrorNumber(enum.IntEnum):
    """Bits 6-0 of a status packet's ERR byte (README 1.6)."""

    NONE = 0x00
    RESULT_FAIL = 0x01
    INSTRUCTION = 0x02
    CRC = 0x03
    DATA_RANGE = 0x04
    DATA_LENGTH = 0x05
    DATA_LIMIT = 0x06
    ACCESS = 0x07


ERROR_WORDS = {
    ErrorNumber.NONE: "no error",
    ErrorNumber.RESULT_FAIL: "result fail",
    ErrorNumber.INSTRUCTION: "instruction error",
    ErrorNumber.CRC: "CRC error",
    ErrorNumber.DATA_RANGE: "data range error",
    ErrorNumber.DATA_LENGTH: "data length error",
    ErrorNumber.DATA_LIMIT: "data limit error",
    ErrorNumber.ACCESS: "access error",
}


class FactoryReset(enum.IntEnum):
    """Options of the Factory Reset instruction."""

    ALL = 0xFF
    EXCEPT_ID = 0x01
    EXCEPT_ID_AND_BAUD = 0x02


class ProtocolError(RobotRuntimeError):
    """Bytes that are not a valid Protocol 2.0 packet (the only errors the parsers raise)."""


class CrcError(ProtocolError):
    """A complete packet whose CRC does not match its bytes.

    Attributes:
        servo_id: the ID byte of the packet (it may itself be corrupted).
    """

    def __init__(self, servo_id: int, expected: int, received: int) -> None:
        self.servo_id = servo_id
        super().__init__(
            f"CRC mismatch in a packet from id {servo_id}: computed 0x{expected:04X}, "
            f"received 0x{received:04X}"
        )


class FrameError(ProtocolError):
    """A packet with an impossible header, length or parameter layout."""


# ---------------------------------------------------------------------- CRC and stuffing


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else c << 1
            c &= 0xFFFF
        table.append(c)
    return tuple(table)


_CRC_TABLE = _crc_table()
# Two bytes per step: for a 16-bit MSB-first CRC, crc' = T2[crc ^ (b0 << 8 | b1)].
_CRC_TABLE2 = tuple(
    ((_CRC_TABLE[x >> 8] << 8) & 0xFFFF) ^ _CRC_TABLE[(_CRC_TABLE[x >> 8] >> 8) ^ (x & 0xFF)]
    for x in range(65536)
)


_WORDS: dict[int, struct.Struct] = {}  # ">nH" unpackers by n, built on first use


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/BUYPASS of ``data`` continuing from ``crc`` (0 for a new packet).

    Real-time safe: no allocation beyond a view of ``data`` (after the first call per length).
    """
    n = len(data)
    if n >= 8:
        half = n >> 1
        words = _WORDS.get(half)
        if words is None:
            words = _WORDS.setdefault(half, struct.Struct(f">{half}H"))
        t2 = _CRC_TABLE2
        for w in words.unpack_from(data):
            crc = t2[crc ^ w]
        if n & 1:
            crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[(crc >> 8) ^ data[n - 1]]
        return crc
    t = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ t[(crc >> 8) ^ b]
    return crc


def stuff(body: bytes) -> bytes:
    """Byte stuffing of INST..last param: an ``FD`` after every ``FF FF FD``."""
    if STUFF_PATTERN not in body:
        return body
    # Occurrences of FF FF FD cannot overlap, so a left-to-right replace is exact.
    return body.replace(STUFF_PATTERN, _STUFFED)


def unstuff(body: bytes) -> bytes:
    """Undo :func:`stuff`: drop the ``FD`` after every ``FF FF FD`` that is followed by one."""
    if _STUFFED not in body:
        return body
    return body.replace(_STUFFED, STUFF_PATTERN)


# ---------------------------------------------------------------------- values


def encode_int(value: int, size: int, *, signed: bool = False) -> bytes:
    """``value`` as ``size`` little-endian bytes.

    Raises:
        ValueError: it does not fit.
    """
    try:
        return value.to_bytes(size, "little", signed=signed)
    except OverflowError:
        kind = "signed" if signed else "unsigned"
        raise ValueError(f"{value} does not fit in {size} {kind} bytes") from None


def decode_int(data: bytes, *, signed: bool = False) -> int:
    """Little-endian integer of ``data``."""
    return int.from_bytes(data, "little", signed=signed)


# ---------------------------------------------------------------------- packets


@dataclass(frozen=True, slots=True)
class Packet:
    """One packet as received: ID, instruction code, parameters (unstuffed, except in a Fast
    Sync/Bulk Read reply whose parameters are its raw bytes up to the final CRC)."""

    id: int
    instruction: int
    params: bytes

    @property
    def is_status(self) -> bool:
        """Whether this is a status packet (INST 0x55)."""
        return self.instruction == STATUS


@dataclass(frozen=True, slots=True)
class StatusPacket:
    """A status packet: the device's ID, its ERR byte and the returned data."""

    id: int
    error: int
    data: bytes

    @property
    def alert(self) -> bool:
        """The Alert flag: a hardware error is latched (read Hardware Error Status)."""
        return bool(self.error & ALERT_BIT)

    @property
    def error_number(self) -> int:
        """The instruction's error number (bits 6-0; 0: none)."""
        return self.error & 0x7F

    @classmethod
    def from_packet(cls, packet: Packet) -> StatusPacket:
        """The status view of ``packet``.

        Raises:
            FrameError: not a status packet, or no ERR byte.
        """
        if packet.instruction != STATUS:
            raise FrameError(
                f"packet from id {packet.id} has instruction 0x{packet.instruction:02X}, "
                "not a status packet (0x55)"
            )
        if not packet.params:
            raise FrameError(f"status packet from id {packet.id} has no ERR byte")
        return cls(packet.id, packet.params[0], packet.params[1:])


@dataclass(frozen=True, slots=True)
class FastItem:
    """One device's piece of a Fast Sync/Bulk Read reply."""

    id: int
    error: int
    data: bytes

    @property
    def alert(self) -> bool:
        """The Alert flag of this device."""
        return bool(self.error & ALERT_BIT)

    @property
    def error_number(self) -> int:
        """This device's error number (0: none)."""
        return self.error & 0x7F


def describe_error(error: int) -> str:
    """A status ERR byte in words (``"access error, alert"``)."""
    number = error & 0x7F
    try:
        words = ERROR_WORDS[ErrorNumber(number)]
    except ValueError:
        words = f"error number 0x{number:02X}"
    return f"{words}, alert" if error & ALERT_BIT else words


def _check_id(dev_id: int, *, broadcast: bool) -> None:
    if not (0 <= dev_id <= MAX_ID or (broadcast and dev_id == BROADCAST_ID)):
        extra = " or 254 (broadcast)" if broadcast else ""
        raise ValueError(f"servo id must be 0..{MAX_ID}{extra}, got {dev_id}")


def _check_u16(value: int, what: str) -> None:
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"{what} must be 0..65535, got {value}")


def _frame(dev_id: int, body: bytes) -> bytes:
    length = len(body) + 2
    if length > 0xFFFF:
        raise ValueError(f"packet too long: LEN {length} > 65535")
    head = HEADER + bytes((dev_id, length & 0xFF, length >> 8))
    crc = crc16(body, crc16(head))
    return head + body + bytes((crc & 0xFF, crc >> 8))


def encode_packet(dev_id: int, instruction: int, params: bytes | bytearray = b"") -> bytes:
    """A complete packet: header, ID, LEN, stuffed INST + params, CRC.

    Raises:
        ValueError: an id outside 0..252 and 254, an instruction outside 0..255, or too long.
    """
    _check_id(dev_id, broadcast=True)
    if not 0 <= instruction <= 0xFF:
        raise ValueError(f"instruction must be 0..255, got {instruction}")
    return _frame(dev_id, stuff(bytes((instruction,)) + bytes(params)))


def decode_packet(raw: bytes | bytearray | memoryview) -> Packet:
    """Decode exactly one complete packet (header to CRC).

    Raises:
        FrameError: not a packet: short, bad header, an id of 253 or 255, LEN disagreeing
            with the byte count.
        CrcError: the CRC does not match.
    """
    raw = bytes(raw)
    if len(raw) < OVERHEAD:
        raise FrameError(f"{len(raw)} bytes are too short for a packet (at least {OVERHEAD})")
    if raw[:4] != HEADER:
        raise FrameError(f"bad header {raw[:4].hex(' ').upper()} (want FF FF FD 00)")
    dev_id = raw[4]
    if dev_id in (0xFD, 0xFF):
        raise FrameError(f"id byte 0x{dev_id:02X} is never a device id")
    length = raw[5] | raw[6] << 8
    if length < 3 or 7 + length != len(raw):
        raise FrameError(f"LEN {length} does not match a packet of {len(raw)} bytes")
    return _finish(raw, dev_id)


def _finish(raw: bytes, dev_id: int) -> Packet:
    received = raw[-2] | raw[-1] << 8
    computed = crc16(memoryview(raw)[:-2])
    if computed != received:
        raise CrcError(dev_id, computed, received)
    instruction = raw[7]
    params = raw[8:-2]
    if not (dev_id == BROADCAST_ID and instruction == STATUS):  # fast replies are raw
        params = unstuff(params)
    return Packet(dev_id, instruction, params)


def parse_status(raw: bytes | bytearray | memoryview) -> StatusPacket:
    """Decode one complete status packet.

    Raises:
        FrameError, CrcError: as :func:`decode_packet`, or it is not a status packet.
    """
    return StatusPacket.from_packet(decode_packet(raw))


@functools.lru_cache(maxsize=64)
def _status_heads(ids: tuple[int, ...], data_len: int) -> tuple[bytes, ...]:
    length = data_len + 4
    return tuple(HEADER + bytes((i, length & 0xFF, length >> 8, STATUS)) for i in ids)


def split_statuses(
    raw: bytes | bytearray, ids: Sequence[int], data_len: int
) -> list[StatusPacket] | None:
    """Fast path of a Sync/Bulk Read reply: ``raw`` is exactly ``len(ids)`` status packets of
    ``data_len`` data bytes, from ``ids`` in that order, none stuffed, every CRC valid.

    Returns the packets, or ``None`` at the first thing that is not so (then parse ``raw``
    with :class:`PacketStream`, which handles stuffing, noise and errors).  Never raises.
    """
    size = STATUS_OVERHEAD + data_len
    if len(raw) != size * len(ids) or not 0 <= data_len <= 0xFFFF - 4:
        return None
    if not all(0 <= i <= 0xFF for i in ids):
        return None
    heads = _status_heads(tuple(ids), data_len)
    view = memoryview(raw)
    out: list[StatusPacket] = []
    o = 0
    for dev_id, head in zip(ids, heads, strict=True):
        end = o + size - 2
        if view[o : o + 8] != head:
            return None
        body = bytes(view[o + 8 : end])
        if STUFF_PATTERN in body or crc16(view[o:end]) != raw[end] | raw[end + 1] << 8:
            return None
        out.append(StatusPacket(dev_id, body[0], body[1:]))
        o += size
    return out


class SyncReplyLayout:
    """Fastest path of one recurring Sync Read reply: ``len(ids)`` status packets from
    ``ids`` in that order, each carrying the data fields ``fields`` (:mod:`struct` codes,
    little-endian, e.g. ``"hii"``), all unpacked by one :class:`struct.Struct`.

    Everything that does not change between cycles (the headers, each packet's CRC up to its
    ERR byte) is computed once, here.  :meth:`unpack` accepts strictly less than
    :func:`split_statuses` (additionally: every ERR byte 0, no ``FF FF FD`` anywhere but the
    headers), so whatever it accepts the stream parser reads the same way.

    Raises:
        ValueError: no ids, an id outside 0..252, or a repeated id.
    """

    __slots__ = (
        "_clean",
        "_crc_heads",
        "_crc_struct",
        "_stride",
        "_struct",
        "_words",
        "data_len",
        "fields",
        "ids",
        "size",
    )

    def __init__(self, ids: Iterable[int], fields: str) -> None:
        self.ids = tuple(_unique(ids, "sync reply layout"))
        self.fields = fields
        self.data_len = struct.calcsize("<" + fields)
        #: The whole reply's size on the wire (bytes).
        self.size = len(self.ids) * (STATUS_OVERHEAD + self.data_len)
        # Per packet: header (as one little-endian word), ID, LEN, INST, ERR, data..., CRC.
        self._struct = struct.Struct("<" + ("IBHBB" + fields + "H") * len(self.ids))
        self._stride = 6 + len(fields)
        n = len(self.ids)
        length = self.data_len + 4
        # What each field before the data must be, per packet: header, ID, LEN, INST, ERR 0.
        self._clean = (
            (int.from_bytes(HEADER, "little"),) * n,
            self.ids,
            (length,) * n,
            (STATUS,) * n,
            (0,) * n,
        )
        # Each packet's CRC up to its ERR byte (0 in a clean reply) is fixed; it goes on over
        # the data as big-endian words for the two-byte table, then an odd byte.  The CRC
        # struct skips the 9 bytes up to the data, and the CRC itself.
        self._crc_heads = tuple(
            crc16(HEADER + bytes((i, length & 0xFF, length >> 8, STATUS, 0))) for i in self.ids
        )
        self._words, odd = divmod(self.data_len, 2)
        self._crc_struct = struct.Struct(
            ">" + (f"9x{self._words}H" + ("B" if odd else "") + "2x") * n
        )

    def unpack(self, raw: bytes | bytearray) -> list[tuple[int, ...]] | None:
        """The data fields of a clean reply, one tuple per field (in ``fields`` order) of one
        value per servo (in ``ids`` order); ``None`` for anything else (then use
        :func:`split_statuses` or :class:`PacketStream`).  Never raises."""
        if len(raw) != self.size or raw.count(STUFF_PATTERN) != len(self.ids):
            return None
        values = self._struct.unpack(raw)
        k = self._stride
        for j, want in enumerate(self._clean):
            if values[j::k] != want:
                return None
        words = self._crc_struct.unpack(raw)
        w = self._words
        odd = self.data_len & 1
        t, t2 = _CRC_TABLE, _CRC_TABLE2
        o = 0
        for crc, received in zip(self._crc_heads, values[k - 1 :: k], strict=True):
            for word in words[o : o + w]:
                crc = t2[crc ^ word]
            if odd:
                crc = ((crc << 8) & 0xFFFF) ^ t[(crc >> 8) ^ words[o + w]]
            if crc != received:
                return None
            o += w + odd
        return [values[5 + j :: k] for j in range(len(self.fields))]


def status(dev_id: int, error: int = 0, data: bytes = b"") -> bytes:
    """A status packet as a device sends it (stuffed), e.g. for tests of a host.

    Raises:
        ValueError: id outside 0..252, or ``error`` outside 0..255.
    """
    _check_id(dev_id, broadcast=False)
    if not 0 <= error <= 0xFF:
        raise ValueError(f"ERR byte must be 0..255, got {error}")
    return _frame(dev_id, stuff(bytes((STATUS, error)) + bytes(data)))


def fast_reply(items: Sequence[tuple[int, int, bytes]]) -> bytes:
    """The combined Fast Sync/Bulk Read reply of ``(id, error, data)`` pieces, in order, with
    every piece's running CRC (README 1.7); not stuffed.

    Raises:
        ValueError: no pieces, an id outside 0..252, an ERR outside 0..255, or too long.
    """
    if not items:
        raise ValueError("a fast reply needs at least one device")
    length = 1 + sum(len(data) + 4 for _, _, data in items)
    if length > 0xFFFF:
        raise ValueError(f"packet too long: LEN {length} > 65535")
    out = bytearray(HEADER + bytes((BROADCAST_ID, length & 0xFF, length >> 8, STATUS)))
    crc = crc16(out)
    for dev_id, error, data in items:
        _check_id(dev_id, broadcast=False)
        if not 0 <= error <= 0xFF:
            raise ValueError(f"ERR byte must be 0..255, got {error}")
        piece = bytes((error, dev_id)) + bytes(data)
        crc = crc16(piece, crc)
        tail = bytes((crc & 0xFF, crc >> 8))
        crc = crc16(tail, crc)
        out += piece + tail
    return bytes(out)


def parse_fast_reply(packet: Packet, lengths: Sequence[int]) -> list[FastItem]:
    """Split a Fast Sync/Bulk Read reply (from :class:`PacketStream` or :func:`decode_packet`)
    into its pieces, checking every piece's running CRC.

    Args:
        packet: the reply (ID 0xFE, INST 0x55).
        lengths: the data length asked of each device, in request order.

    Raises:
        FrameError: not a fast reply, or its size does not match ``lengths``.
        CrcError: a piece's CRC does not match (``servo_id`` is that piece's id).
    """
    if packet.id != BROADCAST_ID or packet.instruction != STATUS:
        raise FrameError(f"packet from id {packet.id} is not a fast read reply")
    params = packet.params
    want = sum(x + 4 for x in lengths) - 2
    if not lengths or len(params) != want:
        raise FrameError(
            f"fast reply has {len(params)} parameter bytes, want {want} for data lengths "
            f"{list(lengths)}"
        )
    length = 3 + len(params)
    crc = crc16(HEADER + bytes((BROADCAST_ID, length & 0xFF, length >> 8, STATUS)))
    items: list[FastItem] = []
    pos = 0
    last = len(lengths) - 1
    for k, x in enumerate(lengths):
        piece = params[pos : pos + 2 + x]
        error, dev_id = piece[0], piece[1]
        pos += 2 + x
        crc = crc16(piece, crc)
        if k != last:  # the last piece's CRC is the packet's, already checked
            received = params[pos] | params[pos + 1] << 8
            if received != crc:
                raise CrcError(dev_id, crc, received)
            crc = crc16(params[pos : pos + 2], crc)
            pos += 2
        items.append(FastItem(dev_id, error, bytes(piece[2:])))
    return items


# ---------------------------------------------------------------------- instruction builders


def _addr_len(address: int, length: int) -> bytes:
    _check_u16(address, "address")
    _check_u16(length, "length")
    return struct.pack("<HH", address, length)


def _unique(ids: Iterable[int], what: str) -> list[int]:
    out = list(ids)
    if not out:
        raise ValueError(f"{what} needs at least one device")
    if len(set(out)) != len(out):
        raise ValueError(f"{what}: each id may appear only once, got {out}")
    for i in out:
        _check_id(i, broadcast=False)
    return out


def ping(dev_id: int = BROADCAST_ID) -> bytes:
    """Ping ``dev_id`` (0xFE: every device answers in turn)."""
    return encode_packet(dev_id, Instruction.PING)


def read(dev_id: int, address: int, length: int) -> bytes:
    """Read ``length`` bytes from ``address`` of one device."""
    _check_id(dev_id, broadcast=False)
    return encode_packet(dev_id, Instruction.READ, _addr_len(address, length))


def write(dev_id: int, address: int, data: bytes) -> bytes:
    """Write ``data`` at ``address`` (0xFE: every device, no status)."""
    _check_u16(address, "address")
    if not data:
        raise ValueError("write needs at least one data byte")
    return encode_packet(dev_id, Instruction.WRITE, struct.pack("<H", address) + bytes(data))


def reg_write(dev_id: int, address: int, data: bytes) -> bytes:
    """Like :func:`write`, held until :func:`action`."""
    _check_u16(address, "address")
    if not data:
        raise ValueError("reg write needs at least one data byte")
    return encode_packet(dev_id, Instruction.REG_WRITE, struct.pack("<H", address) + bytes(data))


def action(dev_id: int = BROADCAST_ID) -> bytes:
    """Run the held Reg Write."""
    return encode_packet(dev_id, Instruction.ACTION)


def reboot(dev_id: int) -> bytes:
    """Reboot a device (clears a latched hardware error; torque comes back off)."""
    return encode_packet(dev_id, Instruction.REBOOT)


def factory_reset(dev_id: int, option: int = FactoryReset.EXCEPT_ID_AND_BAUD) -> bytes:
    """Factory reset; ``option`` 0xFF everything, 0x01 all but the id, 0x02 all but id and baud.

    Raises:
        ValueError: an unknown option.
    """
    if option not in (0xFF, 0x01, 0x02):
        raise ValueError(f"factory reset option must be 0xFF, 0x01 or 0x02, got {option}")
    return encode_packet(dev_id, Instruction.FACTORY_RESET, bytes((option,)))


def clear(dev_id: int) -> bytes:
    """Clear the multi-turn count (only while the device does not move)."""
    return encode_packet(dev_id, Instruction.CLEAR, CLEAR_MULTI_TURN)


def sync_read(address: int, length: int, ids: Iterable[int]) -> bytes:
    """Read the same ``length`` bytes at ``address`` of each device; one status per id."""
    id_list = _unique(ids, "sync read")
    return encode_packet(
        BROADCAST_ID, Instruction.SYNC_READ, _addr_len(address, length) + bytes(id_list)
    )


def fast_sync_read(address: int, length: int, ids: Iterable[int]) -> bytes:
    """As :func:`sync_read`, answered by one combined status packet."""
    id_list = _unique(ids, "fast sync read")
    return encode_packet(
        BROADCAST_ID, Instruction.FAST_SYNC_READ, _addr_len(address, length) + bytes(id_list)
    )


def sync_write(address: int, length: int, items: Iterable[tuple[int, bytes]]) -> bytes:
    """Write ``length`` bytes at ``address`` of each ``(id, data)``; no status.

    Raises:
        ValueError: a data block of another length, a repeated id, or no items.
    """
    pairs = list(items)
    _unique((i for i, _ in pairs), "sync write")
    if length < 1:
        raise ValueError(f"sync write length must be >= 1, got {length}")
    params = bytearray(_addr_len(address, length))
    for dev_id, data in pairs:
        if len(data) != length:
            raise ValueError(f"sync write: id {dev_id} has {len(data)} data bytes, want {length}")
        params.append(dev_id)
        params += data
    return encode_packet(BROADCAST_ID, Instruction.SYNC_WRITE, bytes(params))


def _bulk_read(instruction: int, items: Iterable[tuple[int, int, int]], what: str) -> bytes:
    triples = list(items)
    _unique((i for i, _, _ in triples), what)
    params = bytearray()
    for dev_id, address, length in triples:
        params.append(dev_id)
        params += _addr_len(address, length)
    return encode_packet(BROADCAST_ID, instruction, bytes(params))


def bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    """Read ``(id, address, length)`` per device; one status per device, in order."""
    return _bulk_read(Instruction.BULK_READ, items, "bulk read")


def fast_bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    """As :func:`bulk_read`, answered by one combined status packet."""
    return _bulk_read(Instruction.FAST_BULK_READ, items, "fast bulk read")


def bulk_write(items: Iterable[tuple[int, int, bytes]]) -> bytes:
    """Write ``(id, address, data)`` per device; no status.

    Raises:
        ValueError: no items, a repeated id, or empty data.
    """
    triples = list(items)
    _unique((i for i, _, _ in triples), "bulk write")
    params = bytearray()
    for dev_id, address, data in triples:
        if not data:
            raise ValueError(f"bulk write: id {dev_id} has no data")
        params.append(dev_id)
        params += _addr_len(address, len(data))
        params += data
    return encode_packet(BROADCAST_ID, Instruction.BULK_WRITE, bytes(params))


# ---------------------------------------------------------------------- instruction decoders


def _expect(packet: Packet, *codes: int) -> None:
    if packet.instruction not in codes:
        names = ", ".join(f"0x{c:02X}" for c in codes)
        raise FrameError(f"instruction 0x{packet.instruction:02X} is not one of {names}")


def decode_read(packet: Packet) -> tuple[int, int]:
    """``(address, length)`` of a Read packet.

    Raises:
        FrameError: not a Read, or parameters of the wrong size.
    """
    _expect(packet, Instruction.READ)
    if len(packet.params) != 4:
        raise FrameError(f"read has {len(packet.params)} parameter bytes, want 4")
    address, length = struct.unpack("<HH", packet.params)
    return address, length


def decode_write(packet: Packet) -> tuple[int, bytes]:
    """``(address, data)`` of a Write or Reg Write packet.

    Raises:
        FrameError: not a Write/Reg Write, or no data.
    """
    _expect(packet, Instruction.WRITE, Instruction.REG_WRITE)
    if len(packet.params) < 3:
        raise FrameError(f"write has {len(packet.params)} parameter bytes, want at least 3")
    return packet.params[0] | packet.params[1] << 8, packet.params[2:]


def decode_factory_reset(packet: Packet) -> int:
    """The option byte of a Factory Reset packet.

    Raises:
        FrameError: not a Factory Reset, or not one option byte.
    """
    _expect(packet, Instruction.FACTORY_RESET)
    if len(packet.params) != 1:
        raise FrameError(f"factory reset has {len(packet.params)} parameter bytes, want 1")
    return packet.params[0]


def decode_clear(packet: Packet) -> bytes:
    """The parameters of a Clear packet (``CLEAR_MULTI_TURN`` for a multi-turn clear).

    Raises:
        FrameError: not a Clear, or not five parameter bytes.
    """
    _expect(packet, Instruction.CLEAR)
    if len(packet.params) != 5:
        raise FrameError(f"clear has {len(packet.params)} parameter bytes, want 5")
    return packet.params


def decode_sync_read(packet: Packet) -> tuple[int, int, list[int]]:
    """``(address, length, ids)`` of a Sync Read or Fast Sync Read packet.

    Raises:
        FrameError: another instruction, or no id.
    """
    _expect(packet, Instruction.SYNC_READ, Instruction.FAST_SYNC_READ)
    if len(packet.params) < 5:
        raise FrameError(f"sync read has {len(packet.params)} parameter bytes, want at least 5")
    address, length = struct.unpack_from("<HH", packet.params)
    return address, length, list(packet.params[4:])


def decode_sync_write(packet: Packet) -> tuple[int, int, list[tuple[int, bytes]]]:
    """``(address, length, [(id, data)...])`` of a Sync Write packet.

    Raises:
        FrameError: not a Sync Write, or the data does not split into ``length``-byte blocks.
    """
    _expect(packet, Instruction.SYNC_WRITE)
    params = packet.params
    if len(params) < 4:
        raise FrameError(f"sync write has {len(params)} parameter bytes, want at least 4")
    address, length = struct.unpack_from("<HH", params)
    block = length + 1
    body = params[4:]
    if length == 0 or not body or len(body) % block:
        raise FrameError(f"sync write data of {len(body)} bytes is not blocks of 1 + {length}")
    return address, length, [(body[i], body[i + 1 : i + block]) for i in range(0, len(body), block)]


def decode_bulk_read(packet: Packet) -> list[tuple[int, int, int]]:
    """``[(id, address, length)...]`` of a Bulk Read or Fast Bulk Read packet.

    Raises:
        FrameError: another instruction, or parameters not in 5-byte entries.
    """
    _expect(packet, Instruction.BULK_READ, Instruction.FAST_BULK_READ)
    params = packet.params
    if not params or len(params) % 5:
        raise FrameError(f"bulk read has {len(params)} parameter bytes, not 5-byte entries")
    out = []
    for i in range(0, len(params), 5):
        address, length = struct.unpack_from("<HH", params, i + 1)
        out.append((params[i], address, length))
    return out


def decode_bulk_write(packet: Packet) -> list[tuple[int, int, bytes]]:
    """``[(id, address, data)...]`` of a Bulk Write packet.

    Raises:
        FrameError: not a Bulk Write, or entries that overrun the parameters.
    """
    _expect(packet, Instruction.BULK_WRITE)
    params = packet.params
    out = []
    i = 0
    while i < len(params):
        if i + 5 > len(params):
            raise FrameError("bulk write entry header overruns the parameters")
        address, length = struct.unpack_from("<HH", params, i + 1)
        end = i + 5 + length
        if length == 0 or end > len(params):
            raise FrameError(f"bulk write entry of id {params[i]} has a bad length {length}")
        out.append((params[i], address, params[i + 5 : end]))
        i = end
    if not out:
        raise FrameError("bulk write has no entries")
    return out


def decode_ping_status(reply: StatusPacket) -> tuple[int, int]:
    """``(model_number, firmware_version)`` of a Ping reply.

    Raises:
        FrameError: the reply does not carry three data bytes.
    """
    if len(reply.data) != 3:
        raise FrameError(f"ping reply from id {reply.id} has {len(reply.data)} data bytes, want 3")
    return reply.data[0] | reply.data[1] << 8, reply.data[2]


# ---------------------------------------------------------------------- stream parser


class PacketStream:
    """Finds packets in a byte stream (bytes fed in any chunks).

    :meth:`next_packet` returns the next complete valid packet, ``None`` when more bytes are
    needed, or raises :class:`CrcError` / :class:`FrameError` for a corrupt candidate (whose
    header it drops, so the next call resumes the search right after it).  Nothing else is
    ever raised.

    Args:
        max_length: the largest LEN accepted; a header announcing more is a corrupted header
            (a host sets it from the replies it expects, so a corrupted LEN fails fast).
    """

    def __init__(self, max_length: int = DEFAULT_MAX_LENGTH) -> None:
        if not 3 <= max_length <= 0xFFFF:
            raise ValueError(f"max_length must be 3..65535, got {max_length}")
        self.max_length = max_length
        self._buf = bytearray()

    def __len__(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        """Append received bytes."""
        self._buf += data

    def clear(self) -> None:
        """Forget every buffered byte."""
        self._buf.clear()

    def discard_candidate(self) -> bool:
        """Drop the header of an incomplete packet at the front (e.g. after a timeout, when
        its LEN was corrupted), so packets buffered behind it can be found.  Returns whether
        there was one."""
        if self._buf.startswith(HEADER):
            del self._buf[:1]
            return True
        return False

    def next_packet(self) -> Packet | None:
        """The next complete valid packet, or ``None`` (see the class docstring).

        Raises:
            CrcError: a complete candidate failed its CRC.
            FrameError: a candidate header with an impossible id or LEN.
        """
        buf = self._buf
        i = buf.find(HEADER)
        if i < 0:
            # Keep what could be the start of a header split across chunks.
            keep = 3 if buf.endswith(b"\xff\xff\xfd") else 2 if buf.endswith(b"\xff\xff") else 0
            if not keep and buf.endswith(b"\xff"):
                keep = 1
            del buf[: len(buf) - keep]
            return None
        if i:
            del buf[:i]
        if len(buf) < 7:
            return None
        dev_id = buf[4]
        length = buf[5] | buf[6] << 8
        if dev_id in (0xFD, 0xFF) or length < 3 or length > self.max_length:
            del buf[:1]
            raise FrameError(f"corrupted header: id byte 0x{dev_id:02X}, LEN {length}")
        total = 7 + length
        if len(buf) < total:
            return None
        raw = bytes(buf[:total])
        try:
            packet = _finish(raw, dev_id)
        except CrcError:
            del buf[:1]
            raise
        del buf[:total]
        return packet
