"""Command line of recordings: ``robot-runtime record`` and ``robot-runtime replay``.

``record --connect ENDPOINT --out FILE`` writes every message of a robot (STATE, COMMAND,
TELEMETRY, both HEALTH streams, presence changes) to FILE until ``--duration`` seconds passed
or SIGINT/SIGTERM, then prints per-stream counts and the sequence numbers missing.
The recorder also asks each brain that appears what its run is (robot, scenario, controller
parameters, control period) and stores the answer, so ``replay FILE`` needs no more; a file
without it (an older recorder, a brain that did not answer) replays with ``--scenario NAME``
(and ``--controller NAME``), and replay says so when they are missing.
``replay FILE`` re-runs the recorded controller on the recorded observations and checks it
issues the recorded commands bit for bit (``docs/recording.md``).

Exit status: 0 success (replay: identical); 1 replay found a difference, or the recorder got
no STATE at all; 2 bad input: a missing, foreign or truncated-header file, an unreachable
endpoint, a bad zenoh config, a header replay cannot rebuild the run from, a bad
``--dashboard``/``--export`` target; one line, no traceback.  ``replay --dashboard
web|viewer|FILE.rrd`` shows the replayed run in a dashboard process; ``--export FILE.rrd``
writes it as a rerun recording.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from robot_runtime import argtypes
from robot_runtime.errors import ConfigError, LinkError, RecordingError, RobotRuntimeError

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2
#: How long ``record`` waits for the first STATE before it says whether traffic flows (s).
FIRST_STATE_TIMEOUT_S = 3.0


def _error(text: str) -> None:
    print(f"robot-runtime: error: {text}", file=sys.stderr, flush=True)


_duration = argtypes.duration


# --------------------------------------------------------------------------------- record


def add_record_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``robot-runtime record``."""
    p.add_argument(
        "--connect", required=True, metavar="ENDPOINT", help="the body's endpoint, e.g. "
        "tcp/127.0.0.1:7447"
    )  # fmt: skip
    p.add_argument("--out", required=True, type=Path, metavar="FILE", help="the recording")
    p.add_argument("--robot", default="small14", help="robot name or TOML path (default small14)")
    p.add_argument("--prefix", help="key prefix of the robot (default robots/ROBOT)")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE", help="a zenoh JSON5 file")
    p.add_argument(
        "--duration", type=_duration, metavar="S", help="stop after S seconds (default: Ctrl-C)"
    )
    p.add_argument(
        "--scenario",
        help="the scenario the brain runs, into the header (not needed: the brain describes "
        "its run to the recorder; for a brain that does not)",
    )
    p.add_argument("--controller", help="the brain's controller, if not the scenario's")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")


def _record_header(args: argparse.Namespace, prefix: str) -> dict[str, Any]:
    from robot_runtime.control.params import load_params
    from robot_runtime.description import load_description
    from robot_runtime.recording import make_header
    from robot_runtime.scenario import load_scenario

    description = load_description(args.robot)
    scenario = load_scenario(args.scenario) if args.scenario else None
    controller = args.controller or (scenario.controller if scenario else None)
    params = load_params(controller) if controller else None
    return make_header(
        description,
        prefix=prefix,
        source="record",
        params=params,
        scenario=scenario.name if scenario else None,
        control_dt_s=scenario.control_dt_s if scenario else None,
        duration_s=scenario.duration_s if scenario else None,
        seed=scenario.seed if scenario else None,
        clock="split",
    )


def _kib(n: float) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e6 else f"{n / 1e3:.1f} kB"


def run_record(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """``robot-runtime record``: record until ``--duration``, ``stop`` or SIGINT/SIGTERM."""
    from robot_runtime.remote.recorder import Recorder
    from robot_runtime.transport.keys import Keys, check_prefix
    from robot_runtime.transport.link import LinkSettings

    stop = stop or threading.Event()
    try:
        if args.prefix is not None:
            check_prefix(args.prefix, "--prefix")
        header = _record_header(args, "")
        keys = Keys.for_robot(str(header["robot"]), args.prefix)
        header["prefix"] = keys.prefix
        if args.zenoh_config is not None and not args.zenoh_config.is_file():
            raise ConfigError(str(args.zenoh_config), "", None, "no such zenoh config file")
        settings = LinkSettings(connect=(args.connect,), config_file=args.zenoh_config)
        recorder = Recorder(settings, keys, args.out, header)
    except (ConfigError, LinkError, RecordingError) as exc:
        _error(str(exc))
        return EXIT_USAGE
    restore: list[tuple[signal.Signals, Any]] = []
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            restore.append((sig, signal.signal(sig, lambda *_: stop.set())))
    t0 = time.monotonic()
    try:
        recorder.start()
        flowing = recorder.wait_first_state(FIRST_STATE_TIMEOUT_S)
        if not args.quiet:
            print(
                f"robot-runtime: recording {keys.prefix} from {args.connect} into {args.out}"
                + (f" for {args.duration:g} s" if args.duration else " (Ctrl-C stops)")
                + ("; STATE flowing" if flowing else "; no STATE yet"),
                file=sys.stderr,
                flush=True,
            )
        left = None if args.duration is None else args.duration - (time.monotonic() - t0)
        stop.wait(None if left is None else max(0.0, left))
    finally:
        stats = recorder.stop()
        for sig, old in restore:
            signal.signal(sig, old)
    wall = time.monotonic() - t0
    size = recorder.writer.size_bytes
    if recorder.error:
        _error(f"the recorder's writer failed: {recorder.error}")
        return EXIT_FAULT
    if not args.quiet:
        print(f"recorded {wall:.1f} s into {args.out}: {_kib(size)} ({_kib(size / wall)}/s)")
        for name, s in stats.items():
            d = s.as_dict()
            extra = "" if name == "event" else (
                f", {d['missing']} missing seq"
                + (f" in {d['gaps']} gaps" if d["gaps"] else "")
                + (f", {d['dropped']} dropped by the recorder" if d["dropped"] else "")
                + (f", {d['malformed']} malformed" if d["malformed"] else "")
                + (f", {d['restarts']} sender restarts" if d["restarts"] else "")
                + (f", {d['repeats']} out of order" if d["repeats"] else "")
            )  # fmt: skip
            print(f"  {name:12s} {d['messages']:7d} messages, {_kib(d['bytes'])}{extra}")
    if stats["state"].written.messages == 0:
        _error(f"no STATE was received: is a body publishing on {keys.prefix}?")
        return EXIT_FAULT
    return EXIT_OK


# --------------------------------------------------------------------------------- replay


def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``robot-runtime replay``."""
    p.add_argument("file", type=Path, metavar="FILE", help="the recording")
    p.add_argument(
        "--dashboard",
        metavar="web|viewer|FILE.rrd",
        help="show the replay in a dashboard process: web, viewer or FILE.rrd",
    )
    p.add_argument(
        "--export", type=Path, metavar="FILE.rrd", help="write the replay as a rerun file"
    )
    p.add_argument(
        "--scenario",
        metavar="NAME",
        help="the scenario the recorded brain ran, for a recording that does not say (its "
        "control rate and controller); replaces what the recording says",
    )
    p.add_argument(
        "--controller",
        metavar="NAME",
        help="the controller the recorded brain ran, if not the scenario's (same rule)",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing but the verdict")


def run_replay(args: argparse.Namespace) -> int:
    """``robot-runtime replay FILE``: 0 identical, 1 a difference, 2 bad input."""
    from robot_runtime.recording import read_recording
    from robot_runtime.replay import replay

    if args.dashboard is not None and args.export is not None:
        _error("give --dashboard or --export, not both (--dashboard FILE.rrd also exports)")
        return EXIT_USAGE
    target = args.dashboard if args.dashboard is not None else args.export
    if args.export is not None and not str(args.export).endswith(".rrd"):
        _error(f"--export {args.export}: the file name must end in .rrd")
        return EXIT_USAGE
    attachment = None
    try:
        rec = read_recording(args.file)
        if target is not None:
            from robot_runtime.dashboard.attach import attach_dashboard
            from robot_runtime.replay import load_description_of

            description = load_description_of(rec, [])
            try:
                attachment = attach_dashboard(
                    str(target), description.name, description.joint_names
                )
            except ValueError as exc:
                _error(f"--dashboard {target}: {exc}")
                return EXIT_USAGE
        try:
            report = replay(
                rec,
                attachment.on_tick if attachment is not None else None,
                scenario=args.scenario,
                controller=args.controller,
            )
        finally:
            if attachment is not None:
                attachment.close()
    except (RecordingError, ConfigError) as exc:
        _error(str(exc))
        return EXIT_USAGE
    if rec.tail is not None:
        print(f"robot-runtime: {args.file}: {rec.tail}", file=sys.stderr)
    if not args.quiet:
        h = report.header or rec.header
        print(
            f"{args.file}: {h.get('robot')} / {h.get('scenario')} ({h.get('source')}, "
            f"{h.get('clock')}), {_kib(rec.size_bytes)}, "
            + ", ".join(f"{n} {k}" for k, n in rec.counts().items() if n)
        )
        for note in report.notes:
            print(f"  note: {note}")
    verdict = (
        f"replayed {report.ticks} ticks (+{report.tare_samples} tare samples, "
        f"{report.simulated_s:.2f} s) in {report.wall_s:.2f} s ({report.speed:.0f}x real time): "
    )
    if report.identical:
        print(verdict + "q_req and the sent goals bit-identical on every tick")
        if report.other_columns and not args.quiet:
            print(f"  (other trace columns differ: {', '.join(report.other_columns[:8])})")
        return EXIT_OK
    print(verdict + f"MISMATCH: {report.mismatch}")
    return EXIT_FAULT


# ----------------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    """``record`` and ``replay`` on their own (tests, ``python -m robot_runtime.recording_cli``)."""
    parser = argparse.ArgumentParser(prog="robot-runtime")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_record_arguments(sub.add_parser("record", help="record every message of a robot"))
    add_replay_arguments(sub.add_parser("replay", help="replay a recording through the controller"))
    args = parser.parse_args(argv)
    try:
        return run_record(args) if args.command == "record" else run_replay(args)
    except RobotRuntimeError as exc:
        _error(str(exc))
        return EXIT_USAGE


if __name__ == "__main__":
    status = main()
    if "zenoh" in sys.modules:  # as robot_runtime.cli.main: zenoh's teardown may abort
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)
