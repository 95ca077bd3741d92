"""The brain against a fake body made with :class:`~robot_runtime.transport.link.Link`
directly: malformed STATEs are counted and dropped, never used; the truth block and the round
trip come through; a body that holds, refuses, hangs or goes away is reported and no longer
commanded; a wrong prefix or an unreachable endpoint is a clear error within seconds.

Each test starts its fake body on its own free loopback port and closes it in a finally.
"""

from __future__ import annotations

import json
import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from numpy.typing import NDArray

from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.control.whole_body import initial_pose
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.errors import LinkError, MessageError
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.remote.brain_cli import free_port
from robot_runtime.remote.brain_node import (
    DERIVED,
    BrainResult,
    BrainSettings,
    LinkStats,
    StateFeed,
    derive_timeouts,
    run_brain,
)
from robot_runtime.transport import messages as msg
from robot_runtime.transport.keys import SERVICES, Keys
from robot_runtime.transport.link import REALTIME, Link, LinkSettings, Mailbox, ServiceQueue

DT = 0.005
FloatArray = NDArray[np.float64]


@pytest.fixture(scope="module")
def small14() -> RobotDescription:
    return load_description("small14")


@pytest.fixture(scope="module")
def params() -> ControllerParams:
    return load_params("small14")


@pytest.fixture(scope="module")
def q0(small14: RobotDescription, params: ControllerParams) -> FloatArray:
    ctrl = PaperController(SagittalModel.from_description(small14), params)
    return initial_pose(small14, ctrl)[1]


def garbage(n: int, q: FloatArray, seq: int) -> list[bytes]:
    """Payloads a brain must drop: each would move the measured joints by 0.3 rad if used."""
    bad = msg.State.empty(n)
    bad.position_rad[:] = q + 0.3
    bad.mode = "active"
    good = msg.encode_state(bad, seq, time.monotonic())
    version = bytearray(good)
    version[3] = 3
    magic = bytearray(good)
    magic[0:2] = b"XX"
    flags = bytearray(good)
    flags[4] = 0x02
    mode = bytearray(good)
    mode[msg.HEADER_SIZE + 8] = 99
    nan = msg.State.empty(n)
    nan.mode = "active"
    return [
        good[:-1],  # truncated
        good + b"\0" * 8,  # oversized
        good + b"\0" * 100_000,  # far oversized
        bytes(version),  # wrong version
        bytes(magic),
        bytes(flags),
        bytes(mode),
        good[: msg.HEADER_SIZE],  # header only
        b"",
        bytes(np.random.default_rng(seq).integers(0, 256, len(good), dtype=np.uint8)),
        msg.encode_command(msg.Command(q + 0.3), seq, 0.0),  # wrong schema on the state key
        msg.encode_state(msg.State.empty(n - 1), seq, 0.0),  # another robot's joint count
        msg.encode_state(nan, seq, 0.0),  # well formed, positions never read
    ]


@dataclass
class FakeBody:
    """A body made of a Link: STATE at 200 Hz at pose ``q``, services, echo of commands.

    ``script`` changes its behaviour: ``refuse`` (enable refused), ``self_enable`` (becomes
    active after 0.3 s by itself), ``hold_after`` (s after enable), ``hang_after`` (stops
    publishing, presence stays), ``vanish_after`` (closes its session), ``garbage`` (bad
    payloads around every third STATE while active), ``pause_after`` (stops everything for
    ``pause_s``, once, then goes on as if nothing happened: a short outage).
    """

    endpoint: str
    q: FloatArray
    prefix: str = "robots/small14"
    script: dict[str, float | str | bool] = field(default_factory=dict)
    mode: str = "inactive"
    sent_garbage: int = 0
    commands: list[tuple[float, int, FloatArray]] = field(default_factory=list)
    hold_seq: int | None = None
    stopped_s: float | None = None
    seq: int = 0
    paused: bool = False

    def __post_init__(self) -> None:
        keys = Keys(self.prefix)
        self.link = Link(LinkSettings(listen=(self.endpoint,)), keys, "body")
        self.link.announce("body")
        self.calls = ServiceQueue()
        self.link.serve(SERVICES, self.calls)
        self.cmd_box = Mailbox()
        self.link.subscribe(keys.command, self.cmd_box)
        self.pub = self.link.publisher(keys.state, REALTIME)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _answer(self, enabled_at: list[float]) -> None:
        for call in self.calls.drain():
            ok, text = True, ""
            if call.name == "enable":
                if self.script.get("refuse"):
                    ok, text = False, "e-stop is latched: clear it before enabling"
                else:
                    self.mode = "active"
                    enabled_at.append(time.monotonic())
            elif call.name in ("disable", "estop"):
                self.mode = "inactive" if call.name == "disable" else "estop"
            elif call.name == "status":
                wd_ms = self.script.get("watchdog_ms")  # (cmd_timeout_ms, relax_after_ms)
                watchdog = (
                    {"cmd_timeout_ms": wd_ms, "relax_after_ms": self.script["relax_ms"]}
                    if isinstance(wd_ms, float)
                    else None
                )
                text = json.dumps(
                    {
                        "mode": self.mode,
                        **({"watchdog": watchdog} if watchdog else {}),
                        "events": [
                            {
                                "event": "hold",
                                "mode": "hold",
                                "reason": "fake watchdog: no command",
                            },
                            {"event": "other", "mode": "active", "reason": "not this one"},
                        ],
                    }
                )
            self.link.answer(call, msg.encode_ack(ok, text))

    def _run(self) -> None:
        n = len(self.q)
        state = msg.State.empty(n, truth=True)
        state.position_rad[:] = self.q
        state.velocity_radps[:] = 0.0
        for a in (state.force_n, state.torque_nm, state.raw_force_n, state.raw_torque_nm):
            a[:] = 0.0
        assert state.truth is not None
        state.truth.tip_x, state.truth.tip_z, state.truth.support = 0.123, 0.2, 3
        state.lifecycle = "inactive"
        t = 0.0
        enabled_at: list[float] = []
        start = next_s = time.monotonic()
        k = 0
        while not self.stop.is_set():
            self._answer(enabled_at)
            got = self.cmd_box.take()
            if got is not None:
                h, cmd = msg.decode_command(got[0], n)
                self.commands.append((got[1], cmd.state_seq, cmd.goal_rad))
                state.cmd_seq, state.cmd_stamp = h.seq, h.stamp
            now = time.monotonic()
            if self.script.get("self_enable") and self.mode == "inactive" and now - start > 0.3:
                self.mode = "active"
                enabled_at.append(now)
            since = now - enabled_at[0] if enabled_at else -1.0
            hold = self.script.get("hold_after")
            if isinstance(hold, float) and since > hold and self.mode == "active":
                self.mode = "hold"
                self.hold_seq = self.seq + 1
            pause = self.script.get("pause_after")
            if isinstance(pause, float) and since > pause and not self.paused:
                self.paused = True
                self.stopped_s = time.monotonic()
                self.stop.wait(float(self.script.get("pause_s", 0.5)))
                next_s = time.monotonic()
            for what in ("hang_after", "vanish_after"):
                after = self.script.get(what)
                if isinstance(after, float) and since > after:
                    self.stopped_s = time.monotonic()
                    if what == "vanish_after":
                        self.link.close()
                    self.stop.wait()
                    return
            state.t = t
            state.wrench_stamp = t
            state.mode = self.mode
            self.seq += 1
            bad = self.script.get("garbage") and self.mode == "active" and k % 3 == 0
            if bad:
                junk = garbage(n, self.q, self.seq)
                for payload in junk[:6]:
                    self.pub.put(payload)
            self.pub.put(msg.encode_state(state, self.seq, time.monotonic()))
            if bad:
                for payload in junk[6:]:
                    self.pub.put(payload)
                self.sent_garbage += len(junk)
            k += 1
            t += DT
            next_s += DT
            time.sleep(max(0.0, next_s - time.monotonic()))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.link.close()


def _brain(
    small14: RobotDescription,
    params: ControllerParams,
    endpoint: str,
    duration_s: float = 1.0,
    prefix: str | None = None,
    enable: bool = True,
    reports: list[tuple[float, str]] | None = None,
    state_timeout_s: float = 1.0,
    derive: tuple[str, ...] = (),
) -> BrainResult:
    """A brain run against the fake body.  ``state_timeout_s`` is 1 s unless a test is about
    it (default 0.15 s): this process runs the fake body and the brain, and a stall of the
    shared machine must not pass for a hung body."""

    def report(line: str) -> None:
        if reports is not None:
            reports.append((time.monotonic(), line))

    return run_brain(
        small14,
        params,
        LinkSettings(connect=(endpoint,)),
        Keys.for_robot("small14", prefix),
        duration_s,
        DT,
        enable=enable,
        settings=BrainSettings(state_timeout_s=state_timeout_s, derive=derive),
        on_report=report,
    )


def _fake(q0: FloatArray, **script: float | str | bool) -> FakeBody:
    return FakeBody(f"tcp/127.0.0.1:{free_port()}", q0, script=dict(script))


def test_malformed_states_are_counted_and_dropped_never_used(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    fake = _fake(q0, garbage=True)
    try:
        out = _brain(small14, params, fake.endpoint)
        sent = fake.sent_garbage
    finally:
        fake.close()
    r = out.result
    assert r.fault is None, r.fault
    assert len(r.trace) == 200
    # every measured joint came from a valid STATE: the garbage would be 0.3 rad off
    n_j = len(small14.joints)
    i = r.columns.index(f"q_meas_{small14.joint_names[0]}")
    np.testing.assert_array_equal(r.trace[:, i : i + n_j], np.tile(q0, (len(r.trace), 1)))
    per_cycle = len(garbage(n_j, q0, 1))
    # counted: all but those sent after the brain's last look, or lost on a stalled machine
    # (zenoh drops rather than blocks, the brain's queue drops its oldest): never more
    assert sent >= 60 * per_cycle
    assert 0.8 * sent <= out.stats.rx_bad <= sent
    kinds = set(out.stats.bad_reasons)
    assert {"state version #; this build reads version # or #", "bad magic # (expected #)"} <= kinds
    assert out.stats.rx_ok >= 200
    # the truth block came through; the round trip was measured on echoes
    np.testing.assert_array_equal(r.column("tip_true_x"), 0.123)
    assert np.all(r.column("support") == 3)
    link = out.link_summary()
    assert link["rtt_ms"]["samples"] > 150
    assert 0.0 < link["rtt_ms"]["p50"] < 50.0
    # each command answers a STATE the fake sent, with finite goals
    assert fake.commands and all(np.all(np.isfinite(g)) for _, _, g in fake.commands)
    assert max(s for _, s, _ in fake.commands) <= fake.seq


def test_wrong_prefix_names_the_prefixes_seen(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    fake = _fake(q0)
    try:
        t0 = time.monotonic()
        with pytest.raises(LinkError) as err:
            _brain(small14, params, fake.endpoint, prefix="robots/other")
        took = time.monotonic() - t0
    finally:
        fake.close()
    text = str(err.value)
    assert "robots/other" in text and "robots/small14" in text, text
    assert took < 6.0
    assert not fake.commands


def test_unreachable_endpoint_is_a_link_error_within_seconds(
    small14: RobotDescription, params: ControllerParams
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="nothing answers"):
        _brain(small14, params, endpoint)
    assert time.monotonic() - t0 < 6.0


def test_refused_enable_is_a_bring_up_fault_with_the_body_words(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    fake = _fake(q0, refuse=True)
    try:
        out = _brain(small14, params, fake.endpoint)
    finally:
        fake.close()
    assert out.result.fault is not None
    assert "refused to enable: e-stop is latched" in out.result.fault
    assert not fake.commands


def test_a_body_that_holds_is_reported_and_no_longer_commanded(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    fake = _fake(q0, hold_after=0.4)
    try:
        out = _brain(small14, params, fake.endpoint, duration_s=4.0)
    finally:
        fake.close()
    fault = out.result.fault
    assert fault is not None and "mode hold" in fault and "fake watchdog" in fault, fault
    assert fake.hold_seq is not None
    # the brain commands on through the hold for ride_through_s (so that a watchdog hold can
    # resume), then no command answers a STATE that said hold
    ride = BrainSettings().ride_through_s
    after = [s for _, s, _ in fake.commands if s >= fake.hold_seq]
    assert after, "the brain stopped commanding at once: a short hold could never resume"
    assert max(after) - fake.hold_seq <= round(ride / DT) + 40, (max(after), fake.hold_seq)
    assert out.stats.body_holds == 1 and out.stats.body_resumed == 0
    assert any(e[1] == "body_hold" for e in out.result.events)
    # the body's own safe state is not escalated to an e-stop
    assert fake.mode == "hold"
    assert any(e[1] == "estop_not_sent" for e in out.result.events)


def test_a_hung_body_is_reported_after_the_state_timeout(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    fake = _fake(q0, hang_after=0.4)
    reports: list[tuple[float, str]] = []
    try:
        out = _brain(
            small14,
            params,
            fake.endpoint,
            duration_s=3.0,
            reports=reports,
            state_timeout_s=BrainSettings().state_timeout_s,
        )
        last_cmd = fake.commands[-1][0]
    finally:
        fake.close()
    assert out.result.fault is not None and "no valid STATE for" in out.result.fault
    assert fake.stopped_s is not None and reports
    assert "no valid STATE" in reports[0][1]
    latency = reports[0][0] - fake.stopped_s
    # the brain stops commanding at the state timeout, waits ride_through_s for STATE, then
    # reports: never before the hang (a stall of the machine just before it may make the
    # report come sooner than the timeout after it)
    limit_s = BrainSettings().state_timeout_s
    ride_s = BrainSettings().ride_through_s
    assert 0.0 <= latency < limit_s + ride_s + 0.25, latency
    assert f"(limit {limit_s * 1e3:.0f} ms)" in reports[0][1]
    assert last_cmd <= fake.stopped_s + 0.02
    names = [e[1] for e in out.result.events]
    assert "state_timeout" in names and "state_resumed" not in names
    # a body that misses STATE is never e-stopped by the brain: its watchdog holds
    assert "estop_not_sent" in names and "estop_not_delivered" not in names
    assert fake.mode != "estop"
    assert out.stats.outages == 1 and out.stats.outages_resumed == 0


def test_the_timeouts_are_derived_from_the_bodys_watchdog_and_the_round_trip(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    """A body whose watchdog holds after 400 ms and relaxes after 2 s: the brain's state
    timeout follows it (400 ms + 2 round trips + 50 ms, not the 1 s given) and so does the
    hang's report; the event says what was derived from what."""
    fake = _fake(q0, hang_after=0.4, watchdog_ms=400.0, relax_ms=2000.0)
    reports: list[tuple[float, str]] = []
    try:
        out = _brain(
            small14, params, fake.endpoint, duration_s=5.0, reports=reports,
            state_timeout_s=1.0, derive=DERIVED,
        )  # fmt: skip
    finally:
        fake.close()
    line = next(e[2] for e in out.result.events if e[1] == "timeouts")
    m = re.search(r"round trip ([\d.]+) ms: state timeout (\d+) ms", line)
    assert m is not None, line
    rtt_ms, limit_ms = float(m[1]), int(m[2])
    assert 0.0 < rtt_ms < 200.0
    assert limit_ms == round(400.0 + 2.0 * rtt_ms + 50.0), line
    assert "ride-through 2000 ms" in line and "service timeout 1000 ms" in line, line
    # the hang is reported with the derived limit, after the derived ride-through (2 s)
    assert reports and f"(limit {limit_ms} ms)" in reports[0][1], reports
    assert fake.stopped_s is not None
    assert reports[0][0] - fake.stopped_s > 2.0


def test_derived_timeouts_follow_their_rules_and_keep_what_was_given() -> None:
    given = BrainSettings(state_timeout_s=0.7, derive=("ride_through_s", "service_timeout_s"))
    wd = {"cmd_timeout_ms": 250.0, "relax_after_ms": 1500.0}
    out, line = derive_timeouts(given, wd, 0.2)
    assert out.state_timeout_s == 0.7  # given: kept
    assert out.ride_through_s == 1.5
    assert out.service_timeout_s == pytest.approx(2.0 * (0.2 + 2.0 * 0.2))  # over the floor
    assert "state timeout" not in line and "ride-through 1500 ms" in line
    out, _ = derive_timeouts(BrainSettings(derive=DERIVED), wd, 0.001)
    assert out.state_timeout_s == pytest.approx(0.25 + 0.002 + 0.05)
    assert out.service_timeout_s == 1.0  # the floor
    # a body that does not give its watchdog (or gives nonsense) keeps the fallbacks
    for said in (None, {}, {"cmd_timeout_ms": "fast", "relax_after_ms": math.nan}):
        out, line = derive_timeouts(BrainSettings(derive=DERIVED), said, math.nan)
        assert (out.state_timeout_s, out.ride_through_s) == (0.3, 1.0), said
        assert "no round trip" in line
    with pytest.raises(ValueError, match="unknown rate_floor"):
        BrainSettings(derive=("rate_floor",))


def test_a_short_outage_of_the_body_is_ridden_through_without_an_estop(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    fake = _fake(q0, pause_after=0.4, pause_s=0.6)
    try:
        out = _brain(
            small14,
            params,
            fake.endpoint,
            duration_s=2.0,
            state_timeout_s=BrainSettings().state_timeout_s,
        )
    finally:
        fake.close()
    assert fake.paused and fake.stopped_s is not None
    names = [e[1] for e in out.result.events]
    # the brain stopped commanding at its state timeout, then took the body back: no loss
    assert out.result.fault is None, (out.result.fault, out.result.events)
    assert names.count("state_timeout") == 1 and names.count("state_resumed") == 1, names
    assert out.stats.outages == 1 and out.stats.outages_resumed == 1
    assert "estop" not in names and fake.mode == "inactive"  # disabled at the end of the run
    # nothing was sent while the body was silent (past the state timeout)
    silent = [w for w, _, _ in fake.commands if fake.stopped_s + 0.35 < w < fake.stopped_s + 0.6]
    assert not silent, silent
    # the run went on after the outage
    assert max(w for w, _, _ in fake.commands) > fake.stopped_s + 0.9


def test_a_gap_of_state_while_enabling_is_waited_out(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    """The body goes silent right after it is enabled, for longer than the state timeout
    but less than the ride-through (a datagram link still opening on a lossy network): the
    brain commands nothing meanwhile, then runs as usual."""
    fake = _fake(q0, pause_after=0.0, pause_s=0.5)
    try:
        out = _brain(
            small14, params, fake.endpoint, duration_s=1.0, state_timeout_s=0.15
        )  # fmt: skip
    finally:
        fake.close()
    assert fake.paused and fake.stopped_s is not None
    assert out.result.fault is None, (out.result.fault, out.result.events)
    assert len(out.result.trace) > 150
    silent = [w for w, _, _ in fake.commands if fake.stopped_s < w < fake.stopped_s + 0.45]
    assert not silent, silent


def test_a_body_silent_past_the_ride_through_while_enabling_is_lost(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    fake = _fake(q0, hang_after=0.0)
    try:
        out = _brain(small14, params, fake.endpoint, duration_s=1.0, state_timeout_s=0.15)
    finally:
        fake.close()
    assert out.result.fault is not None and "while bringing the body up" in out.result.fault
    assert out.lost is not None and "limit 1000 ms, the ride-through" in out.lost


def test_a_vanished_body_is_reported_at_once(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    fake = _fake(q0, vanish_after=0.4)
    reports: list[tuple[float, str]] = []
    try:
        out = _brain(small14, params, fake.endpoint, duration_s=3.0, reports=reports)
    finally:
        fake.close()
    assert out.result.fault is not None
    assert fake.stopped_s is not None and reports
    assert out.stats.body_lost_s is not None and out.stats.last_command_s is not None
    assert out.stats.last_command_s < out.stats.body_lost_s
    latency = reports[0][0] - fake.stopped_s
    assert latency < 0.2, (latency, reports)
    # a lost body is not e-stopped (nor asked to): its own watchdog acts
    names = [e[1] for e in out.result.events]
    assert "estop_not_sent" in names and "estop_not_delivered" not in names


def test_without_enable_the_brain_waits_for_someone_else(
    small14: RobotDescription, params: ControllerParams, q0: FloatArray
) -> None:
    fake = _fake(q0, self_enable=True)
    try:
        out = _brain(small14, params, fake.endpoint, duration_s=0.5, enable=False)
    finally:
        fake.close()
    assert out.result.fault is None, out.result.fault
    assert len(out.result.trace) == 100
    assert [e[1] for e in out.result.events][:3] == ["configured", "waiting", "enabled"]


def test_messages_reject_what_the_fuzz_sends() -> None:
    """The fuzz payloads are bad for the decoder itself (so the brain test means something)."""
    q = np.zeros(14)
    for payload in garbage(14, q, 7)[:-1]:
        with pytest.raises(MessageError):
            msg.decode_state(payload, 14)
    assert math.isnan(msg.decode_state(garbage(14, q, 7)[-1], 14)[1].position_rad[0])


class _StubLink:
    """Just enough of a Link for a StateFeed: the STATE queue is fed by the test."""

    keys = Keys("robots/small14")

    def subscribe(self, key: str, box: object) -> None:
        self.box = box

    def watch_presence(self, callback: Callable[[str, bool], None], key: str) -> None:
        callback(key, True)


class _LateWaker(threading.Event):
    """A wake-up whose first wait returns ``late_s`` past its timeout (the host descheduled
    the brain); later waits run ``then`` (a STATE arriving, or nothing) first."""

    def __init__(self, late_s: float, then: Callable[[], object]) -> None:
        super().__init__()
        self.late_s, self.then, self.waits = late_s, then, 0

    def wait(self, timeout: float | None = None) -> bool:
        self.waits += 1
        assert timeout is not None
        if self.waits == 1:
            time.sleep(timeout + self.late_s)
            return False
        self.then()
        return True


def _feed() -> tuple[StateFeed, LinkStats, bytes]:
    n = 14
    stats = LinkStats(capacity=16)
    feed = StateFeed(_StubLink(), n, stats)  # type: ignore[arg-type]
    state = msg.State.empty(n)
    state.position_rad[:] = 0.0
    feed._queue.put(msg.encode_state(state, 1, time.monotonic()))
    assert feed.wait_next(0.1)
    return feed, stats, msg.encode_state(state, 2, time.monotonic())


def test_a_stall_of_the_brain_is_not_taken_for_a_hung_body() -> None:
    feed, stats, second = _feed()
    # woke 200 ms late, then the STATE queued behind the stall comes: not a lost body
    feed._queue.ready = _LateWaker(0.2, lambda: feed._queue.put(second))
    t0 = time.monotonic()
    assert feed.wait_next(0.1)
    assert stats.stalls == 1 and stats.summary()["brain_stalls"] == 1
    assert feed.header is not None and feed.header.seq == 2
    assert time.monotonic() - t0 >= 0.3
    # a body that sent nothing is still lost one state timeout after the brain woke
    feed2, stats2, _ = _feed()
    feed2._queue.ready = _LateWaker(0.2, lambda: time.sleep(0.1))
    assert not feed2.wait_next(0.1)
    assert stats2.stalls == 1
    age = feed2.age_s()
    assert 0.09 <= age < 0.3, age  # counted from the wake-up, not from the last STATE
    # a second stall with no STATE since the first is not forgiven: the body is hung
    feed2._queue.ready = _LateWaker(0.2, lambda: None)
    assert not feed2.wait_next(0.1)
    assert stats2.stalls == 1 and feed2.age_s() >= 0.3


def test_a_wait_that_ends_on_time_is_no_stall() -> None:
    feed, stats, _ = _feed()
    assert not feed.wait_next(0.05)
    assert stats.stalls == 0
    assert feed.age_s() >= 0.05
