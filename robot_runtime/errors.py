"""Every exception the runtime raises, under one root class.

Messages name the file, key, joint or device and the offending value, so the command line can
print them as they are and exit with status 2 (bad input) or 1 (a fault during a run).
"""

from __future__ import annotations


class RobotRuntimeError(Exception):
    """Root of all errors raised by this project."""


class ConfigError(RobotRuntimeError):
    """A configuration file (robot, controller, scenario) is missing, malformed or invalid.

    Attributes:
        path: the file concerned (``"<none>"`` when the value came from the command line).
        key: dotted key inside the file, empty when the whole file is at fault.
        value: the offending value as written, or ``None``.
        reason: what is wrong, in words.
    """

    def __init__(self, path: str, key: str, value: object, reason: str) -> None:
        self.path = path
        self.key = key
        self.value = value
        self.reason = reason
        where = path if not key else f"{path}: {key}"
        shown = "" if value is None else f" = {value!r}"
        super().__init__(f"{where}{shown}: {reason}")


class UnknownNameError(ConfigError):
    """A robot, controller or scenario name that matches no file."""


class ControlError(RobotRuntimeError):
    """The controller cannot produce a valid command (the loop goes to its safe state)."""


class UnreachablePoseError(ControlError):
    """Inverse kinematics has no solution: a chain cannot reach the asked point.

    Attributes:
        chain: which chain (``"fore leg"``, ``"hinder leg"``, ``"arm"``).
        distance_m: distance between the chain's ends that was asked for.
        reach_m: the interval of distances the chain can span, ``(min, max)``.
    """

    def __init__(self, chain: str, distance_m: float, reach_m: tuple[float, float]) -> None:
        self.chain = chain
        self.distance_m = distance_m
        self.reach_m = reach_m
        super().__init__(
            f"unreachable pose: the {chain} would need to span {distance_m:.4f} m, "
            f"but it reaches only {reach_m[0]:.4f}..{reach_m[1]:.4f} m"
        )


class HalError(RobotRuntimeError):
    """Raised by a hardware-abstraction-layer device (real driver or simulated device).

    Attributes:
        device: the device or port, e.g. ``"servo bus /dev/ttyUSB0"`` or ``"F/T sensor"``.
        message: what happened, without the device (``str()`` is ``"device: message"``).
    """

    def __init__(self, device: str, message: str) -> None:
        self.device = device
        self.message = message
        super().__init__(f"{device}: {message}")


class LifecycleError(HalError):
    """A call not allowed in the device's lifecycle state (e.g. ``write`` while inactive)."""


class CommunicationError(HalError):
    """The link to a device failed: timeout, corrupted reply, port gone."""


class DeviceFaultError(HalError):
    """A device reports a hardware fault (overheat, overload, ...).

    Attributes:
        joint: the joint concerned, if any.
    """

    def __init__(self, device: str, message: str, joint: str | None = None) -> None:
        self.joint = joint
        super().__init__(device, message)


class SafetyError(RobotRuntimeError):
    """The safety stage refused a command or the robot left its safe envelope (e.g. a fall)."""


class LinkError(RobotRuntimeError):
    """The zenoh link between body, brain and dashboard failed: an endpoint that cannot be
    reached or bound, a bad zenoh config, no body on the asked prefix, a peer that went away.

    Attributes:
        what: the endpoint, key or peer concerned.
    """

    def __init__(self, what: str, message: str) -> None:
        self.what = what
        super().__init__(f"{what}: {message}")


class MessageError(RobotRuntimeError):
    """A message on the link could not be decoded (size, magic, schema, version, a value out
    of range); it is counted and dropped, never applied."""


class RecordingError(RobotRuntimeError):
    """A recording file (``docs/recording.md``) cannot be read or written: missing, foreign,
    a truncated or corrupt header, a format version this build does not read, or a header
    that does not describe a run replay can rebuild.

    Attributes:
        path: the file concerned.
        reason: what is wrong, in words.
    """

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")
