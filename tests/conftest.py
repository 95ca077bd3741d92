"""Shared fixtures: the paper humanoid's model and controller parameters; the options and the
skipping of the tests on the real robot (marker ``hardware``, docs/hardware-tests.md)."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import pytest
from hypothesis import settings

from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.errors import ConfigError
from robot_runtime.hardware import CAN_INTERFACES, HardwareConfig, load_hardware
from robot_runtime.model.sagittal import SagittalModel

# CI runs the property tests derandomized (the same examples on every run, still hundreds of
# them); a developer's run draws new ones each time.
settings.register_profile("ci", derandomize=True, deadline=None)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="session")
def paper_description() -> RobotDescription:
    return load_description("paper_humanoid")


@pytest.fixture(scope="session")
def paper_model(paper_description: RobotDescription) -> SagittalModel:
    return SagittalModel.from_description(paper_description)


@pytest.fixture(scope="session")
def paper_params() -> ControllerParams:
    return load_params("paper_table2")


# ---------------------------------------------------------------------- hardware tests
# Tests marked ``hardware(BUS)`` drive the real robot (tests/test_hardware.py,
# docs/hardware-tests.md).  Each is skipped unless the port of its bus is given, so the default
# suite and CI collect them and skip them.

#: The bus of a ``hardware`` marker -> (the option naming its port, the default hardware config).
HARDWARE_BUSES: dict[str, tuple[str, str]] = {
    "dynamixel": ("--serial-url", "small14-dynamixel"),
    "mitcan": ("--can-channel", "small14-mitcan"),
}


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("hardware", "tests on the real robot (docs/hardware-tests.md)")
    group.addoption(
        "--serial-url",
        metavar="URL",
        help="Dynamixel bus port or pyserial URL: run the hardware tests of the Dynamixel bus",
    )
    group.addoption(
        "--can-channel",
        metavar="CHANNEL",
        help="CAN channel of the MIT actuators: run the hardware tests of the MIT CAN bus",
    )
    group.addoption(
        "--can-interface",
        choices=CAN_INTERFACES,
        help="python-can interface of --can-channel (default: the hardware config's)",
    )
    group.addoption("--ft-url", metavar="URL", help="F/T sensor port (default: the config's)")
    group.addoption(
        "--hardware-config",
        metavar="CONFIG",
        help="hardware config name or TOML path (default: small14-dynamixel with "
        "--serial-url, small14-mitcan with --can-channel)",
    )
    group.addoption(
        "--calib",
        metavar="FILE",
        help="the robot's calibration file, verified and driven with (default: none, the "
        "description's zero pose)",
    )


def _hardware_buses_given(config: pytest.Config) -> list[str]:
    return [bus for bus, (option, _) in HARDWARE_BUSES.items() if config.getoption(option)]


def pytest_configure(config: pytest.Config) -> None:
    """Refuse hardware options that do not say which robot to drive, before any test runs."""
    buses = _hardware_buses_given(config)
    name = config.getoption("--hardware-config")
    if len(buses) > 1 and (name or config.getoption("--ft-url")):
        raise pytest.UsageError(
            "--hardware-config and --ft-url describe one robot: give either --serial-url or "
            "--can-channel with them, and run the other bus on its own"
        )
    if name and buses:
        try:
            kind = load_hardware(name).servo_bus.kind
        except ConfigError as exc:
            raise pytest.UsageError(f"--hardware-config {name}: {exc}") from exc
        if kind != buses[0]:
            option = HARDWARE_BUSES[buses[0]][0]
            raise pytest.UsageError(
                f"--hardware-config {name} has a {kind} servo bus, but {option} is a {buses[0]} bus"
            )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip each ``hardware(BUS)`` test whose bus has no port given, naming the option."""
    for item in items:
        marker = item.get_closest_marker("hardware")
        if marker is None:
            continue
        bus = marker.args[0] if marker.args else None
        if bus not in HARDWARE_BUSES:
            raise pytest.UsageError(
                f"{item.nodeid}: mark it hardware(BUS), BUS one of {', '.join(HARDWARE_BUSES)}"
            )
        option = HARDWARE_BUSES[bus][0]
        if not config.getoption(option):
            item.add_marker(
                pytest.mark.skip(reason=f"needs the real robot's {bus} bus: pass {option}")
            )


@dataclass(frozen=True, slots=True)
class HardwareTarget:
    """The real robot a ``hardware(BUS)`` test drives, from the command-line options.

    Attributes:
        bus: ``"dynamixel"`` or ``"mitcan"`` (the marker's).
        config: the hardware config name or path, for ``run --hardware``.
        hardware: that config with the given ports in place (what ``run`` opens).
        port_args: ``run``'s options naming the ports (``--servo-port`` or ``--can-channel``
            and ``--can-interface``; ``--ft-port`` if ``--ft-url`` is given).
        calib: the ``--calib`` file, or ``None``.
    """

    bus: str
    config: str
    hardware: HardwareConfig
    port_args: tuple[str, ...]
    calib: str | None


@pytest.fixture
def hardware_target(request: pytest.FixtureRequest) -> HardwareTarget:
    """The robot of the test's ``hardware(BUS)`` marker (the test is skipped without it)."""
    marker = request.node.get_closest_marker("hardware")
    assert marker is not None and marker.args, "hardware_target needs a hardware(BUS) marker"
    bus: str = marker.args[0]
    default = HARDWARE_BUSES[bus][1]
    opt = request.config.getoption
    name: str = opt("--hardware-config") or default
    hw = load_hardware(name)
    if bus == "dynamixel":
        args = ["--servo-port", opt("--serial-url")]
        hw = hw.with_ports(servo_port=opt("--serial-url"))
    else:
        args = ["--can-channel", opt("--can-channel")]
        hw = hw.with_ports(can_channel=opt("--can-channel"))
        if opt("--can-interface"):
            args += ["--can-interface", opt("--can-interface")]
            hw = replace(hw, servo_bus=replace(hw.servo_bus, interface=opt("--can-interface")))
    if opt("--ft-url"):
        args += ["--ft-port", opt("--ft-url")]
        hw = hw.with_ports(ft_port=opt("--ft-url"))
    return HardwareTarget(bus, name, hw, tuple(args), opt("--calib"))
