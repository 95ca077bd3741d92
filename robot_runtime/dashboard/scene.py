"""Geometry of the dashboard's scene: where the robot's links, soles and support polygon are,
from one row of the closed-loop trace.  Pure numpy: no rerun, no I/O.

Frames and units: the world frame of the trace (x forward, y left, z up; the paper's sagittal
plane is the world's x-z plane), metres and radians.  The sagittal chains (hip -> knee ->
ankle, shoulder -> elbow -> tip) follow :mod:`robot_runtime.model.sagittal` and
:func:`robot_runtime.model.kinematics.forward_kinematics`: pitch about +y, zero with the limb
hanging straight down.  The lateral offsets come from the description: the hips at
``±hip_half_width_m``, the shoulders (and hands) at ``±shoulder_half_width_m``; each leg is
rolled about x by its measured hip roll (the lean of ``robot_runtime.control.whole_body``), its
sole by the ankle roll after that.

Where the hip is: the trace's shoulder ``rs_x``, ``rs_z`` (the controller's shoulder) minus
``shoulder_from_hip_m``; sideways, the pelvis is put where the two ankles' mean lateral offset
is zero (the lean moves the pelvis, not the feet).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robot_runtime.description import SIDES, RobotDescription
from robot_runtime.model.sagittal import SagittalModel

FloatArray = NDArray[np.float64]

#: Leg joint roles in chain order (hip roll first).
LEG_ROLES = ("hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
#: Arm joint roles in chain order.
ARM_ROLES = ("shoulder_pitch", "elbow")


def _rx(a: float) -> FloatArray:
    """Rotation about +x by ``a`` (rad)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(p: float) -> FloatArray:
    """Rotation about +y by ``p`` (rad), the sagittal model's pitch: (0, 0, -1) -> (-sin p, 0,
    -cos p)."""
    c, s = math.cos(p), math.sin(p)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True, slots=True)
class Skeleton:
    """The robot's pose in the world frame (m), one row of the trace.

    Attributes:
        strips: polylines, each ``(k, 3)``: trunk, pelvis, shoulders, each leg (hip, knee,
            ankle), each arm (shoulder, elbow, hand), the bar (hand to hand).
        strip_names: a label per strip.
        joints: every joint point ``(n, 3)`` (hips, knees, ankles, shoulders, elbows, hands).
        soles: the closed outline of each sole ``(5, 3)``, left then right.
        ankles: the two ankles ``(2, 3)``, left then right.
        pelvis_y: lateral position of the pelvis's middle (m).
    """

    strips: tuple[FloatArray, ...]
    strip_names: tuple[str, ...]
    joints: FloatArray
    soles: tuple[FloatArray, FloatArray]
    ankles: FloatArray
    pelvis_y: float


@dataclass(frozen=True, slots=True)
class Sagittal:
    """The robot in the sagittal plane (x, z in m, world), like the paper's Fig. 2.

    Attributes:
        strips: polylines ``(k, 2)`` in (x, z): each leg (hip, knee, ankle, heel, toe... the
            sole), the trunk (hip to shoulder), the arm (shoulder, elbow, tip).
        strip_names: a label per strip.
    """

    strips: tuple[FloatArray, ...]
    strip_names: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class SagittalBounds:
    """The extent of the sagittal view, in the frame that follows the robot (m): x forward
    from the hip's x, z up from the ground (world z).

    Attributes:
        x_min, x_max: behind and in front of the hip (m); the robot's reach, a step either way.
        z_min, z_max: below the ground and above the shoulder (m).
    """

    x_min: float
    x_max: float
    z_min: float
    z_max: float

    @property
    def width(self) -> float:
        """x_max - x_min (m)."""
        return self.x_max - self.x_min

    @property
    def height(self) -> float:
        """z_max - z_min (m)."""
        return self.z_max - self.z_min


class SceneGeometry:
    """Constants of the scene of one robot, built once from its description.

    Args:
        description: the robot (link lengths, foot, lateral offsets, joint roles).

    Joints the robot lacks (the paper humanoid has no roll joints) count as zero.
    """

    def __init__(self, description: RobotDescription) -> None:
        self.description = description
        self.model = SagittalModel.from_description(description)
        self.hip_half_width = description.hip_half_width_m
        self.shoulder_half_width = description.shoulder_half_width_m
        self.shoulder_from_hip = description.shoulder_from_hip_m
        foot = description.foot
        self.foot_length = foot.length_m
        self.foot_width = foot.width_m
        self.ankle_from_heel = foot.ankle_from_heel_m
        self.ankle_height = foot.ankle_height_m
        index = {(j.role, j.side): i for i, j in enumerate(description.joints)}
        self.leg_index: tuple[tuple[int, ...], ...] = tuple(
            tuple(index.get((r, s), -1) for r in LEG_ROLES) for s in SIDES
        )
        self.arm_index: tuple[tuple[int, ...], ...] = tuple(
            tuple(index.get((r, s), -1) for r in ARM_ROLES) for s in SIDES
        )
        # sole outline in the foot frame: heel-right, toe-right, toe-left, heel-left, closed
        heel = -self.ankle_from_heel
        toe = heel + self.foot_length
        hw = 0.5 * self.foot_width
        z = -self.ankle_height
        self._sole = np.array(
            [[heel, -hw, z], [toe, -hw, z], [toe, hw, z], [heel, hw, z], [heel, -hw, z]]
        )
        #: labels of :attr:`Skeleton.strips` and :attr:`Sagittal.strips`, in order.
        self.strip_names = (
            *(f"{s} leg" for s in SIDES), "trunk", "pelvis", *(f"{s} arm" for s in SIDES),
            "shoulders", "bar",
        )  # fmt: skip
        self.sagittal_names = (*(f"{s} leg" for s in SIDES), "trunk", "arm")

    def sagittal_bounds(self, margin_m: float = 0.02) -> SagittalBounds:
        """Where the robot can be in the sagittal view (frame of :class:`SagittalBounds`), from
        its size alone, with ``margin_m`` (m) on every side: from the ground to the standing
        shoulder height; behind the hip by a leg's length (a foot a step back), in front by the
        longer of the arm's reach and a leg's length plus the toe (a foot a step forward)."""
        m = self.model
        leg = m.l_thigh + m.l_shank
        toe = self.foot_length - self.ankle_from_heel
        shoulder_z = self.ankle_height + leg + self.shoulder_from_hip
        return SagittalBounds(
            x_min=-(leg + self.ankle_from_heel) - margin_m,
            x_max=max(m.l_upper + m.l_fore, leg + toe) + margin_m,
            z_min=-margin_m,
            z_max=shoulder_z + margin_m,
        )

    @staticmethod
    def _angle(q: FloatArray, i: int) -> float:
        return float(q[i]) if i >= 0 else 0.0

    def skeleton(self, hip_x: float, hip_z: float, q: FloatArray) -> Skeleton:
        """The pose of the robot whose hip middle is at (``hip_x``, ``hip_z``) (m, world) and
        whose joints are at ``q`` (rad, description order)."""
        m = self.model
        a = self._angle
        legs: list[tuple[FloatArray, FloatArray, FloatArray, float]] = []
        for side, (i_hr, i_hp, i_kn, i_ap, i_ar) in enumerate(self.leg_index):
            hr, hp, kn, ap, ar = a(q, i_hr), a(q, i_hp), a(q, i_kn), a(q, i_ap), a(q, i_ar)
            r_hip = _rx(hr)
            down = np.array([0.0, 0.0, -1.0])
            knee = r_hip @ _ry(hp) @ (m.l_thigh * down)
            ankle = knee + r_hip @ _ry(hp + kn) @ (m.l_shank * down)
            r_foot = r_hip @ _ry(hp + kn + ap) @ _rx(ar)
            sole = self._sole @ r_foot.T + ankle
            y0 = self.hip_half_width if side == 0 else -self.hip_half_width
            legs.append((knee, ankle, sole, y0))
        # the pelvis sits where the ankles' mean lateral offset from their hips is zero
        pelvis_y = -0.5 * (legs[0][1][1] + legs[1][1][1])
        centre = np.array([hip_x, pelvis_y, hip_z])
        strips: list[FloatArray] = []
        names: list[str] = []
        joints: list[FloatArray] = []
        soles: list[FloatArray] = []
        ankles: list[FloatArray] = []
        hips: list[FloatArray] = []
        for side, (knee, ankle, sole, y0) in enumerate(legs):
            hip = centre + np.array([0.0, y0, 0.0])
            pts = np.stack([hip, hip + knee, hip + ankle])
            strips.append(pts)
            names.append(f"{SIDES[side]} leg")
            joints.extend(pts)
            soles.append(sole + hip)
            ankles.append(hip + ankle)
            hips.append(hip)
        shoulder_c = centre + np.array([0.0, 0.0, self.shoulder_from_hip])
        strips.append(np.stack([centre, shoulder_c]))
        names.append("trunk")
        strips.append(np.stack(hips))
        names.append("pelvis")
        hands: list[FloatArray] = []
        shoulders: list[FloatArray] = []
        for side, (i_sh, i_el) in enumerate(self.arm_index):
            sh, el = a(q, i_sh), a(q, i_el)
            y0 = self.shoulder_half_width if side == 0 else -self.shoulder_half_width
            shoulder = shoulder_c + np.array([0.0, y0, 0.0])
            down = np.array([0.0, 0.0, -1.0])
            elbow = shoulder + _ry(sh) @ (m.l_upper * down)
            hand = elbow + _ry(sh + el) @ (m.l_fore * down)
            pts = np.stack([shoulder, elbow, hand])
            strips.append(pts)
            names.append(f"{SIDES[side]} arm")
            joints.extend(pts)
            hands.append(hand)
            shoulders.append(shoulder)
        strips.append(np.stack(shoulders))
        names.append("shoulders")
        strips.append(np.stack(hands))
        names.append("bar")
        return Skeleton(
            tuple(strips),
            tuple(names),
            np.stack(joints),
            (soles[0], soles[1]),
            np.stack(ankles),
            float(pelvis_y),
        )

    def sagittal(self, hip_x: float, hip_z: float, q: FloatArray) -> Sagittal:
        """The sagittal chains (x, z in m) of the robot whose hip is at (``hip_x``,
        ``hip_z``): the pitch joints of each leg and of the left arm (both arms move as one
        in the paper's model)."""
        m = self.model
        a = self._angle
        strips: list[FloatArray] = []
        names: list[str] = []
        for side, (_hr, i_hp, i_kn, i_ap, _ar) in enumerate(self.leg_index):
            hp, kn, ap = a(q, i_hp), a(q, i_kn), a(q, i_ap)
            kx, kz = hip_x - m.l_thigh * math.sin(hp), hip_z - m.l_thigh * math.cos(hp)
            ax, az = kx - m.l_shank * math.sin(hp + kn), kz - m.l_shank * math.cos(hp + kn)
            p = hp + kn + ap
            heel, toe = -self.ankle_from_heel, self.foot_length - self.ankle_from_heel
            h = -self.ankle_height
            hx, hz = (
                ax + heel * math.cos(p) + h * math.sin(p),
                az - heel * math.sin(p) + h * math.cos(p),
            )
            tx, tz = (
                ax + toe * math.cos(p) + h * math.sin(p),
                az - toe * math.sin(p) + h * math.cos(p),
            )
            strips.append(
                np.array([[hip_x, hip_z], [kx, kz], [ax, az], [hx, hz], [tx, tz], [ax, az]])
            )
            names.append(f"{SIDES[side]} leg")
        sz = hip_z + self.shoulder_from_hip
        strips.append(np.array([[hip_x, hip_z], [hip_x, sz]]))
        names.append("trunk")
        i_sh, i_el = self.arm_index[0]
        sh, el = a(q, i_sh), a(q, i_el)
        ex, ez = hip_x - m.l_upper * math.sin(sh), sz - m.l_upper * math.cos(sh)
        tx, tz = ex - m.l_fore * math.sin(sh + el), ez - m.l_fore * math.cos(sh + el)
        strips.append(np.array([[hip_x, sz], [ex, ez], [tx, tz]]))
        names.append("arm")
        return Sagittal(tuple(strips), tuple(names))


def support_polygon(soles: tuple[FloatArray, ...]) -> FloatArray:
    """The convex hull (counter-clockwise, closed: first point repeated) of the soles' outlines
    projected on the ground, ``(k, 3)`` with z = 0 (m, world); empty ``(0, 3)`` for no sole."""
    if not soles:
        return np.zeros((0, 3))
    pts = np.concatenate([s[:, :2] for s in soles])
    hull = convex_hull(pts)
    out = np.zeros((len(hull) + 1, 3))
    out[:-1, :2] = hull
    out[-1, :2] = hull[0]
    return out


def convex_hull(points: FloatArray) -> FloatArray:
    """Convex hull of 2D ``points`` ``(n, 2)``, counter-clockwise, no repeated point
    (Andrew's monotone chain)."""
    pts = sorted({(float(x), float(y)) for x, y in points})
    if len(pts) <= 2:
        return np.array(pts, dtype=float).reshape(-1, 2)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0.0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0.0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1], dtype=float)


def contact_soles(support: float, support_leg: float) -> tuple[bool, bool]:
    """Which soles (left, right) are on the ground: from the simulator's measured ``support``
    (0 none, 1 left, 2 right, 3 both) when it is known, else from the controller's
    ``support_leg`` (-1 double support, 0 left, 1 right)."""
    if math.isfinite(support):
        s = int(support)
        return bool(s & 1), bool(s & 2)
    if math.isfinite(support_leg) and support_leg >= 0:
        return support_leg < 0.5, support_leg >= 0.5
    return True, True
