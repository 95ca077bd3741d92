"""Command line of the dashboard: ``robot-runtime dashboard`` (through ``robot_runtime.cli``)
or ``python -m robot_runtime.dashboard`` (its own parser, :func:`main`).  Importing it imports
neither rerun nor zenoh."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from robot_runtime.dashboard import (
    DEFAULT_CONNECT,
    DEFAULT_GRPC_PORT,
    DEFAULT_MEMORY_LIMIT,
    DEFAULT_VISUAL_HZ,
    DEFAULT_WEB_PORT,
    LIVE_PLOT_HZ,
    LIVE_VISUAL_HZ,
)

EXIT_OK, EXIT_FAULT, EXIT_USAGE = 0, 1, 2


def add_dashboard_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the dashboard's options to ``parser`` (a subcommand's parser or its own).  Imports
    neither rerun nor zenoh."""

    parser.add_argument("--robot", default="small14", help="robot description (default small14)")
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="the body's zenoh endpoint (default: the --zenoh-config file's, else "
        f"{DEFAULT_CONNECT})",
    )
    parser.add_argument("--prefix", help="key prefix of the robot (default robots/<robot>)")
    parser.add_argument(
        "--zenoh-config", type=Path, metavar="FILE", help="zenoh JSON5 file (TLS, access control)"
    )
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--web", action="store_true", help="serve the web viewer (prints its URL)")
    where.add_argument("--viewer", action="store_true", help="spawn the native rerun viewer")
    where.add_argument("--save", type=Path, metavar="FILE.rrd", help="write a recording")
    parser.add_argument(
        "--bind",
        default="127.0.0.1",
        metavar="ADDR",
        help="address the viewer's servers listen on (default 127.0.0.1: this machine only)",
    )
    parser.add_argument(
        "--web-port",
        type=int,
        default=DEFAULT_WEB_PORT,
        help=f"HTTP port of the web viewer (default {DEFAULT_WEB_PORT}; 0: a free one)",
    )
    parser.add_argument(
        "--grpc-port",
        type=int,
        default=DEFAULT_GRPC_PORT,
        help=f"port of the viewer's gRPC server (default {DEFAULT_GRPC_PORT}; 0: a free one)",
    )
    parser.add_argument(
        "--memory-limit",
        default=DEFAULT_MEMORY_LIMIT,
        help="memory limit of the viewer, e.g. 25%% or 2GB (default %(default)s)",
    )
    parser.add_argument(
        "--visual-hz",
        type=float,
        metavar="F",
        help="rate of the 3D and 2D views (Hz of body time; 0: every tick; default "
        f"{DEFAULT_VISUAL_HZ:g} with --save, {LIVE_VISUAL_HZ:g} live)",
    )
    parser.add_argument(
        "--plot-hz",
        type=float,
        metavar="F",
        help="rate of the plots (Hz of body time; 0: every tick; default every tick with "
        f"--save, {LIVE_PLOT_HZ:g} live: what a viewer without a GPU keeps up with)",
    )
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument(
        "--exit-after-idle", type=float, metavar="S", help="stop when no telemetry came for S s"
    )
    parser.add_argument(
        "--nice",
        type=int,
        default=10,
        choices=range(20),
        metavar="N",
        help="lower this process's CPU priority by N (default 10: the control loop on the same "
        "machine comes first; 0 keeps it)",
    )


def run_dashboard(args: argparse.Namespace) -> int:
    """Run the dashboard for parsed ``args``; the exit status (0 ok, 1 viewer or link
    failure, 2 bad input)."""
    from robot_runtime.dashboard.app import DashboardOptions, run
    from robot_runtime.errors import ConfigError, RobotRuntimeError

    mode = "web" if args.web else "viewer" if args.viewer else "save"
    if args.nice > 0:
        # An observer yields the CPU to the control processes on the same machine (the viewer
        # it starts inherits this).
        try:
            os.nice(args.nice)
        except OSError as exc:
            print(f"robot-runtime dashboard: cannot lower its priority: {exc}", file=sys.stderr)
    try:
        options = DashboardOptions(
            robot=args.robot,
            connect=args.connect,
            prefix=args.prefix,
            zenoh_config=args.zenoh_config,
            mode=mode,
            save_path=args.save,
            bind=args.bind,
            web_port=args.web_port,
            grpc_port=args.grpc_port,
            memory_limit=args.memory_limit,
            visual_hz=args.visual_hz,
            plot_hz=args.plot_hz,
            duration_s=args.duration,
            exit_after_idle_s=args.exit_after_idle,
        )
        run(options)
    except ConfigError as exc:
        print(f"robot-runtime dashboard: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RobotRuntimeError as exc:
        print(f"robot-runtime dashboard: error: {exc}", file=sys.stderr)
        return EXIT_FAULT
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m robot_runtime.dashboard``: parse ``argv`` (default ``sys.argv[1:]``), run.

    From the command line (``argv`` is ``None``) the process ends with :func:`os._exit` once
    its output is flushed (zenoh's threads can abort the interpreter's teardown, see
    ``robot_runtime.cli.main``).
    """
    parser = argparse.ArgumentParser(
        prog="robot-runtime dashboard",
        description="The brain's telemetry in rerun: live native viewer, web viewer or .rrd.",
    )
    add_dashboard_arguments(parser)
    status = run_dashboard(parser.parse_args(argv))
    if argv is None:
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status
