"""Figures of a run: the ZMP including inertial forces and the ``summary.json`` dictionary.

Pure functions of a :class:`~robot_runtime.runner.RunResult`; no file I/O.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.control.paper import DOUBLE_SUPPORT
from robot_runtime.model.kinematics import link_states
from robot_runtime.model.zmp import zmp_from_links
from robot_runtime.runner import RunResult

FloatArray = NDArray[np.float64]


def joint_matrix(result: RunResult) -> FloatArray:
    """The 8 sagittal joint angles per tick (rad), shape ``(ticks, 8)``."""
    return np.stack([result.column(f"q{i}") for i in range(8)], axis=-1)


def dynamic_zmp(result: RunResult) -> FloatArray:
    """ZMP including inertial forces (m, world x) per tick, from the link trajectories of the
    run (forward kinematics of the recorded joints, finite-difference accelerations)."""
    m = result.model
    if len(result.trace) < 3:
        return np.full(len(result.trace), math.nan)
    hip_x = result.column("rs_x")
    hip_z = result.column("rs_z") - m.shoulder_from_hip
    links = link_states(m, hip_x, hip_z, joint_matrix(result))
    return zmp_from_links(
        links,
        result.scenario.control_dt_s,
        m.g,
        result.column("re_x"),
        result.column("re_z"),
        result.column("f_x"),
        result.column("f_z"),
        result.column("m_y"),
    )


def min_mean(values: FloatArray) -> dict[str, float | None]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"min": None, "mean": None}
    return {"min": float(v.min()), "mean": float(v.mean())}


def least_squares_slope(t: FloatArray, x: FloatArray) -> float | None:
    """Least-squares slope of x(t): the mean velocity of a staircase-like motion (m/s)."""
    ok = np.isfinite(x)
    if ok.sum() < 2:
        return None
    tt = t[ok] - t[ok].mean()
    return float(np.dot(tt, x[ok] - x[ok].mean()) / np.dot(tt, tt))


def _f(value: float) -> float | None:
    return None if not math.isfinite(value) else float(value)


def summarise(result: RunResult, zmp_dyn: FloatArray | None = None) -> dict[str, Any]:
    """The ``summary.json`` dictionary of a run (keys in ``docs/outputs.md``; SI units)."""
    sc = result.scenario
    if zmp_dyn is None:
        zmp_dyn = dynamic_zmp(result)
    t = result.column("t")
    phase = result.column("phase")
    ds = phase == DOUBLE_SUPPORT
    lo = result.column("region_lo_x")
    hi = result.column("region_hi_x")
    zs = result.column("zmp_static_x")
    margin_dyn = np.minimum(zmp_dyn - lo, hi - zmp_dyn)
    margin = result.column("margin_static")
    w = result.column("w_norm")
    err = np.hypot(
        result.column("re_x") - result.column("red_x"),
        result.column("re_z") - result.column("red_z"),
    )
    late = t >= 3.0
    n = len(t)
    inside_static = float(np.mean((zs >= lo) & (zs <= hi))) if n else 0.0
    dyn_ok = np.isfinite(margin_dyn)
    inside_dyn = float(np.mean(margin_dyn[dyn_ok] >= 0.0)) if dyn_ok.any() else 0.0
    fell = bool(result.fault is not None or (dyn_ok.any() and margin_dyn[dyn_ok].min() < 0.0))
    tick = result.column("tick_us")
    finite_err = err[np.isfinite(err)]
    late_err = err[late & np.isfinite(err)]
    return {
        "robot": result.description.name,
        "scenario": sc.name,
        "controller": result.params.source,
        "arm_law": result.params.arm_law,
        "status": "ok" if result.fault is None else "fault",
        "fault": result.fault,
        "duration_s": float(t[-1] + sc.control_dt_s) if n else 0.0,
        "requested_duration_s": sc.duration_s,
        "control_dt_s": sc.control_dt_s,
        "steps": [
            {
                "start_s": s.start_s,
                "end_s": _f(s.end_s),
                "direction": "forward" if s.direction > 0 else "backward",
                "landing_x_m": s.landing_x_m,
            }
            for s in result.steps
        ],
        "step_count": len(result.steps),
        "mean_tip_velocity_mps": least_squares_slope(t, result.column("re_x")),
        "mean_shoulder_velocity_mps": least_squares_slope(t, result.column("rs_x")),
        "tip_error_max_m": float(finite_err.max()) if finite_err.size else None,
        "tip_error_max_after_3s_m": float(late_err.max()) if late_err.size else None,
        "manipulability_norm": {"double_support": min_mean(w[ds]), "step": min_mean(w[~ds])},
        "stability_margin_m": {
            "double_support": min_mean(margin[ds]),
            "step": min_mean(margin[~ds]),
        },
        "stability_margin_dynamic_m": {
            "double_support": min_mean(margin_dyn[ds]),
            "step": min_mean(margin_dyn[~ds]),
        },
        "zmp_static_inside_fraction": inside_static,
        "zmp_dynamic_inside_fraction": inside_dyn,
        "zmp_dynamic_min_margin_m": _f(float(np.nanmin(margin_dyn))) if dyn_ok.any() else None,
        "fell": fell,
        "tick_compute_us": {
            "median": float(np.median(tick)) if n else None,
            "p99": float(np.percentile(tick, 99)) if n else None,
        },
        "wall_s": result.wall_s,
    }
