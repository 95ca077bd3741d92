"""Fault specifications for the emulated robot: ``robot-runtime emulate --fault SPEC``.

Grammar (one fault per ``--fault``)::

    SPEC    := KIND [":" TARGET] ["@" TIME]
    KIND    := "heat" | "overheat" | "overload" | "drop" | "late" | "missing" | "crc"
             | "ft_stop" | "bus_gone"
    TARGET  := JOINT            (e.g. J3)            for heat, overheat, overload, drop, late,
                                                     missing
             | RATE "%"         (e.g. 1%)            for crc
    TIME    := a number >= 0    (e.g. 5, 2.5)

Examples: ``heat:J3@5`` (J3's servo heats up at 10 °C/s from 5 s, starting from 50 °C or
its temperature then if hotter, as a servo straining under load: the protection's warn, derate
and stop thresholds come first, the servo's own latch last), ``overheat:J3@5`` (J3 overheats and
latches at 5 s), ``overload:J7@3``, ``drop:J7@3``
(J7 stops answering from 3 s: a servo dropping off the bus), ``late:J2@1`` (J2's replies come
late from 1 s), ``missing:J9`` (J9 never answers), ``crc:1%`` (1 % of replies have a corrupted
CRC), ``ft_stop@8`` (the F/T sensor stops streaming at 8 s), ``bus_gone@10`` (the servo bus
disappears at 10 s).

When the clock starts: a ``@TIME`` counts (in seconds of simulated time) from the moment a run
takes control, which the emulated robot sees on its bus as the last servo (or actuator) on it
getting torque on: in ``robot-runtime run`` the start of the soft start, which from the stand's
pose ends within a few control ticks, followed at once by the F/T tare
(:class:`sim_backend.emulated.EmulatedRobot`).  A fault without ``@TIME`` is there from the
emulator's start (``crc:1%`` garbles the scan too, ``missing:J9`` fails it).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from robot_runtime.errors import ConfigError

JOINT_FAULTS = ("heat", "overheat", "overload", "drop", "late", "missing")
#: ``heat``: the temperature rise (°C/s) and the temperature it starts from at least (°C).
HEAT_RATE_C_PER_S = 10.0
HEAT_START_C = 50.0
KINDS = (*JOINT_FAULTS, "crc", "ft_stop", "bus_gone")
_SPEC = re.compile(r"^(?P<kind>[a-z_]+)(?::(?P<target>[^@]+))?(?:@(?P<time>[^@]+))?$")


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """One injected fault: its kind, the joint it hits (or ``None``), the corruption rate
    (0..1, ``crc`` only), the simulated time it starts (s) and whether that time was given
    (``timed``: ``@TIME`` counts from the control start; else the fault is there from the
    emulator's start, ``at_s`` 0)."""

    kind: str
    joint: str | None = None
    rate: float = 0.0
    at_s: float = 0.0
    timed: bool = False


def parse_fault(spec: str, joints: tuple[str, ...]) -> FaultSpec:
    """Parse one ``--fault`` argument.

    Raises:
        ConfigError: the spec does not follow the grammar, names an unknown kind or joint, or
            has a bad rate or time; the message quotes the spec and says what was expected.
    """

    def bad(reason: str) -> ConfigError:
        return ConfigError("--fault", "", spec, reason)

    m = _SPEC.match(spec.strip())
    if m is None:
        raise bad("expected KIND[:TARGET][@TIME], e.g. overheat:J3@5, crc:1%, ft_stop@8")
    kind, target, time_text = m.group("kind"), m.group("target"), m.group("time")
    if kind not in KINDS:
        raise bad(f"unknown fault kind {kind!r}; known: {', '.join(KINDS)}")
    at = 0.0
    if time_text is not None:
        try:
            at = float(time_text)
        except ValueError:
            raise bad(
                f"the time after '@' must be a number of seconds, got {time_text!r}"
            ) from None
        if not math.isfinite(at) or at < 0.0:
            raise bad(f"the time must be >= 0 s, got {time_text!r}")
    if kind in JOINT_FAULTS:
        if target is None:
            raise bad(f"{kind} needs a joint, e.g. {kind}:J3@5")
        if target not in joints:
            raise bad(f"unknown joint {target!r}; the robot has {', '.join(joints)}")
        return FaultSpec(kind, joint=target, at_s=at, timed=time_text is not None)
    if kind == "crc":
        if target is None or not target.endswith("%"):
            raise bad("crc needs a rate in percent, e.g. crc:1%")
        try:
            rate = float(target[:-1]) / 100.0
        except ValueError:
            raise bad(f"not a percentage: {target!r}") from None
        if not 0.0 < rate <= 1.0:
            raise bad(f"the rate must be in (0, 100] %, got {target!r}")
        return FaultSpec(kind, rate=rate, at_s=at, timed=time_text is not None)
    if target is not None:
        raise bad(f"{kind} takes no target, only a time: {kind}@8")
    return FaultSpec(kind, at_s=at, timed=time_text is not None)
