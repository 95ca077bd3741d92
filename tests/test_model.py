"""Property tests of the sagittal model: static ZMP, inverse/forward kinematics, gradient,
manipulability, centre of mass, the ZMP including inertial forces, and refusals.

Poses are drawn around the nominal stance of the paper humanoid (ankles at x = 0 and x = -0.3,
on the ground); every check recomputes the physics by an independent route (forward kinematics,
3-D cross products, finite differences) rather than comparing with recorded numbers.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, currently_in_test_context, given, settings
from hypothesis import strategies as st

from robot_runtime.description import RobotDescription
from robot_runtime.errors import ControlError, UnreachablePoseError
from robot_runtime.model import sagittal
from robot_runtime.model.kinematics import LinkState, forward_kinematics, link_states
from robot_runtime.model.sagittal import Pose, SagittalModel, evaluate
from robot_runtime.model.zmp import static_zmp_moment, zmp_from_links

A0 = (0.0, 0.0)  # fore ankle
A1 = (-0.3, 0.0)  # hinder ankle

SETTINGS = settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@pytest.fixture(scope="module")
def massive_model(paper_description: RobotDescription) -> SagittalModel:
    """The paper humanoid with every link massive and off-centre CoMs (the paper's forearm and
    feet are massless, which would leave those terms of the model untested)."""
    d = paper_description
    link = dataclasses.replace
    return SagittalModel.from_description(
        dataclasses.replace(
            d,
            trunk=link(d.trunk, com_m=0.25),
            thigh=link(d.thigh, com_m=0.2),
            shank=link(d.shank, com_m=0.3),
            upper_arm=link(d.upper_arm, com_m=0.2),
            forearm=link(d.forearm, mass_kg=2.5, com_m=0.4, inertia_kgm2=(0.07, 0.07, 0.0)),
            foot=dataclasses.replace(
                d.foot, mass_kg=1.5, com_from_ankle_m=(0.04, 0.03), inertia_kgm2=(0.0, 0.02, 0.0)
            ),
        )
    )


@pytest.fixture(params=["paper", "massive"])
def model(
    request: pytest.FixtureRequest, paper_model: SagittalModel, massive_model: SagittalModel
) -> SagittalModel:
    return paper_model if request.param == "paper" else massive_model


# shoulder (x, z), tip offset from the shoulder (dx, dz)
shoulders = st.tuples(st.floats(-0.35, 0.2), st.floats(1.25, 1.45))
offsets = st.tuples(st.floats(0.6, 0.95), st.floats(-0.25, 0.25))
forces = st.tuples(st.floats(-100.0, 100.0), st.floats(-100.0, 100.0), st.floats(-20.0, 20.0))


def solve(
    m: SagittalModel,
    shoulder: tuple[float, float],
    offset: tuple[float, float],
    force: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Pose:
    xs, zs = shoulder
    xe, ze = xs + offset[0], zs + offset[1]
    lo, hi = m.arm_reach
    reachable = lo + 1e-3 < math.hypot(offset[0], offset[1]) < hi - 1e-3
    if currently_in_test_context():
        assume(reachable)
    assert reachable
    pose = Pose()
    evaluate(m, pose, xs, zs, xe, ze, A0[0], A0[1], A1[0], A1[1], *force)
    return pose


def links_of(m: SagittalModel, pose: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Masses and CoMs of every link, by forward kinematics from the pose's joint angles."""
    q = np.asarray(pose.joint_angles())
    links = link_states(m, np.asarray(pose.hx), np.asarray(pose.hz), q)
    masses = np.array([lk.mass for lk in links])
    assert masses.sum() == pytest.approx(m.total_mass, rel=1e-12)
    return masses, np.array([float(lk.x) for lk in links]), np.array([float(lk.z) for lk in links])


# --------------------------------------------------------------------------- static ZMP
@SETTINGS
@given(shoulder=shoulders, offset=offsets, force=forces)
def test_static_zmp_balances_moments(
    model: SagittalModel,
    shoulder: tuple[float, float],
    offset: tuple[float, float],
    force: tuple[float, float, float],
) -> None:
    pose = solve(model, shoulder, offset, force)
    masses, cx, cz = links_of(model, pose)
    weight = model.total_mass * model.g
    tip = (pose.tx, pose.tz)
    moment = static_zmp_moment(masses, cx, cz, model.g, tip, force, about_x=pose.xz)
    assert abs(moment) < 1e-9 * weight * 1.0
    # the check can fail: 1 cm off the ZMP the moment is the vertical load times 1 cm
    off = static_zmp_moment(masses, cx, cz, model.g, tip, force, about_x=pose.xz + 0.01)
    assert off == pytest.approx(-(weight - force[1]) * 0.01, rel=1e-6)


def test_static_zmp_without_force_is_com_projection(paper_model: SagittalModel) -> None:
    pose = solve(paper_model, (-0.2, 1.36), (0.8, 0.0))
    assert pose.xz == pytest.approx(sagittal.com(paper_model, pose)[0], abs=1e-12)


def test_forward_push_moves_zmp_forward(paper_model: SagittalModel) -> None:
    """B1's sign checks: a forward push at a height moves the ZMP forward; a downward press
    on the tip pulls it toward the tip."""
    free = solve(paper_model, (-0.2, 1.36), (0.8, 0.0)).xz
    pushed = solve(paper_model, (-0.2, 1.36), (0.8, 0.0), (20.0, 0.0, 0.0)).xz
    pressed = solve(paper_model, (-0.2, 1.36), (0.8, 0.0), (0.0, -50.0, 0.0)).xz
    assert pushed - free == pytest.approx(1.36 * 20.0 / (paper_model.total_mass * 9.81))
    assert free < pressed < 0.6


# --------------------------------------------------------------------------- kinematics
@SETTINGS
@given(shoulder=shoulders, offset=offsets)
def test_ik_fk_round_trip(
    model: SagittalModel, shoulder: tuple[float, float], offset: tuple[float, float]
) -> None:
    pose = solve(model, shoulder, offset)
    q = np.asarray(pose.joint_angles())
    pts = forward_kinematics(model, np.asarray(pose.hx), np.asarray(pose.hz), q)
    pairs = [
        (pts.ankle[0], A0),
        (pts.ankle[1], A1),
        (pts.tip, (pose.tx, pose.tz)),
        (pts.shoulder, shoulder),
        (pts.knee[0], (pose.k0x, pose.k0z)),
        (pts.knee[1], (pose.k1x, pose.k1z)),
        (pts.elbow, (pose.ex, pose.ez)),
    ]
    for got, want in pairs:
        assert float(got[0]) == pytest.approx(want[0], abs=1e-9)
        assert float(got[1]) == pytest.approx(want[1], abs=1e-9)


@SETTINGS
@given(shoulder=shoulders, offset=offsets)
def test_link_lengths_and_branches(
    model: SagittalModel, shoulder: tuple[float, float], offset: tuple[float, float]
) -> None:
    """The IK keeps every link length, bends the knees forward and the elbow down, and the
    joint signs follow the description (knee flexion > 0, elbow flexion < 0)."""
    p = solve(model, shoulder, offset)
    for kx, kz, ax, az in ((p.k0x, p.k0z, p.a0x, p.a0z), (p.k1x, p.k1z, p.a1x, p.a1z)):
        assert math.hypot(p.hx - kx, p.hz - kz) == pytest.approx(model.l_thigh, abs=1e-12)
        assert math.hypot(kx - ax, kz - az) == pytest.approx(model.l_shank, abs=1e-12)
        # knee in front of the hip-ankle line
        assert (p.hx - ax) * (kz - az) - (p.hz - az) * (kx - ax) < 0.0
    assert math.hypot(p.ex - p.sx, p.ez - p.sz) == pytest.approx(model.l_upper, abs=1e-12)
    assert math.hypot(p.tx - p.ex, p.tz - p.ez) == pytest.approx(model.l_fore, abs=1e-12)
    # elbow below the shoulder-tip line
    assert (p.tx - p.sx) * (p.ez - p.sz) - (p.tz - p.sz) * (p.ex - p.sx) < 0.0
    q = p.joint_angles()
    assert q[1] > 0.0 and q[4] > 0.0
    assert q[7] < 0.0
    # feet flat: ankle pitch cancels the shank's
    assert q[0] + q[1] + q[2] == pytest.approx(0.0, abs=1e-12)
    assert q[3] + q[4] + q[5] == pytest.approx(0.0, abs=1e-12)


@SETTINGS
@given(shoulder=shoulders, offset=offsets, force=forces)
def test_gradient_matches_finite_differences(
    model: SagittalModel,
    shoulder: tuple[float, float],
    offset: tuple[float, float],
    force: tuple[float, float, float],
) -> None:
    pose = solve(model, shoulder, offset, force)
    xs, zs = shoulder
    xe, ze = pose.tx, pose.tz
    h = 1e-6
    scratch = Pose()

    def xz(x: float, z: float) -> float:
        return evaluate(model, scratch, x, z, xe, ze, *A0, *A1, *force)

    fd_x = (xz(xs + h, zs) - xz(xs - h, zs)) / (2 * h)
    fd_z = (xz(xs, zs + h) - xz(xs, zs - h)) / (2 * h)
    assert pose.dxz_dxs == pytest.approx(fd_x, rel=1e-5, abs=1e-7)
    assert pose.dxz_dzs == pytest.approx(fd_z, rel=1e-5, abs=1e-7)


@SETTINGS
@given(shoulder=shoulders, offset=offsets)
def test_manipulability_is_jacobian_determinant(
    model: SagittalModel, shoulder: tuple[float, float], offset: tuple[float, float]
) -> None:
    pose = solve(model, shoulder, offset)
    q0 = np.asarray(pose.joint_angles())
    h = 1e-6
    jac = np.zeros((2, 2))
    for col, joint in enumerate((6, 7)):
        tips = []
        for sign in (+1.0, -1.0):
            q = q0.copy()
            q[joint] += sign * h
            pts = forward_kinematics(model, np.asarray(pose.hx), np.asarray(pose.hz), q)
            tips.append(np.array([float(pts.tip[0]), float(pts.tip[1])]))
        jac[:, col] = (tips[0] - tips[1]) / (2 * h)
    w_max = model.l_upper * model.l_fore
    assert pose.sin_elbow == pytest.approx(abs(np.linalg.det(jac)) / w_max, abs=1e-7)
    assert 0.0 <= pose.sin_elbow <= 1.0


def test_manipulability_is_maximal_at_right_angled_elbow(paper_model: SagittalModel) -> None:
    reach = math.hypot(paper_model.l_upper, paper_model.l_fore)
    assert solve(paper_model, (-0.2, 1.36), (reach, 0.0)).sin_elbow == pytest.approx(1.0)
    assert solve(paper_model, (-0.2, 1.36), (0.6, 0.0)).sin_elbow < 0.9


@SETTINGS
@given(shoulder=shoulders, offset=offsets)
def test_com_matches_link_states(
    model: SagittalModel, shoulder: tuple[float, float], offset: tuple[float, float]
) -> None:
    pose = solve(model, shoulder, offset)
    masses, cx, cz = links_of(model, pose)
    x, z = sagittal.com(model, pose)
    assert x == pytest.approx(float(masses @ cx) / masses.sum(), abs=1e-12)
    assert z == pytest.approx(float(masses @ cz) / masses.sum(), abs=1e-12)


# --------------------------------------------------------------------------- refusals
def test_shoulder_too_high_is_unreachable(paper_model: SagittalModel) -> None:
    with pytest.raises(UnreachablePoseError) as info:
        evaluate(paper_model, Pose(), -0.15, 3.0, 0.65, 3.0, *A0, *A1, 0.0, 0.0, 0.0)
    msg = str(info.value)
    assert "unreachable" in msg
    assert info.value.chain in ("left leg", "right leg")
    assert info.value.chain in msg
    assert info.value.distance_m > info.value.reach_m[1]


def test_one_leg_too_far_names_that_leg(paper_model: SagittalModel) -> None:
    with pytest.raises(UnreachablePoseError) as info:
        evaluate(paper_model, Pose(), -0.15, 1.36, 0.65, 1.36, 0.0, 0.0, -1.5, 0.0, 0.0, 0.0, 0.0)
    assert info.value.chain == "right leg"
    assert "right leg" in str(info.value)


def test_tip_too_far_is_unreachable_arm(paper_model: SagittalModel) -> None:
    with pytest.raises(UnreachablePoseError) as info:
        evaluate(paper_model, Pose(), -0.15, 1.36, 1.5, 1.36, *A0, *A1, 0.0, 0.0, 0.0)
    assert info.value.chain == "arm"
    assert "arm" in str(info.value) and "unreachable" in str(info.value)


def test_shoulder_too_low_is_unreachable(paper_model: SagittalModel) -> None:
    """Hip almost on the ankle: closer than the legs can fold."""
    zs = paper_model.shoulder_from_hip + 0.02
    with pytest.raises(UnreachablePoseError) as info:
        evaluate(paper_model, Pose(), 0.0, zs, 0.8, zs, *A0, *A1, 0.0, 0.0, 0.0)
    assert info.value.distance_m < info.value.reach_m[0]


ARG_NAMES = ("xs", "zs", "xe", "ze", "a0x", "a0z", "a1x", "a1z", "fx", "fz", "my")


@pytest.mark.parametrize("bad", [math.nan, math.inf], ids=["nan", "inf"])
@pytest.mark.parametrize("index", range(len(ARG_NAMES)), ids=ARG_NAMES)
def test_non_finite_input_raises_never_returns_nan(
    paper_model: SagittalModel, index: int, bad: float
) -> None:
    """evaluate() documents ControlError for a NaN input: no pose and no ZMP out of it."""
    args = [-0.15, 1.36, 0.65, 1.36, *A0, *A1, 0.0, 0.0, 0.0]
    args[index] = bad
    pose = Pose()
    try:
        xz = evaluate(paper_model, pose, *args)
    except ControlError:
        return
    pytest.fail(f"{ARG_NAMES[index]} = {bad}: evaluate() returned x_z = {xz} instead of raising")


def test_nan_shoulder_raises_control_error(paper_model: SagittalModel) -> None:
    with pytest.raises(ControlError) as info:
        evaluate(paper_model, Pose(), math.nan, 1.36, 0.65, 1.36, *A0, *A1, 0.0, 0.0, 0.0)
    assert not isinstance(info.value, UnreachablePoseError)  # not a geometry problem


@pytest.mark.parametrize("factor", [1.0, 1.01, 3.0])
def test_lifting_force_raises(paper_model: SagittalModel, factor: float) -> None:
    fz = factor * paper_model.total_mass * paper_model.g
    with pytest.raises(ControlError, match="lifts"):
        evaluate(paper_model, Pose(), -0.15, 1.36, 0.65, 1.36, *A0, *A1, 0.0, fz, 0.0)


def test_large_upward_force_below_weight_is_accepted(paper_model: SagittalModel) -> None:
    fz = 0.9 * paper_model.total_mass * paper_model.g
    xz = evaluate(paper_model, Pose(), -0.15, 1.36, 0.65, 1.36, *A0, *A1, 0.0, fz, 0.0)
    assert math.isfinite(xz)


# --------------------------------------------------------------------------- ZMP over ticks
DT = 1e-3


def trajectory(
    m: SagittalModel, pose: Pose, hip_dx: np.ndarray
) -> tuple[list[LinkState], np.ndarray, np.ndarray]:
    """The evaluated pose's joints held fixed while the hip is translated by ``hip_dx``."""
    n = len(hip_dx)
    q = np.tile(np.asarray(pose.joint_angles()), (n, 1))
    hx = pose.hx + hip_dx
    hz = np.full(n, pose.hz)
    links = link_states(m, hx, hz, q)
    pts = forward_kinematics(m, hx, hz, q)
    return links, np.asarray(pts.tip[0]), np.asarray(pts.tip[1])


def zmp(
    m: SagittalModel,
    links: list[LinkState],
    tip_x: np.ndarray,
    tip_z: np.ndarray,
    force: tuple[float, float, float],
    inertial: bool,
) -> np.ndarray:
    n = len(tip_x)
    fx, fz, my = (np.full(n, f) for f in force)
    return zmp_from_links(links, DT, m.g, tip_x, tip_z, fx, fz, my, inertial=inertial)


@settings(
    max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(shoulder=shoulders, offset=offsets, force=forces)
def test_zmp_of_constant_pose_is_static_zmp(
    model: SagittalModel,
    shoulder: tuple[float, float],
    offset: tuple[float, float],
    force: tuple[float, float, float],
) -> None:
    pose = solve(model, shoulder, offset, force)
    links, tx, tz = trajectory(model, pose, np.zeros(50))
    for inertial in (False, True):
        got = zmp(model, links, tx, tz, force, inertial)
        np.testing.assert_allclose(got, pose.xz, rtol=0, atol=1e-9)


@settings(
    max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    shoulder=shoulders,
    offset=offsets,
    force=forces,
    velocity=st.floats(-0.5, 0.5),
)
def test_zmp_at_constant_velocity_is_static_zmp(
    model: SagittalModel,
    shoulder: tuple[float, float],
    offset: tuple[float, float],
    force: tuple[float, float, float],
    velocity: float,
) -> None:
    """A whole body translated at constant velocity has no inertial force: the ZMP with inertia
    is the static one, which itself moves with the body."""
    pose = solve(model, shoulder, offset, force)
    t = np.arange(200) * DT
    links, tx, tz = trajectory(model, pose, velocity * t)
    static = zmp(model, links, tx, tz, force, inertial=False)
    np.testing.assert_allclose(static, pose.xz + velocity * t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(zmp(model, links, tx, tz, force, True), static, rtol=0, atol=1e-8)


@pytest.mark.parametrize("fz", [0.0, -200.0, 300.0])
def test_zmp_with_sinusoidal_motion_has_inertial_shift(model: SagittalModel, fz: float) -> None:
    """Hip swaying as A sin(ωt) with the joints fixed: every link accelerates with the hip, so
    the ZMP moves by -M z_G ẍ / (M g - f_z), i.e. -(z_G/g) ẍ_G without a vertical force.
    Accelerating forward moves the ZMP backward."""
    force = (15.0, fz, 3.0)
    pose = solve(model, (-0.15, 1.36), (0.8, 0.05), force)
    amp, omega = 0.04, 2.0 * math.pi * 0.7
    t = np.arange(3000) * DT
    links, tx, tz = trajectory(model, pose, amp * np.sin(omega * t))
    static = zmp(model, links, tx, tz, force, inertial=False)
    dynamic = zmp(model, links, tx, tz, force, inertial=True)
    masses = np.array([lk.mass for lk in links])
    z_g = float(masses @ np.array([lk.z[0] for lk in links])) / masses.sum()
    acc = -amp * omega**2 * np.sin(omega * t)
    weight = model.total_mass * model.g
    expected = -model.total_mass * z_g * acc / (weight - fz)
    inner = slice(3, -3)  # numpy.gradient's one-sided ends are less accurate
    np.testing.assert_allclose((dynamic - static)[inner], expected[inner], rtol=0, atol=1e-5)
    if fz == 0.0:
        np.testing.assert_allclose(
            (dynamic - static)[inner], (-(z_g / model.g) * acc)[inner], rtol=0, atol=1e-5
        )
    forward = acc[inner] > 0.5 * amp * omega**2
    assert forward.any()
    assert np.all((dynamic - static)[inner][forward] < -0.005)
    # the shift is large enough to matter: several millimetres
    assert np.max(np.abs(dynamic - static)) > 0.02
