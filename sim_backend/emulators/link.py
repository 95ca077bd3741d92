"""An in-process serial line: the pyserial URL ``emu://NAME`` whose far end is an emulator
in this process, with no pty, no kernel and no thread between them.

Why: a pty moves every chunk through the kernel's tty layer and a worker thread, then wakes
the emulator's reader thread, and the answer comes back the same way.  On the two-CPU
virtual machines this project runs on, that is 35-85 µs a hop and two hops a transaction:
a tenth of a 4 Mbaud bus cycle spent in the operating system, not on the emulated wire.
Through a link, the host's ``write`` hands its bytes to the emulator in the host's own thread
(the emulator answers at once, and says when each answer's last byte arrives on its wire
model), and the host's ``read`` waits until then.  The wire time is the same as through the
pty; only the transport is gone.  It also runs where there are no ptys.

Ptys remain the transport for another process (``robot-runtime emulate``) and for clients
that open a device path rather than a URL (the vendor SDK).

Usage: an emulator that owns a :class:`SerialLink` gives its :attr:`SerialLink.path`
(``emu://dynamixel-1``) as its port; any pyserial user in this process opens it with
:func:`serial.serial_for_url` (importing this module registers the ``emu`` scheme, as
:mod:`serial.urlhandler` does for ``loop://``).  One host at a time (exclusive access).

Semantics, as a real serial port's: ``read(size)`` returns when ``size`` bytes have arrived
or the port's timeout ran out (``None``: wait; ``0``: what is there); ``in_waiting`` counts
the bytes that have arrived; ``reset_input_buffer`` drops those (bytes still on the wire
arrive later); ``write`` returns at once.  A hang-up (:meth:`SerialLink.hang_up`, the bus
gone) makes every later read and write raise :class:`serial.SerialException`, as a pty's
``EIO`` does.  An exception escaping the emulator hangs the link up too; it is kept in
:attr:`SerialLink.failure` and raised again by :meth:`SerialLink.close`, as
:class:`~sim_backend.emulators.pty.PtyPort` does.

Waiting: the host's read sleeps until ``spin_s`` before an answer is due, then spins on the
clock, so answers arrive within a few µs of their time without a precise timer.  The spin
is at most ``spin_s`` of CPU per answer, in the host's thread.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import serial

from sim_backend.emulators.timing import fine_timer_slack

#: This package holds ``protocol_emu``, the ``emu://`` handler pyserial looks up.
_HANDLER_PACKAGE = "sim_backend.emulators"
if _HANDLER_PACKAGE not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(_HANDLER_PACKAGE)

#: URL scheme of a link.
SCHEME = "emu://"
#: Default spin before an answer is due (s).
SPIN_S = 150e-6

_registry: dict[str, weakref.ref[SerialLink]] = {}
_registry_lock = threading.Lock()
_serial_numbers = itertools.count(1)


@dataclass
class LinkStats:
    """What a link's host thread spent, in CPU seconds of that thread (``time.thread_time``)
    and counts.  Subtract ``serve_cpu_s`` and ``wait_cpu_s`` from the host thread's CPU to
    get the host's own."""

    #: Host writes handed to the emulator.
    writes: int = 0
    #: CPU time the emulator spent serving those writes, in the host's thread (s).
    serve_cpu_s: float = 0.0
    #: CPU time the host's reads spent waiting for the wire (the spin included) (s).
    wait_cpu_s: float = 0.0
    #: Answers the emulator queued.
    answers: int = 0


def attach(url: str, baud: int) -> SerialLink:
    """The link of ``url`` (``emu://NAME``), attached to a host at ``baud`` (bit/s).

    Raises:
        serial.SerialException: no emulator in this process serves ``url``, it hung up, or
            another host has it open.
    """
    name = url[len(SCHEME) :] if url.lower().startswith(SCHEME) else url
    with _registry_lock:
        ref = _registry.get(name)
        link = ref() if ref is not None else None
        if link is None:
            raise serial.SerialException(
                f"could not open port {url}: no emulator in this process serves it "
                "(emu:// ports live as long as their emulator, in its process)"
            )
        link._attach(baud)
    return link


class SerialLink:
    """The emulator's end of an ``emu://`` line.

    Args:
        on_data: called in the host's thread with ``(bytes, perf_counter_time)`` for every
            chunk the host writes; it answers through :meth:`send_at`.
        name: names the URL (``emu://<name>-<n>``, unique in this process) and messages.
        spin_s: how long before an answer is due the host's read stops sleeping and
            spins (s).

    Attributes:
        path: the host's port: the URL to give pyserial.
        failure: the exception that escaped ``on_data``, if one did.
        stats: what the host's thread spent on the link.
    """

    def __init__(
        self, on_data: Callable[[bytes, float], None], *, name: str = "emu", spin_s: float = SPIN_S
    ) -> None:
        if not spin_s >= 0.0:
            raise ValueError(f"{name}: spin_s must be >= 0, got {spin_s}")
        self._on_data = on_data
        self.spin_s = spin_s
        slug = "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-") or "emu"
        self.name = f"{slug}-{next(_serial_numbers)}"
        self.path = SCHEME + self.name
        self.failure: BaseException | None = None
        self.stats = LinkStats()
        self._cond = threading.Condition(threading.Lock())
        self._rx: deque[tuple[float, bytes]] = deque()  # (arrival time, bytes), in that order
        self._head = 0  # bytes of _rx[0] already read
        self._host_baud: int | None = None
        self._attached = False
        self._hung_up = False
        self._closed = False
        self._busy = 0
        with _registry_lock:
            _registry[self.name] = weakref.ref(self)

    # ------------------------------------------------------------------ emulator side

    def start(self) -> None:
        """Nothing to start (the host's thread does the work); kept for symmetry with
        :class:`~sim_backend.emulators.pty.PtyPort`."""

    @property
    def master_open(self) -> bool:
        """False once :meth:`hang_up` (or :meth:`close`) took effect."""
        return not self._hung_up

    def send_at(self, data: bytes, due_s: float) -> bool:
        """Queue ``data`` for the host: it arrives at :func:`time.perf_counter` time
        ``due_s`` (at once if that has passed).  False if the link hung up."""
        with self._cond:
            if self._hung_up:
                return False
            rx = self._rx
            # in arrival order: a late answer lets those after it overtake (as on a pty);
            # a chunk partly read stays first
            k = len(rx)
            while k > (1 if self._head else 0) and rx[k - 1][0] > due_s:
                k -= 1
            rx.insert(k, (due_s, bytes(data)))
            self.stats.answers += 1
            self._cond.notify_all()
        return True

    def send_later(self, data: bytes, delay_s: float) -> bool:
        """Queue ``data`` to arrive ``delay_s`` from now (a late answer)."""
        return self.send_at(data, time.perf_counter() + delay_s)

    def write(self, data: bytes) -> bool:
        """``data`` to the host at once; False if the link hung up."""
        return self.send_at(data, 0.0)

    def idle(self) -> bool:
        """True when no host write is being served (a write is served before it returns)."""
        return self._busy == 0

    def host_baud(self) -> int | None:
        """The baud rate the host set (bit/s), or None while no host has the link open."""
        return self._host_baud if self._attached and not self._hung_up else None

    def hang_up(self) -> None:
        """The line is gone, as if the adapter were unplugged: the host's next read or write
        fails, and so does every later one."""
        with self._cond:
            self._hung_up = True
            self._rx.clear()
            self._head = 0
            self._cond.notify_all()

    close_master = hang_up

    def close(self) -> None:
        """Hang up and take the URL back (idempotent).

        Raises:
            BaseException: what escaped the emulator, if something did.
        """
        self.hang_up()
        self._closed = True
        with _registry_lock:
            ref = _registry.get(self.name)
            if ref is not None and ref() is self:
                del _registry[self.name]
        failure, self.failure = self.failure, None
        if failure is not None:
            raise failure

    # ------------------------------------------------------------------ host side

    def _attach(self, baud: int) -> None:
        """Called under the registry lock by :func:`attach`."""
        if self._hung_up or self._closed:
            raise serial.SerialException(
                f"could not open port {self.path}: the emulated line hung up"
            )
        if self._attached:
            raise serial.SerialException(
                f"could not open port {self.path}: already open (one host at a time)"
            )
        self._attached = True
        self._host_baud = baud
        with self._cond:
            self._rx.clear()
            self._head = 0

    def detach(self) -> None:
        """The host closed its port; another may open it."""
        self._attached = False
        self._host_baud = None

    def set_host_baud(self, baud: int) -> None:
        """The host changed its baud rate (bit/s)."""
        self._host_baud = baud

    def _check(self) -> None:
        if self._hung_up:
            raise serial.SerialException(
                f"{self.path}: device disconnected (the emulated line hung up)"
            )

    def host_write(self, data: bytes) -> None:
        """Hand ``data`` to the emulator, in this (the host's) thread.

        Raises:
            serial.SerialException: the link hung up, or the emulator failed on ``data``
                (the exception is kept for :meth:`close`, and the link hangs up).
        """
        self._check()
        t = time.perf_counter()
        c0 = time.thread_time()
        self._busy += 1
        try:
            self._on_data(data, t)
        except BaseException as exc:
            self.failure = exc
            self.hang_up()
            raise serial.SerialException(f"{self.path}: the emulator failed: {exc!r}") from exc
        finally:
            self._busy -= 1
            self.stats.writes += 1
            self.stats.serve_cpu_s += time.thread_time() - c0

    def arrived(self) -> int:
        """Bytes that have arrived and are not read yet."""
        now = time.perf_counter()
        with self._cond:
            n = -self._head
            for due, chunk in self._rx:
                if due > now:
                    break
                n += len(chunk)
            return max(0, n)

    def drop_arrived(self) -> None:
        """Drop what has arrived (a flush of the input buffer; bytes on the wire stay)."""
        now = time.perf_counter()
        with self._cond:
            while self._rx and self._rx[0][0] <= now:
                self._rx.popleft()
            self._head = 0

    def host_read(self, size: int, timeout_s: float | None) -> bytes:
        """Up to ``size`` bytes: as soon as ``size`` have arrived, or what arrived by the end
        of ``timeout_s`` (None: no end; 0: no wait).

        Raises:
            serial.SerialException: the link hung up.
        """
        if size <= 0:
            return b""
        fine_timer_slack()
        c0 = time.thread_time()
        out = bytearray()
        cond = self._cond
        try:
            with cond:
                start = time.perf_counter()
                end = math.inf if timeout_s is None else start + timeout_s
                while True:
                    self._check()
                    now = time.perf_counter()
                    self._take(out, size, now)
                    if len(out) >= size or now >= end:
                        return bytes(out)
                    wake = min(self._due_of(size - len(out)), end)
                    if wake == math.inf:
                        cond.wait()
                    elif wake - now > self.spin_s:
                        cond.wait(wake - now - self.spin_s)
                    else:
                        cond.release()  # spin without the lock: the emulator may queue
                        try:
                            while time.perf_counter() < wake:
                                pass
                        finally:
                            cond.acquire()
        finally:
            self.stats.wait_cpu_s += time.thread_time() - c0

    def _take(self, out: bytearray, size: int, now: float) -> None:
        rx = self._rx
        while rx and len(out) < size and rx[0][0] <= now:
            chunk = rx[0][1]
            want = size - len(out)
            piece = chunk[self._head : self._head + want]
            out += piece
            self._head += len(piece)
            if self._head >= len(chunk):
                rx.popleft()
                self._head = 0

    def _due_of(self, n: int) -> float:
        """When ``n`` more bytes will have arrived (inf: not that many are queued)."""
        left = n + self._head
        for due, chunk in self._rx:
            left -= len(chunk)
            if left <= 0:
                return due
        return math.inf
