"""The calibration file: one versioned TOML file per robot unit, validated on load and on save.

Format 1 (every key is described in ``docs/calibration.md``)::

    [calibration]
    format = 1                      # this module reads format 1 only; newer ones are refused
    robot_id = "small14-sim"        # the unit
    robot = "small14"               # the robot description it calibrates
    created = 2025-01-01T12:00:00+00:00   # TOML offset date-time (or an ISO 8601 string)

    [[joints]]                      # one per joint
    joint = "J1"                    # joint name in the description
    bus = "servo"                   # bus it is on (a key of the hardware config)
    servo_id = 1                    # id on that bus, 0..2047
    model = "XL430-W250"            # servo model
    direction = 1                   # +1: servo turns with the joint axis, -1: against it
    zero_offset_rad = 0.0           # servo angle (servo frame) at the joint's zero
    lower_rad = -0.6                # joint range (joint frame), lower < upper
    upper_rad = 0.6

    [[ft]]                          # one per force/torque sensor (optional)
    serial = "FT12345"
    model = "FT300"
    bias = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]      # sensor units, subtracted first
    matrix = [[1.0, 0.0, ...], ...]            # 6 rows of 6: raw -> (N, N, N, N·m, N·m, N·m)

Every error is a :class:`CalibrationFileError` (both a
:class:`~calib.model.CalibrationError` and a :class:`~robot_runtime.errors.ConfigError`)
naming the file, the joint or sensor, the dotted key and the value.

Saving is atomic (a temporary file in the same folder, fsync, ``os.replace``, fsync of the
folder) and keeps the previous file as ``NAME.YYYYmmdd-HHMMSS.bak.toml`` beside it (UTC time
of the save).  What is saved is first rendered and parsed back with the loader: a calibration
that would not load (or would not load identically) is refused and nothing is touched.
Floats are written with ``repr``, so a save and a load give back exactly the same values.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import tempfile
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from calib.model import CalibrationError, FtCalibration, JointCalibration, RobotCalibration
from robot_runtime.config import Table, config_roots
from robot_runtime.description import RobotDescription
from robot_runtime.errors import ConfigError

#: The format this module reads and writes.
FORMAT_VERSION = 1
#: Folder of calibration files under a configs root (``configs/calibration/NAME.toml``).
CALIBRATION_KIND = "calibration"
#: Bound of every angle in the file (rad): a joint range or an offset beyond a full turn
#: either way is a unit mistake (degrees written as radians).
MAX_ANGLE_RAD = 2.0 * math.pi
#: Highest servo id accepted: covers Dynamixel (0..252) and 11-bit CAN ids (0..2047).
MAX_SERVO_ID = 2047
#: Largest condition number of an F/T matrix (beyond it the matrix is treated as singular).
MAX_FT_CONDITION = 1e12
#: Slack (rad) when comparing a range with the description's limits (float rounding only).
LIMIT_SLACK_RAD = 1e-9
#: Allowed characters of ``robot_id`` (it names files and key prefixes).
ROBOT_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


class CalibrationFileError(CalibrationError, ConfigError):
    """A calibration file (or a calibration about to be saved) is invalid.

    Attributes:
        path: the file.
        key: dotted key in the file (``joints[2].servo_id``), empty for the whole file.
        value: the offending value as written, or ``None``.
        reason: what is wrong, in words.
        joint: the joint concerned, if any.
        sensor: the F/T sensor's serial concerned, if any.
    """

    def __init__(
        self,
        path: str,
        key: str,
        value: object,
        reason: str,
        *,
        joint: str | None = None,
        sensor: str | None = None,
    ) -> None:
        self.path = path
        self.key = key
        self.value = value
        self.reason = reason
        self.joint = joint
        self.sensor = sensor
        parts = [path]
        if joint is not None:
            parts.append(f"joint {joint}")
        if sensor is not None:
            parts.append(f"F/T sensor {sensor}")
        where = ": ".join(parts)
        if key:
            where += f": {key}"
        shown = "" if value is None else f" = {value!r}"
        Exception.__init__(self, f"{where}{shown}: {reason}")


@contextlib.contextmanager
def _naming(joint: str | None = None, sensor: str | None = None) -> Iterator[None]:
    """Turn a :class:`ConfigError` raised inside into a :class:`CalibrationFileError` that
    names the joint or sensor."""
    try:
        yield
    except CalibrationFileError:
        raise
    except ConfigError as exc:
        raise CalibrationFileError(
            exc.path, exc.key, exc.value, exc.reason, joint=joint, sensor=sensor
        ) from exc


class _FtTable(Table):
    """:class:`Table` of one ``[[ft]]`` entry, with a getter for the 6x6 matrix."""

    def matrix(self, key: str, rows: int, cols: int) -> tuple[tuple[float, ...], ...]:
        """``rows`` lists of ``cols`` finite numbers."""
        raw = self._raw(key, None)
        if raw is None:
            raise self.error(key, None, "missing (required)")
        if not isinstance(raw, list) or len(raw) != rows:
            raise self.error(key, raw, f"must be {rows} rows of {cols} numbers")
        out: list[tuple[float, ...]] = []
        for r, row in enumerate(raw):
            if not isinstance(row, list) or len(row) != cols:
                raise self.error(f"{key}[{r}]", row, f"must be a list of {cols} numbers")
            out.append(
                tuple(
                    self._check_number(f"{key}[{r}][{c}]", v, False, False, None, None)
                    for c, v in enumerate(row)
                )
            )
        return tuple(out)


# ---------------------------------------------------------------------- finding files


def resolve_calibration(name_or_path: str | os.PathLike[str]) -> Path:
    """The file of a calibration given by path (``my/unit.toml``) or by robot id
    (``small14-sim``: ``configs/calibration/small14-sim.toml`` in the config roots of
    :func:`robot_runtime.config.config_roots`).

    Raises:
        CalibrationFileError: no such file (the message lists the known ids).
    """
    text = os.fspath(name_or_path)
    candidate = Path(text)
    if (
        isinstance(name_or_path, os.PathLike)
        or candidate.suffix == ".toml"
        or "/" in text
        or os.sep in text
    ):
        if candidate.is_file():
            return candidate
        raise CalibrationFileError(text, "", None, "no such calibration file")
    for root in config_roots():
        path = root / CALIBRATION_KIND / f"{text}.toml"
        if path.is_file():
            return path
    known = sorted(
        {
            p.name.removesuffix(".toml")
            for root in config_roots()
            for p in (root / CALIBRATION_KIND).glob("*.toml")
            if not p.name.endswith(".bak.toml")
        }
    )
    raise CalibrationFileError(
        f"<calibration {text}>", "", None, f"unknown robot id; known: {', '.join(known) or 'none'}"
    )


# ---------------------------------------------------------------------- loading


def load_calibration(
    path: str | os.PathLike[str], description: RobotDescription | None = None
) -> RobotCalibration:
    """Load and validate a calibration file (a path, or a robot id: see
    :func:`resolve_calibration`).

    Checks: TOML syntax; the format version (a newer one is refused); every key's type, sign,
    finiteness and bounds; no unknown key; at least one joint, no joint twice, no servo id
    twice on one bus, no sensor serial twice, no singular F/T matrix.  With ``description``:
    ``robot`` is its name, every description joint has an entry and no entry is foreign,
    servo ids equal the description's ``servo_id`` where it gives one, ranges lie within its
    limits.

    Raises:
        CalibrationFileError: the file is missing, unreadable or invalid; the message names
            the file, the joint or sensor, the key and the value.
    """
    file = resolve_calibration(path)
    try:
        text = file.read_bytes().decode("utf-8")
    except OSError as exc:
        raise CalibrationFileError(
            str(file), "", None, f"cannot read the file: {exc.strerror}"
        ) from exc
    except UnicodeDecodeError as exc:
        raise CalibrationFileError(str(file), "", None, f"not UTF-8 text: {exc}") from exc
    return parse_calibration(text, str(file), description)


def parse_calibration(
    text: str, source: str, description: RobotDescription | None = None
) -> RobotCalibration:
    """Validate the text of a calibration file (see :func:`load_calibration`); ``source``
    names it in messages."""
    try:
        data: dict[str, Any] = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationFileError(source, "", None, f"malformed TOML: {exc}") from exc
    # Read apart from the Table getters (date-time, matrix): taken out so that finish()
    # does not report them as unknown.
    ft_raw = data.pop("ft", None)
    head_raw = data.get("calibration")
    created_raw = head_raw.pop("created", None) if isinstance(head_raw, dict) else None
    root = Table(data, source, "")
    with _naming():
        head = root.table("calibration")
        version = head.integer("format")
        if version > FORMAT_VERSION:
            raise head.error(
                "format",
                version,
                f"format {version} is newer than this program reads ({FORMAT_VERSION}): "
                "update robot-runtime, or restore a backup written in format "
                f"{FORMAT_VERSION}",
            )
        if version < 1:
            raise head.error(
                "format", version, f"unknown format (this program reads {FORMAT_VERSION})"
            )
        robot_id = head.text("robot_id")
        if not ROBOT_ID_PATTERN.fullmatch(robot_id):
            raise head.error(
                "robot_id", robot_id, "must be letters, digits, '.', '_' or '-' (not first)"
            )
        robot = head.text("robot")
        if not robot:
            raise head.error("robot", robot, "must name the robot description")
        if description is not None and robot != description.name:
            raise head.error(
                "robot", robot, f"this calibration is not for robot {description.name}"
            )
        created = _created(head, created_raw)
        head.finish()
        if not root.has("joints"):
            raise root.error("joints", None, "missing: at least one [[joints]] entry is needed")
        joint_tables = list(root.tables("joints"))
    if not joint_tables:
        raise CalibrationFileError(source, "joints", None, "at least one [[joints]] is needed")
    joints = tuple(_joint(t) for t in joint_tables)
    _check_unique(source, joints)
    ft = _ft_entries(ft_raw, source)
    with _naming():
        root.finish()
    cal = RobotCalibration(robot_id, version, joints, ft, robot, created)
    if description is not None:
        _check_against(cal, description, source)
    return cal


def _created(head: Table, raw: object) -> datetime:
    """``calibration.created``: a TOML offset date-time, or an ISO 8601 string with offset.
    (Read from the parsed data directly: :class:`Table` has no date-time getter.)"""
    if raw is None:
        raise head.error("created", None, "missing (required)")
    stamp: datetime
    if isinstance(raw, datetime):
        stamp = raw
    elif isinstance(raw, str):
        try:
            stamp = datetime.fromisoformat(raw)
        except ValueError:
            raise head.error("created", raw, "must be an ISO 8601 date and time") from None
    else:
        raise head.error("created", raw, "must be a date-time (ISO 8601)")
    if stamp.tzinfo is None or stamp.utcoffset() is None:
        raise head.error("created", raw, "must include a UTC offset (e.g. +00:00 or Z)")
    return stamp


def _joint(t: Table) -> JointCalibration:
    with _naming():
        name = _name(t, "joint")
    with _naming(joint=name):
        bus = _name(t, "bus")
        servo_id = t.integer("servo_id", lo=0)
        if servo_id > MAX_SERVO_ID:
            raise t.error("servo_id", servo_id, f"must be <= {MAX_SERVO_ID}")
        model = _name(t, "model")
        direction = t.integer("direction")
        if direction not in (1, -1):
            raise t.error("direction", direction, "must be +1 or -1")
        zero = t.number("zero_offset_rad", lo=-MAX_ANGLE_RAD, hi=MAX_ANGLE_RAD)
        lower = t.number("lower_rad", lo=-MAX_ANGLE_RAD, hi=MAX_ANGLE_RAD)
        upper = t.number("upper_rad", lo=-MAX_ANGLE_RAD, hi=MAX_ANGLE_RAD)
        if not lower < upper:
            raise t.error("upper_rad", upper, f"must be greater than lower_rad ({lower!r})")
        t.finish()
    return JointCalibration(name, bus, servo_id, model, direction, zero, lower, upper)


def _name(t: Table, key: str) -> str:
    value = t.text(key)
    if not value or value != value.strip() or any(ord(c) < 32 or c == "\x7f" for c in value):
        raise t.error(key, value, "must be a non-empty name without blanks at its ends")
    return value


def _check_unique(source: str, joints: tuple[JointCalibration, ...]) -> None:
    seen: dict[str, int] = {}
    ids: dict[tuple[str, int], str] = {}
    for i, j in enumerate(joints):
        if j.joint in seen:
            raise CalibrationFileError(
                source,
                f"joints[{i}].joint",
                j.joint,
                f"duplicate joint (also joints[{seen[j.joint]}])",
                joint=j.joint,
            )
        seen[j.joint] = i
        other = ids.get((j.bus, j.servo_id))
        if other is not None:
            raise CalibrationFileError(
                source,
                f"joints[{i}].servo_id",
                j.servo_id,
                f"servo id {j.servo_id} on bus {j.bus!r} is also joint {other}'s",
                joint=j.joint,
            )
        ids[(j.bus, j.servo_id)] = j.joint


def _ft_entries(raw: object, source: str) -> tuple[FtCalibration, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw):
        raise CalibrationFileError(source, "ft", None, "must be an array of tables ([[ft]])")
    out: list[FtCalibration] = []
    for i, item in enumerate(raw):
        t = _FtTable(item, source, f"ft[{i}]")
        with _naming():
            serial = _name(t, "serial")
        with _naming(sensor=serial):
            if any(f.serial == serial for f in out):
                raise t.error("serial", serial, "duplicate F/T sensor serial")
            model = _name(t, "model")
            bias = t.vector("bias", 6)
            matrix = t.matrix("matrix", 6, 6)
            cond = float(np.linalg.cond(np.asarray(matrix, dtype=np.float64)))
            if not math.isfinite(cond) or cond > MAX_FT_CONDITION:
                raise t.error("matrix", None, f"is singular (condition number {cond:.3g})")
            t.finish()
        out.append(FtCalibration(serial, model, bias, matrix))
    return tuple(out)


def _check_against(cal: RobotCalibration, d: RobotDescription, source: str) -> None:
    index = {j.joint: i for i, j in enumerate(cal.joints)}
    known = {j.name for j in d.joints}
    for i, jc in enumerate(cal.joints):
        if jc.joint not in known:
            raise CalibrationFileError(
                source,
                f"joints[{i}].joint",
                jc.joint,
                f"not a joint of robot {d.name} (its joints: {', '.join(d.joint_names)})",
                joint=jc.joint,
            )
    for dj in d.joints:
        i_or_none = index.get(dj.name)
        if i_or_none is None:
            raise CalibrationFileError(
                source, "joints", None, f"no [[joints]] entry for joint {dj.name}", joint=dj.name
            )
        i = i_or_none
        jc = cal.joints[i]
        if dj.servo_id is not None and jc.servo_id != dj.servo_id:
            raise CalibrationFileError(
                source,
                f"joints[{i}].servo_id",
                jc.servo_id,
                f"the description {d.name} gives servo id {dj.servo_id}",
                joint=jc.joint,
            )
        if jc.lower_rad < dj.lower_rad - LIMIT_SLACK_RAD:
            raise CalibrationFileError(
                source,
                f"joints[{i}].lower_rad",
                jc.lower_rad,
                f"below the description's limit {dj.lower_rad!r} rad",
                joint=jc.joint,
            )
        if jc.upper_rad > dj.upper_rad + LIMIT_SLACK_RAD:
            raise CalibrationFileError(
                source,
                f"joints[{i}].upper_rad",
                jc.upper_rad,
                f"above the description's limit {dj.upper_rad!r} rad",
                joint=jc.joint,
            )


# ---------------------------------------------------------------------- writing


def _toml_str(value: str) -> str:
    out = ['"']
    for ch in value:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ord(ch) < 32 or ch == "\x7f":
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_float(value: float) -> str:
    v = float(value)
    if not math.isfinite(v):
        # never valid in this format: written so that the check after rendering refuses it
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return repr(v)


def format_calibration(cal: RobotCalibration) -> str:
    """The TOML text of a calibration (format ``cal.version``); floats are written with
    ``repr`` so that parsing gives back the same values.  ``cal.created`` must be set.

    Raises:
        CalibrationError: ``cal.created`` is ``None``.
    """
    if cal.created is None:
        raise CalibrationError(f"calibration of {cal.robot_id}: no creation time to write")
    lines = [
        f"# Calibration of robot unit {cal.robot_id} (robot {cal.robot}).",
        "# Written by calib.fileio.save_calibration; format: docs/calibration.md.",
        "# Angles in rad: zero_offset_rad in the servo frame, lower_rad/upper_rad in the",
        "# joint frame; joint = direction * (servo - zero_offset_rad).",
        "",
        "[calibration]",
        f"format = {int(cal.version)}",
        f"robot_id = {_toml_str(cal.robot_id)}",
        f"robot = {_toml_str(cal.robot)}",
        f"created = {cal.created.isoformat()}",
    ]
    for j in cal.joints:
        lines += [
            "",
            "[[joints]]",
            f"joint = {_toml_str(j.joint)}",
            f"bus = {_toml_str(j.bus)}",
            f"servo_id = {int(j.servo_id)}",
            f"model = {_toml_str(j.model)}",
            f"direction = {int(j.direction)}",
            f"zero_offset_rad = {_toml_float(j.zero_offset_rad)}",
            f"lower_rad = {_toml_float(j.lower_rad)}",
            f"upper_rad = {_toml_float(j.upper_rad)}",
        ]
    for f in cal.ft:
        lines += [
            "",
            "[[ft]]",
            f"serial = {_toml_str(f.serial)}",
            f"model = {_toml_str(f.model)}",
            "bias = [" + ", ".join(_toml_float(v) for v in f.bias) + "]",
            "matrix = [",
        ]
        lines += ["    [" + ", ".join(_toml_float(v) for v in row) + "]," for row in f.matrix]
        lines.append("]")
    return "\n".join(lines) + "\n"


def validate_calibration(
    cal: RobotCalibration, description: RobotDescription | None = None, *, source: str = ""
) -> None:
    """Check that ``cal`` would be saved and loaded back identically (all the checks of
    :func:`load_calibration`, with ``description`` if given).  ``cal.created`` may be
    ``None`` (a stamp is assumed).

    Raises:
        CalibrationFileError: it would not; ``source`` (default ``<calibration ID>``) names
            it in the message.
    """
    label = source or f"<calibration {cal.robot_id}>"
    stamped = cal if cal.created is not None else replace(cal, created=datetime.now(UTC))
    _check_renders(stamped, description, label)


def _check_renders(cal: RobotCalibration, description: RobotDescription | None, label: str) -> str:
    text = format_calibration(cal)
    back = parse_calibration(text, label, description)
    if back != cal:
        raise CalibrationFileError(
            label, "", None, "would not load back identically (a value has no exact TOML form)"
        )
    return text


@dataclass(frozen=True, slots=True)
class SaveResult:
    """What :func:`save_calibration` did.

    Attributes:
        path: the file written.
        calibration: the calibration as written (``created`` stamped if it was ``None``).
        backup: where the previous file was kept, ``None`` if there was none.
    """

    path: Path
    calibration: RobotCalibration
    backup: Path | None


def save_calibration(
    cal: RobotCalibration,
    path: str | os.PathLike[str],
    *,
    description: RobotDescription | None = None,
    now: datetime | None = None,
) -> SaveResult:
    """Write ``cal`` to ``path`` atomically, keeping the previous file as a backup.

    Steps: stamp ``created`` with ``now`` if it is ``None``; render the TOML and parse it back
    with every check of :func:`load_calibration` (with ``description`` if given) and compare;
    write a temporary file in the same folder and fsync it; hard-link (or copy) the previous
    file to ``NAME.YYYYmmdd-HHMMSS.bak.toml`` (``now`` in UTC; ``-2``, ``-3``... if taken);
    ``os.replace`` the temporary file onto ``path``; fsync the folder.  If anything fails,
    the temporary file and the new backup are removed and ``path`` is as it was.

    Args:
        cal: the calibration.
        path: the file (its folder is created if missing).
        description: the robot description to check against.
        now: time of the save (default: the present UTC time); names the backup.

    Raises:
        CalibrationFileError: the calibration is invalid (nothing is written).
        CalibrationError: the file cannot be written (the message names it and the reason).
    """
    target = Path(path)
    stamp = datetime.now(UTC) if now is None else now
    if stamp.tzinfo is None:
        raise CalibrationError(f"{target}: the save time must be timezone-aware")
    if cal.created is None:
        cal = replace(cal, created=stamp)
    try:
        text = _check_renders(cal, description, str(target))
    except CalibrationFileError as exc:
        raise CalibrationFileError(
            exc.path,
            exc.key,
            exc.value,
            f"{exc.reason} (not saved: the file is unchanged)",
            joint=exc.joint,
            sensor=exc.sensor,
        ) from exc
    folder = target.parent if str(target.parent) else Path(".")
    tmp: str | None = None
    backup: Path | None = None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        mode = target.stat().st_mode & 0o777 if target.exists() else 0o644
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            os.fchmod(fh.fileno(), mode)
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        if target.exists():
            backup = _keep_backup(target, stamp)
        os.replace(tmp, target)
        tmp = None
        _fsync_folder(folder)
    except BaseException as exc:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if backup is not None:  # the replace did not happen: this backup is not one
                with contextlib.suppress(OSError):
                    backup.unlink()
        if isinstance(exc, OSError):
            raise CalibrationError(
                f"{target}: cannot save the calibration: {exc.strerror or exc}"
            ) from exc
        raise
    return SaveResult(target, cal, backup)


def _stem(path: Path) -> str:
    return path.name.removesuffix(".toml")


def _keep_backup(target: Path, stamp: datetime) -> Path:
    base = f"{_stem(target)}.{stamp.astimezone(UTC):%Y%m%d-%H%M%S}"
    n = 1
    while True:
        name = f"{base}.bak.toml" if n == 1 else f"{base}-{n}.bak.toml"
        backup = target.with_name(name)
        try:
            os.link(target, backup)
        except FileExistsError:
            n += 1
            continue
        except OSError:  # no hard links on this file system: copy (x: never overwrite)
            try:
                with target.open("rb") as src, backup.open("xb") as dst:
                    dst.write(src.read())
                    dst.flush()
                    os.fsync(dst.fileno())
            except FileExistsError:
                n += 1
                continue
        return backup


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some platforms cannot open a folder: the data itself is synced
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_BACKUP_RE = r"\.(\d{8}-\d{6})(?:-(\d+))?\.bak\.toml"


def list_backups(path: str | os.PathLike[str]) -> list[Path]:
    """The backups kept beside ``path`` by :func:`save_calibration`, oldest first."""
    target = Path(path)
    pattern = re.compile(re.escape(_stem(target)) + _BACKUP_RE)
    found: list[tuple[str, int, Path]] = []
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        return []
    for p in folder.iterdir():
        m = pattern.fullmatch(p.name)
        if m and p.is_file():
            found.append((m.group(1), int(m.group(2) or 1), p))
    return [p for _, _, p in sorted(found)]
