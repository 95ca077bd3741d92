"""The guided bring-up of ``robot-runtime run``: each step a small function returning a
:class:`StepResult` (name, ok, words).

The checks (:func:`check_scan`, :func:`check_supply`, :func:`check_calibration`,
:func:`check_bus_settings`, :func:`confirm_tare`) are pure: they judge what was read.  The
steps that talk to devices (:func:`open_ports`, :func:`soft_start`) take the devices as
arguments.  Nothing here enables torque except :func:`soft_start`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.body import Body
from robot_runtime.description import RobotDescription
from robot_runtime.errors import HalError
from robot_runtime.hardware import HardwareConfig

FloatArray = NDArray[np.float64]

#: Operating input voltage (V) per servo family, from the ROBOTIS e-manual: outside it the
#: servo latches an input-voltage error (or is damaged above the maximum).
VOLTAGE_RANGE_V: dict[str, tuple[float, float]] = {
    "XL330": (3.7, 6.0),
    "XC330": (3.7, 6.0),
    "XL430": (6.5, 12.0),
    "XC430": (6.5, 12.0),
    "XM430": (10.0, 14.8),
    "XM540": (10.0, 14.8),
    "XH430": (10.0, 14.8),
}
#: Speed of the soft start as a fraction of every joint's speed limit.
SOFT_START_SPEED = 0.2
#: The soft start is done when every joint is this close to its goal (rad).
SOFT_START_TOLERANCE_RAD = 0.05
#: A horizontal bar force (N, world frame) at the tare above this warns: the tare takes it for
#: zero, so once the bar is let go the controller reads it as a push the other way.  0.1 N is a
#: quarter of small14's push envelope (0.43 N) and 10 counts of an FT 300; at small14's tip
#: damping (25 N·s/m) it drifts the arm tip 4 mm/s.
TARE_WARN_N = 0.1
#: A load at the tare of this fraction of the controller's push envelope (the largest steady
#: push it follows) or more refuses: the bias alone would be half the largest push, and the
#: robot would walk by itself once the bar is let go.
TARE_REFUSE_FRACTION = 0.5


@dataclass(frozen=True, slots=True)
class StepResult:
    """One bring-up step: its name, whether it passed, and what it found in words."""

    name: str
    ok: bool
    words: str

    def line(self) -> str:
        """``✓ name: words`` or ``✗ name: words``."""
        return f"{'✓' if self.ok else '✗'} {self.name}: {self.words}"


@dataclass(frozen=True, slots=True)
class Found:
    """A servo that answered a scan: id, model name and firmware (``None``: not reported)."""

    servo_id: int
    model: str | None = None
    firmware: int | None = None


def voltage_range(model: str | None) -> tuple[float, float] | None:
    """The operating input-voltage range (V) of a servo model, ``None`` if not tabulated."""
    if model is None:
        return None
    up = model.upper()
    for family, rng in VOLTAGE_RANGE_V.items():
        if up.startswith(family):
            return rng
    return None


def expected_servos(description: RobotDescription) -> dict[str, tuple[int, str | None]]:
    """joint -> (servo id, model) as the description says (joints without an id left out)."""
    model = description.servo.model if description.servo is not None else None
    return {j.name: (j.servo_id, model) for j in description.joints if j.servo_id is not None}


# ---------------------------------------------------------------------- step 1 and 2


def _device_words(kind: str, where: str, exc: HalError) -> str:
    """``"<kind> <where>: <what happened>"``, naming the port once: the driver's own device
    name (which names it too) is left out, and so is ``where`` when the words already say it."""
    if where and where in exc.message:
        return f"{kind}: {exc.message}"
    return f"{kind} {where}: {exc.message}"


def open_ports(
    hardware: HardwareConfig,
    expected: Mapping[str, tuple[int, str | None]],
    sensor: Any,
    scanner: Callable[..., Any],
) -> tuple[StepResult, list[Found]]:
    """Step 1: open the F/T sensor (it must stream) and the servo port (by scanning it for the
    expected ids with ``scanner``, the bus kind's scan function); returns what answered."""
    name = "open the ports"
    sb = hardware.servo_bus
    ids = sorted(sid for sid, _ in expected.values())
    where = sb.port if sb.kind == "dynamixel" else f"{sb.interface}:{sb.channel}"
    timeout_s = max(0.02, sb.timeout_ms / 1e3)  # the config's reply timeout, as the bus's
    try:
        if sb.kind == "dynamixel":
            raw = scanner(sb.port, (sb.baud,), ids=ids, timeout_s=timeout_s)
            found = [Found(int(f.servo_id), str(f.model), int(f.firmware)) for f in raw]
        else:
            raw = scanner(sb.interface, sb.channel, ids, bitrate=sb.bitrate, timeout_s=timeout_s)
            found = [Found(int(a.motor_id)) for a in raw]
    except HalError as exc:
        return StepResult(name, False, _device_words("servo bus", where, exc)), []
    try:
        sensor.configure()
    except HalError as exc:
        words = _device_words("F/T sensor", hardware.ft_sensor.port, exc)
        return StepResult(name, False, words), found
    return (
        StepResult(
            name,
            True,
            f"servo bus {sb.kind} on {where} open; F/T sensor {hardware.ft_sensor.kind} on "
            f"{hardware.ft_sensor.port} streaming",
        ),
        found,
    )


def check_scan(
    expected: Mapping[str, tuple[int, str | None]], found: Sequence[Found]
) -> StepResult:
    """Step 2: every expected servo answered, and is the model the description says."""
    name = "scan"
    by_id: dict[int, Found] = {}
    for one in found:
        by_id.setdefault(one.servo_id, one)
    problems: list[str] = []
    for joint, (sid, model) in expected.items():
        f = by_id.get(sid)
        if f is None:
            problems.append(f"joint {joint}: no servo answers at id {sid}")
        elif model is not None and f.model is not None and f.model != model:
            problems.append(
                f"joint {joint}: servo id {sid} is a {f.model}, the description says {model}"
            )
    if problems:
        return StepResult(name, False, "; ".join(problems))
    firmware = sorted({f.firmware for f in by_id.values() if f.firmware is not None})
    models = sorted({f.model for f in by_id.values() if f.model is not None})
    words = f"{len(expected)} of {len(expected)} servos answered"
    if models:
        words += f", {', '.join(models)}"
    words += (
        f", firmware {', '.join(f'v{v}' for v in firmware)}"
        if firmware
        else " (model and firmware not reported by this bus)"
    )
    extra = sorted(set(by_id) - {sid for sid, _ in expected.values()})
    if extra:
        words += f"; ids {', '.join(map(str, extra))} answered but are not in the description"
    return StepResult(name, True, words)


# ---------------------------------------------------------------------- step 3


def check_calibration(report: Any | None, source: str | None = None) -> StepResult:
    """Step 3: a :class:`calib.procedures.VerifyReport` (``None``: no ``--calib``)."""
    name = "calibration"
    if report is None:
        return StepResult(name, True, "no --calib given: the description's zero pose is used")
    if report.ok:
        return StepResult(name, True, f"{source or report.robot_id} matches what the servos hold")
    lines = [str(p) for p in report.problems]
    lines += [f"joint {c.joint}: {p}" for c in report.checks for p in c.problems]
    return StepResult(
        name,
        False,
        f"{source or report.robot_id} does not match the servos: "
        + "; ".join(lines)
        + " (re-run `robot-runtime calibrate servos`, docs/calibration.md)",
    )


# ---------------------------------------------------------------------- step 4


def check_supply(
    joint_names: Sequence[str],
    model: str | None,
    voltage_v: FloatArray,
    temperature_c: FloatArray,
    temp_warn_c: Sequence[float],
) -> StepResult:
    """Step 4: each servo's input voltage inside its model's range (:data:`VOLTAGE_RANGE_V`)
    and its temperature below the protection's warn threshold.  NaN: not reported (passes,
    said in the words)."""
    name = "supply and temperatures"
    rng = voltage_range(model)
    problems: list[str] = []
    for i, joint in enumerate(joint_names):
        v = float(voltage_v[i])
        if rng is not None and math.isfinite(v) and not rng[0] <= v <= rng[1]:
            problems.append(
                f"joint {joint}: input voltage {v:.1f} V outside {rng[0]:.1f}-{rng[1]:.1f} V "
                f"of the {model}"
            )
        t = float(temperature_c[i])
        if math.isfinite(t) and t >= temp_warn_c[i]:
            problems.append(
                f"joint {joint}: temperature {t:.1f} °C at or above the warn threshold "
                f"{temp_warn_c[i]:.1f} °C (let it cool)"
            )
    if problems:
        return StepResult(name, False, "; ".join(problems))
    va = np.asarray(voltage_v, dtype=np.float64)
    ta = np.asarray(temperature_c, dtype=np.float64)
    parts = []
    if np.isfinite(va).any():
        span = f"{np.nanmin(va):.1f}-{np.nanmax(va):.1f} V"
        parts.append(
            span + (f" (range {rng[0]:.1f}-{rng[1]:.1f} V)" if rng else f" ({model}: no range)")
        )
    else:
        parts.append("voltage not reported")
    if np.isfinite(ta).any():
        hot = int(np.nanargmax(ta))
        parts.append(f"hottest {joint_names[hot]} {ta[hot]:.1f} °C (warn {temp_warn_c[hot]:.0f})")
    else:
        parts.append("temperature not reported")
    return StepResult(name, True, "; ".join(parts))


# ---------------------------------------------------------------------- step 5


def check_bus_settings(report: Any | None) -> StepResult:
    """Step 5: the bus doctor's report (``drivers.doctor.DoctorReport``; ``None``: not a
    Dynamixel bus).  A Return Delay Time above 0 or a USB latency timer above 1 ms refuses
    (the fix is in the words); a predicted loop rate below the control rate only warns."""
    name = "bus settings"
    if report is None:
        return StepResult(name, True, "no return delay or USB latency timer on this bus")
    blocking = [p for p in report.problems if "allows" not in p]
    warn = [p for p in report.problems if "allows" in p]
    if blocking:
        return StepResult(name, False, "; ".join(blocking))
    delays = [d for d in report.return_delay_us.values() if d > 0]
    words = "return delay 0 µs on every servo" if not delays else "return delay set"
    if report.latency_timer_ms is None:
        words += "; no USB latency timer (not a USB serial adapter, or not Linux)"
    else:
        words += f"; USB latency timer {report.latency_timer_ms:.0f} ms"
    rate = report.predicted_rate_hz
    if math.isfinite(rate):
        words += f"; achievable loop rate {rate:.0f} Hz"
    if warn:
        words += "; warning: " + "; ".join(warn)
    return StepResult(name, True, words)


# ---------------------------------------------------------------------- step 6


def confirm_tare(yes: bool, ask: Callable[[str], str]) -> StepResult:
    """Step 6: the operator confirms the bar is unloaded (``--yes``: go on)."""
    name = "F/T tare"
    if yes:
        return StepResult(name, True, "bar unloaded (--yes); tared at the start of control")
    try:
        answer = ask("Is the bar unloaded (nobody touching it)? [y/N] ").strip().lower()
    except EOFError:
        answer = ""
    if answer in ("y", "yes"):
        return StepResult(name, True, "operator confirmed the bar is unloaded")
    return StepResult(name, False, "the operator did not confirm the bar is unloaded")


# ---------------------------------------------------------------------- step 7


def soft_start(
    body: Body,
    goal_rad: FloatArray,
    dt: float,
    *,
    speed: float = SOFT_START_SPEED,
    tolerance_rad: float = SOFT_START_TOLERANCE_RAD,
    timeout_s: float | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> StepResult:
    """Step 7: torque on holding the present pose, then a slow move to ``goal_rad`` through
    the safety stage at ``speed`` of the speed limits; leaves torque on (the loop goes on).

    On a device error the robot is e-stopped (torque off) and the step fails.
    """
    name = "soft start"
    n = len(goal_rad)
    try:
        body.enable()
        start = body.read().joints.position_rad.copy()
        vmax = np.asarray(body.safety.limits.max_velocity_radps, dtype=np.float64)
        travel = float(np.max(np.abs(goal_rad - start) / np.maximum(vmax * speed, 1e-6)))
        limit = timeout_s if timeout_s is not None else 3.0 * travel + 3.0
        body.safety.set_speed_scale(np.full(n, speed))
        t0 = clock()
        err = np.abs(goal_rad - start)
        while True:
            body.write(goal_rad, dt)
            sleep(dt)
            err = np.abs(goal_rad - body.read().joints.position_rad)
            if bool(np.all(err <= tolerance_rad)):
                break
            if clock() - t0 > limit:
                worst = int(np.argmax(err))
                body.estop(reason="soft start did not reach the initial pose")
                return StepResult(
                    name,
                    False,
                    f"joint {body.bus.joint_names[worst]} still {err[worst]:.3f} rad from the "
                    f"initial pose after {limit:.1f} s (blocked? torque turned off)",
                )
        body.safety.set_speed_scale(np.ones(n))
    except (HalError, ValueError) as exc:
        body.estop(reason=f"soft start failed: {exc}")
        return StepResult(name, False, f"{exc} (torque turned off)")
    return StepResult(
        name,
        True,
        f"torque on; moved to the initial pose in {clock() - t0:.1f} s at "
        f"{speed:.0%} speed (largest error {float(np.max(err)):.3f} rad)",
    )


# ---------------------------------------------------------------------- step 8


def check_bar_load(force_n: FloatArray, envelope_n: float) -> StepResult:
    """Step 8, just before the tare: the bar force ``force_n`` (N, world frame, on the robot,
    (x forward, y left, z up), the mean of what the tare is about to take for zero).  Its
    horizontal part must be small: from :data:`TARE_WARN_N` it warns, from
    :data:`TARE_REFUSE_FRACTION` of ``envelope_n`` (the controller's push envelope, N; ``inf``:
    none known, never refuses) it refuses.  The vertical part is not judged: it holds the
    weight of whatever hangs on the sensor, which the tare is there to cancel.  This assumes
    the sensor's own zero (its calibration's bias) is current."""
    name = "F/T load"
    fx, fy = float(force_n[0]), float(force_n[1])
    if not (math.isfinite(fx) and math.isfinite(fy)):
        return StepResult(name, False, "the F/T sensor gave no finite reading to tare")
    horizontal = math.hypot(fx, fy)
    load = f"{abs(fx):.2f} N" + ("" if abs(fx) < 0.005 else " forward" if fx > 0 else " backward")
    if abs(fy) >= 0.5 * TARE_WARN_N:
        load += f" and {abs(fy):.2f} N to the {'left' if fy >= 0 else 'right'}"
    refuse_n = TARE_REFUSE_FRACTION * envelope_n
    if horizontal >= refuse_n:
        return StepResult(
            name,
            False,
            f"the bar is loaded: {load} ({horizontal:.2f} N, the limit is {refuse_n:.2f} N, half "
            f"the controller's push envelope {envelope_n:.2f} N); the tare would take it for "
            "zero: let go of the bar and start again (torque turned off)",
        )
    if horizontal >= TARE_WARN_N:
        return StepResult(
            name,
            True,
            f"warning: the bar is loaded: {load} ({horizontal:.2f} N, over {TARE_WARN_N:.2f} N) "
            "is taken for zero by the tare: once let go, the controller reads it as a push the "
            "other way",
        )
    return StepResult(name, True, f"bar unloaded: {load} ({horizontal:.2f} N) before the tare")
