"""``robot-runtime body``: run the body node (the HAL next to the robot) until a signal.

When it listens it prints one JSON line on stdout, ``{"event": "ready", "endpoint": ...,
"prefix": ..., "pid": ...}``, and flushes.  Bad input (an unknown robot, a bad endpoint, a
port in use, a malformed zenoh config, a bad watchdog value) is one line on stderr naming
what was wrong, exit status 2, no traceback.  Exit 0 after SIGINT, SIGTERM or ``--duration``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from robot_runtime import argtypes
from robot_runtime.errors import ConfigError, LinkError, RobotRuntimeError

if TYPE_CHECKING:
    from robot_runtime.transport.link import LinkSettings

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2
PROG = "robot-runtime body"


_positive = argtypes.positive
_non_negative = argtypes.non_negative


def add_body_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``robot-runtime body`` (see ``docs/body.md``)."""
    from robot_runtime.transport.link import DEFAULT_ENDPOINT

    parser.add_argument("--robot", default="small14", help="robot name or TOML path")
    parser.add_argument(
        "--backend",
        choices=("sim", "emulated", "hardware"),
        default="sim",
        help="sim: simulated devices on MuJoCo; emulated: MuJoCo behind byte-exact emulators "
        "and the real drivers; hardware: the real robot (default: sim)",
    )
    parser.add_argument(
        "--scenario",
        default="stand",
        help="sim/emulated: the scenario whose operator pushes the bar (default: stand)",
    )
    parser.add_argument(
        "--controller",
        help="controller whose initial pose the simulated robot starts in (default: the "
        "scenario's)",
    )
    parser.add_argument(
        "--hardware",
        help="hardware config name or TOML path (emulated: default emulated-dynamixel; "
        "hardware: required)",
    )
    parser.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (default: the --zenoh-config file's, else "
        f"{DEFAULT_ENDPOINT})",
    )
    parser.add_argument("--prefix", help="key prefix (default robots/<robot name>)")
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE", help="a zenoh JSON5 file")
    parser.add_argument(
        "--events", type=Path, metavar="FILE", help="append the event log (JSON lines) here"
    )
    parser.add_argument(
        "--cmd-timeout-ms",
        type=_positive,
        default=250.0,
        metavar="MS",
        help="hold when no valid command came for this long (default 250: over TCP's 200 ms "
        "minimum retransmission timeout, so one lost segment does not hold the robot)",
    )
    parser.add_argument(
        "--relax-after-ms",
        type=_non_negative,
        default=1000.0,
        metavar="MS",
        help="a hold relaxes after this long (default 1000)",
    )
    parser.add_argument(
        "--relax-action",
        choices=("compliant", "torque_off", "relax"),
        default="compliant",
        help="what relaxed means: compliant (the measured pose held at --compliant-gain of the "
        "servos' stiffness: standing), torque_off (limp), or relax (torque on following the "
        "measured positions) (default compliant)",
    )
    parser.add_argument(
        "--compliant-gain",
        type=_positive,
        default=0.3,
        metavar="G",
        help="fraction (0..1] of the servos' stiffness the compliant relax keeps (default 0.3)",
    )
    parser.add_argument(
        "--torque-off-after-ms",
        type=_non_negative,
        default=10000.0,
        metavar="MS",
        help="torque off this long after a hold began, if no enable came (0: never; default 10000)",
    )
    parser.add_argument(
        "--no-hold-resume",
        dest="hold_resume",
        action="store_false",
        help="a watchdog hold never resumes by itself (default: the same brain's fresh "
        "commands before --relax-after-ms resume it through the re-arm ramp)",
    )
    parser.add_argument(
        "--rearm-ramp-s",
        type=_positive,
        default=1.0,
        metavar="S",
        help="ramp from the measured positions to the brain's goals after an enable (default 1)",
    )
    parser.add_argument(
        "--no-stall-grace",
        dest="stall_grace",
        action="store_false",
        help="count a stall of the body's own loop against the brain's command timeout "
        "(default: the timeout restarts when the body runs again)",
    )
    parser.add_argument(
        "--rate",
        type=_positive,
        metavar="HZ",
        help="cycle rate (default: the scenario's control rate; 200 on hardware)",
    )
    from robot_runtime import ratewatch

    parser.add_argument(
        "--rate-floor",
        type=ratewatch.floor_argument,
        metavar="F",
        help="hold the robot (then the relax ladder) when the cycle rate stays below this "
        f"fraction of --rate for {ratewatch.FLOOR_S:g} s (default: the hardware config's "
        f"rate_floor, else {ratewatch.FLOOR_FRACTION:g}; 0: never); below "
        f"{ratewatch.LOW_FRACTION:g} of it over {ratewatch.WINDOW_S:g} s is a rate_low event",
    )
    parser.add_argument(
        "--duration",
        type=_positive,
        metavar="S",
        help="stop by itself after S seconds of wall time (default: run until SIGINT/SIGTERM)",
    )


def link_settings(args: argparse.Namespace) -> LinkSettings:
    """The body's link from ``args``: ``--listen`` > the ``--zenoh-config`` file's listen
    endpoints > ``tcp/127.0.0.1:7447`` (loopback)."""
    from robot_runtime.transport.link import DEFAULT_ENDPOINT, LinkSettings

    return LinkSettings(
        listen=(args.listen,) if args.listen else (),
        config_file=args.zenoh_config,
        default_listen=(DEFAULT_ENDPOINT,),
    )


def run_body(args: argparse.Namespace) -> int:
    """Run the body node of ``args`` (from :func:`add_body_arguments`); returns the exit
    status.

    Raises:
        ConfigError, LinkError: bad input (the caller prints it and exits 2).
        RobotRuntimeError: a fault while bringing the devices up.
    """
    from robot_runtime.control.params import load_params
    from robot_runtime.description import load_description
    from robot_runtime.hardware import HardwareConfig, load_hardware
    from robot_runtime.ratewatch import FLOOR_FRACTION
    from robot_runtime.remote.body_node import make_body_node
    from robot_runtime.remote.events import EventLog
    from robot_runtime.remote.watchdog import WatchdogConfig
    from robot_runtime.scenario import Scenario, load_scenario
    from robot_runtime.transport.keys import Keys
    from robot_runtime.transport.link import resolved_endpoints

    description = load_description(args.robot)
    keys = Keys.for_robot(description.name, args.prefix)
    settings = link_settings(args)
    try:
        watchdog = WatchdogConfig(
            cmd_timeout_ms=args.cmd_timeout_ms,
            relax_after_ms=args.relax_after_ms,
            relax_action=args.relax_action,
            rearm_ramp_s=args.rearm_ramp_s,
            stall_grace=args.stall_grace,
            compliant_gain=args.compliant_gain,
            torque_off_after_ms=args.torque_off_after_ms,
            hold_resume=args.hold_resume,
        )
    except ValueError as exc:
        raise ConfigError("<command line>", "", None, str(exc)) from None
    scenario: Scenario | None = None
    params = None
    hardware: HardwareConfig | None = None
    rate = args.rate
    if args.backend in ("sim", "emulated"):
        scenario = load_scenario(args.scenario)
        params = load_params(args.controller or scenario.controller)
        rate = rate or scenario.control_rate_hz
    if args.backend == "emulated":
        hardware = load_hardware(args.hardware or "emulated-dynamixel")
    elif args.backend == "hardware":
        if not args.hardware:
            raise ConfigError("--hardware", "", None, "the hardware backend needs --hardware")
        hardware = load_hardware(args.hardware)
    rate = rate or 200.0
    floor = args.rate_floor
    if floor is None:
        floor = hardware.rate_floor if hardware is not None else FLOOR_FRACTION
    # the zenoh config is checked before anything is built (a bad file is bad input)
    listening, _connecting = resolved_endpoints(settings)
    events = EventLog(args.events)
    try:
        node = make_body_node(
            description,
            args.backend,
            keys,
            settings,
            1.0 / rate,
            watchdog,
            events,
            scenario=scenario,
            params=params,
            hardware=hardware,
            rate_floor=floor,
        )
        stop = threading.Event()

        def _stop(signum: int, frame: FrameType | None) -> None:
            stop.set()

        old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            try:
                node.open()
            except BaseException:
                node.body.close_quietly()
                for close in node.on_close:
                    close()
                raise
            ready = {
                "event": "ready",
                "endpoint": listening[0] if listening else None,
                "endpoints": list(listening),
                "prefix": keys.prefix,
                "pid": os.getpid(),
                "robot": description.name,
                "backend": args.backend,
                "rate_hz": rate,
            }
            print(json.dumps(ready), flush=True)
            node.run(stop, args.duration)
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)
    finally:
        events.close()
    return EXIT_OK


def one_line(exc: BaseException) -> str:
    """An error's words on one line (zenoh's parser errors span several)."""
    return " ".join(part.strip() for part in str(exc).splitlines() if part.strip())


def main(argv: Sequence[str] | None = None) -> int:
    """``robot-runtime body`` on its own: parse ``argv``, run, exit with the status."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Serve the robot's body (servo bus and F/T sensor behind the safety stage "
        "and the watchdog) to a remote brain over zenoh.",
    )
    add_body_arguments(parser)
    args = parser.parse_args(argv)
    try:
        status = run_body(args)
    except (ConfigError, LinkError) as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        status = EXIT_USAGE
    except RobotRuntimeError as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        status = EXIT_FAULT
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        status = 130
    sys.exit(status)


if __name__ == "__main__":
    main()
