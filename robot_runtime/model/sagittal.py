"""The sagittal-plane model of the paper's humanoid (section 2, Fig. 2).

Coordinates are the world's x (forward) and z (up); the paper's y is our z.  The trunk is held
upright, the feet flat; the legs are chains hip -> knee -> ankle, the arm shoulder -> elbow -> tip
(no wrist).  Knees bend forward, elbows bend down.

:class:`SagittalModel` holds constants only (built once by :meth:`SagittalModel.from_description`);
:class:`Pose` is the preallocated per-evaluation buffer; :func:`evaluate` fills it.  The hot path
uses plain floats: no allocation beyond Python's own, no I/O, no clock.

Joint angles are rotations about +y (left), zero with the limbs hanging straight down; a link
whose proximal-to-distal vector is ``(dx, dz)`` has absolute pitch ``atan2(-dx, -dz)`` (limbs) or
``atan2(dx, dz)`` (trunk, pointing up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from robot_runtime.description import RobotDescription
from robot_runtime.errors import ControlError, UnreachablePoseError

LEG_NAMES = ("left leg", "right leg")


@dataclass(frozen=True, slots=True)
class SagittalModel:
    """Constants of the sagittal model (SI units).  Arm masses and inertias already include
    ``arm_count``; ``m_tip`` is the bar with its sensor, a point mass at the arm tip.  ``c_*`` are
    centre-of-mass fractions along each link from its proximal joint."""

    name: str
    g: float
    shoulder_from_hip: float
    m_trunk: float
    com_trunk: float
    i_trunk: float
    l_thigh: float
    m_thigh: float
    c_thigh: float
    i_thigh: float
    l_shank: float
    m_shank: float
    c_shank: float
    i_shank: float
    m_foot: float
    foot_com_dx: float
    foot_com_dz: float
    i_foot: float
    foot_length: float
    ankle_from_heel: float
    ankle_height: float
    l_upper: float
    m_upper: float
    c_upper: float
    i_upper: float
    l_fore: float
    m_fore: float
    c_fore: float
    i_fore: float
    m_tip: float
    total_mass: float
    # Coefficients of the CoM x numerator sum(m_i x_i) on each point (see docs/paper.md, B2).
    k_shoulder: float
    k_knee: float
    k_ankle: float
    k_elbow: float
    k_tip: float
    leg_reach: tuple[float, float]
    arm_reach: tuple[float, float]
    w_max: float

    @classmethod
    def from_description(cls, d: RobotDescription) -> SagittalModel:
        """Build the sagittal model of a robot description (two legs, ``arm_count`` arms)."""
        n = float(d.arm_count)
        c_thigh = d.thigh.com_m / d.thigh.length_m
        c_shank = d.shank.com_m / d.shank.length_m
        c_upper = d.upper_arm.com_m / d.upper_arm.length_m
        c_fore = d.forearm.com_m / d.forearm.length_m
        m_upper = n * d.upper_arm.mass_kg
        m_fore = n * d.forearm.mass_kg
        lt, ls = d.thigh.length_m, d.shank.length_m
        lu, lf = d.upper_arm.length_m, d.forearm.length_m
        m_tip = float(getattr(d, "bar_mass_kg", 0.0))  # bar and F/T sensor, at the arm tip
        return cls(
            name=d.name,
            g=d.gravity_mps2,
            shoulder_from_hip=d.shoulder_from_hip_m,
            m_trunk=d.trunk.mass_kg,
            com_trunk=d.trunk.com_m,
            i_trunk=d.trunk.inertia_kgm2[1],
            l_thigh=lt,
            m_thigh=d.thigh.mass_kg,
            c_thigh=c_thigh,
            i_thigh=d.thigh.inertia_kgm2[1],
            l_shank=ls,
            m_shank=d.shank.mass_kg,
            c_shank=c_shank,
            i_shank=d.shank.inertia_kgm2[1],
            m_foot=d.foot.mass_kg,
            foot_com_dx=d.foot.com_from_ankle_m[0],
            foot_com_dz=d.foot.com_from_ankle_m[1],
            i_foot=d.foot.inertia_kgm2[1],
            foot_length=d.foot.length_m,
            ankle_from_heel=d.foot.ankle_from_heel_m,
            ankle_height=d.foot.ankle_height_m,
            l_upper=lu,
            m_upper=m_upper,
            c_upper=c_upper,
            i_upper=n * d.upper_arm.inertia_kgm2[1],
            l_fore=lf,
            m_fore=m_fore,
            c_fore=c_fore,
            i_fore=n * d.forearm.inertia_kgm2[1],
            m_tip=m_tip,
            total_mass=d.total_mass_kg,
            k_shoulder=d.trunk.mass_kg
            + 2.0 * d.thigh.mass_kg * (1.0 - c_thigh)
            + m_upper * (1.0 - c_upper),
            k_knee=d.thigh.mass_kg * c_thigh + d.shank.mass_kg * (1.0 - c_shank),
            k_ankle=d.shank.mass_kg * c_shank + d.foot.mass_kg,
            k_elbow=m_upper * c_upper + m_fore * (1.0 - c_fore),
            k_tip=m_fore * c_fore + m_tip,
            leg_reach=(abs(lt - ls), lt + ls),
            arm_reach=(abs(lu - lf), lu + lf),
            w_max=lu * lf,
        )

    def sole(self, ankle_x: float) -> tuple[float, float]:
        """Heel and toe x (m) of a flat foot whose ankle is at ``ankle_x``."""
        heel = ankle_x - self.ankle_from_heel
        return heel, heel + self.foot_length

    def sole_centre(self, ankle_x: float) -> float:
        """x (m) of the centre of the sole of a foot whose ankle is at ``ankle_x``."""
        return ankle_x - self.ankle_from_heel + 0.5 * self.foot_length


class Pose:
    """Preallocated result of :func:`evaluate`: every joint point of the sagittal model (m, world
    or stance frame, whichever the inputs were in), the static ZMP and its gradient."""

    __slots__ = (
        "a0x",
        "a0z",
        "a1x",
        "a1z",
        "dxz_dxs",
        "dxz_dzs",
        "ex",
        "ez",
        "hx",
        "hz",
        "k0x",
        "k0z",
        "k1x",
        "k1z",
        "sin_elbow",
        "sx",
        "sz",
        "tx",
        "tz",
        "xz",
    )

    def __init__(self) -> None:
        nan = math.nan
        self.sx = self.sz = self.hx = self.hz = nan
        self.k0x = self.k0z = self.k1x = self.k1z = nan
        self.a0x = self.a0z = self.a1x = self.a1z = nan
        self.ex = self.ez = self.tx = self.tz = nan
        self.xz = self.dxz_dxs = self.dxz_dzs = self.sin_elbow = nan

    def joint_angles(self) -> tuple[float, float, float, float, float, float, float, float]:
        """Sagittal joint angles (rad): leg 0 hip, knee, ankle; leg 1 hip, knee, ankle; shoulder,
        elbow.  Trunk upright and feet flat."""
        th0 = math.atan2(self.hx - self.k0x, self.hz - self.k0z)
        sh0 = math.atan2(self.k0x - self.a0x, self.k0z - self.a0z)
        th1 = math.atan2(self.hx - self.k1x, self.hz - self.k1z)
        sh1 = math.atan2(self.k1x - self.a1x, self.k1z - self.a1z)
        ua = math.atan2(self.sx - self.ex, self.sz - self.ez)
        fa = math.atan2(self.ex - self.tx, self.ez - self.tz)
        return (th0, sh0 - th0, -sh0, th1, sh1 - th1, -sh1, ua, fa - ua)


def middle_joint(
    lb: float,
    lp: float,
    bx: float,
    bz: float,
    px: float,
    pz: float,
    side: float,
    chain: str,
    reach: tuple[float, float],
) -> tuple[float, float]:
    """Middle joint of a two-link chain from base ``b`` (link ``lb``) to end ``p`` (link ``lp``).

    ``side`` = -1 puts the joint on the right of the base->end direction in the x-z plane
    (knee forward for a leg built from the ankle, elbow down for an arm built from the shoulder).
    """
    dx = px - bx
    dz = pz - bz
    dd = dx * dx + dz * dz
    d = math.sqrt(dd)
    if not (reach[0] <= d <= reach[1]) or d == 0.0:
        if d != d:  # NaN input: never let it through as a pose
            raise ControlError(f"non-finite point given to the {chain}")
        raise UnreachablePoseError(chain, d, reach)
    c = (lb * lb + dd - lp * lp) / (2.0 * lb * d)
    s = math.sqrt(max(0.0, 1.0 - c * c)) * side
    ux = dx / d
    uz = dz / d
    return bx + lb * (ux * c - uz * s), bz + lb * (uz * c + ux * s)


def evaluate(
    m: SagittalModel,
    p: Pose,
    xs: float,
    zs: float,
    xe: float,
    ze: float,
    a0x: float,
    a0z: float,
    a1x: float,
    a1z: float,
    fx: float,
    fz: float,
    my: float,
    ground_z: float = 0.0,
) -> float:
    """Inverse kinematics of the whole body, static ZMP and its gradient in the shoulder position.

    Args:
        m: the model.
        p: buffer to fill (all points, ``xz``, ``dxz_dxs``, ``dxz_dzs``, ``sin_elbow``).
        xs, zs: shoulder position (m); the trunk is upright below it.
        xe, ze: arm tip position (m).
        a0x, a0z, a1x, a1z: ankle positions of leg 0 and leg 1 (m).
        fx, fz: external force on the arm tip (N), world axes.
        my: external moment on the arm tip about +y (N·m).
        ground_z: height of the ground (m).

    Returns:
        The static ZMP x (m), also stored in ``p.xz``.

    Raises:
        UnreachablePoseError: a leg or the arm cannot span the asked distance.
        ControlError: the external force lifts the robot (no ground reaction) or an input is NaN.

    Real-time safe: plain float arithmetic, no allocation beyond Python floats.
    """
    hx = xs
    hz = zs - m.shoulder_from_hip
    lt = m.l_thigh
    ls = m.l_shank
    k0x, k0z = middle_joint(ls, lt, a0x, a0z, hx, hz, -1.0, LEG_NAMES[0], m.leg_reach)
    k1x, k1z = middle_joint(ls, lt, a1x, a1z, hx, hz, -1.0, LEG_NAMES[1], m.leg_reach)
    ex, ez = middle_joint(m.l_upper, m.l_fore, xs, zs, xe, ze, -1.0, "arm", m.arm_reach)

    numer = (
        m.k_shoulder * xs
        + m.k_knee * (k0x + k1x)
        + m.k_ankle * (a0x + a1x)
        + 2.0 * m.m_foot * m.foot_com_dx
        + m.k_elbow * ex
        + m.k_tip * xe
    )
    if not math.isfinite(fx + fz + my + ground_z):
        raise ControlError(f"non-finite external force ({fx!r}, {fz!r}, {my!r}) on the arm tip")
    load = m.g * m.total_mass - fz
    if load <= 1e-9 * m.g * m.total_mass:
        raise ControlError(
            f"the external force on the arm tip (fz = {fz:.3f} N) lifts the robot: no ZMP"
        )
    xz = (m.g * numer + (ze - ground_z) * fx - xe * fz + my) / load

    # Gradients by implicit differentiation of the link-length constraints (docs/paper.md, B3):
    # the knee turns about the fixed ankle, the elbow about the fixed tip.
    ux, uz = k0x - a0x, k0z - a0z
    vx, vz = hx - k0x, hz - k0z
    det = ux * vz - uz * vx
    g0x = -uz * vx / det
    g0z = -uz * vz / det
    ux, uz = k1x - a1x, k1z - a1z
    vx, vz = hx - k1x, hz - k1z
    det = ux * vz - uz * vx
    g1x = -uz * vx / det
    g1z = -uz * vz / det
    px, pz = ex - xs, ez - zs
    qx, qz = ex - xe, ez - ze
    det = pz * qx - px * qz
    ge = -qz / det
    gx = m.k_shoulder + m.k_knee * (g0x + g1x) + m.k_elbow * ge * px
    gz = m.k_knee * (g0z + g1z) + m.k_elbow * ge * pz
    scale = m.g / load

    p.sx = xs
    p.sz = zs
    p.hx = hx
    p.hz = hz
    p.k0x = k0x
    p.k0z = k0z
    p.k1x = k1x
    p.k1z = k1z
    p.a0x = a0x
    p.a0z = a0z
    p.a1x = a1x
    p.a1z = a1z
    p.ex = ex
    p.ez = ez
    p.tx = xe
    p.tz = ze
    p.xz = xz
    p.dxz_dxs = gx * scale
    p.dxz_dzs = gz * scale
    p.sin_elbow = abs(px * (ze - ez) - pz * (xe - ex)) / (m.l_upper * m.l_fore)
    return xz


def com(m: SagittalModel, p: Pose) -> tuple[float, float]:
    """Whole-body centre of mass (x, z) in m of an evaluated pose."""
    tot = m.total_mass
    xs, zs, hx, hz = p.sx, p.sz, p.hx, p.hz
    sx = m.m_trunk * xs
    sz = m.m_trunk * (hz + m.com_trunk)
    for kx, kz, ax, az in ((p.k0x, p.k0z, p.a0x, p.a0z), (p.k1x, p.k1z, p.a1x, p.a1z)):
        sx += m.m_thigh * (hx + m.c_thigh * (kx - hx)) + m.m_shank * (kx + m.c_shank * (ax - kx))
        sz += m.m_thigh * (hz + m.c_thigh * (kz - hz)) + m.m_shank * (kz + m.c_shank * (az - kz))
        sx += m.m_foot * (ax + m.foot_com_dx)
        sz += m.m_foot * (az + m.foot_com_dz)
    sx += m.m_upper * (xs + m.c_upper * (p.ex - xs)) + m.m_fore * (p.ex + m.c_fore * (p.tx - p.ex))
    sz += m.m_upper * (zs + m.c_upper * (p.ez - zs)) + m.m_fore * (p.ez + m.c_fore * (p.tz - p.ez))
    sx += m.m_tip * p.tx
    sz += m.m_tip * p.tz
    return sx / tot, sz / tot
