"""The dashboard's cost to the control loop: the brain's tick with the dashboard attached vs not.

Runs the same real-time scenario (``push_forward``, 15 s by default) alternately without and
with ``--dashboard`` (a ``.rrd`` in a temporary folder by default; ``--dashboard web`` serves the
web viewer with nobody watching; ``--dashboard viewer`` needs a display), ``--pairs`` times, each
run its own ``robot-runtime sim --realtime`` process, and prints for both, pooled over the runs:

* ``tick_us`` (the trace column: compute time of a tick, sensor read to servo write) mean,
  p50, p99 and max, and the ratio with/without, against the target p99 ratio <= 1.10;
* ``period_us`` p99 (wall time between ticks, which also carries the per-tick publish of
  the telemetry row, done after the tick) and the overruns (ticks that missed their deadline).

Alternating the order (without, with; with, without; ...) spreads a shared machine's slow
moments over both sides.

    .venv/bin/python bench/dashboard_overhead.py [--pairs 2] [--duration 15]
        [--dashboard FILE.rrd|web] [--split]
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
TARGET_RATIO = 1.10


@dataclass
class Side:
    label: str
    ticks: list[NDArray[np.float64]] = field(default_factory=list)
    periods: list[NDArray[np.float64]] = field(default_factory=list)
    overruns: list[int] = field(default_factory=list)
    walls: list[float] = field(default_factory=list)
    rrd_bytes: list[int] = field(default_factory=list)

    def tick(self) -> NDArray[np.float64]:
        return np.concatenate(self.ticks)

    def period(self) -> NDArray[np.float64]:
        return np.concatenate(self.periods)


def run_once(
    prefix: list[str],
    args: argparse.Namespace,
    out: Path,
    dashboard: str | None,
) -> tuple[NDArray[np.float64], NDArray[np.float64], int, float]:
    cmd = [
        *prefix,
        "sim",
        "--scenario",
        args.scenario,
        "--realtime",
        "--duration",
        f"{args.duration:g}",
        "--out",
        str(out),
        "--no-plots",
        "--quiet",
    ]
    if args.split:
        cmd.append("--split")
    if dashboard is not None:
        cmd += ["--dashboard", dashboard]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    trace = out / "trace.npz"
    if not trace.exists():
        sys.exit(
            f"{shlex.join(cmd)} wrote no trace (exit {done.returncode}):\n"
            + (done.stderr or done.stdout)[-2000:]
        )
    with np.load(trace) as t:
        tick = np.asarray(t["tick_us"], dtype=np.float64)
        period = np.asarray(t["period_us"], dtype=np.float64)
        overruns = int(np.nanmax(t["overruns"])) if t["overruns"].size else 0
    return tick[np.isfinite(tick)], period[np.isfinite(period)], overruns, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="push_forward")
    parser.add_argument("--duration", type=float, default=15.0, help="seconds per run")
    parser.add_argument("--pairs", type=int, default=2, help="runs without and with, alternated")
    parser.add_argument(
        "--dashboard",
        default="rrd",
        help="rrd (a file in a temporary folder, the default), web, viewer or FILE.rrd",
    )
    parser.add_argument("--split", action="store_true", help="split runs (body process + brain)")
    parser.add_argument(
        "--sim-command",
        default=f"{shlex.quote(sys.executable)} -m robot_runtime",
        help="how to run robot-runtime (default: this Python's -m robot_runtime)",
    )
    args = parser.parse_args()
    prefix = shlex.split(args.sim_command)
    without, with_ = Side("without dashboard"), Side(f"with --dashboard {args.dashboard}")
    with tempfile.TemporaryDirectory(prefix="dashboard-overhead-") as tmp:
        for i in range(args.pairs):
            order = (False, True) if i % 2 == 0 else (True, False)
            for attached in order:
                side = with_ if attached else without
                out = Path(tmp) / f"run{i}-{'with' if attached else 'without'}"
                target = None
                if attached:
                    target = str(out / "dash.rrd") if args.dashboard == "rrd" else args.dashboard
                tick, period, overruns, wall = run_once(prefix, args, out, target)
                side.ticks.append(tick)
                side.periods.append(period)
                side.overruns.append(overruns)
                side.walls.append(wall)
                if target is not None and target.endswith(".rrd") and Path(target).exists():
                    side.rrd_bytes.append(Path(target).stat().st_size)
                print(
                    f"  run {i + 1}/{args.pairs} {side.label}: {tick.size} ticks, "
                    f"p99 {np.percentile(tick, 99):.0f} us, {overruns} overruns, {wall:.1f} s",
                    file=sys.stderr,
                )
    print(
        f"scenario {args.scenario}: {args.pairs} x 2 real-time runs of {args.duration:g} s"
        f"{' (split)' if args.split else ''}, alternated; tick_us = compute time of a tick"
    )
    print(
        f"{'':<30}{'ticks':>7}{'mean us':>9}{'p50 us':>8}{'p99 us':>8}{'max us':>8}"
        f"{'period p99 us':>15}{'overruns':>10}"
    )
    stats = {}
    for side in (without, with_):
        v, p = side.tick(), side.period()
        stats[side.label] = (float(np.percentile(v, 50)), float(np.percentile(v, 99)))
        print(
            f"{side.label:<30}{v.size:>7}{v.mean():>9.1f}{np.percentile(v, 50):>8.1f}"
            f"{np.percentile(v, 99):>8.1f}{v.max():>8.0f}{np.percentile(p, 99):>15.0f}"
            f"{sum(side.overruns):>10}"
        )
    (p50_a, p99_a), (p50_b, p99_b) = stats[without.label], stats[with_.label]
    if with_.rrd_bytes:
        print(f"recording: {np.mean(with_.rrd_bytes) / 1e6:.1f} MB per run")
    print(f"ratio with/without: p50 {p50_b / p50_a:.2f}, p99 {p99_b / p99_a:.2f}")
    ok = p99_b / p99_a <= TARGET_RATIO
    print(f"target p99 ratio <= {TARGET_RATIO:.2f}: {p99_b / p99_a:.2f} {'OK' if ok else 'MISSED'}")


if __name__ == "__main__":
    main()
