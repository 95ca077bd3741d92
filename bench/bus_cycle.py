"""Bus cycle rate against the wire-time limit, through the byte-exact emulators.

Dynamixel half: one full 14-servo cycle is the driver's :meth:`DynamixelBus.read` (one Sync
Read of Present Current, Velocity and Position, 10 bytes per servo) plus
:meth:`DynamixelBus.write` (one Sync Write of Goal Position), with Return Delay Time 0, against
:class:`~sim_backend.emulators.dynamixel.DynamixelEmulator`, which paces the replies at the
wire time of the configured baud rate (a pty would otherwise deliver them instantly).

The limit is computed from the packet sizes and the baud rate (8N1: 10 bits a byte): the
Sync Read instruction, 14 status packets and the Sync Write.  protocols/README.md section 5
gives 3.22 ms at 1 Mbaud for 4-byte reads; the same arithmetic is printed as a cross-check.
The ratio is limit / measured cycle (1.0: the wire is never idle); the target is >= 0.9.
The driver's CPU time per cycle is the calling thread's (``time.thread_time``), so it leaves
out the emulator's thread (through a link, less what the emulator and the wait took).
Medians are reported: the machines these run on are shared and their speed swings.

Four placements of the emulator are measured.  Through a pty (three of them), every
transaction takes two trips through the kernel's tty layer and its worker thread, 35-85 µs
each on these virtual machines; the bare pty peer below (the same bytes and pacing, no
protocol work) shows that floor.  In a thread of this process, the driver and the emulator
also share one interpreter lock: only one of them runs Python at a time, and every hand-off
is a thread wake-up.  In a child process on the other CPU, as the servos are their own
hardware, every hand-off crosses CPUs: a pty round trip between CPUs takes about 110 µs,
against about 20 µs on one CPU.  In a child process on this process's CPU: no shared lock
and no cross-CPU wake-up.  The fourth goes through an in-process ``emu://`` port
(:mod:`sim_backend.emulators.link`): the driver's write hands the bytes to the emulator in
the driver's thread and its read waits for the same wire model's arrival time, so what is
left over the wire time is the driver's own turnaround (its CPU there excludes the
emulator's work and the wait, both counted by the link).  By default this process is pinned
to one CPU while it measures, as a real-time host would pin its bus thread; ``--no-pin``
measures without.

The MIT CAN half (14 actuators at 1 Mbit/s) is ``bench/bus_cycle_can.py``, run by
:func:`main` after the Dynamixel figures (``--no-can`` skips it).

Each figure is the best of ``--repeat`` runs (the median cycle of each run), beside the cycle
with pacing off: what the driver and the emulator cost in software, the floor under the
overhead.

``--markdown`` prints the header line and the tables of docs/drivers.md (one row per
placement; then the MIT CAN table of ``bus_cycle_can.py``) instead of the lines.

Run: ``.venv/bin/python bench/bus_cycle.py [--cycles 1000] [--repeat 3] [--fast-read]
[--markdown]``
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import signal
import statistics
import subprocess
import sys
import time
import tty
from collections.abc import Iterator, Sequence

from benchtable import header, print_markdown

from drivers.dynamixel import DynamixelBus, codec
from robot_runtime.description import load_description
from robot_runtime.errors import CommunicationError
from sim_backend.emulators.dynamixel import DynamixelEmulator
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld

ROBOT = "small14"
TARGET_RATIO = 0.9
#: The bare peer's bytes: the 14-servo state Sync Read, its 14 replies, the goal Sync Write.
PEER_REQUEST, PEER_REPLY, PEER_WRITE = 28, 14 * 21, 84
#: Where the emulator runs: (own process, on this process's CPU, transport, heading).
PLACEMENTS = (
    (
        True,
        False,
        "pty",
        "emulator in its own process (on the other CPU), as the servos are their own hardware:",
    ),
    (
        True,
        True,
        "pty",
        "emulator in its own process on this process's CPU (no shared interpreter lock, no "
        "cross-CPU wake-up):",
    ),
    (False, False, "pty", "emulator in a thread of this process (one interpreter lock for both):"),
    (
        False,
        False,
        "link",
        "emulator through an in-process emu:// port, answering in the driver's thread (the "
        "same wire time, no operating system between):",
    ),
)


def readme_limit_s(baud: int, n: int = 14) -> float:
    """README section 5: Sync Read of Present Position (4 bytes) + Sync Write, in seconds."""
    ids = range(1, n + 1)
    sync_read = len(codec.sync_read(132, 4, ids))
    replies = n * (codec.STATUS_OVERHEAD + 4)
    sync_write = len(codec.sync_write(116, 4, [(i, bytes(4)) for i in ids]))
    return (sync_read + replies + sync_write) * 10.0 / baud


@contextlib.contextmanager
def pinned(enabled: bool = True) -> Iterator[int | None]:
    """Pin this process to one of its CPUs for the block; yields the CPU (None: not pinned)."""
    if not enabled or not hasattr(os, "sched_setaffinity"):
        yield None
        return
    before = os.sched_getaffinity(0)
    cpu = max(before)
    os.sched_setaffinity(0, {cpu})
    try:
        yield cpu
    finally:
        os.sched_setaffinity(0, before)


def dynamixel_cycle(
    baud: int,
    *,
    cycles: int = 1000,
    warmup: int = 100,
    fast_read: bool = False,
    pacing: bool = True,
    separate_process: bool = False,
    same_cpu: bool = False,
    transport: str = "pty",
) -> dict[str, float]:
    """Measure ``cycles`` full 14-servo bus cycles at ``baud`` against the emulator, served
    from a thread of this process or (``separate_process``) from a child process, on a CPU
    of its own or (``same_cpu``) on this process's CPU; or (``transport="link"``) through
    an in-process ``emu://`` port, the emulator answering in this thread.

    Returns a dict of: ``baud``, ``servos``, ``cycles``, ``limit_ms`` (wire-time limit of one
    cycle), ``cycle_ms`` (median measured), ``cycle_mean_ms``, ``cycle_p90_ms``, ``rate_hz``
    (1 / median), ``limit_hz``, ``ratio`` (limit / median cycle), ``cpu_us`` (driver CPU per
    cycle; through a link, this thread's CPU less what the emulator and the wait for the
    wire took in it), ``retries`` (the driver's retries during the run: 0 on a healthy
    link).  With
    ``pacing=False`` the emulator answers at once: the cycle is then what the driver and the
    emulator cost in software (and ``ratio`` is meaningless).
    """
    description = load_description(ROBOT)
    emulator: DynamixelEmulator | None = None
    child: subprocess.Popen[str] | None = None
    if separate_process:
        child, port = _start_child(baud, pacing, same_cpu)
    else:
        world = SimWorld(build_model(description), keyframe="home")
        emulator = DynamixelEmulator(
            world,
            description,
            baud=baud,
            return_delay_time=0,
            pacing=pacing,
            transport=transport,
        )
        emulator.start()
        port = emulator.port
    bus = DynamixelBus(port, description, baud=baud, poll_budget=0.0, fast_read=fast_read)
    try:
        bus.configure()
        bus.activate()
        goal = bus.read().position_rad.copy()
        faults = 0

        def cycle() -> bool:
            """One read and write; ``False`` after a stall of the loaded machine longer than
            every retry (counted, the link recovered: such a cycle measures the host, not the
            bus, and is left out).  More than 10 such stalls end the run."""
            nonlocal faults
            try:
                bus.read()
                bus.write(goal)
            except CommunicationError:
                faults += 1
                if faults > 10:
                    raise
                bus.recover()
                bus.activate()
                return False
            return True

        warm = 0
        while warm < warmup:
            warm += cycle()
        retries0 = bus.stats.retries
        durations: list[float] = []
        link = emulator.link_stats if emulator is not None else None
        not_driver0 = 0.0 if link is None else link.serve_cpu_s + link.wait_cpu_s
        cpu0 = time.thread_time()
        while len(durations) < cycles:
            t0 = time.perf_counter()
            if cycle():
                durations.append(time.perf_counter() - t0)
        cpu = time.thread_time() - cpu0
        if link is not None:
            cpu -= link.serve_cpu_s + link.wait_cpu_s - not_driver0
        limit = bus.cycle_wire_s()
        median = statistics.median(durations)
        return {
            "baud": float(baud),
            "servos": float(len(bus.joint_names)),
            "cycles": float(cycles),
            "limit_ms": limit * 1e3,
            "cycle_ms": median * 1e3,
            "cycle_mean_ms": statistics.fmean(durations) * 1e3,
            "cycle_p90_ms": statistics.quantiles(durations, n=10)[-1] * 1e3,
            "rate_hz": 1.0 / median,
            "limit_hz": 1.0 / limit,
            "ratio": limit / median,
            "cpu_us": cpu / cycles * 1e6,
            "retries": float(bus.stats.retries - retries0),
            "faults": float(faults),
        }
    finally:
        bus.close()
        if emulator is not None:
            emulator.close()
        if child is not None:
            _stop_child(child)


def _start_child(
    baud: int, pacing: bool, same_cpu: bool = False
) -> tuple[subprocess.Popen[str], str]:
    """The emulator in a child process (:func:`serve`); returns it and its pty path."""
    argv = [sys.executable, os.path.abspath(__file__), "--serve", str(baud)]
    if not pacing:
        argv.append("--no-pacing")
    if same_cpu:
        argv.append("--same-cpu")
    child = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None
    line = child.stdout.readline().strip()
    if not line.startswith("/"):
        _stop_child(child)
        raise RuntimeError(f"the emulator process did not start (it said {line!r})")
    return child, line


def _stop_child(child: subprocess.Popen[str]) -> None:
    if child.stdin is not None:
        with contextlib.suppress(OSError):
            child.stdin.close()  # EOF: it closes its emulator and exits
    try:
        child.wait(10)
    except subprocess.TimeoutExpired:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(5)


def serve(baud: int, pacing: bool, same_cpu: bool = False) -> int:
    """The child's side: serve the 14 emulated servos on a pty until stdin closes, on a CPU of
    its own where there are two (the parent pins itself to the last), or (``same_cpu``) on
    the CPU the parent is pinned to (it inherits the parent's affinity)."""
    if hasattr(os, "sched_setaffinity") and not same_cpu:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) > 1:
            os.sched_setaffinity(0, {cpus[0]})
    description = load_description(ROBOT)
    world = SimWorld(build_model(description), keyframe="home")
    emulator = DynamixelEmulator(world, description, baud=baud, return_delay_time=0, pacing=pacing)
    emulator.start()
    try:
        print(emulator.port, flush=True)
        sys.stdin.read()
    finally:
        emulator.close()
    return 0


def bare_serve(fd: int, baud: int) -> int:
    """The bare peer's server (a child process on the parent's CPU): on the pty master
    ``fd``, answer each request byte ``1`` (a Sync Read of :data:`PEER_REQUEST` bytes) with
    :data:`PEER_REPLY` zero bytes when the wire model says their last byte arrives, and take
    each byte ``2`` (a Sync Write of :data:`PEER_WRITE` bytes) as wire time only: the
    emulator's pacing with no protocol work at all.  Says ``ready`` on standard output once
    it listens; runs until the parent ends it."""
    tty.setraw(fd)
    print("ready", flush=True)
    byte_s = 10.0 / baud
    wire_free = 0.0
    buf = b""
    while True:
        select.select([fd], [], [])
        data = os.read(fd, 65536)
        t = time.perf_counter()
        if not data:
            return 0
        buf += data
        while buf:
            if buf[0] == 1 and len(buf) >= PEER_REQUEST:
                buf = buf[PEER_REQUEST:]
                end = max(t, wire_free) + (PEER_REQUEST + PEER_REPLY) * byte_s
                wire_free = end
                while (left := end - time.perf_counter()) > 0.0:
                    if left > 150e-6:
                        time.sleep(left - 100e-6)
                os.write(fd, bytes(PEER_REPLY))
            elif buf[0] == 2 and len(buf) >= PEER_WRITE:
                buf = buf[PEER_WRITE:]
                wire_free = max(t, wire_free) + PEER_WRITE * byte_s
            else:
                break


#: How long the bare peer waits for a reply before it gives up (s).
PEER_REPLY_WAIT_S = 30.0
#: A bare peer cycle longer than this is a stall of the host, left out of its median (s).
PEER_STALL_S = 1.0


def bare_peer_cycle(baud: int, cycles: int = 1000, warmup: int = 100) -> dict[str, float]:
    """The floor of this machine under :func:`dynamixel_cycle`: the same bytes each way and
    the same wire-time pacing over a pty, between a bare host and a bare server in a child
    process on this CPU (:func:`bare_serve`), neither doing any protocol work.  Returns
    ``cycle_ms`` (median), ``limit_ms`` and ``ratio`` as :func:`dynamixel_cycle` does, and
    ``out_of_step``: cycles under half the wire time (0 expected: a reply taken for another
    request's)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    argv = [sys.executable, os.path.abspath(__file__), "--bare-serve", str(baud), str(master)]
    child = subprocess.Popen(
        argv, pass_fds=(master,), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True
    )
    os.close(master)
    os.set_blocking(slave, False)
    # Wait until it listens: requests sent before would be answered late, each reply then
    # taken for the next request's (a loaded machine takes seconds to start a process).
    assert child.stdout is not None
    ready, _, _ = select.select([child.stdout], [], [], 60.0)
    if not ready or child.stdout.readline().strip() != "ready":
        os.kill(child.pid, signal.SIGTERM)
        child.wait(10)
        os.close(slave)
        raise RuntimeError("the bare peer's server process did not start")
    request = bytes((1,)) + bytes(PEER_REQUEST - 1)
    write = bytes((2,)) + bytes(PEER_WRITE - 1)
    durations: list[float] = []
    try:
        for k in range(warmup + cycles):
            t0 = time.perf_counter()
            os.write(slave, request)
            got = 0
            # Wait for this request's own reply, however late: the server answers every
            # request once, so a reply given up on would be taken for the next request's and
            # every later cycle would read shorter than the wire allows.
            deadline = t0 + PEER_REPLY_WAIT_S
            while got < PEER_REPLY and time.perf_counter() < deadline:
                select.select([slave], [], [], 0.05)
                with contextlib.suppress(BlockingIOError):
                    got += len(os.read(slave, PEER_REPLY - got))
            if got < PEER_REPLY:
                raise RuntimeError(f"the bare peer's server gave no reply in {PEER_REPLY_WAIT_S} s")
            os.write(slave, write)
            took = time.perf_counter() - t0
            if k >= warmup and took <= PEER_STALL_S:  # a longer one is the host, not the pty
                durations.append(took)
    finally:
        os.kill(child.pid, signal.SIGTERM)
        child.wait(10)
        os.close(slave)
    limit = (PEER_REQUEST + PEER_REPLY + PEER_WRITE) * 10.0 / baud
    median = statistics.median(durations)
    # under half the wire time: impossible for a paced reply, so a reply taken for another's
    out_of_step = sum(1 for d in durations if d < 0.5 * limit)
    return {
        "limit_ms": limit * 1e3,
        "cycle_ms": median * 1e3,
        "ratio": limit / median,
        "out_of_step": float(out_of_step),
    }


def best_of(repeat: int, baud: int, **kwargs: object) -> dict[str, float]:
    """:func:`dynamixel_cycle` ``repeat`` times; the run with the shortest median cycle."""
    runs = [dynamixel_cycle(baud, **kwargs) for _ in range(max(1, repeat))]  # type: ignore[arg-type]
    return min(runs, key=lambda r: r["cycle_ms"])


def _line(name: str, r: dict[str, float], software: dict[str, float] | None) -> str:
    verdict = "ok" if r["ratio"] >= TARGET_RATIO else f"below target {TARGET_RATIO}"
    sw = "" if software is None else f"; unpaced (software only) {software['cycle_ms']:.3f} ms"
    return (
        f"{name:<20} {r['baud'] / 1e6:3.1f} Mbaud: limit {r['limit_ms']:.3f} ms "
        f"({r['limit_hz']:.0f} Hz), cycle {r['cycle_ms']:.3f} ms median (mean "
        f"{r['cycle_mean_ms']:.3f}, p90 {r['cycle_p90_ms']:.3f}) = {r['rate_hz']:.0f} Hz, "
        f"ratio {r['ratio']:.3f} [{verdict}]; driver CPU {r['cpu_us']:.0f} us/cycle; "
        f"retries {r['retries']:.0f}"
        + (f", {r['faults']:.0f} cycles lost to host stalls" if r.get("faults") else "")
        + sw
    )


#: The placements' names in the ``--markdown`` table, in the order of :data:`PLACEMENTS`.
PLACEMENT_NAMES = (
    "pty, own process, other CPU",
    "pty, own process, this CPU",
    "pty, thread of this process",
    "in-process link",
)
#: Columns of the ``--markdown`` Dynamixel table.
MARKDOWN_HEAD = (
    "placement",
    "1 Mbaud cycle",
    "1 Mbaud ratio",
    "4 Mbaud cycle",
    "4 Mbaud ratio",
    "4 Mbaud against the peer",
    "4 Mbaud CPU",
    "unpaced 1 / 4 Mbaud",
    "retries",
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=1000)
    parser.add_argument("--fast-read", action="store_true", help="also with Fast Sync Read")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    parser.add_argument("--no-can", action="store_true", help="skip the MIT CAN half")
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and Markdown tables"
    )
    parser.add_argument("--serve", type=int, metavar="BAUD", help=argparse.SUPPRESS)
    parser.add_argument("--no-pacing", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--same-cpu", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--bare-serve", nargs=2, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.bare_serve is not None:
        return bare_serve(args.bare_serve[1], args.bare_serve[0])
    if args.serve is not None:
        return serve(args.serve, not args.no_pacing, args.same_cpu)
    if args.cycles < 10 or args.repeat < 1:
        parser.error(f"--cycles must be >= 10 and --repeat >= 1 (got {args.cycles}, {args.repeat})")
    first_line = header(None if argv is None else ["bus_cycle.py", *argv])
    say = _quiet if args.markdown else print  # the lines, or none under --markdown
    rows: list[tuple[str, ...]] = []
    say(
        f"README 5 cross-check: 14 x 4-byte sync read + sync write at 1 Mbaud = "
        f"{readme_limit_s(1_000_000) * 1e3:.2f} ms (README: 3.22 ms)"
    )
    say(
        f"bus cycle: {ROBOT}, 14 servos, sync read 126..135 (current, velocity, position) "
        "+ sync write of goal positions, return delay 0"
    )
    with pinned(not args.no_pin) as cpu:
        say("pinned to CPU", cpu if cpu is not None else "(none)")
        peers = {
            baud: min(
                (bare_peer_cycle(baud, args.cycles) for _ in range(max(1, args.repeat))),
                key=lambda r: r["cycle_ms"],
            )
            for baud in (1_000_000, 4_000_000)
        }
        say(
            "peer, this machine's floor: the same bytes and wire-time pacing over a pty between "
            "a bare host and a bare server process on this CPU, no protocol work:"
        )
        for baud, r in peers.items():
            say(
                f"{'bare pty peer':<20} {baud / 1e6:3.1f} Mbaud: limit {r['limit_ms']:.3f} ms, "
                f"cycle {r['cycle_ms']:.3f} ms median, ratio {r['ratio']:.3f}"
            )
        rows.append(
            (
                "bare pty peer (the floor)",
                f"{peers[1_000_000]['cycle_ms']:.3f} ms",
                f"{peers[1_000_000]['ratio']:.3f}",
                f"{peers[4_000_000]['cycle_ms']:.3f} ms",
                f"{peers[4_000_000]['ratio']:.3f}",
                "1",
                "-",
                "-",
                "-",
            )
        )
        for (separate, same_cpu, transport, title), short in zip(
            PLACEMENTS, PLACEMENT_NAMES, strict=True
        ):
            say(title)
            got: dict[tuple[int, bool], tuple[dict[str, float], dict[str, float]]] = {}
            for baud in (1_000_000, 4_000_000):
                for fast in (False, True) if args.fast_read else (False,):
                    kw: dict[str, object] = {
                        "cycles": args.cycles,
                        "fast_read": fast,
                        "separate_process": separate,
                        "same_cpu": same_cpu,
                        "transport": transport,
                    }
                    paced = best_of(args.repeat, baud, **kw)
                    software = best_of(args.repeat, baud, pacing=False, **kw)
                    got[baud, fast] = (paced, software)
                    name = "dynamixel fast read" if fast else "dynamixel sync read"
                    say(_line(name, paced, software))
                    if not fast:
                        say(
                            f"{'':<20} against the bare peer: "
                            f"{paced['ratio'] / peers[baud]['ratio']:.3f}"
                        )
            for fast in (False, True) if args.fast_read else (False,):
                (p1, s1), (p4, s4) = got[1_000_000, fast], got[4_000_000, fast]
                bold = "**" if transport == "link" and not fast else ""
                rows.append(
                    (
                        f"{bold}{short}{' (fast read)' if fast else ''}{bold}",
                        f"{p1['cycle_ms']:.3f} ms",
                        f"{bold}{p1['ratio']:.3f}{bold}",
                        f"{p4['cycle_ms']:.3f} ms",
                        f"{bold}{p4['ratio']:.3f}{bold}",
                        "-" if fast else f"{p4['ratio'] / peers[4_000_000]['ratio']:.3f}",
                        f"{p4['cpu_us']:.0f} µs",
                        f"{s1['cycle_ms']:.3f} / {s4['cycle_ms']:.3f} ms",
                        f"{p1['retries']:.0f} / {p4['retries']:.0f}"
                        + (
                            f" ({p1['faults']:.0f} / {p4['faults']:.0f} cycles lost to stalls)"
                            if p1["faults"] or p4["faults"]
                            else ""
                        ),
                    )
                )
    tables: list[tuple[Sequence[str], Sequence[Sequence[object]]]] = [(MARKDOWN_HEAD, rows)]
    if not args.no_can:
        # the CAN half lives beside this file (bench/bus_cycle_can.py)
        import bus_cycle_can

        say("MIT CAN, 14 actuators at 1 Mbit/s:")
        if args.markdown:
            can = bus_cycle_can.measure(1_000_000, bus_cycle_can.DEFAULT_CYCLES, args.repeat)
            can_rows = [bus_cycle_can.markdown_row(dlc, r, free) for dlc, r, free in can]
            tables.append((bus_cycle_can.MARKDOWN_HEAD, can_rows))
        else:
            bus_cycle_can.main(["--repeat", str(args.repeat)])
    if args.markdown:
        print_markdown(
            first_line,
            tables,
            [
                f"Dynamixel: best of {args.repeat} x {args.cycles} cycles, "
                f"{'pinned to CPU ' + str(cpu) if cpu is not None else 'not pinned'}; "
                "ratio = wire-time limit / median cycle (target >= "
                f"{TARGET_RATIO}); CPU is the driver's per cycle; retries at 1 / 4 Mbaud."
                + (
                    f" MIT CAN: best of {args.repeat} x {bus_cycle_can.DEFAULT_CYCLES} cycles "
                    "at 1 Mbit/s, worst-case stuffing."
                    if not args.no_can
                    else ""
                )
            ],
        )
    return 0


def _quiet(*_args: object, **_kwargs: object) -> None:
    """``print`` under ``--markdown``: the line-by-line report is left out."""


if __name__ == "__main__":
    sys.exit(main())
