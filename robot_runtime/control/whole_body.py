"""From the sagittal controller's pose to goal positions for every joint of the robot.

The paper's controller works in the sagittal plane (both arms move as one arm, the legs are the
fore and hinder legs of the stance).  On the 14-DOF robot this module adds the lateral lean the
paper describes ("the robot leans in lateral direction using the joints J1 and J8 when it
steps"): during a step the pelvis is shifted sideways over the support sole by rolling both legs
about their ankle-roll axes (hip roll = -ψ, ankle roll = +ψ, so the trunk stays upright and the
soles flat), and each leg's pitch joints solve the sagittal inverse kinematics in the leg's
tilted plane.  The lean follows the phase: it ramps in with the desired ZMP in phase I, holds in
phase II and ramps out in phase III (``ControllerOutput.lean``).

Lean geometry (``docs/control_small14.md``): a point at height h above the ankles moves sideways
by Δ·h/d_z when the hip moves by Δ; the pelvis shift that puts the centre of mass over the
support ankle (lateral offset ``hip_half_width``) is Δ = gain · w · M / M_eff, with M_eff the
mass weighted by how far each part moves.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from robot_runtime.control.paper import ControllerOutput, PaperController
from robot_runtime.description import SIDES, RobotDescription
from robot_runtime.model.sagittal import SagittalModel, middle_joint


class WholeBodyMap:
    """Maps a :class:`ControllerOutput` to goal positions in the description's joint order.

    Args:
        description: the robot (joint roles and sides, hip width, masses).
        model: its sagittal model.
        lean_gain: multiplies the computed pelvis shift (1.0: centre of mass over the ankle).

    Legs: sagittal leg 0 is the left leg, leg 1 the right.  Joints the robot lacks (e.g. the
    paper humanoid has no roll joints) are skipped.
    """

    def __init__(
        self, description: RobotDescription, model: SagittalModel, lean_gain: float = 1.0
    ) -> None:
        self.model = model
        self.n = len(description.joints)
        index = {(j.role, j.side): i for i, j in enumerate(description.joints)}

        def at(role: str, side: str) -> int:
            return index.get((role, side), -1)

        self._legs = tuple(
            (at("hip_roll", s), at("hip_pitch", s), at("knee", s), at("ankle_pitch", s),
             at("ankle_roll", s))
            for s in SIDES
        )  # fmt: skip
        self._arms = tuple((at("shoulder_pitch", s), at("elbow", s)) for s in SIDES)
        m = model
        legs = m.l_thigh + m.l_shank
        # fraction of the hip's sideways motion each leg link's CoM follows (straight leg)
        f_thigh = (m.l_shank + (1.0 - m.c_thigh) * m.l_thigh) / legs
        f_shank = (1.0 - m.c_shank) * m.l_shank / legs
        moving = m.total_mass - 2.0 * (
            m.m_foot + m.m_thigh * (1.0 - f_thigh) + m.m_shank * (1.0 - f_shank)
        )
        self.lean_shift_m = lean_gain * description.hip_half_width_m * m.total_mass / moving
        self.psi = [0.0, 0.0]

    def targets(self, out: ControllerOutput, q: NDArray[np.float64]) -> None:
        """Fill ``q`` (rad, description order) for the controller's pose in ``out``.

        Raises:
            UnreachablePoseError: a leg cannot reach its ankle in its tilted plane.
        """
        pose = out.pose
        m = self.model
        shift = 0.0
        if out.support_leg >= 0 and self.lean_shift_m > 0.0:
            # toward the support leg: left (leg 0) is +y
            shift = (1.0 if out.support_leg == 0 else -1.0) * self.lean_shift_m * out.lean
        hx, hz = pose.hx, pose.hz
        for leg, (i_hr, i_hp, i_kn, i_ap, i_ar) in enumerate(self._legs):
            ax, az = (pose.a0x, pose.a0z) if leg == 0 else (pose.a1x, pose.a1z)
            dz = hz - az
            psi = math.atan2(shift, dz)
            self.psi[leg] = psi
            hzp = az + dz / math.cos(psi)
            kx, kz = middle_joint(
                m.l_shank,
                m.l_thigh,
                ax,
                az,
                hx,
                hzp,
                -1.0,
                "left leg" if leg == 0 else "right leg",
                m.leg_reach,
            )
            th = math.atan2(hx - kx, hzp - kz)
            sh = math.atan2(kx - ax, kz - az)
            if i_hp >= 0:
                q[i_hp] = th
            if i_kn >= 0:
                q[i_kn] = sh - th
            if i_ap >= 0:
                q[i_ap] = -sh
            if i_hr >= 0:
                q[i_hr] = -psi
            if i_ar >= 0:
                q[i_ar] = psi
        ja = out.joint_angles
        for i_sh, i_el in self._arms:
            if i_sh >= 0:
                q[i_sh] = ja[6]
            if i_el >= 0:
                q[i_el] = ja[7]


def initial_pose(
    description: RobotDescription, controller: PaperController
) -> tuple[tuple[float, float], NDArray[np.float64]]:
    """Where a body must stand before the controller's first tick: the hip axis's middle
    ``(x, z)`` in m (world) and the goal of every joint (rad, description order)."""
    out = controller.present_output()
    q0 = np.zeros(len(description.joints))
    WholeBodyMap(description, controller.model, controller.params.lean_gain).targets(out, q0)
    return (out.pose.hx + controller.anchor_x, out.pose.hz), q0
