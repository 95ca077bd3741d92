"""``robot-runtime run``: drive the real robot in one process (docs/operator.md).

A guided bring-up (:mod:`robot_runtime.bringup`), each step printed with ✓/✗ and its words,
then the closed loop on the real drivers, with a status line about every 0.5 s.  Any refusal
exits 2 with the reason, before torque is ever enabled.  Ctrl-C holds the robot, then turns
torque off and writes ``summary.json`` and the trace into ``--out`` as ``sim`` does.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime import bringup, pacing, ratewatch, terminal
from robot_runtime.argtypes import add_hardware_arguments
from robot_runtime.argtypes import duration as positive_duration
from robot_runtime.body import Body, BodyEvent
from robot_runtime.errors import ConfigError
from robot_runtime.hardware import HardwareConfig
from robot_runtime.loop import (
    FT_TIMEOUT_S,
    BarForceEstimator,
    BodyWrapper,
    LoopResult,
    SensorMount,
    TruthSample,
    trace_columns,
)
from robot_runtime.transport.link import DEFAULT_ENDPOINT, LinkSettings

FloatArray = NDArray[np.float64]

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_REFUSED = 2
#: Without --duration the run lasts until Ctrl-C, at most this long (the trace is preallocated).
MAX_DURATION_S = 600.0
#: Seconds between two status lines.
STATUS_EVERY_S = 0.5
#: Seconds the robot is held after Ctrl-C before torque goes off.
HOLD_S = 0.5


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``robot-runtime run``."""
    add_hardware_arguments(parser)
    parser.add_argument("--calib", type=Path, help="calibration file to verify and drive with")
    parser.add_argument(
        "--yes", action="store_true", help="do not ask the operator to confirm the F/T tare"
    )
    parser.add_argument(
        "--duration",
        type=positive_duration,
        metavar="S",
        help=f"control for S seconds (default: until Ctrl-C, at most {MAX_DURATION_S:.0f})",
    )
    parser.add_argument("--out", type=Path, help="output folder (default: results/run)")
    parser.add_argument(
        "--scenario", help="scenario whose controller and control period to use (name or TOML)"
    )
    parser.add_argument(
        "--controller", help="controller name or TOML path (default: the scenario's, or small14)"
    )
    parser.add_argument(
        "--trace-format", choices=("npz", "csv"), default="npz", help="trace file format"
    )
    parser.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="serve the e-stop, disable and status services here while the robot is under "
        "torque, for `robot-runtime estop --connect ENDPOINT` (default: the --zenoh-config "
        f"file's, else {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--no-listen", action="store_true", help="serve no services (Ctrl-C stops the run)"
    )
    parser.add_argument("--prefix", help="key prefix of the services (default robots/ROBOT)")
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE", help="a zenoh JSON5 file")
    parser.add_argument(
        "--record",
        type=Path,
        metavar="FILE",
        help="record every observation, command and trace row of the run (docs/recording.md); "
        "complete up to the moment the run stops",
    )
    parser.add_argument(
        "--rate-floor",
        type=ratewatch.floor_argument,
        metavar="F",
        help=ratewatch.FLOOR_HELP.replace(
            "(default ", "(default: the hardware config's rate_floor, else "
        ),
    )


class WallPlant:
    """Time on the wall clock: on hardware nothing advances but time; the truth is unknown.

    :meth:`request_stop` makes the next :meth:`truth` report a stop, which ends the loop
    through its own path (the body is disabled there; :class:`BroughtUpBody` holds first).
    """

    STOP = "operator stop (Ctrl-C)"

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self.stop = threading.Event()
        #: Who asked for the stop (Ctrl-C, the e-stop service...).
        self.stop_reason = self.STOP

    @property
    def time_s(self) -> float:
        """Seconds on the monotonic clock."""
        return self._clock()

    def advance(self, dt: float) -> None:
        """Nothing: the loop paces itself in real time."""

    def truth(self, out: TruthSample) -> None:
        """No simulator: everything stays NaN; a requested stop is reported as ``fell``."""
        if self.stop.is_set():
            out.fell = self.stop_reason

    def request_stop(self, reason: str = STOP) -> None:
        """End the run at the next tick (Ctrl-C, or a service call); the first reason stays."""
        if not self.stop.is_set():
            self.stop_reason = reason
        self.stop.set()


class BroughtUpBody(BodyWrapper):
    """A :class:`Body` the bring-up already configured and enabled, for ``run_closed_loop``:
    ``configure`` does nothing, ``enable`` re-syncs the safety stage to the measured pose
    (torque is already on), and ``disable`` after an operator stop holds first."""

    def __init__(self, body: Body, plant: WallPlant, hold_s: float = HOLD_S) -> None:
        super().__init__(body)
        self.body = body
        self.plant = plant
        self.hold_s = hold_s

    def configure(self, t: float = math.nan) -> None:
        self.body.events.append(BodyEvent(t, "configured", "by the bring-up"))

    def enable(self, t: float = math.nan) -> None:
        self.body.safety.resync(self.body.bus.read().position_rad)
        self.body.events.append(BodyEvent(t, "enabled", "torque on since the soft start"))

    def disable(self, t: float = math.nan, reason: str = "disabled") -> None:
        body = self.body
        if self.plant.stop.is_set():
            why = self.plant.stop_reason
            body.hold(t, why)
            deadline = time.monotonic() + self.hold_s
            while time.monotonic() < deadline:
                body.write(body.safety.last_sent, 0.02)
                time.sleep(0.02)
            reason = f"{why}: held {self.hold_s:.1f} s, then torque off"
        body.disable(t, reason)


class StopRequestedError(Exception):
    """A service call asked the run to stop while it was not in control yet (soft start)."""


def link_settings(args: argparse.Namespace) -> LinkSettings:
    """Where ``run`` serves its services: ``--listen`` > the ``--zenoh-config`` file's listen
    endpoints > ``tcp/127.0.0.1:7447`` (loopback)."""
    return LinkSettings(
        listen=(args.listen,) if args.listen else (),
        config_file=args.zenoh_config,
        default_listen=(DEFAULT_ENDPOINT,),
    )


class RunServices:
    """The services of a running ``robot-runtime run`` (the body node's keys and messages, so
    ``robot-runtime estop|disable|status --connect ENDPOINT`` work against it).

    ``estop`` and ``disable`` stop the run as Ctrl-C does: hold, then torque off (during the
    soft start: torque off at once).  ``status`` answers a JSON object (mode, time, steps, bar
    force, the hottest joint).  ``enable``, ``clear_estop`` and ``tare`` are refused: they
    belong to a body node.  Calls are queued by zenoh's threads and answered by the control
    loop's thread, once a tick (during the soft start, once a step of it).
    """

    STOPS = ("estop", "disable")

    def __init__(self, link: Any, calls: Any, plant: WallPlant, robot: str) -> None:
        self.link = link
        self.calls = calls
        self.plant = plant
        self.robot = robot
        self.mode = "soft_start"
        #: the newest trace row and where its status fields are (set by the loop's hook)
        self.row: NDArray[np.float64] | None = None
        self.fields: dict[str, int] = {}

    @classmethod
    def open(cls, args: argparse.Namespace, robot: str, plant: WallPlant) -> RunServices:
        """Listen on ``args.listen``.

        Raises:
            ConfigError, LinkError: a bad endpoint or zenoh file, or the endpoint is taken.
        """
        from robot_runtime.transport.keys import SERVICES, Keys
        from robot_runtime.transport.link import Link, ServiceQueue

        if args.zenoh_config is not None and not args.zenoh_config.is_file():
            raise ConfigError(str(args.zenoh_config), "", None, "no such zenoh config file")
        link = Link(link_settings(args), Keys.for_robot(robot, args.prefix), "body")
        calls = ServiceQueue()
        try:
            link.serve(SERVICES, calls)
            link.announce("body")
        except BaseException:
            link.close()
            raise
        return cls(link, calls, plant, robot)

    @property
    def where(self) -> str:
        """Endpoint and prefix, for the operator."""
        return f"{', '.join(self.link.listening)} (prefix {self.link.keys.prefix})"

    def poll(self) -> None:
        """Answer every queued call (the loop's thread)."""
        from robot_runtime.transport import messages as msg

        for call in self.calls.drain():
            if call.name in self.STOPS:
                self.plant.request_stop(f"{call.name} (service)")
                ok, words = True, f"{call.name}: stopping: holding, then torque off"
            elif call.name == "status":
                ok = True
                row = self.row
                now = {} if row is None else {k: float(row[i]) for k, i in self.fields.items()}
                words = json.dumps(
                    {"robot": self.robot, "mode": self.mode, "stopping": self.plant.stop.is_set()}
                    | now,
                    default=str,
                )
            else:
                ok, words = (
                    False,
                    (
                        f"refused: {call.name} is a body node's service; `robot-runtime run` "
                        "serves estop, disable and status"
                    ),
                )
            with contextlib.suppress(Exception):  # the caller went away: nothing to answer
                self.link.answer(call, msg.encode_ack(ok, words))

    def sleeper(self) -> Callable[[float], None]:
        """A ``sleep`` for the soft start that answers calls and raises
        :class:`StopRequestedError` once a stop was asked."""

        def sleep(dt: float) -> None:
            self.poll()
            if self.plant.stop.is_set():
                raise StopRequestedError(self.plant.stop_reason)
            time.sleep(dt)

        return sleep

    def close(self) -> None:
        """Stop serving (idempotent)."""
        self.link.close()


def status_printer(
    joint_names: tuple[str, ...],
    print_line: Callable[[str], None],
    every_s: float = STATUS_EVERY_S,
    clock: Callable[[], float] = time.monotonic,
    warning: Callable[[], str | None] | None = None,
) -> Callable[[FloatArray], None]:
    """A per-tick hook printing one status line every ``every_s``: state, steps, bar force,
    stability margin, hottest joint, loop rate, and ``warning()`` when it gives one (the rate
    watch's ``⚠ rate low: ... (cause)``)."""
    cols = trace_columns(joint_names)
    i = {c: cols.index(c) for c in ("t", "phase", "step_count", "f_x", "margin_static")}
    i_period = cols.index("period_us")
    temp0 = cols.index(f"temp_{joint_names[0]}")
    n_j = len(joint_names)
    last = [-math.inf]
    periods: list[float] = []

    def hook(row: FloatArray) -> None:
        p = float(row[i_period])
        if math.isfinite(p) and p > 0:
            periods.append(p)
        now = clock()
        if now - last[0] < every_s:
            return
        last[0] = now
        temps = row[temp0 : temp0 + n_j]
        if np.isfinite(temps).any():
            k = int(np.nanargmax(temps))
            hot = f"{joint_names[k]} {temps[k]:.1f} °C"
        else:
            hot = "n/a"
        rate = 1e6 / float(np.median(periods)) if periods else math.nan
        periods.clear()
        state = "double support" if row[i["phase"]] == 0 else "stepping"
        print_line(
            f"  t {row[i['t']]:6.1f} s | {state:<14} | steps {int(row[i['step_count']]):3d} | "
            f"bar f_x {row[i['f_x']]:+6.2f} N | margin {row[i['margin_static']]:+.3f} m | "
            f"hottest {hot} | {rate:5.0f} Hz"
            + (f" | {w}" if warning is not None and (w := warning()) else "")
        )

    return hook


def bar_force_before_tare(
    body: Body, mount: SensorMount, dt: float, samples: int = 20
) -> FloatArray:
    """The bar force (N, world frame, on the robot: x forward, y left, z up) the tare at the
    start of control is about to take for zero: the mean of ``samples`` reads while the servos
    hold their pose (each read followed by a hold write of period ``dt`` s, as the loop's tare
    does); NaN where the sensor gave nothing finite.

    Raises:
        HalError: a device failed while reading or holding.
    """
    from robot_runtime.errors import ControlError

    est = BarForceEstimator(mount)
    for _ in range(samples):
        est.add_tare_sample(body.read())
        body.write(body.safety.last_sent, dt)
    try:
        f0, _ = est.tare()
    except ControlError:
        return np.full(3, math.nan)
    return np.asarray(mount.sign * f0, dtype=np.float64)


def _after_fault_words(
    result: LoopResult, latched: str | None, hardware: HardwareConfig
) -> list[str]:
    """What the operator must do after the run: reboot a latched servo (``latched``: its
    joint), or cut the power where torque off could not be confirmed (a servo or the whole
    bus gone)."""
    from robot_runtime.servo_reboot import recovery_hint

    lines: list[str] = []
    if latched is not None:
        hint = recovery_hint(hardware.servo_bus.kind, hardware.name, [latched])
        lines.append(f"  {latched} latched its shutdown; to recover: {hint}")
    unconfirmed = [r for _t, e, r in result.events if e in ("torque_off_failed", "close_failed")]
    if unconfirmed:
        lines.append(
            "  ! torque off could not be confirmed ("
            + unconfirmed[0]
            + "): the servos that did not answer may still hold their last goal with torque "
            "on; switch the servo power off before touching the robot, then check the cable "
            "or the adapter"
        )
    return lines


def _bus_retries(bus: Any) -> int | None:
    """Transactions the servo bus has sent again so far (``None``: it does not count them)."""
    retries = getattr(getattr(bus, "stats", None), "retries", None)
    return retries if isinstance(retries, int) else None


def run_operator(args: argparse.Namespace) -> int:
    """``robot-runtime run``; returns the exit status (0 ok, 1 fault in the run, 2 refused)."""
    from robot_runtime import report, session
    from robot_runtime.cli import _hardware_from
    from robot_runtime.control.paper import PaperController
    from robot_runtime.control.params import load_params
    from robot_runtime.control.whole_body import initial_pose
    from robot_runtime.description import load_description
    from robot_runtime.loop import SensorMount, run_closed_loop
    from robot_runtime.model.sagittal import SagittalModel
    from robot_runtime.protection import Protection
    from robot_runtime.registry import bus_doctor, servo_scanner

    out = print
    if not args.yes:  # before any port is opened: nobody could answer the tare's question
        terminal.require_terminal("that the bar is unloaded (the F/T tare)")
    description = load_description(args.robot)
    controller_name = args.controller or "small14"
    dt = 0.005
    scenario_name = "run"
    if args.scenario:
        from robot_runtime.scenario import load_scenario

        sc = load_scenario(args.scenario)
        controller_name = args.controller or sc.controller
        dt = sc.control_dt_s
        scenario_name = sc.name
    params = load_params(controller_name)
    hardware = _hardware_from(args)
    calibration = None
    if args.calib is not None:
        from calib import fileio

        calibration = fileio.load_calibration(args.calib, description)
    folder: Path = args.out or Path("results") / "run"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(str(folder), "", None, f"cannot create the output folder: {exc}") from exc
    duration = args.duration if args.duration is not None else MAX_DURATION_S

    out(f"bring-up of {description.name} on {hardware.name} ({hardware.source})")
    body = session.make_hardware_body(description, hardware, calibration)
    protection = Protection.from_description(description)
    expected = bringup.expected_servos(description)

    def refuse(step: bringup.StepResult) -> int:
        out(step.line())
        for _t, event, reason in body.close_quietly():
            out(f"  ({event}: {reason})")
        out("robot-runtime: refused: " + step.words)
        return EXIT_REFUSED

    plant = WallPlant()
    services: RunServices | None = None
    try:
        step, found = bringup.open_ports(
            hardware, expected, body.sensor, servo_scanner(hardware.servo_bus.kind)
        )
        if not step.ok:
            return refuse(step)
        out(step.line())
        step = bringup.check_scan(expected, found)
        if not step.ok:
            return refuse(step)
        out(step.line())
        from robot_runtime.errors import HalError

        try:
            body.bus.configure()
        except HalError as exc:
            return refuse(bringup.StepResult("configure the servos", False, str(exc)))
        if calibration is not None:
            from calib import procedures

            step = bringup.check_calibration(
                procedures.verify(calibration, body.bus, description), str(args.calib)
            )
        else:
            step = bringup.check_calibration(None)
        if not step.ok:
            return refuse(step)
        out(step.line())
        states = body.bus.read()
        step = bringup.check_supply(
            body.bus.joint_names,
            description.servo.model if description.servo is not None else None,
            states.voltage_v,
            states.temperature_c,
            [lim.temp_warn_c for lim in protection.limits],
        )
        if not step.ok:
            return refuse(step)
        out(step.line())
        doctor = None
        if hardware.servo_bus.kind == "dynamixel":
            doctor = bus_doctor()(body.bus, description, hardware.servo_bus.port, 1.0 / dt)
        step = bringup.check_bus_settings(doctor)
        if not step.ok:
            return refuse(step)
        out(step.line())
        step = bringup.confirm_tare(args.yes, input)
        if not step.ok:
            return refuse(step)
        out(step.line())

        if not args.no_listen:
            from robot_runtime.errors import LinkError

            try:
                services = RunServices.open(args, description.name, plant)
            except (LinkError, ConfigError) as exc:
                return refuse(
                    bringup.StepResult(
                        "services",
                        False,
                        f"{exc} (pass another --listen endpoint, or --no-listen)",
                    )
                )
            out(f"✓ services: estop, disable and status on {services.where}")
        controller = PaperController(SagittalModel.from_description(description), params)
        _hip, q0 = initial_pose(description, controller)
        try:
            step = bringup.soft_start(
                body, q0, dt, sleep=services.sleeper() if services else time.sleep
            )
        except StopRequestedError as exc:
            body.close_quietly()
            if services is not None:
                services.close()
            out(f"✗ soft start: stopped by {exc}: torque off")
            return EXIT_FAULT
        out(step.line())
        if not step.ok:
            body.close_quietly()
            if services is not None:
                services.close()
            return EXIT_FAULT
        try:
            load = bar_force_before_tare(body, SensorMount.for_description(description), dt)
        except HalError as exc:
            load = np.full(3, math.nan)
            out(f"  (F/T load: {exc})")
        step = bringup.check_bar_load(load, params.push_envelope_n)
        if not step.ok:
            if services is not None:
                services.close()
            return refuse(step)
        out(step.line())

    except BaseException:
        body.close_quietly()  # Ctrl-C or an error during the bring-up: torque off
        if services is not None:
            services.close()
        raise
    wrapped = BroughtUpBody(body, plant)
    previous = None
    if threading.current_thread() is threading.main_thread():

        def on_sigint(signum: int, frame: FrameType | None) -> None:
            plant.request_stop()
            signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C: e-stop

        previous = signal.signal(signal.SIGINT, on_sigint)
    out(
        f"✓ control: {controller_name} at {1.0 / dt:.0f} Hz for "
        + (f"{args.duration:.1f} s" if args.duration is not None else "until Ctrl-C")
        + " (tares the F/T sensor first)"
    )
    floor = args.rate_floor if args.rate_floor is not None else hardware.rate_floor
    watch = ratewatch.RateMonitor(1.0 / dt, floor_fraction=floor)

    def on_rate(t: float, ev: ratewatch.RateEvent) -> None:
        if ev.event == ratewatch.RATE_FLOOR:
            out(f"  ✗ t {t:6.1f} s: {ev.words}: holding, then torque off")
            plant.request_stop(ev.words)  # the usual stop: held HOLD_S, then torque off
        else:
            mark = "⚠" if ev.event == ratewatch.RATE_LOW else "✓"
            out(f"  {mark} t {t:6.1f} s: {ev.event}: {ev.words}")

    status_line = status_printer(description.joint_names, out, warning=watch.warning)
    on_tick = status_line
    loop_body: Any = wrapped
    rec = None
    ft_timeout = max(FT_TIMEOUT_S, hardware.ft_sensor.stale_timeout_ms * 1e-3)
    if args.record is not None:
        from robot_runtime.recording import attach_recording

        rec = attach_recording(
            args.record,
            description,
            params,
            scenario_name,
            control_dt_s=dt,
            duration_s=duration,
            clock="realtime",
            mount=SensorMount.for_description(description),
            ft_timeout_s=ft_timeout,
        )
        loop_body = rec.wrap_body(wrapped)
        record_row = rec.on_tick

        def on_tick(row: NDArray[np.float64]) -> None:
            record_row(row)
            status_line(row)

    if services is not None:
        services.mode = "control"
        hooks = on_tick
        serve = services.poll
        cols = trace_columns(description.joint_names)
        services.fields = {c: cols.index(c) for c in ("t", "step_count", "f_x", "margin_static")}

        def on_tick(row: NDArray[np.float64]) -> None:
            hooks(row)
            services.row = row  # read only when a status call comes
            serve()

    result = None
    retries0 = _bus_retries(body.bus)
    try:
        result = run_closed_loop(
            description,
            params,
            loop_body,
            plant,
            SensorMount.for_description(description),
            duration,
            dt,
            controller=controller,
            realtime=True,
            on_tick=on_tick,
            protection=protection,
            ft_timeout_s=ft_timeout,
            rate=watch,
            bus_retries=lambda: _bus_retries(body.bus),
            on_rate=on_rate,
        )
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        closing = body.close_quietly()
        if services is not None:
            services.close()
        if rec is not None:
            rec.close(result)  # complete up to where the run stopped
    result.events.extend(closing)
    if plant.stop.is_set() and result.fell == plant.stop_reason:
        result.fell = None
        result.fall_time_s = None
        who = "the operator" if plant.stop_reason == WallPlant.STOP else plant.stop_reason
        out(f"  stopped by {who}: held, then torque off")
    with warnings.catch_warnings():  # the truth columns are all NaN on hardware
        warnings.simplefilter("ignore", RuntimeWarning)
        summary = session.summarise_session(result, params, description.name, scenario_name, dt)
    summary["hardware"] = hardware.name
    summary["bringup"] = "ok"
    retries1 = _bus_retries(body.bus)
    rate = pacing.rate_report(
        result, dt, None if retries0 is None or retries1 is None else retries1 - retries0
    )
    summary["rate"] = rate.as_dict() | {
        "rate_low_episodes": watch.episodes,
        "floor_fraction": watch.floor_fraction,
        "floor_stop": watch.stop.words if watch.stop is not None else None,
    }
    written = [
        report.write_summary(folder, summary),
        session.write_session_trace(folder, result, args.trace_format),
    ]
    status = summary["status"]
    ran = f"{summary['duration_s']:.1f} s, {summary['step_count']} steps"
    if watch.stop is not None:  # the loop stopped on the floor (its fault says so)
        out(f"✗ run: stopped: {watch.stop.words}, {ran}: held, then torque off")
        if not rate.kept:
            out(f"  ⚠ over the whole run: {rate.words()}")
    elif status == "ok" and not rate.kept:  # not ok, not a fault: exit status 0 (issue 12)
        out(f"⚠ run: did not keep its rate, {ran}: {rate.words()}")
    else:
        out(
            f"{'✓' if status == 'ok' else '✗'} run: {status}, {ran}"
            + (f"; fault: {summary['fault']}" if summary["fault"] else "")
        )
        if not rate.kept:
            out(f"  ⚠ the rate was not kept either: {rate.words()}")
    for line in _after_fault_words(result, body.bus.fault_joint, hardware):
        out(line)
    out(f"  results in {folder}/: " + ", ".join(p.name for p in written))
    sys.stdout.flush()
    return EXIT_OK if status == "ok" else EXIT_FAULT
