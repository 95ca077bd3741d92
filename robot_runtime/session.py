"""Figures of a closed-loop session (the 14-DOF robot on a body): ``summary.json`` and plots.

Pure functions of a :class:`~robot_runtime.loop.LoopResult` except :func:`write_session_plots`.
On the physics sim the measured centre of pressure is the ZMP including inertial forces (flat
ground), so the foundation's ``zmp_dynamic_*`` keys report it.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.analysis import least_squares_slope, min_mean
from robot_runtime.body import Body
from robot_runtime.control.params import ControllerParams
from robot_runtime.description import RobotDescription
from robot_runtime.hardware import HardwareConfig
from robot_runtime.loop import FT_TIMEOUT_S, SUPPORT_CODES, LoopResult, SensorMount
from robot_runtime.protection import Protection
from robot_runtime.ratewatch import RateEvent, RateMonitor

FloatArray = NDArray[np.float64]
#: Trace columns that hold wall-clock measurements: left out of ``trace_sha256``.
WALL_CLOCK_COLUMNS = ("tick_us", "period_us")


def trace_sha256(result: LoopResult) -> str:
    """SHA-256 of the trace without its wall-clock columns: equal for equal lockstep runs."""
    keep = [i for i, c in enumerate(result.columns) if c not in WALL_CLOCK_COLUMNS]
    data = np.ascontiguousarray(result.trace[:, keep])
    h = hashlib.sha256()
    h.update(",".join(result.columns[i] for i in keep).encode())
    h.update(data.tobytes())
    return h.hexdigest()


def admittance_ratio(
    result: LoopResult, params: ControllerParams, dt: float, settle_s: float = 0.3
) -> float | None:
    """Steady tip velocity over (f - f_d) / d_e while standing (Eq. 2), or ``None``.

    Ticks count when the robot is in double support, has not stepped for ``settle_s`` and the
    operator's push has been steady (within 2 %, above 0.05 N) for ``settle_s``; the tip is
    the bar centre as the simulator measures it.
    """
    push = result.column("push_x")
    tip = result.column("tip_true_x")
    phase = result.column("phase")
    n = len(push)
    w = max(1, round(settle_s / dt))
    if n <= w + 2 or not np.isfinite(push).any():
        return None
    # a run that followed the plant's clock has ticks at uneven times (Plant.follows_time)
    v = np.gradient(tip, result.column("t")) if result.followed_time else np.gradient(tip, dt)
    ok = np.zeros(n, dtype=bool)
    for k in range(w, n - 1):
        seg = push[k - w : k + 1]
        ref = push[k]
        if (
            abs(ref) > 0.05
            and np.all(np.abs(seg - ref) <= 0.02 * abs(ref))
            and np.all(phase[k - w : k + 2] == 0)
        ):
            ok[k] = True
    if ok.sum() < 10:
        return None
    expected = push[ok] / params.d_e[0]
    return float(np.mean(v[ok]) / np.mean(expected))


def _period_stats(period: FloatArray, dt: float) -> dict[str, float | None]:
    """Wall-clock period between ticks (µs) and its jitter against the control period."""
    v = period[np.isfinite(period)]
    if v.size == 0:
        return {"median": None, "p99": None, "max": None, "jitter_p99": None}
    jitter = np.abs(v - dt * 1e6)
    return {
        "median": float(np.median(v)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
        "jitter_p99": float(np.percentile(jitter, 99)),
    }


def summarise_session(
    result: LoopResult, params: ControllerParams, robot: str, scenario: str, dt: float
) -> dict[str, Any]:
    """The ``summary.json`` of a closed-loop session (keys in ``docs/outputs.md``)."""
    c = result.column
    t = c("t")
    n = len(t)
    phase = c("phase")
    ds = phase == 0
    support = c("support")
    cop_margin = c("cop_margin")
    both = support == SUPPORT_CODES["both"]
    single = (support == SUPPORT_CODES["left"]) | (support == SUPPORT_CODES["right"])

    def inside(mask: NDArray[np.bool_]) -> float | None:
        v = cop_margin[mask]
        v = v[np.isfinite(v)]
        return float(np.mean(v >= 0.0)) if v.size else None

    finite_cop = cop_margin[np.isfinite(cop_margin)]
    zs, lo, hi = c("zmp_static_x"), c("region_lo_x"), c("region_hi_x")
    push = c("push_x")
    tilt = c("trunk_tilt_deg")
    internal = c("bar_internal_n")
    duration = float(n * dt)
    if result.followed_time and n:  # ticks may have been lost or merged: the clock's span
        t_col = result.column("t")
        duration = float(round((t_col[-1] - t_col[0]) / dt + 1.0) * dt)  # whole periods
    steps = [
        {
            "start_s": s.start_s,
            "end_s": None if not math.isfinite(s.end_s) else s.end_s,
            "direction": "forward" if s.direction > 0 else "backward",
            "landing_x_m": s.landing_x_m,
        }
        for s in result.steps
    ]
    tick = c("tick_us")
    return {
        "robot": robot,
        "scenario": scenario,
        "controller": params.source,
        "arm_law": params.arm_law,
        "status": "ok"
        if result.fault is None and result.fell is None
        else ("fell" if result.fell is not None else "fault"),
        "fault": result.fault,
        "duration_s": duration,
        "control_dt_s": dt,
        "steps": steps,
        "step_count": len(steps),
        "mean_tip_velocity_mps": least_squares_slope(t, c("tip_true_x")) if n > 1 else None,
        "mean_shoulder_velocity_mps": least_squares_slope(t, c("rs_x")) if n > 1 else None,
        "tip_error_max_m": None,
        "tip_error_max_after_3s_m": None,
        "manipulability_norm": {
            "double_support": min_mean(c("w_norm")[ds]),
            "step": min_mean(c("w_norm")[~ds]),
        },
        "stability_margin_m": {
            "double_support": min_mean(c("margin_static")[ds]),
            "step": min_mean(c("margin_static")[~ds]),
        },
        "zmp_static_inside_fraction": float(np.mean((zs >= lo) & (zs <= hi))) if n else None,
        "zmp_dynamic_inside_fraction": inside(np.isfinite(cop_margin)),
        "zmp_dynamic_min_margin_m": float(finite_cop.min()) if finite_cop.size else None,
        "fell": result.fell is not None,
        "fall_reason": result.fell,
        "fall_time_s": result.fall_time_s,
        "max_trunk_tilt_deg": float(np.nanmax(tilt)) if np.isfinite(tilt).any() else None,
        "cop_inside_fraction": {"double_support": inside(both), "single_support": inside(single)},
        "cop_min_margin_m": float(finite_cop.min()) if finite_cop.size else None,
        "push_force_n": {
            "min": float(np.nanmin(push)) if n else None,
            "max": float(np.nanmax(push)) if n else None,
        },
        "tip_admittance_ratio": admittance_ratio(result, params, dt),
        "bar_internal_force_max_n": (
            float(np.nanmax(internal)) if np.isfinite(internal).any() else None
        ),
        "reach_limited_fraction": result.reach_limited_ticks / n if n else 0.0,
        "period_us": _period_stats(c("period_us"), dt),
        "realtime_factor": duration / result.wall_s if result.wall_s > 0 else None,
        "overruns": result.overruns,
        "trace_sha256": trace_sha256(result),
        "tick_compute_us": {
            "median": float(np.median(tick)) if n else None,
            "p99": float(np.percentile(tick, 99)) if n else None,
        },
        "wall_s": result.wall_s,
        "events": [{"t_s": e[0], "event": e[1], "reason": e[2]} for e in result.events],
    }


def write_session_trace(out: Path, result: LoopResult, fmt: str) -> Path:
    """Write the closed-loop trace as ``trace.npz`` or ``trace.csv``."""
    from robot_runtime.report import write_table

    return write_table(out, result.columns, result.trace, fmt)


def text_summary(summary: dict[str, Any]) -> str:
    """A few lines a person reads at the end of a session."""

    def f(v: object, nd: int = 3, unit: str = "") -> str:
        if isinstance(v, int | float) and not isinstance(v, bool):
            return f"{v:.{nd}f}{unit}"
        return "n/a"

    cop = summary["cop_inside_fraction"]
    push = summary["push_force_n"]
    lines = [
        f"{summary['robot']} / {summary['scenario']}: {summary['status']}, "
        f"{summary['duration_s']:.1f} s simulated, {f(summary['realtime_factor'], 1)}x real time",
        "  steps: "
        + str(summary["step_count"])
        + " "
        + "".join("F" if s["direction"] == "forward" else "B" for s in summary["steps"]),
        f"  push on the bar: {f(push['min'], 2)}..{f(push['max'], 2)} N; tip moved at "
        f"{f(summary['mean_tip_velocity_mps'], 4, ' m/s')}",
        f"  CoP inside the support polygon: double support {f(cop['double_support'], 4)}, "
        f"single support {f(cop['single_support'], 4)}; min margin "
        f"{f(summary['cop_min_margin_m'], 4, ' m')}",
        f"  max trunk tilt {f(summary['max_trunk_tilt_deg'], 1, ' deg')}; bar internal force "
        f"max {f(summary['bar_internal_force_max_n'], 2, ' N')}; tip admittance ratio "
        f"{f(summary['tip_admittance_ratio'], 3)}",
    ]
    if summary.get("fell"):
        lines.append(
            f"  FELL at {f(summary['fall_time_s'], 2, ' s')}: "
            f"{summary['fall_reason']} (torque turned off)"
        )
    if summary.get("fault"):
        lines.append(f"  FAULT: {summary['fault']}")
    return "\n".join(lines)


def run_sim_session(
    description: RobotDescription,
    params: ControllerParams,
    operator: object,
    duration_s: float,
    control_dt_s: float,
    *,
    physics_dt_s: float = 0.001,
    seed: int = 0,
    backend: str = "sim",
    options: object | None = None,
    realtime: bool = False,
    progress: Callable[[float], None] | None = None,
    wrap_body: Callable[[Any], Any] | None = None,
    on_tick: Callable[[FloatArray], None] | None = None,
    rate: RateMonitor | None = None,
    on_rate: Callable[[float, RateEvent], None] | None = None,
) -> LoopResult:
    """Build the robot on a body backend (found by name) and run the closed loop.

    ``wrap_body`` may wrap the backend's body (a recorder that sees every read and write);
    ``on_tick`` gets each finished trace row (telemetry, recording); ``rate`` watches the
    achieved rate of a real-time run, its events to ``on_rate`` (:func:`run_closed_loop`).

    ``operator`` is the backend's operator profile; ``options`` its options object (default:
    built from ``physics_dt_s`` and ``seed``).  The composition used by ``robot-runtime sim``,
    the benchmarks and the tests.
    """
    from robot_runtime.control.paper import PaperController
    from robot_runtime.loop import run_closed_loop
    from robot_runtime.model.sagittal import SagittalModel
    from robot_runtime.registry import body_backend, body_options

    controller = PaperController(SagittalModel.from_description(description), params)
    opts = (
        options
        if options is not None
        else body_options(backend)(physics_dt_s=physics_dt_s, seed=seed)
    )
    robot = body_backend(backend)(description, controller, operator, control_dt_s, opts)
    body = robot.body if wrap_body is None else wrap_body(robot.body)
    return run_closed_loop(
        description,
        params,
        body,
        robot.plant,
        robot.mount,
        duration_s,
        control_dt_s,
        controller=controller,
        realtime=realtime,
        progress=progress,
        on_tick=on_tick,
        protection=Protection.from_description(description),
        rate=rate,
        on_rate=on_rate,
    )


def make_hardware_body(
    description: RobotDescription, hardware: HardwareConfig, calibration: object | None = None
) -> Body:
    """A :class:`Body` of real drivers, chosen by the hardware config's kinds (registry), with
    the safety stage of the description's limits.  Nothing is opened until
    :meth:`Body.configure`."""
    from robot_runtime.registry import ft_sensor_driver, servo_bus_driver
    from robot_runtime.safety import SafetyLimits, SafetyStage

    bus = servo_bus_driver(hardware.servo_bus.kind)(hardware.servo_bus, description, calibration)
    sensor = ft_sensor_driver(hardware.ft_sensor.kind)(hardware.ft_sensor, calibration)
    return Body(bus, sensor, SafetyStage(SafetyLimits.from_description(description)))


def run_emulated_session(
    description: RobotDescription,
    params: ControllerParams,
    hardware: HardwareConfig,
    operator: object,
    duration_s: float,
    control_dt_s: float,
    *,
    options: object | None = None,
    calibration: object | None = None,
    progress: Callable[[float], None] | None = None,
    ft_timeout_s: float | None = None,
) -> LoopResult:
    """The closed loop through the wires: the emulated robot (MuJoCo behind byte-exact
    emulators) driven by the real drivers, paced in real time (the emulators pace wire time
    and the F/T sensor streams in wall time)."""

    from robot_runtime.control.paper import PaperController
    from robot_runtime.control.whole_body import initial_pose
    from robot_runtime.loop import run_closed_loop
    from robot_runtime.model.sagittal import SagittalModel
    from robot_runtime.registry import body_backend

    controller = PaperController(SagittalModel.from_description(description), params)
    hip, q0 = initial_pose(description, controller)
    robot = body_backend("emulated")(
        description, hardware, operator, control_dt_s, hip, q0, options
    )
    try:
        body = make_hardware_body(description, robot.hardware_for_drivers(), calibration)
        try:
            result = run_closed_loop(
                description,
                params,
                body,
                robot.plant,
                SensorMount.for_description(description),
                duration_s,
                control_dt_s,
                controller=controller,
                realtime=True,
                progress=progress,
                ft_timeout_s=(
                    max(FT_TIMEOUT_S, hardware.ft_sensor.stale_timeout_ms * 1e-3)
                    if ft_timeout_s is None
                    else ft_timeout_s
                ),
                protection=Protection.from_description(description),
            )
        finally:
            closing = body.close_quietly()
        result.events.extend(closing)
        return result
    finally:
        robot.close()
