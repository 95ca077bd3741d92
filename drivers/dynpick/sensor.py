"""Wacoh-tech DynPick on a serial port (pyserial URL): the HAL :class:`ForceTorqueSensor`.

Bring-up (:meth:`DynPickSensor.configure`): open the port exclusively at 921 600 Bd 8N1; stop
any continuous output left running (``E``); read the six sensitivities (``p``), which give
the conversion unless a calibration is passed; start a poller thread; wait for the first
record.

Reading: the poller thread asks for one record (``R``) every ``poll_period_s`` and keeps the
newest valid one with its arrival time (``time.monotonic()``, s).  :meth:`read` never blocks
on the port: it converts that record, ``(raw - 8192) / sensitivity`` (N, N·m, sensor frame),
and returns it with its stamp.  When the sensor stops answering, the stamp stops advancing;
once no valid record has come for ``stale_timeout_s`` the read raises
:class:`~robot_runtime.errors.CommunicationError`, as it does at once when the port fails.
A silence counts only while the poller runs: when it has not finished a poll for
:data:`HOST_STALL_S` beyond one poll's longest time (the host descheduled it), the read keeps
the newest record, its stamp unchanged, for up to a second ``stale_timeout_s``
(``stalls_forgiven`` counts such reads).

Tare is host-side (HAL :meth:`~ForceTorqueSensor.tare`); :meth:`DynPickSensor.reset_device_offset`
zeroes the sensor's own offset (``O``, sent three times), which changes the raw readings too.
"""

from __future__ import annotations

import contextlib
import math
import termios
import threading
import time
from typing import Any

import numpy as np
import serial

from calib.model import FtCalibration, apply_ft_matrix
from drivers import HOST_STALL_S, port_error_words
from drivers.dynpick import codec
from robot_runtime.errors import CommunicationError, HalError
from robot_runtime.hal import ForceTorqueSensor, Lifecycle, Wrench

_PORT_ERRORS = (serial.SerialException, OSError, ValueError, termios.error)


class DynPickSensor(ForceTorqueSensor):
    """A DynPick six-axis sensor (see the module docstring).

    Args:
        port: pyserial URL or device (``/dev/ttyUSB0``, an emulator's pty).
        baud: line speed (921 600 Bd).
        name: device name for messages (default ``"DynPick on <port>"``).
        calibration: a 6x6 calibration (bias in counts, matrix to N and N·m) to use instead of
            the sensor's sensitivities.
        reply_timeout_s: how long to wait for each reply.
        retries: extra attempts of the sensitivity request.
        poll_period_s: period of the record requests (500 Hz by default: faster costs the
            host's CPU and gains nothing for a loop of a few hundred hertz).
        first_sample_timeout_s: how long configure waits for the first record; 0: no wait.
        stale_timeout_s: a read raises once no valid record has come for this long.
        line_end: the sensor's line end (CR LF assumed).

    Raises:
        ValueError: a negative time, negative ``retries``, or an empty line end.
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = codec.BAUD,
        name: str | None = None,
        calibration: FtCalibration | None = None,
        reply_timeout_s: float = 0.05,
        retries: int = 2,
        poll_period_s: float = 0.002,
        first_sample_timeout_s: float = 0.5,
        stale_timeout_s: float = 0.2,
        line_end: bytes = codec.LINE_END,
    ) -> None:
        super().__init__(name or f"DynPick on {port}")
        for label, value in (
            ("reply_timeout_s", reply_timeout_s),
            ("poll_period_s", poll_period_s),
            ("first_sample_timeout_s", first_sample_timeout_s),
            ("stale_timeout_s", stale_timeout_s),
        ):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{self.name}: {label} must be finite and >= 0, got {value}")
        if retries < 0:
            raise ValueError(f"{self.name}: retries must be >= 0, got {retries}")
        if not line_end:
            raise ValueError(f"{self.name}: the line end must not be empty")
        self.port = port
        self.baud = baud
        self.calibration = calibration
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.poll_period_s = poll_period_s
        self.first_sample_timeout_s = first_sample_timeout_s
        self.stale_timeout_s = stale_timeout_s
        self.line_end = line_end
        #: The sensitivities the sensor reported (LSB/N x3, LSB/N·m x3), after configure.
        self.sensitivities: tuple[float, ...] | None = None
        self._cal: FtCalibration | None = None
        self._ser: Any = None
        self._port_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._first = threading.Event()
        self._lock = threading.Lock()
        self._counts = np.full(6, math.nan)
        self._stamp = math.nan
        self._error: str | None = None
        self._parser = codec.RecordParser(line_end)
        self._raw6 = np.full(6, math.nan)
        self._si6 = np.zeros(6)
        self._poll_t0 = math.nan
        self._looked = math.nan  # when the poller last finished a poll (monotonic s)
        self.stalls_forgiven = 0

    # ------------------------------------------------------------------ beyond the HAL

    @property
    def records_received(self) -> int:
        """Valid records received since configure."""
        with self._lock:
            return self._parser.records

    @property
    def rejected_records(self) -> int:
        """Replies rejected as malformed since configure."""
        with self._lock:
            return self._parser.rejected

    def sample_age_s(self) -> float:
        """Seconds since the newest valid record arrived (NaN if none yet); any state."""
        with self._lock:
            stamp = self._stamp
        return time.monotonic() - stamp

    def reset_device_offset(self) -> None:
        """Zero the sensor's own offset at the present load (``O`` x3).  Raw readings change.

        Raises:
            LifecycleError: not configured, or in FAULT.
            CommunicationError: the port failed (the sensor goes to FAULT).
        """
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE, action="reset the device offset")
        try:
            with self._port_lock:
                for _ in range(codec.OFFSET_REPEAT):
                    self._ser.write(codec.RESET_OFFSET)
                    self._ser.flush()
                    time.sleep(0.001)
        except _PORT_ERRORS as exc:
            raise self._fail(self._port_failed(exc)) from exc

    # ------------------------------------------------------------------ hooks

    def _configure(self) -> None:
        self._bring_up()

    def _recover(self) -> None:
        self._tear_down()
        self._bring_up()

    def _close(self) -> None:
        self._tear_down()

    def _read(self, out: Wrench) -> None:
        now = time.monotonic()
        with self._lock:
            error = self._error
            stamp = self._stamp
            self._raw6[:] = self._counts
        if error is not None:
            raise CommunicationError(self.name, error)
        since = self._poll_t0 if math.isnan(stamp) else stamp
        age_ms = (now - since) * 1e3
        if age_ms > self.stale_timeout_s * 1e3 and not self._poller_stalled(now, age_ms):
            when = (
                f"since polling started {age_ms:.0f} ms ago"
                if math.isnan(stamp)
                else f"for {age_ms:.0f} ms"
            )
            raise CommunicationError(
                self.name,
                f"no valid record on {self.port} {when}: the sensor stopped answering "
                f"(check its cable and power; {self.rejected_records} replies were malformed)",
            )
        if math.isnan(stamp):
            return
        assert self._cal is not None
        apply_ft_matrix(self._cal, self._raw6, self._si6)
        out.force_n[:] = self._si6[:3]
        out.torque_nm[:] = self._si6[3:]
        out.stamp_s = stamp

    # ------------------------------------------------------------------ bring-up

    def _port_failed(self, exc: BaseException) -> CommunicationError:
        return CommunicationError(
            self.name, f"port {self.port} failed: {exc} (adapter unplugged or sensor off?)"
        )

    def _bring_up(self) -> None:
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
        self._ser = ser
        try:
            try:
                ser.write(codec.STOP_CONTINUOUS)  # in case it was left streaming
                ser.flush()
                time.sleep(0.002)
                ser.reset_input_buffer()
                sens = self._read_sensitivities(ser)
            except _PORT_ERRORS as exc:
                raise self._port_failed(exc) from exc
            self.sensitivities = sens
            self._cal = self.calibration or codec.sensitivity_calibration(sens)
            self._start_poller(ser)
            if self.first_sample_timeout_s > 0.0 and not self._first.wait(
                self.first_sample_timeout_s
            ):
                with self._lock:
                    error = self._error
                    rejected = self._parser.rejected
                raise CommunicationError(
                    self.name,
                    error
                    or f"no valid record on {self.port} within "
                    f"{self.first_sample_timeout_s * 1e3:.0f} ms ({rejected} malformed replies)",
                )
        except HalError:
            self._tear_down()
            raise

    def _read_sensitivities(self, ser: Any) -> tuple[float, ...]:
        last = "no reply"
        attempts = self.retries + 1
        n = codec.SENSITIVITY_REPLY_LENGTH
        for _ in range(attempts):
            ser.reset_input_buffer()
            ser.write(codec.REQUEST_SENSITIVITIES)
            ser.flush()
            ser.timeout = self.reply_timeout_s
            reply = ser.read(n)
            if not reply:
                last = f"no reply within {self.reply_timeout_s * 1e3:.0f} ms"
                continue
            if len(reply) < n:
                last = f"{len(reply)} of {n} bytes within {self.reply_timeout_s * 1e3:.0f} ms"
                continue
            try:
                return codec.parse_sensitivities(reply, self.line_end)
            except codec.DynPickProtocolError as exc:
                last = str(exc)
        raise CommunicationError(
            self.name,
            f"no valid reply to 'p' (sensitivities) on {self.port} after {attempts} attempts at "
            f"{self.baud} Bd (last: {last}); check the baud rate (a DynPick talks at 921600 Bd), "
            "the wiring and the power",
        )

    def _poller_stalled(self, now: float, age_ms: float) -> bool:
        """The poller has not finished a poll lately (a host stall), and the silence is
        within twice the stale timeout: not yet the sensor's fault."""
        if age_ms > 2.0 * self.stale_timeout_s * 1e3:
            return False
        longest = self.reply_timeout_s + self.poll_period_s
        if not now - self._looked > longest + HOST_STALL_S:  # NaN: never polled
            return False
        self.stalls_forgiven += 1
        return True

    # ------------------------------------------------------------------ the poller thread

    def _start_poller(self, ser: Any) -> None:
        with self._lock:
            self._counts[:] = math.nan
            self._stamp = math.nan
            self._error = None
            self._parser = codec.RecordParser(self.line_end)
        self._first.clear()
        self._stop.clear()
        self._poll_t0 = time.monotonic()
        self._looked = math.nan
        self._thread = threading.Thread(
            target=self._poller, args=(ser,), name=f"dynpick-poller {self.port}", daemon=True
        )
        self._thread.start()

    def _poller(self, ser: Any) -> None:
        parser = self._parser
        n = codec.RECORD_BODY_LENGTH + len(self.line_end)
        while not self._stop.is_set():
            t0 = time.monotonic()
            records: list[codec.Record] = []
            try:
                with self._port_lock:
                    ser.reset_input_buffer()
                    with self._lock:
                        parser.reset()
                    ser.write(codec.REQUEST_RECORD)
                    deadline = t0 + self.reply_timeout_s
                    got = 0
                    while not records and got < n:
                        left = deadline - time.monotonic()
                        if left <= 0.0:
                            break
                        ser.timeout = left
                        chunk = ser.read(n - got)
                        if not chunk:
                            break
                        got += len(chunk)
                        with self._lock:
                            records = parser.feed(chunk)
            except _PORT_ERRORS as exc:
                with self._lock:
                    self._error = f"port {self.port} failed: {exc} (adapter unplugged?)"
                self._first.set()
                return
            now = time.monotonic()
            self._looked = now
            if records:
                with self._lock:
                    self._counts[:] = records[-1].counts
                    self._stamp = now
                self._first.set()
            self._stop.wait(max(0.0, t0 + self.poll_period_s - time.monotonic()))

    def _tear_down(self) -> None:
        """Stop the poller and close the port.  Never raises."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(*_PORT_ERRORS):
                ser.close()
