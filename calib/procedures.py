"""Calibration procedures, written against the HAL only: they run on any backend.

Every procedure takes the devices (:class:`~robot_runtime.hal.ServoBus`,
:class:`~robot_runtime.hal.ForceTorqueSensor`), callables for what the operator does
(``confirm``, ``advance``), and an optional ``progress`` callable that receives a
:class:`Progress` at each step (for a live display).  They never print, sleep or read a clock:
pacing belongs to the callables (on hardware ``advance`` waits one display period; in the sim
it moves the joint).  Each returns new frozen calibration data; nothing is saved
(:func:`calib.fileio.save_calibration` does that).

Raw servo angles.  A servo bus reports *joint* angles, through the calibration its driver was
opened with (the *active* calibration; the simulated bus reports the model's joint angles, i.e.
servo frame == joint frame).  The procedures need the servo's own angle (servo frame), obtained
in one of two ways:

* ``raw_angles``: a callable returning the servo angles (rad, servo frame), one per joint of
  ``bus.joint_names``, e.g. a driver's read that skips its calibration;
* otherwise each reading is mapped back through the active calibration:
  ``servo_rad = joint_to_servo(active.joint(name), position_rad)``, exact for any calibration
  the driver applies with :func:`~calib.model.servo_to_joint`.

Order on a new unit: :func:`capture_zero`, then :func:`sweep_ranges` (ranges are joint-frame,
so they are recorded through the new zero), :func:`calibrate_ft`, save, reopen the drivers with
the saved file, then :func:`verify`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from calib.model import (
    CalibrationError,
    FtCalibration,
    JointCalibration,
    RobotCalibration,
    joint_to_servo,
    servo_to_joint,
)
from robot_runtime.description import RobotDescription
from robot_runtime.hal import ForceTorqueSensor, Lifecycle, ServoBus

FloatArray = NDArray[np.float64]

#: The axes of a wrench as :class:`Progress` values name them.
WRENCH_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


class CalibrationAbortedError(CalibrationError):
    """The operator did not confirm a step; nothing was changed."""


@dataclass(frozen=True, slots=True)
class Progress:
    """One step of a procedure, for a live display.

    Attributes:
        procedure: ``"capture_zero"``, ``"sweep_ranges"``, ``"calibrate_ft"`` or ``"verify"``.
        step: what is happening: ``"torque off"``, ``"waiting for the operator"``,
            ``"sampling"``, ``"sweeping"``, ``"checking"``, ``"done"``.
        joint: the joint concerned (the one being swept or checked), else ``None``.
        done: readings (or joints) done so far in this step.
        total: how many there will be; 0 when the operator decides (a sweep).
        values: the latest values: servo angle (rad, servo frame) per joint while capturing
            the zero, joint angle (rad, the new joint frame) of the joint being swept, the
            mean raw wrench per axis (:data:`WRENCH_AXES`, N and N·m) while taring.
        ranges: while sweeping, the ``(min, max)`` seen per joint so far (rad, joint frame).
        message: a sentence for the operator.
    """

    procedure: str
    step: str
    joint: str | None = None
    done: int = 0
    total: int = 0
    values: Mapping[str, float] = field(default_factory=dict)
    ranges: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    message: str = ""


ProgressCallback = Callable[[Progress], None]
RawAngles = Callable[[], "FloatArray | Sequence[float]"]


@runtime_checkable
class ServoScanner(Protocol):
    """A bus that can tell which servos answer (a driver's ping scan); :func:`verify` uses it
    when the bus has it."""

    def scan_servos(self) -> Mapping[int, str]:
        """The ids of the servos that answer on the bus, each with its model name."""
        ...


def _emit(progress: ProgressCallback | None, p: Progress) -> None:
    if progress is not None:
        progress(p)


def _torque_off(bus: ServoBus, procedure: str, progress: ProgressCallback | None) -> None:
    """Torque off for hands-on work: ACTIVE -> INACTIVE; INACTIVE stays."""
    if bus.state is Lifecycle.ACTIVE:
        bus.deactivate()
    if bus.state is not Lifecycle.INACTIVE:
        raise CalibrationError(
            f"{bus.name}: {procedure} needs the bus configured (torque off), "
            f"it is {bus.state.value}"
        )
    _emit(progress, Progress(procedure, "torque off", message="torque is off"))


def _bus_joints(bus: ServoBus, joints: Sequence[str] | None) -> tuple[str, ...]:
    names = tuple(bus.joint_names if joints is None else joints)
    for name in names:
        if name not in bus.joint_names:
            raise CalibrationError(f"joint {name}: not on {bus.name}")
    if len(set(names)) != len(names):
        raise CalibrationError(f"joints listed twice: {', '.join(names)}")
    if not names:
        raise CalibrationError(f"{bus.name}: no joint to calibrate")
    return names


class _ServoAngles:
    """Reads servo angles (rad, servo frame) of the bus's joints, one way or the other (see
    the module docstring); joints outside ``needed`` that the active calibration lacks read
    NaN."""

    def __init__(
        self,
        bus: ServoBus,
        active: RobotCalibration,
        raw_angles: RawAngles | None,
        needed: Sequence[str],
    ) -> None:
        self.bus = bus
        self.raw_angles = raw_angles
        self.n = len(bus.joint_names)
        self.cal: list[JointCalibration | None] = []
        if raw_angles is None:
            for name in needed:
                active.joint(name)  # raises, naming the joint
            by_name = {j.joint: j for j in active.joints}
            self.cal = [by_name.get(name) for name in bus.joint_names]
        self.out = np.zeros(self.n)

    def read(self) -> FloatArray:
        if self.raw_angles is not None:
            raw = np.asarray(self.raw_angles(), dtype=np.float64)
            if raw.shape != (self.n,):
                raise CalibrationError(
                    f"{self.bus.name}: raw_angles() gave {raw.size} values for "
                    f"{self.n} joints ({', '.join(self.bus.joint_names)})"
                )
            self.out[:] = raw
            return self.out
        return self.convert(self.bus.read().position_rad)

    def convert(self, position: FloatArray) -> FloatArray:
        """Servo angles of reported joint angles, through the active calibration."""
        for i, jc in enumerate(self.cal):
            self.out[i] = math.nan if jc is None else joint_to_servo(jc, float(position[i]))
        return self.out


def _check_finite(bus: ServoBus, angles: FloatArray, idx: Sequence[int]) -> None:
    bad = [bus.joint_names[i] for i in idx if not math.isfinite(float(angles[i]))]
    if bad:
        raise CalibrationError(
            f"{', '.join('joint ' + b for b in bad)}: no position from the servo (NaN): "
            "is it connected and powered?"
        )


def capture_zero(
    bus: ServoBus,
    joints: Sequence[str] | None = None,
    *,
    calibration: RobotCalibration,
    confirm: Callable[[], bool],
    active: RobotCalibration | None = None,
    samples: int = 10,
    max_spread_rad: float = 0.01,
    raw_angles: RawAngles | None = None,
    progress: ProgressCallback | None = None,
) -> RobotCalibration:
    """Capture each joint's zero offset: the servo angle with the robot in its zero pose.

    Steps: torque off (the bus goes INACTIVE); ``confirm()`` is called while the operator
    puts the robot in its zero pose (the description's zero: limbs straight down) and must
    return ``True``; ``samples`` servo angles are read (see the module docstring for how) and
    their mean becomes ``zero_offset_rad`` of each joint.  Directions and ranges are kept.

    Args:
        bus: the servo bus (configured; ACTIVE is switched off).
        joints: the joints to capture (default: all of the bus's).
        calibration: the calibration to update; also the active one unless ``active``.
        confirm: asks the operator; anything but ``True`` aborts.
        active: the calibration the bus reports joint angles through (default
            ``calibration``); unused with ``raw_angles``.
        samples: readings to average (>= 1).
        max_spread_rad: largest max-min of a joint's readings; beyond it the joint moved.
        raw_angles: callable giving servo angles directly (see the module docstring).
        progress: receives a :class:`Progress` at each step.

    Returns:
        ``calibration`` with the new offsets (``created`` ``None``: not saved).

    Raises:
        CalibrationAbortedError: the operator did not confirm.
        CalibrationError: a joint is unknown, read NaN, or moved during the capture (the
            message names it), or the bus is not configured.
        HalError: the bus failed.
    """
    if samples < 1:
        raise ValueError(f"capture_zero needs at least one sample, got {samples}")
    names = _bus_joints(bus, joints)
    for name in names:
        calibration.joint(name)
    reader = _ServoAngles(bus, calibration if active is None else active, raw_angles, names)
    proc = "capture_zero"
    _torque_off(bus, proc, progress)
    _emit(
        progress,
        Progress(
            proc,
            "waiting for the operator",
            total=samples,
            message="put the robot in its zero pose (limbs straight down), then confirm",
        ),
    )
    if confirm() is not True:
        raise CalibrationAbortedError("capture_zero: the operator did not confirm the zero pose")
    idx = [bus.joint_names.index(n) for n in names]
    total = np.zeros(len(names))
    lo = np.full(len(names), math.inf)
    hi = np.full(len(names), -math.inf)
    for k in range(samples):
        angles = reader.read()
        _check_finite(bus, angles, idx)
        picked = angles[idx]
        total += picked
        np.minimum(lo, picked, out=lo)
        np.maximum(hi, picked, out=hi)
        _emit(
            progress,
            Progress(
                proc,
                "sampling",
                done=k + 1,
                total=samples,
                values={n: float(v) for n, v in zip(names, picked, strict=True)},
            ),
        )
    moved = [
        f"joint {n} ({hi[i] - lo[i]:.4f} rad)"
        for i, n in enumerate(names)
        if hi[i] - lo[i] > max_spread_rad
    ]
    if moved:
        raise CalibrationError(
            f"capture_zero: {', '.join(moved)} moved during the capture (more than "
            f"{max_spread_rad} rad): hold the robot still in its zero pose and capture again"
        )
    mean = total / samples
    result = calibration
    for i, name in enumerate(names):
        result = result.with_joint(replace(result.joint(name), zero_offset_rad=float(mean[i])))
    _emit(progress, Progress(proc, "done", done=samples, total=samples, message="zero captured"))
    return result


def sweep_ranges(
    bus: ServoBus,
    joints: Sequence[str] | None = None,
    *,
    calibration: RobotCalibration,
    advance: Callable[[str, int], bool],
    active: RobotCalibration | None = None,
    min_span_rad: float = 0.05,
    max_readings: int = 1_000_000,
    raw_angles: RawAngles | None = None,
    progress: ProgressCallback | None = None,
) -> RobotCalibration:
    """Record each joint's range from the readings while the operator moves it, torque off.

    Steps: torque off; for each joint in turn, ``advance(joint, n)`` is called before the
    ``n``-th reading (n = 0, 1, ...): the operator (or, in a test, a callable that moves the
    joint) moves the joint through its whole range, ``advance`` returns ``True`` while the
    sweep of that joint goes on and ``False`` when it is done.  Each reading is turned into the
    joint angle of ``calibration`` (servo angle, then ``servo_to_joint``), and the least and
    greatest seen become ``lower_rad`` and ``upper_rad``.  A :class:`Progress` with the range
    seen so far goes out after each reading.

    Args:
        bus: the servo bus (configured; ACTIVE is switched off).
        joints: the joints to sweep, in this order (default: all of the bus's).
        calibration: the calibration to update (its zero offsets and directions define the
            joint frame of the ranges); also the active one unless ``active``.
        advance: ``advance(joint, n) -> bool``, see above (paces the sweep).
        active: the calibration the bus reports through (default ``calibration``).
        min_span_rad: a joint whose range seen is narrower did not move: refused.
        max_readings: readings per joint after which the sweep is refused (a stuck
            ``advance``).
        raw_angles: callable giving servo angles directly (see the module docstring).
        progress: receives a :class:`Progress` after each reading.

    Returns:
        ``calibration`` with the recorded ranges (``created`` ``None``: not saved).  Ranges
        are what was seen: :func:`calib.fileio.save_calibration` with the description refuses
        one beyond the description's limits.

    Raises:
        CalibrationError: a joint is unknown, read NaN, did not move far enough, or was not
            read at all (the message names it); the bus is not configured.
        HalError: the bus failed.
    """
    names = _bus_joints(bus, joints)
    for name in names:
        calibration.joint(name)
    reader = _ServoAngles(bus, calibration if active is None else active, raw_angles, names)
    proc = "sweep_ranges"
    _torque_off(bus, proc, progress)
    seen: dict[str, tuple[float, float]] = {}
    result = calibration
    for name in names:
        jc = calibration.joint(name)
        i = bus.joint_names.index(name)
        lo, hi = math.inf, -math.inf
        _emit(
            progress,
            Progress(
                proc,
                "waiting for the operator",
                joint=name,
                ranges=dict(seen),
                message=f"move joint {name} slowly through its whole range",
            ),
        )
        n = 0
        while advance(name, n):
            if n >= max_readings:
                raise CalibrationError(
                    f"joint {name}: sweep not finished after {max_readings} readings"
                )
            angles = reader.read()
            _check_finite(bus, angles, (i,))
            q = servo_to_joint(jc, float(angles[i]))
            lo, hi = min(lo, q), max(hi, q)
            n += 1
            seen[name] = (lo, hi)
            _emit(
                progress,
                Progress(proc, "sweeping", joint=name, done=n, values={name: q}, ranges=dict(seen)),
            )
        if n == 0:
            raise CalibrationError(f"joint {name}: no reading taken (the sweep ended at once)")
        if hi - lo < min_span_rad:
            raise CalibrationError(
                f"joint {name}: moved only {hi - lo:.4f} rad (at least {min_span_rad} rad "
                "expected): sweep it through its whole range"
            )
        result = result.with_joint(replace(result.joint(name), lower_rad=lo, upper_rad=hi))
    _emit(progress, Progress(proc, "done", done=len(names), total=len(names), ranges=dict(seen)))
    return result


def calibrate_ft(
    sensor: ForceTorqueSensor,
    samples: int,
    *,
    calibration: FtCalibration,
    max_std_force_n: float = 0.5,
    max_std_torque_nm: float = 0.05,
    progress: ProgressCallback | None = None,
) -> FtCalibration:
    """Tare: the bias that makes the unloaded sensor read zero.

    ``samples`` untared readings (:meth:`~robot_runtime.hal.ForceTorqueSensor.read_raw`, N and
    N·m, computed by the driver through ``calibration``) are averaged with the bar unloaded
    (held by nothing but the robot's hands).  The raw values they came from are
    ``bias + matrix⁻¹ @ wrench``, so the new bias is ``bias + matrix⁻¹ @ mean``: through the
    returned calibration, that mean reads zero.  The sensor's own HAL bias is not touched.

    Args:
        sensor: the F/T sensor (configured).
        samples: readings to average (>= 1).
        calibration: the calibration the sensor's readings were computed through.
        max_std_force_n, max_std_torque_nm: largest standard deviation of any axis over the
            samples; beyond it the bar was touched or moving.
        progress: receives a :class:`Progress` after each reading.

    Returns:
        ``calibration`` with the new bias.

    Raises:
        ValueError: ``samples`` < 1.
        CalibrationError: a reading was not finite, the load was not steady, or the matrix
            is singular (the message names the sensor).
        HalError: the sensor failed.
    """
    if samples < 1:
        raise ValueError(f"calibrate_ft needs at least one sample, got {samples}")
    proc = "calibrate_ft"
    who = f"F/T sensor {calibration.serial} ({sensor.name})"
    _emit(
        progress,
        Progress(proc, "waiting for the operator", total=samples, message="hands off the bar"),
    )
    data = np.zeros((samples, 6))
    for k in range(samples):
        w = sensor.read_raw()
        data[k, :3] = w.force_n
        data[k, 3:] = w.torque_nm
        if not np.all(np.isfinite(data[k])):
            raise CalibrationError(f"{who}: reading {k} is not finite: {data[k].tolist()}")
        mean_so_far = data[: k + 1].mean(axis=0)
        _emit(
            progress,
            Progress(
                proc,
                "sampling",
                done=k + 1,
                total=samples,
                values={a: float(v) for a, v in zip(WRENCH_AXES, mean_so_far, strict=True)},
            ),
        )
    std = data.std(axis=0)
    if np.any(std[:3] > max_std_force_n) or np.any(std[3:] > max_std_torque_nm):
        raise CalibrationError(
            f"{who}: the load was not steady during the tare (standard deviation "
            f"{np.round(std, 4).tolist()}, limits {max_std_force_n} N / {max_std_torque_nm} "
            "N·m): keep the bar still and untouched, then tare again"
        )
    mean = data.mean(axis=0)
    try:
        shift = np.linalg.solve(np.asarray(calibration.matrix, dtype=np.float64), mean)
    except np.linalg.LinAlgError as exc:
        raise CalibrationError(f"{who}: the matrix is singular") from exc
    bias = tuple(float(b + s) for b, s in zip(calibration.bias, shift, strict=True))
    _emit(progress, Progress(proc, "done", done=samples, total=samples, message="tared"))
    return replace(calibration, bias=bias)


# ---------------------------------------------------------------------- verify


@dataclass(frozen=True, slots=True)
class JointCheck:
    """What :func:`verify` found for one joint.

    Attributes:
        joint: the joint.
        problems: each difference between the file and the servo, in words (empty: ok).
        servo_id: the file's servo id (``None``: no entry in the file).
        expected_servo_id: the description's (``None``: it gives none).
        model: the file's servo model (``""``: no entry).
        found_model: the model the bus reported at that id (``None``: the bus cannot scan, or
            nothing answered).
        position_rad: present position in the file's joint frame (NaN: not read).
        lower_rad, upper_rad: the file's range (NaN: no entry).
        zero_offset_rad: the file's zero offset (NaN: no entry).
    """

    joint: str
    problems: tuple[str, ...]
    servo_id: int | None
    expected_servo_id: int | None
    model: str
    found_model: str | None
    position_rad: float
    lower_rad: float
    upper_rad: float
    zero_offset_rad: float

    @property
    def ok(self) -> bool:
        """No problem found."""
        return not self.problems


@dataclass(frozen=True, slots=True)
class VerifyReport:
    """The result of :func:`verify`: one :class:`JointCheck` per joint (description order,
    then entries of the file that are not description joints) and robot-level problems."""

    robot_id: str
    checks: tuple[JointCheck, ...]
    problems: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """Everything matches."""
        return not self.problems and all(c.ok for c in self.checks)

    @property
    def failed(self) -> tuple[str, ...]:
        """Names of the joints with a problem."""
        return tuple(c.joint for c in self.checks if not c.ok)

    def check(self, joint: str) -> JointCheck:
        """The check of one joint.

        Raises:
            KeyError: no such joint in the report.
        """
        for c in self.checks:
            if c.joint == joint:
                return c
        raise KeyError(f"the verify report of {self.robot_id} has no joint {joint}")

    def summary(self) -> str:
        """The report in words, one line per problem, naming the joint (or ``ok``)."""
        lines = [f"calibration {self.robot_id}: " + ("ok" if self.ok else "MISMATCH")]
        lines += [f"  {p}" for p in self.problems]
        for c in self.checks:
            lines += [f"  joint {c.joint}: {p}" for p in c.problems]
        return "\n".join(lines)


def verify(
    calibration: RobotCalibration,
    bus: ServoBus,
    description: RobotDescription,
    *,
    active: RobotCalibration | None = None,
    bus_key: str | None = None,
    position_tolerance_rad: float = 0.02,
    servo_span_rad: float = math.pi,
    raw_angles: RawAngles | None = None,
    progress: ProgressCallback | None = None,
) -> VerifyReport:
    """Compare a calibration with the servos on the bus and with the description, joint by
    joint.  Reads only: it never moves a joint nor changes the torque.

    For every description joint: it has an entry in the file; it is on the bus; its servo
    answers (a finite position, no hardware-error flags); the file's servo id equals the
    description's; the file's model equals the description's ``[servo]`` model; if the bus is
    a :class:`ServoScanner`, a servo answers at that id and its model is the file's; the
    present position (read through ``active``, expressed in the file's joint frame) lies in
    the recorded range widened by ``position_tolerance_rad``; the range lies within the
    description's limits; offset sanity: ``|zero_offset_rad|`` and the servo angles of both
    range ends lie within ``±servo_span_rad`` (the servo's own angle span); if ``bus_key`` is
    given, the file's ``bus`` is it.  Robot level: the file's ``robot`` is the description's
    name, and an entry for a joint the description does not have is reported.

    Args:
        calibration: the calibration to check (as loaded from its file).
        bus: the servo bus, configured (INACTIVE or ACTIVE).
        description: the robot description.
        active: the calibration the bus reports through (default ``calibration``: the driver
            was opened with this file).
        bus_key: the name of this bus in the hardware config.
        position_tolerance_rad: slack on the recorded range.
        servo_span_rad: half the servo's angle span (servo frame centred on 0).
        raw_angles: callable giving servo angles directly (see the module docstring).
        progress: receives a :class:`Progress` per joint checked.

    Raises:
        HalError: the bus cannot be read (not configured, or it failed).
    """
    proc = "verify"
    by_name = {j.joint: j for j in calibration.joints}
    on_bus = set(bus.joint_names)
    problems: list[str] = []
    if calibration.robot != description.name:
        problems.append(
            f"the file is for robot {calibration.robot!r}, the description is {description.name}"
        )
    reported = bus.read()
    flags = reported.error_flags.copy()
    positions = reported.position_rad.copy()
    source = calibration if active is None else active
    present = [n for n in bus.joint_names if any(j.joint == n for j in source.joints)]
    reader = _ServoAngles(bus, source, raw_angles, present)
    servo = (reader.read() if raw_angles is not None else reader.convert(positions)).copy()
    scan: Mapping[int, str] | None = None
    if isinstance(bus, ServoScanner):
        scan = dict(bus.scan_servos())
    expected_model = description.servo.model if description.servo is not None else None

    checks: list[JointCheck] = []
    total = len(description.joints)
    for k, dj in enumerate(description.joints):
        jc = by_name.get(dj.name)
        found: list[str] = []
        position = math.nan
        found_model: str | None = None
        if jc is None:
            found.append("no entry in the calibration file")
        if dj.name not in on_bus:
            found.append(f"not on {bus.name}")
        if jc is not None and dj.name in on_bus:
            i = bus.joint_names.index(dj.name)
            if not math.isfinite(float(servo[i])):
                found.append("servo not present: no position read (NaN)")
            else:
                position = servo_to_joint(jc, float(servo[i]))
                if not (
                    jc.lower_rad - position_tolerance_rad
                    <= position
                    <= jc.upper_rad + position_tolerance_rad
                ):
                    found.append(
                        f"present position {position:.4f} rad is outside the recorded range "
                        f"[{jc.lower_rad:.4f}, {jc.upper_rad:.4f}] rad (zero offset or "
                        "direction wrong, or the servo is on another joint?)"
                    )
            if int(flags[i]) != 0:
                found.append(f"servo reports hardware error flags 0x{int(flags[i]):02x}")
        if jc is not None:
            if dj.servo_id is not None and jc.servo_id != dj.servo_id:
                found.append(
                    f"servo id {jc.servo_id} in the file, {dj.servo_id} in the description"
                )
            if expected_model is not None and jc.model != expected_model:
                found.append(
                    f"model {jc.model!r} in the file, {expected_model!r} in the description"
                )
            if scan is not None:
                found_model = scan.get(jc.servo_id)
                if found_model is None:
                    found.append(f"no servo answers at id {jc.servo_id} on {bus.name}")
                elif found_model != jc.model:
                    found.append(
                        f"servo id {jc.servo_id} is a {found_model!r}, the file says {jc.model!r}"
                    )
            if bus_key is not None and jc.bus != bus_key:
                found.append(f"bus {jc.bus!r} in the file, this bus is {bus_key!r}")
            if jc.lower_rad < dj.lower_rad - 1e-9 or jc.upper_rad > dj.upper_rad + 1e-9:
                found.append(
                    f"range [{jc.lower_rad:.4f}, {jc.upper_rad:.4f}] rad exceeds the "
                    f"description's [{dj.lower_rad:.4f}, {dj.upper_rad:.4f}] rad"
                )
            if abs(jc.zero_offset_rad) > servo_span_rad:
                found.append(
                    f"zero offset {jc.zero_offset_rad:.4f} rad is beyond the servo's "
                    f"±{servo_span_rad:.4f} rad"
                )
            ends = sorted((joint_to_servo(jc, jc.lower_rad), joint_to_servo(jc, jc.upper_rad)))
            if ends[0] < -servo_span_rad or ends[1] > servo_span_rad:
                found.append(
                    f"the range needs servo angles [{ends[0]:.4f}, {ends[1]:.4f}] rad, beyond "
                    f"the servo's ±{servo_span_rad:.4f} rad (zero offset wrong?)"
                )
        checks.append(
            JointCheck(
                joint=dj.name,
                problems=tuple(found),
                servo_id=None if jc is None else jc.servo_id,
                expected_servo_id=dj.servo_id,
                model="" if jc is None else jc.model,
                found_model=found_model,
                position_rad=position,
                lower_rad=math.nan if jc is None else jc.lower_rad,
                upper_rad=math.nan if jc is None else jc.upper_rad,
                zero_offset_rad=math.nan if jc is None else jc.zero_offset_rad,
            )
        )
        _emit(progress, Progress(proc, "checking", joint=dj.name, done=k + 1, total=total))
    known = set(description.joint_names)
    for jc in calibration.joints:
        if jc.joint not in known:
            checks.append(
                JointCheck(
                    joint=jc.joint,
                    problems=(f"not a joint of robot {description.name}",),
                    servo_id=jc.servo_id,
                    expected_servo_id=None,
                    model=jc.model,
                    found_model=None,
                    position_rad=math.nan,
                    lower_rad=jc.lower_rad,
                    upper_rad=jc.upper_rad,
                    zero_offset_rad=jc.zero_offset_rad,
                )
            )
    report = VerifyReport(calibration.robot_id, tuple(checks), tuple(problems))
    _emit(progress, Progress(proc, "done", done=total, total=total))
    return report


# ---------------------------------------------------------------------- one joint


def recalibrate_joint(
    cal: RobotCalibration,
    joint: str,
    *,
    bus: ServoBus | None = None,
    confirm: Callable[[], bool] | None = None,
    advance: Callable[[str, int], bool] | None = None,
    active: RobotCalibration | None = None,
    samples: int = 10,
    raw_angles: RawAngles | None = None,
    progress: ProgressCallback | None = None,
    bus_name: str | None = None,
    servo_id: int | None = None,
    model: str | None = None,
    direction: int | None = None,
    zero_offset_rad: float | None = None,
    lower_rad: float | None = None,
    upper_rad: float | None = None,
) -> RobotCalibration:
    """A new calibration in which only ``joint`` changed (a replaced servo, a slipped horn).

    In order: the explicit fields given (``bus_name``, ``servo_id``, ``model``,
    ``direction``, ``zero_offset_rad``, ``lower_rad``, ``upper_rad``) replace the file's;
    then, with ``bus`` and ``confirm``, the zero of this joint alone is captured
    (:func:`capture_zero`); then, with ``bus`` and ``advance``, its range alone is swept
    (:func:`sweep_ranges`, in the new zero's frame).  ``active`` is the calibration the bus
    reports through (default ``cal``).  A servo replaced by one mounted differently: give its
    ``servo_id`` / ``direction`` and capture its zero.

    Raises:
        CalibrationError: the joint has no entry, a field is invalid (the message names the
            joint), ``confirm`` or ``advance`` without ``bus``, or a procedure failed.
        ValueError: ``zero_offset_rad`` given together with ``confirm``, or a range bound
            together with ``advance`` (one source per value).
    """
    base = cal.joint(joint)
    if (confirm is not None or advance is not None) and bus is None:
        raise CalibrationError(f"joint {joint}: capturing or sweeping needs the bus")
    if zero_offset_rad is not None and confirm is not None:
        raise ValueError(f"joint {joint}: give zero_offset_rad or capture it, not both")
    if (lower_rad is not None or upper_rad is not None) and advance is not None:
        raise ValueError(f"joint {joint}: give the range or sweep it, not both")
    updated = JointCalibration(  # validated by __post_init__ (errors name the joint)
        joint=joint,
        bus=base.bus if bus_name is None else bus_name,
        servo_id=base.servo_id if servo_id is None else servo_id,
        model=base.model if model is None else model,
        direction=base.direction if direction is None else direction,
        zero_offset_rad=base.zero_offset_rad if zero_offset_rad is None else zero_offset_rad,
        lower_rad=base.lower_rad if lower_rad is None else lower_rad,
        upper_rad=base.upper_rad if upper_rad is None else upper_rad,
    )
    result = cal if updated == base else cal.with_joint(updated)
    reporting = cal if active is None else active
    if bus is not None and confirm is not None:
        result = capture_zero(
            bus,
            (joint,),
            calibration=result,
            confirm=confirm,
            active=reporting,
            samples=samples,
            raw_angles=raw_angles,
            progress=progress,
        )
    if bus is not None and advance is not None:
        result = sweep_ranges(
            bus,
            (joint,),
            calibration=result,
            advance=advance,
            active=reporting,
            raw_angles=raw_angles,
            progress=progress,
        )
    return result
