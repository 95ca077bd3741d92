"""The recording format (truncation, foreign files) and the zenoh recorder across a split run.

The split test runs three sessions, as on a bench: the body in a child process
(``robot_runtime body --backend sim --scenario push_forward``), the recorder in another
(``python -m robot_runtime.recording_cli record``) and the brain here, for 6 s.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from robot_runtime.description import load_description
from robot_runtime.errors import RecordingError
from robot_runtime.recording import (
    COMMAND,
    FILE_HEADER_SIZE,
    RECORD_HEADER_SIZE,
    STATE,
    RecordingWriter,
    SeqCheck,
    check_sequences,
    make_header,
    read_recording,
)
from robot_runtime.recording_cli import main
from robot_runtime.transport import messages as msg


def small_recording(path: Path, n: int = 10) -> list[bytes]:
    """A recording of ``n`` STATE + ``n`` COMMAND messages; their payloads."""
    d = load_description("small14")
    writer = RecordingWriter(path, make_header(d, prefix="robots/small14", source="test"))
    payloads = []
    for k in range(1, n + 1):
        st = msg.State.empty(14)
        st.t = k * 0.005
        p_state = msg.encode_state(st, k, float(k))
        p_cmd = msg.encode_command(msg.Command(np.full(14, 0.1 * k), k, float(k)), k, float(k))
        writer.write(STATE, float(k), p_state)
        writer.write(COMMAND, float(k) + 0.5, p_cmd)
        payloads += [p_state, p_cmd]
    writer.close()
    return payloads


def test_round_trip_keeps_every_byte(tmp_path: Path) -> None:
    path = tmp_path / "r.rrlog"
    payloads = small_recording(path)
    rec = read_recording(path)
    assert rec.tail is None
    assert [r.payload for r in rec.records] == payloads
    assert rec.header["robot"] == "small14"
    assert rec.header["columns_crc"] == msg.columns_crc(tuple(rec.header["columns"]))
    assert rec.counts()["state"] == rec.counts()["command"] == 10
    assert all(c.missing == 0 for c in check_sequences(rec).values())


@pytest.mark.parametrize("into", [3, RECORD_HEADER_SIZE + 100])
def test_a_file_cut_mid_record_is_read_up_to_its_last_whole_record(
    tmp_path: Path, into: int, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "r.rrlog"
    small_recording(path)
    data = path.read_bytes()
    whole = read_recording(path).records
    # the start of the 8th record
    offset = len(data) - sum(RECORD_HEADER_SIZE + len(r.payload) for r in whole[7:])
    cut = tmp_path / "cut.rrlog"
    cut.write_bytes(data[: offset + into])
    rec = read_recording(cut)
    assert [r.payload for r in rec.records] == [r.payload for r in whole[:7]]
    assert rec.tail is not None and "record 8" in rec.tail and "7 whole records kept" in rec.tail
    assert "cut" in rec.tail


def test_a_corrupt_tail_is_reported_not_returned(tmp_path: Path) -> None:
    path = tmp_path / "r.rrlog"
    small_recording(path)
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF  # inside the last payload
    path.write_bytes(bytes(data) + bytes(40))  # and a zero-filled tail, as after a crash
    rec = read_recording(path)
    assert len(rec.records) == 19
    assert rec.tail is not None and "fails its CRC" in rec.tail


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (None, "truncated header"),
        (b"RRLO", "truncated header"),
        (b"PK\x03\x04 a zip file, not a recording", "not a robot-runtime recording"),
        (b"", "empty file"),
    ],
)
def test_a_truncated_header_or_a_foreign_file_is_one_clear_error(
    tmp_path: Path, content: bytes | None, words: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.rrlog"
    if content is None:  # cut inside the header's JSON blob
        small_recording(tmp_path / "ok.rrlog")
        content = (tmp_path / "ok.rrlog").read_bytes()[: FILE_HEADER_SIZE + 50]
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=words) as exc:
        read_recording(path)
    assert str(path) in str(exc.value)
    assert main(["replay", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err and str(path) in err
    assert "Traceback" not in err


def test_replay_cli_missing_file_exit_2_no_traceback(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "robot_runtime.recording_cli", "replay", str(tmp_path / "no")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2
    assert "no such recording" in done.stderr and "Traceback" not in done.stderr


def test_sequence_check_counts_gaps_restarts_and_repeats() -> None:
    s = SeqCheck()
    for seq in (1, 2, 3, 6, 7, 7, 1, 2, 0xFFFFFFFF, 0):
        s.add(seq)
    # 3 -> 6 misses 2; 7 -> 7 a repeat; 7 -> 1 a restart; 2 -> 2**32-1 a backward jump
    # (a repeat); 2**32-1 -> 0 wraps
    assert (s.missing, s.gaps, s.restarts, s.repeats) == (2, 1, 1, 2)


# ------------------------------------------------------------------------- across the split


def test_split_recording_has_every_command_and_row_and_replays_identically(
    tmp_path: Path,
) -> None:
    from robot_runtime.control.params import load_params
    from robot_runtime.remote.brain_cli import BodyProcess, free_port
    from robot_runtime.remote.brain_node import BrainSettings, run_brain
    from robot_runtime.replay import replay
    from robot_runtime.scenario import load_scenario
    from robot_runtime.transport.keys import Keys
    from robot_runtime.transport.link import LinkSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "split.rrlog"
    body = BodyProcess(
        [sys.executable, "-m", "robot_runtime", "body", "--backend", "sim",
         "--scenario", "push_forward", "--listen", endpoint,
         "--events", str(tmp_path / "body_events.jsonl"), "--duration", "60",
         # a shared 2-core CI machine stalls a brain for ~100 ms now and then
         "--cmd-timeout-ms", "300"]
    )  # fmt: skip
    recorder: subprocess.Popen[str] | None = None
    try:
        endpoint = str(body.wait_ready()["endpoint"])
        recorder = subprocess.Popen(
            [sys.executable, "-m", "robot_runtime.recording_cli", "record", "--connect",
             endpoint, "--out", str(out), "--scenario", "push_forward", "--duration", "60"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert recorder.stderr is not None
        line = recorder.stderr.readline()
        assert "STATE flowing" in line, line
        sc = load_scenario("push_forward")
        description = load_description(sc.robot)
        params = load_params(sc.controller)
        brain = run_brain(
            description, params, LinkSettings(connect=(endpoint,)),
            Keys.for_robot(description.name), 6.0, sc.control_dt_s,
            # patient (default 0.15 s): a stall of the shared machine is not a hung body
            settings=BrainSettings(state_timeout_s=1.0),
        )  # fmt: skip
        assert brain.result.fault is None, brain.result.fault
        time.sleep(0.3)
        os.kill(recorder.pid, signal.SIGTERM)
        printed, _ = recorder.communicate(timeout=15)
        assert recorder.returncode == 0, printed
        assert "command" in printed and "telemetry" in printed
    finally:
        if recorder is not None and recorder.poll() is None:
            os.kill(recorder.pid, signal.SIGKILL)
            recorder.wait(5)
        body.stop()
    rec = read_recording(out)
    assert rec.tail is None
    counts = rec.counts()
    # one tick per STATE the brain took: two that arrived together are one tick (its
    # controller catches up: the run is 6 s of the body's clock all the same)
    ticks = len(brain.result.trace)
    assert 0.98 * 1200 <= ticks <= 1200
    assert counts["telemetry"] == ticks
    seq = check_sequences(rec)
    assert seq["telemetry"].missing == 0
    # lossless on loopback: link.py gives zenoh's DROP queues room for a stalled sender
    assert seq["state"].missing == 0
    assert seq["command"].missing == 0
    assert counts["command"] + seq["command"].missing == ticks + 20  # ticks + tare samples
    assert seq["state"].restarts == seq["command"].restarts == 0
    assert counts["health-body"] > 10 and counts["health-brain"] > 10
    report = replay(rec)
    assert report.identical, report.mismatch
    # every tick when no command was lost, else up to the first lost one
    assert report.ticks == ticks if seq["command"].missing == 0 else report.ticks > 0
    assert math.isfinite(report.speed)
