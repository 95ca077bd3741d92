"""The link's binary messages (robot_runtime/transport/messages.py, docs/protocol.md).

Round trips are bit-exact for any valid value (NaN payloads included); decoding anything else
raises MessageError and nothing else: random bytes, well-formed headers over random bodies,
truncations, extensions, flipped header bits and bytes, and every invalid field value.
"""

from __future__ import annotations

import contextlib
import copy
import math
import re
import struct
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from robot_runtime.errors import MessageError
from robot_runtime.transport import messages as m
from robot_runtime.transport.keys import ROLES

N = 14  # the small humanoid's joints
NAN_WITH_PAYLOAD: float = struct.unpack("<d", b"\x01\x00\x00\x00\x00\x00\xf8\x7f")[0]
DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"

# ----------------------------------------------------------------------------- strategies

any_f64 = st.floats(width=64)  # NaN (any payload), infinities, subnormals, -0.0
finite_f64 = st.floats(width=64, allow_nan=False, allow_infinity=False)
u32 = st.integers(0, 2**32 - 1)
u8 = st.integers(0, 255)
joints = st.integers(0, 20) | st.sampled_from([0, 1, N, m.MAX_JOINTS])  # 64: 1 in 8


def _f64_arrays(n: int, elements: st.SearchStrategy[float] = any_f64) -> Any:
    return hnp.arrays(np.float64, n, elements=elements)


def _utf8_text(max_bytes: int) -> st.SearchStrategy[str]:
    """Text of at most ``max_bytes`` UTF-8 bytes (at most 300 characters: the longest texts
    have tests of their own)."""
    chars = min(max_bytes, 300)
    return st.text(max_size=chars).filter(lambda s: len(s.encode("utf-8")) <= max_bytes)


@st.composite
def truths(draw: st.DrawFn) -> m.Truth:
    return m.Truth(
        push_n=draw(_f64_arrays(3)),
        tip_x=draw(any_f64),
        tip_z=draw(any_f64),
        cop_x=draw(any_f64),
        cop_y=draw(any_f64),
        normal_force_n=draw(any_f64),
        cop_margin_m=draw(any_f64),
        trunk_tilt_deg=draw(any_f64),
        bar_internal_n=draw(any_f64),
        support=draw(u8),
        fell=draw(st.none() | _utf8_text(62)),
    )


@st.composite
def states(draw: st.DrawFn, truth: bool) -> m.State:
    n = draw(joints)
    return m.State(
        n,
        t=draw(any_f64),
        mode=draw(st.sampled_from(m.MODES)),
        lifecycle=draw(st.sampled_from(m.LIFECYCLES)),
        cmd_seq=draw(u32),
        cmd_stamp=draw(any_f64),
        force_n=draw(_f64_arrays(3)),
        torque_nm=draw(_f64_arrays(3)),
        raw_force_n=draw(_f64_arrays(3)),
        raw_torque_nm=draw(_f64_arrays(3)),
        wrench_stamp=draw(any_f64),
        position_rad=draw(_f64_arrays(n)),
        velocity_radps=draw(_f64_arrays(n)),
        effort_nm=draw(_f64_arrays(n)),
        temperature_c=draw(_f64_arrays(n)),
        sent_rad=draw(_f64_arrays(n)),
        error_flags=draw(hnp.arrays(np.uint32, n)),
        truth=draw(truths()) if truth else None,
    )


# -------------------------------------------------------------------------------- helpers


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _same_array(a: Any, b: Any, dtype: type = np.float64) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return bool(b.dtype == dtype and a.shape == b.shape and a.tobytes() == b.tobytes())


def _check_header(
    h: m.Header, schema: int, flags: int, count: int, seq: int, stamp: float, version: int = 1
) -> None:
    assert (h.schema, h.version, h.flags, h.count, h.seq) == (schema, version, flags, count, seq)
    assert _bits(h.stamp) == _bits(stamp)


def _set(buf: bytes, offset: int, fmt: str, *values: Any) -> bytes:
    out = bytearray(buf)
    struct.pack_into(fmt, out, offset, *values)
    return bytes(out)


def _rejects(decode: Callable[[bytes], object], buf: bytes, match: str | None = None) -> None:
    with pytest.raises(MessageError, match=match):
        decode(buf)


def _decode_or_reject(decode: Callable[[bytes], object], buf: bytes) -> None:
    """Decoding ``buf`` either works or raises MessageError (any other exception fails)."""
    with contextlib.suppress(MessageError):
        decode(buf)


def _sample_state(truth: bool) -> m.State:
    s = m.State.empty(N, truth=truth)
    s.t, s.mode, s.lifecycle, s.cmd_seq, s.cmd_stamp = 1.25, "active", "active", 9, 3.5
    s.position_rad = np.linspace(-1.0, 1.0, N)
    s.error_flags = np.arange(N, dtype=np.uint32)
    if s.truth is not None:
        s.truth.support, s.truth.fell = 3, "trunk tilt 31 deg"
    return s


#: (name, decoder of bytes, a valid message of it); the state and command decoders expect N.
DECODERS: list[tuple[str, Callable[[bytes], object], bytes]] = [
    ("state", lambda b: m.decode_state(b, N), m.encode_state(_sample_state(False), 1, 2.0)),
    ("state+truth", lambda b: m.decode_state(b, N), m.encode_state(_sample_state(True), 1, 2.0)),
    ("state v2", lambda b: m.decode_state(b, N), m.encode_state(_sample_state(False), 1, 2.0, 2)),
    (
        "state v2+truth",
        lambda b: m.decode_state(b, N),
        m.encode_state(_sample_state(True), 1, 2.0, 2),
    ),
    ("command", lambda b: m.decode_command(b, N), m.encode_command(m.Command(np.ones(N)), 1, 2)),
    ("telemetry", m.decode_telemetry, m.encode_telemetry(np.arange(5.0), 0xDEADBEEF, 1, 2.0)),
    ("health", m.decode_health, m.encode_health("brain", "hold", {"cycles": 3.0}, 1, 2.0)),
    ("ack", m.decode_ack, m.encode_ack(True, '{"mode": "active"}', 1, 2.0)),
    ("request", m.decode_request, m.encode_request('{"force": true}', 1, 2.0)),
]
IDS = [d[0] for d in DECODERS]
SCHEMA_OF = {
    "state": m.STATE,
    "state+truth": m.STATE,
    "state v2": m.STATE,
    "state v2+truth": m.STATE,
    "command": m.COMMAND,
    "telemetry": m.TELEMETRY,
    "health": m.HEALTH,
    "ack": m.ACK,
    "request": m.REQUEST,
}
#: Bytes before the body: header then each schema's fixed part (offsets of docs/protocol.md).
BODY = m.HEADER_SIZE
STATE_ARRAYS = BODY + 128
ACK_TEXT = BODY + 4


# ---------------------------------------------------------------------- sizes and layout


def test_documented_sizes() -> None:
    """The sizes docs/protocol.md and the module docstring state, from the structs."""
    assert m.HEADER.size == m.HEADER_SIZE == 20
    assert m._STATE_FIXED.size == 128
    assert m._STATE_PER_JOINT == 44
    assert m._TRUTH.size == 152
    assert m._COMMAND_FIXED.size == 16
    assert m._TELEMETRY_FIXED.size == 8
    assert m._ACK_FIXED.size == 4
    assert m.state_size(N, truth=True) == 916
    assert m.state_size(N, truth=False) == 764
    assert m._STATE2_FIXED.size == 80
    assert m._STATE2_PER_JOINT == 24
    assert m._TRUTH2.size == 46
    assert m.state_size(N, truth=True, version=2) == 482  # the link's, no fall text
    assert m.state_size(N, truth=False, version=2) == 436
    assert m.command_size(N) == 148
    for n in (0, 1, N, m.MAX_JOINTS):
        assert m.state_size(n, False) == 148 + 44 * n
        assert m.state_size(n, True) == 300 + 44 * n
        assert m.command_size(n) == 36 + 8 * n
        assert len(m.encode_state(m.State.empty(n), 0, 0.0)) == m.state_size(n, False)
        assert len(m.encode_state(m.State.empty(n, True), 0, 0.0)) == m.state_size(n, True)
        assert m.state_size(n, False, 2) == 100 + 24 * n
        assert m.state_size(n, True, 2, 17) == 146 + 24 * n + 17
        assert len(m.encode_state(m.State.empty(n), 0, 0.0, 2)) == m.state_size(n, False, 2)
        fallen = m.State.empty(n, True)
        assert fallen.truth is not None
        fallen.truth.fell = "trunk tilt 31 deg"  # 17 bytes
        assert len(m.encode_state(fallen, 0, 0.0, 2)) == m.state_size(n, True, 2, 17)
        assert len(m.encode_command(m.Command(np.zeros(n)), 0, 0.0)) == m.command_size(n)
    assert len(m.encode_telemetry(np.zeros(7), 0, 0, 0.0)) == 28 + 8 * 7
    assert len(m.encode_health("body", "active", {}, 0, 0.0)) == 24 + 8 * len(m.HEALTH_FIELDS)
    assert len(m.HEALTH_FIELDS) == 13
    assert len(m.encode_ack(True, "é")) == 24 + 2


def test_doc_size_table_matches_the_code() -> None:
    """Every row of the size table in docs/protocol.md matches the encoders."""
    text = DOC.read_text()
    rows = dict(re.findall(r"^\| (STATE[^|]*|COMMAND[^|]*) \|[^|]*\| (\d+) \|$", text, re.M))
    assert rows == {
        "STATE, 14 joints, with truth": str(m.state_size(N, True)),
        "STATE, 14 joints, no truth": str(m.state_size(N, False)),
        "STATE version 2, 14 joints, with truth, standing": str(m.state_size(N, True, 2)),
        "STATE version 2, 14 joints, no truth": str(m.state_size(N, False, 2)),
        "COMMAND, 14 joints": str(m.command_size(N)),
    }


def _hex_dump(buf: bytes) -> str:
    return "\n".join(
        f"{i:04x}  " + " ".join(f"{b:02x}" for b in buf[i : i + 16]) for i in range(0, len(buf), 16)
    )


def test_doc_hex_example_is_the_encoders_output() -> None:
    example = m.encode_command(
        m.Command(np.array([0.1, -0.25]), state_seq=41, state_stamp=12.5), seq=7, stamp=12.5015
    )
    assert _hex_dump(example) in DOC.read_text()


def test_header_fields_at_their_offsets() -> None:
    buf = m.encode_command(m.Command(np.array([0.5]), 3, 4.0), seq=0x01020304, stamp=-1.5)
    assert buf[0:2] == b"RR"
    assert (buf[2], buf[3]) == (m.COMMAND, 1)
    assert struct.unpack_from("<HHId", buf, 4) == (0, 1, 0x01020304, -1.5)
    assert struct.unpack_from("<IIdd", buf, 20) == (3, 0, 4.0, 0.5)
    h = m.peek_header(buf)
    assert (h.schema, h.count, h.seq, h.stamp) == (m.COMMAND, 1, 0x01020304, -1.5)


def test_seq_wraps_at_2_32() -> None:
    h, c = m.decode_command(m.encode_command(m.Command(np.zeros(1), 2**32 + 7), 2**32 + 5, 0), 1)
    assert (h.seq, c.state_seq) == (5, 7)
    assert m.decode_ack(m.encode_ack(True, "", seq=-1))[0].seq == 2**32 - 1


# ------------------------------------------------------------------------------ round trips


def _check_state(got: m.State, sent: m.State) -> None:
    assert (got.n, got.mode, got.lifecycle, got.cmd_seq) == (
        sent.n,
        sent.mode,
        sent.lifecycle,
        sent.cmd_seq,
    )
    for name in ("t", "cmd_stamp", "wrench_stamp"):
        assert _bits(getattr(got, name)) == _bits(getattr(sent, name)), name
    for name in ("force_n", "torque_nm", "raw_force_n", "raw_torque_nm", "position_rad"):
        assert _same_array(getattr(sent, name), getattr(got, name)), name
    for name in ("velocity_radps", "effort_nm", "temperature_c", "sent_rad"):
        assert _same_array(getattr(sent, name), getattr(got, name)), name
    assert _same_array(sent.error_flags, got.error_flags, np.uint32)
    if sent.truth is None:
        assert got.truth is None
        return
    assert got.truth is not None
    a, b = sent.truth, got.truth
    assert _same_array(a.push_n, b.push_n)
    for name in ("tip_x", "tip_z", "cop_x", "cop_y", "normal_force_n", "cop_margin_m"):
        assert _bits(getattr(a, name)) == _bits(getattr(b, name)), name
    for name in ("trunk_tilt_deg", "bar_internal_n"):
        assert _bits(getattr(a, name)) == _bits(getattr(b, name)), name
    assert (b.support, b.fell) == (a.support, a.fell)


@given(states(truth=False), u32, any_f64)
def test_state_round_trip(msg: m.State, seq: int, stamp: float) -> None:
    buf = m.encode_state(msg, seq, stamp)
    assert len(buf) == m.state_size(msg.n, False)
    h, got = m.decode_state(buf, msg.n)
    _check_header(h, m.STATE, 0, msg.n, seq, stamp)
    _check_state(got, msg)
    assert m.encode_state(got, seq, stamp) == buf


@given(states(truth=True), u32, any_f64)
def test_state_with_truth_round_trip(msg: m.State, seq: int, stamp: float) -> None:
    buf = m.encode_state(msg, seq, stamp)
    assert len(buf) == m.state_size(msg.n, True)
    h, got = m.decode_state(memoryview(buf), msg.n)  # zenoh hands over buffers, not bytes
    _check_header(h, m.STATE, m.FLAG_TRUTH, msg.n, seq, stamp)
    _check_state(got, msg)
    assert m.encode_state(got, seq, stamp) == buf


def _f32(a: Any) -> Any:
    """What version 2 carries of ``a``: each value rounded to f32, read back as f64."""
    with np.errstate(over="ignore"):
        return np.asarray(a, np.float64).astype(np.float32).astype(np.float64)


def _as_version2(sent: m.State) -> m.State:
    """``sent`` as version 2 delivers it: readings in f32, times untouched."""
    out = copy.deepcopy(sent)
    for name in ("force_n", "torque_nm", "raw_force_n", "raw_torque_nm", *m._STATE_ARRAYS[:5]):
        setattr(out, name, _f32(getattr(sent, name)))
    if out.truth is not None:
        tr = out.truth
        tr.push_n = _f32(tr.push_n)
        for name in _TRUTH_SCALARS:
            setattr(tr, name, float(_f32([getattr(tr, name)])[0]))
    return out


_TRUTH_SCALARS = (
    "tip_x", "tip_z", "cop_x", "cop_y", "normal_force_n", "cop_margin_m", "trunk_tilt_deg",
    "bar_internal_n",
)  # fmt: skip


@given(st.booleans().flatmap(states), u32, any_f64)
def test_state_version_2_round_trip(msg: m.State, seq: int, stamp: float) -> None:
    """Version 2 (the link's) carries readings in f32 and times in f64, exactly as that
    rounding gives them; re-encoding what it decoded gives the same bytes."""
    buf = m.encode_state(msg, seq, stamp, 2)
    fell = b"" if msg.truth is None else (msg.truth.fell or "").encode("utf-8")
    assert len(buf) == m.state_size(msg.n, msg.truth is not None, 2, len(fell))
    h, got = m.decode_state(memoryview(buf), msg.n)
    flags = 0 if msg.truth is None else m.FLAG_TRUTH
    _check_header(h, m.STATE, flags, msg.n, seq, stamp, version=2)
    _check_state(got, _as_version2(msg))
    assert m.encode_state(got, seq, stamp, 2) == buf


def test_state_version_2_keeps_what_the_brain_reads() -> None:
    """f32 is far finer than any joint encoder: at ±π a position is within 2.4e-7 rad; a
    reading beyond f32's range arrives as infinity, never as a wrong finite value."""
    s = _sample_state(True)
    s.position_rad = np.linspace(-math.pi, math.pi, N)
    s.velocity_radps[:] = 1e300
    _h, got = m.decode_state(m.encode_state(s, 0, 0.0, 2), N)
    assert np.max(np.abs(got.position_rad - s.position_rad)) < 2.4e-7
    assert np.isposinf(got.velocity_radps).all()
    assert got.t == s.t and got.truth is not None and got.truth.fell == "trunk tilt 31 deg"
    with pytest.raises(ValueError, match="version 3"):
        m.encode_state(s, 0, 0.0, 3)


def test_state_version_2_text_length_is_checked() -> None:
    s = m.State.empty(2, truth=True)
    buf = bytearray(m.encode_state(s, 0, 0.0, 2))
    assert buf[-1] == 255  # fell None: no text byte follows the length
    buf[-1] = 63
    _rejects(lambda b: m.decode_state(b, 2), bytes(buf) + b"a" * 63, "length 63")
    buf[-1] = 2
    _rejects(lambda b: m.decode_state(b, 2), bytes(buf) + b"\xff\xfe", "UTF-8")


def test_state_nan_readings_pass() -> None:
    """A value never read is NaN: a STATE of NaN positions (and everything else) decodes."""
    for truth in (False, True):
        _h, got = m.decode_state(m.encode_state(m.State.empty(N, truth), 0, 0.0), N)
        for a in (got.position_rad, got.velocity_radps, got.effort_nm, got.sent_rad):
            assert a.shape == (N,) and np.isnan(a).all()
        assert math.isnan(got.t) and math.isnan(got.cmd_stamp) and np.isnan(got.force_n).all()
        assert (got.truth is not None) == truth


def test_state_decode_copies_out_of_the_buffer() -> None:
    buf = bytearray(m.encode_state(_sample_state(True), 0, 0.0))
    _h, got = m.decode_state(buf, N)
    buf[STATE_ARRAYS : STATE_ARRAYS + 8] = struct.pack("<d", 99.0)
    assert got.position_rad[0] == -1.0 and got.position_rad.flags.writeable


@pytest.mark.parametrize("pad", range(4))
def test_state_fell_is_cut_at_a_character_boundary(pad: int) -> None:
    """A long ``fell`` is cut to at most 62 bytes without splitting a UTF-8 character."""
    s = m.State.empty(1, truth=True)
    assert s.truth is not None
    s.truth.fell = "x" * pad + "é€😀" * 20
    _h, got = m.decode_state(m.encode_state(s, 0, 0.0), 1)
    assert got.truth is not None and got.truth.fell is not None
    fell = got.truth.fell.encode("utf-8")
    assert 62 - 3 <= len(fell) <= 62 and s.truth.fell.startswith(got.truth.fell)


def test_state_fell_none_and_empty_differ() -> None:
    for fell in (None, ""):
        s = m.State.empty(0, truth=True)
        assert s.truth is not None
        s.truth.fell = fell
        _h, got = m.decode_state(m.encode_state(s, 0, 0.0), 0)
        assert got.truth is not None and got.truth.fell == fell


@given(joints.flatmap(lambda n: _f64_arrays(n, finite_f64)), u32, any_f64, u32, any_f64)
def test_command_round_trip(
    goal: m.FloatArray, state_seq: int, state_stamp: float, seq: int, stamp: float
) -> None:
    buf = m.encode_command(m.Command(goal, state_seq, state_stamp), seq, stamp)
    assert len(buf) == m.command_size(len(goal))
    h, got = m.decode_command(buf, len(goal))
    _check_header(h, m.COMMAND, 0, len(goal), seq, stamp)
    assert _same_array(goal, got.goal_rad)
    assert got.state_seq == state_seq and _bits(got.state_stamp) == _bits(state_stamp)


@given(st.integers(0, 64).flatmap(_f64_arrays), u32, u32, any_f64)
def test_telemetry_round_trip(values: Any, crc: int, seq: int, stamp: float) -> None:
    buf = m.encode_telemetry(values, crc, seq, stamp)
    h, got_crc, got = m.decode_telemetry(buf, crc)
    _check_header(h, m.TELEMETRY, 0, len(values), seq, stamp)
    assert got_crc == crc and _same_array(values, got)
    assert m.decode_telemetry(buf)[1] == crc  # no expected CRC: not checked


def test_telemetry_largest_and_column_crc() -> None:
    values = np.arange(float(m.MAX_VALUES))
    _h, _crc, got = m.decode_telemetry(m.encode_telemetry(values, 1, 0, 0.0))
    assert _same_array(values, got)
    with pytest.raises(ValueError, match="at most"):
        m.encode_telemetry(np.zeros(m.MAX_VALUES + 1), 1, 0, 0.0)
    cols = ("t", "phase", "tick_us")
    assert m.columns_crc(cols) == zlib.crc32(b"t,phase,tick_us")
    assert m.columns_crc(cols) != m.columns_crc(("t", "tick_us", "phase"))
    buf = m.encode_telemetry(np.zeros(3), m.columns_crc(cols), 0, 0.0)
    _rejects(lambda b: m.decode_telemetry(b, m.columns_crc(cols[::-1])), buf, "columns")


@given(
    st.sampled_from(ROLES),
    st.sampled_from(m.MODES),
    st.dictionaries(st.sampled_from(m.HEALTH_FIELDS), any_f64),
    u32,
    any_f64,
)
def test_health_round_trip(
    role: str, mode: str, values: dict[str, float], seq: int, stamp: float
) -> None:
    h, got_role, got_mode, got = m.decode_health(m.encode_health(role, mode, values, seq, stamp))
    _check_header(h, m.HEALTH, 0, len(m.HEALTH_FIELDS), seq, stamp)
    assert (got_role, got_mode) == (role, mode)
    assert list(got) == list(m.HEALTH_FIELDS)
    for name in m.HEALTH_FIELDS:
        if name in values:
            assert _bits(got[name]) == _bits(values[name]), name
        else:
            assert math.isnan(got[name]), name  # missing: NaN, never zero


@given(st.booleans(), _utf8_text(m.MAX_TEXT), u32, any_f64)
def test_ack_round_trip(ok: bool, text: str, seq: int, stamp: float) -> None:
    h, got_ok, got = m.decode_ack(m.encode_ack(ok, text, seq, stamp))
    _check_header(h, m.ACK, 0, len(text.encode("utf-8")), seq, stamp)
    assert (got_ok, got) == (ok, text)


@given(_utf8_text(m.MAX_TEXT), u32, any_f64)
def test_request_round_trip(text: str, seq: int, stamp: float) -> None:
    h, got = m.decode_request(m.encode_request(text, seq, stamp))
    _check_header(h, m.REQUEST, 0, len(text.encode("utf-8")), seq, stamp, m.REQUEST_VERSION)
    assert got == text


def test_request_carries_its_deadline_and_version_1_still_reads() -> None:
    buf = m.encode_request('{"samples": 3}', 7, 1.5, deadline_s=123.25, ttl_ms=300.0)
    req = m.decode_call(buf)
    assert req.header.version == 2 and req.text == '{"samples": 3}'
    assert (req.deadline_s, req.ttl_ms) == (123.25, 300.0)
    # late past either: the body's deadline, or its receipt plus the budget
    assert req.late_by_s(123.0, 122.9) < 0.0
    assert req.late_by_s(123.5, 123.4) == pytest.approx(0.25)
    assert req.late_by_s(123.0, 122.0) == pytest.approx(0.7)
    none = m.decode_call(m.encode_request("", 1, 0.0))
    assert math.isnan(none.deadline_s) and math.isnan(none.ttl_ms)
    assert math.isnan(none.late_by_s(1e9, 0.0))  # never late
    # an older caller's version 1 REQUEST: no deadline, never late
    v1 = bytearray(m.HEADER_SIZE + 4 + 2)
    m.HEADER.pack_into(v1, 0, m.MAGIC, m.REQUEST, 1, 0, 2, 3, 0.5)
    v1[m.HEADER_SIZE] = 1
    v1[m.HEADER_SIZE + 4 :] = b"{}"
    old = m.decode_call(bytes(v1))
    assert old.header.version == 1 and old.text == "{}" and math.isnan(old.deadline_s)


@pytest.mark.parametrize(
    ("deadline_s", "ttl_ms", "field"),
    [
        (math.inf, math.nan, "deadline_s"),
        (-math.inf, math.nan, "deadline_s"),
        (math.nan, 0.0, "ttl_ms"),
        (math.nan, -5.0, "ttl_ms"),
        (math.nan, math.inf, "ttl_ms"),
        (math.nan, 1e9, "ttl_ms"),
    ],
)
def test_a_bad_deadline_is_one_clear_error(deadline_s: float, ttl_ms: float, field: str) -> None:
    with pytest.raises(MessageError, match=field):
        m.encode_request("", deadline_s=deadline_s, ttl_ms=ttl_ms)
    good = bytearray(m.encode_request(""))
    struct.pack_into("<dd", good, m.HEADER_SIZE + 4, deadline_s, ttl_ms)
    with pytest.raises(MessageError, match=field):
        m.decode_call(bytes(good))


def test_text_of_exactly_max_text_bytes_is_kept() -> None:
    text = "a" * (m.MAX_TEXT - 2) + "é"
    assert m.decode_ack(m.encode_ack(False, text))[1:] == (False, text)


@pytest.mark.parametrize("pad", range(4))
@pytest.mark.parametrize("encode", [m.encode_ack, m.encode_request], ids=["ack", "request"])
def test_long_text_is_cut_at_a_character_boundary(encode: Any, pad: int) -> None:
    """Text over MAX_TEXT bytes is cut (never inside a UTF-8 character) and ends in '...'."""
    text = "x" * pad + "é€😀" * 1000
    buf = encode(True, text) if encode is m.encode_ack else encode(text)
    got = m.decode_ack(buf)[2] if encode is m.encode_ack else m.decode_request(buf)[1]
    assert got.endswith("...") and text.startswith(got[:-3])
    assert m.MAX_TEXT - 6 <= len(got.encode("utf-8")) <= m.MAX_TEXT


def test_encoders_refuse_what_no_receiver_could_decode() -> None:
    with pytest.raises(ValueError, match="at most"):
        m.encode_state(m.State.empty(m.MAX_JOINTS + 1), 0, 0.0)
    with pytest.raises(ValueError, match="at most"):
        m.encode_command(m.Command(np.zeros(m.MAX_JOINTS + 1)), 0, 0.0)
    for name in ("position_rad", "sent_rad", "error_flags"):
        s = m.State.empty(N)
        setattr(s, name, np.zeros(1))  # would broadcast over every joint
        with pytest.raises(ValueError, match=name):
            m.encode_state(s, 0, 0.0)


# ------------------------------------------------------------------------------- rejection


@settings(max_examples=300)
@given(st.binary(max_size=1100))
def test_random_bytes_raise_only_message_error(data: bytes) -> None:
    for _name, decode, _valid in DECODERS:
        _decode_or_reject(decode, data)
    _decode_or_reject(m.peek_header, data)


@st.composite
def headed_bodies(draw: st.DrawFn) -> bytes:
    """A well-formed header (any schema, flags and count near the valid ones) over a random
    body of about the right size: reaches the body's checks."""
    _name, _decode, valid = draw(st.sampled_from(DECODERS))
    h = m.peek_header(valid)
    schema = draw(st.sampled_from(list(m.SCHEMA_NAMES)) | st.just(h.schema))
    flags = draw(st.sampled_from([0, m.FLAG_TRUTH, h.flags]) | st.integers(0, 0xFFFF))
    count = draw(st.sampled_from([h.count, N, 0, m.MAX_JOINTS + 1]) | st.integers(0, 0xFFFF))
    header = m.HEADER.pack(m.MAGIC, schema, m.VERSION, flags, count, 0, 0.0)
    body_size = len(valid) - m.HEADER_SIZE + draw(st.integers(-2, 2) | st.just(0))
    return header + draw(st.binary(min_size=max(body_size, 0), max_size=max(body_size, 0)))


@settings(max_examples=400)
@given(headed_bodies())
def test_headed_random_bodies_raise_only_message_error(data: bytes) -> None:
    for _name, decode, _valid in DECODERS:
        _decode_or_reject(decode, data)


@pytest.mark.parametrize(("name", "decode", "valid"), DECODERS, ids=IDS)
def test_valid_samples_decode(name: str, decode: Callable[[bytes], object], valid: bytes) -> None:
    decode(valid)
    assert m.peek_header(valid).schema == SCHEMA_OF[name]


@pytest.mark.parametrize(("name", "decode", "valid"), DECODERS, ids=IDS)
def test_every_truncation_and_extension_is_rejected(
    name: str, decode: Callable[[bytes], object], valid: bytes
) -> None:
    for length in range(len(valid)):
        _rejects(decode, valid[:length])
    for extra in (b"\x00", b"\xff"):
        _rejects(decode, valid + extra)


@pytest.mark.parametrize(("name", "decode", "valid"), DECODERS, ids=IDS)
def test_flipped_header_bytes(name: str, decode: Callable[[bytes], object], valid: bytes) -> None:
    """A flipped bit or byte in magic, schema, version, flags or count is always rejected; in
    seq or stamp it decodes with that header field changed (they are not checked)."""
    for i in range(8):
        for mask in [0xFF] + [1 << b for b in range(8)]:
            flipped = bytearray(valid)
            flipped[i] ^= mask
            _rejects(decode, bytes(flipped))
    for i in range(8, m.HEADER_SIZE):
        flipped = bytearray(valid)
        flipped[i] ^= 0xFF
        decode(bytes(flipped))
        h = m.peek_header(bytes(flipped))
        assert (h.seq, _bits(h.stamp)) != (1, _bits(2.0))


@pytest.mark.parametrize(("name", "decode", "valid"), DECODERS, ids=IDS)
def test_wrong_magic_version_and_schema(
    name: str, decode: Callable[[bytes], object], valid: bytes
) -> None:
    for magic in (b"RS", b"rr", b"\x00\x00", b"\xff\xff"):
        _rejects(decode, magic + valid[2:], "magic")
        _rejects(m.peek_header, magic + valid[2:], "magic")
    read = {"request": (1, m.REQUEST_VERSION)}.get(name, (1,))
    if SCHEMA_OF[name] == m.STATE:
        read = m.STATE_VERSIONS
        # the other version's number on this body: its size no longer agrees
        relabelled = 1 if m.peek_header(valid).version == 2 else 2
        _rejects(decode, _set(valid, 3, "B", relabelled), "bytes, expected")
    for version in (0, 2, 3, 255):
        if version not in read:
            _rejects(decode, _set(valid, 3, "B", version), "version")
    for schema in [0, 7, 255, *m.SCHEMA_NAMES]:
        if schema != SCHEMA_OF[name]:
            _rejects(decode, _set(valid, 2, "B", schema), "expected")
    for other, other_decode, other_valid in DECODERS:  # each message to every other decoder
        if SCHEMA_OF[other] != SCHEMA_OF[name]:
            _rejects(decode, other_valid)
            _rejects(other_decode, valid)


@pytest.mark.parametrize(("name", "decode", "valid"), DECODERS, ids=IDS)
def test_unknown_flags(name: str, decode: Callable[[bytes], object], valid: bytes) -> None:
    known = m.FLAG_TRUTH if SCHEMA_OF[name] == m.STATE else 0
    own = m.peek_header(valid).flags
    for bit in range(16):
        if (1 << bit) & known:
            continue
        _rejects(decode, _set(valid, 4, "<H", own | (1 << bit)), "flags")
    _rejects(decode, _set(valid, 4, "<H", 0xFFFF))


def _of(decode: Callable[[bytes, int], object], n: int) -> Callable[[bytes], object]:
    return lambda b: decode(b, n)


def _state_size_no_truth(n: int) -> int:
    return m.state_size(n, False)


def _state2_size_no_truth(n: int) -> int:
    return m.state_size(n, False, 2)


@pytest.mark.parametrize(
    ("encoded", "decode", "size"),
    [
        (m.encode_state(m.State.empty(N), 0, 0.0), m.decode_state, _state_size_no_truth),
        (m.encode_state(m.State.empty(N), 0, 0.0, 2), m.decode_state, _state2_size_no_truth),
        (m.encode_command(m.Command(np.zeros(N)), 0, 0.0), m.decode_command, m.command_size),
    ],
    ids=["state", "state v2", "command"],
)
def test_wrong_and_oversized_joint_count(
    encoded: bytes, decode: Callable[[bytes, int], object], size: Callable[[int], int]
) -> None:
    for n in (0, N - 1, N + 1, m.MAX_JOINTS):
        _rejects(_of(decode, n), encoded, "joints")
    for count in (0, N - 1, N + 1, m.MAX_JOINTS + 1, 0xFFFF):
        # a count that agrees with the size but not with the robot
        resized = _set(encoded, 6, "<H", count)[: m.HEADER_SIZE]
        resized += bytes(size(count) - m.HEADER_SIZE)
        _rejects(_of(decode, N), resized, "joints")
        # even a receiver of that many joints refuses more than MAX_JOINTS
        if count > m.MAX_JOINTS:
            _rejects(_of(decode, count), resized, "at most")


def test_oversized_value_and_text_counts() -> None:
    tel = m.HEADER.pack(m.MAGIC, m.TELEMETRY, 1, 0, m.MAX_VALUES + 1, 0, 0.0)
    _rejects(m.decode_telemetry, tel + bytes(8 + 8 * (m.MAX_VALUES + 1)), "at most")
    for schema, decode in ((m.ACK, m.decode_ack), (m.REQUEST, m.decode_request)):
        head = m.HEADER.pack(m.MAGIC, schema, 1, 0, m.MAX_TEXT + 1, 0, 0.0)
        _rejects(decode, head + b"\x01\x00\x00\x00" + b"a" * (m.MAX_TEXT + 1), "at most")
        head = m.HEADER.pack(m.MAGIC, schema, 1, 0, 0xFFFF, 0, 0.0)
        _rejects(decode, head + b"\x01\x00\x00\x00" + b"a" * 0xFFFF, "at most")
    health = m.encode_health("body", "active", {}, 0, 0.0)
    for count in (0, len(m.HEALTH_FIELDS) - 1, len(m.HEALTH_FIELDS) + 1):
        resized = _set(health, 6, "<H", count)[:24] + bytes(8 * count)
        _rejects(m.decode_health, resized, "values")


@given(
    _f64_arrays(N, finite_f64),
    st.integers(0, N - 1),
    st.sampled_from([math.nan, -math.nan, math.inf, -math.inf, NAN_WITH_PAYLOAD]),
)
def test_non_finite_command_goals_are_rejected(goal: Any, index: int, bad: float) -> None:
    goal[index] = bad
    _rejects(lambda b: m.decode_command(b, N), m.encode_command(m.Command(goal), 0, 0.0), "finite")


def test_command_with_non_finite_stamps_is_not_rejected() -> None:
    """Only the goals are applied; NaN state_stamp means "answers no state"."""
    _h, c = m.decode_command(m.encode_command(m.Command(np.zeros(2)), 0, math.nan), 2)
    assert math.isnan(c.state_stamp)


@pytest.mark.parametrize(
    "body", [b"\xff", b"\xc3", b"a\xc3(", b"\xed\xa0\x80", b"\xf8\x88\x80\x80"]
)
def test_invalid_utf8_text_is_rejected(body: bytes) -> None:
    for schema, decode in ((m.ACK, m.decode_ack), (m.REQUEST, m.decode_request)):
        head = m.HEADER.pack(m.MAGIC, schema, 1, 0, len(body), 0, 0.0)
        _rejects(decode, head + b"\x01\x00\x00\x00" + body, "UTF-8")
    truth_text = m.state_size(1, True) - 62  # the 62 text bytes end the message
    valid = m.encode_state(m.State.empty(1, True), 0, 0.0)
    bad = _set(valid, truth_text - 1, f"<B{len(body)}s", len(body), body)
    _rejects(lambda b: m.decode_state(b, 1), bad, "UTF-8")


def test_truth_text_length_codes() -> None:
    valid = m.encode_state(m.State.empty(1, True), 0, 0.0)
    at = m.state_size(1, True) - 63  # the length byte
    assert valid[at] == 255  # None
    for length in (63, 100, 254):
        _rejects(lambda b: m.decode_state(b, 1), _set(valid, at, "B", length), "62")
    _h, s = m.decode_state(_set(valid, at, "B", 0), 1)
    assert s.truth is not None and s.truth.fell == ""


def test_unknown_codes_are_rejected() -> None:
    state = m.encode_state(m.State.empty(N), 0, 0.0)
    for mode in range(len(m.MODES), 256):
        _rejects(lambda b: m.decode_state(b, N), _set(state, BODY + 8, "B", mode), "mode")
    for lifecycle in range(len(m.LIFECYCLES), 256):
        _rejects(lambda b: m.decode_state(b, N), _set(state, BODY + 9, "B", lifecycle), "lifecycle")
    health = m.encode_health("body", "active", {}, 0, 0.0)
    for role in range(len(ROLES), 256):
        _rejects(m.decode_health, _set(health, BODY, "B", role), "role")
    for mode in range(len(m.MODES), 256):
        _rejects(m.decode_health, _set(health, BODY + 1, "B", mode), "mode")
    ack = m.encode_ack(True, "x")
    for ok in range(2, 256):
        _rejects(m.decode_ack, _set(ack, BODY, "B", ok), "ok")
        _rejects(m.decode_request, _set(m.encode_request("x"), BODY, "B", ok), "ok")
    # every known code decodes to its name
    for code, mode_name in enumerate(m.MODES):
        assert m.decode_state(_set(state, BODY + 8, "B", code), N)[1].mode == mode_name
        assert m.decode_health(_set(health, BODY + 1, "B", code))[2] == mode_name
    for code, lifecycle_name in enumerate(m.LIFECYCLES):
        got = m.decode_state(_set(state, BODY + 9, "B", code), N)[1]
        assert got.lifecycle == lifecycle_name
    for code, role_name in enumerate(ROLES):
        assert m.decode_health(_set(health, BODY, "B", code))[1] == role_name


def test_reserved_fields_are_written_zero_and_ignored() -> None:
    state = m.encode_state(_sample_state(False), 0, 0.0)
    assert state[BODY + 10 : BODY + 12] == b"\x00\x00"
    assert m.decode_state(_set(state, BODY + 10, "<H", 0xBEEF), N)[1].mode == "active"
    cmd = m.encode_command(m.Command(np.zeros(1), 5, 1.0), 0, 0.0)
    assert cmd[BODY + 4 : BODY + 8] == bytes(4)
    assert m.decode_command(_set(cmd, BODY + 4, "<I", 1), 1)[1].state_seq == 5
    tel = m.encode_telemetry(np.zeros(1), 5, 0, 0.0)
    assert tel[BODY + 4 : BODY + 8] == bytes(4)
    for buf in (m.encode_ack(True, ""), m.encode_health("body", "active", {}, 0, 0.0)):
        assert buf[ACK_TEXT - 2 : ACK_TEXT] == b"\x00\x00"
