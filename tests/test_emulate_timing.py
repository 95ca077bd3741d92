"""The emulated robot's timing (issue 12): the stand it waits on, the clock of the operator's
push and of ``--fault ...@T`` started by the run taking control, and the bring-up's check of a
loaded bar before the F/T tare.

The multi-process tests run ``robot-runtime emulate`` and, after a real delay, ``robot-runtime
run`` as two separate processes, as a user's two shells do."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from robot_runtime import bringup
from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import load_params
from robot_runtime.control.whole_body import initial_pose
from robot_runtime.description import load_description
from robot_runtime.hardware import load_hardware
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.operator_run import EXIT_FAULT, EXIT_OK, EXIT_REFUSED, run_operator
from sim_backend.emulated import (
    EmulatedOptions,
    EmulatedRobot,
    OperatorFromControl,
    start_emulated,
)
from sim_backend.faults import parse_fault
from sim_backend.operator import OperatorProfile
from tests.test_run import _args, emulated_robot

DT = 0.005


def _robot(options: EmulatedOptions, operator: OperatorProfile | None = None) -> EmulatedRobot:
    description = load_description("small14")
    controller = PaperController(
        SagittalModel.from_description(description), load_params("small14")
    )
    hip, q0 = initial_pose(description, controller)
    return start_emulated(
        description,
        load_hardware("emulated-dynamixel"),
        operator or OperatorProfile(),
        DT,
        hip,
        q0,
        options,
    )


def _joints(robot: EmulatedRobot) -> np.ndarray:
    with robot.locked():
        return np.array(robot.world.data.qpos[robot.index.qpos_adr])


# ---------------------------------------------------------------------- in-process, pure


def test_the_operator_counts_from_the_control_start() -> None:
    push = OperatorProfile(kind="steady_push", magnitude_n=0.4, start_s=0.5, ramp_s=0.5)
    op = OperatorFromControl(push)
    assert op.force_at(30.0) == (0.0, 0.0, 0.0)  # no run in control yet: no push
    op.start_s = 7.0
    assert op.force_at(7.4) == (0.0, 0.0, 0.0)
    assert op.force_at(9.0) == pytest.approx(push.force_at(2.0))
    assert op.force_at(9.0)[0] == pytest.approx(0.4)


def test_a_fault_time_is_marked_timed_only_when_given() -> None:
    joints = load_description("small14").joint_names
    assert parse_fault("heat:J3@5", joints).timed
    assert parse_fault("ft_stop@0", joints).timed
    assert not parse_fault("heat:J3", joints).timed
    assert not parse_fault("crc:1%", joints).timed


@pytest.mark.slow
@pytest.mark.parametrize("stand", [True, False])
def test_the_robot_waits_on_its_stand_until_every_servo_has_torque(stand: bool) -> None:
    """With the stand the pose does not move while torque is off (time and heat go on); the
    control start (every servo torque on) lets go of it and starts the clocks.  Without the
    stand, the limp robot sags: the check that the stand is what holds it."""
    heat = parse_fault("heat:J3@0.5", load_description("small14").joint_names)
    push = OperatorProfile(kind="steady_push", magnitude_n=0.4, start_s=0.0, ramp_s=0.1)
    robot = _robot(EmulatedOptions(stand=stand, faults=(heat,)), push)
    try:
        q0 = _joints(robot)
        for _ in range(round(1.5 / DT)):
            robot.plant.advance(DT)
        sag = float(np.max(np.abs(_joints(robot) - q0)))
        if not stand:
            assert sag > 0.02, sag  # the limp robot falls
            return
        assert sag < 1e-9, sag
        assert robot.on_stand and math.isnan(robot.control_started_s)
        assert robot.plant.elapsed_s == pytest.approx(1.5)
        assert np.all(robot.plant.push == 0.0)  # the operator waits for the run
        # the @0.5 heat has not started: 1.5 s passed, but no run took control
        assert robot.servo_emulator.temperature_c("J3") < 40.0
        # a run enables every servo: the next period starts the clocks
        robot.servo_emulator.all_torque_on = lambda: True  # type: ignore[method-assign]
        robot.plant.advance(DT)
        assert robot.control_started_s == pytest.approx(1.5)
        assert not robot.on_stand
        for _ in range(round(0.6 / DT)):
            robot.plant.advance(DT)
        assert robot.plant.push[0] == pytest.approx(0.4)
        assert robot.servo_emulator.temperature_c("J3") >= 50.0  # heating since 0.5 s in
    finally:
        robot.close()


@pytest.mark.slow
@pytest.mark.parametrize("hardware", ["emulated-dynamixel", "emulated-mitcan"])
def test_a_run_taking_control_through_the_bus_lets_go_of_the_stand(
    hardware: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The real drivers enable the robot (Torque Enable writes, MIT "enter motor mode"
    frames): the emulator sees it on its bus and starts the clocks then."""
    with emulated_robot(tmp_path, hardware) as emu:
        time.sleep(1.0)
        assert emu.robot.on_stand and math.isnan(emu.robot.control_started_s)
        before = emu.robot.plant.elapsed_s
        run_operator(_args(emu, tmp_path / "out", "--yes", "--duration", "0.5"))
        text = capsys.readouterr().out
        started, on_stand = emu.robot.control_started_s, emu.robot.on_stand
    assert "✓ soft start" in text, text
    assert not on_stand
    assert started >= before  # when the run enabled it, not at the start


# ---------------------------------------------------------------------- the loaded-bar check


def test_check_bar_load_warns_then_refuses_naming_the_force() -> None:
    ok = bringup.check_bar_load(np.array([0.03, 0.0, -1.2]), 0.43)
    assert ok.ok and "unloaded" in ok.words and "warning" not in ok.words
    warn = bringup.check_bar_load(np.array([0.15, 0.0, -1.2]), 0.43)
    assert warn.ok and "warning" in warn.words and "0.15 N forward" in warn.words
    bad = bringup.check_bar_load(np.array([-0.4, 0.0, -1.2]), 0.43)
    assert not bad.ok and "0.40 N backward" in bad.words and "let go of the bar" in bad.words
    assert "0.21 N" in bad.words  # the limit: half the envelope
    side = bringup.check_bar_load(np.array([0.0, 0.3, 0.0]), 0.43)
    assert not side.ok and "0.30 N to the left" in side.words
    # no envelope known: a load warns, never refuses
    assert bringup.check_bar_load(np.array([2.0, 0.0, 0.0]), math.inf).ok
    assert not bringup.check_bar_load(np.array([math.nan, 0.0, 0.0]), 0.43).ok


@pytest.mark.slow
@pytest.mark.parametrize(
    ("push_n", "rc", "words"),
    [
        (0.40, EXIT_REFUSED, ("✗ F/T load: the bar is loaded: 0.40 N forward", "refused")),
        (0.15, EXIT_OK, ("✓ F/T load: warning: the bar is loaded: 0.15 N forward",)),
    ],
)
def test_a_loaded_bar_at_the_tare_is_refused_or_warned(
    push_n: float,
    rc: int,
    words: tuple[str, ...],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    with emulated_robot(tmp_path) as emu:  # on its stand until the soft start
        # somebody leans on the bar from before the bring-up until after the tare
        emu.robot.plant.operator = OperatorProfile(
            kind="steady_push", magnitude_n=push_n, start_s=0.0, ramp_s=0.1
        )
        got = run_operator(_args(emu, tmp_path / "out", "--yes", "--duration", "0.5"))
        text = capsys.readouterr().out
        torque = emu.torque_on()
    assert got == rc, text
    for w in words:
        assert w in text, (w, text)
    assert torque == []  # torque off either way
    if rc == EXIT_REFUSED:
        assert "✓ control" not in text


# ---------------------------------------------------------------------- two processes


def _start_emulate(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen[str], Path]:
    ports = tmp_path / "p.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "robot_runtime", "emulate", "--hardware", "emulated-dynamixel",
         "--ports-file", str(ports), "--duration", "120", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 60.0
    while not ports.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            out, err = proc.communicate()
            raise AssertionError(f"emulate did not start: {out}{err}")
        time.sleep(0.05)
    return proc, ports


def _stop(proc: subprocess.Popen[str]) -> str:
    """Stop ``emulate``; returns its standard error."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err


def _run(ports: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robot_runtime", "run", "--hardware", "emulated-dynamixel",
         "--emulated", str(ports), "--yes", "--no-listen", "--out", str(out), *extra],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip


def _summary(out: Path) -> dict[str, object]:
    data: dict[str, object] = json.loads((out / "summary.json").read_text())
    return data


#: Seconds of control of the late runs (the push starts at 0.5 s, the first step ~1 s later).
LATE_RUN_S = 6.0


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [3.0, 6.0])
def test_a_late_run_through_the_wires_steps_with_push_forward(
    delay_s: float, tmp_path: Path
) -> None:
    """emulate, then ``delay_s`` later (the robot waiting with torque off), run: the soft start
    passes (the robot did not sag), the tare is taken unloaded and the push makes steps."""
    proc, ports = _start_emulate(tmp_path, "--scenario", "push_forward")
    try:
        time.sleep(delay_s)
        out = tmp_path / "out"
        ran = _run(ports, out, "--scenario", "push_forward", "--duration", str(LATE_RUN_S))
    finally:
        err = _stop(proc)
    text = ran.stdout + ran.stderr
    assert "✓ soft start" in text, text
    assert "✓ F/T load: bar unloaded" in text, text
    assert "a run took control at" in err, err
    started = float(err.split("a run took control at ")[1].split(" s")[0])
    # the clocks started with the run, not with emulate (its physics may lag the wall clock
    # on a loaded machine, never lead it)
    assert started >= 0.5 * delay_s, started
    summary = _summary(out)
    steps = summary["step_count"]
    assert isinstance(steps, int)
    # the direct sim over the same length of control
    sim_out = tmp_path / "sim"
    sim = subprocess.run(
        [sys.executable, "-m", "robot_runtime", "sim", "--scenario", "push_forward",
         "--duration", str(LATE_RUN_S), "--no-plots", "--quiet", "--out", str(sim_out)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert sim.returncode == 0, sim.stdout + sim.stderr
    sim_steps = _summary(sim_out)["step_count"]
    assert isinstance(sim_steps, int) and sim_steps >= 2
    print(f"late run ({delay_s:.0f} s): {steps} steps through the wires, sim {sim_steps}")
    # the loop's ticks are slower than the emulator's real-time physics on a loaded machine,
    # which gives the push more physics time per tick: at least as many steps, less than twice
    assert max(1, sim_steps - 1) <= steps <= 2 * sim_steps + 2, (steps, sim_steps, text)
    with np.load(out / "trace.npz") as z:
        fx = z["f_x"]
    assert float(np.nanmax(fx)) > 0.3  # the bar force the run reads follows the push


@pytest.mark.slow
def test_a_heat_fault_at_5_s_is_met_by_the_protection_during_control(tmp_path: Path) -> None:
    """``--fault heat:J3@5`` with the run started 6 s after emulate: not refused at bring-up
    (J3 is cool then), the protection acts about 5 s into control."""
    proc, ports = _start_emulate(tmp_path, "--fault", "heat:J3@5")
    try:
        time.sleep(6.0)
        out = tmp_path / "out"
        ran = _run(ports, out, "--duration", "30")
    finally:
        _stop(proc)
    text = ran.stdout + ran.stderr
    assert "✓ supply and temperatures" in text, text
    assert "✓ control" in text, text
    assert ran.returncode == EXIT_FAULT, text
    assert "protection" in text and "J3 (left knee)" in text, text
    with np.load(out / "trace.npz") as z:
        t_end = float(z["t"][-1])
    # the physics never runs ahead of the wall clock: 5 s of it come 5 s into control or later
    assert 4.8 <= t_end < 29.0, t_end
