"""Robotiq FT 300 on a serial port (pyserial URL): the HAL :class:`ForceTorqueSensor`.

Bring-up (:meth:`Ft300Sensor.configure`): open the port exclusively at 19 200 Bd 8N1; listen
briefly and, if the sensor is already streaming, stop it (:data:`codec.STOP_STREAM_SEQUENCE`,
quiet, settle); read its firmware (the vendor's check: first character ``'F'``), serial number
and production year over Modbus; start the stream (0x0200 to register 410); start a reader
thread; wait for the first valid frame.

Reading: the reader thread parses the stream (CRC-checked, resynchronising on garbage) and
keeps the newest frame with its arrival time (``time.monotonic()``, s).  :meth:`read` never
blocks on the port: it converts the newest frame (N, N·m, sensor frame) and returns it with
that stamp.  When the stream stops, the stamp stops advancing (the loop sees it); once no
valid frame has come for ``stale_timeout_s`` the read raises
:class:`~robot_runtime.errors.CommunicationError`, as it does at once when the port fails.
A silence counts only while the reader thread runs: when it has not looked at the port for
:data:`HOST_STALL_S` beyond its read timeout (the host descheduled it, the frames are waiting
in the port), the read keeps the newest frame, its stamp unchanged, for up to a second
``stale_timeout_s`` (``stalls_forgiven`` counts such reads).

:meth:`close` stops the reader thread, sends the stop sequence (the sensor is back in Modbus
mode for the next bring-up) and closes the port.  :meth:`recover` does the whole bring-up
again.  Tare is host-side (HAL :meth:`~ForceTorqueSensor.tare`): the FT 300 has no zero
command.
"""

from __future__ import annotations

import contextlib
import math
import termios
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import serial

from calib.model import FtCalibration, apply_ft_matrix
from drivers import HOST_STALL_S, port_error_words
from drivers.ft300 import codec
from robot_runtime.errors import CommunicationError, DeviceFaultError, HalError
from robot_runtime.hal import ForceTorqueSensor, Wrench

T = TypeVar("T")

#: Exceptions pyserial raises for a port that cannot be opened or has failed.
_PORT_ERRORS = (serial.SerialException, OSError, ValueError, termios.error)
#: How long to listen for stream frames when the echo of the start was lost, s (the stream
#: sends a frame every 10 ms).
STREAM_CONFIRM_S = 0.06
#: The reader's blocking read on the port (s): it looks at least this often while it runs.
READER_TIMEOUT_S = 0.02


class Ft300Sensor(ForceTorqueSensor):
    """A Robotiq FT 300 (see the module docstring for the protocol and the threading).

    Args:
        port: pyserial URL or device (``/dev/ttyUSB1``, an emulator's pty, ``spy://...``).
        baud: line speed (the FT 300 talks at 19 200 Bd).
        slave: Modbus slave id (9 on the FT 300).
        name: device name for messages (default ``"FT 300 on <port>"``).
        calibration: counts to (N, N·m) conversion; its serial must match the sensor's
            (default :func:`codec.nominal_calibration`: 1/100 N, 1/1000 N·m per count).
        reply_timeout_s: how long to wait for each Modbus reply.
        retries: extra attempts of a Modbus transaction after a timeout or a corrupted reply.
        first_frame_timeout_s: how long configure waits for the first stream frame; 0 means
            do not wait (reads stay NaN until a frame comes).
        stale_timeout_s: a read raises once no valid frame has come for this long.
        listen_s: how long configure listens for a stream already running.

    Raises:
        ValueError: a timeout is negative, or ``retries`` < 0.
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = codec.BAUD,
        slave: int = codec.SLAVE_ID,
        name: str | None = None,
        calibration: FtCalibration | None = None,
        reply_timeout_s: float = 0.1,
        retries: int = 2,
        first_frame_timeout_s: float = 0.5,
        stale_timeout_s: float = 0.2,
        listen_s: float = 0.03,
    ) -> None:
        super().__init__(name or f"FT 300 on {port}")
        for label, value in (
            ("reply_timeout_s", reply_timeout_s),
            ("first_frame_timeout_s", first_frame_timeout_s),
            ("stale_timeout_s", stale_timeout_s),
            ("listen_s", listen_s),
        ):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{self.name}: {label} must be finite and >= 0, got {value}")
        if retries < 0:
            raise ValueError(f"{self.name}: retries must be >= 0, got {retries}")
        self.port = port
        self.baud = baud
        self.slave = slave
        self.calibration = calibration
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.first_frame_timeout_s = first_frame_timeout_s
        self.stale_timeout_s = stale_timeout_s
        self.listen_s = listen_s
        #: Identity read at bring-up (``None`` before).
        self.firmware: str | None = None
        self.serial_number: str | None = None
        self.production_year: int | None = None
        self._cal: FtCalibration | None = None
        self._ser: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._first = threading.Event()
        self._lock = threading.Lock()
        # shared with the reader thread, under _lock
        self._counts = np.full(6, math.nan)
        self._stamp = math.nan
        self._error: str | None = None
        self._parser = codec.StreamParser()
        # read() side buffers
        self._raw6 = np.full(6, math.nan)
        self._si6 = np.zeros(6)
        self._stream_t0 = math.nan
        self._looked = math.nan  # when the reader last came back from the port (monotonic s)
        self.stalls_forgiven = 0

    # ------------------------------------------------------------------ beyond the HAL

    @property
    def frames_received(self) -> int:
        """Valid stream frames received since configure."""
        with self._lock:
            return self._parser.frames

    @property
    def crc_errors(self) -> int:
        """Stream frames rejected for their CRC since configure."""
        with self._lock:
            return self._parser.crc_errors

    def sample_age_s(self) -> float:
        """Seconds since the newest valid frame arrived (NaN if none yet); any state."""
        with self._lock:
            stamp = self._stamp
        return time.monotonic() - stamp

    # ------------------------------------------------------------------ hooks

    def _configure(self) -> None:
        self._bring_up()

    def _recover(self) -> None:
        self._tear_down(stop_stream=True)
        self._bring_up()

    def _close(self) -> None:
        self._tear_down(stop_stream=True)

    def _read(self, out: Wrench) -> None:
        now = time.monotonic()
        with self._lock:
            error = self._error
            stamp = self._stamp
            self._raw6[:] = self._counts
        if error is not None:
            raise CommunicationError(self.name, error)
        since = self._stream_t0 if math.isnan(stamp) else stamp
        age_ms = (now - since) * 1e3
        if age_ms > self.stale_timeout_s * 1e3 and not self._reader_stalled(now, age_ms):
            when = (
                f"since the stream was started {age_ms:.0f} ms ago"
                if math.isnan(stamp)
                else f"for {age_ms:.0f} ms"
            )
            raise CommunicationError(
                self.name,
                f"no valid stream frame on {self.port} {when}: the sensor stopped streaming "
                f"(check its cable and power; {self.crc_errors} frames failed their CRC)",
            )
        if math.isnan(stamp):
            return  # never received: stays NaN
        assert self._cal is not None
        apply_ft_matrix(self._cal, self._raw6, self._si6)
        out.force_n[:] = self._si6[:3]
        out.torque_nm[:] = self._si6[3:]
        out.stamp_s = stamp

    def _reader_stalled(self, now: float, age_ms: float) -> bool:
        """The reader thread has not looked at the port lately (a host stall), and the
        silence is within twice the stale timeout: not yet the sensor's fault."""
        if age_ms > 2.0 * self.stale_timeout_s * 1e3:
            return False
        if not now - self._looked > READER_TIMEOUT_S + HOST_STALL_S:  # NaN: never looked
            return False
        self.stalls_forgiven += 1
        return True

    # ------------------------------------------------------------------ bring-up

    def _bring_up(self) -> None:
        ser = self._open()
        self._ser = ser
        try:
            self._stop_running_stream(ser)
            self._identify(ser)
            self._start_stream(ser)
            self._start_reader(ser)
            if self.first_frame_timeout_s > 0.0 and not self._first.wait(
                self.first_frame_timeout_s
            ):
                with self._lock:
                    error = self._error
                    crc = self._parser.crc_errors
                    junk = self._parser.discarded
                raise CommunicationError(
                    self.name,
                    error
                    or f"the stream was started but no valid frame came on {self.port} within "
                    f"{self.first_frame_timeout_s * 1e3:.0f} ms ({crc} CRC errors, {junk} "
                    f"bytes of garbage): check the baud rate ({self.baud} Bd set, the FT 300 "
                    "talks at 19200 Bd)",
                )
        except HalError:
            self._tear_down(stop_stream=False)
            raise

    def _open(self) -> Any:
        try:
            ser = serial.serial_for_url(
                self.port,
                baudrate=self.baud,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=self.reply_timeout_s,
                write_timeout=1.0,
                exclusive=True,
            )
        except _PORT_ERRORS as exc:
            raise CommunicationError(
                self.name, f"cannot open {self.port}: {port_error_words(exc)}"
            ) from exc
        return ser

    def _port_failed(self, exc: BaseException) -> CommunicationError:
        return CommunicationError(
            self.name, f"port {self.port} failed: {exc} (adapter unplugged or sensor off?)"
        )

    def _stop_running_stream(self, ser: Any) -> None:
        """Listen; if the sensor is already streaming, stop it (it answers no Modbus then)."""
        try:
            ser.reset_input_buffer()
            time.sleep(self.listen_s)
            if ser.in_waiting:
                self._send_stop(ser)
        except _PORT_ERRORS as exc:
            raise self._port_failed(exc) from exc

    def _send_stop(self, ser: Any) -> None:
        """The vendor's stop: 50 x 0xFF, wait for 80 ms of silence, then 100 ms more."""
        ser.write(codec.STOP_STREAM_SEQUENCE)
        ser.flush()
        give_up = time.monotonic() + 1.0
        quiet_since = time.monotonic()
        ser.timeout = 0.01
        while True:
            now = time.monotonic()
            if ser.read(max(1, ser.in_waiting)):
                quiet_since = time.monotonic()
            elif now - quiet_since >= codec.STOP_QUIET_S:
                break
            if now > give_up:
                ser.timeout = self.reply_timeout_s
                raise CommunicationError(
                    self.name,
                    f"the device on {self.port} kept sending after the stop sequence "
                    f"(50 x 0xFF): check the baud rate ({self.baud} Bd set, the FT 300 talks "
                    "at 19200 Bd) and that the device is an FT 300",
                )
        time.sleep(codec.STOP_SETTLE_S)
        ser.reset_input_buffer()
        ser.timeout = self.reply_timeout_s

    def _identify(self, ser: Any) -> None:
        regs = codec.REGISTERS
        fw_reg, sn_reg, year_reg = regs["firmware"], regs["serial_number"], regs["production_year"]
        firmware = self._read_registers(ser, fw_reg.address, fw_reg.count, "firmware version")
        if not codec.is_ft_sensor(firmware):
            raise DeviceFaultError(
                self.name,
                f"the device on {self.port} reports firmware {codec.decode_firmware(firmware)!r}: "
                "not a Robotiq F/T sensor (its firmware starts with 'F')",
            )
        serial_regs = self._read_registers(ser, sn_reg.address, sn_reg.count, "serial number")
        year = self._read_registers(ser, year_reg.address, year_reg.count, "production year")
        self.firmware = codec.decode_firmware(firmware)
        self.serial_number = codec.decode_serial_number(serial_regs)
        self.production_year = year[0]
        cal = self.calibration
        if cal is not None and cal.serial != self.serial_number:
            raise DeviceFaultError(
                self.name,
                f"the sensor on {self.port} is {self.serial_number}, but the calibration "
                f"is for {cal.serial}",
            )
        self._cal = cal or codec.nominal_calibration(self.serial_number)

    def _start_stream(self, ser: Any) -> None:
        """Write 0x0200 to register 410 and make sure the stream runs.

        The echo confirms the start; so do valid stream frames when the echo was lost or
        garbled (a late or corrupted reply).  A blind retry would fail whenever the first write
        was taken: a streaming sensor ignores Modbus, so every retry would read stream bytes as
        a bad echo.

        Raises:
            DeviceFaultError: the sensor refused the write (a Modbus exception).
            CommunicationError: neither an echo nor a stream after every attempt.
        """
        address = codec.REGISTERS["output_mode"].address
        self._transact(
            ser,
            codec.start_stream_request(self.slave),
            codec.FC_WRITE_MULTIPLE,
            1,
            lambda f: codec.parse_write_reply(f, address, 1, self.slave),
            f"start of the stream (write 0x0200 to register {address})",
            confirmed=self._stream_seen,
        )

    def _stream_seen(self, ser: Any, head: bytes) -> bool:
        """Whether a valid stream frame arrives (in ``head`` or within a few frame periods)."""
        parser = codec.StreamParser()
        if parser.feed(head):
            return True
        deadline = time.monotonic() + STREAM_CONFIRM_S
        while (left := deadline - time.monotonic()) > 0.0:
            ser.timeout = left
            chunk = ser.read(max(1, ser.in_waiting))
            if chunk and parser.feed(chunk):
                ser.timeout = self.reply_timeout_s
                return True
        ser.timeout = self.reply_timeout_s
        return False

    def _read_registers(self, ser: Any, address: int, count: int, what: str) -> list[int]:
        values = self._transact(
            ser,
            codec.read_holding_request(address, count, self.slave),
            codec.FC_READ_HOLDING,
            count,
            lambda f: codec.parse_read_reply(f, count, self.slave),
            f"read of the {what} (registers {address}..{address + count - 1})",
        )
        assert values is not None  # only a confirmed request returns nothing
        return values

    def _transact(
        self,
        ser: Any,
        request: bytes,
        function: int,
        count: int,
        parse: Callable[[bytes], T],
        what: str,
        confirmed: Callable[[Any, bytes], bool] | None = None,
    ) -> T | None:
        """One Modbus request and its reply, with retries.  ``confirmed(ser, reply)``, if
        given, is asked after an attempt without a valid reply whether the request took effect
        anyway (then ``None`` is returned and nothing is retried).

        Raises:
            DeviceFaultError: the sensor answered with a Modbus exception.
            CommunicationError: no valid reply after every attempt, or the port failed.
        """
        last = "no reply"
        attempts = self.retries + 1
        for _ in range(attempts):
            try:
                ser.reset_input_buffer()
                ser.write(request)
                ser.flush()
                reply = self._read_reply(ser, function, count)
            except _PORT_ERRORS as exc:
                raise self._port_failed(exc) from exc
            if not reply:
                last = f"no reply within {self.reply_timeout_s * 1e3:.0f} ms"
            else:
                try:
                    return parse(reply)
                except codec.ModbusExceptionError as exc:
                    raise DeviceFaultError(self.name, f"{what} on {self.port}: {exc}") from exc
                except codec.Ft300ProtocolError as exc:
                    last = str(exc)
            try:
                if confirmed is not None and confirmed(ser, reply):
                    return None
            except _PORT_ERRORS as exc:
                raise self._port_failed(exc) from exc
            if reply:
                time.sleep(0.005)  # let the rest of a garbled reply arrive, then flush it
        also = " and no stream" if confirmed is not None else ""
        raise CommunicationError(
            self.name,
            f"{what}: no valid Modbus reply{also} from slave {self.slave} on {self.port} after "
            f"{attempts} attempts at {self.baud} Bd (last: {last}); check the baud rate (the "
            "FT 300 talks at 19200 Bd), the wiring and the power",
        )

    def _read_reply(self, ser: Any, function: int, count: int) -> bytes:
        deadline = time.monotonic() + self.reply_timeout_s
        reply = bytearray()
        need = 2
        while len(reply) < need:
            left = deadline - time.monotonic()
            if left <= 0.0:
                break
            ser.timeout = left
            reply += ser.read(need - len(reply))
            if need == 2 and len(reply) >= 2:
                need = codec.reply_length(reply, function, count)
        ser.timeout = self.reply_timeout_s
        return bytes(reply)

    # ------------------------------------------------------------------ the reader thread

    def _start_reader(self, ser: Any) -> None:
        with self._lock:
            self._counts[:] = math.nan
            self._stamp = math.nan
            self._error = None
            self._parser = codec.StreamParser()
        self._first.clear()
        self._stop.clear()
        self._stream_t0 = time.monotonic()
        self._looked = math.nan
        ser.timeout = READER_TIMEOUT_S
        self._thread = threading.Thread(
            target=self._reader, args=(ser,), name=f"ft300-reader {self.port}", daemon=True
        )
        self._thread.start()

    def _reader(self, ser: Any) -> None:
        parser = self._parser
        while not self._stop.is_set():
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except _PORT_ERRORS as exc:
                with self._lock:
                    self._error = f"port {self.port} failed: {exc} (adapter unplugged?)"
                self._first.set()
                return
            now = time.monotonic()
            self._looked = now
            if not chunk:
                continue
            with self._lock:
                frames = parser.feed(chunk)
                if frames:
                    self._counts[:] = frames[-1]
                    self._stamp = now
            if frames:
                self._first.set()

    def _tear_down(self, *, stop_stream: bool) -> None:
        """Stop the reader; optionally stop the stream; close the port.  Never raises."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        ser, self._ser = self._ser, None
        if ser is None:
            return
        if stop_stream:
            # the port or the sensor may be gone: then there is nothing more to stop
            with contextlib.suppress(HalError, *_PORT_ERRORS):
                self._send_stop(ser)
        with contextlib.suppress(*_PORT_ERRORS):
            ser.close()
