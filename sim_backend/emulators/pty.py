"""A pseudo-terminal pair for device emulators: the host opens the slave path with pyserial,
the emulator serves the master from a reader thread.

Both ends are put in raw mode (no echo, no line discipline).  A pty does not enforce the baud
rate: it moves bytes as fast as the kernel copies them, so an emulator that wants wire timing
sleeps for it itself.  It does keep the slave's termios settings, and on Linux the master
reads them back, so :meth:`PtyPort.host_baud` tells the emulator which rate the host set (an
emulator can then refuse to understand a host at the wrong rate, as real hardware would).

Threading: ``on_data(data, t)`` runs in the reader thread with the bytes read and the
:func:`time.perf_counter` time they were read at.  An exception escaping it stops the thread;
it is kept in :attr:`PtyPort.failure` and raised again by :meth:`PtyPort.close`, so a test sees
an emulator bug instead of a silent timeout.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import select
import struct
import termios
import threading
import time
import tty
from collections.abc import Callable

from sim_backend.emulators.timing import sleep_until

#: termios speed constant -> bits per second (those this platform defines).
_SPEEDS: dict[int, int] = {
    getattr(termios, f"B{rate}"): rate
    for rate in (
        50, 75, 110, 134, 150, 200, 300, 600, 1200, 1800, 2400, 4800, 9600, 19200, 38400,
        57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1152000, 1500000,
        2000000, 2500000, 3000000, 3500000, 4000000,
    )
    if hasattr(termios, f"B{rate}")
}  # fmt: skip
_BOTHER = 0o010000
#: ioctl TCGETS2 (Linux): struct termios2 is 4 flags, c_line, 19 c_cc, then ispeed, ospeed.
_TCGETS2 = 0x802C542A
_TERMIOS2 = struct.Struct("4I B 19s 2I")


class PtyPort:
    """A raw pty pair whose master is served by a reader thread.

    Args:
        on_data: called in the reader thread with ``(bytes, perf_counter_time)`` for every
            chunk the host writes.
        name: the reader thread's name.

    Attributes:
        path: the slave's device path (give it to pyserial or the vendor SDK).
        failure: the exception that stopped the reader thread, if any.
    """

    def __init__(self, on_data: Callable[[bytes, float], None], *, name: str = "pty") -> None:
        self._on_data = on_data
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop = False
        self._master_open = True
        self._write_lock = threading.Lock()
        self._busy = False
        self.failure: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._started = False

    # ------------------------------------------------------------------ life

    def start(self) -> None:
        """Start the reader thread (once)."""
        if not self._started:
            self._started = True
            self._thread.start()

    @property
    def master_open(self) -> bool:
        """False once :meth:`close_master` (or :meth:`close`) took effect."""
        return self._master_open

    def close_master(self) -> None:
        """Hang up: close the master end, as if the adapter were unplugged.  The host's next
        read or write on the slave fails.  Safe from any thread, the reader's included."""
        self._stop = True
        self._wake()
        if threading.current_thread() is not self._thread:
            self._join()
            self._close_master_fd()

    def close(self) -> None:
        """Stop the thread and close every descriptor (idempotent).

        Raises:
            BaseException: what stopped the reader thread, if something did.
        """
        self.close_master()
        for fd in (self._slave, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._slave = self._wake_r = self._wake_w = -1
        failure, self.failure = self.failure, None
        if failure is not None:
            raise failure

    # ------------------------------------------------------------------ I/O

    def write(self, data: bytes) -> bool:
        """Write all of ``data`` to the host; False if the master is closed."""
        view = memoryview(data)
        with self._write_lock:
            while view:
                if not self._master_open:
                    return False
                try:
                    n = os.write(self._master, view)
                except BlockingIOError:
                    select.select([], [self._master], [], 0.01)
                    continue
                except OSError:
                    return False
                view = view[n:]
        return True

    def send_at(self, data: bytes, due_s: float) -> bool:
        """Write ``data`` to the host at :func:`time.perf_counter` time ``due_s``: this thread
        sleeps, then spins the last 100 µs (a pty delivers at once; the caller's wire model
        says when the last byte arrives).  False if the master is closed."""
        sleep_until(due_s)
        return self.write(data)

    def send_later(self, data: bytes, delay_s: float) -> bool:
        """Write ``data`` ``delay_s`` from now, from a timer thread (this one goes on
        serving).  False if the master is already closed."""
        if not self._master_open:
            return False
        timer = threading.Timer(delay_s, self.write, (bytes(data),))
        timer.daemon = True
        timer.start()
        return True

    def idle(self) -> bool:
        """True when the host wrote nothing the reader thread has not finished serving."""
        return not self._busy and self.unread() == 0

    def unread(self) -> int:
        """Bytes the host wrote that the reader thread has not read yet (0 once closed)."""
        if not self._master_open:
            return 0
        try:
            raw = fcntl.ioctl(self._master, termios.FIONREAD, b"\0\0\0\0")
        except OSError:
            return 0
        return int(struct.unpack("i", raw)[0])

    def host_baud(self) -> int | None:
        """The baud rate the host set on the slave (bit/s), or None if it cannot be read."""
        if not self._master_open:
            return None
        try:
            speed = termios.tcgetattr(self._master)[5]
            if speed != _BOTHER:
                return _SPEEDS.get(int(speed))
            raw = fcntl.ioctl(self._master, _TCGETS2, bytes(_TERMIOS2.size))
            return int(_TERMIOS2.unpack(raw)[-1])
        except (OSError, termios.error):
            return None

    # ------------------------------------------------------------------ internals

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _join(self) -> None:
        if self._started and self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _close_master_fd(self) -> None:
        with self._write_lock:
            if self._master_open:
                self._master_open = False
                with contextlib.suppress(OSError):
                    os.close(self._master)

    def _run(self) -> None:
        try:
            while not self._stop:
                ready, _, _ = select.select([self._master, self._wake_r], [], [], 0.5)
                if self._stop:
                    break
                if self._master not in ready:
                    continue
                self._busy = True  # before the read: idle() never sees the bytes in between
                try:
                    data = os.read(self._master, 65536)
                except OSError:
                    # EIO while no slave is open: wait for the host to (re)open it.
                    self._busy = False
                    time.sleep(0.005)
                    continue
                try:
                    if data:
                        self._on_data(data, time.perf_counter())
                finally:
                    self._busy = False
        except BaseException as exc:  # kept and raised again by close()
            self.failure = exc
        finally:
            if self._stop:
                self._close_master_fd()
