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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from robot_runtime.config import Table, load_toml, resolve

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
    about the CoM ``(Ixx, Iyy, Izz)`` (kg·m²)."""

    name: str
    length_m: float
    mass_kg: float
    com_m: float
    inertia_kgm2: tuple[float, float, float]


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
    position limits (rad)."""

    name: str
    role: str
    side: str
    axis: tuple[float, float, float]
    lower_rad: float
    upper_rad: float


@dataclass(frozen=True, slots=True)
class RobotDescription:
    """A whole robot as described in its TOML file."""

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

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in the order of every joint-indexed array."""
        return tuple(j.name for j in self.joints)

    @property
    def total_mass_kg(self) -> float:
        """Whole-body mass (kg): trunk, two legs with feet, ``arm_count`` arms."""
        legs = 2.0 * (self.thigh.mass_kg + self.shank.mass_kg + self.foot.mass_kg)
        arms = self.arm_count * (self.upper_arm.mass_kg + self.forearm.mass_kg)
        return self.trunk.mass_kg + legs + arms

    def joint(self, role: str, side: str) -> Joint:
        """The joint with this role on this side.

        Raises:
            KeyError: the robot has no such joint.
        """
        for j in self.joints:
            if j.role == role and j.side == side:
                return j
        raise KeyError(f"{self.name} has no {side} {role} joint")


def _link(table: Table, name: str) -> Link:
    t = table.table(name)
    length = t.number("length_m", positive=True)
    mass = t.number("mass_kg", nonnegative=True)
    com = t.number("com_m", length / 2.0, lo=0.0, hi=length)
    inertia = t.vector("inertia_kgm2", 3, nonnegative=True)
    return Link(name, length, mass, com, (inertia[0], inertia[1], inertia[2]))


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
    for jt in root.tables("joints"):
        jname = jt.text("name")
        if jname in seen:
            raise jt.error("name", jname, "duplicate joint name")
        seen.add(jname)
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
        joints.append(Joint(jname, role, side, axis, lower, upper))
    for role in ("hip_pitch", "knee", "ankle_pitch", "shoulder_pitch", "elbow"):
        for side in SIDES:
            if not any(j.role == role and j.side == side for j in joints):
                raise root.error("joints", None, f"no {side} {role} joint is listed")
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
    )


def _pair(v: tuple[float, ...]) -> tuple[float, float]:
    return (v[0], v[1])


def _triple(v: tuple[float, ...]) -> tuple[float, float, float]:
    return (v[0], v[1], v[2])
