"""The safety stage between the controller and the bus (robot_runtime.safety)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_runtime.description import RobotDescription
from robot_runtime.safety import SafetyLimits, SafetyStage

NAMES = ("a", "b", "c")
LOWER = np.array([-1.0, -2.0, 0.0])
UPPER = np.array([1.0, 2.0, 3.0])
VEL = np.array([1.0, 2.0, 0.5])
DT = 0.01


def limits() -> SafetyLimits:
    return SafetyLimits(NAMES, LOWER.copy(), UPPER.copy(), VEL.copy())


def stage_at(measured: list[float]) -> SafetyStage:
    stage = SafetyStage(limits())
    stage.resync(np.array(measured))
    return stage


def test_apply_before_resync_raises() -> None:
    stage = SafetyStage(limits())
    with pytest.raises(RuntimeError, match="resync"):
        stage.apply(np.zeros(3), DT)


def test_within_limits_passes_unchanged() -> None:
    stage = stage_at([0.0, 0.0, 1.0])
    goal = np.array([0.005, -0.01, 1.004])
    np.testing.assert_array_equal(stage.apply(goal, DT), goal)
    assert stage.counters.clamped_limit == 0
    assert stage.counters.clamped_step == 0
    assert stage.counters.refused_nonfinite == 0
    assert not stage.limited_last_tick
    np.testing.assert_array_equal(stage.last_sent, goal)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_command_refused_whole_and_last_held(bad: float) -> None:
    stage = stage_at([0.0, 0.0, 1.0])
    held = stage.apply(np.array([0.005, 0.01, 1.0]), DT).copy()
    request = np.array([0.0, bad, 1.001])  # the finite entries are refused too
    sent = stage.apply(request, DT)
    np.testing.assert_array_equal(sent, held)
    np.testing.assert_array_equal(stage.last_sent, held)
    assert stage.counters.refused_nonfinite == 1
    assert stage.limited_last_tick
    stage.apply(request, DT)
    assert stage.counters.refused_nonfinite == 2
    # A finite command afterwards is honoured again, from the held one.
    np.testing.assert_allclose(stage.apply(held + 0.001, DT), held + 0.001)
    assert not stage.limited_last_tick


def test_clamped_to_joint_limits() -> None:
    stage = stage_at([0.9, -1.9, 2.9])
    sent = stage.apply(np.array([5.0, -5.0, 2.95]), 10.0)  # long dt: only the limits act
    np.testing.assert_array_equal(sent, [1.0, -2.0, 2.95])
    assert stage.counters.clamped_limit == 2
    assert stage.counters.clamped_step == 0
    assert stage.limited_last_tick


def test_resync_brings_positions_inside_the_limits() -> None:
    stage = stage_at([1.5, -3.0, 1.0])
    np.testing.assert_array_equal(stage.last_sent, [1.0, -2.0, 1.0])


def test_step_limit_is_max_velocity_times_dt() -> None:
    stage = stage_at([0.0, 0.0, 1.0])
    sent = stage.apply(np.array([0.5, -0.5, 2.0]), DT)
    np.testing.assert_allclose(sent, [0.0 + VEL[0] * DT, 0.0 - VEL[1] * DT, 1.0 + VEL[2] * DT])
    assert stage.counters.clamped_step == 3
    assert stage.counters.clamped_limit == 0
    # The step scales with the measured period.
    sent = stage.apply(np.array([0.5, -0.5, 2.0]), 2 * DT)
    np.testing.assert_allclose(sent, [3 * VEL[0] * DT, -3 * VEL[1] * DT, 1.0 + 3 * VEL[2] * DT])


def test_zero_dt_holds() -> None:
    stage = stage_at([0.0, 0.0, 1.0])
    np.testing.assert_array_equal(stage.apply(np.array([0.5, 0.5, 2.0]), 0.0), [0.0, 0.0, 1.0])


def test_far_target_after_resync_is_approached_at_the_step_limit() -> None:
    stage = stage_at([0.0, 0.0, 1.0])
    stage.apply(np.array([0.2, 0.2, 1.2]), 1.0)
    # A reconnect: the robot is measured elsewhere; the stage restarts from there.
    measured = np.array([-0.8, 1.5, 0.2])
    stage.resync(measured)
    target = np.array([0.9, -1.8, 2.8])
    previous = measured.copy()
    ticks = 0
    while not np.array_equal(previous, target):
        sent = stage.apply(target, DT)
        step = np.abs(sent - previous)
        assert np.all(step <= VEL * DT + 1e-12), "never a jump"
        # Every joint that has not arrived moves by exactly its step limit.
        moving = np.abs(target - previous) > VEL * DT
        np.testing.assert_allclose(step[moving], (VEL * DT)[moving])
        previous = sent.copy()
        ticks += 1
        assert ticks < 10_000
    expected = int(np.max(np.ceil(np.abs(target - measured) / (VEL * DT) - 1e-9)))
    assert abs(ticks - expected) <= 1


@pytest.mark.parametrize("dt", [-0.01, math.nan, math.inf])
def test_bad_dt_refused_and_nothing_changed(dt: float) -> None:
    stage = stage_at([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="dt"):
        stage.apply(np.array([0.5, 0.5, 2.0]), dt)
    np.testing.assert_array_equal(stage.last_sent, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(stage.apply(np.array([0.5, 0.5, 2.0]), DT), [0.01, 0.02, 1.005])


@pytest.mark.parametrize("request_", [np.array([0.5]), np.array(0.5), np.zeros(4)])
def test_wrong_length_never_broadcast(request_: np.ndarray) -> None:
    stage = stage_at([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="one per joint"):
        stage.apply(request_, DT)
    np.testing.assert_array_equal(stage.last_sent, [0.0, 0.0, 1.0])


def test_resync_refuses_non_finite_and_wrong_length() -> None:
    stage = stage_at([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="non-finite position of \\['b'\\]"):
        stage.resync(np.array([0.0, math.nan, 0.0]))
    with pytest.raises(ValueError, match="one per joint"):
        stage.resync(np.zeros(2))
    np.testing.assert_array_equal(stage.last_sent, [0.0, 0.0, 1.0])


def test_limits_are_checked() -> None:
    with pytest.raises(ValueError, match="b: lower_rad"):
        SafetyLimits(NAMES, LOWER, np.array([1.0, -3.0, 3.0]), VEL)
    with pytest.raises(ValueError, match="shape"):
        SafetyLimits(NAMES, LOWER, UPPER, np.ones(2))
    with pytest.raises(ValueError, match="max_velocity_radps"):
        SafetyLimits(NAMES, LOWER, UPPER, np.array([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="finite"):
        SafetyLimits(NAMES, LOWER, np.array([1.0, math.inf, 3.0]), VEL)


def test_limits_from_description(paper_description: RobotDescription) -> None:
    d = paper_description
    lim = SafetyLimits.from_description(d)
    assert lim.joint_names == d.joint_names
    np.testing.assert_array_equal(lim.lower_rad, [j.lower_rad for j in d.joints])
    np.testing.assert_array_equal(lim.upper_rad, [j.upper_rad for j in d.joints])
    np.testing.assert_array_equal(lim.max_velocity_radps, [j.max_velocity_radps for j in d.joints])
    one = SafetyLimits.from_description(d, max_velocity_radps=0.3)
    np.testing.assert_array_equal(one.max_velocity_radps, 0.3)


finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    start=st.lists(finite, min_size=3, max_size=3),
    requests=st.lists(
        st.lists(st.one_of(finite, st.just(math.nan), st.just(math.inf)), min_size=3, max_size=3),
        min_size=1,
        max_size=20,
    ),
    dt=st.floats(min_value=0.0, max_value=0.1),
)
def test_every_command_is_finite_inside_limits_and_within_a_step(
    start: list[float], requests: list[list[float]], dt: float
) -> None:
    stage = stage_at(start)
    previous = stage.last_sent.copy()
    for request in requests:
        sent = stage.apply(np.array(request), dt)
        assert np.all(np.isfinite(sent))
        assert np.all(sent >= LOWER) and np.all(sent <= UPPER)
        assert np.all(np.abs(sent - previous) <= VEL * dt + 1e-12)
        previous = sent.copy()
