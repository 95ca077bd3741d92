"""``robot-runtime bus-doctor``: how fast can this bus go, and what slows it down.

Measured on the configured hardware (or the emulated robot): the round trip of one
transaction per servo (a ping), each servo's Return Delay Time (factory 500 µs caps a
14-servo loop near 100 Hz), on Linux the USB adapter's latency timer (16 ms by default), and a
full state read; then the achievable loop rate for the configured robot, against the wire-time
limit of its cycle.  Reads only: it never enables torque nor moves a joint.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

from robot_runtime.description import RobotDescription
from robot_runtime.hal import ServoBus

LATENCY_SYSFS = "/sys/bus/usb-serial/devices/{tty}/latency_timer"
UDEV_RULE = 'ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", ATTR{latency_timer}="1"'


@dataclass(slots=True)
class DoctorReport:
    """What :func:`diagnose` found; :meth:`lines` renders it for a person."""

    bus: str
    ping_ms: dict[str, float] = field(default_factory=dict)
    return_delay_us: dict[str, float] = field(default_factory=dict)
    latency_timer_ms: float | None = None
    read_ms: float = math.nan
    cycle_ms: float = math.nan
    wire_limit_ms: float = math.nan
    problems: list[str] = field(default_factory=list)

    @property
    def predicted_rate_hz(self) -> float:
        """Loop rate the measured cycle allows (Hz)."""
        return 1000.0 / self.cycle_ms if self.cycle_ms > 0 else math.nan

    def lines(self) -> list[str]:
        """The report as text lines."""
        out = [f"bus: {self.bus}"]
        if self.ping_ms:
            v = list(self.ping_ms.values())
            out.append(
                f"  ping round trip: median {statistics.median(v):.3f} ms, max "
                f"{max(v):.3f} ms over {len(v)} servos"
            )
        if self.return_delay_us:
            bad = {j: d for j, d in self.return_delay_us.items() if d > 0}
            out.append(
                "  return delay: "
                + (
                    "0 µs on every servo"
                    if not bad
                    else ", ".join(f"{j} {d:.0f} µs" for j, d in bad.items())
                )
            )
        if self.latency_timer_ms is not None:
            out.append(f"  USB latency timer: {self.latency_timer_ms:.0f} ms")
        if math.isfinite(self.wire_limit_ms) and self.cycle_ms > 0:
            limit = (
                f"against a wire limit of {self.wire_limit_ms:.3f} ms "
                f"(ratio {self.wire_limit_ms / self.cycle_ms:.2f})"
            )
        else:
            limit = "(no wire limit known: the bus's bit rate is not configured)"
        out.append(
            f"  state read: median {self.read_ms:.3f} ms; full cycle (read + goal "
            f"write) {self.cycle_ms:.3f} ms {limit}"
        )
        out.append(f"  achievable loop rate: {self.predicted_rate_hz:.0f} Hz")
        out += [f"  PROBLEM: {p}" for p in self.problems] or ["  no problem found"]
        return out


def _latency_timer(port: str) -> float | None:
    real = os.path.realpath(port)
    tty = Path(real).name
    path = Path(LATENCY_SYSFS.format(tty=tty))
    try:
        return float(path.read_text().strip())
    except (OSError, ValueError):
        return None


def diagnose(
    bus: ServoBus,
    description: RobotDescription,
    port: str | None,
    control_rate_hz: float,
    samples: int = 50,
) -> DoctorReport:
    """Measure ``bus`` (configured by the caller, torque off) and return the report.

    Raises:
        HalError: the bus failed during the measurement.
    """
    report = DoctorReport(bus.name)
    ping = getattr(bus, "ping", None)
    read_item = getattr(bus, "read_item", None)
    for joint in bus.joint_names:
        if callable(ping):
            t0 = time.perf_counter()
            ping(joint)
            report.ping_ms[joint] = (time.perf_counter() - t0) * 1e3
        if callable(read_item):
            report.return_delay_us[joint] = 2.0 * float(read_item(joint, 9, 1))
    slow = [j for j, d in report.return_delay_us.items() if d > 0]
    if slow:
        report.problems.append(
            f"Return Delay Time is not 0 on {', '.join(slow)}: every reply waits that long. "
            "Fix: `robot-runtime run` writes 0 at bring-up, or set register 9 to 0 with the "
            "vendor's tool."
        )
    if port is not None:
        report.latency_timer_ms = _latency_timer(port)
        if report.latency_timer_ms is not None and report.latency_timer_ms > 1:
            report.problems.append(
                f"the USB adapter's latency timer is {report.latency_timer_ms:.0f} ms: every "
                "reply can wait that long. Fix: `echo 1 | sudo tee "
                f"{LATENCY_SYSFS.format(tty=Path(os.path.realpath(port)).name)}`, or the udev "
                f"rule `{UDEV_RULE}` (docs/operator.md)"
            )
    times = []
    for _ in range(samples):
        t0 = time.perf_counter()
        bus.read()
        times.append((time.perf_counter() - t0) * 1e3)
    report.read_ms = statistics.median(times)
    wire = getattr(bus, "cycle_wire_s", None)
    if callable(wire):
        report.wire_limit_ms = float(wire()) * 1e3
    read_wire_ms = _read_wire_ms(bus)
    if math.isfinite(report.wire_limit_ms) and math.isfinite(read_wire_ms):
        # the measured read, plus the wire time of what a cycle sends beyond it
        report.cycle_ms = report.read_ms + max(report.wire_limit_ms - read_wire_ms, 0.0)
    elif callable(getattr(bus, "read_wire_s", None)):
        report.cycle_ms = report.read_ms  # the read polls: it is a whole cycle's transaction
    else:
        report.cycle_ms = report.read_ms * 2.0  # one frame out and one back per actuator, twice
    if report.predicted_rate_hz < control_rate_hz:
        report.problems.append(
            f"the bus allows {report.predicted_rate_hz:.0f} Hz, less than the controller's "
            f"{control_rate_hz:.0f} Hz: raise the baud rate or lower the control rate"
        )
    del description
    return report


def _read_wire_ms(bus: ServoBus) -> float:
    """Wire time of the state read alone (ms): the bus's own figure (``read_wire_s``, e.g.
    MIT CAN, whose read with torque off polls every actuator), else a Dynamixel Sync Read and
    its status packets; NaN for a bus that knows no wire time."""
    own = getattr(bus, "read_wire_s", None)
    if callable(own):
        return float(own()) * 1e3
    if not callable(getattr(bus, "cycle_wire_s", None)):
        return math.nan
    from drivers.dynamixel import codec

    n = len(bus.joint_names)
    baud = float(getattr(bus, "baud", 1_000_000))
    ids = list(range(1, n + 1))
    read_bytes = len(codec.sync_read(126, 10, ids)) + n * (codec.STATUS_OVERHEAD + 10)
    return read_bytes * 10.0 / baud * 1e3
