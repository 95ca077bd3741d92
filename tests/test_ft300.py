"""Robotiq FT 300: codec (golden frames, round trips, fuzzing), emulator, driver.

The driver's codec (``drivers.ft300.codec``) and the emulator's builders
(``sim_backend.emulators.ft300``) are independent implementations; the golden frames of the
protocol reference (§3.2) pin both, minimalmodbus checks the emulator from outside, and the
HAL contract suite runs the driver against the emulator on a pty.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator

import minimalmodbus
import mujoco
import numpy as np
import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from calib.model import FtCalibration
from drivers.ft300 import Ft300Sensor, codec
from robot_runtime.description import load_description
from robot_runtime.errors import CommunicationError, DeviceFaultError
from robot_runtime.hal import ForceTorqueSensor, Lifecycle
from sim_backend.devices import SimForceTorqueSensor
from sim_backend.emulators import ft300 as emu_ft300
from sim_backend.emulators.ft300 import Ft300Emulator
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld
from tests.hal_contract import (
    FloatArray,
    ForceTorqueSensorContract,
    check_a_stalled_reader_is_not_a_silent_sensor,
    state,
)

# ---------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return build_model(load_description("small14"))


@pytest.fixture
def world(model: mujoco.MjModel) -> SimWorld:
    return SimWorld(model, keyframe="home")


@pytest.fixture
def emulator(world: SimWorld) -> Iterator[Ft300Emulator]:
    emu = Ft300Emulator(world).start()
    yield emu
    emu.close()


@pytest.fixture(autouse=True)
def _no_thread_leak() -> Iterator[None]:
    """Every test leaves no reader, poller or emulator thread behind."""
    yield
    ours = [t for t in threading.enumerate() if t.name.startswith(("ft300-",))]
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


# ---------------------------------------------------------------------- golden frames

H = bytes.fromhex

GOLDEN_READ_6 = H("09 03 00 B4 00 06 84 A6")
GOLDEN_START = H("09 10 01 9A 00 01 02 02 00 CD CA")
GOLDEN_START_ECHO = H("09 10 01 9A 00 01 21 52")
GOLDEN_READ_1 = H("09 03 00 B4 00 01 C5 64")
GOLDEN_STREAM = H("20 4E 7B 00 38 FE E8 03 7B 00 D3 FF 01 00 30 FB")
GOLDEN_COUNTS = (123, -456, 1000, 123, -45, 1)


def test_crc_check_value_both_implementations() -> None:
    assert codec.crc16_modbus(b"123456789") == 0x4B37
    assert emu_ft300.modbus_crc(b"123456789") == 0x4B37


def test_golden_requests_from_the_codec() -> None:
    assert codec.read_holding_request(180, 6) == GOLDEN_READ_6
    assert codec.read_holding_request(180, 1) == GOLDEN_READ_1
    assert codec.start_stream_request() == GOLDEN_START
    assert codec.write_multiple_request(410, [0x0200], slave=9) == GOLDEN_START
    assert codec.write_reply(410, 1) == GOLDEN_START_ECHO
    assert codec.encode_stream_frame(GOLDEN_COUNTS) == GOLDEN_STREAM


def test_golden_frames_from_the_emulator() -> None:
    assert emu_ft300.build_write_reply(9, 410, 1) == GOLDEN_START_ECHO
    assert emu_ft300.build_stream_frame(GOLDEN_COUNTS) == GOLDEN_STREAM
    assert emu_ft300.parse_request(GOLDEN_READ_6) == (9, 3, 180, 6, ())
    assert emu_ft300.parse_request(GOLDEN_READ_1) == (9, 3, 180, 1, ())
    assert emu_ft300.parse_request(GOLDEN_START) == (9, 16, 410, 1, (0x0200,))
    # the manual's misprint "... 04 A6" is not a valid request
    assert emu_ft300.parse_request(H("09 03 00 B4 00 06 04 A6")) is None


def test_golden_frames_decoded_by_the_codec() -> None:
    assert codec.decode_stream_frame(GOLDEN_STREAM) == GOLDEN_COUNTS
    force, torque = codec.counts_to_wrench(GOLDEN_COUNTS)
    assert force == pytest.approx((1.23, -4.56, 10.0))
    assert torque == pytest.approx((0.123, -0.045, 0.001))
    assert codec.wrench_to_counts((1.23, -4.56, 10.0), (0.123, -0.045, 0.001)) == GOLDEN_COUNTS
    codec.parse_write_reply(GOLDEN_START_ECHO, 410, 1)
    with pytest.raises(codec.CrcMismatchError):
        codec.decode_stream_frame(GOLDEN_STREAM[:-1] + b"\x00")
    with pytest.raises(codec.MalformedFrameError, match="echo"):
        codec.parse_write_reply(GOLDEN_START_ECHO, 411, 1)


def test_register_map_and_identity_decoding() -> None:
    regs = codec.REGISTERS
    assert (regs["force"].address, regs["torque"].address) == (180, 183)
    assert regs["output_mode"].address == 410
    assert (regs["firmware"].address, regs["firmware"].count) == (500, 3)
    assert (regs["serial_number"].address, regs["serial_number"].count) == (510, 4)
    assert regs["production_year"].address == 514
    fw = [0x4654, 0x5303, 0x0002]  # "FT" "S",3 0,2
    assert codec.decode_firmware(fw) == "FTS-3.0.2"
    assert codec.is_ft_sensor(fw)
    assert not codec.is_ft_sensor([0x5854, 0, 0])
    assert codec.decode_serial_number([0x4654, 0x5300, 42, 0]) == "FTS-0042"
    assert codec.decode_serial_number([0x4654, 0x5300, 0, 0]) == "UNKNOWN"
    assert codec.STOP_STREAM_SEQUENCE == b"\xff" * 50


def test_request_builders_refuse_bad_arguments() -> None:
    with pytest.raises(ValueError, match="count"):
        codec.read_holding_request(0, 126)
    with pytest.raises(ValueError, match="outside"):
        codec.read_holding_request(0xFFFF, 2)
    with pytest.raises(ValueError, match="slave"):
        codec.read_holding_request(0, 1, slave=0)
    with pytest.raises(ValueError, match="value"):
        codec.write_multiple_request(410, [0x10000])
    with pytest.raises(ValueError, match="int16"):
        codec.encode_stream_frame((40000, 0, 0, 0, 0, 0))


# ---------------------------------------------------------------------- round trips

u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-0x8000, 0x7FFF)
slaves = st.integers(1, 247)


@given(st.binary(max_size=64))
def test_table_crc_equals_bitwise_crc(data: bytes) -> None:
    assert codec.crc16_modbus(data) == emu_ft300.modbus_crc(data)


@given(slaves, st.integers(0, 0xFF00), st.integers(1, 125))
def test_read_request_round_trip(slave: int, address: int, count: int) -> None:
    frame = codec.read_holding_request(address, count, slave)
    assert emu_ft300.parse_request(frame) == (slave, 3, address, count, ())


@given(slaves, st.integers(0, 0xFF00), st.lists(u16, min_size=1, max_size=123))
def test_write_request_round_trip(slave: int, address: int, values: list[int]) -> None:
    frame = codec.write_multiple_request(address, values, slave)
    assert emu_ft300.parse_request(frame) == (slave, 16, address, len(values), tuple(values))


@given(slaves, st.lists(u16, min_size=1, max_size=125))
def test_read_reply_round_trip(slave: int, values: list[int]) -> None:
    frame = emu_ft300.build_read_reply(slave, values)
    assert frame == codec.read_reply(values, slave)
    assert codec.reply_length(frame[:2], codec.FC_READ_HOLDING, len(values)) == len(frame)
    assert codec.parse_read_reply(frame, len(values), slave) == values


@given(slaves, u16, st.integers(1, 123), st.sampled_from([3, 16]), st.integers(1, 11))
def test_write_and_exception_replies_round_trip(
    slave: int, address: int, count: int, function: int, code: int
) -> None:
    echo = emu_ft300.build_write_reply(slave, address, count)
    codec.parse_write_reply(echo, address, count, slave)
    exc = emu_ft300.build_exception(slave, function, code)
    assert exc == codec.exception_reply(function, code, slave)
    assert codec.reply_length(exc[:2], function, count) == len(exc)
    with pytest.raises(codec.ModbusExceptionError) as info:
        if function == 3:
            codec.parse_read_reply(exc, count, slave)
        else:
            codec.parse_write_reply(exc, address, count, slave)
    assert (info.value.function, info.value.code) == (function, code)


frames_st = st.lists(st.tuples(i16, i16, i16, i16, i16, i16), min_size=1, max_size=6)
# garbage without 0x4E: no header can form in it (liveness must then be exact)
garbage_st = st.binary(max_size=40).map(lambda b: b.replace(b"\x4e", b"\x4f"))


@given(frames_st, st.lists(garbage_st, min_size=7, max_size=7), st.data())
def test_stream_round_trip_through_garbage_and_chunks(
    frames: list[tuple[int, ...]], gaps: list[bytes], data: st.DataObject
) -> None:
    stream = b"".join(gaps[i] + emu_ft300.build_stream_frame(f) for i, f in enumerate(frames))
    stream += gaps[-1]
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=8)))
    parser = codec.StreamParser()
    got: list[tuple[int, ...]] = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        got += parser.feed(stream[a:b])
    assert got == frames
    assert parser.frames == len(frames)


@given(st.tuples(*[st.floats(-300, 300)] * 3), st.tuples(*[st.floats(-30, 30)] * 3))
def test_wrench_counts_round_trip_within_quantisation(
    force: tuple[float, float, float], torque: tuple[float, float, float]
) -> None:
    counts = codec.wrench_to_counts(force, torque)
    f, t = codec.counts_to_wrench(counts)
    np.testing.assert_allclose(f, force, atol=0.005 + 1e-9)
    np.testing.assert_allclose(t, torque, atol=0.0005 + 1e-9)
    assert codec.decode_stream_frame(codec.encode_stream_frame(counts)) == counts


# ---------------------------------------------------------------------- fuzzing

N_FUZZ = 100_000


def _frame_pool(rng: np.random.Generator, n: int) -> list[tuple[bytes, tuple[int, ...]]]:
    counts = rng.integers(-0x8000, 0x8000, size=(n, 6))
    # some frames with a header inside their data, to tempt the resynchronisation
    counts[: n // 8, 1] = 0x4E20
    rows = [tuple(int(c) for c in row) for row in counts]
    return [(emu_ft300.build_stream_frame(row), row) for row in rows]


def _valid_windows(stream: bytes) -> list[tuple[int, ...]]:
    """Counts of every 16-byte window with the header and a matching CRC (by the emulator's
    independent CRC): the only things a parser may accept."""
    out = []
    i = stream.find(b"\x20\x4e")
    while 0 <= i <= len(stream) - 16:
        w = stream[i : i + 16]
        if emu_ft300.modbus_crc(w[:14]) == int.from_bytes(w[14:], "little"):
            out.append(tuple(int.from_bytes(w[2 + 2 * k : 4 + 2 * k], "little", signed=True)
                             for k in range(6)))  # fmt: skip
        i = stream.find(b"\x20\x4e", i + 1)
    return out


def _is_subsequence(small: list[tuple[int, ...]], big: list[tuple[int, ...]]) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


def test_stream_parser_fuzz() -> None:
    """100 000 generated and mutated streams.  Safety: the parser never raises and accepts
    only windows that are valid frames of the input (header + CRC); a frame hit by 1-3 bit
    flips is never accepted (CRC-16 detects every such error).  Liveness: intact frames
    separated by garbage without a header are all recovered, in order."""
    rng = np.random.default_rng(20240611)
    pool = _frame_pool(rng, 4096)
    gap_pool = [rng.integers(0, 256, size=k % 6, dtype=np.uint8).tobytes().replace(b"\x4e", b"\x4f")
                for k in range(4096)]  # fmt: skip
    noise_pool = []
    for k in range(4096):
        raw = rng.integers(0, 256, size=1 + k % 64, dtype=np.uint8)
        raw[rng.random(raw.size) < 0.1] = 0x20  # headers, and halves of them, are common
        raw[rng.random(raw.size) < 0.1] = 0x4E
        noise_pool.append(raw.tobytes())
    kinds = ("none", "flip", "delete", "insert", "truncate", "random")
    # every random choice drawn up front (a numpy call per choice would dominate the time)
    r = rng.integers(0, 2**31, size=(N_FUZZ, 12)).tolist()
    parser = codec.StreamParser()
    stats = dict.fromkeys(kinds, 0)
    for row in r:
        n = 1 + row[0] % 3
        picked = [pool[row[1 + i] % 4096] for i in range(n)]
        frames = [f for f, _ in picked]
        gaps = [gap_pool[(row[4] + 7 * i) % 4096] for i in range(n + 1)]
        kind = kinds[row[5] % 6]
        stats[kind] += 1
        hit = row[6] % n
        if kind == "flip":
            f = bytearray(frames[hit])
            for bit in {row[7] % 128, row[8] % 128, row[9] % 128}:
                f[bit // 8] ^= 1 << (bit % 8)
            assert emu_ft300.modbus_crc(f[:14]) != int.from_bytes(f[14:], "little")
            frames[hit] = bytes(f)
        stream = b"".join(g + f for g, f in zip(gaps, frames, strict=False)) + gaps[-1]
        if kind == "delete":
            k = row[7] % len(stream)
            stream = stream[:k] + stream[k + 1 :]
        elif kind == "insert":
            k = row[7] % (len(stream) + 1)
            stream = stream[:k] + bytes([row[8] % 256]) + stream[k:]
        elif kind == "truncate":
            stream = stream[: row[7] % len(stream)]
        elif kind == "random":
            stream = noise_pool[row[7] % 4096] + noise_pool[row[8] % 4096]
        parser.reset()
        got: list[tuple[int, ...]] = []
        cut = row[10] % (len(stream) + 1)
        got += parser.feed(stream[:cut])
        got += parser.feed(stream[cut:])
        got += parser.feed(b"")
        if kind not in ("none", "flip"):
            assert _is_subsequence(got, _valid_windows(stream)), (kind, stream.hex())
        else:  # exact: stronger than the safety check
            want = [c for i, (_, c) in enumerate(picked) if not (kind == "flip" and i == hit)]
            assert got == want, (kind, stream.hex())
    assert min(stats.values()) > N_FUZZ // 10
    assert parser.crc_errors > N_FUZZ // 10  # the resynchronisation was exercised


def test_modbus_reply_parser_fuzz() -> None:
    """100 000 generated and mutated replies: only Ft300ProtocolError is ever raised, an
    intact reply parses to its values, and a reply with 1-3 flipped bits, a lost or an extra
    byte is never accepted."""
    rng = np.random.default_rng(7)
    accepted_garbage = 0
    for _ in range(N_FUZZ):
        count = int(rng.integers(1, 9))
        kind = int(rng.integers(0, 6))
        shape = int(rng.integers(0, 3))
        values = [int(v) for v in rng.integers(0, 0x10000, size=count)]
        if shape == 0:
            good = emu_ft300.build_read_reply(9, values)
        elif shape == 1:
            good = emu_ft300.build_write_reply(9, 410, count)
        else:
            good = emu_ft300.build_exception(9, (3, 16)[int(rng.integers(0, 2))], 2)
        frame = bytearray(good)
        if kind == 1:
            for bit in rng.choice(8 * len(frame), size=int(rng.integers(1, 4)), replace=False):
                frame[bit // 8] ^= 1 << (bit % 8)
        elif kind == 2:
            del frame[int(rng.integers(0, len(frame)))]
        elif kind == 3:
            frame.insert(int(rng.integers(0, len(frame) + 1)), int(rng.integers(0, 256)))
        elif kind == 4:
            frame = bytearray(rng.integers(0, 256, size=int(rng.integers(0, 24)), dtype=np.uint8))
            frame[:1] = b"\x09"
        elif kind == 5:
            frame = frame[: int(rng.integers(0, len(frame)))]
        data = bytes(frame)
        for function in (3, 16):
            try:
                if function == 3:
                    result: object = codec.parse_read_reply(data, count)
                else:
                    codec.parse_write_reply(data, 410, count)
                    result = None
            except codec.ModbusExceptionError:
                assert (shape == 2 and kind == 0) or kind == 4
                continue
            except codec.Ft300ProtocolError:
                continue
            # accepted: only an intact reply of the right kind, or garbage whose CRC holds
            if kind == 0:
                assert (shape, function) in ((0, 3), (1, 16))
                if function == 3:
                    assert result == values
            else:
                assert kind == 4, (kind, data.hex())
                assert emu_ft300.modbus_crc(data[:-2]) == int.from_bytes(data[-2:], "little")
                accepted_garbage += 1
        if len(data) >= 2:
            n = codec.reply_length(data[:2], 3, count)
            assert n in (5, codec.read_reply_length(count))
    assert accepted_garbage < 10


# ---------------------------------------------------------------------- the emulator


def test_minimalmodbus_reads_the_emulated_registers(emulator: Ft300Emulator) -> None:
    inst = minimalmodbus.Instrument(emulator.port, 9, mode=minimalmodbus.MODE_RTU)
    try:
        inst.serial.baudrate = 19200
        inst.serial.timeout = 1.0
        firmware = inst.read_registers(500, 3)
        serial_number = inst.read_registers(510, 4)
        assert codec.decode_firmware(firmware) == "FTS-3.0.2"
        assert codec.decode_serial_number(serial_number) == "FTS-1234"
        assert inst.read_register(514) == 2024
        wrench = inst.read_registers(180, 6)
        signed = [v - 0x10000 if v & 0x8000 else v for v in wrench]
        assert tuple(signed) == emulator.counts()
        gravity = [v - 0x10000 if v & 0x8000 else v for v in inst.read_registers(190, 3)]
        assert 990 <= math.hypot(*gravity) <= 1010  # 1 g at rest
        with pytest.raises(minimalmodbus.IllegalRequestError):
            inst.read_registers(300, 2)  # outside the map: exception 2
        assert not emulator.streaming
        inst.write_register(410, 0x0200, functioncode=16)
        assert emulator.streaming
    finally:
        inst.serial.close()


def test_emulator_streams_at_100_hz_with_valid_crc(emulator: Ft300Emulator) -> None:
    port = serial.serial_for_url(emulator.port, baudrate=19200, timeout=0.05)
    try:
        port.write(codec.start_stream_request())
        codec.parse_write_reply(port.read(8), 410, 1)
        parser = codec.StreamParser()
        t0 = time.monotonic()
        frames: list[tuple[int, ...]] = []
        stamps: list[float] = []
        while time.monotonic() - t0 < 0.3:
            got = parser.feed(port.read(max(1, port.in_waiting)))
            frames += got
            stamps += [time.monotonic()] * len(got)
        assert len(frames) <= 33  # never faster than 100 Hz (deadline-paced, no bursts)
        assert len(frames) >= 10
        assert 0.006 <= float(np.median(np.diff(stamps))) <= 0.02  # 100 Hz, give or take load
        assert parser.crc_errors == 0
        assert frames[-1] == emulator.counts()
        port.write(codec.STOP_STREAM_SEQUENCE[:49])
        time.sleep(0.05)
        assert emulator.streaming  # 49 bytes are not enough
        port.write(b"\xff")
        assert _wait(lambda: not emulator.streaming, 0.2)
    finally:
        port.close()


def test_emulator_refuses_bad_settings(world: SimWorld) -> None:
    with pytest.raises(ValueError, match="Generator"):
        Ft300Emulator(world, crc_error_rate=0.1)
    with pytest.raises(ValueError, match="crc_error_rate"):
        Ft300Emulator(world, crc_error_rate=1.5, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="3 characters"):
        Ft300Emulator(world, serial_prefix="FT")


# ---------------------------------------------------------------------- the HAL contract


class TestFt300SensorContract(ForceTorqueSensorContract):
    """The HAL contract on the driver and the emulator (which reads an unstepped world: the
    load is constant, so tare holds exactly)."""

    tare_tolerance_n = 1e-9
    tare_tolerance_nm = 1e-9

    @pytest.fixture(autouse=True)
    def _emulators(self, world: SimWorld) -> Iterator[None]:
        self.world = world
        self.emulators: list[Ft300Emulator] = []
        yield
        for emu in self.emulators:
            emu.close()

    def _emulator(self, **options: float) -> Ft300Emulator:
        emu = Ft300Emulator(self.world, **options).start()  # type: ignore[arg-type]
        self.emulators.append(emu)
        return emu

    @pytest.fixture
    def sensor(self) -> Iterator[ForceTorqueSensor]:
        self.emu = self._emulator()
        sensor = Ft300Sensor(self.emu.port, stale_timeout_s=0.1)
        yield sensor
        sensor.close()

    def settle(self, sensor: ForceTorqueSensor) -> None:
        time.sleep(0.025)

    def break_next_read(self, sensor: ForceTorqueSensor) -> None:
        # the stream stays stopped: wait well past the stale timeout (0.1 s)
        self.emu.inject_stream_stop()
        time.sleep(0.4)

    def silent_sensor(self) -> ForceTorqueSensor:
        emu = self._emulator(stream_stops_after_s=0.0)
        return Ft300Sensor(emu.port, first_frame_timeout_s=0.0, stale_timeout_s=5.0)


# ---------------------------------------------------------------------- the driver


def test_identity_and_bring_up(emulator: Ft300Emulator) -> None:
    sensor = Ft300Sensor(emulator.port)
    try:
        sensor.configure()
        assert sensor.firmware == "FTS-3.0.2"
        assert sensor.serial_number == "FTS-1234"
        assert sensor.production_year == 2024
        assert emulator.streaming
        assert _wait(lambda: sensor.frames_received >= 3, 2.0)
        assert sensor.sample_age_s() < 0.5
    finally:
        sensor.close()


def test_wrench_follows_the_simulated_bar(world: SimWorld) -> None:
    emu = Ft300Emulator(world, offset_force_n=(0.4, -0.3, 1.2), offset_torque_nm=(0.01, 0, 0))
    truth = SimForceTorqueSensor(world)
    truth.configure()
    sensor = Ft300Sensor(emu.start().port)
    try:
        sensor.configure()
        sensor.tare(10)
        with emu.lock:
            w0 = truth.read_raw()
            f0, t0 = w0.force_n.copy(), w0.torque_nm.copy()
        for push in ([2.0, 0.0, 0.0], [0.0, 0.0, -3.0], [1.5, 0.5, 1.0], [-2.5, 0.0, 0.5]):
            with emu.lock:
                world.apply_bar_force(push)
                world.step(5)
                w1 = truth.read_raw()
                f1, t1 = w1.force_n.copy(), w1.torque_nm.copy()
            df, dt = f1 - f0, t1 - t0

            def matches(df: FloatArray = df, dt: FloatArray = dt) -> bool:
                w = sensor.read()
                return bool(
                    np.all(np.abs(w.force_n - df) <= 0.01 + 1e-9)
                    and np.all(np.abs(w.torque_nm - dt) <= 0.001 + 1e-9)
                )

            # frames in flight were sampled before the step: wait for one sampled after it
            _wait(matches, 1.0)
            w = sensor.read()
            np.testing.assert_allclose(w.force_n, f1 - f0, atol=0.01 + 1e-9)
            np.testing.assert_allclose(w.torque_nm, t1 - t0, atol=0.001 + 1e-9)
            assert np.linalg.norm(f1 - f0) > 0.5 * np.linalg.norm(push)  # the push shows
    finally:
        sensor.close()
        emu.close()


def test_unknown_port_is_one_clear_error() -> None:
    sensor = Ft300Sensor("/dev/no-such-ft300")
    with pytest.raises(CommunicationError, match="cannot open /dev/no-such-ft300") as info:
        sensor.configure()
    assert info.value.device == "FT 300 on /dev/no-such-ft300"
    assert state(sensor) is Lifecycle.FAULT
    with pytest.raises(CommunicationError, match="cannot open"):
        Ft300Sensor("nonsense://x").configure()


def test_wrong_baud_is_one_clear_error(emulator: Ft300Emulator) -> None:
    sensor = Ft300Sensor(emulator.port, baud=115200, reply_timeout_s=0.05)
    t0 = time.monotonic()
    with pytest.raises(CommunicationError) as info:
        sensor.configure()
    assert time.monotonic() - t0 < 2.0
    message = str(info.value)
    assert emulator.port in message
    assert "19200" in message and "115200" in message
    assert emulator.requests_served == 0
    sensor.close()


def test_wrong_baud_on_a_streaming_sensor(world: SimWorld) -> None:
    with Ft300Emulator(world, streaming_at_start=True) as emu:
        sensor = Ft300Sensor(emu.port, baud=38400, reply_timeout_s=0.05)
        with pytest.raises(CommunicationError, match="baud") as info:
            sensor.configure()
        assert emu.port in str(info.value)
        sensor.close()


def test_a_sensor_left_streaming_is_stopped_then_configured(world: SimWorld) -> None:
    with Ft300Emulator(world, streaming_at_start=True) as emu:
        sensor = Ft300Sensor(emu.port)
        try:
            sensor.configure()
            assert sensor.serial_number == "FTS-1234"
            assert emu.requests_served == 4  # firmware, serial, year, start
            assert math.isfinite(sensor.read().stamp_s)
        finally:
            sensor.close()


def test_a_lost_start_echo_is_confirmed_by_the_stream(world: SimWorld) -> None:
    # the echo of the start is lost (a late reply on a stalled host looks the same): the sensor
    # streams and ignores Modbus, so a blind retry would read stream bytes as a bad echo
    with Ft300Emulator(world, lose_start_echo=True) as emu:
        sensor = Ft300Sensor(emu.port, reply_timeout_s=0.05)
        try:
            sensor.configure()
            assert not emu.lose_start_echo  # the fault was used
            assert emu.streaming
            assert emu.requests_served == 4  # firmware, serial, year, one start: no retry
            assert _wait(lambda: sensor.frames_received >= 3, 2.0)
        finally:
            sensor.close()


def test_a_start_without_echo_or_stream_is_a_named_error(world: SimWorld) -> None:
    with Ft300Emulator(world, lose_start_echo=True, stream_stops_after_s=0.0) as emu:
        sensor = Ft300Sensor(emu.port, reply_timeout_s=0.05)
        with pytest.raises(CommunicationError, match="no valid Modbus reply and no stream") as info:
            sensor.configure()
        assert emu.port in str(info.value) and "register 410" in str(info.value)
        sensor.close()


def test_stream_that_stops_gives_a_stale_stamp_then_a_named_error(world: SimWorld) -> None:
    # generous margins: the machine is shared, and only the order of events is under test
    with Ft300Emulator(world, stream_stops_after_s=0.15) as emu:
        sensor = Ft300Sensor(emu.port, stale_timeout_s=1.0)
        try:
            sensor.configure()
            time.sleep(0.3)  # the stream has stopped
            first = sensor.read().stamp_s
            time.sleep(0.05)
            assert sensor.read().stamp_s == first  # the stamp no longer advances
            time.sleep(1.0)
            with pytest.raises(CommunicationError, match="no valid stream frame") as info:
                sensor.read()
            assert emu.port in str(info.value)
            assert state(sensor) is Lifecycle.FAULT
            sensor.recover()  # stop + restart clears the stall
            assert math.isfinite(sensor.read().stamp_s)
        finally:
            sensor.close()


def test_a_stalled_reader_is_not_a_silent_sensor(emulator: Ft300Emulator) -> None:
    # generous margins: the machine is shared, and only the order of events is under test
    sensor = Ft300Sensor(emulator.port, stale_timeout_s=0.5)
    sensor.configure()
    check_a_stalled_reader_is_not_a_silent_sensor(sensor, "no valid stream frame")


def test_bus_gone_is_a_named_error_and_close_still_works(emulator: Ft300Emulator) -> None:
    sensor = Ft300Sensor(emulator.port)
    sensor.configure()
    emulator.disconnect()
    t0 = time.monotonic()
    assert _wait(lambda: sensor.sample_age_s() > 0.05, 0.5)
    with pytest.raises(CommunicationError, match="failed") as info:
        sensor.read()
    assert time.monotonic() - t0 < 0.5
    assert emulator.port in str(info.value)
    with pytest.raises(CommunicationError):
        sensor.recover()  # the port is gone: recover says so and stays in FAULT
    assert state(sensor) is Lifecycle.FAULT
    t0 = time.monotonic()
    sensor.close()
    assert time.monotonic() - t0 < 1.0
    assert state(sensor) is Lifecycle.UNCONFIGURED


def test_corrupted_crc_frames_are_skipped(world: SimWorld) -> None:
    rng = np.random.default_rng(3)
    with Ft300Emulator(world, crc_error_rate=0.3, rng=rng) as emu:
        sensor = Ft300Sensor(emu.port, retries=6)
        try:
            sensor.configure()
            time.sleep(0.3)
            assert sensor.crc_errors > 0
            assert emu.corrupted_frames >= sensor.crc_errors
            assert sensor.frames_received > 10
            w = sensor.read_raw()
            f, t = codec.counts_to_wrench(emu.counts())
            np.testing.assert_allclose(w.force_n, f, atol=1e-12)
            np.testing.assert_allclose(w.torque_nm, t, atol=1e-12)
        finally:
            sensor.close()


def test_close_stops_the_stream_and_the_thread(emulator: Ft300Emulator) -> None:
    sensor = Ft300Sensor(emulator.port)
    sensor.configure()
    assert emulator.streaming
    sensor.close()
    assert not emulator.streaming
    names = [t.name for t in threading.enumerate()]
    assert f"ft300-reader {emulator.port}" not in names
    sensor.configure()  # the sensor answers Modbus again
    assert emulator.streaming
    sensor.close()


def test_calibration_must_match_the_sensor(emulator: Ft300Emulator) -> None:
    nominal = codec.nominal_calibration("FTS-9999")
    sensor = Ft300Sensor(emulator.port, calibration=nominal)
    with pytest.raises(DeviceFaultError, match=r"FTS-1234.*FTS-9999"):
        sensor.configure()
    sensor.close()
    matrix = tuple(tuple(0.02 if i == j else 0.0 for j in range(6)) for i in range(6))
    cal = FtCalibration("FTS-1234", "FT300", (1.0,) * 6, matrix)
    sensor = Ft300Sensor(emulator.port, calibration=cal)
    try:
        sensor.configure()
        w = sensor.read_raw()
        counts = np.array(emulator.counts(), dtype=float)
        np.testing.assert_allclose(w.force_n, 0.02 * (counts[:3] - 1.0))
    finally:
        sensor.close()


def test_a_device_that_is_not_an_ft_sensor(world: SimWorld) -> None:
    with Ft300Emulator(world, firmware=("XYZ", 1, 0, 0)) as emu:
        sensor = Ft300Sensor(emu.port)
        with pytest.raises(DeviceFaultError, match="not a Robotiq F/T sensor"):
            sensor.configure()
        sensor.close()


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="stale_timeout_s"):
        Ft300Sensor("/dev/null", stale_timeout_s=-1.0)
    with pytest.raises(ValueError, match="retries"):
        Ft300Sensor("/dev/null", retries=-1)
