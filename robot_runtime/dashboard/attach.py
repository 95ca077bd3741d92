"""``sim --dashboard web|viewer|FILE.rrd``: the in-process sim publishes its trace rows as
TELEMETRY and a dashboard child process logs them, so rerun never runs in the control process.

This module imports no rerun: it opens a zenoh session listening on a free loopback port
(through :class:`robot_runtime.transport.link.Link`), publishes each row from the loop's
``on_tick`` hook (non-blocking ``put``, TELEMETRY class: ``DROP`` under congestion), and
spawns ``python -m robot_runtime.dashboard --connect ...``, which it ends by pid.  For a
``.rrd`` it first waits until the dashboard's HEALTH reports every published row logged (or a
timeout), then sends SIGTERM, on which the dashboard flushes and closes the file.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.errors import LinkError, MessageError
from robot_runtime.loop import trace_columns
from robot_runtime.transport import messages
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import TELEMETRY, FifoBox, Link, LinkSettings

#: How long the dashboard child may take to subscribe (rerun import, viewer start) (s).
READY_TIMEOUT_S = 30.0
#: How long the dashboard's count may stand still before :meth:`DashboardAttachment.close`
#: stops waiting for rows that were dropped on the way (s).
STALL_S = 2.0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class DashboardAttachment:
    """A dashboard child fed with the rows of an in-process run.

    Use :meth:`on_tick` as the loop's ``on_tick`` and call :meth:`close` after the run.

    Attributes:
        link: the publishing zenoh session (listens on ``endpoint``).
        proc: the dashboard child process.
        published: rows handed to zenoh; ``put_errors`` rows zenoh refused.
        dashboard_rows: rows the dashboard last reported logged (its HEALTH ``rx_ok``).
    """

    link: Link
    proc: subprocess.Popen[bytes]
    endpoint: str
    mode: str
    crc: int
    publisher: Any
    health: FifoBox
    published: int = 0
    put_errors: int = 0
    dashboard_rows: int = 0
    dashboard_bad: int = 0
    _closed: bool = field(default=False, repr=False)

    def on_tick(self, row: NDArray[np.float64]) -> None:
        """Publish one trace row (the loop reuses it: it is encoded, i.e. copied, here).
        Never raises and never blocks: a refused put is counted."""
        self.published += 1
        try:
            payload = messages.encode_telemetry(row, self.crc, self.published, time.monotonic())
            self.publisher.put(payload)
        except Exception:
            self.put_errors += 1

    def _poll_health(self) -> bool:
        got = False
        for payload, _ in self.health.drain():
            try:
                _h, role, _mode, values = messages.decode_health(payload)
            except MessageError:
                continue
            if role != "dashboard":
                continue
            got = True
            ok, bad = values.get("rx_ok", math.nan), values.get("rx_bad", math.nan)
            if math.isfinite(ok):
                self.dashboard_rows = int(ok)
            if math.isfinite(bad):
                self.dashboard_bad = int(bad)
        return got

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Wait until the dashboard child reports itself (its first HEALTH).

        Raises:
            LinkError: it exited or did not report within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._poll_health():
                return
            if self.proc.poll() is not None:
                raise LinkError(
                    "dashboard", f"the dashboard exited with status {self.proc.returncode}"
                )
            time.sleep(0.05)
        raise LinkError("dashboard", f"the dashboard did not connect within {timeout_s:.0f} s")

    def close(self, drain_timeout_s: float | None = None, linger_s: float = 0.0) -> int:
        """End the dashboard: wait (``.rrd``: until it logged every published row, at most
        ``drain_timeout_s``, default 10 s + 1 ms per row), keep it ``linger_s`` more, then
        SIGTERM it by pid and wait for it to flush and exit; close the session.  Returns the
        dashboard's exit status (negative: the signal that ended it)."""
        if self._closed:
            return self.proc.returncode if self.proc.returncode is not None else 0
        self._closed = True
        try:
            timeout = 10.0 + 0.001 * self.published if drain_timeout_s is None else drain_timeout_s
            now = time.monotonic()
            deadline, moved, last = now + timeout, now, -1
            while self.mode == "save" and time.monotonic() < deadline:
                self._poll_health()
                done = self.dashboard_rows + self.dashboard_bad
                if done >= self.published - self.put_errors or self.proc.poll() is not None:
                    break
                now = time.monotonic()
                if done != last:
                    moved, last = now, done
                elif now - moved > STALL_S:
                    break  # the rest was dropped on the way (DROP congestion control)
                time.sleep(0.05)
            if linger_s > 0.0:
                time.sleep(linger_s)
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            try:
                return self.proc.wait(30.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                return self.proc.wait(5.0)
        finally:
            self.link.close()

    def __enter__(self) -> DashboardAttachment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _publishing_link(endpoint: str, keys: Keys) -> Link:
    """The sim's session, listening on ``endpoint`` (loopback); its publishing queues are
    the deep ones every link gets (``link.TX_QUEUE_BATCHES``), which a lockstep run that
    publishes thousands of rows a second needs."""
    return Link(LinkSettings(listen=(endpoint,)), keys, "brain")


def dashboard_args(target: str) -> tuple[str, list[str]]:
    """The mode and dashboard options of ``sim --dashboard TARGET``: ``web``, ``viewer`` or a
    file name ending in ``.rrd``.

    Raises:
        ValueError: any other target.
    """
    if target == "web":
        return "web", ["--web", "--web-port", "0", "--grpc-port", "0"]
    if target == "viewer":
        return "viewer", ["--viewer", "--grpc-port", "0"]
    if target.endswith(".rrd"):
        return "save", ["--save", str(Path(target))]
    raise ValueError(f"--dashboard {target!r}: expected web, viewer or FILE.rrd")


def attach_dashboard(
    target: str,
    robot: str,
    joint_names: tuple[str, ...],
    *,
    prefix: str | None = None,
    extra_args: Sequence[str] = (),
    ready_timeout_s: float = READY_TIMEOUT_S,
    stdout: Any = None,
    stderr: Any = None,
) -> DashboardAttachment:
    """Start a dashboard child for an in-process run and wait until it is subscribed.

    Args:
        target: ``web``, ``viewer`` or ``FILE.rrd`` (see :func:`dashboard_args`).
        robot: the robot's description name (the child loads it too).
        joint_names: its joints (the telemetry layout, ``trace_columns(joint_names)``).
        prefix: key prefix (default ``robots/<robot>``).
        extra_args: more dashboard options (e.g. ``["--visual-hz", "10"]``).
        ready_timeout_s: how long the child may take to connect (s).
        stdout, stderr: the child's (``None``: inherited; ``--dashboard web`` prints its URL
            as a JSON line on stdout).

    Raises:
        ValueError: a bad target.
        LinkError: the session could not be opened, or the dashboard did not connect.
    """
    mode, args = dashboard_args(target)
    keys = Keys.for_robot(robot, prefix)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    link = _publishing_link(endpoint, keys)
    try:
        publisher = link.publisher(keys.telemetry, TELEMETRY)
        health = FifoBox(256)
        link.subscribe(keys.health("dashboard"), health)
        cmd = [
            sys.executable,
            "-m",
            "robot_runtime.dashboard",
            "--robot",
            robot,
            "--connect",
            endpoint,
            "--prefix",
            keys.prefix,
            *args,
            *extra_args,
        ]
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr)
    except BaseException:
        link.close()
        raise
    att = DashboardAttachment(
        link, proc, endpoint, mode, messages.columns_crc(trace_columns(joint_names)), publisher,
        health,
    )  # fmt: skip
    try:
        att.wait_ready(ready_timeout_s)
    except BaseException:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        link.close()
        raise
    return att
