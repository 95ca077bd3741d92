"""The hardware config (configs/hardware/*.toml): every shipped file loads, the F/T sensor's
staleness reaches the driver, bad values and unknown keys are named."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.factories import open_dynpick_sensor, open_ft300_sensor
from robot_runtime.errors import ConfigError
from robot_runtime.hardware import load_hardware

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
