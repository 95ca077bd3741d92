"""The push envelope of small14: the largest steady push it follows, then random pushes in it.

1. For a steady push forward and a steady pull backward (15 s each), bisect the magnitude for
   the largest one the robot *follows*: no fall, no fault, and the arm never stopped at its
   reach limit (the tip keeps moving at f / d_e).  The envelope is the smaller of the two.
   It is printed against the cadence limit d_e * w_s / (t_s + min double support): the push
   whose tip velocity equals the fastest the stepping can carry the stance.
2. Runs ``--random`` seeded random operators (levels within +-envelope, 20 s each): prints
   falls and faults (target: 0) and the worst CoP margins.

    .venv/bin/python bench/push_envelope.py [--random 50] [--tolerance 0.02]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from robot_runtime import session
from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.description import RobotDescription, load_description
from sim_backend.operator import OperatorProfile, random_profile

DT = 0.005


def followed(
    desc: RobotDescription, params: ControllerParams, kind: str, magnitude: float
) -> tuple[bool, str]:
    op = OperatorProfile(kind=kind, magnitude_n=magnitude, start_s=0.5, ramp_s=0.5)
    r = session.run_sim_session(desc, params, op, 15.0, DT)
    if r.fell is not None:
        return False, f"fell: {r.fell}"
    if r.fault is not None:
        return False, f"fault: {r.fault}"
    if r.reach_limited_ticks:
        return False, f"arm at its reach limit on {r.reach_limited_ticks} ticks"
    return True, f"{len(r.steps)} steps"


def bisect(
    desc: RobotDescription, params: ControllerParams, kind: str, lo: float, hi: float, tol: float
) -> float:
    ok, why = followed(desc, params, kind, lo)
    print(f"  {kind:<12} {lo:5.3f} N: {'followed' if ok else 'NOT followed'} ({why})")
    if not ok:
        return 0.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        ok, why = followed(desc, params, kind, mid)
        print(
            f"  {kind:<12} {mid:5.3f} N: {'followed' if ok else 'NOT followed'} ({why})", flush=True
        )
        lo, hi = (mid, hi) if ok else (lo, mid)
    return lo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", type=int, default=50, help="random operators to run")
    parser.add_argument("--tolerance", type=float, default=0.02, help="bisection step (N)")
    parser.add_argument("--max", type=float, default=1.5, help="upper end of the search (N)")
    args = parser.parse_args()
    desc = load_description("small14")
    params = load_params("small14")
    t0 = time.perf_counter()
    print("steady push / pull, 15 s each:")
    fwd = bisect(desc, params, "steady_push", 0.05, args.max, args.tolerance)
    bwd = bisect(desc, params, "steady_pull", 0.05, args.max, args.tolerance)
    envelope = min(fwd, bwd)
    cadence = params.d_e[0] * params.stance_length / (params.step_time + params.min_double_support)
    print(f"largest steady push followed: forward {fwd:.3f} N, backward {bwd:.3f} N")
    print(
        f"envelope {envelope:.3f} N = {envelope / cadence:.2f} x the cadence limit "
        f"{cadence:.3f} N (d_e w_s / (t_s + min double support))"
    )
    falls = faults = 0
    worst_ds = worst_ss = 1.0
    print(f"{args.random} random operators within +-{envelope:.3f} N, 20 s each:")
    for seed in range(args.random):
        rng = np.random.default_rng(seed)
        op = random_profile(
            rng,
            max_force_n=envelope,
            max_rate_nps=0.8,
            start_s=0.5,
            end_s=19.5,
            ramp_s=0.5,
            hold_s=(1.0, 4.0),
            direction=(1.0, 0.0, 0.0),
            seed=seed,
        )
        r = session.run_sim_session(desc, params, op, 20.0, DT, seed=seed)
        s = session.summarise_session(r, params, desc.name, f"random seed {seed}", DT)
        cop = s["cop_inside_fraction"]
        worst_ds = min(worst_ds, cop["double_support"] or 1.0)
        worst_ss = min(worst_ss, cop["single_support"] or 1.0)
        falls += bool(s["fell"])
        faults += s["fault"] is not None
        if s["fell"] or s["fault"]:
            print(f"  seed {seed}: {s['fall_reason'] or s['fault']}")
    print(
        f"random pushes: {falls} falls, {faults} faults in {args.random} runs (target 0); "
        f"worst CoP inside fraction: double support {worst_ds:.4f}, single support "
        f"{worst_ss:.4f}"
    )
    print(f"wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
