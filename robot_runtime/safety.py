"""The safety stage between the controller and a body: every joint command passes through it.

Per tick, :meth:`SafetyStage.apply` takes the requested goal positions and returns what may be
sent: a command with any non-finite value is refused whole (the last sent command is held);
each goal is clamped to its joint limits, then to a per-tick step of ``max_velocity * dt`` from
the last sent goal, ``max_velocity`` scaled per joint by :meth:`SafetyStage.set_speed_scale`
(default 1; thermal and overload protection lowers it).  The stage counts what it changed
(:class:`SafetyCounters`).  Re-arming never jumps: :meth:`SafetyStage.resync` restarts from
measured positions, so the step limit ramps toward whatever the controller asks next.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robot_runtime.description import RobotDescription

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """Per-joint limits in the bus's joint order: position (rad) and speed (rad/s)."""

    joint_names: tuple[str, ...]
    lower_rad: FloatArray
    upper_rad: FloatArray
    max_velocity_radps: FloatArray

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        for label, values in (
            ("lower_rad", self.lower_rad),
            ("upper_rad", self.upper_rad),
            ("max_velocity_radps", self.max_velocity_radps),
        ):
            if np.shape(values) != (n,):
                raise ValueError(f"safety limits: {label} has shape {np.shape(values)}, not ({n},)")
            if not np.all(np.isfinite(values)):
                raise ValueError(f"safety limits: {label} must be finite")
        for i, name in enumerate(self.joint_names):
            if not self.lower_rad[i] <= self.upper_rad[i]:
                raise ValueError(
                    f"safety limits: {name}: lower_rad {self.lower_rad[i]} > "
                    f"upper_rad {self.upper_rad[i]}"
                )
            if self.max_velocity_radps[i] < 0.0:
                raise ValueError(
                    f"safety limits: {name}: max_velocity_radps {self.max_velocity_radps[i]} < 0"
                )

    @classmethod
    def from_description(
        cls, d: RobotDescription, max_velocity_radps: float | None = None
    ) -> SafetyLimits:
        """Limits from a description's joints; the speed limit is each joint's
        ``max_velocity_radps`` unless one value is given for all."""
        n = len(d.joints)
        lower = np.array([j.lower_rad for j in d.joints])
        upper = np.array([j.upper_rad for j in d.joints])
        if max_velocity_radps is not None:
            vel = np.full(n, max_velocity_radps)
        else:
            vel = np.array([j.max_velocity_radps for j in d.joints])
        return cls(d.joint_names, lower, upper, vel)


@dataclass(slots=True)
class SafetyCounters:
    """What the stage changed since it was made: ticks with a refused (non-finite) command,
    joint-ticks clamped to a position limit, joint-ticks clamped by the step limit."""

    refused_nonfinite: int = 0
    clamped_limit: int = 0
    clamped_step: int = 0


class SafetyStage:
    """Command limiting (see the module docstring).  Real-time safe: no allocation per tick."""

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        n = len(limits.joint_names)
        self.last_sent = np.full(n, math.nan)
        self.requested = np.full(n, math.nan)
        self._sent = np.full(n, math.nan)
        self._tmp = np.empty(n)
        self._lo = np.empty(n)
        self._hi = np.empty(n)
        #: per-joint factor in [0, 1] on ``limits.max_velocity_radps`` (1: the full limit)
        self.speed_scale = np.ones(n)
        self.counters = SafetyCounters()
        self.limited_last_tick = False

    def set_speed_scale(self, scale: FloatArray) -> None:
        """Scale each joint's speed limit by ``scale`` (clamped to [0, 1]; 1 is the full limit,
        0 holds the joint); kept until changed.  No allocation.

        Raises:
            ValueError: not one value per joint, or a NaN (the scale is unchanged).
        """
        self._check_shape(scale, "speed scales")
        if np.isnan(scale).any():
            raise ValueError("safety stage: a speed scale is NaN")
        np.clip(scale, 0.0, 1.0, out=self.speed_scale)

    def resync(self, measured_rad: FloatArray) -> None:
        """Start again from measured joint positions (after enable, a fault or a reconnect);
        positions outside the limits are brought inside.

        Raises:
            ValueError: wrong length or a non-finite position (the last command is unchanged).
        """
        measured = np.asarray(measured_rad, dtype=np.float64)
        self._check_shape(measured, "measured positions")
        if not np.all(np.isfinite(measured)):
            bad = [self.limits.joint_names[i] for i in np.flatnonzero(~np.isfinite(measured))]
            raise ValueError(f"safety stage: cannot resync, non-finite position of {bad}")
        np.clip(measured, self.limits.lower_rad, self.limits.upper_rad, out=self.last_sent)

    def _check_shape(self, values: FloatArray, what: str) -> None:
        if values.shape != self.last_sent.shape:
            raise ValueError(
                f"safety stage: {what} have shape {values.shape}, "
                f"not ({self.last_sent.shape[0]},) (one per joint)"
            )

    def apply(self, requested_rad: FloatArray, dt: float) -> FloatArray:
        """The command that may be sent this tick (rad); ``dt`` is the period (s).

        Raises:
            RuntimeError: :meth:`resync` was never called (there is no last command to hold).
            ValueError: ``requested_rad`` is not one value per joint (a shorter array or a
                scalar is never broadcast), or ``dt`` is negative or not finite; nothing is
                changed.
        """
        last = self.last_sent
        if not np.isfinite(last).all():
            raise RuntimeError("safety stage used before resync() with measured positions")
        if not (math.isfinite(dt) and dt >= 0.0):
            # A negative dt would invert the step window (every joint pushed down by |v dt|),
            # a NaN one would make the command NaN.
            raise ValueError(f"safety stage: dt must be finite and >= 0, got {dt}")
        requested = np.asarray(requested_rad, dtype=np.float64)
        self._check_shape(requested, "requested goals")
        self.requested[:] = requested
        sent = self._sent
        if not np.isfinite(self.requested).all():
            self.counters.refused_nonfinite += 1
            sent[:] = last
            self.limited_last_tick = True
            return sent
        # np.maximum/np.minimum, not np.clip: the same values (every bound pair is ordered,
        # nothing is NaN here) at a fraction of np.clip's per-call cost
        lim = self.limits
        np.maximum(self.requested, lim.lower_rad, out=sent)
        np.minimum(sent, lim.upper_rad, out=sent)
        n_limit = int(np.count_nonzero(sent != self.requested))
        step, lo, hi = self._tmp, self._lo, self._hi
        np.multiply(lim.max_velocity_radps, dt, out=step)
        step *= self.speed_scale
        np.subtract(last, step, out=lo)
        np.add(last, step, out=hi)
        n_step = int(np.count_nonzero(sent < lo) + np.count_nonzero(sent > hi))
        np.maximum(sent, lo, out=sent)
        np.minimum(sent, hi, out=sent)
        self.counters.clamped_limit += n_limit
        self.counters.clamped_step += n_step
        self.limited_last_tick = bool(n_limit or n_step)
        last[:] = sent
        return sent
