"""Forward kinematics and link trajectories of the sagittal model, vectorised over ticks.

Works on floats or on numpy arrays of any shape (one entry per tick).  Angles follow
:mod:`robot_runtime.model.sagittal`: rotations about +y, zero with limbs hanging down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robot_runtime.model.sagittal import SagittalModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class LinkState:
    """Centre of mass (x, z) in m, absolute pitch about +y in rad, mass (kg), inertia about the
    CoM (kg·m²) of one link over the ticks of a run."""

    name: str
    x: FloatArray
    z: FloatArray
    pitch: FloatArray
    mass: float
    inertia: float


@dataclass(frozen=True, slots=True)
class Points:
    """Joint points (m) of the sagittal model, each an array over ticks."""

    shoulder: tuple[FloatArray, FloatArray]
    hip: tuple[FloatArray, FloatArray]
    knee: tuple[tuple[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]
    ankle: tuple[tuple[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]
    elbow: tuple[FloatArray, FloatArray]
    tip: tuple[FloatArray, FloatArray]


def _limb(
    x: FloatArray, z: FloatArray, pitch: FloatArray, length: float
) -> tuple[FloatArray, FloatArray]:
    return x - length * np.sin(pitch), z - length * np.cos(pitch)


def forward_kinematics(
    m: SagittalModel, hip_x: FloatArray, hip_z: FloatArray, q: FloatArray
) -> Points:
    """Joint points from the hip position (m) and the 8 sagittal joint angles (rad).

    Args:
        m: the model.
        hip_x, hip_z: hip position, one value per tick (trunk upright above it).
        q: joint angles, shape ``(..., 8)``: leg 0 hip, knee, ankle; leg 1 hip, knee, ankle;
            shoulder, elbow (the order of :meth:`Pose.joint_angles`).
    """
    q = np.asarray(q, dtype=float)
    hx = np.asarray(hip_x, dtype=float)
    hz = np.asarray(hip_z, dtype=float)
    knees = []
    ankles = []
    for leg in (0, 1):
        th = q[..., 3 * leg]
        kx, kz = _limb(hx, hz, th, m.l_thigh)
        ax, az = _limb(kx, kz, th + q[..., 3 * leg + 1], m.l_shank)
        knees.append((kx, kz))
        ankles.append((ax, az))
    sx, sz = hx, hz + m.shoulder_from_hip
    ua = q[..., 6]
    ex, ez = _limb(sx, sz, ua, m.l_upper)
    tx, tz = _limb(ex, ez, ua + q[..., 7], m.l_fore)
    return Points(
        shoulder=(sx, sz),
        hip=(hx, hz),
        knee=(knees[0], knees[1]),
        ankle=(ankles[0], ankles[1]),
        elbow=(ex, ez),
        tip=(tx, tz),
    )


def link_states(
    m: SagittalModel, hip_x: FloatArray, hip_z: FloatArray, q: FloatArray
) -> list[LinkState]:
    """Every massive link's CoM and pitch over the ticks (see :func:`forward_kinematics`)."""
    pts = forward_kinematics(m, hip_x, hip_z, q)
    q = np.asarray(q, dtype=float)
    hx, hz = pts.hip
    zero = np.zeros_like(hx)
    links = [LinkState("trunk", hx + 0.0 * hz, hz + m.com_trunk, zero, m.m_trunk, m.i_trunk)]
    for leg in (0, 1):
        kx, kz = pts.knee[leg]
        ax, az = pts.ankle[leg]
        th = q[..., 3 * leg]
        sh = th + q[..., 3 * leg + 1]
        foot = sh + q[..., 3 * leg + 2]
        c = m.c_thigh
        links.append(
            LinkState(
                f"thigh{leg}", hx + c * (kx - hx), hz + c * (kz - hz), th, m.m_thigh, m.i_thigh
            )
        )
        c = m.c_shank
        links.append(
            LinkState(
                f"shank{leg}", kx + c * (ax - kx), kz + c * (az - kz), sh, m.m_shank, m.i_shank
            )
        )
        cf, sf = np.cos(foot), np.sin(foot)
        fx = ax + cf * m.foot_com_dx + sf * m.foot_com_dz
        fz = az - sf * m.foot_com_dx + cf * m.foot_com_dz
        links.append(LinkState(f"foot{leg}", fx, fz, foot, m.m_foot, m.i_foot))
    sx, sz = pts.shoulder
    ex, ez = pts.elbow
    tx, tz = pts.tip
    ua = q[..., 6]
    c = m.c_upper
    links.append(
        LinkState("upper_arm", sx + c * (ex - sx), sz + c * (ez - sz), ua, m.m_upper, m.i_upper)
    )
    c = m.c_fore
    links.append(
        LinkState(
            "forearm", ex + c * (tx - ex), ez + c * (tz - ez), ua + q[..., 7], m.m_fore, m.i_fore
        )
    )
    return links
