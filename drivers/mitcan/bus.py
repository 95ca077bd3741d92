"""HAL servo bus over MIT-protocol CAN actuators, on any python-can interface.

:class:`MitCanBus` implements :class:`~robot_runtime.hal.ServoBus` (the position-goal HAL) with
the MIT impedance command: each joint's goal becomes ``p_des`` (actuator frame through the
calibration), sent with the actuator's configured ``kp``/``kd`` and zero ``v_des``/``τ_ff``.

Transactions.  Every operation sends one frame per actuator and collects one reply per
actuator, matched by the id in byte 0 (never by arbitration id).  Replies still missing after
``reply_timeout_ms`` are asked for again by re-sending their frames, at most ``retries``
times; then :class:`~robot_runtime.errors.CommunicationError` names the channel, the CAN ids
and the joints that stayed silent.  The timeout is the actuators' time, not the host's: at
the deadline the replies already received are taken first, however late this thread looks;
then a wait this thread looks at more than :data:`HOST_STALL_S` past its deadline (the host
descheduled it) waits one more ``reply_timeout_ms`` before anything is resent.  Frames that
are not valid replies (wrong length, unknown id, unknown error code, extended/remote/error
frames) are discarded and counted
(:attr:`MitCanBus.stats`): a corrupted reply costs a retry, never a wrong value.  Replies left
over from an earlier transaction are discarded before the next one starts.

Lifecycle on the wire:

* ``configure``: open the interface, send *exit motor mode* to every actuator (torque off;
  the firmware answers every frame with its state): every actuator must answer.
* ``activate``: *enter motor mode*, then a first command whose position is the one each
  actuator just reported (its raw code: no jump, not even one LSB).
* ``write``: one impedance command per actuator; returns the goals as sent (after clamping to
  the calibration range and the 16-bit quantisation, mapped back to joint radians).
* ``read``: the replies of the last transaction if they are unread and younger than
  ``max_reply_age_ms``; otherwise a poll (the last commands again while ACTIVE, *exit motor
  mode* while INACTIVE).  MIT replies carry the state *before* the frame was applied.
* ``deactivate``: *exit motor mode*.  ``close``: exit motor mode if it may be on, then release
  the interface.

Readings: position, velocity and torque (as ``effort_nm``) in joint units through the
calibration; ``temperature_c`` from 8-byte replies (NaN with 6-byte ones); ``voltage_v`` is
never reported (NaN); ``load_ratio = |torque| / t_max_nm``; ``error_flags`` holds the reply's
error code as the actuator reports it (:data:`~drivers.mitcan.codec.ERROR_CODES`, 0: none).
A non-zero error code raises :class:`~robot_runtime.errors.DeviceFaultError` naming the joint
(the bus enters FAULT, and :meth:`recover` refuses while the code persists).

Not real-time safe in the strict sense (python-can allocates a message per frame); one write
of 14 actuators costs well under a millisecond of CPU (``bench/bus_cycle_can.py``).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from calib.model import CalibrationError, JointCalibration, joint_to_servo, servo_to_joint
from drivers import HOST_STALL_S, port_error_words
from drivers.mitcan import codec
from drivers.mitcan.config import MitCanConfig, MitRanges
from robot_runtime.errors import CommunicationError, DeviceFaultError
from robot_runtime.hal import FloatArray, JointStates, Lifecycle, ServoBus

#: Exceptions of python-can and of the serial port under it that mean the interface failed.
_LINK_ERRORS = (can.CanError, OSError)


@dataclass(slots=True)
class MitCanStats:
    """Counters of one bus since it was made (for diagnostics; never reset by the bus).

    Attributes:
        frames_sent: frames put on the bus.
        replies: valid replies accepted.
        retries: batches of frames sent again because replies were missing.
        corrupted: received frames that failed to parse as replies (discarded).
        stale: replies left over from an earlier transaction (discarded).
        foreign: frames that are not replies (extended, remote, error frames, other ids).
        last_corrupted: why the last corrupted frame was refused.
        host_stalls: waits for replies that this thread checked more than
            :data:`HOST_STALL_S` past their deadline (the host descheduled it): each was
            given one more reply timeout before the actuators were called silent.
    """

    frames_sent: int = 0
    replies: int = 0
    retries: int = 0
    corrupted: int = 0
    stale: int = 0
    foreign: int = 0
    last_corrupted: str = ""
    host_stalls: int = 0


def _identity_calibration(joint: str, can_id: int, p_max: float) -> JointCalibration:
    return JointCalibration(joint, "mitcan", can_id, "MIT", 1, 0.0, -p_max, p_max)


class MitCanBus(ServoBus):
    """MIT CAN actuators as a HAL servo bus (see the module docstring).

    Args:
        config: interface, channel, actuators (joint order), timing.
        calibration: one :class:`~calib.model.JointCalibration` per joint (any order); its
            ``servo_id`` must equal the actuator's CAN id.  ``None``: actuator frame = joint
            frame (direction +1, zero offset 0, range = the actuator's position range).
        name: device name for messages (default ``"MIT CAN <interface>:<channel>"``).
        clock: time source of :attr:`JointStates.stamp_s` (s); timeouts always use
            :func:`time.monotonic`.

    Raises:
        CalibrationError: a joint without calibration, or a calibration whose ``servo_id``
            is not the actuator's CAN id.
    """

    def __init__(
        self,
        config: MitCanConfig,
        *,
        calibration: Sequence[JointCalibration] | None = None,
        name: str | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(name or f"MIT CAN {config.interface}:{config.channel}", config.joint_names)
        self.config = config
        self.stats = MitCanStats()
        self._clock = clock
        acts = config.actuators
        n = len(acts)
        self._ids = [a.can_id for a in acts]
        self._index = {a.can_id: i for i, a in enumerate(acts)}
        self._ranges = [a.ranges for a in acts]
        self._ranges_by_id = {a.can_id: a.ranges for a in acts}
        by_joint = {c.joint: c for c in calibration} if calibration is not None else None
        self._cal: list[JointCalibration] = []
        for a in acts:
            if by_joint is None:
                self._cal.append(_identity_calibration(a.joint, a.can_id, a.ranges.p_max_rad))
                continue
            cal = by_joint.get(a.joint)
            if cal is None:
                raise CalibrationError(f"{self.name}: no calibration for joint {a.joint}")
            if cal.servo_id != a.can_id:
                raise CalibrationError(
                    f"{self.name}: joint {a.joint} is CAN id {a.can_id} but its calibration "
                    f"says servo id {cal.servo_id}"
                )
            self._cal.append(cal)
        # Goals are clamped to the calibration range and to what the actuator can encode.
        self._lower = np.zeros(n)
        self._upper = np.zeros(n)
        for i, (a, cal) in enumerate(zip(acts, self._cal, strict=True)):
            lsb = codec.position_lsb_rad(a.ranges)
            ends = sorted(
                servo_to_joint(cal, s) for s in (-a.ranges.p_max_rad, a.ranges.p_max_rad - 2 * lsb)
            )
            self._lower[i] = max(cal.lower_rad, ends[0])
            self._upper[i] = min(cal.upper_rad, ends[1])
        # Constant fields of every command: kp, kd from the config, v_des = τ_ff = 0.
        self._const_codes = [
            codec.command_codes(codec.MitCommand(0.0, 0.0, a.kp, a.kd, 0.0), a.ranges)[1:]
            for a in acts
        ]
        self._exit = [codec.EXIT_MOTOR_MODE] * n
        self._enter = [codec.ENTER_MOTOR_MODE] * n
        self._hold: list[bytes] = list(self._exit)
        self._pos_code = [0] * n
        self._pos = np.full(n, math.nan)
        self._vel = np.full(n, math.nan)
        self._torque = np.full(n, math.nan)
        self._temp = np.full(n, math.nan)
        self._code = np.zeros(n, dtype=np.uint32)
        self._t_max = np.array([a.ranges.t_max_nm for a in acts])
        self._sent_buf = np.zeros(n)
        self._answered = [False] * n
        self._reply_bytes = codec.COMMAND_LENGTH  # of the last valid reply (8 before any)
        self._t_reply = math.nan  # on the loop's clock (the stamp)
        self._t_reply_mono = math.nan  # on time.monotonic (the age of the replies)
        self._unread = False
        self._motor_mode = False  # True from an enter frame until an exit is confirmed by all
        self._bus: can.BusABC | None = None

    # ------------------------------------------------------------------ beyond the HAL

    @property
    def can_ids(self) -> tuple[int, ...]:
        """The CAN id of each joint, in the bus's joint order."""
        return tuple(self._ids)

    def cycle_wire_s(self) -> float:
        """Wire time (s) of one cycle of the control loop at the configured bit rate, the
        limit of the cycle rate: ``read`` puts nothing on the bus (it hands back the replies
        of the last write) and ``write`` is one transaction, an 8-byte command to each
        actuator and its reply (of the size the actuators last answered with; 8 bytes
        before any reply), worst-case bit stuffing (:func:`codec.transaction_wire_s`).
        NaN when no bit rate is configured (the adapter keeps its own, unknown here)."""
        bitrate = self.config.bitrate
        if not bitrate:
            return math.nan
        return codec.transaction_wire_s(len(self._ids), bitrate, self._reply_bytes)

    def read_wire_s(self) -> float:
        """Wire time (s) of a ``read`` that has no fresh replies to hand back (torque off,
        as in ``robot-runtime bus-doctor``): it polls, one transaction, the same wire time
        as :meth:`cycle_wire_s`."""
        return self.cycle_wire_s()

    def describe(self, index: int) -> str:
        """``"CAN id 0x03 (joint J3)"`` for the actuator at ``index``."""
        return f"CAN id 0x{self._ids[index]:02X} (joint {self.joint_names[index]})"

    def set_zero(self) -> None:
        """Send *set the present position as zero* to every actuator (INACTIVE only).

        The firmware takes about a second to store it (unverified); read again after.

        Raises:
            LifecycleError: not INACTIVE.
            CommunicationError: an actuator did not answer (the bus enters FAULT).
        """
        self._require(Lifecycle.INACTIVE, action="set the zero position")
        try:
            self._transact([codec.ZERO_POSITION] * len(self._ids), "set zero")
        except CommunicationError as exc:
            raise self._fail(exc) from exc

    # ------------------------------------------------------------------ hooks

    def _configure(self) -> None:
        self._open()
        self._exit_motor_mode("configure (exit motor mode)")

    def _recover(self) -> None:
        if self._bus is None:
            self._open()  # the fault came from opening the interface: try again
        self._exit_motor_mode("recover (exit motor mode)")
        self._check_errors("recover")

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is None:
            return
        error: CommunicationError | None = None
        if self._motor_mode:
            self._bus = bus
            try:
                self._exit_motor_mode("close (exit motor mode)", retries=0)
            except CommunicationError as exc:
                error = exc
            self._bus = None
            self._motor_mode = False
        try:
            bus.shutdown()
        except (*_LINK_ERRORS, ValueError):
            pass  # the interface is gone already; nothing is left to release
        self._unread = False
        self._hold = list(self._exit)
        if error is not None:
            reason = str(error).removeprefix(f"{self.name}: ")
            raise CommunicationError(
                self.name, f"closed, but torque-off was not confirmed: {reason}"
            ) from error

    def _activate(self) -> None:
        self._motor_mode = True
        try:
            self._transact(self._enter, "activate (enter motor mode)")
            self._check_errors("activate")
            hold = [
                codec.pack_command_codes(min(p, codec.P_CODE_MAX), *c)
                for p, c in zip(self._pos_code, self._const_codes, strict=True)
            ]
            self._transact(hold, "activate (hold the present position)")
            self._check_errors("activate")
        except (CommunicationError, DeviceFaultError):
            self._exit_quietly()
            raise
        self._hold = hold

    def _deactivate(self) -> None:
        self._hold = list(self._exit)
        self._exit_motor_mode("deactivate (exit motor mode)")

    def _read(self, out: JointStates) -> None:
        age_s = time.monotonic() - self._t_reply_mono
        if not self._unread or not age_s <= self.config.max_reply_age_ms * 1e-3:
            self._transact(self._hold, "read")
        self._unread = False
        out.position_rad[:] = self._pos
        out.velocity_radps[:] = self._vel
        out.effort_nm[:] = self._torque
        out.temperature_c[:] = self._temp
        np.abs(self._torque, out=out.load_ratio)
        out.load_ratio /= self._t_max
        out.error_flags[:] = self._code
        out.stamp_s = self._t_reply
        self._check_errors("read")

    def _write(self, goal_rad: FloatArray) -> FloatArray:
        sent = self._sent_buf
        self._hold = self._transact(self._commands(goal_rad, sent), "write")
        self._check_errors("write")
        return sent

    def _commands(self, goal_rad: FloatArray, sent: FloatArray) -> Iterator[bytes]:
        """The command of each actuator in turn (each goes on the bus as soon as it is
        packed); fills ``sent`` with the goals as they will be received."""
        for i, cal in enumerate(self._cal):
            r = self._ranges[i]
            g = min(max(float(goal_rad[i]), self._lower[i]), self._upper[i])
            p = codec.float_to_uint(joint_to_servo(cal, g), -r.p_max_rad, r.p_max_rad, 16)
            p = min(p, codec.P_CODE_MAX)
            sent[i] = servo_to_joint(
                cal, codec.uint_to_float(p, -r.p_max_rad, r.p_max_rad, codec.P_BITS)
            )
            yield codec.pack_command_codes(p, *self._const_codes[i])

    # ------------------------------------------------------------------ internals

    def _open(self) -> None:
        cfg = self.config
        kwargs: dict[str, Any] = dict(cfg.options)
        if cfg.bitrate is not None:
            kwargs["bitrate"] = cfg.bitrate
        try:
            self._bus = can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
        except can.CanInterfaceNotImplementedError as exc:
            if cfg.interface not in can.VALID_INTERFACES:
                known = ", ".join(sorted(can.VALID_INTERFACES))
                reason = f"unknown CAN interface {cfg.interface!r}; known: {known}"
            else:
                reason = f"CAN interface {cfg.interface!r} is not usable here: {exc}"
            raise CommunicationError(self.name, reason) from exc
        except (*_LINK_ERRORS, ValueError, TypeError) as exc:
            raise CommunicationError(
                self.name,
                f"cannot open channel {cfg.channel!r} of CAN interface {cfg.interface!r}: "
                + port_error_words(exc),
            ) from exc

    def _exit_motor_mode(self, what: str, *, retries: int | None = None) -> None:
        self._transact(self._exit, what, retries=retries)
        self._motor_mode = False

    def _exit_quietly(self) -> None:
        """Best effort torque-off after a failed activation (the first error is the one kept)."""
        self._hold = list(self._exit)
        # The caller raises the original error; close() tries the exit again.
        with contextlib.suppress(CommunicationError):
            self._exit_motor_mode("exit motor mode", retries=0)

    def _link_error(self, what: str, exc: BaseException) -> CommunicationError:
        cause = f" ({exc.__cause__})" if exc.__cause__ is not None else ""
        text = f"{what}: the CAN interface failed (bus gone?): {exc}{cause}"
        return CommunicationError(self.name, text)

    def _transact(
        self, frames: Iterable[bytes], what: str, *, retries: int | None = None
    ) -> list[bytes]:
        """Send the ``i``-th frame of ``frames`` to actuator ``i`` and collect a reply from
        each; returns the frames sent.

        Raises:
            CommunicationError: the interface failed, or some actuators never answered.
        """
        bus = self._bus
        if bus is None:
            raise CommunicationError(self.name, f"{what}: the CAN interface is not open")
        tries = 1 + (self.config.retries if retries is None else retries)
        timeout_s = self.config.reply_timeout_ms * 1e-3
        stats = self.stats
        corrupted_before = stats.corrupted
        answered = self._answered
        try:
            while (msg := bus.recv(0.0)) is not None:  # leftovers of an earlier transaction
                self._discard(msg)
        except ValueError:
            stats.corrupted += 1
        except _LINK_ERRORS as exc:
            raise self._link_error(what, exc) from exc
        for i in range(len(answered)):
            answered[i] = False
        pending = len(answered)
        sent: list[bytes] = []
        for attempt in range(tries):
            try:
                if attempt == 0:
                    for i, frame in enumerate(frames):
                        sent.append(frame)
                        self._send(bus, i, frame)
                else:
                    stats.retries += 1
                    for i, ok in enumerate(answered):
                        if not ok:
                            self._send(bus, i, sent[i])
            except _LINK_ERRORS as exc:
                raise self._link_error(what, exc) from exc
            deadline = time.monotonic() + timeout_s
            graced = drained = False
            while pending:
                now = time.monotonic()
                left = deadline - now
                if left <= 0.0:
                    if not drained:
                        # past the deadline: first take what is queued (waits of 0), for
                        # a reply that arrived answered in time, however late this looks
                        left = 0.0
                    elif graced or now - deadline <= HOST_STALL_S:
                        break
                    else:
                        # this thread ran far past its deadline: the host stalled it (the
                        # replies may still come behind the stall); one more wait, nothing
                        # resent
                        graced = True
                        stats.host_stalls += 1
                        deadline = now + timeout_s
                        left = timeout_s
                        drained = False
                try:
                    msg = bus.recv(left)
                except ValueError as exc:  # an adapter line that is not a frame
                    stats.corrupted += 1
                    stats.last_corrupted = str(exc)
                    continue
                except _LINK_ERRORS as exc:
                    raise self._link_error(what, exc) from exc
                if msg is None:
                    drained = left == 0.0  # past the deadline, nothing more was queued
                    continue
                i = self._accept(msg)
                if i >= 0 and not answered[i]:
                    answered[i] = True
                    pending -= 1
            if not pending:
                self._t_reply = self._clock()
                self._t_reply_mono = time.monotonic()
                self._unread = True
                return sent
        raise CommunicationError(self.name, self._silence(what, tries, corrupted_before))

    def _send(self, bus: can.BusABC, index: int, frame: bytes) -> None:
        bus.send(can.Message(arbitration_id=self._ids[index], data=frame, is_extended_id=False))
        self.stats.frames_sent += 1

    def _discard(self, msg: can.Message) -> None:
        """Count a frame left over from an earlier transaction (its state is not used)."""
        try:
            codec.parse_reply(bytes(msg.data), self._ranges_by_id)
        except codec.FrameError:
            self.stats.corrupted += 1
        else:
            self.stats.stale += 1

    def _accept(self, msg: can.Message) -> int:
        """Store a reply; its actuator's index, or -1 for a frame that is not a valid reply."""
        stats = self.stats
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
            stats.foreign += 1
            return -1
        reply_id = self.config.reply_can_id
        if reply_id is not None and msg.arbitration_id != reply_id:
            stats.foreign += 1
            return -1
        try:
            r = codec.parse_reply(
                bytes(msg.data), self._ranges_by_id, self.config.temperature_offset_c
            )
        except codec.FrameError as exc:
            stats.corrupted += 1
            stats.last_corrupted = str(exc)
            return -1
        i = self._index[r.motor_id]
        cal = self._cal[i]
        self._reply_bytes = len(msg.data)
        self._pos_code[i] = r.position_code
        self._pos[i] = servo_to_joint(cal, r.position_rad)
        self._vel[i] = cal.direction * r.velocity_radps
        self._torque[i] = cal.direction * r.torque_nm
        self._temp[i] = r.temperature_c
        self._code[i] = r.error_code
        stats.replies += 1
        return i

    def _silence(self, what: str, tries: int, corrupted_before: int) -> str:
        missing = [i for i, ok in enumerate(self._answered) if not ok]
        plural = "try" if tries == 1 else "tries"
        wait = f"within {self.config.reply_timeout_ms:g} ms ({tries} {plural})"
        if len(missing) == len(self._ids) and len(missing) > 1:
            who = (
                f"any of the {len(missing)} actuators (CAN ids 0x{min(self._ids):02X}.."
                f"0x{max(self._ids):02X})"
            )
            hint = ": bus unpowered or unplugged, wrong channel or bitrate?"
        else:
            who = ", ".join(self.describe(i) for i in missing)
            hint = ""
        text = f"{what}: no reply from {who} {wait}{hint}"
        corrupted = self.stats.corrupted - corrupted_before
        if corrupted:
            text += f"; {corrupted} corrupted frames discarded (last: {self.stats.last_corrupted})"
        return text

    def _check_errors(self, what: str) -> None:
        bad = np.flatnonzero(self._code)
        if not bad.size:
            return
        parts = []
        for i in bad:
            code = int(self._code[i])
            temp = self._temp[i]
            extra = "" if math.isnan(temp) else f", {temp:.0f} °C"
            parts.append(
                f"{self.describe(int(i))} reports {codec.describe_error(code)} "
                f"(error code {code}{extra})"
            )
        raise DeviceFaultError(
            self.name, f"{what}: {'; '.join(parts)}", joint=self.joint_names[int(bad[0])]
        )


def probe(
    interface: str,
    channel: str,
    ids: Iterable[int],
    *,
    ranges: MitRanges | None = None,
    timeout_s: float = 0.02,
    bitrate: int | None = 1_000_000,
    retries: int = 2,
) -> list[codec.MitReply]:
    """Find MIT actuators: send each id the *exit motor mode* frame (torque off: safe at
    bring-up) and collect the state replies, matched by byte 0.  An id that did not answer is
    asked again, up to ``retries`` times (a reply lost to a stall is not a missing actuator).

    Raises:
        CommunicationError: the interface cannot be opened.
    """
    from drivers.mitcan.config import DEFAULT_MODEL, PRESETS

    r = ranges if ranges is not None else PRESETS[DEFAULT_MODEL]
    wanted = list(ids)
    by_id = {i: r for i in wanted}
    kwargs: dict[str, Any] = {}
    if bitrate is not None and interface not in ("virtual",):
        kwargs["bitrate"] = bitrate
    device = f"MIT CAN scan {interface}:{channel}"
    try:
        bus = can.Bus(interface=interface, channel=channel, **kwargs)
    except Exception as exc:  # python-can raises several unrelated types here
        raise CommunicationError(
            device, f"cannot open the interface: {port_error_words(exc)}"
        ) from exc
    found: dict[int, codec.MitReply] = {}
    try:
        todo = wanted
        for _ in range(max(0, retries) + 1):
            for i in todo:
                bus.send(
                    can.Message(arbitration_id=i, data=codec.EXIT_MOTOR_MODE, is_extended_id=False)
                )
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    msg = bus.recv(max(0.0, deadline - time.monotonic()))
                    if msg is None:
                        break
                    try:
                        reply = codec.parse_reply(bytes(msg.data), by_id)
                    except codec.FrameError:
                        continue
                    found[reply.motor_id] = reply
                    if reply.motor_id == i:
                        break
            todo = [i for i in todo if i not in found]
            if not todo:
                break
    finally:
        bus.shutdown()
    return [found[i] for i in sorted(found)]
