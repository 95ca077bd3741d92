"""The sim backend's world and devices: the HAL contract suites plus device-specific physics.

The models are small MJCFs written here with the naming of ``sim_backend.mjcf`` (hinges and
position actuators named like the description's joints, ``trunk``, ``floor``, ``left_sole`` /
``right_sole``, ``bar``, ``ft_sensor`` with ``ft_site`` and ``ft_force`` / ``ft_torque``,
``bar_centre``) and its collision rule (robot geoms touch the floor, never each other), so
they test the devices without the full humanoid.  Two tests check that rule on the arm model
and on the generated small14 model across their joint ranges.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from robot_runtime.description import Joint, RobotDescription, ServoModel
from robot_runtime.errors import CommunicationError, DeviceFaultError, HalError, LifecycleError
from robot_runtime.hal import ForceTorqueSensor, Lifecycle, ServoBus
from sim_backend.devices import (
    ERROR_OVERHEATING,
    ERROR_OVERLOAD,
    SimForceTorqueSensor,
    SimServoBus,
    SimServoParams,
)
from sim_backend.world import SimWorld
from tests.hal_contract import FloatArray, ForceTorqueSensorContract, ServoBusContract, state

# A fixed trunk with a two-link arm hanging from it (J1 shoulder, J2 elbow, both about +y) and
# a bar welded to it carrying the F/T sensor body.  Keyframe "bent": J1 at 0.8 rad, where
# gravity loads the shoulder.  The servos' kv on these light links is unstable with the
# explicit Euler integrator at 2 ms: implicitfast integrates it implicitly.
# Collisions follow sim_backend.mjcf: robot geoms collide with the floor only (contype 1,
# conaffinity 0; the floor 1, 1).  MuJoCo's parent-child filter does not help here: the trunk
# has no joint, so it is static, and contacts with a static parent are never filtered.  The
# upper-arm capsule starts at the shoulder axis inside the trunk box, so without the bits it
# touches the box: up to MuJoCo 4.0 in one contact 2 cm from the hinge axis, whose friction
# brakes a limp arm; from 4.1 (capsule-box collider fix, commit 026907613: contacts where the
# capsule's centreline crosses the box are no longer missed) also where its axis leaves the
# box's bottom face, which holds a limp arm up and overloads J1.
ARM_XML = """
<mujoco model="arm">
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <geom contype="1" conaffinity="0"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" conaffinity="1"/>
    <body name="trunk" pos="0 0 1">
      <geom name="trunk_box" type="box" size="0.05 0.05 0.05" mass="1"/>
      <body name="upper">
        <joint name="J1" type="hinge" axis="0 1 0" damping="0.01"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.01" mass="0.1"/>
        <body name="lower" pos="0 0 -0.2">
          <joint name="J2" type="hinge" axis="0 1 0" damping="0.01"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.01" mass="0.1"/>
        </body>
      </body>
      <body name="bar" pos="0.2 0 0">
        <geom type="box" size="0.01 0.1 0.01" mass="0.05"/>
        <body name="ft_sensor">
          <site name="ft_site"/>
          <site name="bar_centre" pos="0 0.1 0"/>
          <geom type="sphere" size="0.02" pos="0.03 0 0" mass="0.2"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="J1" joint="J1" kp="20" kv="0.5"/>
    <position name="J2" joint="J2" kp="20" kv="0.5"/>
  </actuator>
  <sensor>
    <force name="ft_force" site="ft_site"/>
    <torque name="ft_torque" site="ft_site"/>
  </sensor>
  <keyframe>
    <key name="bent" qpos="0.8 0"/>
  </keyframe>
</mujoco>
"""

# A box on two sole geoms with an off-centre ballast (no contact), so its centre of mass does
# not sit above the middle of the soles.  Keyframes: "air" (above the floor, upright),
# "tilted" (in the air, 50 deg about x), "lying" (on its side, a bumper geom on the floor).
BOX_XML = """
<mujoco model="box">
  <option timestep="0.001" cone="elliptic" impratio="10"/>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1"/>
    <body name="trunk" pos="0 0 0.03">
      <freejoint name="root"/>
      <geom name="left_sole" type="box" size="0.06 0.03 0.01" pos="0 0.05 0" mass="0.2"/>
      <geom name="right_sole" type="box" size="0.06 0.03 0.01" pos="0 -0.05 0" mass="0.2"/>
      <geom name="ballast" type="sphere" size="0.01" pos="0.025 0.012 0.05" mass="0.5"
            contype="0" conaffinity="0"/>
      <geom name="bumper" type="sphere" size="0.02" pos="0 0 0.2" mass="0.01"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="air" qpos="0 0 0.03 1 0 0 0"/>
    <key name="tilted" qpos="0 0 0.5 0.9063078 0.4226183 0 0"/>
    <key name="lying" qpos="0 0 0.05 0.7071068 0.7071068 0 0"/>
  </keyframe>
</mujoco>
"""

# A free body in zero gravity: a bar whose site "bar_centre" is away from its centre of mass.
FLOAT_XML = """
<mujoco model="float">
  <option gravity="0 0 0" timestep="0.001"/>
  <worldbody>
    <body name="bar" pos="0.1 0.2 0.3">
      <freejoint name="root"/>
      <geom type="sphere" size="0.05" pos="0.04 0 0" mass="1.5"/>
      <site name="bar_centre" pos="0 0.1 0.02"/>
    </body>
  </worldbody>
</mujoco>
"""

JOINTS = ("J1", "J2")


@pytest.fixture(scope="module")
def description(paper_description: RobotDescription) -> RobotDescription:
    joints = (
        Joint("J1", "shoulder_pitch", "left", (0.0, 1.0, 0.0), -2.0, 2.0),
        Joint("J2", "elbow", "left", (0.0, 1.0, 0.0), -2.5, 2.5),
    )
    return replace(paper_description, joints=joints)


def arm_world(keyframe: str | None = None) -> SimWorld:
    return SimWorld(mujoco.MjModel.from_xml_string(ARM_XML), keyframe=keyframe)


def actuator_ids(world: SimWorld) -> list[int]:
    return [world.id_of(mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in JOINTS]


def run(world: SimWorld, seconds: float) -> None:
    world.step(round(seconds / world.timestep_s))


# ---------------------------------------------------------------------- contract suites


class TestSimServoBusContract(ServoBusContract):
    @pytest.fixture
    def bus(self, description: RobotDescription) -> Iterator[ServoBus]:
        bus = SimServoBus(arm_world(), description, JOINTS)
        yield bus
        bus.close()

    def settle(self, bus: ServoBus) -> None:
        assert isinstance(bus, SimServoBus)
        run(bus.world, 0.1)

    def break_next_read(self, bus: ServoBus) -> None:
        assert isinstance(bus, SimServoBus)
        bus.inject_read_error()

    def observed_goal(self, bus: ServoBus) -> FloatArray | None:
        assert isinstance(bus, SimServoBus)
        return np.array(bus.world.data.ctrl[actuator_ids(bus.world)], dtype=np.float64)


class TestSimForceTorqueSensorContract(ForceTorqueSensorContract):
    @pytest.fixture
    def sensor(self) -> Iterator[ForceTorqueSensor]:
        sensor = SimForceTorqueSensor(arm_world())
        yield sensor
        sensor.close()

    def settle(self, sensor: ForceTorqueSensor) -> None:
        assert isinstance(sensor, SimForceTorqueSensor)
        run(sensor.world, 0.01)

    def break_next_read(self, sensor: ForceTorqueSensor) -> None:
        assert isinstance(sensor, SimForceTorqueSensor)
        sensor.inject_read_error()

    def silent_sensor(self) -> ForceTorqueSensor:
        return SimForceTorqueSensor(arm_world(), stopped_after_s=-1.0)


# ---------------------------------------------------------------------- servo bus


def active_bus(
    description: RobotDescription,
    keyframe: str | None = None,
    *,
    servo: SimServoParams | None = None,
    overheat_c: float = 70.0,
    overload_time_s: float = 1.0,
) -> SimServoBus:
    bus = SimServoBus(
        arm_world(keyframe),
        description,
        JOINTS,
        servo=servo,
        overheat_c=overheat_c,
        overload_time_s=overload_time_s,
    )
    bus.configure()
    bus.activate()
    return bus


def test_configure_checks_the_model(description: RobotDescription) -> None:
    model = mujoco.MjModel.from_xml_string(ARM_XML.replace('name="J2" joint', 'name="X" joint'))
    bus = SimServoBus(SimWorld(model), description, JOINTS)
    with pytest.raises(HalError, match="no actuator 'J2'"):
        bus.configure()
    assert state(bus) is Lifecycle.FAULT
    assert "J2" in (bus.fault_reason or "")
    with pytest.raises(HalError):
        bus.recover()  # the cause is not cleared: stays in FAULT
    assert state(bus) is Lifecycle.FAULT


def test_unknown_joint_refused_at_construction(description: RobotDescription) -> None:
    with pytest.raises(ValueError, match="J9"):
        SimServoBus(arm_world(), description, ("J1", "J9"))


def test_torque_off_produces_no_torque_and_the_arm_falls(description: RobotDescription) -> None:
    bus = active_bus(description, "bent")
    world = bus.world
    run(world, 0.5)
    held = bus.read().position_rad.copy()
    assert held[0] == pytest.approx(0.8, abs=0.05)  # holds against gravity (small sag)
    assert abs(bus.read().effort_nm[0]) > 0.1

    bus.deactivate()
    lowest = math.inf  # the least J1 (rad) reached in the next second
    for _ in range(100):
        run(world, 0.01)
        states = bus.read()
        assert np.all(states.effort_nm == 0.0)
        assert np.all(world.data.actuator_force == 0.0)
        lowest = min(lowest, states.position_rad[0])
    # Limp: it swings from +0.8 rad through the hanging pose to about -0.55 rad.  Anything that
    # brakes it (a contact of the arm with the trunk: 0.73 rad with MuJoCo 4.1, 0.32 rad before)
    # keeps it on the first side.
    assert lowest < -0.3

    bus.activate()  # enabling holds where it is now, not where it was
    now = bus.read().position_rad.copy()
    run(world, 0.02)
    assert abs(bus.read().position_rad[0]) < 0.8
    np.testing.assert_allclose(world.data.ctrl[actuator_ids(world)], now, atol=1e-12)


def self_contacts(model: mujoco.MjModel, data: mujoco.MjData) -> set[tuple[str, str]]:
    """Geom-name pairs of the active contacts in ``data`` that do not involve ``floor``."""
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")

    def name(geom: int) -> str:
        return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or f"<geom {geom}>"

    pairs = ((int(c.geom[0]), int(c.geom[1]), c.exclude) for c in data.contact[: data.ncon])
    return {(name(g1), name(g2)) for g1, g2, ex in pairs if ex == 0 and floor not in (g1, g2)}


def test_arm_touches_nothing_of_itself_in_any_pose(description: RobotDescription) -> None:
    # The robot's links never collide with each other (sim_backend.mjcf): across the joint
    # ranges the arm model, its keyframe included, has no contact but with the floor.  The
    # trunk is static, so MuJoCo does not filter its contacts with the upper arm: without the
    # collision bits (ARM_XML) the shoulder's capsule-box overlap is one contact up to 4.0, two
    # from 4.1, and the arm cannot hang limp.
    world = arm_world()
    model, data = world.model, world.data
    j1, j2 = description.joints
    poses = [(0.0, 0.0), (0.8, 0.0)]  # default and "bent"
    poses += itertools.product(
        np.linspace(j1.lower_rad, j1.upper_rad, 17), np.linspace(j2.lower_rad, j2.upper_rad, 11)
    )
    for q1, q2 in poses:
        data.qpos[:] = (q1, q2)
        mujoco.mj_forward(model, data)
        touching = self_contacts(model, data)
        assert touching == set(), f"J1 {q1:+.2f} rad, J2 {q2:+.2f} rad: {touching}"


def test_small14_touches_nothing_of_itself() -> None:
    # The generated humanoid: no contact between two of its geoms while it stands in its home
    # pose, nor in random poses within the joint limits (lifted clear of the floor), where many
    # pairs would overlap (the bar and the right forearm at home) if its geoms collided.
    from robot_runtime.description import load_description
    from sim_backend.mjcf import build_model

    d = load_description("small14")
    model = build_model(d)
    world = SimWorld(model, keyframe="home")
    data = world.data
    for _ in range(100):
        world.step(10)
        assert self_contacts(model, data) == set(), f"standing, {world.time_s:.2f} s"
    assert data.ncon > 0  # the soles do touch the floor
    rng = np.random.default_rng(1)
    lower = np.array([j.lower_rad for j in d.joints])
    upper = np.array([j.upper_rad for j in d.joints])
    for _ in range(200):
        world.reset("home")
        data.qpos[2] += 0.5
        data.qpos[7:] = rng.uniform(lower, upper)
        mujoco.mj_forward(model, data)
        assert self_contacts(model, data) == set(), f"pose {np.round(data.qpos[7:], 2)}"


def test_torque_off_at_configure_and_close(description: RobotDescription) -> None:
    world = arm_world("bent")
    bus = SimServoBus(world, description, JOINTS)
    bus.configure()  # INACTIVE: torque off
    run(world, 0.3)
    assert np.all(world.data.actuator_force == 0.0)
    assert bus.read().position_rad[0] < 0.7
    bus.activate()
    assert bus.torque_enabled.all()
    bus.close()
    assert not bus.torque_enabled.any()
    run(world, 0.01)
    assert np.all(world.data.actuator_force == 0.0)


def test_write_is_rate_limited(description: RobotDescription) -> None:
    joints = tuple(replace(j, max_velocity_radps=2.0) for j in description.joints)
    bus = SimServoBus(arm_world(), replace(description, joints=joints), JOINTS)
    bus.configure()
    bus.activate()
    world = bus.world
    start = bus.read().position_rad.copy()
    far = np.array([1.5, -1.5])
    np.testing.assert_allclose(bus.write(far), start, atol=1e-12)  # no time has passed
    for k in range(1, 11):
        run(world, 0.01)
        sent = bus.write(far)
        np.testing.assert_allclose(sent, start + np.array([1.0, -1.0]) * 2.0 * 0.01 * k)
    run(world, 2.0)
    np.testing.assert_allclose(bus.write(far), far)  # reached once enough time passed
    run(world, 0.5)
    np.testing.assert_allclose(bus.read().position_rad, far, atol=0.05)


def test_write_clamped_to_joint_limits(description: RobotDescription) -> None:
    bus = active_bus(description)
    run(bus.world, 5.0)
    np.testing.assert_allclose(bus.write(np.array([9.0, -9.0])), [2.0, -2.5])


def test_joint_speed_and_servo_figures_from_the_description(
    description: RobotDescription,
) -> None:
    joints = tuple(replace(j, max_velocity_radps=0.5 + i) for i, j in enumerate(description.joints))
    servo = ServoModel(
        model="test servo",
        stall_torque_nm=3.0,
        no_load_speed_radps=4.0,
        kp_nm_per_rad=5.0,
        damping_nms_per_rad=0.1,
        armature_kgm2=0.0,
        thermal_resistance_c_per_w=20.0,
        thermal_time_constant_s=math.nan,  # not modelled: the default
        winding_resistance_ohm=8.0,
        torque_constant_nm_per_a=1.1,
        nominal_voltage_v=7.4,
    )
    d = replace(description, joints=joints, servo=servo)
    bus = SimServoBus(arm_world(), d, JOINTS)
    np.testing.assert_allclose(bus.max_velocity_radps, [0.5, 1.5])
    assert bus.servo.stall_torque_nm == 3.0
    assert bus.servo.thermal_resistance_c_per_w == 20.0
    assert bus.servo.nominal_voltage_v == 7.4
    defaults = SimServoParams()
    assert bus.servo.thermal_time_constant_s == defaults.thermal_time_constant_s
    bus.configure()
    np.testing.assert_allclose(bus.read().voltage_v, 7.4)
    # A description without a servo table (or an object without the fields): the defaults.
    assert SimServoParams.from_description(replace(description, servo=None)) == defaults
    assert SimServoParams.from_description(object()) == defaults
    with pytest.raises(ValueError, match="stall_torque_nm"):
        SimServoParams(stall_torque_nm=0.0)


def test_readings(description: RobotDescription) -> None:
    servo = SimServoParams(stall_torque_nm=2.0, nominal_voltage_v=11.1)
    bus = active_bus(description, "bent", servo=servo)
    world = bus.world
    run(world, 0.3)
    s = bus.read()
    data = world.data
    np.testing.assert_allclose(s.position_rad, data.qpos[:2])
    np.testing.assert_allclose(s.velocity_radps, data.qvel[:2])
    np.testing.assert_allclose(s.effort_nm, data.actuator_force)
    np.testing.assert_allclose(s.load_ratio, np.abs(data.actuator_force) / 2.0)
    np.testing.assert_allclose(s.voltage_v, 11.1)
    assert s.stamp_s == world.time_s
    assert np.all(s.error_flags == 0)


def test_thermal_model_heats_to_its_steady_state(description: RobotDescription) -> None:
    servo = SimServoParams(thermal_time_constant_s=0.2)
    bus = active_bus(description, "bent", servo=servo, overheat_c=200.0)
    world = bus.world
    temps = []
    for _ in range(100):
        run(world, 0.02)
        temps.append(bus.read().temperature_c[0])
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(temps))
    effort = bus.read().effort_nm[0]
    current = abs(effort) / servo.torque_constant_nm_per_a
    expected = servo.ambient_c + servo.thermal_resistance_c_per_w * current**2 * (
        servo.winding_resistance_ohm
    )
    assert temps[-1] == pytest.approx(expected, rel=1e-3)
    assert temps[-1] > servo.ambient_c + 1.0


def test_overheating_latches_and_only_reboot_clears(description: RobotDescription) -> None:
    bus = active_bus(description)
    bus.inject_overheat("J2")
    with pytest.raises(DeviceFaultError, match=r"J2.*overheating") as info:
        bus.read()
    assert info.value.joint == "J2"
    assert state(bus) is Lifecycle.FAULT
    assert "J2" in (bus.fault_reason or "")
    assert bus.latched_flags[1] == ERROR_OVERHEATING
    assert bus.latched_flags[0] == 0
    assert not bus.torque_enabled[1]
    run(bus.world, 0.01)
    assert bus.world.data.actuator_force[1] == 0.0

    bus.set_temperature("J2", 30.0)  # cooled down: the latch stays
    with pytest.raises(DeviceFaultError, match="reboot"):
        bus.recover()
    assert state(bus) is Lifecycle.FAULT
    assert bus.latched_flags[1] == ERROR_OVERHEATING

    bus.deactivate()
    bus.reboot("J2")
    assert bus.latched_flags[1] == 0
    bus.recover()
    assert state(bus) is Lifecycle.INACTIVE
    assert np.all(bus.read().error_flags == 0)
    bus.activate()
    assert bus.torque_enabled.all()
    with pytest.raises(LifecycleError, match="reboot"):
        bus.reboot("J1")  # not while ACTIVE
    with pytest.raises(ValueError, match="J7"):
        bus.set_temperature("J7", 20.0)


def test_reboot_while_still_hot_trips_again(description: RobotDescription) -> None:
    bus = active_bus(description)
    bus.inject_overheat("J1")
    with pytest.raises(DeviceFaultError):
        bus.read()
    bus.reboot("J1")
    bus.recover()
    with pytest.raises(DeviceFaultError, match="J1"):
        bus.read()
    assert state(bus) is Lifecycle.FAULT


def test_overheating_from_the_thermal_model(description: RobotDescription) -> None:
    servo = SimServoParams(thermal_time_constant_s=0.2)
    bus = active_bus(description, "bent", servo=servo, overheat_c=25.5)
    world = bus.world
    with pytest.raises(DeviceFaultError, match="J1") as info:
        for _ in range(200):
            run(world, 0.01)
            bus.read()
    assert info.value.joint == "J1"
    assert bus.latched_flags[0] & ERROR_OVERHEATING
    assert bus.temperatures_c[0] >= 25.5


def test_overload_latches_on_write(description: RobotDescription) -> None:
    servo = SimServoParams(stall_torque_nm=0.1)
    bus = active_bus(description, "bent", servo=servo, overload_time_s=0.2)
    world = bus.world
    goal = bus.read().position_rad.copy()
    with pytest.raises(DeviceFaultError, match="overload") as info:
        for _ in range(100):
            run(world, 0.01)
            bus.write(goal)
    assert info.value.joint == "J1"
    assert world.time_s == pytest.approx(0.2, abs=0.03)
    assert bus.latched_flags[0] == ERROR_OVERLOAD
    assert bus.latched_flags[1] == 0


def test_inject_error_and_activate_refused_while_latched(description: RobotDescription) -> None:
    bus = SimServoBus(arm_world(), description, JOINTS)
    bus.configure()
    bus.inject_error("J1", ERROR_OVERLOAD)
    with pytest.raises(DeviceFaultError, match="J1"):
        bus.activate()
    assert state(bus) is Lifecycle.FAULT
    bus.reboot("J1")
    bus.recover()
    bus.activate()
    assert state(bus) is Lifecycle.ACTIVE


def test_write_error_gives_fault(description: RobotDescription) -> None:
    bus = active_bus(description)
    bus.inject_write_error()
    with pytest.raises(CommunicationError):
        bus.write(bus.read().position_rad.copy())
    assert state(bus) is Lifecycle.FAULT


# ---------------------------------------------------------------------- world


def box_world(keyframe: str) -> SimWorld:
    return SimWorld(mujoco.MjModel.from_xml_string(BOX_XML), keyframe=keyframe)


def test_centre_of_pressure_under_a_static_box() -> None:
    world = box_world("air")
    assert world.foot_contacts() == (False, False)
    x, y, fz = world.centre_of_pressure()
    assert math.isnan(x) and math.isnan(y) and fz == 0.0
    run(world, 1.0)
    trunk = world.id_of(mujoco.mjtObj.mjOBJ_BODY, "trunk")
    com = world.data.subtree_com[trunk]
    x, y, fz = world.centre_of_pressure()
    assert abs(com[0]) > 0.01 and abs(com[1]) > 0.005  # off-centre on purpose
    assert x == pytest.approx(com[0], abs=1e-3)
    assert y == pytest.approx(com[1], abs=1e-3)
    weight = float(world.model.body_subtreemass[trunk]) * 9.81
    assert fz == pytest.approx(weight, rel=1e-3)
    assert world.foot_contacts() == (True, True)
    assert world.fell() is None
    assert world.trunk_tilt_deg() < 1.0


def test_fall_when_a_non_sole_geom_touches_the_floor() -> None:
    world = box_world("lying")
    run(world, 0.3)
    reason = world.fell()
    assert reason is not None
    assert "'bumper' touches the floor" in reason


def test_fall_when_the_trunk_tilts_too_far() -> None:
    world = box_world("tilted")
    assert world.trunk_tilt_deg() == pytest.approx(50.0, abs=1e-4)
    assert world.fell() == "trunk tilt 50.0 deg exceeds 45.0 deg"
    lenient = SimWorld(world.model, max_tilt_deg=60.0, keyframe="tilted")
    assert lenient.fell() is None


def test_world_names_and_keyframes() -> None:
    world = arm_world()
    with pytest.raises(ValueError, match="no keyframe 'nope'; known: bent"):
        world.reset("nope")
    with pytest.raises(ValueError, match=r"no geom named 'left_sole'.*centre_of_pressure"):
        world.centre_of_pressure()
    with pytest.raises(ValueError, match="n_substeps"):
        world.step(0)
    with pytest.raises(ValueError, match="max_tilt_deg"):
        SimWorld(world.model, max_tilt_deg=0.0)
    world.reset("bent")
    assert world.data.qpos[0] == 0.8
    run(world, 0.1)
    assert world.time_s == pytest.approx(0.1)
    world.reset()
    assert world.time_s == 0.0
    assert world.data.qpos[0] == 0.0


def test_apply_bar_force_acts_at_the_site() -> None:
    world = SimWorld(mujoco.MjModel.from_xml_string(FLOAT_XML))
    model, data = world.model, world.data
    body = world.id_of(mujoco.mjtObj.mjOBJ_BODY, "bar")
    force = np.array([1.0, -2.0, 0.5])
    free_torque = np.array([0.0, 0.03, 0.0])
    world.apply_bar_force(force, free_torque)
    lever = world.bar_point_w() - data.xipos[body]
    assert np.linalg.norm(lever) > 0.05
    manual = np.array(
        [
            lever[1] * force[2] - lever[2] * force[1],
            lever[2] * force[0] - lever[0] * force[2],
            lever[0] * force[1] - lever[1] * force[0],
        ]
    )
    np.testing.assert_allclose(data.xfrc_applied[body, :3], force)
    np.testing.assert_allclose(data.xfrc_applied[body, 3:], manual + free_torque, atol=1e-15)

    # Same motion as MuJoCo's own "force at a point" (mj_applyFT) through qfrc_applied.
    world.forward()
    qacc_xfrc = data.qacc.copy()
    data.xfrc_applied[:] = 0.0
    qfrc = np.zeros(model.nv)
    point = world.bar_point_w()
    mujoco.mj_applyFT(model, data, force, free_torque, point, body, qfrc)
    data.qfrc_applied[:] = qfrc
    world.forward()
    np.testing.assert_allclose(qacc_xfrc, data.qacc, atol=1e-12)
    # At rest, unrotated: the CoM accelerates at F/m (free joint: origin + alpha x r_com).
    r_com = data.xipos[body] - data.xpos[body]
    a_com = data.qacc[:3] + np.cross(data.qacc[3:6], r_com)
    np.testing.assert_allclose(a_com, force / 1.5, atol=1e-12)

    world.clear_bar_force()
    assert np.all(data.xfrc_applied == 0.0)
    with pytest.raises(ValueError, match="3-vectors"):
        world.apply_bar_force([1.0, 2.0])
    with pytest.raises(ValueError, match="non-finite"):
        world.apply_bar_force([math.nan, 0.0, 0.0])


# ---------------------------------------------------------------------- F/T sensor


def test_ft_reads_the_push_on_the_bar_in_the_site_frame() -> None:
    world = arm_world()
    sensor = SimForceTorqueSensor(world)
    sensor.configure()
    raw = sensor.read_raw()
    # Unloaded: the tool's weight (0.2 kg sphere 3 cm in front of the site), pulling down.
    np.testing.assert_allclose(raw.force_n, [0.0, 0.0, -0.2 * 9.81], atol=1e-9)
    np.testing.assert_allclose(raw.torque_nm, [0.0, 0.03 * 0.2 * 9.81, 0.0], atol=1e-9)
    sensor.tare(5)
    world.apply_bar_force([2.0, 0.0, 0.0])  # at bar_centre, 0.1 m left of the site
    world.forward()
    w = sensor.read()
    np.testing.assert_allclose(w.force_n, [2.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(w.torque_nm, [0.0, 0.0, -0.2], atol=1e-9)  # (0, .1, 0) x (2, 0, 0)


def test_ft_stops_streaming() -> None:
    world = arm_world()
    sensor = SimForceTorqueSensor(world, stopped_after_s=0.05)
    sensor.configure()
    run(world, 0.04)
    last = sensor.read_raw()
    last_force, last_stamp = last.force_n.copy(), last.stamp_s
    assert last_stamp == pytest.approx(0.04)
    world.apply_bar_force([5.0, 0.0, 0.0])
    run(world, 0.1)
    for _ in range(3):
        w = sensor.read_raw()
        assert w.stamp_s == last_stamp  # the stamp stops advancing
        np.testing.assert_array_equal(w.force_n, last_force)  # the value stays the last one
        run(world, 0.01)


def test_ft_noise_is_seeded() -> None:
    def samples(seed: int) -> FloatArray:
        world = arm_world()
        sensor = SimForceTorqueSensor(
            world, noise_force_n=0.1, noise_torque_nm=0.01, rng=np.random.default_rng(seed)
        )
        sensor.configure()
        return np.array([sensor.read_raw().force_n.copy() for _ in range(400)])

    a, b, c = samples(1), samples(1), samples(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.std(a[:, 0]) == pytest.approx(0.1, rel=0.15)
    assert np.mean(a[:, 2]) == pytest.approx(-0.2 * 9.81, abs=0.02)
    with pytest.raises(ValueError, match="Generator"):
        SimForceTorqueSensor(arm_world(), noise_force_n=0.1)
    with pytest.raises(ValueError, match="noise_torque_nm"):
        SimForceTorqueSensor(arm_world(), noise_torque_nm=-1.0)


def test_ft_configure_checks_the_model() -> None:
    model = mujoco.MjModel.from_xml_string(ARM_XML.replace('name="ft_torque"', 'name="t2"'))
    sensor = SimForceTorqueSensor(SimWorld(model))
    with pytest.raises(HalError, match="no sensor 'ft_torque'"):
        sensor.configure()
    assert state(sensor) is Lifecycle.FAULT


# --------------------------------------------------------------------------- servo group


def test_servo_group_matches_lone_buses_through_faults_and_lifecycles() -> None:
    """The batched group of one-joint buses (the Dynamixel emulator's servos) does exactly what
    14 lone buses do, call for call: random writes, reads, physics steps, injected faults and
    lifecycle changes, compared bit for bit after every operation."""
    import contextlib

    from robot_runtime.description import load_description
    from sim_backend.devices import SimServoGroup
    from sim_backend.mjcf import build_model

    d = load_description("small14")
    joints = d.joint_names
    n = len(joints)
    figures = SimServoParams(thermal_time_constant_s=2.0, stall_torque_nm=0.3)  # heats, overloads
    heat = [60.0 + i for i in range(n)]
    wa = SimWorld(build_model(d), keyframe="home")
    wb = SimWorld(build_model(d), keyframe="home")
    lone = [
        SimServoBus(wa, d, (j,), name=f"s {j}", servo=figures, overheat_c=h, overload_time_s=0.3)
        for j, h in zip(joints, heat, strict=True)
    ]
    group = SimServoGroup(
        wb, d, joints, names=[f"s {j}" for j in joints], servo=figures, overheat_c=heat,
        overload_time_s=0.3,
    )  # fmt: skip
    grouped = group.buses
    for bus in (*lone, *grouped):
        bus.configure()
    rng = np.random.default_rng(3)
    seen: set[str] = set()

    def same(tag: str) -> None:
        assert np.array_equal(wa.data.qpos, wb.data.qpos), tag
        assert np.array_equal(wa.data.ctrl, wb.data.ctrl), tag
        for a, b in zip(lone, grouped, strict=True):
            assert a.state is b.state, (tag, a.name)
            assert (a.fault_reason, a.fault_joint) == (b.fault_reason, b.fault_joint), tag
            sa, sb = a._states, b._states
            for f in ("position_rad", "velocity_radps", "effort_nm", "temperature_c",
                      "error_flags"):  # fmt: skip
                assert np.array_equal(getattr(sa, f), getattr(sb, f), equal_nan=True), (tag, f)
            seen.add(b.state.value)

    for it in range(1500):
        op = rng.choice(["step", "write", "read", "fault", "life"], p=[0.3, 0.3, 0.25, 0.07, 0.08])
        if op == "step":
            k = int(rng.integers(1, 4))
            wa.step(k)
            wb.step(k)
        elif op in ("write", "read"):
            m = rng.choice(n, size=int(rng.integers(1, n + 1)), replace=False)
            goals = rng.uniform(-1.5, 1.5, m.size)
            for i, g in zip(m, goals, strict=True):
                with contextlib.suppress(HalError):
                    if op == "write":
                        lone[i].write(np.array([g]))
                    else:
                        lone[i].read()
            if op == "write":
                group.write(m.astype(np.intp), goals)
            else:
                group.read(m.astype(np.intp))
        elif op == "fault":
            i, kind = int(rng.integers(n)), int(rng.integers(4))
            for bus in (lone[i], grouped[i]):
                if kind == 0:
                    bus.set_temperature(joints[i], heat[i] + 1)
                elif kind == 1:
                    bus.inject_error(joints[i], 0x20)
                elif kind == 2:
                    bus.inject_write_error()
                else:
                    bus.inject_read_error()
        else:
            i = int(rng.integers(n))
            for bus in (lone[i], grouped[i]):
                with contextlib.suppress(HalError):
                    if bus.state is Lifecycle.INACTIVE:
                        bus.activate()
                    elif bus.state is Lifecycle.ACTIVE:
                        bus.deactivate()
                    elif bus.state is Lifecycle.FAULT:
                        bus.set_temperature(joints[i], 25.0)
                        bus.deactivate()
                        bus.reboot(joints[i])
                        bus.recover()
        same(f"{it} {op}")
    assert {"active", "inactive", "fault"} <= seen  # the run went through every state
