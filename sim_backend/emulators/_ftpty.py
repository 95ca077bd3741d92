"""A pseudo-terminal pair for the F/T sensor emulators (FT 300, DynPick).

The emulator owns the device side (the pty master); a driver opens :attr:`FtPty.path` (the
slave, e.g. ``/dev/pts/7``) as if it were the sensor's USB adapter.  A pty moves bytes
instantly and does not enforce the baud rate, so the emulators add wire time themselves; it
does keep the host's line settings, which :meth:`FtPty.host_baud` reads (the master and the
slave of a Linux pty share one termios), so an emulator can tell when the host talks at the
wrong speed.

The emulator keeps the slave open too, so the pty survives the driver closing and reopening
it; :meth:`FtPty.close` closes both ends, which is how "the bus is gone" is simulated (the
host's next read or write fails with EIO).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import select
import struct
import termios
import threading
import tty

# Linux TCGETS2 (struct termios2: 4 flag words, c_line, 19 control chars, ispeed, ospeed): it
# gives the real speed when the host set a non-standard one (then termios reports BOTHER).
_TCGETS2 = 0x802C542A
_TERMIOS2 = struct.Struct("=4IB19cII")
_BOTHER = 0o010000
_SPEEDS: dict[int, int] = {
    int(getattr(termios, f"B{rate}")): rate
    for rate in (
        0, 50, 75, 110, 134, 150, 200, 300, 600, 1200, 1800, 2400, 4800, 9600, 19200, 38400,
        57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1152000, 1500000,
        2000000, 2500000, 3000000, 3500000, 4000000,
    )
    if hasattr(termios, f"B{rate}")
}  # fmt: skip


class FtPty:
    """One pty pair: device side for the emulator, :attr:`path` for the host.

    Thread safety: one thread reads; writes are serialised by an internal lock.
    """

    def __init__(self) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master = master
        self._slave = slave
        self._write_lock = threading.Lock()
        self.closed = False
        #: The host side's device path, to give to the driver (a pyserial URL).
        self.path: str = os.ttyname(slave)

    def host_baud(self) -> int | None:
        """The line speed (Bd) the host configured on its side, or ``None`` if unknown."""
        if self.closed:
            return None
        try:
            speed = int(termios.tcgetattr(self._master)[4])
        except (termios.error, OSError):
            return None
        if speed in _SPEEDS:
            return _SPEEDS[speed]
        if speed == _BOTHER:
            try:
                raw = fcntl.ioctl(self._master, _TCGETS2, bytes(_TERMIOS2.size))
            except OSError:
                return None
            return int(_TERMIOS2.unpack(raw)[-2])
        return None

    def read(self, timeout_s: float) -> bytes:
        """Bytes the host sent, waiting up to ``timeout_s``; ``b""`` if none came.

        Raises:
            OSError: the pty is closed.
        """
        if self.closed:
            raise OSError(errno.EBADF, "pty closed")
        ready, _, _ = select.select([self._master], [], [], max(0.0, timeout_s))
        if not ready:
            return b""
        try:
            return os.read(self._master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:  # no host has the slave open: nothing to read
                return b""
            raise

    def write(self, data: bytes) -> int:
        """Send bytes to the host; returns how many went out.  Bytes that do not fit in the
        pty's buffer (nobody reading) are dropped, as on a line nobody listens to."""
        with self._write_lock:
            if self.closed:
                return 0
            sent = 0
            view = memoryview(data)
            while sent < len(data):
                try:
                    sent += os.write(self._master, view[sent:])
                except BlockingIOError:
                    break
                except OSError:
                    break
            return sent

    def close(self) -> None:
        """Close both ends (the host's next I/O fails).  Idempotent."""
        with self._write_lock:
            if self.closed:
                return
            self.closed = True
            for fd in (self._master, self._slave):
                with contextlib.suppress(OSError):
                    os.close(fd)
