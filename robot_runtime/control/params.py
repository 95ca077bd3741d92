"""Parameters of the paper's controller, loaded from ``configs/controllers/*.toml``.

Every gain, time and filter constant comes from here; the controller holds no literals.  The
choices the paper leaves open are options here, each explained in ``docs/paper.md`` (section C).
Vectors are ``(x, z)``: world x forward, z up (the paper's x and y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from robot_runtime.config import Table, load_toml, resolve

ARM_LAWS = ("eq1", "eq2")
UZ_CONVENTIONS = ("eq7", "eq4")
RAMPS = ("cosine", "linear", "quintic")
STEP_LENGTH_MEANINGS = ("stance", "swing_travel")
POSTURE_X = ("ankle_midpoint", "desired_zmp")
DIRECTIONS = ("both", "forward", "backward", "none")

Vec2 = tuple[float, float]


@dataclass(frozen=True, slots=True)
class ControllerParams:
    """All parameters of :class:`~robot_runtime.control.paper.PaperController` (SI units).

    Attributes:
        arm_law: ``eq1`` (position impedance, tracks r_ed) or ``eq2`` (admittance, force only).
        m_e, d_e, k_e: desired arm-tip impedance per axis (kg, N·s/m, N/m).
        reach_limit_w: the tip is stopped where the arm's w / w_max would fall below this
            (0: no limit, the paper's Eq. 1/2 as printed; an out-of-reach tip is then a fault).
        m_s, d_s: desired shoulder impedance per axis (kg, N·s/m).
        k_a: weight of U_a per axis (N/m).
        k_z: weight of U_z (N/m).
        k_b: weight of U_b per axis (N/m).
        rbar_e: ideal ``r_s - r_e`` (m).
        shoulder_height: ideal shoulder height above the ground, ȳ_s (m).
        posture_x: what the x of r̄_s follows (``ankle_midpoint`` or ``desired_zmp``).
        uz_convention: ``eq7``: U_z = k_z/2 (x_z - x_zd)², consistent with Eq. 7 as printed;
            ``eq4``: U_z = k_z (x_z - x_zd)² as printed, so Eq. 7 carries 2 k_z.
        step_length: w_s (m); its meaning is ``step_length_meaning``.
        step_length_meaning: ``stance``: w_s is the ankle-to-ankle distance in double support, so
            the support centre advances w_s per step and the swing foot travels 2 w_s;
            ``swing_travel``: the swing foot travels w_s (stance w_s / 2, advance w_s / 2).
        step_time: t_s, phases I-III (s).
        single_support_time: t_w, phase II (s).
        phase_i_fraction: share of ``t_s - t_w`` spent in phase I (the rest is phase III);
            0.5 splits it equally.
        swing_height: apex of the swing foot's half-ellipse above the ground (m).
        zmp_ramp: shape of the desired-ZMP moves in phases I and III.
        swing_timing: time law of the ellipse's angle in phase II.
        tau_tip_position, tau_tip_velocity, tau_force: first-order low-pass time constants of
            Eq. 8's filters (s); 0 disables a filter.
        prediction_horizon: Eq. 8's look-ahead (s), t_s / 2 in the paper.
        judgement_iterations: Gauss-Newton iterations per tick for each of U_m1, U_m2
            (warm-started from the previous tick).
        judgement_margin: a step starts when U_m1 > U_m2 + margin (J).
        min_double_support: least time in double support between steps (s).
        step_directions: which assumed steps are evaluated.
        lean_gain: scales the lateral pelvis shift of a step on robots with roll joints
            (1.0 puts the centre of mass over the support ankle; ``control/whole_body.py``).
        push_envelope_n: the largest steady push on the bar (N) this robot and controller are
            known to follow without falling (``bench/push_envelope.py``); scenarios asking for
            more are refused.  Infinite when not measured.
    """

    source: str
    arm_law: str
    m_e: Vec2
    d_e: Vec2
    k_e: Vec2
    m_s: Vec2
    d_s: Vec2
    k_a: Vec2
    k_z: float
    k_b: Vec2
    rbar_e: Vec2
    shoulder_height: float
    posture_x: str
    uz_convention: str
    step_length: float
    step_length_meaning: str
    step_time: float
    single_support_time: float
    phase_i_fraction: float
    swing_height: float
    zmp_ramp: str
    swing_timing: str
    tau_tip_position: float
    tau_tip_velocity: float
    tau_force: float
    prediction_horizon: float
    judgement_iterations: int
    judgement_margin: float
    min_double_support: float
    step_directions: str
    lean_gain: float = 1.0
    push_envelope_n: float = math.inf
    reach_limit_w: float = 0.0

    @property
    def phase_i_time(self) -> float:
        """Duration of phase I (s)."""
        return self.phase_i_fraction * (self.step_time - self.single_support_time)

    @property
    def phase_iii_time(self) -> float:
        """Duration of phase III (s)."""
        return (1.0 - self.phase_i_fraction) * (self.step_time - self.single_support_time)

    @property
    def stance_length(self) -> float:
        """Ankle-to-ankle distance in double support (m)."""
        if self.step_length_meaning == "stance":
            return self.step_length
        return 0.5 * self.step_length

    def with_overrides(self, **changes: object) -> ControllerParams:
        """A copy with some fields replaced (command-line and scenario overrides)."""
        return replace(self, **changes)  # type: ignore[arg-type]


def _vec2(t: Table, name: str, *, positive: bool = False, nonnegative: bool = False) -> Vec2:
    v = t.vector(name, 2, positive=positive, nonnegative=nonnegative)
    return (v[0], v[1])


def load_params(name_or_path: str) -> ControllerParams:
    """Load controller parameters by name (``configs/controllers/NAME.toml``) or path.

    Raises:
        ConfigError: missing, negative, non-finite or unknown values, malformed TOML, or
            inconsistent timings; the message names the file, the key and the value.
    """
    path = resolve("controllers", name_or_path)
    return parse_params(load_toml(path), str(path))


def parse_params(root: Table, source: str) -> ControllerParams:
    """Build :class:`ControllerParams` from a parsed TOML table."""
    root.text("summary", "")
    arm = root.table("arm")
    arm_law = arm.text("law", choices=ARM_LAWS)
    m_e = _vec2(arm, "mass_kg", positive=True)
    d_e = _vec2(arm, "damping_nspm", positive=True)
    k_e = _vec2(arm, "stiffness_npm", positive=True)
    reach_limit_w = arm.number("reach_limit_w", 0.0, nonnegative=True, hi=0.99)

    sh = root.table("shoulder")
    m_s = _vec2(sh, "mass_kg", positive=True)
    d_s = _vec2(sh, "damping_nspm", positive=True)

    ev = root.table("evaluation")
    k_a = _vec2(ev, "k_a_npm", positive=True)
    k_z = ev.number("k_z_npm", positive=True)
    k_b = _vec2(ev, "k_b_npm", nonnegative=True)
    rbar_e = _vec2(ev, "rbar_e_m")
    shoulder_height = ev.number("shoulder_height_m", positive=True)
    posture_x = ev.text("posture_x", "ankle_midpoint", choices=POSTURE_X)
    uz_conv = ev.text("uz_convention", "eq7", choices=UZ_CONVENTIONS)

    st = root.table("step")
    step_length = st.number("length_m", positive=True)
    meaning = st.text("length_meaning", "stance", choices=STEP_LENGTH_MEANINGS)
    step_time = st.number("time_s", positive=True)
    single = st.number("single_support_s", positive=True)
    if single >= step_time:
        raise st.error("single_support_s", single, f"must be shorter than time_s ({step_time})")
    phase_i_fraction = st.number("phase_i_fraction", 0.5, lo=0.05, hi=0.95)
    swing_height = st.number("swing_height_m", positive=True)
    zmp_ramp = st.text("zmp_ramp", "cosine", choices=RAMPS)
    swing_timing = st.text("swing_timing", "cosine", choices=RAMPS)

    fl = root.table("filters")
    tau_p = fl.number("tip_position_tau_s", nonnegative=True)
    tau_v = fl.number("tip_velocity_tau_s", nonnegative=True)
    tau_f = fl.number("force_tau_s", nonnegative=True)

    ju = root.table("judgement", required=False)
    horizon = ju.number("prediction_horizon_s", 0.5 * step_time, nonnegative=True)
    iters = ju.integer("iterations_per_tick", 1, lo=1)
    margin = ju.number("margin_j", 0.0, nonnegative=True)
    min_ds = ju.number("min_double_support_s", 0.0, nonnegative=True)
    directions = ju.text("directions", "both", choices=DIRECTIONS)
    le = root.table("lean", required=False)
    lean_gain = le.number("gain", 1.0, nonnegative=True, hi=3.0)
    en = root.table("envelope", required=False)
    envelope = en.number("push_n", math.inf, positive=True) if en.has("push_n") else math.inf
    root.finish()
    return ControllerParams(
        source=source,
        arm_law=arm_law,
        m_e=m_e,
        d_e=d_e,
        k_e=k_e,
        m_s=m_s,
        d_s=d_s,
        k_a=k_a,
        k_z=k_z,
        k_b=k_b,
        rbar_e=rbar_e,
        shoulder_height=shoulder_height,
        posture_x=posture_x,
        uz_convention=uz_conv,
        step_length=step_length,
        step_length_meaning=meaning,
        step_time=step_time,
        single_support_time=single,
        phase_i_fraction=phase_i_fraction,
        swing_height=swing_height,
        zmp_ramp=zmp_ramp,
        swing_timing=swing_timing,
        tau_tip_position=tau_p,
        tau_tip_velocity=tau_v,
        tau_force=tau_f,
        prediction_horizon=horizon,
        judgement_iterations=iters,
        judgement_margin=margin,
        min_double_support=min_ds,
        step_directions=directions,
        lean_gain=lean_gain,
        push_envelope_n=envelope,
        reach_limit_w=reach_limit_w,
    )
