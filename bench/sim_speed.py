"""Real-time factor of the closed loop on the physics sim, headless, against physics alone.

Runs the `push_forward` scenario (small14, 200 Hz control, 1 ms physics) in lockstep and prints:

* the MuJoCo version it ran with (the figures move between releases: 4.1 steps faster);
* the closed loop's real-time factor (physics + controller + HAL + safety + ground truth +
  trace), against the >= 15x target;
* the real-time factor of the same physics stepped alone (MuJoCo with the servos holding, no
  Python loop) measured in the same run: the peer, and the ratio between the two, which says
  how much of the budget the runtime's own code takes.

The machine is shared and noisy: each figure is the best of ``--repeat`` runs.  ``--markdown``
prints the header line of ``bench/benchtable.py`` and a one-row table (date, machine, MuJoCo
version, figures); rows printed under different MuJoCo versions paste into one table.

    .venv/bin/python bench/sim_speed.py [--scenario push_forward] [--repeat 3] [--markdown]
"""

from __future__ import annotations

import argparse
import datetime
import os
import time

import mujoco
from benchtable import cpu_model, header, print_markdown

from robot_runtime import session
from robot_runtime.config import Table
from robot_runtime.control.params import load_params
from robot_runtime.description import load_description
from robot_runtime.errors import ConfigError
from robot_runtime.scenario import load_scenario
from sim_backend.mjcf import build_model
from sim_backend.operator import parse_operator

#: Closed-loop real-time factor the sim backend must reach (x real time).
TARGET = 15.0
#: Columns of the ``--markdown`` table.
HEAD = (
    "date (UTC)",
    "machine",
    "MuJoCo",
    "scenario",
    "closed loop (x real time)",
    "physics alone (x real time)",
    "loop / physics",
    f"target >= {TARGET:.0f}x",
)


def physics_only(description_name: str, seconds: float, dt: float) -> float:
    """Real-time factor of bare MuJoCo steps (``seconds`` of simulated time at step ``dt``, s)
    of the robot standing in its home pose, its servos holding."""
    model = build_model(load_description(description_name), timestep_s=dt)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    n = round(seconds / dt)
    t0 = time.perf_counter()
    mujoco.mj_step(model, data, nstep=n)
    return seconds / (time.perf_counter() - t0)


def machine() -> str:
    """``"N cores, CPU model"`` of this machine (the model from ``/proc/cpuinfo``)."""
    return f"{os.cpu_count() or 0} cores, {cpu_model()}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="push_forward")
    parser.add_argument("--repeat", type=int, default=3, help="runs; the best is kept")
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and a Markdown table row"
    )
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat must be >= 1, got {args.repeat}")
    first_line = header()
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")
    try:
        sc = load_scenario(args.scenario)
        desc = load_description(sc.robot)
        params = load_params(sc.controller)
    except ConfigError as exc:
        parser.exit(2, f"sim_speed: {exc}\n")
    best_loop = 0.0
    best_phys = 0.0
    for _ in range(args.repeat):
        op = parse_operator(
            sc.operator or Table({}, sc.source, "operator"),
            seed=sc.seed,
            envelope_n=params.push_envelope_n,
        )
        result = session.run_sim_session(
            desc,
            params,
            op,
            sc.duration_s,
            sc.control_dt_s,
            physics_dt_s=sc.physics_dt_s,
            seed=sc.seed,
        )
        best_loop = max(best_loop, sc.duration_s / result.wall_s)
        best_phys = max(best_phys, physics_only(sc.robot, sc.duration_s, sc.physics_dt_s))
    ratio = best_loop / best_phys
    verdict = "OK" if best_loop >= TARGET else "MISSED"
    if args.markdown:
        row = (
            date,
            machine(),
            mujoco.__version__,
            f"{sc.name} ({sc.duration_s:.0f} s, {sc.physics_dt_s * 1e3:.1f} ms physics)",
            f"{best_loop:.1f}",
            f"{best_phys:.1f}",
            f"{ratio:.2f}",
            verdict,
        )
        print_markdown(first_line, [(HEAD, [row])], [f"Best of {args.repeat} runs each."])
        return
    print(f"MuJoCo {mujoco.__version__}; {machine()}")
    print(
        f"scenario {sc.name}: {sc.duration_s:.0f} s at {sc.control_rate_hz:.0f} Hz control, "
        f"{sc.physics_dt_s * 1e3:.1f} ms physics; best of {args.repeat}"
    )
    print(
        f"closed loop (physics + controller + HAL + truth + trace): {best_loop:6.1f}x real time "
        f"(target >= {TARGET:.0f}x) {verdict}"
    )
    print(f"physics alone (MuJoCo steps, same model):                {best_phys:6.1f}x real time")
    print(
        f"closed loop / physics alone: {ratio:.2f} "
        f"(the runtime's Python takes {1 - ratio:.0%} of the wall time)"
    )


if __name__ == "__main__":
    main()
