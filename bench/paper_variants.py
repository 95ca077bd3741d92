"""Runs the paper scenario under each alternative reading of the paper (docs/paper.md, C).

Each row is the 60 s `paper` scenario (or the one given with --scenario) with one choice
changed; the columns are the figures the acceptance looks at, and two of single support
(phase II, the swing): ``SS ZMP err mm``, the largest distance (mm) of the static ZMP from
the desired ZMP, and ``pre-landing margin``, the smallest static-ZMP margin (m) in the last
``PRE_LANDING_S`` of each swing before the foot lands.  The table in
docs/paper.md was pasted from ``--markdown``.  ``--only`` and ``--duration`` make a quick run.

    .venv/bin/python bench/paper_variants.py [--scenario paper] [--markdown] [--only TEXT]
                                             [--duration S]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from benchtable import header, print_markdown

from robot_runtime import analysis
from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.runner import RunResult, run_scenario
from robot_runtime.scenario import load_scenario

#: The window before each landing (end of phase II) of the pre-landing margin (s).
PRE_LANDING_S = 0.4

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


def single_support(result: RunResult) -> tuple[float | None, float | None]:
    """(largest |x_z - x_zd| in single support, phase II (m); smallest static-ZMP margin in
    the last :data:`PRE_LANDING_S` of each swing (m)); None where the run has no swing."""
    t = result.column("t")
    phase = result.column("phase")
    err = np.abs(result.column("zmp_static_x") - result.column("zmp_desired_x"))
    margin = result.column("margin_static")
    swing = phase == 2
    ss = swing & np.isfinite(err)
    worst = float(err[ss].max()) if ss.any() else None
    landings = t[:-1][swing[:-1] & ~swing[1:]]
    near = np.zeros(t.shape, dtype=bool)
    for t_land in landings:
        near |= swing & (t > t_land - PRE_LANDING_S) & (t <= t_land)
    near &= np.isfinite(margin)
    return worst, (float(margin[near].min()) if near.any() else None)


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
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and a Markdown table"
    )
    parser.add_argument("--only", help="only the variants whose label contains this text")
    parser.add_argument("--duration", type=float, help="override the scenario's length (s)")
    args = parser.parse_args()
    if args.duration is not None and not args.duration > 0:
        parser.error(f"--duration must be > 0 s, got {args.duration:g}")
    first_line = header()
    sc = load_scenario(args.scenario)
    if args.duration is not None:
        sc = sc.with_duration(args.duration)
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
        "SS ZMP err mm",
        "pre-landing margin",
        "status",
    )
    rows = []
    chosen = [v for v in variants(d0) if args.only is None or args.only in v[0]]
    if not chosen:
        parser.error(f"--only {args.only!r} matches no variant")
    for label, fd, fp in chosen:
        result = run_scenario(fd(d0), fp(p0), sc)
        s = analysis.summarise(result)
        ve, vs = s["mean_tip_velocity_mps"], s["mean_shoulder_velocity_mps"]
        err = s["tip_error_max_after_3s_m"]
        w = s["manipulability_norm"]["double_support"]["min"]
        ms = s["stability_margin_m"]["step"]["min"]
        md = s["zmp_dynamic_min_margin_m"]
        ss_err, pre_landing = single_support(result)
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
                "-" if ss_err is None else f"{ss_err * 1e3:.1f}",
                "-" if pre_landing is None else f"{pre_landing:.4f}",
                "fell" if s["fell"] else ("fault" if s["fault"] else "ok"),
            )
        )
        if s["fault"]:
            rows[-1] = (*rows[-1][:-1], "fault: " + str(s["fault"])[:60])
    if args.markdown:
        print_markdown(first_line, [(head, rows)])
    else:
        widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=False)]
        for r in (head, *rows):
            print("  ".join(str(x).ljust(w) for x, w in zip(r, widths, strict=True)))


if __name__ == "__main__":
    main()
