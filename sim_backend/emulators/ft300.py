"""A byte-exact Robotiq FT 300 on a pty, reporting the simulated bar wrench.

Written from the protocol reference (§3.2) without the driver's code: its own CRC (bitwise,
where the driver's is table-driven), its own frame builders and request parser.

Behaviour (what a host sees on :attr:`Ft300Emulator.port`):

* **Modbus RTU** at 19 200 Bd, slave 9.  A request is the bytes received before a silence of
  3.5 characters.  FC03 reads any of: 180-185 (the wrench, int16, 1/100 N and 1/1000 N·m),
  190-192 (acceleration in 1/1000 g: gravity in the sensor frame), 410 (output mode),
  500-502 (firmware ``ccc-u.u.u``), 510-513 (serial number), 514 (production year).  FC16 may
  write register 410 only; writing 0x0200 starts the stream after the echo.  An unknown
  function gets exception 1, an address outside the map exception 2; frames with a bad CRC,
  for another slave or broadcast get no reply.  Replies leave after the wire time of the
  request and the reply (a pty has no baud rate of its own).
* **Stream**: a 16-byte frame every 10 ms of wall time (deadline-paced), ``20 4E``, six int16
  little-endian counts, CRC-16/MODBUS of the first 14 bytes; each frame is sampled when it is
  due and arrives whole after its wire time (8.3 ms at 19 200 Bd).  While streaming, Modbus requests
  are ignored; 50 consecutive 0xFF bytes stop the stream (the emulator requires the full 50
  of the vendor driver) and the sensor is back in Modbus mode.

Wrench: read from the world's ``ft_force`` / ``ft_torque`` sensors through a
:class:`~sim_backend.devices.SimForceTorqueSensor` (its frame and sign), plus the configurable
true offset of the sensor, converted at 100 counts/N and 1000 counts/N·m, rounded and
saturated to int16 (±327.67 N, ±32.767 N·m).

Threading: one emulator thread does the I/O and reads the world under :attr:`lock`.  Whoever
steps or changes the world while the emulator runs must hold ``emulator.lock`` too.

Fault injection: ``crc_error_rate`` (each frame sent, stream or Modbus, gets a wrong CRC with
that probability; needs a seeded ``rng``), ``stream_stops_after_s`` / :meth:`inject_stream_stop`
(the stream goes silent while the sensor stays in stream mode, until a stop sequence and a new
start), ``lose_start_echo`` (the echo of the write that starts the stream is lost on the
wire: the stream starts all the same), :meth:`disconnect` (the bus is gone),
``streaming_at_start`` (a sensor that streams from power-up), and a host at the wrong baud
rate (read from the pty's line settings: bytes either way are garbled, as a UART at the wrong
speed sees them).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from types import TracebackType

import mujoco
import numpy as np
from numpy.typing import NDArray

from sim_backend.devices import SimForceTorqueSensor
from sim_backend.emulators._ftpty import FtPty
from sim_backend.model import FT_SITE
from sim_backend.world import SimWorld

FT300_BAUD = 19200
FT300_SLAVE = 9
STREAM_PERIOD_S = 0.01
#: Consecutive 0xFF bytes that stop the stream.
STOP_RUN = 50
FORCE_COUNTS_PER_N = 100
TORQUE_COUNTS_PER_NM = 1000
START_STREAM_VALUE = 0x0200
OUTPUT_MODE_REGISTER = 410


# ---------------------------------------------------------------------- independent builders


def modbus_crc(data: bytes | bytearray) -> int:
    """CRC-16/MODBUS, bit by bit (reflected polynomial 0xA001, initial value 0xFFFF)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            lsb = crc & 1
            crc >>= 1
            if lsb:
                crc ^= 0xA001
    return crc


def _crc_bytes(data: bytes | bytearray) -> bytes:
    crc = modbus_crc(data)
    return crc.to_bytes(2, "little")


def build_stream_frame(counts: Sequence[int]) -> bytes:
    """A stream frame: ``20 4E``, six int16 little-endian, CRC of the first 14 bytes."""
    body = b"\x20\x4e" + b"".join(int(c).to_bytes(2, "little", signed=True) for c in counts)
    return body + _crc_bytes(body)


def build_read_reply(slave: int, values: Sequence[int]) -> bytes:
    """FC03 reply: slave, 3, byte count, registers big-endian, CRC."""
    body = bytes([slave, 3, 2 * len(values)]) + b"".join(
        (v & 0xFFFF).to_bytes(2, "big") for v in values
    )
    return body + _crc_bytes(body)


def build_write_reply(slave: int, address: int, count: int) -> bytes:
    """FC16 reply: slave, 16, address, count (echoed), CRC."""
    body = bytes([slave, 16]) + address.to_bytes(2, "big") + count.to_bytes(2, "big")
    return body + _crc_bytes(body)


def build_exception(slave: int, function: int, code: int) -> bytes:
    """Exception reply: slave, function + 0x80, code, CRC."""
    body = bytes([slave, function | 0x80, code])
    return body + _crc_bytes(body)


def parse_request(frame: bytes) -> tuple[int, int, int, int, tuple[int, ...]] | None:
    """``(slave, function, address, count, values)`` of a request, or ``None`` if the bytes are
    not one (bad CRC, wrong length).  ``values`` is empty except for FC16; for another function
    address and count are 0."""
    if len(frame) < 4 or modbus_crc(frame[:-2]) != int.from_bytes(frame[-2:], "little"):
        return None
    slave, function = frame[0], frame[1]
    if function == 3:
        if len(frame) != 8:
            return None
        address = int.from_bytes(frame[2:4], "big")
        count = int.from_bytes(frame[4:6], "big")
        return slave, function, address, count, ()
    if function == 16:
        if len(frame) < 9:
            return None
        address = int.from_bytes(frame[2:4], "big")
        count = int.from_bytes(frame[4:6], "big")
        nbytes = frame[6]
        if nbytes != 2 * count or len(frame) != 9 + nbytes:
            return None
        values = tuple(int.from_bytes(frame[7 + 2 * i : 9 + 2 * i], "big") for i in range(count))
        return slave, function, address, count, values
    return slave, function, 0, 0, ()


def _ascii_word(hi: int, lo: int) -> int:
    return ((hi & 0xFF) << 8) | (lo & 0xFF)


# ---------------------------------------------------------------------- the emulator


class Ft300Emulator:
    """An FT 300 on a pty (see the module docstring).

    Args:
        world: the simulated world whose ``ft_force`` / ``ft_torque`` sensors it reports.
        baud: the sensor's line speed.
        slave: its Modbus slave id.
        serial_prefix, serial_number: the serial number ``<prefix>-<number>`` in 510-513.
        firmware: three ASCII characters and three version numbers (500-502).
        production_year: register 514.
        offset_force_n, offset_torque_nm: the sensor's true offset added to every reading.
        streaming_at_start: stream from the start (a sensor left streaming), else Modbus.
        crc_error_rate: probability that a frame sent has a wrong CRC (needs ``rng``).
        rng: seeded generator for the fault injection.
        stream_stops_after_s: the stream goes silent this long (wall time) after it first
            started; ``None``: never.
        lose_start_echo: the echo of the next write that starts the stream is not sent (as if
            lost on the wire); the stream starts as usual.  Cleared once used.

    Raises:
        ValueError: a bad rate, a rate without ``rng``, or identity fields out of range.
    """

    def __init__(
        self,
        world: SimWorld,
        *,
        baud: int = FT300_BAUD,
        slave: int = FT300_SLAVE,
        serial_prefix: str = "FTS",
        serial_number: int = 1234,
        firmware: tuple[str, int, int, int] = ("FTS", 3, 0, 2),
        production_year: int = 2024,
        offset_force_n: Sequence[float] = (0.0, 0.0, 0.0),
        offset_torque_nm: Sequence[float] = (0.0, 0.0, 0.0),
        streaming_at_start: bool = False,
        crc_error_rate: float = 0.0,
        rng: np.random.Generator | None = None,
        stream_stops_after_s: float | None = None,
        lose_start_echo: bool = False,
    ) -> None:
        if not (math.isfinite(crc_error_rate) and 0.0 <= crc_error_rate <= 1.0):
            raise ValueError(f"crc_error_rate must be in [0, 1], got {crc_error_rate}")
        if crc_error_rate > 0.0 and rng is None:
            raise ValueError("crc_error_rate needs a seeded numpy Generator (rng)")
        if len(serial_prefix) != 3 or len(firmware[0]) != 3:
            raise ValueError("serial_prefix and the firmware name must be 3 characters")
        if not 0 <= serial_number < 2**32:
            raise ValueError(f"serial_number must fit in 32 bits, got {serial_number}")
        self.world = world
        self.baud = baud
        self.slave = slave
        self.offset = np.array([*offset_force_n, *offset_torque_nm], dtype=np.float64)
        if self.offset.shape != (6,):
            raise ValueError("offsets must be two 3-vectors")
        self.crc_error_rate = crc_error_rate
        self.stream_stops_after_s = stream_stops_after_s
        self.lose_start_echo = lose_start_echo
        self._rng = rng
        #: Hold it while stepping or changing :attr:`world` (the emulator reads it under it).
        self.lock = threading.Lock()
        self._truth = SimForceTorqueSensor(world, name="FT 300 emulator truth")
        self._truth.configure()
        self._site = world.id_of(mujoco.mjtObj.mjOBJ_SITE, FT_SITE, "the FT 300 emulator")
        sp = serial_prefix.encode("ascii")
        fw = firmware[0].encode("ascii")
        self._identity: dict[int, int] = {
            500: _ascii_word(fw[0], fw[1]),
            501: _ascii_word(fw[2], firmware[1]),
            502: _ascii_word(firmware[2], firmware[3]),
            510: _ascii_word(sp[0], sp[1]),
            511: _ascii_word(sp[2], 0),
            512: serial_number & 0xFFFF,
            513: serial_number >> 16,
            514: production_year,
        }
        self._output_mode = START_STREAM_VALUE if streaming_at_start else 0
        self._pty = FtPty()
        #: The host side: give it to the driver (``Ft300Sensor(emulator.port)``).
        self.port = self._pty.path
        self._streaming = streaming_at_start
        self._silent = False
        self._stream_t0 = math.nan
        self._ff_run = 0
        #: the stream frame on its way: when its last byte arrives (monotonic s), its bytes
        self._on_wire: tuple[float, bytes] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._counts = np.zeros(6)
        self._gravity = np.zeros(3)
        #: Counters (read them any time).
        self.frames_sent = 0
        self.corrupted_frames = 0
        self.requests_served = 0
        self.garbled_bytes = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> Ft300Emulator:
        """Start the emulator thread (idempotent); returns ``self``."""
        if self._thread is None and not self._pty.closed:
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._run, name=f"ft300-emulator {self.port}", daemon=True
            )
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and remove the pty.  Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._pty.close()

    def disconnect(self) -> None:
        """Fault injection: the bus is gone (the host's next I/O on the port fails)."""
        self.close()

    def __enter__(self) -> Ft300Emulator:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ state and faults

    @property
    def streaming(self) -> bool:
        """Whether the sensor is in stream mode (frames go out unless the stream is silent)."""
        return self._streaming

    def inject_stream_stop(self) -> None:
        """Fault injection: the stream goes silent now (until stopped and started again)."""
        self._silent = True

    def counts(self) -> tuple[int, ...]:
        """The six counts the sensor would send now (reads the world under :attr:`lock`)."""
        out = np.zeros(6)  # not the thread's buffer: this runs in the caller's thread
        self._sample(out)
        return tuple(int(c) for c in out)

    # ------------------------------------------------------------------ the thread

    def _baud_ok(self) -> bool:
        return self._pty.host_baud() == self.baud

    def _garble(self, data: bytes) -> bytes:
        # what a UART at the wrong speed makes of these bytes: something else entirely
        self.garbled_bytes += len(data)
        return bytes(((b * 37) ^ 0xA5) & 0xFF for b in data)

    def _send(self, frame: bytes) -> None:
        rng = self._rng
        if rng is not None and self.crc_error_rate > 0.0 and rng.random() < self.crc_error_rate:
            crc = int.from_bytes(frame[-2:], "little") ^ (1 << int(rng.integers(0, 16)))
            frame = frame[:-2] + crc.to_bytes(2, "little")
            self.corrupted_frames += 1
        if not self._baud_ok():
            frame = self._garble(frame)
        self._pty.write(frame)

    def _wire_s(self, n: int) -> float:
        return n * 10.0 / self.baud

    def _run(self) -> None:
        rx = bytearray()
        last_rx = 0.0
        gap = max(3.5 * 10.0 / self.baud, 0.00175)
        next_frame = time.monotonic()
        if self._streaming:
            self._stream_t0 = next_frame
        while not self._stop.is_set():
            now = time.monotonic()
            if self._streaming:
                timeout = max(0.0, next_frame - now)
                if self._on_wire is not None:
                    timeout = min(timeout, max(0.0, self._on_wire[0] - now))
            elif rx:
                timeout = max(0.0, last_rx + gap - now)
            else:
                timeout = 0.02
            try:
                data = self._pty.read(min(timeout, 0.02))
            except (OSError, ValueError):
                return  # the pty was closed
            now = time.monotonic()
            if data:
                if not self._baud_ok():
                    data = self._garble(data)
                if self._streaming:
                    self._watch_for_stop(data)
                    if not self._streaming:
                        rx.clear()
                        self._on_wire = None  # the frame being sent is cut off
                else:
                    rx += data
                    last_rx = now
            if not self._streaming and rx and now - last_rx >= gap:
                request, rx = bytes(rx), bytearray()
                if self._serve(request):
                    next_frame = time.monotonic() + STREAM_PERIOD_S
            if self._on_wire is not None and now >= self._on_wire[0]:
                self._send(self._on_wire[1])
                self._on_wire = None
                self.frames_sent += 1
            if self._streaming and now >= next_frame:
                self._stream_one(now)
                next_frame += STREAM_PERIOD_S
                if next_frame < now:  # fell behind (the host stalled us): restart the pace
                    next_frame = now + STREAM_PERIOD_S

    def _watch_for_stop(self, data: bytes) -> None:
        for b in data:
            if b == 0xFF:
                self._ff_run += 1
                if self._ff_run >= STOP_RUN:
                    self._streaming = False
                    self._silent = False
                    self._output_mode = 0
                    self._ff_run = 0
                    return
            else:
                self._ff_run = 0

    def _stream_one(self, now: float) -> None:
        if math.isnan(self._stream_t0):
            self._stream_t0 = now
        stops = self.stream_stops_after_s
        if stops is not None and now - self._stream_t0 >= stops:
            self._silent = True
            self.stream_stops_after_s = None  # once: a restart clears the stall
        if self._silent:
            return
        self._sample(self._counts, self._gravity)
        frame = build_stream_frame([int(c) for c in self._counts])
        # sampled now, its last byte arrives after the frame's wire time (8.3 ms at 19200 Bd)
        self._on_wire = (now + self._wire_s(len(frame)), frame)

    def _sample(self, out: NDArray[np.float64], gravity: NDArray[np.float64] | None = None) -> None:
        """The six counts into ``out`` (and the accelerometer's reading into ``gravity``)."""
        with self.lock:
            w = self._truth.read_raw()
            out[:3] = w.force_n
            out[3:] = w.torque_nm
            if gravity is not None:
                # accelerometer at rest (190-192): minus gravity in the sensor frame, in g; the
                # third row of the site rotation is world z in sensor coordinates
                gravity[:] = self.world.data.site_xmat[self._site, 6:9]
        out += self.offset
        out[:3] *= FORCE_COUNTS_PER_N
        out[3:] *= TORQUE_COUNTS_PER_NM
        np.rint(out, out=out)
        np.clip(out, -0x8000, 0x7FFF, out=out)

    # ------------------------------------------------------------------ Modbus

    def _register(self, address: int) -> int | None:
        if 180 <= address <= 185:
            return int(self._counts[address - 180]) & 0xFFFF
        if 190 <= address <= 192:
            return round(float(self._gravity[address - 190]) * 1000.0) & 0xFFFF
        if address == OUTPUT_MODE_REGISTER:
            return self._output_mode
        return self._identity.get(address)

    def _serve(self, frame: bytes) -> bool:
        """Answer one request; returns True when it started the stream."""
        request = parse_request(frame)
        if request is None:
            return False
        slave, function, address, count, values = request
        if slave != self.slave:
            return False  # another slave, or broadcast (no reply to broadcasts)
        start = False
        if function == 3:
            if not 1 <= count <= 125:
                reply = build_exception(slave, function, 3)
            else:
                self._sample(self._counts, self._gravity)
                regs = [self._register(a) for a in range(address, address + count)]
                if any(r is None for r in regs):
                    reply = build_exception(slave, function, 2)
                else:
                    reply = build_read_reply(slave, [r for r in regs if r is not None])
        elif function == 16:
            if not 1 <= count <= 123:
                reply = build_exception(slave, function, 3)
            elif address != OUTPUT_MODE_REGISTER or count != 1:
                reply = build_exception(slave, function, 2)
            else:
                self._output_mode = values[0]
                reply = build_write_reply(slave, address, count)
                start = values[0] == START_STREAM_VALUE
        else:
            reply = build_exception(slave, function, 1)
        time.sleep(self._wire_s(len(frame) + len(reply)))
        if start and self.lose_start_echo:
            self.lose_start_echo = False  # once: the echo is lost on the wire
        else:
            self._send(reply)
        self.requests_served += 1
        if start:
            self._streaming = True
            self._silent = False
            self._ff_run = 0
        return start
