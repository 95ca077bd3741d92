"""Acceptance of the paper reproduction: the full scenarios, run and summarised.

Section 4 of the paper: the desired arm tip moves at 0.05 m/s for 60 s; the tip follows it, the
humanoid alternates double support and steps in the tip's direction, its shoulder keeps pace,
manipulability stays high in double support and the ZMP (static and with inertia) never leaves
the support region.  Each scenario runs once per session (about 1 s each).
"""

from __future__ import annotations

from functools import cache
from itertools import pairwise
from typing import Any

import numpy as np
import pytest

from robot_runtime import analysis, runner
from robot_runtime.control.paper import DOUBLE_SUPPORT
from robot_runtime.control.params import load_params
from robot_runtime.description import load_description
from robot_runtime.scenario import load_scenario

pytestmark = pytest.mark.slow

TIP_SPEED = 0.05  # m/s, the paper's task and f / d_e = 0.4 N / 8 N·s/m for the pulls


@cache
def run(name: str) -> tuple[runner.RunResult, dict[str, Any]]:
    scenario = load_scenario(name)
    params = load_params(scenario.controller)
    if scenario.arm_law:
        params = params.with_overrides(arm_law=scenario.arm_law)
    result = runner.run_scenario(load_description(scenario.robot), params, scenario)
    return result, analysis.summarise(result)


def check_steps(result: runner.RunResult, summary: dict[str, Any], direction: int) -> None:
    """Every step in ``direction``, one step length each; double support between steps."""
    word = "forward" if direction > 0 else "backward"
    steps = summary["steps"]
    assert [s["direction"] for s in steps] == [word] * len(steps)
    assert summary["step_count"] == len(steps) == len(result.steps)
    w = result.params.step_length
    landings = np.array([s["landing_x_m"] for s in steps])
    # each landing is one step length beyond the last (the swing foot passes the support foot)
    np.testing.assert_allclose(np.diff(landings), direction * w, atol=1e-9)
    t = result.column("t")
    phase = result.column("phase")
    for a, b in pairwise(steps):
        assert a["end_s"] is not None
        assert a["end_s"] < b["start_s"]
        between = (t > a["end_s"] + 1e-9) & (t < b["start_s"] - 1e-9)
        assert between.any() and np.all(phase[between] == DOUBLE_SUPPORT)
    for s in steps:
        end = s["end_s"] if s["end_s"] is not None else t[-1] + 1.0
        during = (t > s["start_s"] + 1e-9) & (t < end - 1e-9)
        assert np.all(phase[during] != DOUBLE_SUPPORT)
        assert np.all(np.diff(phase[during]) >= 0)  # phases I, II, III in order


@pytest.mark.parametrize(("name", "direction"), [("paper", +1), ("paper_backward", -1)])
def test_paper_task(name: str, direction: int) -> None:
    result, s = run(name)
    assert result.fault is None
    assert s["status"] == "ok"
    assert s["duration_s"] == pytest.approx(60.0)
    # Fig. 6(a): the tip follows the desired tip
    assert s["tip_error_max_after_3s_m"] < 1e-3
    assert s["mean_tip_velocity_mps"] == pytest.approx(direction * TIP_SPEED, rel=0.02)
    # the body keeps pace with the tip
    ratio = s["mean_shoulder_velocity_mps"] / s["mean_tip_velocity_mps"]
    assert abs(ratio - 1.0) < 0.02
    # it alternates double support and steps, all in the tip's direction
    assert s["step_count"] >= 5
    check_steps(result, s, direction)
    # Fig. 6(b), (c): manipulability and stability kept high; the ZMP never leaves the support
    assert s["zmp_static_inside_fraction"] == 1.0
    assert s["zmp_dynamic_inside_fraction"] == 1.0
    assert s["zmp_dynamic_min_margin_m"] > 0.0
    assert s["stability_margin_m"]["double_support"]["min"] > 0.0
    assert s["stability_margin_m"]["step"]["min"] > 0.0
    assert s["manipulability_norm"]["double_support"]["min"] >= 0.95
    assert s["fell"] is False


def test_paper_forward_and_backward_mirror() -> None:
    """The centred ankle makes the feet symmetric: same cadence both ways."""
    (fwd, sf), (bwd, sb) = run("paper"), run("paper_backward")
    assert sf["step_count"] == sb["step_count"]
    period_f = np.diff([s.start_s for s in fwd.steps])
    period_b = np.diff([s.start_s for s in bwd.steps])
    # one step per w_s / v = 6 s in the steady cycle
    cycle = fwd.params.step_length / TIP_SPEED
    np.testing.assert_allclose(period_f[1:], cycle, atol=0.05)
    np.testing.assert_allclose(period_b[1:], cycle, atol=0.05)


def test_paper_stand_never_steps() -> None:
    result, s = run("paper_stand")
    assert result.fault is None
    assert s["duration_s"] == pytest.approx(30.0)
    assert s["step_count"] == 0
    assert np.all(result.column("phase") == DOUBLE_SUPPORT)
    assert s["zmp_static_inside_fraction"] == 1.0
    assert s["fell"] is False


@pytest.mark.parametrize(
    ("name", "direction"), [("paper_pull_forward", +1), ("paper_pull_backward", -1)]
)
def test_constant_pull(name: str, direction: int) -> None:
    """Eq. 2 with a constant 0.4 N pull: the tip drifts at f / d_e and the robot steps after it."""
    result, s = run(name)
    assert result.fault is None
    assert s["arm_law"] == "eq2"
    assert s["tip_error_max_m"] is None  # Eq. 2 has no desired tip
    assert s["mean_tip_velocity_mps"] == pytest.approx(direction * TIP_SPEED, rel=0.02)
    ratio = s["mean_shoulder_velocity_mps"] / s["mean_tip_velocity_mps"]
    assert abs(ratio - 1.0) < 0.02
    assert s["step_count"] >= 5
    check_steps(result, s, direction)
    assert s["zmp_static_inside_fraction"] == 1.0
    assert s["zmp_dynamic_inside_fraction"] == 1.0
    assert s["fell"] is False
