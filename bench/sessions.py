"""Runs every small14 scenario on the physics sim and prints the table of docs/control_small14.md.

.venv/bin/python bench/sessions.py [--markdown] [--scenario NAME ...] [--duration S]

``--scenario`` and ``--duration`` (s of simulated time, at most each scenario's own) make a
quick run; the docs' table is of the defaults.
"""

from __future__ import annotations

import argparse

from benchtable import header, print_markdown

from robot_runtime import session
from robot_runtime.config import Table
from robot_runtime.control.params import load_params
from robot_runtime.description import load_description
from robot_runtime.scenario import load_scenario
from sim_backend.operator import parse_operator

SCENARIOS = (
    "stand",
    "push_forward",
    "pull_backward",
    "push_then_pull",
    "random_push",
    "admittance",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and a Markdown table"
    )
    parser.add_argument(
        "--scenario", action="append", choices=SCENARIOS, help="only these (repeatable)"
    )
    parser.add_argument("--duration", type=float, help="cut each run to this long (s)")
    args = parser.parse_args()
    if args.duration is not None and not args.duration > 0:
        parser.error(f"--duration must be > 0 s, got {args.duration:g}")
    first_line = header()
    head = (
        "scenario",
        "status",
        "steps",
        "CoP in DS",
        "CoP in SS",
        "CoP min margin mm",
        "max tilt deg",
        "internal N",
        "admittance",
        "RT x",
    )
    rows: list[tuple[str, ...]] = []
    for name in args.scenario or SCENARIOS:
        sc = load_scenario(name)
        duration = sc.duration_s if args.duration is None else min(args.duration, sc.duration_s)
        desc = load_description(sc.robot)
        params = load_params(sc.controller)
        op = parse_operator(
            sc.operator or Table({}, sc.source, "operator"),
            seed=sc.seed,
            envelope_n=params.push_envelope_n,
        )
        r = session.run_sim_session(
            desc,
            params,
            op,
            duration,
            sc.control_dt_s,
            physics_dt_s=sc.physics_dt_s,
            seed=sc.seed,
        )
        s = session.summarise_session(r, params, desc.name, sc.name, sc.control_dt_s)
        cop = s["cop_inside_fraction"]
        f = s["step_count"]
        dirs = "".join("F" if x["direction"] == "forward" else "B" for x in s["steps"])

        def num(v: object, fmt: str) -> str:
            return "n/a" if v is None else format(v, fmt)

        rows.append(
            (
                name,
                s["status"],
                f"{f} {dirs}".strip(),
                num(cop["double_support"], ".4f"),
                num(cop["single_support"], ".4f"),
                num(None if s["cop_min_margin_m"] is None else s["cop_min_margin_m"] * 1e3, ".1f"),
                num(s["max_trunk_tilt_deg"], ".1f"),
                num(s["bar_internal_force_max_n"], ".2f"),
                num(s["tip_admittance_ratio"], ".3f"),
                num(s["realtime_factor"], ".1f"),
            )
        )
    if args.markdown:
        print_markdown(first_line, [(head, rows)])
    else:
        widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
        for line in (head, *rows):
            print("  ".join(str(x).ljust(w) for x, w in zip(line, widths, strict=True)))


if __name__ == "__main__":
    main()
