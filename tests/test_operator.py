"""The scripted operator (sim_backend.operator): profiles, determinism, envelope, validation."""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_runtime.config import Table
from robot_runtime.errors import ConfigError
from sim_backend.operator import OperatorProfile, parse_operator, random_profile
from sim_backend.world import SimWorld


def table(**values: Any) -> Table:
    return Table(dict(values), "scenario.toml", "operator")


def fx(p: OperatorProfile, t: float) -> float:
    return p.force_at(t)[0]


def sampled(p: OperatorProfile, t0: float, t1: float, dt: float = 0.001) -> np.ndarray:
    return np.array([p.level_at(t) for t in np.arange(t0, t1, dt)])


def test_none_is_zero() -> None:
    p = parse_operator(table(kind="none"))
    assert p.kind == "none"
    assert all(p.force_at(t) == (0.0, 0.0, 0.0) for t in (0.0, 1.0, 1e6))
    assert parse_operator(table()).kind == "none"


def test_steady_push_ramps_smoothly_and_holds() -> None:
    p = parse_operator(table(kind="steady_push", magnitude_n=2.0, start_s=1.0, ramp_s=0.5, end_s=5))
    assert fx(p, 0.5) == 0.0
    assert fx(p, 1.0) == 0.0  # no step at the start
    assert fx(p, 1.25) == pytest.approx(1.0)  # half way up the smoothstep
    assert fx(p, 1.5) == pytest.approx(2.0)
    assert p.force_at(3.0) == (2.0, 0.0, 0.0)
    assert fx(p, 4.75) == pytest.approx(1.0)
    assert fx(p, 5.0) == 0.0  # back to zero by end_s
    assert fx(p, 6.0) == 0.0
    # Continuous with a bounded slope: 1.5 * magnitude / ramp_s at most.
    slope = np.abs(np.diff(sampled(p, 0.0, 6.0))) / 0.001
    assert slope.max() <= 1.5 * 2.0 / 0.5 + 1e-6


def test_steady_push_without_end_never_stops() -> None:
    p = parse_operator(table(kind="steady_push", magnitude_n=1.5))
    assert fx(p, 0.0) == 0.0
    assert fx(p, 1e6) == 1.5


def test_steady_pull_is_minus_x() -> None:
    p = parse_operator(table(kind="steady_pull", magnitude_n=0.8, end_s=10.0))
    assert p.force_at(5.0) == (-0.8, 0.0, 0.0)


def test_direction_is_normalised() -> None:
    p = parse_operator(table(kind="steady_push", magnitude_n=2.0, direction=[0.0, 3.0, 4.0]))
    np.testing.assert_allclose(p.force_at(10.0), (0.0, 1.2, 1.6))


def test_push_then_pull() -> None:
    p = parse_operator(
        table(kind="push_then_pull", magnitude_n=1.0, start_s=0.0, switch_s=4.0, end_s=8.0)
    )
    assert fx(p, 2.0) == pytest.approx(1.0)
    assert fx(p, 4.0) == pytest.approx(0.0)  # through zero at the switch, no step
    assert fx(p, 6.0) == pytest.approx(-1.0)
    assert fx(p, 8.0) == 0.0
    steps = np.abs(np.diff(sampled(p, 0.0, 9.0)))
    assert steps.max() < 0.01


def test_ramp_is_linear_then_held() -> None:
    p = parse_operator(table(kind="ramp", magnitude_n=3.0, start_s=1.0, rise_s=6.0, end_s=20.0))
    assert fx(p, 1.0) == 0.0
    assert fx(p, 2.5) == pytest.approx(0.75)
    assert fx(p, 4.0) == pytest.approx(1.5)
    assert fx(p, 7.0) == pytest.approx(3.0)
    assert fx(p, 15.0) == pytest.approx(3.0)
    assert fx(p, 20.0) == 0.0


def random_table(seed: int | None = None, **extra: Any) -> Table:
    values: dict[str, Any] = {
        "kind": "random",
        "max_force_n": 2.0,
        "max_rate_nps": 4.0,
        "start_s": 1.0,
        "end_s": 40.0,
    }
    if seed is not None:
        values["seed"] = seed
    values.update(extra)
    return table(**values)


def test_random_is_deterministic_for_a_seed() -> None:
    a = parse_operator(random_table(), seed=7)
    b = parse_operator(random_table(), seed=7)
    c = parse_operator(random_table(), seed=8)
    assert a == b
    assert a.seed == 7
    np.testing.assert_array_equal(sampled(a, 0.0, 41.0, 0.01), sampled(b, 0.0, 41.0, 0.01))
    assert not np.array_equal(sampled(a, 0.0, 41.0, 0.01), sampled(c, 0.0, 41.0, 0.01))
    # The table's own seed wins over the scenario's.
    assert parse_operator(random_table(seed=8), seed=7) == c
    # Not the global generator: drawing from it changes nothing.
    np.random.seed(123)
    np.random.rand(10)
    assert parse_operator(random_table(), seed=7) == a


def test_random_is_not_trivial() -> None:
    p = parse_operator(random_table(), seed=3)
    levels = sampled(p, 0.0, 41.0, 0.01)
    assert len(p.knots_s) >= 5
    assert levels.max() > 0.5 and levels.min() < -0.5  # pushes and pulls
    assert levels[0] == 0.0 and fx(p, 1.0) == 0.0
    assert fx(p, 40.0) == 0.0 and fx(p, 100.0) == 0.0


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(min_value=0, max_value=2**32 - 1),
    max_force=st.floats(min_value=0.1, max_value=20.0),
    max_rate=st.floats(min_value=0.2, max_value=50.0),
)
def test_random_respects_its_envelope(seed: int, max_force: float, max_rate: float) -> None:
    p = random_profile(
        np.random.default_rng(seed),
        max_force_n=max_force,
        max_rate_nps=max_rate,
        start_s=0.5,
        end_s=30.0,
        ramp_s=0.2,
    )
    dt = 0.002
    levels = sampled(p, 0.0, 31.0, dt)
    assert np.all(np.abs(levels) <= max_force + 1e-9)
    assert np.all(np.abs(np.diff(levels)) <= max_rate * dt * (1 + 1e-6) + 1e-12)
    assert np.all(levels[: int(0.5 / dt)] == 0.0)
    assert np.all(levels[int(30.0 / dt) + 1 :] == 0.0)


def test_apply_pushes_the_bar() -> None:
    xml = """<mujoco><worldbody><body name="bar"><freejoint/><geom size="0.05" mass="1"/>
             <site name="bar_centre"/></body></worldbody></mujoco>"""
    world = SimWorld(mujoco.MjModel.from_xml_string(xml))
    p = parse_operator(table(kind="steady_push", magnitude_n=2.0))
    p.apply(world, 10.0)
    np.testing.assert_allclose(world.data.xfrc_applied[1], [2.0, 0, 0, 0, 0, 0])


@pytest.mark.parametrize(
    ("values", "key", "words"),
    [
        ({"kind": "shove"}, "operator.kind", "must be one of"),
        ({"kind": "steady_push", "magnitude_n": -1.0}, "operator.magnitude_n", ">= 0"),
        ({"kind": "steady_push"}, "operator.magnitude_n", "missing"),
        ({"kind": "steady_push", "magnitude_n": "lots"}, "operator.magnitude_n", "number"),
        ({"kind": "steady_push", "magnitude_n": 1.0, "ramp_s": 0.0}, "operator.ramp_s", "> 0"),
        ({"kind": "steady_push", "magnitude_n": 1.0, "start_s": -1.0}, "operator.start_s", ">= 0"),
        (
            {"kind": "steady_push", "magnitude_n": 1.0, "start_s": 2.0, "end_s": 1.0},
            "operator.end_s",
            "start_s",
        ),
        (
            {"kind": "steady_push", "magnitude_n": 1.0, "start_s": 1.0, "end_s": 1.5},
            "operator.end_s",
            "room for the two ramps",
        ),
        (
            {"kind": "steady_push", "magnitude_n": 1.0, "switch_s": 3.0},
            "operator.switch_s",
            "not used by kind 'steady_push'",
        ),
        ({"kind": "steady_push", "magnitude_n": 1.0, "colour": 1}, "operator.colour", "unknown"),
        ({"kind": "none", "magnitude_n": 1.0}, "operator.magnitude_n", "not used by kind 'none'"),
        (
            {"kind": "steady_push", "magnitude_n": 1.0, "direction": [0, 0, 0]},
            "operator.direction",
            "zero",
        ),
        ({"kind": "push_then_pull", "magnitude_n": 1.0}, "operator.switch_s", "missing"),
        (
            {"kind": "push_then_pull", "magnitude_n": 1.0, "switch_s": 5.0, "end_s": 5.5},
            "operator.end_s",
            "the pull's two ramps",
        ),
        ({"kind": "ramp", "magnitude_n": 1.0}, "operator.rise_s", "missing"),
        ({"kind": "random", "max_force_n": 1.0, "max_rate_nps": 1.0}, "operator.end_s", "missing"),
        (
            {"kind": "random", "max_force_n": 1.0, "end_s": 9.0},
            "operator.max_rate_nps",
            "missing",
        ),
        (
            {"kind": "random", "max_force_n": 1.0, "max_rate_nps": 1.0, "end_s": 9.0, "seed": 1.5},
            "operator.seed",
            "integer",
        ),
        (
            {
                "kind": "random",
                "max_force_n": 1.0,
                "max_rate_nps": 1.0,
                "end_s": 9.0,
                "hold_min_s": 2.0,
                "hold_max_s": 1.0,
            },
            "operator.hold_max_s",
            "hold_min_s",
        ),
    ],
)
def test_bad_tables_refused_with_the_key(values: dict[str, Any], key: str, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_operator(table(**values))
    assert info.value.key == key
    assert info.value.path == "scenario.toml"
    assert words in str(info.value)
    assert key in str(info.value)


def test_push_above_the_envelope_refused() -> None:
    with pytest.raises(ConfigError, match=r"envelope of 3\.0 N") as info:
        parse_operator(table(kind="steady_push", magnitude_n=5.0), envelope_n=3.0)
    assert info.value.key == "operator.magnitude_n"
    assert info.value.value == 5.0
    with pytest.raises(ConfigError, match=r"envelope of 1\.5 N") as info:
        parse_operator(random_table(), envelope_n=1.5)
    assert info.value.key == "operator.max_force_n"
    # At the envelope is fine.
    assert parse_operator(table(kind="steady_pull", magnitude_n=3.0), envelope_n=3.0).kind


def test_profile_checks_its_own_values() -> None:
    with pytest.raises(ValueError, match="kind"):
        OperatorProfile(kind="shove")
    with pytest.raises(ValueError, match="magnitude_n"):
        OperatorProfile(kind="steady_push", magnitude_n=-1.0)
    with pytest.raises(ValueError, match="ramp_s"):
        OperatorProfile(kind="steady_push", ramp_s=0.0)
    with pytest.raises(ValueError, match="unit vector"):
        OperatorProfile(kind="steady_push", direction=(1.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="switch_s"):
        OperatorProfile(kind="push_then_pull", end_s=5.0)
    with pytest.raises(ValueError, match="end_s"):
        random_profile(
            np.random.default_rng(0), max_force_n=1.0, max_rate_nps=1.0, start_s=0, end_s=math.inf
        )
