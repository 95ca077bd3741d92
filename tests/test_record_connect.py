"""``record --connect`` stores what replay needs, and replay says what to pass when it is not.

Three processes as a user's three shells: ``body --backend sim --scenario push_forward``,
``record --connect ... --out FILE`` (no ``--scenario``, no ``--controller``), then ``brain``;
``replay FILE`` passes its bit-for-bit check.  The same file without the brain's description
(as an older recorder wrote it) is refused in one line saying to pass ``--scenario``, and
replays with it.  Every process is ended by its pid in a finally.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from robot_runtime.recording import RecordingWriter, read_recording
from robot_runtime.remote.brain_cli import BodyProcess, free_port

CLI = [sys.executable, "-m", "robot_runtime"]

pytestmark = pytest.mark.slow


def run_cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL
    )


def without_brain_info(src: Path, dst: Path) -> None:
    """``src`` as a recorder without the brain's description would have written it."""
    rec = read_recording(src)
    writer = RecordingWriter(dst, rec.header)
    for r in rec.records:
        if r.stream_name == "event" and b'"brain_info' in r.payload:
            continue
        writer.write(r.stream, r.t, r.payload)
    writer.close()


def test_record_connect_without_scenario_replays_bit_identically(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "run.rrlog"
    body = BodyProcess(
        [*CLI, "body", "--backend", "sim", "--scenario", "push_forward", "--listen", endpoint,
         "--events", str(tmp_path / "body_events.jsonl"), "--duration", "300",
         # not a watchdog test: ~8 test sessions share 2 cores, a brain stalls for 0.5 s
         "--cmd-timeout-ms", "2000"]
    )  # fmt: skip
    recorder: subprocess.Popen[str] | None = None
    try:
        endpoint = str(body.wait_ready()["endpoint"])
        recorder = subprocess.Popen(
            [*CLI, "record", "--connect", endpoint, "--out", str(out), "--duration", "120"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert recorder.stderr is not None
        line = recorder.stderr.readline()
        assert "STATE flowing" in line, line
        time.sleep(1.0)  # the user switches to another shell
        brain = run_cli(
            "brain", "--robot", "small14", "--connect", endpoint, "--scenario", "push_forward",
            "--duration", "4", "--enable", "--out", str(tmp_path / "brain"), "--no-plots",
            "--state-timeout-ms", "2000",
        )  # fmt: skip
        assert brain.returncode == 0, brain.stderr
        time.sleep(0.5)
        os.kill(recorder.pid, signal.SIGINT)
        printed, _ = recorder.communicate(timeout=30)
        assert recorder.returncode == 0, printed
    finally:
        if recorder is not None and recorder.poll() is None:
            os.kill(recorder.pid, signal.SIGKILL)
            recorder.wait(5)
        body.stop()

    rec = read_recording(out)
    # the header knows nothing of the run: record was given no scenario
    assert rec.header["params"] is None and rec.header["control_dt_s"] is None
    infos = [e for e in rec.events() if e.get("event") == "brain_info"]
    assert len(infos) == 1, [e.get("event") for e in rec.events()]
    info = infos[0]["info"]
    assert info["scenario"] == "push_forward" and info["control_dt_s"] == 0.005
    assert info["params"] is not None

    done = run_cli("replay", str(out))
    assert done.returncode == 0, (done.stdout, done.stderr)
    assert "small14 / push_forward" in done.stdout, done.stdout
    # 4 s of control: 800 ticks, fewer when STATEs arrived together (the brain's controller
    # caught up: robot_runtime.loop.Plant), and the replay runs as many as the brain did
    ticks = len(np.load(tmp_path / "brain" / "trace.npz")["t"])
    assert 0.98 * 800 <= ticks <= 800
    assert f"replayed {ticks} ticks" in done.stdout, done.stdout
    assert "bit-identical on every tick" in done.stdout, done.stdout

    # an older file (no brain_info): one line saying what to pass, then it replays with it
    old = tmp_path / "old.rrlog"
    without_brain_info(out, old)
    done = run_cli("replay", str(old))
    assert done.returncode == 2, done
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert f"{old}: the recording has no scenario" in lines[0], lines[0]
    assert "pass --scenario NAME" in lines[0], lines[0]
    done = run_cli("replay", str(old), "--scenario", "push_forward")
    assert done.returncode == 0, (done.stdout, done.stderr)
    assert "bit-identical on every tick" in done.stdout, done.stdout
