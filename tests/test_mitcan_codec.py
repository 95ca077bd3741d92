"""MIT CAN codec (drivers.mitcan.codec) and the emulator's independent packer, pinned by the
golden payloads of the protocol reference (protocols/README.md section 2.2), cross-checked
against each other, round-tripped under hypothesis and fuzzed; plus the config parser."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.mitcan import codec
from drivers.mitcan.config import (
    PRESETS,
    MitActuator,
    MitCanConfig,
    MitRanges,
    load_mitcan_config,
    parse_mitcan_config,
)
from robot_runtime.config import Table
from robot_runtime.errors import ConfigError
from sim_backend.emulators import mitcan as emu

AK80_9 = PRESETS["AK80-9"]
EMU_AK80_9 = emu.ActuatorRanges(12.5, 50.0, 500.0, 5.0, 18.0)


def hx(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


# ---------------------------------------------------------------------- golden payloads

GOLDEN_COMMAND = hx("8A 3C 7F F1 99 33 38 38")  # p 1.0, v 0, Kp 50, Kd 1, tau 0.5
GOLDEN_ZERO_COMMAND = hx("7F FF 7F F0 00 00 07 FF")  # everything 0
GOLDEN_REPLY = hx("01 8A 3C 7F F7 FF")  # id 1 at p 1.0, v 0, tau 0
TMOTOR_COMMAND = hx("8A 3D 80 01 99 33 38 38")  # TMotorCANControl's rounding of the same


def test_golden_special_frames() -> None:
    assert hx("FF FF FF FF FF FF FF FC") == codec.ENTER_MOTOR_MODE
    assert hx("FF FF FF FF FF FF FF FD") == codec.EXIT_MOTOR_MODE
    assert hx("FF FF FF FF FF FF FF FE") == codec.ZERO_POSITION
    assert codec.special_frame(codec.ENTER_MOTOR_MODE) is codec.SpecialFrame.ENTER_MOTOR_MODE
    assert codec.special_frame(hx("FF FF FF FF FF FF FF FB")) is None
    assert codec.special_frame(GOLDEN_COMMAND) is None


def test_golden_command_codec() -> None:
    cmd = codec.MitCommand(1.0, 0.0, 50.0, 1.0, 0.5)
    assert codec.command_codes(cmd, AK80_9) == (0x8A3C, 0x7FF, 0x199, 0x333, 0x838)
    assert codec.pack_command(cmd, AK80_9) == GOLDEN_COMMAND
    assert codec.pack_command(codec.MitCommand(0, 0, 0, 0, 0), AK80_9) == GOLDEN_ZERO_COMMAND


def test_golden_command_emulator() -> None:
    assert emu.encode_command(1.0, 0.0, 50.0, 1.0, 0.5, EMU_AK80_9) == GOLDEN_COMMAND
    assert emu.encode_command(0, 0, 0, 0, 0, EMU_AK80_9) == GOLDEN_ZERO_COMMAND
    got = emu.decode_command(GOLDEN_COMMAND, EMU_AK80_9)
    assert got.kind == "command"
    assert got.p_code == 0x8A3C
    assert got.p == pytest.approx(1.0, abs=4e-4)
    assert got.v == pytest.approx(0.0, abs=0.025)
    assert got.kp == pytest.approx(50.0, abs=0.13)
    assert got.kd == pytest.approx(1.0, abs=0.002)
    assert got.t == pytest.approx(0.5, abs=0.01)
    for data, kind in (
        (codec.ENTER_MOTOR_MODE, "enter"),
        (codec.EXIT_MOTOR_MODE, "exit"),
        (codec.ZERO_POSITION, "zero"),
    ):
        assert emu.decode_command(data, EMU_AK80_9).kind == kind


def test_golden_reply_codec_and_emulator() -> None:
    assert codec.pack_reply(1, 1.0, 0.0, 0.0, AK80_9) == GOLDEN_REPLY
    assert emu.encode_reply(1, 1.0, 0.0, 0.0, EMU_AK80_9) == GOLDEN_REPLY
    r = codec.parse_reply(GOLDEN_REPLY, {1: AK80_9})
    assert r.motor_id == 1
    assert r.length == 6
    assert round(r.position_rad, 5) == 0.99966
    assert round(r.velocity_radps, 4) == -0.0122
    assert round(r.torque_nm, 4) == -0.0044
    assert math.isnan(r.temperature_c)
    assert r.error_code == 0
    # the 8-byte variant: temperature and error code appended
    long = emu.encode_reply(1, 1.0, 0.0, 0.0, EMU_AK80_9, temperature_c=41.4, error_code=1)
    assert long == GOLDEN_REPLY + hx("29 01")
    assert codec.pack_reply(1, 1.0, 0, 0, AK80_9, temperature_c=41.0, error_code=1) == long
    r8 = codec.parse_reply(long, {1: AK80_9}, temperature_offset_c=0.0)
    assert (r8.temperature_c, r8.error_code, r8.length) == (41.0, 1, 8)
    assert codec.describe_error(r8.error_code) == "over-temperature"


def test_other_clients_rounding_is_within_one_lsb() -> None:
    ours = codec.unpack_command_codes(GOLDEN_COMMAND)
    theirs = codec.unpack_command_codes(TMOTOR_COMMAND)
    assert all(abs(a - b) <= 1 for a, b in zip(ours, theirs, strict=True))
    mine = emu.decode_command(TMOTOR_COMMAND, EMU_AK80_9)
    assert mine.p == pytest.approx(1.0, abs=2 * codec.position_lsb_rad(AK80_9))


def test_position_code_is_capped_so_no_command_reads_as_special() -> None:
    top = codec.MitCommand(1e9, 1e9, 1e9, 1e9, 1e9)  # everything clamped to its maximum
    data = codec.pack_command(top, AK80_9)
    assert codec.special_frame(data) is None
    assert codec.unpack_command_codes(data)[0] == codec.P_CODE_MAX
    assert emu.decode_command(emu.encode_command(1e9, 1e9, 1e9, 1e9, 1e9, EMU_AK80_9),
                              EMU_AK80_9).kind == "command"  # fmt: skip
    with pytest.raises(codec.FieldRangeError):
        codec.pack_command(codec.MitCommand(math.nan, 0, 0, 0, 0), AK80_9)


def test_wire_bits_match_the_readme() -> None:
    assert [emu.can_frame_bits(n) for n in (8, 6)] == [135, 115]
    assert [emu.can_frame_bits(n, worst_case=False) for n in (8, 6)] == [111, 95]
    # 14 x (command + 6- or 8-byte reply) at 1 Mbit/s: 3.50 and 3.78 ms
    assert 14 * (135 + 115) == 3500
    assert 14 * (135 + 135) == 3780


# ---------------------------------------------------------------------- round trips

ranges_st = st.builds(
    MitRanges,
    st.floats(0.5, 100.0),
    st.floats(0.5, 100.0),
    st.floats(1.0, 1000.0),
    st.floats(0.1, 50.0),
    st.floats(0.5, 200.0),
)
unit = st.floats(-1.0, 1.0)


def _emu_ranges(r: MitRanges) -> emu.ActuatorRanges:
    return emu.ActuatorRanges(r.p_max_rad, r.v_max_radps, r.kp_max, r.kd_max, r.t_max_nm)


def _lsb(lo: float, hi: float, bits: int) -> float:
    # one step of the code, plus the firmware's float32 rounding: a value within a few float32
    # ulps of a code boundary can truncate to the code below (hypothesis found one at kp 160)
    return (hi - lo) / ((1 << bits) - 1) + 2.0**-20 * max(abs(lo), abs(hi))


@settings(max_examples=300, deadline=None)
@given(ranges_st, unit, unit, st.floats(0.0, 1.0), st.floats(0.0, 1.0), unit)
def test_command_round_trip_within_quantisation(
    r: MitRanges, p: float, v: float, kp: float, kd: float, t: float
) -> None:
    cmd = codec.MitCommand(
        p * (r.p_max_rad - 2 * codec.position_lsb_rad(r)),
        v * r.v_max_radps,
        kp * r.kp_max,
        kd * r.kd_max,
        t * r.t_max_nm,
    )
    data = codec.pack_command(cmd, r)
    back = codec.unpack_command(data, r)
    assert abs(back.p_rad - cmd.p_rad) <= _lsb(-r.p_max_rad, r.p_max_rad, 16)
    assert abs(back.v_radps - cmd.v_radps) <= _lsb(-r.v_max_radps, r.v_max_radps, 12)
    assert abs(back.kp - cmd.kp) <= _lsb(0.0, r.kp_max, 12)
    assert abs(back.kd - cmd.kd) <= _lsb(0.0, r.kd_max, 12)
    assert abs(back.t_nm - cmd.t_nm) <= _lsb(-r.t_max_nm, r.t_max_nm, 12)
    # truncation: the decoded value never exceeds the asked one
    assert back.p_rad <= cmd.p_rad + 1e-5
    # the emulator's independent packer agrees byte for byte, its decoder value for value
    er = _emu_ranges(r)
    assert emu.encode_command(cmd.p_rad, cmd.v_radps, cmd.kp, cmd.kd, cmd.t_nm, er) == data
    mine = emu.decode_command(data, er)
    assert (mine.p, mine.v, mine.kp, mine.kd, mine.t) == (
        back.p_rad,
        back.v_radps,
        back.kp,
        back.kd,
        back.t_nm,
    )


@settings(max_examples=300, deadline=None)
@given(
    ranges_st,
    st.integers(1, 255),
    unit,
    unit,
    unit,
    st.one_of(st.none(), st.integers(0, 255)),
    st.integers(0, 6),
)
def test_reply_round_trip_emulator_to_driver(
    r: MitRanges, motor_id: int, p: float, v: float, t: float, temp: int | None, err: int
) -> None:
    er = _emu_ranges(r)
    values = (p * r.p_max_rad, v * r.v_max_radps, t * r.t_max_nm)
    data = emu.encode_reply(motor_id, *values, er, temperature_c=temp, error_code=err)
    assert len(data) == (6 if temp is None else 8)
    assert codec.pack_reply(motor_id, *values, r, temperature_c=temp, error_code=err) == data
    got = codec.parse_reply(data, {motor_id: r})
    assert got.motor_id == motor_id
    assert abs(got.position_rad - values[0]) <= _lsb(-r.p_max_rad, r.p_max_rad, 16)
    assert abs(got.velocity_radps - values[1]) <= _lsb(-r.v_max_radps, r.v_max_radps, 12)
    assert abs(got.torque_nm - values[2]) <= _lsb(-r.t_max_nm, r.t_max_nm, 12)
    if temp is None:
        assert math.isnan(got.temperature_c)
        assert got.error_code == 0
    else:
        assert (got.temperature_c, got.error_code) == (temp, err)


@settings(max_examples=500, deadline=None)
@given(ranges_st, st.integers(0, (1 << 16) - 1), st.integers(0, (1 << 12) - 1))
def test_codes_survive_decode_encode(r: MitRanges, p: int, v: int) -> None:
    lo, hi = -r.p_max_rad, r.p_max_rad
    assert abs(codec.float_to_uint(codec.uint_to_float(p, lo, hi, 16), lo, hi, 16) - p) <= 1
    lo, hi = -r.v_max_radps, r.v_max_radps
    assert abs(codec.float_to_uint(codec.uint_to_float(v, lo, hi, 12), lo, hi, 12) - v) <= 1
    assert emu.to_code(emu.from_code(v, lo, hi, 12), lo, hi, 12) == codec.float_to_uint(
        codec.uint_to_float(v, lo, hi, 12), lo, hi, 12
    )


# ---------------------------------------------------------------------- fuzzing

FUZZ_FRAMES = 100_000


def _reply_invariants(data: bytes, got: codec.MitReply, table: dict[int, MitRanges]) -> None:
    """What an accepted reply must satisfy: nothing corrupted passes as valid."""
    assert len(data) in (6, 8)
    assert got.motor_id == data[0] and got.motor_id in table
    r = table[got.motor_id]
    assert -r.p_max_rad <= got.position_rad <= r.p_max_rad
    assert abs(got.velocity_radps) <= r.v_max_radps * (1 + 1e-6)
    assert abs(got.torque_nm) <= r.t_max_nm * (1 + 1e-6)
    assert got.error_code in codec.ERROR_CODES
    # re-encoding the decoded codes gives the very bytes: no field was silently changed
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    temp = data[6] if len(data) == 8 else None
    again = codec.pack_reply_codes(got.motor_id, got.position_code, v, t, temp, got.error_code)
    assert again == data


def _mutate(frame: bytes, rng: np.random.Generator, ids: np.ndarray) -> tuple[bytes, str]:
    """A mutated frame and what the mutation makes of it."""
    kind = int(rng.integers(6))
    b = bytearray(frame)
    if kind == 0:  # truncate or extend (classic CAN: at most 8 bytes; longer ones too)
        n = int(rng.choice([k for k in range(0, 12) if k not in (6, 8)]))
        return bytes((b + bytes(rng.integers(0, 256, 12, dtype=np.uint8)))[:n]), "length"
    if kind == 1:  # byte 0 to an id not on the bus
        b[0] = int(rng.choice(ids))
        return bytes(b), "id"
    if kind == 2 and len(b) == 8:  # unknown error code
        b[7] = int(rng.integers(7, 256))
        return bytes(b), "code"
    if kind == 3:  # random bytes of a random length
        n = int(rng.integers(0, 12))
        return bytes(rng.integers(0, 256, n, dtype=np.uint8)), "random"
    # bit flips anywhere: may or may not stay a valid frame
    for _ in range(int(rng.integers(1, 4))):
        i = int(rng.integers(len(b)))
        b[i] ^= 1 << int(rng.integers(8))
    return bytes(b), "flip"


def test_fuzz_reply_parser_and_command_parser() -> None:
    rng = np.random.default_rng(20240611)
    table = {i: AK80_9 for i in range(1, 15)} | {200: PRESETS["AK80-64"]}
    ids = np.array([i for i in range(256) if i not in table])
    keys = np.array(list(table))
    er = EMU_AK80_9
    counts = {"accepted": 0, "refused": 0}
    motors = rng.choice(keys, FUZZ_FRAMES).tolist()
    reply_vals = rng.uniform(-1.2, 1.2, (FUZZ_FRAMES, 3)).tolist()
    cmd_vals = (rng.uniform(-1.2, 1.2, (FUZZ_FRAMES, 5)) * (12.5, 50, 500, 5, 18)).tolist()
    temps = rng.integers(0, 256, FUZZ_FRAMES).tolist()
    for k in range(FUZZ_FRAMES):
        motor = motors[k]
        r = table[motor]
        p, v, t = reply_vals[k]
        frame = codec.pack_reply(
            motor,
            p * r.p_max_rad,
            v * r.v_max_radps,
            t * r.t_max_nm,
            r,
            temperature_c=temps[k] if k % 2 else None,
            error_code=k % 7,
        )
        data, what = (frame, "valid") if k % 5 == 0 else _mutate(frame, rng, ids)
        try:
            got = codec.parse_reply(data, table)
        except codec.FrameError:
            counts["refused"] += 1
            assert what != "valid"
        else:
            counts["accepted"] += 1
            assert what in ("valid", "flip", "random"), (what, data.hex())
            _reply_invariants(data, got, table)
        # the emulator's command parser gets commands and their mutations
        cp, cv, ckp, ckd, ct = cmd_vals[k]
        cmd = emu.encode_command(cp, cv, ckp, ckd, ct, er)
        data, what = (cmd, "valid") if k % 5 == 0 else _mutate(cmd, rng, ids)
        try:
            dec = emu.decode_command(data, er)
        except emu.CommandFrameError:
            assert what != "valid"
        else:
            assert len(data) == 8
            if dec.kind == "command":
                assert 0 <= dec.p_code <= 0xFFFD
                assert -er.p_max <= dec.p <= er.p_max and 0.0 <= dec.kp <= er.kp_max
                again = emu.encode_command(dec.p, dec.v, dec.kp, dec.kd, dec.t, er)
                assert dec.p_code == int.from_bytes(data[:2], "big")
                assert abs(int.from_bytes(again[:2], "big") - dec.p_code) <= 1
            else:
                assert data[:7] == b"\xff" * 7 and data[7] in (0xFC, 0xFD, 0xFE)
    assert counts["accepted"] > 10_000 and counts["refused"] > 10_000, counts


@settings(max_examples=2000, deadline=None)
@given(st.binary(min_size=0, max_size=12))
def test_any_bytes_give_a_reply_or_a_declared_error(data: bytes) -> None:
    table = {1: AK80_9, 2: AK80_9}
    try:
        got = codec.parse_reply(data, table)
    except codec.FrameError:
        return
    _reply_invariants(data, got, table)


@settings(max_examples=2000, deadline=None)
@given(st.binary(min_size=0, max_size=12))
def test_any_bytes_give_a_command_or_a_declared_error(data: bytes) -> None:
    with contextlib.suppress(codec.FrameError):
        codec.unpack_command(data, AK80_9)
    with contextlib.suppress(emu.CommandFrameError):
        emu.decode_command(data, EMU_AK80_9)


# ---------------------------------------------------------------------- config

CONFIG = """
[mitcan]
interface = "virtual"
channel = "bus0"
bitrate = 1000000
reply_timeout_ms = 5.0
retries = 1
reply_can_id = 0
model = "AK80-9"
kp = 40.0
kd = 0.8
[mitcan.options]
receive_own_messages = false
[[mitcan.actuators]]
joint = "J1"
can_id = 1
[[mitcan.actuators]]
joint = "J2"
can_id = 2
model = "AK80-64"
kp = 100.0
[mitcan.actuators.ranges]
t_max_nm = 100.0
"""


def _load(tmp_path: Path, text: str) -> MitCanConfig:
    path = tmp_path / "hw.toml"
    path.write_text(text)
    return load_mitcan_config(path)


def test_config_parses(tmp_path: Path) -> None:
    cfg = _load(tmp_path, CONFIG)
    assert cfg.joint_names == ("J1", "J2")
    assert [a.can_id for a in cfg.actuators] == [1, 2]
    assert cfg.actuators[0].ranges == AK80_9
    assert cfg.actuators[1].ranges.v_max_radps == 8.0  # the AK80-64 preset
    assert cfg.actuators[1].ranges.t_max_nm == 100.0  # overridden
    assert (cfg.actuators[1].kp, cfg.actuators[1].kd) == (100.0, 0.8)
    assert (cfg.reply_timeout_ms, cfg.retries, cfg.reply_can_id) == (5.0, 1, 0)
    assert cfg.options == (("receive_own_messages", False),)


@pytest.mark.parametrize(
    ("change", "key", "words"),
    [
        (('interface = "virtual"', 'interface = "bogus"'), "mitcan.interface", "unknown"),
        (("can_id = 2", "can_id = 1"), "mitcan.actuators[1].can_id", "duplicate CAN id"),
        (("can_id = 2", "can_id = 300"), "mitcan.actuators[1].can_id", "<= 255"),
        (("kp = 100.0", "kp = 600.0"), "mitcan.actuators[1].kp", "<= 500"),
        (('model = "AK80-64"', 'model = "AK99"'), "mitcan.actuators[1].model", "one of"),
        (("retries = 1", "retries = -1"), "mitcan.retries", ">= 0"),
        (("retries = 1", "retrys = 1"), "mitcan.retrys", "unknown key"),
        (('model = "AK80-9"\n', ""), "mitcan.actuators[0].ranges", "missing"),
    ],
)
def test_config_errors_name_the_key(
    tmp_path: Path, change: tuple[str, str], key: str, words: str
) -> None:
    with pytest.raises(ConfigError) as info:
        _load(tmp_path, CONFIG.replace(*change, 1))
    assert info.value.key == key
    assert words in str(info.value)
    assert str(tmp_path / "hw.toml") in str(info.value)


def test_config_dataclasses_validate() -> None:
    with pytest.raises(ValueError, match="p_max_rad"):
        MitRanges(0.0, 1, 1, 1, 1)
    with pytest.raises(ValueError, match="CAN id"):
        MitActuator("J1", 0, AK80_9, 1.0, 0.1)
    with pytest.raises(ValueError, match="duplicate CAN id 1"):
        MitCanConfig.for_joints("virtual", "x", {"J1": 1, "J2": 1})
    with pytest.raises(ValueError, match="duplicate"):
        MitCanConfig("virtual", "x", (MitActuator("J1", 1, AK80_9, 1, 0.1),) * 2)
    table = Table({"interface": "virtual", "channel": "x", "kp": 1.0, "kd": 0.1}, "<t>", "m")
    with pytest.raises(ConfigError, match="actuators"):
        parse_mitcan_config(table)
