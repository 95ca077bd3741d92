"""Zero-moment point: static (with the arm-tip force) and including inertial forces.

Derivations in ``docs/paper.md`` (section B).  Moments are about +y (world y points left); the
ground is the plane z = ``ground_z``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from robot_runtime.model.kinematics import LinkState

FloatArray = NDArray[np.float64]


def zmp_from_links(
    links: list[LinkState],
    dt: float,
    g: float,
    tip_x: FloatArray,
    tip_z: FloatArray,
    fx: FloatArray,
    fz: FloatArray,
    my: FloatArray,
    ground_z: float = 0.0,
    inertial: bool = True,
) -> FloatArray:
    """ZMP x (m) per tick from link trajectories sampled every ``dt`` seconds.

    With ``inertial`` the CoM accelerations and angular accelerations of every link are taken by
    second-order finite differences (``numpy.gradient``), so the result is the ZMP including
    inertial forces:

        x_zmp = (Σ m_i (g + z̈_i) x_i - Σ m_i ẍ_i (z_i - z_g) - Σ I_i θ̈_i
                 + (z_e - z_g) f_x - x_e f_z + n_y) / (Σ m_i (g + z̈_i) - f_z)

    Without it, the accelerations are zero and this is the static ZMP.
    """
    num = (tip_z - ground_z) * fx - tip_x * fz + my
    den = -np.asarray(fz, dtype=float)
    for link in links:
        if link.mass == 0.0 and link.inertia == 0.0:
            continue
        if inertial:
            ax = np.gradient(np.gradient(link.x, dt, edge_order=2), dt, edge_order=2)
            az = np.gradient(np.gradient(link.z, dt, edge_order=2), dt, edge_order=2)
            alpha = np.gradient(np.gradient(link.pitch, dt, edge_order=2), dt, edge_order=2)
        else:
            ax = az = alpha = np.zeros_like(link.x)
        vert = link.mass * (g + az)
        num = num + vert * link.x - link.mass * ax * (link.z - ground_z) - link.inertia * alpha
        den = den + vert
    result: FloatArray = num / den
    return result


def static_zmp_moment(
    masses: FloatArray,
    com_x: FloatArray,
    com_z: FloatArray,
    g: float,
    tip: tuple[float, float],
    force: tuple[float, float, float],
    about_x: float,
    ground_z: float = 0.0,
) -> float:
    """Total moment about +y (N·m), at the ground point ``(about_x, ground_z)``, of gravity on
    every link and of the external force and moment on the tip, computed with 3-D cross
    products.  Zero exactly when ``about_x`` is the static ZMP (used to check the formula)."""
    p = np.array([about_x, 0.0, ground_z])
    total = np.zeros(3)
    for m_i, x_i, z_i in zip(masses, com_x, com_z, strict=True):
        total += np.cross(np.array([x_i, 0.0, z_i]) - p, np.array([0.0, 0.0, -m_i * g]))
    r_tip = np.array([tip[0], 0.0, tip[1]]) - p
    total += np.cross(r_tip, np.array([force[0], 0.0, force[1]]))
    total[1] += force[2]
    return float(total[1])
