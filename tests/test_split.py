"""Body and brain as two processes over zenoh, through the command line.

- ``sim --split`` of ``push_forward`` (16 s in real time, run once for the module) steps like
  the in-process ``sim`` run and writes the same outputs plus a ``link`` section;
- SIGKILL of the body during a run: the brain stops commanding and reports within 200 ms
  (the acceptance figure), exits 1, no traceback;
- a wrong prefix, an unreachable endpoint, a malformed zenoh config: one line, exit 2,
  within a few seconds;
- the service commands against a running body, and a brain that waits for ``enable``.

Every process a test starts is ended by its pid in a finally (SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from robot_runtime.remote.brain_cli import BodyProcess, free_port
from robot_runtime.transport import messages as msg
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import Link, LinkSettings, Mailbox

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-m", "robot_runtime"]
#: What the brief promises for bad input: a clear error "within a few seconds".  The brain
#: waits 3 s for a body; the rest is Python start-up on a loaded machine.
BAD_INPUT_S = 8.0
#: The acceptance figure: from the body's death to the brain's report and its last command.
KILL_REPORT_S = 0.2


def run_cli(*args: str, timeout: float = 60.0) -> tuple[subprocess.CompletedProcess[str], float]:
    t0 = time.monotonic()
    done = subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL
    )
    return done, time.monotonic() - t0


def start_body(tmp: Path, *extra: str) -> tuple[BodyProcess, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    body = BodyProcess(
        [*CLI, "body", "--scenario", "stand", "--listen", endpoint,
         "--events", str(tmp / "body_events.jsonl"), "--duration", "300", *extra]
    )  # fmt: skip
    try:
        ready = body.wait_ready()
    except BaseException:
        body.stop()
        raise
    return body, str(ready["endpoint"])


@dataclass
class Lines:
    """A child's stderr lines with the monotonic time each was read (s)."""

    lines: list[tuple[float, str]]
    done: threading.Event

    @classmethod
    def follow(cls, stream: IO[str]) -> Lines:
        out = cls([], threading.Event())

        def read() -> None:
            for line in stream:
                out.lines.append((time.monotonic(), line.rstrip("\n")))
            out.done.set()

        threading.Thread(target=read, daemon=True).start()
        return out

    def wait_for(self, text: str, timeout: float) -> tuple[float, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, line in list(self.lines):
                if text in line:
                    return t, line
            time.sleep(0.01)
        raise AssertionError(f"no line with {text!r} in {timeout} s: {self.lines}")


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5.0)


# ----------------------------------------------------------------------- sim --split


@pytest.fixture(scope="module")
def split_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("split")
    inproc, _ = run_cli(
        "sim", "--scenario", "push_forward", "--out", str(tmp / "inproc"), "--no-plots"
    )
    assert inproc.returncode == 0, inproc.stderr
    split, wall = run_cli(
        # The watchdog at 250 ms, not 100, and the brain's patience 500 ms, not 150: CI
        # machines are shared, and a stall (seen: 96 ms) would rightly end the run.
        "sim", "--split", "--scenario", "push_forward", "--out", str(tmp / "split"),
        "--cmd-timeout-ms", "250", "--state-timeout-ms", "500", timeout=180.0,
    )  # fmt: skip
    return {
        "tmp": tmp,
        "inproc": json.loads((tmp / "inproc" / "summary.json").read_text()),
        "done": split,
        "wall_s": wall,
    }


def test_split_run_steps_like_the_in_process_run(split_run: dict[str, Any]) -> None:
    done = split_run["done"]
    assert done.returncode == 0, done.stderr
    summary = json.loads((split_run["tmp"] / "split" / "summary.json").read_text())
    ref = split_run["inproc"]
    assert summary["status"] == "ok" and not summary["fell"]
    assert abs(summary["step_count"] - ref["step_count"]) <= 1, (
        summary["step_count"],
        ref["step_count"],
    )
    assert summary["step_count"] >= 3
    assert all(s["direction"] == "forward" for s in summary["steps"])
    assert summary["duration_s"] == pytest.approx(16.0, abs=0.011)  # body time: whole periods
    # paced by the body in real time (16 s of control + bring-up), not lockstep
    assert summary["wall_s"] > 15.0
    print(f"\nsplit {summary['step_count']} steps, in-process {ref['step_count']}")


def test_split_run_writes_the_outputs_and_the_link_section(split_run: dict[str, Any]) -> None:
    out = split_run["tmp"] / "split"
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "session.png").is_file()
    trace = np.load(out / "trace.npz")
    # one tick per STATE, 16 s of the body's clock: a STATE lost or merged on a loaded host
    # costs a tick (the controller catches up), never control time
    ticks = len(trace["t"])
    assert 0.98 * 3200 <= ticks <= 3200
    assert trace["t"][-1] == pytest.approx(16.0 - 0.005, abs=0.011)
    link = summary["link"]
    assert link["rx_bad"] == 0 and link["body_lost"] is None
    assert link["rtt_ms"]["samples"] > 3000
    assert 0.0 < link["rtt_ms"]["p50"] < 20.0  # one body cycle (5 ms) plus the network
    assert link["rtt_ms"]["p99"] is not None
    # on a loaded machine the odd STATE may be late, never many
    assert link["state_gaps"]["states_missed"] < 0.02 * 3200
    assert link["deadline_misses"] < 0.02 * 3200
    assert link["commands"] >= ticks
    # the body ran in its own process and is gone now
    pid = link["split"]["body_pid"]
    assert pid != os.getpid()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    events = [json.loads(line) for line in (out / "body_events.jsonl").read_text().splitlines()]
    assert {"started", "stopped"} <= {e["event"] for e in events}
    print(f"\nlink {json.dumps({k: link[k] for k in ('rtt_ms', 'state_gaps', 'deadline_misses')})}")


# --------------------------------------------------------------------- the body dies


def test_killed_body_brain_stops_commanding_and_reports_within_200_ms(tmp_path: Path) -> None:
    # patient watchdog and state timeout: what is measured is the presence token, and a stall
    # of the shared machine before the kill must not end the run another way
    body, endpoint = start_body(tmp_path, "--cmd-timeout-ms", "500")
    brain: subprocess.Popen[str] | None = None
    watch: Link | None = None
    try:
        brain = subprocess.Popen(
            [*CLI, "brain", "--robot", "small14", "--connect", endpoint, "--enable",
             "--scenario", "stand", "--duration", "60", "--out", str(tmp_path / "brain"),
             "--no-plots", "--state-timeout-ms", "1000"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert brain.stderr is not None
        lines = Lines.follow(brain.stderr)
        # the brain is commanding once the body echoes its commands while active
        watch = Link(LinkSettings(connect=(endpoint,)), Keys.for_robot("small14"), "dashboard")
        box = Mailbox()
        watch.subscribe(watch.keys.state, box)
        deadline = time.monotonic() + 30.0
        echoed = 0
        while echoed < 200 and time.monotonic() < deadline:
            got = box.wait(0.5)
            if got is not None:
                _h, st = msg.decode_state(got[0], 14)
                echoed = st.cmd_seq if st.mode in ("active", "rearm") else 0
        assert echoed >= 200, lines.lines
        watch.close()
        watch = None
        t_kill = time.monotonic()
        os.kill(body.proc.pid, signal.SIGKILL)
        t_report, _line = lines.wait_for("presence token is gone", 5.0)
        assert brain.wait(20.0) == 1
        lines.done.wait(5.0)
    finally:
        if watch is not None:
            watch.close()
        if brain is not None:
            stop(brain)
        body.stop()
    text = "\n".join(line for _, line in lines.lines)
    assert "Traceback" not in text
    summary = json.loads((tmp_path / "brain" / "summary.json").read_text())
    link = summary["link"]
    assert summary["status"] == "fault" and "presence token is gone" in summary["fault"]
    report_s = t_report - t_kill
    lost_s = link["body_lost_monotonic_s"] - t_kill
    last_cmd_s = link["last_command_monotonic_s"] - t_kill
    print(
        f"\nkill -> report line {report_s * 1e3:.1f} ms, -> detection {lost_s * 1e3:.1f} ms, "
        f"-> last command {last_cmd_s * 1e3:.1f} ms"
    )
    assert report_s < KILL_REPORT_S
    assert lost_s < KILL_REPORT_S
    assert last_cmd_s < KILL_REPORT_S
    assert link["last_command_monotonic_s"] <= link["body_lost_monotonic_s"]


# ------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def stand_body(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    body, endpoint = start_body(tmp_path_factory.mktemp("stand"))
    try:
        yield endpoint
    finally:
        body.stop()


def _one_clear_line(done: subprocess.CompletedProcess[str], took: float, *words: str) -> None:
    assert done.returncode == 2, (done.returncode, done.stderr)
    assert took < BAD_INPUT_S, took
    assert "Traceback" not in done.stderr
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, done.stderr
    for w in words:
        assert w in errors[0], errors[0]


def test_wrong_prefix_is_one_clear_line_naming_the_prefixes(
    stand_body: str, tmp_path: Path
) -> None:
    done, took = run_cli(
        "brain", "--robot", "small14", "--prefix", "robots/nobody", "--connect", stand_body,
        "--enable", "--out", str(tmp_path), "--duration", "1",
    )  # fmt: skip
    _one_clear_line(done, took, "robots/nobody", "robots/small14")
    done, took = run_cli("status", "--prefix", "robots/nobody", "--connect", stand_body)
    _one_clear_line(done, took, "robots/nobody", "robots/small14")


def test_unreachable_endpoint_is_one_clear_line(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    done, took = run_cli(
        "brain", "--robot", "small14", "--connect", endpoint, "--enable", "--out", str(tmp_path)
    )
    _one_clear_line(done, took, endpoint, "nothing answers")
    done, took = run_cli("status", "--connect", endpoint)
    _one_clear_line(done, took, endpoint)


def test_malformed_zenoh_config_is_one_clear_line(stand_body: str, tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', connect: [ }")
    done, took = run_cli(
        "brain", "--robot", "small14", "--connect", stand_body, "--zenoh-config", str(bad),
        "--out", str(tmp_path),
    )  # fmt: skip
    _one_clear_line(done, took, str(bad))
    done, took = run_cli("enable", "--connect", stand_body, "--zenoh-config", str(bad))
    _one_clear_line(done, took, str(bad))


# ------------------------------------------------------------------ service commands


def _status(endpoint: str) -> dict[str, Any]:
    done, _ = run_cli("status", "--connect", endpoint)
    assert done.returncode == 0, done.stderr
    status = json.loads(done.stdout)
    assert isinstance(status, dict)
    return status


def test_service_commands_and_a_brain_that_waits_for_enable(tmp_path: Path) -> None:
    # this test is about the services: a stall of a loaded machine must not trip the watchdog
    body, endpoint = start_body(tmp_path, "--cmd-timeout-ms", "500")
    brain: subprocess.Popen[str] | None = None
    try:
        status = _status(endpoint)
        assert status["mode"] == "inactive" and status["prefix"] == "robots/small14"
        done, _ = run_cli("tare", "--connect", endpoint)
        assert done.returncode == 0 and done.stdout.startswith("tare: ok"), done
        brain = subprocess.Popen(
            [*CLI, "brain", "--robot", "small14", "--connect", endpoint, "--scenario", "stand",
             "--duration", "1", "--out", str(tmp_path / "brain"), "--no-plots",
             "--state-timeout-ms", "1000"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert brain.stderr is not None
        lines = Lines.follow(brain.stderr)
        lines.wait_for("waiting for the body to be enabled", 30.0)
        time.sleep(0.3)
        assert brain.poll() is None  # it waits: it does not enable by itself
        assert _status(endpoint)["mode"] == "inactive"
        done, _ = run_cli("enable", "--connect", endpoint)
        assert done.returncode == 0 and done.stdout.startswith("enable: ok"), done
        assert brain.wait(30.0) == 0, lines.lines
        summary = json.loads((tmp_path / "brain" / "summary.json").read_text())
        assert summary["status"] == "ok" and summary["link"]["commands"] >= 200
        # the brain disabled the body at the end of its run
        assert _status(endpoint)["mode"] == "inactive"
        done, _ = run_cli("estop", "--connect", endpoint)
        assert done.returncode == 0 and done.stdout.startswith("estop: ok"), done
        assert _status(endpoint)["mode"] == "estop"
        done, _ = run_cli("enable", "--connect", endpoint)
        assert done.returncode == 1 and "refused" in done.stdout, done
        assert "estop" in done.stdout.replace("-", "") or "e-stop" in done.stdout, done.stdout
        done, _ = run_cli("clear-estop", "--connect", endpoint)
        assert done.returncode == 0, done
        done, _ = run_cli("disable", "--connect", endpoint)
        assert done.returncode == 0, done
        assert _status(endpoint)["mode"] == "inactive"
    finally:
        if brain is not None:
            stop(brain)
        body.stop()
