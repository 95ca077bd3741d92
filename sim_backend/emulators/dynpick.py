"""A Wacoh-tech DynPick on a pty, answering its ASCII requests with the simulated bar wrench.

Written from the protocol reference (§3.3) without the driver's code.  What a host sees on
:attr:`DynPickEmulator.port` (921 600 Bd; each reply leaves after its own wire time):

* ``R`` -> one 27-byte record: the record counter digit (0-9, +1 per record), six groups of 4
  uppercase hex digits (Fx, Fy, Fz, Mx, My, Mz counts), CR LF.
* ``p`` -> the sensitivities, forces with 3 decimals and moments with 2, comma-separated, CR LF:
  46 bytes with the defaults (a DynPick's reply is 46 bytes; the exact number format of a real
  one is **[U]**, so the constructor insists on 46).
* ``O`` -> the sensor's offset is zeroed at the present load (no reply).
* ``S`` / ``E`` -> continuous records at ``continuous_rate_hz / divider`` (**[U]**: the real
  rate is not documented here) / stop them.
* ``nF`` (n in 1, 2, 4, 8) sets the divider; ``0F`` -> its digit, CR LF (3 bytes).
* ``V`` -> ``version`` (CR LF terminated); any other byte is ignored.

Counts: ``8192 + round(s_i * (w_i + true offset_i)) - zeroed offset_i``, clamped to 0..16383
(a 14-bit converter centred on 8192 is assumed, **[U]**), where ``w`` is the wrench of the
world's ``ft_force`` / ``ft_torque`` sensors read through a
:class:`~sim_backend.devices.SimForceTorqueSensor` (its frame and sign).

Threading: the emulator thread reads the world under :attr:`lock`; whoever steps or changes the
world while the emulator runs must hold ``emulator.lock``.

Fault injection: ``garble_rate`` (a record gets one character replaced by a non-hex letter
with that probability; needs a seeded ``rng``; the protocol has no checksum),
``records_stop_after_s`` (the data stops: no more records, other requests still answered),
:meth:`inject_silence` (the sensor answers nothing for a while), :meth:`disconnect` (the bus is
gone), and a host at the wrong baud rate (read from the pty's line settings: bytes either way
are garbled).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from sim_backend.devices import SimForceTorqueSensor
from sim_backend.emulators._ftpty import FtPty
from sim_backend.world import SimWorld

DYNPICK_BAUD = 921600
ZERO_COUNT = 8192
MAX_COUNT = 0x3FFF
#: Illustrative sensitivities (LSB/N x3, LSB/N·m x3) of a small DynPick.
DEFAULT_SENSITIVITIES = (32.800, 32.815, 32.835, 1653.80, 1634.82, 1636.14)
SENSITIVITY_REPLY_BYTES = 46
_NOT_HEX = b"GHIJKLMNOPQRSTUVWXYZ"


def format_sensitivities(sensitivities: Sequence[float]) -> bytes:
    """The reply to ``p``: forces ``%.3f``, moments ``%.2f``, commas, CR LF."""
    parts = [f"{s:.3f}" for s in sensitivities[:3]] + [f"{s:.2f}" for s in sensitivities[3:]]
    return (",".join(parts) + "\r\n").encode("ascii")


def build_record(counter: int, counts: Sequence[int]) -> bytes:
    """One record: counter digit, six 4-digit uppercase hex counts, CR LF."""
    return (str(counter % 10) + "".join(f"{int(c):04X}" for c in counts) + "\r\n").encode("ascii")


class DynPickEmulator:
    """A DynPick on a pty (see the module docstring).

    Args:
        world: the simulated world whose ``ft_force`` / ``ft_torque`` sensors it reports.
        baud: the sensor's line speed.
        sensitivities: LSB/N (x3) and LSB/N·m (x3); their ``p`` reply must be 46 bytes.
        offset_force_n, offset_torque_nm: the sensor's true offset added to every reading.
        version: the reply to ``V`` (without its line end).
        continuous_rate_hz: record rate of continuous output at divider 1.
        garble_rate: probability that a record sent is garbled (needs ``rng``).
        rng: seeded generator for the fault injection.
        records_stop_after_s: no record is sent any more from this long (wall time) after
            :meth:`start` on; ``None``: never.

    Raises:
        ValueError: bad sensitivities, offsets or rates.
    """

    def __init__(
        self,
        world: SimWorld,
        *,
        baud: int = DYNPICK_BAUD,
        sensitivities: Sequence[float] = DEFAULT_SENSITIVITIES,
        offset_force_n: Sequence[float] = (0.0, 0.0, 0.0),
        offset_torque_nm: Sequence[float] = (0.0, 0.0, 0.0),
        version: bytes = b"DynPick emulator 1.0",
        continuous_rate_hz: float = 1000.0,
        garble_rate: float = 0.0,
        rng: np.random.Generator | None = None,
        records_stop_after_s: float | None = None,
    ) -> None:
        sens = np.array(sensitivities, dtype=np.float64)
        if sens.shape != (6,) or not np.all(np.isfinite(sens)) or not np.all(sens > 0.0):
            raise ValueError(f"six positive sensitivities needed, got {list(sensitivities)}")
        reply = format_sensitivities(tuple(float(s) for s in sens))
        if len(reply) != SENSITIVITY_REPLY_BYTES:
            raise ValueError(
                f"the sensitivity reply {reply!r} is {len(reply)} bytes; a DynPick's is "
                f"{SENSITIVITY_REPLY_BYTES} (use 2-digit force and 4-digit moment sensitivities)"
            )
        if not (math.isfinite(garble_rate) and 0.0 <= garble_rate <= 1.0):
            raise ValueError(f"garble_rate must be in [0, 1], got {garble_rate}")
        if garble_rate > 0.0 and rng is None:
            raise ValueError("garble_rate needs a seeded numpy Generator (rng)")
        if not (math.isfinite(continuous_rate_hz) and continuous_rate_hz > 0.0):
            raise ValueError(f"continuous_rate_hz must be > 0, got {continuous_rate_hz}")
        self.world = world
        self.baud = baud
        self.sensitivities = sens
        self.offset = np.array([*offset_force_n, *offset_torque_nm], dtype=np.float64)
        if self.offset.shape != (6,):
            raise ValueError("offsets must be two 3-vectors")
        self.version = version
        self.continuous_rate_hz = continuous_rate_hz
        self.garble_rate = garble_rate
        self.records_stop_after_s = records_stop_after_s
        self._rng = rng
        self._sens_reply = reply
        #: Hold it while stepping or changing :attr:`world` (the emulator reads it under it).
        self.lock = threading.Lock()
        self._truth = SimForceTorqueSensor(world, name="DynPick emulator truth")
        self._truth.configure()
        self._pty = FtPty()
        #: The host side: give it to the driver (``DynPickSensor(emulator.port)``).
        self.port = self._pty.path
        self._zeroed = np.zeros(6)
        self._scaled = np.zeros(6)
        self._counter = 0
        self._divider = 1
        self._continuous = False
        self._silent_until = -math.inf
        self._t_start = math.nan
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        #: Counters (read them any time).
        self.records_sent = 0
        self.garbled_records = 0
        self.requests_seen = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> DynPickEmulator:
        """Start the emulator thread (idempotent); returns ``self``."""
        if self._thread is None and not self._pty.closed:
            self._stop.clear()
            self._t_start = time.monotonic()
            self._thread = threading.Thread(
                target=self._run, name=f"dynpick-emulator {self.port}", daemon=True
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

    def __enter__(self) -> DynPickEmulator:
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
    def continuous(self) -> bool:
        """Whether continuous output (``S``) is on."""
        return self._continuous

    @property
    def divider(self) -> int:
        """The output frequency divider."""
        return self._divider

    def inject_silence(self, duration_s: float | None = None) -> None:
        """Fault injection: stop answering (and streaming) for ``duration_s`` from now
        (``None``: for good)."""
        now = time.monotonic()
        self._silent_until = math.inf if duration_s is None else now + duration_s

    def counts(self) -> tuple[int, ...]:
        """The six counts a record would carry now (reads the world under :attr:`lock`)."""
        out = np.zeros(6)  # not the thread's buffer: this runs in the caller's thread
        self._sample(out)
        return tuple(int(c) for c in out)

    # ------------------------------------------------------------------ the thread

    def _records_stopped(self, now: float) -> bool:
        stop = self.records_stop_after_s
        return stop is not None and now - self._t_start >= stop

    def _baud_ok(self) -> bool:
        return self._pty.host_baud() == self.baud

    def _send(self, data: bytes) -> None:
        time.sleep(len(data) * 10.0 / self.baud)  # the wire time a pty does not have
        if not self._baud_ok():
            data = bytes(((b * 37) ^ 0xA5) & 0xFF for b in data)
        self._pty.write(data)

    def _run(self) -> None:
        digit: int | None = None
        next_record = math.inf
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = min(0.02, max(0.0, next_record - now)) if self._continuous else 0.02
            try:
                data = self._pty.read(timeout)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            if data and not self._baud_ok():
                data = bytes(((b * 37) ^ 0xA5) & 0xFF for b in data)
            silent = now < self._silent_until
            for b in data:
                self.requests_seen += 1
                if silent:
                    continue
                if digit is not None:
                    d, digit = digit, None
                    if b == ord("F"):
                        self._divider_command(d)
                        continue
                if b == ord("R"):
                    if not self._records_stopped(now):
                        self._send_record()
                elif b == ord("p"):
                    self._send(self._sens_reply)
                elif b == ord("O"):
                    self._sample(self._scaled)
                    self._zeroed += self._scaled - ZERO_COUNT
                elif b == ord("S"):
                    self._continuous = True
                    next_record = time.monotonic()
                elif b == ord("E"):
                    self._continuous = False
                    next_record = math.inf
                elif b == ord("V"):
                    self._send(self.version + b"\r\n")
                elif 0x30 <= b <= 0x39:
                    digit = b - 0x30
            if self._continuous and time.monotonic() >= next_record:
                t = time.monotonic()
                if not (t < self._silent_until or self._records_stopped(t)):
                    self._send_record()
                period = self._divider / self.continuous_rate_hz
                next_record += period
                if next_record < time.monotonic():
                    next_record = time.monotonic() + period

    def _divider_command(self, d: int) -> None:
        if d == 0:
            self._send(b"%d\r\n" % self._divider)
        elif d in (1, 2, 4, 8):
            self._divider = d

    def _sample(self, out: NDArray[np.float64]) -> None:
        """The six counts a record carries now, into ``out``."""
        with self.lock:
            w = self._truth.read_raw()
            out[:3] = w.force_n
            out[3:] = w.torque_nm
        out += self.offset
        out *= self.sensitivities
        np.rint(out, out=out)
        out += ZERO_COUNT
        out -= self._zeroed
        np.clip(out, 0, MAX_COUNT, out=out)

    def _send_record(self) -> None:
        self._sample(self._scaled)
        record = build_record(self._counter, [int(c) for c in self._scaled])
        self._counter = (self._counter + 1) % 10
        rng = self._rng
        if rng is not None and self.garble_rate > 0.0 and rng.random() < self.garble_rate:
            i = int(rng.integers(1, 25))
            bad = _NOT_HEX[int(rng.integers(0, len(_NOT_HEX)))]
            record = record[:i] + bytes([bad]) + record[i + 1 :]
            self.garbled_records += 1
        self._send(record)
        self.records_sent += 1
