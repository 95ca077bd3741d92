"""Wacoh-tech DynPick: codec (golden replies, round trips, fuzzing), emulator, driver.

The protocol reference (§3.3) gives the shapes rather than hex dumps: a 27-byte record (a
digit, 6 x 4 hex digits, CR LF), 8192 at zero load, a 46-byte sensitivity reply, one- and
two-character requests.  The golden bytes below are built from those facts; the driver's
codec and the emulator's builders, written apart, must both reproduce them.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
import time
from collections.abc import Iterator

import mujoco
import numpy as np
import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from drivers.dynpick import DynPickSensor, codec
from robot_runtime.description import load_description
from robot_runtime.errors import CommunicationError, LifecycleError
from robot_runtime.hal import ForceTorqueSensor, Lifecycle
from sim_backend.devices import SimForceTorqueSensor
from sim_backend.emulators import dynpick as emu_dp
from sim_backend.emulators.dynpick import DynPickEmulator
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld
from tests.hal_contract import (
    FloatArray,
    ForceTorqueSensorContract,
    check_a_stalled_reader_is_not_a_silent_sensor,
    state,
)


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return build_model(load_description("small14"))


@pytest.fixture
def world(model: mujoco.MjModel) -> SimWorld:
    return SimWorld(model, keyframe="home")


@pytest.fixture
def emulator(world: SimWorld) -> Iterator[DynPickEmulator]:
    emu = DynPickEmulator(world).start()
    yield emu
    emu.close()


@pytest.fixture(autouse=True)
def _no_thread_leak() -> Iterator[None]:
    """Every test leaves no reader, poller or emulator thread behind."""
    yield
    ours = [t for t in threading.enumerate() if t.name.startswith(("dynpick-",))]
    for t in ours:
        t.join(timeout=1.0)
    assert not [t.name for t in ours if t.is_alive()]


def _wait(cond: object, timeout_s: float = 1.0) -> bool:
    assert callable(cond)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.002)
    return bool(cond())


# ---------------------------------------------------------------------- golden replies

ZERO_RECORD = b"0" + b"2000" * 6 + b"\r\n"
SENS_REPLY = b"32.800,32.815,32.835,1653.80,1634.82,1636.14\r\n"
SENS = (32.8, 32.815, 32.835, 1653.8, 1634.82, 1636.14)


def test_golden_requests() -> None:
    assert codec.REQUEST_RECORD == b"R"
    assert codec.REQUEST_SENSITIVITIES == b"p"
    assert codec.RESET_OFFSET == b"O"
    assert (codec.START_CONTINUOUS, codec.STOP_CONTINUOUS) == (b"S", b"E")
    assert codec.QUERY_DIVIDER == b"0F"
    assert [codec.set_divider_request(d) for d in (1, 2, 4, 8)] == [b"1F", b"2F", b"4F", b"8F"]
    with pytest.raises(ValueError, match="divider"):
        codec.set_divider_request(3)


def test_golden_records_both_implementations() -> None:
    assert len(ZERO_RECORD) == codec.RECORD_LENGTH == 27
    assert codec.encode_record(0, [8192] * 6) == ZERO_RECORD
    assert emu_dp.build_record(0, [8192] * 6) == ZERO_RECORD
    rec = codec.parse_record(ZERO_RECORD)
    assert rec == codec.Record(0, (8192,) * 6)
    f, t = codec.counts_to_wrench(rec.counts, SENS)
    assert f == (0.0, 0.0, 0.0) and t == (0.0, 0.0, 0.0)
    loaded = b"7" + b"2148" + b"1EB8" + b"2000" + b"2672" + b"2000" + b"19A1" + b"\r\n"
    assert emu_dp.build_record(7, [0x2148, 0x1EB8, 0x2000, 0x2672, 0x2000, 0x19A1]) == loaded
    rec = codec.parse_record(loaded)
    f, t = codec.counts_to_wrench(rec.counts, SENS)
    np.testing.assert_allclose(f, [328 / 32.8, -328 / 32.815, 0.0])
    np.testing.assert_allclose(t, [1650 / 1653.8, 0.0, -1631 / 1636.14])


def test_golden_sensitivity_reply_both_implementations() -> None:
    assert len(SENS_REPLY) == codec.SENSITIVITY_REPLY_LENGTH == 46
    assert emu_dp.format_sensitivities(emu_dp.DEFAULT_SENSITIVITIES) == SENS_REPLY
    assert codec.parse_sensitivities(SENS_REPLY) == SENS
    cal = codec.sensitivity_calibration(SENS)
    assert cal.bias == (8192.0,) * 6
    assert cal.matrix[3][3] == pytest.approx(1 / 1653.8)


def test_record_parser_rejects_what_is_not_a_record() -> None:
    for bad, why in (
        (ZERO_RECORD[:-1], "27 bytes"),
        (b"A" + ZERO_RECORD[1:], "not a digit"),
        (ZERO_RECORD[:5] + b"G" + ZERO_RECORD[6:], "not hexadecimal"),
        (ZERO_RECORD[:5] + b"+" + ZERO_RECORD[6:], "not hexadecimal"),
        (ZERO_RECORD[:-2] + b"\n\r", "line end"),
    ):
        with pytest.raises(codec.DynPickProtocolError, match=why):
            codec.parse_record(bad)
    for bad in (b"1,2,3,4,5\r\n", b"1,2,3,4,5,nan\r\n", b"1,2,3,4,5,1_0\r\n", b"1,2,3,4,5,0\r\n"):
        with pytest.raises(codec.DynPickProtocolError):
            codec.parse_sensitivities(bad)
    assert codec.parse_divider_reply(b"4\r\n") == 4
    with pytest.raises(codec.DynPickProtocolError):
        codec.parse_divider_reply(b"3\r\n")


# ---------------------------------------------------------------------- round trips

counts_st = st.lists(st.integers(0, 0xFFFF), min_size=6, max_size=6)


@given(st.integers(0, 9), counts_st)
def test_record_round_trip(counter: int, counts: list[int]) -> None:
    frame = emu_dp.build_record(counter, counts)
    assert frame == codec.encode_record(counter, counts)
    assert codec.parse_record(frame) == (counter, tuple(counts))
    assert codec.parse_record(frame.lower()) == (counter, tuple(counts))  # sscanf's %x


@given(
    st.lists(st.tuples(st.integers(0, 9), counts_st), min_size=1, max_size=8),
    st.lists(st.integers(0, 300), max_size=6),
)
def test_continuous_records_round_trip_in_chunks(
    records: list[tuple[int, list[int]]], cuts: list[int]
) -> None:
    stream = b"".join(emu_dp.build_record(c, v) for c, v in records)
    parser = codec.RecordParser()
    got: list[codec.Record] = []
    edges = sorted(min(c, len(stream)) for c in cuts)
    for a, b in zip([0, *edges], [*edges, len(stream)], strict=True):
        got += parser.feed(stream[a:b])
    assert got == [(c, tuple(v)) for c, v in records]


@given(
    st.tuples(*[st.floats(10.0, 99.0)] * 3),
    st.tuples(*[st.floats(1000.0, 9999.0)] * 3),
)
def test_sensitivities_round_trip(
    force: tuple[float, float, float], moment: tuple[float, float, float]
) -> None:
    reply = emu_dp.format_sensitivities((*force, *moment))
    assert len(reply) == 46
    got = codec.parse_sensitivities(reply)
    np.testing.assert_allclose(got[:3], force, atol=5e-4 + 1e-9)
    np.testing.assert_allclose(got[3:], moment, atol=5e-3 + 1e-9)


# ---------------------------------------------------------------------- fuzzing

N_FUZZ = 100_000


def _is_subsequence(small: list[codec.Record], big: list[codec.Record]) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


def test_record_parser_fuzz() -> None:
    """100 000 generated and mutated record streams.  The parsers raise nothing but
    DynPickProtocolError; the stream parser accepts only records that were sent, in order,
    and never the mutated one (a character made non-hex, a byte lost or added, the stream
    cut), whatever the chunking.  A hex digit turned into another hex digit is not generated:
    without a checksum no parser can catch it."""
    rng = np.random.default_rng(11)
    pool_counts = rng.integers(0, 0x4000, size=(4096, 6)).tolist()
    pool = [(emu_dp.build_record(i % 10, c), codec.Record(i % 10, tuple(c)))
            for i, c in enumerate(pool_counts)]  # fmt: skip
    noise = [rng.integers(0, 256, size=1 + k % 60, dtype=np.uint8).tobytes() for k in range(512)]
    noise = [n.replace(b"\x0a", b"\r\n") for n in noise]  # many line ends
    not_hex = b"GZgz +-_.\x00\xff\r\n"
    kinds = ("none", "replace", "delete", "insert", "truncate", "random")
    r = rng.integers(0, 2**31, size=(N_FUZZ, 10)).tolist()
    parser = codec.RecordParser()
    stats = dict.fromkeys(kinds, 0)
    for row in r:
        n = 1 + row[0] % 4
        picked = [pool[row[1 + i] % 4096] for i in range(n)]
        frames = [f for f, _ in picked]
        kind = kinds[row[5] % 6]
        stats[kind] += 1
        hit = row[6] % n
        f = frames[hit]
        if kind == "replace":
            k = row[7] % 27
            bad = not_hex[row[8] % len(not_hex)]
            if k == 0:
                bad = b"A"[0] if bad in b"0123456789" else bad
            if f[k] == bad:
                bad = b"G"[0]
            frames[hit] = f[:k] + bytes([bad]) + f[k + 1 :]
        elif kind == "delete":
            k = row[7] % 27
            frames[hit] = f[:k] + f[k + 1 :]
        elif kind == "insert":
            # inside the body or just before its line end (an extra byte after the CR may be
            # an LF, which ends this record intact and damages the next one)
            k = row[7] % 26
            frames[hit] = f[:k] + bytes([row[8] % 256]) + f[k:]
        stream = b"".join(frames)
        if kind == "truncate":
            hit = n - 1
            stream = stream[: len(stream) - 1 - row[7] % 27]
        elif kind == "random":
            stream = noise[row[7] % 512] + noise[row[8] % 512]
        parser.reset()
        cut = row[9] % (len(stream) + 1)
        got = parser.feed(stream[:cut]) + parser.feed(stream[cut:])
        with contextlib.suppress(codec.DynPickProtocolError):  # nothing else may escape
            codec.parse_record(stream[:27])
        with contextlib.suppress(codec.DynPickProtocolError):
            codec.parse_sensitivities(stream[:46])
        if kind == "none":
            assert got == [rec for _, rec in picked]
        elif kind == "random":
            for rec in got:  # only well-formed records, present in the input
                assert emu_dp.build_record(rec.counter, rec.counts) in stream
        else:
            others = [rec for i, (_, rec) in enumerate(picked) if i != hit]
            assert _is_subsequence(got, others), (kind, stream)
            assert len(got) <= n - 1, (kind, stream)
    assert min(stats.values()) > N_FUZZ // 10
    assert parser.rejected > N_FUZZ // 10


def test_sensitivity_parser_fuzz() -> None:
    """Mutated ``p`` replies: only DynPickProtocolError, and any accepted reply gives six
    positive finite sensitivities."""
    rng = np.random.default_rng(5)
    good = SENS_REPLY
    alphabet = b"0123456789.,-+eE \r\nnaif_x"
    r = rng.integers(0, 2**31, size=(20_000, 4)).tolist()
    accepted = 0
    for row in r:
        k = row[0] % len(good)
        b = alphabet[row[1] % len(alphabet)]
        mutated = (good[:k] + bytes([b]) + good[k + 1 :], good[:k] + good[k + 1 :])[row[2] % 2]
        try:
            sens = codec.parse_sensitivities(mutated)
        except codec.DynPickProtocolError:
            continue
        accepted += 1
        assert all(math.isfinite(s) and s > 0 for s in sens)
    assert 0 < accepted < len(r)


# ---------------------------------------------------------------------- the emulator


def test_emulator_answers_its_requests(emulator: DynPickEmulator) -> None:
    port = serial.serial_for_url(emulator.port, baudrate=921600, timeout=0.05)
    try:
        port.write(b"p")
        assert port.read(46) == SENS_REPLY
        port.write(b"R")
        first = codec.parse_record(port.read(27))
        port.write(b"R")
        second = codec.parse_record(port.read(27))
        assert second.counter == (first.counter + 1) % 10
        assert second.counts == emulator.counts()
        port.write(b"4F")
        port.write(b"0F")
        assert codec.parse_divider_reply(port.read(3)) == 4
        assert emulator.divider == 4
        port.write(b"V")
        assert port.read_until(b"\r\n") == b"DynPick emulator 1.0\r\n"
        port.write(b"1FS")
        parser = codec.RecordParser()
        records: list[codec.Record] = []
        t0 = time.monotonic()
        while len(records) < 20 and time.monotonic() - t0 < 2.0:
            records += parser.feed(port.read(max(1, port.in_waiting)))
        elapsed = time.monotonic() - t0
        port.write(b"E")
        assert _wait(lambda: not emulator.continuous, 0.5)
        assert 20 <= len(records) <= 1000 * elapsed + 3  # never faster than 1 kHz
        time.sleep(0.01)
        port.reset_input_buffer()
        counters = [rec.counter for rec in records]
        assert all((b - a) % 10 == 1 for a, b in itertools.pairwise(counters))
        port.write(b"O")  # zero at the present load
        port.write(b"R")
        assert codec.parse_record(port.read(27)).counts == (8192,) * 6
    finally:
        port.close()


def test_emulator_refuses_bad_settings(world: SimWorld) -> None:
    with pytest.raises(ValueError, match="46"):
        DynPickEmulator(world, sensitivities=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
    with pytest.raises(ValueError, match="Generator"):
        DynPickEmulator(world, garble_rate=0.1)


# ---------------------------------------------------------------------- the HAL contract


class TestDynPickSensorContract(ForceTorqueSensorContract):
    """The HAL contract on the driver and the emulator (unstepped world: constant load)."""

    tare_tolerance_n = 1e-9
    tare_tolerance_nm = 1e-9

    @pytest.fixture(autouse=True)
    def _emulators(self, world: SimWorld) -> Iterator[None]:
        self.world = world
        self.emulators: list[DynPickEmulator] = []
        yield
        for emu in self.emulators:
            emu.close()

    def _emulator(self, records_stop_after_s: float | None = None) -> DynPickEmulator:
        emu = DynPickEmulator(self.world, records_stop_after_s=records_stop_after_s).start()
        self.emulators.append(emu)
        return emu

    @pytest.fixture
    def sensor(self) -> Iterator[ForceTorqueSensor]:
        self.emu = self._emulator()
        sensor = DynPickSensor(self.emu.port, stale_timeout_s=0.1, retries=4)
        yield sensor
        sensor.close()

    def settle(self, sensor: ForceTorqueSensor) -> None:
        time.sleep(0.01)

    def break_next_read(self, sensor: ForceTorqueSensor) -> None:
        # silent well past the stale timeout (0.1 s), and talking again soon after the break so
        # that recover() finds records
        self.emu.inject_silence(0.45)
        time.sleep(0.4)

    def silent_sensor(self) -> ForceTorqueSensor:
        emu = self._emulator(records_stop_after_s=0.0)
        return DynPickSensor(emu.port, first_sample_timeout_s=0.0, stale_timeout_s=5.0)


# ---------------------------------------------------------------------- the driver


def test_bring_up_reads_the_sensitivities(emulator: DynPickEmulator) -> None:
    sensor = DynPickSensor(emulator.port)
    try:
        sensor.configure()
        assert sensor.sensitivities == SENS
        # the poller keeps records coming (waited for generously: the machine is shared)
        assert _wait(lambda: sensor.records_received > 10, 2.0)
        assert sensor.rejected_records == 0
    finally:
        sensor.close()


def test_wrench_follows_the_simulated_bar(world: SimWorld) -> None:
    emu = DynPickEmulator(world, offset_force_n=(0.7, -0.2, 0.9), offset_torque_nm=(0, 0.02, 0))
    truth = SimForceTorqueSensor(world)
    truth.configure()
    sensor = DynPickSensor(emu.start().port)
    quantum = 1.0 / np.array(SENS)
    try:
        sensor.configure()
        sensor.tare(10)
        with emu.lock:
            w0 = truth.read_raw()
            f0, t0 = w0.force_n.copy(), w0.torque_nm.copy()
        for push in ([2.0, 0.0, 0.0], [0.0, 0.0, -3.0], [1.5, 0.5, 1.0]):
            with emu.lock:
                world.apply_bar_force(push)
                world.step(5)
                w1 = truth.read_raw()
                f1, t1 = w1.force_n.copy(), w1.torque_nm.copy()
            df, dt = f1 - f0, t1 - t0

            def matches(df: FloatArray = df, dt: FloatArray = dt) -> bool:
                w = sensor.read()
                return bool(
                    np.all(np.abs(w.force_n - df) <= quantum[:3] + 1e-9)
                    and np.all(np.abs(w.torque_nm - dt) <= quantum[3:] + 1e-9)
                )

            # replies in flight were sampled before the step: wait for one sampled after it
            _wait(matches, 1.0)
            w = sensor.read()
            assert np.all(np.abs(w.force_n - (f1 - f0)) <= quantum[:3] + 1e-9)
            assert np.all(np.abs(w.torque_nm - (t1 - t0)) <= quantum[3:] + 1e-9)
            assert np.linalg.norm(f1 - f0) > 0.5 * np.linalg.norm(push)
    finally:
        sensor.close()
        emu.close()


def test_device_offset_reset(emulator: DynPickEmulator) -> None:
    sensor = DynPickSensor(emulator.port)
    with pytest.raises(LifecycleError):
        sensor.reset_device_offset()
    try:
        sensor.configure()
        sensor.reset_device_offset()
        assert _wait(lambda: not np.any(sensor.read_raw().force_n), 0.5)
        w = sensor.read_raw()
        np.testing.assert_array_equal(w.force_n, 0.0)
        np.testing.assert_array_equal(w.torque_nm, 0.0)
    finally:
        sensor.close()


def test_unknown_port_is_one_clear_error() -> None:
    sensor = DynPickSensor("/dev/no-such-dynpick")
    with pytest.raises(CommunicationError, match="cannot open /dev/no-such-dynpick") as info:
        sensor.configure()
    assert info.value.device == "DynPick on /dev/no-such-dynpick"
    assert state(sensor) is Lifecycle.FAULT


def test_wrong_baud_is_one_clear_error(emulator: DynPickEmulator) -> None:
    sensor = DynPickSensor(emulator.port, baud=115200)
    t0 = time.monotonic()
    with pytest.raises(CommunicationError) as info:
        sensor.configure()
    assert time.monotonic() - t0 < 1.0
    message = str(info.value)
    assert emulator.port in message and "921600" in message and "115200" in message
    sensor.close()


def test_records_that_stop_give_a_stale_stamp_then_a_named_error(world: SimWorld) -> None:
    # generous margins: the machine is shared, and only the order of events is under test
    with DynPickEmulator(world, records_stop_after_s=0.1) as emu:
        sensor = DynPickSensor(emu.port, stale_timeout_s=1.0)
        try:
            sensor.configure()
            time.sleep(0.3)
            first = sensor.read().stamp_s
            time.sleep(0.05)
            assert sensor.read().stamp_s == first
            time.sleep(1.0)
            with pytest.raises(CommunicationError, match="no valid record") as info:
                sensor.read()
            assert emu.port in str(info.value)
        finally:
            sensor.close()


def test_a_stalled_poller_is_not_a_silent_sensor(emulator: DynPickEmulator) -> None:
    # generous margins: the machine is shared, and only the order of events is under test
    sensor = DynPickSensor(emulator.port, stale_timeout_s=0.5)
    sensor.configure()
    check_a_stalled_reader_is_not_a_silent_sensor(sensor, "no valid record")


def test_bus_gone_is_a_named_error(emulator: DynPickEmulator) -> None:
    sensor = DynPickSensor(emulator.port)
    sensor.configure()
    emulator.disconnect()
    t0 = time.monotonic()
    err: CommunicationError | None = None
    while err is None and time.monotonic() - t0 < 2.0:
        try:
            sensor.read()
        except CommunicationError as exc:
            err = exc
        time.sleep(0.005)
    assert err is not None, "reads went on after the port vanished"
    assert time.monotonic() - t0 < 0.5 + 1.0  # margin for a stalled reader thread
    # the reader's I/O error, or (its thread starved on a loaded machine) the staleness
    assert "failed" in str(err) or "stopped answering" in str(err), err
    assert emulator.port in str(err)
    sensor.close()
    assert state(sensor) is Lifecycle.UNCONFIGURED


def test_garbled_records_are_skipped(world: SimWorld) -> None:
    rng = np.random.default_rng(9)
    with DynPickEmulator(world, garble_rate=0.3, rng=rng) as emu:
        sensor = DynPickSensor(emu.port)
        try:
            sensor.configure()
            assert _wait(lambda: sensor.rejected_records > 5 and sensor.records_received > 20, 2)
            w = sensor.read_raw()
            f, t = codec.counts_to_wrench(emu.counts(), SENS)
            np.testing.assert_allclose(w.force_n, f, atol=1e-12)
            np.testing.assert_allclose(w.torque_nm, t, atol=1e-12)
        finally:
            sensor.close()
