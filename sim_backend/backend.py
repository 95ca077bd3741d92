"""The direct sim backend: the 14-DOF robot in MuJoCo behind the HAL, ready for the loop.

:func:`make_sim` builds, from the robot description alone, the MuJoCo model, the simulated
servo bus and F/T sensor, the safety stage and the :class:`~robot_runtime.body.Body`, places the
robot in the controller's initial pose with its soles on the floor, and returns a
:class:`SimPlant` that steps the physics (with the operator's push) between control ticks and
reports what only a simulator knows (true centre of pressure, falls, trunk tilt, the bar's
internal force).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from robot_runtime.body import Body
from robot_runtime.control.paper import PaperController
from robot_runtime.control.whole_body import initial_pose
from robot_runtime.description import RobotDescription
from robot_runtime.loop import SUPPORT_CODES, SensorMount, TruthSample
from robot_runtime.safety import SafetyLimits, SafetyStage
from sim_backend.devices import SimForceTorqueSensor, SimServoBus
from sim_backend.mjcf import build_model
from sim_backend.model import ModelIndex
from sim_backend.operator import ForceSource, OperatorProfile
from sim_backend.support import box_sole_corners, convex_hull, signed_distance
from sim_backend.world import SimWorld

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SimOptions:
    """Options of the direct sim backend.

    Attributes:
        physics_dt_s: MuJoCo time step (s).
        seed: seeds the sensor noise generator.
        ft_noise_n: standard deviation of the F/T force noise (N); torque noise is 1/20 of it
            in N·m (a bar of ~5 cm lever).
        max_tilt_deg: trunk tilt counted as a fall (deg).
        ft_stop_s: the F/T sensor stops streaming after this simulated time (fault injection).
    """

    physics_dt_s: float = 0.001
    seed: int = 0
    ft_noise_n: float = 0.0
    max_tilt_deg: float = 45.0
    ft_stop_s: float | None = None


class SimPlant:
    """Time for the loop (:class:`robot_runtime.loop.Plant`): physics substeps with the operator's
    push (held over each control period), and the simulator's ground truth.

    Args:
        world: the simulated world.
        index: its names resolved.
        operator: the push on the bar.
        control_dt_s: the control period (a whole number of physics steps).
        stepper: advances the physics by n steps (default ``world.step``; the emulated robot
            passes its servo emulator's step, which also runs the servos' loops under its lock).
        hooks: called at every control period with the plant's time (s), before stepping
            (scheduled fault injection).
    """

    def __init__(
        self,
        world: SimWorld,
        index: ModelIndex,
        operator: ForceSource,
        control_dt_s: float,
        stepper: Callable[[int], None] | None = None,
        hooks: Sequence[Callable[[float], None]] = (),
    ) -> None:
        self.world = world
        self._step = stepper if stepper is not None else world.step
        self.hooks = list(hooks)
        self.index = index
        self.operator = operator
        ratio = control_dt_s / world.timestep_s
        self.substeps = round(ratio)
        if self.substeps < 1 or abs(ratio - self.substeps) > 1e-6:
            raise ValueError(
                f"control period {control_dt_s} s is not a whole number of "
                f"physics steps of {world.timestep_s} s"
            )
        self._t0 = world.time_s
        self.push = np.zeros(3)
        m = world.model
        self._sizes = [tuple(float(v) for v in m.geom_size[g]) for g in index.sole_geoms]
        self._weld_rows: NDArray[np.intp] = np.zeros(0, dtype=np.intp)
        self._bar_weight = np.zeros(3)
        if index.weld_eq >= 0:
            # weight of everything hanging on the bar: the bar and the sensor subtree
            bar = int(m.site_bodyid[index.weld_sites[0]])
            mass = float(m.body_subtreemass[bar])
            self._bar_weight[:] = (0.0, 0.0, -mass * float(-m.opt.gravity[2]))

    @property
    def time_s(self) -> float:
        """Simulated time (s)."""
        return self.world.time_s

    @property
    def elapsed_s(self) -> float:
        """Simulated time since the plant was made (s): the clock of the fault schedule."""
        return self.world.time_s - self._t0

    def advance(self, dt: float) -> None:
        """Step the physics through one control period with the operator's push on the bar."""
        world = self.world
        for hook in self.hooks:
            hook(world.time_s - self._t0)
        # The operator holds the handle on the sensor's tool side: the push goes on the sensor
        # body, at its centre of mass (its centre), so all of it passes through the sensor.
        # The push is held over the control period (it changes smoothly: every start, stop and
        # sign change of an operator profile is a ramp of 0.1 s or more).
        xfrc = world.data.xfrc_applied[self.index.push_body]
        f = self.operator.force_at(world.time_s - self._t0)
        self.push[:] = f
        xfrc[:3] = f
        xfrc[3:] = 0.0
        self._step(self.substeps)

    def _bar_internal(self) -> float:
        """Shear between the hands through the bar (N): the part of the weld's force that the
        bar's own load balance does not explain, |F_weld + (push + weight) / 2|."""
        idx = self.index
        if idx.weld_eq < 0:
            return math.nan
        d = self.world.data
        # equality constraints come first among the constraint rows; the weld is the only one
        if d.nefc < 3 or d.efc_type[0] != mujoco.mjtConstraint.mjCNSTR_EQUALITY:
            return math.nan
        if d.efc_id[0] != idx.weld_eq:
            return math.nan
        f_weld = d.efc_force[:3]
        load = self.push + self._bar_weight
        return float(np.linalg.norm((f_weld + 0.5 * load)[[0, 2]]))

    def truth(self, out: TruthSample) -> None:
        """Fill ``out`` with the true CoP, its margin in the support polygon, contacts, tilt,
        fall, push, the bar centre's position and the bar's internal force."""
        world = self.world
        d = world.data
        contacts = world.contact_summary()
        out.cop_x, out.cop_y, out.normal_force_n = contacts.x, contacts.y, contacts.fz
        out.support = (SUPPORT_CODES["left"] if contacts.left else 0) + (
            SUPPORT_CODES["right"] if contacts.right else 0
        )
        corners: list[tuple[float, float]] = []
        for g, size, on in zip(
            self.index.sole_geoms, self._sizes, (contacts.left, contacts.right), strict=True
        ):
            if on:
                corners += box_sole_corners(d.geom_xpos[g], d.geom_xmat[g], size)
        if corners:
            out.cop_margin_m = signed_distance(convex_hull(corners), out.cop_x, out.cop_y)
        else:
            out.cop_margin_m = math.nan
        out.trunk_tilt_deg = tilt = world.trunk_tilt_deg()
        if contacts.stray_geom is not None:
            out.fell = f"geom {contacts.stray_geom!r} touches the floor"
        elif tilt > world.max_tilt_deg:
            out.fell = f"trunk tilt {tilt:.1f} deg exceeds {world.max_tilt_deg:.1f} deg"
        else:
            out.fell = None
        out.push_n[:] = self.push
        p = world.bar_point_w()
        out.tip_x, out.tip_z = float(p[0]), float(p[2])
        out.bar_internal_n = self._bar_internal()


@dataclass(slots=True)
class SimRobot:
    """Everything the loop needs from the sim backend.

    Attributes:
        start_hip: where :func:`make_sim` put the hip axis's middle, ``(x, z)`` (m, world).
        start_q: the joint angles it started at (rad, description order).
    """

    body: Body
    plant: SimPlant
    mount: SensorMount
    world: SimWorld
    bus: SimServoBus
    sensor: SimForceTorqueSensor
    start_hip: tuple[float, float] = (0.0, 0.0)
    start_q: FloatArray | None = None

    def reset(self) -> None:
        """Put the robot back where :func:`make_sim` placed it, at rest, at simulated time 0,
        no push applied: the physics state of a freshly built robot.  The devices are not
        touched: the caller closes them before and configures them after (torque off until
        an enable), as at start.

        Raises:
            ValueError: the robot was not built by :func:`make_sim` (no start pose).
        """
        if self.start_q is None:
            raise ValueError("sim robot: no start pose to reset to")
        self.world.reset()  # time 0, velocities, applied forces and warm starts cleared
        place(self.world, self.plant.index, self.start_hip[0], self.start_hip[1], self.start_q)
        self.plant.push[:] = 0.0


def place(world: SimWorld, index: ModelIndex, hip_x: float, hip_z: float, q: FloatArray) -> None:
    """Put the robot at joint angles ``q`` (rad, description order) with the trunk upright and
    the hip axis's middle at ``(hip_x, 0, hip_z)`` (m, world), at rest."""
    d = world.data
    d.qpos[:] = 0.0
    d.qvel[:] = 0.0
    r = index.root_qpos_adr
    d.qpos[r : r + 7] = (hip_x, 0.0, hip_z, 1.0, 0.0, 0.0, 0.0)
    d.qpos[index.qpos_adr] = q
    d.ctrl[index.actuator_id] = q
    world.forward()


def make_sim(
    description: RobotDescription,
    controller: PaperController,
    operator: OperatorProfile,
    control_dt_s: float,
    options: SimOptions | None = None,
) -> SimRobot:
    """Build the simulated robot in ``controller``'s initial pose (see the module docstring).

    Raises:
        ValueError: the control period is not a whole number of physics steps.
        UnreachablePoseError: the controller's initial pose has no inverse kinematics.
    """
    opts = options or SimOptions()
    model = build_model(description, timestep_s=opts.physics_dt_s)
    index = ModelIndex.from_model(model, description)
    world = SimWorld(model, max_tilt_deg=opts.max_tilt_deg)
    (hip_x, hip_z), q0 = initial_pose(description, controller)
    place(world, index, hip_x, hip_z, q0)
    bus = SimServoBus(world, description)
    rng = np.random.default_rng(opts.seed)
    sensor = SimForceTorqueSensor(
        world,
        noise_force_n=opts.ft_noise_n,
        noise_torque_nm=opts.ft_noise_n / 20.0,
        rng=rng if opts.ft_noise_n > 0.0 else None,
        stopped_after_s=opts.ft_stop_s,
    )
    safety = SafetyStage(SafetyLimits.from_description(description))
    body = Body(bus, sensor, safety)
    mount = SensorMount.for_description(description)
    plant = SimPlant(world, index, operator, control_dt_s)
    return SimRobot(
        body, plant, mount, world, bus, sensor, (float(hip_x), float(hip_z)), np.array(q0)
    )
