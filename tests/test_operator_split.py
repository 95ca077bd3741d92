"""The operator's split run through the wires: ``body --backend emulated`` (the real drivers
on byte-exact emulators, MuJoCo) beside the robot, ``brain`` on the host, ``record`` watching;
the brain dies in the middle of a push.

What must hold: the body holds, then turns torque off (its watchdog, docs/body.md); the
recording taken beside it is whole and shows the robot go from driven to held to relaxed; the
body keeps serving and exits cleanly when told to.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robot_runtime.recording import read_recording
from robot_runtime.remote.brain_cli import BodyProcess, free_port
from robot_runtime.remote.events import read_events
from robot_runtime.transport import messages as msg

CLI = [sys.executable, "-m", "robot_runtime"]
N = 14
#: The body's command timeout (ms): 250, not the default 100, so that a stall of this shared
#: 2-core machine before the kill does not hold the robot for another reason.
CMD_TIMEOUT_MS = 250
RELAX_AFTER_MS = 500
#: What a loaded machine may add to a deadline of the body's (s).
SLACK_S = 0.3


def _stop(p: subprocess.Popen[str] | None) -> None:
    if p is not None and p.poll() is None:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)


def _first(log: Path, names: tuple[str, ...], after: float) -> dict[str, Any] | None:
    for rec in read_events(log):
        if rec["event"] in names and float(rec["wall_time"]) >= after:
            return rec
    return None


@pytest.mark.slow
def test_brain_killed_mid_push_body_holds_then_torque_off_recording_whole(
    tmp_path: Path,
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "body_events.jsonl"
    rec_path = tmp_path / "split.rrlog"
    body = BodyProcess(
        [*CLI, "body", "--backend", "emulated", "--hardware", "emulated-dynamixel",
         "--scenario", "push_forward", "--listen", endpoint, "--events", str(log),
         "--duration", "120", "--cmd-timeout-ms", str(CMD_TIMEOUT_MS),
         "--relax-after-ms", str(RELAX_AFTER_MS), "--relax-action", "torque_off"]
    )  # fmt: skip
    recorder: subprocess.Popen[str] | None = None
    brain: subprocess.Popen[str] | None = None
    try:
        endpoint = str(body.wait_ready()["endpoint"])
        recorder = subprocess.Popen(
            [*CLI, "record", "--connect", endpoint, "--out", str(rec_path),
             "--scenario", "push_forward", "--duration", "120"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert recorder.stderr is not None
        line = recorder.stderr.readline()
        assert "STATE flowing" in line, line
        brain = subprocess.Popen(
            [*CLI, "brain", "--robot", "small14", "--connect", endpoint, "--enable",
             "--scenario", "push_forward", "--duration", "60", "--out", str(tmp_path / "brain"),
             "--no-plots", "--state-timeout-ms", "1000", "--quiet"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        # the brain drives for a while: the body's event log says when it took over
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and _first(log, ("rearmed",), 0.0) is None:
            time.sleep(0.05)
        assert _first(log, ("rearmed",), 0.0) is not None, list(read_events(log))
        time.sleep(2.0)  # into the push
        t_kill = time.time()
        os.kill(brain.pid, signal.SIGKILL)
        brain.wait(10)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and _first(log, ("relaxed",), t_kill) is None:
            time.sleep(0.05)
        hold = _first(log, ("watchdog_hold", "brain_lost"), t_kill - 0.01)
        relaxed = _first(log, ("relaxed",), t_kill)
        assert hold is not None and relaxed is not None, list(read_events(log))
        assert float(hold["wall_time"]) - t_kill <= CMD_TIMEOUT_MS * 1e-3 + SLACK_S, hold
        held_s = float(relaxed["wall_time"]) - float(hold["wall_time"])
        assert RELAX_AFTER_MS * 1e-3 - 0.002 <= held_s <= RELAX_AFTER_MS * 1e-3 + SLACK_S
        assert "torque_off" in str(relaxed["reason"])
        time.sleep(0.5)  # the recorder sees the relaxed robot
        os.kill(recorder.pid, signal.SIGTERM)
        _out, err = recorder.communicate(timeout=20)
        assert recorder.returncode == 0, err
        assert body.stop() == 0  # the body served on, and stops cleanly
    finally:
        _stop(brain)
        _stop(recorder)
        body.stop()
    names = [str(r["event"]) for r in read_events(log)]
    assert names[0] == "started" and names[-1] == "stopped", names
    assert "fault" not in names and "estop" not in names, names
    # the recording beside the robot is whole, and shows driven -> held -> relaxed
    rec = read_recording(rec_path)
    assert rec.tail is None
    states = [msg.decode_state(r.payload, N)[1] for r in rec.stream("state")]
    modes = [s.mode for s in states]
    assert "active" in modes and "hold" in modes and "relaxed" in modes, set(modes)
    i_active = max(i for i, m in enumerate(modes) if m == "active")
    i_hold = modes.index("hold", i_active)
    i_relax = modes.index("relaxed", i_hold)
    assert i_active < i_hold < i_relax
    assert all(m == "relaxed" for m in modes[i_relax:]), set(modes[i_relax:])
    # torque off at the end: no goal sent, the bus no longer active
    last = states[-1]
    assert np.all(np.isnan(last.sent_rad)), last.sent_rad
    assert last.lifecycle != "active", last.lifecycle
    assert rec.counts()["command"] > 200
