"""The Dynamixel emulator (``sim_backend.emulators.dynamixel``) on its own.

* its independent packet builder reproduces the README's golden packets, and its parser takes
  what the codec builds (stuffed) and what the vendor SDK sends (unstuffed); a fuzz run;
* the vendor's ``dynamixel_sdk`` as an independent client: ping, sync read, sync write that
  the simulated joints follow, fast sync read, bulk read, broadcast ping, reboot;
* control-table behaviour over the pty (raw packets built with ``drivers.dynamixel.codec``):
  access, EEPROM lock, lengths, ranges, limits, Reg Write/Action, status return level, return
  delay, baud rate, ID change, stuffing, hardware-error latch and reboot, factory reset;
* wire-time pacing and fault injection.
"""

from __future__ import annotations

import math
import struct
import sys
import time
from collections.abc import Iterator

import dynamixel_sdk as sdk
import mujoco
import numpy as np
import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from drivers.dynamixel import codec, tables
from drivers.dynamixel.codec import ErrorNumber, PacketStream, StatusPacket
from robot_runtime.description import RobotDescription, load_description
from sim_backend.emulators import dynamixel as emu_mod
from sim_backend.emulators.dynamixel import (
    DynamixelEmulator,
    EmulatedServo,
    EmulatorPacketError,
    InstructionParser,
    chain_from_description,
)
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld
from tests.test_dynamixel_codec import GOLDEN, SDK_UNSTUFFED_WRITE, Golden, fuzz_streams

BAUD = 1_000_000
ALL_IDS = list(range(1, 15))


@pytest.fixture(scope="module")
def description() -> RobotDescription:
    return load_description("small14")


def make_emulator(description: RobotDescription, **kwargs: object) -> DynamixelEmulator:
    world = SimWorld(build_model(description), keyframe="home")
    options: dict[str, object] = {"baud": BAUD, "return_delay_time": 0}
    options.update(kwargs)
    return DynamixelEmulator(world, description, **options).start()  # type: ignore[arg-type]


@pytest.fixture
def emulator(description: RobotDescription) -> Iterator[DynamixelEmulator]:
    emu = make_emulator(description)
    yield emu
    emu.close()


class Raw:
    """A bare host: pyserial plus the codec, to send any packet and see the exact replies."""

    def __init__(self, port: str, baud: int = BAUD) -> None:
        self.ser = serial.serial_for_url(port, baudrate=baud, timeout=0.01)
        self.last = b""
        self.refused = 0

    def close(self) -> None:
        self.ser.close()

    def ask(self, packet: bytes, n: int = 1, timeout_s: float = 1.0) -> list[StatusPacket]:
        """Send ``packet``; the first ``n`` status packets back (fewer on timeout); corrupted
        ones are refused, counted in :attr:`refused`, and count towards ``n``.  The timeout
        is long (a stall of the shared host is not a missing reply): it is only waited out
        when fewer than ``n`` replies come."""
        self.refused = 0
        self.ser.reset_input_buffer()
        self.ser.write(packet)
        stream = PacketStream()
        raw = bytearray()
        out: list[StatusPacket] = []
        deadline = time.perf_counter() + timeout_s
        while len(out) + self.refused < n and time.perf_counter() < deadline:
            chunk = self.ser.read(self.ser.in_waiting or 1)
            raw += chunk
            stream.feed(chunk)
            while True:
                try:
                    p = stream.next_packet()
                except codec.ProtocolError:
                    self.refused += 1  # a corrupted reply: refused
                    continue
                if p is None:
                    break
                out.append(StatusPacket.from_packet(p))
        self.last = bytes(raw)
        return out

    def one(self, packet: bytes) -> StatusPacket:
        replies = self.ask(packet)
        assert len(replies) == 1, f"no reply to {packet.hex(' ')}"
        return replies[0]

    def silent(self, packet: bytes, timeout_s: float = 0.03) -> bool:
        return not self.ask(packet, timeout_s=timeout_s)


@pytest.fixture
def raw(emulator: DynamixelEmulator) -> Iterator[Raw]:
    host = Raw(emulator.port)
    yield host
    host.close()


def i32(v: int) -> bytes:
    return struct.pack("<i", v)


# ---------------------------------------------------------------------- independent builder


@pytest.mark.parametrize("g", GOLDEN, ids=lambda g: g.name)
def test_golden_packets_from_the_emulator_builder(g: Golden) -> None:
    if g.kind == "instruction":
        built = emu_mod.build_packet(g.dev_id, g.code, g.params)
    elif g.kind == "status":
        built = emu_mod.build_status(g.dev_id, g.code, g.params)
    else:
        built = emu_mod.build_fast_status(g.pieces)
    assert built.hex(" ").upper() == g.wire.hex(" ").upper()


def test_emulator_crc_reference_value() -> None:
    assert emu_mod.crc(b"123456789") == 0xFEE8


@given(st.binary(max_size=40).map(lambda b: b.replace(b"\x01", b"\xff").replace(b"\x02", b"\xfd")))
def test_emulator_stuffing_agrees_with_the_codec(body: bytes) -> None:
    assert emu_mod.add_stuffing(body) == codec.stuff(body)
    assert emu_mod.remove_stuffing(emu_mod.add_stuffing(body)) == body


@given(
    st.integers(0, 0xFE).filter(lambda i: i != 0xFD), st.integers(0, 255), st.binary(max_size=30)
)
def test_parser_reads_what_the_codec_builds(dev_id: int, inst: int, params: bytes) -> None:
    parser = InstructionParser()
    wire = codec.encode_packet(dev_id, inst, params)
    parser.feed(wire[:5])
    assert parser.pop() is None
    parser.feed(wire[5:])
    got = parser.pop()
    assert got is not None
    assert (got.dev_id, got.inst, got.params, got.wire_bytes) == (dev_id, inst, params, len(wire))


def test_parser_accepts_the_sdk_unstuffed_form() -> None:
    parser = InstructionParser()
    parser.feed(SDK_UNSTUFFED_WRITE + codec.write(1, 116, bytes.fromhex("FF FF FD 00")))
    first, second = parser.pop(), parser.pop()
    assert first is not None and second is not None
    assert first.params == second.params == bytes.fromhex("74 00 FF FF FD 00")


def test_fuzz_instruction_parser() -> None:
    """100 000 generated and mutated streams into the emulator's parser: only its declared
    errors come out, no corrupted packet is taken where the CRC guarantees it."""
    rng = np.random.default_rng(7)
    pool: list[bytes] = []
    for k in range(400):
        dev = int(rng.integers(0, 253)) if k % 3 else 0xFE
        data = rng.integers(0, 256, int(rng.integers(0, 14)), dtype=np.uint8).tobytes()
        if k % 4 == 0:
            data = data[:3] + b"\xff\xff\xfd" + data[3:]
        builder = (codec.encode_packet, emu_mod.build_packet)[k % 2]
        pool.append(builder(dev, int(rng.integers(0, 256)), data))

    def key(r: emu_mod.Received | None) -> tuple[int, int, bytes]:
        assert r is not None
        return (r.dev_id, r.inst, r.params)

    def parse_one(packet: bytes) -> emu_mod.Received | None:
        parser = InstructionParser()
        parser.feed(packet)
        return parser.pop()

    known = {key(parse_one(p)) for p in pool}
    false_accepts = unguaranteed = 0
    for stream_bytes, valid, guaranteed in fuzz_streams(rng, pool, 100_000):
        parser = InstructionParser(max_length=512)
        parser.feed(stream_bytes)
        accepted = []
        for _ in range(len(stream_bytes) + 2):
            try:
                got = parser.pop()
            except EmulatorPacketError:
                continue
            if got is None:
                if parser.drop_partial():
                    continue
                break
            accepted.append(key(got))
        wanted = {key(parse_one(v)) for v in valid}
        for got_key in accepted:
            if got_key in wanted or (got_key in known and not guaranteed):
                continue
            assert not guaranteed, f"corrupted packet accepted: {stream_bytes.hex(' ')}"
            false_accepts += 1
        unguaranteed += not guaranteed
    assert false_accepts <= max(3, unguaranteed // 2000)


# ---------------------------------------------------------------------- the vendor SDK


@pytest.fixture
def sdk_port(
    emulator: DynamixelEmulator, monkeypatch: pytest.MonkeyPatch
) -> Iterator[sdk.PortHandler]:
    """The SDK's port on the emulator.  The SDK polls the port in a busy loop (pyserial
    timeout 0): in one process it holds the interpreter lock, and the emulator thread gets it
    only at a forced switch (every 5 ms by default); a few of those on a loaded machine pass
    the SDK's 34 ms reply timeout.  A shorter switch interval, for these tests only; and a
    patient SDK (its reply timeout is twice its assumed USB latency timer, here 150 ms, not
    16): a 100-300 ms stall of this shared machine is not what these tests are about."""
    import dynamixel_sdk.port_handler

    monkeypatch.setattr(dynamixel_sdk.port_handler, "LATENCY_TIMER", 150)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    port = sdk.PortHandler(emulator.port)
    assert port.openPort()
    assert port.setBaudRate(BAUD)
    yield port
    port.closePort()
    sys.setswitchinterval(interval)


def test_sdk_pings_sync_reads_and_sync_writes_goals_the_joints_follow(
    emulator: DynamixelEmulator, sdk_port: sdk.PortHandler, description: RobotDescription
) -> None:
    ph = sdk.PacketHandler(2.0)
    for sid in ALL_IDS:
        model, result, error = ph.ping(sdk_port, sid)
        assert result == sdk.COMM_SUCCESS, (sid, ph.getTxRxResult(result))
        assert (model, error) == (1060, 0)
    reader = sdk.GroupSyncRead(sdk_port, ph, 132, 4)
    for sid in ALL_IDS:
        assert reader.addParam(sid)
    assert reader.txRxPacket() == sdk.COMM_SUCCESS
    start = {sid: reader.getData(sid, 132, 4) for sid in ALL_IDS}
    qpos = emulator.world.data.qpos
    names = description.joint_names
    for sid, joint in zip(ALL_IDS, names, strict=True):  # ids 1..14 are J1..J14
        jid = emulator.world.id_of(mujoco.mjtObj.mjOBJ_JOINT, joint)
        adr = emulator.world.model.jnt_qposadr[jid]
        expected = round(qpos[adr] / (2 * math.pi / 4096)) + 2048
        assert start[sid] == expected, joint
    for sid in ALL_IDS:
        result, error = ph.write1ByteTxRx(sdk_port, sid, 64, 1)
        assert (result, error) == (sdk.COMM_SUCCESS, 0)
    # Bend both elbows by the same amount (the bar couples the arms: keep them consistent).
    goal = dict(start)
    goal[7] -= 150
    goal[14] -= 150
    writer = sdk.GroupSyncWrite(sdk_port, ph, 116, 4)
    for sid in ALL_IDS:
        assert writer.addParam(sid, list(i32(goal[sid])))
    assert writer.txPacket() == sdk.COMM_SUCCESS
    time.sleep(0.01)  # the sync write has no reply: let the emulator take it
    emulator.run_for(1.0)  # the physics, between the write and the read
    assert reader.txRxPacket() == sdk.COMM_SUCCESS
    after = {sid: reader.getData(sid, 132, 4) for sid in ALL_IDS}
    for sid in (7, 14):
        assert abs(after[sid] - goal[sid]) < 25, (sid, start[sid], goal[sid], after[sid])
    assert emulator.world.fell() is None
    # Fast Sync Read reports the same.
    assert reader.fastSyncRead() == sdk.COMM_SUCCESS
    assert {sid: reader.getData(sid, 132, 4) for sid in ALL_IDS} == after


def test_sdk_bulk_read_broadcast_ping_reboot_and_errors(
    emulator: DynamixelEmulator, sdk_port: sdk.PortHandler
) -> None:
    ph = sdk.PacketHandler(2.0)
    bulk = sdk.GroupBulkRead(sdk_port, ph)
    assert bulk.addParam(1, 132, 4)
    assert bulk.addParam(2, 146, 1)
    assert bulk.addParam(3, 144, 2)
    assert bulk.txRxPacket() == sdk.COMM_SUCCESS
    assert bulk.getData(2, 146, 1) == 25  # ambient
    assert bulk.getData(3, 144, 2) == 111  # 11.1 V
    assert bulk.fastBulkRead() == sdk.COMM_SUCCESS
    assert bulk.getData(3, 144, 2) == 111
    found, result = ph.broadcastPing(sdk_port)
    assert result == sdk.COMM_SUCCESS
    assert sorted(found) == ALL_IDS
    assert all(v == [1060, 46] for v in found.values())
    # A goal beyond Max Position Limit: Data Limit Error.
    result, error = ph.write4ByteTxRx(sdk_port, 5, 116, 5000)
    assert (result, error) == (sdk.COMM_SUCCESS, ErrorNumber.DATA_LIMIT)
    result, error = ph.reboot(sdk_port, 5)
    assert (result, error) == (sdk.COMM_SUCCESS, 0)
    time.sleep(emulator.boot_time_s + 0.01)
    assert ph.ping(sdk_port, 5)[1] == sdk.COMM_SUCCESS


# ---------------------------------------------------------------------- control table


def test_access_rules(raw: Raw, emulator: DynamixelEmulator) -> None:
    ok = raw.one(codec.write(1, 9, b"\x05"))  # EEPROM, torque off
    assert ok.error == 0 and emulator.register(1, "return_delay_time") == 5
    assert raw.one(codec.write(1, 64, b"\x01")).error == 0
    locked = raw.one(codec.write(1, 9, b"\x00"))  # EEPROM while torque on
    assert locked.error_number == ErrorNumber.ACCESS
    assert emulator.register(1, "return_delay_time") == 5
    assert raw.one(codec.write(1, 0, b"\x00\x00")).error_number == ErrorNumber.ACCESS  # read-only
    assert raw.one(codec.write(1, 14, b"\x00")).error_number == ErrorNumber.ACCESS  # undefined
    assert raw.one(codec.read(1, 14, 1)).error_number == ErrorNumber.ACCESS
    assert raw.one(codec.write(1, 116, b"\x00\x08")).error_number == ErrorNumber.DATA_LENGTH
    assert raw.one(codec.write(1, 117, b"\x08")).error_number == ErrorNumber.DATA_LENGTH
    assert raw.one(codec.write(1, 68, b"\x03")).error_number == ErrorNumber.DATA_RANGE
    assert raw.one(codec.write(1, 116, i32(4096))).error_number == ErrorNumber.DATA_LIMIT
    assert raw.one(codec.write(1, 104, i32(300))).error_number == ErrorNumber.DATA_LIMIT  # > 265
    assert raw.one(codec.write(1, 64, b"\x00")).error == 0
    assert raw.one(codec.write(1, 11, b"\x00")).error_number == ErrorNumber.DATA_RANGE  # XL430
    # Position limits apply to the goal, also when written together with it.
    assert raw.one(codec.write(1, 48, i32(3000))).error == 0
    assert raw.one(codec.write(1, 116, i32(3100))).error_number == ErrorNumber.DATA_LIMIT
    assert raw.one(codec.read(1, 0, 2)).data == bytes((0x24, 0x04))  # model number 1060
    assert raw.one(codec.read(1, 6, 1)).data == bytes((46,))  # firmware version
    assert raw.silent(codec.ping(99))  # nobody has that id


def test_reg_write_action_and_instruction_errors(raw: Raw, emulator: DynamixelEmulator) -> None:
    assert raw.one(codec.action(2)).error_number == ErrorNumber.INSTRUCTION  # nothing held
    assert raw.one(codec.reg_write(2, 65, b"\x01")).error == 0
    assert emulator.register(2, "registered_instruction") == 1
    assert emulator.register(2, "led") == 0
    assert raw.one(codec.action(2)).error == 0
    assert emulator.register(2, "led") == 1
    assert emulator.register(2, "registered_instruction") == 0
    assert raw.one(codec.encode_packet(2, 0x77)).error_number == ErrorNumber.INSTRUCTION
    assert raw.one(codec.clear(2)).error == 0  # standing still
    broken = bytearray(codec.read(2, 132, 4))
    broken[-1] ^= 1
    assert raw.one(bytes(broken)).error_number == ErrorNumber.CRC


def test_status_return_level(raw: Raw, emulator: DynamixelEmulator) -> None:
    assert raw.silent(codec.write(3, 68, b"\x01"))  # its own status follows the new level
    assert emulator.register(3, "status_return_level") == 1
    assert raw.silent(codec.write(3, 65, b"\x01"))  # level 1: no status to a write
    assert emulator.register(3, "led") == 1
    assert len(raw.one(codec.read(3, 132, 4)).data) == 4  # but reads answer
    emulator.set_register(3, "status_return_level", 0)
    assert raw.silent(codec.read(3, 132, 4))
    assert raw.silent(codec.sync_read(132, 4, [3]))
    assert raw.one(codec.ping(3)).data[:2] == b"\x24\x04"  # ping always answers
    assert raw.silent(codec.write(codec.BROADCAST_ID, 65, b"\x00"))  # broadcast: never


def test_return_delay_time_delays_the_reply(raw: Raw, emulator: DynamixelEmulator) -> None:
    def latency(n: int = 20) -> float:
        times = []
        for _ in range(n):
            t = time.perf_counter()
            raw.one(codec.ping(4))
            times.append(time.perf_counter() - t)
        return float(np.median(times))

    fast = latency()
    assert raw.one(codec.write(4, 9, b"\xfa")).error == 0  # 250: 500 µs
    slow = latency()
    # medians of 20: the 500 µs shows; the upper bound only catches a runaway delay
    assert 0.0003 < slow - fast < 0.01, (fast, slow)


def test_baud_rate_register_and_a_host_at_the_wrong_rate(
    emulator: DynamixelEmulator, raw: Raw
) -> None:
    slow = Raw(emulator.port, 57_600)  # the same pty, the host set to the default rate
    try:
        assert slow.silent(codec.ping(1))
    finally:
        slow.close()
    raw.ser.baudrate = BAUD
    assert raw.one(codec.write(1, 8, b"\x04")).error == 0  # the reply still at 1 Mbaud
    assert raw.silent(codec.ping(1))
    assert raw.one(codec.ping(2)).error == 0
    raw.ser.baudrate = 2_000_000
    assert raw.one(codec.ping(1)).error == 0
    assert raw.silent(codec.ping(2))


def test_id_change(raw: Raw, emulator: DynamixelEmulator) -> None:
    reply = raw.one(codec.write(1, 7, b"\x14"))
    assert (reply.id, reply.error) == (1, 0)  # the status from the old id
    assert raw.silent(codec.ping(1))
    assert raw.one(codec.ping(20)).id == 20
    assert emulator.servo_ids()[0] == 20


def test_status_packets_are_stuffed(raw: Raw) -> None:
    # Indirect Data 1..3 (224..226) hold FF FF FD: the status must escape it.
    assert raw.one(codec.write(6, 224, b"\xff\xff\xfd")).error == 0
    reply = raw.one(codec.read(6, 224, 4))
    assert reply.data == b"\xff\xff\xfd\x00"
    assert b"\x55\x00\xff\xff\xfd\xfd\x00" in raw.last  # on the wire, with its LEN
    assert raw.last[5] | raw.last[6] << 8 == 4 + 4 + 1
    # The unstuffed form the vendor SDK sends is understood too (LEN 9, no inserted FD).
    head = bytes.fromhex("FF FF FD 00 06 09 00 03 E0 00 FF FF FD 00")
    crc = codec.crc16(head)
    assert raw.one(head + bytes((crc & 0xFF, crc >> 8))).error == 0
    assert raw.one(codec.read(6, 224, 4)).data == b"\xff\xff\xfd\x00"


def test_group_reads_and_writes(raw: Raw, emulator: DynamixelEmulator) -> None:
    replies = raw.ask(codec.sync_read(132, 4, [3, 1, 2]), n=3)
    assert [r.id for r in replies] == [3, 1, 2]  # in list order
    positions = {r.id: codec.decode_int(r.data, signed=True) for r in replies}
    # Fast Sync Read: one packet, every piece with its running CRC (checked by the codec).
    raw.ser.reset_input_buffer()
    raw.ser.write(codec.fast_sync_read(132, 4, [3, 1, 2]))
    time.sleep(0.01)
    stream = PacketStream()
    stream.feed(raw.ser.read(200))
    packet = stream.next_packet()
    assert packet is not None and packet.id == codec.BROADCAST_ID
    items = codec.parse_fast_reply(packet, [4, 4, 4])
    assert {i.id: codec.decode_int(i.data, signed=True) for i in items} == positions
    bulk = raw.ask(codec.bulk_read([(2, 146, 1), (1, 144, 2)]), n=2)
    assert [(r.id, r.data) for r in bulk] == [(2, b"\x19"), (1, b"\x6f\x00")]
    raw.ser.write(codec.bulk_write([(1, 65, b"\x01"), (2, 9, b"\x07")]))
    raw.ser.write(codec.sync_write(65, 1, [(3, b"\x01"), (4, b"\x01")]))
    time.sleep(0.01)
    assert [emulator.register(i, "led") for i in (1, 3, 4)] == [1, 1, 1]
    assert emulator.register(2, "return_delay_time") == 7


def test_torque_drives_the_simulated_servo(raw: Raw, emulator: DynamixelEmulator) -> None:
    bus = emulator.servo_bus("J3")
    assert not bus.torque_enabled[0]
    present = codec.decode_int(raw.one(codec.read(3, 132, 4)).data, signed=True)
    assert raw.one(codec.write(3, 64, b"\x01")).error == 0
    assert bus.torque_enabled[0]
    assert emulator.register(3, "goal_position") == present  # held, no jump
    assert raw.one(codec.write(3, 112, i32(20))).error == 0  # profile velocity: ramps
    assert raw.one(codec.write(3, 116, i32(present + 200))).error == 0
    emulator.run_for(0.05)
    mid = emulator.register(3, "position_trajectory")
    assert emulator.register(3, "moving_status") & 0x02  # the profile is running
    emulator.run_for(2.0)
    assert abs(emulator.register(3, "present_position") - (present + 200)) < 20
    assert emulator.register(3, "goal_position") == present + 200
    assert mid == present + 200
    assert raw.one(codec.write(3, 64, b"\x00")).error == 0
    emulator.run_for(0.01)
    actuator = emulator.world.id_of(mujoco.mjtObj.mjOBJ_ACTUATOR, "J3")
    assert emulator.world.data.actuator_force[actuator] == 0.0  # limp


def test_drive_mode_reverse_and_homing_offset(raw: Raw, emulator: DynamixelEmulator) -> None:
    p0 = emulator.register(2, "present_position")
    assert raw.one(codec.write(2, 10, b"\x01")).error == 0
    assert emulator.register(2, "present_position") == 4096 - p0
    assert raw.one(codec.write(2, 10, b"\x00")).error == 0
    assert raw.one(codec.write(2, 20, i32(100))).error == 0
    assert emulator.register(2, "present_position") == p0 + 100


def test_hardware_error_latches_until_reboot(raw: Raw, emulator: DynamixelEmulator) -> None:
    assert raw.one(codec.write(3, 64, b"\x01")).error == 0
    emulator.schedule_fault("J3", "overload", at_s=0.01)
    emulator.run_for(0.005)
    assert raw.one(codec.ping(3)).error == 0
    emulator.run_for(0.01)
    status = raw.one(codec.read(3, 70, 1))
    assert status.alert and status.data == b"\x20"
    assert emulator.register(3, "torque_enable") == 0
    assert not emulator.servo_bus("J3").torque_enabled[0]
    assert raw.one(codec.ping(3)).alert  # every status carries the alert
    assert raw.one(codec.ping(4)).error == 0  # the others are fine
    refused = raw.one(codec.write(3, 64, b"\x01"))
    assert refused.alert and refused.error_number == ErrorNumber.RESULT_FAIL
    emulator.run_for(0.5)
    assert emulator.register(3, "hardware_error_status") == 0x20  # still latched
    assert raw.one(codec.reboot(3)).alert  # the status goes out before the reboot
    assert raw.silent(codec.ping(3), timeout_s=0.005)  # booting
    time.sleep(emulator.boot_time_s + 0.2)  # margin: the reboot is handled by a thread
    after = raw.one(codec.ping(3))
    assert after.error == 0
    assert raw.one(codec.read(3, 64, 1)).data == b"\x00"  # torque stays off
    assert raw.one(codec.write(3, 64, b"\x01")).error == 0


def test_overheat_persists_until_cooled(raw: Raw, emulator: DynamixelEmulator) -> None:
    emulator.schedule_fault("J5", "overheat")
    emulator.run_for(0.01)
    assert raw.one(codec.read(5, 70, 1)).data == b"\x04"
    assert raw.one(codec.read(5, 146, 1)).data[0] >= 72
    raw.one(codec.reboot(5))
    time.sleep(emulator.boot_time_s + 0.2)  # margin: the reboot is handled by a thread
    emulator.run_for(0.01)
    assert raw.one(codec.read(5, 70, 1)).data == b"\x04"  # still hot: trips again
    emulator.set_temperature("J5", 30.0)
    raw.one(codec.reboot(5))
    time.sleep(emulator.boot_time_s + 0.2)  # margin: the reboot is handled by a thread
    emulator.run_for(0.01)
    assert raw.one(codec.read(5, 70, 1)).data == b"\x00"


def test_factory_reset(description: RobotDescription) -> None:
    chain = [EmulatedServo(14, "J14")]
    emu = make_emulator(description, servos=chain, boot_time_s=0.0)
    host = Raw(emu.port)
    try:
        assert host.one(codec.write(14, 9, b"\x09")).error == 0
        assert host.one(codec.factory_reset(14, codec.FactoryReset.EXCEPT_ID_AND_BAUD)).error == 0
        time.sleep(0.005)
        assert emu.register(14, "return_delay_time") == 250
        assert host.one(codec.factory_reset(14, codec.FactoryReset.ALL)).error == 0
        time.sleep(0.005)
        assert host.silent(codec.ping(14))  # now id 1 at 57 600 baud
        host.ser.baudrate = 57_600
        assert host.one(codec.ping(1)).id == 1
    finally:
        host.close()
        emu.close()


# ---------------------------------------------------------------------- timing


def test_replies_are_paced_at_the_wire_rate(raw: Raw) -> None:
    packet = codec.sync_read(132, 4, ALL_IDS)
    wire_s = (len(packet) + 14 * 15) * 10 / BAUD  # README 5: 28 + 210 bytes
    times = []
    for _ in range(10):
        t = time.perf_counter()
        assert len(raw.ask(packet, n=14)) == 14
        times.append(time.perf_counter() - t)
    assert wire_s <= min(times) < wire_s + 0.002, (wire_s, times)


# ---------------------------------------------------------------------- faults


def test_crc_corruption_at_a_rate(description: RobotDescription) -> None:
    emu = make_emulator(description, rng=np.random.default_rng(3))
    host = Raw(emu.port)
    try:
        emu.set_crc_error_rate(0.2)
        good = refused = 0
        for _ in range(30):
            good += len(host.ask(codec.sync_read(132, 4, ALL_IDS), n=14))
            refused += host.refused
        assert emu.stats.corrupted_replies > 0
        assert refused == emu.stats.corrupted_replies  # each corrupt one is refused
        assert good + refused == 30 * 14
        with pytest.raises(ValueError, match="Generator"):
            make_emulator(description).set_crc_error_rate(0.1)
    finally:
        host.close()
        emu.close()


def test_dropped_late_missing_and_silent(raw: Raw, emulator: DynamixelEmulator) -> None:
    emulator.drop_next(1)
    assert raw.silent(codec.ping(1))
    assert raw.one(codec.ping(1)).error == 0
    emulator.delay_next(1, 0.05)
    assert raw.silent(codec.ping(2), timeout_s=0.02)
    time.sleep(0.05)
    assert raw.ser.in_waiting > 0  # it came, late
    emulator.remove_servo(5)
    assert [r.id for r in raw.ask(codec.sync_read(132, 4, [4, 5, 6]), n=3)] == [4, 6]
    emulator.restore_servo(5)
    emulator.silence()
    assert raw.silent(codec.ping(1))
    emulator.silence(False)
    assert raw.one(codec.ping(1)).error == 0


def test_a_late_servo_holds_up_the_chain_behind_it(raw: Raw, emulator: DynamixelEmulator) -> None:
    """``late:J2``: servo 2 answers 50 ms late; in a Sync Read servo 1 is on time and 3..14,
    which answer after 2 on the daisy chain, are late with it; a ping of 5 is on time."""
    emulator.set_late("J2", 0.05)
    packet = codec.sync_read(132, 4, ALL_IDS)
    t0 = time.perf_counter()
    first = raw.ask(packet, n=1)
    t_first = time.perf_counter() - t0
    stream = PacketStream()
    stream.feed(raw.last[len(codec.status(1, 0, bytes(4))) :])  # what came after servo 1's
    rest: list[StatusPacket] = []
    while len(rest) < 13 and time.perf_counter() - t0 < 1.0:
        stream.feed(raw.ser.read(raw.ser.in_waiting or 1))
        while (p := stream.next_packet()) is not None:
            rest.append(StatusPacket.from_packet(p))
    t_rest = time.perf_counter() - t0
    assert [r.id for r in first] == [1] and [r.id for r in rest] == list(range(2, 15))
    assert t_first < 0.05 <= t_rest
    t0 = time.perf_counter()
    assert raw.one(codec.ping(5)).id == 5
    assert time.perf_counter() - t0 < 0.05
    assert emulator.stats.late_replies == 1
    emulator.set_late("J2", 0.0)
    t0 = time.perf_counter()
    assert len(raw.ask(packet, n=14)) == 14
    assert time.perf_counter() - t0 < 0.05
    with pytest.raises(ValueError, match="delay must be >= 0 s"):
        emulator.set_late("J2", -1.0)
    with pytest.raises(ValueError, match="J99"):
        emulator.set_late("J99", 0.01)


def test_bus_gone_closes_the_pty(raw: Raw, emulator: DynamixelEmulator) -> None:
    emulator.close_port()
    with pytest.raises(serial.SerialException):
        raw.ser.write(codec.ping(1))
        raw.ser.read(10)


def test_bad_configuration(description: RobotDescription) -> None:
    world = SimWorld(build_model(description), keyframe="home")
    with pytest.raises(ValueError, match="repeated servo id"):
        DynamixelEmulator(world, description, [EmulatedServo(1, "J1"), EmulatedServo(1, "J2")])
    with pytest.raises(ValueError, match="J99"):
        DynamixelEmulator(world, description, [EmulatedServo(1, "J99")])
    with pytest.raises(ValueError, match="cannot emulate"):
        EmulatedServo(1, "J1", model="AX-12")
    with pytest.raises(ValueError, match="baud"):
        DynamixelEmulator(world, description, baud=12345)
    chain = chain_from_description(
        description, models={3: "XL330-M288"}, mounting={"J2": (-1, 0.1)}
    )
    assert chain[2].model == "XL330-M288" and chain[1].direction == -1


# ---------------------------------------------------------------------- the two tables


@pytest.mark.parametrize("model", ["XL330-M288", "XL430-W250", "XM430-W350"])
def test_driver_and_emulator_tables_agree(model: str) -> None:
    """The driver's tables and the emulator's were written separately: they must agree."""
    ours = tables.model_spec(model)
    theirs = emu_mod._TABLES[model]
    assert ours.number == theirs.number
    emu_items = {it.addr: it for it in theirs.items.values()}
    assert set(emu_items) == {it.address for it in ours.items.values()}
    for it in ours.items.values():
        other = emu_items[it.address]
        where = f"{model} {it.name} @ {it.address}"
        assert other.size == it.size, where
        assert other.writable == (it.access is tables.Access.RW), where
        assert other.signed == it.signed, where
        if it.access is tables.Access.RW:
            assert (other.lo, other.hi) == (it.lo, it.hi), where
            if it.default is not None and other.default is not None:
                assert other.default == it.default, where
    assert (theirs.current_a is None) == (not ours.units.has_current)
    assert theirs.modes == ours.operating_modes


def test_tables_match_the_readme() -> None:
    xl430 = tables.model_spec("XL430-W250")
    assert [tables.model_spec(m).number for m in tables.MODELS] == [1200, 1060, 1020]
    assert xl430.item("return_delay_time").default == 250
    assert xl430.item("torque_enable").area is tables.Area.RAM
    assert xl430.item("shutdown").area is tables.Area.EEPROM
    assert "current_limit" not in xl430.items and "present_load" in xl430.items
    assert [tables.model_spec(m).item("temperature_limit").default for m in tables.MODELS] == [
        70,
        72,
        80,
    ]
    assert xl430.baud_code(1_000_000) == 3
    with pytest.raises(ValueError, match="4500000"):
        tables.model_spec("XL330-M288").baud_code(4_500_000)
    assert tables.ALL_BAUD_RATES[0] == 9600 and tables.ALL_BAUD_RATES[-1] == 4_500_000
    assert xl430.units.rad_per_tick == pytest.approx(2 * math.pi / 4096)
    assert math.isclose(tables.VELOCITY_RADPS_PER_UNIT, 0.0239808, rel_tol=1e-5)
