"""The simulated world: one MuJoCo model and its data, stepped in lockstep, with measurements.

:class:`SimWorld` owns an ``MjModel`` built elsewhere (``sim_backend.mjcf`` or a test's MJCF)
and the ``MjData`` that goes with it.  The simulated devices (``sim_backend.devices``) read and
write that data; the operator model pushes the bar through :meth:`SimWorld.apply_bar_force`.

Names the world relies on (the constants of :mod:`sim_backend.model`): body ``"trunk"``, floor
geom ``"floor"`` (a horizontal plane, normal +z), sole geoms ``"left_sole"`` / ``"right_sole"``,
site ``"bar_centre"``.  A name is looked up on first use, so a model without feet still serves
devices that need no feet; a measurement whose name is missing raises :class:`ValueError`
naming it.

Timing follows MuJoCo's ``mj_step``: after :meth:`SimWorld.step`, ``qpos``, ``qvel`` and
:attr:`SimWorld.time_s` are those at the end of the last substep, while kinematics, contacts,
sensors and actuator forces are those computed at the start of that substep (one timestep
older).  :meth:`SimWorld.reset` and :meth:`SimWorld.forward` make them consistent.

Frames: world x forward, y left, z up; SI units.  Deterministic: the world draws no random
numbers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray

from sim_backend.model import BAR_CENTRE_SITE, FLOOR_GEOM, TRUNK_BODY, sole_geom

FloatArray = NDArray[np.float64]

#: The sole geoms, in the order of :class:`FootContacts`.
SOLE_GEOMS = (sole_geom("left"), sole_geom("right"))


class FootContacts(NamedTuple):
    """Which soles touch the floor."""

    left: bool
    right: bool


class ContactSummary(NamedTuple):
    """One pass over the contacts: CoP ``(x, y)`` in m (NaN unloaded), total normal force
    ``fz`` in N, which soles touch, and the name of a non-sole geom touching the floor."""

    x: float
    y: float
    fz: float
    left: bool
    right: bool
    stray_geom: str | None


class SimWorld:
    """One MuJoCo model and its data (see the module docstring).

    Args:
        model: the compiled model; the world keeps it (devices may change actuator gains to
            switch torque off, nothing else changes it).
        max_tilt_deg: trunk tilt from upright beyond which :meth:`fell` reports a fall (deg).
        keyframe: name of a keyframe to start from; ``None`` starts from the model's ``qpos0``.

    Raises:
        ValueError: ``max_tilt_deg`` is not in (0, 180], or the keyframe does not exist.
    """

    def __init__(
        self, model: mujoco.MjModel, *, max_tilt_deg: float = 45.0, keyframe: str | None = None
    ) -> None:
        if not 0.0 < max_tilt_deg <= 180.0:
            raise ValueError(f"max_tilt_deg must be in (0, 180], got {max_tilt_deg}")
        self.model = model
        self.data = mujoco.MjData(model)
        self.max_tilt_deg = max_tilt_deg
        self._ids: dict[tuple[int, str], int] = {}
        self._wrench = np.zeros(6)
        self._frame = np.zeros((3, 3))
        self.reset(keyframe)

    # ------------------------------------------------------------------ time and stepping

    @property
    def time_s(self) -> float:
        """Simulated time (s) since the last reset."""
        return float(self.data.time)

    @property
    def timestep_s(self) -> float:
        """Physics timestep (s) of the model."""
        return float(self.model.opt.timestep)

    def step(self, n_substeps: int = 1) -> None:
        """Advance the physics by ``n_substeps`` timesteps (real-time safe: no allocation).

        Raises:
            ValueError: ``n_substeps`` < 1.
        """
        if n_substeps < 1:
            raise ValueError(f"n_substeps must be >= 1, got {n_substeps}")
        mujoco.mj_step(self.model, self.data, nstep=n_substeps)

    def forward(self) -> None:
        """Recompute kinematics, contacts, sensors and forces for the present state."""
        mujoco.mj_forward(self.model, self.data)

    def reset(self, keyframe: str | None = None) -> None:
        """Reset the state (time 0) to a keyframe by name, or to ``qpos0`` when ``None``;
        applied forces are cleared and the derived quantities recomputed.

        Raises:
            ValueError: the model has no keyframe of that name.
        """
        if keyframe is None:
            mujoco.mj_resetData(self.model, self.data)
        else:
            key = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, keyframe)
            if key < 0:
                known = [self.model.key(i).name for i in range(self.model.nkey)]
                raise ValueError(
                    f"model has no keyframe {keyframe!r}; known: {', '.join(known) or 'none'}"
                )
            mujoco.mj_resetDataKeyframe(self.model, self.data, key)
        self.forward()

    # ------------------------------------------------------------------ names

    def id_of(self, kind: mujoco.mjtObj, name: str, needed_by: str = "the world") -> int:
        """Id of the model element ``name`` of ``kind`` (cached).

        Raises:
            ValueError: the model has no such element (the message says who needed it).
        """
        cache_key = (int(kind), name)
        found = self._ids.get(cache_key)
        if found is not None:
            return found
        i = int(mujoco.mj_name2id(self.model, kind, name))
        if i < 0:
            kind_name = str(kind.name).removeprefix("mjOBJ_").lower()
            raise ValueError(f"model has no {kind_name} named {name!r} (needed by {needed_by})")
        self._ids[cache_key] = i
        return i

    def _geom_name(self, geom: int) -> str:
        name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, geom)
        return str(name) if name else f"<geom {geom}>"

    # ------------------------------------------------------------------ contacts

    def _sole_ids(self, needed_by: str) -> tuple[int, int]:
        g = mujoco.mjtObj.mjOBJ_GEOM
        return (self.id_of(g, SOLE_GEOMS[0], needed_by), self.id_of(g, SOLE_GEOMS[1], needed_by))

    def centre_of_pressure(self) -> tuple[float, float, float]:
        """Centre of pressure on the floor from the sole-floor contacts: ``(x, y, fz)``.

        ``x, y`` (m, world) weight each contact point by the vertical force the floor exerts on
        the sole there (``mj_contactForce``, contact frame rotated to world); ``fz`` (N) is the
        total.  Only contacts between ``"floor"`` and the sole geoms count.  With no load
        (``fz`` <= 0) ``x`` and ``y`` are NaN.

        Raises:
            ValueError: the model lacks the floor or a sole geom.
        """
        floor = self.id_of(mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM, "centre_of_pressure")
        soles = self._sole_ids("centre_of_pressure")
        sx = sy = fz_total = 0.0
        data = self.data
        for i in range(data.ncon):
            con = data.contact[i]
            g1, g2 = int(con.geom[0]), int(con.geom[1])
            if con.exclude != 0:
                continue
            if g1 == floor and g2 in soles:
                sign = 1.0  # the normal points from geom1 (floor) to geom2 (sole)
            elif g2 == floor and g1 in soles:
                sign = -1.0
            else:
                continue
            mujoco.mj_contactForce(self.model, data, i, self._wrench)
            # Rows of contact.frame are the contact axes in world: world = frame.T @ local.
            self._frame[:] = con.frame.reshape(3, 3)
            fz = sign * float(self._frame[:, 2] @ self._wrench[:3])
            sx += fz * float(con.pos[0])
            sy += fz * float(con.pos[1])
            fz_total += fz
        if fz_total <= 0.0:
            return math.nan, math.nan, fz_total
        return sx / fz_total, sy / fz_total, fz_total

    def foot_contacts(self) -> FootContacts:
        """Which sole geoms touch the floor now.

        Raises:
            ValueError: the model lacks the floor or a sole geom.
        """
        floor = self.id_of(mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM, "foot_contacts")
        left_id, right_id = self._sole_ids("foot_contacts")
        left = right = False
        for i in range(self.data.ncon):
            con = self.data.contact[i]
            if con.exclude != 0:
                continue
            g1, g2 = int(con.geom[0]), int(con.geom[1])
            other = g2 if g1 == floor else g1 if g2 == floor else -1
            left = left or other == left_id
            right = right or other == right_id
        return FootContacts(left, right)

    def contact_summary(self) -> ContactSummary:
        """CoP, foot contacts and a non-sole floor contact in one vectorised pass over the
        contacts: what :meth:`centre_of_pressure`, :meth:`foot_contacts` and the contact part
        of :meth:`fell` give, at a fraction of their cost (for the per-tick ground truth).

        With an elliptic friction cone the first constraint row of a contact is its normal
        force; with a pyramidal one this falls back to :meth:`centre_of_pressure`.

        Raises:
            ValueError: the model lacks the floor or a sole geom.
        """
        floor = self.id_of(mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM, "contact_summary")
        left_id, right_id = self._sole_ids("contact_summary")
        d = self.data
        n = d.ncon
        if n == 0:
            return ContactSummary(math.nan, math.nan, 0.0, False, False, None)
        if self.model.opt.cone != mujoco.mjtCone.mjCONE_ELLIPTIC:
            x, y, fz = self.centre_of_pressure()
            contacts = self.foot_contacts()
            return ContactSummary(x, y, fz, contacts.left, contacts.right, self._stray_geom())
        # Plain floats over a handful of contacts beat numpy's per-call cost here.
        con = d.contact
        force = d.efc_force
        left = right = False
        stray: str | None = None
        sx = sy = total = 0.0
        for (g1, g2), excluded, adr, pos in zip(
            con.geom[:n].tolist(),
            con.exclude[:n].tolist(),
            con.efc_address[:n].tolist(),
            con.pos[:n].tolist(),
            strict=True,
        ):
            if excluded:
                continue
            if g1 == floor:
                other = g2
            elif g2 == floor:
                other = g1
            else:
                continue
            if other == left_id:
                left = True
            elif other == right_id:
                right = True
            else:
                if stray is None:
                    stray = self._geom_name(other)
                continue
            # the first row of an elliptic contact is its normal force; the floor is flat
            fn = float(force[adr])
            sx += fn * pos[0]
            sy += fn * pos[1]
            total += fn
        if total <= 0.0:
            return ContactSummary(math.nan, math.nan, total, left, right, stray)
        return ContactSummary(sx / total, sy / total, total, left, right, stray)

    # ------------------------------------------------------------------ posture and falls

    def _stray_geom(self) -> str | None:
        """Name of the first geom other than a sole that touches the floor, if any."""
        floor = self.id_of(mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM, "fell")
        soles = self._sole_ids("fell")
        for i in range(self.data.ncon):
            con = self.data.contact[i]
            if con.exclude != 0:
                continue
            g1, g2 = int(con.geom[0]), int(con.geom[1])
            other = g2 if g1 == floor else g1 if g2 == floor else -1
            if other >= 0 and other not in soles:
                return self._geom_name(other)
        return None

    def trunk_tilt_deg(self) -> float:
        """Angle (deg) between the trunk body's z axis and the world's z axis.

        Raises:
            ValueError: the model has no ``"trunk"`` body.
        """
        trunk = self.id_of(mujoco.mjtObj.mjOBJ_BODY, TRUNK_BODY, "trunk_tilt_deg")
        zz = float(self.data.xmat[trunk, 8])  # R[2, 2]: world z of the trunk's z axis
        return math.degrees(math.acos(max(-1.0, min(1.0, zz))))

    def fell(self) -> str | None:
        """Why the robot counts as fallen, or ``None``: a geom other than a sole touches the
        floor, or the trunk tilts more than ``max_tilt_deg``.

        Raises:
            ValueError: the model lacks the floor, a sole geom or the trunk.
        """
        stray = self._stray_geom()
        if stray is not None:
            return f"geom {stray!r} touches the floor"
        tilt = self.trunk_tilt_deg()
        if tilt > self.max_tilt_deg:
            return f"trunk tilt {tilt:.1f} deg exceeds {self.max_tilt_deg:.1f} deg"
        return None

    # ------------------------------------------------------------------ the operator's push

    def bar_point_w(self) -> FloatArray:
        """World position (m) of the ``"bar_centre"`` site (a copy)."""
        site = self.id_of(mujoco.mjtObj.mjOBJ_SITE, BAR_CENTRE_SITE, "bar_point_w")
        return np.array(self.data.site_xpos[site], dtype=np.float64)

    def apply_bar_force(
        self,
        force_world_n: Sequence[float] | FloatArray,
        torque_world_nm: Sequence[float] | FloatArray = (0.0, 0.0, 0.0),
    ) -> None:
        """Push on the bar at the ``"bar_centre"`` site: a world-frame force (N) acting at the
        site plus a free torque (N·m), held until the next call (call it every tick: the
        lever arm follows the body).

        ``xfrc_applied`` acts at the body's centre of mass, so the torque written is
        ``torque + (p_site - p_com) x force`` (positions from the last forward pass).  The
        force goes on the body owning the site so the F/T sensor sees it (a push through
        ``qfrc_applied`` would be invisible to it).

        Raises:
            ValueError: the model has no ``"bar_centre"`` site, or a value is not finite.
        """
        site = self.id_of(mujoco.mjtObj.mjOBJ_SITE, BAR_CENTRE_SITE, "apply_bar_force")
        f = np.asarray(force_world_n, dtype=np.float64)
        tau = np.asarray(torque_world_nm, dtype=np.float64)
        if f.shape != (3,) or tau.shape != (3,):
            raise ValueError(f"force and torque must be 3-vectors, got {f.shape} and {tau.shape}")
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(tau))):
            raise ValueError(f"non-finite bar force {f.tolist()} / torque {tau.tolist()}")
        body = int(self.model.site_bodyid[site])
        lever = self.data.site_xpos[site] - self.data.xipos[body]
        out = self.data.xfrc_applied[body]
        out[:3] = f
        out[3:] = tau + np.cross(lever, f)

    def clear_bar_force(self) -> None:
        """Remove the operator's push (zero the bar body's ``xfrc_applied``)."""
        site = self.id_of(mujoco.mjtObj.mjOBJ_SITE, BAR_CENTRE_SITE, "clear_bar_force")
        self.data.xfrc_applied[int(self.model.site_bodyid[site])] = 0.0
