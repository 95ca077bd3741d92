"""MitCanBus against the independent MIT CAN emulator: the HAL contract over python-can's
``virtual`` interface, slcan over a pty (in this process and across two processes), bad input
and every injected fault ending in a named error or a defined degraded state."""

from __future__ import annotations

import contextlib
import copy
import itertools
import math
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import ClassVar

import mujoco
import numpy as np
import pytest

from calib.model import CalibrationError, JointCalibration
from drivers.mitcan import MitCanBus, MitCanConfig, codec
from drivers.mitcan.config import PRESETS
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.errors import CommunicationError, DeviceFaultError
from robot_runtime.hal import Lifecycle, ServoBus
from sim_backend.emulators.mitcan import MitCanEmulator
from sim_backend.emulators.slcan import BELL, OK, SlcanEndpoint, parse_frame_line
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld
from tests.hal_contract import FloatArray, ServoBusContract, state

LSB = codec.position_lsb_rad(PRESETS["AK80-9"])
_channels = itertools.count()


@pytest.fixture(scope="module")
def small14() -> RobotDescription:
    return load_description("small14")


@pytest.fixture(scope="module")
def small14_model(small14: RobotDescription) -> mujoco.MjModel:
    return build_model(small14)


def _world(model: mujoco.MjModel) -> SimWorld:
    # The sim servos switch torque by zeroing the model's gains: each test its own copy.
    return SimWorld(copy.deepcopy(model), keyframe="home")


def _channel() -> str:
    return f"mitcan-test-{next(_channels)}"


def _ids(d: RobotDescription) -> dict[str, int]:
    return {j.name: j.servo_id for j in d.joints if j.servo_id is not None}


#: Reply timeout of the tests: the machine is shared, and a thread may wait a few ms for the
#: GIL; real adapters answer in well under a millisecond (the default is 10 ms).
TIMEOUT_MS = 50.0


def _config(d: RobotDescription, interface: str, channel: str, **kw: object) -> MitCanConfig:
    kw.setdefault("reply_timeout_ms", TIMEOUT_MS)
    return MitCanConfig.for_joints(interface, channel, _ids(d), **kw)  # type: ignore[arg-type]


class Rig:
    """An emulator on a fresh virtual channel and a bus talking to it."""

    def __init__(
        self,
        model: mujoco.MjModel,
        d: RobotDescription,
        *,
        reply_dlc: int = 8,
        seed: int = 1,
        mounting: dict[str, tuple[int, float]] | None = None,
        calibration: list[JointCalibration] | None = None,
        **config: object,
    ) -> None:
        self.channel = _channel()
        self.world = _world(model)
        self.emu = MitCanEmulator(
            self.world,
            d,
            channel=self.channel,
            reply_dlc=reply_dlc,
            rng=np.random.default_rng(seed),
            mounting=mounting,
        ).start()
        self.bus = MitCanBus(_config(d, "virtual", self.channel, **config), calibration=calibration)

    def close(self) -> None:
        try:
            self.bus.close()
        finally:
            self.emu.stop()
            if self.emu.thread_error is not None:
                raise self.emu.thread_error


@pytest.fixture
def rig(small14_model: mujoco.MjModel, small14: RobotDescription) -> Iterator[Rig]:
    r = Rig(small14_model, small14)
    yield r
    r.close()


# ---------------------------------------------------------------------- the HAL contract


class TestMitCanBusContract(ServoBusContract):
    unreadable_fields: ClassVar[tuple[str, ...]] = ("voltage_v",)
    position_tolerance_rad: ClassVar[float] = 0.01
    goal_resolution_rad: ClassVar[float] = 1.01 * LSB  # 16-bit position, truncated

    _rigs: ClassVar[dict[int, Rig]] = {}

    @pytest.fixture
    def bus(self, small14_model: mujoco.MjModel, small14: RobotDescription) -> Iterator[ServoBus]:
        r = Rig(small14_model, small14)
        self._rigs[id(r.bus)] = r
        yield r.bus
        del self._rigs[id(r.bus)]
        r.close()

    def settle(self, bus: ServoBus) -> None:
        self._rigs[id(bus)].emu.step(20)

    def break_next_read(self, bus: ServoBus) -> None:
        r = self._rigs[id(bus)]
        bus.read()  # consume the replies of the last transaction: the next read polls
        r.emu.drop_next_replies(len(bus.joint_names) * (1 + r.bus.config.retries))

    def observed_goal(self, bus: ServoBus) -> FloatArray | None:
        return self._rigs[id(bus)].emu.received_goals_rad(bus.joint_names)


# ---------------------------------------------------------------------- behaviour


def test_activate_enters_motor_mode_holding_the_measured_position(rig: Rig) -> None:
    rig.bus.configure()
    assert not any(rig.emu.motor_mode(j) for j in rig.emu.joint_names)
    measured = rig.bus.read().position_rad.copy()
    rig.bus.activate()
    assert all(rig.emu.motor_mode(j) for j in rig.emu.joint_names)
    # the first command is the measured position itself: not even one LSB of jump
    np.testing.assert_array_equal(rig.emu.received_goals_rad(), measured)
    cmd = rig.emu.last_command("J3")
    assert cmd is not None
    assert cmd.kp == pytest.approx(40.0, abs=0.2)
    assert cmd.kd == pytest.approx(0.8, abs=0.01)
    rig.bus.deactivate()
    assert not any(rig.emu.motor_mode(j) for j in rig.emu.joint_names)


def test_readings_follow_the_simulated_joints(rig: Rig) -> None:
    rig.bus.configure()
    rig.bus.activate()
    goal = rig.bus.read().position_rad.copy()
    goal[2] += 0.2  # bend the left knee
    for _ in range(150):
        rig.bus.write(goal)
        rig.emu.step(2)
    s = rig.bus.read()
    with rig.emu.lock:
        qpos = np.array([rig.world.data.joint(j).qpos[0] for j in rig.bus.joint_names])
    # MIT replies report the state before the frame: at most one step of physics behind
    np.testing.assert_allclose(s.position_rad, qpos, atol=0.01)
    assert s.position_rad[2] == pytest.approx(goal[2], abs=0.02)
    assert np.all(s.temperature_c >= 20.0)
    assert np.all(np.isnan(s.voltage_v))
    assert np.all(s.error_flags == 0)
    np.testing.assert_allclose(s.load_ratio, np.abs(s.effort_nm) / 18.0)


def test_read_polls_when_the_replies_are_consumed(rig: Rig) -> None:
    rig.bus.configure()
    sent = rig.bus.stats.frames_sent
    rig.bus.read()  # the replies of configure(): no traffic
    assert rig.bus.stats.frames_sent == sent
    rig.bus.read()  # consumed: a poll
    assert rig.bus.stats.frames_sent == sent + 14


def test_write_clamps_to_the_calibration_range_and_returns_it(
    small14_model: mujoco.MjModel, small14: RobotDescription
) -> None:
    cal = [
        JointCalibration(
            j.name, "can0", j.servo_id or 0, "AK80-9", 1, 0.0, j.lower_rad, j.upper_rad
        )
        for j in small14.joints
    ]
    cal[1] = JointCalibration("J2", "can0", 2, "AK80-9", -1, 0.3, -1.8, 0.8)
    r = Rig(small14_model, small14, mounting={"J2": (-1, 0.3)}, calibration=cal)
    try:
        r.bus.configure()
        s = r.bus.read()
        with r.emu.lock:
            q2 = float(r.world.data.joint("J2").qpos[0])
        assert s.position_rad[1] == pytest.approx(q2, abs=2 * LSB)  # through both mountings
        r.bus.activate()
        goal = s.position_rad.copy()
        goal[1] = 5.0  # beyond J2's upper limit 0.8
        sent = r.bus.write(goal)
        assert sent[1] == pytest.approx(0.8, abs=2 * LSB)
        np.testing.assert_allclose(r.emu.received_goals_rad(), sent, atol=1e-9)
    finally:
        r.close()
    with pytest.raises(CalibrationError, match="J2"):
        MitCanBus(r.bus.config, calibration=cal[:1])
    bad = [*cal[:1], JointCalibration("J2", "can0", 9, "AK80-9", 1, 0.0, -1, 1), *cal[2:]]
    with pytest.raises(CalibrationError, match="CAN id 2"):
        MitCanBus(r.bus.config, calibration=bad)


def test_six_byte_replies_have_no_temperature(
    small14_model: mujoco.MjModel, small14: RobotDescription
) -> None:
    r = Rig(small14_model, small14, reply_dlc=6)
    try:
        r.bus.configure()
        s = r.bus.read()
        assert np.all(np.isnan(s.temperature_c))
        assert np.all(np.isfinite(s.position_rad))
        assert np.all(s.error_flags == 0)
    finally:
        r.close()


def test_set_zero(rig: Rig) -> None:
    rig.bus.configure()
    assert abs(rig.bus.read().position_rad[2]) > 0.1  # the knee is bent in "home"
    rig.bus.set_zero()
    rig.bus.read()
    np.testing.assert_allclose(rig.bus.read().position_rad, 0.0, atol=2 * LSB)


# ---------------------------------------------------------------------- bad input


def test_unknown_interface_gives_one_clear_message(small14: RobotDescription) -> None:
    bus = MitCanBus(_config(small14, "bogus", "x"))
    with pytest.raises(CommunicationError) as info:
        bus.configure()
    text = str(info.value)
    assert "\n" not in text
    assert "unknown CAN interface 'bogus'" in text and "virtual" in text and "slcan" in text
    assert state(bus) is Lifecycle.FAULT
    bus.close()


@pytest.mark.parametrize(
    ("interface", "channel"), [("slcan", "/dev/no-such-adapter"), ("socketcan", "can9")]
)
def test_unknown_channel_gives_one_clear_message(
    small14: RobotDescription, interface: str, channel: str
) -> None:
    bus = MitCanBus(_config(small14, interface, channel, options=(("sleep_after_open", 0),)))
    with pytest.raises(CommunicationError) as info:
        bus.configure()
    text = str(info.value)
    assert "\n" not in text
    assert f"cannot open channel {channel!r} of CAN interface {interface!r}" in text
    bus.close()


def test_silent_channel_names_every_actuator(small14: RobotDescription) -> None:
    bus = MitCanBus(_config(small14, "virtual", _channel(), reply_timeout_ms=2.0))
    t0 = time.monotonic()
    with pytest.raises(CommunicationError, match="no reply from any of the 14 actuators"):
        bus.configure()
    assert time.monotonic() - t0 < 1.0
    bus.close()


# ---------------------------------------------------------------------- faults


def test_missing_actuator_is_named_by_joint(rig: Rig) -> None:
    rig.emu.set_missing("J5")
    with pytest.raises(CommunicationError) as info:
        rig.bus.configure()
    assert "CAN id 0x05 (joint J5)" in str(info.value)
    assert "J4" not in str(info.value)
    assert rig.bus.fault_reason == str(info.value)
    rig.emu.set_missing("J5", False)
    rig.bus.recover()
    assert state(rig.bus) is Lifecycle.INACTIVE


def test_actuator_lost_while_active(rig: Rig) -> None:
    rig.bus.configure()
    rig.bus.activate()
    goal = rig.bus.read().position_rad.copy()
    rig.emu.set_missing("J11")
    with pytest.raises(CommunicationError, match=r"0x0B \(joint J11\) within 50 ms \(3 tries\)"):
        rig.bus.write(goal)
    assert state(rig.bus) is Lifecycle.FAULT
    with pytest.raises(CommunicationError, match="J11"):
        rig.bus.deactivate()  # J11 cannot confirm its torque-off: said so
    assert not rig.emu.motor_mode("J1")  # every other actuator left motor mode
    assert rig.emu.motor_mode("J11")
    rig.emu.set_missing("J11", False)
    rig.bus.deactivate()
    assert not rig.emu.motor_mode("J11")
    rig.bus.recover()
    assert state(rig.bus) is Lifecycle.INACTIVE


def test_close_says_when_torque_off_is_not_confirmed(rig: Rig) -> None:
    rig.bus.configure()
    rig.bus.activate()
    rig.emu.set_missing("J11")
    with pytest.raises(CommunicationError, match=r"torque-off was not confirmed.*J11"):
        rig.bus.close()
    assert state(rig.bus) is Lifecycle.UNCONFIGURED
    assert not rig.emu.motor_mode("J1")


def test_corrupted_replies_are_discarded_and_retried(
    small14_model: mujoco.MjModel, small14: RobotDescription
) -> None:
    rig = Rig(small14_model, small14, retries=4, reply_timeout_ms=30.0)
    rig.emu.set_fault_rates(corrupt=0.1)  # seeded: the same frames are corrupted every run
    rig.bus.configure()
    rig.bus.activate()
    goal = rig.bus.read().position_rad.copy()
    for _ in range(25):
        sent = rig.bus.write(goal)
        np.testing.assert_allclose(sent, goal, atol=LSB)
        s = rig.bus.read()
        np.testing.assert_allclose(s.position_rad, goal, atol=0.01)  # never a wrong value
        assert np.all(s.error_flags == 0)
    assert rig.emu.stats.corrupted > 20
    assert rig.bus.stats.corrupted == rig.emu.stats.corrupted
    assert rig.bus.stats.retries > 0
    assert state(rig.bus) is Lifecycle.ACTIVE
    rig.emu.set_fault_rates()
    rig.close()


def test_dropped_and_late_replies_are_retried(rig: Rig) -> None:
    rig.emu.set_fault_rates(drop=0.03, late=0.03, late_s=0.06)  # late: after the timeout
    rig.bus.configure()
    rig.bus.activate()
    goal = rig.bus.read().position_rad.copy()
    for _ in range(15):
        rig.bus.write(goal)
    assert rig.bus.stats.retries > 0
    assert rig.emu.stats.late > 0 and rig.emu.stats.dropped > 0
    assert state(rig.bus) is Lifecycle.ACTIVE
    rig.emu.set_fault_rates()


def test_a_host_stall_in_a_wait_is_not_a_silent_actuator(
    small14_model: mujoco.MjModel, small14: RobotDescription, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = Rig(small14_model, small14, retries=0, reply_timeout_ms=50.0)
    try:
        rig.bus.configure()
        rig.bus.activate()
        goal = rig.bus.read().position_rad.copy()
        can_bus = rig.bus._bus
        assert can_bus is not None
        recv = can_bus.recv
        # the next wait's thread is descheduled 150 ms past its timeout; with ``hold`` the
        # emulator is held too (nothing is answered during the stall)
        stalls: list[tuple[float, bool]] = [(0.15, False)]

        def stalled_recv(timeout: float | None = None) -> object:
            if stalls and timeout:
                stall, hold = stalls.pop()
                with rig.emu.lock if hold else contextlib.nullcontext():
                    time.sleep(timeout + stall)
                return None  # this thread has not looked yet
            return recv(timeout)

        monkeypatch.setattr(can_bus, "recv", stalled_recv)
        # the replies came during the stall: they are queued, and answered in time
        sent = rig.bus.write(goal)  # no retry left
        np.testing.assert_allclose(sent, goal, atol=LSB)
        assert rig.bus.stats.host_stalls == 0 and rig.bus.stats.retries == 0
        # the actuators were stalled with this thread: nothing is queued when it looks, and
        # only the grace (one more timeout) can save the transaction
        stalls.append((0.15, True))
        sent = rig.bus.write(goal)
        np.testing.assert_allclose(sent, goal, atol=LSB)
        assert rig.bus.stats.host_stalls == 1 and rig.bus.stats.retries == 0
        # an actuator that is really silent is still named after that one grace
        rig.emu.set_missing("J5")
        stalls.append((0.15, True))
        with pytest.raises(CommunicationError, match=r"J5"):
            rig.bus.write(goal)
        assert rig.bus.stats.host_stalls == 2
        rig.emu.set_missing("J5", False)
        rig.bus.recover()
    finally:
        rig.close()


def test_replies_left_over_are_discarded_as_stale(rig: Rig) -> None:
    rig.bus.configure()
    rig.bus.activate()
    goal = rig.bus.read().position_rad.copy()
    rig.emu.set_late("J4", 0.06)  # after the first window: the retry's reply comes late too
    rig.bus.write(goal)  # answered by the first reply, inside the second window
    rig.emu.set_late("J4", 0.0)
    time.sleep(0.1)
    rig.bus.write(goal)  # the retry's reply is in the queue: discarded, not taken as fresh
    assert rig.bus.stats.stale >= 1
    assert rig.bus.stats.retries >= 1


def test_always_late_actuator_is_named(rig: Rig) -> None:
    rig.bus.configure()
    rig.emu.set_late("J7", 0.3)  # later than all three tries together
    t0 = time.monotonic()
    with pytest.raises(CommunicationError, match=r"CAN id 0x07 \(joint J7\)"):
        rig.bus.read()
        rig.bus.read()
    assert time.monotonic() - t0 < 1.0


def test_overheat_latches_a_named_fault_until_reboot(rig: Rig) -> None:
    rig.bus.configure()
    rig.bus.activate()
    goal = rig.bus.read().position_rad.copy()
    rig.emu.inject_overheat("J3")
    with pytest.raises(DeviceFaultError) as info:
        rig.bus.write(goal)  # the frame that latches it reports it
    assert info.value.joint == "J3"
    assert "CAN id 0x03 (joint J3) reports over-temperature (error code 1, 75 °C)" in str(
        info.value
    )
    assert state(rig.bus) is Lifecycle.FAULT
    assert not rig.emu.motor_mode("J3")  # torque off on the latched joint
    rig.bus.deactivate()
    with pytest.raises(DeviceFaultError, match="J3"):
        rig.bus.recover()  # still latched
    assert state(rig.bus) is Lifecycle.FAULT
    rig.emu.reboot("J3")
    rig.bus.recover()
    s = rig.bus.read()
    assert s.error_flags[2] == 0
    assert s.temperature_c[2] == pytest.approx(25.0, abs=1.0)
    rig.bus.activate()
    assert rig.emu.motor_mode("J3")


def test_latched_joint_refuses_activation(rig: Rig) -> None:
    rig.bus.configure()
    rig.emu.inject_overload("J9")
    with pytest.raises(DeviceFaultError, match=r"0x09 \(joint J9\) reports over-current"):
        rig.bus.activate()
    assert state(rig.bus) is Lifecycle.FAULT
    assert not any(rig.emu.motor_mode(j) for j in rig.emu.joint_names)  # all torque off again


def test_bus_gone_is_a_named_error_not_a_hang(rig: Rig) -> None:
    rig.bus.configure()
    rig.bus.activate()
    goal = rig.bus.read().position_rad.copy()
    rig.emu.bus_gone()
    t0 = time.monotonic()
    with pytest.raises(CommunicationError, match="no reply from any of the 14 actuators"):
        rig.bus.write(goal)
    assert time.monotonic() - t0 < 1.0
    assert state(rig.bus) is Lifecycle.FAULT
    with pytest.raises(CommunicationError):
        rig.bus.recover()
    with pytest.raises(CommunicationError, match="torque-off was not confirmed"):
        rig.bus.close()
    assert state(rig.bus) is Lifecycle.UNCONFIGURED


def test_write_after_close_of_the_interface_is_a_named_error(rig: Rig) -> None:
    rig.bus.configure()
    assert rig.bus._bus is not None
    rig.bus._bus.shutdown()  # the interface vanishes under the driver
    with pytest.raises(CommunicationError, match="the CAN interface failed"):
        rig.bus.read()
        rig.bus.read()


# ---------------------------------------------------------------------- slcan over a pty


def test_slcan_endpoint_lines() -> None:
    ep = SlcanEndpoint("virtual", _channel()).start()
    try:
        assert ep.handle_line("V") == b"V1013\r"
        assert ep.handle_line("t0018FFFFFFFFFFFFFFFC") == BELL  # channel closed
        assert ep.handle_line("S8") == OK and ep.bitrate == 1_000_000
        assert ep.handle_line("O") == OK
        assert ep.handle_line("S6") == BELL  # bit rate only while closed
        assert ep.handle_line("t0018FFFFFFFFFFFFFFFC") == b"z\r"
        for bad in ("t0019FF", "t00G1FF", "t8001FF", "t0012FFF", "x", "d0011FF"):
            assert ep.handle_line(bad) == BELL, bad
        assert ep.handle_line("C") == OK
        msg = parse_frame_line("T1234567830102FF")
        assert msg.is_extended_id and msg.arbitration_id == 0x12345678
        assert bytes(msg.data) == b"\x01\x02\xff"
    finally:
        ep.close()
    assert ep.stats.to_bus == 1


def _slcan_cycle(bus: MitCanBus) -> None:
    bus.configure()
    before = bus.read().position_rad.copy()
    assert np.all(np.isfinite(before))
    bus.activate()
    for _ in range(5):
        sent = bus.write(before)
        np.testing.assert_allclose(sent, before, atol=LSB)
    assert np.all(bus.read().error_flags == 0)
    bus.deactivate()
    bus.close()


def test_slcan_over_a_pty_in_one_process(
    small14_model: mujoco.MjModel, small14: RobotDescription
) -> None:
    channel = _channel()
    world = _world(small14_model)
    emu = MitCanEmulator(world, small14, channel=channel).start()
    ep = SlcanEndpoint("virtual", channel).start()
    opts = (("sleep_after_open", 0.0),)
    slow = 200.0  # a pty and two more threads: generous on a loaded machine
    bus = MitCanBus(_config(small14, "slcan", ep.path, options=opts, reply_timeout_ms=slow))
    try:
        _slcan_cycle(bus)
        assert ep.bitrate == 1_000_000  # python-can sent S8
        assert not emu.motor_mode("J1")
        # the adapter unplugged: a named error, not a hang
        bus2 = MitCanBus(_config(small14, "slcan", ep.path, options=opts, reply_timeout_ms=slow))
        bus2.configure()
        ep.close()
        t0 = time.monotonic()
        with pytest.raises(CommunicationError, match="the CAN interface failed"):
            bus2.read()
            bus2.read()
        assert time.monotonic() - t0 < 2.0
        bus2.close()
    finally:
        bus.close()
        ep.close()
        emu.stop()
    assert emu.thread_error is None


def test_slcan_across_two_processes(small14: RobotDescription) -> None:
    code = "from sim_backend.emulators.mitcan import main; raise SystemExit(main())"
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/"), path
        opts = (("sleep_after_open", 0.0),)
        bus = MitCanBus(_config(small14, "slcan", path, options=opts, reply_timeout_ms=300.0))
        try:
            _slcan_cycle(bus)
        finally:
            bus.close()
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        try:
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()


def test_emulator_refuses_bad_setup(
    small14_model: mujoco.MjModel, small14: RobotDescription
) -> None:
    world = _world(small14_model)
    with pytest.raises(ValueError, match="reply_dlc"):
        MitCanEmulator(world, small14, reply_dlc=7)
    with pytest.raises(ValueError, match="no joint 'J99'"):
        MitCanEmulator(world, small14, can_ids={"J99": 3})
    with pytest.raises(ValueError, match="rng"):
        MitCanEmulator(world, small14).set_fault_rates(corrupt=0.1)
    emu = MitCanEmulator(world, small14, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="sum"):
        emu.set_fault_rates(corrupt=0.7, drop=0.7)
    with pytest.raises(ValueError, match="no actuator on joint"):
        emu.set_missing("J99")
    assert math.isfinite(emu.temperature_c("J1"))


def test_paced_emulator_never_beats_the_wire(
    small14_model: mujoco.MjModel, small14: RobotDescription
) -> None:
    world = _world(small14_model)
    channel = _channel()
    emu = MitCanEmulator(world, small14, channel=channel, bitrate=250_000).start()
    bus = MitCanBus(_config(small14, "virtual", channel, bitrate=250_000), clock=lambda: 12.5)
    try:
        bus.configure()
        bus.activate()
        s = bus.read()
        assert s.stamp_s == 12.5  # stamped on the loop's clock
        goal = s.position_rad.copy()
        limit = 14 * (135 + 135) / 250_000  # 15.1 ms
        for _ in range(3):
            t0 = time.perf_counter()
            bus.write(goal)
            took = time.perf_counter() - t0
            # pacing never beats the wire; the upper bound only catches a hang (the machine is
            # shared: speed is measured by bench/bus_cycle_can.py, not here)
            assert limit * 0.98 <= took < limit + 1.0
    finally:
        bus.close()
        emu.stop()


def test_probe_asks_a_silent_actuator_again(rig: Rig) -> None:
    from drivers.mitcan.bus import probe

    found = probe("virtual", rig.channel, range(1, 15), timeout_s=0.05)
    assert [r.motor_id for r in found] == list(range(1, 15))
    rig.emu.drop_next_replies(2)  # two answers lost (a stalled host): asked again
    found = probe("virtual", rig.channel, range(1, 15), timeout_s=0.05)
    assert [r.motor_id for r in found] == list(range(1, 15))
    rig.emu.set_missing("J5")
    found = probe("virtual", rig.channel, range(1, 15), timeout_s=0.05, retries=1)
    assert [r.motor_id for r in found] == [i for i in range(1, 15) if i != 5]
    assert not any(rig.emu.motor_mode(j) for j in rig.emu.joint_names)  # torque stays off


def test_scan_decodes_with_the_model_it_is_given(
    small14_model: mujoco.MjModel,
    small14: RobotDescription,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import drivers.mitcan.bus as mitcan_bus
    from robot_runtime.cli import main
    from sim_backend.emulators.mitcan import ActuatorRanges

    used: list[object] = []
    real_probe = mitcan_bus.probe

    def probe(*args: object, **kwargs: object) -> list[codec.MitReply]:
        used.append(kwargs.get("ranges"))
        return real_probe(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(mitcan_bus, "probe", probe)

    # AK80-64 firmware: velocities over ±8 rad/s, torques over ±144 N·m
    ak80_64 = ActuatorRanges(12.5, 8.0, 500.0, 5.0, 144.0)
    channel = _channel()
    world = _world(small14_model)
    emu = MitCanEmulator(world, small14, channel=channel, ranges=ak80_64).start()
    try:
        with emu.lock:
            q = world.data.joint("J3").qpos[0]
        assert main(["scan", "--can", f"virtual:{channel}", "--ids", "1-14", "--model",
                     "AK80-64"]) == 0  # fmt: skip
        out = capsys.readouterr().out
        assert "(AK80-64 ranges)" in out and used == [PRESETS["AK80-64"]]
        row = next(line.split() for line in out.splitlines() if line.split()[:1] == ["3"])
        assert float(row[1]) == pytest.approx(q, abs=1e-3)
        # an unknown model is one clear message, nothing sent
        assert main(["scan", "--can", f"virtual:{channel}", "--model", "AK99"]) == 2
        err = capsys.readouterr().err
        assert "--model" in err and "AK99" in err and "AK80-64" in err
        assert len(used) == 1
    finally:
        emu.stop()
