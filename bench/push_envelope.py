"""The push envelope of small14: the largest steady push it follows, then random pushes in it.

1. For a steady push forward and a steady pull backward (15 s each), bisect the magnitude for
   the largest one the robot *follows*: no fall, no fault, and the arm never stopped at its
   reach limit (the tip keeps moving at f / d_e).  The envelope is the smaller of the two.
   It is printed against the cadence limit d_e * w_s / (t_s + min double support): the push
   whose tip velocity equals the fastest the stepping can carry the stance.
2. Runs ``--random`` seeded random operators (levels within +-envelope, 20 s each): prints
   falls and faults (target: 0) and the worst CoP margins.

``--markdown`` prints the header line and the two results as Markdown tables (the bisection's
lines are left out); ``--steady-seconds`` and ``--random-seconds`` shorten the runs for a quick
check (the envelope is defined with the defaults).

    .venv/bin/python bench/push_envelope.py [--random 50] [--tolerance 0.02] [--markdown]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from benchtable import header, print_markdown

from robot_runtime import session
from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.description import RobotDescription, load_description
from sim_backend.operator import OperatorProfile, random_profile

DT = 0.005


#: Length of each steady push of the bisection (s).
STEADY_S = 15.0
#: Length of each random push run (s).
RANDOM_S = 20.0


def followed(
    desc: RobotDescription,
    params: ControllerParams,
    kind: str,
    magnitude: float,
    seconds: float = STEADY_S,
) -> tuple[bool, str]:
    """Whether the robot follows a steady ``kind`` push of ``magnitude`` (N) for ``seconds``
    (s), and why not."""
    op = OperatorProfile(kind=kind, magnitude_n=magnitude, start_s=0.5, ramp_s=0.5)
    r = session.run_sim_session(desc, params, op, seconds, DT)
    if r.fell is not None:
        return False, f"fell: {r.fell}"
    if r.fault is not None:
        return False, f"fault: {r.fault}"
    if r.reach_limited_ticks:
        return False, f"arm at its reach limit on {r.reach_limited_ticks} ticks"
    return True, f"{len(r.steps)} steps"


def bisect(
    desc: RobotDescription,
    params: ControllerParams,
    kind: str,
    lo: float,
    hi: float,
    tol: float,
    seconds: float = STEADY_S,
    say: Callable[[str], None] = print,
) -> float:
    """The largest steady push (N) in ``lo..hi`` the robot follows, to ``tol`` (N); 0 when
    it does not follow ``lo``.  Each trial is reported through ``say``."""
    ok, why = followed(desc, params, kind, lo, seconds)
    say(f"  {kind:<12} {lo:5.3f} N: {'followed' if ok else 'NOT followed'} ({why})")
    if not ok:
        return 0.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        ok, why = followed(desc, params, kind, mid, seconds)
        say(f"  {kind:<12} {mid:5.3f} N: {'followed' if ok else 'NOT followed'} ({why})")
        lo, hi = (mid, hi) if ok else (lo, mid)
    return lo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", type=int, default=50, help="random operators to run")
    parser.add_argument("--tolerance", type=float, default=0.02, help="bisection step (N)")
    parser.add_argument("--max", type=float, default=1.5, help="upper end of the search (N)")
    parser.add_argument(
        "--steady-seconds", type=float, default=STEADY_S, help="length of each steady push (s)"
    )
    parser.add_argument(
        "--random-seconds", type=float, default=RANDOM_S, help="length of each random run (s)"
    )
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and Markdown tables"
    )
    args = parser.parse_args()
    if not (args.steady_seconds > 1.0 and args.random_seconds > 1.0 and args.random >= 0):
        parser.error("--steady-seconds and --random-seconds must be > 1 s, --random >= 0")
    first_line = header()

    def say(text: str) -> None:
        if not args.markdown:
            print(text, flush=True)

    desc = load_description("small14")
    params = load_params("small14")
    t0 = time.perf_counter()
    steady = args.steady_seconds
    say(f"steady push / pull, {steady:g} s each:")
    fwd = bisect(desc, params, "steady_push", 0.05, args.max, args.tolerance, steady, say)
    bwd = bisect(desc, params, "steady_pull", 0.05, args.max, args.tolerance, steady, say)
    envelope = min(fwd, bwd)
    cadence = params.d_e[0] * params.stance_length / (params.step_time + params.min_double_support)
    say(f"largest steady push followed: forward {fwd:.3f} N, backward {bwd:.3f} N")
    say(
        f"envelope {envelope:.3f} N = {envelope / cadence:.2f} x the cadence limit "
        f"{cadence:.3f} N (d_e w_s / (t_s + min double support))"
    )
    falls = faults = 0
    worst_ds = worst_ss = 1.0
    end = args.random_seconds
    say(f"{args.random} random operators within +-{envelope:.3f} N, {end:g} s each:")
    for seed in range(args.random):
        rng = np.random.default_rng(seed)
        op = random_profile(
            rng,
            max_force_n=envelope,
            max_rate_nps=0.8,
            start_s=0.5,
            end_s=end - 0.5,
            ramp_s=0.5,
            hold_s=(1.0, 4.0),
            direction=(1.0, 0.0, 0.0),
            seed=seed,
        )
        r = session.run_sim_session(desc, params, op, end, DT, seed=seed)
        s = session.summarise_session(r, params, desc.name, f"random seed {seed}", DT)
        cop = s["cop_inside_fraction"]
        worst_ds = min(worst_ds, cop["double_support"] or 1.0)
        worst_ss = min(worst_ss, cop["single_support"] or 1.0)
        falls += bool(s["fell"])
        faults += s["fault"] is not None
        if s["fell"] or s["fault"]:
            say(f"  seed {seed}: {s['fall_reason'] or s['fault']}")
    wall = time.perf_counter() - t0
    if args.markdown:
        print_markdown(
            first_line,
            [
                (
                    (
                        f"steady push, {steady:g} s",
                        f"largest followed (N, to {args.tolerance:g})",
                        "envelope N",
                        "cadence limit N",
                        "envelope / cadence",
                    ),
                    [
                        (
                            f"forward / backward (searched {0.05:g}..{args.max:g} N)",
                            f"{fwd:.3f} / {bwd:.3f}",
                            f"{envelope:.3f}",
                            f"{cadence:.3f}",
                            f"{envelope / cadence:.2f}" if cadence else "n/a",
                        )
                    ],
                ),
                (
                    (
                        f"random pushes within the envelope, {end:g} s each",
                        "runs",
                        "falls",
                        "faults",
                        "worst CoP inside DS",
                        "worst CoP inside SS",
                    ),
                    [
                        (
                            f"seeds 0..{args.random - 1}" if args.random else "none",
                            f"{args.random}",
                            f"{falls}",
                            f"{faults}",
                            f"{worst_ds:.4f}",
                            f"{worst_ss:.4f}",
                        )
                    ],
                ),
            ],
            [f"wall time {wall:.0f} s"],
        )
        return
    print(
        f"random pushes: {falls} falls, {faults} faults in {args.random} runs (target 0); "
        f"worst CoP inside fraction: double support {worst_ds:.4f}, single support "
        f"{worst_ss:.4f}"
    )
    print(f"wall time {wall:.0f} s")


if __name__ == "__main__":
    main()
