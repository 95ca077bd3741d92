"""The operator's run through the wires: closed-loop rate against the wire, and the latency from
a bar-force change to the first servo command that reacts.  One process: the real drivers
(Dynamixel bus, FT 300), the byte-exact emulators on ptys and MuJoCo behind them, composed as
:func:`robot_runtime.session.run_emulated_session` composes them (robot ``small14``, hardware
``emulated-dynamixel``, controller and control period of scenario ``stand``: 200 Hz).

1. **Rate.**  The closed loop (:func:`robot_runtime.loop.run_closed_loop`) with ``realtime``
   off: each tick starts when the previous one ends, so it runs as fast as the wire, the
   drivers, the controller and the physics let it.  The rate is cycles per second of wall time,
   from the instants each tick's goal packet leaves the driver: the median interval (robust to
   the host's stalls, which are counted: an interval over ``STALL_S``) and the mean.  The limit
   is the wire: the bytes of one control cycle, from the packets the driver builds (the state
   Sync Read, the 14 status replies, the goal Sync Write as it was sent, and the supply /
   hardware-error polls the driver adds every few cycles, amortised), times 10 bits a byte
   over the baud rate, plus the servos' Return Delay Times (read back from the emulated servos:
   0 after configure).  Printed beside: the bytes counted on the port in the run, the driver's
   own ``cycle_wire_s`` (no polls), the wire's share of the configured 5 ms cycle, and, as a
   peer measured in the same run, the bare bus cycle of ``bench/bus_cycle.py`` (read + write
   back to back, no polls, no controller, no physics).

2. **Latency.**  The same stack paced at 200 Hz, the robot standing, nobody on the bar.  From
   ``--settle`` s after the loop starts, the force on the bar steps at jittered wall times:
   a preload of ``+A/2``, then ``-A, +A, ...`` (``--force`` A, along x), each level held as
   long as the next (pairs of equal holds drawn in ``--gap`` s), so the arm's admittance swings
   the tip about where it started.  The robot must not step: the controller steps as soon as
   the predicted ZMP leaves its region, which a push of 0.15 N held half a second already does
   (and a random walk of the tip at 0.1 N, with unpaired holds, after some seconds); the push
   envelope of the controller config, 0.43 N, is the push the robot follows *by stepping*.
   The bench's operator profile returns the new level from the next physics step on; ``t0``
   is the moment that step has finished (the world carries the force: the FT 300 emulator,
   which samples under the same lock, sees it from then on).  Each goal Sync Write is stamped
   as its bytes leave the driver (a subclass of :class:`~drivers.dynamixel.bus.DynamixelBus`,
   its packets unchanged), with the bar force ``f_x`` the controller used in that tick.  The
   command that reacts is the first one written after ``t0`` in a tick whose ``f_x`` has
   moved by more than half the step from its value before (median of the ticks of the
   ``BASELINE_S`` before ``t0``); the latency is when it left minus ``t0``.  Its floor on real
   hardware is the FT 300's stream frame on the wire (16 bytes at 19 200 Bd) plus one control
   period; the split at the frame's arrival in the driver (its reader thread's stamp) is
   printed.  So is a check that the commands did respond (:func:`response_check`): the
   controller's tip accelerates along the step, and the arm goals sent change, with one sign
   per step sign, by far more than they did before the step.  The preload is not an event.

What the emulation leaves out, so read the figures with it: the FT 300 emulator writes a
stream frame the moment it samples the world (a real sensor's frame takes 8.3 ms on the wire),
so the emulated latency lacks that term, and can come out below the floor; and in one process
the emulated servos' position loops, the physics and the loop share one interpreter lock, so
the loop may not hold 200 Hz (its overruns and achieved period are printed, with the floor at
the achieved period when it did not).

Clocks: every stamp is ``time.monotonic()``, the FT 300 driver's clock.  The machine is
shared (2 cores, stalls of 100-300 ms): figures are medians and percentiles, and stalls are
counted rather than failed on.  A full run takes about a minute.

    .venv/bin/python bench/operator_run.py [--seconds 10] [--events 60] [--force 0.1]
        [--gap 0.5 0.8] [--settle 1.5] [--seed 0] [--pin] [--no-peer] [--skip rate|latency]
        [--markdown]

``--markdown`` prints the header line, the two parts' tables and their lines as a list.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import serial
from benchtable import header, print_markdown
from numpy.typing import NDArray

from drivers.dynamixel import codec
from drivers.dynamixel.bus import ADDR_GOAL_POSITION, ADDR_HARDWARE_ERROR, DynamixelBus
from drivers.dynamixel.tables import (
    STATE_BLOCK_ADDRESS,
    STATE_BLOCK_SIZE,
    SUPPLY_BLOCK_ADDRESS,
    SUPPLY_BLOCK_SIZE,
)
from drivers.ft300.codec import STREAM_FRAME_LENGTH
from robot_runtime.body import Body, Observation
from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.control.whole_body import initial_pose
from robot_runtime.description import SIDES, RobotDescription, load_description
from robot_runtime.hardware import HardwareConfig, load_hardware
from robot_runtime.loop import FT_TIMEOUT_S, LoopResult, SensorMount, TruthSample, run_closed_loop
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.protection import Protection
from robot_runtime.registry import body_backend, ft_sensor_driver
from robot_runtime.safety import SafetyLimits, SafetyStage
from robot_runtime.scenario import load_scenario
from sim_backend.backend import SimPlant
from sim_backend.emulated import EmulatedOptions

FloatArray = NDArray[np.float64]

ROBOT = "small14"
HARDWARE = "emulated-dynamixel"
SCENARIO = "stand"
BAUD = 1_000_000
#: An interval between two goal packets longer than this is a stall of the host (s).
STALL_S = 0.05
#: Ticks before ``t0`` whose median ``f_x`` is the pre-step value (s).
BASELINE_S = 0.1
#: Half-width of the second difference that checks the response (s).
RESPONSE_WINDOW_S = 0.15
#: Window of the arm goals' change after the reacting command (s of control time).
GOAL_WINDOW_S = 0.05
#: After the last event, the paced run goes on this long (s).
TAIL_S = 0.6
#: How the bench ends a run: reported by :meth:`BenchPlant.truth` as a "fall".
STOP = "bench: measurement done"


# ------------------------------------------------------------------------------ the pieces


class TimedDynamixelBus(DynamixelBus):
    """The Dynamixel driver, unchanged, with its port traffic counted: bytes written and read,
    and the instant (``time.monotonic``) and length of each goal Sync Write as its bytes have
    been handed to the port."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.bytes_out = 0
        self.bytes_in = 0
        self.last_goal_s = math.nan
        self.goal_lengths: list[int] = []
        self._goal_head = bytes((codec.Instruction.SYNC_WRITE,)) + ADDR_GOAL_POSITION.to_bytes(
            2, "little"
        )

    def _port_write(self, port: serial.SerialBase, packet: bytes) -> None:
        super()._port_write(port, packet)
        now = time.monotonic()
        self.bytes_out += len(packet)
        # header (4), id, length (2), instruction, then the Sync Write's start address
        if packet[7:10] == self._goal_head:
            self.last_goal_s = now
            self.goal_lengths.append(len(packet))

    def _port_read(self, port: serial.SerialBase, size: int) -> bytes:
        data = super()._port_read(port, size)
        self.bytes_in += len(data)
        return data


class StampedBody(Body):
    """:class:`Body` keeping the stamp of the wrench each read returned (the FT 300 driver's
    arrival time of the newest frame, ``time.monotonic``)."""

    last_ft_stamp_s = math.nan

    def read(self, t: float = math.nan) -> Observation:
        obs = super().read(t)
        self.last_ft_stamp_s = obs.wrench.stamp_s
        return obs


class StepOperator:
    """The operator for :class:`~sim_backend.backend.SimPlant` (it calls :meth:`force_at` once
    a control period, before the physics steps): no force until :meth:`arm`, then
    ``levels[k]`` (N, along ``direction``) from wall time ``arm + at_s[k]`` on.  The level takes
    effect at the first physics step after its time; which level that step applied, and when,
    is left in :attr:`pending` and :attr:`applied_s` for :class:`BenchPlant`."""

    def __init__(
        self,
        levels: Sequence[float] = (),
        at_s: Sequence[float] = (),
        direction: tuple[float, float, float] = (1.0, 0.0, 0.0),
    ) -> None:
        if len(levels) != len(at_s):
            raise ValueError("one time per level")
        self.levels = tuple(levels)
        self.at_s = tuple(at_s)
        self.direction = direction
        self.level = 0.0
        self.next = 0
        self.armed_s = math.nan
        self.pending: int | None = None
        self.applied_s = np.full(len(levels), math.nan)
        self.carried_s = np.full(len(levels), math.nan)

    def arm(self, now: float) -> None:
        """Start the schedule at wall time ``now`` (``time.monotonic``)."""
        self.armed_s = now

    @property
    def done_s(self) -> float:
        """When the last level was carried by the physics (NaN: not yet; inf: no levels)."""
        return float(self.carried_s[-1]) if self.levels else math.inf

    def force_at(self, t: float) -> tuple[float, float, float]:
        """The force (N, world) for the physics step about to run (``t`` is not used: the
        schedule is in wall time)."""
        if self.next < len(self.levels) and not math.isnan(self.armed_s):
            now = time.monotonic()
            if now >= self.armed_s + self.at_s[self.next]:
                self.level = self.levels[self.next]
                self.applied_s[self.next] = now
                self.pending = self.next
                self.next += 1
        d = self.direction
        return self.level * d[0], self.level * d[1], self.level * d[2]


class BenchPlant:
    """The emulated robot's plant for the loop, stamping when the physics has carried a new
    operator level (:attr:`StepOperator.carried_s`), and ending the run (a ``fell`` of
    :data:`STOP`) once :attr:`stop` is set."""

    def __init__(self, inner: SimPlant, operator: StepOperator) -> None:
        self.inner = inner
        self.operator = operator
        self.stop = False
        #: wall and CPU time (this thread's) of each advance (s)
        self.advance_s: list[float] = []
        self.advance_cpu_s: list[float] = []

    @property
    def time_s(self) -> float:
        return self.inner.time_s

    def advance(self, dt: float) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        self.inner.advance(dt)
        self.advance_s.append(time.perf_counter() - t0)
        self.advance_cpu_s.append(time.thread_time() - c0)
        op = self.operator
        if op.pending is not None:
            op.carried_s[op.pending] = time.monotonic()
            op.pending = None

    def truth(self, out: TruthSample) -> None:
        self.inner.truth(out)
        if self.stop and out.fell is None:
            out.fell = STOP


class TickRecorder:
    """The loop's ``on_tick``: per tick, when its goal packet left and the stamp of the wrench
    it used.  The first tick arms the operator and zeroes the byte counts; the run stops
    ``stop_after_s`` after it, or ``tail_s`` after the operator's last level."""

    def __init__(
        self,
        body: StampedBody,
        bus: TimedDynamixelBus,
        plant: BenchPlant,
        *,
        stop_after_s: float = math.inf,
        tail_s: float = TAIL_S,
    ) -> None:
        self.body = body
        self.bus = bus
        self.plant = plant
        self.stop_after_s = stop_after_s
        self.tail_s = tail_s
        self.goal_s: list[float] = []
        self.ft_s: list[float] = []
        self.start_s = math.nan
        self.bytes0 = 0
        self.bytes1 = 0
        self.polls0 = 0
        self.polls1 = 0

    def __call__(self, row: FloatArray) -> None:
        now = time.monotonic()
        bus = self.bus
        if not self.goal_s:
            self.start_s = now
            self.plant.operator.arm(now)
            self.bytes0 = bus.bytes_out + bus.bytes_in
            self.polls0 = bus.stats.polls
        self.goal_s.append(bus.last_goal_s)
        self.ft_s.append(self.body.last_ft_stamp_s)
        self.bytes1 = bus.bytes_out + bus.bytes_in
        self.polls1 = bus.stats.polls
        if now - self.start_s > self.stop_after_s or now - self.plant.operator.done_s > self.tail_s:
            self.plant.stop = True


@dataclass(slots=True)
class Run:
    """One closed-loop run of the bench: the loop's result, the stamps per tick (``goal_s``,
    ``ft_s``, aligned with the first rows of ``result.trace``), the operator's schedule, and the
    bus figures needed for the wire time."""

    result: LoopResult
    goal_s: FloatArray
    ft_s: FloatArray
    operator: StepOperator
    servo_ids: tuple[int, ...]
    goal_packet_bytes: int
    poll_period: int
    polls_per_cycle: float
    counted_bytes_per_cycle: float
    return_delay_s: float
    driver_cycle_wire_s: float
    advance_s: FloatArray
    advance_cpu_s: FloatArray
    bus_stats: dict[str, int] = field(default_factory=dict)

    def column(self, name: str) -> FloatArray:
        """A trace column, cut to the ticks with stamps."""
        return self.result.column(name)[: len(self.goal_s)]


def run_session(
    description: RobotDescription,
    params: ControllerParams,
    hardware: HardwareConfig,
    control_dt_s: float,
    physics_dt_s: float,
    operator: StepOperator,
    *,
    realtime: bool,
    duration_s: float,
    stop_after_s: float = math.inf,
    seed: int = 0,
) -> Run:
    """The closed loop through the wires, composed as ``run_emulated_session`` does (the same
    controller, emulated robot, drivers with the factory's arguments, safety stage,
    protection and F/T timeout), with the bench's bus, body, plant and tick hook."""
    controller = PaperController(SagittalModel.from_description(description), params)
    hip, q0 = initial_pose(description, controller)
    options = EmulatedOptions(physics_dt_s=physics_dt_s, seed=seed)
    # the registry's factory, as the session calls it (it takes any operator with force_at)
    robot = body_backend("emulated")(
        description, hardware, operator, control_dt_s, hip, q0, options
    )
    try:
        hw = robot.hardware_for_drivers()
        sb = hw.servo_bus
        # drivers.factories.open_dynamixel_bus, with this class
        bus = TimedDynamixelBus(
            sb.port,
            description,
            baud=sb.baud,
            timeout_s=sb.timeout_ms / 1000.0,
            retries=sb.retries,
        )
        sensor = ft_sensor_driver(hw.ft_sensor.kind)(hw.ft_sensor, None)
        body = StampedBody(bus, sensor, SafetyStage(SafetyLimits.from_description(description)))
        plant = BenchPlant(robot.plant, operator)
        recorder = TickRecorder(body, bus, plant, stop_after_s=stop_after_s)
        try:
            result = run_closed_loop(
                description,
                params,
                body,
                plant,
                SensorMount.for_description(description),
                duration_s,
                control_dt_s,
                controller=controller,
                realtime=realtime,
                ft_timeout_s=max(FT_TIMEOUT_S, hardware.ft_sensor.stale_timeout_ms * 1e-3),
                on_tick=recorder,
                protection=Protection.from_description(description),
            )
            # Return Delay Time as the servos hold it (2 us units), read behind the bus
            delay = sum(
                robot.servo_emulator.register(sid, "return_delay_time") * 2e-6
                for sid in bus.servo_ids
            )
        finally:
            result_events = body.close_quietly()
        result.events.extend(result_events)
        cycles = max(1, len(recorder.goal_s) - 1)
        lengths = bus.goal_lengths[-len(recorder.goal_s) :] or [0]
        return Run(
            result,
            np.array(recorder.goal_s),
            np.array(recorder.ft_s),
            operator,
            bus.servo_ids,
            int(statistics.median(lengths)),
            bus._poll_period,  # the driver's plan: one poll every this many reads (0: none)
            (recorder.polls1 - recorder.polls0) / cycles,
            (recorder.bytes1 - recorder.bytes0) / cycles,
            delay,
            bus.cycle_wire_s(),
            np.array(plant.advance_s),
            np.array(plant.advance_cpu_s),
            {
                "retries": bus.stats.retries,
                "timeouts": bus.stats.timeouts,
                "crc_errors": bus.stats.crc_errors,
            },
        )
    finally:
        robot.close()


# ------------------------------------------------------------------------------ wire time


@dataclass(frozen=True, slots=True)
class WireCycle:
    """Bytes on the Dynamixel wire per control cycle, from the driver's packets."""

    read_request: int
    replies: int
    goal_write: int
    poll_bytes: float  # one poll's request and replies (supply and error polls alternate)
    poll_period: int
    return_delay_s: float
    baud: int

    @property
    def polls(self) -> float:
        """Poll bytes per cycle, amortised."""
        return self.poll_bytes / self.poll_period if self.poll_period else 0.0

    @property
    def total_bytes(self) -> float:
        return self.read_request + self.replies + self.goal_write + self.polls

    @property
    def wire_s(self) -> float:
        """Wire time of one cycle (s), 8N1, with the return delays of the state read and of
        the polls."""
        delays = self.return_delay_s * (1.0 + (1.0 / self.poll_period if self.poll_period else 0))
        return self.total_bytes * 10.0 / self.baud + delays


def wire_cycle(run: Run, baud: int) -> WireCycle:
    """The cycle's bytes: the state Sync Read, a status packet per servo with the 10-byte
    state block, the goal Sync Write as the driver sent it, and the mean of its two polls
    (voltage and temperature, hardware error status) over its poll period."""
    ids = run.servo_ids
    n = len(ids)
    supply = len(codec.sync_read(SUPPLY_BLOCK_ADDRESS, SUPPLY_BLOCK_SIZE, ids))
    supply += n * (codec.STATUS_OVERHEAD + SUPPLY_BLOCK_SIZE)
    errors = len(codec.sync_read(ADDR_HARDWARE_ERROR, 1, ids))
    errors += n * (codec.STATUS_OVERHEAD + 1)
    return WireCycle(
        read_request=len(codec.sync_read(STATE_BLOCK_ADDRESS, STATE_BLOCK_SIZE, ids)),
        replies=n * (codec.STATUS_OVERHEAD + STATE_BLOCK_SIZE),
        goal_write=run.goal_packet_bytes,
        poll_bytes=0.5 * (supply + errors),
        poll_period=run.poll_period,
        return_delay_s=run.return_delay_s,
        baud=baud,
    )


# ------------------------------------------------------------------------------ part 1


def _ms(v: float) -> str:
    return f"{v * 1e3:.3f}"


class Report:
    """Where the two parts report: plain lines to standard output, or (``markdown``) lines
    and tables kept for :func:`benchtable.print_markdown` at the end."""

    def __init__(self, markdown: bool) -> None:
        self.markdown = markdown
        self.lines: list[str] = []
        self.tables: list[tuple[Sequence[str], Sequence[Sequence[object]]]] = []

    def line(self, text: str) -> None:
        """A line of the report, in both forms."""
        if self.markdown:
            self.lines.append(text.strip())
        else:
            print(text, flush=True)

    def plain(self, text: str) -> None:
        """A line of the plain form only (a table's row there)."""
        if not self.markdown:
            print(text, flush=True)

    def table(self, head: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
        """A table of the Markdown form (the plain form printed its rows as lines)."""
        self.tables.append((head, rows))


def closed_loop_rate(
    description: RobotDescription,
    params: ControllerParams,
    hardware: HardwareConfig,
    dt: float,
    physics_dt: float,
    seconds: float,
    seed: int,
    peer: Callable[[], dict[str, float]] | None,
    out: Report,
) -> None:
    """Part 1 (module docstring): run, then report the rate, the limit and their ratio."""
    baud = hardware.servo_bus.baud
    run = run_session(
        description,
        params,
        hardware,
        dt,
        physics_dt,
        StepOperator(),
        realtime=False,
        # more ticks than the wire lets through in ``seconds``: the bench stops the run
        duration_s=2.0 * seconds * 300.0 * dt,
        stop_after_s=seconds,
        seed=seed,
    )
    w = wire_cycle(run, baud)
    g = run.goal_s[np.isfinite(run.goal_s)]
    intervals = np.diff(g)
    stalls = intervals > STALL_S
    median = float(np.median(intervals))
    span = float(g[-1] - g[0])
    limit_hz = 1.0 / w.wire_s
    tick = float(np.median(run.column("tick_us")[1:])) * 1e-6
    n = len(run.goal_s)
    advance = float(np.median(run.advance_s[-n:]))
    advance_cpu = float(np.median(run.advance_cpu_s[-n:]))
    read_wire = (w.read_request + w.replies) * 10.0 / baud
    out.line(
        f"1. closed-loop rate through the wires, unpaced (realtime off: a tick starts when the "
        f"last one ends), {span:.1f} s of wall time, {len(intervals)} cycles"
    )
    out.line(
        f"   wire per cycle at {baud / 1e6:g} Mbaud, from the driver's packets: state sync read "
        f"{w.read_request} B + {len(run.servo_ids)} status x "
        f"{codec.STATUS_OVERHEAD + STATE_BLOCK_SIZE} B = {w.replies} B + goal sync write "
        f"{w.goal_write} B + polls {w.poll_bytes:.0f} B every {w.poll_period} cycles = "
        f"{w.polls:.1f} B; {w.total_bytes:.1f} B x 10 bit = {_ms(w.total_bytes * 10.0 / baud)} "
        f"ms + return delays {w.return_delay_s * 1e6:.0f} us = {_ms(w.wire_s)} ms"
    )
    out.line(
        f"   cross-checks: counted on the port in the run {run.counted_bytes_per_cycle:.1f} "
        f"B/cycle, polls {run.polls_per_cycle:.4f}/cycle (plan 1/{w.poll_period}); the "
        f"driver's cycle_wire_s (no polls) {_ms(run.driver_cycle_wire_s)} ms"
    )
    limit_text = f"to the wire limit {limit_hz:.1f} Hz = 1 / {_ms(w.wire_s)} ms"
    out.plain(f"   {'rate':<40}{'Hz':>8}{'ratio':>8}   ratio: {limit_text}")
    mean_hz = len(intervals) / span
    rows = [
        ("achieved, median cycle", 1.0 / median),
        ("achieved, mean (stalls included)", mean_hz),
    ]
    cells = [(label, f"{hz:.1f}", f"{hz / limit_hz:.3f}", limit_text) for label, hz in rows]
    for label, hz in rows:
        out.plain(f"   {label:<40}{hz:>8.1f}{hz / limit_hz:>8.3f}")
    if peer is not None:
        bare = peer()
        own = f"to its own limit {bare['limit_ms']:.3f} ms (no polls)"
        ratio = f"loop / bare {1.0 / median / bare['rate_hz']:.3f}"
        cells.append(
            ("peer: bare bus cycle (bus_cycle.py)", f"{bare['rate_hz']:.1f}",
             f"{bare['ratio']:.3f}", f"{own}; {ratio}")
        )  # fmt: skip
        out.plain(
            f"   {'peer: bare bus cycle (bus_cycle.py)':<40}{bare['rate_hz']:>8.1f}"
            f"{bare['ratio']:>8.3f}   {own}; {ratio}"
        )
    out.table(("1. closed-loop rate", "Hz", "ratio", "ratio of what"), cells)
    out.line(
        f"   median cycle {_ms(median)} ms = tick read..write {_ms(tick)} ms (of which the "
        f"state read's wire {_ms(read_wire)} ms) + plant.advance {_ms(advance)} ms (CPU "
        f"{_ms(advance_cpu)} ms: physics and the emulated servos' loops) + the rest "
        f"{_ms(median - tick - advance)} ms"
    )
    out.line(
        f"   stalls > {STALL_S * 1e3:.0f} ms: {int(stalls.sum())} "
        f"({float(intervals[stalls].sum()):.2f} s, longest "
        f"{float(intervals.max()) * 1e3:.0f} ms); bus {run.bus_stats}"
    )
    ending = run.result.fell if run.result.fell != STOP else None
    if run.result.fault or ending:
        out.line(f"   run ended early: {run.result.fault or ending}")
    out.line(
        f"   configured {1.0 / dt:.0f} Hz cycle: wire {_ms(w.wire_s)} ms of {dt * 1e3:g} ms = "
        f"{w.wire_s / dt:.1%} utilisation (idle {_ms(dt - w.wire_s)} ms a cycle)"
    )


# ------------------------------------------------------------------------------ part 2


@dataclass(slots=True)
class Event:
    """One force step and the command that reacted to it (times in s, monotonic)."""

    step_n: float
    t0: float
    latency_s: float = math.nan
    to_frame_s: float = math.nan
    frame_to_out_s: float = math.nan
    ticks_after: int = -1
    tick: int = -1
    why: str = ""


def schedule(
    rng: np.random.Generator, events: int, force_n: float, settle_s: float, gap: tuple[float, float]
) -> StepOperator:
    """``events`` steps of the bar force, after a preload: ``+force/2`` at ``settle_s``, then
    ``-force, +force, ...``, each level held as long as the next (pairs of equal holds drawn
    uniformly in ``gap``, s), so the arm's admittance swings the tip about where it started
    instead of walking it away (a walk makes the robot step)."""
    holds = np.repeat(rng.uniform(gap[0], gap[1], events // 2 + 1), 2)[:events]
    levels = [0.5 * force_n] + [-force_n if k % 2 == 0 else force_n for k in range(events)]
    at = settle_s + np.concatenate(([0.0], np.cumsum(holds)))
    return StepOperator(levels, [float(a) for a in at])


def find_reactions(run: Run) -> list[Event]:
    """Each event's reacting command (the module docstring's definition); the preload (the
    first level) is not an event."""
    op = run.operator
    fx = run.column("f_x")
    g = run.goal_s
    out: list[Event] = []
    for k in range(1, len(op.levels)):
        ev = Event(op.levels[k] - op.levels[k - 1], float(op.carried_s[k]))
        out.append(ev)
        if not math.isfinite(ev.t0):
            ev.why = "never applied (the run ended)"
            continue
        end = float(op.carried_s[k + 1]) if k + 1 < len(op.levels) else math.inf
        base = (g >= ev.t0 - BASELINE_S) & (g < ev.t0)
        if not base.any():
            ev.why = "no tick in the baseline (stall)"
            continue
        pre = float(np.median(fx[base]))
        after = np.flatnonzero((g > ev.t0) & (g < end))
        moved = after[(fx[after] - pre) * math.copysign(1.0, ev.step_n) > 0.5 * abs(ev.step_n)]
        if moved.size == 0:
            ev.why = "f_x never moved by half the step"
            continue
        i = int(moved[0])
        ev.tick = i
        ev.ticks_after = int(np.searchsorted(after, i))
        ev.latency_s = float(g[i] - ev.t0)
        ev.to_frame_s = float(run.ft_s[i] - ev.t0)
        ev.frame_to_out_s = float(g[i] - run.ft_s[i])
    return out


def _pct(v: FloatArray, q: float) -> float:
    return float(np.percentile(v, q)) if v.size else math.nan


def _with_room(events: list[Event], w: int, n: int) -> NDArray[np.intp]:
    """Reacting ticks with ``w`` ticks either side inside their own hold."""
    ticks = [e.tick for e in events]
    bounds = [0, *ticks, n]
    return np.array(
        [t for k, t in enumerate(ticks) if t - w >= bounds[k] and t + w < bounds[k + 2]],
        dtype=np.intp,
    )


def response_check(
    run: Run, events: list[Event], description: RobotDescription, dt: float
) -> list[str]:
    """Whether the commands responded.  The controller's tip ``re_x``: its second difference
    over ``RESPONSE_WINDOW_S`` of control time either side of the reacting tick, times the
    step's sign, is > 0 (Eq. 2: the tip accelerates along the force).  The arm goals sent:
    the change from the last command before the reacting one to ``GOAL_WINDOW_S`` of control
    time after it, times the step's sign, against the same change over the window before
    (what the goals did without this step); a response is a change of one sign, well above
    the one before.  Windows stay inside the event's own hold."""
    n = len(run.goal_s)
    sign_at = {e.tick: math.copysign(1.0, e.step_n) for e in events}
    w = max(1, round(RESPONSE_WINDOW_S / dt))
    idx = _with_room(events, w, n)
    lines = []
    if idx.size:
        sign = np.array([sign_at[int(i)] for i in idx])
        re_x = run.column("re_x")
        re = (re_x[idx + w] - 2.0 * re_x[idx] + re_x[idx - w]) * sign
        lines.append(
            f"   response: controller tip re_x, second difference over +-{w} ticks "
            f"({w * dt * 1e3:.0f} ms of control time) x the step's sign, {re.mean() * 1e3:+.3f} "
            f"mm mean, > 0 (along the force, Eq. 2) in {int((re > 0).sum())}/{idx.size} events"
        )
    wg = max(1, round(GOAL_WINDOW_S / dt))
    idx = _with_room(events, wg + 1, n)
    if idx.size:
        sign = np.array([sign_at[int(i)] for i in idx])
        parts = []
        for side in SIDES:
            for role in ("shoulder_pitch", "elbow"):
                name = description.joint(role, side).name
                q = run.column(f"q_sent_{name}")
                after = (q[idx + wg] - q[idx - 1]) * sign * 1e3
                before = (q[idx - 1] - q[idx - 1 - wg]) * sign * 1e3
                same = int((np.sign(after) == np.sign(after.mean())).sum())
                parts.append(
                    f"{name} {after.mean():+.1f} ({same} one sign; before {before.mean():+.1f})"
                )
        lines.append(
            f"   arm goals sent, change over {wg} ticks ({wg * dt * 1e3:.0f} ms of control time) "
            f"from the last command before the reacting one x the step's sign, mean mrad, "
            f"{idx.size} events: " + "; ".join(parts)
        )
    return lines or ["   response: no event had room for the checks"]


def force_step_latency(
    description: RobotDescription,
    params: ControllerParams,
    hardware: HardwareConfig,
    dt: float,
    physics_dt: float,
    events: int,
    force_n: float,
    settle_s: float,
    gap: tuple[float, float],
    seed: int,
    out: Report,
) -> None:
    """Part 2 (module docstring): run, then report the latency and its floor."""
    operator = schedule(np.random.default_rng(seed), events, force_n, settle_s, gap)
    expected = operator.at_s[-1] + TAIL_S + 1.0
    run = run_session(
        description,
        params,
        hardware,
        dt,
        physics_dt,
        operator,
        realtime=True,
        duration_s=2.0 * expected,  # the bench stops the run TAIL_S after the last event
        seed=seed,
    )
    found = find_reactions(run)
    good = [e for e in found if math.isfinite(e.latency_s)]
    lat = np.array([e.latency_s for e in good]) * 1e3
    to_frame = np.array([e.to_frame_s for e in good]) * 1e3
    frame_out = np.array([e.frame_to_out_s for e in good]) * 1e3
    late = np.array([e.ticks_after for e in good], dtype=float)
    ft = hardware.ft_sensor
    frame_s = STREAM_FRAME_LENGTH * 10.0 / ft.baud
    floor_ms = (frame_s + dt) * 1e3
    res = run.result
    n = len(run.goal_s)
    periods = np.diff(run.goal_s[np.isfinite(run.goal_s)])
    carried = run.operator.carried_s - run.operator.applied_s
    out.line(
        f"2. bar force step -> first servo command that reacts: loop paced at {1.0 / dt:.0f} Hz, "
        f"standing, bar force +{0.5 * force_n:g} N (preload), then -+{force_n:g} N along x in "
        f"turn (push envelope {params.push_envelope_n:g} N), holds of {gap[0]:g}..{gap[1]:g} s"
    )
    out.line(
        f"   floor {floor_ms:.3f} ms = the FT 300 stream frame on the wire ({STREAM_FRAME_LENGTH} "
        f"B x 10 bit / {ft.baud} Bd = {frame_s * 1e3:.3f} ms) + one control period "
        f"({dt * 1e3:g} ms)"
    )
    out.plain(f"   {'':<36}{'n':>5}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'p50/floor':>11}"
              f"{'p99/floor':>11}")  # fmt: skip
    cells = []
    for label, v in (
        ("t0 -> command out (the latency)", lat),
        ("  t0 -> frame in the F/T driver", to_frame),
        ("  frame in the driver -> command out", frame_out),
    ):
        ratios = f"{_pct(v, 50) / floor_ms:>11.3f}{_pct(v, 99) / floor_ms:>11.3f}"
        top = v.max() if v.size else math.nan
        out.plain(
            f"   {label:<36}{v.size:>5}{_pct(v, 50):>9.2f}{_pct(v, 99):>9.2f}"
            f"{top:>9.2f}" + (ratios if v is lat else "")
        )
        cells.append(
            (
                label.strip() if v is lat else "of which " + label.strip(),
                f"{v.size}",
                f"{_pct(v, 50):.2f}",
                f"{_pct(v, 99):.2f}",
                f"{top:.2f}",
                f"{_pct(v, 50) / floor_ms:.3f}" if v is lat else "-",
                f"{_pct(v, 99) / floor_ms:.3f}" if v is lat else "-",
            )
        )
    out.table(
        ("2. force step -> command", "n", "p50 ms", "p99 ms", "max ms", "p50/floor", "p99/floor"),
        cells,
    )
    missed = [e for e in found if not math.isfinite(e.latency_s)]
    why = ", ".join(sorted({e.why for e in missed}))
    out.line(
        f"   {len(good)}/{len(found)} events measured"
        + (f" ({len(missed)} not: {why})" if missed else "")
        + f"; the reacting command is the first after t0 in {int((late == 0).sum())}, the "
        f"second in {int((late == 1).sum())}, later in {int((late > 1).sum())}; events over "
        f"50 ms (stalls) {int((lat > 50.0).sum())}; the physics step that carries the force "
        f"(t0 is its end) p50 {np.nanmedian(carried) * 1e3:.3f} ms"
    )
    for line in response_check(run, good, description, dt):
        out.line(line)
    ending = res.fell if res.fell != STOP else None
    steps = len(res.steps)
    out.line(
        f"   loop: {n} ticks, {res.overruns} overran their deadline "
        f"({res.overruns / max(1, n):.0%}); period p50 {_pct(periods, 50) * 1e3:.2f} ms, "
        f"p99 {_pct(periods, 99) * 1e3:.2f} ms; "
        f"tick read..write p50 {np.median(run.column('tick_us')) * 1e-3:.2f} ms, plant.advance "
        f"p50 {np.median(run.advance_s[-n:]) * 1e3:.2f} ms; {steps} steps taken, "
        f"{'fell: ' + ending if ending else 'stood'}"
        + (f", FAULT {res.fault}" if res.fault else "")
        + f"; bus {run.bus_stats}"
    )
    if res.overruns > 0.1 * n:
        achieved = _pct(periods, 50)
        slow_floor = (frame_s + achieved) * 1e3
        out.line(
            f"   NOTE: the loop did not hold its {dt * 1e3:g} ms period; with its achieved period "
            f"(p50 {achieved * 1e3:.2f} ms) the floor is {slow_floor:.3f} ms: latency p50 / "
            f"that {_pct(lat, 50) / slow_floor:.3f}, p99 / that {_pct(lat, 99) / slow_floor:.3f}"
        )


# ------------------------------------------------------------------------------ main


def _peer(baud: int) -> Callable[[], dict[str, float]]:
    def measure() -> dict[str, float]:
        # the bare bus cycle lives beside this file (bench/bus_cycle.py)
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        import bus_cycle

        return bus_cycle.dynamixel_cycle(baud, cycles=500, warmup=50)

    return measure


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="part 1: wall time (s)")
    parser.add_argument("--events", type=int, default=60, help="part 2: force steps (>= 2)")
    parser.add_argument("--force", type=float, default=0.1, help="part 2: level +-N")
    parser.add_argument(
        "--gap", type=float, nargs=2, default=(0.5, 0.8), metavar=("LO", "HI"), help="s"
    )
    parser.add_argument("--settle", type=float, default=1.5, help="part 2: s before the first")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pin", action="store_true", help="pin the process to one CPU")
    parser.add_argument("--no-peer", action="store_true", help="skip the bare bus cycle")
    parser.add_argument("--skip", choices=("rate", "latency"), help="skip one part")
    parser.add_argument(
        "--markdown", action="store_true", help="print the header line and Markdown tables"
    )
    args = parser.parse_args(argv)
    if args.events < 2 or not args.seconds > 0 or not 0.5 <= args.gap[0] <= args.gap[1]:
        parser.error("need --events >= 2, --seconds > 0, 0.5 <= --gap LO <= HI")
    first_line = header(None if argv is None else ["operator_run.py", *argv])
    out = Report(args.markdown)
    t_start = time.perf_counter()
    description = load_description(ROBOT)
    scenario = load_scenario(SCENARIO)
    params = load_params(scenario.controller)
    if args.force > params.push_envelope_n:
        parser.error(f"--force {args.force} exceeds the push envelope {params.push_envelope_n} N")
    hardware = load_hardware(HARDWARE)
    if hardware.servo_bus.baud != BAUD:
        hardware = replace(hardware, servo_bus=replace(hardware.servo_bus, baud=BAUD))
    dt, physics_dt = scenario.control_dt_s, scenario.physics_dt_s
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if args.pin and cpus:
        os.sched_setaffinity(0, {cpus[-1]})
    out.line(
        f"operator's run through the wires: {ROBOT}, hardware {hardware.name} (Dynamixel "
        f"{hardware.servo_bus.baud / 1e6:g} Mbaud, {hardware.ft_sensor.kind} "
        f"{hardware.ft_sensor.baud} Bd), controller {scenario.controller}, control period "
        f"{dt * 1e3:g} ms, physics {physics_dt * 1e3:g} ms; seed {args.seed}; {len(cpus)} CPUs"
        + (f", pinned to CPU {cpus[-1]}" if args.pin and cpus else "")
        + f", load average {os.getloadavg()[0]:.2f}"
    )
    if args.skip != "rate":
        peer = None if args.no_peer else _peer(hardware.servo_bus.baud)
        closed_loop_rate(
            description, params, hardware, dt, physics_dt, args.seconds, args.seed, peer, out
        )
    if args.skip != "latency":
        force_step_latency(
            description,
            params,
            hardware,
            dt,
            physics_dt,
            args.events,
            args.force,
            args.settle,
            (args.gap[0], args.gap[1]),
            args.seed,
            out,
        )
    out.line(
        f"wall time {time.perf_counter() - t_start:.1f} s; load average {os.getloadavg()[0]:.2f}"
    )
    if args.markdown:
        print_markdown(first_line, out.tables, [f"- {line}" for line in out.lines])
    return 0


if __name__ == "__main__":
    sys.exit(main())
