"""The Dynamixel Protocol 2.0 codec (``drivers.dynamixel.codec``): golden packets, round trips,
the stream parser, and a fuzz run.

The golden packets are those of ``protocols/README.md`` (1.7, 1.9, 1.12 and the e-manual examples
``check_vectors.py`` re-checks).  :data:`GOLDEN` also gives each one's meaning (id, instruction
or ERR, parameters), so ``tests/test_dynamixel_emulator.py`` rebuilds the same bytes with the
emulator's own, independent builder.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.dynamixel import codec, tables
from drivers.dynamixel.codec import (
    CrcError,
    FrameError,
    Instruction,
    Packet,
    PacketStream,
    ProtocolError,
    StatusPacket,
)


def h(text: str) -> bytes:
    return bytes.fromhex(text.replace("|", " "))


def i32(value: int) -> bytes:
    return struct.pack("<i", value)


@dataclass(frozen=True)
class Golden:
    """One packet of the README: its bytes, its meaning and the codec call that builds it.

    ``kind``: ``"instruction"`` (``code`` is the instruction, ``params`` unstuffed),
    ``"status"`` (``code`` is the ERR byte, ``params`` the data) or ``"fast"`` (``pieces``).
    """

    name: str
    wire: bytes
    kind: str
    dev_id: int
    code: int
    params: bytes
    build: Callable[[], bytes]
    pieces: tuple[tuple[int, int, bytes], ...] = ()


def _ins(
    name: str, wire: str, dev_id: int, code: int, params: str, build: Callable[[], bytes]
) -> Golden:
    return Golden(name, h(wire), "instruction", dev_id, code, h(params), build)


def _st(name: str, wire: str, dev_id: int, err: int, data: str) -> Golden:
    return Golden(name, h(wire), "status", dev_id, err, h(data),
                  lambda: codec.status(dev_id, err, h(data)))  # fmt: skip


def _fast(name: str, wire: str, pieces: tuple[tuple[int, int, bytes], ...]) -> Golden:
    return Golden(name, h(wire), "fast", 0xFE, 0x55, b"", lambda: codec.fast_reply(pieces), pieces)


GOLDEN: tuple[Golden, ...] = (
    _ins("ping id 1", "FF FF FD 00 01 03 00 01 19 4E", 1, 0x01, "", lambda: codec.ping(1)),
    _ins("broadcast ping", "FF FF FD 00 FE 03 00 01 31 42", 0xFE, 0x01, "", lambda: codec.ping()),
    _st("ping reply XM430-W210", "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D", 1, 0, "06 04 26"),
    _st("ping reply XL330-M288", "FF FF FD 00 01 07 00 55 00 B0 04 2E ED 54", 1, 0, "B0 04 2E"),
    _st("ping reply id 2", "FF FF FD 00 02 07 00 55 00 06 04 26 6F 6D", 2, 0, "06 04 26"),
    _ins("read present position id 1", "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15", 1, 0x02,
         "84 00 04 00", lambda: codec.read(1, 132, 4)),
    _st("read reply 166", "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0", 1, 0, "A6 00 00 00"),
    _ins("write goal position 512", "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89", 1, 0x03,
         "74 00 00 02 00 00", lambda: codec.write(1, 116, i32(512))),
    _st("empty OK status id 1", "FF FF FD 00 01 04 00 55 00 A1 0C", 1, 0, ""),
    _ins("reg write goal velocity 200", "FF FF FD 00 01 09 00 04 68 00 C8 00 00 00 AE 8E", 1, 0x04,
         "68 00 C8 00 00 00", lambda: codec.reg_write(1, 104, i32(200))),
    _ins("action id 1", "FF FF FD 00 01 03 00 05 02 CE", 1, 0x05, "", lambda: codec.action(1)),
    _ins("factory reset except id", "FF FF FD 00 01 04 00 06 01 A1 E6", 1, 0x06, "01",
         lambda: codec.factory_reset(1, codec.FactoryReset.EXCEPT_ID)),
    _ins("reboot id 1", "FF FF FD 00 01 03 00 08 2F 4E", 1, 0x08, "", lambda: codec.reboot(1)),
    _ins("clear multi-turn", "FF FF FD 00 01 08 00 10 01 44 58 4C 22 B1 DC", 1, 0x10,
         "01 44 58 4C 22", lambda: codec.clear(1)),
    _ins("sync read 132/4 ids 1, 2", "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA", 0xFE, 0x82,
         "84 00 04 00 01 02", lambda: codec.sync_read(132, 4, [1, 2])),
    _st("sync read reply id 2 (2079)", "FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE", 2, 0,
        "1F 08 00 00"),
    _ins("sync write 150 / 170 (e-manual)",
         "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87", 0xFE, 0x83,
         "74 00 04 00 01 96 00 00 00 02 AA 00 00 00",
         lambda: codec.sync_write(116, 4, [(1, i32(150)), (2, i32(170))])),
    _ins("sync write 2048 / 3072",
         "FF FF FD 00 FE 11 00 83 74 00 04 00 01 00 08 00 00 02 00 0C 00 00 3B CC", 0xFE, 0x83,
         "74 00 04 00 01 00 08 00 00 02 00 0C 00 00",
         lambda: codec.sync_write(116, 4, [(1, i32(2048)), (2, i32(3072))])),
    _st("status id 1 position 2048", "FF FF FD 00 01 08 00 55 00 00 08 00 00 1C 38", 1, 0,
        "00 08 00 00"),
    _ins("bulk read (e-manual)", "FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05",
         0xFE, 0x92, "01 90 00 02 00 02 92 00 01 00",
         lambda: codec.bulk_read([(1, 144, 2), (2, 146, 1)])),
    _st("bulk read reply id 1", "FF FF FD 00 01 06 00 55 00 77 00 C3 69", 1, 0, "77 00"),
    _st("bulk read reply id 2", "FF FF FD 00 02 05 00 55 00 24 8B A9", 2, 0, "24"),
    _ins("bulk write (e-manual)",
         "FF FF FD 00 FE 10 00 93 01 20 00 02 00 A0 00 02 1F 00 01 00 50 B7 68", 0xFE, 0x93,
         "01 20 00 02 00 A0 00 02 1F 00 01 00 50",
         lambda: codec.bulk_write([(1, 32, h("A0 00")), (2, 31, h("50"))])),
    _ins("fast sync read ids 3, 7, 4", "FF FF FD 00 FE 0A 00 8A 84 00 04 00 03 07 04 20 F2", 0xFE,
         0x8A, "84 00 04 00 03 07 04", lambda: codec.fast_sync_read(132, 4, [3, 7, 4])),
    _ins("fast sync read ids 1, 2", "FF FF FD 00 FE 09 00 8A 84 00 04 00 01 02 4D 72", 0xFE, 0x8A,
         "84 00 04 00 01 02", lambda: codec.fast_sync_read(132, 4, [1, 2])),
    # README 1.12: the e-manual prints CRC 20 F2 here; the correct one is DA 2D.
    _ins("fast bulk read (e-manual, corrected CRC)",
         "FF FF FD 00 FE 12 00 9A 03 84 00 04 00 07 7C 00 02 00 04 92 00 01 00 DA 2D", 0xFE, 0x9A,
         "03 84 00 04 00 07 7C 00 02 00 04 92 00 01 00",
         lambda: codec.fast_bulk_read([(3, 132, 4), (7, 124, 2), (4, 146, 1)])),
    _ins("sync read of all 14 ids",
         "FF FF FD 00 FE 15 00 82 84 00 04 00 01 02 03 04 05 06 07 08 09 0A 0B 0C 0D 0E AB A2",
         0xFE, 0x82, "84 00 04 00 01 02 03 04 05 06 07 08 09 0A 0B 0C 0D 0E",
         lambda: codec.sync_read(132, 4, range(1, 15))),
    _ins("torque enable id 1", "FF FF FD 00 01 06 00 03 40 00 01 DB 66", 1, 0x03, "40 00 01",
         lambda: codec.write(1, 64, b"\x01")),
    _ins("read hardware error status id 1", "FF FF FD 00 01 07 00 02 46 00 01 00 3C A3", 1, 0x02,
         "46 00 01 00", lambda: codec.read(1, 70, 1)),
    _st("status with the alert bit", "FF FF FD 00 01 04 00 55 80 A2 8F", 1, 0x80, ""),
    _st("status with a CRC error", "FF FF FD 00 01 04 00 55 03 AB 0C", 1, 0x03, ""),
    # README 1.4: stuffing, LEN counts the inserted FD, the CRC covers it.
    _ins("stuffed write FF FF FD 00 to goal position",
         "FF FF FD 00 01 0A 00 03 74 00 FF FF FD FD 00 21 E7", 1, 0x03, "74 00 FF FF FD 00",
         lambda: codec.write(1, 116, h("FF FF FD 00"))),
    _fast("fast sync read reply (e-manual)",
          "FF FF FD 00 FE 19 00 55 00 03 A6 00 00 00 84 08 | 00 07 1F 08 00 00 16 CA"
          " | 00 04 FF 03 00 00 D1 9E",
          ((3, 0, h("A6 00 00 00")), (7, 0, h("1F 08 00 00")), (4, 0, h("FF 03 00 00")))),
    _fast("fast bulk read reply (e-manual)",
          "FF FF FD 00 FE 14 00 55 00 03 A6 00 00 00 67 A4 00 07 A5 01 24 74 00 04 1F D9 C1",
          ((3, 0, h("A6 00 00 00")), (7, 0, h("A5 01")), (4, 0, h("1F")))),
    _fast("fast sync read reply 2048 / 3072 (README 1.7)",
          "FF FF FD 00 FE 11 00 55 | 00 01 00 08 00 00 E4 C3 | 00 02 00 0C 00 00 AE 55",
          ((1, 0, h("00 08 00 00")), (2, 0, h("00 0C 00 00")))),
)  # fmt: skip

#: What the vendor SDK sends for the stuffed write above: no stuffing, LEN 9, its own CRC.
SDK_UNSTUFFED_WRITE = h("FF FF FD 00 01 09 00 03 74 00 FF FF FD 00 C9 07")


# ---------------------------------------------------------------------- golden packets


@pytest.mark.parametrize("g", GOLDEN, ids=lambda g: g.name)
def test_golden_packet_built_byte_for_byte(g: Golden) -> None:
    assert g.build().hex(" ").upper() == g.wire.hex(" ").upper()


@pytest.mark.parametrize("g", GOLDEN, ids=lambda g: g.name)
def test_golden_packet_parses_back_to_its_meaning(g: Golden) -> None:
    p = codec.decode_packet(g.wire)
    assert p.id == g.dev_id
    if g.kind == "instruction":
        assert p == Packet(g.dev_id, g.code, g.params)
    elif g.kind == "status":
        assert codec.parse_status(g.wire) == StatusPacket(g.dev_id, g.code, g.params)
    else:
        items = codec.parse_fast_reply(p, [len(d) for _, _, d in g.pieces])
        assert [(i.id, i.error, i.data) for i in items] == list(g.pieces)
    stream = PacketStream()
    stream.feed(g.wire)
    assert stream.next_packet() == p
    assert stream.next_packet() is None


def test_golden_instruction_decoders() -> None:
    by_name = {g.name: codec.decode_packet(g.wire) for g in GOLDEN}
    assert codec.decode_read(by_name["read present position id 1"]) == (132, 4)
    assert codec.decode_write(by_name["write goal position 512"]) == (116, i32(512))
    assert codec.decode_write(by_name["stuffed write FF FF FD 00 to goal position"]) == (
        116,
        h("FF FF FD 00"),
    )
    assert codec.decode_factory_reset(by_name["factory reset except id"]) == 0x01
    assert codec.decode_clear(by_name["clear multi-turn"]) == codec.CLEAR_MULTI_TURN
    assert codec.decode_sync_read(by_name["sync read of all 14 ids"]) == (
        132,
        4,
        list(range(1, 15)),
    )
    assert codec.decode_sync_write(by_name["sync write 150 / 170 (e-manual)"]) == (
        116,
        4,
        [(1, i32(150)), (2, i32(170))],
    )
    assert codec.decode_bulk_read(by_name["fast bulk read (e-manual, corrected CRC)"]) == [
        (3, 132, 4),
        (7, 124, 2),
        (4, 146, 1),
    ]
    assert codec.decode_bulk_write(by_name["bulk write (e-manual)"]) == [
        (1, 32, h("A0 00")),
        (2, 31, h("50")),
    ]
    ping = codec.parse_status(h("FF FF FD 00 01 07 00 55 00 B0 04 2E ED 54"))
    assert codec.decode_ping_status(ping) == (1200, 46)
    assert tables.model_name(1200) == "XL330-M288"


def test_alert_and_error_number() -> None:
    alert = codec.parse_status(h("FF FF FD 00 01 04 00 55 80 A2 8F"))
    assert alert.alert and alert.error_number == 0
    crc = codec.parse_status(h("FF FF FD 00 01 04 00 55 03 AB 0C"))
    assert not crc.alert and crc.error_number == codec.ErrorNumber.CRC
    assert codec.describe_error(0x87) == "access error, alert"
    assert tables.describe_hardware_error(0x24) == "overheating, overload"


def test_crc_reference_values() -> None:
    assert codec.crc16(b"123456789") == 0xFEE8  # CRC-16/BUYPASS check value
    table = codec._CRC_TABLE
    assert (table[1], table[2], table[255]) == (0x8005, 0x800F, 0x0202)
    data = bytes(range(256)) * 3
    for cut in (0, 1, 7, 8, 9, 100, 767):  # byte-wise and two-byte paths agree
        assert codec.crc16(data[cut:], codec.crc16(data[:cut])) == codec.crc16(data)


def test_unstuffed_packet_from_the_vendor_sdk_is_accepted() -> None:
    # README 1.4: the SDK sends no stuffing; its LEN and CRC agree, so it decodes.
    p = codec.decode_packet(SDK_UNSTUFFED_WRITE)
    assert codec.decode_write(p) == (116, h("FF FF FD 00"))


def test_stuffed_status_round_trip() -> None:
    # The field report of README 1.4: Present Current -1 then a velocity low byte of 0xFD.
    data = h("FF FF FD 00 00 00 00 08 00 00")
    wire = codec.status(3, 0, data)
    assert wire[7:-2] == h("55 00 FF FF FD FD 00 00 00 00 08 00 00")
    assert wire[5] | wire[6] << 8 == len(wire) - 7
    assert codec.parse_status(wire) == StatusPacket(3, 0, data)
    assert codec.split_statuses(wire, [3], len(data)) is None  # not the fast path
    stream = PacketStream()
    stream.feed(wire)
    assert StatusPacket.from_packet(stream.next_packet() or Packet(0, 0, b"")).data == data


# ---------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "call",
    [
        lambda: codec.ping(253),
        lambda: codec.read(254, 0, 1),
        lambda: codec.read(1, 70000, 1),
        lambda: codec.write(1, 116, b""),
        lambda: codec.sync_read(132, 4, []),
        lambda: codec.sync_read(132, 4, [1, 1]),
        lambda: codec.sync_write(116, 4, [(1, b"\x00\x00")]),
        lambda: codec.bulk_read([(1, 0, 1), (1, 2, 1)]),
        lambda: codec.bulk_write([(1, 0, b"")]),
        lambda: codec.factory_reset(1, 0x03),
        lambda: codec.status(254),
        lambda: codec.fast_reply([]),
        lambda: codec.encode_int(70000, 2),
        lambda: codec.encode_packet(1, 256),
    ],
)
def test_builders_refuse_what_the_protocol_cannot_carry(call: Callable[[], object]) -> None:
    with pytest.raises(ValueError):
        call()


@pytest.mark.parametrize(
    ("raw", "error"),
    [
        (h("FF FF FD 00 01 03 00 01 19"), FrameError),  # short
        (h("FF FF FD 01 01 03 00 01 19 4E"), FrameError),  # reserved byte
        (h("FF FF FD 00 FF 03 00 01 19 4E"), FrameError),  # id 255
        (h("FF FF FD 00 01 04 00 01 19 4E"), FrameError),  # LEN mismatch
        (h("FF FF FD 00 01 03 00 01 19 4F"), CrcError),
    ],
)
def test_decode_raises_declared_errors(raw: bytes, error: type[ProtocolError]) -> None:
    with pytest.raises(error):
        codec.decode_packet(raw)


def test_decoders_refuse_inconsistent_parameters() -> None:
    with pytest.raises(FrameError):
        codec.decode_read(Packet(1, Instruction.READ, b"\x00\x00\x01"))
    with pytest.raises(FrameError):
        codec.decode_sync_write(Packet(0xFE, Instruction.SYNC_WRITE, h("74 00 04 00 01 00 00")))
    with pytest.raises(FrameError):
        codec.decode_bulk_write(Packet(0xFE, Instruction.BULK_WRITE, h("01 74 00 04 00 00")))
    with pytest.raises(FrameError):
        codec.decode_read(Packet(1, Instruction.WRITE, h("84 00 04 00")))
    with pytest.raises(FrameError):
        StatusPacket.from_packet(Packet(1, Instruction.PING, b""))
    reply = codec.decode_packet(GOLDEN[-1].wire)
    with pytest.raises(FrameError):
        codec.parse_fast_reply(reply, [4])
    broken = bytearray(GOLDEN[-1].wire)
    broken[14] ^= 0x01  # the first piece's CRC: the packet CRC no longer matches either
    with pytest.raises(CrcError):
        codec.decode_packet(bytes(broken))


def test_fast_reply_piece_crc_is_checked() -> None:
    # A piece's own CRC is wrong while the packet CRC is right: still refused.
    pieces = [(1, 0, i32(2048)), (2, 0, i32(3072))]
    wire = bytearray(codec.fast_reply(pieces))
    wire[14] ^= 0xFF
    crc = codec.crc16(bytes(wire[:-2]))
    wire[-2:] = bytes((crc & 0xFF, crc >> 8))
    with pytest.raises(CrcError):
        codec.parse_fast_reply(codec.decode_packet(bytes(wire)), [4, 4])


# ---------------------------------------------------------------------- round trips

ids = st.integers(0, codec.MAX_ID)
addresses = st.integers(0, 0xFFFF)
# Byte strings rich in the bytes that matter to stuffing and headers.
tricky = st.lists(
    st.sampled_from([b"\xff", b"\xfd", b"\x00", b"\xff\xff\xfd", b"\xff\xff\xfd\xfd", b"\x55"])
    | st.binary(max_size=3),
    max_size=12,
).map(b"".join)
nonempty = tricky.filter(bool)


@given(tricky)
def test_stuffing_round_trips(body: bytes) -> None:
    stuffed = codec.stuff(body)
    assert codec.unstuff(stuffed) == body
    for i in range(len(stuffed) - 3):  # every FF FF FD is escaped
        if stuffed[i : i + 3] == codec.STUFF_PATTERN:
            assert stuffed[i + 3] == 0xFD
    if stuffed.endswith(codec.STUFF_PATTERN):
        raise AssertionError("a stuffed body never ends on FF FF FD")


@given(st.integers(0, 0xFE).filter(lambda i: i != 0xFD), st.integers(0, 255), tricky)
def test_encode_decode_packet_round_trips(dev_id: int, inst: int, params: bytes) -> None:
    if dev_id == 0xFE and inst == codec.STATUS:
        return  # a fast read reply: raw, not stuffed (its own round trip below)
    wire = codec.encode_packet(dev_id, inst, params)
    assert codec.decode_packet(wire) == Packet(dev_id, inst, params)


@given(ids, st.integers(0, 255), tricky)
def test_status_round_trips(dev_id: int, error: int, data: bytes) -> None:
    assert codec.parse_status(codec.status(dev_id, error, data)) == StatusPacket(
        dev_id, error, data
    )


@given(st.lists(st.tuples(ids, st.integers(0, 255), tricky), min_size=1, max_size=6))
def test_fast_reply_round_trips(pieces: list[tuple[int, int, bytes]]) -> None:
    wire = codec.fast_reply(pieces)
    items = codec.parse_fast_reply(codec.decode_packet(wire), [len(d) for _, _, d in pieces])
    assert [(i.id, i.error, i.data) for i in items] == pieces


@given(ids, addresses, st.integers(0, 0xFFFF))
def test_read_round_trips(dev_id: int, address: int, length: int) -> None:
    assert codec.decode_read(codec.decode_packet(codec.read(dev_id, address, length))) == (
        address,
        length,
    )


@given(st.sampled_from([codec.write, codec.reg_write]), st.integers(0, 0xFE), addresses, nonempty)
def test_write_and_reg_write_round_trip(
    build: Callable[[int, int, bytes], bytes], dev_id: int, address: int, data: bytes
) -> None:
    if dev_id == 0xFD:
        return
    p = codec.decode_packet(build(dev_id, address, data))
    assert codec.decode_write(p) == (address, data)


@given(ids, st.sampled_from(list(codec.FactoryReset)))
def test_simple_instructions_round_trip(dev_id: int, option: int) -> None:
    assert codec.decode_packet(codec.ping(dev_id)) == Packet(dev_id, Instruction.PING, b"")
    assert codec.decode_packet(codec.action(dev_id)) == Packet(dev_id, Instruction.ACTION, b"")
    assert codec.decode_packet(codec.reboot(dev_id)) == Packet(dev_id, Instruction.REBOOT, b"")
    p = codec.decode_packet(codec.factory_reset(dev_id, option))
    assert codec.decode_factory_reset(p) == option
    assert codec.decode_clear(codec.decode_packet(codec.clear(dev_id))) == codec.CLEAR_MULTI_TURN


@given(addresses, st.integers(0, 0xFFFF), st.lists(ids, min_size=1, max_size=20, unique=True))
def test_sync_reads_round_trip(address: int, length: int, id_list: list[int]) -> None:
    for build, code in ((codec.sync_read, 0x82), (codec.fast_sync_read, 0x8A)):
        p = codec.decode_packet(build(address, length, id_list))
        assert p.instruction == code
        assert codec.decode_sync_read(p) == (address, length, id_list)


@given(addresses, st.integers(1, 6), st.lists(ids, min_size=1, max_size=14, unique=True), st.data())
def test_sync_write_round_trips(
    address: int, length: int, id_list: list[int], data: st.DataObject
) -> None:
    block = st.lists(st.sampled_from([0xFF, 0xFD, 0x00, 7]), min_size=length, max_size=length)
    items = [(i, bytes(data.draw(block))) for i in id_list]
    p = codec.decode_packet(codec.sync_write(address, length, items))
    assert codec.decode_sync_write(p) == (address, length, items)


@given(
    st.lists(
        st.tuples(ids, addresses, st.integers(0, 0xFFFF)),
        min_size=1,
        max_size=10,
        unique_by=lambda t: t[0],
    )
)
def test_bulk_reads_round_trip(items: list[tuple[int, int, int]]) -> None:
    for build in (codec.bulk_read, codec.fast_bulk_read):
        assert codec.decode_bulk_read(codec.decode_packet(build(items))) == items


@given(
    st.lists(st.tuples(ids, addresses, nonempty), min_size=1, max_size=8, unique_by=lambda t: t[0])
)
def test_bulk_write_round_trips(items: list[tuple[int, int, bytes]]) -> None:
    assert codec.decode_bulk_write(codec.decode_packet(codec.bulk_write(items))) == items


@given(st.integers(1, 4), st.data())
def test_int_encoding_round_trips(size: int, data: st.DataObject) -> None:
    signed = data.draw(st.booleans())
    lo, hi = (
        (-(2 ** (8 * size - 1)), 2 ** (8 * size - 1) - 1) if signed else (0, 2 ** (8 * size) - 1)
    )
    value = data.draw(st.integers(lo, hi))
    assert codec.decode_int(codec.encode_int(value, size, signed=signed), signed=signed) == value


@given(st.lists(ids, min_size=1, max_size=14, unique=True), st.integers(0, 12), st.data())
def test_split_statuses_agrees_with_the_stream_parser(
    id_list: list[int], data_len: int, data: st.DataObject
) -> None:
    blocks = [data.draw(st.binary(min_size=data_len, max_size=data_len)) for _ in id_list]
    raw = b"".join(codec.status(i, 0, b) for i, b in zip(id_list, blocks, strict=True))
    split = codec.split_statuses(raw, id_list, data_len)
    stream = PacketStream()
    stream.feed(raw)
    parsed = []
    while (p := stream.next_packet()) is not None:
        parsed.append(StatusPacket.from_packet(p))
    assert [(s.id, s.data) for s in parsed] == list(zip(id_list, blocks, strict=True))
    if split is not None:
        assert split == parsed
    else:  # only stuffing sends it to the slow path
        assert any(codec.STUFF_PATTERN in bytes((0,)) + b for b in blocks)


@given(
    st.lists(ids, min_size=1, max_size=14, unique=True),
    st.sampled_from(["hii", "B", "HB", "i", "hhh"]),
    st.data(),
)
def test_sync_reply_layout_agrees_with_the_stream_parser(
    id_list: list[int], fields: str, data: st.DataObject
) -> None:
    layout = codec.SyncReplyLayout(id_list, fields)
    size = struct.calcsize("<" + fields)
    blocks = [data.draw(st.binary(min_size=size, max_size=size)) for _ in id_list]
    raw = b"".join(codec.status(i, 0, b) for i, b in zip(id_list, blocks, strict=True))
    values = layout.unpack(raw)
    split = codec.split_statuses(raw, id_list, size)
    if values is None:  # only a stuffing pattern somewhere sends it to the slower paths
        assert raw.count(codec.STUFF_PATTERN) > len(id_list)
        return
    assert split is not None
    unpacked = [struct.unpack("<" + fields, s.data) for s in split]
    assert values == [tuple(col) for col in zip(*unpacked, strict=True)]
    assert layout.size == len(raw)


@given(
    st.lists(ids, min_size=1, max_size=14, unique=True),
    st.data(),
)
def test_sync_reply_layout_rejects_any_changed_byte_or_error(
    id_list: list[int], data: st.DataObject
) -> None:
    layout = codec.SyncReplyLayout(id_list, "hii")
    blocks = [struct.pack("<hii", k, -k, 2048 + k) for k in range(len(id_list))]
    raw = bytearray(b"".join(codec.status(i, 0, b) for i, b in zip(id_list, blocks, strict=True)))
    assert layout.unpack(raw) is not None
    at = data.draw(st.integers(0, len(raw) - 1))
    bad = bytearray(raw)
    bad[at] ^= data.draw(st.integers(1, 255))
    assert layout.unpack(bad) is None
    assert layout.unpack(raw[:-1]) is None
    assert layout.unpack(raw + b"\x00") is None
    k = data.draw(st.integers(0, len(id_list) - 1))
    alert = b"".join(
        codec.status(i, 0x80 if j == k else 0, b)
        for j, (i, b) in enumerate(zip(id_list, blocks, strict=True))
    )
    assert layout.unpack(alert) is None  # the Alert bit goes the general way


def test_sync_reply_layout_refuses_bad_ids() -> None:
    with pytest.raises(ValueError):
        codec.SyncReplyLayout([], "hii")
    with pytest.raises(ValueError):
        codec.SyncReplyLayout([1, 1], "hii")
    with pytest.raises(ValueError):
        codec.SyncReplyLayout([253], "hii")


noise = st.binary(max_size=8).map(lambda b: b.replace(b"\xff", b"\x7f"))


@given(
    st.lists(st.tuples(noise, ids, st.integers(0, 255), tricky), max_size=6),
    noise,
    st.lists(st.integers(1, 40), max_size=8),
)
def test_stream_parser_finds_every_packet_in_any_chunking(
    parts: list[tuple[bytes, int, int, bytes]], tail: bytes, cuts: list[int]
) -> None:
    wire = b"".join(junk + codec.status(i, e, d) for junk, i, e, d in parts) + tail
    stream = PacketStream()
    found = []
    pos = 0
    for cut in [*cuts, len(wire)]:
        stream.feed(wire[pos : pos + cut])
        pos += cut
        while (p := stream.next_packet()) is not None:
            found.append(StatusPacket.from_packet(p))
    stream.feed(wire[pos:])
    while (p := stream.next_packet()) is not None:
        found.append(StatusPacket.from_packet(p))
    assert [(s.id, s.error, s.data) for s in found] == [(i, e, d) for _, i, e, d in parts]


@settings(max_examples=300)
@given(st.binary(max_size=80))
def test_stream_parser_on_arbitrary_bytes_raises_only_protocol_errors(raw: bytes) -> None:
    stream = PacketStream(max_length=64)
    stream.feed(raw)
    for _ in range(len(raw) + 2):
        try:
            p = stream.next_packet()
        except ProtocolError:
            continue
        if p is None:
            break
        assert codec.decode_packet(codec.encode_packet(p.id, p.instruction, p.params))


# ---------------------------------------------------------------------- fuzzing

FUZZ_STREAMS = 100_000


def packet_pool(rng: np.random.Generator, n: int) -> list[bytes]:
    """Valid status and instruction packets, some stuffed, some fast replies."""
    pool: list[bytes] = []
    for k in range(n):
        data = rng.integers(0, 256, int(rng.integers(0, 12)), dtype=np.uint8).tobytes()
        if k % 5 == 0:
            data = data[:2] + b"\xff\xff\xfd" + data[2:]
        dev = int(rng.integers(0, 253))
        kind = k % 4
        if kind == 0:
            pool.append(codec.status(dev, int(rng.integers(0, 256)), data))
        elif kind == 1:
            pool.append(codec.encode_packet(dev, int(rng.integers(0, 256)), data))
        elif kind == 2:
            pool.append(codec.sync_write(116, 4, [(dev, data[:4].ljust(4, b"\xfd"))]))
        else:
            pool.append(codec.fast_reply([(dev, 0, data), ((dev + 1) % 253, 0x80, data[::-1])]))
    return pool


def fuzz_streams(
    rng: np.random.Generator, pool: list[bytes], count: int
) -> list[tuple[bytes, set[bytes], bool]]:
    """``count`` byte streams: ``(stream, the valid packets in it, guaranteed)``.

    ``guaranteed``: every corruption is one CRC-16/BUYPASS always detects (at most three bit
    errors anywhere after LEN, one replaced byte, or one burst of at most 16 bits inside
    INST..last param, in a frame whose header and LEN are intact), so
    no corrupted packet may be accepted.  Other streams (garbage, truncation, insertion,
    deletion, a hit LEN) may in principle pass a CRC by chance (2^-16 per candidate).
    """
    out: list[tuple[bytes, set[bytes], bool]] = []
    kinds = rng.integers(0, 8, count)
    picks = rng.integers(0, len(pool), (count, 2))
    for k in range(count):
        a, b = pool[picks[k, 0]], pool[picks[k, 1]]
        kind = int(kinds[k])
        if kind == 0:  # garbage, with header bytes likely
            size = int(rng.integers(0, 48))
            stream = rng.choice(np.array([0xFF, 0xFD, 0x00, 0x55, 0x01, 0x07], np.uint8), size)
            out.append((stream.tobytes(), set(), False))
            continue
        m = bytearray(a)
        guaranteed = kind in (1, 2, 3)
        if kind == 1:  # one to three bit flips in ID, INST..CRC
            positions = [4, *range(7, len(m))]
            for _ in range(int(rng.integers(1, 4))):
                bit = int(rng.integers(0, 8 * len(positions)))
                m[positions[bit // 8]] ^= 1 << (bit % 8)
        elif kind == 2:  # one byte replaced (a burst of at most 8 bits)
            pos = int(rng.integers(7, len(m)))
            m[pos] = (m[pos] + int(rng.integers(1, 256))) % 256
        elif kind == 3:  # a burst of up to 16 bits inside INST..last param
            # (not across the CRC field: it is stored low byte first, so a burst there is no
            # burst in the polynomial's bit order, and not guaranteed to be seen)
            top = 8 * (len(m) - 2)
            start = int(rng.integers(7 * 8, top))
            stop = min(start + int(rng.integers(1, 17)), top)
            for bit in range(start, stop):
                if bit in (start, stop - 1) or rng.random() < 0.5:
                    m[bit // 8] ^= 1 << (7 - bit % 8)
        elif kind == 4:  # truncated
            del m[int(rng.integers(0, len(m))) :]
        elif kind == 5:  # a byte inserted or deleted
            pos = int(rng.integers(0, len(m)))
            if rng.random() < 0.5:
                del m[pos]
            else:
                m.insert(pos, int(rng.integers(0, 256)))
        elif kind == 6:  # LEN hit
            m[5 + int(rng.integers(0, 2))] ^= 1 << int(rng.integers(0, 8))
        else:  # a valid packet after a corrupted one, with junk around
            pos = int(rng.integers(7, len(m)))
            m[pos] ^= 0x10
            junk = rng.integers(0, 256, int(rng.integers(0, 6)), dtype=np.uint8).tobytes()
            out.append((junk + bytes(m) + junk + b, {b}, False))
            continue
        valid = {b} if kind == 4 else set()
        if bytes(m) == a:  # the flips cancelled out: the packet is intact
            valid.add(a)
        out.append((bytes(m) + (b if kind == 4 else b""), valid, guaranteed))
    return out


def test_fuzz_status_parser() -> None:
    """100 000 generated and mutated streams: only declared errors, no corrupted packet
    accepted where the CRC guarantees it, and a false-accept rate near 2^-16 elsewhere."""
    rng = np.random.default_rng(20240611)
    pool = packet_pool(rng, 400)
    originals = {codec.decode_packet(p) for p in pool}
    false_accepts = unguaranteed = 0
    for stream_bytes, valid, guaranteed in fuzz_streams(rng, pool, FUZZ_STREAMS):
        stream = PacketStream(max_length=512)
        stream.feed(stream_bytes)
        accepted = []
        for _ in range(len(stream_bytes) + 2):
            try:
                p = stream.next_packet()
            except ProtocolError:
                continue  # declared: anything else fails the test
            if p is None:
                # as the bus does at a timeout: drop a candidate that never completes
                if stream.discard_candidate():
                    continue
                break
            accepted.append(p)
        wanted = {codec.decode_packet(v) for v in valid}
        for p in accepted:
            if p in wanted or (p in originals and not guaranteed):
                continue
            assert not guaranteed, f"corrupted packet accepted: {stream_bytes.hex(' ')}"
            false_accepts += 1
        unguaranteed += not guaranteed
        # The valid packet is found, unless an earlier (intact) packet legitimately took its
        # first bytes (a truncated packet whose missing byte equals the next one).
        lost = not wanted <= set(accepted)
        assert not lost or any(p not in wanted for p in accepted), stream_bytes.hex(" ")
    assert false_accepts <= max(3, unguaranteed // 2000)
