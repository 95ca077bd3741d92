"""Command line of the brain side: ``robot-runtime brain``, the service commands
(``enable``, ``disable``, ``estop``, ``clear-estop``, ``tare``, ``status``, ``reset``) and
``robot-runtime sim --split`` (the body in a child process, the brain here).

Exit status as everywhere: 0 success; 1 the run ended in a fault, a fall, or the body went
away (one line says why, the moment it is known); 2 bad input: an unreachable endpoint, a
malformed zenoh config, no body on the prefix (the prefixes that have one are named), each in
one line, within a few seconds, without a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from robot_runtime.errors import ConfigError, LinkError, RobotRuntimeError

if TYPE_CHECKING:
    from robot_runtime.control.params import ControllerParams
    from robot_runtime.description import RobotDescription
    from robot_runtime.remote.brain_node import BrainResult, BrainSettings
    from robot_runtime.scenario import Scenario
    from robot_runtime.transport.keys import Keys
    from robot_runtime.transport.link import LinkSettings

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2

#: The service commands and the body's service each calls.
SERVICE_COMMANDS = {
    "enable": "enable",
    "disable": "disable",
    "estop": "estop",
    "clear-estop": "clear_estop",
    "tare": "tare",
    "status": "status",
    "reset": "reset",
}
#: How long ``sim --split`` waits for the body's ready line (s): it imports MuJoCo and builds
#: the robot first, slow on a loaded machine.
READY_TIMEOUT_S = 60.0
#: How long the body gets to end after SIGTERM before SIGKILL (s).
TERM_TIMEOUT_S = 5.0


def _error(text: str) -> None:
    print(f"robot-runtime: error: {text}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------ arguments


def _add_link_arguments(p: argparse.ArgumentParser, brain: bool) -> None:
    from robot_runtime.transport.link import DEFAULT_ENDPOINT

    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="the body's endpoint, e.g. tcp/127.0.0.1:7447 (default: the --zenoh-config "
        f"file's, else {DEFAULT_ENDPOINT})",
    )
    if brain:
        p.add_argument(
            "--robot",
            help="robot name or TOML path (default: the robot of the body it connects to; it "
            "is an error if the body runs another one)",
        )
        p.add_argument(
            "--prefix",
            help="key prefix of the robot (default robots/ROBOT, or the one prefix a body is "
            "present on)",
        )
    else:
        who = p.add_mutually_exclusive_group()
        who.add_argument("--robot", default="small14", help="robot name (default small14)")
        who.add_argument("--prefix", help="key prefix of the robot (default robots/ROBOT)")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE", help="a zenoh JSON5 file")


def add_brain_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``robot-runtime brain``."""
    from robot_runtime.argtypes import duration as _duration
    from robot_runtime.argtypes import non_negative, positive_ms

    _add_link_arguments(p, brain=True)
    p.add_argument("--controller", help="controller name or TOML path (default: the scenario's)")
    p.add_argument(
        "--scenario",
        default="stand",
        help="scenario whose control rate, length and controller to use (the operator is the "
        "body's; default: stand)",
    )
    p.add_argument(
        "--duration", type=_duration, metavar="S", help="override the scenario's length (s)"
    )
    p.add_argument(
        "--enable",
        action="store_true",
        help="enable the body; without it, wait for `robot-runtime enable`",
    )
    p.add_argument(
        "--state-timeout-ms",
        type=positive_ms,
        metavar="MS",
        help="no STATE for this long and the brain stops commanding (default: the body's "
        "watchdog + 2 x the round trip measured at connect + 50 ms, 300 ms on one host; a "
        "killed body is noticed at once by its presence token)",
    )
    p.add_argument(
        "--ride-through-ms",
        type=non_negative,
        metavar="MS",
        help="after a state timeout, wait this long for STATE before the body counts as lost; "
        "also how long a body in hold is commanded on so that it resumes (default: the "
        "body's relax_after_ms, 1000 by default; 0: end the run at once). The brain never "
        "e-stops a body it lost: its watchdog holds",
    )
    from robot_runtime import ratewatch

    p.add_argument(
        "--rate-floor",
        type=ratewatch.floor_argument,
        metavar="F",
        help="stop commanding (the body's watchdog holds, then its relax ladder) when the "
        f"brain's tick rate stays below this fraction of the control rate for "
        f"{ratewatch.FLOOR_S:g} s (default {ratewatch.FLOOR_FRACTION:g}; 0: never); below "
        f"{ratewatch.LOW_FRACTION:g} of it over {ratewatch.WINDOW_S:g} s is a rate_low event",
    )
    p.add_argument("--out", type=Path, help="output folder (default: results/brain-SCENARIO)")
    p.add_argument("--trace-format", choices=("npz", "csv"), default="npz")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of the service commands (``enable``, ``status``...)."""
    _add_link_arguments(p, brain=False)
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="wait for the reply (s)")


def _brain_settings(args: argparse.Namespace) -> BrainSettings:
    """The brain's settings from ``--state-timeout-ms`` (``brain``, and ``sim --split``)."""
    from robot_runtime.remote.brain_node import DERIVED, BrainSettings

    kw: dict[str, float] = {}
    ms = getattr(args, "state_timeout_ms", None)
    if ms is not None:
        kw["state_timeout_s"] = ms * 1e-3
    ride = getattr(args, "ride_through_ms", None)
    if ride is not None:
        kw["ride_through_s"] = ride * 1e-3
    floor = getattr(args, "rate_floor", None)
    if floor is not None:
        kw["rate_floor"] = floor
    # a timeout given is taken as given; the others are derived at connect
    derive = tuple(name for name in DERIVED if name not in kw)
    return BrainSettings(enable_timeout_s=None, derive=derive, **kw)


def _keys(robot: str, prefix: str | None) -> Keys:
    from robot_runtime.transport.keys import Keys, check_prefix

    if prefix is not None:
        check_prefix(prefix, "--prefix")
    return Keys.for_robot(robot, prefix)


def link_settings(args: argparse.Namespace) -> LinkSettings:
    """The link of a connecting command: ``--connect`` > the ``--zenoh-config`` file's
    endpoints > the body's default endpoint."""
    from robot_runtime.transport.link import DEFAULT_ENDPOINT, LinkSettings

    if args.zenoh_config is not None and not args.zenoh_config.is_file():
        raise ConfigError(str(args.zenoh_config), "", None, "no such zenoh config file")
    return LinkSettings(
        connect=(args.connect,) if args.connect else (),
        config_file=args.zenoh_config,
        default_connect=(DEFAULT_ENDPOINT,),
    )


def _link_options(args: argparse.Namespace) -> str:
    """The link options of ``args`` as a user would type them again (for hints)."""
    words = []
    if args.connect:
        words.append(f"--connect {args.connect}")
    if args.zenoh_config is not None:
        words.append(f"--zenoh-config {args.zenoh_config}")
    return " ".join(words)


# -------------------------------------------------------------------------------- outputs


def write_outputs(
    args: argparse.Namespace,
    brain: BrainResult,
    params: ControllerParams,
    description: RobotDescription,
    scenario: Scenario,
    out: Path,
    extra: dict[str, Any] | None = None,
) -> int:
    """Write what ``sim`` writes (summary.json with a ``link`` section, the trace, plots),
    print the short summary; the exit status of the run."""
    from robot_runtime import report, session

    result = brain.result
    dt = scenario.control_dt_s
    summary = session.summarise_session(result, params, description.name, scenario.name, dt)
    summary["link"] = brain.link_summary() | (extra or {})
    written = [
        report.write_summary(out, summary),
        session.write_session_trace(out, result, args.trace_format),
    ]
    if not args.no_plots and len(result.trace) > 2:
        written += report.write_session_plots(
            out, result, f"{description.name} / {scenario.name} (brain over zenoh)"
        )
    if not args.quiet:
        link = summary["link"]
        rtt = link["rtt_ms"]

        def ms(v: float | None) -> str:
            return "n/a" if v is None else f"{v:.2f}"

        print(session.text_summary(summary))
        print(
            f"  link: round trip p50 {ms(rtt['p50'])} ms, p99 {ms(rtt['p99'])} ms; "
            f"{link['state_gaps']['states_missed']} STATEs missed, "
            f"{link['deadline_misses']} deadline misses, {link['rx_bad']} bad payloads dropped"
        )
        print(f"  results in {out}/: " + ", ".join(p.name for p in written))
    return EXIT_FAULT if summary["status"] != "ok" else EXIT_OK


def _out_dir(out: Path) -> Path:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(
            str(out), "", None, f"cannot create the output folder: {exc.strerror}"
        ) from exc
    return out


def _split_header(
    description: RobotDescription,
    keys: Keys,
    params: ControllerParams,
    scenario: Scenario,
    source: str,
) -> dict[str, Any]:
    """The recording header of a split run (the brain's run info, ``sim --split --record``)."""
    from robot_runtime.recording import make_header

    return make_header(
        description,
        prefix=keys.prefix,
        source=source,
        params=params,
        scenario=scenario.name,
        control_dt_s=scenario.control_dt_s,
        duration_s=scenario.duration_s,
        seed=scenario.seed,
        clock="split",
    )


def _brain(
    args: argparse.Namespace,
    description: RobotDescription,
    params: ControllerParams,
    scenario: Scenario,
    keys: Keys,
    settings: LinkSettings,
    enable: bool,
    out: Path,
    extra: dict[str, Any] | None = None,
    reset_hint: bool = True,
) -> int:
    """Run the brain and write its outputs; setup errors are bad input (exit 2)."""
    from robot_runtime.recording import run_info
    from robot_runtime.remote.brain_node import run_brain

    # what this run is, served to a recorder (record --connect) so its file replays as is
    info = run_info(_split_header(description, keys, params, scenario, source="brain"))

    show = not args.quiet and sys.stderr.isatty()

    def progress(fraction: float) -> None:
        print(f"\r  running {scenario.name}: {fraction:4.0%}", end="", file=sys.stderr, flush=True)

    def report(line: str) -> None:
        if show:
            print(file=sys.stderr)
        print(f"robot-runtime: brain: {line}", file=sys.stderr, flush=True)

    def connected() -> None:
        if not enable and not args.quiet:
            how = " ".join(w for w in ("robot-runtime enable", _link_options(args)) if w)
            print(
                f"robot-runtime: brain: connected to {keys.prefix}; waiting for the body to be "
                f"enabled ({how} --prefix {keys.prefix})",
                file=sys.stderr,
                flush=True,
            )

    try:
        brain = run_brain(
            description,
            params,
            settings,
            keys,
            scenario.duration_s,
            scenario.control_dt_s,
            enable=enable,
            settings=_brain_settings(args),
            on_report=report,
            on_connected=connected,
            progress=progress if show else None,
            info=info,
        )
    except LinkError as exc:
        _error(str(exc))
        return EXIT_USAGE
    if show:
        print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
    status = write_outputs(args, brain, params, description, scenario, out, extra)
    if brain.result.fell is not None and reset_hint:
        # only a simulated body knows it fell; it stays down until it is reset
        print(
            f"robot-runtime: brain: the simulated robot has fallen; `{_reset_command(args)}` "
            "puts it back on its feet, then enable",
            file=sys.stderr,
            flush=True,
        )
    return status


def _reset_command(args: argparse.Namespace) -> str:
    """``robot-runtime reset`` with the endpoint, zenoh file and prefix of ``args``."""
    words = ["robot-runtime reset"]
    if getattr(args, "connect", None):
        words.append(f"--connect {args.connect}")
    if getattr(args, "zenoh_config", None) is not None:
        words.append(f"--zenoh-config {args.zenoh_config}")
    if getattr(args, "prefix", None):
        words.append(f"--prefix {args.prefix}")
    return " ".join(words)


def find_body(
    settings: LinkSettings, prefix: str, search: bool, timeout_s: float
) -> tuple[str, str | None]:
    """The prefix and robot name of the body a brain is to drive, asked by its ``status``
    service, retried until ``timeout_s`` (s) so that a body started a moment later is found.

    Args:
        settings: the link (endpoints, zenoh file).
        prefix: the prefix to ask first.
        search: no prefix was given: when no body answers on ``prefix`` and a body is present
            on exactly one other prefix, that one is asked.
        timeout_s: how long to keep asking (s).

    Returns:
        (prefix, robot): the robot is ``None`` when the body's status does not name it.

    Raises:
        LinkError: no body answered within ``timeout_s`` (naming the prefixes that have one),
            or the endpoint cannot be reached.
    """
    from robot_runtime.transport.keys import ANY_BODY_PRESENCE, Keys, prefix_of_presence
    from robot_runtime.transport.link import Link

    deadline = time.monotonic() + timeout_s
    link = Link(settings, Keys(prefix), "brain")
    try:
        seen: list[str] = []
        while True:
            try:
                seen = sorted({prefix_of_presence(k) for k in link.present(ANY_BODY_PRESENCE)})
            except Exception:  # the access-control list may deny it: ask the prefix only
                seen = []
            others = [p for p in seen if p != prefix]
            ask = others[0] if search and prefix not in seen and len(others) == 1 else prefix
            left = max(0.2, min(1.0, deadline - time.monotonic()))
            try:
                ok, text = link.call("status", "", left, keys=Keys(ask))
            except LinkError:
                ok, text = False, ""
            if ok:
                try:
                    status = json.loads(text)
                except ValueError:
                    status = {}
                robot = status.get("robot") if isinstance(status, dict) else None
                return ask, robot if isinstance(robot, str) and robot else None
            if time.monotonic() >= deadline:
                break
            time.sleep(0.1)
    finally:
        link.close()
    where = (
        f"bodies are present on: {', '.join(seen)} (give --robot or --prefix)"
        if seen
        else "no body is present on any prefix there"
    )
    raise LinkError(prefix, f"no body answered on this prefix within {timeout_s:.1f} s; {where}")


def _brain_robot(
    args: argparse.Namespace, scenario: Scenario, settings: LinkSettings
) -> tuple[RobotDescription, Keys]:
    """The robot a brain drives and its keys: ``--robot`` if given, else the robot of the body
    it connects to (its ``status``), else the scenario's.  An explicit ``--robot`` that is not
    the body's robot is bad input; so is, without ``--robot``, a scenario written for another
    robot than the body's.

    Raises:
        ConfigError: an unknown robot, ``--robot`` naming another robot than the body's, or a
            scenario of another robot.
        LinkError: no body answered (see :func:`find_body`).
    """
    from robot_runtime.description import load_description
    from robot_runtime.transport.keys import Keys, check_prefix, default_prefix

    explicit = load_description(args.robot) if args.robot else None
    if args.prefix is not None:
        check_prefix(args.prefix, "--prefix")
    name = explicit.name if explicit is not None else scenario.robot
    first = args.prefix or default_prefix(name)
    timeout_s = _brain_settings(args).connect_timeout_s
    prefix, body_robot = find_body(settings, first, args.prefix is None, timeout_s)
    if explicit is not None:
        if body_robot is not None and body_robot != explicit.name:
            raise ConfigError(
                "--robot",
                "",
                args.robot,
                f"the body on {prefix} runs robot {body_robot!r}, not {explicit.name!r}: leave "
                "--robot out to drive the body's robot, or start the body with this one",
            )
        return explicit, Keys(prefix)
    robot = body_robot or scenario.robot
    if robot != scenario.robot:
        raise ConfigError(
            "--scenario",
            "",
            scenario.name,
            f"is written for robot {scenario.robot!r}, but the body on {prefix} runs "
            f"{robot!r}: pick a scenario of {robot!r}, or pass --robot {robot} to run this "
            "one on it anyway",
        )
    try:
        description = load_description(robot)
    except ConfigError as exc:
        raise ConfigError(
            "--robot",
            "",
            None,
            f"the body on {prefix} runs robot {robot!r}, which is not known here ({exc}); "
            "pass --robot NAME or --robot FILE.toml",
        ) from None
    return description, Keys(prefix)


def cmd_brain(args: argparse.Namespace) -> int:
    """``robot-runtime brain``: the controller here, the body at ``--connect`` (or the
    ``--zenoh-config`` file's endpoint); the robot is ``--robot``'s or the body's."""
    from robot_runtime.control.params import load_params
    from robot_runtime.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.duration is not None:
        scenario = scenario.with_duration(args.duration)
    params = load_params(args.controller or scenario.controller)
    settings = link_settings(args)
    out = _out_dir(args.out or Path("results") / f"brain-{scenario.name}")
    try:
        description, keys = _brain_robot(args, scenario, settings)
    except LinkError as exc:
        _error(str(exc))
        return EXIT_USAGE
    return _brain(args, description, params, scenario, keys, settings, args.enable, out)


# ----------------------------------------------------------------------- service commands


def cmd_service(args: argparse.Namespace) -> int:
    """``robot-runtime enable|disable|estop|clear-estop|tare|status``: one call to the body's
    service; prints its words (``status``: the JSON)."""
    from robot_runtime.transport.keys import ANY_BODY_PRESENCE, prefix_of_presence
    from robot_runtime.transport.link import Link

    name = SERVICE_COMMANDS[args.command]
    keys = _keys(args.robot, args.prefix)
    settings = link_settings(args)
    try:
        link = Link(settings, keys, args.command)
    except LinkError as exc:
        _error(str(exc))
        return EXIT_USAGE
    try:
        try:
            ok, text = link.call(name, "", args.timeout)
        except LinkError as exc:
            try:
                seen = sorted({prefix_of_presence(k) for k in link.present(ANY_BODY_PRESENCE)})
            except Exception:
                seen = []
            others = [p for p in seen if p != keys.prefix]
            hint = f"; bodies are present on: {', '.join(others)}" if others else ""
            _error(f"{exc}{hint}")
            return EXIT_USAGE
    finally:
        link.close()
    if name == "status":
        try:
            print(json.dumps(json.loads(text), indent=2, sort_keys=True))
        except ValueError:
            print(text)
    else:
        print(service_line(args.command, ok, text))
    return EXIT_OK if ok else EXIT_FAULT


def service_line(command: str, ok: bool, text: str) -> str:
    """The one line a service command prints: ``COMMAND: ok|refused[: the body's words]``,
    the verdict said once even when the body's words start with it."""
    from robot_runtime.transport.messages import ack_words

    words = ack_words(text)
    return f"{command}: {'ok' if ok else 'refused'}" + (f": {words}" if words else "")


# -------------------------------------------------------------------------- sim --split


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (the body binds it a moment later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class BodyProcess:
    """The body as a child process (``python -m robot_runtime body ...``), started and
    waited for; :meth:`stop` ends it by its pid (SIGTERM, then SIGKILL after a timeout)."""

    def __init__(self, argv: list[str], ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        self.argv = argv
        # closed by stop(), which every caller runs in a finally
        self._stderr: IO[bytes] = tempfile.TemporaryFile()  # noqa: SIM115
        self.proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            env=os.environ | {"PYTHONUNBUFFERED": "1"},
        )
        self.ready: dict[str, Any] | None = None
        self._got = threading.Event()
        threading.Thread(target=self._read_stdout, name="body stdout", daemon=True).start()
        self.ready_timeout_s = ready_timeout_s

    def _read_stdout(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            if self.ready is None:
                with contextlib.suppress(ValueError):
                    line = json.loads(raw.decode("utf-8", "replace"))
                    if isinstance(line, dict) and line.get("event") == "ready":
                        self.ready = line
                        self._got.set()
        self._got.set()  # end of output: the process ended

    def wait_ready(self) -> dict[str, Any]:
        """The body's ready line.

        Raises:
            LinkError: it ended or said nothing within the timeout (its stderr included).
        """
        deadline = time.monotonic() + self.ready_timeout_s
        while not self._got.wait(0.1):
            if time.monotonic() > deadline:
                break
        if self.ready is not None:
            return self.ready
        code = self.proc.poll()
        what = (
            f"exited with status {code}"
            if code is not None
            else f"printed no ready line within {self.ready_timeout_s:.0f} s"
        )
        raise LinkError("body process", f"{what}; its stderr:\n{self.stderr_text()}")

    def stderr_text(self, limit: int = 4000) -> str:
        """The last ``limit`` characters the body wrote on stderr."""
        self._stderr.seek(0)
        text = self._stderr.read().decode("utf-8", "replace")
        return text[-limit:].rstrip() or "(nothing)"

    def stop(self) -> int | None:
        """SIGTERM, wait, SIGKILL after :data:`TERM_TIMEOUT_S`; the exit status."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(TERM_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(TERM_TIMEOUT_S)
        self._stderr.close()
        return self.proc.returncode


def run_split(
    args: argparse.Namespace,
    scenario: Scenario,
    description: RobotDescription,
    params: ControllerParams,
    out: Path,
) -> int:
    """``robot-runtime sim --split``: the body (HAL and physics) in a child process on a free
    loopback port, the brain in this one, enabling it; paced in real time by the body."""
    from robot_runtime.transport.link import LinkSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = _keys(description.name, None)
    argv = [
        sys.executable, "-m", "robot_runtime", "body",
        "--robot", args.robot or scenario.robot,
        "--backend", "sim",
        "--scenario", args.scenario,
        "--controller", args.controller or scenario.controller,
        "--listen", endpoint,
        "--prefix", keys.prefix,
        "--events", str(out / "body_events.jsonl"),
        "--rate", repr(scenario.control_rate_hz),
        "--duration", repr(scenario.duration_s + 60.0),
    ]  # fmt: skip
    if args.cmd_timeout_ms is not None:
        argv += ["--cmd-timeout-ms", repr(args.cmd_timeout_ms)]
    body = BodyProcess(argv)
    try:
        try:
            ready = body.wait_ready()
        except LinkError as exc:
            _error(str(exc))
            return EXIT_USAGE
        where = str(ready.get("endpoint") or endpoint)
        settings = LinkSettings(connect=(where,))
        recorder = None
        if getattr(args, "record", None) is not None:
            from robot_runtime.remote.recorder import Recorder

            header = _split_header(description, keys, params, scenario, source="record")
            recorder = Recorder(settings, keys, args.record, header)
            recorder.start()
            recorder.wait_first_state(3.0)
        try:
            status = _brain(
                args,
                description,
                params,
                scenario,
                keys,
                settings,
                True,
                out,
                {"split": {"endpoint": where, "body_pid": body.proc.pid}},
                reset_hint=False,  # the body ends with this command
            )
        finally:
            if recorder is not None:
                recorder.stop()
        if status == EXIT_USAGE or (status == EXIT_FAULT and body.proc.poll() is not None):
            print(f"robot-runtime: the body's stderr:\n{body.stderr_text()}", file=sys.stderr)
        return status
    except RobotRuntimeError:
        print(f"robot-runtime: the body's stderr:\n{body.stderr_text()}", file=sys.stderr)
        raise
    finally:
        body.stop()
