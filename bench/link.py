"""Round trips of the link's control traffic between processes over loopback tcp, and a
200 Hz split loop, measured in one run.

Measurements, rows of two tables:

* raw zenoh ping-pong: this process (on the body's side: it listens) publishes a payload of a
  STATE's size as the body publishes it (version 2, 14 joints with the simulator's truth,
  482 B) on the state key; a child process
  (on the brain's side: it connects) answers each with a payload of a COMMAND's size (14
  joints, 148 B) on the command key.  Both open their sessions with
  ``robot_runtime.transport.link`` (secure defaults, REALTIME QoS: real-time priority,
  congestion control DROP, express) and read through its latest-wins ``Mailbox``, so this is
  the floor under any body <-> brain round trip.  Two figures per ping: up to the reply's
  arrival in zenoh's callback (stamped by ``Mailbox.put``) and up to the reader waking from
  ``Mailbox.wait`` (what a control loop sees).  The payloads are bytes of the right size with
  the ping's number in front, not encoded messages: the codec's cost is not in this figure.
  These pings go back to back (each the moment the previous pong came: every thread hot).  A
  third row sends as many again one per control period, as the loop does, so each ping finds
  the threads of both processes asleep: the floor of a 200 Hz loop, for reading (the target
  is against the back-to-back row).

* state -> brain -> command: the real body (``robot-runtime body --backend sim``, scenario
  ``stand``, 200 Hz) and the real brain (``robot-runtime brain --enable``: the paper
  controller behind ``RemoteBody``), each in its own process, the brain connecting to the
  body's free loopback port as in ``sim --split``.  This process is a third zenoh session, a
  client of the body as the brain is, that only subscribes to STATE, COMMAND and the body's
  HEALTH and stamps each arrival on the host's monotonic clock, the one every header stamp
  is on (one host, one clock).  Each COMMAND is matched to the STATE it answers by its
  ``state_seq``.  ``sent`` is a header's stamp (taken as the sender encodes, just before it
  publishes), ``here`` an arrival in this process.  The body itself records no arrival time
  of a COMMAND (it takes its mailbox at its next cycle), so the figure asked for, STATE
  published -> COMMAND received by the body, is bracketed.  Rows, over every matched pair
  after ``--warmup`` ones:

  - ``est.``: STATE sent -> COMMAND sent, plus half of COMMAND sent -> here (it went brain ->
    body -> here: two loopback hops of one small payload, the first of which is the one
    asked for): the estimate compared with the raw ping-pong's "to zenoh callback" (target:
    ratio <= 1.5 at p50);
  - ``lower``: STATE sent -> COMMAND sent: the STATE's leg plus the brain, exact;
  - ``upper``: STATE sent -> COMMAND here: adds the body's forwarding hop to this observer;
  - ``STATE here -> COMMAND here``: arrivals here only; it would equal the round trip if the
    STATE's leg to here were as long as the COMMAND's forwarding hop, but the STATE leg
    is the longer (the body publishes from its busy loop), so it reads low: for reading;
  - ``leg`` and ``legs``: STATE sent -> STATE here, COMMAND sent -> here.

  Not in these rows, printed next to them: the body's own round trip (its HEALTH
  ``rtt_p50_ms``/``rtt_p99_ms``: the start of the body cycle that takes the COMMAND minus
  ``state_stamp``, so it includes waiting for that cycle, about a period: the body reads its
  mailbox once a cycle); the brain's ``response_ms`` (its ``LinkStats``: STATE arrival in the
  brain -> COMMAND published) and its tick compute (``tick_us`` of its trace: reading the
  STATE, the controller, the mirror safety stage, encoding and publishing the COMMAND), which
  say what the ratio is made of.

* split loop (unless ``--no-split``): the same body + brain session, ``--split-seconds``
  (60 s) of brain control at 200 Hz.  The body runs with a command watchdog timeout of
  ``--cmd-timeout-ms`` (1000 ms, not its default 100 ms: see ``CMD_TIMEOUT_MS``); how many
  COMMAND gaps would have tripped the default is printed.  Deadline misses, each as a
  fraction (target < 0.1 %):

  - body cycles late: intervals between consecutive STATEs' stamps (the body stamps each as
    it publishes it, once a cycle) longer than 1.5 periods, of the intervals seen while the
    brain commanded; the body's HEALTH ``overruns`` (cycles that ended past their deadline,
    any lateness) and ``period_p50_ms``/``period_p99_ms`` are printed beside;
  - brain ticks late: the brain's ``LinkStats.deadline_misses`` (COMMANDs published more than
    one period after their STATE arrived in the brain), of its COMMANDs;
  - brain ticks without a fresh STATE: COMMANDs answering a STATE an earlier COMMAND already
    answered (the brain's wait for the next STATE timed out), of the COMMANDs seen;
  - all: the three counts summed, of the body cycles (an upper bound of the cycles with one
    miss or more);
  - not in all, for reading: STATEs (while the brain commanded) that no COMMAND answered: the
    brain took two at once and answered the newer (latest wins), i.e. it was a cycle behind.
  - the peer, measured in the same run for reading: a process of its own that does nothing
    but keep a 200 Hz deadline, paced as the body paces its cycles, beside the body, the
    brain and this observer; its intervals over 1.5 periods are the machine's floor under
    the body's late cycles (descheduling the code cannot prevent).

Issue 13's two targets close the ratio table: the through-brain round trip (``est.``, p50)
over the two legs with no brain between, as the loop meets them (the raw round trip paced one
per period: every thread asleep at each message), plus the brain's measured work on a STATE
(its response, p50: decode, controller, safety stage, encode, publish), target <= 1.2 (the
same over the back-to-back raw round trip and the tick compute alone is printed for
reading); and the body's late cycles over the bare timer's, as ``(late + 1) /
(peer late + 1)`` so that two clean runs read 1.0, target <= 1.1.

The machine is shared and noisy: compare rows measured in one run.  With defaults the whole
bench takes about 90 s.

``--markdown`` prints the header line, the tables (round trips, ratios, deadline misses) and
the lines printed beside them as a list.

Issue 13's impairment table (split runs across network namespaces): ``bench/link_impair.py``.

    .venv/bin/python bench/link.py [--count 2000] [--warmup 200] [--split-seconds 60]
                                   [--no-split] [--markdown]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from benchtable import header, print_markdown
from numpy.typing import NDArray

from robot_runtime.errors import LinkError, MessageError
from robot_runtime.remote.brain_cli import BodyProcess
from robot_runtime.remote.watchdog import WatchdogConfig
from robot_runtime.scenario import load_scenario
from robot_runtime.transport import messages as msg
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import REALTIME, FifoBox, Link, LinkSettings, Mailbox
from robot_runtime.transport.messages import command_size, state_size

JOINTS = 14
STATE_BYTES = state_size(JOINTS, truth=True, version=msg.STATE_WIRE_VERSION)
COMMAND_BYTES = command_size(JOINTS)
#: How long one ping waits for its answer before it is counted lost (s).
PING_TIMEOUT_S = 1.0
#: How long the child may take to open its session and declare its keys (s).
CHILD_START_S = 15.0
#: The brain's start (connect, enable, tare) and end, on top of its control time (s); the
#: body's own ``--duration`` is this much longer than the brain's.
BRAIN_SLACK_S = 30.0
#: The body publishes HEALTH about this often (s).
HEALTH_PERIOD_S = 0.2
#: Target of the through-brain round trip over the raw one, at p50.
TARGET_RATIO_P50 = 1.5
#: A body cycle whose period exceeds this many control periods is a deadline miss.
LATE_FACTOR = 1.5
#: The body's command watchdog timeout in this bench (ms; the body's default is
#: ``DEFAULT_CMD_TIMEOUT_MS``): this host stalls every process for 100 ms or more every few
#: tens of seconds (seen in the raw ping-pong too); a hold there would count as a gap of the
#: brain's control, not a late cycle.  The stalls stay counted as misses, and those the
#: default would have held at too.
CMD_TIMEOUT_MS = 1000.0
#: The body's default command watchdog timeout (ms).
DEFAULT_CMD_TIMEOUT_MS = WatchdogConfig().cmd_timeout_ms
#: Issue 13's targets: body late cycles over the bare timer's (``(late + 1) / (peer late +
#: 1)``, so two clean runs read 1.0), and the through-brain round trip over the two legs as
#: the loop meets them (the raw round trip, paced) plus the brain's response, both at p50.
TARGET_LATE_OVER_PEER = 1.1
TARGET_RTT_OVER_LEGS = 1.2
#: Target of every deadline-miss fraction of the split loop.
TARGET_MISS_FRACTION = 0.001
_PING = struct.Struct("<I")  # the ping's number, first in both payloads


@dataclass(frozen=True, slots=True)
class Row:
    """One line of the table: round trips (s) of one measurement and the pings lost."""

    label: str
    rtt_s: NDArray[np.float64]
    lost: int = 0


def bare_timer(
    seconds: float, period_s: float, stop: threading.Event | None = None
) -> dict[str, float]:
    """A loop that does nothing but keep a ``period_s`` deadline for ``seconds`` (s), paced
    as the body node paces its cycles (deadline += period, a wait for the rest, a late
    deadline moved on): its intervals between cycle starts, and how many exceed
    :data:`LATE_FACTOR` periods.  Run as a process of its own beside the body and the
    brain, it is the machine's floor under the body's late cycles.  ``stop`` ends it early
    (the figures so far are returned)."""
    stop = stop or threading.Event()
    late = n = 0
    longest = 0.0
    deadline = last = time.perf_counter()
    end = last + seconds
    while True:
        deadline += period_s
        now = time.perf_counter()
        if now >= end or stop.is_set():
            break
        if now < deadline:
            stop.wait(deadline - now)
            now = time.perf_counter()
        elif now > deadline + period_s:
            deadline = now
        gap = now - last
        last = now
        n += 1
        longest = max(longest, gap)
        if gap > LATE_FACTOR * period_s:
            late += 1
    return {"intervals": float(n), "late": float(late), "longest_ms": longest * 1e3}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------ raw zenoh ping-pong


def _echo(endpoint: str, prefix: str) -> None:
    """The child of the ping-pong: answer every STATE-sized ping with a COMMAND-sized pong of
    the same number, until SIGTERM."""
    stop = False

    def on_term(_signum: int, _frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    keys = Keys(prefix)
    with Link(LinkSettings(connect=(endpoint,)), keys, "brain") as link:
        pings = Mailbox()
        link.subscribe(keys.state, pings)
        pub = link.publisher(keys.command, REALTIME)
        pong = bytearray(COMMAND_BYTES)
        print("ready", flush=True)
        while not stop:
            item = pings.wait(0.1)
            if item is None:
                continue
            pong[: _PING.size] = item[0][: _PING.size]
            pub.put(bytes(pong))
    # The session is closed; skip the interpreter's teardown, during which zenoh's own threads
    # sometimes abort the process ("FATAL: exception not rethrown", SIGABRT).
    sys.stdout.flush()
    os._exit(0)


def _start_child(endpoint: str, prefix: str) -> subprocess.Popen[str]:
    child = subprocess.Popen(
        [sys.executable, __file__, "--echo", endpoint, "--prefix", prefix],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout is not None
    ready, _, _ = select.select([child.stdout], [], [], CHILD_START_S)
    line = child.stdout.readline() if ready else ""
    if line.strip() != "ready":
        _stop_child(child)
        raise SystemExit(f"bench/link.py: the echo child did not start (said {line!r})")
    return child


def _stop_child(child: subprocess.Popen[str]) -> None:
    """End the child by its pid: SIGTERM (it closes its session), SIGKILL if it hangs."""
    if child.poll() is None:
        os.kill(child.pid, signal.SIGTERM)
        try:
            rc = child.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            os.kill(child.pid, signal.SIGKILL)
            rc = child.wait()
        if rc != 0:
            print(f"bench/link.py: the echo child ended with {rc}", file=sys.stderr)


def raw_ping_pong(count: int, warmup: int, period_s: float) -> list[Row]:
    """``count`` STATE-sized -> COMMAND-sized round trips with a child process after
    ``warmup`` unrecorded ones, back to back, then as many again one per ``period_s`` (s);
    rows: to zenoh's callback, to the reader waking (back to back), to the callback
    (paced)."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    keys = Keys(f"bench/link/{os.getpid()}")
    with Link(LinkSettings(listen=(endpoint,)), keys, "body") as link:
        pongs = Mailbox()
        link.subscribe(keys.command, pongs)
        pub = link.publisher(keys.state, REALTIME)
        child = _start_child(endpoint, keys.prefix)
        try:
            ping = bytearray(STATE_BYTES)
            seq = 0

            def round_trip() -> tuple[float, float] | None:
                """(to the callback, to the wake) of one ping (s), None if lost."""
                nonlocal seq
                seq += 1
                _PING.pack_into(ping, 0, seq)
                payload = bytes(ping)
                t0 = time.monotonic()
                pub.put(payload)
                deadline = t0 + PING_TIMEOUT_S
                while (left := deadline - time.monotonic()) > 0:
                    item = pongs.wait(left)
                    woke = time.monotonic()
                    if item is not None and _PING.unpack_from(item[0])[0] == seq:
                        return item[1] - t0, woke - t0
                return None  # an older pong, or none: this ping is lost

            def measure(pace_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
                """``warmup`` then ``count`` pings, one per ``pace_s`` (0: back to back)."""
                to_callback, to_wake = np.empty(count), np.empty(count)
                got = 0
                next_t = time.monotonic()
                for i in range(warmup + count):
                    if pace_s > 0.0:
                        next_t += pace_s
                        if (left := next_t - time.monotonic()) > 0:
                            time.sleep(left)
                    rtt = round_trip()
                    if rtt is not None and i >= warmup:
                        to_callback[got], to_wake[got] = rtt
                        got += 1
                return to_callback[:got], to_wake[:got]

            # the child's subscription reaches this session some time after it says ready
            t_first = time.monotonic() + CHILD_START_S
            while round_trip() is None:
                if time.monotonic() > t_first:
                    raise SystemExit("bench/link.py: no pong from the echo child")
            to_callback, to_wake = measure(0.0)
            paced, _paced_wake = measure(period_s)
        finally:
            _stop_child(child)
    what = f"raw zenoh {STATE_BYTES} B -> {COMMAND_BYTES} B"
    return [
        Row(f"{what}: to zenoh callback", to_callback, count - to_callback.size),
        Row(f"{what}: to reader woken", to_wake, count - to_wake.size),
        Row(f"raw, one per {period_s * 1e3:g} ms: to zenoh callback", paced, count - paced.size),
    ]


# --------------------------------------------------------------- through the real brain


@dataclass(frozen=True, slots=True)
class BrainRun:
    """One body + brain session: what the observer received (payload, arrival s), the
    brain's ``summary.json`` and tick times (us), the processes' exit statuses."""

    period_s: float
    states: list[tuple[bytes, float]]
    commands: list[tuple[bytes, float]]
    health: list[tuple[bytes, float]]
    brain_summary: dict[str, Any]
    tick_us: NDArray[np.float64]
    brain_status: int | None
    brain_words: str
    brain_cpu_s: float
    body_cpu_s: float
    timer: dict[str, float]


def _stop_proc(proc: subprocess.Popen[bytes], what: str) -> int | None:
    """End ``proc`` by its pid if it still runs: SIGTERM, SIGKILL if it hangs; its status."""
    if proc.poll() is None:
        print(f"bench/link.py: stopping the {what} (pid {proc.pid})", file=sys.stderr)
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode


def _children_cpu_s() -> float:
    """CPU time (user + system, s) of the child processes ended and waited for so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run_brain_process(argv: list[str], timeout_s: float) -> tuple[int | None, str]:
    """Run the brain's command line to its end (at most ``timeout_s``); its exit status and
    the last words of its stderr."""
    with tempfile.TemporaryFile() as err:
        brain = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err
        )
        try:
            brain.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pass
        finally:
            status = _stop_proc(brain, "brain process")
        err.seek(0)
        words = err.read().decode("utf-8", "replace").strip()[-2000:]
    return status, words


def run_body_and_brain(scenario: str, duration_s: float, cmd_timeout_ms: float) -> BrainRun:
    """The body (``robot-runtime body --backend sim``) and the brain (``robot-runtime brain
    --enable``), each in its own process over loopback tcp, the brain controlling for
    ``duration_s`` (s) of ``scenario``; this process observes (see the module docstring)."""
    sc = load_scenario(scenario)
    rate = sc.control_rate_hz
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    keys = Keys(f"bench/link/{os.getpid()}/split")
    capacity = int(rate * (duration_s + BRAIN_SLACK_S)) + 1024
    states, commands, health = FifoBox(capacity), FifoBox(capacity), FifoBox(capacity)
    status: int | None = None
    words = ""
    cpu0 = cpu1 = math.nan
    timer_figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench-link-") as out:
        body_argv = [
            sys.executable, "-m", "robot_runtime", "body",
            "--robot", sc.robot, "--backend", "sim", "--scenario", scenario,
            "--listen", endpoint, "--prefix", keys.prefix, "--rate", repr(rate),
            "--duration", repr(duration_s + 2 * BRAIN_SLACK_S),
            "--cmd-timeout-ms", repr(cmd_timeout_ms),
        ]  # fmt: skip
        body = BodyProcess(body_argv)
        try:
            try:
                where = str(body.wait_ready().get("endpoint") or endpoint)
            except LinkError as exc:
                raise SystemExit(f"bench/link.py: the body did not start: {exc}") from None
            with Link(LinkSettings(connect=(where,)), keys, "dashboard") as observer:
                observer.subscribe(keys.state, states)
                observer.subscribe(keys.command, commands)
                observer.subscribe(keys.health("body"), health)
                brain_argv = [
                    sys.executable, "-m", "robot_runtime", "brain",
                    "--connect", where, "--robot", sc.robot, "--prefix", keys.prefix,
                    "--scenario", scenario, "--duration", repr(duration_s),
                    "--enable", "--out", out, "--no-plots", "--quiet",
                ]  # fmt: skip
                timer = subprocess.Popen(
                    [sys.executable, os.path.abspath(__file__), "--timer", repr(duration_s),
                     "--period", repr(1.0 / rate)],
                    stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True,
                )  # fmt: skip
                cpu0 = _children_cpu_s()
                status, words = _run_brain_process(brain_argv, duration_s + BRAIN_SLACK_S)
                if timer.poll() is None:
                    os.kill(timer.pid, signal.SIGTERM)  # the brain ended: so does the peer
                try:
                    timer_out, _ = timer.communicate(timeout=BRAIN_SLACK_S)
                    timer_figures = json.loads(timer_out)
                except (subprocess.TimeoutExpired, ValueError):
                    _stop_proc(timer, "timer process")  # type: ignore[arg-type]
                    timer_figures = {}
                cpu1 = _children_cpu_s()
                time.sleep(2 * HEALTH_PERIOD_S)  # one more HEALTH of the body
        finally:
            rc = body.stop()
            cpu2 = _children_cpu_s()
            if rc not in (0, None):
                print(f"bench/link.py: the body ended with {rc}: {body.stderr_text()}")
        path = Path(out)
        summary: dict[str, Any] = {}
        if (path / "summary.json").is_file():
            summary = json.loads((path / "summary.json").read_text())
        tick_us = np.empty(0)
        if (path / "trace.npz").is_file():
            with np.load(path / "trace.npz") as trace:
                tick_us = np.asarray(trace["tick_us"], dtype=np.float64)
    return BrainRun(
        1.0 / rate,
        states.drain(),
        commands.drain(),
        health.drain(),
        summary,
        tick_us[np.isfinite(tick_us)],
        status,
        words,
        cpu1 - cpu0,
        cpu2 - cpu1,
        timer_figures,
    )


@dataclass(frozen=True, slots=True)
class Miss:
    """One line of the deadline-miss table: ``count`` misses of ``of``."""

    label: str
    count: int
    of: int

    @property
    def fraction(self) -> float:
        return self.count / self.of if self.of else math.nan


@dataclass(frozen=True, slots=True)
class BrainFigures:
    """The round trips (rows), the split loop's misses and what is printed beside them."""

    rows: list[Row]
    misses: list[Miss]
    notes: list[str]
    body_rtt_ms: tuple[float, float]
    response_ms: tuple[float, float]
    tick_ms: tuple[float, float]
    commanded_s: float
    #: the body's late cycles and the bare timer's (issue 13's ratio), also among ``misses``
    late_vs_peer: tuple[Miss, Miss]


def _ms_pair(d: object) -> tuple[float, float]:
    """(p50, p99) of a summary's ``{"p50": .., "p99": ..}`` (NaN: missing)."""
    if not isinstance(d, dict):
        return math.nan, math.nan
    p50, p99 = d.get("p50"), d.get("p99")
    return (
        float(p50) if isinstance(p50, int | float) else math.nan,
        float(p99) if isinstance(p99, int | float) else math.nan,
    )


def analyse(run: BrainRun, warmup: int) -> BrainFigures:
    """Match each COMMAND to its STATE, and count the split loop's misses (module
    docstring)."""
    period = run.period_s
    state_at: dict[int, tuple[float, float]] = {}  # seq -> (stamp, arrival here)
    state_list: list[tuple[int, float, float]] = []
    for payload, arrival in run.states:
        h = msg.peek_header(payload)
        state_at[h.seq] = (h.stamp, arrival)
        state_list.append((h.seq, h.stamp, arrival))
    est, lower, upper, observed, state_leg, command_legs = [], [], [], [], [], []
    answered: set[int] = set()
    stale = unmatched = bad = 0
    cmd_arrivals: list[float] = []
    for payload, arrival in run.commands:
        try:
            h, cmd = msg.decode_command(payload, JOINTS)
        except MessageError:
            bad += 1
            continue
        cmd_arrivals.append(arrival)
        if cmd.state_seq in answered:
            stale += 1
            continue
        answered.add(cmd.state_seq)
        got = state_at.get(cmd.state_seq)
        if got is None or got[0] != cmd.state_stamp:
            unmatched += 1
            continue
        s_stamp, s_arrival = got
        lower.append(h.stamp - s_stamp)
        command_legs.append(arrival - h.stamp)
        est.append(h.stamp - s_stamp + 0.5 * (arrival - h.stamp))
        upper.append(arrival - s_stamp)
        observed.append(arrival - s_arrival)
        state_leg.append(s_arrival - s_stamp)
    n_commands = len(cmd_arrivals)
    gaps_here = np.diff(np.array(cmd_arrivals)) if len(cmd_arrivals) > 1 else np.empty(0)
    would_hold = int(np.count_nonzero(gaps_here * 1e3 > DEFAULT_CMD_TIMEOUT_MS))
    w = warmup
    rows = [
        Row("brain: STATE sent -> COMMAND at body (est.)", np.array(est[w:]), unmatched),
        Row("brain: STATE sent -> COMMAND sent (lower)", np.array(lower[w:]), unmatched),
        Row("brain: STATE sent -> COMMAND here (upper)", np.array(upper[w:]), unmatched),
        Row("brain: STATE here -> COMMAND here", np.array(observed[w:]), unmatched),
        Row("leg: STATE sent -> STATE here", np.array(state_leg[w:]), unmatched),
        Row("legs: COMMAND sent -> here (2 hops)", np.array(command_legs[w:]), unmatched),
    ]
    t0 = min(cmd_arrivals) if cmd_arrivals else math.nan
    t1 = max(cmd_arrivals) if cmd_arrivals else math.nan
    # body cycles while the brain commanded: intervals between consecutive STATE stamps
    intervals: list[float] = []
    lost_here = 0
    prev: tuple[int, float] | None = None
    for seq, stamp, arrival in state_list:
        if not t0 <= arrival <= t1:
            prev = None
            continue
        if prev is not None:
            step = (seq - prev[0]) & 0xFFFFFFFF
            if step == 1:
                intervals.append(stamp - prev[1])
            elif step > 1:
                lost_here += step - 1
        prev = (seq, stamp)
    seqs_in = [seq for seq, _s, arrival in state_list if t0 <= arrival <= t1]
    unanswered = sum(1 for seq in seqs_in if seq not in answered)
    late = int(np.count_nonzero(np.array(intervals) > LATE_FACTOR * period))
    # the body's HEALTH at the start and the end of the brain's control
    hs: list[tuple[float, dict[str, float]]] = []
    for payload, arrival in run.health:
        try:
            hs.append((arrival, msg.decode_health(payload)[3]))
        except MessageError:
            bad += 1
    before = [v for a, v in hs if a <= t0] or [v for _a, v in hs[:1]]
    during = [v for a, v in hs if a <= t1 + HEALTH_PERIOD_S] or [v for _a, v in hs[-1:]]
    overruns = cycles = body_cycles = 0
    body_rtt = period_ms = (math.nan, math.nan)
    if before and during:
        h0, h1 = before[-1], during[-1]
        body_cycles = int(hs[-1][1]["cycles"])
        cycles = int(h1["cycles"] - h0["cycles"])
        overruns = int(h1["overruns"] - h0["overruns"])
        body_rtt = (h1["rtt_p50_ms"], h1["rtt_p99_ms"])
        period_ms = (h1["period_p50_ms"], h1["period_p99_ms"])
    link = run.brain_summary.get("link", {})
    brain_commands = int(link.get("commands", 0))
    brain_late = int(link.get("deadline_misses", 0))
    gaps = link.get("state_gaps", {})
    n_cycles = len(intervals)
    misses = [
        Miss(f"body cycles > {LATE_FACTOR:g} x period (STATE stamps)", late, n_cycles),
        Miss("body overruns (its HEALTH: cycle ended past deadline)", overruns, cycles),
        Miss("brain ticks late (LinkStats deadline_misses)", brain_late, brain_commands),
        Miss("brain ticks without a fresh STATE (same state_seq)", stale, n_commands),
        Miss("all: body late + brain late + brain no fresh STATE", late + brain_late + stale,
             n_cycles),
        Miss("(not in all) STATEs no COMMAND answered", unanswered, len(seqs_in)),
        Miss(f"(peer, same run) bare timer process: cycles > {LATE_FACTOR:g} x period",
             int(run.timer.get("late", 0)), int(run.timer.get("intervals", 0))),
    ]  # fmt: skip
    tick = run.tick_us
    tick_ms = (
        (float(np.percentile(tick, 50)) * 1e-3, float(np.percentile(tick, 99)) * 1e-3)
        if tick.size
        else (math.nan, math.nan)
    )
    ended = (
        f"brain ended early (exit {run.brain_status}): {run.brain_words}"
        if run.brain_status != 0
        else f"brain ran its {tick.size} ticks"
    )
    notes = [
        ended,
        f"brain: status {run.brain_summary.get('status', 'n/a')}, exit {run.brain_status}, "
        f"{brain_commands} COMMANDs ({n_commands} seen here), {tick.size} control ticks; "
        f"STATEs it missed {gaps.get('states_missed', 'n/a') if isinstance(gaps, dict) else 'n/a'}"
        f", max STATE interval "
        f"{_fmt(gaps.get('max_interval_ms') if isinstance(gaps, dict) else None)} ms; "
        f"bad payloads {link.get('rx_bad', 'n/a')}",
        f"CPU: body {_fmt(run.body_cpu_s / body_cycles * 1e3 if body_cycles else math.nan)} "
        f"ms per cycle ({_fmt(run.body_cpu_s, 1)} s for {body_cycles} cycles), brain "
        f"{_fmt(run.brain_cpu_s / brain_commands * 1e3 if brain_commands else math.nan)} ms per "
        f"COMMAND ({_fmt(run.brain_cpu_s, 1)} s with its start-up); {os.cpu_count()} CPUs",
        f"body: period p50 {_fmt(period_ms[0])} ms, p99 {_fmt(period_ms[1])} ms (its HEALTH, "
        f"last 1024 cycles); {cycles} cycles, {overruns} overruns while commanded",
        f"COMMAND gaps here over the body's default watchdog timeout "
        f"({DEFAULT_CMD_TIMEOUT_MS:g} ms: it would have held the robot and ended the loop): "
        f"{would_hold}; longest {_fmt(gaps_here.max() * 1e3 if gaps_here.size else math.nan, 1)} "
        f"ms",
        f"peer (bare timer process, same run): {int(run.timer.get('late', 0))} of "
        f"{int(run.timer.get('intervals', 0))} intervals late, longest "
        f"{_fmt(run.timer.get('longest_ms'), 1)} ms",
        f"here: {len(run.states)} STATEs, {lost_here} missing while commanded; "
        f"COMMANDs unmatched {unmatched}, bad payloads {bad}",
    ]
    return BrainFigures(
        rows,
        misses,
        notes,
        body_rtt,
        _ms_pair(link.get("response_ms")),
        tick_ms,
        t1 - t0 if cmd_arrivals else 0.0,
        (misses[0], misses[-1]),
    )


def _fmt(v: object, nd: int = 3) -> str:
    return f"{v:.{nd}f}" if isinstance(v, int | float) and math.isfinite(v) else "n/a"


# ---------------------------------------------------------------------------------- table


ROUND_TRIP_HEAD = ("round trip", "n", "lost", "p50 ms", "p99 ms", "max ms", "p99/period")


def round_trip_rows(rows: list[Row], period_s: float) -> list[tuple[str, ...]]:
    """p50/p99/max of each row (ms), and p99 as a fraction of the control period."""
    out: list[tuple[str, ...]] = []
    for r in rows:
        if r.rtt_s.size == 0:
            out.append((r.label, "0", f"{r.lost}", "-", "-", "-", "-"))
            continue
        ms = r.rtt_s * 1e3
        p50, p99 = np.percentile(ms, [50, 99])
        out.append(
            (
                r.label,
                f"{ms.size}",
                f"{r.lost}",
                f"{p50:.3f}",
                f"{p99:.3f}",
                f"{ms.max():.3f}",
                f"{p99 / (period_s * 1e3):.1%}",
            )
        )
    return out


def print_table(rows: list[Row], period_s: float) -> None:
    """p50/p99/max of each row (ms), and p99 as a fraction of the control period."""
    width = max(len(r.label) for r in rows) + 2
    print(
        f"{'round trip':<{width}}{'n':>7}{'lost':>6}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}"
        f"{'p99/period':>12}"
    )
    for label, n, lost, p50, p99, mx, frac in round_trip_rows(rows, period_s):
        if n == "0":
            print(f"{label:<{width}}{n:>7}{lost:>6}")
            continue
        print(f"{label:<{width}}{n:>7}{lost:>6}{p50:>9}{p99:>9}{mx:>9}{frac:>12}")


def _p(row: Row, q: float) -> float:
    return float(np.percentile(row.rtt_s, q)) * 1e3 if row.rtt_s.size else math.nan


RATIO_HEAD = ("ratio through brain / raw (to callback), same run", "value", "target")


def ratio_figures(
    raw: Row, paced: Row, fig: BrainFigures
) -> tuple[list[str], list[tuple[str, str, str]]]:
    """What the through-brain round trip is made of (lines), and its ratios to the raw one
    (rows of label, value, target)."""
    est, lower, upper = fig.rows[0], fig.rows[1], fig.rows[2]
    state_leg, command_legs = fig.rows[4], fig.rows[5]
    r50, r99 = _p(raw, 50), _p(raw, 99)
    resp = fig.response_ms[0]
    lines = [
        f"body's own round trip (its HEALTH, last 1024 COMMANDs: start of the cycle that takes "
        f"the COMMAND - state_stamp, with the wait for that cycle): p50 "
        f"{_fmt(fig.body_rtt_ms[0])} ms, p99 {_fmt(fig.body_rtt_ms[1])} ms",
        f"brain: STATE arrival -> COMMAND published (LinkStats response_ms) p50 "
        f"{_fmt(fig.response_ms[0])} ms, p99 {_fmt(fig.response_ms[1])} ms; of which tick "
        f"compute (read, controller, safety stage, encode, publish: tick_us) p50 "
        f"{_fmt(fig.tick_ms[0])} ms, p99 {_fmt(fig.tick_ms[1])} ms",
        f"p50s, ms: raw round trip {_fmt(r50)} (one-way ~{_fmt(r50 / 2)}; paced like the loop "
        f"{_fmt(_p(paced, 50))}); through brain "
        f"{_fmt(_p(est, 50))} ~ STATE leg {_fmt(_p(state_leg, 50))} + brain response "
        f"{_fmt(resp)} (tick compute {_fmt(fig.tick_ms[0])}, wake-up and decode "
        f"{_fmt(resp - fig.tick_ms[0])}) + COMMAND leg ~{_fmt(_p(command_legs, 50) / 2)}",
    ]
    rows: list[tuple[str, str, str]] = []
    for label, row in (("est.", est), ("lower", lower), ("upper", upper)):
        ratio50 = _p(row, 50) / r50
        ok = "OK" if ratio50 <= TARGET_RATIO_P50 else "MISSED"
        target = f"<= {TARGET_RATIO_P50:g}  {ok}" if row is est else "(bound)"
        rows.append((f"p50 {label}", _fmt(ratio50, 2), target))
    rows.append(("p99 est.", _fmt(_p(est, 99) / r99, 2), "(none)"))
    for q in (50, 99):
        ratio = _p(est, q) / _p(paced, q)
        rows.append((f"p{q} est. / raw paced like the loop", _fmt(ratio, 2), "(reading)"))
    legs = (_p(est, 50) - resp) / r50
    rows.append(("p50 est. without the brain response (legs only)", _fmt(legs, 2), "(reading)"))
    # issue 13: the round trip through the brain over its parts measured apart: the two legs
    # as the loop meets them (raw, paced: both processes' threads asleep at each message) and
    # the brain's own work on a STATE (its response: decode, controller, safety, encode,
    # publish); the hot back-to-back legs and the tick compute alone, for reading
    paced50 = _p(paced, 50)
    ratio = _p(est, 50) / (paced50 + resp)
    ok = "OK" if ratio <= TARGET_RTT_OVER_LEGS else "MISSED"
    rows.append(
        (f"p50 est. / (raw paced {_fmt(paced50)} + brain response {_fmt(resp)} ms)",
         _fmt(ratio, 2), f"<= {TARGET_RTT_OVER_LEGS:g}  {ok}")
    )  # fmt: skip
    hot = _p(est, 50) / (r50 + fig.tick_ms[0])
    rows.append(
        (f"p50 est. / (raw back to back {_fmt(r50)} + tick compute {_fmt(fig.tick_ms[0])} ms)",
         _fmt(hot, 2), "(reading)")
    )  # fmt: skip
    body_late, peer_late = fig.late_vs_peer
    late, peer = body_late.count, peer_late.count
    if body_late.of and peer_late.of:
        ratio = (late + 1) / (peer + 1)
        ok = "OK" if ratio <= TARGET_LATE_OVER_PEER else "MISSED"
        rows.append(
            (f"body late cycles / bare timer's, (late + 1) / (peer + 1): ({late} + 1) / "
             f"({peer} + 1)", _fmt(ratio, 2), f"<= {TARGET_LATE_OVER_PEER:g}  {ok}")
        )  # fmt: skip
    return lines, rows


def print_ratios(raw: Row, paced: Row, fig: BrainFigures) -> None:
    """What the through-brain round trip is made of, and its ratios to the raw one."""
    lines, rows = ratio_figures(raw, paced, fig)
    for line in lines:
        print(line)
    print(f"{RATIO_HEAD[0]:<56}{'value':>8}  target")
    for label, value, target in rows:
        print(f"{'  ' + label:<56}{value:>8}  {target}")


MISS_HEAD = ("deadline misses", "count", "of", "fraction", "target")


def miss_rows(fig: BrainFigures) -> list[tuple[str, ...]]:
    """The split loop's deadline misses, each against the target."""
    out: list[tuple[str, ...]] = []
    for m in fig.misses:
        ok = "OK" if m.fraction < TARGET_MISS_FRACTION else "MISSED"
        frac = f"{m.fraction:.3%}" if m.of else "n/a"
        out.append((m.label, f"{m.count}", f"{m.of}", frac, f"< {TARGET_MISS_FRACTION:.1%}  {ok}"))
    return out


def misses_title(fig: BrainFigures, seconds: float) -> str:
    return (
        f"split loop, body + brain over loopback, {fig.commanded_s:.1f} s commanded "
        f"(--split-seconds {seconds:g}); a miss as defined in the docstring"
    )


def print_misses(fig: BrainFigures, seconds: float) -> None:
    """The split loop's deadline misses, each against the target."""
    print(misses_title(fig, seconds))
    width = max(len(m.label) for m in fig.misses) + 2
    print(f"{'deadline misses':<{width}}{'count':>7}{'of':>8}{'fraction':>10}  target")
    for label, count, of, frac, target in miss_rows(fig):
        print(f"{label:<{width}}{count:>7}{of:>8}{frac:>10}  {target}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--count", type=int, default=2000, help="raw round trips measured (each way of pacing)"
    )
    parser.add_argument(
        "--warmup", type=int, default=200, help="round trips not measured (raw and brain)"
    )
    parser.add_argument(
        "--split-seconds",
        type=float,
        default=60.0,
        help="brain control time of the body + brain session (s)",
    )
    parser.add_argument(
        "--no-split",
        action="store_true",
        help="no split-loop table; the body + brain session lasts (warmup + count) periods",
    )
    parser.add_argument(
        "--cmd-timeout-ms",
        type=float,
        default=CMD_TIMEOUT_MS,
        help=f"the body's command watchdog timeout (default {CMD_TIMEOUT_MS:g}; the body's own "
        f"default {DEFAULT_CMD_TIMEOUT_MS:g} ends the loop at this host's ~100 ms stalls)",
    )
    parser.add_argument("--scenario", default="stand", help="the body's and brain's scenario")
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and Markdown tables"
    )
    parser.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)  # the child
    parser.add_argument("--prefix", help=argparse.SUPPRESS)
    parser.add_argument("--timer", type=float, help=argparse.SUPPRESS)  # the peer child
    parser.add_argument("--period", type=float, default=0.005, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo is not None:
        _echo(args.echo, args.prefix)
        return
    if args.timer is not None:
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        print(json.dumps(bare_timer(args.timer, args.period, stop)))
        return
    if args.count < 1 or args.warmup < 0 or not args.split_seconds > 0:
        parser.error("--count must be >= 1, --warmup >= 0, --split-seconds > 0")
    first_line = header()
    period_s = load_scenario(args.scenario).control_dt_s
    t0 = time.perf_counter()
    rows: list[Row] = []
    rows += raw_ping_pong(args.count, args.warmup, period_s)
    needed = (args.warmup + args.count) * period_s + 1.0
    seconds = needed if args.no_split else max(args.split_seconds, needed)
    run = run_body_and_brain(args.scenario, seconds, args.cmd_timeout_ms)
    fig = analyse(run, args.warmup)
    rows += fig.rows
    title = (
        f"link round trips over loopback tcp; raw: 2 processes, {args.warmup} warm-up then "
        f"{args.count}; through brain: body, brain, observer processes, {seconds:g} s at "
        f"{1 / period_s:g} Hz, body watchdog {args.cmd_timeout_ms:g} ms, {args.warmup} warm-up "
        f"pairs dropped; control period "
        f"{period_s * 1e3:g} ms (scenario {args.scenario})"
    )
    if args.markdown:
        lines, ratios = ratio_figures(rows[0], rows[2], fig)
        tables: list[tuple[Sequence[str], Sequence[Sequence[object]]]] = [
            (ROUND_TRIP_HEAD, round_trip_rows(rows, period_s)),
            (RATIO_HEAD, ratios),
        ]
        notes = [title, *lines, *fig.notes]
        if not args.no_split:
            tables.append((MISS_HEAD, miss_rows(fig)))
            notes.append(misses_title(fig, args.split_seconds))
        notes.append(f"wall time {time.perf_counter() - t0:.1f} s")
        print_markdown(first_line, tables, [f"- {n}" for n in notes])
        return
    print(title)
    print_table(rows, period_s)
    print_ratios(rows[0], rows[2], fig)
    for note in fig.notes:
        print(note)
    if not args.no_split:
        print_misses(fig, args.split_seconds)
    print(f"wall time {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
