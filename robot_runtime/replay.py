"""Replay a recording through the controller and check it issues the recorded commands.

The run is rebuilt from the recording alone (``docs/recording.md``): the robot (its file, as
the header names it), the controller's parameters (the header's JSON), the control period,
the F/T mount and the tare count.  A ``record --connect`` file carries them in the
``brain_info`` event the recorder got from the brain (:func:`run_header`); an older file
without them replays when told the scenario (and controller), else says what to pass.
:func:`robot_runtime.loop.run_closed_loop` then runs unchanged on two stand-ins:

- :class:`ReplayBody` returns the recorded observations in order, the tare samples first:
  the STATE each recorded COMMAND answers (its ``state_seq``), so the k-th read is exactly
  what the run's k-th read was.  Its safety stage starts from the goals the run's started
  from (the ``enable`` event of an in-process recording, else the first COMMAND, which holds
  them);
- :class:`ReplayPlant`: its time is the body time of the observation the next read returns
  (s), so the loop's ``t = plant.time_s - t0`` is the same float operation as in the run.

The controller is deterministic (time is an argument, no clock, no random draw), so a
faithful replay reproduces the run's requested goals ``q_req`` bit for bit (compared as the
bits of each float64, per tick and joint), and the goals sent after the safety stage, which
the recorded COMMANDs carry.  Any difference names the first tick and joint.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from robot_runtime.body import BodyEvent, Observation
from robot_runtime.errors import CommunicationError, ConfigError, MessageError, RecordingError
from robot_runtime.hal import JointStates, Wrench
from robot_runtime.recording import RUN_KEYS, Recording, make_header, params_from_json
from robot_runtime.safety import SafetyLimits, SafetyStage
from robot_runtime.transport import messages as msg

if TYPE_CHECKING:
    from robot_runtime.description import RobotDescription
    from robot_runtime.loop import LoopResult, TruthSample

FloatArray = NDArray[np.float64]

#: Trace columns that are not the controller's to reproduce: wall-clock measurements, link
#: health, the simulator's truth (not in an in-process STATE), and servo load and voltage
#: (not in a STATE message).
NOT_REPRODUCED_PREFIXES = (
    "tick_us", "period_us", "overruns", "rtt_ms", "link_drops",
    "push_", "tip_true_", "cop_", "normal_force_n", "support", "trunk_tilt_deg",
    "bar_internal_n", "load_", "volt_",
)  # fmt: skip


@dataclass(slots=True)
class ReplayInputs:
    """What a recording holds for replay.

    Attributes:
        states: the observations in the order the run read them (tare samples first).
        goals: the goals each of those reads was answered with (rad; the recorded COMMANDs).
        rows: the recorded trace rows (TELEMETRY), one per tick, in order.
        resync_rad: the goals the run's safety stage started from (rad).
        tare_samples: how many of ``states`` are tare samples.
        ticks: how many ticks to replay.
        notes: what was skipped or could not be used, in words.
    """

    states: list[msg.State]
    goals: list[FloatArray]
    rows: FloatArray
    resync_rad: FloatArray
    tare_samples: int
    ticks: int
    notes: list[str] = field(default_factory=list)


def _require(header: dict[str, Any], key: str, path: str, why: str) -> Any:
    value = header.get(key)
    if value is None:
        raise RecordingError(path, f"the header has no {key!r}: {why}")
    return value


#: Keys whose disagreement between the header and the brain's own words is worth a note.
_NOTED_KEYS = ("scenario", "controller", "control_dt_s", "params")


def run_header(
    rec: Recording, scenario: str | None = None, controller: str | None = None
) -> tuple[dict[str, Any], list[str]]:
    """The header replay rebuilds the run from, and notes on where it came from.

    In order of precedence: ``scenario``/``controller`` (the replay command's flags), the
    first ``brain_info`` event (what the brain said it ran), the file's header.

    Raises:
        RecordingError: the flags name an unknown scenario or controller.
    """
    path = str(rec.path)
    header = dict(rec.header)
    notes: list[str] = []
    info = next(
        (e["info"] for e in rec.events() if e.get("event") == "brain_info" and isinstance(
            e.get("info"), dict)),
        None,
    )  # fmt: skip
    if info is not None:
        _take_over(
            header,
            {key: info.get(key) for key in RUN_KEYS},
            notes,
            "the header's {key} ({old}) is not what the brain ran ({new}): the brain's is replayed",
        )
    if scenario is None and controller is None:
        return header, notes
    from robot_runtime.control.params import load_params
    from robot_runtime.scenario import load_scenario

    try:
        sc = load_scenario(scenario) if scenario is not None else None
        name = controller or (sc.controller if sc is not None else None)
        params = load_params(name) if name is not None else None
    except ConfigError as exc:
        raise RecordingError(path, f"cannot replay with it: {exc}") from None
    description = load_description_of(Recording(rec.path, header, [], None, 0), notes)
    told = make_header(
        description,
        prefix=str(header.get("prefix") or ""),
        source="replay",
        params=params,
        scenario=sc.name if sc is not None else None,
        control_dt_s=sc.control_dt_s if sc is not None else None,
        duration_s=sc.duration_s if sc is not None else None,
        seed=sc.seed if sc is not None else None,
    )
    _take_over(
        header,
        {
            k: told[k]
            for k in ("scenario", "control_dt_s", "duration_s", "seed", "controller", "params")
        },
        notes,
        "the recording's {key} ({old}) is replaced by the command line's ({new})",
    )
    return header, notes


def _take_over(header: dict[str, Any], values: dict[str, Any], notes: list[str], note: str) -> None:
    """Set every value of ``values`` that is not None into ``header``; a noted key whose value
    changes adds ``note`` (formatted with ``key``, ``old`` and ``new``) to ``notes``."""
    for key, value in values.items():
        if value is None:
            continue
        old = header.get(key)
        if old is not None and old != value and key in _NOTED_KEYS:
            notes.append(note.format(key=key, old=_short(old), new=_short(value)))
        header[key] = value


def _short(value: object) -> str:
    text = repr(value) if not isinstance(value, dict) else "other parameters"
    return text if len(text) <= 60 else text[:57] + "..."


def _missing_run(header: dict[str, Any]) -> str | None:
    """What to pass when the header lacks the controller or the control period, or ``None``."""
    if header.get("params") is not None and header.get("control_dt_s") is not None:
        return None
    if header.get("control_dt_s") is None:
        return (
            "the recording has no scenario (recorded without the brain's description of its "
            "run); pass --scenario NAME (and --controller NAME if the brain ran another "
            "controller than the scenario's)"
        )
    return "the recording has no controller parameters; pass --controller NAME (or --scenario NAME)"


def extract_inputs(rec: Recording) -> ReplayInputs:
    """Pair each recorded COMMAND with the STATE it answers; collect the trace rows.

    Only the first brain run of the recording is used (a COMMAND ``seq`` starting again
    means another run), and only up to the first COMMAND missing (its read is unknown); the
    notes say so.

    Raises:
        RecordingError: no joint list, fewer COMMANDs than tare samples, or a COMMAND whose
            STATE is not in the recording.
    """
    path = str(rec.path)
    h = rec.header
    joints = _require(h, "joint_names", path, "it does not say which robot's messages it holds")
    n = len(joints)
    crc = h.get("columns_crc")
    tare = int(h.get("tare_samples", 20))
    notes: list[str] = []
    by_seq: dict[int, list[tuple[int, msg.State]]] = {}
    commands: list[tuple[int, msg.Header, msg.Command]] = []
    rows: list[FloatArray] = []
    bad = {"state": 0, "command": 0, "telemetry": 0}
    last_cmd: int | None = None
    last_row: int | None = None
    cut_cmd = cut_row = False
    for i, r in enumerate(rec.records):
        name = r.stream_name
        try:
            if name == "state":
                sh, st = msg.decode_state(r.payload, n)
                by_seq.setdefault(sh.seq, []).append((i, st))
            elif name == "command" and not cut_cmd:
                ch, cmd = msg.decode_command(r.payload, n)
                if last_cmd is not None and ch.seq <= last_cmd:
                    cut_cmd = True
                    notes.append(
                        f"COMMAND seq went back from {last_cmd} to {ch.seq} (another brain "
                        "run): only the first run is replayed"
                    )
                    continue
                if last_cmd is not None and ch.seq != last_cmd + 1:
                    # the read that COMMAND answered is unknown: pairing stops here
                    cut_cmd = True
                    notes.append(
                        f"COMMAND seq {last_cmd + 1}..{ch.seq - 1} missing (lost on the link "
                        f"or by the recorder): replay stops after {len(commands)} commands"
                    )
                    continue
                last_cmd = ch.seq
                commands.append((i, ch, cmd))
            elif name == "telemetry" and not cut_row:
                th, _crc, values = msg.decode_telemetry(r.payload, crc)
                if last_row is not None and th.seq <= last_row:
                    cut_row = True
                    continue
                last_row = th.seq
                rows.append(values)
        except MessageError:
            bad[name] += 1
    for name, count in bad.items():
        if count:
            notes.append(f"{count} malformed {name} payloads skipped")
    if len(commands) < tare:
        raise RecordingError(
            path,
            f"{len(commands)} COMMANDs, fewer than the {tare} tare samples: the run did not "
            "get past its bring-up, there is nothing to replay",
        )
    states: list[msg.State] = []
    goals: list[FloatArray] = []
    for k, (i, ch, cmd) in enumerate(commands):
        found = by_seq.get(cmd.state_seq)
        if not found:
            raise RecordingError(
                path,
                f"COMMAND {k + 1} (seq {ch.seq}) answers STATE seq {cmd.state_seq}, which is "
                "not in the recording (lost by the recorder?): the observation of that read "
                "is unknown",
            )
        before = [st for j, st in found if j < i]
        states.append(before[-1] if before else found[0][1])
        goals.append(cmd.goal_rad)
    ticks = len(commands) - tare
    table = np.array(rows) if rows else np.zeros((0, len(h.get("columns", ()))))
    if rows and len(rows) < ticks:
        notes.append(
            f"{ticks - len(rows)} COMMAND(s) after the last trace row not replayed (the tick "
            "the run fell on, or a final hold)"
        )
        ticks = len(rows)
    elif len(rows) > ticks:
        notes.append(f"{len(rows) - ticks} trace rows without a COMMAND not compared")
    resync = goals[0]
    for e in rec.events():
        if e.get("event") == "enable" and isinstance(e.get("resync_rad"), list):
            resync = np.array(e["resync_rad"], dtype=np.float64)
            break
    return ReplayInputs(
        states[: tare + ticks], goals[: tare + ticks], table, resync, tare, ticks, notes
    )


class ReplaySensor:
    """The recorded F/T sensor's stand-in (its name tells its errors apart)."""

    name = "replayed F/T sensor"


class ReplayBody:
    """The loop's body, returning recorded observations (see the module docstring).

    Args:
        states: the observations in read order.
        description: the robot (safety limits).
        resync_rad: the goals the safety stage starts from (rad).
    """

    def __init__(
        self, states: list[msg.State], description: RobotDescription, resync_rad: FloatArray
    ) -> None:
        self.states = states
        self.safety = SafetyStage(SafetyLimits.from_description(description))
        self.sensor = ReplaySensor()
        self.events: list[BodyEvent] = []
        self.resync_rad = resync_rad
        self.sent: list[FloatArray] = []
        self.next = 0
        n = len(description.joints)
        self._obs = Observation(JointStates.empty(n), Wrench(), Wrench())

    def time_of_next(self) -> float:
        """Body time of the observation the next read returns (s)."""
        if not self.states:
            return 0.0
        return self.states[min(self.next, len(self.states) - 1)].t

    def configure(self, t: float = math.nan) -> None:
        """Nothing to bring up."""
        self.events.append(BodyEvent(t, "configured", "replay"))

    def enable(self, t: float = math.nan) -> None:
        """Start the safety stage from the recorded goals."""
        self.safety.resync(self.resync_rad)
        self.events.append(BodyEvent(t, "enabled", "replay: the recorded starting goals"))

    def read(self, t: float = math.nan) -> Observation:
        """The next recorded observation (buffers reused).

        Raises:
            CommunicationError: the recording has no more observations.
        """
        if self.next >= len(self.states):
            raise CommunicationError("replay", "the recording has no more observations")
        st = self.states[self.next]
        self.next += 1
        return msg.fill_observation(self._obs, st, t)

    def write(self, requested_rad: FloatArray, dt: float) -> FloatArray:
        """Limit the goals (rad) as the run's safety stage did; keep what would be sent."""
        sent = self.safety.apply(requested_rad, dt)
        self.sent.append(sent.copy())
        return sent

    def hold(self, t: float, reason: str) -> None:
        """Record the hold."""
        self.events.append(BodyEvent(t, "hold", reason))

    def disable(self, t: float = math.nan, reason: str = "disabled") -> None:
        """Record the torque-off."""
        self.events.append(BodyEvent(t, "torque_off", reason))

    def estop(self, t: float = math.nan, reason: str = "e-stop") -> None:
        """Record the e-stop."""
        self.events.append(BodyEvent(t, "estop", reason))


class ReplayPlant:
    """Time as recorded: the body time of the observation the next read returns (s).

    ``follows_time`` as the recorded run's loop (its header's ``follows_time``: a brain's).
    """

    def __init__(self, body: ReplayBody) -> None:
        self.body = body
        self.follows_time = False

    @property
    def time_s(self) -> float:
        """Body time of the next recorded observation (s)."""
        return self.body.time_of_next()

    def advance(self, dt: float) -> None:
        """Nothing: the next read moves to the next observation."""

    def truth(self, out: TruthSample) -> None:
        """No simulator here: the truth stays unknown (NaN)."""


@dataclass(slots=True)
class ReplayReport:
    """The outcome of a replay.

    Attributes:
        path: the recording.
        ticks, tare_samples: control ticks and tare samples replayed.
        identical: every tick's ``q_req`` and every command's sent goals have the recorded
            bits.
        mismatch: the first difference in words (``None``: identical).
        other_columns: controller trace columns (beyond ``q_req``/``q_sent``) that differ.
        notes: what was skipped, in words.
        wall_s: wall time of the replay loop (s); simulated_s: control time replayed (s).
        result: the replay's loop result (its trace has the replayed rows).
        header: the header the run was rebuilt from (:func:`run_header`).
    """

    path: Path
    ticks: int
    tare_samples: int
    identical: bool
    mismatch: str | None
    other_columns: list[str]
    notes: list[str]
    wall_s: float
    simulated_s: float
    result: LoopResult
    header: dict[str, Any] = field(default_factory=dict)

    @property
    def speed(self) -> float:
        """Control time replayed over wall time (x real time)."""
        return self.simulated_s / self.wall_s if self.wall_s > 0 else math.inf


def load_description_of(rec: Recording, notes: list[str]) -> RobotDescription:
    """The robot the recording names: its file if it is still there, else its name.

    Raises:
        RecordingError: no robot in the header, or it cannot be loaded.
    """
    import hashlib

    from robot_runtime.description import load_description

    path = str(rec.path)
    name = _require(rec.header, "robot", path, "replay does not know the robot")
    where = rec.header.get("robot_file")
    target = where if isinstance(where, str) and Path(where).is_file() else str(name)
    try:
        description = load_description(target)
    except ConfigError as exc:
        raise RecordingError(path, f"cannot load the recorded robot {name!r}: {exc}") from None
    sha = rec.header.get("robot_sha256")
    if sha and Path(description.source).is_file():
        now = hashlib.sha256(Path(description.source).read_bytes()).hexdigest()
        if now != sha:
            notes.append(f"the robot file {description.source} changed since the recording")
    if list(description.joint_names) != list(rec.header.get("joint_names", [])):
        raise RecordingError(
            path, f"the robot {name!r} has other joints than the recording: cannot replay"
        )
    return description


def _bits(a: FloatArray) -> NDArray[np.uint64]:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def _first_difference(
    replayed: FloatArray, recorded: FloatArray, names: list[str]
) -> tuple[int, int] | None:
    diff = _bits(replayed) != _bits(recorded)
    if not diff.any():
        return None
    k, j = np.argwhere(diff)[0]
    return int(k), int(j)


def replay(
    rec: Recording,
    on_tick: Callable[[NDArray[np.float64]], None] | None = None,
    *,
    scenario: str | None = None,
    controller: str | None = None,
) -> ReplayReport:
    """Re-run the recorded controller on the recorded observations; compare its commands.
    ``on_tick`` gets each replayed trace row (a dashboard or an .rrd export).
    ``scenario``/``controller`` (names or TOML paths) say what the recording does not (an
    old ``record --connect`` file), or replace what it says (see :func:`run_header`).

    Raises:
        RecordingError: the header lacks what replay needs (parameters, control period:
            the words say what to pass; robot), or the recording has no usable run.
    """
    from robot_runtime.control.paper import PaperController
    from robot_runtime.loop import SensorMount, run_closed_loop
    from robot_runtime.model.sagittal import SagittalModel

    path = str(rec.path)
    h, header_notes = run_header(rec, scenario, controller)
    missing = _missing_run(h)
    if missing is not None:
        raise RecordingError(path, missing)
    rec = Recording(rec.path, h, rec.records, rec.tail, rec.size_bytes)
    inputs = extract_inputs(rec)
    notes = header_notes + list(inputs.notes)
    description = load_description_of(rec, notes)
    params = params_from_json(h["params"], path)
    dt = float(h["control_dt_s"])
    mount = SensorMount(**_require(h, "mount", path, "the F/T mount is unknown"))
    body = ReplayBody(inputs.states, description, inputs.resync_rad)
    plant = ReplayPlant(body)
    # a brain's run kept control time on the body's clock (robot_runtime.loop.Plant): so does
    # its replay, or a STATE the link lost or merged would replay as one period
    plant.follows_time = bool(h.get("follows_time"))
    paper = PaperController(SagittalModel.from_description(description), params)
    wall0 = time.perf_counter()
    result = run_closed_loop(
        description,
        params,
        body,
        plant,
        mount,
        inputs.ticks * dt,
        dt,
        controller=paper,
        ticks=inputs.ticks,
        tare_samples=inputs.tare_samples,
        ft_timeout_s=float(h.get("ft_timeout_s", 0.2)),
        on_tick=on_tick,
    )
    wall = time.perf_counter() - wall0
    cols = list(result.columns)
    joints = list(description.joint_names)
    mismatch: str | None = None
    ticks = min(len(result.trace), inputs.ticks)
    if len(result.trace) != inputs.ticks:
        mismatch = f"the replay ran {len(result.trace)} ticks, the recording has {inputs.ticks}" + (
            f" (the replay ended: {result.fault})" if result.fault else ""
        )
    q_idx = [cols.index(f"q_req_{j}") for j in joints]
    recorded = inputs.rows
    if len(recorded) >= ticks and ticks > 0:
        first = _first_difference(result.trace[:ticks, q_idx], recorded[:ticks, q_idx], joints)
        if first is not None:
            k, j = first
            a, b = recorded[k, q_idx[j]], result.trace[k, q_idx[j]]
            mismatch = (
                f"q_req differs first at tick {k} (t = {recorded[k, 0]:.3f} s), joint "
                f"{joints[j]}: recorded {a!r}, replayed {b!r} (difference {b - a:.3g} rad)"
            )
    elif ticks > 0:
        notes.append("no trace rows recorded: q_req not compared, only the sent goals")
    sent_mismatch: str | None = None
    n_sent = min(len(body.sent), len(inputs.goals))
    if n_sent:
        first = _first_difference(
            np.array(body.sent[:n_sent]), np.array(inputs.goals[:n_sent]), joints
        )
        if first is not None:
            k, j = first
            tare = inputs.tare_samples
            where = f"tare sample {k}" if k < tare else f"tick {k - tare}"
            a, b = inputs.goals[k][j], body.sent[k][j]
            sent_mismatch = (
                f"the sent goal differs first at {where}, joint {joints[j]}: recorded {a!r}, "
                f"replayed {b!r}"
            )
    if mismatch is None:
        mismatch = sent_mismatch
    elif sent_mismatch is not None:
        notes.append(sent_mismatch)
    other: list[str] = []
    if len(recorded) >= ticks and ticks > 0:
        for i, c in enumerate(cols):
            if c.startswith(NOT_REPRODUCED_PREFIXES) or c.startswith("q_req_"):
                continue
            if not np.array_equal(_bits(result.trace[:ticks, i]), _bits(recorded[:ticks, i])):
                other.append(c)
    return ReplayReport(
        rec.path,
        ticks,
        inputs.tare_samples,
        mismatch is None,
        mismatch,
        other,
        notes,
        wall,
        ticks * dt,
        result,
        h,
    )
