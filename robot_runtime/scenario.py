"""Scenarios: what a run does (robot, controller, task, external force, length, rate).

Loaded from ``configs/scenarios/NAME.toml``; see ``docs/scenarios.md`` for the format.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from robot_runtime.config import Table, load_toml, resolve
from robot_runtime.control.params import ARM_LAWS

FORCE_PROFILES = ("none", "constant")
CLOCKS = ("lockstep", "realtime")
#: Where a scenario runs: the paper's ideal body, or the MuJoCo sim backend.
BACKENDS = ("kinematic", "mujoco")


@dataclass(frozen=True, slots=True)
class ForceProfile:
    """External force on the arm tip (world frame): ``constant`` applies ``force_n`` (N) and
    ``moment_nm`` (N·m about +y) from ``start_s`` to ``end_s`` (s); ``desired_n`` is f_d (N)."""

    profile: str
    force_n: tuple[float, float]
    moment_nm: float
    start_s: float
    end_s: float
    desired_n: tuple[float, float]

    def at(self, t: float) -> tuple[float, float, float]:
        """The force (N, N) and moment (N·m) at time ``t`` (s)."""
        if self.profile == "none" or not self.start_s <= t < self.end_s:
            return 0.0, 0.0, 0.0
        return self.force_n[0], self.force_n[1], self.moment_nm


@dataclass(frozen=True, slots=True)
class Scenario:
    """A run: names of the robot and controller, the task and the force, duration (s) and
    control rate (Hz); ``arm_law`` overrides the controller's when not empty.

    ``backend`` is ``kinematic`` (the paper's ideal position-controlled body, ``force`` applies)
    or ``mujoco`` (the physics sim; ``operator`` holds the push profile, validated by the sim
    backend); ``physics_dt_s`` is the MuJoCo time step and ``seed`` seeds every random draw.
    """

    name: str
    source: str
    summary: str
    robot: str
    controller: str
    duration_s: float
    control_rate_hz: float
    clock: str
    arm_law: str
    tip_velocity_mps: tuple[float, float]
    tip_start_m: tuple[float, float] | None
    force: ForceProfile
    backend: str = "kinematic"
    physics_dt_s: float = 0.001
    seed: int = 0
    operator: Table | None = None

    @property
    def control_dt_s(self) -> float:
        """Control period (s)."""
        return 1.0 / self.control_rate_hz

    @property
    def ticks(self) -> int:
        """Number of control ticks in the run."""
        return round(self.duration_s * self.control_rate_hz)

    def with_duration(self, duration_s: float) -> Scenario:
        """A copy with another length (s)."""
        return replace(self, duration_s=duration_s)

    def with_seed(self, seed: int) -> Scenario:
        """A copy with another seed."""
        return replace(self, seed=seed)


def load_scenario(name_or_path: str) -> Scenario:
    """Load a scenario by name or path.

    Raises:
        ConfigError: malformed TOML, or a missing, negative, non-finite or unknown value; the
            message names the file, the key and the value.
    """
    path = resolve("scenarios", name_or_path)
    return parse_scenario(load_toml(path), path)


def parse_scenario(root: Table, path: Path) -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML table."""
    sc = root.table("scenario")
    summary = sc.text("summary", "")
    robot = sc.text("robot")
    controller = sc.text("controller")
    duration = sc.number("duration_s", positive=True)
    rate = sc.number("control_rate_hz", positive=True, hi=100000.0)
    clock = sc.text("clock", "lockstep", choices=CLOCKS)
    backend = sc.text("backend", "kinematic", choices=BACKENDS)
    physics_dt = sc.number("physics_dt_s", 0.001, positive=True, hi=0.01)
    seed = sc.integer("seed", 0, lo=0)
    operator = root.detached("operator")
    if backend == "mujoco" and 1.0 / rate < physics_dt * (1.0 - 1e-9):
        raise sc.error(
            "physics_dt_s",
            physics_dt,
            f"must not exceed the control period 1/control_rate_hz = {1.0 / rate} s",
        )
    ratio = (1.0 / rate) / physics_dt
    if backend == "mujoco" and abs(ratio - round(ratio)) > 1e-6:
        raise sc.error(
            "physics_dt_s",
            physics_dt,
            f"the control period {1.0 / rate} s must be "
            f"a whole number of physics steps of {physics_dt} s",
        )
    arm_law = sc.text("arm_law", "")
    if arm_law and arm_law not in ARM_LAWS:
        raise sc.error("arm_law", arm_law, "must be one of " + ", ".join(ARM_LAWS))
    task = root.table("task", required=False)
    vel = task.vector("tip_velocity_mps", 2, (0.0, 0.0))
    start = task.vector("tip_start_m", 2, (0.0, 0.0)) if task.has("tip_start_m") else None
    fo = root.table("force", required=False)
    profile = fo.text("profile", "none", choices=FORCE_PROFILES)
    force = fo.vector("force_n", 2, (0.0, 0.0))
    moment = fo.number("moment_nm", 0.0)
    f_start = fo.number("start_s", 0.0, nonnegative=True)
    f_end = fo.number("end_s", 1e300, nonnegative=True)
    if f_end <= f_start:
        raise fo.error("end_s", f_end, f"must be later than start_s ({f_start})")
    desired = fo.vector("desired_n", 2, (0.0, 0.0))
    root.finish()
    return Scenario(
        name=path.stem,
        source=str(path),
        summary=summary,
        robot=robot,
        controller=controller,
        duration_s=duration,
        control_rate_hz=rate,
        clock=clock,
        arm_law=arm_law,
        tip_velocity_mps=(vel[0], vel[1]),
        tip_start_m=None if start is None else (start[0], start[1]),
        force=ForceProfile(
            profile, (force[0], force[1]), moment, f_start, f_end, (desired[0], desired[1])
        ),
        backend=backend,
        physics_dt_s=physics_dt,
        seed=seed,
        operator=operator,
    )
