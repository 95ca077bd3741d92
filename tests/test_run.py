"""``robot-runtime run``: the guided bring-up and the closed loop, against the emulated robot
started in-process (MuJoCo behind byte-exact emulators, stepped in real time by a thread as
``robot-runtime emulate`` does), and the pure checks of :mod:`robot_runtime.bringup`."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robot_runtime import bringup
from robot_runtime.body import Body
from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import load_params
from robot_runtime.control.whole_body import initial_pose
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.hardware import load_hardware
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.operator_run import (
    EXIT_FAULT,
    EXIT_OK,
    EXIT_REFUSED,
    add_run_arguments,
    run_operator,
)
from sim_backend.emulated import EmulatedOptions, EmulatedRobot, start_emulated, wait_forever
from sim_backend.emulators.dynamixel import DynamixelEmulator
from sim_backend.operator import OperatorProfile

HARDWARE = "emulated-dynamixel"


@dataclass
class Emulated:
    robot: EmulatedRobot
    ports: Path
    description: RobotDescription
    hardware: str = HARDWARE
    stop: threading.Event = field(default_factory=threading.Event)

    def joint_of(self, servo_id: int) -> str:
        return next(j.name for j in self.description.joints if j.servo_id == servo_id)

    @property
    def servos(self) -> DynamixelEmulator:
        emu = self.robot.servo_emulator
        assert isinstance(emu, DynamixelEmulator)
        return emu

    def torque_on(self) -> list[str]:
        """The joints whose servo or actuator has torque on (a dropped servo is not asked)."""
        emu = self.robot.servo_emulator
        if isinstance(emu, DynamixelEmulator):
            return [self.joint_of(i) for i in emu.servo_ids() if emu.torque_enabled(i)]
        return [j for j in emu.joint_names if emu.motor_mode(j)]

    def any_torque_on(self) -> bool:
        return bool(self.torque_on())


@contextlib.contextmanager
def emulated_robot(
    tmp_path: Path, hardware: str = HARDWARE, options: EmulatedOptions | None = None
) -> Iterator[Emulated]:
    """The emulated robot in its own stepping thread, as `robot-runtime emulate` runs it: on
    its stand until a run takes control (``options``: those of emulate by default)."""
    description = load_description("small14")
    controller = PaperController(
        SagittalModel.from_description(description), load_params("small14")
    )
    hip, q0 = initial_pose(description, controller)
    robot = start_emulated(
        description,
        load_hardware(hardware),
        OperatorProfile(),
        0.005,
        hip,
        q0,
        options or EmulatedOptions(stand=True),
    )
    ports = tmp_path / "ports.json"
    ports.write_text(json.dumps(robot.ports()) + "\n")
    emu = Emulated(robot, ports, description, hardware)
    stepper = threading.Thread(target=wait_forever, args=(emu.stop, robot, 0.005), daemon=True)
    stepper.start()
    try:
        yield emu
    finally:
        emu.stop.set()
        stepper.join(timeout=10)
        robot.close()


@pytest.fixture
def emulated(tmp_path: Path) -> Iterator[Emulated]:
    with emulated_robot(tmp_path) as emu:
        yield emu


def _args(emu: Emulated, out: Path, *extra: str) -> argparse.Namespace:
    """``run``'s arguments; without ``--listen`` in ``extra``, no services (``--no-listen``:
    the default endpoint may be taken on a shared machine)."""
    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    listen = () if "--listen" in extra else ("--no-listen",)
    return parser.parse_args(
        ["--hardware", emu.hardware, "--emulated", str(emu.ports), "--out", str(out), *listen,
         *extra]
    )  # fmt: skip


@pytest.fixture
def no_enable(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if anything enables torque through the body."""

    def refuse(self: Body, t: float = math.nan) -> None:
        raise AssertionError("torque was enabled")

    monkeypatch.setattr(Body, "enable", refuse)


@pytest.mark.slow
def test_run_brings_up_runs_and_writes_summary(
    emulated: Emulated, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    rec_path = tmp_path / "run.rrlog"
    rc = run_operator(_args(emulated, out, "--yes", "--duration", "4", "--record", str(rec_path)))
    text = capsys.readouterr().out
    assert rc == EXIT_OK, text
    for step in (
        "open the ports",
        "scan",
        "calibration",
        "supply and temperatures",
        "bus settings",
        "F/T tare",
        "soft start",
        "control",
    ):
        assert f"✓ {step}" in text, text
    # the verdict: ok, or (the emulators are Python threads on a shared machine) the warning
    # of a run that did not keep its 200 Hz; either way the run did what was asked
    summary = json.loads((out / "summary.json").read_text())
    verdict = "✓ run: ok" if summary["rate"]["kept"] else "⚠ run: did not keep its rate"
    assert verdict in text, text
    assert "✗" not in text
    assert "firmware v" in text
    status = [line for line in text.splitlines() if "| steps" in line]
    assert len(status) >= 4  # about every 0.5 s over 4 s
    assert "hottest" in status[0] and "Hz" in status[0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok"
    assert summary["duration_s"] == pytest.approx(4.0)
    assert summary["hardware"] == HARDWARE
    assert (out / "trace.npz").exists()
    assert not emulated.any_torque_on()  # torque off at the end
    # the recording holds every tick of the run, whole, and how it ended
    from robot_runtime.recording import read_recording

    rec = read_recording(rec_path)
    assert rec.tail is None
    counts = rec.counts()
    ticks = round(4.0 * 200)
    assert counts["telemetry"] == ticks
    assert counts["state"] >= ticks and counts["command"] >= ticks
    assert counts["event"] >= 1


@pytest.mark.slow
def test_ctrl_c_holds_then_turns_torque_off(
    emulated: Emulated,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    out = tmp_path / "out"
    rc_box: list[int] = []
    from robot_runtime import operator_run
    from robot_runtime.loop import trace_columns

    i_t = trace_columns(emulated.description.joint_names).index("t")
    real_printer = operator_run.status_printer
    sent: list[float] = []

    def printer(*args: Any, **kwargs: Any) -> Any:
        status_line = real_printer(*args, **kwargs)

        def hook(row: np.ndarray) -> None:
            if not sent and row[i_t] >= 1.5:  # 1.5 s into control: the operator's Ctrl-C
                sent.append(float(row[i_t]))
                os.kill(os.getpid(), signal.SIGINT)
            status_line(row)

        return hook

    monkeypatch.setattr(operator_run, "status_printer", printer)
    rc_box.append(run_operator(_args(emulated, out, "--yes")))
    text = capsys.readouterr().out
    assert rc_box == [EXIT_OK], text
    assert "stopped by the operator" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok"
    with np.load(out / "trace.npz") as z:
        t_end = float(z["t"][-1])
    assert sent and sent[0] <= t_end < sent[0] + 1.0  # stopped at the Ctrl-C
    events = [e["event"] for e in summary["events"]]
    assert "hold" in events and "torque_off" in events
    assert events.index("hold") < events.index("torque_off")
    assert not emulated.any_torque_on()


@pytest.mark.slow
def test_the_estop_service_holds_then_turns_torque_off(
    emulated: Emulated,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from robot_runtime import operator_run
    from robot_runtime.loop import trace_columns
    from robot_runtime.remote.brain_cli import free_port
    from robot_runtime.transport.keys import Keys
    from robot_runtime.transport.link import Link, LinkSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    i_t = trace_columns(emulated.description.joint_names).index("t")
    real_printer = operator_run.status_printer
    in_control = threading.Event()
    replies: dict[str, tuple[bool, str]] = {}

    def printer(*args: Any, **kwargs: Any) -> Any:
        status_line = real_printer(*args, **kwargs)

        def hook(row: np.ndarray) -> None:
            if row[i_t] >= 1.0:
                in_control.set()
            status_line(row)

        return hook

    def operator_at_another_terminal() -> None:
        if not in_control.wait(60.0):
            return
        link = Link(LinkSettings(connect=(endpoint,)), Keys.for_robot("small14"), "dashboard")
        try:
            for name in ("status", "enable", "estop"):
                replies[name] = link.call(name, "", 5.0)
        finally:
            link.close()

    monkeypatch.setattr(operator_run, "status_printer", printer)
    caller = threading.Thread(target=operator_at_another_terminal, daemon=True)
    caller.start()
    rc = run_operator(_args(emulated, out, "--yes", "--listen", endpoint, "--duration", "30"))
    caller.join(10.0)
    text = capsys.readouterr().out
    assert rc == EXIT_OK, text
    assert f"✓ services: estop, disable and status on {endpoint}" in text
    ok, status = replies["status"]
    assert ok and json.loads(status)["mode"] == "control" and json.loads(status)["t"] >= 1.0
    ok, words = replies["enable"]
    assert not ok and "body node's service" in words
    assert replies["estop"][0], replies
    assert "stopped by estop (service): held, then torque off" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["duration_s"] < 20.0
    events = [e["event"] for e in summary["events"]]
    assert events.index("hold") < events.index("torque_off")
    assert not emulated.any_torque_on()


def _refused(emu: Emulated, tmp_path: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> str:
    rc = run_operator(_args(emu, tmp_path / "out", "--yes", "--duration", "2", *extra))
    text = capsys.readouterr().out
    assert rc == EXIT_REFUSED, text
    assert "refused" in text
    assert not (tmp_path / "out" / "summary.json").exists()
    assert not emu.any_torque_on()
    return text


@pytest.mark.slow
@pytest.mark.usefixtures("no_enable")
def test_refuses_a_missing_servo(
    emulated: Emulated, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    emulated.servos.remove_servo(5)
    text = _refused(emulated, tmp_path, capsys)
    assert f"✗ scan: joint {emulated.joint_of(5)}: no servo answers at id 5" in text


@pytest.mark.slow
@pytest.mark.usefixtures("no_enable")
def test_refuses_a_wrong_model(
    emulated: Emulated, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import dataclasses

    servo = next(s for s in emulated.servos._servos if s.sid == 3)
    servo.table = dataclasses.replace(servo.table, number=1200)  # answers ping as an XL330
    text = _refused(emulated, tmp_path, capsys)
    assert (
        f"✗ scan: joint {emulated.joint_of(3)}: servo id 3 is a XL330-M288, the description "
        "says XL430-W250" in text
    )


@pytest.mark.slow
@pytest.mark.usefixtures("no_enable")
def test_refuses_a_voltage_out_of_range(
    emulated: Emulated, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    servo = emulated.servos._servos[6]
    servo.voltage_units = 55  # 5.5 V: an XL430 on a 5 V supply
    text = _refused(emulated, tmp_path, capsys)
    joint = emulated.joint_of(servo.sid)
    assert f"✗ supply and temperatures: joint {joint}: input voltage 5.5 V outside 6.5-12.0 V" in (
        text
    )


@pytest.mark.slow
@pytest.mark.usefixtures("no_enable")
def test_refuses_a_description_with_an_extra_servo(
    emulated: Emulated, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    robot = tmp_path / "small14_extra.toml"
    text = (Path(__file__).resolve().parents[1] / "configs/robots/small14.toml").read_text()
    robot.write_text(text.replace("servo_id = 14", "servo_id = 20", 1))
    out = _refused(emulated, tmp_path, capsys, "--robot", str(robot))
    joint = next(j.name for j in load_description(str(robot)).joints if j.servo_id == 20)
    assert f"joint {joint}: no servo answers at id 20" in out


@pytest.mark.slow
@pytest.mark.usefixtures("no_enable")
def test_refuses_a_calibration_that_does_not_match_the_servos(
    emulated: Emulated, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import dataclasses

    from calib.fileio import save_calibration
    from calib.model import calibration_from_description

    d = emulated.description
    cal = calibration_from_description(d, "small14-test")
    # J5's recorded range is far from where its servo is: a horn re-mounted since, say
    adr = emulated.robot.index.qpos_adr[d.joint_names.index("J5")]
    q = float(emulated.robot.world.data.qpos[adr])
    j5 = next(j for j in d.joints if j.name == "J5")
    lo, hi = (q + 0.3, q + 0.4) if q + 0.4 < j5.upper_rad else (q - 0.4, q - 0.3)
    joints = tuple(
        dataclasses.replace(c, lower_rad=lo, upper_rad=hi) if c.joint == "J5" else c
        for c in cal.joints
    )
    path = tmp_path / "small14-test.toml"
    save_calibration(dataclasses.replace(cal, joints=joints), path, description=d)
    text = _refused(emulated, tmp_path, capsys, "--calib", str(path))
    line = next(x for x in text.splitlines() if x.startswith("✗ calibration"))
    assert "joint J5" in line and "calibrate servos" in line, line
    assert "joint J4" not in line


@pytest.mark.slow
@pytest.mark.usefixtures("no_enable")
def test_refuses_when_the_service_endpoint_is_taken(
    emulated: Emulated, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        endpoint = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        text = _refused(emulated, tmp_path, capsys, "--listen", endpoint)
    line = next(x for x in text.splitlines() if x.startswith("✗ services"))
    assert endpoint in line and "--no-listen" in line, line


@pytest.mark.slow
@pytest.mark.usefixtures("no_enable")
def test_refuses_when_the_operator_does_not_confirm_the_tare(
    emulated: Emulated,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr("robot_runtime.terminal.stdin_is_terminal", lambda: True)
    monkeypatch.setattr("builtins.input", lambda prompt: "n")
    rc = run_operator(_args(emulated, tmp_path / "out", "--duration", "2"))
    text = capsys.readouterr().out
    assert rc == EXIT_REFUSED
    assert "✗ F/T tare: the operator did not confirm" in text
    assert not emulated.any_torque_on()


# ---------------------------------------------------------------------- pure checks

EXPECTED = {"J1": (1, "XL430-W250"), "J2": (2, "XL430-W250")}


def test_check_scan_names_the_joint_and_both_models() -> None:
    ok = bringup.check_scan(
        EXPECTED, [bringup.Found(1, "XL430-W250", 46), bringup.Found(2, "XL430-W250", 46)]
    )
    assert ok.ok and "2 of 2" in ok.words and "v46" in ok.words
    missing = bringup.check_scan(EXPECTED, [bringup.Found(1, "XL430-W250", 46)])
    assert not missing.ok and "joint J2: no servo answers at id 2" in missing.words
    wrong = bringup.check_scan(
        EXPECTED, [bringup.Found(1, "XL430-W250", 46), bringup.Found(2, "XL330-M288", 46)]
    )
    assert not wrong.ok
    assert "joint J2: servo id 2 is a XL330-M288, the description says XL430-W250" in wrong.words
    assert wrong.line().startswith("✗ scan: ")


def test_check_supply_voltage_and_temperature() -> None:
    names = ("J1", "J2")
    warn = [57.0, 57.0]
    good = bringup.check_supply(
        names, "XL430-W250", np.array([11.1, 11.0]), np.array([30, 31.0]), warn
    )
    assert good.ok and "hottest J2 31.0" in good.words
    low = bringup.check_supply(
        names, "XL430-W250", np.array([11.1, 5.0]), np.array([30, 31.0]), warn
    )
    assert not low.ok and "joint J2: input voltage 5.0 V outside 6.5-12.0 V" in low.words
    high = bringup.check_supply(
        names, "XL330-M288", np.array([7.4, 5.0]), np.array([30, 31.0]), warn
    )
    assert not high.ok and "joint J1: input voltage 7.4 V outside 3.7-6.0 V" in high.words
    hot = bringup.check_supply(
        names, "XL430-W250", np.array([11.1, 11.1]), np.array([58, 31.0]), warn
    )
    assert not hot.ok and "joint J1: temperature 58.0 °C" in hot.words
    unknown = bringup.check_supply(names, None, np.full(2, math.nan), np.full(2, math.nan), warn)
    assert unknown.ok and "not reported" in unknown.words
    assert bringup.voltage_range("XM430-W350") == (10.0, 14.8)
    assert bringup.voltage_range("AK80-9") is None


@dataclass
class _Doctor:
    problems: list[str]
    return_delay_us: dict[str, float]
    latency_timer_ms: float | None
    predicted_rate_hz: float = 230.0


def test_check_bus_settings_refuses_with_the_fix() -> None:
    ok = bringup.check_bus_settings(_Doctor([], {"J1": 0.0}, 1.0))
    assert ok.ok and "latency timer 1 ms" in ok.words
    slow = bringup.check_bus_settings(
        _Doctor(
            ["the USB adapter's latency timer is 16 ms: ... Fix: `echo 1 | sudo tee`"], {}, 16.0
        )
    )
    assert not slow.ok and "Fix" in slow.words
    rate = bringup.check_bus_settings(
        _Doctor(["the bus allows 150 Hz, less than"], {}, None, 150.0)
    )
    assert rate.ok and "warning" in rate.words
    assert bringup.check_bus_settings(None).ok


def test_confirm_tare() -> None:
    assert bringup.confirm_tare(True, lambda q: "n").ok
    assert bringup.confirm_tare(False, lambda q: "yes").ok
    assert not bringup.confirm_tare(False, lambda q: "").ok

    def eof(q: str) -> str:
        raise EOFError

    assert not bringup.confirm_tare(False, eof).ok


@dataclass
class _Check:
    joint: str
    problems: tuple[str, ...]


@dataclass
class _Report:
    ok: bool
    robot_id: str
    problems: tuple[str, ...] = ()
    checks: tuple[Any, ...] = ()


def test_check_calibration_names_the_joint() -> None:
    assert bringup.check_calibration(None).ok
    assert bringup.check_calibration(_Report(True, "small14-001")).ok
    bad = bringup.check_calibration(
        _Report(
            False, "small14-001", checks=(_Check("J4", ("present position 1.2 rad is outside",)),)
        )
    )
    assert not bad.ok and "joint J4: present position" in bad.words


# ---------------------------------------------------------------------- faults during the run

#: Seconds of control (after the tare) at which a fault is injected.
FAULT_AT_S = 1.0
#: Every joint (the expected torque state when the bus is gone).
ALL = ("*",)


@dataclass
class Ran:
    rc: int
    text: str
    summary: dict[str, Any]
    trace: dict[str, Any]
    recording: Any


def _run_with(
    emu: Emulated,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    spec: str | None,
    duration_s: float = 6.0,
    extra: tuple[str, ...] = (),
) -> Ran:
    """``run --yes --record`` on ``emu``; an operator pushes the bar forward (0.4 N) from 0.2 s
    of control, and the fault ``spec`` is injected into the emulator at :data:`FAULT_AT_S`
    (the fault's own ``@TIME`` counts from there)."""
    from robot_runtime import operator_run
    from robot_runtime.loop import trace_columns
    from robot_runtime.recording import read_recording
    from sim_backend.faults import parse_fault

    fault = parse_fault(spec, emu.description.joint_names) if spec else None
    i_t = trace_columns(emu.description.joint_names).index("t")
    real_printer = operator_run.status_printer
    done: set[str] = set()

    def printer(*args: Any, **kwargs: Any) -> Any:
        status_line = real_printer(*args, **kwargs)

        def hook(row: np.ndarray) -> None:
            t = float(row[i_t])
            plant = emu.robot.plant
            if "push" not in done and t >= 0.2:
                done.add("push")
                plant.operator = OperatorProfile(
                    kind="steady_push", magnitude_n=0.4, start_s=plant.elapsed_s, ramp_s=0.5
                )
            if fault is not None and "fault" not in done and t >= FAULT_AT_S:
                done.add("fault")
                emu.robot.inject(fault)
            status_line(row)

        return hook

    monkeypatch.setattr(operator_run, "status_printer", printer)
    out = tmp_path / "out"
    rec_path = tmp_path / "run.rrlog"
    rc = run_operator(
        _args(emu, out, "--yes", "--duration", str(duration_s), "--record", str(rec_path), *extra)
    )
    text = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "trace.npz") as z:
        trace = {k: z[k] for k in z.files}
    return Ran(rc, text, summary, trace, read_recording(rec_path))


def _assert_recording_whole(ran: Ran) -> None:
    """The recording is complete up to the stop: every tick, and how the run ended."""
    rec = ran.recording
    assert rec.tail is None  # closed cleanly, nothing cut
    ticks = len(ran.trace["t"])
    assert rec.counts()["telemetry"] == ticks
    end = [e for e in rec.events() if e.get("event") == "end"]
    assert len(end) == 1 and end[0]["ticks"] == ticks
    assert end[0]["fault"] == ran.summary["fault"]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("hardware", "spec", "words", "torque_left"),
    [
        # a servo heating up mid-push: protection warns, derates, then holds and stops
        (HARDWARE, "heat:J3", ("protection", "J3 (left knee)", "let it cool"), ()),
        ("emulated-mitcan", "heat:J3", ("protection", "J3 (left knee)", "let it cool"), ()),
        # the servo's own latch (no warning first): named, with the command that recovers it
        (HARDWARE, "overheat:J3", ("J3", "overheating", "robot-runtime reboot"), ()),
        ("emulated-mitcan", "overheat:J3", ("J3", "over-temperature", "power cycle"), ()),
        # a servo dropping off the bus: torque off on every servo still there
        (HARDWARE, "drop:J7", ("J7", "no reply"), ("J7",)),
        ("emulated-mitcan", "drop:J7", ("J7", "no reply"), ("J7",)),
        # the F/T sensor stops: hold, then torque off
        (HARDWARE, "ft_stop", ("FT 300", "stopped streaming"), ()),
        ("emulated-mitcan", "ft_stop", ("DynPick", "stopped answering"), ()),
        # the whole bus disappears: nothing can be commanded any more, the servos hold their
        # last goal; the words tell the operator to switch the power off
        (HARDWARE, "bus_gone", ("failed", "power"), ALL),
        ("emulated-mitcan", "bus_gone", ("no reply from any", "power"), ALL),
    ],
)
def test_a_fault_during_the_run_ends_in_its_safe_state(
    hardware: str,
    spec: str,
    words: tuple[str, ...],
    torque_left: tuple[str, ...],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # heating takes about 2 s of simulated time to reach the stop threshold, and the physics
    # may run at half of real time on a loaded machine; the others act at once
    within_s = 6.0 if spec.startswith("heat") else 1.5
    with emulated_robot(tmp_path, hardware) as emu:
        ran = _run_with(emu, tmp_path, monkeypatch, capsys, spec, duration_s=FAULT_AT_S + 8.0)
        torque = emu.torque_on()
    assert ran.rc == EXIT_FAULT, ran.text
    fault = ran.summary["fault"]
    assert ran.summary["status"] != "ok" and fault, ran.summary
    final = [line for line in ran.text.splitlines() if line.startswith("✗ run:")]
    assert len(final) == 1, ran.text
    for w in words:
        assert w in ran.text, (w, ran.text)
    # stopped by the fault, after it, not at the end of the run
    t = ran.trace["t"]
    assert FAULT_AT_S - 0.05 <= t[-1] < FAULT_AT_S + within_s, t[-1]
    expected = list(emu.description.joint_names) if torque_left == ALL else list(torque_left)
    assert torque == expected, torque  # the safe state
    events = [e["event"] for e in ran.summary["events"]]
    assert any(e in events for e in ("estop", "torque_off", "torque_off_failed")), events
    _assert_recording_whole(ran)


@pytest.mark.slow
@pytest.mark.parametrize("hardware", [HARDWARE, "emulated-mitcan"])
def test_one_percent_corrupted_packets_through_the_run_are_survived(
    hardware: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    with emulated_robot(tmp_path, hardware) as emu:
        # the retries survive the corruption; the rate they cost on the emulators (60 ms
        # timeouts: 0.25-0.35 of 200 Hz, docs/drivers.md) is the rate watch's to report, and
        # its floor stop is tested in tests/test_ratewatch.py: no floor here
        ran = _run_with(
            emu, tmp_path, monkeypatch, capsys, "crc:1%", duration_s=4.0,
            extra=("--rate-floor", "0"),
        )  # fmt: skip
        torque = emu.torque_on()
    assert ran.rc == EXIT_OK, ran.text
    assert ran.summary["status"] == "ok" and ran.summary["fault"] is None
    assert len(ran.trace["t"]) == round(4.0 / 0.005)
    assert torque == []
    _assert_recording_whole(ran)


@pytest.mark.slow
def test_reboot_clears_a_latched_servo_once_it_has_cooled(
    emulated: Emulated, capsys: pytest.CaptureFixture[str]
) -> None:
    from robot_runtime.cli import main

    argv = ["reboot", "--hardware", HARDWARE, "--emulated", str(emulated.ports), "--joint", "J3"]
    # nothing latched: the reboot is harmless and says so
    assert main(argv) == 0
    assert "✓ reboot J3" in capsys.readouterr().out
    servos = emulated.servos
    servos.schedule_fault("J3", "overheat", 0.0)
    wait_until = threading.Event()
    for _ in range(100):  # the stepping thread latches it at its next step
        if servos.register(3, "hardware_error_status"):
            break
        wait_until.wait(0.02)
    assert servos.register(3, "hardware_error_status") & 0x04
    # still hot: the latch comes back at once, and the words say what to do
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert "latched overheating again right after its reboot" in text
    assert "let it cool" in text
    servos.set_temperature("J3", 40.0)
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "✓ reboot J3" in text and "every servo clear of errors, torque off" in text
    assert servos.register(3, "hardware_error_status") == 0
    assert not emulated.any_torque_on()


def test_reboot_input_errors_and_the_mit_bus(capsys: pytest.CaptureFixture[str]) -> None:
    from robot_runtime.cli import main

    assert main(["reboot", "--hardware", HARDWARE, "--joint", "J99"]) == 2
    assert "unknown joint" in capsys.readouterr().err
    assert main(["reboot", "--hardware", "emulated-mitcan", "--all"]) == 1
    assert "power cycle" in capsys.readouterr().out
