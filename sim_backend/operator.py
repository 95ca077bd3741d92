"""The operator model: scripted pushes and pulls on the bar, from scenario data.

An :class:`OperatorProfile` says what force (world frame, N) the operator's hands put on the
bar centre at time ``t``; :meth:`OperatorProfile.apply` hands it to
:meth:`SimWorld.apply_bar_force <sim_backend.world.SimWorld.apply_bar_force>`.  ``push`` is along
``direction`` (default +x, forward), ``pull`` against it.

Kinds (keys of the scenario's operator table, see :func:`parse_operator`):

``none``
    no force.
``steady_push`` / ``steady_pull``
    ``magnitude_n`` from ``start_s`` to ``end_s``.
``push_then_pull``
    push ``magnitude_n`` from ``start_s`` to ``switch_s``, then pull it until ``end_s``.
``ramp``
    linear rise from 0 to ``magnitude_n`` over ``rise_s`` from ``start_s``, held until ``end_s``.
``random``
    a seeded sequence of levels drawn uniformly in ``[-max_force_n, max_force_n]``, each held
    ``hold_min_s``..``hold_max_s``, joined by smooth transitions slow enough that the force
    never changes faster than ``max_rate_nps``; back to zero by ``end_s``.  The same seed gives
    the same profile; the numbers come from a :class:`numpy.random.Generator` seeded with it,
    never from global random state.

The force never steps: every start, stop and change of sign is a smoothstep
(``3u² - 2u³``) of ``ramp_s`` seconds (the ``ramp`` kind's rise is linear, continuous too).
A ramp lies inside its interval: the force is zero at ``start_s`` and again at ``end_s``.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from robot_runtime.config import Table
from sim_backend.world import SimWorld

OPERATOR_KINDS = ("none", "steady_push", "steady_pull", "push_then_pull", "ramp", "random")

_KEYS: dict[str, tuple[str, ...]] = {
    "none": ("kind",),
    "steady_push": ("kind", "direction", "magnitude_n", "start_s", "end_s", "ramp_s"),
    "steady_pull": ("kind", "direction", "magnitude_n", "start_s", "end_s", "ramp_s"),
    "push_then_pull": (
        "kind",
        "direction",
        "magnitude_n",
        "start_s",
        "switch_s",
        "end_s",
        "ramp_s",
    ),
    "ramp": ("kind", "direction", "magnitude_n", "start_s", "rise_s", "end_s", "ramp_s"),
    "random": (
        "kind",
        "direction",
        "max_force_n",
        "max_rate_nps",
        "start_s",
        "end_s",
        "ramp_s",
        "hold_min_s",
        "hold_max_s",
        "seed",
    ),
}
_ALL_KEYS = tuple(sorted({k for keys in _KEYS.values() for k in keys}))

#: Peak slope of the smoothstep ``3u² - 2u³`` on [0, 1].
_SMOOTHSTEP_PEAK_SLOPE = 1.5


def _smooth(u: float) -> float:
    """Smoothstep: 0 for u <= 0, 1 for u >= 1, ``3u² - 2u³`` in between."""
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return u * u * (3.0 - 2.0 * u)


def _pulse(t: float, start: float, end: float, ramp: float) -> float:
    """1 inside [start + ramp, end - ramp], smooth ramps to 0 at ``start`` and ``end``."""
    return _smooth((t - start) / ramp) * (1.0 - _smooth((t - (end - ramp)) / ramp))


class ForceSource(Protocol):
    """Anything that says the operator's force on the bar (N, world frame) at a time (s):
    an :class:`OperatorProfile`, or one whose clock starts later."""

    def force_at(self, t: float) -> tuple[float, float, float]:
        """The force (N, world frame) on the bar centre at time ``t`` (s)."""
        ...


@dataclass(frozen=True, slots=True)
class OperatorProfile:
    """A scripted operator force (see the module docstring for the kinds).

    Attributes:
        kind: one of :data:`OPERATOR_KINDS`.
        magnitude_n: push or pull magnitude (N), >= 0 (not used by ``none`` and ``random``).
        start_s, end_s: when the force starts rising and when it is back to zero (s).
        ramp_s: duration of each smooth ramp (s), > 0.
        switch_s: ``push_then_pull``: when the push is over and the pull starts (s).
        rise_s: ``ramp``: duration of the linear rise (s).
        direction: unit vector (world) of a push.
        max_force_n, max_rate_nps, seed: ``random``: its envelope (N, N/s) and seed.
        knots_s, levels_n, durations_s: ``random``: each transition's start (s), the level it
            reaches (N, signed along ``direction``) and its duration (s); made by
            :func:`random_profile`.
    """

    kind: str = "none"
    magnitude_n: float = 0.0
    start_s: float = 0.0
    end_s: float = math.inf
    ramp_s: float = 0.5
    switch_s: float = math.nan
    rise_s: float = math.nan
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    max_force_n: float = math.nan
    max_rate_nps: float = math.nan
    seed: int | None = None
    knots_s: tuple[float, ...] = ()
    levels_n: tuple[float, ...] = ()
    durations_s: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in OPERATOR_KINDS:
            raise ValueError(f"unknown operator kind {self.kind!r}; known: {OPERATOR_KINDS}")
        if not (math.isfinite(self.magnitude_n) and self.magnitude_n >= 0.0):
            raise ValueError(f"magnitude_n must be finite and >= 0, got {self.magnitude_n}")
        if not (math.isfinite(self.ramp_s) and self.ramp_s > 0.0):
            raise ValueError(f"ramp_s must be finite and > 0, got {self.ramp_s}")
        if abs(math.hypot(*self.direction) - 1.0) > 1e-9:
            raise ValueError(f"direction must be a unit vector, got {self.direction}")
        if not len(self.knots_s) == len(self.levels_n) == len(self.durations_s):
            raise ValueError("knots_s, levels_n and durations_s must have the same length")
        if self.kind == "push_then_pull" and not self.start_s < self.switch_s < self.end_s:
            raise ValueError(f"switch_s must lie in ({self.start_s}, {self.end_s})")
        if self.kind == "ramp" and not self.rise_s > 0.0:
            raise ValueError(f"rise_s must be > 0, got {self.rise_s}")

    def level_at(self, t: float) -> float:
        """The signed force (N) along :attr:`direction` at time ``t`` (s)."""
        kind, m = self.kind, self.magnitude_n
        if kind == "none":
            return 0.0
        if kind == "steady_push":
            return m * _pulse(t, self.start_s, self.end_s, self.ramp_s)
        if kind == "steady_pull":
            return -m * _pulse(t, self.start_s, self.end_s, self.ramp_s)
        if kind == "push_then_pull":
            push = _pulse(t, self.start_s, self.switch_s, self.ramp_s)
            pull = _pulse(t, self.switch_s, self.end_s, self.ramp_s)
            return m * (push - pull)
        if kind == "ramp":
            rise = min(1.0, max(0.0, (t - self.start_s) / self.rise_s))
            return m * rise * (1.0 - _smooth((t - (self.end_s - self.ramp_s)) / self.ramp_s))
        # random: smooth transitions between held levels
        k = bisect_right(self.knots_s, t) - 1
        if k < 0:
            return 0.0
        before = self.levels_n[k - 1] if k > 0 else 0.0
        u = (t - self.knots_s[k]) / self.durations_s[k]
        return before + (self.levels_n[k] - before) * _smooth(u)

    def force_at(self, t: float) -> tuple[float, float, float]:
        """The force (N, world frame) on the bar centre at time ``t`` (s)."""
        s = self.level_at(t)
        d = self.direction
        return s * d[0], s * d[1], s * d[2]

    def apply(self, world: SimWorld, t: float) -> None:
        """Push the world's bar with :meth:`force_at` ``(t)`` (call it every tick)."""
        world.apply_bar_force(self.force_at(t))


def random_profile(
    rng: np.random.Generator,
    *,
    max_force_n: float,
    max_rate_nps: float,
    start_s: float,
    end_s: float,
    ramp_s: float = 0.5,
    hold_s: tuple[float, float] = (0.5, 3.0),
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0),
    seed: int | None = None,
) -> OperatorProfile:
    """A ``random`` profile drawn from ``rng``: bounded by ``max_force_n`` (N) at all times,
    changing no faster than ``max_rate_nps`` (N/s), zero before ``start_s`` and from ``end_s``
    on (s).  ``seed`` is only recorded in the profile.

    Raises:
        ValueError: a bound is not positive and finite, or ``end_s`` is not after ``start_s``.
    """
    for label, value in (
        ("max_force_n", max_force_n),
        ("max_rate_nps", max_rate_nps),
        ("ramp_s", ramp_s),
        ("hold_s[0]", hold_s[0]),
    ):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{label} must be finite and > 0, got {value}")
    if not hold_s[0] <= hold_s[1] < math.inf:
        raise ValueError(f"hold_s must be an interval (lo, hi) with lo <= hi, got {hold_s}")
    if not start_s < end_s < math.inf:
        raise ValueError(f"end_s ({end_s}) must be finite and later than start_s ({start_s})")

    def duration(delta: float) -> float:
        return max(ramp_s, _SMOOTHSTEP_PEAK_SLOPE * abs(delta) / max_rate_nps)

    knots: list[float] = []
    levels: list[float] = []
    durations: list[float] = []
    t, before = start_s, 0.0
    while True:
        level = float(rng.uniform(-max_force_n, max_force_n))
        d = duration(level - before)
        if t + d + duration(level) > end_s:
            break
        knots.append(t)
        levels.append(level)
        durations.append(d)
        t += d + float(rng.uniform(hold_s[0], hold_s[1]))
        before = level
    if knots:
        back = duration(before)
        knots.append(min(t, end_s - back))
        levels.append(0.0)
        durations.append(back)
    return OperatorProfile(
        kind="random",
        start_s=start_s,
        end_s=end_s,
        ramp_s=ramp_s,
        direction=direction,
        max_force_n=max_force_n,
        max_rate_nps=max_rate_nps,
        seed=seed,
        knots_s=tuple(knots),
        levels_n=tuple(levels),
        durations_s=tuple(durations),
    )


def parse_operator(
    table: Table, *, seed: int = 0, envelope_n: float | None = None
) -> OperatorProfile:
    """Build an :class:`OperatorProfile` from a scenario's operator table.

    The whole table belongs to the operator: keys another kind uses, and unknown keys, are
    refused.  Defaults: ``start_s = 0``, ``end_s`` = never (required for ``random``),
    ``ramp_s = 0.5``, ``direction = [1, 0, 0]``, ``hold_min_s = 0.5``, ``hold_max_s = 3``,
    ``seed`` = the ``seed`` argument (the scenario's).

    Args:
        table: the operator table (e.g. ``[operator]`` of a scenario file).
        seed: the scenario's seed, used by ``random`` unless the table gives its own.
        envelope_n: the largest force (N) the operator may apply; a ``magnitude_n`` or
            ``max_force_n`` above it is refused.

    Raises:
        ConfigError: unknown kind, a key that is missing, unknown, not used by the kind,
            negative, not finite, out of order (``start_s < switch_s < end_s``), leaving no
            room for the ramps, or above the envelope; the message names the key.
    """
    kind = table.text("kind", "none", choices=OPERATOR_KINDS)
    allowed = _KEYS[kind]
    for key in _ALL_KEYS:
        if key not in allowed and table.has(key):
            raise table.error(
                key, None, f"not used by kind {kind!r} (it uses: {', '.join(allowed[1:])})"
            )
    if kind == "none":
        table.finish()
        return OperatorProfile()

    raw_dir = table.vector("direction", 3, (1.0, 0.0, 0.0))
    norm = math.hypot(*raw_dir)
    if norm < 1e-9:
        raise table.error("direction", list(raw_dir), "must not be zero")
    direction = (raw_dir[0] / norm, raw_dir[1] / norm, raw_dir[2] / norm)
    start = table.number("start_s", 0.0, nonnegative=True)
    ramp = table.number("ramp_s", 0.5, positive=True)
    if kind == "random":
        end = table.number("end_s")
    else:
        end = table.number("end_s") if table.has("end_s") else math.inf
    if end <= start:
        raise table.error("end_s", end, f"must be later than start_s ({start})")

    def check_envelope(key: str, value: float) -> None:
        if envelope_n is not None and value > envelope_n:
            raise table.error(key, value, f"exceeds the operator envelope of {envelope_n} N")

    def check_room(key: str, value: float, needed: float, why: str) -> None:
        if value < needed:
            raise table.error(key, value, f"must be >= {needed} to leave room for {why}")

    if kind == "random":
        max_force = table.number("max_force_n", positive=True)
        check_envelope("max_force_n", max_force)
        max_rate = table.number("max_rate_nps", positive=True)
        hold_lo = table.number("hold_min_s", 0.5, positive=True)
        hold_hi = table.number("hold_max_s", max(hold_lo, 3.0), positive=True)
        if hold_hi < hold_lo:
            raise table.error("hold_max_s", hold_hi, f"must be >= hold_min_s ({hold_lo})")
        own_seed = table.integer("seed", seed)
        table.finish()
        return random_profile(
            np.random.default_rng(own_seed),
            max_force_n=max_force,
            max_rate_nps=max_rate,
            start_s=start,
            end_s=end,
            ramp_s=ramp,
            hold_s=(hold_lo, hold_hi),
            direction=direction,
            seed=own_seed,
        )

    magnitude = table.number("magnitude_n", nonnegative=True)
    check_envelope("magnitude_n", magnitude)
    switch = rise = math.nan
    if kind == "push_then_pull":
        switch = table.number("switch_s", positive=True)
        check_room("switch_s", switch, start + 2.0 * ramp, "the push's two ramps")
        check_room("end_s", end, switch + 2.0 * ramp, "the pull's two ramps")
    elif kind == "ramp":
        rise = table.number("rise_s", positive=True)
        check_room("end_s", end, start + rise + ramp, "the rise and the final ramp")
    else:
        check_room("end_s", end, start + 2.0 * ramp, "the two ramps")
    table.finish()
    return OperatorProfile(
        kind=kind,
        magnitude_n=magnitude,
        start_s=start,
        end_s=end,
        ramp_s=ramp,
        switch_s=switch,
        rise_s=rise,
        direction=direction,
    )
