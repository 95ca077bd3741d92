"""pyserial's handler of ``emu://NAME`` URLs: the host's end of an in-process
:class:`~sim_backend.emulators.link.SerialLink` (pyserial finds it by the module name once
:mod:`sim_backend.emulators.link` is imported; see that module for the semantics)."""

from __future__ import annotations

import serial
from serial.serialutil import PortNotOpenError, SerialBase

from sim_backend.emulators import link as _link


class Serial(SerialBase):  # type: ignore[misc]
    """A serial port whose far end is an emulator in this process (``emu://NAME``)."""

    _line: _link.SerialLink | None = None
    is_open: bool

    def open(self) -> None:
        """Attach to the emulator named by the port URL.

        Raises:
            serial.SerialException: no port set, already open, no emulator serves the URL,
                it hung up, or another host has it.
        """
        if self._port is None:
            raise serial.SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise serial.SerialException("Port is already open.")
        self._line = _link.attach(str(self._port), int(self._baudrate or 0))
        self.is_open = True

    def close(self) -> None:
        """Detach (idempotent)."""
        if self._line is not None:
            self._line.detach()
            self._line = None
        self.is_open = False

    def _reconfigure_port(self, force_update: bool = False) -> None:
        if self._line is not None:
            self._line.set_host_baud(int(self._baudrate or 0))

    def _open_line(self) -> _link.SerialLink:
        if not self.is_open or self._line is None:
            raise PortNotOpenError()
        return self._line

    @property
    def in_waiting(self) -> int:
        """Bytes that have arrived and are not read yet."""
        return self._open_line().arrived()

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes within the port's timeout (s)."""
        return self._open_line().host_read(size, self._timeout)

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Hand ``data`` to the emulator; returns its length."""
        line = self._open_line()
        payload = bytes(data)
        line.host_write(payload)
        return len(payload)

    def reset_input_buffer(self) -> None:
        """Drop what has arrived."""
        self._open_line().drop_arrived()

    def reset_output_buffer(self) -> None:
        """Nothing waits to be sent: a write is handed over before it returns."""
        self._open_line()

    def flush(self) -> None:
        """Nothing to wait for (see :meth:`reset_output_buffer`)."""
        self._open_line()
