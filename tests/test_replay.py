"""Replay of an in-process lockstep recording: bit-identical commands, and a check that fails.

The recording is made as ``sim --record`` makes it: the session's body wrapped by
:func:`robot_runtime.recording.attach_recording` (every read a STATE, every write a COMMAND,
each trace row a TELEMETRY), on ``push_forward`` (16 s of simulated time, about 1.5 s).
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import pytest

from robot_runtime.config import Table
from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import load_params
from robot_runtime.description import load_description
from robot_runtime.loop import LoopResult, run_closed_loop
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.recording import (
    FILE_HEADER_SIZE,
    MAGIC,
    read_header,
    read_recording,
)
from robot_runtime.recording_cli import main
from robot_runtime.registry import body_backend, body_options, operator_parser
from robot_runtime.replay import replay
from robot_runtime.scenario import load_scenario


def record_session(path: Path, scenario_name: str = "push_forward") -> LoopResult:
    """What ``sim --record PATH`` does: ``session.run_sim_session`` with the recorder's
    ``wrap_body`` and ``on_tick``."""
    from robot_runtime.recording import attach_recording

    sc = load_scenario(scenario_name)
    description = load_description(sc.robot)
    params = load_params(sc.controller)
    table = sc.operator or Table({}, sc.source, "operator")
    operator = operator_parser()(table, seed=sc.seed, envelope_n=params.push_envelope_n)
    controller = PaperController(SagittalModel.from_description(description), params)
    opts = body_options("sim")(physics_dt_s=sc.physics_dt_s, seed=sc.seed)
    robot = body_backend("sim")(description, controller, operator, sc.control_dt_s, opts)
    rec = attach_recording(
        path, description, params, sc.name, control_dt_s=sc.control_dt_s,
        duration_s=sc.duration_s, seed=sc.seed, mount=robot.mount,
    )  # fmt: skip
    result = run_closed_loop(
        description, params, rec.wrap_body(robot.body), robot.plant, robot.mount,
        sc.duration_s, sc.control_dt_s, controller=controller, on_tick=rec.on_tick,
    )  # fmt: skip
    rec.close(result)
    return result


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, LoopResult]:
    path = tmp_path_factory.mktemp("replay") / "push_forward.rrlog"
    return path, record_session(path)


def with_header(src: Path, dst: Path, change: dict[str, object]) -> None:
    """A copy of ``src`` whose header JSON has ``change`` applied (records untouched)."""
    data = src.read_bytes()
    header, offset = read_header(data, str(src))
    for key, value in change.items():
        section, _, field = key.partition(".")
        if field:
            header[section][field] = value
        else:
            header[section] = value
    blob = json.dumps(header, sort_keys=True).encode()
    fixed = struct.pack("<HHII", 1, 0, len(blob), zlib.crc32(blob))
    dst.write_bytes(MAGIC + fixed + blob + data[offset:])


def test_lockstep_recording_replays_bit_identically(
    lockstep: tuple[Path, LoopResult], capsys: pytest.CaptureFixture[str]
) -> None:
    path, result = lockstep
    assert result.fault is None and result.fell is None and len(result.steps) >= 3
    rec = read_recording(path)
    assert rec.tail is None
    assert rec.counts()["telemetry"] == len(result.trace) == 3200
    assert rec.counts()["state"] == rec.counts()["command"] == 3200 + 20  # + the tare samples
    report = replay(rec)
    assert report.identical, report.mismatch
    assert report.ticks == 3200 and report.tare_samples == 20
    assert report.other_columns == []  # every controller column of the trace, too
    assert report.speed > 5.0
    assert main(["replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "bit-identical on every tick" in out


def test_a_changed_controller_parameter_is_reported_as_a_mismatch(
    lockstep: tuple[Path, LoopResult], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = lockstep
    header, _ = read_header(path.read_bytes()[: FILE_HEADER_SIZE + 100_000], str(path))
    d_e = header["params"]["d_e"]
    changed = tmp_path / "changed.rrlog"
    with_header(path, changed, {"params.d_e": [d_e[0] * 1.01, d_e[1]]})
    report = replay(read_recording(changed))
    assert not report.identical
    assert report.mismatch is not None and "q_req differs first at tick" in report.mismatch
    assert main(["replay", str(changed)]) == 1
    out = capsys.readouterr().out
    assert "MISMATCH" in out and "joint J" in out


def test_a_recording_cut_mid_run_replays_up_to_the_cut(
    lockstep: tuple[Path, LoopResult], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = lockstep
    data = path.read_bytes()
    cut = tmp_path / "cut.rrlog"
    cut.write_bytes(data[: int(len(data) * 0.6) + 7])  # inside a record
    rec = read_recording(cut)
    assert rec.tail is not None and "cut" in rec.tail
    report = replay(rec)
    assert report.identical, report.mismatch
    assert 1000 < report.ticks < 3200
    assert main(["replay", str(cut)]) == 0
    err = capsys.readouterr().err
    assert "cut mid-record" in err


def test_replay_exports_every_tick_to_an_rrd(
    lockstep: tuple[Path, LoopResult], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import subprocess
    import sys

    path, result = lockstep
    rrd = tmp_path / "replay.rrd"
    assert main(["replay", str(path), "--export", str(rrd)]) == 0
    assert "bit-identical" in capsys.readouterr().out
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True)
    assert verify.returncode == 0, verify.stderr
    from tests.test_dashboard import _rows_by_entity

    _counts, distinct, _ = _rows_by_entity(rrd)
    assert distinct["/series/w_norm"] == len(result.trace)


def test_bad_dashboard_targets_are_one_clear_error(
    lockstep: tuple[Path, LoopResult], capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = lockstep
    assert main(["replay", str(path), "--export", "x.txt"]) == 2
    assert main(["replay", str(path), "--dashboard", "web", "--export", "x.rrd"]) == 2
    err = capsys.readouterr().err
    assert "must end in .rrd" in err and "not both" in err and "Traceback" not in err
