"""Cost of the paper controller's 1 kHz tick, and of the whole 60 s paper scenario.

Runs the `paper` scenario (lockstep, 60 000 ticks) and prints:

* the controller tick's cost (mean, median, p99, max) over all ticks, and separately over
  double-support ticks (which carry the three Eq. 8 minimisations) and step ticks, each as a
  fraction of the 1 ms control period, against the targets mean <= 50 us and p99 <= 250 us;
* the wall time of the whole scenario (controller + trace + analysis, no plots) and its
  real-time factor against the >= 20x target.

The machine is shared and noisy: the run is repeated ``--repeat`` times and the best is shown.

    .venv/bin/python bench/controller_tick.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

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
    args = parser.parse_args()
    sc = load_scenario(args.scenario)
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
    print(
        f"scenario {sc.name}: {len(tick)} ticks at {1 / sc.control_dt_s:.0f} Hz, "
        f"{summary['step_count']} steps; best of {args.repeat}"
    )
    print(
        f"{'ticks':<22}{'n':>7}{'mean us':>10}{'p50 us':>9}{'p99 us':>9}{'max us':>9}"
        f"{'mean/period':>13}{'p99/period':>12}"
    )
    for label, mask in (
        ("all", np.ones_like(tick, dtype=bool)),
        ("double support (Eq.8)", phase == 0),
        ("step motion", phase != 0),
    ):
        v = tick[mask]
        if v.size == 0:
            continue
        print(
            f"{label:<22}{v.size:>7}{v.mean():>10.1f}{np.median(v):>9.1f}"
            f"{np.percentile(v, 99):>9.1f}{v.max():>9.1f}{v.mean() / period_us:>12.1%}"
            f"{np.percentile(v, 99) / period_us:>12.1%}"
        )
    mean, p99 = float(tick.mean()), float(np.percentile(tick, 99))
    rt = sc.duration_s / wall
    print(
        f"target mean <= {TARGET_MEAN_US:.0f} us: {mean:.1f} us "
        f"(ratio {mean / TARGET_MEAN_US:.2f}) {'OK' if mean <= TARGET_MEAN_US else 'MISSED'}"
    )
    print(
        f"target p99  <= {TARGET_P99_US:.0f} us: {p99:.1f} us "
        f"(ratio {p99 / TARGET_P99_US:.2f}) {'OK' if p99 <= TARGET_P99_US else 'MISSED'}"
    )
    print(
        f"scenario wall time (no plots): {wall:.2f} s for {sc.duration_s:.0f} s simulated = "
        f"{rt:.1f}x real time (target >= {TARGET_RT:.0f}x) "
        f"{'OK' if rt >= TARGET_RT else 'MISSED'}"
    )


if __name__ == "__main__":
    main()
