"""Backends found by name: one table, imported lazily, each failure with its own message.

A *body backend* turns a robot description, a controller and a scenario into a body and a
plant for :func:`robot_runtime.loop.run_closed_loop`.  Adding one is one line here.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from robot_runtime.errors import ConfigError

#: name -> (module, factory)
BODY_BACKENDS: dict[str, tuple[str, str, str]] = {
    "sim": ("sim_backend.backend", "make_sim", "SimOptions"),
    "emulated": ("sim_backend.emulated", "start_emulated", "EmulatedOptions"),
}


#: hardware config ``kind`` -> (module, factory): ``f(config, description, calibration)``
SERVO_BUSES: dict[str, tuple[str, str]] = {
    "dynamixel": ("drivers.factories", "open_dynamixel_bus"),
    "mitcan": ("drivers.factories", "open_mitcan_bus"),
}
#: hardware config ``kind`` -> (module, factory): ``f(config, calibration)``
FT_SENSORS: dict[str, tuple[str, str]] = {
    "ft300": ("drivers.factories", "open_ft300_sensor"),
    "dynpick": ("drivers.factories", "open_dynpick_sensor"),
}


#: hardware config ``kind`` -> (module, parser) of the driver's own keys of ``[servo_bus]``:
#: ``f(table) -> settings`` (kept in ``ServoBusConfig.mit``); kinds without any are absent
SERVO_BUS_SETTINGS: dict[str, tuple[str, str]] = {
    "mitcan": ("drivers.mitcan.config", "parse_bus_settings"),
}
#: hardware config ``kind`` -> (module, function) listing the servos that answer on a bus:
#: dynamixel ``scan(url, bauds, *, ids)``, mitcan ``probe(interface, channel, ids)``
SERVO_SCANNERS: dict[str, tuple[str, str]] = {
    "dynamixel": ("drivers.dynamixel.bus", "scan"),
    "mitcan": ("drivers.mitcan.bus", "probe"),
}
#: the bus doctor: ``diagnose(bus, description, port, control_rate_hz)``
BUS_DOCTOR = ("drivers.doctor", "diagnose")


def servo_scanner(kind: str) -> Callable[..., Any]:
    """The scan function of the servo bus of hardware ``kind`` (errors as
    :func:`body_backend`)."""
    return _import("servo scanner", SERVO_SCANNERS, kind)


def bus_doctor() -> Callable[..., Any]:
    """The bus doctor's ``diagnose`` (return delay, USB latency timer, loop rate)."""
    return _import("bus doctor", {"dynamixel": BUS_DOCTOR}, "dynamixel")


#: the sim backend's operator-profile parser: ``f(table, *, seed, envelope_n)``
OPERATOR_PARSER = ("sim_backend.operator", "parse_operator")


def operator_parser() -> Callable[..., Any]:
    """The parser of a scenario's ``[operator]`` table (who pushes the simulated bar)."""
    return _import("operator parser", {"sim": OPERATOR_PARSER}, "sim")


def servo_bus_driver(kind: str) -> Callable[..., Any]:
    """The factory of the servo-bus driver for hardware ``kind`` (errors as
    :func:`body_backend`)."""
    return _import("servo bus", SERVO_BUSES, kind)


def servo_bus_settings(kind: str) -> Callable[..., Any] | None:
    """The parser of the driver's own ``[servo_bus]`` keys for hardware ``kind`` (``None``:
    the kind has none; errors as :func:`body_backend`)."""
    if kind not in SERVO_BUS_SETTINGS:
        return None
    return _import("servo bus settings", SERVO_BUS_SETTINGS, kind)


def ft_sensor_driver(kind: str) -> Callable[..., Any]:
    """The factory of the F/T-sensor driver for hardware ``kind``."""
    return _import("F/T sensor", FT_SENSORS, kind)


def _import(what: str, table: dict[str, tuple[str, str]], name: str) -> Callable[..., Any]:
    try:
        module_name, attr = table[name]
    except KeyError:
        known = ", ".join(sorted(table))
        raise ConfigError(f"<{what}>", "", name, f"unknown {what} kind; known: {known}") from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(
            f"<{what}>", "", name, f"driver module {module_name} failed to import: {exc}"
        ) from exc
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ConfigError(f"<{what}>", "", name, f"{module_name} has no factory {attr}()")
    return factory  # type: ignore[no-any-return]


def body_backend(name: str) -> Callable[..., Any]:
    """The factory of the body backend ``name``.

    Raises:
        ConfigError: unknown name (the known ones are listed), its module failed to import
            (the import error is kept), or the module lacks the factory.
    """
    return _load(name, 1)


def body_options(name: str) -> Callable[..., Any]:
    """The options class of the body backend ``name`` (errors as :func:`body_backend`)."""
    return _load(name, 2)


def _load(name: str, which: int) -> Callable[..., Any]:
    try:
        entry = BODY_BACKENDS[name]
        module_name, attr = entry[0], entry[which]
    except KeyError:
        known = ", ".join(sorted(BODY_BACKENDS))
        raise ConfigError("<backend>", "", name, f"unknown body backend; known: {known}") from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(
            "<backend>", "", name, f"backend module {module_name} failed to import: {exc}"
        ) from exc
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ConfigError("<backend>", "", name, f"{module_name} has no factory {attr}()")
    return factory  # type: ignore[no-any-return]
