"""Command line: ``robot-runtime COMMAND ...`` (the composition root).

Exit status: 0 success; 1 the run ended in a fault or a fall; 2 bad input (arguments or
configuration files), reported in one line without a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from robot_runtime import __version__, argtypes
from robot_runtime.config import available
from robot_runtime.errors import ConfigError, RobotRuntimeError

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from robot_runtime.control.params import ControllerParams
    from robot_runtime.description import RobotDescription
    from robot_runtime.hardware import HardwareConfig
    from robot_runtime.scenario import Scenario

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2


_duration = argtypes.duration
_positive_ms = argtypes.positive_ms


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="robot-runtime",
        description="Hardware-in-the-loop runtime for the 14-DOF humanoid of Inoue et al. "
        "(Mobile Manipulation of Humanoids), driven by the paper's controller: simulate it "
        "headless (sim), stand up the emulated robot behind byte-exact device emulators "
        "(emulate), bring up and drive the real robot (scan, bus-doctor, calibrate, run), split "
        "body and brain over zenoh (body, brain, estop, status), watch it live (dashboard), "
        "and record and replay runs (record, replay).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser(
        "sim",
        help="run a scenario headless and write summary.json, the trace and plots",
        description="Run a scenario headless in lockstep; write summary.json, the per-tick "
        "trace and the plots into --out.",
    )
    sim.add_argument(
        "--scenario", default="paper", help="scenario name or TOML path (default: paper)"
    )
    sim.add_argument("--robot", help="robot name or TOML path (default: the scenario's)")
    sim.add_argument("--controller", help="controller name or TOML path (default: the scenario's)")
    sim.add_argument("--out", type=Path, help="output folder (default: results/SCENARIO)")
    sim.add_argument(
        "--duration", type=_duration, metavar="S", help="override the scenario's length (s)"
    )
    sim.add_argument(
        "--arm-law", choices=("eq1", "eq2"), help="override the arm impedance law (Eq. 1 or Eq. 2)"
    )
    sim.add_argument(
        "--trace-format",
        choices=("npz", "csv"),
        default="npz",
        help="trace file format (default: npz)",
    )
    sim.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    sim.add_argument(
        "--seed", type=_seed, help="seed of every random draw (default: the scenario's)"
    )
    sim.add_argument(
        "--realtime",
        action="store_true",
        help="pace the loop to wall-clock time (physics sim scenarios)",
    )
    from robot_runtime import ratewatch

    sim.add_argument(
        "--rate-floor",
        type=ratewatch.floor_argument,
        default=ratewatch.FLOOR_FRACTION,
        metavar="F",
        help="with --realtime (or --split: the brain's): " + ratewatch.FLOOR_HELP,
    )
    sim.add_argument("--quiet", action="store_true", help="print nothing but errors")
    sim.add_argument(
        "--split",
        action="store_true",
        help="physics sim scenarios: run the body (HAL and physics) as a separate process and "
        "the brain here, over zenoh on a free loopback port, paced in real time",
    )
    sim.add_argument(
        "--dashboard",
        metavar="web|viewer|FILE.rrd",
        help="physics sim scenarios: show the run live in rerun (web viewer on loopback, native "
        "viewer) or record it to an .rrd, from a dashboard process beside the sim",
    )
    sim.add_argument(
        "--record",
        type=Path,
        metavar="FILE",
        help="physics sim scenarios: record every message of the run (docs/recording.md)",
    )
    sim.add_argument(
        "--cmd-timeout-ms",
        type=_positive_ms,
        metavar="MS",
        help="with --split: the body's command watchdog (default 250 ms)",
    )
    sim.add_argument(
        "--state-timeout-ms",
        type=_positive_ms,
        metavar="MS",
        help="with --split: the brain's limit on the body's silence (default: the body's "
        "watchdog + 2 x round trip + 50 ms, 300 ms on one host)",
    )

    emu = sub.add_parser(
        "emulate",
        help="stand up the emulated robot: MuJoCo behind byte-exact device emulators",
        description="Start the emulated robot (the physics sim behind byte-exact emulators of "
        "the devices in --hardware), print one JSON line with its serial ports and CAN "
        "channels, and run in real time until SIGINT or SIGTERM.  The robot waits on its "
        "stand (held in its starting pose) until a run takes control: the moment the last "
        "servo on the bus gets torque on (in `robot-runtime run`, the start of the soft "
        "start, a few ticks before the F/T tare).  The scenario's push and every "
        "--fault ...@T count from that moment; a fault without @T is there from the start.  "
        "The moment is printed on standard error.",
    )
    emu.add_argument("--robot", default="small14", help="robot name or TOML path")
    emu.add_argument("--hardware", required=True, help="hardware config name or TOML path")
    emu.add_argument("--scenario", help="a physics-sim scenario whose operator pushes the bar")
    emu.add_argument(
        "--controller",
        help="controller whose initial pose the robot starts in "
        "(default: the scenario's, else small14)",
    )
    emu.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a fault, e.g. heat:J3@5, overheat:J3@5, crc:1%%, drop:J7@3, ft_stop@8, "
        "bus_gone@10; @T is T seconds after a run takes control, no @T: from the start "
        "(repeatable; grammar in docs/drivers.md)",
    )
    emu.add_argument("--seed", type=_seed, default=0, help="seed of the random faults")
    emu.add_argument("--ports-file", type=Path, help="also write the JSON line to this file")
    emu.add_argument(
        "--duration",
        type=_duration,
        metavar="S",
        help="stop by itself after S seconds (default: run until a signal)",
    )

    scan = sub.add_parser("scan", help="list the servos on a serial port or a CAN channel")
    where = scan.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", help="serial port URL of a Dynamixel bus")
    where.add_argument(
        "--can",
        metavar="INTERFACE:CHANNEL",
        help="python-can interface and channel of MIT actuators, e.g. slcan:/dev/ttyACM0",
    )
    rate = scan.add_mutually_exclusive_group()
    rate.add_argument("--baud", type=int, default=1_000_000, help="Dynamixel baud rate")
    rate.add_argument("--all-bauds", action="store_true", help="try every Dynamixel baud rate")
    scan.add_argument("--ids", default="1-32", help="ids to probe, e.g. 1-14 (MIT CAN)")
    scan.add_argument(
        "--model",
        help="MIT CAN: the actuators' firmware ranges, to decode the replies (a preset of "
        "drivers/mitcan/config.py; default AK80-9)",
    )

    doc = sub.add_parser(
        "bus-doctor",
        help="measure the servo bus: round trips, return delay, USB latency, loop rate",
        description="Measure the configured servo bus (reads only, torque stays off): the "
        "round trip of a ping per servo, each servo's Return Delay Time, the USB adapter's "
        "latency timer on Linux, a full state read; predict the achievable loop rate.",
    )
    argtypes.add_hardware_arguments(doc)
    doc.add_argument(
        "--rate",
        type=_duration,
        default=200.0,
        metavar="HZ",
        help="the control rate to check against (default 200)",
    )

    from robot_runtime.servo_reboot import add_reboot_arguments

    reb = sub.add_parser(
        "reboot",
        help="reboot servos to clear a latched shutdown (overheating, overload)",
        description="Reboot the named servos (Dynamixel Reboot instruction) to clear a latched "
        "hardware error, check that it is gone; torque stays off.",
    )
    add_reboot_arguments(reb)

    cal = sub.add_parser("calibrate", help="calibrate the servos or the F/T sensor, or verify")
    cal.add_argument("what", choices=("servos", "ft", "verify"))
    argtypes.add_hardware_arguments(cal)
    cal.add_argument("--calib", type=Path, required=True, help="the calibration file")
    cal.add_argument(
        "--joint", action="append", default=[], help="recalibrate only this joint (repeatable)"
    )
    cal.add_argument("--samples", type=int, default=50, help="readings to average")
    cal.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    cal.add_argument(
        "--zero-only",
        action="store_true",
        help="servos: capture the zero pose only, keep the recorded ranges",
    )

    sub.add_parser("configs", help="list the robots, controllers and scenarios found")
    _add_remote_parsers(sub)
    from robot_runtime.operator_run import add_run_arguments

    add_run_arguments(
        sub.add_parser(
            "run",
            help="drive the real robot: guided bring-up, then the closed loop",
            description="Bring the robot up step by step (ports, scan, calibration, supply, "
            "bus settings, tare, soft start), then run the controller on the real drivers "
            "(docs/operator.md). Exit 2 if the bring-up refuses (torque never enabled).",
        )
    )
    from robot_runtime.dashboard.cli import add_dashboard_arguments  # imports no rerun/zenoh

    add_dashboard_arguments(
        sub.add_parser(
            "dashboard",
            help="the brain's telemetry live in rerun: web or native viewer, or an .rrd",
            description="Subscribe to a robot's telemetry and log it to rerun (docs/dashboard.md).",
        )
    )
    from robot_runtime import recording_cli

    recording_cli.add_record_arguments(
        sub.add_parser(
            "record",
            help="record every message of a robot over zenoh (lossless, its own session)",
            description="Record STATE, COMMAND, TELEMETRY and HEALTH of a robot into FILE "
            "(docs/recording.md), until --duration or SIGINT/SIGTERM.",
        )
    )
    recording_cli.add_replay_arguments(
        sub.add_parser(
            "replay",
            help="replay a recording through the controller; exit 1 if its commands differ",
            description="Re-run the controller on the recorded observations and check it "
            "issues the recorded commands (bit-identical for a lockstep recording).",
        )
    )
    certs = sub.add_parser(
        "zenoh-certs",
        help="write certificates, passwords and zenoh files for a robot on a LAN",
        description="See `robot-runtime zenoh-certs --help` and docs/deploy.md.",
        add_help=False,
    )
    certs.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def _add_remote_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``body``, ``brain`` and the service commands (``robot_runtime.remote``)."""
    from robot_runtime.remote import brain_cli
    from robot_runtime.remote.body_cli import add_body_arguments

    body = sub.add_parser(
        "body",
        help="run the body (HAL, safety, physics in simulation) and serve it over zenoh",
        description="Run the body next to the robot: publish its STATE each cycle, apply "
        "the brain's commands through the safety stage and the command watchdog, serve "
        "enable/disable/estop/clear_estop/tare/status/reset.",
    )
    add_body_arguments(body)
    brain = sub.add_parser(
        "brain",
        help="run the controller against a body over zenoh and write what sim writes",
        description="Connect to the body at --connect (or the --zenoh-config file's endpoint), "
        "drive its robot with the scenario's controller (the body paces the loop), write "
        "summary.json (with a link section), the trace and the plots into --out. Exit 1 when "
        "the body goes away.",
    )
    brain_cli.add_brain_arguments(brain)
    helps = {
        "enable": "enable the body (re-arms from the measured positions)",
        "disable": "disable the body (torque off)",
        "estop": "e-stop the body (torque off, latched)",
        "clear-estop": "clear the body's latched e-stop (torque stays off until enable)",
        "tare": "tare the body's F/T sensor",
        "status": "print the body's status (JSON)",
        "reset": "put the simulated body's robot back in its initial standing pose (torque "
        "off: enable after it); refused by an emulated or real robot",
    }
    for name, text in helps.items():
        brain_cli.add_service_arguments(sub.add_parser(name, help=text, description=text))


def _cmd_sim(args: argparse.Namespace) -> int:
    from robot_runtime import analysis, report
    from robot_runtime.control.params import load_params
    from robot_runtime.description import load_description
    from robot_runtime.runner import run_scenario
    from robot_runtime.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.duration is not None:
        scenario = scenario.with_duration(args.duration)
    description = load_description(args.robot or scenario.robot)
    params = load_params(args.controller or scenario.controller)
    law = args.arm_law or scenario.arm_law
    if law:
        params = params.with_overrides(arm_law=law)
    if args.seed is not None:
        scenario = scenario.with_seed(args.seed)
    out: Path = args.out or Path("results") / scenario.name
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(
            str(out), "", None, f"cannot create the output folder: {exc.strerror}"
        ) from exc
    if scenario.backend == "mujoco":
        if args.split:
            from robot_runtime.remote.brain_cli import run_split

            return run_split(args, scenario, description, params, out)
        return _run_session(args, scenario, description, params, out)
    if args.split:
        raise ConfigError(
            scenario.source,
            "scenario.backend",
            scenario.backend,
            "--split needs a physics-sim "
            "(mujoco) scenario: the paper's ideal body has no separate process",
        )

    show = not args.quiet and sys.stderr.isatty()

    def progress(fraction: float) -> None:
        print(f"\r  running {scenario.name}: {fraction:4.0%}", end="", file=sys.stderr, flush=True)

    result = run_scenario(description, params, scenario, progress if show else None)
    if show:
        print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
    zmp_dyn = analysis.dynamic_zmp(result)
    summary = analysis.summarise(result, zmp_dyn)
    written = [
        report.write_summary(out, summary),
        report.write_trace(out, result, zmp_dyn, args.trace_format),
    ]
    if not args.no_plots and len(result.trace) > 2:
        written += report.write_plots(out, result, zmp_dyn)
    if not args.quiet:
        print(report.text_summary(summary))
        print(f"  results in {out}/: " + ", ".join(p.name for p in written))
    if result.fault is not None or summary["fell"]:
        return EXIT_FAULT
    return EXIT_OK


def _run_session(
    args: argparse.Namespace,
    scenario: Scenario,
    description: RobotDescription,
    params: ControllerParams,
    out: Path,
) -> int:
    """A scenario on the physics sim: the 14-DOF robot behind the HAL, closed loop."""
    from robot_runtime import report, session
    from robot_runtime.config import Table
    from sim_backend.operator import parse_operator

    table = scenario.operator or Table({}, scenario.source, "operator")
    operator = parse_operator(table, seed=scenario.seed, envelope_n=params.push_envelope_n)
    dt = scenario.control_dt_s
    show = not args.quiet and sys.stderr.isatty()

    def progress(fraction: float) -> None:
        print(f"\r  running {scenario.name}: {fraction:4.0%}", end="", file=sys.stderr, flush=True)

    realtime = args.realtime or scenario.clock == "realtime"
    rec = None
    if args.record is not None:
        from robot_runtime.loop import SensorMount
        from robot_runtime.recording import attach_recording

        rec = attach_recording(
            args.record,
            description,
            params,
            scenario.name,
            control_dt_s=dt,
            duration_s=scenario.duration_s,
            seed=scenario.seed,
            clock="realtime" if realtime else "lockstep",
            mount=SensorMount.for_description(description),
        )
    attachment = None
    if args.dashboard:
        from robot_runtime.dashboard.attach import attach_dashboard

        try:
            attachment = attach_dashboard(args.dashboard, description.name, description.joint_names)
        except ValueError as exc:
            raise ConfigError("<command line>", "dashboard", args.dashboard, str(exc)) from None
    on_tick = _fan_out(
        rec.on_tick if rec is not None else None,
        attachment.on_tick if attachment is not None else None,
    )
    watch = None
    if realtime:  # lockstep runs as fast as it can: no rate to keep
        from robot_runtime.ratewatch import RateEvent, RateMonitor

        watch = RateMonitor(1.0 / dt, floor_fraction=args.rate_floor)

    def on_rate(t: float, ev: RateEvent) -> None:
        if not args.quiet:
            print(f"  t {t:6.1f} s: {ev.event}: {ev.words}", file=sys.stderr, flush=True)

    try:
        result = session.run_sim_session(
            description,
            params,
            operator,
            scenario.duration_s,
            dt,
            physics_dt_s=scenario.physics_dt_s,
            seed=scenario.seed,
            realtime=realtime,
            progress=progress if show else None,
            wrap_body=rec.wrap_body if rec is not None else None,
            on_tick=on_tick,
            rate=watch,
            on_rate=on_rate,
        )
    except BaseException:
        if rec is not None:
            rec.close(None)  # complete up to the failure
        raise
    finally:
        if attachment is not None:
            attachment.close()
    if rec is not None:
        rec.close(result)
    if show:
        print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
    summary = session.summarise_session(result, params, description.name, scenario.name, dt)
    written = [
        report.write_summary(out, summary),
        session.write_session_trace(out, result, args.trace_format),
    ]
    if not args.no_plots and len(result.trace) > 2:
        written += report.write_session_plots(
            out, result, f"{description.name} / {scenario.name} (seed {scenario.seed})"
        )
    if not args.quiet:
        print(session.text_summary(summary))
        print(f"  results in {out}/: " + ", ".join(p.name for p in written))
    return EXIT_FAULT if summary["status"] != "ok" else EXIT_OK


def _fan_out(
    *hooks: Callable[[NDArray[np.float64]], None] | None,
) -> Callable[[NDArray[np.float64]], None] | None:
    """One per-tick hook calling each of ``hooks`` that is given (``None`` if none is)."""
    given = [h for h in hooks if h is not None]
    if not given:
        return None
    if len(given) == 1:
        return given[0]

    def each(row: NDArray[np.float64]) -> None:
        for hook in given:
            hook(row)

    return each


def _cmd_emulate(args: argparse.Namespace) -> int:
    import json
    import signal
    import threading

    from robot_runtime.config import Table
    from robot_runtime.control.paper import PaperController
    from robot_runtime.control.params import load_params
    from robot_runtime.control.whole_body import initial_pose
    from robot_runtime.description import load_description
    from robot_runtime.hardware import load_hardware
    from robot_runtime.model.sagittal import SagittalModel
    from robot_runtime.scenario import load_scenario
    from sim_backend.emulated import EmulatedOptions, start_emulated, wait_forever
    from sim_backend.faults import parse_fault
    from sim_backend.operator import OperatorProfile, parse_operator

    description = load_description(args.robot)
    hardware = load_hardware(args.hardware)
    faults = tuple(parse_fault(f, description.joint_names) for f in args.fault)
    controller_name = args.controller or "small14"
    operator = OperatorProfile()
    dt = 0.005
    physics_dt = 0.001
    if args.scenario:
        sc = load_scenario(args.scenario)
        controller_name = args.controller or sc.controller
        dt, physics_dt = sc.control_dt_s, sc.physics_dt_s
        params = load_params(controller_name)
        operator = parse_operator(
            sc.operator or Table({}, sc.source, "operator"),
            seed=args.seed,
            envelope_n=params.push_envelope_n,
        )
    params = load_params(controller_name)
    controller = PaperController(SagittalModel.from_description(description), params)
    hip, q0 = initial_pose(description, controller)
    robot = start_emulated(
        description,
        hardware,
        operator,
        dt,
        hip,
        q0,
        EmulatedOptions(physics_dt_s=physics_dt, seed=args.seed, faults=faults, stand=True),
    )
    stop = threading.Event()
    try:
        if hardware.servo_bus.kind == "mitcan":
            robot.serve_slcan()
        line = json.dumps(robot.ports(), sort_keys=True)
        if args.ports_file is not None:
            tmp = args.ports_file.with_name(args.ports_file.name + ".tmp")
            tmp.write_text(line + "\n")
            tmp.replace(args.ports_file)
        print(line, flush=True)

        def _stop(signum: int, frame: object) -> None:
            stop.set()

        signal.signal(signal.SIGINT, _stop)
        signal.signal(signal.SIGTERM, _stop)
        timer = None
        if args.duration is not None:
            timer = threading.Timer(args.duration, stop.set)
            timer.daemon = True
            timer.start()

        def _control(t: float) -> None:
            print(
                f"emulate: a run took control at {t:.2f} s (every servo torque on): the stand "
                "let go; the operator's push and the @T faults count from now",
                file=sys.stderr,
                flush=True,
            )

        wait_forever(stop, robot, dt, on_control=_control)
        if timer is not None:
            timer.cancel()
    finally:
        stop.set()
        robot.close()
    return EXIT_OK


def _id_range(text: str) -> list[int]:
    ids: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        try:
            lo, hi = int(a), int(b or a)
        except ValueError:
            raise ConfigError("--ids", "", text, "expected ids like 1-14 or 1,3,5") from None
        if not 0 <= lo <= hi <= 2047:
            raise ConfigError("--ids", "", text, "ids must be 0..2047, low to high")
        ids.extend(range(lo, hi + 1))
    return ids


def _cmd_scan(args: argparse.Namespace) -> int:
    if args.port:
        from drivers.dynamixel.bus import scan
        from drivers.dynamixel.tables import ALL_BAUD_RATES

        bauds = ALL_BAUD_RATES if args.all_bauds else (args.baud,)
        found = scan(args.port, bauds)
        if not found:
            hint = "" if args.all_bauds else " (try --all-bauds)"
            print(
                f"no Dynamixel servo answered on {args.port} at "
                f"{', '.join(str(b) for b in bauds)} baud{hint}"
            )
            return EXIT_FAULT
        print(f"{'id':>4} {'model':<14} {'number':>6} {'firmware':>8} {'baud':>9}")
        for f in found:
            print(f"{f.servo_id:>4} {f.model:<14} {f.model_number:>6} {f.firmware:>8} {f.baud:>9}")
        return EXIT_OK
    from drivers.mitcan.bus import probe

    interface, _, channel = args.can.partition(":")
    if not channel:
        raise ConfigError(
            "--can", "", args.can, "expected INTERFACE:CHANNEL, e.g. slcan:/dev/ttyACM0"
        )
    from drivers.mitcan.config import DEFAULT_MODEL, PRESETS

    model = args.model or DEFAULT_MODEL
    if model not in PRESETS:
        raise ConfigError("--model", "", model, f"unknown MIT model; known: {', '.join(PRESETS)}")
    answers = probe(interface, channel, _id_range(args.ids), ranges=PRESETS[model])
    if not answers:
        print(f"no MIT actuator answered on {interface}:{channel}")
        return EXIT_FAULT
    print(f"{'id':>4} {'position rad':>12} {'velocity':>9} {'torque':>7}  ({model} ranges)")
    for a in answers:
        print(
            f"{a.motor_id:>4} {a.position_rad:>12.4f} {a.velocity_radps:>9.3f} {a.torque_nm:>7.3f}"
        )
    return EXIT_OK


def _hardware_from(args: argparse.Namespace) -> HardwareConfig:
    """The hardware config: with the ports given by ``--servo-port``, ``--can-channel``,
    ``--can-interface`` and ``--ft-port`` where the command has them, and those of a running
    emulator if ``--emulated`` is given (it wins)."""
    import json

    from robot_runtime.hardware import load_hardware

    hw = load_hardware(args.hardware)
    hw = hw.with_ports(
        servo_port=getattr(args, "servo_port", None),
        can_channel=getattr(args, "can_channel", None),
        ft_port=getattr(args, "ft_port", None),
    )
    from dataclasses import replace

    interface = getattr(args, "can_interface", None)
    if interface is not None:
        hw = replace(hw, servo_bus=replace(hw.servo_bus, interface=interface))
    if args.emulated is None:
        placeholders = hw.emulated_placeholders()
        if placeholders:
            key, value = placeholders[0]
            raise ConfigError(
                hw.source,
                key,
                value,
                f"{hw.name} is an emulated hardware config: pass --emulated PORTS.json, the "
                f"file `robot-runtime emulate --hardware {hw.name} --ports-file PORTS.json` "
                "writes",
            )
        return hw
    try:
        info = json.loads(args.emulated.read_text().splitlines()[0])
        bus = info["servo_bus"]
        ft = info["ft_sensor"]["port"]
    except (OSError, ValueError, KeyError, IndexError) as exc:
        raise ConfigError(
            str(args.emulated), "", None, f"not the JSON line of `robot-runtime emulate`: {exc}"
        ) from exc
    if bus.get("kind") == "mitcan":
        hw = hw.with_ports(can_channel=bus["channel"], ft_port=ft)
        return replace(hw, servo_bus=replace(hw.servo_bus, interface=bus["interface"]))
    return hw.with_ports(servo_port=bus["port"], ft_port=ft)


def _cmd_bus_doctor(args: argparse.Namespace) -> int:
    from drivers.doctor import diagnose
    from robot_runtime.description import load_description
    from robot_runtime.session import make_hardware_body

    description = load_description(args.robot)
    hw = _hardware_from(args)
    body = make_hardware_body(description, hw)
    try:
        body.bus.configure()
        report = diagnose(body.bus, description, hw.servo_bus.port or None, args.rate)
    finally:
        body.close_quietly()
    print("\n".join(report.lines()))
    return EXIT_OK if not report.problems else EXIT_FAULT


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from calib import fileio, procedures
    from calib.model import calibration_from_description
    from robot_runtime import terminal
    from robot_runtime.description import load_description
    from robot_runtime.session import make_hardware_body

    description = load_description(args.robot)
    if args.what == "servos" and not args.calib.exists():
        # a first calibration: start from the description's zero pose and limits
        calibration = calibration_from_description(description, description.name)
    else:  # verify and ft need the file: a missing one is bad input (exit 2)
        calibration = fileio.load_calibration(args.calib, description)
    if args.what != "verify" and not args.yes:  # before any port is opened
        question = "that the bar is unloaded" if args.what == "ft" else "the zero pose"
        terminal.require_terminal(question)
    if args.what == "servos" and not args.zero_only:
        terminal.require_terminal(
            "the end of each joint's range sweep (Enter)",
            "run it on a terminal, or pass --zero-only to keep the recorded ranges",
        )
    hw = _hardware_from(args)

    def confirm(question: str) -> bool:
        if args.yes:
            print(f"{question} [yes: --yes]")
            return True
        try:
            answer = input(f"{question} [y/N] ")
        except EOFError:  # Ctrl-D at the prompt: no
            return False
        return answer.strip().lower() in ("y", "yes")

    tty = sys.stdout.isatty()

    def show(p: procedures.Progress) -> None:
        values = " ".join(f"{k} {v:+.3f}" for k, v in p.values.items())
        text = (
            f"  {p.step}"
            + (f" {p.joint}" if p.joint else "")
            + (f" {p.done}/{p.total}" if p.total else "")
            + (f": {values}" if values else "")
        )
        if p.message:
            text += f" ({p.message})"
        if tty:
            print("\r" + text.ljust(78), end="", flush=True)
        elif p.step in ("done", "waiting for the operator") or p.done == p.total:
            print(text)

    body = make_hardware_body(description, hw, calibration)
    try:
        if args.what == "verify":
            body.bus.configure()
            report = procedures.verify(calibration, body.bus, description)
            print(report.summary())
            return EXIT_OK if report.ok else EXIT_FAULT
        if args.what == "ft":
            body.sensor.configure()
            ft = calibration.ft[0] if calibration.ft else None
            if ft is None:
                raise ConfigError(str(args.calib), "ft", None, "the file has no F/T sensor")
            if not confirm("Is the bar unloaded (nobody touching it)?"):
                return EXIT_USAGE
            new = procedures.calibrate_ft(body.sensor, args.samples, calibration=ft, progress=show)
            calibration = calibration.with_ft(new)
        else:
            body.bus.configure()
            joints = tuple(args.joint) or None
            calibration = procedures.capture_zero(
                body.bus,
                joints,
                calibration=calibration,
                samples=args.samples,
                confirm=lambda: confirm(
                    "Torque is off. Put the robot in its zero pose (docs/calibration.md). Ready?"
                ),
                progress=show,
            )
            if tty:
                print()
            if not args.zero_only:
                import select
                import time as _time

                def advance(joint: str, n: int) -> bool:
                    # sample every 20 ms until the operator presses Enter
                    if n == 0:
                        print(f"\n  Move {joint} slowly through its whole range, then press Enter.")
                    _time.sleep(0.02)
                    ready, _, _ = select.select([sys.stdin], [], [], 0.0)
                    if ready:
                        sys.stdin.readline()
                        return False
                    return True

                calibration = procedures.sweep_ranges(
                    body.bus, joints, calibration=calibration, advance=advance, progress=show
                )
        result = fileio.save_calibration(calibration, args.calib, description=description)
        print(
            f"saved {result.path}"
            + (f" (previous kept as {result.backup})" if result.backup else "")
        )
        return EXIT_OK
    finally:
        body.close_quietly()


def _cmd_configs(args: argparse.Namespace) -> int:
    for kind in ("robots", "controllers", "scenarios", "hardware"):
        print(f"{kind}: {', '.join(available(kind)) or '(none)'}")
    return EXIT_OK


_SERVICE_COMMANDS = ("enable", "disable", "estop", "clear-estop", "tare", "status", "reset")


def _cmd_body(args: argparse.Namespace) -> int:
    from robot_runtime.errors import LinkError
    from robot_runtime.remote.body_cli import one_line, run_body

    try:
        return run_body(args)
    except LinkError as exc:  # a port in use, an unbindable endpoint: bad input
        print(f"robot-runtime: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``robot-runtime`` console script; returns the exit status.

    From the command line (``argv`` is ``None``), a command that opened a zenoh session
    ends the process with :func:`os._exit` once its output is flushed: during the
    interpreter's teardown zenoh's own threads sometimes abort the process ("FATAL: exception
    not rethrown", SIGABRT), which would replace the command's exit status.
    """
    status = _main(argv)
    if argv is None and "zenoh" in sys.modules:
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


def _lazy(module: str, name: str) -> Callable[[argparse.Namespace], int]:
    """A command whose module is imported only when it runs (zenoh, rerun, the drivers)."""

    def command(args: argparse.Namespace) -> int:
        import importlib

        run: Callable[[argparse.Namespace], int] = getattr(importlib.import_module(module), name)
        return run(args)

    return command


def _main(argv: Sequence[str] | None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    if words[:1] == ["zenoh-certs"]:
        # its own parser (robot_runtime.transport.certs), options and all
        from robot_runtime.transport import certs

        return certs.main(words[1:])
    args = _parser().parse_args(argv)
    try:
        commands = {
            "sim": _cmd_sim,
            "emulate": _cmd_emulate,
            "scan": _cmd_scan,
            "bus-doctor": _cmd_bus_doctor,
            "calibrate": _cmd_calibrate,
            "configs": _cmd_configs,
            "body": _cmd_body,
            "brain": _lazy("robot_runtime.remote.brain_cli", "cmd_brain"),
            "run": _lazy("robot_runtime.operator_run", "run_operator"),
            "reboot": _lazy("robot_runtime.servo_reboot", "run_reboot"),
            "dashboard": _lazy("robot_runtime.dashboard.cli", "run_dashboard"),
            "record": _lazy("robot_runtime.recording_cli", "run_record"),
            "replay": _lazy("robot_runtime.recording_cli", "run_replay"),
        }
        if args.command in _SERVICE_COMMANDS:
            return _lazy("robot_runtime.remote.brain_cli", "cmd_service")(args)
        return commands[args.command](args)
    except ConfigError as exc:
        print(f"robot-runtime: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RobotRuntimeError as exc:
        print(f"robot-runtime: error: {exc}", file=sys.stderr)
        return EXIT_FAULT
    except KeyboardInterrupt:
        print("robot-runtime: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
