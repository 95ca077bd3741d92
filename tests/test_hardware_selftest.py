"""The hardware tests (tests/test_hardware.py) proven on the emulated robot, in the default suite.

``robot-runtime emulate`` stands the robot up in its own process, as the real one is: its ptys
(the Dynamixel bus, or the MIT CAN bus bridged to SLCAN, and the F/T sensor) are handed to
``pytest -m hardware tests/test_hardware.py`` in another process, through the same options an
operator gives for the real ports; the tests of that bus must run and pass, the other bus's be
skipped.  Also here: the options' errors and skips, and the Torque Enable read-back the
Dynamixel tests rely on.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import serial

from drivers.dynamixel import codec
from drivers.dynamixel.bus import ADDR_TORQUE_ENABLE
from robot_runtime.description import load_description
from sim_backend.emulators.dynamixel import DynamixelEmulator
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld
from tests.test_hardware import dynamixel_torque_enable, robot_ids

REPO = Path(__file__).resolve().parents[1]
#: pytest's exit status for a usage error.
USAGE_ERROR = 4


@contextmanager
def emulate(hardware: str, tmp_path: Path) -> Iterator[dict[str, Any]]:
    """``robot-runtime emulate --hardware HARDWARE`` in its own process; yields its JSON line.
    Ended by SIGTERM (by its pid) on the way out; it also stops by itself after 300 s."""
    ports = tmp_path / "ports.json"
    log = tmp_path / "emulate.log"
    with log.open("w") as err:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "robot_runtime",
                "emulate",
                "--hardware",
                hardware,
                "--ports-file",
                str(ports),
                "--duration",
                "300",
            ],
            stdout=subprocess.DEVNULL,
            stderr=err,
            cwd=REPO,
        )
    try:
        deadline = time.monotonic() + 60.0
        while not ports.exists():  # written whole (renamed into place) once the ports serve
            assert proc.poll() is None, f"emulate exited {proc.returncode}: {log.read_text()}"
            assert time.monotonic() < deadline, f"emulate wrote no ports: {log.read_text()}"
            time.sleep(0.05)
        yield json.loads(ports.read_text())
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 0, log.read_text()


def hardware_tests(tmp_path: Path, *options: str) -> subprocess.CompletedProcess[str]:
    """``pytest -q -m hardware tests/test_hardware.py OPTIONS`` in its own process (its own
    temporary folder under ``tmp_path``, no cache written)."""
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-m",
            "hardware",
            "tests/test_hardware.py",
            *options,
            "-p",
            "no:cacheprovider",
            "--basetemp",
            str(tmp_path / "pytest"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )


def outcome_counts(output: str) -> dict[str, int]:
    """The counts of pytest's last line, e.g. ``{"passed": 2, "skipped": 2}``."""
    last = output.strip().splitlines()[-1]
    return {word: int(n) for n, word in re.findall(r"(\d+) (\w+)", last)}


@pytest.mark.slow
@pytest.mark.parametrize(
    ("hardware", "ran", "skipped_option"),
    [
        ("emulated-dynamixel", "dynamixel", "--can-channel"),
        ("emulated-mitcan", "mitcan", "--serial-url"),
    ],
)
def test_hardware_tests_pass_on_the_emulated_robot_in_its_own_process(
    hardware: str, ran: str, skipped_option: str, tmp_path: Path
) -> None:
    with emulate(hardware, tmp_path) as info:
        bus = info["servo_bus"]
        ft = ["--ft-url", info["ft_sensor"]["port"]]
        if bus["kind"] == "dynamixel":
            options = ["--serial-url", bus["port"], *ft]
        else:
            assert bus["interface"] == "slcan"  # the MIT channel, bridged to a pty
            options = ["--can-channel", bus["channel"], "--can-interface", "slcan", *ft]
        result = hardware_tests(tmp_path, *options, "--hardware-config", hardware, "-rA")
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert outcome_counts(result.stdout) == {"passed": 2, "skipped": 2}, output
    for test in (
        "test_run_drives_the_robot_then_turns_torque_off",
        "test_run_refuses_a_description_with_a_servo_the_bus_lacks",
    ):
        assert f"PASSED tests/test_hardware.py::{test}[{ran}]" in output, output
    assert output.count(f"pass {skipped_option}") == 2, output


def test_hardware_tests_are_skipped_naming_the_option_to_pass(tmp_path: Path) -> None:
    result = hardware_tests(tmp_path)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert outcome_counts(result.stdout) == {"skipped": 4}, output
    assert output.count("needs the real robot's dynamixel bus: pass --serial-url") == 2, output
    assert output.count("needs the real robot's mitcan bus: pass --can-channel") == 2, output


@pytest.mark.parametrize(
    ("options", "words"),
    [
        (
            ["--serial-url", "/dev/null", "--hardware-config", "emulated-mitcan"],
            "--hardware-config emulated-mitcan has a mitcan servo bus, but --serial-url is a "
            "dynamixel bus",
        ),
        (
            ["--serial-url", "/dev/null", "--can-channel", "can0", "--ft-url", "/dev/null"],
            "--hardware-config and --ft-url describe one robot",
        ),
        (["--can-channel", "can0", "--hardware-config", "nosuch"], "--hardware-config nosuch: "),
    ],
)
def test_hardware_options_that_do_not_name_one_robot_are_refused(
    options: list[str], words: str, tmp_path: Path
) -> None:
    result = hardware_tests(tmp_path, *options)
    assert result.returncode == USAGE_ERROR, result.stdout + result.stderr
    assert words in result.stderr
    assert "passed" not in result.stdout  # nothing ran


def test_torque_enable_read_back_sees_a_servo_left_on() -> None:
    """The Dynamixel hardware tests' "torque off" check: it reads Torque Enable without writing
    it, sees one servo left on, and reports a servo that does not answer as ``None``."""
    description = load_description("small14")
    world = SimWorld(build_model(description), keyframe="home")
    emu = DynamixelEmulator(world, description, baud=1_000_000, return_delay_time=0).start()
    try:
        ids = robot_ids()
        assert dynamixel_torque_enable(emu.port, 1_000_000, ids) == dict.fromkeys(ids, 0)
        port = serial.serial_for_url(emu.port, baudrate=1_000_000, timeout=0.1)
        try:
            port.write(codec.write(3, ADDR_TORQUE_ENABLE, b"\x01"))
            time.sleep(0.05)  # its status, left unread
        finally:
            port.close()
        assert emu.torque_enabled(3)
        seen = dynamixel_torque_enable(emu.port, 1_000_000, [*ids, 20], timeout_s=0.05)
        assert seen == {**dict.fromkeys(ids, 0), 3: 1, 20: None}
        assert emu.torque_enabled(3)  # only read
    finally:
        emu.close()
