"""Command line: ``robot-runtime COMMAND ...`` (the composition root).

Exit status: 0 success; 1 the run ended in a fault or a fall; 2 bad input (arguments or
configuration files), reported in one line without a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from robot_runtime import __version__
from robot_runtime.config import available
from robot_runtime.errors import ConfigError, RobotRuntimeError

if TYPE_CHECKING:
    from robot_runtime.control.params import ControllerParams
    from robot_runtime.description import RobotDescription
    from robot_runtime.scenario import Scenario

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2


def _duration(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return value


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
        description="Runtime for the 14-DOF humanoid of Inoue et al. (Mobile Manipulation of "
        "Humanoids): headless simulation of the paper's controller.",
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
    sim.add_argument("--quiet", action="store_true", help="print nothing but errors")

    sub.add_parser("configs", help="list the robots, controllers and scenarios found")
    return parser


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
        return _run_session(args, scenario, description, params, out)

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

    result = session.run_sim_session(
        description,
        params,
        operator,
        scenario.duration_s,
        dt,
        physics_dt_s=scenario.physics_dt_s,
        seed=scenario.seed,
        realtime=args.realtime or scenario.clock == "realtime",
        progress=progress if show else None,
    )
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


def _cmd_configs(args: argparse.Namespace) -> int:
    for kind in ("robots", "controllers", "scenarios"):
        print(f"{kind}: {', '.join(available(kind)) or '(none)'}")
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``robot-runtime`` console script; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "sim":
            return _cmd_sim(args)
        return _cmd_configs(args)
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
