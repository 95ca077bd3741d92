"""The operator's commands (``run``, ``calibrate``, ``bus-doctor``, ``scan``, ``--help``) on
bad input and on a slow loop: one clear line, the right exit status, finite figures.

Where the defect is about the command line (closed standard input, exit status, the exact
line) the real command runs in a subprocess against the emulated robot, which runs in this
process (its ports are ptys any process can open).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from drivers import port_error_words
from drivers.mitcan import codec as mit_codec
from robot_runtime.cli import main
from robot_runtime.pacing import MAX_OVERRUN_FRACTION, MIN_RATE_FRACTION, RateReport
from tests.test_run import Emulated, emulated_robot

CLI = [sys.executable, "-m", "robot_runtime"]


def cli(
    *args: str, stdin: str = "closed", timeout_s: float = 60.0
) -> subprocess.CompletedProcess[str]:
    """``robot-runtime ARGS`` in a subprocess; ``stdin``: ``"closed"`` (no descriptor 0 at
    all, as under some service managers) or ``"devnull"`` (redirected from /dev/null)."""
    if stdin == "closed":
        command = ["sh", "-c", 'exec "$0" "$@" <&-', *CLI, *args]
        return subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
    return subprocess.run(
        [*CLI, *args],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def one_error_line(result: subprocess.CompletedProcess[str]) -> str:
    """The single line on standard error (asserting there is one and no traceback)."""
    lines = result.stderr.strip().splitlines()
    assert "Traceback" not in result.stderr, result.stderr
    assert len(lines) == 1, result.stderr
    return lines[0]


@pytest.fixture(scope="module")
def emulated(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Emulated]:
    with emulated_robot(tmp_path_factory.mktemp("emulated")) as emu:
        yield emu


# ---------------------------------------------------------------------- calibrate verify


def test_calibrate_verify_of_a_missing_file_is_exit_2_naming_it(
    emulated: Emulated, tmp_path: Path
) -> None:
    missing = tmp_path / "MISSING.toml"
    got = cli(
        "calibrate", "verify", "--hardware", emulated.hardware, "--emulated",
        str(emulated.ports), "--calib", str(missing),
    )  # fmt: skip
    assert got.returncode == 2, got.stdout + got.stderr
    line = one_error_line(got)
    assert str(missing) in line and "no such calibration file" in line, line
    assert "ok" not in got.stdout


# ---------------------------------------------------------------------- no terminal


@pytest.mark.parametrize("stdin", ["closed", "devnull"])
@pytest.mark.parametrize(
    "command",
    [
        ("run", "--no-listen", "--duration", "2"),
        ("calibrate", "servos", "--zero-only"),
        ("calibrate", "ft"),
    ],
    ids=["run", "calibrate-servos", "calibrate-ft"],
)
def test_without_yes_and_without_a_terminal_says_to_pass_yes(
    emulated: Emulated, tmp_path: Path, stdin: str, command: tuple[str, ...]
) -> None:
    calib = tmp_path / "small14.toml"
    sim_cal = Path(__file__).parents[1] / "configs" / "calibration" / "small14-sim.toml"
    calib.write_text(sim_cal.read_text())
    extra = ("--calib", str(calib)) if command[0] == "calibrate" else ("--out", str(tmp_path))
    got = cli(
        *command, "--hardware", emulated.hardware, "--emulated", str(emulated.ports), *extra,
        stdin=stdin,
    )  # fmt: skip
    assert got.returncode == 2, got.stdout + got.stderr
    line = one_error_line(got)
    assert "not a terminal" in line and "pass --yes" in line, line
    assert not emulated.any_torque_on()
    assert calib.read_text() == sim_cal.read_text()  # nothing was saved


def test_the_range_sweep_without_a_terminal_says_to_pass_zero_only(
    emulated: Emulated, tmp_path: Path
) -> None:
    """``--yes`` answers the zero pose, not the Enter that ends each joint's sweep."""
    calib = tmp_path / "new.toml"
    got = cli(
        "calibrate", "servos", "--yes", "--hardware", emulated.hardware, "--emulated",
        str(emulated.ports), "--calib", str(calib), stdin="devnull",
    )  # fmt: skip
    assert got.returncode == 2, got.stdout + got.stderr
    assert "--zero-only" in one_error_line(got)
    assert not calib.exists()


# ---------------------------------------------------------------------- ports


def test_an_emulated_config_without_emulated_names_the_flag(tmp_path: Path) -> None:
    got = cli(
        "run", "--hardware", "emulated-dynamixel", "--yes", "--no-listen", "--duration", "1",
        "--out", str(tmp_path),
    )  # fmt: skip
    assert got.returncode == 2, got.stdout + got.stderr
    line = one_error_line(got)
    assert "--emulated PORTS.json" in line and "robot-runtime emulate" in line, line
    assert "cannot open port" not in got.stdout + got.stderr


def test_a_missing_port_is_one_clean_line(tmp_path: Path) -> None:
    port = str(tmp_path / "no-such-adapter")
    got = cli(
        "run", "--hardware", "small14-dynamixel", "--servo-port", port, "--yes",
        "--no-listen", "--duration", "1", "--out", str(tmp_path),
    )  # fmt: skip
    assert got.returncode == 2, got.stdout + got.stderr
    step = next(x for x in got.stdout.splitlines() if x.startswith("✗ open the ports"))
    assert step.count(port) == 1, step
    assert "Errno" not in step and "could not open" not in step, step
    assert "No such file or directory" in step, step
    scan = cli("scan", "--port", port)
    line = one_error_line(scan)
    assert line.count(port) <= 2 and "Errno" not in line, line  # the device, then the port


def test_port_error_words_say_the_os_reason_once(tmp_path: Path) -> None:
    port = str(tmp_path / "nothing")
    with pytest.raises(serial.SerialException) as info:
        serial.serial_for_url(port)
    words = port_error_words(info.value)
    assert words.startswith("No such file or directory (") and port not in words, words
    with pytest.raises(ValueError) as bad_url:
        serial.serial_for_url("nonsense://x")
    assert port_error_words(bad_url.value) == str(bad_url.value)  # no errno: its own words
    try:
        raise RuntimeError("the adapter's layer") from PermissionError(13, "Permission denied")
    except RuntimeError as exc:
        assert "dialout" in port_error_words(exc)


# ---------------------------------------------------------------------- --help


def test_help_describes_what_the_tool_is_now() -> None:
    got = subprocess.run([*CLI, "--help"], capture_output=True, text=True, timeout=60)
    assert got.returncode == 0
    head = " ".join(got.stdout.split("positional arguments")[0].split())
    assert "headless simulation of the paper's controller" not in head
    for word in ("(sim)", "(emulate)", "run)", "body", "brain", "(dashboard)", "record", "replay"):
        assert word in head, (word, head)


# ---------------------------------------------------------------------- bus-doctor, MIT


def test_can_frame_bits_of_the_driver_and_the_emulator_agree_with_the_protocol() -> None:
    from sim_backend.emulators.mitcan import can_frame_bits

    assert [mit_codec.frame_bits(n, worst_case=False) for n in (6, 8)] == [95, 111]
    assert [mit_codec.frame_bits(n) for n in (6, 8)] == [115, 135]
    for n in range(9):  # two independent implementations of one wire
        assert mit_codec.frame_bits(n) == can_frame_bits(n)
        assert mit_codec.frame_bits(n, worst_case=False) == can_frame_bits(n, worst_case=False)
    assert mit_codec.transaction_wire_s(14, 1_000_000) == pytest.approx(3.78e-3)
    assert mit_codec.transaction_wire_s(14, 1_000_000, 6) == pytest.approx(3.50e-3)
    with pytest.raises(ValueError, match=r"0\.\.8"):
        mit_codec.frame_bits(9)


def test_bus_doctor_on_mit_can_prints_finite_right_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with emulated_robot(tmp_path, "emulated-mitcan") as emu:
        rc = main(["bus-doctor", "--hardware", emu.hardware, "--emulated", str(emu.ports)])
    text = capsys.readouterr().out
    assert rc in (0, 1), text  # 1: a loaded machine made the emulator slower than 200 Hz
    assert "nan" not in text.lower(), text
    line = next(x for x in text.splitlines() if "state read" in x)
    # 14 commands and 14 replies of 8 bytes at 1 Mbit/s, worst-case stuffing
    assert "wire limit of 3.780 ms" in line, line
    cycle = float(line.split("full cycle (read + goal write) ")[1].split(" ms")[0])
    read = float(line.split("state read: median ")[1].split(" ms")[0])
    assert cycle == pytest.approx(read)  # a read with torque off is one whole transaction
    ratio = float(line.split("(ratio ")[1].split(")")[0])
    assert ratio == pytest.approx(3.780 / cycle, abs=0.01)
    rate = int(text.split("achievable loop rate: ")[1].split(" Hz")[0])
    assert rate == round(1000.0 / cycle)


def test_a_bus_without_a_bit_rate_says_so_instead_of_nan() -> None:
    from drivers.doctor import DoctorReport

    lines = DoctorReport("MIT CAN slcan:/dev/x", read_ms=4.0, cycle_ms=4.0).lines()
    assert not any("nan" in x for x in lines), lines
    assert any("no wire limit known" in x for x in lines), lines


# ---------------------------------------------------------------------- the run's rate


def test_rate_rule() -> None:
    def report(achieved: float, overruns: int, ticks: int = 1000) -> RateReport:
        return RateReport(200.0, achieved, ticks, overruns, 1.0)

    assert MIN_RATE_FRACTION == 0.9 and MAX_OVERRUN_FRACTION == 0.10
    assert report(200.0, 0).kept
    assert report(181.0, 100).kept  # at both limits
    assert not report(179.0, 0).kept  # below 0.9 of the rate
    assert not report(200.0, 101).kept  # more than 10 % of the ticks overran
    assert report(math.nan, 0).kept and RateReport(200.0, 50.0, 0, 0, math.nan).kept
    slow_bus = RateReport(200.0, 120.0, 1000, 990, 7.8, bus_retries=12)
    causes = slow_bus.causes()
    assert "12 transactions again" in causes[0] and "7.8 ms of the 5.0 ms" in causes[1]
    assert "loaded machine" in RateReport(200.0, 120.0, 1000, 990, 0.5, 0).causes()[0]
    words = slow_bus.words()
    assert "120 Hz achieved of 200 Hz" in words and "990 of 1000 ticks overran" in words
    as_dict = RateReport(200.0, math.nan, 0, 0, math.nan).as_dict()
    assert as_dict["achieved_hz"] is None and as_dict["kept"] is True
    json.dumps(as_dict)


@pytest.mark.slow
def test_a_run_that_does_not_keep_its_rate_warns_instead_of_ok(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every write made 8 ms slower: a 5 ms period cannot be kept (the bus of the issue's
    MIT run took 7-8 ms a cycle).  A fresh emulated robot: its soft start must pass."""
    from drivers.dynamixel.bus import DynamixelBus
    from robot_runtime.operator_run import EXIT_OK, add_run_arguments, run_operator

    write = DynamixelBus._write

    def slow_write(self: DynamixelBus, goal_rad: object) -> object:
        time.sleep(0.008)
        return write(self, goal_rad)  # type: ignore[arg-type]

    monkeypatch.setattr(DynamixelBus, "_write", slow_write)
    out = tmp_path / "out"

    def _run_args(emu: Emulated, out: Path) -> argparse.Namespace:
        parser = argparse.ArgumentParser()
        add_run_arguments(parser)
        return parser.parse_args(
            ["--hardware", emu.hardware, "--emulated", str(emu.ports), "--yes",
             "--no-listen", "--duration", "2", "--out", str(out),
             # the verdict at the end is the subject: no floor stop (at about 0.45 of the
             # rate, a loaded machine could take this run under the emulators' 0.2 floor)
             "--rate-floor", "0"]
        )  # fmt: skip

    with emulated_robot(tmp_path) as emulated:
        rc = run_operator(_run_args(emulated, out))
        torque = emulated.any_torque_on()
    text = capsys.readouterr().out
    assert rc == EXIT_OK, text  # the run did what was asked
    assert "run: ok" not in text, text
    line = next(x for x in text.splitlines() if x.startswith("⚠ run: did not keep its rate"))
    achieved = float(line.split(": ")[2].split(" Hz achieved of 200 Hz")[0])
    assert achieved < 0.9 * 200, line
    assert "ticks overran" in line and "likely cause" in line and "ms of the 5.0 ms" in line
    rate = json.loads((out / "summary.json").read_text())["rate"]
    assert rate["kept"] is False and rate["target_hz"] == 200.0
    assert rate["achieved_hz"] == pytest.approx(achieved, abs=0.5)
    assert not torque
