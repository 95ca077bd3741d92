"""The remote brain over an impaired link: issue 13's acceptance table, measured.

Each row is a ``push_forward`` split run across network namespaces (``tests/netlab``, the
``Netlab`` fixture, ``docs/netlab.md``): ``robot-runtime body --backend sim`` in the body's
namespace, ``robot-runtime brain --enable`` in the brain's, the user-space bridge between them
impaired as the row says.  Rows (the issue's "required" column in brackets):

* ``loss2_jitter``: 2 % random loss and 20 +- 10 ms each way, from the start [0 holds,
  0 e-stops, steps within 1 of the in-process run, real-time factor >= 0.95];
* ``loss10``: 10 % random loss each way [0 torque-offs (nor e-stops); holds allowed, each
  resumed by itself];
* ``outage300x3``: three 300 ms outages of every frame, spread over the control time [hold,
  then resumed by itself each time; no torque-off];
* ``outage2s``: one 2 s outage in the middle of the control time [hold, then the relax step at
  ``relax_after_ms`` (1000 ms by default, body time), still standing; nothing driven again
  (no ``enabled``, ``hold_resumed`` or ``rearmed`` after the relax); no torque-off];
* ``sigstop10``: the body SIGSTOPped for 1 s, ten times, spread over the control time
  [0 latched e-stops].  A brain that ends its run on a stop (it may see the body's presence
  token go: the lease is 1 s) is replaced by a fresh one before the next stop, so every stop
  meets a driving brain; ``brains`` says how many ran.  The body runs at least 1 s between
  two stops and after a replacement drives (stops never merge into a longer one), so with
  replaced brains the stops go on past the control time.

Two diagnostic rows, only when named in ``--rows``: ``loss2`` (the first row's 2 % loss alone)
and ``jitter20`` (its 20 +- 10 ms alone), with the first row's requirement, to tell which of
the two a link that misses it cannot carry.

Figures per run: from the body's ``--events`` JSON lines (``robot_runtime/remote/watchdog.py``
and the body node): holds (entries into mode ``hold``: ``watchdog_hold``, ``brain_lost``...),
``hold_resumed``, ``relaxed``, ``torque_off_timeout``, ``estop``, ``fell``, ``rate_low``;
counted over the whole session, the brain's closing ``disable`` included (a closing call the
body drops as late shows as a ``brain_lost`` hold and its relax); a ``fell`` after the torque
went off (the closing disable, an e-stop) is listed, not counted.  From the brain's
``summary.json``: ``step_count``, the real-time factor (its ``realtime_factor``: the
brain's control time over the loop's ``wall_s``; the body's own clock always keeps real time,
so its span would hide a brain that falls behind) and the round trip p50
(``link.rtt_ms.p50``).  The reference step count is the in-process run of the same scenario
and duration (``robot-runtime sim --scenario push_forward --duration S``), run once.

Each seed is one lab (the bridge's loss and jitter draws and the outage times depend on it);
the rows of a seed run one after another in it, the bridge reset between them, each body on its
own port.  ``--secure`` runs the rows with the secure set instead (``tls/`` with mutual TLS,
its QUIC datagram companion, the access list; certificates written per run with
``robot_runtime.transport.certs.write_secure_set``).  Printed: one row per condition,
aggregated over seeds (counts summed; steps and real-time factor min/median; round trip
median of the runs' p50) and how many runs met the requirement; ``--markdown`` through
``bench/benchtable.py``.  Run as root (namespaces); the lab removes all it made (``--keep
DIR`` keeps each run's body events, brain outputs and every process's log for reading).  A run
takes about the control time plus 5-10 s on the shared 2-core machine (more for ``sigstop10``
when brains are replaced): 5 rows x 5 seeds x 60 s is about 30-35 minutes.

    .venv/bin/python bench/link_impair.py [--seconds 60] [--seeds 5] [--rows all|NAME,...]
                                          [--secure] [--markdown] [--keep DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from benchtable import header, print_markdown, table

sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # the repository: tests.netlab

from robot_runtime.remote.watchdog import TORQUE_OFF_MODES
from robot_runtime.transport import certs
from tests.netlab import Netlab, NetlabError, Proc, root_problem

SCENARIO = "push_forward"
#: the body's first port; row k of a seed listens on BASE_PORT + k
BASE_PORT = 7447
#: the body's default ``--relax-after-ms`` (the relax step's time after the hold, ms)
RELAX_AFTER_MS = 1000.0
#: how far the relax may come from ``RELAX_AFTER_MS`` (ms of body time): a few cycles
RELAX_TOLERANCE_MS = 50.0
#: a body or brain start (zenoh session, MuJoCo model, enable and tare) may take this (s)
START_TIMEOUT_S = 30.0
#: the brain's run may end this long after its control time (s) before it is stopped
END_SLACK_S = 40.0
#: after the brain's end, the body is watched this long (s) before it is stopped
WATCH_AFTER_S = 1.5
#: a brain started in place of one that ended on a stop controls at least this long (s)
MIN_CONTROL_S = 5.0
#: between two stops of the body (and after a replaced brain drives) the body runs this (s)
MIN_RUN_S = 1.0
#: events of a body driven by a brain again
DRIVEN_EVENTS = ("enabled", "hold_resumed", "rearmed")


@dataclass(frozen=True, slots=True)
class Condition:
    """One row of the acceptance table.

    Attributes:
        name: the ``--rows`` name.
        label: the issue's wording of the link.
        required: the issue's requirement, in words.
        loss: random loss each way (0..1), from the start.
        delay_ms: delay each way (ms); ``jitter_ms`` a uniform +- on it (ms).
        outages_ms: outages of every frame, spread over the control time (ms each).
        sigstops_s: stops of the body (SIGSTOP, then SIGCONT), spread likewise (s each).
    """

    name: str
    label: str
    required: str
    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    outages_ms: tuple[float, ...] = ()
    sigstops_s: tuple[float, ...] = ()


CONDITIONS = (
    Condition(
        "loss2_jitter",
        "2 % loss + 20±10 ms",
        "0 holds, 0 e-stops, steps within 1 of in-process, RTF >= 0.95",
        loss=0.02,
        delay_ms=20.0,
        jitter_ms=10.0,
    ),
    Condition("loss10", "10 % loss", "0 torque-off; holds each resumed by itself", loss=0.10),
    Condition(
        "outage300x3",
        "300 ms outage x3",
        "hold, resumed by itself each time; no torque-off",
        outages_ms=(300.0, 300.0, 300.0),
    ),
    Condition(
        "outage2s",
        "2 s outage",
        "hold, relax at relax_after_ms, standing; nothing driven until enable",
        outages_ms=(2000.0,),
    ),
    Condition("sigstop10", "SIGSTOP body 1 s x10", "0 latched e-stops", sigstops_s=(1.0,) * 10),
)
#: Rows only for ``--rows``, not in ``all``: the first row's two impairments apart (the loss
#: alone, the delay and jitter alone), judged by its requirement, to tell which one a link
#: that misses it cannot carry.
DIAGNOSTIC = (
    Condition(
        "loss2",
        "2 % loss (no delay)",
        "as 2 % loss + 20±10 ms (its loss alone)",
        loss=0.02,
    ),
    Condition(
        "jitter20",
        "20±10 ms (no loss)",
        "as 2 % loss + 20±10 ms (its delay alone)",
        delay_ms=20.0,
        jitter_ms=10.0,
    ),
)
BY_NAME = {c.name: c for c in (*CONDITIONS, *DIAGNOSTIC)}


@dataclass(slots=True)
class Run:
    """What one split run measured (counts from the body's events, figures from the brain's
    summary; ``nan`` when the brain wrote none)."""

    condition: Condition
    seed: int
    holds: int = 0
    resumes: int = 0
    relaxes: int = 0
    torque_offs: int = 0
    estops: int = 0
    falls: int = 0
    rate_lows: int = 0
    steps: int = -1
    rtf: float = math.nan
    rtt_p50_ms: float = math.nan
    brains: int = 0
    brain_status: list[int | None] = field(default_factory=list)
    relax_after_ms: list[float] = field(default_factory=list)
    driven_after_relax: int = 0
    hold_causes: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    drove: bool = False
    ok: bool = False


# ------------------------------------------------------------------------- the reference


def reference_steps(seconds: float) -> int:
    """Steps of the in-process run of ``push_forward`` for ``seconds`` (s) of control
    (``robot-runtime sim``, lockstep, no network)."""
    with tempfile.TemporaryDirectory(prefix="bench-impair-ref-") as out:
        done = subprocess.run(
            [sys.executable, "-m", "robot_runtime", "sim", "--scenario", SCENARIO,
             "--duration", repr(seconds), "--out", out, "--no-plots", "--quiet"],
            capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        path = Path(out) / "summary.json"
        if not path.is_file():
            raise SystemExit(f"bench/link_impair.py: the in-process run failed: {done.stderr}")
        return int(json.loads(path.read_text())["step_count"])


# ---------------------------------------------------------------------------- one run


def _events(path: Path) -> list[dict[str, Any]]:
    """The body's event log (JSON lines; a torn last line is skipped)."""
    out: list[dict[str, Any]] = []
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue
    return out


def _wait_event(path: Path, name: str, after_wall: float, timeout_s: float) -> dict[str, Any]:
    """The first event ``name`` logged at or after ``after_wall`` (Unix time, s).

    Raises:
        TimeoutError: none within ``timeout_s`` (s).
    """
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for e in _events(path):
            if e.get("event") == name and float(e.get("wall_time", 0.0)) >= after_wall:
                return e
        time.sleep(0.1)
    raise TimeoutError(f"no {name!r} event in the body's log within {timeout_s:g} s")


def _schedule(n: int, seconds: float, seed: int, k: int) -> list[float]:
    """``n`` times (s after the brain drives) spread over ``seconds`` of control: evenly,
    each moved by up to +-10 % of the spacing by the seed."""
    rng = np.random.default_rng([seed, k])
    gap = seconds / (n + 1)
    return [gap * (i + 1) + float(rng.uniform(-0.1, 0.1)) * gap for i in range(n)]


def _brain_figures(out: Path) -> tuple[int, float, float]:
    """(steps, real-time factor, round trip p50 ms) of a brain's ``--out`` folder."""
    path = out / "summary.json"
    if not path.is_file():
        return -1, math.nan, math.nan
    summary = json.loads(path.read_text())
    # the brain's control time over wall time (summary.json): not the body's clock, which
    # always keeps real time, but how much control the brain did in it
    rtf = summary.get("realtime_factor")
    rtf = math.nan if rtf is None else float(rtf)
    p50 = summary.get("link", {}).get("rtt_ms", {}).get("p50")
    return int(summary["step_count"]), rtf, math.nan if p50 is None else float(p50)


def split_run(
    lab: Netlab, cond: Condition, seed: int, k: int, seconds: float, secure: bool, work: Path
) -> Run:
    """One ``push_forward`` split run of ``seconds`` (s) of control under ``cond``, the body
    on port ``BASE_PORT + k`` of the lab's body host."""
    run = Run(cond, seed)
    port = BASE_PORT + k
    folder = work / f"{cond.name}-{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    log = folder / "body_events.jsonl"
    cli = [lab.python, "-m", "robot_runtime"]
    address = lab.address("body")
    if secure:
        made = certs.write_secure_set(folder / "certs", address, port)
        body_link = ["--zenoh-config", str(made.configs["body"])]
        brain_link = ["--zenoh-config", str(made.configs["brain"])]
    else:
        endpoint = f"tcp/{address}:{port}"
        body_link = ["--listen", endpoint]
        brain_link = ["--connect", endpoint]
    lab.bridge.reset()
    lab.bridge.clear()
    body = lab.spawn(
        "body",
        [*cli, "body", "--backend", "sim", "--scenario", SCENARIO, "--events", str(log),
         "--duration", repr(seconds * 2 + 4 * END_SLACK_S), *body_link],
        ready=("event", "ready"),
        timeout_s=START_TIMEOUT_S,
    )  # fmt: skip
    brains: list[tuple[Proc, Path, float]] = []  # each with its deadline (monotonic s)

    def new_brain(control_s: float) -> Proc:
        out = folder / f"brain{len(brains)}"
        proc = lab.spawn(
            "brain",
            [*cli, "brain", "--scenario", SCENARIO, "--enable", "--duration", repr(control_s),
             "--out", str(out), "--no-plots", "--quiet", *brain_link],
        )  # fmt: skip
        brains.append((proc, out, time.monotonic() + control_s + END_SLACK_S))
        return proc

    try:
        if cond.loss or cond.delay_ms or cond.jitter_ms:
            lab.bridge.set(loss=cond.loss, delay_ms=cond.delay_ms, jitter_ms=cond.jitter_ms)
        t_spawn = time.time()
        brain = new_brain(seconds)
        driving = _wait_event(log, "rearmed", t_spawn, START_TIMEOUT_S)
        run.drove = True
        t0 = time.monotonic() - (time.time() - float(driving["wall_time"]))
        acts: list[tuple[float, str, float]] = [
            (t0 + at, "outage", ms)
            for at, ms in zip(
                _schedule(len(cond.outages_ms), seconds, seed, k), cond.outages_ms, strict=True
            )
        ]
        acts += [
            (t0 + at, "sigstop", s)
            for at, s in zip(
                _schedule(len(cond.sigstops_s), seconds, seed, k), cond.sigstops_s, strict=True
            )
        ]
        free_at = 0.0  # the body runs at least MIN_RUN_S between two stops (monotonic s)
        for when, what, amount in sorted(acts):
            time.sleep(
                max(0.0, (when if what == "outage" else max(when, free_at)) - time.monotonic())
            )
            if what == "outage":
                lab.bridge.outage(amount)
                continue
            if brain.popen.poll() is not None:  # the last stop ended its run: a new one
                t_new = time.time()
                brain = new_brain(max(MIN_CONTROL_S, t0 + seconds - time.monotonic()))
                try:
                    _wait_event(log, "rearmed", t_new, START_TIMEOUT_S)
                except TimeoutError as exc:
                    run.notes.append(f"brain {len(brains) - 1}: {exc}")
                time.sleep(MIN_RUN_S)
            if body.popen.poll() is not None:
                run.notes.append("the body ended before a stop")
                break
            os.kill(body.pid, signal.SIGSTOP)
            try:
                time.sleep(amount)
            finally:
                os.kill(body.pid, signal.SIGCONT)
            free_at = time.monotonic() + MIN_RUN_S
        for proc, _, deadline in brains:
            try:
                proc.wait(max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                run.notes.append(f"a brain ran past its control time + {END_SLACK_S:g} s")
            run.brain_status.append(proc.stop())
        time.sleep(WATCH_AFTER_S)
    except (NetlabError, TimeoutError) as exc:
        run.notes.append(str(exc).splitlines()[0][:200])
    finally:
        lab.bridge.reset()
        for proc, _, _ in brains:
            if proc.popen.poll() is None:
                proc.stop()
        body_rc = body.stop()
        # what each process printed, kept with the run (the lab's own folder goes with it)
        for name, proc in [("body", body), *((out.name, p) for p, out, _ in brains)]:
            (folder / f"{name}.log").write_text(proc.text(), encoding="utf-8")
    if body_rc not in (0, None):
        run.notes.append(f"body exited {body_rc}: {body.text().strip()[-300:]}")
    run.brains = len(brains)
    _count(run, _events(log))
    figures = [_brain_figures(out) for _, out, _ in brains]
    if figures:
        run.steps = sum(max(0, f[0]) for f in figures) if figures[0][0] >= 0 else -1
        run.rtf = figures[0][1]
        run.rtt_p50_ms = figures[0][2]
    return run


def _count(run: Run, events: list[dict[str, Any]]) -> None:
    """Fill ``run``'s counts from the body's events (up to the body's ``stopped``)."""
    mode = ""
    hold_t = math.nan
    relaxed = False
    for e in events:
        name, new = str(e.get("event")), str(e.get("mode"))
        t = float(e["t"]) if e.get("t") is not None else math.nan
        if name == "stopped":
            break
        if new == "hold" and mode != "hold":
            run.holds += 1
            hold_t = t
            run.hold_causes.append(name)
        if name == "hold_resumed":
            run.resumes += 1
        elif name == "relaxed":
            run.relaxes += 1
            relaxed = True
            run.relax_after_ms.append((t - hold_t) * 1e3)
        elif name == "torque_off_timeout":
            run.torque_offs += 1
        elif name == "estop":
            run.estops += 1
        elif name == "fell":
            # a fall after the torque went off (the brain's closing disable, an e-stop, the
            # ladder's torque off) is that stop's: counted once, as that stop
            counted = mode not in TORQUE_OFF_MODES
            run.falls += counted
            run.notes.append(
                f"fell at body t {t:.2f} s in mode {mode}"
                + ("" if counted else " (torque already off: not counted)")
            )
        elif name == "rate_low":
            run.rate_lows += 1
        if relaxed and name in DRIVEN_EVENTS:
            run.driven_after_relax += 1
        mode = new


def judge(run: Run, ref_steps: int) -> bool:
    """Whether ``run`` meets its row's requirement (issue 13's "required" column).  A run
    whose first brain never drove the robot (no ``rearmed`` within the start timeout)
    meets none: nothing it did not do can count as tolerated."""
    if not run.drove:
        return False
    safe = run.estops == 0 and run.torque_offs == 0 and run.falls == 0
    name = run.condition.name
    if name in ("loss2_jitter", "loss2", "jitter20"):
        return (
            safe
            and run.holds == 0
            and run.steps >= 0
            and abs(run.steps - ref_steps) <= 1
            and run.rtf >= 0.95
        )
    if name in ("loss10", "outage300x3"):
        return safe and run.relaxes == 0 and run.resumes == run.holds
    if name == "outage2s":
        return (
            safe
            and run.holds >= 1
            and run.relaxes == 1
            and all(abs(ms - RELAX_AFTER_MS) <= RELAX_TOLERANCE_MS for ms in run.relax_after_ms)
            and run.driven_after_relax == 0
        )
    if name == "sigstop10":
        return run.estops == 0
    raise ValueError(f"unknown condition {name!r}")


# -------------------------------------------------------------------------- the table

HEAD = (
    "link",
    "set",
    "runs",
    "holds",
    "resumed",
    "relaxes",
    "torque-offs",
    "e-stops",
    "falls",
    "rate_low",
    "steps min/median (in-process)",
    "RTF min/median",
    "round trip p50 (ms)",
    "required",
    "met",
)


def _fmt(v: float, nd: int = 2) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.{nd}f}"


def table_rows(runs: Sequence[Run], ref_steps: int, secure: bool) -> list[tuple[str, ...]]:
    """One row per condition of ``runs``, aggregated over their seeds."""
    rows: list[tuple[str, ...]] = []
    for cond in (*CONDITIONS, *DIAGNOSTIC):
        mine = [r for r in runs if r.condition is cond]
        if not mine:
            continue
        steps = [r.steps for r in mine if r.steps >= 0]
        rtf = [r.rtf for r in mine if math.isfinite(r.rtf)]
        rtt = [r.rtt_p50_ms for r in mine if math.isfinite(r.rtt_p50_ms)]
        step_cell = f"{min(steps)}/{statistics.median(steps):g} ({ref_steps})" if steps else "n/a"
        if cond.name == "sigstop10":
            step_cell += f", {sum(r.brains for r in mine)} brains"
        rows.append(
            (
                cond.label,
                "secure (tls+quic)" if secure else "plain (tcp+udp)",
                str(len(mine)),
                str(sum(r.holds for r in mine)),
                str(sum(r.resumes for r in mine)),
                str(sum(r.relaxes for r in mine)),
                str(sum(r.torque_offs for r in mine)),
                str(sum(r.estops for r in mine)),
                str(sum(r.falls for r in mine)),
                str(sum(r.rate_lows for r in mine)),
                step_cell,
                f"{_fmt(min(rtf))}/{_fmt(statistics.median(rtf))}" if rtf else "n/a",
                _fmt(statistics.median(rtt)) if rtt else "n/a",
                cond.required,
                f"{sum(r.ok for r in mine)}/{len(mine)}",
            )
        )
    return rows


def run_notes(runs: Sequence[Run]) -> list[str]:
    """One line per run with what the table sums away (hold causes, relax times, notes)."""
    lines = []
    for r in runs:
        words = [f"{r.condition.name} seed {r.seed}: {'met' if r.ok else 'NOT met'}"]
        if r.hold_causes:
            words.append("holds by " + ", ".join(r.hold_causes))
        if r.relax_after_ms:
            words.append("relax after " + ", ".join(f"{ms:.0f}" for ms in r.relax_after_ms) + " ms")
        if r.driven_after_relax:
            words.append(f"{r.driven_after_relax} driven events after the relax")
        words.append(f"brain exit {r.brain_status}")
        words += r.notes
        lines.append("; ".join(words))
    return lines


def _rows_argument(text: str) -> tuple[Condition, ...]:
    if text == "all":
        return CONDITIONS
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in BY_NAME]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown row(s) {bad or [text]}: choose from all, {', '.join(BY_NAME)}"
        )
    return tuple(BY_NAME[n] for n in names)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds", type=float, default=60.0, help="control time of each run (s; default 60)"
    )
    parser.add_argument("--seeds", type=int, default=5, help="runs per row (default 5)")
    parser.add_argument(
        "--rows",
        type=_rows_argument,
        default=CONDITIONS,
        help=f"all (default: {', '.join(c.name for c in CONDITIONS)}) or a comma-separated "
        f"list of those and the diagnostic rows {', '.join(c.name for c in DIAGNOSTIC)}",
    )
    parser.add_argument(
        "--secure", action="store_true", help="the secure set (tls + quic, mTLS, access list)"
    )
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and a Markdown table"
    )
    parser.add_argument(
        "--keep",
        type=Path,
        metavar="DIR",
        help="keep each run's body events, brain outputs and certificates here (default: a "
        "temporary folder, removed)",
    )
    args = parser.parse_args()
    if not args.seconds > 0 or args.seeds < 1:
        parser.error("--seconds must be > 0 and --seeds >= 1")
    if problem := root_problem():
        raise SystemExit(f"bench/link_impair.py: {problem}")
    first_line = header()
    t_start = time.perf_counter()
    ref = reference_steps(args.seconds)
    runs: list[Run] = []
    interrupted = ""
    with contextlib.ExitStack() as stack:
        if args.keep is None:
            work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-impair-")))
        else:
            work = args.keep
            work.mkdir(parents=True, exist_ok=True)
        try:
            for seed in range(args.seeds):
                with Netlab(("body", "brain"), seed=seed) as lab:
                    for k, cond in enumerate(args.rows):
                        run = split_run(lab, cond, seed, k, args.seconds, args.secure, work)
                        run.ok = judge(run, ref)
                        runs.append(run)
                        print(run_notes([run])[0], file=sys.stderr, flush=True)
        except KeyboardInterrupt:  # the lab is gone (its with); print what was measured
            interrupted = f"; interrupted after {len(runs)} run(s)"
    rows = table_rows(runs, ref, args.secure)
    title = (
        f"{SCENARIO} split runs across namespaces through the netlab bridge: {args.seconds:g} s "
        f"of control x {args.seeds} seed(s) per row; body and brain defaults (command timeout "
        f"250 ms, relax after {RELAX_AFTER_MS:g} ms, torque off after 10 s); in-process "
        f"reference {ref} steps; wall time {time.perf_counter() - t_start:.0f} s{interrupted}"
    )
    if args.markdown:
        print_markdown(
            first_line, [(HEAD, rows)], [title, "", *(f"- {n}" for n in run_notes(runs))]
        )
        return
    print(title)
    print(table(HEAD, rows))


if __name__ == "__main__":
    main()
