"""Writing a run's results: ``summary.json``, the trace, the plots and a short text summary.

The only module of the runtime that writes result files; plots use matplotlib's Agg backend
(imported on first use, so headless machines need no display).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.control.paper import DOUBLE_SUPPORT
from robot_runtime.runner import TRACE_COLUMNS, RunResult

TRACE_FORMATS = ("npz", "csv")
EXTRA_COLUMNS = ("zmp_dynamic_x", "margin_dynamic")


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _json_default(value: object) -> object:
    if isinstance(value, np.floating | np.integer):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _clean(value: Any) -> Any:
    """NaN and infinities become null: JSON has no such numbers."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


def write_summary(out: Path, summary: dict[str, Any]) -> Path:
    """Write ``summary.json`` (atomically) and return its path."""
    path = out / "summary.json"
    text = json.dumps(_clean(summary), indent=2, default=_json_default, allow_nan=False)
    _atomic_write(path, (text + "\n").encode())
    return path


def full_trace(
    result: RunResult, zmp_dyn: NDArray[np.float64]
) -> tuple[tuple[str, ...], NDArray[np.float64]]:
    """The recorded trace with the post-processed columns appended (names, ``ticks x cols``)."""
    lo = result.column("region_lo_x")
    hi = result.column("region_hi_x")
    margin = np.minimum(zmp_dyn - lo, hi - zmp_dyn)
    cols = TRACE_COLUMNS + EXTRA_COLUMNS
    return cols, np.column_stack([result.trace, zmp_dyn, margin])


def write_table(out: Path, columns: tuple[str, ...], data: NDArray[np.float64], fmt: str) -> Path:
    """Write a per-tick table as ``trace.npz`` (one array per column) or ``trace.csv``
    (header row, ``%.9g``), atomically."""
    if fmt == "csv":
        path = out / "trace.csv"
        tmp = path.with_name(path.name + ".tmp")
        np.savetxt(tmp, data, delimiter=",", header=",".join(columns), comments="", fmt="%.9g")
        os.replace(tmp, path)
        return path
    path = out / "trace.npz"
    tmp = path.with_name("trace.tmp.npz")
    arrays: dict[str, Any] = {c: data[:, i] for i, c in enumerate(columns)}
    np.savez_compressed(tmp, allow_pickle=False, **arrays)
    os.replace(tmp, path)
    return path


def write_trace(out: Path, result: RunResult, zmp_dyn: NDArray[np.float64], fmt: str) -> Path:
    """Write the paper run's trace (with the post-processed columns) by :func:`write_table`."""
    cols, data = full_trace(result, zmp_dyn)
    return write_table(out, cols, data, fmt)


def _shade_steps(ax: Any, t: NDArray[np.float64], phase: NDArray[np.float64]) -> None:
    stepping = phase != DOUBLE_SUPPORT
    if not stepping.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], stepping.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(t[a], t[min(b, len(t)) - 1], color="0.85", lw=0, zorder=0)


def write_plots(out: Path, result: RunResult, zmp_dyn: NDArray[np.float64]) -> list[Path]:
    """Fig. 6 of the paper for this run: (a) tip, desired tip and shoulder x; (b) normalised
    manipulability; (c) stability margin of the static and of the dynamic ZMP.  Step intervals
    are shaded.  Writes ``fig6.png`` (all three) and ``fig6a.png``, ``fig6b.png``, ``fig6c.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.column("t")
    phase = result.column("phase")
    lo = result.column("region_lo_x")
    hi = result.column("region_hi_x")
    margin_dyn = np.minimum(zmp_dyn - lo, hi - zmp_dyn)
    title = f"{result.description.name} / {result.scenario.name} ({result.params.arm_law})"

    def panel_a(ax: Any) -> None:
        _shade_steps(ax, t, phase)
        ax.plot(t, result.column("re_x"), label="tip $x_e$", lw=1.4)
        if np.isfinite(result.column("red_x")).any():
            ax.plot(t, result.column("red_x"), "--", label="desired tip $x_{ed}$", lw=1.0)
        ax.plot(t, result.column("rs_x"), label="shoulder $x_s$", lw=1.4)
        ax.set_ylabel("x [m]")
        ax.legend(loc="best", fontsize=8)
        ax.set_title("(a) arm tip and shoulder motion in x", fontsize=9)

    def panel_b(ax: Any) -> None:
        _shade_steps(ax, t, phase)
        ax.plot(t, result.column("w_norm"), lw=1.2)
        ax.set_ylim(0.0, 1.05)
        ax.set_ylabel("$w / w_{max}$")
        ax.set_title("(b) normalised manipulability of the arm", fontsize=9)

    def panel_c(ax: Any) -> None:
        _shade_steps(ax, t, phase)
        ax.plot(t, result.column("margin_static"), label="static ZMP", lw=1.2)
        ax.plot(t, margin_dyn, label="ZMP incl. inertial forces", lw=0.9, alpha=0.8)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel("margin [m]")
        ax.set_xlabel("t [s]")
        ax.legend(loc="best", fontsize=8)
        ax.set_title("(c) stability margin (shaded: step motion)", fontsize=9)

    paths = []
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for ax, draw in zip(axes, (panel_a, panel_b, panel_c), strict=True):
        draw(ax)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = out / "fig6.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    for letter, draw in (("a", panel_a), ("b", panel_b), ("c", panel_c)):
        fig, ax = plt.subplots(figsize=(8, 3.2))
        draw(ax)
        ax.grid(alpha=0.3)
        ax.set_xlabel("t [s]")
        fig.tight_layout()
        path = out / f"fig6{letter}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def text_summary(summary: dict[str, Any]) -> str:
    """A few lines a person reads at the end of a run."""

    def fmt(v: object, unit: str = "", scale: float = 1.0, nd: int = 3) -> str:
        if isinstance(v, int | float) and not isinstance(v, bool):
            return f"{v * scale:.{nd}f}{unit}"
        return "n/a"

    ms = summary["stability_margin_m"]
    mn = summary["manipulability_norm"]
    lines = [
        f"{summary['robot']} / {summary['scenario']}: {summary['status']}, "
        f"{summary['duration_s']:.1f} s simulated in {summary['wall_s']:.2f} s wall "
        f"({summary['duration_s'] / max(summary['wall_s'], 1e-9):.0f}x real time)",
        f"  steps: {summary['step_count']} "
        + "".join("F" if s["direction"] == "forward" else "B" for s in summary["steps"]),
        f"  mean velocity: tip {fmt(summary['mean_tip_velocity_mps'], ' m/s', nd=4)}, "
        f"shoulder {fmt(summary['mean_shoulder_velocity_mps'], ' m/s', nd=4)}",
        f"  tip error after 3 s: max {fmt(summary['tip_error_max_after_3s_m'], ' mm', 1e3)}",
        f"  manipulability w/w_max in double support: min "
        f"{fmt(mn['double_support']['min'])}, in steps: min {fmt(mn['step']['min'])}",
        f"  stability margin: double support min {fmt(ms['double_support']['min'], ' m')}, "
        f"steps min {fmt(ms['step']['min'], ' m')}; ZMP incl. inertia min "
        f"{fmt(summary['zmp_dynamic_min_margin_m'], ' m')}",
        f"  ZMP inside the support region: static {summary['zmp_static_inside_fraction']:.2%}, "
        f"with inertia {summary['zmp_dynamic_inside_fraction']:.2%}",
        f"  controller tick: median {fmt(summary['tick_compute_us']['median'], ' us', nd=1)}, "
        f"p99 {fmt(summary['tick_compute_us']['p99'], ' us', nd=1)}",
    ]
    if summary.get("fault"):
        lines.append(f"  FAULT: {summary['fault']}")
    if summary.get("fell"):
        lines.append("  FELL: the ZMP including inertial forces left the support region")
    return "\n".join(lines)


def write_session_plots(out: Path, result: Any, title: str) -> list[Path]:
    """Plots of a closed-loop session (``session.png``): (a) measured CoP and static ZMP x
    against the support region; (b) CoP y; (c) bar force, applied and measured; (d) tip and
    shoulder x; (e) trunk tilt.  Step motion is shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = result.column
    t = c("t")
    phase = c("phase")
    fig, axes = plt.subplots(5, 1, figsize=(9, 12), sharex=True)
    a = axes[0]
    _shade_steps(a, t, phase)
    a.fill_between(
        t,
        c("region_lo_x"),
        c("region_hi_x"),
        color="tab:green",
        alpha=0.15,
        label="support region (model, x)",
    )
    a.plot(t, c("cop_x"), lw=0.8, label="measured CoP x")
    a.plot(t, c("zmp_static_x"), lw=1.0, label="static ZMP x (model)")
    a.plot(t, c("zmp_desired_x"), "--", lw=0.8, label="desired ZMP x")
    a.set_ylabel("x [m]")
    a.legend(fontsize=7, loc="best")
    a.set_title("(a) centre of pressure and ZMP in x", fontsize=9)
    a = axes[1]
    _shade_steps(a, t, phase)
    a.plot(t, c("cop_y"), lw=0.8, label="measured CoP y")
    a.plot(t, c("cop_margin"), lw=0.8, label="CoP margin in the support polygon")
    a.axhline(0.0, color="k", lw=0.5)
    a.set_ylabel("[m]")
    a.legend(fontsize=7, loc="best")
    a.set_title("(b) lateral CoP (lean with J1/J8) and its margin", fontsize=9)
    a = axes[2]
    _shade_steps(a, t, phase)
    a.plot(t, c("push_x"), lw=1.2, label="operator push x (applied)")
    a.plot(t, c("f_x"), lw=0.8, label="bar force x (F/T, world, tared)")
    a.set_ylabel("[N]")
    a.legend(fontsize=7, loc="best")
    a.set_title("(c) bar force", fontsize=9)
    a = axes[3]
    _shade_steps(a, t, phase)
    a.plot(t, c("re_x"), lw=1.0, label="tip (controller)")
    a.plot(t, c("tip_true_x"), lw=0.8, label="tip (measured)")
    a.plot(t, c("rs_x"), lw=1.0, label="shoulder (controller)")
    a.set_ylabel("x [m]")
    a.legend(fontsize=7, loc="best")
    a.set_title("(d) arm tip and shoulder", fontsize=9)
    a = axes[4]
    _shade_steps(a, t, phase)
    a.plot(t, c("trunk_tilt_deg"), lw=0.9)
    a.set_ylabel("[deg]")
    a.set_xlabel("t [s]")
    a.set_title("(e) trunk tilt (shaded: step motion)", fontsize=9)
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = out / "session.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return [path]
