"""Calibration: the file format (validation, exact round trip, atomic save with backups), the
pure conversions, and the procedures run on the simulated small14 (SimServoBus and
SimForceTorqueSensor over the MuJoCo world built from its description)."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import (
    IDENTITY_6,
    CalibrationAbortedError,
    CalibrationError,
    CalibrationFileError,
    FtCalibration,
    JointCalibration,
    Progress,
    RobotCalibration,
    apply_ft_matrix,
    calibrate_ft,
    calibration_from_description,
    capture_zero,
    format_calibration,
    joint_to_servo,
    list_backups,
    load_calibration,
    parse_calibration,
    recalibrate_joint,
    save_calibration,
    servo_to_joint,
    sweep_ranges,
    verify,
    wrench_to_ft_raw,
)
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.errors import ConfigError
from robot_runtime.hal import Lifecycle
from sim_backend.devices import SimForceTorqueSensor, SimServoBus
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld

T0 = datetime(2025, 3, 4, 5, 6, 7, tzinfo=UTC)
SIM_FT = FtCalibration("SIM-FT-1", "sim", (0.0,) * 6, IDENTITY_6)


@pytest.fixture(scope="module")
def small14() -> RobotDescription:
    return load_description("small14")


@pytest.fixture
def identity(small14: RobotDescription) -> RobotCalibration:
    """The calibration of the simulated small14 (servo frame == joint frame)."""
    return calibration_from_description(
        small14, "small14-sim", bus="servo", model="XL430-W250", ft=(SIM_FT,), created=T0
    )


def tricky(small14: RobotDescription) -> RobotCalibration:
    """A calibration with values that do not print short, a direction -1 and a full F/T."""
    base = calibration_from_description(small14, "unit-7", model="XL430-W250", created=T0)
    joints = []
    for i, j in enumerate(base.joints):
        lo, hi = j.lower_rad, j.upper_rad
        joints.append(
            replace(
                j,
                direction=-1 if i % 3 == 0 else 1,
                zero_offset_rad=(0.1 + 0.2) * (i - 7) / 3.0,
                lower_rad=lo + (hi - lo) / 7.0,
                upper_rad=hi - (hi - lo) / 11.0,
            )
        )
    ft = FtCalibration(
        "FT-0042",
        "FT300",
        tuple(1.0 / (k + 3) for k in range(6)),
        tuple(
            tuple(math.pi * (r + 1) if r == c else 1e-7 * (c - r) for c in range(6))
            for r in range(6)
        ),
    )
    return replace(base, joints=tuple(joints), ft=(ft,))


# ---------------------------------------------------------------------- the file format


def test_shipped_sim_file_is_the_identity(
    small14: RobotDescription, identity: RobotCalibration
) -> None:
    cal = load_calibration("small14-sim", small14)
    assert replace(cal, created=T0) == identity
    assert cal.created is not None and cal.created.tzinfo is not None
    assert [j.servo_id for j in cal.joints] == list(range(1, 15))
    assert {j.bus for j in cal.joints} == {"servo"}
    assert cal.ft_sensor("SIM-FT-1").matrix == IDENTITY_6


def test_round_trip_is_exact(tmp_path: Path, small14: RobotDescription) -> None:
    cal = tricky(small14)
    path = tmp_path / "unit-7.toml"
    result = save_calibration(cal, path, description=small14)
    assert result.backup is None
    assert result.calibration == cal
    back = load_calibration(path, small14)
    assert back == cal
    assert back.joint("J1").direction == -1
    assert back.ft[0].bias == cal.ft[0].bias


angles = st.floats(-6.0, 6.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(zero=angles, lo=angles, width=st.floats(1e-6, 6.0), direction=st.sampled_from([1, -1]))
def test_round_trip_of_any_joint_values(
    zero: float, lo: float, width: float, direction: int
) -> None:
    hi = lo + width
    if hi > 2.0 * math.pi:
        return
    j = JointCalibration("J1", "servo", 1, "XL430-W250", direction, zero, lo, hi)
    cal = RobotCalibration("u1", 1, (j,), (), "small14", T0)
    assert parse_calibration(format_calibration(cal), "<text>") == cal


def _edit(text: str, joint: str | None, action: Callable[[list[str]], list[str]]) -> str:
    """Apply ``action`` to the lines of one ``[[joints]]`` block (or of ``[calibration]``
    when ``joint`` is None)."""
    blocks = text.split("\n\n")
    for k, block in enumerate(blocks):
        lines = block.split("\n")
        if (joint is None and lines[0] == "[calibration]") or (
            lines[0] == "[[joints]]" and lines[1] == f'joint = "{joint}"'
        ):
            blocks[k] = "\n".join(action(lines))
            return "\n\n".join(blocks)
    raise AssertionError(f"no block for {joint}")


def set_key(key: str, value: str) -> Callable[[list[str]], list[str]]:
    return lambda lines: [f"{key} = {value}" if ln.startswith(f"{key} =") else ln for ln in lines]


def drop_key(key: str) -> Callable[[list[str]], list[str]]:
    return lambda lines: [ln for ln in lines if not ln.startswith(f"{key} =")]


def add_line(line: str) -> Callable[[list[str]], list[str]]:
    return lambda lines: [*lines, line]


@dataclass(frozen=True)
class Bad:
    joint: str | None  # block to edit
    action: Callable[[list[str]], list[str]]
    key: str  # dotted key the error must name
    reason: str  # words the error must contain
    named: str | None  # joint the error must name
    with_description: bool = False


BAD_FILES = {
    "missing field": Bad("J3", drop_key("model"), "joints[2].model", "missing", "J3"),
    "out-of-range direction": Bad(
        "J3", set_key("direction", "2"), "joints[2].direction", "+1 or -1", "J3"
    ),
    "out-of-range angle": Bad(
        "J4", set_key("lower_rad", "10.0"), "joints[3].lower_rad", "must be <=", "J4"
    ),
    "range upside down": Bad(
        "J4", set_key("upper_rad", "-1.5"), "joints[3].upper_rad", "greater than lower_rad", "J4"
    ),
    "negative servo id": Bad("J5", set_key("servo_id", "-3"), "joints[4].servo_id", ">= 0", "J5"),
    "NaN offset": Bad(
        "J6", set_key("zero_offset_rad", "nan"), "joints[5].zero_offset_rad", "finite", "J6"
    ),
    "text for a number": Bad(
        "J6", set_key("lower_rad", '"-1"'), "joints[5].lower_rad", "must be a number", "J6"
    ),
    "unknown key": Bad("J7", add_line("offset_deg = 3.0"), "joints[6].offset_deg", "unknown", "J7"),
    "duplicate joint": Bad("J4", set_key("joint", '"J3"'), "joints[3].joint", "duplicate", "J3"),
    "duplicate servo id": Bad(
        "J4", set_key("servo_id", "3"), "joints[3].servo_id", "also joint J3", "J4"
    ),
    "wrong servo id vs description": Bad(
        "J3", set_key("servo_id", "30"), "joints[2].servo_id", "servo id 3", "J3", True
    ),
    "range beyond description": Bad(
        "J3", set_key("upper_rad", "2.5"), "joints[2].upper_rad", "description's limit", "J3", True
    ),
    "joint missing vs description": Bad(
        "J14", lambda lines: [], "joints", "no [[joints]] entry", "J14", True
    ),
    "newer format": Bad(None, set_key("format", "2"), "calibration.format", "newer", None),
    "unknown top key": Bad(
        None, add_line("operator = 'me'"), "calibration.operator", "unknown", None
    ),
    "naive creation time": Bad(
        None, set_key("created", "2025-01-01T00:00:00"), "calibration.created", "UTC offset", None
    ),
    "wrong robot": Bad(
        None, set_key("robot", '"paper_humanoid"'), "calibration.robot", "not for", None, True
    ),
}


@pytest.mark.parametrize("case", BAD_FILES.values(), ids=BAD_FILES.keys())
def test_refused_files_name_file_joint_and_field(
    case: Bad, tmp_path: Path, small14: RobotDescription, identity: RobotCalibration
) -> None:
    text = format_calibration(identity)
    if case.joint == "J14":  # drop the whole block (and its blank line)
        text = text.replace(
            text[text.index('[[joints]]\njoint = "J14"') : text.index("[[ft]]")], ""
        )
    else:
        text = _edit(text, case.joint, case.action)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(CalibrationFileError) as info:
        load_calibration(path, small14 if case.with_description else None)
    err = info.value
    message = str(err)
    assert str(path) in message
    assert case.key in message and err.key == case.key
    assert case.reason in message
    if case.named is not None:
        assert f"joint {case.named}" in message and err.joint == case.named
    assert isinstance(err, ConfigError) and isinstance(err, CalibrationError)


def test_refused_ft_entries_name_the_sensor(tmp_path: Path, identity: RobotCalibration) -> None:
    head = format_calibration(replace(identity, ft=()))
    rows = ", ".join(
        "[" + ", ".join("1.0" if r == c else "0.0" for c in range(6)) + "]" for r in range(6)
    )
    good = {"serial": '"SIM-FT-1"', "model": '"sim"', "bias": "[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]"}
    good["matrix"] = f"[{rows}]"
    cases = {
        ("bias", "[0.0, 0.0, nan, 0.0, 0.0, 0.0]"): ("ft[0].bias[2]", "finite"),
        ("bias", "[0.0, 0.0]"): ("ft[0].bias", "list of 6"),
        ("matrix", "[[1.0]]"): ("ft[0].matrix", "6 rows of 6"),
        ("matrix", f"[{rows.replace('1.0', 'true', 1)}]"): ("ft[0].matrix[0][0]", "number"),
        ("model", None): ("ft[0].model", "missing"),
        ("gain", "2.0"): ("ft[0].gain", "unknown"),
    }
    for (key, value), (where, reason) in cases.items():
        entry = dict(good)
        if value is None:
            del entry[key]
        else:
            entry[key] = value
        path = tmp_path / "ft.toml"
        path.write_text(head + "\n[[ft]]\n" + "".join(f"{k} = {v}\n" for k, v in entry.items()))
        with pytest.raises(CalibrationFileError) as info:
            load_calibration(path)
        message = str(info.value)
        assert str(path) in message and "F/T sensor SIM-FT-1" in message, message
        assert where in message and reason in message, message
        assert info.value.sensor == "SIM-FT-1"


def test_singular_matrix_refused(tmp_path: Path, identity: RobotCalibration) -> None:
    zero_row = replace(SIM_FT, matrix=(*IDENTITY_6[:5], (0.0,) * 6))
    with pytest.raises(CalibrationFileError, match=r"ft\[0\]\.matrix.*singular"):
        save_calibration(replace(identity, ft=(zero_row,)), tmp_path / "x.toml")
    assert not list(tmp_path.iterdir())


def test_unreadable_and_unknown_files(tmp_path: Path) -> None:
    with pytest.raises(CalibrationFileError, match="no such calibration file"):
        load_calibration(tmp_path / "none.toml")
    with pytest.raises(CalibrationFileError, match=r"unknown robot id; known: .*small14-sim"):
        load_calibration("no-such-unit")
    bad = tmp_path / "broken.toml"
    bad.write_text("[calibration\nformat = 1\n")
    with pytest.raises(CalibrationFileError, match=r"broken.toml: malformed TOML"):
        load_calibration(bad)


# ---------------------------------------------------------------------- saving


def test_save_keeps_a_backup_of_the_previous_file(
    tmp_path: Path, small14: RobotDescription, identity: RobotCalibration
) -> None:
    path = tmp_path / "small14-sim.toml"
    first = save_calibration(identity, path, now=T0)
    assert first.backup is None and list_backups(path) == []
    v1 = path.read_bytes()
    changed = identity.with_joint(replace(identity.joint("J3"), zero_offset_rad=0.25))
    t1 = T0 + timedelta(hours=1)
    second = save_calibration(changed, path, description=small14, now=t1)
    assert second.backup == tmp_path / "small14-sim.20250304-060607.bak.toml"
    assert second.backup.read_bytes() == v1
    assert second.calibration.created == t1  # a changed calibration is stamped when saved
    assert load_calibration(path, small14) == second.calibration
    third = save_calibration(identity, path, now=t1)  # same second: a numbered backup
    assert third.backup == tmp_path / "small14-sim.20250304-060607-2.bak.toml"
    assert list_backups(path) == [second.backup, third.backup]
    assert load_calibration(third.backup).joint("J3").zero_offset_rad == 0.25
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left
    assert (path.stat().st_mode & 0o777) == 0o644


@pytest.mark.parametrize("kind", ["duplicate joint", "servo id vs description", "newer format"])
def test_refused_save_leaves_the_file_untouched(
    kind: str, tmp_path: Path, small14: RobotDescription, identity: RobotCalibration
) -> None:
    path = tmp_path / "small14-sim.toml"
    save_calibration(identity, path, now=T0)
    before = path.read_bytes()
    if kind == "duplicate joint":
        bad = replace(identity, joints=(*identity.joints, identity.joints[0]))
        match = r"joint J1: joints\[14\]\.joint .*duplicate"
    elif kind == "servo id vs description":
        bad = identity.with_joint(replace(identity.joint("J9"), servo_id=90))
        match = r"joint J9: joints\[8\]\.servo_id = 90: the description small14 gives servo id 9"
    else:
        bad = replace(identity, version=2)
        match = r"calibration\.format = 2: format 2 is newer"
    with pytest.raises(CalibrationFileError, match=match) as info:
        save_calibration(bad, path, description=small14, now=T0 + timedelta(days=1))
    assert str(path) in str(info.value) and "not saved" in str(info.value)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no backup, no temp


def test_crash_between_temp_write_and_replace_keeps_the_original(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, identity: RobotCalibration
) -> None:
    path = tmp_path / "small14-sim.toml"
    save_calibration(identity, path, now=T0)
    before = path.read_bytes()
    calls: list[tuple[str, str]] = []

    def crash(src: str, dst: str) -> None:
        calls.append((os.fspath(src), os.fspath(dst)))
        assert Path(src).read_text() != before.decode()  # the new text is fully written
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "replace", crash)
    changed = identity.with_joint(replace(identity.joint("J2"), zero_offset_rad=-0.1))
    with pytest.raises(CalibrationError, match=r"small14-sim.toml: cannot save.*Input/output"):
        save_calibration(changed, path, now=T0 + timedelta(minutes=5))
    assert calls and Path(calls[0][0]).parent == tmp_path and calls[0][1] == str(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    monkeypatch.undo()
    assert load_calibration(path) == identity


# ---------------------------------------------------------------------- conversions


@settings(max_examples=300, deadline=None)
@given(
    servo=st.floats(-10.0, 10.0),
    zero=st.floats(-math.pi, math.pi),
    direction=st.sampled_from([1, -1]),
)
def test_servo_joint_round_trip(servo: float, zero: float, direction: int) -> None:
    cal = JointCalibration("J1", "servo", 1, "XL430-W250", direction, zero, -1.0, 1.0)
    q = servo_to_joint(cal, servo)
    assert joint_to_servo(cal, q) == pytest.approx(servo, abs=1e-12)
    assert servo_to_joint(cal, joint_to_servo(cal, q)) == pytest.approx(q, abs=1e-12)


def test_direction_minus_one() -> None:
    cal = JointCalibration("J3", "servo", 3, "XL430-W250", -1, 0.5, -1.0, 1.0)
    assert servo_to_joint(cal, 0.5) == 0.0
    assert servo_to_joint(cal, 0.7) == pytest.approx(-0.2)
    assert joint_to_servo(cal, 0.3) == pytest.approx(0.2)
    with pytest.raises(CalibrationError, match="joint J3: direction must be"):
        replace(cal, direction=0)
    with pytest.raises(CalibrationError, match="joint J3: servo_id"):
        replace(cal, servo_id=-1)


def test_wrench_to_ft_raw_inverts_the_matrix(small14: RobotDescription) -> None:
    ft = tricky(small14).ft[0]
    raw = np.array([0.3, -1.2, 5.0, 0.01, 0.02, -0.03])
    wrench = apply_ft_matrix(ft, raw, np.zeros(6))
    np.testing.assert_allclose(wrench_to_ft_raw(ft, wrench, np.zeros(6)), raw, atol=1e-12)


# ---------------------------------------------------------------------- procedures on the sim


@dataclass
class Sim:
    description: RobotDescription
    world: SimWorld
    bus: SimServoBus
    sensor: SimForceTorqueSensor

    def qadr(self, joint: str) -> int:
        return int(self.world.model.jnt_qposadr[self.world.id_of(mujoco.mjtObj.mjOBJ_JOINT, joint)])

    def pose(self, angles: dict[str, float]) -> None:
        for joint, q in angles.items():
            self.world.data.qpos[self.qadr(joint)] = q
        self.world.forward()


@pytest.fixture
def sim(small14: RobotDescription) -> Iterator[Sim]:
    world = SimWorld(build_model(small14), keyframe="home")
    bus = SimServoBus(world, small14)
    sensor = SimForceTorqueSensor(world)
    bus.configure()
    sensor.configure()
    yield Sim(small14, world, bus, sensor)
    bus.close()
    sensor.close()


def offsets(names: tuple[str, ...]) -> dict[str, float]:
    """Known mounting offsets (rad, servo frame), small enough for every range."""
    return {n: 0.02 * (i + 1) * (-1) ** i for i, n in enumerate(names)}


def test_capture_zero_finds_the_offsets(sim: Sim, identity: RobotCalibration) -> None:
    # The servo frame of the sim is the joint frame, so a unit whose horns are mounted at these
    # offsets reads them when the operator holds it in its zero pose.
    known = offsets(sim.description.joint_names)
    sim.pose(known)
    sim.bus.activate()
    seen: list[Progress] = []
    asked: list[Lifecycle] = []

    def confirm() -> bool:
        asked.append(sim.bus.state)
        return True

    cal = capture_zero(
        sim.bus, calibration=identity, confirm=confirm, samples=5, progress=seen.append
    )
    assert asked == [Lifecycle.INACTIVE]  # torque off before the operator touches the robot
    assert sim.bus.state is Lifecycle.INACTIVE
    for name, zero in known.items():
        assert cal.joint(name).zero_offset_rad == pytest.approx(zero, abs=1e-12)
        assert servo_to_joint(cal.joint(name), zero) == pytest.approx(0.0, abs=1e-12)
        jc, old = cal.joint(name), identity.joint(name)
        assert (jc.lower_rad, jc.upper_rad, jc.direction) == (old.lower_rad, old.upper_rad, 1)
    assert cal.created is None and cal.ft == identity.ft
    steps = [p.step for p in seen]
    assert steps[:2] == ["torque off", "waiting for the operator"] and steps[-1] == "done"
    sampling = [p for p in seen if p.step == "sampling"]
    assert [p.done for p in sampling] == [1, 2, 3, 4, 5]
    assert sampling[-1].values["J4"] == pytest.approx(known["J4"])


def test_capture_zero_through_a_direction_minus_one_calibration(
    sim: Sim, identity: RobotCalibration
) -> None:
    # The bus reports through an active calibration with J2 reversed and offset: the raw servo
    # angle is recovered through its inverse (joint_to_servo).
    active = identity.with_joint(replace(identity.joint("J2"), direction=-1, zero_offset_rad=0.4))
    sim.pose({"J2": -0.1})  # reported joint angle
    cal = capture_zero(sim.bus, ["J2"], calibration=active, confirm=lambda: True, samples=3)
    assert cal.joint("J2").zero_offset_rad == pytest.approx(0.4 + 0.1)  # 0.4 + (-1)(-0.1)
    assert cal.joint("J2").direction == -1
    assert cal.joints[2:] == active.joints[2:] and cal.joints[0] == active.joints[0]


def test_capture_zero_refusals_name_the_joint(sim: Sim, identity: RobotCalibration) -> None:
    with pytest.raises(CalibrationAbortedError, match="did not confirm"):
        capture_zero(sim.bus, calibration=identity, confirm=lambda: False)
    drift = iter(range(1000))

    def moving() -> np.ndarray:
        raw = np.zeros(14)
        raw[6] = 0.005 * next(drift)  # J7 creeps
        return raw

    with pytest.raises(CalibrationError, match=r"joint J7 .* moved during the capture"):
        capture_zero(
            sim.bus, calibration=identity, confirm=lambda: True, samples=10, raw_angles=moving
        )

    def unplugged() -> np.ndarray:
        raw = np.zeros(14)
        raw[10] = math.nan
        return raw

    with pytest.raises(CalibrationError, match="joint J11: no position"):
        capture_zero(sim.bus, calibration=identity, confirm=lambda: True, raw_angles=unplugged)
    with pytest.raises(CalibrationError, match="joint J99: not on sim servo bus"):
        capture_zero(sim.bus, ["J99"], calibration=identity, confirm=lambda: True)
    sim.bus.close()
    with pytest.raises(CalibrationError, match="needs the bus configured"):
        capture_zero(sim.bus, calibration=identity, confirm=lambda: True)


def driver(sim: Sim, sweeps: dict[str, np.ndarray]) -> Callable[[str, int], bool]:
    """An operator that moves each joint through its trajectory, one reading per position."""

    def advance(joint: str, n: int) -> bool:
        path = sweeps.get(joint)
        if path is None or n >= len(path):
            return False
        sim.pose({joint: float(path[n])})
        return True

    return advance


def test_sweep_ranges_records_the_range(sim: Sim, identity: RobotCalibration) -> None:
    sweeps = {
        "J3": np.concatenate([np.linspace(0.3, 2.2, 25), np.linspace(2.2, 0.05, 25)]),
        "J6": np.sin(np.linspace(0.0, 2.0 * math.pi, 40)) * 1.4 - 1.2,
    }
    sim.bus.activate()
    seen: list[Progress] = []
    cal = sweep_ranges(
        sim.bus,
        ["J3", "J6"],
        calibration=identity,
        advance=driver(sim, sweeps),
        progress=seen.append,
    )
    assert sim.bus.state is Lifecycle.INACTIVE
    assert (cal.joint("J3").lower_rad, cal.joint("J3").upper_rad) == (0.05, 2.2)
    j6 = cal.joint("J6")
    assert j6.lower_rad == pytest.approx(sweeps["J6"].min()) and j6.upper_rad == pytest.approx(
        sweeps["J6"].max()
    )
    assert [j for j in cal.joints if j.joint not in ("J3", "J6")] == [
        j for j in identity.joints if j.joint not in ("J3", "J6")
    ]
    live = [p for p in seen if p.step == "sweeping"]
    assert len(live) == 50 + 40
    assert live[24].ranges["J3"] == (0.3, 2.2) and live[24].joint == "J3"
    assert set(live[-1].ranges) == {"J3", "J6"}  # the display keeps the joints done


def test_sweep_ranges_in_the_frame_of_a_new_zero(sim: Sim, identity: RobotCalibration) -> None:
    new_zero = identity.with_joint(replace(identity.joint("J10"), zero_offset_rad=0.1))
    cal = sweep_ranges(
        sim.bus,
        ["J10"],
        calibration=new_zero,
        active=identity,
        advance=driver(sim, {"J10": np.linspace(0.2, 2.4, 12)}),
    )
    jc = cal.joint("J10")
    assert [jc.lower_rad, jc.upper_rad] == pytest.approx([0.1, 2.3])
    assert jc.zero_offset_rad == 0.1


def test_sweep_ranges_refuses_a_joint_that_did_not_move(
    sim: Sim, identity: RobotCalibration
) -> None:
    with pytest.raises(CalibrationError, match=r"joint J5: moved only 0.0100 rad"):
        sweep_ranges(
            sim.bus,
            ["J5"],
            calibration=identity,
            advance=driver(sim, {"J5": np.linspace(0.0, 0.01, 5)}),
        )
    with pytest.raises(CalibrationError, match="joint J1: no reading"):
        sweep_ranges(sim.bus, ["J1"], calibration=identity, advance=lambda j, n: False)


def test_calibrate_ft_tares_a_constant_load(sim: Sim, small14: RobotDescription) -> None:
    sim.world.apply_bar_force([1.5, 0.0, -0.8])
    sim.world.forward()
    loaded = sim.sensor.read_raw()
    raw_before = np.concatenate([loaded.force_n, loaded.torque_nm])
    assert np.linalg.norm(raw_before) > 0.5  # the load is seen
    seen: list[Progress] = []
    for old in (SIM_FT, replace(tricky(small14).ft[0], serial="SIM-FT-1")):
        new = calibrate_ft(sim.sensor, 20, calibration=old, progress=seen.append)
        assert new.matrix == old.matrix and new.serial == old.serial
        # the raw values the sensor's readings came from, read through the new calibration
        counts = wrench_to_ft_raw(old, raw_before, np.zeros(6))
        np.testing.assert_allclose(apply_ft_matrix(new, counts, np.zeros(6)), 0.0, atol=1e-9)
    assert seen[-1].step == "done" and seen[-2].values["fx"] == pytest.approx(raw_before[0])


def test_calibrate_ft_with_noise_and_an_unsteady_load(sim: Sim) -> None:
    rng = np.random.default_rng(7)
    noisy = SimForceTorqueSensor(sim.world, noise_force_n=0.05, noise_torque_nm=0.001, rng=rng)
    noisy.configure()
    new = calibrate_ft(noisy, 200, calibration=SIM_FT)
    fresh = np.array(
        [
            apply_ft_matrix(new, np.concatenate([w.force_n, w.torque_nm]), np.zeros(6))
            for w in (noisy.read_raw() for _ in range(400))
        ]
    )
    np.testing.assert_allclose(fresh.mean(axis=0)[:3], 0.0, atol=0.02)
    np.testing.assert_allclose(fresh.mean(axis=0)[3:], 0.0, atol=4e-4)
    shaky = SimForceTorqueSensor(sim.world, noise_force_n=1.0, rng=rng)
    shaky.configure()
    with pytest.raises(CalibrationError, match=r"F/T sensor SIM-FT-1 .* not steady"):
        calibrate_ft(shaky, 50, calibration=SIM_FT)


def test_verify_the_sim_file_is_ok(sim: Sim, small14: RobotDescription) -> None:
    cal = load_calibration("small14-sim", small14)
    seen: list[Progress] = []
    report = verify(cal, sim.bus, small14, bus_key="servo", progress=seen.append)
    assert report.ok, report.summary()
    assert report.failed == () and len(report.checks) == 14
    assert report.check("J7").position_rad == pytest.approx(float(sim.bus.read().position_rad[6]))
    assert [p.joint for p in seen if p.step == "checking"] == list(small14.joint_names)
    assert sim.bus.state is Lifecycle.INACTIVE  # verify reads only


def test_verify_reports_mismatched_joints_by_name(
    sim: Sim, small14: RobotDescription, identity: RobotCalibration
) -> None:
    cal = identity.with_joint(replace(identity.joint("J3"), servo_id=30))
    cal = cal.with_joint(replace(cal.joint("J5"), lower_rad=0.1, upper_rad=0.5))  # home: 0
    cal = cal.with_joint(replace(cal.joint("J12"), model="XM430-W350"))
    cal = cal.with_joint(replace(cal.joint("J6"), zero_offset_rad=3.5))
    report = verify(cal, sim.bus, small14, active=identity)
    assert not report.ok
    assert report.failed == ("J3", "J5", "J6", "J12")
    assert "servo id 30 in the file, 3 in the description" in report.check("J3").problems[0]
    assert any("outside the recorded range" in p for p in report.check("J5").problems)
    assert any("model 'XM430-W350'" in p for p in report.check("J12").problems)
    assert any("zero offset 3.5000 rad is beyond" in p for p in report.check("J6").problems)
    text = report.summary()
    assert "MISMATCH" in text and "joint J3: servo id 30" in text and "joint J5: present" in text
    missing = replace(identity, joints=identity.joints[:-1], robot="other")
    report = verify(missing, sim.bus, small14)
    assert report.failed == ("J14",) and "robot 'other'" in report.problems[0]


class ScanningSimBus(SimServoBus):
    """A sim bus that answers a ping scan, as a real driver would."""

    def __init__(self, world: SimWorld, description: RobotDescription) -> None:
        super().__init__(world, description)
        self.answers: dict[int, str] = {}

    def scan_servos(self) -> dict[int, str]:
        return dict(self.answers)


def test_verify_with_a_bus_that_scans(
    small14: RobotDescription, identity: RobotCalibration
) -> None:
    world = SimWorld(build_model(small14), keyframe="home")
    bus = ScanningSimBus(world, small14)
    bus.answers = {i: "XL430-W250" for i in range(1, 15) if i != 7}
    bus.answers[2] = "XM430-W350"
    bus.configure()
    report = verify(identity, bus, small14)
    assert report.failed == ("J2", "J7")
    assert report.check("J7").problems == ("no servo answers at id 7 on sim servo bus",)
    assert report.check("J2").found_model == "XM430-W350"


def test_recalibrate_one_joint(sim: Sim, identity: RobotCalibration) -> None:
    sim.pose({"J11": 0.3})
    new = recalibrate_joint(
        identity,
        "J11",
        bus=sim.bus,
        confirm=lambda: True,
        samples=2,
        servo_id=11,
        direction=-1,
    )
    changed = [(a.joint, b) for a, b in zip(identity.joints, new.joints, strict=True) if a != b]
    assert [j for j, _ in changed] == ["J11"]
    assert changed[0][1].zero_offset_rad == pytest.approx(0.3) and changed[0][1].direction == -1
    assert new.ft == identity.ft and new.robot_id == identity.robot_id
    only_range = recalibrate_joint(identity, "J2", lower_rad=-1.0, upper_rad=0.5)
    assert [a.joint for a, b in zip(identity.joints, only_range.joints, strict=True) if a != b] == [
        "J2"
    ]
    assert recalibrate_joint(identity, "J2") == identity
    with pytest.raises(CalibrationError, match="has no joint J15"):
        recalibrate_joint(identity, "J15", zero_offset_rad=0.0)
    with pytest.raises(CalibrationError, match=r"joint J2: lower_rad 0.9 must be below"):
        recalibrate_joint(identity, "J2", lower_rad=0.9)


def test_new_unit_from_capture_to_verify(
    sim: Sim, tmp_path: Path, small14: RobotDescription, identity: RobotCalibration
) -> None:
    """The bring-up of a new unit: capture, sweep, save, reload, verify."""
    known = offsets(small14.joint_names)
    sim.pose(known)
    cal = capture_zero(sim.bus, calibration=identity, confirm=lambda: True)
    knee = np.linspace(known["J3"] + 0.05, known["J3"] + 2.3, 30)
    cal = sweep_ranges(
        sim.bus, ["J3"], calibration=cal, active=identity, advance=driver(sim, {"J3": knee})
    )
    assert cal.joint("J3").lower_rad == pytest.approx(0.05)
    path = tmp_path / "unit-1.toml"
    saved = save_calibration(replace(cal, robot_id="unit-1"), path, description=small14)
    loaded = load_calibration(path, small14)
    assert loaded == saved.calibration
    report = verify(loaded, sim.bus, small14, active=identity)
    assert report.ok, report.summary()
    assert report.check("J1").position_rad == pytest.approx(0.0, abs=1e-12)
