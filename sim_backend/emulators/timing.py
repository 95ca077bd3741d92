"""Wall-clock timing for the emulators' transports: waiting until a reply is due.

Linux lets a sleeping thread wake up to its timer slack late (50 µs by default); the
emulators pace bytes at µs resolution, so each thread that waits for a due time asks once for
a 1 µs slack, and spins the last stretch of every wait.
"""

from __future__ import annotations

import contextlib
import ctypes
import threading
import time

_PR_SET_TIMERSLACK = 29
_slack = threading.local()


def fine_timer_slack() -> None:
    """Ask Linux, once per thread, for a 1 µs timer slack (elsewhere: nothing)."""
    if getattr(_slack, "set", False):
        return
    _slack.set = True
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).prctl(_PR_SET_TIMERSLACK, 1000, 0, 0, 0)


def sleep_until(t: float, spin_s: float = 100e-6) -> None:
    """Return at :func:`time.perf_counter` time ``t``: sleep to ``spin_s`` before it, then
    spin (s)."""
    while True:
        left = t - time.perf_counter()
        if left <= 0.0:
            return
        if left > spin_s + 50e-6:
            time.sleep(left - spin_s)
        else:
            while time.perf_counter() < t:
                pass
            return
