"""Names, the nominal pose and index lookups of the MuJoCo model built by :mod:`sim_backend.mjcf`.

The MJCF names below are the contract between the model builder and everything that reads the
simulation (simulated devices, fall detection, scenarios, tests): use these constants, never the
literal strings.

* :func:`nominal_pose` is the standing pose of the ``home`` keyframe: feet side by side under the
  hips, knees slightly bent, trunk upright, bar in front at shoulder height.  It is computed from
  the description alone with the sagittal model, so it needs no MuJoCo.
* :class:`ModelIndex` resolves every name to MuJoCo ids and addresses once (after
  :func:`~sim_backend.mjcf.build_model`); the helpers take it so the per-step code does no name
  lookups.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from robot_runtime.description import SIDES, RobotDescription
from robot_runtime.model.sagittal import Pose, SagittalModel, evaluate

FLOOR_GEOM = "floor"
ROOT_JOINT = "root"
TRUNK_BODY = "trunk"
BAR_BODY = "bar"
#: The F/T sensor body at the bar centre; the operator's push goes on it (``xfrc_applied``).
FT_BODY = "ft_sensor"
PUSH_BODY = FT_BODY
FT_SITE = "ft_site"
FT_FORCE_SENSOR = "ft_force"
FT_TORQUE_SENSOR = "ft_torque"
#: The push point at the bar centre, a site of the sensor body: push the body owning it.
BAR_CENTRE_SITE = "bar_centre"
#: Sites the weld holds together: the bar's right end and the right arm tip.
BAR_RIGHT_END_SITE = "bar_right_end"
RIGHT_HAND_SITE = "right_hand"
LEFT_HAND_SITE = "left_hand"
BAR_WELD = "bar_weld"
HOME_KEY = "home"


def foot_body(side: str) -> str:
    """Name of the foot body of ``side`` (``left_foot``)."""
    return f"{side}_foot"


def sole_geom(side: str) -> str:
    """Name of the sole (foot box) geom of ``side`` (``left_sole``)."""
    return f"{side}_sole"


#: Default knee bend of the nominal pose: hip-to-ankle distance over the leg's full length.
LEG_EXTENSION = 0.95
#: Default reach of the nominal pose: shoulder-to-tip distance over the arm's full length.
ARM_EXTENSION = 0.7
NOMINAL_NEWTON_STEPS = 20


@dataclass(frozen=True, slots=True)
class NominalPose:
    """A standing pose of the whole robot (SI units, world frame, ground at z = 0).

    Attributes:
        joint_angles_rad: one angle per joint, in the description's joint order (rolls 0).
        trunk_x_m: x of the trunk frame (the hip axis, below the shoulder); the ankles are at
            x = 0.
        trunk_height_m: height of the trunk frame over the ground.
        shoulder_xz_m: shoulder position (x, z).
        tip_xz_m: arm tip (bar centre) position (x, z).
        zmp_x_m: static ZMP x of the pose with no external force (sagittal model).
    """

    joint_angles_rad: tuple[float, ...]
    trunk_x_m: float
    trunk_height_m: float
    shoulder_xz_m: tuple[float, float]
    tip_xz_m: tuple[float, float]
    zmp_x_m: float


def nominal_pose(
    d: RobotDescription,
    *,
    leg_extension: float = LEG_EXTENSION,
    arm_extension: float = ARM_EXTENSION,
) -> NominalPose:
    """The standing pose of the ``home`` keyframe.

    Both ankles at x = 0, the soles on the ground, feet side by side; the hip at the height where
    the hip-to-ankle distance is ``leg_extension`` of the leg's length; the arm tip ahead of the
    shoulder at shoulder height, ``arm_extension`` of the arm's length away; the shoulder (and
    hip) x chosen so that the static ZMP is over the middle of the soles, which leaves the same
    margin for a push forward and backward; the trunk upright, feet flat, roll joints at 0,
    both legs and both arms alike.

    Raises:
        UnreachablePoseError: the extensions ask for an impossible pose.
    """
    m = SagittalModel.from_description(d)
    ankle_z = d.foot.ankle_height_m
    hip_z = ankle_z + leg_extension * (m.l_thigh + m.l_shank)
    zs = hip_z + m.shoulder_from_hip
    reach = arm_extension * (m.l_upper + m.l_fore)
    target = m.sole_centre(0.0)
    p = Pose()
    xs = 0.0
    # Newton on the shoulder x: the static ZMP is affine in x_s for a fixed leg geometry, up to
    # the knees' small motion, so a few steps reach 1e-9 m.
    for _ in range(NOMINAL_NEWTON_STEPS):
        xz = evaluate(m, p, xs, zs, xs + reach, zs, 0.0, ankle_z, 0.0, ankle_z, 0.0, 0.0, 0.0)
        if abs(xz - target) < 1e-9:
            break
        xs -= (xz - target) / p.dxz_dxs
    xz = evaluate(m, p, xs, zs, xs + reach, zs, 0.0, ankle_z, 0.0, ankle_z, 0.0, 0.0, 0.0)
    hip0, knee0, ankle0, hip1, knee1, ankle1, shoulder, elbow = p.joint_angles()
    by_role = {
        ("hip_pitch", SIDES[0]): hip0,
        ("knee", SIDES[0]): knee0,
        ("ankle_pitch", SIDES[0]): ankle0,
        ("hip_pitch", SIDES[1]): hip1,
        ("knee", SIDES[1]): knee1,
        ("ankle_pitch", SIDES[1]): ankle1,
        ("shoulder_pitch", SIDES[0]): shoulder,
        ("elbow", SIDES[0]): elbow,
        ("shoulder_pitch", SIDES[1]): shoulder,
        ("elbow", SIDES[1]): elbow,
    }
    angles = tuple(by_role.get((j.role, j.side), 0.0) for j in d.joints)
    return NominalPose(angles, xs, hip_z, (xs, zs), (xs + reach, zs), xz)


IntArray = NDArray[np.intp]


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = int(mujoco.mj_name2id(model, kind, name))
    if i < 0:
        raise KeyError(
            f"the MuJoCo model has no {kind.name.removeprefix('mjOBJ_').lower()} "
            f"named {name!r} (was it built by sim_backend.mjcf?)"
        )
    return i


def _optional_id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    return int(mujoco.mj_name2id(model, kind, name))


@dataclass(frozen=True, slots=True)
class ModelIndex:
    """MuJoCo ids and addresses of the named parts, resolved once.

    Arrays are indexed in the description's joint order.  Ids of the bar, the sensor and the
    weld are -1 when the description has no bar.
    """

    joint_names: tuple[str, ...]
    qpos_adr: IntArray
    dof_adr: IntArray
    actuator_id: IntArray
    root_qpos_adr: int
    root_dof_adr: int
    trunk_body: int
    push_body: int
    ft_site: int
    ft_force_adr: int
    ft_torque_adr: int
    floor_geom: int
    sole_geoms: tuple[int, int]
    weld_sites: tuple[int, int]
    weld_eq: int
    home_key: int

    @classmethod
    def from_model(cls, model: mujoco.MjModel, d: RobotDescription) -> ModelIndex:
        """Resolve the names of a model built from ``d``.

        Raises:
            KeyError: a name is missing (the model was not built from this description).
        """
        jnt = mujoco.mjtObj.mjOBJ_JOINT
        joints = [_id(model, jnt, name) for name in d.joint_names]
        acts = [_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name) for name in d.joint_names]
        root = _id(model, jnt, ROOT_JOINT)
        has_bar = d.bar is not None
        sensor = mujoco.mjtObj.mjOBJ_SENSOR
        site = mujoco.mjtObj.mjOBJ_SITE
        body = mujoco.mjtObj.mjOBJ_BODY
        if has_bar:
            force = int(model.sensor_adr[_id(model, sensor, FT_FORCE_SENSOR)])
            torque = int(model.sensor_adr[_id(model, sensor, FT_TORQUE_SENSOR)])
        else:
            force = torque = -1
        lookup = _id if has_bar else _optional_id
        return cls(
            joint_names=d.joint_names,
            qpos_adr=np.array([model.jnt_qposadr[j] for j in joints], dtype=np.intp),
            dof_adr=np.array([model.jnt_dofadr[j] for j in joints], dtype=np.intp),
            actuator_id=np.array(acts, dtype=np.intp),
            root_qpos_adr=int(model.jnt_qposadr[root]),
            root_dof_adr=int(model.jnt_dofadr[root]),
            trunk_body=_id(model, body, TRUNK_BODY),
            push_body=lookup(model, body, PUSH_BODY),
            ft_site=lookup(model, site, FT_SITE),
            ft_force_adr=force,
            ft_torque_adr=torque,
            floor_geom=_id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM),
            sole_geoms=(
                _id(model, mujoco.mjtObj.mjOBJ_GEOM, sole_geom(SIDES[0])),
                _id(model, mujoco.mjtObj.mjOBJ_GEOM, sole_geom(SIDES[1])),
            ),
            weld_sites=(
                lookup(model, site, BAR_RIGHT_END_SITE),
                lookup(model, site, RIGHT_HAND_SITE),
            ),
            weld_eq=lookup(model, mujoco.mjtObj.mjOBJ_EQUALITY, BAR_WELD),
            home_key=_id(model, mujoco.mjtObj.mjOBJ_KEY, HOME_KEY),
        )


def non_foot_floor_contact(model: mujoco.MjModel, data: mujoco.MjData, ix: ModelIndex) -> int:
    """The id of a robot geom other than a sole that touches the floor (a fall), or -1.

    Real-time safe: reads the contact list, no allocation.
    """
    floor = ix.floor_geom
    soles = ix.sole_geoms
    for i in range(int(data.ncon)):
        c = data.contact[i]
        g1 = int(c.geom1)
        g2 = int(c.geom2)
        if g1 == floor and g2 not in soles:
            return g2
        if g2 == floor and g1 not in soles:
            return g1
    return -1


def loop_error_m(data: mujoco.MjData, ix: ModelIndex) -> float:
    """Distance (m) between the bar's right end and the right arm tip: how far the weld is from
    closing the arms-bar loop (0 without a bar)."""
    a, b = ix.weld_sites
    if a < 0:
        return 0.0
    dx = data.site_xpos[a] - data.site_xpos[b]
    return math.sqrt(float(dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2]))


def ft_force(data: mujoco.MjData, ix: ModelIndex) -> NDArray[np.float64]:
    """The F/T sensor's force (N) in the sensor frame, as MuJoCo reports it (a view).

    MuJoCo's ``force`` sensor gives the force the parent (the bar) exerts on the sensor body's
    subtree, in the site frame: a push of +1 N along the sensor's x on the handle reads -1 N
    once static (see docs/robots.md, "F/T sensor").
    """
    a = ix.ft_force_adr
    out: NDArray[np.float64] = data.sensordata[a : a + 3]
    return out


def ft_torque(data: mujoco.MjData, ix: ModelIndex) -> NDArray[np.float64]:
    """The F/T sensor's torque (N·m) in the sensor frame, about the site (a view)."""
    a = ix.ft_torque_adr
    out: NDArray[np.float64] = data.sensordata[a : a + 3]
    return out


def weld_force_n(data: mujoco.MjData, ix: ModelIndex) -> float:
    """Magnitude (N) of the force the bar weld carries between the bar and the right hand
    (0 without a bar).  With both arms commanded alike it is the right hand's share of the bar's
    weight and of any push; arms commanded inconsistently fight through it.

    Reads the constraint forces of the last step (``mj_step`` or ``mj_forward``).
    """
    if ix.weld_eq < 0:
        return 0.0
    sq = 0.0
    rows = 0
    weld = mujoco.mjtConstraint.mjCNSTR_EQUALITY
    for i in range(int(data.nefc)):
        if int(data.efc_type[i]) == weld and int(data.efc_id[i]) == ix.weld_eq:
            if rows < 3:  # the first three rows are the translation, in the world frame
                sq += float(data.efc_force[i]) ** 2
            rows += 1
    return math.sqrt(sq)
