"""Control time on the plant's clock when ticks are paced by something else (the remote
body's STATEs): a lost or merged tick costs no control time (``Plant.follows_time``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from robot_runtime.config import Table
from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import load_params
from robot_runtime.description import load_description
from robot_runtime.loop import MAX_CATCH_UP_PERIODS, LoopResult, Plant, TruthSample, run_closed_loop
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.registry import body_backend, body_options, operator_parser
from robot_runtime.scenario import load_scenario
from robot_runtime.session import summarise_session

SECONDS = 4.0


@dataclass
class EveryOther:
    """The simulator's plant with only every ``stride``-th period seen by the loop, as a
    brain sees a body whose STATEs come two at a time: physics steps each period on the last
    goal, the loop ticks once per ``stride`` periods."""

    inner: Plant
    stride: int
    follows_time: bool

    @property
    def time_s(self) -> float:
        return self.inner.time_s

    def advance(self, dt: float) -> None:
        for _ in range(self.stride):
            self.inner.advance(dt)

    def truth(self, out: TruthSample) -> None:
        self.inner.truth(out)


def _run(stride: int, follows: bool) -> tuple[LoopResult, float]:
    sc = load_scenario("push_forward")
    description = load_description(sc.robot)
    params = load_params(sc.controller)
    table = sc.operator or Table({}, sc.source, "operator")
    operator = operator_parser()(table, seed=sc.seed, envelope_n=params.push_envelope_n)
    controller = PaperController(SagittalModel.from_description(description), params)
    opts = body_options("sim")(physics_dt_s=sc.physics_dt_s, seed=sc.seed)
    robot = body_backend("sim")(description, controller, operator, sc.control_dt_s, opts)
    plant = robot.plant if stride == 1 else EveryOther(robot.plant, stride, follows)
    result = run_closed_loop(
        description, params, robot.body, plant, robot.mount, SECONDS, sc.control_dt_s,
        controller=controller,
    )  # fmt: skip
    return result, sc.control_dt_s


@pytest.fixture(scope="module")
def lockstep() -> tuple[LoopResult, float]:
    return _run(1, False)


def test_a_plant_that_follows_time_keeps_control_time_on_its_clock(
    lockstep: tuple[LoopResult, float],
) -> None:
    ref, dt = lockstep
    got, _ = _run(2, True)
    assert got.fault is None and got.fell is None, got.fault
    assert got.followed_time and not ref.followed_time
    # half the ticks, the same span of the plant's clock
    t, t_ref = got.column("t"), ref.column("t")
    assert len(t) == pytest.approx(len(t_ref) / 2, abs=1)
    assert t[-1] + 2 * dt == pytest.approx(SECONDS, abs=dt)
    params = load_params(load_scenario("push_forward").controller)
    summary = summarise_session(got, params, "small14", "push_forward", dt)
    assert summary["duration_s"] == pytest.approx(SECONDS, abs=2 * dt)
    # the controller was stepped through every period: its arm tip and shoulder go as in
    # lockstep (the physics saw each goal for two periods: not bit for bit)
    errors = _errors(got, ref)
    assert errors["re_x"] < 0.1 and errors["rs_x"] < 0.2, errors
    assert abs(len(got.steps) - len(ref.steps)) <= 1


def _errors(got: LoopResult, ref: LoopResult) -> dict[str, float]:
    """Largest difference to ``ref`` at ``got``'s tick times, over ``ref``'s range, per
    controller state (the arm tip and shoulder x)."""
    common = np.searchsorted(ref.column("t"), got.column("t"))
    out = {}
    for name in ("re_x", "rs_x"):
        span = float(np.ptp(ref.column(name)))
        assert span > 0.0, name
        out[name] = float(np.max(np.abs(got.column(name) - ref.column(name)[common]))) / span
    return out


def test_without_the_catch_up_the_integrators_lag(
    lockstep: tuple[LoopResult, float], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The control: time followed, but one controller step a tick: the arm tip's and the
    shoulder's integrators run at half speed and end far from lockstep."""
    import robot_runtime.loop as loop

    monkeypatch.setattr(loop, "MAX_CATCH_UP_PERIODS", 1)
    ref, _ = lockstep
    got, _ = _run(2, True)
    errors = _errors(got, ref)
    assert errors["re_x"] > 0.3 and errors["rs_x"] > 0.25, errors


def test_without_it_every_tick_is_one_period_and_control_time_falls_behind(
    lockstep: tuple[LoopResult, float],
) -> None:
    """The old behaviour, still every in-process plant's: each tick advances control time by
    one period, so a plant whose clock moved two ran twice as long for the same ticks."""
    ref, dt = lockstep
    got, _ = _run(2, False)
    assert not got.followed_time
    t = got.column("t")
    assert len(t) == len(ref.column("t"))
    assert t[-1] == pytest.approx(2 * SECONDS - 2 * dt, abs=2 * dt)


def test_catch_up_is_bounded() -> None:
    """A gap longer than a few periods (an outage the brain rides out) is not integrated
    through on a stale force."""
    assert 2 <= MAX_CATCH_UP_PERIODS <= 8
