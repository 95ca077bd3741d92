"""The hardware config (configs/hardware/*.toml): every shipped file loads, the F/T sensor's
staleness reaches the driver, an MIT bus's firmware ranges and gains reach the driver and the
emulated actuators, bad values and unknown keys are named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.factories import open_dynpick_sensor, open_ft300_sensor, open_mitcan_bus
from drivers.mitcan.bus import MitCanBus
from drivers.mitcan.config import PRESETS
from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import load_params
from robot_runtime.control.whole_body import initial_pose
from robot_runtime.description import load_description
from robot_runtime.errors import ConfigError
from robot_runtime.hardware import load_hardware
from robot_runtime.model.sagittal import SagittalModel
from sim_backend.emulated import EmulatedOptions, start_emulated
from sim_backend.emulators.mitcan import MitCanEmulator
from sim_backend.operator import OperatorProfile

SHIPPED = ("small14-dynamixel", "small14-mitcan", "emulated-dynamixel", "emulated-mitcan")

BASE = """
[servo_bus]
kind = "dynamixel"
port = "/dev/ttyUSB0"

[ft_sensor]
kind = "{kind}"
port = "/dev/ttyUSB1"
{extra}
"""


def write(tmp_path: Path, kind: str = "ft300", extra: str = "") -> Path:
    path = tmp_path / "hw.toml"
    path.write_text(BASE.format(kind=kind, extra=extra))
    return path


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_configs_load(name: str) -> None:
    hw = load_hardware(name)
    # real sensors: the default; the emulators stream from a Python thread and get more
    assert hw.ft_sensor.stale_timeout_ms == (500.0 if name.startswith("emulated") else 200.0)


@pytest.mark.parametrize(
    ("kind", "factory"), [("ft300", open_ft300_sensor), ("dynpick", open_dynpick_sensor)]
)
def test_stale_timeout_reaches_the_driver(tmp_path: Path, kind: str, factory: object) -> None:
    hw = load_hardware(str(write(tmp_path, kind, "stale_timeout_ms = 750")))
    assert hw.ft_sensor.stale_timeout_ms == 750.0
    sensor = factory(hw.ft_sensor, None)  # type: ignore[operator]
    assert sensor.stale_timeout_s == pytest.approx(0.75)


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        ("stale_timeout_ms = -5", "stale_timeout_ms"),
        ("stale_timeout_ms = 'soon'", "stale_timeout_ms"),
        ("stale_timeout = 5", "stale_timeout"),
    ],
)
def test_bad_values_and_unknown_keys_are_named(tmp_path: Path, extra: str, words: str) -> None:
    path = write(tmp_path, extra=extra)
    with pytest.raises(ConfigError, match=words) as info:
        load_hardware(str(path))
    assert str(path) in str(info.value)


MIT = """
[servo_bus]
kind = "mitcan"
interface = "virtual"
channel = "emulated"
bitrate = 1000000
timeout_ms = 60
retries = 3
model = "AK60-6"
kp = 30.0
kd = 1.0
{extra}

[ft_sensor]
kind = "dynpick"
port = "emulated"
stale_timeout_ms = 500
"""

J7 = """
[[servo_bus.actuators]]
joint = "J7"
kp = 100.0
[servo_bus.actuators.ranges]
p_max_rad = 6.0
"""


def write_mit(tmp_path: Path, extra: str = J7) -> Path:
    path = tmp_path / "mit.toml"
    path.write_text(MIT.format(extra=extra))
    return path


def test_mit_ranges_and_gains_come_from_the_hardware_file(tmp_path: Path) -> None:
    hw = load_hardware(str(write_mit(tmp_path)))
    mit = hw.servo_bus.mit
    assert mit is not None
    ak60 = PRESETS["AK60-6"]
    assert mit.of("J3") == (ak60, 30.0, 1.0)
    ranges, kp, kd = mit.of("J7")
    assert (ranges.p_max_rad, ranges.t_max_nm, kp, kd) == (6.0, ak60.t_max_nm, 100.0, 1.0)
    bus = open_mitcan_bus(hw.servo_bus, load_description("small14"), None)
    assert isinstance(bus, MitCanBus)
    by_joint = {a.joint: a for a in bus.config.actuators}
    assert by_joint["J3"].ranges == ak60 and by_joint["J3"].kp == 30.0
    assert by_joint["J7"].ranges.p_max_rad == 6.0 and by_joint["J7"].kp == 100.0
    # a Dynamixel bus has none of it
    assert load_hardware("small14-dynamixel").servo_bus.mit is None
    # without any of the keys: the AK80-9 defaults, as before
    plain = load_hardware("small14-mitcan").servo_bus.mit
    assert plain is not None and plain.of("J1") == (PRESETS["AK80-9"], 40.0, 0.8)


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        ('[[servo_bus.actuators]]\njoint = "J7"\nmodel = "AK99"', "model"),
        ("[servo_bus.ranges]\nt_max_nm = -1.0", "t_max_nm"),
        ('[[servo_bus.actuators]]\njoint = "J7"\nkd = 9.0', "kd"),
        ('[[servo_bus.actuators]]\njoint = "J7"\n[[servo_bus.actuators]]\njoint = "J7"', "J7"),
        ('[[servo_bus.actuators]]\njoint = "J7"\nmodl = "AK80-64"', "modl"),
        ("reply_can_id = 4096", "reply_can_id"),
        ("kpp = 3.0", "kpp"),
    ],
)
def test_bad_mit_settings_are_named(tmp_path: Path, extra: str, words: str) -> None:
    path = write_mit(tmp_path, extra)
    with pytest.raises(ConfigError, match=words) as info:
        load_hardware(str(path))
    assert str(path) in str(info.value)


def test_mit_settings_of_a_joint_not_on_the_bus_are_refused_at_bring_up(tmp_path: Path) -> None:
    path = write_mit(tmp_path, '[[servo_bus.actuators]]\njoint = "J99"\nkp = 10.0')
    hw = load_hardware(str(path))
    with pytest.raises(ConfigError, match=r"J99.*not a joint of this bus") as info:
        open_mitcan_bus(hw.servo_bus, load_description("small14"), None)
    assert str(path) in str(info.value)


def test_mit_keys_on_a_dynamixel_bus_are_unknown_keys(tmp_path: Path) -> None:
    path = tmp_path / "hw.toml"
    path.write_text(
        BASE.format(kind="ft300", extra="").replace(
            'port = "/dev/ttyUSB0"', 'port = "/dev/ttyUSB0"\nmodel = "AK60-6"'
        )
    )
    with pytest.raises(ConfigError, match="model"):
        load_hardware(str(path))


def test_the_emulated_actuators_hold_the_ranges_the_file_gives(tmp_path: Path) -> None:
    """Host and emulated firmware agree on J7's narrower position range: the goal the
    driver packs over ±6 rad is the goal the emulator unpacks, and the gains arrive."""
    description = load_description("small14")
    controller = PaperController(
        SagittalModel.from_description(description), load_params("small14")
    )
    hip, q0 = initial_pose(description, controller)
    hw = load_hardware(str(write_mit(tmp_path)))
    robot = start_emulated(description, hw, OperatorProfile(), 0.005, hip, q0, EmulatedOptions())
    try:
        emu = robot.servo_emulator
        assert isinstance(emu, MitCanEmulator)
        bus = open_mitcan_bus(
            hw.with_ports(can_channel=robot.can_channel).servo_bus, description, None
        )
        try:
            bus.configure()
            bus.activate()
            js = bus.read()
            names = list(bus.joint_names)
            with emu.lock:
                qpos = np.array([robot.world.data.joint(j).qpos[0] for j in names])
            np.testing.assert_allclose(js.position_rad, qpos, atol=0.005)
            goal = js.position_rad.copy()
            goal[names.index("J7")] += 0.01
            bus.write(goal)
            j7, j3 = emu.last_command("J7"), emu.last_command("J3")
            assert j7 is not None and j3 is not None
            assert j7.p == pytest.approx(goal[names.index("J7")], abs=2e-4)
            assert j7.kp == pytest.approx(100.0, abs=0.2) and j3.kp == pytest.approx(30.0, abs=0.2)
            assert j3.kd == pytest.approx(1.0, abs=0.01)
        finally:
            bus.close()
    finally:
        robot.close()
