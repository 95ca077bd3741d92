"""Dynamixel Protocol 2.0 servo bus: the HAL :class:`~robot_runtime.hal.ServoBus` on a serial
port.

:class:`DynamixelBus` opens its port by URL (:func:`serial.serial_for_url`, exclusive access,
explicit read and write timeouts), so the same code runs on ``/dev/ttyUSB0``, on an emulator's
pty, or on any pyserial URL handler.  Joints map to servo ids through the calibration
(:class:`~calib.model.JointCalibration`) or, without one, the description's ``servo_id`` with
identity calibration (direction +1, zero at pulse 2048).

One bus cycle is one Sync Read of the contiguous block Present Current/Load, Velocity and
Position (addresses 126-135, 10 bytes per servo) in :meth:`read`, and one Sync Write of Goal
Position in :meth:`write` (no reply).  Every ``poll_period`` reads, one extra Sync Read fetches
either Present Input Voltage and Temperature (144-146) or Hardware Error Status (70), chosen so
that polling costs at most ``poll_budget`` of the cycle's wire time; between polls the last
values are reported.  The Alert bit of every status packet is checked on every read, so a
latched hardware error is seen within one cycle.

Failures: a reply that is missing or corrupted is asked again (only the servos that failed,
``retries`` more times); what still fails raises :class:`~robot_runtime.errors.
CommunicationError`.  A latched hardware error raises
:class:`~robot_runtime.errors.DeviceFaultError` with the joint; :meth:`reboot` clears it, then
:meth:`recover`.  Messages name the port, the servo id and the joint.

Real-time: :meth:`read` and :meth:`write` allocate only small per-cycle objects (the packets
and the values of the reply); they block for the wire time plus at most ``(retries + 1) *
timeout`` (one timeout more when the host stalls this thread past a deadline by over
:data:`HOST_STALL_S`: the servos get that time back). The cycle's own packets and reply layout
are built once; a clean reply is checked and unpacked whole
(:class:`~drivers.dynamixel.codec.SyncReplyLayout`) and converted for all joints at once with
numpy; on a plain POSIX port the cycle's writes and reads go straight to the descriptor
(pyserial's ``write`` waits in a ``select`` after every write, tens of µs on a pty), falling
back to pyserial when a write is only partly taken.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import struct
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import serial

from calib.model import (
    CalibrationError,
    JointCalibration,
    RobotCalibration,
    joint_to_servo,
    servo_to_joint,
)
from drivers import HOST_STALL_S, port_error_words
from drivers.dynamixel import codec
from drivers.dynamixel.tables import (
    ALL_BAUD_RATES,
    STATE_BLOCK_ADDRESS,
    STATE_BLOCK_SIZE,
    SUPPLY_BLOCK_ADDRESS,
    SUPPLY_BLOCK_SIZE,
    XL430_W250,
    ModelSpec,
    describe_hardware_error,
    model_name,
    model_spec,
)
from robot_runtime.description import RobotDescription
from robot_runtime.errors import CommunicationError, DeviceFaultError, HalError
from robot_runtime.hal import FloatArray, JointStates, Lifecycle, ServoBus

# Addresses the bus uses, from the control tables.  Every X-series model shares them (checked
# for each joint's model when the bus is built).
_USED_ITEMS = (
    "return_delay_time",
    "drive_mode",
    "operating_mode",
    "max_position_limit",
    "min_position_limit",
    "torque_enable",
    "status_return_level",
    "hardware_error_status",
    "goal_position",
    "present_position",
    "present_velocity",
    "present_input_voltage",
    "present_temperature",
)
_REFERENCE = XL430_W250
ADDR_RETURN_DELAY = _REFERENCE.item("return_delay_time").address
ADDR_OPERATING_MODE = _REFERENCE.item("operating_mode").address
ADDR_MAX_POSITION = _REFERENCE.item("max_position_limit").address
ADDR_TORQUE_ENABLE = _REFERENCE.item("torque_enable").address
ADDR_STATUS_RETURN_LEVEL = _REFERENCE.item("status_return_level").address
ADDR_HARDWARE_ERROR = _REFERENCE.item("hardware_error_status").address
ADDR_GOAL_POSITION = _REFERENCE.item("goal_position").address
ADDR_PRESENT_POSITION = _REFERENCE.item("present_position").address
#: A write that cannot be handed to the adapter within this long fails (s).
WRITE_TIMEOUT_S = 0.1
#: Longest single blocking read on the port (s); transactions loop to their deadline.
READ_SLICE_S = 0.002
#: How far (pulses) a joint may sit outside its range and still be activated (clamped).
ACTIVATE_SLACK_TICKS = 2
#: Operating modes in which Goal Position is honoured (position, extended, current-based).
POSITION_MODES = (3, 4, 5)
SCAN_HINT = "`robot-runtime scan --all-bauds` finds servos at any rate"

#: What a failing port raises: pyserial's own errors, the OS's, and termios' (a flush on a
#: hung-up tty raises ``termios.error``, which is neither).
_PORT_ERRORS: tuple[type[Exception], ...] = (serial.SerialException, OSError)
try:
    import termios

    _PORT_ERRORS = (*_PORT_ERRORS, termios.error)
except ImportError:  # not a POSIX system
    pass

_STATE_FIELDS = "hii"  # present current/load, velocity, position
_STATE = struct.Struct("<" + _STATE_FIELDS)
_SUPPLY = struct.Struct("<HB")  # input voltage, temperature
#: One servo's block of the goal Sync Write: its id, then Goal Position (pulses).
_GOAL_BLOCK = np.dtype([("id", "u1"), ("goal", "<i4")])


@dataclass(slots=True)
class _Whole:
    """The cycle's Sync Read taken whole: its reply layout, and the values of the latest clean
    reply (one tuple per field of the layout, one value per servo; ``None``: not clean)."""

    layout: codec.SyncReplyLayout
    values: list[tuple[int, ...]] | None = None


@dataclass(slots=True)
class BusStats:
    """Counters since the port was opened (read them to see a degraded link)."""

    transactions: int = 0
    retries: int = 0
    timeouts: int = 0
    crc_errors: int = 0
    frame_errors: int = 0
    stray_packets: int = 0
    status_errors: int = 0
    polls: int = 0
    poll_failures: int = 0
    #: waits looked at more than HOST_STALL_S past their deadline (the host stalled this
    #: thread), each given one more timeout before the reply was called missing
    host_stalls: int = 0


@dataclass(frozen=True, slots=True)
class FoundServo:
    """A servo found by :func:`scan`."""

    servo_id: int
    model_number: int
    model: str
    firmware: int
    baud: int


def _wire_s(n_bytes: int, baud: int) -> float:
    return n_bytes * 10.0 / baud


def _open(url: str, baud: int, timeout_s: float, device: str) -> serial.SerialBase:
    try:
        return serial.serial_for_url(
            url,
            baudrate=baud,
            timeout=timeout_s,
            write_timeout=WRITE_TIMEOUT_S,
            exclusive=True,
        )
    except (serial.SerialException, OSError, ValueError) as exc:
        words = port_error_words(exc)
        raise CommunicationError(device, f"cannot open port {url}: {words}") from exc


def scan(
    url: str,
    bauds: Iterable[int] = ALL_BAUD_RATES,
    *,
    ids: Iterable[int] | None = None,
    timeout_s: float = 0.02,
    retries: int = 2,
) -> list[FoundServo]:
    """Find servos on ``url``: ping every id in ``ids`` (default 0..252 by broadcast ping) at
    each rate of ``bauds``.  An id of ``ids`` that did not answer, or a broadcast ping nobody
    answered, is pinged again, up to ``retries`` times (a reply lost to a host stall is not a
    missing servo).

    Raises:
        CommunicationError: the port cannot be opened or fails.
    """
    device = f"dynamixel scan {url}"
    found: list[FoundServo] = []
    asked = None if ids is None else list(ids)
    for baud in bauds:
        port = _open(url, baud, timeout_s, device)
        try:
            if asked is None:
                for _ in range(max(0, retries) + 1):
                    answered = _ping(port, codec.BROADCAST_ID, baud, timeout_s)
                    found += answered
                    if answered:
                        break
                continue
            todo = asked
            for _ in range(max(0, retries) + 1):
                for sid in todo:
                    found += _ping(port, sid, baud, timeout_s)
                seen = {f.servo_id for f in found if f.baud == baud}
                todo = [i for i in todo if i not in seen]
                if not todo:
                    break
        except _PORT_ERRORS as exc:
            raise CommunicationError(device, f"port {url} failed: {exc}") from exc
        finally:
            with contextlib.suppress(*_PORT_ERRORS):
                port.close()
    # a late reply may come during another ping: the same answer twice is one servo (two
    # different answers under one id stay: an id clash)
    return list(dict.fromkeys(found))


def _ping(port: serial.SerialBase, sid: int, baud: int, timeout_s: float) -> list[FoundServo]:
    """Ping ``sid`` (or broadcast) and collect every status that answers, until the line
    stays quiet for ``timeout_s``."""
    stream = codec.PacketStream(max_length=64)
    port.reset_input_buffer()
    port.write(codec.ping(sid))
    # Every servo answers in turn: read until the line stays quiet.
    deadline = time.perf_counter() + _wire_s(14 * 253, baud) + 0.003 * 253
    quiet_since = time.perf_counter()
    while time.perf_counter() < deadline:
        chunk = port.read(port.in_waiting or 1)
        if chunk:
            stream.feed(chunk)
            quiet_since = time.perf_counter()
        elif time.perf_counter() - quiet_since >= timeout_s:
            break
    found: list[FoundServo] = []
    while True:
        try:
            p = stream.next_packet()
        except codec.ProtocolError:
            continue
        if p is None:
            break
        if p.is_status and len(p.params) == 4:
            st = codec.StatusPacket.from_packet(p)
            number, firmware = codec.decode_ping_status(st)
            found.append(FoundServo(p.id, number, model_name(number), firmware, baud))
    return found


@dataclass(frozen=True, slots=True)
class _Joint:
    name: str
    servo_id: int
    spec: ModelSpec
    cal: JointCalibration
    stall_torque_nm: float
    torque_constant_nm_per_a: float


class DynamixelBus(ServoBus):
    """Dynamixel X-series servos on one serial port (HAL ``ServoBus``; see the module doc).

    Args:
        url: the port, as pyserial takes it (``/dev/ttyUSB0``, a pty path, ``loop://``...).
        description: the robot description (joint limits, servo ids, servo figures).
        calibration: per-joint calibration (a :class:`~calib.model.RobotCalibration` or
            :class:`~calib.model.JointCalibration` entries); ``None``: identity calibration
            from the description's ``servo_id`` and ``[servo].model``.
        joint_names: the joints on this bus, in array order (default: the calibration's, else
            every description joint with a servo id).
        baud: the bus rate (bit/s); every servo must be set to it.
        timeout_s: how long to wait for a reply beyond its wire time (s).  A USB adapter
            with the default 16 ms latency timer needs more than 0.016.
        retries: extra attempts for a reply that is missing or corrupted.
        return_delay_us: the Return Delay Time every servo must have (µs, even); ``None``:
            not checked.
        fix_settings: write the Return Delay Time (and Operating Mode 3 when the mode is not a
            position mode) when a servo differs, instead of refusing to configure.
        poll_budget: fraction of the cycle's wire time spent polling voltage, temperature and
            hardware errors (0: no polling after configure).
        fast_read: use Fast Sync Read for the cycle's read (firmware 45+ / 46+ on X330).
        reboot_timeout_s: how long a rebooted servo may take to answer again.
        clock: the loop's clock for ``JointStates.stamp_s`` (default :func:`time.monotonic`).
        name: device name for messages (default ``"dynamixel bus <url>"``).

    Not thread-safe: one thread drives a bus (the loop's).

    Raises:
        CalibrationError: a joint without a servo id, model or calibration, an unsupported
            model, or a repeated servo id (the message names the joint).
        ValueError: a baud rate no Dynamixel runs at, or a non-positive timeout.
    """

    def __init__(
        self,
        url: str,
        description: RobotDescription,
        *,
        calibration: RobotCalibration | Iterable[JointCalibration] | None = None,
        joint_names: Sequence[str] | None = None,
        baud: int = 1_000_000,
        timeout_s: float = 0.02,
        retries: int = 2,
        return_delay_us: int | None = 0,
        fix_settings: bool = True,
        poll_budget: float = 0.1,
        fast_read: bool = False,
        reboot_timeout_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        name: str | None = None,
    ) -> None:
        joints = _resolve_joints(description, calibration, joint_names)
        super().__init__(name or f"dynamixel bus {url}", tuple(j.name for j in joints))
        if baud not in ALL_BAUD_RATES:
            raise ValueError(f"{self.name}: {baud} is not a Dynamixel baud rate {ALL_BAUD_RATES}")
        if not timeout_s > 0.0 or retries < 0 or not 0.0 <= poll_budget < 1.0:
            raise ValueError(f"{self.name}: need timeout_s > 0, retries >= 0, 0 <= poll_budget < 1")
        if return_delay_us is not None and not (0 <= return_delay_us <= 508):
            raise ValueError(f"{self.name}: return_delay_us must be 0..508, got {return_delay_us}")
        self.url = url
        self.baud = baud
        self.timeout_s = timeout_s
        self.retries = retries
        self.return_delay_us = return_delay_us
        self.fix_settings = fix_settings
        self.poll_budget = poll_budget
        self.fast_read = fast_read
        self.reboot_timeout_s = reboot_timeout_s
        self.clock = clock
        self.stats = BusStats()
        self._joints = joints
        self._ids = [j.servo_id for j in joints]
        self._index = {sid: i for i, sid in enumerate(self._ids)}
        n = len(joints)
        self._port: serial.SerialBase | None = None
        self._stream = codec.PacketStream()
        self._configured = False
        self._return_delay_s = np.zeros(n)
        self._total_delay_s = 0.0
        self._lo_ticks = np.zeros(n, dtype=np.int64)
        self._hi_ticks = np.zeros(n, dtype=np.int64)
        self._voltage = np.full(n, math.nan)
        self._temperature = np.full(n, math.nan)
        self._flags = np.zeros(n, dtype=np.uint32)
        self._sent_buf = np.zeros(n)
        self._poll_period = 0
        self._cycle = 0
        self._poll_turn = 0
        self._poll_failures_in_row = 0
        self._alerts: set[int] = set()
        # Per joint, for the cycle: id, calibration, centre pulse, rad per pulse, velocity and
        # torque (joint frame) per count, 1 / stall torque.
        self._conv: list[tuple[int, JointCalibration, int, float, float, float, float]] = []
        for j in joints:
            u = j.spec.units
            if u.has_current:
                per_count = u.current_a * j.torque_constant_nm_per_a
            else:
                per_count = u.load_ratio * j.stall_torque_nm
            self._conv.append(
                (
                    j.servo_id,
                    j.cal,
                    u.centre_ticks,
                    u.rad_per_tick,
                    j.cal.direction * u.velocity_radps,
                    j.cal.direction * per_count,
                    1.0 / j.stall_torque_nm,
                )
            )
        self._lo_list = [0] * n
        self._hi_list = [0] * n
        # The same figures as arrays, to convert every joint of a cycle at once (the same
        # arithmetic, in the same order, as servo_to_joint / joint_to_servo per joint).
        self._direction = np.array([j.cal.direction for j in joints], dtype=float)
        self._zero_rad = np.array([j.cal.zero_offset_rad for j in joints], dtype=float)
        self._centre_ticks = np.array([c[2] for c in self._conv], dtype=float)
        self._rad_per_tick = np.array([c[3] for c in self._conv], dtype=float)
        self._vel_scale = np.array([c[4] for c in self._conv], dtype=float)  # rad/s per count
        self._torque_scale = np.array([c[5] for c in self._conv], dtype=float)  # N·m per count
        self._inv_stall = np.array([c[6] for c in self._conv], dtype=float)  # 1 / N·m
        self._ticks_buf = np.zeros(n)
        # The cycle's packets: the state Sync Read never changes, the goal Sync Write only in
        # its goal fields (written in place through a numpy view of the parameters).
        self._state_packet = (
            codec.sync_read(STATE_BLOCK_ADDRESS, STATE_BLOCK_SIZE, self._ids) if n else b""
        )
        self._whole = _Whole(codec.SyncReplyLayout(self._ids, _STATE_FIELDS)) if n else None
        self._sync_write_params = bytearray(4 + 5 * n)
        struct.pack_into("<HH", self._sync_write_params, 0, ADDR_GOAL_POSITION, 4)
        for i, sid in enumerate(self._ids):
            self._sync_write_params[4 + 5 * i] = sid
        self._goal_ticks = np.frombuffer(
            self._sync_write_params, dtype=_GOAL_BLOCK, count=n, offset=4
        )["goal"]
        # The port's descriptor when it is a plain POSIX serial port (see _port_write).
        self._fd: int | None = None
        self._read_slice_s = min(timeout_s, READ_SLICE_S)

    # ------------------------------------------------------------------ beyond the HAL

    @property
    def servo_ids(self) -> tuple[int, ...]:
        """Servo id of each joint, in joint order."""
        return tuple(self._ids)

    def servo_id(self, joint: str) -> int:
        """The servo id of ``joint``.

        Raises:
            ValueError: the joint is not on this bus.
        """
        return self._ids[self._joint_index(joint)]

    def cycle_wire_s(self) -> float:
        """Wire time (s) of one cycle at this baud: the state read's instruction and replies
        plus the goal write, return delays included (the limit of the cycle rate)."""
        n = len(self._ids)
        if self.fast_read:
            read_bytes = len(codec.fast_sync_read(STATE_BLOCK_ADDRESS, STATE_BLOCK_SIZE, self._ids))
            reply = 8 + n * (STATE_BLOCK_SIZE + 4)
            delay = float(self._return_delay_s[0]) if n else 0.0
        else:
            read_bytes = len(codec.sync_read(STATE_BLOCK_ADDRESS, STATE_BLOCK_SIZE, self._ids))
            reply = n * (codec.STATUS_OVERHEAD + STATE_BLOCK_SIZE)
            delay = float(np.sum(self._return_delay_s))
        write = codec.OVERHEAD + 4 + 5 * n
        return _wire_s(read_bytes + reply + write, self.baud) + delay

    def ping(self, joint: str) -> tuple[int, int]:
        """Ping ``joint``'s servo: ``(model_number, firmware)``.

        Raises:
            LifecycleError: the bus is not configured.
            CommunicationError: no valid reply after the retries.
        """
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE, Lifecycle.FAULT, action="ping")
        sid = self.servo_id(joint)
        replies = self._ask(lambda todo: codec.ping(todo[0]), [sid], 3, "ping")
        return codec.decode_ping_status(replies[sid])

    def read_item(self, joint: str, address: int, size: int, *, signed: bool = False) -> int:
        """Read one control-table item of ``joint``'s servo (register units).

        Raises:
            CommunicationError: no valid reply; DeviceFaultError: the servo refused it.
        """
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE, Lifecycle.FAULT, action="read item")
        sid = self.servo_id(joint)
        replies = self._ask(lambda todo: codec.read(todo[0], address, size), [sid], size, "read")
        return codec.decode_int(replies[sid].data, signed=signed)

    def write_item(self, joint: str, address: int, size: int, value: int) -> None:
        """Write one control-table item of ``joint``'s servo and wait for its status.

        Raises:
            ValueError: the value does not fit; CommunicationError: no valid reply;
            DeviceFaultError: the servo refused it (e.g. EEPROM while torque is on).
        """
        self._require(Lifecycle.INACTIVE, Lifecycle.ACTIVE, Lifecycle.FAULT, action="write item")
        sid = self.servo_id(joint)
        data = codec.encode_int(value, size, signed=value < 0)
        self._ask(lambda todo: codec.write(todo[0], address, data), [sid], 0, "write")

    def reboot(self, joint: str) -> None:
        """Reboot ``joint``'s servo: clears its latched hardware error (torque comes back
        off).  Allowed while INACTIVE or in FAULT; waits until the servo answers again.

        Raises:
            LifecycleError: the bus is ACTIVE (deactivate first) or unconfigured.
            CommunicationError: the servo does not come back within ``reboot_timeout_s``.
            DeviceFaultError: the error latches again at once (its cause persists, e.g. the
                servo is still too hot).
        """
        self._require(Lifecycle.INACTIVE, Lifecycle.FAULT, action=f"reboot {joint}")
        i = self._joint_index(joint)
        sid = self._ids[i]
        self._ensure_port()
        self._ask(lambda todo: codec.reboot(todo[0]), [sid], 0, "reboot")
        deadline = time.perf_counter() + self.reboot_timeout_s
        while True:
            try:
                self._ask(lambda todo: codec.ping(todo[0]), [sid], 3, "ping", attempts=1)
                break
            except CommunicationError:
                if time.perf_counter() > deadline:
                    raise CommunicationError(
                        self.name,
                        f"servo {self._who(sid)} did not answer within "
                        f"{self.reboot_timeout_s:.2f} s of its reboot",
                    ) from None
        flags = self._read_block(ADDR_HARDWARE_ERROR, 1, [sid], "hardware error status")
        self._flags[i] = flags[sid][0]
        if flags[sid][0]:
            raise DeviceFaultError(
                self.name,
                f"servo {self._who(sid)} latched "
                f"{describe_hardware_error(flags[sid][0])} again right after its reboot",
                joint=joint,
            )
        self._alerts.discard(sid)

    # ------------------------------------------------------------------ hooks

    def _configure(self) -> None:
        self._configured = False
        self._close_port()
        # Reads wait in short slices so each transaction's own deadline rules.
        self._port = _open(self.url, self.baud, self._read_slice_s, self.name)
        # pyserial's own class on POSIX: its I/O is plain os.read / os.write on ``fd``.
        if os.name == "posix" and type(self._port) is serial.Serial:
            self._fd = self._port.fileno()
        self.stats = BusStats()
        self._alerts.clear()
        self._flags[:] = 0
        self._check_presence()
        # Torque off: INACTIVE, and EEPROM becomes writable.
        self._sync_write(ADDR_TORQUE_ENABLE, 1, [b"\x00"] * len(self._ids))
        self._check_settings()
        self._check_hardware_errors("configure")
        self._poll_supply()
        self._plan_polling()
        self._configured = True

    def _recover(self) -> None:
        # Whatever failed (port gone, servo missing, latch), start again from the port; a
        # latch that is still there makes this raise again, naming the joint.
        self._configure()

    def _close(self) -> None:
        if self._port is not None and self._configured:
            # Closing anyway: the servos may already be gone.
            with contextlib.suppress(HalError):
                self._sync_write(ADDR_TORQUE_ENABLE, 1, [b"\x00"] * len(self._ids))
        self._close_port()
        self._configured = False

    def _activate(self) -> None:
        self._check_hardware_errors("activate")
        present = self._read_block(ADDR_PRESENT_POSITION, 4, self._ids, "present position")
        # Hold the present position: goal = present, then torque on (no jump).  A joint
        # outside its range cannot hold still without a jump to the limit: refuse.
        goals = []
        outside = []
        for i, sid in enumerate(self._ids):
            ticks = codec.decode_int(present[sid], signed=True)
            lo, hi = self._lo_list[i], self._hi_list[i]
            if not lo - ACTIVATE_SLACK_TICKS <= ticks <= hi + ACTIVATE_SLACK_TICKS:
                j = self._joints[i]
                angle = servo_to_joint(j.cal, (ticks - self._conv[i][2]) * self._conv[i][3])
                outside.append(
                    f"{j.name} (id {sid}) at {angle:+.3f} rad, outside "
                    f"{j.cal.lower_rad:+.3f}..{j.cal.upper_rad:+.3f}"
                )
            goals.append(codec.encode_int(min(max(ticks, lo), hi), 4, signed=True))
        if outside:
            raise HalError(
                self.name,
                f"cannot activate: {'; '.join(outside)}: torque on would jump to the limit; "
                "move the joint into its range first",
            )
        self._sync_write(ADDR_GOAL_POSITION, 4, goals)
        self._set_torque(1)

    def _deactivate(self) -> None:
        self._set_torque(0)

    def _read(self, out: JointStates) -> None:
        load, velocity, ticks = self._read_state()
        # servo_to_joint((ticks - centre) * rad_per_tick) of every joint (rad)
        pos = out.position_rad
        pos[:] = ticks
        pos -= self._centre_ticks
        pos *= self._rad_per_tick
        pos -= self._zero_rad
        pos *= self._direction
        np.multiply(velocity, self._vel_scale, out=out.velocity_radps)  # rad/s
        np.multiply(load, self._torque_scale, out=out.effort_nm)  # N·m, joint frame
        np.abs(out.effort_nm, out=out.load_ratio)
        out.load_ratio *= self._inv_stall
        self._cycle += 1
        if self._poll_period and self._cycle % self._poll_period == 0:
            self._poll()
        out.temperature_c[:] = self._temperature
        out.voltage_v[:] = self._voltage
        out.error_flags[:] = self._flags
        out.stamp_s = self.clock()
        if self._alerts:
            self._report_alerts()

    def _write(self, goal_rad: FloatArray) -> FloatArray:
        # round(joint_to_servo(goal) / rad_per_tick) + centre, within the pulse limits, of
        # every joint (np.rint rounds half to even, as round() does)
        ticks = self._ticks_buf
        np.multiply(self._direction, goal_rad, out=ticks)
        np.add(self._zero_rad, ticks, out=ticks)
        ticks /= self._rad_per_tick
        np.rint(ticks, out=ticks)
        ticks += self._centre_ticks
        np.maximum(ticks, self._lo_ticks, out=ticks)
        np.minimum(ticks, self._hi_ticks, out=ticks)
        self._goal_ticks[:] = ticks  # into the Sync Write's parameters
        self._send(
            codec.encode_packet(
                codec.BROADCAST_ID, codec.Instruction.SYNC_WRITE, self._sync_write_params
            )
        )
        # what was sent, back in the joint frame (rad)
        sent = self._sent_buf
        np.subtract(ticks, self._centre_ticks, out=sent)
        sent *= self._rad_per_tick
        sent -= self._zero_rad
        sent *= self._direction
        return sent

    # ------------------------------------------------------------------ bring-up steps

    def _check_presence(self) -> None:
        answered: dict[int, codec.StatusPacket] = {}
        for sid in self._ids:  # one quick pass, then the retries for the silent ones
            with contextlib.suppress(CommunicationError):
                answered.update(
                    self._ask(lambda todo: codec.ping(todo[0]), [sid], 3, "ping", attempts=1)
                )
        missing = [s for s in self._ids if s not in answered]
        if missing and not answered:
            # Nobody: one broadcast ping as the last chance before blaming the baud rate.
            self._transaction(codec.ping(), list(self._ids), 3, answered, {})
            missing = [s for s in self._ids if s not in answered]
        elif missing and self.retries:
            for sid in missing:
                with contextlib.suppress(CommunicationError):
                    answered.update(
                        self._ask(
                            lambda todo: codec.ping(todo[0]),
                            [sid],
                            3,
                            "ping",
                            attempts=self.retries,
                        )
                    )
            missing = [s for s in self._ids if s not in answered]
        if len(missing) == len(self._ids):
            raise CommunicationError(
                self.name,
                f"no servo answered on port {self.url} at {self.baud} baud (ids "
                f"{_id_ranges(self._ids)}): check the power, the wiring and the baud rate; "
                f"{SCAN_HINT}",
            )
        if missing:
            who = ", ".join(self._who(s) for s in missing)
            raise CommunicationError(
                self.name,
                f"servo {who} did not answer ping on port {self.url} at {self.baud} baud "
                f"({len(answered)} of {len(self._ids)} servos answered)",
            )
        for j in self._joints:
            number, firmware = codec.decode_ping_status(answered[j.servo_id])
            if number != j.spec.number:
                raise CommunicationError(
                    self.name,
                    f"servo {self._who(j.servo_id)} on port {self.url} is a "
                    f"{model_name(number)} (model number {number}, firmware {firmware}), "
                    f"but {j.name} expects a {j.spec.name} ({j.spec.number})",
                )

    def _check_settings(self) -> None:
        try:
            block = self._read_block(ADDR_RETURN_DELAY, 3, self._ids, "settings")
        except CommunicationError as exc:
            detail = str(exc).removeprefix(f"{self.name}: ")
            raise CommunicationError(
                self.name,
                "the servos answer ping but not a read of their settings: is their Status "
                f"Return Level 0? (set address 68 to 2); {detail}",
            ) from exc
        self._check_status_return_level()
        limits = self._read_block(ADDR_MAX_POSITION, 8, self._ids, "position limits")
        want_delay = None if self.return_delay_us is None else self.return_delay_us // 2
        for i, j in enumerate(self._joints):
            sid = j.servo_id
            delay, _drive_mode, mode = block[sid]
            if want_delay is not None and delay != want_delay:
                if not self.fix_settings:
                    raise CommunicationError(
                        self.name,
                        f"servo {self._who(sid)} has Return Delay Time {2 * delay} us, want "
                        f"{2 * want_delay} us (the factory 500 us caps 14 servos near 100 Hz)",
                    )
                self._write_checked(sid, ADDR_RETURN_DELAY, bytes((want_delay,)))
                delay = want_delay
            if mode not in POSITION_MODES:
                if not self.fix_settings:
                    raise CommunicationError(
                        self.name,
                        f"servo {self._who(sid)} is in Operating Mode {mode}, not a position mode",
                    )
                self._write_checked(sid, ADDR_OPERATING_MODE, b"\x03")
                mode = 3
            self._return_delay_s[i] = delay * j.spec.units.return_delay_s
            self._total_delay_s = float(np.sum(self._return_delay_s))
            max_lim, min_lim = struct.unpack("<ii", limits[sid])
            self._set_tick_limits(i, j, min_lim if mode == 3 else None, max_lim)

    def _check_status_return_level(self) -> None:
        """Every write this bus waits for needs Status Return Level 2 (RAM: set it)."""
        levels = self._read_block(ADDR_STATUS_RETURN_LEVEL, 1, self._ids, "status return level")
        low = [sid for sid in self._ids if levels[sid][0] != 2]
        if not low:
            return
        for sid in low:
            self._send(codec.write(sid, ADDR_STATUS_RETURN_LEVEL, b"\x02"))  # no status below 2
        levels = self._read_block(ADDR_STATUS_RETURN_LEVEL, 1, low, "status return level")
        still = [sid for sid in low if levels[sid][0] != 2]
        if still:
            who = ", ".join(self._who(s) for s in still)
            raise CommunicationError(self.name, f"servo {who} refused Status Return Level 2")

    def _set_tick_limits(self, i: int, j: _Joint, min_lim: int | None, max_lim: int) -> None:
        units = j.spec.units
        ends = sorted(
            joint_to_servo(j.cal, x) / units.rad_per_tick + units.centre_ticks
            for x in (j.cal.lower_rad, j.cal.upper_rad)
        )
        lo, hi = math.ceil(ends[0] - 1e-9), math.floor(ends[1] + 1e-9)
        if min_lim is not None:
            lo, hi = max(lo, min_lim), min(hi, max_lim)
        if lo > hi:
            raise CommunicationError(
                self.name,
                f"servo {self._who(j.servo_id)}: its position limits {min_lim}..{max_lim} "
                f"exclude the whole range of {j.name} (pulses {ends[0]:.0f}..{ends[1]:.0f})",
            )
        self._lo_ticks[i] = lo
        self._hi_ticks[i] = hi
        self._lo_list[i] = lo
        self._hi_list[i] = hi

    def _check_hardware_errors(self, when: str) -> None:
        flags = self._read_block(ADDR_HARDWARE_ERROR, 1, self._ids, "hardware error status")
        bad = []
        for i, sid in enumerate(self._ids):
            self._flags[i] = flags[sid][0]
            if flags[sid][0]:
                bad.append(sid)
        if bad:
            raise self._fault(bad, f"cannot {when}")

    def _plan_polling(self) -> None:
        n = len(self._ids)
        if self.poll_budget <= 0.0 or n == 0:
            self._poll_period = 0
            return
        cycle = self.cycle_wire_s() * self.baud / 10.0
        supply = len(codec.sync_read(SUPPLY_BLOCK_ADDRESS, SUPPLY_BLOCK_SIZE, self._ids))
        supply += n * (codec.STATUS_OVERHEAD + SUPPLY_BLOCK_SIZE)
        errors = len(codec.sync_read(ADDR_HARDWARE_ERROR, 1, self._ids))
        errors += n * (codec.STATUS_OVERHEAD + 1)
        mean_poll = 0.5 * (supply + errors)
        self._poll_period = max(1, math.ceil(mean_poll / (self.poll_budget * cycle)))

    # ------------------------------------------------------------------ cycle pieces

    def _read_state(self) -> Sequence[Sequence[int]]:
        """Present Current/Load, Velocity and Position (register units) of every joint, one
        sequence per item, in joint order.

        A clean reply to the whole Sync Read is unpacked whole; anything else goes the general
        way (retries included) and is unpacked per servo.
        """
        what = "present state"
        if self.fast_read:
            data = self._fast_read_block(STATE_BLOCK_ADDRESS, STATE_BLOCK_SIZE, what)
        elif self._whole is None:  # no joints: nothing to ask
            return ((), (), ())
        else:
            whole = self._whole
            whole.values = None
            data = {
                sid: st.data
                for sid, st in self._ask(
                    self._state_request, self._ids, STATE_BLOCK_SIZE, what, whole=whole
                ).items()
            }
            if whole.values is not None:
                return whole.values
        unpack = _STATE.unpack
        return list(zip(*(unpack(data[sid]) for sid in self._ids), strict=True))

    def _state_request(self, todo: list[int]) -> bytes:
        """The state Sync Read of ``todo`` (a subsequence of the joints' ids)."""
        if len(todo) == len(self._ids):
            return self._state_packet
        return codec.sync_read(STATE_BLOCK_ADDRESS, STATE_BLOCK_SIZE, todo)

    def _poll(self) -> None:
        self.stats.polls += 1
        self._poll_turn ^= 1
        try:
            if self._poll_turn:
                self._poll_supply()
            else:
                flags = self._read_block(ADDR_HARDWARE_ERROR, 1, self._ids, "hardware errors")
                for i, sid in enumerate(self._ids):
                    self._flags[i] = flags[sid][0]
                    if flags[sid][0]:
                        self._alerts.add(sid)
        except CommunicationError:
            if self._port is None:
                raise  # the port itself failed (and is closed): never a degraded poll
            # Degraded: the last values stay; many failures in a row is a fault.
            self.stats.poll_failures += 1
            self._poll_failures_in_row += 1
            if self._poll_failures_in_row > 2 * (self.retries + 1):
                raise
            return
        self._poll_failures_in_row = 0

    def _poll_supply(self) -> None:
        supply = self._read_block(
            SUPPLY_BLOCK_ADDRESS, SUPPLY_BLOCK_SIZE, self._ids, "voltage and temperature"
        )
        for i, j in enumerate(self._joints):
            volts, temp = _SUPPLY.unpack(supply[j.servo_id])
            self._voltage[i] = volts * j.spec.units.voltage_v
            self._temperature[i] = temp * j.spec.units.temperature_c

    def _report_alerts(self) -> None:
        ids = sorted(self._alerts, key=self._ids.index)
        flags = self._read_block(ADDR_HARDWARE_ERROR, 1, ids, "hardware error status")
        for sid in ids:
            self._flags[self._index[sid]] = flags[sid][0]
        raise self._fault(ids, "hardware error")

    def _fault(self, ids: Sequence[int], what: str) -> DeviceFaultError:
        parts = [
            f"servo {self._who(s)}: {describe_hardware_error(int(self._flags[self._index[s]]))} "
            f"(0x{int(self._flags[self._index[s]]):02x})"
            for s in ids
        ]
        first = self._joints[self._index[ids[0]]].name
        return DeviceFaultError(
            self.name,
            f"{what}: {'; '.join(parts)}; torque is off until the servo is rebooted "
            f"(a power cycle, or the Reboot instruction: `robot-runtime reboot --joint {first}`)",
            joint=first,
        )

    def _set_torque(self, value: int) -> None:
        self._sync_write(ADDR_TORQUE_ENABLE, 1, [bytes((value,))] * len(self._ids))
        state = self._read_block(ADDR_TORQUE_ENABLE, 1, self._ids, "torque enable")
        wrong = [sid for sid in self._ids if state[sid][0] != value]
        if wrong:
            if self._alerts:
                self._report_alerts()
            who = ", ".join(self._who(s) for s in wrong)
            raise CommunicationError(
                self.name, f"servo {who} did not switch torque {'on' if value else 'off'}"
            )

    def _write_checked(self, sid: int, address: int, data: bytes) -> None:
        self._ask(lambda todo: codec.write(todo[0], address, data), [sid], 0, "write")

    # ------------------------------------------------------------------ transactions

    def _ensure_port(self) -> serial.SerialBase:
        if self._port is None:
            raise CommunicationError(self.name, f"port {self.url} is not open")
        return self._port

    def _close_port(self) -> None:
        self._fd = None
        if self._port is not None:
            with contextlib.suppress(*_PORT_ERRORS):
                self._port.close()
            self._port = None

    def _port_failed(self, exc: Exception) -> CommunicationError:
        self._close_port()
        return CommunicationError(self.name, f"port {self.url} failed (adapter gone?): {exc}")

    def _send(self, packet: bytes) -> None:
        port = self._ensure_port()
        try:
            self._port_write(port, packet)
        except _PORT_ERRORS as exc:
            raise self._port_failed(exc) from exc

    def _port_write(self, port: serial.SerialBase, packet: bytes) -> None:
        """Write ``packet``: straight to the descriptor when there is one and it takes every
        byte at once, else (the rest) through pyserial, which waits for room up to the write
        timeout.  (pyserial's ``write`` waits in a ``select`` for room after every write,
        even a complete one: tens of µs on a pty, on the cycle's critical path.)

        Raises:
            serial.SerialException: the descriptor failed, as pyserial words it.
        """
        fd = self._fd
        if fd is not None:
            try:
                n = os.write(fd, packet)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                raise serial.SerialException(f"write failed: {exc}") from exc
            if n == len(packet):
                return
            packet = packet[n:]
        port.write(packet)

    def _port_read(self, port: serial.SerialBase, size: int) -> bytes:
        """Up to ``size`` bytes, waiting at most the read slice (s) for the first: what one
        ``select`` and one ``os.read`` give on the descriptor, else pyserial's ``read``.

        Raises:
            serial.SerialException: the descriptor failed or hung up, as pyserial words it.
        """
        fd = self._fd
        if fd is None:
            return bytes(port.read(size))
        try:
            ready, _, _ = select.select((fd,), (), (), self._read_slice_s)
            if not ready:
                return b""
            data = os.read(fd, size)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise serial.SerialException(f"read failed: {exc}") from exc
        if not data:
            raise serial.SerialException(
                "device reports readiness to read but returned no data "
                "(device disconnected or multiple access on port?)"
            )
        return data

    def _sync_write(self, address: int, size: int, blocks: Sequence[bytes]) -> None:
        self._send(codec.sync_write(address, size, zip(self._ids, blocks, strict=True)))

    def _read_block(
        self, address: int, size: int, ids: Sequence[int], what: str
    ) -> dict[int, bytes]:
        """Sync Read ``size`` bytes at ``address`` of ``ids``; asks again the ones that fail."""
        replies = self._ask(lambda todo: codec.sync_read(address, size, todo), ids, size, what)
        return {sid: st.data for sid, st in replies.items()}

    def _fast_read_block(self, address: int, size: int, what: str) -> dict[int, bytes]:
        """Fast Sync Read of every servo; the ones that fail are asked again one by one
        with a plain Sync Read (a fast reply is lost whole when one piece is)."""
        packet = codec.fast_sync_read(address, size, self._ids)
        expect = 8 + len(self._ids) * (size + 4)
        found, reason = self._fast_transaction(packet, expect, [size] * len(self._ids))
        data: dict[int, bytes] = {}
        for item in found:
            if item.id in self._index and not item.error_number:
                data[item.id] = item.data
                if item.alert:
                    self._alerts.add(item.id)
        todo = [s for s in self._ids if s not in data]
        if todo:
            if not self.retries:
                raise CommunicationError(self.name, self._failure_text(todo, {}, reason, what))
            self.stats.retries += 1
            rest = self._ask(
                lambda t: codec.sync_read(address, size, t),
                todo,
                size,
                what,
                attempts=self.retries,
            )
            data.update({sid: st.data for sid, st in rest.items()})
        return data

    def _fast_transaction(
        self, packet: bytes, expect: int, lengths: list[int]
    ) -> tuple[list[codec.FastItem], str]:
        port = self._ensure_port()
        stream = self._stream
        stream.clear()
        stream.max_length = expect
        self.stats.transactions += 1
        try:
            # stale bytes (a late reply of an earlier transaction) go; asking first costs a
            # FIONREAD, the flush itself a tcflush that is ten times dearer
            if port.in_waiting:
                port.reset_input_buffer()
            self._port_write(port, packet)
            deadline = (
                time.perf_counter()
                + _wire_s(len(packet) + expect, self.baud)
                + float(self._return_delay_s[0])
                + self.timeout_s
            )
            received = 0
            while True:
                chunk = self._port_read(port, max(1, expect - received))
                if chunk:
                    received += len(chunk)
                    stream.feed(chunk)
                    try:
                        p = stream.next_packet()
                    except codec.CrcError:
                        self.stats.crc_errors += 1
                        return [], "corrupted reply (CRC)"
                    except codec.FrameError:
                        self.stats.frame_errors += 1
                        continue
                    if p is not None and p.id == codec.BROADCAST_ID and p.is_status:
                        try:
                            return codec.parse_fast_reply(p, lengths), ""
                        except codec.ProtocolError as exc:
                            self.stats.crc_errors += 1
                            return [], f"corrupted reply ({exc})"
                if time.perf_counter() > deadline:
                    self.stats.timeouts += 1
                    return [], "no reply (timeout)"
        except _PORT_ERRORS as exc:
            raise self._port_failed(exc) from exc

    def _ask(
        self,
        build: Callable[[list[int]], bytes],
        ids: Sequence[int],
        data_len: int,
        what: str,
        *,
        attempts: int | None = None,
        whole: _Whole | None = None,
    ) -> dict[int, codec.StatusPacket]:
        """Send ``build(todo)`` and collect one status per id of ``todo``, asking again (the
        ids still missing) up to ``retries`` times.  Each accepted status carries exactly
        ``data_len`` bytes and no error number.

        With ``whole`` (the layout of the reply of every id of ``ids``, in order), a clean
        reply to the first attempt is unpacked whole into ``whole.values``, and the dict
        returned is then empty.

        Raises:
            CommunicationError: some ids never gave a valid status (or the port failed).
            DeviceFaultError: a servo answered with an error number (it refused the request).
        """
        todo = list(ids)
        got: dict[int, codec.StatusPacket] = {}
        reasons: dict[int, str] = {}  # why each id failed its latest attempt
        for attempt in range(self.retries + 1 if attempts is None else attempts):
            if attempt:
                self.stats.retries += 1
            now: dict[int, str] = {}
            ended = self._transaction(
                build(todo), todo, data_len, got, now, None if attempt else whole
            )
            if whole is not None and whole.values is not None:
                return got  # every reply was there and clean: nothing refused
            todo = [s for s in todo if s not in got]
            for sid in todo:
                reasons[sid] = now.get(sid, ended or "no reply (timeout)")
            if not todo:
                break
        if todo:
            raise CommunicationError(
                self.name, self._failure_text(todo, reasons, "no reply (timeout)", what)
            )
        refused = [s for s in ids if got[s].error_number]
        if refused:
            self.stats.status_errors += 1
            text = "; ".join(
                f"servo {self._who(s)}: {codec.describe_error(got[s].error)}" for s in refused
            )
            raise DeviceFaultError(
                self.name,
                f"{what} refused: {text}",
                joint=self._joints[self._index[refused[0]]].name
                if refused[0] in self._index
                else None,
            )
        return got

    def _transaction(
        self,
        packet: bytes,
        todo: list[int],
        data_len: int,
        got: dict[int, codec.StatusPacket],
        reasons: dict[int, str],
        whole: _Whole | None = None,
    ) -> str:
        """One request and its replies into ``got``; returns why it ended early ('' if not).

        With ``whole`` (the layout of the replies of ``todo``), a clean reply is unpacked
        into ``whole.values`` instead (``got`` stays empty).
        """
        port = self._ensure_port()
        stream = self._stream
        stream.clear()
        # A stuffed reply grows by at most one byte in three.
        stream.max_length = 4 + data_len + (data_len + 2) // 3 + 1
        pending = set(todo)
        per_reply = codec.STATUS_OVERHEAD + data_len
        expect = per_reply * len(todo)
        if len(todo) == len(self._ids):
            delay = self._total_delay_s
        else:
            delay = sum(float(self._return_delay_s[self._index[s]]) for s in todo)
        self.stats.transactions += 1
        try:
            # stale bytes (a late reply of an earlier transaction) go; asking first costs a
            # FIONREAD, the flush itself a tcflush that is ten times dearer
            if port.in_waiting:
                port.reset_input_buffer()
            self._port_write(port, packet)
            deadline = (
                time.perf_counter()
                + _wire_s(len(packet) + expect, self.baud)
                + delay
                + self.timeout_s
            )
            raw = bytearray()
            graced = False
            fast = True  # until something unusual arrives: whole replies, split without a copy
            while pending:
                chunk = self._port_read(
                    port, max(1, expect - len(raw)) if fast else max(1, port.in_waiting)
                )
                if fast and chunk:
                    raw += chunk
                    if len(raw) < expect:
                        chunk = b""
                    else:
                        fast = False
                        if whole is not None:
                            whole.values = whole.layout.unpack(raw)
                            if whole.values is not None:
                                return ""
                        split = codec.split_statuses(raw, todo, data_len)
                        if split is not None:
                            for st in split:
                                pending.discard(st.id)
                                got[st.id] = st
                                if st.alert:
                                    self._alerts.add(st.id)
                            return ""
                        chunk = bytes(raw)
                if chunk:
                    stream.feed(chunk)
                    self._drain(stream, pending, data_len, got, reasons)
                if pending and (now := time.perf_counter()) > deadline:
                    # a read blocks up to one slice (pyserial's read: the port timeout)
                    block = self._read_slice_s if self._fd is not None else self.timeout_s
                    if not graced and now - deadline > HOST_STALL_S + block:
                        # this thread ran far past its deadline: the host stalled it, and
                        # the replies may be queued behind the stall; one more timeout
                        graced = True
                        self.stats.host_stalls += 1
                        deadline = now + self.timeout_s
                        continue
                    if fast and raw:
                        stream.feed(raw)
                        self._drain(stream, pending, data_len, got, reasons)
                    # Salvage replies queued behind a candidate whose LEN was corrupted.
                    while pending and stream.discard_candidate():
                        self._drain(stream, pending, data_len, got, reasons)
                    if pending:
                        self.stats.timeouts += 1
                        return "no reply (timeout)"
                    break
            return ""
        except _PORT_ERRORS as exc:
            raise self._port_failed(exc) from exc

    def _drain(
        self,
        stream: codec.PacketStream,
        pending: set[int],
        data_len: int,
        got: dict[int, codec.StatusPacket],
        reasons: dict[int, str],
    ) -> None:
        while True:
            try:
                p = stream.next_packet()
            except codec.CrcError as exc:
                self.stats.crc_errors += 1
                if exc.servo_id in pending:
                    reasons[exc.servo_id] = "corrupted reply (CRC)"
                continue
            except codec.FrameError:
                self.stats.frame_errors += 1
                continue
            if p is None:
                return
            if not p.is_status or p.id not in pending or not p.params:
                self.stats.stray_packets += 1  # an echo, or a late reply to an earlier request
                continue
            st = codec.StatusPacket.from_packet(p)
            if st.error_number == 0 and len(st.data) != data_len:
                self.stats.stray_packets += 1
                continue
            pending.discard(p.id)
            got[p.id] = st
            if st.alert:
                self._alerts.add(p.id)

    # ------------------------------------------------------------------ words

    def _joint_index(self, joint: str) -> int:
        try:
            return self.joint_names.index(joint)
        except ValueError:
            raise ValueError(f"{self.name}: no joint {joint!r} on this bus") from None

    def _who(self, sid: int) -> str:
        i = self._index.get(sid)
        return f"id {sid}" if i is None else f"id {sid} (joint {self._joints[i].name})"

    def _failure_text(
        self, todo: Sequence[int], reasons: dict[int, str], last: str, what: str
    ) -> str:
        tries = self.retries + 1
        parts = [f"servo {self._who(s)}: {reasons.get(s, last)}" for s in todo]
        return (
            f"{what}: no valid status on port {self.url} after {tries} attempt"
            f"{'s' if tries > 1 else ''}: {'; '.join(parts)}"
        )


def _id_ranges(ids: Sequence[int]) -> str:
    s = sorted(ids)
    if s and s == list(range(s[0], s[-1] + 1)) and len(s) > 2:
        return f"{s[0]}..{s[-1]}"
    return ", ".join(str(i) for i in s)


def _resolve_joints(
    description: RobotDescription,
    calibration: RobotCalibration | Iterable[JointCalibration] | None,
    joint_names: Sequence[str] | None,
) -> tuple[_Joint, ...]:
    by_name = {j.name: j for j in description.joints}
    cals: dict[str, JointCalibration] = {}
    if calibration is not None:
        entries = calibration.joints if isinstance(calibration, RobotCalibration) else calibration
        cals = {c.joint: c for c in entries}
    if joint_names is not None:
        names = tuple(joint_names)
    elif cals:
        names = tuple(n for n in by_name if n in cals) + tuple(n for n in cals if n not in by_name)
    else:
        names = tuple(j.name for j in description.joints if j.servo_id is not None)
    servo = description.servo
    out: list[_Joint] = []
    seen: dict[int, str] = {}
    for name in names:
        joint = by_name.get(name)
        if joint is None:
            raise CalibrationError(f"joint {name}: not in the description {description.name}")
        cal = cals.get(name)
        if cal is None:
            if calibration is not None:
                raise CalibrationError(f"joint {name}: the calibration has no entry for it")
            if joint.servo_id is None:
                raise CalibrationError(f"joint {name}: no servo_id in {description.source}")
            if servo is None:
                raise CalibrationError(
                    f"joint {name}: no servo model (no [servo] table in {description.source})"
                )
            cal = JointCalibration(
                name,
                "dynamixel",
                joint.servo_id,
                servo.model,
                1,
                0.0,
                joint.lower_rad,
                joint.upper_rad,
            )
        else:
            lower = max(cal.lower_rad, joint.lower_rad)
            upper = min(cal.upper_rad, joint.upper_rad)
            if not lower < upper:
                raise CalibrationError(
                    f"joint {name}: calibrated range {cal.lower_rad}..{cal.upper_rad} does not "
                    f"overlap the description's {joint.lower_rad}..{joint.upper_rad}"
                )
            cal = JointCalibration(
                cal.joint,
                cal.bus,
                cal.servo_id,
                cal.model,
                cal.direction,
                cal.zero_offset_rad,
                lower,
                upper,
            )
        if cal.servo_id in seen:
            raise CalibrationError(
                f"joint {name}: servo id {cal.servo_id} is also joint {seen[cal.servo_id]}"
            )
        seen[cal.servo_id] = name
        try:
            spec = model_spec(cal.model)
        except KeyError as exc:
            raise CalibrationError(f"joint {name}: {exc.args[0]}") from None
        moved = [
            item
            for item in _USED_ITEMS
            if (spec.item(item).address, spec.item(item).size)
            != (_REFERENCE.item(item).address, _REFERENCE.item(item).size)
        ]
        if moved:
            raise CalibrationError(
                f"joint {name}: the {spec.name} has {', '.join(moved)} elsewhere than the "
                "X-series layout this bus drives"
            )
        units = spec.units
        stall, kt = units.stall_torque_nm, units.torque_constant_nm_per_a
        if servo is not None and servo.model == spec.name:
            stall = servo.stall_torque_nm
            if math.isfinite(servo.torque_constant_nm_per_a):
                kt = servo.torque_constant_nm_per_a
        out.append(_Joint(name, cal.servo_id, spec, cal, stall, kt))
    return tuple(out)
