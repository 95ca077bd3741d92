"""The body's watchdog as pure logic: time is an argument, no clock, no devices."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_runtime.remote.watchdog import Transition, Watchdog, WatchdogConfig

TIMEOUT_S = 0.1
RELAX_S = 1.0
RAMP_S = 0.5


def _wd(**kw: object) -> Watchdog:
    cfg = dict(cmd_timeout_ms=100.0, relax_after_ms=1000.0, rearm_ramp_s=RAMP_S)
    cfg.update(kw)  # type: ignore[arg-type]
    return Watchdog(WatchdogConfig(**cfg))  # type: ignore[arg-type]


def _events(trs: list[Transition]) -> list[str]:
    return [tr.event for tr in trs]


def _active(wd: Watchdog, t0: float = 0.0) -> float:
    """Enable at ``t0``, stream commands every 5 ms until active; returns the time."""
    assert wd.enable(t0)[0]
    assert _events(wd.step(t0)) == ["enabled"]
    t = t0
    while wd.mode != "active":
        assert wd.command(t)
        wd.step(t)
        t += 0.005
        assert t < t0 + RAMP_S + 0.1
    return t


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("cmd_timeout_ms", 0.0),
        ("cmd_timeout_ms", -1.0),
        ("cmd_timeout_ms", math.nan),
        ("relax_after_ms", -5.0),
        ("relax_after_ms", math.inf),
        ("rearm_ramp_s", 0.0),
        ("relax_action", "sleep"),
        ("cmd_timeout_ms", "100"),
        ("stall_grace", "yes"),
        ("hold_resume", 1),
        ("compliant_gain", 0.0),
        ("compliant_gain", 1.5),
        ("compliant_gain", "0.3"),
        ("torque_off_after_ms", -1.0),
        ("torque_off_after_ms", 500.0),  # not after relax_after_ms (1000)
    ],
)
def test_config_names_the_bad_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        WatchdogConfig(**{field: value})  # type: ignore[arg-type]


def test_not_enabled_ignores_and_counts_commands() -> None:
    wd = _wd()
    for k in range(10):
        assert not wd.command(k * 0.005)
        assert wd.step(k * 0.005) == []
    assert wd.mode == "inactive"
    assert wd.ignored == 10


def test_enable_ramps_from_hold_with_no_jump() -> None:
    wd = _wd()
    hold = np.array([0.1, -0.2, 0.3])
    cmd = np.array([0.5, 0.4, -0.3])
    assert wd.enable(1.0)[0]
    assert wd.mode == "rearm"
    assert wd.ramp(1.0) == 0.0  # no command yet: hold
    t = 1.02
    prev = hold.copy()
    fractions = []
    while True:
        assert wd.command(t)
        trs = wd.step(t)
        a = wd.ramp(t)
        fractions.append(a)
        goal = hold + a * (cmd - hold)
        # never a jump: the goal moves at most |cmd - hold| * dt / ramp per cycle
        assert np.all(np.abs(goal - prev) <= np.abs(cmd - hold) * 0.005 / RAMP_S + 1e-12)
        prev = goal
        if "rearmed" in _events(trs):
            break
        t += 0.005
        assert t < 1.02 + RAMP_S + 0.05
    assert fractions[0] == 0.0  # the ramp starts at the first command, from the hold pose
    assert np.all(np.diff(fractions) >= 0.0)
    assert wd.mode == "active" and wd.ramp(t) == 1.0
    assert t - 1.02 == pytest.approx(RAMP_S, abs=0.006)


def test_hold_exactly_after_cmd_timeout() -> None:
    wd = _wd()
    t = _active(wd)
    wd.command(t)
    assert wd.step(t + TIMEOUT_S - 1e-6) == []
    assert wd.mode == "active"
    trs = wd.step(t + TIMEOUT_S + 1e-6)
    assert _events(trs) == ["watchdog_hold"]
    assert wd.mode == "hold"
    assert "100 ms" in trs[0].reason and "timeout" in trs[0].reason
    assert wd.holds == 1


def test_a_stall_of_the_body_counts_one_period_of_it() -> None:
    wd = _wd()
    t = _active(wd)
    wd.command(t)
    resume = t + 0.25  # the body's loop did not run for 250 ms
    wd.stalled(resume, 0.25, 0.005)
    trs = wd.step(resume)
    assert _events(trs) == ["body_stalled"] and wd.mode == "active"
    assert "250 ms" in trs[0].reason and "5 ms of it count" in trs[0].reason
    assert wd.stalls == 1
    # the command queued behind the stall keeps it active
    assert wd.command(resume + 0.002)
    assert wd.step(resume + 0.002 + TIMEOUT_S - 1e-6) == [] and wd.mode == "active"
    # a brain that went silent is held once the body listened for the timeout in vain
    wd2 = _wd()
    t2 = _active(wd2)
    wd2.command(t2)
    wd2.stalled(t2 + 0.25, 0.25, 0.005)
    forgiven = 0.245
    assert _events(wd2.step(t2 + forgiven + TIMEOUT_S - 1e-6)) == ["body_stalled"]
    trs = wd2.step(t2 + forgiven + TIMEOUT_S + 1e-6)
    assert _events(trs) == ["watchdog_hold"]
    assert "245 ms of host stalls not counted" in trs[0].reason


def test_a_command_that_came_before_the_stall_leaves_it_forgiven() -> None:
    """The node takes its queue after it reports the stall: a command stamped before the
    resume is taken then, and must not count the stall against the brain again."""
    wd = _wd()
    t = _active(wd)
    wd.command(t)
    resume = t + 0.3
    wd.stalled(resume, 0.3, 0.005)
    assert wd.command(t + 0.002)  # arrived before the stall, taken after it
    assert _events(wd.step(resume)) == ["body_stalled"] and wd.mode == "active"
    assert wd.step(resume + 0.05) == [] and wd.mode == "active"


def test_stalls_in_a_row_add_up() -> None:
    """A dead brain behind a body that stalls every cycle is still held: each 60 ms gap
    counts one 4.5 ms period, so the 100 ms timeout runs out at the 23rd stall."""
    wd = _wd()
    t = _active(wd)
    wd.command(t)
    now, stalls = t, 0
    while wd.mode == "active" and stalls < 30:
        now += 0.06
        stalls += 1
        wd.stalled(now, 0.06, 0.0045)
        wd.step(now)
    assert wd.mode == "hold" and stalls == 23, stalls
    # a command in between starts the count afresh
    wd2 = _wd()
    t2 = _active(wd2)
    wd2.command(t2)
    now = t2
    for k in range(40):
        now += 0.06
        wd2.stalled(now, 0.06, 0.005)
        if k % 10 == 0:
            wd2.command(now)
        wd2.step(now)
    assert wd2.mode == "active"


def test_without_stall_grace_the_stall_counts_against_the_brain() -> None:
    wd = _wd(stall_grace=False)
    t = _active(wd)
    wd.command(t)
    wd.stalled(t + 0.25, 0.25, 0.005)
    trs = wd.step(t + 0.25)
    assert _events(trs) == ["body_stalled", "watchdog_hold"] and wd.mode == "hold"
    assert "stall_grace off" in trs[0].reason


def test_a_stall_while_not_driven_changes_nothing() -> None:
    wd = _wd()
    wd.stalled(1.0, 0.3, 0.005)
    assert wd.step(1.0) == [] and wd.stalls == 1 and wd.mode == "inactive"
    # a lost presence token holds at once, stall or not
    t = _active(wd, 2.0)
    wd.brain(True, t)
    wd.stalled(t + 0.2, 0.2, 0.005)
    wd.brain(False, t + 0.2)
    assert _events(wd.step(t + 0.2))[-1] == "brain_lost" and wd.mode == "hold"


def test_rearm_without_commands_holds_after_timeout() -> None:
    wd = _wd()
    wd.enable(0.0)
    wd.step(0.0)
    assert wd.step(TIMEOUT_S - 1e-6) == [] and wd.mode == "rearm"
    assert _events(wd.step(TIMEOUT_S + 1e-6)) == ["watchdog_hold"]


def test_the_default_ladder_is_stop_not_limp() -> None:
    cfg = WatchdogConfig()
    assert cfg.relax_action == "compliant" and 0.0 < cfg.compliant_gain < 1.0
    assert cfg.torque_off_after_ms > cfg.relax_after_ms > cfg.cmd_timeout_ms
    assert cfg.hold_resume
    assert WatchdogConfig(torque_off_after_ms=0.0).torque_off_after_ms == 0.0  # never


@pytest.mark.parametrize("action", ["compliant", "torque_off", "relax"])
def test_relax_after_relax_after_ms(action: str) -> None:
    wd = _wd(relax_action=action)
    t = _active(wd)
    wd.command(t)
    t_hold = t + TIMEOUT_S + 0.001
    assert _events(wd.step(t_hold)) == ["watchdog_hold"]
    assert wd.step(t_hold + RELAX_S - 1e-6) == []
    trs = wd.step(t_hold + RELAX_S + 1e-6)
    assert _events(trs) == ["relaxed"] and wd.mode == "relaxed"
    assert action in trs[0].reason
    assert wd.relaxes == 1


def test_hold_never_resumes_on_stale_commands() -> None:
    wd = _wd(torque_off_after_ms=0.0)
    wd.brain(True, 0.0)
    wd.step(0.0)
    t = _active(wd)
    t += TIMEOUT_S + 0.01
    wd.step(t)
    assert wd.mode == "hold"
    for k in range(400):  # commands come back, through the relax and beyond, but they
        now = t + k * 0.005  # answer STATEs from before the hold (or none)
        assert not wd.command(now, t - 0.02 if k % 2 else math.nan)
        wd.step(now)
        assert wd.mode in ("hold", "relaxed")
    assert wd.mode == "relaxed"
    assert wd.ignored == 400
    # only an explicit enable re-arms, from a ramp that starts at 0
    assert wd.enable(t + 3.0)[0]
    assert wd.mode == "rearm" and wd.ramp(t + 3.0) == 0.0
    assert wd.command(t + 3.01)
    assert wd.ramp(t + 3.01) == 0.0


def test_brain_lost_holds_at_once() -> None:
    wd = _wd()
    wd.brain(True, 0.0)
    assert _events(wd.step(0.0)) == ["brain_present"]
    t = _active(wd, 0.1)
    wd.command(t)
    wd.brain(False, t + 0.001)
    assert wd.mode == "hold"  # at once, before any timeout
    trs = wd.step(t + 0.001)
    assert _events(trs) == ["brain_lost"] and trs[0].changed
    wd.brain(True, t + 0.5)
    assert _events(wd.step(t + 0.5)) == ["brain_present"]
    assert wd.mode == "hold"  # its return re-arms nothing


def test_estop_latches_until_cleared() -> None:
    wd = _wd()
    t = _active(wd)
    ok, _ = wd.estop(t, "operator")
    assert ok and wd.mode == "estop"
    assert _events(wd.step(t)) == ["estop"]
    ok, why = wd.enable(t + 0.1)
    assert not ok and "e-stop" in why and "clear_estop" in why
    assert wd.disable(t + 0.2)[0] and wd.mode == "estop"
    assert not wd.command(t + 0.3)
    wd.fault(t + 0.35, "bus gone")
    assert wd.mode == "estop"  # the e-stop stays the stronger state
    ok, _ = wd.clear_estop(t + 0.4)
    assert ok and wd.mode == "inactive"
    assert _events(wd.step(t + 0.4)) == ["fault", "estop_cleared"]
    assert wd.enable(t + 0.5)[0] and wd.mode == "rearm"


def test_fault_needs_an_enable() -> None:
    wd = _wd()
    t = _active(wd)
    wd.fault(t, "servo bus: timeout")
    assert wd.mode == "fault"
    wd.fault(t + 0.01, "servo bus: again")  # one event per fault
    assert _events(wd.step(t + 0.01)) == ["fault"]
    for k in range(100):
        assert not wd.command(t + 0.02 + k * 0.005)
        wd.step(t + 0.02 + k * 0.005)
    assert wd.mode == "fault"
    assert wd.disable(t + 1.0)[0] and wd.mode == "inactive"
    wd.fault(t + 1.1, "again")
    assert wd.enable(t + 1.2)[0] and wd.mode == "rearm"
    assert wd.fault_reason is None


def test_sensor_fault_holds_a_driven_body() -> None:
    wd = _wd()
    t = _active(wd)
    wd.sensor_fault(t, "F/T sensor: no sample")
    assert wd.mode == "hold"
    assert _events(wd.step(t)) == ["sensor_fault"]
    wd2 = _wd()
    wd2.sensor_fault(0.0, "x")
    assert wd2.mode == "inactive" and _events(wd2.step(0.0)) == ["sensor_fault"]


def test_disable_from_every_driven_mode() -> None:
    wd = _wd()
    _active(wd)
    assert wd.disable(2.0)[0] and wd.mode == "inactive"
    assert _events(wd.step(2.0)) == ["disabled"]
    assert wd.disable(2.1) == (True, "already disabled")


def _held(wd: Watchdog) -> float:
    """A present brain, active, then silent: the watchdog hold; returns its time."""
    wd.brain(True, 0.0)
    wd.step(0.0)
    t = _active(wd, 0.01)
    t_hold = t + TIMEOUT_S + 0.001
    assert "watchdog_hold" in _events(wd.step(t_hold)) and wd.mode == "hold"
    return t_hold


def test_a_watchdog_hold_resumes_on_the_same_brains_fresh_commands() -> None:
    wd = _wd()
    t_hold = _held(wd)
    # a command queued from before the hold (answering an older STATE) resumes nothing
    assert not wd.command(t_hold + 0.1, t_hold - 0.005)
    assert wd.mode == "hold"
    # one answering a STATE sent after the hold began, before relax_after: resume
    now = t_hold + 0.3
    assert wd.command(now, t_hold + 0.29)
    trs = wd.step(now)
    assert _events(trs) == ["hold_resumed"] and trs[0].mode == "rearm"
    assert "300 ms hold" in trs[0].reason and wd.hold_resumes == 1
    # through the re-arm ramp, from 0 (the measured positions) at the resume
    assert wd.ramp(now) == 0.0
    assert wd.ramp(now + RAMP_S / 2) == pytest.approx(0.5)
    k = now
    while wd.mode != "active":
        k += 0.005
        assert wd.command(k, k)
        wd.step(k)
        assert k < now + RAMP_S + 0.05
    assert wd.holds == 1 and wd.relaxes == 0


def test_no_resume_after_the_relax_only_enable() -> None:
    wd = _wd()
    t_hold = _held(wd)
    assert _events(wd.step(t_hold + RELAX_S + 1e-6)) == ["relaxed"]
    now = t_hold + RELAX_S + 0.01
    assert not wd.command(now, now - 0.001)
    wd.step(now)
    assert wd.mode == "relaxed" and wd.hold_resumes == 0
    assert wd.enable(now + 0.1)[0] and wd.mode == "rearm"


def test_a_fresh_command_just_before_relax_after_resumes() -> None:
    wd = _wd()
    t_hold = _held(wd)
    now = t_hold + RELAX_S - 1e-4
    assert wd.command(now, t_hold + 0.5) and wd.mode == "rearm"


@pytest.mark.parametrize("cause", ["presence_flap", "sensor_fault", "brain_lost", "off"])
def test_holds_that_do_not_resume_by_themselves(cause: str) -> None:
    wd = _wd(hold_resume=cause != "off")
    wd.brain(True, 0.0)
    wd.step(0.0)
    t = _active(wd, 0.01)
    if cause == "sensor_fault":
        wd.sensor_fault(t, "F/T sensor: gone")
    elif cause == "brain_lost":
        wd.brain(False, t)
        wd.brain(True, t + 0.05)  # a brain again: another session
    else:
        t += TIMEOUT_S + 0.001
        wd.step(t)
        if cause == "presence_flap":
            wd.brain(False, t + 0.01)
            wd.brain(True, t + 0.02)
    wd.step(t + 0.05)
    assert wd.mode == "hold"
    for k in range(50):
        now = t + 0.1 + k * 0.005
        assert not wd.command(now, now - 0.001)
        wd.step(now)
    assert wd.mode == "hold" and wd.hold_resumes == 0


def test_a_sensor_fault_during_a_watchdog_hold_forfeits_the_resume() -> None:
    wd = _wd()
    t_hold = _held(wd)
    wd.sensor_fault(t_hold + 0.05, "F/T sensor: gone")
    assert not wd.command(t_hold + 0.1, t_hold + 0.09)
    assert wd.mode == "hold"


@pytest.mark.parametrize("action", ["compliant", "relax"])
def test_torque_off_after_ms_from_the_hold(action: str) -> None:
    wd = _wd(relax_action=action, torque_off_after_ms=3000.0)
    t_hold = _held(wd)
    wd.step(t_hold + RELAX_S + 1e-6)
    assert wd.mode == "relaxed"
    assert wd.step(t_hold + 3.0 - 1e-6) == []
    trs = wd.step(t_hold + 3.0 + 1e-6)
    assert _events(trs) == ["torque_off_timeout"] and wd.mode == "inactive"
    assert wd.torque_offs == 1 and "3000 ms" in trs[0].reason
    assert wd.enable(t_hold + 3.5)[0]


def test_torque_off_after_ms_zero_never_and_torque_off_action_already_off() -> None:
    for kw in ({"torque_off_after_ms": 0.0}, {"relax_action": "torque_off"}):
        wd = _wd(**kw)
        t_hold = _held(wd)
        wd.step(t_hold + RELAX_S + 1e-6)
        for k in range(100):
            wd.step(t_hold + RELAX_S + 1.0 * k)
        assert wd.mode == "relaxed" and wd.torque_offs == 0, kw
