"""MIT-protocol CAN actuators emulated on a python-can channel, moved by a :class:`SimWorld`.

:class:`MitCanEmulator` answers as a bus of MIT ("mini-cheetah") actuators would (protocols
README, section 2.2): a thread receives every frame on its own python-can bus object, and the
actuator addressed by the frame's arbitration id replies with its state, packed *before* the
frame is applied, on ``reply_can_id`` (default 0x000) with its id in byte 0; 6- or 8-byte
replies (``reply_dlc``; the 8-byte one adds the temperature in °C and an error code).

This module never imports ``drivers``: it packs and unpacks frames with its own code
(:func:`encode_reply`, :func:`decode_command`, :func:`encode_command`), firmware-exact in
float32 (``numpy.float32``), so golden payloads pin it and the driver independently.

Physics.  Each actuator is a one-joint :class:`~sim_backend.devices.SimServoBus` on the world
(its thermal model, latches and torque switching).  *Enter motor mode* switches its torque on
(holding the present position), *exit motor mode* off.  An impedance command
``(p_des, v_des, Kp, Kd, τ_ff)`` is approximated with the position servo: ``p_des`` becomes the
servo's goal (clamped to the joint's limits and rate-limited by the sim servo, as real servos
are), while ``v_des``, ``Kp``, ``Kd`` and ``τ_ff`` are decoded, checked and recorded
(:meth:`MitCanEmulator.last_command`) but the MuJoCo position actuator's own gains act.  Commands
outside motor mode are answered and ignored, as the firmware does.  *Zero position* makes the
present position read 0 from then on (instantly; real firmware takes about a second).
Replies report the joint's position, velocity and actuator force (as torque) through an
optional mounting ``actuator = direction * joint + offset``.

Threading.  The emulator thread reads and writes MuJoCo state (``data.qpos``, ``data.ctrl``,
the actuator gains) while the caller's thread may step the physics: both must hold
:attr:`MitCanEmulator.lock` (an ``RLock`` the emulator owns) while touching the world, e.g.
``with emu.lock: world.step(10)`` or :meth:`MitCanEmulator.step`.  Fault injection methods take
the lock themselves.

Wire time.  With ``bitrate`` set, every frame occupies a simulated wire for its worst-case
length (bit stuffing included, :func:`can_frame_bits`): a reply is sent when the wire clock
says the command and the reply have both been transmitted, so a cycle can never beat the
bus.  Without it, replies go out as fast as the host can read them.

Faults (:meth:`MitCanEmulator.set_fault_rates` draws from the seeded ``rng``; the others are
deterministic): corrupted replies (wrong length, an id not on the bus, an unknown error code;
bit errors inside the value fields are not emulated: on a real bus CAN's CRC discards such a
frame, which looks like a drop), dropped replies, late replies (per actuator or at a rate), a
missing actuator, an overheating or overloaded actuator that latches (error code 1 or 2,
torque off until :meth:`MitCanEmulator.reboot`), and the bus gone (nobody answers).
"""

from __future__ import annotations

import argparse
import heapq
import math
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import can
import mujoco
import numpy as np

from robot_runtime.description import RobotDescription
from robot_runtime.errors import DeviceFaultError, HalError
from robot_runtime.hal import FloatArray, Lifecycle
from sim_backend.devices import ERROR_OVERHEATING, ERROR_OVERLOAD, SimServoBus, SimServoParams
from sim_backend.world import SimWorld

_F32 = np.float32


@dataclass(frozen=True, slots=True)
class ActuatorRanges:
    """The firmware's ranges of one emulated actuator: position ±p_max (rad), velocity
    ±v_max (rad/s), Kp 0..kp_max (N·m/rad), Kd 0..kd_max (N·m·s/rad), torque ±t_max (N·m)."""

    p_max: float
    v_max: float
    kp_max: float
    kd_max: float
    t_max: float

    def __post_init__(self) -> None:
        for name in ("p_max", "v_max", "kp_max", "kd_max", "t_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"actuator range {name} must be finite and > 0, got {value}")


#: CubeMars AK80-9 as TMotorCANControl configures it (the README's worked example).
AK80_9: Final = ActuatorRanges(12.5, 50.0, 500.0, 5.0, 18.0)

#: Error codes of the 8-byte reply.
ERR_NONE: Final = 0
ERR_OVER_TEMPERATURE: Final = 1
ERR_OVER_CURRENT: Final = 2
KNOWN_ERROR_CODES: Final = frozenset(range(7))

_ENTER: Final = 0xFC
_EXIT: Final = 0xFD
_ZERO: Final = 0xFE
_ALL_ONES_56: Final = (1 << 56) - 1
#: How long a received frame may have waited in the queue and still count from its stamp.
_MAX_QUEUED_S: Final = 0.05


# ---------------------------------------------------------------------- packing (firmware math)


def to_code(x: float, lo: float, hi: float, bits: int) -> int:
    """The firmware's ``float_to_uint`` in float32 (``x`` clamped to ``[lo, hi]`` first)."""
    xs = _F32(min(max(x, lo), hi))
    scaled = (xs - _F32(lo)) * _F32((1 << bits) - 1) / (_F32(hi) - _F32(lo))
    return min(int(scaled), (1 << bits) - 1)


def from_code(code: int, lo: float, hi: float, bits: int) -> float:
    """The firmware's ``uint_to_float`` in float32."""
    return float(_F32(code) * (_F32(hi) - _F32(lo)) / _F32((1 << bits) - 1) + _F32(lo))


def encode_reply(
    motor_id: int,
    position: float,
    velocity: float,
    torque: float,
    ranges: ActuatorRanges,
    *,
    temperature_c: float | None = None,
    error_code: int = ERR_NONE,
) -> bytes:
    """A reply payload: 6 bytes, or 8 with the temperature byte (°C, clamped 0..255) and the
    error code."""
    p = to_code(position, -ranges.p_max, ranges.p_max, 16)
    v = to_code(velocity, -ranges.v_max, ranges.v_max, 12)
    t = to_code(torque, -ranges.t_max, ranges.t_max, 12)
    word = (motor_id & 0xFF) << 40 | p << 24 | v << 12 | t
    if temperature_c is None:
        return word.to_bytes(6, "big")
    temp = 0 if math.isnan(temperature_c) else min(max(round(temperature_c), 0), 255)
    return (word << 16 | temp << 8 | (error_code & 0xFF)).to_bytes(8, "big")


def encode_command(
    p: float, v: float, kp: float, kd: float, t: float, ranges: ActuatorRanges
) -> bytes:
    """A host's impedance command payload (a tool for tests: the emulator never sends one)."""
    word = (
        min(to_code(p, -ranges.p_max, ranges.p_max, 16), 0xFFFD) << 48
        | to_code(v, -ranges.v_max, ranges.v_max, 12) << 36
        | to_code(kp, 0.0, ranges.kp_max, 12) << 24
        | to_code(kd, 0.0, ranges.kd_max, 12) << 12
        | to_code(t, -ranges.t_max, ranges.t_max, 12)
    )
    return word.to_bytes(8, "big")


class CommandFrameError(ValueError):
    """A frame the emulated actuator refuses (it does not answer it)."""


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """A decoded host frame: ``kind`` is ``"enter"``, ``"exit"``, ``"zero"`` or ``"command"``;
    the values (actuator frame, SI) and the raw position code are those of a command, NaN/-1
    for a special frame."""

    kind: str
    p: float = math.nan
    v: float = math.nan
    kp: float = math.nan
    kd: float = math.nan
    t: float = math.nan
    p_code: int = -1


_SPECIALS: Final = {
    _ENTER: ActuatorCommand("enter"),
    _EXIT: ActuatorCommand("exit"),
    _ZERO: ActuatorCommand("zero"),
}


def decode_command(data: bytes, ranges: ActuatorRanges) -> ActuatorCommand:
    """Decode the 8 data bytes of a host frame.

    Raises:
        CommandFrameError: not 8 bytes, or a position code of 0xFFFE/0xFFFF outside the
            special frames (reserved: no host that clamps as the protocol asks sends it).
    """
    if len(data) != 8:
        raise CommandFrameError(f"host frames have 8 data bytes, got {len(data)}")
    word = int.from_bytes(data, "big")
    if word >> 8 == _ALL_ONES_56 and data[7] in _SPECIALS:
        return _SPECIALS[data[7]]
    p_code = word >> 48
    if p_code > 0xFFFD:
        raise CommandFrameError(f"reserved position code 0x{p_code:04X}")
    r = ranges
    return ActuatorCommand(
        "command",
        from_code(p_code, -r.p_max, r.p_max, 16),
        from_code(word >> 36 & 0xFFF, -r.v_max, r.v_max, 12),
        from_code(word >> 24 & 0xFFF, 0.0, r.kp_max, 12),
        from_code(word >> 12 & 0xFFF, 0.0, r.kd_max, 12),
        from_code(word & 0xFFF, -r.t_max, r.t_max, 12),
        p_code,
    )


def can_frame_bits(data_bytes: int, *, worst_case: bool = True) -> int:
    """Bits a classical CAN data frame with an 11-bit id occupies on the wire, the 3-bit
    interframe space included: ``8n + 47``, plus ``(34 + 8n - 1) // 4`` stuff bits in the
    worst case (README section 5: 8 bytes 111/135, 6 bytes 95/115)."""
    bits = 8 * data_bytes + 47
    if worst_case:
        bits += (34 + 8 * data_bytes - 1) // 4
    return bits


# ---------------------------------------------------------------------- the emulator


@dataclass(slots=True)
class EmulatorStats:
    """Counters since :meth:`MitCanEmulator.start` (read them under the lock).

    Attributes:
        received: frames addressed to an actuator of this bus.
        replies: replies sent (corrupted ones included).
        refused: frames refused (wrong length, reserved code, extended/remote/FD frames).
        foreign: frames for ids not on this bus (ignored).
        unanswered: frames to a missing actuator, or while the bus is gone.
        dropped: replies dropped by fault injection.
        corrupted: replies corrupted by fault injection.
        late: replies delayed by fault injection.
    """

    received: int = 0
    replies: int = 0
    refused: int = 0
    foreign: int = 0
    unanswered: int = 0
    dropped: int = 0
    corrupted: int = 0
    late: int = 0


@dataclass(slots=True)
class _Actuator:
    joint: str
    can_id: int
    ranges: ActuatorRanges
    servo: SimServoBus
    qadr: int
    dadr: int
    act: int
    direction: int
    offset: float
    zero_shift: float = 0.0
    motor_mode: bool = False
    missing: bool = False
    late_s: float = 0.0
    goal_rad: float = math.nan
    last: ActuatorCommand | None = None
    goal_buf: FloatArray = field(default_factory=lambda: np.zeros(1))


class MitCanEmulator:
    """A bus of emulated MIT actuators (see the module docstring).

    Args:
        world: the simulated world whose joints the actuators drive.
        description: the robot description (joints, limits, servo figures, servo ids).
        interface, channel: the python-can bus the emulator listens on (its own instance).
        can_ids: joint -> CAN id of the emulated actuators (default: every joint of the
            description with a ``servo_id``).
        ranges: the firmware ranges, one for all or per joint.
        reply_dlc: 6 (Katz firmware) or 8 (CubeMars: temperature and error code).
        reply_can_id: the arbitration id of the replies (the host's "master" id).
        bitrate: pace the replies at this bit rate (bit/s, worst-case stuffing); ``None``:
            no pacing.
        rng: seeded generator for the random faults (required by :meth:`set_fault_rates`).
        mounting: joint -> (direction, offset_rad): ``actuator = direction * joint + offset``.
        servo: servo figures of the sim servos (default from the description).
        overheat_c: temperature at which an actuator latches over-temperature.
        bus_options: extra keyword arguments of ``can.Bus``.

    Raises:
        ValueError: an unknown joint, a bad id, dlc or mounting.
    """

    def __init__(
        self,
        world: SimWorld,
        description: RobotDescription,
        *,
        interface: str = "virtual",
        channel: str = "mitcan0",
        can_ids: Mapping[str, int] | None = None,
        ranges: ActuatorRanges | Mapping[str, ActuatorRanges] = AK80_9,
        reply_dlc: int = 8,
        reply_can_id: int = 0,
        bitrate: int | None = None,
        rng: np.random.Generator | None = None,
        mounting: Mapping[str, tuple[int, float]] | None = None,
        servo: SimServoParams | None = None,
        overheat_c: float = 70.0,
        bus_options: Mapping[str, Any] | None = None,
    ) -> None:
        if reply_dlc not in (6, 8):
            raise ValueError(f"reply_dlc must be 6 or 8, got {reply_dlc}")
        if bitrate is not None and bitrate <= 0:
            raise ValueError(f"bitrate must be > 0 or None, got {bitrate}")
        if can_ids is None:
            can_ids = {j.name: j.servo_id for j in description.joints if j.servo_id is not None}
        by_name = {j.name: j for j in description.joints}
        self.world = world
        self.interface = interface
        self.channel = channel
        self.reply_dlc = reply_dlc
        self.reply_can_id = reply_can_id
        self.bitrate = bitrate
        self.lock = threading.RLock()
        self.stats = EmulatorStats()
        #: An unexpected exception that stopped the emulator thread (a bug), else ``None``.
        self.thread_error: BaseException | None = None
        self._rng = rng
        self._bus_options = dict(bus_options or {})
        self._actuators: list[_Actuator] = []
        self._by_id: dict[int, _Actuator] = {}
        self._by_joint: dict[str, _Actuator] = {}
        model = world.model
        for joint, can_id in can_ids.items():
            if joint not in by_name:
                raise ValueError(f"MIT emulator: no joint {joint!r} in {description.name}")
            if not 1 <= can_id <= 0xFF or can_id == reply_can_id or can_id in self._by_id:
                raise ValueError(f"MIT emulator: bad or duplicate CAN id {can_id} ({joint})")
            r = ranges if isinstance(ranges, ActuatorRanges) else ranges[joint]
            direction, offset = (mounting or {}).get(joint, (1, 0.0))
            if direction not in (1, -1) or not math.isfinite(offset):
                raise ValueError(f"MIT emulator: bad mounting of {joint}: {direction}, {offset}")
            sim = SimServoBus(
                world,
                description,
                (joint,),
                name=f"emulated MIT actuator 0x{can_id:02X} ({joint})",
                servo=servo,
                overheat_c=overheat_c,
            )
            a = _Actuator(
                joint,
                can_id,
                r,
                sim,
                int(model.jnt_qposadr[world.id_of(mujoco.mjtObj.mjOBJ_JOINT, joint)]),
                int(model.jnt_dofadr[world.id_of(mujoco.mjtObj.mjOBJ_JOINT, joint)]),
                world.id_of(mujoco.mjtObj.mjOBJ_ACTUATOR, joint),
                direction,
                float(offset),
            )
            self._actuators.append(a)
            self._by_id[can_id] = a
            self._by_joint[joint] = a
        if not self._actuators:
            raise ValueError("MIT emulator: no actuator")
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._physics: threading.Thread | None = None
        self._running = threading.Event()
        self._gone = False
        self._pending: list[tuple[float, int, can.Message]] = []
        self._seq = 0
        self._wire_free = 0.0
        self._drop_next = 0
        self._corrupt_rate = 0.0
        self._drop_rate = 0.0
        self._late_rate = 0.0
        self._late_s = 0.02
        self._foreign_ids = np.array(
            [i for i in range(256) if i not in self._by_id], dtype=np.int64
        )

    # ------------------------------------------------------------------ lifecycle

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The emulated actuators' joints."""
        return tuple(a.joint for a in self._actuators)

    @property
    def can_ids(self) -> dict[str, int]:
        """joint -> CAN id of the emulated actuators."""
        return {a.joint: a.can_id for a in self._actuators}

    def start(self, *, realtime_physics: bool = False) -> MitCanEmulator:
        """Open the emulator's bus, switch every actuator's torque off and start answering.

        Args:
            realtime_physics: also step the world in a thread so that simulated time follows
                the wall clock (for a separate host process); otherwise the caller steps it.

        Raises:
            RuntimeError: already started.
            can.CanError, OSError: the python-can bus cannot be opened.
        """
        if self._thread is not None:
            raise RuntimeError("MIT emulator already started")
        with self.lock:
            for a in self._actuators:
                if a.servo.state is not Lifecycle.UNCONFIGURED:
                    a.servo.close()
                a.servo.configure()
                a.motor_mode = False
        self._bus = can.Bus(interface=self.interface, channel=self.channel, **self._bus_options)
        self._gone = False
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="mitcan-emulator", daemon=True)
        self._thread.start()
        if realtime_physics:
            self._physics = threading.Thread(
                target=self._run_physics, name="mitcan-physics", daemon=True
            )
            self._physics.start()
        return self

    def stop(self) -> None:
        """Stop answering, release the bus and switch every actuator's torque off.
        Idempotent."""
        self._running.clear()
        for t in (self._thread, self._physics):
            if t is not None:
                t.join(timeout=2.0)
        self._thread = self._physics = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        with self.lock:
            for a in self._actuators:
                a.servo.close()
                a.motor_mode = False

    def __enter__(self) -> MitCanEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def step(self, n_substeps: int = 1) -> None:
        """Advance the physics under :attr:`lock`."""
        with self.lock:
            self.world.step(n_substeps)

    # ------------------------------------------------------------------ observation

    def motor_mode(self, joint: str) -> bool:
        """Whether the joint's actuator is in motor mode (torque on)."""
        with self.lock:
            return self._get(joint).motor_mode

    def all_torque_on(self) -> bool:
        """Whether every actuator still on the bus is in motor mode (at least one is): the
        moment a host has enabled the whole robot (:class:`sim_backend.emulated.EmulatedRobot`)."""
        with self.lock:
            live = [a for a in self._actuators if not a.missing] if not self._gone else []
            return bool(live) and all(a.motor_mode for a in live)

    def received_goals_rad(self, joints: Sequence[str] | None = None) -> FloatArray:
        """The last position goal each actuator received, in joint radians (through the
        mounting and zero); NaN for one that never received a command."""
        names = self.joint_names if joints is None else joints
        with self.lock:
            return np.array([self._get(j).goal_rad for j in names])

    def last_command(self, joint: str) -> ActuatorCommand | None:
        """The last impedance command the joint's actuator decoded (actuator frame)."""
        with self.lock:
            return self._get(joint).last

    def temperature_c(self, joint: str) -> float:
        """The joint's modelled temperature (°C)."""
        with self.lock:
            return float(self._get(joint).servo.temperatures_c[0])

    def set_temperature(self, joint: str, temperature_c: float) -> None:
        """Set the joint's modelled temperature (°C); the actuator latches over-temperature
        at its next frame if this is at or above its threshold."""
        with self.lock:
            self._get(joint).servo.set_temperature(joint, temperature_c)

    # ------------------------------------------------------------------ faults

    def set_fault_rates(
        self,
        *,
        corrupt: float = 0.0,
        drop: float = 0.0,
        late: float = 0.0,
        late_s: float = 0.02,
    ) -> None:
        """Corrupt, drop or delay (by ``late_s``) each reply with these probabilities.

        Raises:
            ValueError: a rate outside [0, 1], their sum above 1, or no ``rng``.
        """
        rates = (corrupt, drop, late)
        if not all(0.0 <= r <= 1.0 for r in rates) or sum(rates) > 1.0 or late_s < 0.0:
            raise ValueError(f"fault rates must be in [0, 1] and sum to <= 1, got {rates}")
        if any(rates) and self._rng is None:
            raise ValueError("random faults need a seeded numpy Generator (rng)")
        with self.lock:
            self._corrupt_rate, self._drop_rate, self._late_rate = rates
            self._late_s = late_s

    def set_missing(self, joint: str, missing: bool = True) -> None:
        """Make the joint's actuator silent (unplugged), or bring it back."""
        with self.lock:
            self._get(joint).missing = missing

    def set_late(self, joint: str, delay_s: float) -> None:
        """Delay every reply of the joint's actuator by ``delay_s`` (0: on time)."""
        if not (math.isfinite(delay_s) and delay_s >= 0.0):
            raise ValueError(f"delay must be >= 0 s, got {delay_s}")
        with self.lock:
            self._get(joint).late_s = delay_s

    def drop_next_replies(self, count: int) -> None:
        """Drop the next ``count`` replies, whichever actuator sends them."""
        with self.lock:
            self._drop_next = count

    def inject_overheat(self, joint: str) -> None:
        """Heat the joint past the over-temperature threshold: the actuator latches error
        code 1 at its next frame, its torque goes off and stays off until :meth:`reboot`."""
        with self.lock:
            self._get(joint).servo.inject_overheat(joint)

    def inject_overload(self, joint: str) -> None:
        """Latch over-current (error code 2) on the joint now; torque off until reboot."""
        with self.lock:
            a = self._get(joint)
            a.servo.inject_error(joint, ERROR_OVERLOAD)
            a.motor_mode = False

    def reboot(self, joint: str) -> None:
        """Power-cycle the joint's actuator: cooled to ambient, latches cleared, out of motor
        mode, zero kept."""
        with self.lock:
            a = self._get(joint)
            s = a.servo
            if s.state is Lifecycle.ACTIVE:
                s.deactivate()
            s.set_temperature(joint, s.servo.ambient_c)
            s.reboot(joint)
            if s.state is Lifecycle.FAULT:
                s.recover()
            a.motor_mode = False

    def bus_gone(self) -> None:
        """The bus disappears: from now on no actuator answers anything (until restart)."""
        with self.lock:
            self._gone = True
            self._pending.clear()

    # ------------------------------------------------------------------ internals

    def _get(self, joint: str) -> _Actuator:
        try:
            return self._by_joint[joint]
        except KeyError:
            known = ", ".join(self._by_joint)
            raise ValueError(
                f"MIT emulator: no actuator on joint {joint!r}; known: {known}"
            ) from None

    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        try:
            pending = self._pending
            while self._running.is_set():
                now = time.monotonic()
                due: list[can.Message] = []
                with self.lock:
                    while pending and pending[0][0] <= now:
                        due.append(heapq.heappop(pending)[2])
                    timeout = min(pending[0][0] - now, 0.05) if pending else 0.05
                for reply in due:
                    bus.send(reply)
                msg = bus.recv(max(timeout, 0.0))
                if msg is not None:
                    with self.lock:
                        self._handle(msg)
        except Exception as exc:  # a bug: keep it for the tests, stop answering
            self.thread_error = exc

    def _run_physics(self) -> None:
        dt = self.world.timestep_s
        t0 = time.monotonic()
        with self.lock:
            sim0 = self.world.time_s
        while self._running.is_set():
            with self.lock:
                behind = int((time.monotonic() - t0 - (self.world.time_s - sim0)) / dt)
                if behind > 0:
                    self.world.step(min(behind, 50))
            time.sleep(0.002)

    def _handle(self, msg: can.Message) -> None:
        """One received frame (called with the lock held)."""
        arrival = time.monotonic()
        if msg.timestamp > 0.0:
            # The frame went on the wire when the host sent it (python-can stamps it then),
            # not when this thread got round to it: a cycle's wire time starts there.
            arrival -= min(max(time.time() - msg.timestamp, 0.0), _MAX_QUEUED_S)
        stats = self.stats
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
            stats.refused += 1
            return
        a = self._by_id.get(msg.arbitration_id)
        if a is None:
            stats.foreign += 1
            return
        stats.received += 1
        if self._gone or a.missing:
            stats.unanswered += 1
            return
        try:
            cmd = decode_command(bytes(msg.data), a.ranges)
        except CommandFrameError:
            stats.refused += 1
            return
        data = self._state_reply(a)
        self._apply(a, cmd)
        self._schedule(a, data, arrival)

    def _state_reply(self, a: _Actuator) -> bytes:
        """The actuator's state, packed (before the new frame is applied)."""
        s = a.servo
        if s.state in (Lifecycle.INACTIVE, Lifecycle.ACTIVE):
            try:
                s.read()  # advances the thermal model; latches new errors
            except DeviceFaultError:
                a.motor_mode = False  # latched: the sim servo switched the torque off
        d = self.world.data
        latched = int(s.latched_flags[0])
        error = ERR_NONE
        if latched & ERROR_OVERHEATING:
            error = ERR_OVER_TEMPERATURE
        elif latched & ERROR_OVERLOAD:
            error = ERR_OVER_CURRENT
        position = a.direction * float(d.qpos[a.qadr]) + a.offset - a.zero_shift
        return encode_reply(
            a.can_id,
            position,
            a.direction * float(d.qvel[a.dadr]),
            a.direction * float(d.actuator_force[a.act]),
            a.ranges,
            temperature_c=float(s.temperatures_c[0]) if self.reply_dlc == 8 else None,
            error_code=error,
        )

    def _apply(self, a: _Actuator, cmd: ActuatorCommand) -> None:
        s = a.servo
        try:
            if cmd.kind == "command":
                a.last = cmd
                a.goal_rad = a.direction * (cmd.p + a.zero_shift - a.offset)
                if a.motor_mode and s.state is Lifecycle.ACTIVE:
                    a.goal_buf[0] = a.goal_rad
                    s.write(a.goal_buf)
            elif cmd.kind == "enter":
                if s.state is Lifecycle.FAULT:
                    s.recover()  # refuses while latched
                if s.state is Lifecycle.INACTIVE:
                    s.activate()
                a.motor_mode = s.state is Lifecycle.ACTIVE
            elif cmd.kind == "exit":
                if s.state in (Lifecycle.ACTIVE, Lifecycle.FAULT):
                    s.deactivate()
                a.motor_mode = False
            else:  # zero: the present position reads 0 from now on
                a.zero_shift = a.direction * float(self.world.data.qpos[a.qadr]) + a.offset
        except HalError:
            a.motor_mode = False  # a latch (DeviceFaultError): torque is off, code in replies

    def _schedule(self, a: _Actuator, data: bytes, arrival: float) -> None:
        due = arrival
        rate = self.bitrate
        if rate is not None:
            # The command occupied the wire, then the reply will: a cycle never beats the bus.
            self._wire_free = max(self._wire_free, arrival) + can_frame_bits(8) / rate
            due = self._wire_free
        if self._drop_next > 0:
            self._drop_next -= 1
            self.stats.dropped += 1
            return
        delay = a.late_s
        rng = self._rng
        if rng is not None and (self._corrupt_rate or self._drop_rate or self._late_rate):
            u = float(rng.random())
            if u < self._drop_rate:
                self.stats.dropped += 1
                return
            u -= self._drop_rate
            if u < self._corrupt_rate:
                data = self._corrupt(data, rng)
                self.stats.corrupted += 1
            elif u - self._corrupt_rate < self._late_rate:
                delay += self._late_s
                self.stats.late += 1
        if rate is not None:
            due += can_frame_bits(len(data)) / rate
            self._wire_free = due
        msg = can.Message(arbitration_id=self.reply_can_id, data=data, is_extended_id=False)
        self._seq += 1
        heapq.heappush(self._pending, (due + delay, self._seq, msg))
        self.stats.replies += 1

    def _corrupt(self, data: bytes, rng: np.random.Generator) -> bytes:
        """A corruption the host must detect: a wrong length, an id not on the bus, or an
        unknown error code."""
        mode = int(rng.integers(3))
        if mode == 2 and len(data) == 8:
            return data[:7] + bytes((int(rng.integers(7, 256)),))
        if mode == 1:
            return bytes((int(rng.choice(self._foreign_ids)),)) + data[1:]
        lengths = [n for n in range(8) if n != len(data) and n not in (6, 8)]
        n = int(rng.choice(lengths))
        return (data + bytes(8))[:n]


# ---------------------------------------------------------------------- a separate process


def main(argv: Sequence[str] | None = None) -> int:
    """Serve emulated MIT actuators behind an SLCAN pty until stdin closes.

    Prints the pty's path on the first line of stdout (give it to the host's ``slcan``
    interface), steps the physics in real time, and stops at end of input or Ctrl-C::

        python -m sim_backend.emulators.mitcan --robot small14 --bitrate 1000000
    """
    from robot_runtime.description import load_description
    from sim_backend.emulators.slcan import SlcanEndpoint
    from sim_backend.mjcf import build_model

    parser = argparse.ArgumentParser(
        description=main.__doc__.splitlines()[0] if main.__doc__ else ""
    )
    parser.add_argument("--robot", default="small14")
    parser.add_argument("--keyframe", default="home")
    parser.add_argument("--bitrate", type=int, default=0, help="pace at this bit/s (0: off)")
    parser.add_argument("--reply-dlc", type=int, default=8, choices=(6, 8))
    parser.add_argument("--corrupt", type=float, default=0.0, help="corrupted reply rate")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    description = load_description(args.robot)
    world = SimWorld(build_model(description), keyframe=args.keyframe)
    channel = f"mitcan-slcan-{id(world)}"
    emulator = MitCanEmulator(
        world,
        description,
        channel=channel,
        reply_dlc=args.reply_dlc,
        bitrate=args.bitrate or None,
        rng=np.random.default_rng(args.seed),
    )
    emulator.set_fault_rates(corrupt=args.corrupt)
    emulator.start(realtime_physics=True)
    endpoint = SlcanEndpoint("virtual", channel).start()
    try:
        print(endpoint.path, flush=True)
        try:
            while sys.stdin.readline():
                pass
        except KeyboardInterrupt:
            pass
    finally:
        endpoint.close()
        emulator.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
