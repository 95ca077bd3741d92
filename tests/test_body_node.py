"""The body node on the sim backend, with scripted fake brains over zenoh on loopback.

In-process: a node thread and a fake brain thread publishing commands at 200 Hz through
``Link``; the event log's wall times show the hold and the relax; fuzz on the command key and
on every service key is counted and dropped while the joint targets stay put.  Out of
process: the body CLI and a fake brain process that is SIGKILLed, then SIGSTOPped, during a
push; a restarted brain is not obeyed until an enable, and the enable ramps from the measured
positions.  Margins on wall-time bounds are generous (a loaded 2-core machine).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robot_runtime.control.params import load_params
from robot_runtime.description import load_description
from robot_runtime.errors import CommunicationError
from robot_runtime.remote.body_node import BodyNode, make_body_node
from robot_runtime.remote.events import EventLog, read_events
from robot_runtime.remote.watchdog import WatchdogConfig
from robot_runtime.scenario import load_scenario
from robot_runtime.transport import messages as m
from robot_runtime.transport.keys import SERVICES, Keys
from robot_runtime.transport.link import REALTIME, FifoBox, Link, LinkSettings, Mailbox

ROOT = Path(__file__).resolve().parents[1]
DT = 0.005
N = 14
#: Joint speed limit of small14's safety stage (rad/s): the per-cycle step is VMAX * DT.
VMAX = 5.0
#: Scheduling slack on a loaded machine (s), on top of the watchdog's own bounds.
SLACK_S = 0.08
ELBOWS = (6, 13)


def free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


def decode_states(box: FifoBox) -> list[tuple[m.Header, m.State]]:
    return [m.decode_state(p, N) for p, _ in box.drain()]


# ------------------------------------------------------------------------ in-process


@dataclass
class Running:
    node: BodyNode
    keys: Keys
    endpoint: str
    log: Path
    client: Link
    states: FifoBox
    thread: threading.Thread

    def call(self, name: str, args: str = "") -> tuple[bool, str]:
        return self.client.call(name, args, timeout_s=5.0)

    def event(self, name: str) -> dict[str, Any]:
        found = [r for r in read_events(self.log) if r["event"] == name]
        assert found, f"no {name} event in {[r['event'] for r in read_events(self.log)]}"
        return found[-1]


@pytest.fixture
def running(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Running]:
    kw = getattr(request, "param", {})
    wd = WatchdogConfig(
        cmd_timeout_ms=kw.get("cmd_timeout_ms", 100.0),
        relax_after_ms=kw.get("relax_after_ms", 400.0),
        relax_action=kw.get("relax_action", "torque_off"),
        rearm_ramp_s=0.3,
        stall_grace=kw.get("stall_grace", True),
        compliant_gain=kw.get("compliant_gain", 0.3),
        torque_off_after_ms=kw.get("torque_off_after_ms", 0.0),
    )
    description = load_description("small14")
    scenario = load_scenario("stand")
    endpoint = free_endpoint()
    keys = Keys.for_robot("small14", f"test/{os.getpid()}/{tmp_path.name}")
    log = tmp_path / "events.jsonl"
    events = EventLog(log)
    node = make_body_node(
        description,
        "sim",
        keys,
        LinkSettings(listen=(endpoint,)),
        DT,
        wd,
        events,
        scenario=scenario,
        params=load_params(scenario.controller),
    )
    node.open()
    stop = threading.Event()
    thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
    thread.start()
    client: Link | None = None
    try:
        client = Link(LinkSettings(connect=(endpoint,)), keys, "dashboard")
        states = FifoBox(capacity=4096)
        client.subscribe(keys.state, states)
        wait_for(lambda: states.received > 3, 10.0, "the first STATE")
        yield Running(node, keys, endpoint, log, client, states, thread)
        assert thread.is_alive(), "the body node's loop died"
    finally:
        stop.set()
        thread.join(10.0)
        if client is not None:
            client.close()
        events.close()
    assert not thread.is_alive()
    assert read_events(log)[-1]["event"] in ("stopped", "link_close_timeout")


@dataclass
class FakeBrain:
    """Publishes ``goal`` at 200 Hz on keys.command (seq from ``seq0``), echoing the newest
    STATE stamp; ``paused`` stops the commands but keeps the presence token."""

    endpoint: str
    keys: Keys
    goal: np.ndarray
    seq0: int = 1000
    paused: threading.Event = field(default_factory=threading.Event)
    stop: threading.Event = field(default_factory=threading.Event)
    last_sent_wall: float = math.nan
    sent: int = 0
    link: Link | None = None
    thread: threading.Thread | None = None

    def __enter__(self) -> FakeBrain:
        self.link = Link(LinkSettings(connect=(self.endpoint,)), self.keys, "brain")
        self._box = Mailbox()
        self.link.subscribe(self.keys.state, self._box)
        self._pub = self.link.publisher(self.keys.command, REALTIME)
        self.link.announce("brain")
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        return self

    def _run(self) -> None:
        seq = self.seq0
        stamp, sseq = math.nan, 0
        deadline = time.monotonic()
        while not self.stop.is_set():
            item = self._box.take()
            if item is not None:
                h, _ = m.decode_state(item[0], N)
                stamp, sseq = h.stamp, h.seq
            if not self.paused.is_set():
                seq += 1
                payload = m.encode_command(m.Command(self.goal, sseq, stamp), seq, time.monotonic())
                self._pub.put(payload)
                self.last_sent_wall = time.time()
                self.sent += 1
            deadline += DT
            self.stop.wait(max(0.0, deadline - time.monotonic()))

    def publish(self, payload: bytes) -> None:
        assert self.link is not None
        self._pub.put(payload)

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join(5.0)
        if self.link is not None:
            self.link.close()


def latest(r: Running) -> m.State:
    states = decode_states(r.states)
    assert states
    return states[-1][1]


def enable_active(r: Running, brain: FakeBrain) -> None:
    wait_for(lambda: brain.sent > 5, 5.0, "the brain's commands")
    # the body must be receiving them (the link's routes are up) before it is enabled, or its
    # watchdog rightly holds during the re-arm ramp
    ignored = r.node.wd.ignored
    wait_for(lambda: r.node.wd.ignored > ignored + 5, 10.0, "the body to receive commands")
    ok, words = r.call("enable")
    assert ok, words
    wait_for(lambda: r.node.wd.mode == "active", 5.0, "active")


def test_hold_then_relax_as_the_event_log_shows(running: Running) -> None:
    r = running
    q0 = latest(r).position_rad.copy()
    assert np.all(np.isfinite(q0))
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        time.sleep(0.2)
        brain.paused.set()
        time.sleep(0.02)  # the brain thread is past its last put
        last_cmd = brain.last_sent_wall
        wait_for(lambda: "relaxed" in r.node.events.names(), 5.0, "relaxed")
        hold, relaxed = r.event("watchdog_hold"), r.event("relaxed")
        # a stall of the host in between is not counted (but one period of it)
        stalled_s = sum(
            float(m[1]) * 1e-3
            for e in read_events(r.log)
            if e["event"] == "body_stalled" and last_cmd < e["wall_time"] <= hold["wall_time"]
            if (m := re.search(r"did not run for (\d+) ms", e["reason"]))
        )
        held_after = hold["wall_time"] - last_cmd - stalled_s
        # the hold comes within cmd_timeout + one cycle (+3 cycles and slack on a loaded host)
        assert 0.1 - 0.002 <= held_after <= 0.1 + 3 * DT + SLACK_S, held_after
        relaxed_after = relaxed["wall_time"] - hold["wall_time"]
        assert 0.4 - 0.002 <= relaxed_after <= 0.4 + 3 * DT + SLACK_S, relaxed_after
        assert "torque off" in relaxed["reason"] and relaxed["mode"] == "relaxed"
        r.states.drain()
        wait_for(lambda: r.states.received > 0, 2.0, "STATE")
        time.sleep(0.05)
        st = latest(r)
        assert st.mode == "relaxed" and st.lifecycle == "inactive"
        assert np.all(np.isnan(st.sent_rad))
        # commands come back: nothing resumes by itself
        ignored = r.node.wd.ignored
        brain.paused.clear()
        time.sleep(0.3)
        assert r.node.wd.mode == "relaxed"
        assert r.node.wd.ignored > ignored + 20
        health = r.node.health_values(time.monotonic())
        assert health["watchdog_holds"] == 1 and health["relaxes"] == 1
        assert math.isfinite(health["rtt_p50_ms"]) and health["rtt_p99_ms"] < 1000.0
        assert 4.0 < health["period_p50_ms"] < 6.0


def _stall_the_interpreter(seconds: float) -> None:
    """Keep every other Python thread of this process off the interpreter for ``seconds``:
    the body's loop, the fake brain and the link's callbacks all stop, as on a host stall."""
    interval = sys.getswitchinterval()
    sys.setswitchinterval(10.0)
    try:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            pass
    finally:
        sys.setswitchinterval(interval)


def test_a_stall_of_the_host_is_not_taken_for_a_lost_brain(running: Running) -> None:
    r = running
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        time.sleep(0.1)
        for _ in range(3):
            _stall_the_interpreter(0.3)  # three times the command timeout
            time.sleep(0.2)
        assert r.node.wd.mode == "active", [(e["event"], e["reason"]) for e in read_events(r.log)]
        names = r.node.events.names()
        assert "watchdog_hold" not in names
        stalled = [e for e in read_events(r.log) if e["event"] == "body_stalled"]
        assert len(stalled) >= 3 and r.node.wd.stalls >= 3
        assert all("of it count towards the command timeout" in e["reason"] for e in stalled)
        assert r.node.status()["counters"]["body_stalls"] == r.node.wd.stalls
        # a brain that really goes silent is still held, one timeout after it stopped
        brain.paused.set()
        wait_for(lambda: r.node.wd.mode == "hold", 2.0, "the hold")


@pytest.mark.parametrize("running", [{"stall_grace": False}], indirect=True)
def test_without_stall_grace_a_long_stall_holds(running: Running) -> None:
    r = running
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        for _ in range(5):
            if r.node.wd.mode != "active":
                break
            _stall_the_interpreter(0.3)
            time.sleep(0.1)
        # the body's loop usually runs before the brain's queued command is read: a hold,
        # which the same brain's fresh commands then resume by itself (through the ramp)
        wait_for(lambda: "watchdog_hold" in r.node.events.names(), 2.0, "the hold")
        assert "body_stalled" in r.node.events.names()
        wait_for(lambda: r.node.wd.mode == "active", 3.0, "the resume")
        assert r.node.wd.hold_resumes >= 1 and "hold_resumed" in r.node.events.names()
        assert "relaxed" not in r.node.events.names()


def _valid(goal: np.ndarray, seq: int) -> bytes:
    return m.encode_command(m.Command(goal), seq, time.monotonic())


def _with_header(buf: bytes, **fields: int) -> bytes:
    b = bytearray(buf)
    magic, schema, version, flags, count, seq, stamp = m.HEADER.unpack_from(b, 0)
    vals = {"schema": schema, "version": version, "flags": flags, "count": count}
    vals.update(fields)
    m.HEADER.pack_into(
        b, 0, magic, vals["schema"], vals["version"], vals["flags"], vals["count"], seq, stamp
    )
    return bytes(b)


def command_fuzz(goal: np.ndarray) -> dict[str, bytes]:
    rng = np.random.default_rng(5)
    wild = goal + 0.5
    good = _valid(wild, 10**6)
    nan_goal = wild.copy()
    nan_goal[3] = math.nan
    inf_goal = wild.copy()
    inf_goal[0] = math.inf
    nan_buf = bytearray(good)
    off = m.HEADER_SIZE + 16
    np.frombuffer(nan_buf, dtype="<f8", count=N, offset=off)[:] = nan_goal
    inf_buf = bytearray(good)
    np.frombuffer(inf_buf, dtype="<f8", count=N, offset=off)[:] = inf_goal
    return {
        "empty": b"",
        "truncated header": good[:11],
        "truncated body": good[:-8],
        "one byte more": good + b"\x00",
        "oversized 1 MB": rng.bytes(1 << 20),
        "random": rng.bytes(m.command_size(N)),
        "bad magic": b"XX" + good[2:],
        "wrong version": _with_header(good, version=2),
        "wrong schema (state)": m.encode_state(m.State.empty(N), 1, 0.0),
        "wrong schema (ack)": m.encode_ack(True, "hello"),
        "schema byte changed": _with_header(good, schema=m.TELEMETRY),
        "13 joints": _valid(wild[:13], 10**6),
        "15 joints": _valid(np.append(wild, 0.0), 10**6),
        "count lies": _with_header(good, count=13),
        "unknown flags": _with_header(good, flags=4),
        "nan goal": bytes(nan_buf),
        "inf goal": bytes(inf_buf),
    }


def service_fuzz() -> dict[str, bytes]:
    rng = np.random.default_rng(9)
    req = m.encode_request("")
    return {
        "random": rng.bytes(40),
        "oversized 200 kB": rng.bytes(200_000),
        "truncated": req[:10],
        "bad magic": b"ZZ" + req[2:],
        "wrong version": _with_header(req, version=9),
        "wrong schema (command)": _valid(np.zeros(N), 1),
        "text length lies": _with_header(req, count=5),
        "args not JSON": m.encode_request("{enable"),
        "args not an object": m.encode_request("[1, 2]"),
        "unknown argument": m.encode_request('{"force": true}'),
        "not UTF-8": _with_header(m.encode_request("ab"), count=2)[:-2] + b"\xff\xfe",
    }


def raw_call(link: Link, key: str, payload: bytes) -> tuple[bool, str]:
    replies = list(link.session.get(key, payload=payload, timeout=5.0))
    assert replies, f"no reply on {key}"
    reply = replies[0]
    assert reply.ok is not None
    _h, ok, text = m.decode_ack(reply.ok.payload.to_bytes())
    return ok, text


def _send_until_counted(
    brain: FakeBrain, payload: bytes, counter: Callable[[], int], what: str
) -> None:
    """Publish ``payload`` until ``counter`` grows (the brain's next command may supersede
    it in the body's mailbox before a cycle takes it)."""
    before = counter()
    for _ in range(100):
        brain.publish(payload)
        end = time.monotonic() + 0.03
        while time.monotonic() < end:
            if counter() > before:
                return
            time.sleep(0.002)
    raise AssertionError(f"{what}: never counted")


def _assert_targets_never_moved(r: Running, goal: np.ndarray) -> None:
    states = decode_states(r.states)
    assert len(states) > 10  # the cycles during the fuzz (bad messages are counted at once)
    for _h, st in states:
        assert st.mode == "active"
        # every cycle sent the brain's goal: nothing else moved the joint targets
        np.testing.assert_allclose(st.sent_rad, goal, atol=1e-12)


# The fuzz runs in this process beside the node and the fake brain (one interpreter lock):
# a generous watchdog keeps a stall of the test's own threads from holding the robot, which
# is not what these tests are about.
@pytest.mark.parametrize("running", [{"cmd_timeout_ms": 1000.0}], indirect=True)
def test_fuzz_command_key_counted_dropped_never_applied(running: Running) -> None:
    r = running
    node = r.node
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        time.sleep(0.1)
        r.states.drain()
        fuzz = command_fuzz(q0)
        for name, payload in fuzz.items():
            _send_until_counted(brain, payload, lambda: node.counters.rx_bad, name)
            assert node.wd.mode == "active", name
        # well formed, wild goals, an older sequence number: stale, dropped
        _send_until_counted(brain, _valid(q0 + 0.5, 5), lambda: node.counters.rx_stale, "stale")
        assert r.thread.is_alive()
        _assert_targets_never_moved(r, q0)
        ok, text = r.call("status")
        status = json.loads(text)
        assert ok and status["mode"] == "active"
        assert status["counters"]["rx_bad"] >= len(fuzz)
        assert status["counters"]["rx_stale"] >= 1
        assert status["last_rx_bad"]


# The fuzz runs in this process beside the node and the fake brain (one interpreter lock):
# a generous watchdog keeps a stall of the test's own threads from holding the robot, which
# is not what these tests are about.
@pytest.mark.parametrize("running", [{"cmd_timeout_ms": 1000.0}], indirect=True)
def test_fuzz_service_keys_refused_and_counted(running: Running) -> None:
    r = running
    node = r.node
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        time.sleep(0.1)
        r.states.drain()
        fuzz = service_fuzz()
        for svc in SERVICES:
            for name, payload in fuzz.items():
                bad = node.counters.svc_bad
                ok, words = raw_call(r.client, r.keys.service(svc), payload)
                assert not ok, (svc, name, words)
                assert "malformed" in words, (svc, name, words)
                assert node.counters.svc_bad == bad + 1, (svc, name)
        assert node.wd.mode == "active" and r.thread.is_alive()
        _assert_targets_never_moved(r, q0)
        assert node.counters.rx_bad >= len(SERVICES) * len(fuzz)


# 250 ms (the default): a stall of this process's threads must not be the silence tested
@pytest.mark.parametrize(
    "running", [{"cmd_timeout_ms": 250.0, "relax_after_ms": 1500.0}], indirect=True
)
def test_a_short_silence_holds_then_resumes_by_itself_through_the_ramp(running: Running) -> None:
    r = running
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        brain.paused.set()
        wait_for(lambda: r.node.wd.mode == "hold", 2.0, "the hold")
        time.sleep(0.2)
        r.states.drain()
        brain.paused.clear()  # the same brain, its commands answering the newest STATE
        wait_for(lambda: "hold_resumed" in r.node.events.names(), 2.0, "the resume")
        wait_for(lambda: r.node.wd.mode == "active", 3.0, "active again")
        resumed = r.event("hold_resumed")
        assert resumed["mode"] == "rearm" and "ms hold" in resumed["reason"]
        assert r.node.wd.hold_resumes == 1 and r.node.wd.relaxes == 0
        status = r.node.status()
        assert status["counters"]["hold_resumes"] == 1
        names = r.node.events.names()
        assert names.index("watchdog_hold") < names.index("hold_resumed") < len(names)
        assert "rearmed" in names[names.index("hold_resumed") :]


@pytest.mark.parametrize("running", [{"cmd_timeout_ms": 250.0}], indirect=True)
def test_the_resume_ramps_from_the_measured_pose_with_no_jump(running: Running) -> None:
    r = running
    q0 = latest(r).position_rad.copy()
    goal = q0.copy()
    goal[list(ELBOWS)] -= 0.3  # somewhere else: the ramp must go there smoothly
    with FakeBrain(r.endpoint, r.keys, goal) as brain:
        enable_active(r, brain)
        brain.paused.set()
        wait_for(lambda: r.node.wd.mode == "hold", 2.0, "the hold")
        r.states.drain()
        brain.paused.clear()
        wait_for(lambda: r.node.wd.mode == "active", 3.0, "active again")
        time.sleep(0.05)
        seen = decode_states(r.states)
    armed = [(h, s) for h, s in seen if s.mode in ("rearm", "active")]
    assert armed and armed[0][1].mode == "rearm"
    _h0, s0 = armed[0]
    # the first goal after the resume is the measured position: no jump
    np.testing.assert_allclose(s0.sent_rad, s0.position_rad, atol=VMAX * DT + 1e-9)
    for (ha, sa), (hb, sb) in itertools.pairwise(armed):
        gap = (hb.seq - ha.seq) & 0xFFFFFFFF
        assert np.all(np.abs(sb.sent_rad - sa.sent_rad) <= VMAX * DT * gap + 1e-9)


@pytest.mark.parametrize(
    "running",
    [{"cmd_timeout_ms": 250.0, "relax_after_ms": 300.0, "relax_action": "compliant"}],
    indirect=True,
)
def test_the_compliant_relax_keeps_the_robot_standing_at_reduced_stiffness(
    running: Running,
) -> None:
    r = running
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        brain.paused.set()
        wait_for(lambda: r.node.wd.mode == "relaxed", 3.0, "relaxed")
        hold = r.node._hold.copy()
        relaxed = r.event("relaxed")
        assert "relax_action compliant" in relaxed["reason"] and "0.3 of" in relaxed["reason"]
        time.sleep(1.5)  # relaxed for a while: the robot stands
        r.states.drain()
        wait_for(lambda: r.states.received > 0, 2.0, "STATE")
        time.sleep(0.1)
        states = [s for _, s in decode_states(r.states)]
        brain.paused.clear()  # fresh commands after the relax: nothing resumes
        time.sleep(0.3)
        assert r.node.wd.mode == "relaxed" and r.node.wd.hold_resumes == 0
    assert states
    for st in states:
        assert st.mode == "relaxed" and st.lifecycle == "active"  # torque stays on
        assert st.truth is not None and st.truth.fell is None
        # the goal is measured + g (hold - measured): a spring of g * kp towards the hold
        want = st.position_rad + 0.3 * (hold - st.position_rad)
        np.testing.assert_allclose(st.sent_rad, want, atol=VMAX * DT + 1e-6)
    assert np.max(np.abs(states[-1].position_rad - hold)) < 0.2


@pytest.mark.parametrize(
    "running",
    [
        {
            "cmd_timeout_ms": 250.0,
            "relax_after_ms": 200.0,
            "relax_action": "compliant",
            "torque_off_after_ms": 600.0,
        }
    ],
    indirect=True,
)
def test_torque_off_after_ms_turns_a_compliant_relax_off(running: Running) -> None:
    r = running
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        brain.paused.set()
        wait_for(lambda: r.node.wd.mode == "inactive", 3.0, "torque off")
    names = r.node.events.names()
    assert names.index("watchdog_hold") < names.index("relaxed") < names.index("torque_off_timeout")
    hold, off = r.event("watchdog_hold"), r.event("torque_off_timeout")
    assert 0.6 - 0.002 <= off["wall_time"] - hold["wall_time"] <= 0.6 + 3 * DT + SLACK_S
    time.sleep(0.05)
    assert latest(r).lifecycle == "inactive"
    assert r.node.status()["counters"]["torque_off_timeouts"] == 1


@pytest.mark.parametrize("running", [{"cmd_timeout_ms": 1000.0}], indirect=True)
def test_a_call_past_its_deadline_is_not_executed_and_says_so(running: Running) -> None:
    r = running
    # the caller's deadline on the body's clock (one host: the same monotonic clock) passed
    ok, words = r.client.call("estop", timeout_s=5.0, deadline_s=time.monotonic() - 0.5)
    assert not ok and "late" in words and "not executed" in words, words
    assert r.node.wd.mode == "inactive" and r.node.wd.estop_reason is None
    late = r.event("service_late")
    assert "estop" in late["reason"] and "past its deadline" in late["reason"]
    assert r.node.status()["counters"]["svc_late"] == 1
    # a deadline still ahead: done
    ok, words = r.client.call("estop", timeout_s=5.0, deadline_s=time.monotonic() + 2.0)
    assert ok and r.node.wd.mode == "estop", words
    assert r.call("clear_estop")[0]
    # an old caller (REQUEST version 1: no deadline) is still served
    v1 = bytearray(m.encode_request(""))
    v1 = bytearray(v1[: m.HEADER_SIZE + 4])  # version 1: no deadline fields, no text
    magic, schema, _v, flags, count, seq, stamp = m.HEADER.unpack_from(v1, 0)
    m.HEADER.pack_into(v1, 0, magic, schema, 1, flags, count, seq, stamp)
    replies = list(r.client.session.get(r.keys.service("status"), payload=bytes(v1), timeout=5))
    assert replies and replies[0].ok is not None
    _h, ok, text = m.decode_ack(replies[0].ok.payload.to_bytes())
    assert ok and json.loads(text)["mode"] == "inactive"
    # a budget that is not a number of ms: one clear refusal, nothing done
    bad = bytearray(m.encode_request("", ttl_ms=100.0))
    struct.pack_into("<d", bad, m.HEADER_SIZE + 4 + 8, -3.0)
    replies = list(r.client.session.get(r.keys.service("estop"), payload=bytes(bad), timeout=5))
    assert replies and replies[0].ok is not None
    _h, ok, text = m.decode_ack(replies[0].ok.payload.to_bytes())
    assert not ok and "malformed estop request" in text and "ttl_ms" in text, text
    assert r.node.wd.mode == "inactive"


# Not a watchdog test: a generous timeout keeps a stall of this process's threads (node, fake
# brain and test share one interpreter lock) from holding the robot mid-test.
@pytest.mark.parametrize("running", [{"cmd_timeout_ms": 1000.0}], indirect=True)
def test_services_status_tare_estop(running: Running) -> None:
    r = running
    ok, text = r.call("status")
    status = json.loads(text)
    assert ok and status["mode"] == "inactive" and status["robot"] == "small14"
    assert status["lifecycle"] == "inactive"
    assert {"rx_ok", "rx_bad", "rx_stale", "command_ignored"} <= set(status["counters"])
    assert status["events"][0]["event"] == "started"
    ok, words = r.call("tare", '{"samples": 3}')
    assert ok, words
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        ok, words = r.call("tare")
        assert not ok and "following the brain" in words
        ok, words = r.call("estop")
        assert ok
        wait_for(lambda: latest(r).lifecycle == "inactive", 2.0, "torque off")
        ok, words = r.call("enable")
        assert not ok and "e-stop" in words and "clear_estop" in words
        assert r.node.wd.mode == "estop"
        ok, _ = r.call("clear_estop")
        assert ok and r.node.wd.mode == "inactive"
        ok, words = r.call("enable")
        assert ok, words
        try:
            wait_for(lambda: r.node.wd.mode == "active", 5.0, "active again")
        except AssertionError:
            raise AssertionError(f"not active again: {r.node.events.last(4)}") from None
        names = r.node.events.names()
        for e in ("started", "enabled", "rearmed", "estop", "estop_cleared", "brain_present"):
            assert e in names


# Not a watchdog test: a generous timeout keeps a stall of this process's threads (node, fake
# brain and test share one interpreter lock) from holding the robot mid-test.
@pytest.mark.parametrize("running", [{"relax_action": "relax"}], indirect=True)
def test_protection_stop_holds_then_torque_off_and_waits_for_the_joint_to_cool(
    running: Running,
) -> None:
    from sim_backend.devices import SimServoBus

    r = running
    bus = r.node.body.bus
    assert isinstance(bus, SimServoBus)
    i = r.node.description.joint_names.index("J3")
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        bus.set_temperature("J3", 60.0)  # past warn (57)
        wait_for(lambda: "protection_warn" in r.node.events.names(), 2.0, "warn")
        assert r.node.body.safety.speed_scale[i] == 1.0
        bus.set_temperature("J3", 66.0)  # past derate (63), below stop (69)
        wait_for(lambda: "protection_derate" in r.node.events.names(), 2.0, "derate")
        assert r.node.wd.mode == "active"  # derating only slows J3
        assert 0.0 < r.node.body.safety.speed_scale[i] < 1.0
        assert np.all(np.delete(r.node.body.safety.speed_scale, i) == 1.0)
        bus.set_temperature("J3", 70.0)  # the stop threshold, before the servo's own 72 °C
        wait_for(lambda: "relaxed" in r.node.events.names(), 3.0, "relaxed")
        names = r.node.events.names()
        assert names.index("protection_warn") < names.index("protection_derate")
        assert names.index("protection_stop") < names.index("protection_hold")
        assert names.index("protection_hold") < names.index("relaxed")
        assert "J3 (left knee)" in r.event("protection_hold")["reason"]
        # torque off, although this body's relax action is "relax": the servo must cool
        wait_for(lambda: bus.state.value == "inactive", 2.0, "torque off")
        ok, words = r.call("enable")
        assert not ok and "still hot" in words and "J3 (left knee)" in words, words
        assert r.node.wd.mode == "relaxed" and bus.state.value == "inactive"
        status = json.loads(r.call("status")[1])
        assert "J3" in status["protection_stop"]
        bus.set_temperature("J3", 40.0)
        time.sleep(0.05)  # a cycle reads the cooled servo
        ok, words = r.call("enable")
        assert ok, words
        wait_for(lambda: r.node.wd.mode == "active", 3.0, "active again")
        assert r.node.body.safety.speed_scale[i] == 1.0
        assert json.loads(r.call("status")[1])["protection_stop"] is None


@pytest.mark.parametrize("running", [{"cmd_timeout_ms": 1000.0}], indirect=True)
def test_bus_fault_torque_off_keeps_serving_then_recovers(running: Running) -> None:
    r = running
    bus = r.node.body.bus
    sensor = r.node.body.sensor
    q0 = latest(r).position_rad.copy()
    broken = threading.Event()
    real_read = bus._read

    def read(out: Any) -> None:
        if broken.is_set():
            raise CommunicationError(bus.name, "no reply from J3 (injected)")
        real_read(out)

    bus._read = read  # type: ignore[method-assign]
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        broken.set()
        wait_for(lambda: r.node.wd.mode == "fault", 2.0, "fault")
        assert "no reply from J3" in r.event("fault")["reason"]
        r.states.drain()
        time.sleep(0.1)
        st = latest(r)  # still publishing
        assert st.mode == "fault" and st.lifecycle == "fault"
        assert np.all(np.isnan(st.sent_rad))
        ok, text = r.call("status")
        assert ok and json.loads(text)["mode"] == "fault"
        ok, words = r.call("enable")  # the bus still fails: refused, still in fault
        assert not ok and "J3" in words
        broken.clear()
        ok, words = r.call("enable")  # recovered, re-armed
        assert ok, words
        wait_for(lambda: r.node.wd.mode == "active", 5.0, "active after the fault")
        # a sensor fault holds the robot (torque stays on)
        real_ft = sensor._read

        def ft_read(out: Any) -> None:
            raise CommunicationError(sensor.name, "stream lost (injected)")

        sensor._read = ft_read  # type: ignore[method-assign]
        wait_for(lambda: r.node.wd.mode == "hold", 2.0, "hold on a sensor fault")
        assert "stream lost" in r.event("sensor_fault")["reason"]
        assert bus.state.value == "active"
        sensor._read = real_ft  # type: ignore[method-assign]


# ---------------------------------------------------------------------- out of process

BRAIN = """
import math, sys, time
import numpy as np
from robot_runtime.transport import messages as m
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import REALTIME, Link, LinkSettings, Mailbox
endpoint, prefix, offset = sys.argv[1], sys.argv[2], float(sys.argv[3])
keys = Keys(prefix)
link = Link(LinkSettings(connect=(endpoint,)), keys, "brain")
box = Mailbox()
link.subscribe(keys.state, box)
pub = link.publisher(keys.command, REALTIME)
link.announce("brain")
goal, seq, stamp, sseq = None, 0, math.nan, 0
deadline = time.monotonic()
while True:
    item = box.take()
    if item is not None:
        h, st = m.decode_state(item[0], 14)
        stamp, sseq = h.stamp, h.seq
        if goal is None and np.all(np.isfinite(st.position_rad)):
            goal = st.position_rad.copy()
            goal[[6, 13]] += offset
            print("brain ready", flush=True)
    if goal is not None:
        seq += 1
        pub.put(m.encode_command(m.Command(goal, sseq, stamp), seq, time.monotonic()))
    deadline += 0.005
    time.sleep(max(0.0, deadline - time.monotonic()))
"""


def _python(*args: str, **kw: Any) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, text=True, **kw)


BODY = "from robot_runtime.remote.body_cli import main; main()"


def _stop(p: subprocess.Popen[str]) -> None:
    if p.poll() is None:
        p.kill()
    p.wait(10)


def _wait_line(p: subprocess.Popen[str], timeout_s: float) -> str:
    assert p.stdout is not None
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(p.stdout.readline()), daemon=True)  # type: ignore[union-attr]
    t.start()
    t.join(timeout_s)
    assert out and out[0], f"no line from pid {p.pid} within {timeout_s} s"
    return out[0]


def _first_after(log: Path, names: tuple[str, ...], after: float) -> dict[str, Any] | None:
    for rec in read_events(log):
        if rec["event"] in names and rec["wall_time"] >= after:
            return rec
    return None


def test_body_process_with_a_killed_stopped_and_restarted_brain(tmp_path: Path) -> None:
    endpoint = free_endpoint()
    prefix = f"proc/{os.getpid()}"
    keys = Keys(prefix)
    log = tmp_path / "events.jsonl"
    relax_s = 0.5
    # 250 ms, not the default 100: body, fake brain and this test are three processes on a
    # shared machine, and a stall of the brain before the kill would rightly hold the robot
    cmd_timeout_s = 0.25
    body = _python(
        "-c", BODY, "--listen", endpoint, "--prefix", prefix, "--events", str(log),
        "--cmd-timeout-ms", str(cmd_timeout_s * 1e3), "--relax-after-ms", str(relax_s * 1e3),
        "--relax-action", "relax", "--rearm-ramp-s", "0.3",
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    brains: list[subprocess.Popen[str]] = []
    client: Link | None = None

    def brain(offset: float) -> subprocess.Popen[str]:
        p = _python("-c", BRAIN, endpoint, prefix, str(offset), stdout=subprocess.PIPE)
        brains.append(p)
        assert _wait_line(p, 30.0).strip() == "brain ready"
        return p

    try:
        ready = json.loads(_wait_line(body, 30.0))
        assert ready["event"] == "ready" and ready["endpoint"] == endpoint
        assert ready["prefix"] == prefix and ready["pid"] == body.pid
        client = Link(LinkSettings(connect=(endpoint,)), keys, "dashboard")
        states = FifoBox(capacity=8192)
        client.subscribe(keys.state, states)

        def mode() -> str:
            got = states.drain()
            if got:
                mode.last = m.decode_state(got[-1][0], N)[1].mode  # type: ignore[attr-defined]
            return mode.last  # type: ignore[attr-defined, no-any-return]

        mode.last = ""  # type: ignore[attr-defined]
        wait_for(lambda: mode() == "inactive", 10.0, "the body's STATE")

        # 1. a brain pushes, then is SIGKILLed
        b1 = brain(0.0)
        assert client.call("enable", timeout_s=5.0)[0]
        wait_for(lambda: mode() == "active", 5.0, "active")
        time.sleep(0.2)
        assert mode() == "active"
        t_kill = time.time()
        b1.send_signal(signal.SIGKILL)
        b1.wait(5)
        wait_for(lambda: _first_after(log, ("relaxed",), t_kill) is not None, 5.0, "relaxed")
        hold = _first_after(log, ("watchdog_hold", "brain_lost"), t_kill - 0.01)
        relaxed = _first_after(log, ("relaxed",), t_kill)
        assert hold is not None and relaxed is not None
        assert hold["wall_time"] - t_kill <= cmd_timeout_s + 3 * DT + SLACK_S, hold
        assert relax_s - 0.002 <= relaxed["wall_time"] - hold["wall_time"] <= relax_s + 0.2
        assert "relax_action relax" in relaxed["reason"]

        # 2. a restarted brain is not obeyed until an enable
        b2 = brain(-0.15)
        status = json.loads(client.call("status", timeout_s=5.0)[1])
        ignored = status["counters"]["command_ignored"]

        def ignoring() -> bool:
            # the new brain's commands reach the body once its session's routes are up (a
            # loaded machine, the newest zenoh: more than the 0.3 s this once waited)
            nonlocal status
            status = json.loads(client.call("status", timeout_s=5.0)[1])
            return bool(status["counters"]["command_ignored"] > ignored + 20)

        wait_for(ignoring, 5.0, "the restarted brain's commands, ignored")
        assert status["mode"] == "relaxed"
        states.drain()
        time.sleep(0.1)
        before = [s for _, s in (m.decode_state(p, N) for p, _ in states.drain())]
        assert before and all(s.mode == "relaxed" for s in before)
        for s in before:  # compliant: following the measured positions, not the brain
            assert np.all(np.abs(s.sent_rad - s.position_rad) < VMAX * DT + 1e-9)
        t_enable = time.time()
        assert client.call("enable", timeout_s=5.0)[0]
        wait_for(
            lambda: _first_after(log, ("rearmed",), t_enable) is not None, 5.0, "rearmed again"
        )
        time.sleep(0.1)
        seen = [m.decode_state(p, N) for p, _ in states.drain()]
        armed = [(h, s) for h, s in seen if s.mode in ("rearm", "active")]
        assert armed and armed[0][1].mode == "rearm"
        _h0, s0 = armed[0]
        # the first target after the enable is the measured position: no jump
        np.testing.assert_allclose(s0.sent_rad, s0.position_rad, atol=1e-6)
        for (ha, sa), (hb, sb) in itertools.pairwise(armed):
            gap = (hb.seq - ha.seq) & 0xFFFFFFFF
            assert np.all(np.abs(sb.sent_rad - sa.sent_rad) <= VMAX * DT * gap + 1e-9)
        assert armed[-1][1].mode == "active"
        moved = armed[-1][1].sent_rad[list(ELBOWS)] - s0.sent_rad[list(ELBOWS)]
        assert np.all(moved < -0.05), moved  # it did go to the new brain's goal, smoothly

        # 3. the same brain SIGSTOPped during the push
        t_stop = time.time()
        b2.send_signal(signal.SIGSTOP)
        try:
            wait_for(lambda: _first_after(log, ("relaxed",), t_stop) is not None, 5.0, "relaxed")
            hold = _first_after(log, ("watchdog_hold", "brain_lost"), t_stop - 0.01)
            relaxed = _first_after(log, ("relaxed",), t_stop)
            assert hold is not None and relaxed is not None
            assert hold["event"] == "watchdog_hold"  # the lease is 1 s: the watchdog is first
            assert hold["wall_time"] - t_stop <= cmd_timeout_s + 3 * DT + SLACK_S, hold
            assert relax_s - 0.002 <= relaxed["wall_time"] - hold["wall_time"] <= relax_s + 0.2
        finally:
            b2.send_signal(signal.SIGCONT)
        time.sleep(0.3)  # it publishes again: still not obeyed
        assert json.loads(client.call("status", timeout_s=5.0)[1])["mode"] == "relaxed"
        b2.kill()
        b2.wait(5)

        body.send_signal(signal.SIGTERM)
        assert body.wait(15) == 0
        names = [r["event"] for r in read_events(log)]
        assert names[0] == "started" and names[-1] == "stopped"
    finally:
        if client is not None:
            client.close()
        for p in brains:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
            _stop(p)
        _stop(body)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--robot", "nope"], "unknown robot"),
        (["--listen", "tcp/0.0.0.0:7447"], "every interface"),
        (["--listen", "tcp/127.0.0.1"], "port"),
        (["--relax-action", "sleep"], "invalid choice"),
        (["--prefix", "a/*"], "prefix"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(args: list[str], words: str) -> None:
    p = subprocess.run(
        [sys.executable, "-c", BODY, *args], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2, p.stderr
    assert words in p.stderr and "Traceback" not in p.stderr
    assert p.stdout == ""


def test_cli_port_in_use_and_bad_zenoh_config(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ listen: [ }")
    p = subprocess.run(
        [sys.executable, "-c", BODY, "--zenoh-config", str(bad)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert p.returncode == 2 and "bad.json5" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        p = subprocess.run(
            [sys.executable, "-c", BODY, "--listen", endpoint, "--duration", "1"],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert endpoint in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
