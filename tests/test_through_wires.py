"""The whole robot through the wires: real drivers, byte-exact emulators, MuJoCo.

Each run is paced in real time (the emulators pace wire time, the F/T sensor streams in wall
time), so these tests cost their simulated duration or a little more.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from robot_runtime import session
from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.hardware import HardwareConfig, load_hardware
from robot_runtime.loop import LoopResult
from sim_backend.emulated import EmulatedOptions
from sim_backend.faults import parse_fault
from sim_backend.operator import OperatorProfile

DT = 0.005


def patient(hardware: str) -> HardwareConfig:
    """``hardware`` with an F/T sensor allowed 1 s of silence (default 0.2 s): for the tests
    that are not about the sensor, so that a stall of a shared machine is not taken for a
    stopped stream."""
    hw = load_hardware(hardware)
    return replace(hw, ft_sensor=replace(hw.ft_sensor, stale_timeout_ms=1000.0))


@pytest.fixture(scope="module")
def small14() -> RobotDescription:
    return load_description("small14")


@pytest.fixture(scope="module")
def params() -> ControllerParams:
    return load_params("small14")


def _scenario_operator(name: str, params: ControllerParams) -> tuple[OperatorProfile, float]:
    """A scenario's operator profile and duration (s), as ``robot-runtime sim`` reads them."""
    from robot_runtime.config import Table
    from robot_runtime.scenario import load_scenario
    from sim_backend.operator import parse_operator

    sc = load_scenario(name)
    table = sc.operator or Table({}, sc.source, "operator")
    operator = parse_operator(table, seed=sc.seed, envelope_n=params.push_envelope_n)
    return operator, sc.duration_s


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["push_forward", "push_then_pull"])
@pytest.mark.parametrize(
    ("hardware", "transport"),
    [
        ("emulated-dynamixel", "pty"),
        ("emulated-dynamixel", "link"),  # the servo chain on an in-process emu:// port
        ("emulated-mitcan", "pty"),
    ],
)
def test_scenario_through_the_wires_steps_like_the_direct_sim(
    scenario: str,
    hardware: str,
    transport: str,
    small14: RobotDescription,
    params: ControllerParams,
) -> None:
    import numpy as np

    operator, duration = _scenario_operator(scenario, params)
    direct = session.run_sim_session(small14, params, operator, duration, DT)
    wired = session.run_emulated_session(
        small14,
        params,
        patient(hardware),
        operator,
        duration,
        DT,
        options=EmulatedOptions(servo_transport=transport),
        ft_timeout_s=1.0,
    )
    assert direct.fault is None and direct.fell is None
    assert wired.fault is None, wired.fault
    assert wired.fell is None, wired.fell
    assert len(wired.trace) == round(duration / DT)
    assert len(direct.steps) >= 3
    assert abs(len(wired.steps) - len(direct.steps)) <= 1, (len(wired.steps), len(direct.steps))
    directions = [s.direction > 0 for s in wired.steps]
    if scenario == "push_forward":
        assert all(directions)
    else:  # forward while pushed, then backward once pulled: never mixed
        assert directions[0] and not directions[-1], directions
        first_back = directions.index(False)
        assert all(directions[:first_back]) and not any(directions[first_back:]), directions
        assert [s.direction > 0 for s in direct.steps].count(False) >= 1
    s = session.summarise_session(wired, params, small14.name, "wired", DT)
    assert s["cop_inside_fraction"]["double_support"] >= 0.99
    # the bar force the real F/T driver reports follows the operator's push
    fx, push = wired.column("f_x"), wired.column("push_x")
    plateau = np.abs(push) > 0.39
    assert np.median(np.abs(fx[plateau] - push[plateau])) < 0.05


def _run_faulted(
    small14: RobotDescription,
    params: ControllerParams,
    hardware: str,
    spec: str,
    duration: float = 4.0,
) -> LoopResult:
    fault = parse_fault(spec, small14.joint_names)
    about_the_sensor = spec.startswith("ft_")
    return session.run_emulated_session(
        small14,
        params,
        load_hardware(hardware) if about_the_sensor else patient(hardware),
        OperatorProfile(),
        duration,
        DT,
        options=EmulatedOptions(faults=(fault,)),
        ft_timeout_s=None if about_the_sensor else 1.0,
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    ("hardware", "spec", "words"),
    [
        # the other faults, and 1 % corrupted packets, are tests/test_run.py's fault matrix
        # through the operator's run (the same drivers and loop, more checked)
        ("emulated-dynamixel", "overheat:J3@1.5", ("J3", "overheat")),
        ("emulated-mitcan", "overheat:J3@1.5", ("J3",)),
    ],
)
def test_a_latched_servo_ends_the_session_in_a_named_error_and_torque_off(
    hardware: str,
    spec: str,
    words: tuple[str, ...],
    small14: RobotDescription,
    params: ControllerParams,
) -> None:
    t0 = time.monotonic()
    r = _run_faulted(small14, params, hardware, spec)
    assert time.monotonic() - t0 < 30.0  # never a hang
    assert r.fault is not None, f"{spec}: the run ended without a fault"
    for w in words:
        assert w.lower() in r.fault.lower(), (spec, r.fault)
    events = [e for _, e, _ in r.events]
    assert "estop" in events or "torque_off" in events
    # fault times count from the control start (the loop's enable); the loop's clock starts
    # after the 0.1 s tare
    assert 1.35 <= r.trace[-1, 0] < 2.5  # stopped shortly after the fault, not before


@pytest.mark.slow
def test_emulate_command_serves_ports_that_scan_finds(tmp_path: Path) -> None:
    ports = tmp_path / "ports.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "robot_runtime",
            "emulate",
            "--hardware",
            "emulated-dynamixel",
            "--ports-file",
            str(ports),
            "--duration",
            "20",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        info = json.loads(line)
        assert info == json.loads(ports.read_text())
        port = info["servo_bus"]["port"]
        assert os.path.exists(port)
        assert os.path.exists(info["ft_sensor"]["port"])
        out = subprocess.run(
            [sys.executable, "-m", "robot_runtime", "scan", "--port", port, "--baud", "1000000"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        rows = [r for r in out.stdout.splitlines()[1:] if r.strip()]
        assert len(rows) == 14
        assert all("XL430-W250" in r for r in rows)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    assert proc.returncode == 0


def test_fault_grammar_errors_name_the_spec(small14: RobotDescription) -> None:
    from robot_runtime.errors import ConfigError

    assert parse_fault("overheat:J3@5", small14.joint_names).joint == "J3"
    assert parse_fault("crc:1%", small14.joint_names).rate == pytest.approx(0.01)
    assert parse_fault("bus_gone@10", small14.joint_names).at_s == 10.0
    for bad in (
        "overheat@5",
        "crc:x%",
        "boil:J1",
        "drop:J99@1",
        "ft_stop:J1@2",
        "overheat:J3@-1",
        "crc:0%",
    ):
        with pytest.raises(ConfigError) as info:
            parse_fault(bad, small14.joint_names)
        assert bad in str(info.value)


@pytest.mark.slow
def test_bus_doctor_and_calibration_commands_against_the_emulator(tmp_path: Path) -> None:
    ports = tmp_path / "ports.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "robot_runtime",
            "emulate",
            "--hardware",
            "emulated-dynamixel",
            "--ports-file",
            str(ports),
            "--duration",
            "40",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "robot_runtime", *args],
            capture_output=True,
            text=True,
            timeout=60,
        )

    try:
        assert proc.stdout is not None
        json.loads(proc.stdout.readline())
        doctor = cli("bus-doctor", "--hardware", "emulated-dynamixel", "--emulated", str(ports))
        assert doctor.returncode == 0, doctor.stdout + doctor.stderr
        assert "return delay: 0 µs on every servo" in doctor.stdout  # the driver fixed 500 µs
        assert "achievable loop rate" in doctor.stdout
        rate = int(doctor.stdout.split("achievable loop rate: ")[1].split(" Hz")[0])
        assert 100 < rate < 300  # a 14-servo cycle at 1 Mbaud: wire limit 246 Hz
        sim_cal = Path(__file__).parents[1] / "configs" / "calibration" / "small14-sim.toml"
        verify = cli(
            "calibrate",
            "verify",
            "--hardware",
            "emulated-dynamixel",
            "--emulated",
            str(ports),
            "--calib",
            str(sim_cal),
        )
        assert verify.returncode == 0, verify.stdout + verify.stderr
        assert "ok" in verify.stdout
        cal = tmp_path / "small14.toml"
        cal.write_text(sim_cal.read_text())
        ft = cli(
            "calibrate",
            "ft",
            "--hardware",
            "emulated-dynamixel",
            "--emulated",
            str(ports),
            "--calib",
            str(cal),
            "--yes",
            "--samples",
            "10",
        )
        assert ft.returncode == 0, ft.stdout + ft.stderr
        assert "previous kept as" in ft.stdout
        from calib.fileio import list_backups, load_calibration

        assert len(list_backups(cal)) == 1
        tared = load_calibration(cal)
        assert any(abs(b) > 1e-6 for b in tared.ft[0].bias)  # the sensor's weight was tared
        bad = cli(
            "calibrate",
            "verify",
            "--hardware",
            "emulated-dynamixel",
            "--emulated",
            str(tmp_path / "missing.json"),
            "--calib",
            str(cal),
        )
        assert bad.returncode == 2
        assert "missing.json" in bad.stderr and "Traceback" not in bad.stderr
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
