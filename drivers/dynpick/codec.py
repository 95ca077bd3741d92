"""Wacoh-tech DynPick ASCII serial protocol: pure functions, no I/O (protocol reference §3.3).

Line: 921 600 Bd, 8N1, raw.  Requests are one or two ASCII characters; the sensor answers:

* ``R``: one record of :data:`RECORD_LENGTH` (27) bytes: a decimal digit (record counter),
  six groups of 4 hexadecimal digits (Fx, Fy, Fz, Mx, My, Mz in counts, 8192 at zero load),
  then a 2-byte line end (CR LF assumed, **[U]**: pass another one to the parsers if the
  sensor differs).
* ``p``: the six sensitivities (LSB/N for forces, LSB/N·m for moments) as ASCII decimals
  separated by commas, :data:`SENSITIVITY_REPLY_LENGTH` (46) bytes with the line end.
* ``O``: zero the offset inside the sensor; drivers send it :data:`OFFSET_REPEAT` times (it
  "only works when sent several times").  ``S`` / ``E``: start / stop continuous records.
  ``nF`` (n in 1, 2, 4, 8): set the output frequency divider; ``0F``: query it (a 3-byte reply,
  the digit first).  ``V``: a version string.

There is no checksum: a record is valid when it has the exact length, a digit, 24 hex digits
and the line end, and is delimited by line ends on both sides (so a byte inserted or lost is
caught).  A hex digit corrupted into another hex digit cannot be detected by this protocol.
Every malformed input raises a :class:`DynPickProtocolError` (a ``ValueError``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Final, NamedTuple

from calib.model import FtCalibration

BAUD: Final = 921600
LINE_END: Final = b"\r\n"
#: Counts at zero load.
ZERO_COUNT: Final = 8192
RECORD_LENGTH: Final = 27
#: Characters of a record before its line end.
RECORD_BODY_LENGTH: Final = 25
SENSITIVITY_REPLY_LENGTH: Final = 46
DIVIDER_REPLY_LENGTH: Final = 3
OFFSET_REPEAT: Final = 3
DIVIDERS: Final = (1, 2, 4, 8)

REQUEST_RECORD: Final = b"R"
REQUEST_SENSITIVITIES: Final = b"p"
RESET_OFFSET: Final = b"O"
START_CONTINUOUS: Final = b"S"
STOP_CONTINUOUS: Final = b"E"
REQUEST_VERSION: Final = b"V"
QUERY_DIVIDER: Final = b"0F"

_HEX: Final = frozenset(b"0123456789ABCDEFabcdef")
_DIGITS: Final = frozenset(b"0123456789")
_DECIMAL: Final = re.compile(rb"[0-9]{1,6}(?:\.[0-9]{1,6})?")


class DynPickProtocolError(ValueError):
    """Bytes that are not a valid DynPick reply; the message says why."""


class Record(NamedTuple):
    """One sample: the record counter (0-9) and the six raw counts."""

    counter: int
    counts: tuple[int, int, int, int, int, int]


def set_divider_request(divider: int) -> bytes:
    """The ``nF`` request setting the output frequency divider.

    Raises:
        ValueError: ``divider`` is not 1, 2, 4 or 8.
    """
    if divider not in DIVIDERS:
        raise ValueError(f"the frequency divider must be one of {DIVIDERS}, got {divider}")
    return b"%dF" % divider


def encode_record(counter: int, counts: Sequence[int], line_end: bytes = LINE_END) -> bytes:
    """A record as the sensor sends it (uppercase hex; for tests and tools).

    Raises:
        ValueError: counter not 0-9, not six counts, or a count outside 0..0xFFFF.
    """
    if not 0 <= counter <= 9:
        raise ValueError(f"the record counter is one digit, got {counter}")
    if len(counts) != 6:
        raise ValueError(f"a record carries 6 counts, got {len(counts)}")
    if any(not 0 <= c <= 0xFFFF for c in counts):
        raise ValueError(f"counts must be in 0..65535, got {list(counts)}")
    return (b"%d" % counter) + b"".join(b"%04X" % c for c in counts) + line_end


def parse_record_body(body: bytes | bytearray | memoryview) -> Record:
    """The record in its 25 characters before the line end.

    Raises:
        DynPickProtocolError: wrong length, counter not a digit, or a non-hex character.
    """
    if len(body) != RECORD_BODY_LENGTH:
        raise DynPickProtocolError(
            f"a record has {RECORD_BODY_LENGTH} characters before its line end, got {len(body)}"
        )
    if body[0] not in _DIGITS:
        raise DynPickProtocolError(f"record counter {bytes(body[:1])!r} is not a digit")
    for i in range(1, RECORD_BODY_LENGTH):
        if body[i] not in _HEX:
            raise DynPickProtocolError(
                f"character {i} of the record, {bytes(body[i : i + 1])!r}, is not hexadecimal"
            )
    text = bytes(body)
    c = tuple(int(text[1 + 4 * i : 5 + 4 * i], 16) for i in range(6))
    return Record(body[0] - 0x30, (c[0], c[1], c[2], c[3], c[4], c[5]))


def parse_record(reply: bytes | bytearray, line_end: bytes = LINE_END) -> Record:
    """The record of a 27-byte reply to ``R``.

    Raises:
        DynPickProtocolError: not a valid record.
    """
    if len(reply) != RECORD_BODY_LENGTH + len(line_end):
        raise DynPickProtocolError(
            f"a record is {RECORD_BODY_LENGTH + len(line_end)} bytes, got {len(reply)}"
        )
    if bytes(reply[RECORD_BODY_LENGTH:]) != line_end:
        raise DynPickProtocolError(
            f"record line end {bytes(reply[RECORD_BODY_LENGTH:])!r}, expected {line_end!r}"
        )
    return parse_record_body(memoryview(reply)[:RECORD_BODY_LENGTH])


class RecordParser:
    """Finds records in a byte stream (replies to ``R`` or continuous output).

    The bytes between two line ends must be exactly one record; anything else is counted as
    rejected and skipped.  After :meth:`reset` the next byte is taken to start a record (call
    it after flushing the port, just before a request); otherwise bytes before the first line
    end are a partial record and rejected.

    Attributes:
        records: valid records found.
        rejected: segments that were not a valid record.
    """

    def __init__(self, line_end: bytes = LINE_END, *, at_boundary: bool = True) -> None:
        if not line_end:
            raise ValueError("the line end must not be empty")
        self.line_end = line_end
        self._buf = bytearray()
        self._at_boundary = at_boundary
        self.records = 0
        self.rejected = 0

    def reset(self) -> None:
        """Drop any partial record; the next byte starts a record."""
        self._buf.clear()
        self._at_boundary = True

    def feed(self, data: bytes | bytearray) -> list[Record]:
        """Add received bytes; returns each valid record completed, in order."""
        buf = self._buf
        buf += data
        out: list[Record] = []
        pos = 0
        end = self.line_end
        while True:
            i = buf.find(end, pos)
            if i < 0:
                break
            segment = memoryview(buf)[pos:i]
            if self._at_boundary and len(segment) == RECORD_BODY_LENGTH:
                try:
                    out.append(parse_record_body(segment))
                    self.records += 1
                except DynPickProtocolError:
                    self.rejected += 1
            else:
                self.rejected += 1
            segment.release()
            self._at_boundary = True
            pos = i + len(end)
        del buf[:pos]
        # a segment longer than a record can never become one: drop it now
        if len(buf) > RECORD_BODY_LENGTH + len(end) - 1:
            keep = len(end) - 1
            del buf[: len(buf) - keep]
            self._at_boundary = False  # counted as rejected when its line end comes
        return out


def parse_sensitivities(
    reply: bytes | bytearray, line_end: bytes = LINE_END
) -> tuple[float, float, float, float, float, float]:
    """The six sensitivities of the reply to ``p`` (LSB/N x3, LSB/N·m x3).

    Raises:
        DynPickProtocolError: not six positive decimals separated by commas, ended by
            ``line_end``.
    """
    text = bytes(reply)
    if not text.endswith(line_end):
        raise DynPickProtocolError(f"sensitivity reply {text!r} does not end with {line_end!r}")
    fields = text[: len(text) - len(line_end)].split(b",")
    if len(fields) != 6:
        raise DynPickProtocolError(
            f"sensitivity reply has {len(fields)} fields, expected 6: {text!r}"
        )
    values = []
    for f in fields:
        if not _DECIMAL.fullmatch(f):
            raise DynPickProtocolError(f"sensitivity {f!r} is not a decimal number")
        v = float(f)
        if not (math.isfinite(v) and v > 0.0):
            raise DynPickProtocolError(f"sensitivity {f!r} must be > 0")
        values.append(v)
    return (values[0], values[1], values[2], values[3], values[4], values[5])


def parse_divider_reply(reply: bytes | bytearray) -> int:
    """The divider in the 3-byte reply to ``0F``.

    Raises:
        DynPickProtocolError: wrong length or not one of 1, 2, 4, 8.
    """
    if len(reply) != DIVIDER_REPLY_LENGTH:
        raise DynPickProtocolError(
            f"the divider reply is {DIVIDER_REPLY_LENGTH} bytes, got {len(reply)}"
        )
    d = reply[0] - 0x30
    if d not in DIVIDERS:
        raise DynPickProtocolError(f"divider {bytes(reply[:1])!r} is not one of {DIVIDERS}")
    return d


def counts_to_wrench(
    counts: Sequence[int], sensitivities: Sequence[float]
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(force_n, torque_nm)``: ``(raw - 8192) / s`` per axis."""
    si = [(c - ZERO_COUNT) / s for c, s in zip(counts, sensitivities, strict=True)]
    return tuple(si[:3]), tuple(si[3:])


def sensitivity_calibration(
    sensitivities: Sequence[float], serial: str = "unknown"
) -> FtCalibration:
    """The calibration the sensor's own sensitivities give: bias 8192, ``diag(1 / s)``."""
    if len(sensitivities) != 6:
        raise ValueError(f"6 sensitivities needed, got {len(sensitivities)}")
    matrix = tuple(
        tuple(1.0 / sensitivities[i] if i == j else 0.0 for j in range(6)) for i in range(6)
    )
    return FtCalibration(
        serial=serial, model="DynPick", bias=(float(ZERO_COUNT),) * 6, matrix=matrix
    )
