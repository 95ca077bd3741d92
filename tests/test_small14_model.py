"""The small14 robot description and the MuJoCo model generated from it.

Description: it loads with the paper's joint map, its inertias follow from its masses and sizes,
bad variants are refused with the key named.  Model: it carries the description's numbers and
names, stands in its home pose, closes the arms-bar loop, and its F/T sensor sees a push on the
handle.  The physics runs once per module (about 7 s of simulated time, well under a second).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pytest
from numpy.typing import NDArray

from robot_runtime.description import RobotDescription, load_description
from robot_runtime.errors import ConfigError
from sim_backend import mjcf
from sim_backend.model import (
    BAR_CENTRE_SITE,
    ModelIndex,
    ft_force,
    loop_error_m,
    nominal_pose,
    non_foot_floor_contact,
    weld_force_n,
)

ROBOT = Path(__file__).resolve().parents[1] / "configs" / "robots" / "small14.toml"
ROLES = (
    ("hip_roll", "left"), ("hip_pitch", "left"), ("knee", "left"), ("ankle_pitch", "left"),
    ("ankle_roll", "left"), ("shoulder_pitch", "left"), ("elbow", "left"),
    ("hip_roll", "right"), ("hip_pitch", "right"), ("knee", "right"), ("ankle_pitch", "right"),
    ("ankle_roll", "right"), ("shoulder_pitch", "right"), ("elbow", "right"),
)  # fmt: skip


@pytest.fixture(scope="module")
def desc() -> RobotDescription:
    return load_description("small14")


@pytest.fixture(scope="module")
def model(desc: RobotDescription) -> mujoco.MjModel:
    return mjcf.build_model(desc)


@pytest.fixture(scope="module")
def index(model: mujoco.MjModel, desc: RobotDescription) -> ModelIndex:
    return ModelIndex.from_model(model, desc)


# --------------------------------------------------------------------------- description
def test_description_loads(desc: RobotDescription) -> None:
    assert desc.joint_names == tuple(f"J{i}" for i in range(1, 15))
    assert tuple((j.role, j.side) for j in desc.joints) == ROLES
    assert desc.joint("hip_roll", "left").name == "J1"
    assert desc.joint("hip_roll", "right").name == "J8"
    assert [j.servo_id for j in desc.joints] == list(range(1, 15))
    for j in desc.joints:
        expected = (1.0, 0.0, 0.0) if j.role.endswith("_roll") else (0.0, 1.0, 0.0)
        assert j.axis == expected, j.name
    assert 1.0 <= desc.total_mass_kg <= 2.0
    assert 0.3 <= desc.height_m <= 0.4
    assert desc.height_m == pytest.approx(desc.kinematic_height_m, rel=0.05)
    assert desc.bar is not None and desc.servo is not None
    assert desc.bar_mass_kg == pytest.approx(desc.bar.mass_kg + desc.bar.sensor_mass_kg)
    assert desc.bar.length_m == pytest.approx(2.0 * desc.shoulder_half_width_m, abs=1e-3)
    assert 1.0 <= desc.servo.stall_torque_nm <= 1.5


def _cylinder(m: float, r: float, length: float) -> tuple[float, float, float]:
    side = m * (3.0 * r * r + length * length) / 12.0
    return side, side, m * r * r / 2.0


def _box(m: float, a: float, b: float, c: float) -> tuple[float, float, float]:
    return m * (b * b + c * c) / 12.0, m * (a * a + c * c) / 12.0, m * (a * a + b * b) / 12.0


def test_inertias_follow_from_masses_and_sizes(desc: RobotDescription) -> None:
    """The formulas stated in small14.toml, recomputed (the file rounds to 5 digits)."""
    t = desc.trunk
    expected = {"trunk": _box(t.mass_kg, t.depth_m, t.width_m, t.length_m)}
    for link in (desc.thigh, desc.shank, desc.upper_arm, desc.forearm):
        expected[link.name] = _cylinder(link.mass_kg, link.radius_m, link.length_m)
    actual = {
        link.name: link.inertia_kgm2
        for link in (t, desc.thigh, desc.shank, desc.upper_arm, desc.forearm)
    }
    f = desc.foot
    expected["foot"] = _box(f.mass_kg, f.length_m, f.width_m, f.ankle_height_m)
    actual["foot"] = f.inertia_kgm2
    for name, value in expected.items():
        assert actual[name] == pytest.approx(value, rel=1e-3), name


def test_paper_humanoid_unchanged() -> None:
    d = load_description("paper_humanoid")
    assert d.bar is None and d.servo is None and d.bar_mass_kg == 0.0
    assert d.total_mass_kg == pytest.approx(129.8)
    assert all(j.servo_id is None and j.max_velocity_radps == 6.0 for j in d.joints)


def _variant(tmp_path: Path, old: str, new: str, skip: int) -> Path:
    """small14.toml with occurrence number ``skip`` (0-based) of ``old`` replaced."""
    text = ROBOT.read_text()
    at = -1
    for _ in range(skip + 1):
        at = text.index(old, at + 1)
    path = tmp_path / "small14.toml"
    path.write_text(text[:at] + new + text[at + len(old) :])
    return path


@pytest.mark.parametrize(
    ("old", "new", "skip", "key", "value"),
    [
        ("length_m = 0.10\nradius_m = 0.005", "length_m = 0.12\nradius_m = 0.005", 0,
         "bar.length_m", "0.12"),
        ("servo_id = 2\n", "servo_id = 1\n", 0, "joints[1].servo_id", "1"),
        ("max_velocity_radps = 5.0", "max_velocity_radps = -1.0", 0,
         "joints[0].max_velocity_radps", "-1.0"),
        ("max_velocity_radps = 5.0", "max_velocity_radps = 5.0\nmax_torque_nm = 0.0", 3,
         "joints[3].max_torque_nm", "0.0"),
        ("height_m = 0.325", "height_m = 0.40", 0, "robot.height_m", "0.4"),
        ("kp_nm_per_rad = ", "kp_nm_per_rad = -", 0, "servo.kp_nm_per_rad", "-"),
        ("sensor_size_m = 0.02", "sensor_size = 0.02", 0, "bar.sensor_size", None),
    ],
)  # fmt: skip
def test_bad_variants_refused(
    tmp_path: Path, old: str, new: str, skip: int, key: str, value: str | None
) -> None:
    path = _variant(tmp_path, old, new, skip=skip)
    with pytest.raises(ConfigError) as info:
        load_description(str(path))
    err = info.value
    assert err.key == key
    assert str(path) in str(err)
    if value is not None:
        assert value in str(err)


def test_unsimulable_description_refused() -> None:
    with pytest.raises(ConfigError) as info:
        mjcf.build_mjcf(load_description("paper_humanoid"))
    assert info.value.key  # names what is missing (a massless link, or no [servo])


# --------------------------------------------------------------------------- model contents
def _names(model: mujoco.MjModel, kind: mujoco.mjtObj, n: int) -> list[str]:
    return [mujoco.mj_id2name(model, kind, i) for i in range(n)]


def test_model_carries_the_description(
    model: mujoco.MjModel, desc: RobotDescription, index: ModelIndex
) -> None:
    assert float(np.sum(model.body_mass)) == pytest.approx(desc.total_mass_kg, abs=1e-9)
    assert model.nq == 7 + 14 and model.nv == 6 + 14 and model.nu == 14
    joints = _names(model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)
    assert joints == ["root", *desc.joint_names]
    assert _names(model, mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu) == list(desc.joint_names)
    assert list(index.qpos_adr) == list(range(7, 21))
    servo = desc.servo
    assert servo is not None
    for i, j in enumerate(desc.joints):
        jid = i + 1
        assert tuple(model.jnt_range[jid]) == (j.lower_rad, j.upper_rad)
        assert tuple(model.jnt_axis[jid]) == j.axis
        assert model.dof_armature[index.dof_adr[i]] == servo.armature_kgm2
        assert model.dof_damping[index.dof_adr[i]] == servo.damping_nms_per_rad
        assert model.actuator_trnid[i, 0] == jid
        assert model.actuator_gainprm[i, 0] == servo.kp_nm_per_rad
        assert tuple(model.actuator_ctrlrange[i]) == (j.lower_rad, j.upper_rad)
        limit = min(j.max_torque_nm, servo.stall_torque_nm)
        assert tuple(model.actuator_forcerange[i]) == (-limit, limit)
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert model.opt.impratio == 10.0
    assert model.opt.timestep == mjcf.TIMESTEP_S


def test_model_follows_a_changed_description(desc: RobotDescription) -> None:
    """No number is copied into the builder: change the description, the model changes."""
    servo = desc.servo
    assert servo is not None
    changed = dataclasses.replace(
        desc,
        thigh=dataclasses.replace(desc.thigh, mass_kg=0.2),
        servo=dataclasses.replace(servo, kp_nm_per_rad=9.0, stall_torque_nm=1.1),
    )
    m = mjcf.build_model(changed, timestep_s=0.002)
    assert float(np.sum(m.body_mass)) == pytest.approx(changed.total_mass_kg, abs=1e-9)
    assert m.actuator_gainprm[0, 0] == 9.0
    assert tuple(m.actuator_forcerange[0]) == (-1.1, 1.1)
    assert m.opt.timestep == 0.002


def test_home_pose_touches_the_floor(
    model: mujoco.MjModel, desc: RobotDescription, index: ModelIndex
) -> None:
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, index.home_key)
    mujoco.mj_forward(model, data)
    pose = nominal_pose(desc)
    assert np.allclose(data.qpos[index.qpos_adr], pose.joint_angles_rad)
    assert np.allclose(data.ctrl, pose.joint_angles_rad)
    for g in index.sole_geoms:
        bottom = data.geom_xpos[g][2] - model.geom_size[g][2]
        assert bottom == pytest.approx(0.0, abs=1e-12)
    assert loop_error_m(data, index) < 1e-12
    # The bar centre at shoulder height, ahead of the shoulder.
    tip = data.site_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, BAR_CENTRE_SITE)]
    assert tip[0] == pytest.approx(pose.tip_xz_m[0], abs=1e-9)
    assert tip[2] == pytest.approx(pose.shoulder_xz_m[1], abs=1e-9)
    assert abs(tip[1]) < 1e-12


# --------------------------------------------------------------------------- physics
@dataclass(frozen=True)
class Run:
    """Traces of one simulated run, one row per step."""

    trunk_z: NDArray[np.float64]
    force_world: NDArray[np.float64]
    force_sensor: NDArray[np.float64]
    loop_error: NDArray[np.float64]
    weld_force: NDArray[np.float64]
    falls: int
    site_rot: NDArray[np.float64]


def _simulate(
    model: mujoco.MjModel,
    index: ModelIndex,
    seconds: float,
    *,
    data: mujoco.MjData | None = None,
    push_x: float = 0.0,
    ctrl_offset: dict[int, float] | None = None,
) -> tuple[Run, mujoco.MjData]:
    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, index.home_key)
    for i, off in (ctrl_offset or {}).items():
        data.ctrl[index.actuator_id[i]] += off
    data.xfrc_applied[index.push_body, 0] = push_x
    n = round(seconds / model.opt.timestep)
    z = np.empty(n)
    fw = np.empty((n, 3))
    fs = np.empty((n, 3))
    loop = np.empty(n)
    weld = np.empty(n)
    falls = 0
    for k in range(n):
        mujoco.mj_step(model, data)
        z[k] = data.xpos[index.trunk_body][2]
        f = ft_force(data, index)
        fs[k] = f
        fw[k] = data.site_xmat[index.ft_site].reshape(3, 3) @ f
        loop[k] = loop_error_m(data, index)
        weld[k] = weld_force_n(data, index)
        falls += non_foot_floor_contact(model, data, index) >= 0
    rot = data.site_xmat[index.ft_site].reshape(3, 3).copy()
    return Run(z, fw, fs, loop, weld, falls, rot), data


@pytest.fixture(scope="module")
def standing(model: mujoco.MjModel, index: ModelIndex) -> tuple[Run, mujoco.MjData]:
    """3 s holding the home keyframe (ctrl = home joint angles)."""
    return _simulate(model, index, 3.0)


@pytest.fixture(scope="module")
def pushed(
    model: mujoco.MjModel, index: ModelIndex, standing: tuple[Run, mujoco.MjData]
) -> tuple[Run, Run]:
    """The standing run continued for 1 s with +1 N along world x on the handle."""
    base, data = standing
    pushed_run, _ = _simulate(model, index, 1.0, data=data, push_x=1.0)
    return base, pushed_run


def test_stands_in_home_pose(standing: tuple[Run, mujoco.MjData], desc: RobotDescription) -> None:
    run, _ = standing
    z0 = nominal_pose(desc).trunk_height_m
    assert np.max(np.abs(run.trunk_z - z0)) < 0.01
    assert run.falls == 0
    assert np.max(run.loop_error) < 1e-3


def test_ft_reading_is_steady(
    standing: tuple[Run, mujoco.MjData], model: mujoco.MjModel, desc: RobotDescription
) -> None:
    run, _ = standing
    last = run.force_sensor[-round(1.0 / model.opt.timestep) :]
    assert np.max(np.ptp(last, axis=0)) < 0.2
    # Standing still, the sensor carries only its own weight: the bar holds it up.
    assert desc.bar is not None
    weight = desc.bar.sensor_mass_kg * desc.gravity_mps2
    assert run.force_world[-1] == pytest.approx([0.0, 0.0, weight], abs=1e-3)


def test_push_on_the_handle_is_seen_by_the_sensor(
    pushed: tuple[Run, Run], model: mujoco.MjModel, index: ModelIndex
) -> None:
    centre = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, BAR_CENTRE_SITE)
    assert model.site_bodyid[centre] == index.push_body  # pushing "the bar centre" hits it
    base, run = pushed
    assert run.falls == 0
    change_world = run.force_world[-1] - base.force_world[-1]
    # The sensor reads the force the bar exerts on the handle side: -1 N along world x.
    assert -1.3 <= change_world[0] <= -0.7
    assert abs(change_world[1]) < 0.05 and abs(change_world[2]) < 0.05
    # The same along the sensor axis that points along world x.
    world_x_in_sensor = run.site_rot.T @ np.array([1.0, 0.0, 0.0])
    change_sensor = run.force_sensor[-1] - base.force_sensor[-1]
    assert 0.7 <= -float(change_sensor @ world_x_in_sensor) <= 1.3


def test_consistent_arms_give_no_internal_shear(
    standing: tuple[Run, mujoco.MjData], model: mujoco.MjModel, index: ModelIndex,
    desc: RobotDescription,
) -> None:  # fmt: skip
    run, _ = standing
    bar = desc.bar
    assert bar is not None
    # The weld carries at most the right hand's share of the bar's weight.
    share = (bar.mass_kg + bar.sensor_mass_kg) * desc.gravity_mps2
    assert run.weld_force[-1] < min(2.0, share)
    assert np.linalg.norm(run.force_world[-1] - [0, 0, bar.sensor_mass_kg * 9.81]) < 2.0
    # The check can fail: arms commanded 0.05 rad apart fight through the weld.
    shoulder = desc.joint_names.index(desc.joint("shoulder_pitch", "right").name)
    fight, _ = _simulate(model, index, 1.0, ctrl_offset={shoulder: 0.05})
    assert fight.weld_force[-1] > 4.0 * run.weld_force[-1]
    assert np.max(fight.loop_error) < 1e-3


def test_hip_roll_sign(model: mujoco.MjModel, index: ModelIndex, desc: RobotDescription) -> None:
    """Feet on the ground, a negative hip roll (ankle roll opposite) moves the pelvis to +y."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, index.home_key)
    y0 = float(data.qpos[index.root_qpos_adr + 1])
    names = desc.joint_names
    offsets = {}
    for side in ("left", "right"):
        offsets[names.index(desc.joint("hip_roll", side).name)] = -0.1
        offsets[names.index(desc.joint("ankle_roll", side).name)] = 0.1
    run, data = _simulate(model, index, 1.0, ctrl_offset=offsets)
    dy = float(data.qpos[index.root_qpos_adr + 1]) - y0
    assert run.falls == 0
    expected = desc.thigh.length_m + desc.shank.length_m
    assert 0.5 * expected * math.sin(0.1) < dy < 1.5 * expected * math.sin(0.1)
