"""Closed loop of the paper's controller on a body: read, estimate, control, limit, write.

One tick at the control rate::

    obs = body.read()                     # joints, bar wrench (sensor frame)
    f   = estimator.bar_force(obs)        # world-frame force and moment on the arm tip
    out = controller.update(t, dt, f...)  # sagittal controller (paper, Eqs. 1-8)
    q   = whole_body.targets(out)         # 14 joint goals, lateral lean
    sent = body.write(q, dt)              # through the safety stage
    plant.advance(dt)                     # sim: physics substeps; hardware: nothing

Time comes from the caller's clock: lockstep (simulated time only, bit-reproducible) or real
time (paced to wall-clock deadlines, with jitter and overruns recorded).  Every fault is caught
here, in one place, and ends in a defined safe state: a controller error or a fall turns torque
off; a device error latches the e-stop (torque off).  The reason is kept for the summary.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from robot_runtime.body import BodyEvent, Observation
from robot_runtime.control.paper import PaperController, StepRecord
from robot_runtime.control.params import ControllerParams
from robot_runtime.control.whole_body import WholeBodyMap
from robot_runtime.description import RobotDescription
from robot_runtime.errors import CommunicationError, ControlError, HalError
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.protection import Protection
from robot_runtime.ratewatch import RateEvent, RateMonitor
from robot_runtime.safety import SafetyStage

FloatArray = NDArray[np.float64]

SUPPORT_CODES = {"none": 0, "left": 1, "right": 2, "both": 3}
#: A wrench whose time stamp has not advanced for this long (s) is stale: 20 samples of a
#: 100 Hz FT 300 stream, long enough not to trip on a stall of the host.
FT_TIMEOUT_S = 0.2
#: Most control periods one tick of a plant that :attr:`Plant` ``follows_time`` catches up
#: (the controller is stepped once per period the plant's clock moved, up to this many): a
#: lost or bunched STATE on the link costs no control time; a longer gap (an outage, which the
#: brain rides out without commanding) is not integrated through on a stale force.
MAX_CATCH_UP_PERIODS = 4


@dataclass(slots=True)
class TruthSample:
    """What only a simulator knows, per tick (NaN on hardware).

    Attributes:
        cop_x, cop_y: centre of pressure of the foot contacts (m, world).
        normal_force_n: total normal force of the foot contacts (N).
        cop_margin_m: signed distance of the CoP to the edge of the support polygon (m,
            positive inside; NaN with no contact).
        support: 0 none, 1 left, 2 right, 3 both soles in contact.
        trunk_tilt_deg: angle between the trunk's axis and the vertical.
        bar_internal_n: shear between the two hands through the bar (N).
        push_n: force the operator model applies to the bar (N, world).
        tip_x, tip_z: bar centre position (m, world).
        fell: why the robot is considered fallen, or ``None``.
    """

    cop_x: float = math.nan
    cop_y: float = math.nan
    normal_force_n: float = math.nan
    cop_margin_m: float = math.nan
    support: int = 0
    trunk_tilt_deg: float = math.nan
    bar_internal_n: float = math.nan
    push_n: FloatArray = field(default_factory=lambda: np.full(3, math.nan))
    tip_x: float = math.nan
    tip_z: float = math.nan
    fell: str | None = None


class _Named(Protocol):
    @property
    def name(self) -> str: ...


class LoopBody(Protocol):
    """What the loop needs of a body: :class:`robot_runtime.body.Body` in one process, or the
    brain's ``RemoteBody`` over the link (same calls, same units, same safe states)."""

    @property
    def safety(self) -> SafetyStage: ...
    @property
    def sensor(self) -> _Named: ...
    @property
    def events(self) -> list[BodyEvent]: ...

    def configure(self, t: float = ...) -> None: ...
    def enable(self, t: float = ...) -> None: ...
    def read(self, t: float = ...) -> Observation: ...
    def write(self, requested_rad: FloatArray, dt: float) -> FloatArray: ...
    def hold(self, t: float, reason: str) -> None: ...
    def disable(self, t: float = ..., reason: str = ...) -> None: ...
    def estop(self, t: float = ..., reason: str = ...) -> None: ...


class BodyWrapper:
    """A loop body around another (``inner``): every call and property goes to it; a
    subclass overrides what it changes (a recording, the operator's brought-up body)."""

    def __init__(self, inner: LoopBody) -> None:
        self.inner = inner

    @property
    def safety(self) -> SafetyStage:
        """The inner body's safety stage."""
        return self.inner.safety

    @property
    def sensor(self) -> _Named:
        """The inner body's F/T sensor."""
        return self.inner.sensor

    @property
    def events(self) -> list[BodyEvent]:
        """The inner body's events."""
        return self.inner.events

    def configure(self, t: float = math.nan) -> None:
        """The inner body's :meth:`LoopBody.configure`."""
        self.inner.configure(t)

    def enable(self, t: float = math.nan) -> None:
        """The inner body's :meth:`LoopBody.enable`."""
        self.inner.enable(t)

    def read(self, t: float = math.nan) -> Observation:
        """The inner body's :meth:`LoopBody.read`."""
        return self.inner.read(t)

    def write(self, requested_rad: FloatArray, dt: float) -> FloatArray:
        """The inner body's :meth:`LoopBody.write` (rad, s)."""
        return self.inner.write(requested_rad, dt)

    def hold(self, t: float, reason: str) -> None:
        """The inner body's :meth:`LoopBody.hold`."""
        self.inner.hold(t, reason)

    def disable(self, t: float = math.nan, reason: str = "disabled") -> None:
        """The inner body's :meth:`LoopBody.disable`."""
        self.inner.disable(t, reason)

    def estop(self, t: float = math.nan, reason: str = "e-stop") -> None:
        """The inner body's :meth:`LoopBody.estop`."""
        self.inner.estop(t, reason)


class Plant(Protocol):
    """Where time passes: the simulator steps physics, hardware just lets time go by.

    A plant whose clock may move more than one control period between two ticks, because
    ticks are paced by something else (the remote body's STATEs: one lost or several arriving
    at once on the link), sets a class attribute ``follows_time = True``. The loop then keeps
    control time on the plant's clock: the controller is stepped once per period the clock
    moved (at most :data:`MAX_CATCH_UP_PERIODS`), and the run ends when the clock has run
    ``duration_s``, however many ticks that took. Every other plant advances exactly one
    period a tick.
    """

    @property
    def time_s(self) -> float:
        """Current time of the plant (s)."""
        ...

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass (sim: physics substeps, operator forces applied)."""
        ...

    def truth(self, out: TruthSample) -> None:
        """Fill what only a simulator measures (leave NaN otherwise)."""
        ...


@dataclass(frozen=True, slots=True)
class SensorMount:
    """Where the bar's F/T sensor sits: rigidly on the forearm of one arm.

    The sensor frame is the forearm frame turned by ``site_pitch_rad`` about y, so in world
    coordinates (trunk upright) it is turned by the arm's shoulder + elbow angles plus that
    offset.  ``sign`` is +1 when the sensor reports the force the operator applies to the robot,
    -1 when it reports the reaction.
    """

    shoulder_index: int
    elbow_index: int
    site_pitch_rad: float = 0.0
    sign: float = 1.0

    @classmethod
    def for_description(cls, description: RobotDescription) -> SensorMount:
        """The bar's sensor on the left forearm (``docs/robots.md``): its frame is the
        forearm's, and it reports the force on the robot."""
        names = description.joint_names
        return cls(
            names.index(description.joint("shoulder_pitch", "left").name),
            names.index(description.joint("elbow", "left").name),
        )


class BarForceEstimator:
    """World-frame force (x, z) and moment (about y) the operator applies to the arm tip.

    The tare is taken in the world frame (:meth:`tare`), so the weight of whatever hangs on the
    sensor cancels whatever the arm's pitch, which a sensor-frame bias would not do.
    """

    def __init__(self, mount: SensorMount) -> None:
        self.mount = mount
        self._f0 = np.zeros(3)
        self._t0 = np.zeros(3)
        self._acc_f = np.zeros(3)
        self._acc_t = np.zeros(3)
        self._n = 0

    def _world(self, obs: Observation) -> tuple[float, float, float, float, float, float]:
        q = obs.joints.position_rad
        th = q[self.mount.shoulder_index] + q[self.mount.elbow_index] + self.mount.site_pitch_rad
        c, s = math.cos(th), math.sin(th)
        f = obs.wrench_raw.force_n
        tq = obs.wrench_raw.torque_nm
        # R_y(th) applied to sensor-frame vectors
        return (
            c * f[0] + s * f[2],
            f[1],
            -s * f[0] + c * f[2],
            c * tq[0] + s * tq[2],
            tq[1],
            -s * tq[0] + c * tq[2],
        )

    def add_tare_sample(self, obs: Observation) -> None:
        """Accumulate one unloaded sample for :meth:`tare`."""
        fx, fy, fz, tx, ty, tz = self._world(obs)
        self._acc_f += (fx, fy, fz)
        self._acc_t += (tx, ty, tz)
        self._n += 1

    def tare(self) -> tuple[FloatArray, FloatArray]:
        """Set the world-frame bias to the mean of the accumulated samples; returns it.

        Raises:
            ControlError: no sample, or the samples were not finite.
        """
        if self._n == 0:
            raise ControlError("F/T tare: no sample was taken")
        f0 = self._acc_f / self._n
        t0 = self._acc_t / self._n
        if not (np.all(np.isfinite(f0)) and np.all(np.isfinite(t0))):
            raise ControlError("F/T tare: the sensor returned non-finite values")
        self._f0[:] = f0
        self._t0[:] = t0
        return f0.copy(), t0.copy()

    def bar_force(self, obs: Observation) -> tuple[float, float, float]:
        """(f_x, f_z, n_y) on the robot (N, N, N·m), world frame; NaN if the sensor is silent."""
        fx, _, fz, _, ty, _ = self._world(obs)
        sg = self.mount.sign
        return (sg * (fx - self._f0[0]), sg * (fz - self._f0[2]), sg * (ty - self._t0[1]))


@dataclass(slots=True)
class LoopResult:
    """A closed-loop run: per-tick trace (``ticks x len(columns)``), steps, how it ended."""

    columns: tuple[str, ...]
    trace: FloatArray
    steps: list[StepRecord]
    fault: str | None
    fell: str | None
    fall_time_s: float | None
    wall_s: float
    overruns: int
    events: list[tuple[float, str, str]]
    reach_limited_ticks: int = 0
    #: the run followed the plant's clock (:class:`Plant`): its length is the trace's time span
    followed_time: bool = False

    def column(self, name: str) -> FloatArray:
        """One trace column by name."""
        col: FloatArray = self.trace[:, self.columns.index(name)]
        return col


def trace_columns(joint_names: tuple[str, ...]) -> tuple[str, ...]:
    """Columns of a closed-loop trace (units in ``docs/outputs.md``)."""
    base = (
        "t", "phase", "step_count", "support_leg", "lean",
        "re_x", "re_z", "rs_x", "rs_z", "rw_x", "rw_z", "foot0_x", "foot1_x",
        "zmp_static_x", "zmp_desired_x", "region_lo_x", "region_hi_x", "margin_static",
        "w_norm", "u_a", "u_z", "u_b", "u_m1", "u_m2_forward", "u_m2_backward",
        "f_x", "f_z", "m_y",
        "ft_raw_fx", "ft_raw_fy", "ft_raw_fz", "ft_raw_tx", "ft_raw_ty", "ft_raw_tz",
        "ft_fx", "ft_fy", "ft_fz", "ft_tx", "ft_ty", "ft_tz",
        "push_x", "push_y", "push_z", "tip_true_x", "tip_true_z",
        "cop_x", "cop_y", "normal_force_n", "cop_margin", "support", "trunk_tilt_deg",
        "bar_internal_n", "red_x", "red_z", "com_x",
        "tick_us", "period_us", "overruns", "rtt_ms", "link_drops",
    )  # fmt: skip
    per_joint = tuple(
        f"{kind}_{name}"
        for kind in ("q_req", "q_sent", "q_meas", "temp", "load", "volt", "err")
        for name in joint_names
    )
    return base + per_joint


def run_closed_loop(
    description: RobotDescription,
    params: ControllerParams,
    body: LoopBody,
    plant: Plant,
    mount: SensorMount,
    duration_s: float,
    control_dt_s: float,
    controller: PaperController | None = None,
    tare_samples: int = 20,
    ft_timeout_s: float = FT_TIMEOUT_S,
    realtime: bool = False,
    progress: Callable[[float], None] | None = None,
    on_tick: Callable[[FloatArray], None] | None = None,
    protection: Protection | None = None,
    rate: RateMonitor | None = None,
    bus_retries: Callable[[], int | None] | None = None,
    on_rate: Callable[[float, RateEvent], None] | None = None,
    rate_hold_only: bool = False,
    ticks: int | None = None,
) -> LoopResult:
    """Bring the body up (configure, enable holding the present pose, tare the F/T sensor
    unloaded), run the loop for ``duration_s``, end in a safe state (torque off).

    Args:
        description: the robot.
        params: controller parameters.
        body: the body (its devices UNCONFIGURED).
        plant: where time passes.
        mount: where the F/T sensor sits.
        duration_s: how long to control (s), after tare.
        control_dt_s: control period (s).
        controller: a controller built for the robot's present pose (default: a new one).
        tare_samples: unloaded samples for the F/T tare, one per control period.
        ft_timeout_s: a wrench whose stamp has not advanced for this long is stale: the sensor
            stopped streaming, the loop holds the robot and stops (s).  A gap of more than
            half of it between two ticks is a stall of the loop itself: one control period
            of it counts.
        realtime: pace ticks to wall-clock deadlines (else lockstep: as fast as possible).
        progress: called with the fraction done about every 5 %.
        on_tick: called with each tick's finished trace row (columns :func:`trace_columns`;
            the row is reused by the next tick: copy what you keep), e.g. to publish telemetry.
        protection: thermal and overload protection, evaluated on every read of the loop: its
            speed factors go to the body's safety stage, its events to the events list; at
            ``stop`` the robot is held and the run ends (torque off), the fault naming the
            joint (default: none, the speed limits stay as they are).
        rate: the watch of the achieved rate (:mod:`robot_runtime.ratewatch`), fed once a
            tick after ``on_tick`` with the wall-clock time, the bus retries of the tick,
            the row's ``rtt_ms`` and whether the tick was late (realtime: past its deadline;
            else its own work longer than the period); its events go to the events list
            (and to ``on_rate``, with the tick's time), and a ``rate_floor`` holds the robot
            and ends the run like a protection stop, the fault saying ``rate below floor
            (...)`` (default: no watch).
        bus_retries: the servo bus's retries so far (``None``: not counted), for ``rate``.
        on_rate: called with the tick's time (s) and each event of ``rate``, before a
            ``rate_floor`` holds the robot (e.g. to print it, or to stop the run its own way).
        rate_hold_only: a ``rate_floor`` holds and ends the loop without turning torque off
            (the brain: the body's watchdog takes the robot down its own ladder); default:
            torque off after the hold, as after a protection stop.
        ticks: run exactly this many ticks (a replay of a recorded run) instead of
            ``duration_s`` of control; a plant that ``follows_time`` is then caught up but
            does not end the run by its clock.
    """
    model = SagittalModel.from_description(description)
    ctrl = controller or PaperController(model, params)
    wb = WholeBodyMap(description, model, params.lean_gain)
    est = BarForceEstimator(mount)
    n_j = len(description.joints)
    cols = trace_columns(description.joint_names)
    i_tick = cols.index("tick_us")
    n = round(duration_s / control_dt_s) if ticks is None else ticks
    trace = np.full((n, len(cols)), math.nan)
    q_req = np.zeros(n_j)
    truth = TruthSample()
    dt = control_dt_s

    # the bring-up's events count from its start (a wall-clock plant's time is the host's)
    t_start = plant.time_s
    try:
        body.configure(0.0)
        body.enable(plant.time_s - t_start)
        # tare with the bar unloaded while the servos hold the standing pose
        for _ in range(tare_samples):
            est.add_tare_sample(body.read(plant.time_s - t_start))
            body.write(body.safety.last_sent, dt)
            plant.advance(dt)
        est.tare()
    except (ControlError, HalError) as exc:
        # bring-up failed: whatever was enabled goes off, and the run reports why
        body.estop(plant.time_s - t_start, f"bring-up failed: {exc}")
        events = [(e.t, e.event, e.reason) for e in body.events]
        return LoopResult(cols, trace[:0], [], f"bring-up: {exc}", None, None, 0.0, 0, events)
    t0 = plant.time_s
    # Eq. 1 holds the tip where it starts (no task here); Eq. 2 ignores it
    red_x, red_z = ctrl.re[0] + ctrl.anchor_x, ctrl.re[1]
    follows = bool(getattr(plant, "follows_time", False))
    wall0 = time.perf_counter()
    try:
        k, fault, fell, fall_t, overruns, held = _loop(
            ctrl,
            wb,
            est,
            body,
            plant,
            trace,
            q_req,
            truth,
            n,
            dt,
            t0,
            i_tick,
            n_j,
            ft_timeout_s,
            red_x,
            red_z,
            realtime,
            progress,
            on_tick,
            protection,
            rate,
            bus_retries,
            on_rate,
            rate_hold_only,
            follows,
            follows and ticks is None,
        )
    except BaseException:
        body.estop(plant.time_s - t0, "the loop stopped on an unexpected error")
        raise
    wall = time.perf_counter() - wall0
    if (fault is None and fell is None) or held:
        body.disable(plant.time_s - t0, "end of run" if not held else "end of run after a hold")
    events = [(e.t, e.event, e.reason) for e in body.events]
    return LoopResult(
        cols,
        trace[:k],
        list(ctrl.steps),
        fault,
        fell,
        fall_t,
        wall,
        overruns,
        events,
        ctrl.reach_limited_ticks,
        follows,
    )


def _loop(
    ctrl: PaperController,
    wb: WholeBodyMap,
    est: BarForceEstimator,
    body: LoopBody,
    plant: Plant,
    trace: FloatArray,
    q_req: FloatArray,
    truth: TruthSample,
    n: int,
    dt: float,
    t0: float,
    i_tick: int,
    n_j: int,
    ft_timeout_s: float,
    red_x: float,
    red_z: float,
    realtime: bool,
    progress: Callable[[float], None] | None,
    on_tick: Callable[[FloatArray], None] | None = None,
    protection: Protection | None = None,
    rate: RateMonitor | None = None,
    bus_retries: Callable[[], int | None] | None = None,
    on_rate: Callable[[float, RateEvent], None] | None = None,
    rate_hold_only: bool = False,
    follows: bool = False,
    end_by_clock: bool = False,
) -> tuple[int, str | None, str | None, float | None, int, bool]:
    """The ticks of :func:`run_closed_loop`; returns (ticks run, fault, fall, fall time,
    overruns, held)."""
    fault: str | None = None
    fell: str | None = None
    fall_t: float | None = None
    overruns = 0
    last_stamp, last_fresh = math.nan, 0.0
    last_t = math.nan
    held = False
    retries0 = bus_retries() if bus_retries is not None else None
    every = max(1, n // 20)
    perf = time.perf_counter_ns
    deadline = last_wall = time.perf_counter()
    end_t = n * dt if end_by_clock else math.inf
    t_prev = math.nan
    k = 0
    for k in range(n):
        t = plant.time_s - t0
        # a plant paced by something else: run until its clock has run the duration
        if k > 0 and t >= end_t - 0.5 * dt:
            break
        catch_up = 0
        if follows and math.isfinite(t_prev):
            periods = round((t - t_prev) / dt)
            catch_up = min(max(periods - 1, 0), MAX_CATCH_UP_PERIODS - 1)
        t_prev = t
        tick0 = perf()
        try:
            obs = body.read(t)
            # a plant paced over the link: what the tick waited for its input is the link's
            waited_ns = perf() - tick0 if follows else 0
            if protection is not None:
                ps = protection.update(t, obs.joints)
                for ev in ps.events:
                    body.events.append(BodyEvent(t, ev.event, ev.message))
                body.safety.set_speed_scale(ps.speed_scale)
                if ps.stop:
                    fault = f"t = {t:.3f} s: protection: {ps.stop_reason}"
                    try:
                        body.hold(t, f"protection stop: {ps.stop_reason}")
                        held = True
                    except HalError as exc:
                        body.estop(t, f"protection stop, and holding failed: {exc}")
                    break
            stamp = obs.wrench.stamp_s
            if t - last_t > 0.5 * ft_timeout_s:
                # this loop itself did not run for that long (a host stall): the sensor's
                # frames may be queued behind it, so one period of the gap counts towards
                # its silence (stalls in a row still add up: a dead sensor is caught)
                last_fresh += t - last_t - dt
            last_t = t
            if stamp != last_stamp:
                last_stamp, last_fresh = stamp, t
            elif t - last_fresh > ft_timeout_s:
                raise CommunicationError(
                    body.sensor.name,
                    f"no new sample for {(t - last_fresh) * 1e3:.0f} ms: the sensor stopped "
                    "streaming (check its cable and power; the robot is held)",
                )
            fx, fz, my = est.bar_force(obs)
            if not (math.isfinite(fx) and math.isfinite(fz) and math.isfinite(my)):
                raise ControlError("the F/T sensor gave no reading (the bar force is unknown)")
            # the periods the clock moved past without a tick, then this tick's (the same
            # force: the newest measured); each steps the controller by one period
            for i in range(catch_up, 0, -1):
                ctrl.update(t - i * dt, dt, fx, fz, my, red_x, red_z, 0.0, 0.0, 0.0, 0.0)
            out = ctrl.update(t, dt, fx, fz, my, red_x, red_z, 0.0, 0.0, 0.0, 0.0)
            wb.targets(out, q_req)
            sent = body.write(q_req, dt * (1 + catch_up))
        except ControlError as exc:
            fault = f"t = {t:.3f} s: controller: {exc}"
            body.disable(t, f"controller fault: {exc}")
            break
        except HalError as exc:
            fault = f"t = {t:.3f} s: {exc}"
            if exc.device == body.sensor.name:
                # the servos are fine: keep the robot standing where it is
                body.hold(t, f"sensor fault: {exc}")
                held = True
            else:
                body.estop(t, f"device fault: {exc}")
            break
        tick_us = (perf() - tick0) * 1e-3
        plant.truth(truth)
        row = trace[k]
        row[:i_tick] = (
            t, out.phase, out.step_count, out.support_leg, out.lean,
            out.re_x, out.re_z, out.rs_x, out.rs_z, out.rw_x, out.rw_z,
            out.feet_x[0], out.feet_x[1], out.xz, out.xzd, out.region_lo, out.region_hi,
            out.margin, out.w_norm, out.u_a, out.u_z, out.u_b, out.u_m1, out.u_m2_forward,
            out.u_m2_backward, fx, fz, my,
            *obs.wrench_raw.force_n, *obs.wrench_raw.torque_nm,
            *obs.wrench.force_n, *obs.wrench.torque_nm,
            *truth.push_n, truth.tip_x, truth.tip_z,
            truth.cop_x, truth.cop_y, truth.normal_force_n, truth.cop_margin_m, truth.support,
            truth.trunk_tilt_deg, truth.bar_internal_n, out.red_x, out.red_z, out.com_x,
        )  # fmt: skip
        row[i_tick] = tick_us
        j0 = i_tick + 5
        joints = obs.joints
        row[j0 : j0 + n_j] = q_req
        row[j0 + n_j : j0 + 2 * n_j] = sent
        row[j0 + 2 * n_j : j0 + 3 * n_j] = joints.position_rad
        row[j0 + 3 * n_j : j0 + 4 * n_j] = joints.temperature_c
        row[j0 + 4 * n_j : j0 + 5 * n_j] = joints.load_ratio
        row[j0 + 5 * n_j : j0 + 6 * n_j] = joints.voltage_v
        row[j0 + 6 * n_j : j0 + 7 * n_j] = joints.error_flags
        if truth.fell is not None:
            fell = truth.fell
            fall_t = t
            body.disable(t, f"fall: {truth.fell}")
            k += 1
            break
        advance0 = perf()
        plant.advance(dt)
        if follows:
            waited_ns += perf() - advance0
        late = tick_us > dt * 1e6
        if realtime:
            deadline += dt
            now = time.perf_counter()
            late = now >= deadline
            if not late:
                time.sleep(deadline - now)
            else:
                overruns += 1
                deadline = now
        wall_now = time.perf_counter()
        row[i_tick + 1] = (wall_now - last_wall) * 1e6
        row[i_tick + 2] = overruns
        last_wall = wall_now
        if on_tick is not None:
            on_tick(row)
        if rate is not None:
            retries = 0
            if bus_retries is not None:
                now_retries = bus_retries()
                if now_retries is not None and retries0 is not None:
                    retries = now_retries - retries0
                retries0 = now_retries
            # the row's round trip (the brain's telemetry hook fills it; NaN in one process)
            rtt_s = row[i_tick + 3] * 1e-3
            waited = waited_ns * 1e-9
            for rev in rate.tick(
                wall_now, retries=retries, rtt_s=rtt_s, overrun=late, waited_s=waited
            ):
                body.events.append(BodyEvent(t, rev.event, rev.words))
                if on_rate is not None:
                    on_rate(t, rev)
            if rate.stop is not None:  # below the floor: a controlled stop
                why = rate.stop.words
                fault = f"t = {t:.3f} s: {why}"
                try:
                    body.hold(t, why)
                    held = not rate_hold_only
                except HalError as exc:
                    body.estop(t, f"{why}, and holding failed: {exc}")
                k += 1  # this tick's row is complete
                break
        if progress is not None and k % every == 0:
            progress(k / n)
    else:
        k = n
    return k, fault, fell, fall_t, overruns, held
