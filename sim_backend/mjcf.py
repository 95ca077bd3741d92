"""The MuJoCo model of a robot, generated from its description.

:func:`build_mjcf` writes MJCF XML from a :class:`~robot_runtime.description.RobotDescription`
and nothing else: every length, mass, inertia, limit, gain and servo figure comes from the
description, so there is no second copy of any robot number.  What belongs to the simulator only
(time step, contact friction, weld stiffness) is a module constant or an argument, documented
below.  :func:`build_model` compiles it.  Names of bodies, geoms, sites and sensors are the
constants of :mod:`sim_backend.model`.

Layout (docs/robots.md, "MuJoCo model"):

* ``trunk`` carries the free joint ``root``; its frame is at the middle of the hip axis, z up.
  The trunk is a box from the hip axis upward.
* Each leg: ``<side>_thigh`` at (0, ±hip_half_width, 0) with hip roll then hip pitch (two
  hinges of one body, roll nearer the trunk), ``<side>_shank`` with the knee, ``<side>_foot``
  with ankle pitch then ankle roll; the sole box ``<side>_sole`` has its bottom face
  ``ankle_height_m`` below the ankle and spans ``ankle_from_heel_m`` behind it.
* Each arm: ``<side>_upper_arm`` at (0, ±shoulder_half_width, shoulder_from_hip) with the
  shoulder pitch, ``<side>_forearm`` with the elbow; the arm tip is the forearm's distal end.
  Link frames coincide with the world's when every joint is at 0 (limbs hanging down).
* The bar is a rigid child of the LEFT forearm at its tip (capsule along -y of the bar's length)
  and is held to the RIGHT forearm tip by the weld ``bar_weld`` between the sites
  ``bar_right_end`` and ``right_hand``.  The two site frames coincide whenever both arms have
  the same joint angles, so the weld closes the loop without internal force for any consistent
  arm command (a free bar with two welds leaves a loop error of about 11 mm).
* The F/T sensor is the body ``ft_sensor``, a child of the bar at its centre, carrying the
  sensor's (and handle's) mass, the site ``ft_site`` and the sensors ``ft_force`` /
  ``ft_torque``.  The operator's handle is on the sensor's tool side, so a push applied to
  ``ft_sensor`` (``xfrc_applied``) goes entirely through the sensor into the bar, whatever way
  the bar then shares it between the two arms.  The site ``bar_centre`` (the push point) is on
  ``ft_sensor`` too.  The sensor frame is the left forearm's frame.
* One ``position`` actuator per joint, named like the joint, in the description's joint order:
  ``kp`` from ``[servo]``, force clamped to the joint's ``max_torque_nm`` and the servo's stall
  torque, control range the joint's limits.  Joints get the servo's armature and damping.
* Contacts: every robot geom collides with the floor and with nothing of the robot
  (``contype=1 conaffinity=0``), so a fall shows as a non-sole geom touching ``floor``.
  ``cone="elliptic" impratio="10"`` keeps the feet from creeping under a sustained push.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable

import mujoco

from robot_runtime.description import SIDES, Link, RobotDescription
from robot_runtime.errors import ConfigError
from sim_backend.model import (
    BAR_BODY,
    BAR_CENTRE_SITE,
    BAR_RIGHT_END_SITE,
    BAR_WELD,
    FLOOR_GEOM,
    FT_BODY,
    FT_FORCE_SENSOR,
    FT_SITE,
    FT_TORQUE_SENSOR,
    HOME_KEY,
    LEFT_HAND_SITE,
    RIGHT_HAND_SITE,
    ROOT_JOINT,
    TRUNK_BODY,
    foot_body,
    nominal_pose,
    sole_geom,
)

#: Physics time step (s) of :func:`build_model` unless told otherwise.
TIMESTEP_S = 0.001
#: Sliding, torsional and rolling friction of the floor (MuJoCo takes the larger of the two
#: geoms' values; robot geoms keep MuJoCo's default 1, 0.005, 0.0001).
FLOOR_FRICTION = (1.0, 0.005, 0.0001)
#: Time constant (s) and damping ratio of the bar weld; stiffer than MuJoCo's default (0.02 s)
#: so the loop error stays well under a millimetre.  MuJoCo raises it to 2 time steps if smaller.
WELD_SOLREF = (0.005, 1.0)
#: Integrator: implicit in velocity, so the servos' damping is stable at any step.
INTEGRATOR = "implicitfast"
#: Collision bits of robot geoms (collide with the floor, not with each other) and of the floor.
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 1, 0
FLOOR_CONTYPE, FLOOR_CONAFFINITY = 1, 1
#: Thickness of the sole box over the sole length when the ankle sits on the sole.
FLAT_SOLE_THICKNESS = 0.05

_LEG = ("hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
_ARM = ("shoulder_pitch", "elbow")


def _f(*values: float) -> str:
    """Numbers as MJCF text, each the shortest string that reads back as the same float."""
    return " ".join(repr(float(v)) for v in values)


def _sub(parent: ET.Element, tag: str, **attrib: str) -> ET.Element:
    return ET.SubElement(parent, tag, attrib)


def _inertial(
    body: ET.Element, pos: tuple[float, float, float], mass: float, inertia: Iterable[float]
) -> None:
    _sub(body, "inertial", pos=_f(*pos), mass=_f(mass), diaginertia=_f(*inertia))


def _robot_geom(body: ET.Element, name: str, **attrib: str) -> ET.Element:
    return _sub(
        body,
        "geom",
        name=name,
        contype=str(ROBOT_CONTYPE),
        conaffinity=str(ROBOT_CONAFFINITY),
        **attrib,
    )


def _check_massive(d: RobotDescription) -> None:
    """Every body with a joint needs mass and inertia in MuJoCo."""
    links: tuple[tuple[str, Link], ...] = (
        ("links.trunk", d.trunk), ("links.thigh", d.thigh), ("links.shank", d.shank),
        ("links.upper_arm", d.upper_arm), ("links.forearm", d.forearm),
    )  # fmt: skip
    for key, link in links:
        if link.mass_kg <= 0.0:
            raise ConfigError(
                d.source,
                f"{key}.mass_kg",
                link.mass_kg,
                "the simulator needs every moving link to have mass",
            )
        if sum(link.inertia_kgm2) <= 0.0:
            raise ConfigError(
                d.source,
                f"{key}.inertia_kgm2",
                list(link.inertia_kgm2),
                "the simulator needs every moving link to have inertia",
            )
    if d.foot.mass_kg <= 0.0:
        raise ConfigError(
            d.source, "foot.mass_kg", d.foot.mass_kg, "the simulator needs the foot to have mass"
        )
    if sum(d.foot.inertia_kgm2) <= 0.0:
        raise ConfigError(
            d.source,
            "foot.inertia_kgm2",
            list(d.foot.inertia_kgm2),
            "the simulator needs the foot to have inertia",
        )
    if d.arm_count != 2:
        raise ConfigError(
            d.source,
            "robot.arm_count",
            d.arm_count,
            "the simulator builds two arms holding the bar",
        )


class _Builder:
    """Writes the body tree and records the hinge order MuJoCo will give the joints."""

    def __init__(self, d: RobotDescription) -> None:
        self.d = d
        servo = d.servo
        if servo is None:
            raise ConfigError(
                d.source, "servo", None, "the simulator needs a [servo] table (stiffness, torque)"
            )
        self.servo = servo
        self.tree_order: list[str] = []

    def hinges(self, body: ET.Element, side: str, roles: Iterable[str]) -> None:
        for role in roles:
            j = next((j for j in self.d.joints if j.role == role and j.side == side), None)
            if j is None:
                continue  # e.g. a sagittal robot without roll joints
            _sub(body, "joint", name=j.name, type="hinge", pos="0 0 0", axis=_f(*j.axis),
                 range=_f(j.lower_rad, j.upper_rad), limited="true",
                 armature=_f(self.servo.armature_kgm2),
                 damping=_f(self.servo.damping_nms_per_rad))  # fmt: skip
            self.tree_order.append(j.name)

    def limb(
        self,
        parent: ET.Element,
        name: str,
        pos: tuple[float, float, float],
        link: Link,
        side: str,
        roles: Iterable[str],
    ) -> ET.Element:
        """A capsule link hanging from ``pos`` along -z, its joints and mass properties."""
        body = _sub(parent, "body", name=name, pos=_f(*pos))
        self.hinges(body, side, roles)
        _inertial(body, (0.0, 0.0, -link.com_m), link.mass_kg, link.inertia_kgm2)
        _robot_geom(body, name, type="capsule", size=_f(link.radius_m),
                    fromto=_f(0.0, 0.0, 0.0, 0.0, 0.0, -link.length_m))  # fmt: skip
        return body

    def leg(self, trunk: ET.Element, side: str) -> None:
        d = self.d
        y = d.hip_half_width_m if side == SIDES[0] else -d.hip_half_width_m
        # Two hinges in one body: MuJoCo applies them in order, so roll is nearer the trunk.
        thigh = self.limb(trunk, f"{side}_thigh", (0.0, y, 0.0), d.thigh, side, _LEG[:2])
        shank = self.limb(thigh, f"{side}_shank", (0.0, 0.0, -d.thigh.length_m), d.shank,
                          side, _LEG[2:3])  # fmt: skip
        ft = d.foot
        foot = _sub(shank, "body", name=foot_body(side), pos=_f(0.0, 0.0, -d.shank.length_m))
        self.hinges(foot, side, _LEG[3:])  # ankle pitch, then roll
        _inertial(foot, (ft.com_from_ankle_m[0], 0.0, ft.com_from_ankle_m[1]), ft.mass_kg,
                  ft.inertia_kgm2)  # fmt: skip
        thick = ft.ankle_height_m if ft.ankle_height_m > 0.0 else FLAT_SOLE_THICKNESS * ft.length_m
        _robot_geom(foot, sole_geom(side), type="box",
                    pos=_f(0.5 * ft.length_m - ft.ankle_from_heel_m, 0.0,
                           -ft.ankle_height_m + 0.5 * thick),
                    size=_f(0.5 * ft.length_m, 0.5 * ft.width_m, 0.5 * thick))  # fmt: skip

    def arm(self, trunk: ET.Element, side: str) -> ET.Element:
        """The arm of ``side``; returns the forearm body."""
        d = self.d
        y = d.shoulder_half_width_m if side == SIDES[0] else -d.shoulder_half_width_m
        upper = self.limb(trunk, f"{side}_upper_arm", (0.0, y, d.shoulder_from_hip_m),
                          d.upper_arm, side, _ARM[:1])  # fmt: skip
        fore = self.limb(upper, f"{side}_forearm", (0.0, 0.0, -d.upper_arm.length_m),
                         d.forearm, side, _ARM[1:])  # fmt: skip
        hand = LEFT_HAND_SITE if side == SIDES[0] else RIGHT_HAND_SITE
        _sub(fore, "site", name=hand, pos=_f(0.0, 0.0, -d.forearm.length_m), size="0.002")
        return fore

    def bar(self, left_forearm: ET.Element) -> None:
        """Bar on the left tip, sensor body at its centre (see the module docstring)."""
        bar = self.d.bar
        if bar is None:
            return
        length, r, m = bar.length_m, bar.radius_m, bar.mass_kg
        body = _sub(left_forearm, "body", name=BAR_BODY,
                    pos=_f(0.0, 0.0, -self.d.forearm.length_m))  # fmt: skip
        if m > 0.0:
            # Uniform solid cylinder along y about its centre.
            side = m * (3.0 * r * r + length * length) / 12.0
            _inertial(body, (0.0, -0.5 * length, 0.0), m, (side, 0.5 * m * r * r, side))
        _robot_geom(body, BAR_BODY, type="capsule", size=_f(r),
                    fromto=_f(0.0, 0.0, 0.0, 0.0, -length, 0.0))  # fmt: skip
        _sub(body, "site", name=BAR_RIGHT_END_SITE, pos=_f(0.0, -length, 0.0), size="0.002")
        ft = _sub(body, "body", name=FT_BODY, pos=_f(0.0, -0.5 * length, 0.0))
        s, ms = bar.sensor_size_m, bar.sensor_mass_kg
        if ms > 0.0:
            cube = ms * s * s / 6.0  # uniform cube about its centre
            _inertial(ft, (0.0, 0.0, 0.0), ms, (cube, cube, cube))
        _robot_geom(ft, FT_BODY, type="box", size=_f(0.5 * s, 0.5 * s, 0.5 * s))
        _sub(ft, "site", name=FT_SITE, pos="0 0 0", size=_f(0.25 * s))
        # The push point: on the sensor body, so a push there goes through the sensor.
        _sub(ft, "site", name=BAR_CENTRE_SITE, pos="0 0 0", size="0.002")


def build_mjcf(d: RobotDescription, *, timestep_s: float = TIMESTEP_S) -> str:
    """MJCF XML of the robot ``d`` standing on a floor, with the ``home`` keyframe.

    Raises:
        ConfigError: the description cannot be simulated (no ``[servo]`` table, a moving link
            without mass or inertia, not two arms, or joints listed in an order that is not
            the body tree's: per limb, proximal to distal, hip roll before hip pitch, ankle
            pitch before ankle roll); the message names the file and the key.
    """
    _check_massive(d)
    b = _Builder(d)
    servo = b.servo
    pose = nominal_pose(d)

    root = ET.Element("mujoco", model=d.name)
    _sub(root, "compiler", angle="radian", inertiafromgeom="false", autolimits="true")
    _sub(root, "option", timestep=_f(timestep_s), gravity=_f(0.0, 0.0, -d.gravity_mps2),
         integrator=INTEGRATOR, cone="elliptic", impratio="10")  # fmt: skip
    world = _sub(root, "worldbody")
    _sub(world, "light", name="sun", pos="0 0 2", dir="0 0 -1", directional="true")
    _sub(world, "geom", name=FLOOR_GEOM, type="plane", size="0 0 0.05",
         contype=str(FLOOR_CONTYPE), conaffinity=str(FLOOR_CONAFFINITY),
         friction=_f(*FLOOR_FRICTION))  # fmt: skip

    trunk = _sub(world, "body", name=TRUNK_BODY, pos=_f(pose.trunk_x_m, 0.0, pose.trunk_height_m))
    _sub(trunk, "freejoint", name=ROOT_JOINT)
    t = d.trunk
    _inertial(trunk, (0.0, 0.0, t.com_m), t.mass_kg, t.inertia_kgm2)
    _robot_geom(trunk, TRUNK_BODY, type="box", pos=_f(0.0, 0.0, 0.5 * t.length_m),
                size=_f(0.5 * t.depth_m, 0.5 * t.width_m, 0.5 * t.length_m))  # fmt: skip

    # Limbs in the order their first joint appears in the description, so that MuJoCo's
    # depth-first joint order is the description's.
    first: dict[tuple[str, str], int] = {}
    for i, j in enumerate(d.joints):
        limb = "arm" if j.role in _ARM else "leg"
        first.setdefault((limb, j.side), i)
    left_forearm: ET.Element | None = None
    for limb, side in sorted(first, key=first.__getitem__):
        if limb == "leg":
            b.leg(trunk, side)
        else:
            fore = b.arm(trunk, side)
            if side == SIDES[0]:
                left_forearm = fore
    if left_forearm is not None:
        b.bar(left_forearm)
    if tuple(b.tree_order) != d.joint_names:
        raise ConfigError(
            d.source,
            "joints",
            None,
            "the simulator needs the joints listed limb by limb, proximal to "
            "distal (hip roll, hip pitch, knee, ankle pitch, ankle roll; shoulder, "
            f"elbow); listed {list(d.joint_names)}, body tree {b.tree_order}",
        )

    if d.bar is not None:
        eq = _sub(root, "equality")
        _sub(eq, "weld", name=BAR_WELD, site1=BAR_RIGHT_END_SITE, site2=RIGHT_HAND_SITE,
             solref=_f(*WELD_SOLREF))  # fmt: skip

    act = _sub(root, "actuator")
    for j in d.joints:
        limit = min(j.max_torque_nm, servo.stall_torque_nm)
        _sub(act, "position", name=j.name, joint=j.name, kp=_f(servo.kp_nm_per_rad),
             ctrlrange=_f(j.lower_rad, j.upper_rad), forcerange=_f(-limit, limit))  # fmt: skip

    if d.bar is not None:
        sens = _sub(root, "sensor")
        _sub(sens, "force", name=FT_FORCE_SENSOR, site=FT_SITE)
        _sub(sens, "torque", name=FT_TORQUE_SENSOR, site=FT_SITE)

    keys = _sub(root, "keyframe")
    qpos = (pose.trunk_x_m, 0.0, pose.trunk_height_m, 1.0, 0.0, 0.0, 0.0, *pose.joint_angles_rad)
    _sub(keys, "key", name=HOME_KEY, qpos=_f(*qpos), ctrl=_f(*pose.joint_angles_rad))

    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def build_model(d: RobotDescription, timestep_s: float = TIMESTEP_S) -> mujoco.MjModel:
    """Compile :func:`build_mjcf` of ``d`` into a MuJoCo model.

    Raises:
        ConfigError: as :func:`build_mjcf`, or MuJoCo refuses the model (its message kept).
    """
    if not (math.isfinite(timestep_s) and timestep_s > 0.0):
        raise ConfigError("<none>", "timestep_s", timestep_s, "must be a positive time step")
    xml = build_mjcf(d, timestep_s=timestep_s)
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        raise ConfigError(d.source, "", None, f"MuJoCo refused the model: {exc}") from exc
