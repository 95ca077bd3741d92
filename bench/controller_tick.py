"""Cost of the paper controller's 1 kHz tick, and of the whole 60 s paper scenario.

Runs the `paper` scenario (lockstep, 60 000 ticks) and prints:

* the controller tick's cost (mean, median, p99, max) over all ticks, and separately over
  double-support ticks (which carry the three Eq. 8 minimisations) and step ticks, each as a
  fraction of the 1 ms control period, against the targets mean <= 50 us and p99 <= 250 us;
* the wall time of the whole scenario (controller + trace + analysis, no plots) and its
  real-time factor against the >= 20x target.

The machine is shared and noisy: the run is repeated ``--repeat`` times and the best is shown.

``--markdown`` prints the header line and the same figures as Markdown tables;
``--duration`` cuts the scenario for a quick run.

    .venv/bin/python bench/controller_tick.py [--repeat 3] [--markdown] [--duration S]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from benchtable import header, print_markdown

from robot_runtime import analysis
from robot_runtime.control.params import load_params
from robot_runtime.description import load_description
from robot_runtime.runner import run_scenario
from robot_runtime.scenario import load_scenario

TARGET_MEAN_US = 50.0
TARGET_P99_US = 250.0
TARGET_RT = 20.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--scenario", default="paper")
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and Markdown tables"
    )
    parser.add_argument("--duration", type=float, help="override the scenario's length (s)")
    args = parser.parse_args()
    if args.repeat < 1 or (args.duration is not None and not args.duration > 0):
        parser.error("--repeat must be >= 1 and --duration > 0 s")
    first_line = header()
    sc = load_scenario(args.scenario)
    if args.duration is not None:
        sc = sc.with_duration(args.duration)
    desc = load_description(sc.robot)
    params = load_params(sc.controller)
    if sc.arm_law:
        params = params.with_overrides(arm_law=sc.arm_law)
    best = None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        result = run_scenario(desc, params, sc)
        summary = analysis.summarise(result)
        wall = time.perf_counter() - t0
        tick = result.column("tick_us")
        if best is None or wall < best[0]:
            best = (wall, tick, result.column("phase"), summary)
    assert best is not None
    wall, tick, phase, summary = best
    period_us = sc.control_dt_s * 1e6
    title = (
        f"scenario {sc.name}: {len(tick)} ticks at {1 / sc.control_dt_s:.0f} Hz, "
        f"{summary['step_count']} steps; best of {args.repeat}"
    )
    head = ("ticks", "n", "mean us", "p50 us", "p99 us", "max us", "mean/period", "p99/period")
    rows: list[tuple[str, ...]] = []
    for label, mask in (
        ("all", np.ones_like(tick, dtype=bool)),
        ("double support (Eq.8)", phase == 0),
        ("step motion", phase != 0),
    ):
        v = tick[mask]
        if v.size == 0:
            continue
        p99_v = float(np.percentile(v, 99))
        rows.append(
            (
                label,
                f"{v.size}",
                f"{v.mean():.1f}",
                f"{np.median(v):.1f}",
                f"{p99_v:.1f}",
                f"{v.max():.1f}",
                f"{v.mean() / period_us:.1%}",
                f"{p99_v / period_us:.1%}",
            )
        )
    mean, p99 = float(tick.mean()), float(np.percentile(tick, 99))
    rt = sc.duration_s / wall
    targets = (
        (
            "tick mean",
            f"{mean:.1f} us",
            f"<= {TARGET_MEAN_US:.0f} us",
            f"{mean / TARGET_MEAN_US:.2f}",
            "OK" if mean <= TARGET_MEAN_US else "MISSED",
        ),
        (
            "tick p99",
            f"{p99:.1f} us",
            f"<= {TARGET_P99_US:.0f} us",
            f"{p99 / TARGET_P99_US:.2f}",
            "OK" if p99 <= TARGET_P99_US else "MISSED",
        ),
        (
            f"scenario, {wall:.2f} s wall for {sc.duration_s:g} s (no plots)",
            f"{rt:.1f}x real time",
            f">= {TARGET_RT:.0f}x",
            f"{rt / TARGET_RT:.2f}",
            "OK" if rt >= TARGET_RT else "MISSED",
        ),
    )
    if args.markdown:
        print_markdown(
            first_line,
            [(head, rows), (("figure", "measured", "target", "ratio", "verdict"), targets)],
            [title],
        )
        return
    print(title)
    print(
        f"{'ticks':<22}{'n':>7}{'mean us':>10}{'p50 us':>9}{'p99 us':>9}{'max us':>9}"
        f"{'mean/period':>13}{'p99/period':>12}"
    )
    for r in rows:
        print(f"{r[0]:<22}{r[1]:>7}{r[2]:>10}{r[3]:>9}{r[4]:>9}{r[5]:>9}{r[6]:>12}{r[7]:>12}")
    for (_, measured, target, ratio, verdict), name in zip(
        targets[:2], ("mean", "p99 "), strict=True
    ):
        print(f"target {name} {target}: {measured} (ratio {ratio}) {verdict}")
    print(
        f"scenario wall time (no plots): {wall:.2f} s for {sc.duration_s:.0f} s simulated = "
        f"{rt:.1f}x real time (target >= {TARGET_RT:.0f}x) {targets[2][4]}"
    )


if __name__ == "__main__":
    main()
