"""The paper's controller: Eqs. 1-8 and the three-phase step (Inoue et al., section 3).

Per tick (:meth:`PaperController.update`), with ``t`` and ``dt`` given by the caller:

1. low-pass filter the tip position, velocity and force (Eq. 8's hats);
2. advance the step state machine (phase I: desired ZMP to the support sole; II: swing foot on a
   half-ellipse; III: desired ZMP to the new double-support centre; then re-anchor the frame);
3. evaluate the whole-body pose, the static ZMP (with the tip force), U = U_a + U_z + U_b and
   its gradient at the current shoulder position: these are the tick's outputs;
4. in double support, judge a step (Eq. 8): U_m1 for the current stance against U_m2 for the
   stances after an assumed forward and backward step, each minimised by warm-started
   Gauss-Newton iterations, at the tip and force predicted ``prediction_horizon`` ahead;
5. integrate the arm-tip impedance (Eq. 1 or 2) and the shoulder law (Eq. 7) to the next tick.

Internal coordinates are the *stance frame*: x from the fore ankle (the paper's Σ, "origin on
the fore-leg tip"), re-anchored after every step; inputs and outputs are in the world frame
(x forward, z up, m).  No clock, no I/O, no allocation beyond Python floats in the tick; the step
list grows by one entry per step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from robot_runtime.control.params import ControllerParams
from robot_runtime.errors import ControlError, UnreachablePoseError
from robot_runtime.model.sagittal import Pose, SagittalModel, evaluate

DOUBLE_SUPPORT = 0
PHASE_I = 1
PHASE_II = 2
PHASE_III = 3
PHASE_NAMES = ("double_support", "phase_I", "phase_II", "phase_III")


def ramp(shape: str, s: float) -> float:
    """A 0 -> 1 transition of ``s`` in [0, 1]: ``linear``, ``cosine`` or ``quintic`` (min-jerk)."""
    if s <= 0.0:
        return 0.0
    if s >= 1.0:
        return 1.0
    if shape == "cosine":
        return 0.5 - 0.5 * math.cos(math.pi * s)
    if shape == "quintic":
        return min(1.0, s * s * s * (10.0 + s * (-15.0 + 6.0 * s)))
    return s


@dataclass(slots=True)
class StepRecord:
    """One step: start and end time (s), direction (+1 forward, -1 backward), landing ankle x in
    the world frame (m), and which leg swung (0 left, 1 right)."""

    start_s: float
    end_s: float
    direction: int
    landing_x_m: float
    swing_leg: int


class ControllerOutput:
    """What one tick produced, all in the world frame (m, N, rad, J).  Preallocated, overwritten
    every tick; copy what you keep."""

    __slots__ = (
        "com_x",
        "feet_x",
        "joint_angles",
        "lean",
        "margin",
        "phase",
        "pose",
        "re_x",
        "re_z",
        "red_x",
        "red_z",
        "region_hi",
        "region_lo",
        "rs_x",
        "rs_z",
        "rsd_x",
        "rsd_z",
        "rw_x",
        "rw_z",
        "step_count",
        "support_leg",
        "t",
        "u_a",
        "u_b",
        "u_m1",
        "u_m2_backward",
        "u_m2_forward",
        "u_z",
        "w_norm",
        "xz",
        "xzd",
    )

    def __init__(self) -> None:
        nan = math.nan
        self.t = nan
        self.phase = DOUBLE_SUPPORT
        self.support_leg = -1
        self.step_count = 0
        self.re_x = self.re_z = self.red_x = self.red_z = nan
        self.rs_x = self.rs_z = self.rsd_x = self.rsd_z = nan
        self.rw_x = self.rw_z = nan
        self.feet_x = [nan, nan]
        self.xz = self.xzd = self.margin = self.region_lo = self.region_hi = nan
        self.com_x = nan
        self.u_a = self.u_z = self.u_b = nan
        self.u_m1 = self.u_m2_forward = self.u_m2_backward = nan
        self.w_norm = nan
        self.joint_angles: tuple[float, ...] = (nan,) * 8
        self.lean = 0.0
        self.pose = Pose()


class PaperController:
    """The controller of Inoue et al. on a :class:`SagittalModel`.

    Args:
        model: the robot's sagittal model (immutable).
        params: controller parameters (immutable).
        tip_start: initial arm-tip position in the world frame (m); ``None`` puts the tip at
            the ideal ``r_s - rbar_e`` of the optimal shoulder.
        fore_ankle_x: world x of the fore ankle at start (m); the hinder ankle stands
            ``params.stance_length`` behind it.
        fore_leg: which leg is in front at start (0 left, 1 right).

    The initial shoulder is at rest at the optimum of U for the initial tip and zero force.
    """

    def __init__(
        self,
        model: SagittalModel,
        params: ControllerParams,
        tip_start: tuple[float, float] | None = None,
        fore_ankle_x: float = 0.0,
        fore_leg: int = 0,
    ) -> None:
        self.model = model
        self.params = params
        p = params
        self._kzu = 0.5 * p.k_z if p.uz_convention == "eq7" else p.k_z
        # shoulder-tip distances where w / w_max = reach_limit_w (None: no limit)
        self._reach: tuple[float, float] | None = None
        self.reach_limited_ticks = 0
        if p.reach_limit_w > 0.0:
            lu, lf = model.l_upper, model.l_fore
            c = math.sqrt(1.0 - p.reach_limit_w**2)
            self._reach = (
                math.sqrt(lu * lu + lf * lf - 2.0 * lu * lf * c),
                math.sqrt(lu * lu + lf * lf + 2.0 * lu * lf * c),
            )
        self._ground = 0.0
        self._az = model.ankle_height
        self.out = ControllerOutput()
        self.steps: list[StepRecord] = []
        self._scratch = Pose()
        # stance frame: origin at the fore ankle
        self.anchor_x = fore_ankle_x
        self.feet = [0.0, 0.0]
        self.feet[fore_leg] = 0.0
        self.feet[1 - fore_leg] = -p.stance_length
        self.phase = DOUBLE_SUPPORT
        self._ds_since = -math.inf
        # step state
        self._t0 = 0.0
        self._support = -1
        self._swing = -1
        self._x0 = self._x1 = 0.0
        self._xzd0 = self._xzd_sole = self._xzd1 = 0.0
        # arm tip and shoulder states
        centre = self._hull_centre(self.feet[0], self.feet[1])
        mid = 0.5 * (self.feet[0] + self.feet[1])
        zs = p.shoulder_height + self._ground
        if tip_start is None:
            xs, zs = mid, zs
            for _ in range(200):  # fixed point: tip at the ideal offset of the optimal shoulder
                xe, ze = xs - p.rbar_e[0], zs - p.rbar_e[1]
                _, xn, zn = self.minimise(
                    xs, zs, self.feet[0], self.feet[1], centre, mid, xe, ze, 0.0, 0.0, 0.0, 50
                )
                done = abs(xn - xs) + abs(zn - zs) < 1e-13
                xs, zs = xn, zn
                if done:
                    break
            xe, ze = xs - p.rbar_e[0], zs - p.rbar_e[1]
        else:
            xe, ze = tip_start[0] - self.anchor_x, tip_start[1]
            xs = mid
        # the shoulder starts at rest at the optimum for this tip
        _, xs, zs = self.minimise(
            xs, zs, self.feet[0], self.feet[1], centre, mid, xe, ze, 0.0, 0.0, 0.0, 100
        )
        self.re = [xe, ze]
        self.ve = [0.0, 0.0]
        self.rs = [xs, zs]
        self.vs = [0.0, 0.0]
        self._fre = [xe, ze]
        self._fve = [0.0, 0.0]
        self._ff = [0.0, 0.0, 0.0]
        self._w1 = [xs, zs]
        self._wf = [xs + p.stance_length, zs]
        self._wb = [xs - p.stance_length, zs]

    # ------------------------------------------------------------------ geometry helpers
    def _hull_centre(self, xa: float, xb: float) -> float:
        """Centre (m) of the support region of two flat feet with ankles at ``xa`` and ``xb``."""
        m = self.model
        lo = min(xa, xb) - m.ankle_from_heel
        hi = max(xa, xb) - m.ankle_from_heel + m.foot_length
        return 0.5 * (lo + hi)

    def u_and_gradient(
        self,
        xs: float,
        zs: float,
        xa0: float,
        xa1: float,
        xzd: float,
        rbs_x: float,
        xe: float,
        ze: float,
        fx: float,
        fz: float,
        my: float,
        pose: Pose,
        za0: float | None = None,
        za1: float | None = None,
    ) -> tuple[float, float, float, float, float, float, float, float, float]:
        """U and its parts, gradient and Gauss-Newton Hessian at shoulder ``(xs, zs)``.

        All positions in the stance frame (m), force in N and N·m.  Returns
        ``(U, U_a, U_z, U_b, dU/dx_s, dU/dz_s, H_xx, H_xz, H_zz)`` (J, J/m, J/m²).

        Raises:
            UnreachablePoseError: the pose has no inverse kinematics.
        """
        p = self.params
        az = self._az
        xz = evaluate(
            self.model,
            pose,
            xs,
            zs,
            xe,
            ze,
            xa0,
            az if za0 is None else za0,
            xa1,
            az if za1 is None else za1,
            fx,
            fz,
            my,
            self._ground,
        )
        kax, kaz = p.k_a
        kbx, kbz = p.k_b
        ax = xs - xe - p.rbar_e[0]
        azz = zs - ze - p.rbar_e[1]
        bx = xs - rbs_x
        bz = zs - p.shoulder_height - self._ground
        e = xz - xzd
        kzu = self._kzu
        kzg = 2.0 * kzu
        dx = pose.dxz_dxs
        dz = pose.dxz_dzs
        ua = 0.5 * (kax * ax * ax + kaz * azz * azz)
        uz = kzu * e * e
        ub = 0.5 * (kbx * bx * bx + kbz * bz * bz)
        gx = kax * ax + kzg * e * dx + kbx * bx
        gz = kaz * azz + kzg * e * dz + kbz * bz
        hxx = kax + kbx + kzg * dx * dx
        hxz = kzg * dx * dz
        hzz = kaz + kbz + kzg * dz * dz
        return ua + uz + ub, ua, uz, ub, gx, gz, hxx, hxz, hzz

    def minimise(
        self,
        xs: float,
        zs: float,
        xa0: float,
        xa1: float,
        xzd: float,
        rbs_x: float,
        xe: float,
        ze: float,
        fx: float,
        fz: float,
        my: float,
        iterations: int,
        tol: float = 1e-12,
    ) -> tuple[float, float, float]:
        """Minimise U over the shoulder position for a double-support stance (Gauss-Newton).

        Starts at ``(xs, zs)``; stops after ``iterations`` or when the step is below ``tol``
        metres.  Returns ``(U, x_s, z_s)``, U being the value at the returned point.  A step
        that leaves the reachable set, or does not lower U, is halved (up to 8 times; then
        the point stays).  The descent check matters at the edge of the arm's reach, where U
        bends sharply: undamped Gauss-Newton steps there overshoot into a cycle whose iterate
        (and so U_m of Eq. 8) jumps from tick to tick.

        Raises:
            UnreachablePoseError: the start point itself is unreachable.
        """
        pose = self._scratch
        u, _, _, _, gx, gz, hxx, hxz, hzz = self.u_and_gradient(
            xs, zs, xa0, xa1, xzd, rbs_x, xe, ze, fx, fz, my, pose
        )
        for _ in range(iterations):
            det = hxx * hzz - hxz * hxz
            dx = -(hzz * gx - hxz * gz) / det
            dz = -(hxx * gz - hxz * gx) / det
            for _ in range(8):
                if self._reachable(xs + dx, zs + dz, xa0, xa1, xe, ze):
                    un, _, _, _, gxn, gzn, hxxn, hxzn, hzzn = self.u_and_gradient(
                        xs + dx, zs + dz, xa0, xa1, xzd, rbs_x, xe, ze, fx, fz, my, pose
                    )
                    if un <= u:
                        break
                dx *= 0.5
                dz *= 0.5
            else:
                break
            xs += dx
            zs += dz
            u, gx, gz, hxx, hxz, hzz = un, gxn, gzn, hxxn, hxzn, hzzn
            if dx * dx + dz * dz < tol * tol:
                break
        return u, xs, zs

    def _reachable(
        self, xs: float, zs: float, xa0: float, xa1: float, xe: float, ze: float
    ) -> bool:
        m = self.model
        hz = zs - m.shoulder_from_hip - self._az
        lo, hi = m.leg_reach
        for xa in (xa0, xa1):
            d = math.hypot(xs - xa, hz)
            if not lo < d < hi:
                return False
        d = math.hypot(xe - xs, ze - zs)
        return m.arm_reach[0] < d < m.arm_reach[1]

    def present_output(self) -> ControllerOutput:
        """:attr:`out` filled with the present pose (double support, nothing integrated): the
        pose a body must be in before the first :meth:`update` (bring-up, sim placement)."""
        out = self.out
        pose = out.pose
        f0, f1 = self.feet
        ax = self.anchor_x
        centre = self._hull_centre(f0, f1)
        self.u_and_gradient(
            self.rs[0],
            self.rs[1],
            f0,
            f1,
            centre,
            0.5 * (f0 + f1),
            self.re[0],
            self.re[1],
            0.0,
            0.0,
            0.0,
            pose,
        )
        out.phase = self.phase
        out.support_leg = -1
        out.lean = 0.0
        out.joint_angles = pose.joint_angles()
        out.rs_x, out.rs_z = self.rs[0] + ax, self.rs[1]
        out.re_x, out.re_z = self.re[0] + ax, self.re[1]
        out.feet_x[0], out.feet_x[1] = f0 + ax, f1 + ax
        out.w_norm = pose.sin_elbow
        return out

    # ------------------------------------------------------------------ the tick
    def update(
        self,
        t: float,
        dt: float,
        fx: float,
        fz: float,
        my: float,
        red_x: float,
        red_z: float,
        ved_x: float,
        ved_z: float,
        fdx: float,
        fdz: float,
    ) -> ControllerOutput:
        """One control tick.

        Args:
            t: time of this tick (s), from the caller's clock.
            dt: time until the next tick (s), > 0.
            fx, fz, my: measured external force (N) and moment about +y (N·m) on the arm tip,
                world frame.
            red_x, red_z, ved_x, ved_z: desired tip position (m) and velocity (m/s), world frame
                (Eq. 1; unused under Eq. 2).
            fdx, fdz: desired external force f_d (N).

        Returns:
            :attr:`out`, filled for time ``t`` (the state before this tick's integration).

        Raises:
            UnreachablePoseError: the pose at this tick has no inverse kinematics.
            ControlError: the external force lifts the robot, or an input is not finite.
        """
        if not math.isfinite(fx + fz + my + red_x + red_z + ved_x + ved_z + fdx + fdz + dt + t):
            raise ControlError(
                f"non-finite controller input at t = {t!r}: force ({fx!r}, {fz!r}, {my!r}), "
                f"desired tip ({red_x!r}, {red_z!r}), desired velocity ({ved_x!r}, {ved_z!r}), "
                f"desired force ({fdx!r}, {fdz!r}), dt = {dt!r}"
            )
        p = self.params
        m = self.model
        out = self.out
        ax = self.anchor_x
        red_x -= ax
        # 1. filters (Eq. 8's hats)
        re, ve, fre, fve, ff = self.re, self.ve, self._fre, self._fve, self._ff
        a_p = _alpha(dt, p.tau_tip_position)
        a_v = _alpha(dt, p.tau_tip_velocity)
        a_f = _alpha(dt, p.tau_force)
        fre[0] += a_p * (re[0] - fre[0])
        fre[1] += a_p * (re[1] - fre[1])
        fve[0] += a_v * (ve[0] - fve[0])
        fve[1] += a_v * (ve[1] - fve[1])
        ff[0] += a_f * (fx - ff[0])
        ff[1] += a_f * (fz - ff[1])
        ff[2] += a_f * (my - ff[2])

        # 2. step state machine
        feet = self.feet
        az = self._az
        phase = self.phase
        rw_x = rw_z = math.nan
        za = [az, az]
        if phase != DOUBLE_SUPPORT:
            tau = t - self._t0
            t1 = p.phase_i_time
            t2 = t1 + p.single_support_time
            if tau >= p.step_time:
                self._finish_step(t)
                phase = DOUBLE_SUPPORT
            elif tau >= t2:
                phase = PHASE_III
                feet[self._swing] = self._x1
            elif tau >= t1:
                phase = PHASE_II
                s = ramp(p.swing_timing, (tau - t1) / p.single_support_time)
                c = 0.5 * (self._x0 + self._x1)
                a = 0.5 * (self._x1 - self._x0)
                rw_x = c - a * math.cos(math.pi * s)
                rw_z = az + p.swing_height * math.sin(math.pi * s)
                feet[self._swing] = rw_x
                za[self._swing] = rw_z
            else:
                phase = PHASE_I
            self.phase = phase
        if self.anchor_x != ax:  # re-anchored this tick: re-express the desired tip
            red_x += ax - self.anchor_x
            ax = self.anchor_x

        # 3. desired ZMP and support region for this phase
        f0, f1 = feet[0], feet[1]
        lean = 0.0
        if phase == PHASE_II:
            lo, hi = m.sole(feet[self._support])
            xzd = self._xzd_sole
            lean = 1.0
        else:
            lo = min(f0, f1) - m.ankle_from_heel
            hi = max(f0, f1) - m.ankle_from_heel + m.foot_length
            if phase == PHASE_I:
                s = ramp(p.zmp_ramp, (t - self._t0) / p.phase_i_time)
                xzd = self._xzd0 + (self._xzd_sole - self._xzd0) * s
                lean = s
            elif phase == PHASE_III:
                tau3 = t - self._t0 - p.phase_i_time - p.single_support_time
                s = ramp(p.zmp_ramp, tau3 / p.phase_iii_time)
                xzd = self._xzd_sole + (self._xzd1 - self._xzd_sole) * s
                lean = 1.0 - s
            else:
                xzd = 0.5 * (lo + hi)
        rbs_x = 0.5 * (f0 + f1) if p.posture_x == "ankle_midpoint" else xzd

        # 4. pose, static ZMP and U at the current shoulder
        rs, vs = self.rs, self.vs
        pose = out.pose
        _u, ua, uz, ub, gx, gz, _, _, _ = self.u_and_gradient(
            rs[0], rs[1], f0, f1, xzd, rbs_x, re[0], re[1], fx, fz, my, pose, za[0], za[1]
        )
        xz = pose.xz

        # 5. step judgement (Eq. 8) in double support
        if phase == DOUBLE_SUPPORT and p.step_directions != "none":
            self._judge(t, f0, f1)
        else:
            out.u_m1 = out.u_m2_forward = out.u_m2_backward = math.nan

        # outputs for time t (world frame)
        out.t = t
        out.phase = phase
        out.support_leg = self._support if phase != DOUBLE_SUPPORT else -1
        out.lean = lean
        out.step_count = len(self.steps)
        out.re_x = re[0] + ax
        out.re_z = re[1]
        out.red_x = red_x + ax
        out.red_z = red_z
        out.rs_x = rs[0] + ax
        out.rs_z = rs[1]
        out.rsd_x = self._w1[0] + ax
        out.rsd_z = self._w1[1]
        if phase == PHASE_II:
            out.rw_x = rw_x + ax
            out.rw_z = rw_z
        else:
            out.rw_x = out.rw_z = math.nan
        out.feet_x[0] = f0 + ax
        out.feet_x[1] = f1 + ax
        out.xz = xz + ax
        out.xzd = xzd + ax
        out.region_lo = lo + ax
        out.region_hi = hi + ax
        out.margin = min(xz - lo, hi - xz)
        out.u_a, out.u_z, out.u_b = ua, uz, ub
        out.w_norm = pose.sin_elbow
        out.joint_angles = pose.joint_angles()

        # 6. integrate the arm tip (Eq. 1 or 2) and the shoulder (Eq. 7) to t + dt
        me, de = p.m_e, p.d_e
        if p.arm_law == "eq1":
            ke = p.k_e
            aex = (fx - fdx - de[0] * (ve[0] - ved_x) - ke[0] * (re[0] - red_x)) / me[0]
            aez = (fz - fdz - de[1] * (ve[1] - ved_z) - ke[1] * (re[1] - red_z)) / me[1]
        else:
            aex = (fx - fdx - de[0] * ve[0]) / me[0]
            aez = (fz - fdz - de[1] * ve[1]) / me[1]
        ve[0] += aex * dt
        ve[1] += aez * dt
        re[0] += ve[0] * dt
        re[1] += ve[1] * dt
        ms, ds = p.m_s, p.d_s
        vs[0] += (-gx - ds[0] * vs[0]) / ms[0] * dt
        vs[1] += (-gz - ds[1] * vs[1]) / ms[1] * dt
        rs[0] += vs[0] * dt
        rs[1] += vs[1] * dt
        if self._reach is not None:
            self._limit_reach()
        return out

    def _limit_reach(self) -> None:
        """Keep the tip where the arm's normalised manipulability is at least
        ``params.reach_limit_w``: project it onto the allowed shell around the shoulder and drop
        the velocity component that leaves the shell (the arm stiffens at its workspace edge)."""
        assert self._reach is not None
        d_min, d_max = self._reach
        re, ve, rs = self.re, self.ve, self.rs
        dx = re[0] - rs[0]
        dz = re[1] - rs[1]
        d = math.hypot(dx, dz)
        if d_min <= d <= d_max or d == 0.0:
            return
        target = d_max if d > d_max else d_min
        ux, uz = dx / d, dz / d
        re[0] = rs[0] + ux * target
        re[1] = rs[1] + uz * target
        radial = ve[0] * ux + ve[1] * uz
        if (radial > 0.0) == (d > d_max):
            ve[0] -= radial * ux
            ve[1] -= radial * uz
        self.reach_limited_ticks += 1

    def _judge(self, t: float, f0: float, f1: float) -> None:
        """Eq. 8: compare U_m1 with U_m2 of the assumed forward and backward steps; start one."""
        p = self.params
        out = self.out
        h = p.prediction_horizon
        xe = self._fre[0] + self._fve[0] * h
        ze = self._fre[1] + self._fve[1] * h
        fx, fz, my = self._ff
        it = p.judgement_iterations
        mid = 0.5 * (f0 + f1)
        u1 = self._solve(self._w1, f0, f1, xe, ze, fx, fz, my, it, mid)
        fore = 0 if f0 >= f1 else 1
        hind = 1 - fore
        # assumed forward step: the hinder foot lands ahead of the fore foot
        uf = ub = math.inf
        if p.step_directions in ("both", "forward"):
            nf = [f0, f1]
            nf[hind] = self._landing(hind, fore, +1)
            uf = self._solve(self._wf, nf[0], nf[1], xe, ze, fx, fz, my, it, 0.5 * (nf[0] + nf[1]))
        if p.step_directions in ("both", "backward"):
            nb = [f0, f1]
            nb[fore] = self._landing(fore, hind, -1)
            ub = self._solve(self._wb, nb[0], nb[1], xe, ze, fx, fz, my, it, 0.5 * (nb[0] + nb[1]))
        out.u_m1, out.u_m2_forward, out.u_m2_backward = u1, uf, ub
        if t - self._ds_since < p.min_double_support:
            return
        best = min(uf, ub)
        if u1 > best + p.judgement_margin:
            if uf <= ub:
                self._start_step(t, +1, support=fore, swing=hind)
            else:
                self._start_step(t, -1, support=hind, swing=fore)

    def _landing(self, swing: int, support: int, direction: int) -> float:
        p = self.params
        if p.step_length_meaning == "stance":
            return self.feet[support] + direction * p.step_length
        return self.feet[swing] + direction * p.step_length

    def _solve(
        self,
        warm: list[float],
        xa0: float,
        xa1: float,
        xe: float,
        ze: float,
        fx: float,
        fz: float,
        my: float,
        iterations: int,
        mid: float,
    ) -> float:
        """U_m of one double-support stance; updates the warm start in place."""
        centre = self._hull_centre(xa0, xa1)
        rbs_x = mid if self.params.posture_x == "ankle_midpoint" else centre
        try:
            u, warm[0], warm[1] = self.minimise(
                warm[0], warm[1], xa0, xa1, centre, rbs_x, xe, ze, fx, fz, my, iterations
            )
        except UnreachablePoseError:
            # restart from the stance's posture point next tick; this stance is not a candidate
            warm[0] = mid
            warm[1] = self.params.shoulder_height + self._ground
            return math.inf
        return u

    def _start_step(self, t: float, direction: int, support: int, swing: int) -> None:
        m = self.model
        self._t0 = t
        self._support = support
        self._swing = swing
        self._x0 = self.feet[swing]
        self._x1 = self._landing(swing, support, direction)
        self._xzd0 = self._hull_centre(self.feet[0], self.feet[1])
        self._xzd_sole = m.sole_centre(self.feet[support])
        self._xzd1 = self._hull_centre(self.feet[support], self._x1)
        self.phase = PHASE_I
        self.steps.append(StepRecord(t, math.nan, direction, self._x1 + self.anchor_x, swing))

    def _finish_step(self, t: float) -> None:
        """End of phase III: back to double support; re-anchor the frame at the new fore ankle."""
        p = self.params
        feet = self.feet
        feet[self._swing] = self._x1
        self.steps[-1].end_s = t
        shift = max(feet)
        if shift != 0.0:
            feet[0] -= shift
            feet[1] -= shift
            for v in (self.re, self.rs, self._fre, self._w1, self._wf, self._wb):
                v[0] -= shift
            self.anchor_x += shift
        self.phase = DOUBLE_SUPPORT
        self._ds_since = t
        self._support = -1
        # warm starts of the next judgements from the current shoulder
        w = p.stance_length
        self._w1[0], self._w1[1] = self.rs[0], self.rs[1]
        self._wf[0], self._wf[1] = self.rs[0] + w, self.rs[1]
        self._wb[0], self._wb[1] = self.rs[0] - w, self.rs[1]


def _alpha(dt: float, tau: float) -> float:
    """Gain of a first-order low-pass filter of time constant ``tau`` over ``dt`` (s)."""
    if tau <= 0.0:
        return 1.0
    return 1.0 - math.exp(-dt / tau)
