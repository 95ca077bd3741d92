"""Tests on the real robot: ``robot-runtime run`` through the real drivers on real ports.

Marked ``hardware(BUS)`` and skipped unless the bus's port is given (tests/conftest.py):
``--serial-url`` for the Dynamixel bus, ``--can-channel`` (and ``--can-interface``, default
socketcan) for the MIT CAN bus; ``--ft-url`` and ``--hardware-config`` override the F/T port
and the config (default small14-dynamixel / small14-mitcan); ``--calib`` drives with the
robot's calibration.  How to run them: docs/hardware-tests.md.

THE ROBOT MUST HANG IN ITS HARNESS, feet clear of the floor, the bar unloaded, and someone at
the power switch.  The drive turns torque on, moves the joints to the controller's initial pose
at 20 % speed and holds the closed loop for 5 s with nobody pushing the bar (the controller
stands by in double support); the refusal never turns torque on.  A Ctrl-C during the drive
holds the robot for 0.5 s, then turns torque off.

What "torque off at the end" means per bus: the Dynamixel servos' Torque Enable register is
read back after the run on a port opened for that alone (no write: a fresh bus's configure
would itself turn torque off first); the MIT protocol has no register to read back, so there
the check is that the driver's *exit motor mode* at the end was answered by every actuator (it
records a ``torque_off`` event, and a ``*_failed`` event if any actuator stayed silent).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import serial

from drivers.dynamixel import codec
from drivers.dynamixel.bus import ADDR_TORQUE_ENABLE
from robot_runtime import bringup
from robot_runtime.description import load_description
from robot_runtime.operator_run import EXIT_OK, EXIT_REFUSED, add_run_arguments, run_operator
from robot_runtime.recording import read_recording

if TYPE_CHECKING:
    from tests.conftest import HardwareTarget

ROBOT = "small14"
DURATION_S = 5.0
#: A servo id the robot's bus does not have (ids 1-14 are the robot's).
ABSENT_ID = 20
#: The bring-up steps ``run`` prints, in order, then the control and the run's verdict.
STEPS = (
    "open the ports",
    "scan",
    "calibration",
    "supply and temperatures",
    "bus settings",
    "F/T tare",
    "soft start",
    "control",
    "run: ok",
)
#: The verdict an emulated rehearsal may print instead of ``run: ok``: its emulators are Python
#: threads on a shared machine, which may not keep 200 Hz (a real robot must).
EMULATED_VERDICT = "⚠ run: did not keep its rate"
BUSES = [
    pytest.param("dynamixel", marks=pytest.mark.hardware("dynamixel"), id="dynamixel"),
    pytest.param("mitcan", marks=pytest.mark.hardware("mitcan"), id="mitcan"),
]


def run(target: HardwareTarget, *extra: str) -> int:
    """``robot-runtime run --hardware CONFIG`` with the target's ports, in this process (so a
    Ctrl-C reaches run's own handler: hold, then torque off)."""
    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    return run_operator(
        parser.parse_args(["--hardware", target.config, "--no-listen", *target.port_args, *extra])
    )


def dynamixel_torque_enable(
    url: str, baud: int, ids: Iterable[int], *, timeout_s: float = 0.1, tries: int = 3
) -> dict[int, int | None]:
    """Each servo's Torque Enable register (0 off, 1 on), read with the driver's codec on
    ``url`` opened for this alone; ``None`` for a servo that never gave a clean reply.  Only
    reads: nothing is written to the servos.

    Raises:
        serial.SerialException: the port cannot be opened (still held by a bus?).
    """
    values: dict[int, int | None] = {}
    port = serial.serial_for_url(url, baudrate=baud, timeout=timeout_s / 10, exclusive=True)
    try:
        for sid in ids:
            values[sid] = None
            for _ in range(tries):
                port.reset_input_buffer()
                port.write(codec.read(sid, ADDR_TORQUE_ENABLE, 1))
                reply = _status_of(port, sid, timeout_s)
                if reply is not None and reply.error_number == 0 and len(reply.data) == 1:
                    values[sid] = reply.data[0]
                    break
    finally:
        port.close()
    return values


def _status_of(port: serial.SerialBase, sid: int, timeout_s: float) -> codec.StatusPacket | None:
    stream = codec.PacketStream(max_length=64)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        chunk = port.read(port.in_waiting or 1)
        if not chunk:
            continue
        stream.feed(chunk)
        while True:
            try:
                packet = stream.next_packet()
            except codec.ProtocolError:
                continue
            if packet is None:
                break
            if packet.is_status and packet.id == sid:
                return codec.StatusPacket.from_packet(packet)
    return None


def robot_ids() -> list[int]:
    """The servo ids of the robot's joints (its description's)."""
    return sorted(sid for sid, _ in bringup.expected_servos(load_description(ROBOT)).values())


def assert_dynamixel_torque_off(target: HardwareTarget) -> None:
    sb = target.hardware.servo_bus
    torque = dynamixel_torque_enable(sb.port, sb.baud, robot_ids())
    assert torque == dict.fromkeys(robot_ids(), 0), f"Torque Enable per servo id: {torque}"


@pytest.mark.parametrize("bus", BUSES)
def test_run_drives_the_robot_then_turns_torque_off(
    bus: str, hardware_target: HardwareTarget, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The whole drive: bring-up, soft start, 5 s of closed loop standing by, torque off.

    The robot must hang in its harness, feet clear, the bar unloaded; nobody pushes it."""
    assert hardware_target.bus == bus
    out = tmp_path / "out"
    rec_path = tmp_path / "run.rrlog"
    calib = () if hardware_target.calib is None else ("--calib", hardware_target.calib)
    rc = run(
        hardware_target,
        *calib,
        "--yes",
        "--duration",
        f"{DURATION_S:g}",
        "--out",
        str(out),
        "--record",
        str(rec_path),
    )
    text = capsys.readouterr().out
    assert rc == EXIT_OK, text
    where = 0
    rehearsal = hardware_target.hardware.name.startswith("emulated")
    for step in STEPS:  # every step passed, in order
        at = text.find(f"✓ {step}", where)
        if at < 0 and step == "run: ok" and rehearsal:
            at = text.find(EMULATED_VERDICT, where)
        assert at >= 0, f"no '✓ {step}' after the previous step:\n{text}"
        where = at
    assert "✗" not in text, text
    assert any("| steps" in line for line in text.splitlines()), text  # status lines
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok", summary["fault"]
    assert summary["hardware"] == hardware_target.hardware.name
    assert summary["bringup"] == "ok"
    assert summary["duration_s"] == pytest.approx(DURATION_S)
    assert (out / "trace.npz").exists()
    events = [e["event"] for e in summary["events"]]
    assert "torque_off" in events, events
    assert not [e for e in events if e.endswith("_failed")], summary["events"]
    # the recording holds every tick of the run, whole
    rec = read_recording(rec_path)
    assert rec.tail is None, rec.tail
    counts = rec.counts()
    ticks = round(DURATION_S / summary["control_dt_s"])
    assert counts["telemetry"] == ticks, counts
    assert counts["state"] >= ticks and counts["command"] >= ticks, counts
    if bus == "dynamixel":
        assert_dynamixel_torque_off(hardware_target)


@pytest.mark.parametrize("bus", BUSES)
def test_run_refuses_a_description_with_a_servo_the_bus_lacks(
    bus: str, hardware_target: HardwareTarget, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A description whose last joint is servo id 20 (the bus has 1-14): refused at the scan,
    naming the joint, before torque is ever enabled."""
    assert hardware_target.bus == bus
    source = Path(__file__).resolve().parents[1] / "configs" / "robots" / f"{ROBOT}.toml"
    text = source.read_text()
    assert text.count("servo_id = 14\n") == 1
    robot = tmp_path / f"{ROBOT}_extra.toml"
    robot.write_text(text.replace("servo_id = 14\n", f"servo_id = {ABSENT_ID}\n"))
    joint = next(j.name for j in load_description(str(robot)).joints if j.servo_id == ABSENT_ID)
    out = tmp_path / "out"
    rc = run(hardware_target, "--robot", str(robot), "--yes", "--duration", "2", "--out", str(out))
    printed = capsys.readouterr().out
    assert rc == EXIT_REFUSED, printed
    assert "✓ open the ports" in printed, printed
    assert f"✗ scan: joint {joint}: no servo answers at id {ABSENT_ID}" in printed, printed
    assert "robot-runtime: refused: " in printed
    assert "soft start" not in printed  # torque was never enabled
    assert not (out / "summary.json").exists()
    if bus == "dynamixel":
        assert_dynamixel_torque_off(hardware_target)
