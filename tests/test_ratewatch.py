"""RateMonitor on synthetic tick times (no wall clock): the window, the events, the causes."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from robot_runtime.description import load_description
from robot_runtime.ratewatch import (
    BUS_RETRIES,
    LINK_ROUND_TRIP,
    OVERRUNS,
    RATE_FLOOR,
    RATE_LOW,
    RATE_OK,
    RateEvent,
    RateMonitor,
    check_floor,
)
from tests import test_body_node
from tests.test_body_node import FakeBrain, Running, enable_active, latest, wait_for

#: the body node's fixture (a node on the sim backend, its loop in a thread)
running = test_body_node.running

TARGET = 200.0


def feed(
    mon: RateMonitor,
    t0: float,
    seconds: float,
    hz: float,
    *,
    retries_every: int = 0,
    rtt_s: float = math.nan,
    overrun: bool = False,
) -> tuple[float, list[RateEvent]]:
    """Ticks at ``hz`` from ``t0`` for ``seconds``; returns the next tick's time and the events."""
    out: list[RateEvent] = []
    n = round(seconds * hz)
    for k in range(n):
        retries = 1 if retries_every and k % retries_every == 0 else 0
        out.extend(mon.tick(t0 + k / hz, retries=retries, rtt_s=rtt_s, overrun=overrun))
    return t0 + n / hz, out


def kinds(events: list[RateEvent]) -> list[str]:
    return [e.event for e in events]


def test_a_loop_at_its_rate_reports_nothing_and_measures_its_rate() -> None:
    mon = RateMonitor(TARGET)
    assert math.isnan(mon.achieved_hz)
    _t, events = feed(mon, 100.0, 5.0, TARGET)
    assert events == [] and mon.low is None and mon.stop is None
    assert mon.achieved_hz == pytest.approx(TARGET, abs=1.0)
    assert mon.warning() is None and mon.episodes == 0


def test_a_slower_loop_is_not_judged_before_the_window_is_full() -> None:
    mon = RateMonitor(TARGET)
    _t, events = feed(mon, 0.0, 0.99, 20.0)
    assert events == [] and math.isnan(mon.achieved_hz)


def test_rate_low_once_per_episode_with_the_overruns_cause_then_rate_ok() -> None:
    mon = RateMonitor(TARGET, floor_fraction=0.0)
    t, events = feed(mon, 0.0, 2.0, TARGET)
    t, events = feed(mon, t, 3.0, 150.0, overrun=True)  # 0.75 of the target, for 3 s
    assert kinds(events) == [RATE_LOW]
    low = events[0]
    assert low.cause == OVERRUNS and low.target_hz == TARGET
    assert low.achieved_hz < 0.9 * TARGET
    assert "ticks overran" in low.detail and "no tick for" not in low.detail
    assert mon.achieved_hz == pytest.approx(150.0, abs=1.0)
    warning = mon.warning()
    assert warning is not None and OVERRUNS in warning and "of 200 Hz" in warning
    assert "rate low" in low.words and "likely cause: overruns" in low.words
    t, events = feed(mon, t, 2.0, TARGET)
    assert kinds(events) == [RATE_OK] and events[0].cause is None
    assert mon.low is None and mon.warning() is None
    # a second episode is reported again
    t, events = feed(mon, t, 2.0, 100.0)
    assert kinds(events) == [RATE_LOW] and mon.episodes == 2


def test_between_low_and_ok_no_event_flickers() -> None:
    mon = RateMonitor(TARGET)
    t, _ = feed(mon, 0.0, 2.0, TARGET)
    t, events = feed(mon, t, 2.0, 170.0)
    assert kinds(events) == [RATE_LOW]
    t, events = feed(mon, t, 3.0, 185.0)  # above 0.9, below 0.95: still the same episode
    assert events == [] and mon.low is not None


def test_bus_retries_outrank_the_other_causes() -> None:
    mon = RateMonitor(TARGET, floor_fraction=0.0)
    t, _ = feed(mon, 0.0, 1.5, TARGET)
    _t, events = feed(mon, t, 2.0, 15.0, retries_every=2, rtt_s=0.04, overrun=True)
    assert kinds(events) == [RATE_LOW]
    assert events[0].cause == BUS_RETRIES
    assert "bus retries in the last 1 s" in events[0].detail


def test_a_new_cause_within_an_episode_is_a_new_rate_low() -> None:
    """A loop slowed by its host (overruns) that then loses bus replies says so; the same
    cause again is not repeated, and it is still one episode."""
    mon = RateMonitor(TARGET, floor_fraction=0.0)
    t, _ = feed(mon, 0.0, 1.5, TARGET)
    t, events = feed(mon, t, 2.0, 140.0, overrun=True)
    assert [(e.event, e.cause) for e in events] == [(RATE_LOW, OVERRUNS)]
    _t, events = feed(mon, t, 2.0, 100.0, retries_every=4, overrun=True)
    assert [(e.event, e.cause) for e in events] == [(RATE_LOW, BUS_RETRIES)]
    assert mon.episodes == 1 and mon.low is not None and mon.low.cause == BUS_RETRIES
    warning = mon.warning()
    assert warning is not None and "(bus retries)" in warning and "100 of 200 Hz" in warning


def test_a_long_round_trip_is_the_link() -> None:
    mon = RateMonitor(TARGET, floor_fraction=0.0)
    t, _ = feed(mon, 0.0, 1.5, TARGET, rtt_s=0.0005)
    _t, events = feed(mon, t, 2.0, 140.0, rtt_s=0.040)
    assert kinds(events) == [RATE_LOW] and events[0].cause == LINK_ROUND_TRIP
    assert "ms on average" in events[0].detail
    # a round trip shorter than the period is not the cause
    mon = RateMonitor(TARGET, floor_fraction=0.0)
    t, _ = feed(mon, 0.0, 1.5, TARGET, rtt_s=0.0005)
    _t, events = feed(mon, t, 2.0, 140.0, rtt_s=0.002)
    assert events[0].cause == OVERRUNS


def test_below_the_floor_for_one_second_requests_a_stop_once() -> None:
    mon = RateMonitor(TARGET)  # the default floor: 0.5 of the target
    assert mon.floor_hz == pytest.approx(100.0)
    t, _ = feed(mon, 0.0, 2.0, TARGET)
    t_slow = t
    t, events = feed(mon, t, 4.0, 15.0, retries_every=3)
    assert kinds(events) == [RATE_LOW, RATE_FLOOR]
    stop = events[1]
    assert mon.stop is stop and stop.cause == BUS_RETRIES
    # the window rate falls under 100 Hz about 0.5 s into the slow part; then 1 s more
    assert 1.4 <= stop.now_s - t_slow <= 1.6
    assert stop.words.startswith("rate below floor (") and "cause: bus retries" in stop.words
    assert "floor 100 Hz" in stop.words
    # once per episode: back to the rate, then a new episode may stop again
    t, events = feed(mon, t, 2.0, TARGET)
    assert kinds(events) == [RATE_OK] and mon.stop is None
    _t, events = feed(mon, t, 3.0, 15.0)
    assert kinds(events) == [RATE_LOW, RATE_FLOOR]


def test_a_single_stall_is_not_a_floor_stop() -> None:
    """A host stall of 0.8 s holds the window's rate under the floor for 0.2 s only (the
    body's watchdog is what answers a stall), and even a 3 s stall recovers within 1 s."""
    for stall in (0.8, 3.0):
        mon = RateMonitor(TARGET)
        t, _ = feed(mon, 0.0, 2.0, TARGET)
        t, events = feed(mon, t + stall, 3.0, TARGET)
        assert kinds(events) == [RATE_LOW, RATE_OK], stall
        assert mon.stop is None
        # the cause names the stretch without a tick (the window's worth at most): the
        # process was not run, which a count of overruns alone would not say
        low = events[0]
        assert low.cause == OVERRUNS, low
        assert f"no tick for {min(stall * 1e3 + 5, 1000):.0f} ms" in low.detail, low.detail
        assert "the process did not run" in low.detail


def test_a_stretch_spent_waiting_for_the_link_is_the_links() -> None:
    """The brain's tick after an outage waited 310 ms for its STATE: the cause is the link
    ("the link was silent"), not a process that was not run; the same gap without the wait
    stays the process's."""
    for waited, cause, words in (
        (0.31, LINK_ROUND_TRIP, "no input for 310 ms in the last 1 s: the link was silent"),
        (0.0, OVERRUNS, "the process did not run"),
    ):
        mon = RateMonitor(TARGET)
        t, _ = feed(mon, 0.0, 2.0, TARGET)
        t += 0.31
        events = list(mon.tick(t, waited_s=waited))
        t, more = feed(mon, t + 1 / TARGET, 2.0, TARGET)
        events += more
        assert kinds(events) == [RATE_LOW, RATE_OK], waited
        assert events[0].cause == cause and words in events[0].detail, events[0].detail


def test_half_speed_stays_clear_of_the_floor() -> None:
    """A machine at half speed that still makes 0.6 of the rate: low, never a stop."""
    mon = RateMonitor(TARGET)
    t, _ = feed(mon, 0.0, 1.0, TARGET)
    _t, events = feed(mon, t, 10.0, 0.6 * TARGET, overrun=True)
    assert kinds(events) == [RATE_LOW] and mon.stop is None


def test_floor_zero_never_stops_and_the_floor_is_configurable() -> None:
    mon = RateMonitor(TARGET, floor_fraction=0.0)
    _t, events = feed(mon, 0.0, 5.0, 10.0)
    assert kinds(events) == [RATE_LOW] and mon.stop is None
    mon = RateMonitor(TARGET, floor_fraction=0.8)
    t, _ = feed(mon, 0.0, 1.0, TARGET)
    _t, events = feed(mon, t, 4.0, 150.0)
    assert kinds(events) == [RATE_LOW, RATE_FLOOR]


def test_the_window_and_floor_time_are_arguments() -> None:
    mon = RateMonitor(100.0, window_s=0.5, floor_s=0.0)
    t, _ = feed(mon, 0.0, 0.5, 100.0)
    _t, events = feed(mon, t, 1.0, 10.0)
    assert kinds(events) == [RATE_LOW, RATE_FLOOR]
    assert mon.achieved_hz == pytest.approx(10.0, abs=2.0)


def test_reset_forgets_the_window_and_the_episode() -> None:
    mon = RateMonitor(TARGET)
    feed(mon, 0.0, 3.0, 10.0)
    assert mon.low is not None and mon.stop is not None
    mon.reset()
    assert mon.low is None and mon.stop is None and math.isnan(mon.achieved_hz)
    _t, events = feed(mon, 50.0, 0.9, 10.0)
    assert events == []


@pytest.mark.parametrize("bad", [-0.1, 0.9, 1.5, math.nan, math.inf])
def test_a_bad_floor_is_one_clear_error(bad: float) -> None:
    with pytest.raises(ValueError, match=r"--rate-floor: .* fraction of the target rate"):
        check_floor(bad, "--rate-floor")
    with pytest.raises(ValueError, match="rate floor"):
        RateMonitor(TARGET, floor_fraction=bad)


def test_bad_arguments_and_times_are_refused() -> None:
    with pytest.raises(ValueError, match="target_hz"):
        RateMonitor(0.0)
    with pytest.raises(ValueError, match="window_s"):
        RateMonitor(TARGET, window_s=0.0)
    with pytest.raises(ValueError, match="floor_s"):
        RateMonitor(TARGET, floor_s=-1.0)
    mon = RateMonitor(TARGET)
    mon.tick(1.0)
    with pytest.raises(ValueError, match="before the previous"):
        mon.tick(0.5)
    with pytest.raises(ValueError, match="not finite"):
        mon.tick(math.nan)


# ------------------------------------------------ `run` through the wires, a lossy servo bus


@pytest.mark.slow
def test_run_with_corrupted_replies_reports_rate_low_by_bus_retries_then_stops_at_the_floor(
    tmp_path: Path,
) -> None:
    """5 % of the servos' replies corrupted 2 s into control (issue 13: ``crc:5%@8`` took
    ``run`` to 15 Hz): the real command, in a subprocess, says ``rate_low`` with the cause
    ``bus retries`` while it runs (an event line and the status line), then holds and turns
    torque off at the floor, exit 1, ``stopped: rate below floor (...)``."""
    from sim_backend.emulated import EmulatedOptions
    from sim_backend.faults import parse_fault
    from tests.test_operator_cli import cli
    from tests.test_run import emulated_robot

    out = tmp_path / "out"
    names = load_description("small14").joint_names
    options = EmulatedOptions(stand=True, faults=(parse_fault("crc:5%@2", names),))
    with emulated_robot(tmp_path, options=options) as emu:
        result = cli(
            "run", "--hardware", emu.hardware, "--emulated", str(emu.ports), "--yes",
            "--no-listen", "--duration", "30", "--out", str(out),
            stdin="devnull", timeout_s=120.0,
        )  # fmt: skip
        torque = emu.any_torque_on()
    text = result.stdout
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 1, text + result.stderr
    # the first rate_low may name a loaded host (overruns) before the replies go bad
    lows = [x for x in text.splitlines() if ": rate_low: " in x]
    assert any("likely cause: bus retries" in x for x in lows), text
    # the status line warns (its cause is the episode's newest: either, by timing)
    assert any(" Hz | ⚠ rate low: " in x for x in text.splitlines()), text
    last = next(x for x in text.splitlines() if x.startswith("✗ run: "))
    assert last.startswith("✗ run: stopped: rate below floor ("), last
    assert "cause: bus retries" in last and "held, then torque off" in last, last
    assert not torque
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "fault" and "rate below floor" in summary["fault"]
    assert summary["duration_s"] < 15.0  # stopped, not run to its 30 s
    rate = summary["rate"]
    assert rate["rate_low_episodes"] >= 1 and rate["floor_fraction"] == 0.2  # the config's
    assert rate["floor_stop"].startswith("rate below floor (") and rate["bus_retries"] > 0
    events = [e["event"] for e in summary["events"]]
    assert "rate_low" in events and "rate_floor" in events
    i_floor = events.index("rate_floor")
    assert "hold" in events[i_floor:] and "torque_off" in events[i_floor:], events
    assert any(
        e["event"] == "rate_low" and "likely cause: bus retries" in e["reason"]
        for e in summary["events"]
    ), summary["events"]


# ------------------------------------------------------- the body node: a hold of its own


def test_a_body_whose_cycles_slow_down_holds_at_the_floor(running: Running) -> None:
    """Every cycle made 30 ms longer (a 5 ms period): the body logs ``rate_low`` (cause:
    overruns, its sim bus counts no retries), then at the floor (0.5 of 200 Hz for 1 s) a
    ``rate_floor`` and a hold it decides itself, while the brain still commands."""
    r = running
    node = r.node
    q0 = latest(r).position_rad.copy()
    with FakeBrain(r.endpoint, r.keys, q0) as brain:
        enable_active(r, brain)
        cycle = node.cycle

        def slow_cycle() -> None:
            cycle()
            time.sleep(0.03)

        node.cycle = slow_cycle  # type: ignore[method-assign]
        wait_for(lambda: "rate_floor_hold" in node.events.names(), 10.0, "the floor's hold")
        assert node.wd.mode in ("hold", "relaxed"), node.wd.mode
        assert brain.sent > 0 and not brain.paused.is_set()
        node.cycle = cycle  # type: ignore[method-assign]
    low, floor, hold = r.event("rate_low"), r.event("rate_floor"), r.event("rate_floor_hold")
    assert "likely cause: overruns" in low["reason"], low
    assert floor["reason"].startswith("rate below floor (") and "floor 100 Hz" in floor["reason"]
    assert hold["mode"] == "hold" and low["wall_time"] <= floor["wall_time"] <= hold["wall_time"]
    assert "watchdog_hold" not in node.events.names()  # the brain was never silent


# ------------------------------------------------------------------------ sim --realtime


def test_sim_realtime_that_loses_its_rate_stops_at_the_floor(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Every read of the simulated body made 20 ms slower: ``sim --realtime`` reports
    ``rate_low`` (overruns) on standard error, then holds at the floor and ends with the fault
    ``rate below floor (...)``, exit 1; ``--rate-floor 0`` lets the same run finish."""
    from robot_runtime.body import Body
    from robot_runtime.cli import main

    read = Body.read

    def slow_read(self: Body, t: float = math.nan) -> object:
        time.sleep(0.02)
        return read(self, t)

    monkeypatch.setattr(Body, "read", slow_read)
    argv = ["sim", "--scenario", "stand", "--duration", "6", "--realtime", "--no-plots"]
    code = main([*argv, "--out", str(tmp_path / "floor")])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "rate_low: rate low:" in err and "likely cause: overruns" in err, err
    s = json.loads((tmp_path / "floor" / "summary.json").read_text())
    assert s["status"] == "fault" and "rate below floor (" in s["fault"], s["fault"]
    events = [e["event"] for e in s["events"]]
    assert events.index("rate_low") < events.index("rate_floor") < events.index("hold")
    assert events[-1] == "torque_off"
    assert s["duration_s"] < 4.0  # 6 s asked at about 45 Hz: stopped within ~2 s of wall time
    # the floor is the command line's: 0 never stops
    code = main([*argv, "--duration", "1.2", "--rate-floor", "0", "--out", str(tmp_path / "no")])
    assert code == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "no" / "summary.json").read_text())
    assert "rate_low" in [e["event"] for e in s["events"]] and s["fault"] is None


def test_a_bad_rate_floor_on_the_command_line_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from robot_runtime.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["sim", "--scenario", "stand", "--realtime", "--rate-floor", "0.95"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--rate-floor: rate floor: 0.95 is not a fraction" in err, err


def test_the_hardware_config_carries_the_floor(tmp_path: Path) -> None:
    from robot_runtime.config import resolve
    from robot_runtime.errors import ConfigError
    from robot_runtime.hardware import load_hardware

    assert load_hardware("small14-dynamixel").rate_floor == 0.5  # the default
    assert load_hardware("emulated-dynamixel").rate_floor == 0.2
    assert load_hardware("emulated-mitcan").rate_floor == 0.2
    text = resolve("hardware", "emulated-dynamixel").read_text()
    for bad, words in (("0.9", "must be < 0.9"), ("-0.1", "must be >= 0"), ("'x'", "number")):
        path = tmp_path / "bad.toml"
        path.write_text(text.replace("rate_floor = 0.2", f"rate_floor = {bad}"))
        with pytest.raises(ConfigError, match=words) as exc:
            load_hardware(str(path))
        assert "hardware.rate_floor" in str(exc.value)


# ------------------------------------- the brain across a jittery link (tests/netlab, root)


@pytest.mark.slow
def test_a_brain_behind_a_jittery_link_reports_rate_low_by_the_link_round_trip(
    tmp_path: Path,
) -> None:
    """Body and brain in two network namespaces, 20 ± 10 ms each way through the bridge, on
    TCP (issue 13 measured a real-time factor of 0.69): the brain's tick rate falls to about
    0.7 of 200 Hz (STATEs arrive bunched: one tick takes the newest of each bunch) and it says
    ``rate_low`` with the cause ``link round trip`` while it runs; above its floor (0.5), it is
    not stopped, and its control time keeps the body's clock (``Plant.follows_time``)."""
    from tests.netlab import Netlab, root_problem

    problem = root_problem()
    if problem:
        pytest.fail(problem, pytrace=False)
    out = tmp_path / "brain"
    with Netlab(("body", "brain"), seed=13) as lab:
        endpoint = f"tcp/{lab.address('body')}:7447"
        body = lab.spawn(
            "body",
            [lab.python, "-m", "robot_runtime", "body", "--backend", "sim", "--scenario",
             "stand", "--duration", "120", "--listen", endpoint],
            ready=("event", "ready"), timeout_s=60.0,
        )  # fmt: skip
        try:
            lab.bridge.set(delay_ms=20.0, jitter_ms=10.0)
            done = lab.run(
                "brain",
                [lab.python, "-m", "robot_runtime", "brain", "--connect", endpoint, "--enable",
                 "--scenario", "stand", "--duration", "6", "--out", str(out), "--no-plots"],
                timeout_s=120.0,
            )  # fmt: skip
        finally:
            assert body.stop() == 0, body.text()
    assert done.returncode == 0, done.stderr
    said = [x for x in done.stderr.splitlines() if "brain: rate_low: " in x]
    assert said and "likely cause: link round trip" in said[0], done.stderr
    summary = json.loads((out / "summary.json").read_text())
    low = [e for e in summary["events"] if e["event"] == "rate_low"]
    assert low and "link round trip" in low[0]["reason"] and "ms on average" in low[0]["reason"]
    assert summary["status"] == "ok" and "rate_floor" not in [e["event"] for e in summary["events"]]
    # the ticks the event reports lost; control time on the body's clock all the same
    ticks = len(np.load(out / "trace.npz")["t"])
    assert ticks < 0.9 * 6.0 / 0.005, ticks
    assert summary["realtime_factor"] > 0.95 and summary["duration_s"] > 5.9, summary
