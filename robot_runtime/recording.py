"""Recordings: a lossless, append-only log of every message of a run (``docs/recording.md``).

A recording is a file header (magic, format version, a JSON blob describing the run: robot,
prefix, trace columns and their CRC, controller parameters, scenario, loop settings, creation
wall time) followed by records, each the exact bytes of one wire message (``docs/protocol.md``)
with the stream it came on and when it was received::

    offset size  field
    0      1     stream: 1 state, 2 command, 3 telemetry, 4 health-body, 5 health-brain, 6 event
    1      3     reserved (0)
    4      4     payload length (bytes, u32)
    8      4     CRC-32 of the payload (u32)
    12     8     receive time (s, the recorder's monotonic clock, f64)
    20     n     payload: the wire message as received (events: one JSON object, UTF-8)

The writer flushes to the operating system at least every ``flush_interval_s`` (0.2 s), so a
recorder killed by SIGKILL or a crash loses at most that much; :func:`read_recording` returns
every whole record and says in words what the cut tail was.

Two writers: :class:`~robot_runtime.remote.recorder.Recorder` (a zenoh session of its own,
next to a body and a brain) and :func:`attach_recording` (one process: ``sim --record``),
which wraps the loop's body so that every observation the loop reads, tare samples included,
is a STATE, every goal it writes a COMMAND, and each trace row a TELEMETRY.  Both link each
COMMAND to the STATE it answers (``state_seq``), which is what replay
(:mod:`robot_runtime.replay`) rebuilds the run from.

No zenoh here: this module is pure file I/O on top of :mod:`robot_runtime.transport.messages`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.errors import RecordingError
from robot_runtime.loop import BodyWrapper
from robot_runtime.transport import messages as msg

if TYPE_CHECKING:
    from robot_runtime.body import Observation
    from robot_runtime.control.params import ControllerParams
    from robot_runtime.description import RobotDescription
    from robot_runtime.loop import LoopBody, LoopResult, SensorMount

FloatArray = NDArray[np.float64]

#: First 8 bytes of every recording: "RRLOG", then CR LF and ^Z so a text-mode copy shows.
MAGIC = b"RRLOG\r\n\x1a"
#: The format this build writes and reads.
FORMAT_VERSION = 1
#: After the magic: format version (u16), reserved (u16), JSON length (u32), JSON CRC-32 (u32).
_FILE_HEADER = struct.Struct("<HHII")
FILE_HEADER_SIZE = len(MAGIC) + _FILE_HEADER.size  # 20
#: Largest header JSON (bytes): a header is a few kB.
MAX_HEADER_JSON = 1 << 20
#: Per record: stream (u8), reserved (3 bytes), length (u32), CRC-32 (u32), receive time (f64).
_RECORD = struct.Struct("<B3xIId")
RECORD_HEADER_SIZE = _RECORD.size  # 20
#: Largest payload of a record (bytes): the largest wire message is about 8 kB.
MAX_PAYLOAD = 1 << 20

STATE, COMMAND, TELEMETRY, HEALTH_BODY, HEALTH_BRAIN, EVENT = 1, 2, 3, 4, 5, 6
STREAM_NAMES = {
    STATE: "state",
    COMMAND: "command",
    TELEMETRY: "telemetry",
    HEALTH_BODY: "health-body",
    HEALTH_BRAIN: "health-brain",
    EVENT: "event",
}
STREAM_IDS = {name: i for i, name in STREAM_NAMES.items()}
#: The wire schema of each message stream (events are JSON, not wire messages).
STREAM_SCHEMAS = {
    STATE: msg.STATE,
    COMMAND: msg.COMMAND,
    TELEMETRY: msg.TELEMETRY,
    HEALTH_BODY: msg.HEALTH,
    HEALTH_BRAIN: msg.HEALTH,
}
#: How often the writer hands its buffer to the operating system (s).
FLUSH_INTERVAL_S = 0.2


# ------------------------------------------------------------------------------- header


def params_to_json(params: ControllerParams) -> dict[str, Any]:
    """Every field of ``params`` as JSON values (floats round-trip exactly, tuples as lists)."""
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}


def params_from_json(data: object, path: str = "<recording>") -> ControllerParams:
    """The :class:`ControllerParams` of :func:`params_to_json`'s output.

    Raises:
        RecordingError: not an object, a field missing or unknown, or a value rejected.
    """
    from robot_runtime.control.params import ControllerParams

    if not isinstance(data, dict):
        raise RecordingError(path, "the header's controller parameters are not a JSON object")
    names = {f.name for f in dataclasses.fields(ControllerParams)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise RecordingError(path, f"unknown controller parameters in the header: {unknown}")
    values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    try:
        return ControllerParams(**values)
    except TypeError as exc:
        raise RecordingError(path, f"the header's controller parameters: {exc}") from None


def _file_sha256(path: str) -> str | None:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def make_header(
    description: RobotDescription,
    *,
    prefix: str,
    source: str,
    params: ControllerParams | None = None,
    scenario: str | None = None,
    control_dt_s: float | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
    clock: str = "lockstep",
    mount: SensorMount | None = None,
    tare_samples: int = 20,
    ft_timeout_s: float | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON header of a recording (keys in ``docs/recording.md``).

    Args:
        description: the robot (name, file, joint order, trace columns).
        prefix: the robot's key prefix.
        source: who wrote it: ``sim`` (one process) or ``record`` (a zenoh recorder).
        params: the controller's parameters, when known (replay needs them).
        scenario, control_dt_s, duration_s, seed: the scenario's name, control period (s),
            length (s) and seed, when known.
        clock: ``lockstep``, ``realtime`` or ``split`` (a brain over zenoh).
        mount: the F/T sensor mount the loop used (default: the description's).
        tare_samples: observations the loop's bring-up tares the F/T sensor on.
        ft_timeout_s: the loop's stale-wrench limit (s; default the loop's).
        extra: more keys, kept as they are.
    """
    from robot_runtime.loop import FT_TIMEOUT_S, SensorMount, trace_columns

    columns = trace_columns(description.joint_names)
    m = mount or SensorMount.for_description(description)
    header: dict[str, Any] = {
        "format": "robot-runtime recording",
        "format_version": FORMAT_VERSION,
        "created_wall_time": time.time(),
        "source": source,
        "robot": description.name,
        "robot_file": description.source,
        "robot_sha256": _file_sha256(description.source),
        "prefix": prefix,
        "joint_names": list(description.joint_names),
        "columns": list(columns),
        "columns_crc": msg.columns_crc(columns),
        "controller": None if params is None else params.source,
        "params": None if params is None else params_to_json(params),
        "scenario": scenario,
        "control_dt_s": control_dt_s,
        "duration_s": duration_s,
        "seed": seed,
        "clock": clock,
        # a brain's loop keeps control time on the body's clock (robot_runtime.loop.Plant)
        "follows_time": clock == "split",
        "mount": {
            "shoulder_index": m.shoulder_index,
            "elbow_index": m.elbow_index,
            "site_pitch_rad": m.site_pitch_rad,
            "sign": m.sign,
        },
        "tare_samples": tare_samples,
        "ft_timeout_s": FT_TIMEOUT_S if ft_timeout_s is None else ft_timeout_s,
    }
    header.update(extra or {})
    return header


def encode_file_header(header: dict[str, Any]) -> bytes:
    """Magic, version, and the JSON blob of ``header``."""
    blob = json.dumps(header, sort_keys=True).encode("utf-8")
    if len(blob) > MAX_HEADER_JSON:
        raise ValueError(f"recording header of {len(blob)} bytes; at most {MAX_HEADER_JSON}")
    return MAGIC + _FILE_HEADER.pack(FORMAT_VERSION, 0, len(blob), zlib.crc32(blob)) + blob


#: The keys of a header that say what the run was: the robot, the controller's parameters,
#: the scenario and the loop's settings (what replay rebuilds the run from).  A brain serves
#: them on ``P/info/brain`` (:func:`run_info`), and ``record --connect`` writes what it got
#: as a ``brain_info`` event, so its recording replays without ``--scenario``.
RUN_KEYS = (
    "robot",
    "robot_file",
    "robot_sha256",
    "joint_names",
    "columns_crc",
    "controller",
    "params",
    "scenario",
    "control_dt_s",
    "duration_s",
    "seed",
    "mount",
    "tare_samples",
    "ft_timeout_s",
    "follows_time",
)


def run_info(header: dict[str, Any]) -> dict[str, Any]:
    """The :data:`RUN_KEYS` of a header (:func:`make_header`): a brain's description of its
    run, small enough for one ACK (a few kB)."""
    return {key: header.get(key) for key in RUN_KEYS}


# ------------------------------------------------------------------------------- writer


@dataclass(slots=True)
class StreamCount:
    """Messages and payload bytes written on one stream."""

    messages: int = 0
    bytes: int = 0


class RecordingWriter:
    """Appends records to a new recording file; safe to call from several threads.

    Args:
        path: the file (created or truncated; its folder is created).
        header: the JSON header (:func:`make_header`).
        flush_interval_s: hand the buffer to the OS at least this often (s).

    Raises:
        RecordingError: the file cannot be created or written.
    """

    def __init__(
        self, path: Path, header: dict[str, Any], flush_interval_s: float = FLUSH_INTERVAL_S
    ) -> None:
        self.path = path
        self.flush_interval_s = flush_interval_s
        self.counts = {name: StreamCount() for name in STREAM_NAMES.values()}
        self.size_bytes = 0
        self._lock = threading.Lock()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] | None = path.open("wb")
            head = encode_file_header(header)
            self._file.write(head)
            self._file.flush()
        except OSError as exc:
            raise RecordingError(
                str(path), f"cannot write the recording: {exc.strerror or exc}"
            ) from None
        self.size_bytes = len(head)
        self._last_flush = time.monotonic()

    def write(self, stream: int, t: float, payload: bytes) -> None:
        """Append one record: ``payload`` received on ``stream`` at ``t`` (monotonic s)."""
        if stream not in STREAM_NAMES:
            raise ValueError(f"unknown stream {stream}")
        head = _RECORD.pack(stream, len(payload), zlib.crc32(payload), t)
        with self._lock:
            f = self._file
            if f is None:
                raise RecordingError(str(self.path), "the recording is closed")
            try:
                f.write(head)
                f.write(payload)
                now = time.monotonic()
                if now - self._last_flush >= self.flush_interval_s:
                    f.flush()
                    self._last_flush = now
            except OSError as exc:
                raise RecordingError(
                    str(self.path), f"cannot write the recording: {exc.strerror or exc}"
                ) from None
            c = self.counts[STREAM_NAMES[stream]]
            c.messages += 1
            c.bytes += len(payload)
            self.size_bytes += len(head) + len(payload)

    def event(self, recv_t: float, event: str, **fields: Any) -> None:
        """Append an event record: a JSON object with ``event`` and ``fields``."""
        body = {"event": event} | fields
        self.write(EVENT, recv_t, json.dumps(body, default=str).encode("utf-8"))

    def flush(self) -> None:
        """Hand everything written so far to the operating system."""
        with self._lock:
            if self._file is not None:
                self._file.flush()
                self._last_flush = time.monotonic()

    def close(self) -> None:
        """Flush, sync to disk and close.  Idempotent."""
        with self._lock:
            f, self._file = self._file, None
        if f is not None:
            try:
                f.flush()
                os.fsync(f.fileno())
            finally:
                f.close()


# ------------------------------------------------------------------------------- reader


@dataclass(frozen=True, slots=True)
class Record:
    """One record: its stream id, receive time (monotonic s) and the payload bytes."""

    stream: int
    t: float
    payload: bytes

    @property
    def stream_name(self) -> str:
        """``state``, ``command``... (:data:`STREAM_NAMES`)."""
        return STREAM_NAMES[self.stream]


@dataclass(slots=True)
class Recording:
    """A recording as read back: its header, every whole record, and the cut tail (if)."""

    path: Path
    header: dict[str, Any]
    records: list[Record]
    tail: str | None
    size_bytes: int

    def stream(self, name: str) -> list[Record]:
        """The records of stream ``name``, in file order."""
        sid = STREAM_IDS[name]
        return [r for r in self.records if r.stream == sid]

    def counts(self) -> dict[str, int]:
        """Records per stream name."""
        out = dict.fromkeys(STREAM_NAMES.values(), 0)
        for r in self.records:
            out[STREAM_NAMES[r.stream]] += 1
        return out

    def events(self) -> list[dict[str, Any]]:
        """The event records, decoded."""
        out: list[dict[str, Any]] = []
        for r in self.stream("event"):
            try:
                obj = json.loads(r.payload.decode("utf-8"))
            except ValueError:
                continue
            if isinstance(obj, dict):
                out.append(obj)
        return out

    @property
    def duration_s(self) -> float:
        """Receive time of the last record minus the first's (s)."""
        return self.records[-1].t - self.records[0].t if len(self.records) > 1 else 0.0


def read_header(data: bytes, path: str) -> tuple[dict[str, Any], int]:
    """The JSON header of a recording's bytes and where its records start.

    Raises:
        RecordingError: not a recording (foreign file), a truncated or corrupt header, or a
            format version this build does not read.
    """
    if not data:
        raise RecordingError(
            path, "empty file: not a recording, or its recorder died before it wrote a header"
        )
    if len(data) < len(MAGIC) or data[: len(MAGIC)] != MAGIC:
        if MAGIC.startswith(data[: len(MAGIC)]) and len(data) < len(MAGIC):
            raise RecordingError(path, f"truncated header: {len(data)} bytes, not even the magic")
        raise RecordingError(
            path,
            f"not a robot-runtime recording (it starts with {data[:8]!r}, expected {MAGIC!r})",
        )
    if len(data) < FILE_HEADER_SIZE:
        raise RecordingError(
            path, f"truncated header: {len(data)} bytes, the fixed part is {FILE_HEADER_SIZE}"
        )
    version, _reserved, n, crc = _FILE_HEADER.unpack_from(data, len(MAGIC))
    if version != FORMAT_VERSION:
        raise RecordingError(
            path, f"recording format version {version}; this build reads version {FORMAT_VERSION}"
        )
    if n > MAX_HEADER_JSON:
        raise RecordingError(path, f"corrupt header: a {n}-byte JSON blob (at most 1 MiB)")
    end = FILE_HEADER_SIZE + n
    if len(data) < end:
        raise RecordingError(
            path,
            f"truncated header: its JSON blob has {len(data) - FILE_HEADER_SIZE} of {n} bytes "
            "(the recorder was stopped before it wrote its header)",
        )
    blob = data[FILE_HEADER_SIZE:end]
    if zlib.crc32(blob) != crc:
        raise RecordingError(path, "corrupt header: the CRC of its JSON blob does not match")
    try:
        header = json.loads(blob.decode("utf-8"))
    except ValueError as exc:
        raise RecordingError(path, f"corrupt header: its JSON does not parse ({exc})") from None
    if not isinstance(header, dict):
        raise RecordingError(path, "corrupt header: its JSON is not an object")
    return header, end


def iter_records(data: bytes, offset: int) -> Iterator[Record | str]:
    """Every whole record of ``data`` from ``offset``; a last item of type ``str`` says, in
    words, why reading stopped before the end (a cut or corrupt tail)."""
    n = len(data)
    k = 0
    while offset < n:
        left = n - offset
        if left < RECORD_HEADER_SIZE:
            yield (
                f"the last {left} bytes are a cut record header (record {k + 1} at byte "
                f"{offset}): the recording was cut mid-record; {k} whole records kept"
            )
            return
        stream, length, crc, t = _RECORD.unpack_from(data, offset)
        if stream not in STREAM_NAMES or length > MAX_PAYLOAD:
            yield (
                f"record {k + 1} at byte {offset} is corrupt (stream {stream}, length "
                f"{length}): {left} bytes from there ignored; {k} whole records kept"
            )
            return
        start = offset + RECORD_HEADER_SIZE
        if start + length > n:
            yield (
                f"record {k + 1} at byte {offset} ({STREAM_NAMES[stream]}) is cut: "
                f"{n - start} of its {length} payload bytes are there (the recording was cut "
                f"mid-record); {k} whole records kept"
            )
            return
        payload = data[start : start + length]
        if zlib.crc32(payload) != crc:
            yield (
                f"record {k + 1} at byte {offset} ({STREAM_NAMES[stream]}) fails its CRC: "
                f"{left} bytes from there ignored; {k} whole records kept"
            )
            return
        yield Record(stream, t, payload)
        offset = start + length
        k += 1


def read_recording(path: Path) -> Recording:
    """Read a recording: its header and every whole record (the cut tail in ``tail``).

    Raises:
        RecordingError: missing or unreadable file, a foreign file, a truncated or corrupt
            header, or an unsupported format version.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RecordingError(str(path), "no such recording") from None
    except OSError as exc:
        raise RecordingError(str(path), f"cannot read: {exc.strerror or exc}") from None
    header, offset = read_header(data, str(path))
    records: list[Record] = []
    tail: str | None = None
    for item in iter_records(data, offset):
        if isinstance(item, str):
            tail = item
        else:
            records.append(item)
    return Recording(path, header, records, tail, len(data))


# ------------------------------------------------------------------------ sequence check


@dataclass(slots=True)
class SeqCheck:
    """Header ``seq`` continuity of one stream (seq wraps at 2**32).

    Attributes:
        missing: messages skipped (a seq jump of k counts k - 1).
        gaps: jumps of more than one.
        repeats: a seq equal to the previous or behind it by less than 2**31 that is not a
            restart (out of order, or duplicated).
        restarts: seq back to 0 or 1: a sender that started again.
    """

    last: int | None = None
    missing: int = 0
    gaps: int = 0
    repeats: int = 0
    restarts: int = 0

    def add(self, seq: int) -> None:
        """Account for one message of header ``seq``."""
        last = self.last
        self.last = seq
        if last is None:
            return
        step = (seq - last) & 0xFFFFFFFF
        if step == 1:
            return
        if 1 < step < 0x80000000:
            self.gaps += 1
            self.missing += step - 1
        elif seq <= 1:
            self.restarts += 1
        else:
            self.repeats += 1


def check_sequences(recording: Recording) -> dict[str, SeqCheck]:
    """Per message stream, the header ``seq`` continuity of its records (payloads that are
    not even a message header are skipped)."""
    out = {STREAM_NAMES[s]: SeqCheck() for s in STREAM_SCHEMAS}
    for r in recording.records:
        if r.stream == EVENT:
            continue
        try:
            h = msg.peek_header(r.payload)
        except Exception:
            continue
        out[STREAM_NAMES[r.stream]].add(h.seq)
    return out


# ------------------------------------------------------------------ in-process recording


def observation_to_state(obs: Observation, sent_rad: FloatArray, out: msg.State) -> msg.State:
    """Fill the STATE ``out`` from one observation the loop read (``sent_rad``: the goals
    last sent, rad); the observation's ``t`` becomes the STATE's ``t`` (s)."""
    j = obs.joints
    out.t = obs.t
    out.position_rad[:] = j.position_rad
    out.velocity_radps[:] = j.velocity_radps
    out.effort_nm[:] = j.effort_nm
    out.temperature_c[:] = j.temperature_c
    out.sent_rad[:] = sent_rad
    out.error_flags[:] = j.error_flags
    out.force_n[:] = obs.wrench.force_n
    out.torque_nm[:] = obs.wrench.torque_nm
    out.raw_force_n[:] = obs.wrench_raw.force_n
    out.raw_torque_nm[:] = obs.wrench_raw.torque_nm
    out.wrench_stamp = obs.wrench.stamp_s
    return out


class RecordingBody(BodyWrapper):
    """A loop body that records what crosses it, around the real one.

    Each :meth:`read` is written as a STATE (the observation as the loop gets it: tare
    samples included; ``t`` the time the loop passed), each :meth:`write` as a COMMAND whose
    goals are what was sent and whose ``state_seq`` is the STATE it answers, each lifecycle
    call as an event (``enable`` with the safety stage's starting goals).  Everything else is
    the inner body's.
    """

    def __init__(self, inner: LoopBody, writer: RecordingWriter, n_joints: int) -> None:
        super().__init__(inner)
        self.writer = writer
        self._state = msg.State.empty(n_joints)
        self._cmd = msg.Command(np.zeros(n_joints))
        self._state_seq = 0
        self._state_stamp = math.nan
        self._cmd_seq = 0
        self._cmd_stamp = math.nan
        self._mode = "inactive"
        self._lifecycle = "unconfigured"

    def _event(self, t: float, event: str, **fields: Any) -> None:
        self.writer.event(time.monotonic(), event, body_t=t if math.isfinite(t) else None, **fields)

    def configure(self, t: float = math.nan) -> None:
        """Configure the inner body."""
        self.inner.configure(t)
        self._lifecycle = "inactive"
        self._event(t, "configure")

    def enable(self, t: float = math.nan) -> None:
        """Enable the inner body; the event keeps the safety stage's starting goals (rad)."""
        self.inner.enable(t)
        self._mode, self._lifecycle = "active", "active"
        self._event(t, "enable", resync_rad=self.inner.safety.last_sent.tolist())

    def read(self, t: float = math.nan) -> Observation:
        """Read the inner body and record the observation as a STATE."""
        obs = self.inner.read(t)
        st = observation_to_state(obs, self.inner.safety.last_sent, self._state)
        st.mode, st.lifecycle = self._mode, self._lifecycle
        st.cmd_seq = self._cmd_seq
        st.cmd_stamp = self._cmd_stamp
        self._state_seq += 1
        now = time.monotonic()
        self._state_stamp = now
        self.writer.write(STATE, now, msg.encode_state(st, self._state_seq, now))
        return obs

    def write(self, requested_rad: FloatArray, dt: float) -> FloatArray:
        """Write through the inner body; record the goals after the safety stage (rad) as a
        COMMAND."""
        sent = self.inner.write(requested_rad, dt)
        cmd = self._cmd
        # the safety stage's output, as a brain's COMMAND carries it (the bus may return a
        # device-side copy of it, e.g. +0.0 for -0.0)
        cmd.goal_rad[:] = self.inner.safety.last_sent
        cmd.state_seq = self._state_seq
        cmd.state_stamp = self._state_stamp
        self._cmd_seq += 1
        now = time.monotonic()
        self._cmd_stamp = now
        self.writer.write(COMMAND, now, msg.encode_command(cmd, self._cmd_seq, now))
        return sent

    def hold(self, t: float, reason: str) -> None:
        """Hold through the inner body (an event)."""
        self.inner.hold(t, reason)
        self._mode = "hold"
        self._event(t, "hold", reason=reason)

    def disable(self, t: float = math.nan, reason: str = "disabled") -> None:
        """Disable the inner body (an event)."""
        self.inner.disable(t, reason)
        self._mode, self._lifecycle = "inactive", "inactive"
        self._event(t, "disable", reason=reason)

    def estop(self, t: float = math.nan, reason: str = "e-stop") -> None:
        """E-stop the inner body (an event)."""
        self.inner.estop(t, reason)
        self._mode, self._lifecycle = "estop", "inactive"
        self._event(t, "estop", reason=reason)


@dataclass(slots=True)
class SessionRecording:
    """An in-process recording being written (:func:`attach_recording`).

    Use :meth:`wrap_body` on the loop's body, :meth:`on_tick` as the loop's ``on_tick``, and
    :meth:`close` once the loop returned.
    """

    writer: RecordingWriter
    n_joints: int
    columns_crc: int
    bodies: list[RecordingBody] = field(default_factory=list)
    _tseq: int = 0

    def wrap_body(self, body: LoopBody) -> RecordingBody:
        """``body`` with every read and write recorded."""
        wrapped = RecordingBody(body, self.writer, self.n_joints)
        self.bodies.append(wrapped)
        return wrapped

    def on_tick(self, row: FloatArray) -> None:
        """The loop's ``on_tick``: record the tick's trace row as a TELEMETRY."""
        self._tseq += 1
        now = time.monotonic()
        self.writer.write(
            TELEMETRY, now, msg.encode_telemetry(row, self.columns_crc, self._tseq, now)
        )

    def close(self, result: LoopResult | None = None) -> dict[str, StreamCount]:
        """Record how the run ended (when ``result`` is given), flush, close; the counts."""
        if result is not None:
            self.writer.event(
                time.monotonic(),
                "end",
                ticks=len(result.trace),
                fault=result.fault,
                fell=result.fell,
                steps=len(result.steps),
                body_events=[list(e) for e in result.events],
            )
        self.writer.close()
        return self.writer.counts


def attach_recording(
    path: Path,
    description: RobotDescription,
    params: ControllerParams,
    scenario_name: str,
    *,
    control_dt_s: float,
    duration_s: float,
    seed: int | None = None,
    clock: str = "lockstep",
    prefix: str | None = None,
    mount: SensorMount | None = None,
    tare_samples: int = 20,
    ft_timeout_s: float | None = None,
) -> SessionRecording:
    """Start an in-process recording of one closed-loop run (``sim --record FILE``).

    Pass ``wrap_body=rec.wrap_body`` and ``on_tick=rec.on_tick`` to the session, then call
    ``rec.close(result)``.  Arguments as :func:`make_header` (``clock``: ``lockstep`` or
    ``realtime``; only a lockstep recording is promised a bit-identical replay).

    Raises:
        RecordingError: the file cannot be created.
    """
    from robot_runtime.transport.keys import default_prefix

    header = make_header(
        description,
        prefix=prefix or default_prefix(description.name),
        source="sim",
        params=params,
        scenario=scenario_name,
        control_dt_s=control_dt_s,
        duration_s=duration_s,
        seed=seed,
        clock=clock,
        mount=mount,
        tare_samples=tare_samples,
        ft_timeout_s=ft_timeout_s,
    )
    writer = RecordingWriter(Path(path), header)
    writer.event(time.monotonic(), "start", wall_time=time.time())
    columns_crc = int(header["columns_crc"])
    return SessionRecording(writer, len(description.joints), columns_crc)


#: The callable the loop's ``on_tick`` takes.
OnTick = Callable[[FloatArray], None]
