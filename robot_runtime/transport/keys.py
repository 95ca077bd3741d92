"""Every zenoh key expression of the project, under one per-robot prefix.

Layout (``P`` is the robot's prefix, ``robots/<robot name>`` unless told otherwise)::

    P/state              body  -> any    joint states and wrench, each bus cycle      (STATE)
    P/cmd                brain -> body   joint goals, each control tick               (COMMAND)
    P/telemetry          brain -> any    one row of the control trace, each tick      (TELEMETRY)
    P/health/<role>      any   -> any    counters and timing, a few times a second    (HEALTH)
    P/presence/<role>    liveliness tokens of body, brain and dashboard
    P/svc/<service>      queryables on the body; the reply is the acknowledgement     (ACK)
    P/info/brain         queryable on the brain: its run (robot, scenario, controller
                         parameters, control period) as JSON, for a recorder          (ACK)

Services: ``enable``, ``disable``, ``estop``, ``clear_estop``, ``tare``, ``status``, ``reset``
(simulated body only).  The access-control list of ``configs/zenoh/lan-secure.json5`` is
written against these keys.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from robot_runtime.errors import ConfigError

#: Who takes part, one presence token each.
ROLES = ("body", "brain", "dashboard")
#: Services of the body (queryables).
SERVICES = ("enable", "disable", "estop", "clear_estop", "tare", "status", "reset")

_CHUNK = re.compile(r"[A-Za-z0-9_\-.]+")


def default_prefix(robot: str) -> str:
    """The prefix of a robot named ``robot``: ``robots/<robot>``."""
    return f"robots/{robot}"


def check_prefix(prefix: str, source: str = "<command line>") -> str:
    """``prefix`` if it is a usable key prefix: chunks of letters, digits, ``_ - .`` joined by
    single ``/``; no wildcard (``*``), no ``$ # ?``, no leading or trailing ``/``.

    Raises:
        ConfigError: naming the prefix and what is wrong with it.
    """
    if not prefix:
        raise ConfigError(source, "prefix", prefix, "a key prefix cannot be empty")
    for chunk in prefix.split("/"):
        if not _CHUNK.fullmatch(chunk):
            raise ConfigError(
                source,
                "prefix",
                prefix,
                f"chunk {chunk!r} is not a plain key chunk (letters, digits, _ - . only; "
                "no wildcards, no empty chunk, no leading or trailing /)",
            )
    return prefix


@dataclass(frozen=True, slots=True)
class Keys:
    """The key expressions of one robot (see the module docstring)."""

    prefix: str

    def __post_init__(self) -> None:
        check_prefix(self.prefix)

    @classmethod
    def for_robot(cls, robot: str, prefix: str | None = None) -> Keys:
        """Keys of robot ``robot`` under ``prefix`` (default :func:`default_prefix`)."""
        return cls(prefix if prefix is not None else default_prefix(robot))

    @property
    def state(self) -> str:
        """Body -> any: joint states and the wrench, each bus cycle."""
        return f"{self.prefix}/state"

    @property
    def command(self) -> str:
        """Brain -> body: joint goals, each control tick."""
        return f"{self.prefix}/cmd"

    @property
    def telemetry(self) -> str:
        """Brain -> any: one trace row per control tick."""
        return f"{self.prefix}/telemetry"

    def health(self, role: str) -> str:
        """Counters of ``role`` (``body`` or ``brain``), a few times a second."""
        _check(role, ROLES, "role")
        return f"{self.prefix}/health/{role}"

    @property
    def health_all(self) -> str:
        """Every role's health (a subscription)."""
        return f"{self.prefix}/health/*"

    def presence(self, role: str) -> str:
        """The liveliness token of ``role``."""
        _check(role, ROLES, "role")
        return f"{self.prefix}/presence/{role}"

    @property
    def presence_all(self) -> str:
        """Every presence token of this robot (liveliness subscription or query)."""
        return f"{self.prefix}/presence/*"

    def service(self, name: str) -> str:
        """The queryable of service ``name``."""
        _check(name, SERVICES, "service")
        return f"{self.prefix}/svc/{name}"

    def info(self, role: str) -> str:
        """The queryable where ``role`` describes its run (the brain: ``P/info/brain``)."""
        _check(role, ROLES, "role")
        return f"{self.prefix}/info/{role}"

    @property
    def services_all(self) -> str:
        """Every service of this robot (for an access-control rule)."""
        return f"{self.prefix}/svc/*"


#: Any body's presence token, whatever its prefix (to name the prefixes seen when a brain
#: finds no body on the one it was given).
ANY_BODY_PRESENCE = "**/presence/body"


def prefix_of_presence(key: str) -> str:
    """The robot prefix of a presence token's key (``P/presence/<role>`` -> ``P``)."""
    head, sep, _role = key.rpartition("/presence/")
    return head if sep else key


def _check(value: str, allowed: tuple[str, ...], what: str) -> None:
    if value not in allowed:
        raise ValueError(f"unknown {what} {value!r}; known: {', '.join(allowed)}")
