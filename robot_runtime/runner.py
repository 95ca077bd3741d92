"""Fixed-rate runner of the paper's controller on an ideal position-controlled body.

The body of the paper's simulation (section 4) follows its joint targets exactly, so the
measured joints are the commanded ones; the runner records one trace row per tick into a
preallocated array and catches every :class:`~robot_runtime.errors.ControlError` in one place,
ending the run in its safe state (the last valid command held) with the reason kept.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robot_runtime.clock import LockstepClock
from robot_runtime.control.paper import PaperController, StepRecord
from robot_runtime.control.params import ControllerParams
from robot_runtime.description import RobotDescription
from robot_runtime.errors import ControlError
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.scenario import Scenario

#: Columns of the per-tick trace, in order (units in ``docs/trace.md``).
TRACE_COLUMNS: tuple[str, ...] = (
    "t",
    "phase",
    "step_count",
    "support_leg",
    "re_x",
    "re_z",
    "red_x",
    "red_z",
    "rs_x",
    "rs_z",
    "rsd_x",
    "rsd_z",
    "rw_x",
    "rw_z",
    "foot0_x",
    "foot1_x",
    "zmp_static_x",
    "zmp_desired_x",
    "region_lo_x",
    "region_hi_x",
    "margin_static",
    "w_norm",
    "u_a",
    "u_z",
    "u_b",
    "u_m1",
    "u_m2_forward",
    "u_m2_backward",
    "f_x",
    "f_z",
    "m_y",
    "q0",
    "q1",
    "q2",
    "q3",
    "q4",
    "q5",
    "q6",
    "q7",
    "tick_us",
)
COLUMN = {name: i for i, name in enumerate(TRACE_COLUMNS)}


@dataclass(slots=True)
class RunResult:
    """What a run produced: the trace (``ticks x len(TRACE_COLUMNS)``, rows actually run), the
    steps, the fault that ended it early (``None`` when it ran to the end) and its wall time."""

    scenario: Scenario
    description: RobotDescription
    model: SagittalModel
    params: ControllerParams
    trace: NDArray[np.float64]
    steps: list[StepRecord]
    fault: str | None
    wall_s: float

    def column(self, name: str) -> NDArray[np.float64]:
        """One trace column by name."""
        col: NDArray[np.float64] = self.trace[:, COLUMN[name]]
        return col


def run_scenario(
    description: RobotDescription,
    params: ControllerParams,
    scenario: Scenario,
    progress: Callable[[float], None] | None = None,
) -> RunResult:
    """Run a scenario in lockstep and return its trace.

    Args:
        description: the robot.
        params: controller parameters (the scenario's ``arm_law`` already applied).
        scenario: what to run.
        progress: called with the fraction done, about every 5 % of the run.
    """
    model = SagittalModel.from_description(description)
    clock = LockstepClock(scenario.control_dt_s)
    ctrl = PaperController(model, params, tip_start=scenario.tip_start_m)
    n = scenario.ticks
    trace = np.full((n, len(TRACE_COLUMNS)), np.nan)
    red0x = ctrl.re[0] + ctrl.anchor_x
    red0z = ctrl.re[1]
    vx, vz = scenario.tip_velocity_mps
    force = scenario.force
    fdx, fdz = force.desired_n
    fault: str | None = None
    every = max(1, n // 20)
    perf = time.perf_counter_ns
    wall0 = time.perf_counter()
    k = 0
    for k in range(n):
        t = clock.time(k)
        dt = clock.period(k)
        fx, fz, my = force.at(t)
        t_ns = perf()
        try:
            o = ctrl.update(t, dt, fx, fz, my, red0x + vx * t, red0z + vz * t, vx, vz, fdx, fdz)
        except ControlError as exc:
            fault = f"t = {t:.3f} s: {exc}"
            break
        tick_us = (perf() - t_ns) * 1e-3
        q = o.joint_angles
        trace[k] = (
            t, o.phase, o.step_count, o.support_leg,
            o.re_x, o.re_z, o.red_x, o.red_z, o.rs_x, o.rs_z, o.rsd_x, o.rsd_z, o.rw_x, o.rw_z,
            o.feet_x[0], o.feet_x[1], o.xz, o.xzd, o.region_lo, o.region_hi, o.margin,
            o.w_norm, o.u_a, o.u_z, o.u_b, o.u_m1, o.u_m2_forward, o.u_m2_backward,
            fx, fz, my, q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7], tick_us,
        )  # fmt: skip
        if progress is not None and k % every == 0:
            progress(k / n)
    else:
        k = n
    wall = time.perf_counter() - wall0
    if params.arm_law == "eq2":
        trace[:k, COLUMN["red_x"]] = math.nan
        trace[:k, COLUMN["red_z"]] = math.nan
    return RunResult(scenario, description, model, params, trace[:k], list(ctrl.steps), fault, wall)
