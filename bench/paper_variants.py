"""Runs the paper scenario under each alternative reading of the paper (docs/paper.md, C).

Each row is the 60 s `paper` scenario (or the one given with --scenario) with one choice
changed; the columns are the figures the acceptance looks at.  The table in docs/paper.md was
produced by this script.

    .venv/bin/python bench/paper_variants.py [--scenario paper] [--markdown]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable
from typing import Any

from robot_runtime import analysis
from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.runner import run_scenario
from robot_runtime.scenario import load_scenario

Variant = tuple[
    str,
    Callable[[RobotDescription], RobotDescription],
    Callable[[ControllerParams], ControllerParams],
]


def _same_d(d: RobotDescription) -> RobotDescription:
    return d


def _same_p(p: ControllerParams) -> ControllerParams:
    return p


def _p(**kw: Any) -> Callable[[ControllerParams], ControllerParams]:
    return lambda p: p.with_overrides(**kw)


def _foot(**kw: Any) -> Callable[[RobotDescription], RobotDescription]:
    return lambda d: dataclasses.replace(d, foot=dataclasses.replace(d.foot, **kw))


def _geometric_rbar(d: RobotDescription) -> Callable[[ControllerParams], ControllerParams]:
    reach = math.hypot(d.upper_arm.length_m, d.forearm.length_m)
    return _p(rbar_e=(-reach, 0.0))


def variants(d0: RobotDescription) -> list[Variant]:
    """The baseline and one row per alternative."""
    return [
        ("baseline (configs as shipped)", _same_d, _same_p),
        (
            "A1 arm mass for one sagittal arm (111 kg)",
            lambda d: dataclasses.replace(d, arm_count=1),
            _same_p,
        ),
        ("A2 ankle a quarter foot from the heel", _foot(ankle_from_heel_m=0.095), _same_p),
        ("C3 U_z = k_z e^2 as in Eq. 4 (Eq. 7 gets 2 k_z)", _same_d, _p(uz_convention="eq4")),
        ("C4 rbar_e from arm geometry (0.806 m)", _same_d, _geometric_rbar(d0)),
        ("C4 rbar_e sign flipped (+0.804 m)", _same_d, _p(rbar_e=(0.804, 0.0))),
        ("C5 posture x follows the desired ZMP", _same_d, _p(posture_x="desired_zmp")),
        ("C5 k_b = 0 in x", _same_d, _p(k_b=(0.0, 170.0))),
        ("C6 w_s = swing-foot travel", _same_d, _p(step_length_meaning="swing_travel")),
        ("C7 phase I 30 % of t_s - t_w", _same_d, _p(phase_i_fraction=0.3)),
        ("C8 linear desired-ZMP ramps", _same_d, _p(zmp_ramp="linear")),
        ("C8 quintic desired-ZMP ramps", _same_d, _p(zmp_ramp="quintic")),
        ("C9 linear swing timing", _same_d, _p(swing_timing="linear")),
        ("C9 swing apex 0.10 m", _same_d, _p(swing_height=0.10)),
        ("C10 no filters", _same_d, _p(tau_tip_position=0.0, tau_tip_velocity=0.0, tau_force=0.0)),
        (
            "C10 filters tau 0.5 s",
            _same_d,
            _p(tau_tip_position=0.5, tau_tip_velocity=0.5, tau_force=0.5),
        ),
        ("C11 no prediction (horizon 0)", _same_d, _p(prediction_horizon=0.0)),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper")
    parser.add_argument("--markdown", action="store_true", help="print a Markdown table")
    args = parser.parse_args()
    sc = load_scenario(args.scenario)
    d0 = load_description(sc.robot)
    p0 = load_params(sc.controller)
    if sc.arm_law:
        p0 = p0.with_overrides(arm_law=sc.arm_law)
    head = (
        "variant",
        "steps",
        "vs/ve",
        "err>3s mm",
        "w DS min",
        "margin step min",
        "dyn ZMP min",
        "ZMP in (s/d)",
        "status",
    )
    rows = []
    for label, fd, fp in variants(d0):
        result = run_scenario(fd(d0), fp(p0), sc)
        s = analysis.summarise(result)
        ve, vs = s["mean_tip_velocity_mps"], s["mean_shoulder_velocity_mps"]
        err = s["tip_error_max_after_3s_m"]
        w = s["manipulability_norm"]["double_support"]["min"]
        ms = s["stability_margin_m"]["step"]["min"]
        md = s["zmp_dynamic_min_margin_m"]
        rows.append(
            (
                label,
                f"{s['step_count']}",
                "-" if not ve or vs is None else f"{vs / ve:.3f}",
                "-" if err is None else f"{err * 1e3:.3f}",
                "-" if w is None else f"{w:.3f}",
                "-" if ms is None else f"{ms:.3f}",
                "-" if md is None else f"{md:.3f}",
                f"{s['zmp_static_inside_fraction']:.3f}/{s['zmp_dynamic_inside_fraction']:.3f}",
                "fell" if s["fell"] else ("fault" if s["fault"] else "ok"),
            )
        )
        if s["fault"]:
            rows[-1] = (*rows[-1][:-1], "fault: " + str(s["fault"])[:60])
    if args.markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for r in rows:
            print("| " + " | ".join(r) + " |")
    else:
        widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=False)]
        for r in (head, *rows):
            print("  ".join(str(x).ljust(w) for x, w in zip(r, widths, strict=True)))


if __name__ == "__main__":
    main()
