"""Resetting the simulated body, and what a brain is told when the robot lies on the floor.

In-process (the node stepped by the test, no link): a sim body e-stopped under a brain's
enable falls; ``reset`` puts it back with the physics state of a freshly built body (bit for
bit), torque off, mode ``inactive``, the e-stop unlatched and the fall forgotten; the reset is
refused while the body follows a brain, and by a body without a simulated robot (emulated,
hardware), each saying why.

Out of process, as a user's shells with pauses between them: ``body --backend sim``, a brain
whose run ends with the torque off (the robot falls), a second brain that is told how to
reset (one line, no traceback), ``status`` showing the fall, ``reset``, then a third brain
that runs ``push_forward`` and steps.  Every process is ended by its pid in a finally.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robot_runtime.control.params import load_params
from robot_runtime.description import load_description
from robot_runtime.hal import Lifecycle
from robot_runtime.remote.body_node import BodyNode, build_backend, make_body_node
from robot_runtime.remote.brain_cli import BodyProcess, free_port
from robot_runtime.remote.events import EventLog
from robot_runtime.remote.watchdog import Watchdog, WatchdogConfig
from robot_runtime.scenario import load_scenario
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import LinkSettings

DT = 0.005
CLI = [sys.executable, "-m", "robot_runtime"]


# --------------------------------------------------------------------------- watchdog


def test_watchdog_reset_unlatches_estop_and_fault_but_not_a_driven_body() -> None:
    wd = Watchdog(WatchdogConfig())
    wd.estop(1.0, "operator e-stop")
    ok, words = wd.reset(2.0, "operator reset")
    assert ok and "e-stop unlatched" in words
    assert wd.mode == "inactive" and wd.estop_reason is None
    assert [t.event for t in wd.step(2.0)] == ["estop", "reset"]
    wd.fault(3.0, "servo bus: overload")
    assert wd.reset(4.0, "operator reset")[0] and wd.fault_reason is None
    assert wd.mode == "inactive"
    wd.enable(5.0)
    ok, words = wd.reset(6.0, "operator reset")
    assert not ok and wd.mode == "rearm"
    assert words.startswith("refused:") and "disable" in words


# -------------------------------------------------------------------------- in-process


def _node(tmp_path: Path, name: str) -> BodyNode:
    description = load_description("small14")
    scenario = load_scenario("stand")
    node = make_body_node(
        description,
        "sim",
        Keys.for_robot("small14"),
        LinkSettings(listen=("tcp/127.0.0.1:1",)),  # never opened: the test steps the node
        DT,
        WatchdogConfig(cmd_timeout_ms=100.0, relax_after_ms=100.0),
        EventLog(tmp_path / f"{name}.jsonl"),
        scenario=scenario,
        params=load_params(scenario.controller),
    )
    node._start()
    return node


def _world(node: BodyNode) -> Any:
    plant: Any = node.plant
    return plant.world


def test_reset_puts_a_fallen_sim_robot_back_as_a_fresh_body(tmp_path: Path) -> None:
    node = _node(tmp_path, "used")
    fresh = _node(tmp_path, "fresh")
    node.cycle()
    fresh.cycle()
    assert node._handle("enable", {}, time.monotonic())[0]
    node.cycle()
    assert node._handle("estop", {}, time.monotonic())[0]
    for _ in range(4000):  # 20 s of simulated time at most: it falls in about 3
        node.cycle()
        if node.fallen is not None:
            break
    assert node.fallen is not None, "the e-stopped robot did not fall"
    assert node.status()["fallen"]["t_s"] == node.fallen[0] > 0.0
    assert node.wd.mode == "estop"

    ok, words = node._handle("reset", {}, time.monotonic())
    assert ok, words
    assert "initial standing pose" in words and "e-stop unlatched" in words
    assert "enable" in words
    node.cycle()
    fresh.cycle()
    status = node.status()
    assert status["mode"] == "inactive" and status["fallen"] is None
    assert status["estop_reason"] is None
    assert node.body.bus.state is Lifecycle.INACTIVE and not node.body.estopped
    assert node.body_time() == 0.0 and node.state.truth is not None
    assert node.state.truth.fell is None
    # the physics state of a body built afresh, bit for bit
    w, f = _world(node), _world(fresh)
    assert w.time_s == f.time_s == 0.0
    assert np.array_equal(w.data.qpos, f.data.qpos)
    assert np.array_equal(w.data.qvel, f.data.qvel)
    assert np.array_equal(node.state.position_rad, fresh.state.position_rad)
    # the physics stands still until an enable, as at start
    node.cycle()
    assert node.body_time() == 0.0
    assert node._handle("enable", {}, time.monotonic())[0]
    node.cycle()
    assert node.body_time() > 0.0 and node.wd.mode == "rearm"
    names = [e["event"] for e in node.events.last(50)]
    assert "fell" in names and "reset" in names


def test_reset_is_refused_while_a_brain_drives(tmp_path: Path) -> None:
    node = _node(tmp_path, "driven")
    assert node._handle("enable", {}, time.monotonic())[0]
    node.cycle()
    ok, words = node._handle("reset", {}, time.monotonic())
    assert not ok and node.wd.mode == "rearm"
    assert "following a brain" in words and "disable" in words


@pytest.mark.parametrize(
    ("backend", "words"),
    [
        ("hardware", "a real robot's pose cannot be reset"),
        ("emulated", "restart `robot-runtime body --backend emulated`"),
    ],
)
def test_reset_is_refused_by_a_body_without_a_simulated_robot(
    tmp_path: Path, backend: str, words: str
) -> None:
    description = load_description("small14")
    scenario = load_scenario("stand")
    # the sim devices stand in for the backend's: what matters is that it has no reset
    parts = build_backend(
        "sim", description, DT, scenario=scenario, params=load_params(scenario.controller)
    )
    node = BodyNode(
        description,
        parts.body,
        parts.plant if backend == "emulated" else None,
        Keys.for_robot("small14"),
        LinkSettings(listen=("tcp/127.0.0.1:1",)),
        DT,
        WatchdogConfig(),
        EventLog(tmp_path / "events.jsonl"),
        backend=backend,
    )
    node._start()
    ok, text = node._handle("reset", {}, time.monotonic())
    assert not ok
    assert text.startswith(f"refused: reset is for the simulated body; this body is {backend}")
    assert words in text
    assert node.wd.mode == "inactive"


# ---------------------------------------------------------------------- out of process


def run_cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL
    )


def status(endpoint: str) -> dict[str, Any]:
    done = run_cli("status", "--connect", endpoint)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert isinstance(out, dict)
    return out


def brain(endpoint: str, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return run_cli(
        "brain", "--robot", "small14", "--connect", endpoint, "--scenario", "push_forward",
        "--enable", "--out", str(out), "--no-plots",
        # patient: a stall of the shared machine is not a hung body
        "--state-timeout-ms", "2000", *extra,
    )  # fmt: skip


@pytest.mark.slow
def test_torque_off_fall_then_reset_then_a_new_brain_steps(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    body = BodyProcess(
        [*CLI, "body", "--backend", "sim", "--scenario", "push_forward", "--listen", endpoint,
         "--events", str(tmp_path / "body_events.jsonl"), "--duration", "300",
         # not a watchdog test: ~8 test sessions share 2 cores, a brain stalls for 0.5 s
         "--cmd-timeout-ms", "2000"]
    )  # fmt: skip
    try:
        endpoint = str(body.wait_ready()["endpoint"])
        # a short run: it ends with the torque off, and the robot goes down
        first = brain(endpoint, tmp_path / "b1", "--duration", "2")
        assert first.returncode == 0, first.stderr
        deadline = time.monotonic() + 60.0
        while (st := status(endpoint))["fallen"] is None:
            assert time.monotonic() < deadline, "the robot did not fall after the torque-off"
            time.sleep(0.5)
        assert st["mode"] == "inactive" and st["fallen"]["t_s"] > 2.0, st
        time.sleep(1.0)  # the user reads, then starts another brain

        second = brain(endpoint, tmp_path / "b2", "--duration", "2")
        assert second.returncode == 1, second
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in second.stderr, second.stderr
        assert "the simulated robot has fallen (at " in lines[0], lines[0]
        assert f"run `robot-runtime reset --connect {endpoint}` then enable" in lines[0]
        assert not (tmp_path / "b2" / "summary.json").exists()  # nothing was run
        assert status(endpoint)["fallen"] is not None

        done = run_cli("reset", "--connect", endpoint)
        assert done.returncode == 0, done
        assert done.stdout.startswith("reset: ok: the simulated robot is back"), done.stdout
        st = status(endpoint)
        assert st["mode"] == "inactive" and st["fallen"] is None and st["t"] == 0.0, st
        time.sleep(1.0)

        third = brain(endpoint, tmp_path / "b3")
        assert third.returncode == 0, third.stderr
        summary = json.loads((tmp_path / "b3" / "summary.json").read_text())
        assert summary["status"] == "ok" and not summary["fell"], summary["fault"]
        # in-process `sim --scenario push_forward` makes 6 forward steps
        assert summary["step_count"] >= 4, summary["steps"]
        assert all(s["direction"] == "forward" for s in summary["steps"])
    finally:
        body.stop()
