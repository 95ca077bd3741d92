"""Runs every small14 scenario on the physics sim and prints the table of docs/control_small14.md.

.venv/bin/python bench/sessions.py [--markdown]
"""

from __future__ import annotations

import argparse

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
    parser.add_argument("--markdown", action="store_true")
    args = parser.parse_args()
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
    rows = []
    for name in SCENARIOS:
        sc = load_scenario(name)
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
            sc.duration_s,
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
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for r in rows:
            print("| " + " | ".join(r) + " |")
    else:
        widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
        for r in (head, *rows):
            print("  ".join(str(x).ljust(w) for x, w in zip(r, widths, strict=True)))


if __name__ == "__main__":
    main()
