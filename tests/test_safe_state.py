"""The body owns the safe state (issue 13, items 3 and 4), with real processes on loopback.

One ``robot-runtime body --backend sim`` and one ``robot-runtime brain --enable``:

1. the body SIGSTOPped for 1 s, three times: the brain misses STATE, stops commanding, never
   e-stops; the body comes back driven (or holds and relaxes compliantly), torque on;
2. the brain SIGSTOPped for 0.5 s: the body holds, then resumes by itself on the same brain's
   fresh commands (``hold_resumed``), through the ramp;
3. the brain SIGSTOPped for 2 s: the body holds, then relaxes (compliant: torque on, standing);
   the brain, back, sees ``relaxed`` and ends its run without an e-stop;
4. an ``estop`` call whose deadline passes while the body is stopped is not executed when it
   resumes (``service_late``); an operator's e-stop in time still latches.

Both run with their default rate floor (0.5): a stop of a second is one stall of the loop, not
a rate below the floor, and the brain restarts its rate watch when it commands again after an
outage or a hold (the ladder owns those), so no controlled stop of its own cuts in.
Every process is ended by its pid in a finally.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from robot_runtime.errors import LinkError
from robot_runtime.remote.brain_cli import BodyProcess, free_port
from robot_runtime.remote.events import read_events
from robot_runtime.transport import messages as msg
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import FifoBox, Link, LinkSettings

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-m", "robot_runtime"]
N = 14


def _wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


class _Watch:
    """Every STATE the body publishes, decoded on demand (mode, lifecycle, fell)."""

    def __init__(self, endpoint: str) -> None:
        self.link = Link(LinkSettings(connect=(endpoint,)), Keys.for_robot("small14"), "dashboard")
        self.box = FifoBox(capacity=100_000)
        self.link.subscribe(self.link.keys.state, self.box)
        self.seen: list[msg.State] = []

    def states(self) -> list[msg.State]:
        self.seen += [msg.decode_state(p, N)[1] for p, _ in self.box.drain()]
        return self.seen

    def last(self) -> msg.State | None:
        s = self.states()
        return s[-1] if s else None

    def mode(self) -> str:
        st = self.last()
        return st.mode if st is not None else ""


def _stopped(pid: int, seconds: float) -> None:
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def _events_after(log: Path, t_wall: float) -> list[str]:
    return [str(e["event"]) for e in read_events(log) if float(e["wall_time"]) >= t_wall]


def test_stops_of_body_and_brain_end_in_the_bodys_safe_state_never_an_estop(
    tmp_path: Path,
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "body_events.jsonl"
    body = BodyProcess(
        [*CLI, "body", "--scenario", "stand", "--listen", endpoint, "--events", str(log),
         "--duration", "300"]
    )  # fmt: skip
    brains: list[subprocess.Popen[str]] = []
    watch: _Watch | None = None

    def new_brain() -> subprocess.Popen[str]:
        k = len(brains)
        p = subprocess.Popen(
            [*CLI, "brain", "--robot", "small14", "--connect", endpoint, "--enable",
             "--scenario", "stand", "--duration", "60", "--out", str(tmp_path / f"brain{k}"),
             "--no-plots", "--quiet"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=(tmp_path / f"brain{k}.err").open("w"), text=True,
        )  # fmt: skip
        brains.append(p)
        n0 = len(w.states())

        def driving() -> bool:
            new = w.states()[n0:]
            return bool(new) and new[-1].mode == "active" and new[-1].cmd_seq > 200

        _wait(driving, 40.0, f"brain {k} driving the body")
        return p

    try:
        body.wait_ready()
        watch = w = _Watch(endpoint)
        brain = new_brain()

        # 1. the body stopped, with a brain driving it: 1 s (about the 1 s liveliness lease:
        # the brain may see the body's token go and end its run), then 0.6 s (within it: the
        # brain rides its state timeout through, the body goes on driven)
        for k, stop_s in enumerate((1.0, 1.0, 0.6)):
            if brain.poll() is not None:
                brain = new_brain()
            t_stop = time.time()
            _stopped(body.proc.pid, stop_s)

            # the body's first cycle after the stop logs it (the body was driven): STATEs of
            # a later body time are the body's after the stop
            def stall_logged(t0: float = t_stop) -> bool:
                return "body_stalled" in _events_after(log, t0)

            _wait(stall_logged, 10.0, "body_stalled")
            stalled = next(
                e
                for e in read_events(log)
                if e["event"] == "body_stalled" and float(e["wall_time"]) >= t_stop
            )
            t_resume = float(stalled["t"])

            def since(t0: float = t_resume) -> list[msg.State]:
                return [s for s in w.states() if s.t > t0]

            def settled(b: subprocess.Popen[str] = brain, t0: float = t_resume) -> bool:
                new = since(t0)
                mode = new[-1].mode if new else ""
                return mode == "active" or (mode == "relaxed" and b.poll() is not None)

            try:
                _wait(settled, 10.0, f"the body driven or relaxed after stop {k}")
            except AssertionError:
                tail = [(e["event"], e["reason"]) for e in read_events(log)][-8:]
                err = (tmp_path / f"brain{len(brains) - 1}.err").read_text()[-2000:]
                raise AssertionError(
                    f"stop {k}: mode {w.mode()}, body events {tail}, brain: {err}"
                ) from None
            time.sleep(0.3)
            after = since(t_resume)
            tail = [(e["event"], e["reason"]) for e in read_events(log)][-8:]
            assert after and all(s.mode != "estop" for s in after), (k, tail)
            assert all(s.lifecycle == "active" for s in after), (k, tail)  # torque stayed on
            assert all(s.truth is not None and s.truth.fell is None for s in after), k
            if stop_s < 1.0:  # within the lease: ridden through, no hold
                assert w.mode() == "active" and brain.poll() is None, (k, tail)
        names = [str(e["event"]) for e in read_events(log)]
        assert "estop" not in names, names
        assert names.count("body_stalled") + names.count("brain_lost") >= 3, names
        if brain.poll() is not None:
            brain = new_brain()

        # 2. the brain stopped for 0.5 s: the body holds, then resumes by itself
        t2 = time.time()
        _stopped(brain.pid, 0.5)
        _wait(lambda: "hold_resumed" in _events_after(log, t2), 5.0, "the hold resumed")
        _wait(lambda: w.mode() == "active", 5.0, "active after the resume")
        after2 = _events_after(log, t2)
        assert after2.index("watchdog_hold") < after2.index("hold_resumed"), after2
        assert "relaxed" not in after2 and "estop" not in after2, after2

        # 3. the brain stopped for 2 s: hold, then the compliant relax; the robot stands
        t3 = time.time()
        _stopped(brain.pid, 2.0)
        assert brain.wait(20.0) == 1  # it saw the relax and ended its run
        after3 = _events_after(log, t3)
        assert "watchdog_hold" in after3 and "relaxed" in after3, after3
        assert "estop" not in after3 and "hold_resumed" not in after3, after3
        relaxed = [e for e in read_events(log) if e["event"] == "relaxed"][-1]
        assert "relax_action compliant" in str(relaxed["reason"])
        time.sleep(0.5)
        st = w.last()
        assert st is not None and st.mode == "relaxed" and st.lifecycle == "active"
        assert st.truth is not None and st.truth.fell is None

        # 4. an e-stop whose deadline passes while the body is stopped is not executed
        os.kill(body.proc.pid, signal.SIGSTOP)
        try:
            # one host: the body's monotonic clock is this process's
            with pytest.raises(LinkError):
                w.link.call("estop", timeout_s=0.3, deadline_s=time.monotonic() + 0.15)
        finally:
            os.kill(body.proc.pid, signal.SIGCONT)
        _wait(lambda: "service_late" in [e["event"] for e in read_events(log)], 5.0, "late")
        late = [e for e in read_events(log) if e["event"] == "service_late"][-1]
        assert "estop call dropped, not executed" in str(late["reason"])
        ok, text = w.link.call("status", timeout_s=5.0)
        status = json.loads(text)
        assert ok and status["mode"] == "relaxed" and status["counters"]["svc_late"] == 1
        # the operator's e-stop, in time, still latches
        ok, text = w.link.call("estop", timeout_s=5.0)
        assert ok, text
        assert json.loads(w.link.call("status", timeout_s=5.0)[1])["mode"] == "estop"
    finally:
        if watch is not None:
            watch.link.close()
        for p in brains:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGCONT)
                    os.kill(p.pid, signal.SIGTERM)
                try:
                    p.wait(10.0)
                except subprocess.TimeoutExpired:
                    os.kill(p.pid, signal.SIGKILL)
                    p.wait(5.0)
        with contextlib.suppress(ProcessLookupError):
            os.kill(body.proc.pid, signal.SIGCONT)
        body.stop()
    outages = resumed = holds = body_resumed = 0
    for k in range(len(brains)):
        summary = json.loads((tmp_path / f"brain{k}" / "summary.json").read_text())
        brain_events = [e["event"] for e in summary["events"]]
        link = summary["link"]
        outages += link["outages"]
        resumed += link["outages_resumed"]
        holds += link["body_holds"]
        body_resumed += link["body_resumed"]
        # no brain asked for an e-stop: a lost body is the body watchdog's to act on
        assert "estop_not_delivered" not in brain_events, brain_events
        assert "estop_not_sent" in brain_events, brain_events
    # the 0.6 s stop was ridden through; the brain's 0.5 s stop resumed the body's hold
    assert outages >= 1 and resumed >= 1 and holds >= 1 and body_resumed >= 1
