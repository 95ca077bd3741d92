"""Command line of the brain side: ``robot-runtime brain``, the service commands
(``enable``, ``disable``, ``estop``, ``clear-estop``, ``tare``, ``status``) and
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
}
#: How long ``sim --split`` waits for the body's ready line (s): it imports MuJoCo and builds
#: the robot first, slow on a loaded machine.
READY_TIMEOUT_S = 60.0
#: How long the body gets to end after SIGTERM before SIGKILL (s).
TERM_TIMEOUT_S = 5.0


def _error(text: str) -> None:
    print(f"robot-runtime: error: {text}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------ arguments


def _add_link_arguments(p: argparse.ArgumentParser, robot_required: bool) -> None:
    p.add_argument(
        "--connect",
        required=True,
        metavar="ENDPOINT",
        help="the body's endpoint, e.g. tcp/127.0.0.1:7447",
    )
    if robot_required:
        p.add_argument("--robot", required=True, help="robot name or TOML path")
        p.add_argument("--prefix", help="key prefix of the robot (default robots/ROBOT)")
    else:
        who = p.add_mutually_exclusive_group()
        who.add_argument("--robot", default="small14", help="robot name (default small14)")
        who.add_argument("--prefix", help="key prefix of the robot (default robots/ROBOT)")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE", help="a zenoh JSON5 file")


def add_brain_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``robot-runtime brain``."""
    from robot_runtime.argtypes import duration as _duration
    from robot_runtime.argtypes import positive_ms

    _add_link_arguments(p, robot_required=True)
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
        help="no STATE for this long and the body counts as hung (default 150 ms; a killed "
        "body is noticed at once by its presence token)",
    )
    p.add_argument("--out", type=Path, help="output folder (default: results/brain-SCENARIO)")
    p.add_argument("--trace-format", choices=("npz", "csv"), default="npz")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of the service commands (``enable``, ``status``...)."""
    _add_link_arguments(p, robot_required=False)
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="wait for the reply (s)")


def _brain_settings(args: argparse.Namespace) -> BrainSettings:
    """The brain's settings from ``--state-timeout-ms`` (``brain``, and ``sim --split``)."""
    from robot_runtime.remote.brain_node import BrainSettings

    ms = getattr(args, "state_timeout_ms", None)
    if ms is None:
        return BrainSettings(enable_timeout_s=None)
    return BrainSettings(enable_timeout_s=None, state_timeout_s=ms * 1e-3)


def _keys(robot: str, prefix: str | None) -> Keys:
    from robot_runtime.transport.keys import Keys, check_prefix

    if prefix is not None:
        check_prefix(prefix, "--prefix")
    return Keys.for_robot(robot, prefix)


def _link_settings(args: argparse.Namespace) -> LinkSettings:
    from robot_runtime.transport.link import LinkSettings

    if args.zenoh_config is not None and not args.zenoh_config.is_file():
        raise ConfigError(str(args.zenoh_config), "", None, "no such zenoh config file")
    return LinkSettings(connect=(args.connect,), config_file=args.zenoh_config)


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
) -> int:
    """Run the brain and write its outputs; setup errors are bad input (exit 2)."""
    from robot_runtime.remote.brain_node import run_brain

    show = not args.quiet and sys.stderr.isatty()

    def progress(fraction: float) -> None:
        print(f"\r  running {scenario.name}: {fraction:4.0%}", end="", file=sys.stderr, flush=True)

    def report(line: str) -> None:
        if show:
            print(file=sys.stderr)
        print(f"robot-runtime: brain: {line}", file=sys.stderr, flush=True)

    def connected() -> None:
        if not enable and not args.quiet:
            print(
                f"robot-runtime: brain: connected to {keys.prefix}; waiting for the body to be "
                f"enabled (robot-runtime enable --connect {args.connect} --prefix {keys.prefix})",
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
        )
    except LinkError as exc:
        _error(str(exc))
        return EXIT_USAGE
    if show:
        print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
    return write_outputs(args, brain, params, description, scenario, out, extra)


def cmd_brain(args: argparse.Namespace) -> int:
    """``robot-runtime brain``: the controller here, the body at ``--connect``."""
    from robot_runtime.control.params import load_params
    from robot_runtime.description import load_description
    from robot_runtime.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.duration is not None:
        scenario = scenario.with_duration(args.duration)
    description = load_description(args.robot)
    params = load_params(args.controller or scenario.controller)
    keys = _keys(description.name, args.prefix)
    settings = _link_settings(args)
    out = _out_dir(args.out or Path("results") / f"brain-{scenario.name}")
    return _brain(args, description, params, scenario, keys, settings, args.enable, out)


# ----------------------------------------------------------------------- service commands


def cmd_service(args: argparse.Namespace) -> int:
    """``robot-runtime enable|disable|estop|clear-estop|tare|status``: one call to the body's
    service; prints its words (``status``: the JSON)."""
    from robot_runtime.transport.keys import ANY_BODY_PRESENCE, prefix_of_presence
    from robot_runtime.transport.link import Link

    name = SERVICE_COMMANDS[args.command]
    keys = _keys(args.robot, args.prefix)
    settings = _link_settings(args)
    try:
        link = Link(settings, keys, "dashboard")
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
        print(f"{args.command}: {'ok' if ok else 'refused'}" + (f": {text}" if text else ""))
    return EXIT_OK if ok else EXIT_FAULT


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
            from robot_runtime.recording import make_header
            from robot_runtime.remote.recorder import Recorder

            header = make_header(
                description,
                prefix=keys.prefix,
                source="record",
                params=params,
                scenario=scenario.name,
                control_dt_s=scenario.control_dt_s,
                duration_s=scenario.duration_s,
                seed=scenario.seed,
                clock="split",
            )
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
