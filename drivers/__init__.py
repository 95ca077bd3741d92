"""drivers package: the real device drivers behind the HAL.

What every driver shares is here.
"""

from __future__ import annotations

import errno
import os

#: How far (s) past its deadline a wait may be looked at before the lateness is taken for the
#: host's (the thread was descheduled), not the device's: such a wait gets one more timeout,
#: or, for a sensor's reader thread, its silence is not yet the sensor's.
HOST_STALL_S = 0.02

#: What an operator can do about the usual reasons a port does not open, by errno.
_PORT_HINTS = {
    errno.ENOENT: "unplugged, or another name? see /dev/serial/by-id",
    errno.ENODEV: "unplugged, or another name? see /dev/serial/by-id",
    errno.EACCES: "add the user to the dialout group, then log in again",
    errno.EBUSY: "another program holds it",
    errno.EAGAIN: "another program holds it (exclusive lock)",
}


def port_error_words(exc: BaseException) -> str:
    """Why a port (serial device, pty, CAN adapter) could not be opened, said once.

    pyserial and python-can wrap the OS error in their own, each repeating the port's name
    and the errno (``could not open port X: [Errno 2] ... 'X'``); the operator needs the OS's
    reason and what to do.  The first exception of the chain (``exc``, its ``__cause__`` or
    ``__context__``) that carries an errno gives ``"<strerror> (<hint>)"``; without one, the
    words of ``exc`` itself.
    """
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        code = getattr(current, "errno", None)
        if isinstance(code, int) and code > 0:
            words = os.strerror(code)
            hint = _PORT_HINTS.get(code)
            return f"{words} ({hint})" if hint else words
        current = current.__cause__ or current.__context__
    return str(exc)
