"""The paper's controller (Eqs. 1-8 and the step), driven tick by tick.

Every check is a property of the control law (a gradient, a rest point, an impedance's steady
state, a continuity, a direction), not a number recorded from a run.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from robot_runtime import runner
from robot_runtime.control.paper import (
    DOUBLE_SUPPORT,
    PHASE_I,
    PHASE_II,
    PHASE_III,
    PaperController,
    ramp,
)
from robot_runtime.control.params import RAMPS, ControllerParams
from robot_runtime.description import RobotDescription
from robot_runtime.errors import ControlError
from robot_runtime.model.sagittal import Pose, SagittalModel
from robot_runtime.scenario import load_scenario

DT = 1e-3
SETTINGS = settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@dataclass
class Run:
    """Outputs of a driven run, one entry per tick (world frame)."""

    t: list[float] = field(default_factory=list)
    re_x: list[float] = field(default_factory=list)
    re_z: list[float] = field(default_factory=list)
    red_x: list[float] = field(default_factory=list)
    rs_x: list[float] = field(default_factory=list)
    rs_z: list[float] = field(default_factory=list)
    xz: list[float] = field(default_factory=list)
    phase: list[int] = field(default_factory=list)

    def a(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name), dtype=float)


def drive(
    ctrl: PaperController,
    duration: float,
    tip_velocity: float = 0.0,
    force: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Run:
    """Run ``ctrl`` like the runner does: desired tip from the initial tip at ``tip_velocity``
    (m/s, x), constant ``force`` on the tip, f_d = 0."""
    red0x = ctrl.re[0] + ctrl.anchor_x
    red0z = ctrl.re[1]
    run = Run()
    for k in range(round(duration / DT)):
        t = k * DT
        o = ctrl.update(t, DT, *force, red0x + tip_velocity * t, red0z, tip_velocity, 0.0, 0, 0)
        run.t.append(t)
        run.re_x.append(o.re_x)
        run.re_z.append(o.re_z)
        run.red_x.append(o.red_x)
        run.rs_x.append(o.rs_x)
        run.rs_z.append(o.rs_z)
        run.xz.append(o.xz)
        run.phase.append(o.phase)
    return run


def hull_centre(m: SagittalModel, xa: float, xb: float) -> float:
    lo = min(xa, xb) - m.ankle_from_heel
    hi = max(xa, xb) - m.ankle_from_heel + m.foot_length
    return 0.5 * (lo + hi)


def stance_case(
    m: SagittalModel, params: ControllerParams, offset: tuple[float, float]
) -> tuple[PaperController, float, float, float, float, float, float]:
    """The controller in its initial double support, with ``(xa0, xa1, xzd, mid, xe, ze)``
    (m, stance frame) for a tip ``offset`` (m) from the ankles' midpoint at shoulder height."""
    ctrl = PaperController(m, params)
    xa0, xa1 = ctrl.feet
    mid = 0.5 * (xa0 + xa1)
    xe, ze = mid + offset[0], params.shoulder_height + offset[1]
    return ctrl, xa0, xa1, hull_centre(m, xa0, xa1), mid, xe, ze


# shoulder (x, z) in the stance frame, tip offset, force
shoulders = st.tuples(st.floats(-0.35, 0.15), st.floats(1.28, 1.42))
offsets = st.tuples(st.floats(0.6, 0.95), st.floats(-0.2, 0.2))
forces = st.tuples(st.floats(-60.0, 60.0), st.floats(-60.0, 60.0), st.floats(-10.0, 10.0))


def reachable_offset(m: SagittalModel, offset: tuple[float, float]) -> None:
    assume(m.arm_reach[0] + 1e-3 < math.hypot(*offset) < m.arm_reach[1] - 1e-3)


# --------------------------------------------------------------------------- U and its gradient
@SETTINGS
@given(
    shoulder=shoulders,
    offset=offsets,
    force=forces,
    xzd=st.floats(-0.4, 0.1),
    convention=st.sampled_from(["eq7", "eq4"]),
)
def test_gradient_of_u_matches_finite_differences(
    paper_model: SagittalModel,
    paper_params: ControllerParams,
    shoulder: tuple[float, float],
    offset: tuple[float, float],
    force: tuple[float, float, float],
    xzd: float,
    convention: str,
) -> None:
    reachable_offset(paper_model, offset)
    ctrl = PaperController(paper_model, paper_params.with_overrides(uz_convention=convention))
    xa0, xa1 = ctrl.feet
    mid = 0.5 * (xa0 + xa1)
    xs, zs = shoulder
    xe, ze = xs + offset[0], zs + offset[1]
    pose = Pose()

    def u(x: float, z: float) -> float:
        return ctrl.u_and_gradient(x, z, xa0, xa1, xzd, mid, xe, ze, *force, pose)[0]

    res = ctrl.u_and_gradient(xs, zs, xa0, xa1, xzd, mid, xe, ze, *force, pose)
    total, ua, uz, ub, gx, gz = res[:6]
    assert total == pytest.approx(ua + uz + ub)
    assert ua >= 0.0 and uz >= 0.0 and ub >= 0.0
    h = 1e-6
    fd_x = (u(xs + h, zs) - u(xs - h, zs)) / (2 * h)
    fd_z = (u(xs, zs + h) - u(xs, zs - h)) / (2 * h)
    assert gx == pytest.approx(fd_x, rel=1e-5, abs=1e-5)
    assert gz == pytest.approx(fd_z, rel=1e-5, abs=1e-5)


def test_uz_weight_follows_convention(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    """C3: ``eq7`` is U_z = k_z/2 e², ``eq4`` is U_z = k_z e² (Eq. 4 as printed)."""
    pose = Pose()
    args = (-0.2, 1.36, 0.0, -0.3, -0.1, -0.15, 0.6, 1.36, 0.0, 0.0, 0.0, pose)
    for convention, factor in (("eq7", 0.5), ("eq4", 1.0)):
        ctrl = PaperController(paper_model, paper_params.with_overrides(uz_convention=convention))
        uz = ctrl.u_and_gradient(*args)[2]
        assert uz == pytest.approx(factor * paper_params.k_z * (pose.xz - (-0.1)) ** 2)


# --------------------------------------------------------------------------- r_sd
@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(offset=offsets, force=forces, seed=st.integers(0, 2**32 - 1))
def test_minimise_finds_a_local_minimum(
    paper_model: SagittalModel,
    paper_params: ControllerParams,
    offset: tuple[float, float],
    force: tuple[float, float, float],
    seed: int,
) -> None:
    reachable_offset(paper_model, offset)
    ctrl, xa0, xa1, xzd, mid, xe, ze = stance_case(paper_model, paper_params, offset)
    _, xs, zs = ctrl.minimise(mid, 1.36, xa0, xa1, xzd, mid, xe, ze, *force, iterations=100)
    # the minimiser stops at the edge of the reachable set; this test is about interior optima
    m = paper_model
    hz = zs - m.shoulder_from_hip
    assume(math.hypot(xe - xs, ze - zs) < m.arm_reach[1] - 0.02)
    assume(all(math.hypot(xs - xa, hz) < m.leg_reach[1] - 0.02 for xa in (xa0, xa1)))
    pose = Pose()
    u0, _, _, _, gx, gz = ctrl.u_and_gradient(xs, zs, xa0, xa1, xzd, mid, xe, ze, *force, pose)[:6]
    assert math.hypot(gx, gz) < 1e-6
    rng = np.random.default_rng(seed)
    for _ in range(50):
        r = rng.uniform(1e-3, 1e-2)
        a = rng.uniform(0.0, 2.0 * math.pi)
        u = ctrl.u_and_gradient(
            xs + r * math.cos(a), zs + r * math.sin(a), xa0, xa1, xzd, mid, xe, ze, *force, pose
        )[0]
        assert u >= u0


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(offset=offsets, force=forces, iterations=st.integers(1, 40))
def test_minimise_never_raises_u(
    paper_model: SagittalModel,
    paper_params: ControllerParams,
    offset: tuple[float, float],
    force: tuple[float, float, float],
    iterations: int,
) -> None:
    """One more iteration never gives a higher U, the edge of the reach included."""
    reachable_offset(paper_model, offset)
    ctrl, xa0, xa1, xzd, mid, xe, ze = stance_case(paper_model, paper_params, offset)
    args = (xa0, xa1, xzd, mid, xe, ze, *force)
    u_k = ctrl.minimise(mid, 1.36, *args, iterations=iterations)[0]
    u_next = ctrl.minimise(mid, 1.36, *args, iterations=iterations + 1)[0]
    assert u_next <= u_k


def test_minimise_at_the_edge_of_reach_does_not_cycle(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    """Found by the property test above: a tip 0.95 m out, pulled by 41 N, puts the optimum at
    the edge of the arm's reach, where U bends sharply.  Undamped Gauss-Newton steps there
    overshot into a cycle: after 7 iterations U was 7.75, after 8 it was 13.7 (the shoulder
    7 cm away), so U_m of Eq. 8 jumped from tick to tick."""
    ctrl, xa0, xa1, xzd, mid, xe, ze = stance_case(paper_model, paper_params, (0.95, 0.0065))
    us, xs = [], []
    for k in range(1, 60):
        u, x, _ = ctrl.minimise(mid, 1.36, xa0, xa1, xzd, mid, xe, ze, 41.0, 2.0, 3.0, k)
        us.append(u)
        xs.append(x)
    assert all(b <= a for a, b in itertools.pairwise(us))
    assert max(us[10:]) - min(us) < 0.01  # settled near the optimum (7.7427)
    assert max(xs[10:]) - min(xs[10:]) < 0.003  # no jumps of the shoulder (m)


def test_eq7_alone_converges_to_r_sd(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    """Integrating Eq. 7 with the tip held (Eq. 1, desired tip = tip, no velocity, no force,
    no stepping) brings the shoulder from a displaced start to the minimiser of U."""
    params = paper_params.with_overrides(step_directions="none")
    tip = (0.45, 1.30)
    ctrl = PaperController(paper_model, params, tip_start=tip)
    xa0, xa1 = ctrl.feet
    mid = 0.5 * (xa0 + xa1)
    _, xsd, zsd = ctrl.minimise(
        mid, 1.36, xa0, xa1, hull_centre(paper_model, xa0, xa1), mid, *tip, 0, 0, 0, 100
    )
    ctrl.rs[0] += 0.06  # displace the shoulder, at rest
    ctrl.rs[1] -= 0.04
    start = math.hypot(ctrl.rs[0] - xsd, ctrl.rs[1] - zsd)
    for k in range(10000):
        ctrl.update(k * DT, DT, 0, 0, 0, tip[0], tip[1], 0, 0, 0, 0)
    assert start > 0.05
    assert not ctrl.steps
    assert math.hypot(ctrl.rs[0] - xsd, ctrl.rs[1] - zsd) < 1e-4
    assert math.hypot(ctrl.vs[0], ctrl.vs[1]) < 1e-3
    assert ctrl.re == pytest.approx(list(tip), abs=1e-12)  # the tip stayed where it was asked


@pytest.mark.parametrize("convention", ["eq7", "eq4"])
def test_initial_shoulder_is_at_rest_at_r_sd(
    paper_model: SagittalModel, paper_params: ControllerParams, convention: str
) -> None:
    """C13: the robot starts at rest at the optimum of U for its initial tip."""
    ctrl = PaperController(paper_model, paper_params.with_overrides(uz_convention=convention))
    xa0, xa1 = ctrl.feet
    mid = 0.5 * (xa0 + xa1)
    pose = Pose()
    xs, zs = ctrl.rs
    xe, ze = ctrl.re
    res = ctrl.u_and_gradient(
        xs, zs, xa0, xa1, hull_centre(paper_model, xa0, xa1), mid, xe, ze, 0, 0, 0, pose
    )
    # at the optimum dU/dr_s = 0; a 2e-4 m offset gives ~0.05 N with these gains
    assert math.hypot(res[4], res[5]) < 1e-6


def test_uz_convention_changes_r_sd(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    """Eq. 4's U_z weighs stability twice: same inputs, different r_sd, with the ZMP closer to
    the desired one."""
    results = {}
    for convention in ("eq7", "eq4"):
        ctrl = PaperController(paper_model, paper_params.with_overrides(uz_convention=convention))
        xa0, xa1 = ctrl.feet
        mid = 0.5 * (xa0 + xa1)
        xzd = hull_centre(paper_model, xa0, xa1)
        args = (xa0, xa1, xzd, mid, 0.75, 1.2, 30.0, -20.0, 5.0)
        _, xs, zs = ctrl.minimise(mid, 1.36, *args, iterations=100)
        pose = Pose()
        ctrl.u_and_gradient(xs, zs, *args, pose)
        results[convention] = (xs, zs, abs(pose.xz - xzd))
    (x7, z7, e7), (x4, z4, e4) = results["eq7"], results["eq4"]
    assert math.hypot(x7 - x4, z7 - z4) > 1e-3
    assert e4 < e7


# --------------------------------------------------------------------------- ramps
@pytest.mark.parametrize("shape", RAMPS)
def test_ramp_endpoints(shape: str) -> None:
    assert ramp(shape, 0.0) == 0.0
    assert ramp(shape, 1.0) == 1.0
    assert ramp(shape, -0.5) == 0.0
    assert ramp(shape, 1.5) == 1.0
    assert ramp(shape, 0.5) == pytest.approx(0.5)


@settings(max_examples=200, deadline=None)
@given(shape=st.sampled_from(RAMPS), a=st.floats(0.0, 1.0), b=st.floats(0.0, 1.0))
def test_ramp_monotone_and_symmetric(shape: str, a: float, b: float) -> None:
    lo, hi = min(a, b), max(a, b)
    # within rounding: the quintic's Horner form overshoots 1 by ~1e-15 just below s = 1
    ulps = 1e-12
    assert -ulps <= ramp(shape, lo) <= ramp(shape, hi) + ulps
    assert ramp(shape, hi) <= 1.0 + ulps
    assert ramp(shape, 1.0 - a) == pytest.approx(1.0 - ramp(shape, a), abs=1e-12)


@pytest.mark.parametrize("shape", ["cosine", "quintic"])
def test_smooth_ramps_start_and_end_at_rest(shape: str) -> None:
    """C8: no velocity step at the ends of the desired-ZMP moves."""
    h = 1e-4
    assert ramp(shape, h) / h < 1e-3
    assert (1.0 - ramp(shape, 1.0 - h)) / h < 1e-3
    assert ramp("linear", h) / h == pytest.approx(1.0)


# --------------------------------------------------------------------------- the arm
@pytest.mark.parametrize("fx", [0.4, -0.4])
def test_eq2_admittance_velocity_is_force_over_damping(
    paper_model: SagittalModel, paper_params: ControllerParams, fx: float
) -> None:
    params = paper_params.with_overrides(arm_law="eq2")
    run = drive(PaperController(paper_model, params), 6.0, force=(fx, 0.0, 0.0))
    t, x = run.a("t"), run.a("re_x")
    window = t >= 2.0  # ~18 time constants m_e/d_e after the force starts
    slope = np.polyfit(t[window], x[window], 1)[0]
    assert slope == pytest.approx(fx / params.d_e[0], rel=0.01)
    # constant velocity: the tip's speed over each 1 s of the window is the same
    v = np.diff(x[window][::1000]) / 1.0
    assert np.all(np.abs(v - fx / params.d_e[0]) < 0.01 * abs(fx / params.d_e[0]))
    assert np.abs(run.a("re_z") - run.re_z[0]).max() < 1e-12  # no vertical force, no motion


def test_eq1_tracks_moving_desired_tip(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    ctrl = PaperController(paper_model, paper_params)
    run = drive(ctrl, 10.0, tip_velocity=0.05)
    t = run.a("t")
    err = np.hypot(run.a("re_x") - run.a("red_x"), run.a("re_z") - run.re_z[0])
    assert err[t >= 3.0].max() < 1e-3
    assert err[t < 1.0].max() > 1e-3  # the tip starts at rest: there is a transient to damp
    assert run.re_x[-1] - run.re_x[0] == pytest.approx(0.05 * t[-1], abs=1e-3)
    assert ctrl.steps  # it had to step to follow the tip


# --------------------------------------------------------------------------- stepping
def test_reanchoring_keeps_world_outputs_continuous(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    ctrl = PaperController(paper_model, paper_params)
    run = drive(ctrl, 8.0, tip_velocity=0.05)
    done = [s for s in ctrl.steps if math.isfinite(s.end_s)]
    assert done, "no step completed: the test exercises no re-anchoring"
    for name in ("re_x", "re_z", "red_x", "rs_x", "rs_z", "xz"):
        jumps = np.abs(np.diff(run.a(name)))
        assert jumps.max() < 1e-3, name
    ratio = ctrl.anchor_x / paper_params.step_length
    assert ratio == pytest.approx(round(ratio), abs=1e-9)
    assert round(ratio) == len(done)  # the fore ankle advanced one step length per step
    # the stance frame's origin is the fore ankle
    assert max(ctrl.feet) == 0.0


def test_step_phases_follow_the_timing(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    ctrl = PaperController(paper_model, paper_params)
    run = drive(ctrl, 8.0, tip_velocity=0.05)
    step = ctrl.steps[0]
    t, phase = run.a("t"), run.a("phase")
    p = paper_params
    inside = (t > step.start_s + 1e-9) & (t < step.end_s - 1e-9)
    for lo, hi, want in (
        (0.0, p.phase_i_time, PHASE_I),
        (p.phase_i_time, p.phase_i_time + p.single_support_time, PHASE_II),
        (p.phase_i_time + p.single_support_time, p.step_time, PHASE_III),
    ):
        sel = inside & (t - step.start_s > lo + 2e-3) & (t - step.start_s < hi - 2e-3)
        assert sel.any() and np.all(phase[sel] == want)
    assert step.end_s - step.start_s == pytest.approx(p.step_time, abs=1.5 * DT)
    assert np.all(phase[t > step.end_s + 1e-9][:100] == DOUBLE_SUPPORT)


def test_standing_never_steps_and_does_not_drift(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    ctrl = PaperController(paper_model, paper_params)
    run = drive(ctrl, 20.0)
    assert not ctrl.steps
    assert np.all(run.a("phase") == DOUBLE_SUPPORT)
    drift = np.hypot(run.a("rs_x") - run.rs_x[0], run.a("rs_z") - run.rs_z[0]).max()
    assert drift < 1e-6, f"the shoulder drifted {drift:.3g} m while standing"


def test_standing_from_given_tip_does_not_drift(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    ctrl = PaperController(paper_model, paper_params, tip_start=(0.5, 1.38))
    run = drive(ctrl, 20.0)
    assert not ctrl.steps
    drift = np.hypot(run.a("rs_x") - run.rs_x[0], run.a("rs_z") - run.rs_z[0]).max()
    assert drift < 1e-6


@pytest.mark.parametrize("direction", [+1, -1])
def test_constant_pull_steps_in_its_direction(
    paper_model: SagittalModel, paper_params: ControllerParams, direction: int
) -> None:
    params = paper_params.with_overrides(arm_law="eq2")
    ctrl = PaperController(paper_model, params)
    run = drive(ctrl, 30.0, force=(0.4 * direction, 0.0, 0.0))
    assert len(ctrl.steps) >= 2
    assert all(s.direction == direction for s in ctrl.steps)
    # the body keeps up with the tip: the shoulder moved with it, within one step length
    moved_tip = run.re_x[-1] - run.re_x[0]
    moved_shoulder = run.rs_x[-1] - run.rs_x[0]
    assert moved_tip * direction > 1.0
    assert abs(moved_shoulder - moved_tip) < params.step_length


@pytest.mark.parametrize(
    ("directions", "velocity", "allowed"),
    [("none", 0.05, set()), ("forward", -0.05, {+1}), ("backward", 0.05, {-1})],
)
def test_step_directions_restrict_steps(
    paper_description: RobotDescription,
    paper_params: ControllerParams,
    directions: str,
    velocity: float,
    allowed: set[int],
) -> None:
    """A task that needs steps the option forbids: those steps are never taken."""
    base = load_scenario("paper" if velocity > 0 else "paper_backward").with_duration(5.0)
    free = runner.run_scenario(paper_description, paper_params, base)
    assert {s.direction for s in free.steps} == {1 if velocity > 0 else -1}  # it would step
    result = runner.run_scenario(
        paper_description, paper_params.with_overrides(step_directions=directions), base
    )
    assert result.fault is None
    assert {s.direction for s in result.steps} <= allowed
    if not allowed:
        assert not result.steps
        assert np.all(result.column("phase") == DOUBLE_SUPPORT)
        assert np.all(result.column("step_count") == 0)


def test_runs_are_deterministic(
    paper_description: RobotDescription, paper_params: ControllerParams
) -> None:
    scenario = load_scenario("paper").with_duration(15.0)
    a = runner.run_scenario(paper_description, paper_params, scenario)
    b = runner.run_scenario(paper_description, paper_params, scenario)
    keep = [i for i, c in enumerate(runner.TRACE_COLUMNS) if c != "tick_us"]
    assert a.trace.shape == b.trace.shape == (15000, len(runner.TRACE_COLUMNS))
    assert np.array_equal(a.trace[:, keep], b.trace[:, keep], equal_nan=True)
    assert [(s.start_s, s.end_s, s.direction, s.landing_x_m) for s in a.steps] == [
        (s.start_s, s.end_s, s.direction, s.landing_x_m) for s in b.steps
    ]
    assert len(a.steps) >= 2


# --------------------------------------------------------------------------- bad inputs
UPDATE_ARGS = ("fx", "fz", "my", "red_x", "red_z", "ved_x", "ved_z", "fdx", "fdz")


@pytest.mark.parametrize("index", range(len(UPDATE_ARGS)), ids=UPDATE_ARGS)
def test_non_finite_update_input_raises(
    paper_model: SagittalModel, paper_params: ControllerParams, index: int
) -> None:
    """update() documents ControlError for an input that is not finite; a NaN must not get
    into the controller's state."""
    ctrl = PaperController(paper_model, paper_params)
    args: list[float] = [0.0, 0.0, 0.0, ctrl.re[0], ctrl.re[1], 0.0, 0.0, 0.0, 0.0]
    args[index] = math.nan
    with pytest.raises(ControlError):
        ctrl.update(0.0, DT, *args)


def test_lifting_force_raises_in_update(
    paper_model: SagittalModel, paper_params: ControllerParams
) -> None:
    ctrl = PaperController(paper_model, paper_params)
    fz = 1.05 * paper_model.total_mass * paper_model.g
    with pytest.raises(ControlError, match="lifts"):
        ctrl.update(0.0, DT, 0.0, fz, 0.0, ctrl.re[0], ctrl.re[1], 0, 0, 0, 0)
