"""An SLCAN (Lawicel ASCII) CAN adapter on a pty, bridged to a python-can bus.

:class:`SlcanEndpoint` plays a USB-serial CAN adapter such as a CANable: a host opens
:attr:`SlcanEndpoint.path` (the pty's slave, e.g. ``/dev/pts/7``) with python-can's ``slcan``
interface, and every frame it transmits appears on the bridged python-can bus (usually a
``virtual`` channel an emulator listens on), while every frame on that bus is written to the
host as an SLCAN line.  So a host in another process reaches an in-process emulator, with the
kernel's CAN stack (not available here) out of the picture.

Lines (each ends with CR; the answer is CR for OK, BEL for an error), as python-can 4.x sends
them (``can/interfaces/slcan.py``):

* ``O`` open, ``L`` open listen-only, ``C`` close (both always OK: python-can sends ``O``
  twice when it sets a bit rate);
* ``S0``..``S8`` bit rate code, ``sXXYY`` bit timing registers: only while closed (recorded,
  not enforced: the emulator paces wire time itself); the empty line python-can sends for
  "no data bit rate": OK;
* ``V`` -> ``V1013`` (hardware 10, software 13), ``N`` -> ``NEMU1``, ``F`` -> ``F00``;
  ``Z``, ``M``, ``m``, ``X``, ``Q``: OK;
* ``tIIILDD..`` (standard), ``TIIIIIIIILDD..`` (extended), ``rIIIL`` / ``RIIIIIIIIL``
  (remote): forwarded while open (not listen-only) and answered ``z`` / ``Z`` as Lawicel
  does; malformed (bad hex, DLC above 8, wrong length, id out of range): BEL, not forwarded.
* anything else (CAN FD ``d``/``D``/``b``/``B`` included): BEL.

Frames from the bus reach the host only while the channel is open.  The pty moves bytes
instantly whatever baud rate the host sets; wire time is the emulator's business.  The
endpoint keeps the slave open as well, so the host may close and reopen the port;
:meth:`SlcanEndpoint.close` closes both ends, which the host sees as its adapter unplugged
(its next read or write fails).

Threads: one reads the pty, one reads the bus; writes to the pty are serialised by a lock and
never block for long (a host that stops reading loses frames, counted in ``overruns``).
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import threading
import time
import tty
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import can

OK: Final = b"\r"
BELL: Final = b"\x07"
#: Lawicel bit rate codes S0..S8 (bit/s).
BITRATES: Final[Mapping[str, int]] = {
    "S0": 10_000,
    "S1": 20_000,
    "S2": 50_000,
    "S3": 100_000,
    "S4": 125_000,
    "S5": 250_000,
    "S6": 500_000,
    "S7": 750_000,
    "S8": 1_000_000,
}
_HEX: Final = frozenset("0123456789abcdefABCDEF")
_MAX_LINE: Final = 64  # the longest valid line is 27 characters (T + 8 + 1 + 16 + CR)


class SlcanLineError(ValueError):
    """A line that is not a valid SLCAN frame."""


@dataclass(slots=True)
class SlcanStats:
    """Counters of one endpoint.

    Attributes:
        to_bus: frames the host sent, forwarded to the bus.
        to_host: frames from the bus written to the host.
        refused: lines answered with BEL (malformed, unknown, or not allowed now).
        overruns: frames for the host dropped because it did not read them in time.
    """

    to_bus: int = 0
    to_host: int = 0
    refused: int = 0
    overruns: int = 0


def parse_frame_line(line: str) -> can.Message:
    """A ``t``/``T``/``r``/``R`` line (without its CR) as a python-can message.

    Raises:
        SlcanLineError: not such a line, bad hex, DLC above 8, the wrong length, an id out of
            range.
    """
    if not line or line[0] not in "tTrR":
        raise SlcanLineError(f"not a frame line: {line[:1]!r}")
    extended = line[0] in "TR"
    remote = line[0] in "rR"
    id_len = 8 if extended else 3
    head = line[1 : 1 + id_len + 1]
    if len(head) != id_len + 1 or not set(head[:id_len]) <= _HEX or not head[-1].isdigit():
        raise SlcanLineError(f"bad id or DLC in {line!r}")
    can_id = int(head[:id_len], 16)
    dlc = int(head[-1])
    if dlc > 8 or can_id > (0x1FFFFFFF if extended else 0x7FF):
        raise SlcanLineError(f"id or DLC out of range in {line!r}")
    payload = line[2 + id_len :]
    want = 0 if remote else 2 * dlc
    if len(payload) != want or not set(payload) <= _HEX:
        raise SlcanLineError(f"expected {want} hex digits of data in {line!r}")
    return can.Message(
        arbitration_id=can_id,
        is_extended_id=extended,
        is_remote_frame=remote,
        dlc=dlc,
        data=None if remote else bytes.fromhex(payload),
        timestamp=time.time(),
    )


def format_frame_line(msg: can.Message) -> bytes:
    """A python-can message as an SLCAN line (CR included).

    Raises:
        SlcanLineError: an FD frame or more than 8 bytes (classic SLCAN cannot carry it).
    """
    if msg.is_fd or msg.dlc > 8:
        raise SlcanLineError("classic SLCAN carries no CAN FD frame")
    if msg.is_extended_id:
        head = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}{msg.dlc:d}"
    else:
        head = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}{msg.dlc:d}"
    body = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return (head + body).encode("ascii") + OK


class SlcanEndpoint:
    """An SLCAN adapter on a pty bridged to a python-can bus (see the module docstring).

    Args:
        interface, channel: the python-can bus to bridge (its own instance is opened).
        ack_transmit: answer a transmitted frame with ``z``/``Z`` as Lawicel does (else CR).
        bus_options: extra keyword arguments of ``can.Bus``.
    """

    def __init__(
        self,
        interface: str = "virtual",
        channel: str = "slcan0",
        *,
        ack_transmit: bool = True,
        bus_options: Mapping[str, Any] | None = None,
    ) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master = master
        self._slave = slave
        #: The host side's device path (give it to python-can's ``slcan`` as the channel).
        self.path: str = os.ttyname(slave)
        self.interface = interface
        self.channel = channel
        self.ack_transmit = ack_transmit
        self.stats = SlcanStats()
        #: Whether the host opened the CAN channel (``O`` or ``L``), and listen-only.
        self.is_open = False
        self.listen_only = False
        #: The bit rate the host asked for (``S`` code), ``None`` if never set.
        self.bitrate: int | None = None
        self._bus_options = dict(bus_options or {})
        self._bus: can.BusABC | None = None
        self._write_lock = threading.Lock()
        self._running = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False

    def start(self) -> SlcanEndpoint:
        """Open the bridged bus and start forwarding.

        Raises:
            RuntimeError: already started or closed.
        """
        if self._threads or self._closed:
            raise RuntimeError("SLCAN endpoint already started or closed")
        self._bus = can.Bus(interface=self.interface, channel=self.channel, **self._bus_options)
        self._running.set()
        for target, name in ((self._pty_loop, "slcan-pty"), (self._bus_loop, "slcan-bus")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop forwarding and close both ends of the pty (the host's port fails).
        Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._running.clear()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        with self._write_lock:
            for fd in (self._master, self._slave):
                with contextlib.suppress(OSError):
                    os.close(fd)
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> SlcanEndpoint:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the protocol

    def handle_line(self, line: str) -> bytes:
        """Answer one host line (without its CR); forwards frames to the bus."""
        cmd = line[:1]
        if cmd in ("t", "T", "r", "R"):
            if not self.is_open or self.listen_only:
                return self._refuse()
            try:
                msg = parse_frame_line(line)
            except SlcanLineError:
                return self._refuse()
            bus = self._bus
            if bus is None:
                return self._refuse()
            try:
                bus.send(msg)
            except can.CanError:
                return self._refuse()
            self.stats.to_bus += 1
            if not self.ack_transmit:
                return OK
            return b"Z\r" if cmd in ("T", "R") else b"z\r"
        if line in ("O", "L"):
            self.is_open = True
            self.listen_only = line == "L"
            return OK
        if line == "C":
            self.is_open = False
            self.listen_only = False
            return OK
        if line in BITRATES:
            if self.is_open:
                return self._refuse()
            self.bitrate = BITRATES[line]
            return OK
        if cmd == "s":
            if self.is_open or len(line) != 5 or not set(line[1:]) <= _HEX:
                return self._refuse()
            return OK
        if line == "":
            return OK
        if line == "V":
            return b"V1013\r"
        if line == "N":
            return b"NEMU1\r"
        if line == "F":
            return b"F00\r"
        if cmd in ("Z", "M", "m", "X", "Q"):
            return OK
        return self._refuse()

    def _refuse(self) -> bytes:
        self.stats.refused += 1
        return BELL

    # ------------------------------------------------------------------ threads

    def _write(self, data: bytes, *, deadline_s: float = 0.1) -> bool:
        """Write all of ``data`` to the host, waiting at most ``deadline_s`` for room."""
        end = time.monotonic() + deadline_s
        with self._write_lock:
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self._master, view)
                    view = view[n:]
                except BlockingIOError:
                    left = end - time.monotonic()
                    if left <= 0.0:
                        return False
                    select.select([], [self._master], [], left)
                except OSError:
                    return False
        return True

    def _pty_loop(self) -> None:
        buf = bytearray()
        while self._running.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
                if not ready:
                    continue
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError as exc:
                if exc.errno == errno.EIO:  # no host has the slave open (we keep one: rare)
                    time.sleep(0.01)
                    continue
                return
            buf.extend(chunk)
            while (end := buf.find(b"\r")) >= 0:
                raw = bytes(buf[:end])
                del buf[: end + 1]
                try:
                    line = raw.decode("ascii").strip("\n")
                except UnicodeDecodeError:
                    self._write(self._refuse())
                    continue
                self._write(self.handle_line(line))
            if len(buf) > _MAX_LINE:  # garbage without a CR: resynchronise
                buf.clear()
                self._write(self._refuse())

    def _bus_loop(self) -> None:
        bus = self._bus
        assert bus is not None
        while self._running.is_set():
            try:
                msg = bus.recv(0.05)
            except can.CanError:
                return
            if msg is None or not self.is_open or msg.is_error_frame:
                continue
            try:
                line = format_frame_line(msg)
            except SlcanLineError:
                continue
            if self._write(line):
                self.stats.to_host += 1
            else:
                self.stats.overruns += 1
