"""Closed-loop sessions of small14 on the MuJoCo sim: what each scenario must show, determinism,
the safe state after a fall or a device fault, the ``sim`` command line and the safety stage.

Runs are shortened where the property still shows; the full-length ones carry the ``slow``
marker (informational: they run by default).  Trace time ``t`` starts after the F/T tare
(``TARE_TICKS`` control periods), the operator's clock at the plant's start, so operator time =
trace time + ``TARE_S``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

import sim_backend.backend
from robot_runtime.body import Observation
from robot_runtime.cli import main
from robot_runtime.config import Table
from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.errors import RobotRuntimeError
from robot_runtime.hal import Lifecycle
from robot_runtime.loop import BodyWrapper, LoopResult, TruthSample, run_closed_loop
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.safety import SafetyLimits, SafetyStage
from robot_runtime.scenario import load_scenario
from robot_runtime.session import run_sim_session, summarise_session, trace_sha256
from sim_backend.backend import SimOptions, SimPlant, SimRobot, make_sim
from sim_backend.operator import OperatorProfile, parse_operator

FloatArray = NDArray[np.float64]

DT = 0.005  # the scenarios' 200 Hz
TARE_TICKS = 20  # run_closed_loop's default
TARE_S = TARE_TICKS * DT
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

SUMMARY_KEYS = (
    "robot",
    "scenario",
    "duration_s",
    "control_dt_s",
    "steps",
    "step_count",
    "mean_tip_velocity_mps",
    "mean_shoulder_velocity_mps",
    "tip_error_max_m",
    "tip_error_max_after_3s_m",
    "manipulability_norm",
    "stability_margin_m",
    "zmp_static_inside_fraction",
    "zmp_dynamic_inside_fraction",
    "zmp_dynamic_min_margin_m",
    "fell",
    "fall_time_s",
    "max_trunk_tilt_deg",
    "cop_inside_fraction",
    "cop_min_margin_m",
    "push_force_n",
    "tip_admittance_ratio",
    "bar_internal_force_max_n",
    "realtime_factor",
    "trace_sha256",
    "tick_compute_us",
    "wall_s",
)


# --------------------------------------------------------------------------- helpers


@functools.cache
def _description() -> RobotDescription:
    return load_description("small14")


@functools.cache
def _params() -> ControllerParams:
    return load_params("small14")


@functools.cache
def scenario_session(
    name: str, duration_s: float | None = None, seed: int | None = None
) -> tuple[LoopResult, dict[str, Any]]:
    """A scenario run as ``robot-runtime sim`` composes it, with its summary (cached)."""
    sc = load_scenario(name)
    assert sc.backend == "mujoco"
    if duration_s is not None:
        sc = sc.with_duration(duration_s)
    if seed is not None:
        sc = sc.with_seed(seed)
    description = load_description(sc.robot)
    params = load_params(sc.controller)
    if sc.arm_law:
        params = params.with_overrides(arm_law=sc.arm_law)
    table = sc.operator or Table({}, sc.source, "operator")
    operator = parse_operator(table, seed=sc.seed, envelope_n=params.push_envelope_n)
    result = run_sim_session(
        description,
        params,
        operator,
        sc.duration_s,
        sc.control_dt_s,
        physics_dt_s=sc.physics_dt_s,
        seed=sc.seed,
    )
    summary = summarise_session(result, params, description.name, sc.name, sc.control_dt_s)
    return result, summary


def directions(summary: dict[str, Any]) -> list[str]:
    return [s["direction"] for s in summary["steps"]]


def build_sim(
    operator: OperatorProfile,
    options: SimOptions | None = None,
    description: RobotDescription | None = None,
) -> tuple[SimRobot, PaperController]:
    d = description or _description()
    controller = PaperController(SagittalModel.from_description(d), _params())
    return make_sim(d, controller, operator, DT, options), controller


def run_sim(
    sim: SimRobot,
    controller: PaperController,
    duration_s: float,
    plant: Any = None,
    description: RobotDescription | None = None,
) -> LoopResult:
    return run_closed_loop(
        description or _description(),
        _params(),
        sim.body,
        plant if plant is not None else sim.plant,
        sim.mount,
        duration_s,
        DT,
        controller=controller,
        tare_samples=TARE_TICKS,
    )


class FaultAt:
    """A plant that calls ``inject()`` once, when the simulated time reaches ``at_s``."""

    def __init__(self, plant: SimPlant, at_s: float, inject: Callable[[], None]) -> None:
        self.plant = plant
        self.at_s = at_s
        self.inject = inject
        self.injected_at: float | None = None

    @property
    def time_s(self) -> float:
        return self.plant.time_s

    def advance(self, dt: float) -> None:
        self.plant.advance(dt)
        if self.injected_at is None and self.plant.time_s >= self.at_s - 1e-9:
            self.inject()
            self.injected_at = self.plant.time_s

    def truth(self, out: TruthSample) -> None:
        self.plant.truth(out)


def joint_matrix(result: LoopResult, kind: str, names: tuple[str, ...]) -> FloatArray:
    return np.stack([result.column(f"{kind}_{n}") for n in names], axis=1)


def event_names(result: LoopResult) -> list[str]:
    return [e[1] for e in result.events]


SCENARIO_HEAD = """
[scenario]
summary = "test scenario"
robot = "small14"
controller = "small14"
backend = "mujoco"
duration_s = {duration}
control_rate_hz = 200.0
physics_dt_s = 0.001
seed = 0
"""


def write_scenario(tmp_path: Path, name: str, duration: float, operator: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(SCENARIO_HEAD.format(duration=duration) + "\n[operator]\n" + operator)
    return path


# --------------------------------------------------------------------------- 1. stand


def test_stand_holds_still() -> None:
    result, s = scenario_session("stand", 8.0)
    assert s["duration_s"] == pytest.approx(8.0)
    assert s["step_count"] == 0 and result.steps == []
    assert s["fell"] is False and s["fault"] is None and s["status"] == "ok"
    assert s["cop_inside_fraction"]["double_support"] == 1.0
    assert s["max_trunk_tilt_deg"] is not None and s["max_trunk_tilt_deg"] < 2.0
    # both soles stay on the floor the whole time
    assert np.all(result.column("support") == 3)


# --------------------------------------------------------------------------- 2. push_forward


@pytest.mark.slow
def test_push_forward_steps_forward() -> None:
    _, s = scenario_session("push_forward")
    dirs = directions(s)
    assert dirs.count("forward") >= 3, dirs
    assert "backward" not in dirs
    assert s["fell"] is False and s["fall_time_s"] is None
    assert s["fault"] is None and s["status"] == "ok"


@pytest.mark.slow
def test_push_forward_cop_inside_the_support_polygon() -> None:
    _, s = scenario_session("push_forward")
    cop = s["cop_inside_fraction"]
    assert cop["double_support"] >= 0.99, cop
    assert cop["single_support"] is not None and cop["single_support"] >= 0.95, cop


@pytest.mark.slow
def test_push_forward_bar_internal_force_below_1n() -> None:
    # identical arm commands keep the weld shear below 1 N (docs/robots.md)
    result, s = scenario_session("push_forward")
    assert s["bar_internal_force_max_n"] is not None
    assert s["bar_internal_force_max_n"] < 1.0
    assert np.isfinite(result.column("bar_internal_n")).all()


@pytest.mark.slow
def test_push_forward_measured_force_follows_the_push() -> None:
    result, _ = scenario_session("push_forward")
    push = result.column("push_x")
    fx = result.column("f_x")
    plateau = np.abs(push - push.max()) < 1e-9  # after the ramp, the steady 0.4 N
    assert push.max() == pytest.approx(0.4)
    assert plateau.sum() > 1000
    assert float(np.median(np.abs(fx[plateau] - push[plateau]))) < 0.05
    # and before the operator touches the bar the tared reading is ~0
    before = result.column("t") < 0.5 - TARE_S
    assert float(np.median(np.abs(fx[before]))) < 0.05


# --------------------------------------------------------------------------- 3. pulls


@pytest.mark.slow
def test_pull_backward_steps_backward() -> None:
    _, s = scenario_session("pull_backward")
    dirs = directions(s)
    assert dirs.count("backward") >= 3, dirs
    assert "forward" not in dirs
    assert s["fell"] is False and s["fault"] is None
    cop = s["cop_inside_fraction"]
    assert cop["double_support"] >= 0.99, cop
    assert cop["single_support"] is not None and cop["single_support"] >= 0.95, cop


@pytest.mark.slow
def test_push_then_pull_steps_forward_then_backward() -> None:
    sc = load_scenario("push_then_pull")
    _, s = scenario_session("push_then_pull")
    assert s["duration_s"] == pytest.approx(sc.duration_s)
    assert s["fell"] is False and s["fault"] is None
    dirs = directions(s)
    assert "forward" in dirs and "backward" in dirs, dirs
    first_back = dirs.index("backward")
    assert dirs[:first_back] == ["forward"] * first_back, dirs
    assert dirs[first_back:] == ["backward"] * (len(dirs) - first_back), dirs
    # the backward steps come after the operator switched to pulling
    switch = sc.operator.number("switch_s") if sc.operator is not None else math.nan
    starts = [st["start_s"] for st in s["steps"] if st["direction"] == "backward"]
    assert min(starts) > switch - TARE_S
    cop = s["cop_inside_fraction"]
    assert cop["double_support"] >= 0.99 and cop["single_support"] >= 0.95, cop


# --------------------------------------------------------------------------- 4. admittance


def test_admittance_ratio_near_one() -> None:
    _, s = scenario_session("admittance")
    ratio = s["tip_admittance_ratio"]
    assert ratio is not None
    assert 0.9 <= ratio <= 1.1
    assert s["fell"] is False and s["fault"] is None


# --------------------------------------------------------------------------- 5. determinism


def _random_push_sha(tmp_path: Path, seed: int, tag: str) -> tuple[str, dict[str, Any]]:
    out = tmp_path / tag
    argv = ["sim", "--scenario", "random_push", "--duration", "6", "--seed", str(seed)]
    code = main([*argv, "--out", str(out), "--no-plots", "--quiet"])
    assert code == 0
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return summary["trace_sha256"], summary


def test_lockstep_runs_are_reproducible(tmp_path: Path) -> None:
    sha_a, s_a = _random_push_sha(tmp_path, 3, "a")
    sha_b, s_b = _random_push_sha(tmp_path, 3, "b")
    sha_c, s_c = _random_push_sha(tmp_path, 4, "c")
    # the operator really pushed (not a trivially equal, empty run)
    assert max(abs(s_a["push_force_n"]["min"]), abs(s_a["push_force_n"]["max"])) > 0.05
    assert re.fullmatch(r"[0-9a-f]{64}", sha_a)
    assert sha_a == sha_b
    assert s_a["steps"] == s_b["steps"]
    assert sha_c != sha_a
    assert s_c["push_force_n"] != s_a["push_force_n"]


def test_trace_sha256_ignores_only_wall_clock_columns() -> None:
    result, s = scenario_session("stand", 8.0)
    assert trace_sha256(result) == s["trace_sha256"]
    other = dataclasses.replace(result, trace=result.trace.copy())
    other.trace[:, result.columns.index("tick_us")] += 1.0
    other.trace[:, result.columns.index("period_us")] += 1.0
    assert trace_sha256(other) == trace_sha256(result)
    other.trace[-1, result.columns.index("f_x")] += 1e-12
    assert trace_sha256(other) != trace_sha256(result)


# --------------------------------------------------------------------------- 6. falls


def _capture_make_sim(monkeypatch: pytest.MonkeyPatch) -> list[SimRobot]:
    made: list[SimRobot] = []
    real = sim_backend.backend.make_sim

    def recording(*args: Any, **kwargs: Any) -> SimRobot:
        robot = real(*args, **kwargs)
        made.append(robot)
        return robot

    monkeypatch.setattr(sim_backend.backend, "make_sim", recording)
    return made


def test_fall_ends_in_torque_off(monkeypatch: pytest.MonkeyPatch) -> None:
    # A sudden 3 N pull, far outside the 0.43 N envelope (built directly: no envelope check).
    made = _capture_make_sim(monkeypatch)
    op = OperatorProfile(kind="steady_pull", magnitude_n=3.0, start_s=0.5, ramp_s=0.05)
    duration = 6.0
    result = run_sim_session(_description(), _params(), op, duration, DT)
    assert len(made) == 1
    bus = made[0].bus
    assert result.fell is not None and result.fell != ""
    assert result.fall_time_s is not None and 0.0 < result.fall_time_s < duration
    assert result.fault is None
    # the loop stopped at the fall: the last row is the fall tick
    assert len(result.trace) < round(duration / DT)
    assert result.column("t")[-1] == pytest.approx(result.fall_time_s)
    offs = [e for e in result.events if e[1] == "torque_off"]
    assert len(offs) == 1 and "fall" in offs[0][2], result.events
    assert offs[0][0] == pytest.approx(result.fall_time_s)
    assert bus.state is not Lifecycle.ACTIVE
    assert not bus.torque_enabled.any()
    s = summarise_session(result, _params(), "small14", "fall", DT)
    assert s["fell"] is True and s["status"] == "fell" and s["fall_reason"] == result.fell
    assert s["fall_time_s"] == result.fall_time_s


def test_far_out_of_envelope_push_ends_in_torque_off(monkeypatch: pytest.MonkeyPatch) -> None:
    # A 3 N push: the controller finds no reachable step before the robot falls; either way
    # the loop must end early in a defined safe state (torque off), with its reason.
    made = _capture_make_sim(monkeypatch)
    op = OperatorProfile(kind="steady_push", magnitude_n=3.0, start_s=0.5, ramp_s=0.5)
    duration = 6.0
    result = run_sim_session(_description(), _params(), op, duration, DT)
    bus = made[0].bus
    assert (result.fell is not None) != (result.fault is not None)
    assert len(result.trace) < round(duration / DT)
    assert "torque_off" in event_names(result) or "estop" in event_names(result)
    last = result.events[-1]
    assert last[1] in ("torque_off", "estop") and last[2], result.events
    assert bus.state is not Lifecycle.ACTIVE
    assert not bus.torque_enabled.any()


# --------------------------------------------------------------------------- 7. device faults


def test_servo_overheat_mid_run_estops() -> None:
    op = OperatorProfile(kind="steady_push", magnitude_n=0.4, start_s=0.5, ramp_s=0.5)
    sim, controller = build_sim(op)
    plant = FaultAt(sim.plant, 2.0, lambda: sim.bus.inject_overheat("J3"))
    result = run_sim(sim, controller, 4.0, plant)
    assert plant.injected_at is not None
    assert result.fault is not None and "J3" in result.fault
    assert "overheat" in result.fault
    assert result.fell is None
    # it stopped at the next tick after the injection
    assert result.column("t")[-1] < plant.injected_at - TARE_S + 2 * DT
    estops = [e for e in result.events if e[1] == "estop"]
    assert len(estops) == 1 and "J3" in estops[0][2], result.events
    assert sim.body.estopped
    assert sim.bus.state is not Lifecycle.ACTIVE
    assert not sim.bus.torque_enabled.any()
    assert "end of run" not in " ".join(e[2] for e in result.events)


def test_ft_sensor_that_stops_streaming_stops_the_loop() -> None:
    """A stale wrench (its stamp no longer advances) must not drive the controller: the loop
    must stop with a fault naming the F/T sensor and leave the robot held, then torque off."""
    stop_s = 2.0
    op = OperatorProfile(kind="steady_push", magnitude_n=0.4, start_s=0.5, ramp_s=0.5)
    sim, controller = build_sim(op, SimOptions(ft_stop_s=stop_s))
    duration = 4.0
    result = run_sim(sim, controller, duration)
    assert result.fault is not None, "the loop ran to the end on a stale F/T reading"
    assert sim.sensor.name in result.fault or "F/T" in result.fault
    assert result.fell is None
    # the last fresh sample is the tick at stop_s; allow the loop's staleness timeout
    from robot_runtime.loop import FT_TIMEOUT_S

    last_t = float(result.column("t")[-1])
    assert last_t < stop_s - TARE_S + FT_TIMEOUT_S + 2 * DT, last_t
    assert len(result.trace) < round(duration / DT)
    names = event_names(result)
    assert "hold" in names or "estop" in names, result.events
    assert sim.bus.state is not Lifecycle.ACTIVE
    assert not sim.bus.torque_enabled.any()


class StalledHost:
    """A plant and a body around the sim's: at ``at_s`` the loop's clock jumps ``gap_s``
    ahead (the host descheduled the loop, as the wall clock of a real run shows), and the
    F/T sample stays the one before the stall for ``frozen`` reads (its reader thread has not
    run yet), or for good (``frozen`` < 0: the sensor died during the stall)."""

    def __init__(self, sim: SimRobot, at_s: float, gap_s: float, frozen: int) -> None:
        self.sim, self.at_s, self.gap_s, self.frozen = sim, at_s, gap_s, frozen
        self.offset = 0.0
        self.stamp = math.nan
        host = self

        class Body(BodyWrapper):
            def read(self, t: float = math.nan) -> Observation:
                obs = self.inner.read(t)
                if host.offset and host.frozen != 0:
                    host.frozen -= 1
                    obs.wrench.stamp_s = host.stamp  # no new sample yet
                else:
                    host.stamp = obs.wrench.stamp_s
                return obs

        self.body = Body(sim.body)

    @property
    def time_s(self) -> float:
        return self.sim.plant.time_s + self.offset

    def advance(self, dt: float) -> None:
        self.sim.plant.advance(dt)
        if not self.offset and self.sim.plant.time_s >= self.at_s:
            self.offset = self.gap_s

    def truth(self, out: TruthSample) -> None:
        self.sim.plant.truth(out)


def _stalled_run(frozen: int) -> LoopResult:
    op = OperatorProfile(kind="steady_push", magnitude_n=0.3, start_s=0.5, ramp_s=0.5)
    sim, controller = build_sim(op)
    host = StalledHost(sim, 1.5, 0.3, frozen)
    return run_closed_loop(
        _description(), _params(), host.body, host, sim.mount, 2.5, DT,
        controller=controller, tare_samples=TARE_TICKS,
    )  # fmt: skip


def test_a_stall_of_the_loop_is_not_a_silent_ft_sensor() -> None:
    """300 ms of host stall, then three reads before the sensor's next sample: the loop goes
    on (the sensor's silence counts from the resume); a sensor that never sends again is
    still caught, about one staleness timeout after the resume."""
    from robot_runtime.loop import FT_TIMEOUT_S

    result = _stalled_run(3)
    assert result.fault is None, result.fault
    assert len(result.trace) == round(2.5 / DT)
    dead = _stalled_run(-1)
    assert dead.fault is not None and "stopped streaming" in dead.fault
    t = dead.column("t")
    resumed = float(t[np.argmax(np.diff(t) > 0.2) + 1])
    assert resumed + FT_TIMEOUT_S - 2 * DT <= float(t[-1]) <= resumed + FT_TIMEOUT_S + 2 * DT


def _run_allowing_error(sim: SimRobot, controller: PaperController) -> LoopResult | None:
    try:
        return run_sim(sim, controller, 1.0)
    except RobotRuntimeError:
        return None  # raising is acceptable; leaving torque on is not


def test_silent_ft_sensor_at_bring_up_ends_in_torque_off() -> None:
    # The sensor never streams (stopped before its first sample): the tare cannot be taken.
    # The loop has already turned torque on (enable) by then, so it must turn it off again.
    sim, controller = build_sim(OperatorProfile(), SimOptions(ft_stop_s=-1.0))
    result = _run_allowing_error(sim, controller)
    if result is not None:
        assert result.fault is not None and "F/T" in result.fault
    assert sim.bus.state is not Lifecycle.ACTIVE, "F/T tare failed with the torque left on"
    assert not sim.bus.torque_enabled.any()


def test_servo_read_error_during_tare_ends_in_torque_off() -> None:
    sim, controller = build_sim(OperatorProfile())
    plant = FaultAt(sim.plant, 5 * DT, sim.bus.inject_read_error)
    with contextlib.suppress(RobotRuntimeError):  # raising is fine, torque left on is not
        run_closed_loop(
            _description(), _params(), sim.body, plant, sim.mount, 1.0, DT, controller=controller
        )
    assert plant.injected_at is not None
    assert not sim.bus.torque_enabled.any(), "a bus fault during the tare left the torque on"
    assert sim.body.estopped or any(e.event == "torque_off" for e in sim.body.events)


# --------------------------------------------------------------------------- 8. command line


@pytest.fixture(scope="module")
def cli_push_forward(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path]:
    out = tmp_path_factory.mktemp("push_forward")
    code = main(["sim", "--scenario", "push_forward", "--duration", "6", "--out", str(out)])
    return code, out


def test_cli_push_forward_succeeds(cli_push_forward: tuple[int, Path]) -> None:
    assert cli_push_forward[0] == 0


def test_cli_summary_has_every_key(cli_push_forward: tuple[int, Path]) -> None:
    s: dict[str, Any] = json.loads((cli_push_forward[1] / "summary.json").read_text())
    missing = [k for k in SUMMARY_KEYS if k not in s]
    assert not missing, missing
    assert s["robot"] == "small14"
    assert s["scenario"] == "push_forward"
    assert s["duration_s"] == pytest.approx(6.0)
    assert s["control_dt_s"] == pytest.approx(DT)
    assert s["step_count"] == len(s["steps"]) >= 2
    assert set(s["cop_inside_fraction"]) >= {"double_support", "single_support"}
    assert set(s["push_force_n"]) >= {"min", "max"}
    assert s["push_force_n"]["max"] == pytest.approx(0.4)
    assert s["fell"] is False and s["fall_time_s"] is None
    assert re.fullmatch(r"[0-9a-f]{64}", s["trace_sha256"])
    assert s["realtime_factor"] > 1.0  # lockstep runs faster than real time
    assert s["wall_s"] > 0.0
    assert set(s["tick_compute_us"]) >= {"median", "p99"}


def test_cli_writes_trace_and_plot(cli_push_forward: tuple[int, Path]) -> None:
    out = cli_push_forward[1]
    with np.load(out / "trace.npz") as trace:
        assert "t" in trace.files and "q_sent_J3" in trace.files and "push_x" in trace.files
        assert len(trace["t"]) == round(6.0 / DT)
    png = (out / "session.png").read_bytes()
    assert png.startswith(PNG_SIGNATURE)
    assert png[12:16] == b"IHDR"
    assert png.rstrip(b"\x00")[-8:-4] == b"IEND"


def test_cli_refuses_a_push_above_the_envelope(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    envelope = _params().push_envelope_n
    assert envelope < 3.0
    path = write_scenario(
        tmp_path, "big", 4.0, 'kind = "steady_push"\nmagnitude_n = 3.0\nstart_s = 0.5\n'
    )
    capsys.readouterr()
    code = main(["sim", "--scenario", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "operator.magnitude_n" in lines[0]
    assert "envelope" in lines[0] and f"{envelope} N" in lines[0]
    assert "Traceback" not in err


def test_cli_unknown_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sim", "--scenario", "no_such_scenario", "--out", str(tmp_path), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no_such_scenario" in err


def test_cli_negative_seed_is_a_usage_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as info:
        main(["sim", "--scenario", "stand", "--seed", "-1", "--out", str(tmp_path)])
    assert info.value.code == 2


def test_cli_negative_duration_in_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_scenario(tmp_path, "neg", -4.0, 'kind = "none"\n')
    code = main(["sim", "--scenario", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "duration_s" in err


def test_cli_realtime_stand(tmp_path: Path) -> None:
    argv = ["sim", "--scenario", "stand", "--duration", "1", "--realtime", "--no-plots"]
    code = main([*argv, "--out", str(tmp_path), "--quiet"])
    assert code == 0
    s: dict[str, Any] = json.loads((tmp_path / "summary.json").read_text())
    assert isinstance(s["overruns"], int) and not isinstance(s["overruns"], bool)
    assert s["overruns"] >= 0
    assert s["realtime_factor"] is not None and s["realtime_factor"] <= 1.2
    assert s["wall_s"] >= 0.8  # paced to the wall clock, not lockstep
    assert s["fell"] is False and s["step_count"] == 0


# --------------------------------------------------------------------------- 9. safety


def _check_commands_limited(result: LoopResult, limits: SafetyLimits) -> tuple[int, int]:
    """Assert every sent goal is inside the position limits and within max_velocity * dt of
    the previous one, and differs from the request only where limited; returns how many
    joint-ticks were limited by position and by step."""
    names = limits.joint_names
    sent = joint_matrix(result, "q_sent", names)
    req = joint_matrix(result, "q_req", names)
    assert np.isfinite(sent).all() and np.isfinite(req).all()
    lo, hi, v = limits.lower_rad, limits.upper_rad, limits.max_velocity_radps
    tol = 1e-9
    assert np.all(sent >= lo - tol), "a command below a joint's lower limit reached the bus"
    assert np.all(sent <= hi + tol), "a command above a joint's upper limit reached the bus"
    step = np.abs(np.diff(sent, axis=0))
    assert np.all(step <= v * DT + tol), float((step / (v * DT)).max())
    differs = np.abs(sent - req) > tol
    outside = (req < lo - tol) | (req > hi + tol)
    at_step = np.zeros_like(differs)
    at_step[1:] = step >= v * DT - tol
    at_step[0] = True  # the first tick's previous command (the tare hold) is not in the trace
    unexplained = differs & ~outside & ~at_step
    assert not unexplained.any(), np.argwhere(unexplained)[:5]
    return int((differs & outside).sum()), int((differs & at_step).sum())


@pytest.mark.slow
def test_push_forward_commands_went_through_the_safety_stage() -> None:
    result, _ = scenario_session("push_forward")
    _check_commands_limited(result, SafetyLimits.from_description(_description()))


def test_slow_safety_limits_engage_and_hold() -> None:
    # A safety stage five times slower than the servos (1 rad/s): the step limit must actually
    # engage, and every command that reached the bus obey it.
    d = _description()
    op = OperatorProfile(kind="steady_push", magnitude_n=0.4, start_s=0.5, ramp_s=0.5)
    sim, controller = build_sim(op)
    base = SafetyLimits.from_description(d)
    limits = SafetyLimits(
        d.joint_names, base.lower_rad, base.upper_rad, np.full(len(d.joints), 1.0)
    )
    sim.body.safety = SafetyStage(limits)
    result = run_sim(sim, controller, 4.0)
    _, n_step = _check_commands_limited(result, limits)
    assert n_step > 0, "the 1 rad/s step limit never engaged: the check proves nothing"
    assert sim.body.safety.counters.clamped_step >= n_step


def test_every_bus_write_is_a_safety_stage_output(monkeypatch: pytest.MonkeyPatch) -> None:
    op = OperatorProfile(kind="steady_push", magnitude_n=0.4, start_s=0.5, ramp_s=0.5)
    sim, controller = build_sim(op)
    stage, bus = sim.body.safety, sim.bus
    from_stage: list[FloatArray] = []
    to_bus: list[FloatArray] = []
    real_apply, real_write = stage.apply, bus.write

    def apply(requested: FloatArray, dt: float) -> FloatArray:
        out = real_apply(requested, dt)
        from_stage.append(out.copy())
        return out

    def write(goal: FloatArray) -> FloatArray:
        to_bus.append(np.array(goal, copy=True))
        return real_write(goal)

    monkeypatch.setattr(stage, "apply", apply)
    monkeypatch.setattr(bus, "write", write)
    result = run_sim(sim, controller, 3.0)
    assert result.fault is None and result.fell is None
    assert len(to_bus) == len(from_stage) == TARE_TICKS + len(result.trace)
    for a, b in zip(to_bus, from_stage, strict=True):
        np.testing.assert_array_equal(a, b)
