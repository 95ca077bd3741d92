"""Robot description: the TOML format and its immutable dataclasses.

A description names the robot's links (length, mass, centre of mass, inertia), its feet, its arms
and its joints.  The topology is the paper's humanoid (trunk, two legs of thigh, shank and foot,
``arm_count`` identical arms of upper arm and forearm); joints are listed in the order used for
every joint-indexed array (``RobotDescription.joint_names``).

Conventions (see ``docs/robots.md``):

* Lengths in m, masses in kg, inertias in kg·m² about the link's centre of mass in the link frame
  ``[Ixx, Iyy, Izz]`` (y is the sagittal-plane normal: the sagittal model uses ``Iyy``).
* ``com_m`` is the distance of the link's centre of mass from its proximal joint, along the link
  (trunk: from the hip axis upward; thigh: from the hip; shank: from the knee; upper arm: from the
  shoulder; forearm: from the elbow).
* Masses of arm links are per arm; the sagittal model multiplies them by ``arm_count``.
* The foot is a flat sole; the ankle axis sits ``ankle_from_heel_m`` from the heel and
  ``ankle_height_m`` above the sole.
* Geometry for a simulator: limbs are capsules of ``radius_m`` (default 0.08 of the length), the
  trunk a box ``depth_m`` (x) by ``width_m`` (y) by ``length_m`` (z) from the hip axis upward
  (defaults 0.3 and 0.5 of its length), the foot a box of its sole size.
* Optional tables: ``[bar]`` (the bar held by both hands, with the force/torque sensor at its
  centre) and ``[servo]`` (the servo model of every joint: torque, speed, position-servo
  stiffness, and a thermal model).  Both are data only; ``sim_backend`` turns them into physics.
  ``[protection]`` overrides the thermal and overload thresholds (``docs/protection.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from robot_runtime.config import Table, load_toml, resolve
from robot_runtime.protection import ProtectionLimits, parse_protection

#: Roles a joint may play; the sagittal model uses the pitch joints, the lateral ones are held.
JOINT_ROLES = (
    "hip_roll",
    "hip_pitch",
    "knee",
    "ankle_pitch",
    "ankle_roll",
    "shoulder_pitch",
    "elbow",
)
SIDES = ("left", "right")


@dataclass(frozen=True, slots=True)
class Link:
    """One rigid link: length (m), mass (kg), CoM distance from the proximal joint (m), inertia
    about the CoM ``(Ixx, Iyy, Izz)`` (kg·m²), and its shape for a simulator (m).

    Limbs are capsules of ``radius_m`` (their ``width_m`` and ``depth_m`` are ``2 * radius_m``);
    the trunk is a box ``depth_m`` (x) by ``width_m`` (y) by ``length_m`` (z), whose ``radius_m``
    is half its smaller side.
    """

    name: str
    length_m: float
    mass_kg: float
    com_m: float
    inertia_kgm2: tuple[float, float, float]
    radius_m: float
    width_m: float
    depth_m: float


@dataclass(frozen=True, slots=True)
class Foot:
    """Flat sole: length and width (m), ankle position from the heel and above the sole (m),
    mass (kg) with its CoM given from the ankle ``(dx, dz)`` (m) and inertia (kg·m²)."""

    length_m: float
    width_m: float
    ankle_from_heel_m: float
    ankle_height_m: float
    mass_kg: float
    com_from_ankle_m: tuple[float, float]
    inertia_kgm2: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Joint:
    """A revolute joint: name, role, side (``left``/``right``), unit axis in the parent frame,
    position limits (rad), the id of its servo on the bus (``None``: not given), its speed limit
    (rad/s, used by the safety stage) and its torque limit (N·m; a simulator also clamps it to
    the servo's stall torque)."""

    name: str
    role: str
    side: str
    axis: tuple[float, float, float]
    lower_rad: float
    upper_rad: float
    servo_id: int | None = None
    max_velocity_radps: float = 6.0
    max_torque_nm: float = 1000.0


@dataclass(frozen=True, slots=True)
class Bar:
    """The bar held by both hands, with the force/torque sensor at its centre.

    The bar spans the two arm tips along y, so ``length_m`` equals twice the shoulder half-width
    (checked on loading).  It is a capsule of ``radius_m``; ``mass_kg`` is the bar with its hand
    clamps; the sensor (with the operator's handle) is a cube of ``sensor_size_m`` and
    ``sensor_mass_kg`` at the bar centre.
    """

    length_m: float
    radius_m: float
    mass_kg: float
    sensor_mass_kg: float
    sensor_size_m: float


@dataclass(frozen=True, slots=True)
class ServoModel:
    """The servo fitted to every joint: data only (a simulator or a thermal estimate uses it).

    Attributes:
        model: the servo's model name, e.g. ``"XL430-W250"``.
        stall_torque_nm: output torque at stall at ``nominal_voltage_v`` (N·m).
        no_load_speed_radps: output speed with no load at ``nominal_voltage_v`` (rad/s).
        kp_nm_per_rad: stiffness of the servo's position loop at the output (N·m/rad).
        damping_nms_per_rad: viscous damping at the output, e.g. the motor's back-EMF
            (N·m·s/rad).
        armature_kgm2: rotor inertia reflected to the output (kg·m²).
        thermal_resistance_c_per_w: winding-to-ambient thermal resistance (°C/W); NaN if not
            modelled (as every thermal number below).
        thermal_time_constant_s: time constant of the winding temperature (s).
        winding_resistance_ohm: motor winding resistance (Ω).
        torque_constant_nm_per_a: output torque per motor current (N·m/A).
        nominal_voltage_v: supply voltage the torque and speed figures are given at (V).
    """

    model: str
    stall_torque_nm: float
    no_load_speed_radps: float
    kp_nm_per_rad: float
    damping_nms_per_rad: float
    armature_kgm2: float
    thermal_resistance_c_per_w: float
    thermal_time_constant_s: float
    winding_resistance_ohm: float
    torque_constant_nm_per_a: float
    nominal_voltage_v: float


@dataclass(frozen=True, slots=True)
class RobotDescription:
    """A whole robot as described in its TOML file.

    ``height_m`` is ``robot.height_m`` when given (checked against :attr:`kinematic_height_m`),
    else the kinematic height; ``bar``, ``servo`` and ``protection`` are ``None`` when their
    tables are absent (``robot_runtime.protection`` then uses the servo model's defaults).
    """

    name: str
    source: str
    gravity_mps2: float
    arm_count: int
    trunk: Link
    thigh: Link
    shank: Link
    upper_arm: Link
    forearm: Link
    foot: Foot
    shoulder_from_hip_m: float
    hip_half_width_m: float
    shoulder_half_width_m: float
    joints: tuple[Joint, ...]
    height_m: float
    bar: Bar | None = None
    servo: ServoModel | None = None
    protection: ProtectionLimits | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in the order of every joint-indexed array."""
        return tuple(j.name for j in self.joints)

    @property
    def kinematic_height_m(self) -> float:
        """Height (m) of the top of the trunk over the sole, legs and trunk straight."""
        return _kinematic_height(self.foot, self.shank, self.thigh, self.trunk)

    @property
    def bar_mass_kg(self) -> float:
        """Mass (kg) of the bar with its sensor; 0 without a bar."""
        if self.bar is None:
            return 0.0
        return self.bar.mass_kg + self.bar.sensor_mass_kg

    @property
    def total_mass_kg(self) -> float:
        """Whole-body mass (kg): trunk, two legs with feet, ``arm_count`` arms, bar and sensor."""
        legs = 2.0 * (self.thigh.mass_kg + self.shank.mass_kg + self.foot.mass_kg)
        arms = self.arm_count * (self.upper_arm.mass_kg + self.forearm.mass_kg)
        return self.trunk.mass_kg + legs + arms + self.bar_mass_kg

    def joint(self, role: str, side: str) -> Joint:
        """The joint with this role on this side.

        Raises:
            KeyError: the robot has no such joint.
        """
        for j in self.joints:
            if j.role == role and j.side == side:
                return j
        raise KeyError(f"{self.name} has no {side} {role} joint")


#: Default shape of a link as fractions of its length (see the module docstring).
RADIUS_OF_LENGTH = 0.08
TRUNK_WIDTH_OF_LENGTH = 0.5
TRUNK_DEPTH_OF_LENGTH = 0.3
#: Default bar radius as a fraction of its length (the sensor's size defaults to the diameter).
BAR_RADIUS_OF_LENGTH = 0.06
#: How far the bar's length may differ from the distance between the arm tips (m).
BAR_SPAN_TOLERANCE_M = 1e-3
#: How far ``robot.height_m`` may differ from the kinematic height (fraction).
HEIGHT_TOLERANCE = 0.05


def _link(table: Table, name: str) -> Link:
    t = table.table(name)
    length = t.number("length_m", positive=True)
    mass = t.number("mass_kg", nonnegative=True)
    com = t.number("com_m", length / 2.0, lo=0.0, hi=length)
    inertia = t.vector("inertia_kgm2", 3, nonnegative=True)
    if name == "trunk":
        width = t.number("width_m", TRUNK_WIDTH_OF_LENGTH * length, positive=True)
        depth = t.number("depth_m", TRUNK_DEPTH_OF_LENGTH * length, positive=True)
        radius = 0.5 * min(width, depth)
    else:
        radius = t.number("radius_m", RADIUS_OF_LENGTH * length, positive=True)
        width = depth = 2.0 * radius
    return Link(name, length, mass, com, (inertia[0], inertia[1], inertia[2]), radius, width, depth)


def _bar(root: Table, shoulder_half_width: float) -> Bar | None:
    if not root.has("bar"):
        return None
    t = root.table("bar")
    length = t.number("length_m", positive=True)
    span = 2.0 * shoulder_half_width
    if abs(length - span) > BAR_SPAN_TOLERANCE_M:
        raise t.error(
            "length_m",
            length,
            f"must equal 2 * body.shoulder_half_width_m = {span:.4f} m (within "
            f"{BAR_SPAN_TOLERANCE_M * 1e3:.0f} mm): the bar spans the two arm tips",
        )
    radius = t.number("radius_m", BAR_RADIUS_OF_LENGTH * length, positive=True)
    return Bar(
        length_m=length,
        radius_m=radius,
        mass_kg=t.number("mass_kg", nonnegative=True),
        sensor_mass_kg=t.number("sensor_mass_kg", 0.0, nonnegative=True),
        sensor_size_m=t.number("sensor_size_m", 2.0 * radius, positive=True),
    )


def _optional(t: Table, name: str) -> float:
    """A positive number, or NaN when the key is absent (not modelled)."""
    return t.number(name, positive=True) if t.has(name) else math.nan


def _servo(root: Table) -> ServoModel | None:
    if not root.has("servo"):
        return None
    t = root.table("servo")
    return ServoModel(
        model=t.text("model"),
        stall_torque_nm=t.number("stall_torque_nm", positive=True),
        no_load_speed_radps=t.number("no_load_speed_radps", positive=True),
        kp_nm_per_rad=t.number("kp_nm_per_rad", positive=True),
        damping_nms_per_rad=t.number("damping_nms_per_rad", 0.0, nonnegative=True),
        armature_kgm2=t.number("armature_kgm2", 0.0, nonnegative=True),
        thermal_resistance_c_per_w=_optional(t, "thermal_resistance_c_per_w"),
        thermal_time_constant_s=_optional(t, "thermal_time_constant_s"),
        winding_resistance_ohm=_optional(t, "winding_resistance_ohm"),
        torque_constant_nm_per_a=_optional(t, "torque_constant_nm_per_a"),
        nominal_voltage_v=_optional(t, "nominal_voltage_v"),
    )


def load_description(name_or_path: str) -> RobotDescription:
    """Load and validate a robot description by name (``configs/robots/NAME.toml``) or path.

    Raises:
        ConfigError: the file is missing or malformed, a value is missing, negative, non-finite
            or out of range, a key is unknown, or the joints are inconsistent; the message names
            the file, the key and the value.
    """
    path = resolve("robots", name_or_path)
    root = load_toml(path)
    return parse_description(root, path)


def parse_description(root: Table, path: Path) -> RobotDescription:
    """Build a :class:`RobotDescription` from a parsed TOML table (see :func:`load_description`)."""
    robot = root.table("robot")
    name = robot.text("name")
    robot.text("summary", "")
    gravity = robot.number("gravity_mps2", 9.81, positive=True)
    arm_count = robot.integer("arm_count", 2, lo=1)
    height = robot.number("height_m", positive=True) if robot.has("height_m") else math.nan
    links = root.table("links")
    trunk = _link(links, "trunk")
    thigh = _link(links, "thigh")
    shank = _link(links, "shank")
    upper_arm = _link(links, "upper_arm")
    forearm = _link(links, "forearm")
    body = root.table("body", required=False)
    shoulder_from_hip = body.number(
        "shoulder_from_hip_m", trunk.length_m, positive=True, hi=trunk.length_m
    )
    hip_half_width = body.number("hip_half_width_m", 0.0, nonnegative=True)
    shoulder_half_width = body.number("shoulder_half_width_m", 0.0, nonnegative=True)

    ft = root.table("foot")
    length = ft.number("length_m", positive=True)
    foot = Foot(
        length_m=length,
        width_m=ft.number("width_m", positive=True),
        ankle_from_heel_m=ft.number("ankle_from_heel_m", lo=0.0, hi=length),
        ankle_height_m=ft.number("ankle_height_m", 0.0, nonnegative=True),
        mass_kg=ft.number("mass_kg", 0.0, nonnegative=True),
        com_from_ankle_m=_pair(ft.vector("com_from_ankle_m", 2, (0.0, 0.0))),
        inertia_kgm2=_triple(ft.vector("inertia_kgm2", 3, (0.0, 0.0, 0.0), nonnegative=True)),
    )

    joints: list[Joint] = []
    seen: set[str] = set()
    servo_ids: dict[int, str] = {}
    for jt in root.tables("joints"):
        jname = jt.text("name")
        if jname in seen:
            raise jt.error("name", jname, "duplicate joint name")
        seen.add(jname)
        servo_id: int | None = None
        if jt.has("servo_id"):
            servo_id = jt.integer("servo_id", lo=0)
            if servo_id in servo_ids:
                raise jt.error(
                    "servo_id", servo_id, f"duplicate servo id (joint {servo_ids[servo_id]})"
                )
            servo_ids[servo_id] = jname
        role = jt.text("role", choices=JOINT_ROLES)
        side = jt.text("side", choices=SIDES)
        axis = _triple(jt.vector("axis", 3, (0.0, 1.0, 0.0)))
        norm = sum(a * a for a in axis) ** 0.5
        if abs(norm - 1.0) > 1e-6:
            raise jt.error("axis", list(axis), "must be a unit vector")
        lower = jt.number("lower_rad")
        upper = jt.number("upper_rad")
        if not lower < upper:
            raise jt.error("upper_rad", upper, f"must be greater than lower_rad ({lower})")
        max_velocity = jt.number("max_velocity_radps", 6.0, positive=True)
        max_torque = jt.number("max_torque_nm", 1000.0, positive=True)
        joints.append(
            Joint(jname, role, side, axis, lower, upper, servo_id, max_velocity, max_torque)
        )
    for role in ("hip_pitch", "knee", "ankle_pitch", "shoulder_pitch", "elbow"):
        for side in SIDES:
            if not any(j.role == role and j.side == side for j in joints):
                raise root.error("joints", None, f"no {side} {role} joint is listed")
    bar = _bar(root, shoulder_half_width)
    servo = _servo(root)
    protection = None
    if root.has("protection"):
        protection = parse_protection(root.table("protection"), servo.model if servo else None)
    kinematic_height = _kinematic_height(foot, shank, thigh, trunk)
    if math.isnan(height):
        height = kinematic_height
    elif abs(height - kinematic_height) > HEIGHT_TOLERANCE * kinematic_height:
        raise robot.error(
            "height_m",
            height,
            f"differs by more than {HEIGHT_TOLERANCE:.0%} from the kinematic height "
            f"{kinematic_height:.4f} m (foot.ankle_height_m + shank, thigh and trunk lengths)",
        )
    root.finish()
    return RobotDescription(
        name=name,
        source=str(path),
        gravity_mps2=gravity,
        arm_count=arm_count,
        trunk=trunk,
        thigh=thigh,
        shank=shank,
        upper_arm=upper_arm,
        forearm=forearm,
        foot=foot,
        shoulder_from_hip_m=shoulder_from_hip,
        hip_half_width_m=hip_half_width,
        shoulder_half_width_m=shoulder_half_width,
        joints=tuple(joints),
        height_m=height,
        bar=bar,
        servo=servo,
        protection=protection,
    )


def _kinematic_height(foot: Foot, shank: Link, thigh: Link, trunk: Link) -> float:
    return foot.ankle_height_m + shank.length_m + thigh.length_m + trunk.length_m


def _pair(v: tuple[float, ...]) -> tuple[float, float]:
    return (v[0], v[1])


def _triple(v: tuple[float, ...]) -> tuple[float, float, float]:
    return (v[0], v[1], v[2])
