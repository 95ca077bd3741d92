"""Bus cycle of the MIT CAN driver against the CAN wire-time limit: 14 actuators, 1 Mbit/s.

One cycle is what the loop does each tick: ``read()`` (the replies of the last write: no bus
traffic) and ``write()`` (14 impedance commands, 14 replies collected by id).  The emulator
(``sim_backend.emulators.mitcan``, on python-can's ``virtual`` interface in this process) paces
every frame at the bit rate with worst-case bit stuffing, so no cycle can beat the wire: 14 x
(135 + 135) bits = 3.78 ms (265 Hz) with 8-byte replies, 14 x (135 + 115) = 3.50 ms (286 Hz)
with 6-byte ones (protocols README, section 5).

Printed per reply size: the achieved cycle (the median of the cycles: a stall of the shared
machine is not the bus; the mean and p90 are printed beside it) against that limit (target
ratio >= 0.9), the
driver's own CPU time per cycle (its thread only: packing, python-can, parsing, waiting
excluded), and the cycle with pacing off (what the driver plus the emulator cost in software,
the peer figure measured in the same run).  The machine is shared and noisy: each figure is
the best of ``--repeat`` runs.

``--markdown`` prints the header line and the table of docs/drivers.md instead.

    .venv/bin/python bench/bus_cycle_can.py [--bitrate 1000000] [--cycles 400] [--repeat 3]
                                            [--markdown]
"""

from __future__ import annotations

import argparse
import itertools
import time

from benchtable import header, print_markdown

from drivers.mitcan import MitCanBus, MitCanConfig
from drivers.mitcan import codec as mit_codec
from robot_runtime.description import load_description
from sim_backend.emulators.mitcan import MitCanEmulator
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld

TARGET_RATIO = 0.9
#: The driver's reply timeout in this bench (ms).  The emulator runs in a thread of this
#: process: a stall of the loaded host stops it and the driver alike, for 100-300 ms now and
#: then, and with a short timeout the driver's tries all run out inside one such stall and the
#: run ends in a CommunicationError.  A stall stays in the figures (mean, p90); the median
#: cycle, the ratio's, does not depend on this timeout.
REPLY_TIMEOUT_MS = 1000.0
#: Cycles per run by default.
DEFAULT_CYCLES = 400
_channels = itertools.count()


def wire_limit_s(actuators: int, bitrate: int, reply_dlc: int) -> float:
    """Wire time (s) of one cycle: an 8-byte command and a reply per actuator, worst case
    (the driver's figure, the one ``robot-runtime bus-doctor`` prints; the emulator paces
    with its own implementation of the same wire, so the ratio checks one against the other)."""
    return mit_codec.transaction_wire_s(actuators, bitrate, reply_dlc)


def can_cycle(
    bitrate: int = 1_000_000, *, cycles: int = 400, reply_dlc: int = 8, paced: bool = True
) -> dict[str, float]:
    """Run ``cycles`` read+write cycles of 14 actuators and measure them.

    Returns:
        ``actuators``, ``bitrate``, ``reply_dlc``, ``cycles``; ``wire_limit_ms`` /
        ``wire_limit_hz`` (the bus's limit); ``cycle_ms`` / ``cycle_hz`` (achieved: the median
        cycle); ``ratio`` (limit / median cycle time, 1.0 = at the wire limit);
        ``mean_cycle_ms`` / ``mean_ratio`` (the same over the mean, stalls of the machine and
        retries included) and ``p90_cycle_ms``; ``driver_cpu_ms``
        (CPU of the driver's thread per cycle); ``retries`` and ``corrupted`` (0 expected).
    """
    description = load_description("small14")
    world = SimWorld(build_model(description), keyframe="home")
    channel = f"bench-mitcan-{next(_channels)}"
    emulator = MitCanEmulator(
        world, description, channel=channel, reply_dlc=reply_dlc, bitrate=bitrate if paced else None
    ).start()
    ids = emulator.can_ids
    config = MitCanConfig.for_joints(
        "virtual", channel, ids, bitrate=bitrate, reply_timeout_ms=REPLY_TIMEOUT_MS
    )
    bus = MitCanBus(config)
    try:
        bus.configure()
        bus.activate()
        goal = bus.read().position_rad.copy()
        for _ in range(20):  # warm-up
            bus.read()
            bus.write(goal)
        stamps = [0.0] * (cycles + 1)
        c0 = time.thread_time()
        stamps[0] = time.perf_counter()
        for k in range(cycles):
            bus.read()
            bus.write(goal)
            stamps[k + 1] = time.perf_counter()
        cpu = time.thread_time() - c0
        bus.deactivate()
    finally:
        bus.close()
        emulator.stop()
    limit = wire_limit_s(len(ids), bitrate, reply_dlc)
    periods = sorted(b - a for a, b in itertools.pairwise(stamps))
    period = periods[len(periods) // 2]  # the median: a stall of the shared machine is not the bus
    mean = (stamps[-1] - stamps[0]) / cycles
    return {
        "actuators": float(len(ids)),
        "bitrate": float(bitrate),
        "reply_dlc": float(reply_dlc),
        "cycles": float(cycles),
        "wire_limit_ms": limit * 1e3,
        "wire_limit_hz": 1.0 / limit,
        "cycle_ms": period * 1e3,
        "cycle_hz": 1.0 / period,
        "ratio": limit / period,
        "mean_cycle_ms": mean * 1e3,
        "mean_ratio": limit / mean,
        "p90_cycle_ms": periods[int(0.9 * (len(periods) - 1))] * 1e3,
        "driver_cpu_ms": cpu / cycles * 1e3,
        "retries": float(bus.stats.retries),
        "corrupted": float(bus.stats.corrupted),
    }


def _best(runs: list[dict[str, float]]) -> dict[str, float]:
    best = max(runs, key=lambda r: r["ratio"])
    best["driver_cpu_ms"] = min(r["driver_cpu_ms"] for r in runs)
    return best


def measure(
    bitrate: int, cycles: int, repeat: int
) -> list[tuple[int, dict[str, float], dict[str, float]]]:
    """``(reply bytes, paced, unpaced)`` for 8- and 6-byte replies, each the best of
    ``repeat`` runs of ``cycles`` cycles (:func:`can_cycle`)."""
    out = []
    for dlc in (8, 6):
        r = _best([can_cycle(bitrate, cycles=cycles, reply_dlc=dlc) for _ in range(repeat)])
        free = _best(
            [can_cycle(bitrate, cycles=cycles, reply_dlc=dlc, paced=False) for _ in range(repeat)]
        )
        out.append((dlc, r, free))
    return out


#: Columns of the ``--markdown`` table (docs/drivers.md, section 7).
MARKDOWN_HEAD = (
    "replies",
    "limit",
    "median cycle",
    "rate",
    "ratio",
    "mean (ratio)",
    "p90",
    "driver CPU",
    "retries",
    "unpaced",
)


def markdown_row(dlc: int, r: dict[str, float], free: dict[str, float]) -> tuple[str, ...]:
    """One line of the ``--markdown`` table: paced figures ``r``, unpaced ``free``."""
    verdict = "ok" if r["ratio"] >= TARGET_RATIO else "BELOW TARGET"
    return (
        f"{dlc} bytes",
        f"{r['wire_limit_ms']:.3f} ms ({r['wire_limit_hz']:.0f} Hz)",
        f"{r['cycle_ms']:.3f} ms",
        f"{r['cycle_hz']:.0f} Hz",
        f"**{r['ratio']:.3f}** {verdict}",
        f"{r['mean_cycle_ms']:.3f} ms ({r['mean_ratio']:.3f})",
        f"{r['p90_cycle_ms']:.3f} ms",
        f"{r['driver_cpu_ms']:.3f} ms ({r['driver_cpu_ms'] / r['wire_limit_ms']:.0%})",
        f"{r['retries']:.0f}",
        f"{free['cycle_ms']:.3f} ms ({free['cycle_ms'] / r['wire_limit_ms']:.2f} x)",
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("--bitrate", type=int, default=1_000_000)
    parser.add_argument("--cycles", type=int, default=DEFAULT_CYCLES)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and a Markdown table"
    )
    args = parser.parse_args(argv)
    if args.cycles < 2 or args.repeat < 1:
        parser.error(f"--cycles must be >= 2 and --repeat >= 1 (got {args.cycles}, {args.repeat})")
    first_line = header(None if argv is None else ["bus_cycle_can.py", *argv])
    rows: list[tuple[str, ...]] = []
    say = (lambda _text: None) if args.markdown else print
    say(
        f"MIT CAN, 14 actuators at {args.bitrate / 1e6:g} Mbit/s, worst-case bit stuffing, "
        f"best of {args.repeat} x {args.cycles} cycles (read + write)"
    )
    ok = True
    for dlc, r, free in measure(args.bitrate, args.cycles, args.repeat):
        verdict = "ok" if r["ratio"] >= TARGET_RATIO else "BELOW TARGET"
        ok = ok and r["ratio"] >= TARGET_RATIO
        rows.append(markdown_row(dlc, r, free))
        say(
            f"  {dlc}-byte replies: wire limit {r['wire_limit_ms']:.3f} ms "
            f"({r['wire_limit_hz']:.0f} Hz); achieved {r['cycle_ms']:.3f} ms "
            f"({r['cycle_hz']:.0f} Hz) = {r['ratio']:.3f} of the limit "
            f"(target >= {TARGET_RATIO}: {verdict}); driver CPU {r['driver_cpu_ms']:.3f} ms/cycle "
            f"({r['driver_cpu_ms'] / r['wire_limit_ms']:.0%} of the wire time)"
        )
        say(
            f"      (median cycle; mean {r['mean_cycle_ms']:.3f} ms = {r['mean_ratio']:.3f} "
            f"of the limit, p90 {r['p90_cycle_ms']:.3f} ms, retries {r['retries']:.0f})"
        )
        say(
            f"      pacing off (software only, driver + emulator in one process): "
            f"{free['cycle_ms']:.3f} ms ({free['cycle_hz']:.0f} Hz) = "
            f"{free['cycle_ms'] / r['wire_limit_ms']:.2f} x the wire time"
        )
    if args.markdown:
        print_markdown(
            first_line,
            [(MARKDOWN_HEAD, rows)],
            [] if ok else ["(below the target: the machine is shared, rerun before concluding)"],
        )
    elif not ok:
        print("  (the machine is shared: rerun before concluding)")


if __name__ == "__main__":
    main()
