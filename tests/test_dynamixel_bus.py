"""``drivers.dynamixel.bus.DynamixelBus`` against the emulator on a pty and on an in-process
``emu://`` link (the contract and every test on the ``rig`` fixture run on both).

The HAL contract suite (``tests/hal_contract.py``) runs on it unchanged; then bad input (an
unknown port, a wrong baud rate, a missing servo, a wrong model), bring-up checks (return
delay, status return level, calibration), and every injected fault, each of which must end in
a named error or a defined degraded state, never a hang or a stray exception.
"""

from __future__ import annotations

import importlib.util
import math
import time
from collections.abc import Iterator
from pathlib import Path

import mujoco
import numpy as np
import pytest

from calib.model import CalibrationError, JointCalibration
from drivers.dynamixel import DynamixelBus, scan
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.errors import CommunicationError, DeviceFaultError, HalError, LifecycleError
from robot_runtime.hal import FloatArray, Lifecycle, ServoBus
from sim_backend.emulators.dynamixel import DynamixelEmulator, chain_from_description
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld
from tests.hal_contract import ServoBusContract, state

BAUD = 1_000_000
TICK = 2 * math.pi / 4096


@pytest.fixture(scope="module")
def description() -> RobotDescription:
    return load_description("small14")


def make_emulator(description: RobotDescription, **kwargs: object) -> DynamixelEmulator:
    world = SimWorld(build_model(description), keyframe="home")
    options: dict[str, object] = {"baud": BAUD, "return_delay_time": 0}
    options.update(kwargs)
    return DynamixelEmulator(world, description, **options).start()  # type: ignore[arg-type]


def make_bus(
    emu: DynamixelEmulator, description: RobotDescription, **kwargs: object
) -> DynamixelBus:
    # 30 ms beyond the wire time: these machines are shared, and stall now and then.
    options: dict[str, object] = {"baud": BAUD, "timeout_s": 0.03}
    options.update(kwargs)
    return DynamixelBus(emu.port, description, **options)  # type: ignore[arg-type]


@pytest.fixture(params=["pty", "link"])
def rig(
    description: RobotDescription, request: pytest.FixtureRequest
) -> Iterator[tuple[DynamixelEmulator, DynamixelBus]]:
    emu = make_emulator(description, transport=request.param)
    bus = make_bus(emu, description)
    yield emu, bus
    bus.close()
    emu.close()


def qpos_of(emu: DynamixelEmulator, joints: tuple[str, ...]) -> FloatArray:
    world = emu.world
    adr = [world.model.jnt_qposadr[world.id_of(mujoco.mjtObj.mjOBJ_JOINT, j)] for j in joints]
    return np.array(world.data.qpos[adr])


def cycle(emu: DynamixelEmulator, bus: DynamixelBus, goal: FloatArray, seconds: float) -> None:
    """Run the loop: read, write, and let the simulation move, for ``seconds``."""
    for _ in range(max(1, round(seconds / 0.01))):
        bus.read()
        bus.write(goal)
        emu.wait_idle()
        emu.run_for(0.01)


# ---------------------------------------------------------------------- the HAL contract


class TestDynamixelBusContract(ServoBusContract):
    """The shared ServoBus suite, on the driver talking to 14 emulated XL430s (on a pty)."""

    goal_resolution_rad = TICK
    position_tolerance_rad = 0.01
    transport = "pty"

    @pytest.fixture
    def bus(self, description: RobotDescription) -> Iterator[ServoBus]:
        self.emulator = make_emulator(description, transport=self.transport)
        bus = make_bus(self.emulator, description)
        yield bus
        bus.close()
        self.emulator.close()

    def settle(self, bus: ServoBus) -> None:
        self.emulator.wait_idle()
        self.emulator.run_for(0.2)

    def break_next_read(self, bus: ServoBus) -> None:
        assert isinstance(bus, DynamixelBus)
        self.emulator.drop_next(bus.retries + 1)  # every attempt of the next read

    def observed_goal(self, bus: ServoBus) -> FloatArray | None:
        self.emulator.wait_idle()
        return self.emulator.goal_rad(bus.joint_names)


class TestDynamixelBusContractOnLink(TestDynamixelBusContract):
    """The same suite through an in-process ``emu://`` link (pyserial's generic path)."""

    transport = "link"


# ---------------------------------------------------------------------- readings and writes


def test_readings_match_the_simulation(
    rig: tuple[DynamixelEmulator, DynamixelBus], description: RobotDescription
) -> None:
    emu, bus = rig
    bus.configure()
    bus.activate()
    goal = bus.read().position_rad.copy()
    cycle(emu, bus, goal, 0.3)
    s = bus.read()
    np.testing.assert_allclose(s.position_rad, qpos_of(emu, bus.joint_names), atol=TICK)
    world = emu.world
    act = [world.id_of(mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in bus.joint_names]
    stall = description.servo.stall_torque_nm if description.servo else 1.0
    np.testing.assert_allclose(s.effort_nm, world.data.actuator_force[act], atol=stall * 1e-3)
    np.testing.assert_allclose(s.load_ratio, np.abs(s.effort_nm) / stall)
    np.testing.assert_allclose(s.voltage_v, 11.1)
    assert np.all(s.temperature_c >= 25.0)
    assert np.all(s.error_flags == 0)
    assert bus.stats.polls > 0


def test_calibration_maps_ids_directions_and_offsets(description: RobotDescription) -> None:
    # J2 is mounted reversed with an offset; J3 and J4 swap ids (their cables crossed).
    mounting = {"J2": (-1, 0.3)}
    chain = list(chain_from_description(description, mounting=mounting))
    chain[2], chain[3] = (
        type(chain[2])(4, "J3", direction=1, zero_offset_rad=-0.2),
        type(chain[3])(3, "J4"),
    )
    emu = make_emulator(description, servos=chain)
    cals = []
    for j in description.joints:
        sid, direction, offset = j.servo_id or 0, 1, 0.0
        if j.name == "J2":
            direction, offset = -1, 0.3
        if j.name == "J3":
            sid, offset = 4, -0.2
        if j.name == "J4":
            sid = 3
        cals.append(JointCalibration(j.name, "b", sid, "XL430-W250", direction, offset, -3.0, 3.0))
    bus = make_bus(emu, description, calibration=cals)
    try:
        bus.configure()
        assert bus.servo_id("J3") == 4
        np.testing.assert_allclose(
            bus.read().position_rad, qpos_of(emu, bus.joint_names), atol=TICK
        )
        bus.activate()
        goal = bus.read().position_rad.copy()
        goal[1] += 0.05
        goal[8] += 0.05  # both hips, to stay balanced
        sent = bus.write(goal)
        np.testing.assert_allclose(sent, goal, atol=TICK)
        emu.wait_idle()
        np.testing.assert_allclose(emu.goal_rad(bus.joint_names), sent, atol=1e-12)
        with pytest.raises(CalibrationError, match="J5"):
            DynamixelBus(emu.port, description, calibration=cals[:4] + cals[5:],
                         joint_names=description.joint_names)  # fmt: skip
    finally:
        bus.close()
        emu.close()


def test_goals_are_clamped_to_the_joint_range(rig: tuple[DynamixelEmulator, DynamixelBus]) -> None:
    emu, bus = rig
    bus.configure()
    bus.activate()
    goal = bus.read().position_rad.copy()
    goal[2] = 9.0  # J3, knee: range 0..2.4
    sent = bus.write(goal)
    assert 2.4 - TICK <= sent[2] <= 2.4
    emu.wait_idle()
    assert emu.goal_rad(("J3",))[0] == pytest.approx(sent[2], abs=1e-12)


def test_activate_refuses_a_joint_outside_its_range(
    rig: tuple[DynamixelEmulator, DynamixelBus],
) -> None:
    emu, bus = rig
    bus.configure()
    world = emu.world
    with emu.lock:  # stepping or editing the world yourself: hold the emulator's lock
        adr = world.model.jnt_qposadr[world.id_of(mujoco.mjtObj.mjOBJ_JOINT, "J3")]
        world.data.qpos[adr] = -0.3  # the knee bent backwards, beyond 0
        world.forward()
    with pytest.raises(HalError, match=r"cannot activate: J3 \(id 3\) at -0.30\d rad, outside"):
        bus.activate()
    assert state(bus) is Lifecycle.FAULT
    assert not any(emu.torque_enabled(i) for i in range(1, 15))


def test_fast_sync_read_gives_the_same_state(description: RobotDescription) -> None:
    emu = make_emulator(description)
    plain, fast = make_bus(emu, description), make_bus(emu, description, fast_read=True)
    try:
        plain.configure()
        a = plain.read().position_rad.copy()
        plain.close()
        fast.configure()
        np.testing.assert_array_equal(fast.read().position_rad, a)
        assert fast.cycle_wire_s() < plain.cycle_wire_s()
    finally:
        fast.close()
        emu.close()


def test_items_ping_and_reboot_need_the_right_state(
    rig: tuple[DynamixelEmulator, DynamixelBus],
) -> None:
    emu, bus = rig
    with pytest.raises(LifecycleError):
        bus.ping("J1")
    bus.configure()
    assert bus.ping("J1") == (1060, 46)
    assert bus.read_item("J1", 11, 1) == 3
    bus.write_item("J1", 65, 1, 1)
    assert emu.register(1, "led") == 1
    bus.activate()
    with pytest.raises(DeviceFaultError, match=r"id 1 \(joint J1\).*access error"):
        bus.write_item("J1", 9, 1, 3)  # EEPROM while torque is on
    with pytest.raises(LifecycleError, match="reboot"):
        bus.reboot("J1")
    with pytest.raises(ValueError, match="J99"):
        bus.servo_id("J99")


@pytest.mark.parametrize("transport", ["pty", "link"])
def test_scan_finds_every_servo(description: RobotDescription, transport: str) -> None:
    emu = make_emulator(description, transport=transport)  # the link sees each rate set
    try:
        found = scan(emu.port, (57_600, BAUD), timeout_s=0.01)
        assert sorted(f.servo_id for f in found) == list(range(1, 15))
        assert {(f.model, f.baud) for f in found} == {("XL430-W250", BAUD)}
    finally:
        emu.close()


def test_scan_asks_again_when_a_broadcast_ping_finds_nobody(
    description: RobotDescription,
) -> None:
    emu = make_emulator(description)
    try:
        emu.drop_next(2)  # the first two broadcast pings go unanswered (a stalled emulator)
        found = scan(emu.port, (BAUD,), timeout_s=0.01)
        assert sorted(f.servo_id for f in found) == list(range(1, 15))
        emu.drop_next(3)  # more than the retries: nobody, and no error
        assert scan(emu.port, (BAUD,), timeout_s=0.01) == []
    finally:
        emu.close()


def test_scan_of_named_ids_pings_a_silent_one_again(description: RobotDescription) -> None:
    emu = make_emulator(description)
    try:
        emu.drop_next(2)  # the first two pings go unanswered (a stalled host, a glitch)
        found = scan(emu.port, (BAUD,), ids=range(1, 15), timeout_s=0.01)
        assert sorted(f.servo_id for f in found) == list(range(1, 15))  # once each
        assert emu.stats.dropped_replies == 2
        emu.remove_servo(5)
        before = emu.stats.instructions
        found = scan(emu.port, (BAUD,), ids=range(1, 15), timeout_s=0.01, retries=1)
        assert sorted(f.servo_id for f in found) == [i for i in range(1, 15) if i != 5]
        assert emu.stats.instructions - before == 14 + 1  # the missing one was asked twice
    finally:
        emu.close()


# ---------------------------------------------------------------------- bring-up checks


def test_return_delay_is_set_to_zero(description: RobotDescription) -> None:
    emu = make_emulator(description, return_delay_time=250)
    bus = make_bus(emu, description)
    strict = make_bus(emu, description, fix_settings=False)
    try:
        with pytest.raises(CommunicationError, match=r"id 1 \(joint J1\).*500 us"):
            strict.configure()
        strict.close()
        bus.configure()
        assert [emu.register(i, "return_delay_time") for i in range(1, 15)] == [0] * 14
    finally:
        bus.close()
        emu.close()


def test_status_return_level_is_raised_to_two(description: RobotDescription) -> None:
    emu = make_emulator(description)
    bus = make_bus(emu, description)
    try:
        emu.set_register(4, "status_return_level", 1)
        bus.configure()
        assert emu.register(4, "status_return_level") == 2
        bus.close()
        for i in range(1, 15):
            emu.set_register(i, "status_return_level", 0)
        with pytest.raises(CommunicationError, match="Status Return Level 0"):
            bus.configure()
    finally:
        bus.close()
        emu.close()


# ---------------------------------------------------------------------- bad input


def test_unknown_port(description: RobotDescription) -> None:
    bus = DynamixelBus("/dev/no-such-adapter", description)
    with pytest.raises(CommunicationError, match="cannot open port /dev/no-such-adapter") as info:
        bus.configure()
    assert state(bus) is Lifecycle.FAULT
    assert bus.fault_reason == str(info.value)
    bus.close()
    with pytest.raises(ValueError, match="baud"):
        DynamixelBus("/dev/null", description, baud=12345)


@pytest.mark.parametrize("transport", ["pty", "link"])
def test_wrong_baud_rate_names_the_port_and_suggests_a_scan(
    description: RobotDescription, transport: str
) -> None:
    emu = make_emulator(description, transport=transport)  # servos at 1 Mbaud
    bus = make_bus(emu, description, baud=57_600)
    try:
        with pytest.raises(CommunicationError) as info:
            bus.configure()
        message = str(info.value)
        assert emu.port in message and "57600 baud" in message
        assert "robot-runtime scan --all-bauds" in message
        assert message.count("\n") == 0
    finally:
        bus.close()
        emu.close()


def test_missing_servo_is_named(description: RobotDescription) -> None:
    emu = make_emulator(description)
    emu.remove_servo(5)
    bus = make_bus(emu, description)
    try:
        with pytest.raises(CommunicationError, match=r"id 5 \(joint J5\) did not answer ping"):
            bus.configure()
    finally:
        bus.close()
        emu.close()


def test_wrong_model_is_named(description: RobotDescription) -> None:
    chain = chain_from_description(description, models={3: "XL330-M288"})
    emu = make_emulator(description, servos=chain)
    bus = make_bus(emu, description)
    try:
        with pytest.raises(CommunicationError) as info:
            bus.configure()
        message = str(info.value)
        assert "id 3 (joint J3)" in message and emu.port in message
        assert "XL330-M288 (model number 1200" in message and "XL430-W250 (1060)" in message
    finally:
        bus.close()
        emu.close()


# ---------------------------------------------------------------------- faults


def test_crc_errors_at_one_percent_are_retried(description: RobotDescription) -> None:
    emu = make_emulator(description, rng=np.random.default_rng(11))
    bus = make_bus(emu, description)
    try:
        bus.configure()
        bus.activate()
        goal = bus.read().position_rad.copy()
        emu.set_crc_error_rate(0.01)
        for _ in range(200):
            bus.read()
            bus.write(goal)
        assert state(bus) is Lifecycle.ACTIVE
        assert emu.stats.corrupted_replies > 10
        # Every CRC error counted was a corrupted reply; a corrupted reply that came after its
        # transaction timed out (a stalled machine) is flushed with the stale input instead.
        assert 0.8 * emu.stats.corrupted_replies <= bus.stats.crc_errors
        assert bus.stats.crc_errors <= emu.stats.corrupted_replies
        assert bus.stats.retries >= 10
    finally:
        bus.close()
        emu.close()


def test_dropped_and_late_replies_are_retried(rig: tuple[DynamixelEmulator, DynamixelBus]) -> None:
    emu, bus = rig
    bus.configure()
    emu.drop_next(1)
    bus.read()
    # Far beyond the 30 ms timeout (a stalled test thread may still find a reply that came in
    # before it looked again, and rightly take it), and arriving during a later transaction.
    emu.delay_next(1, 0.25)
    bus.read()
    until = time.perf_counter() + 0.5
    while time.perf_counter() < until:
        bus.read()
    assert emu.stats.late_replies == 1
    assert state(bus) is Lifecycle.INACTIVE
    assert bus.stats.timeouts >= 2


def test_a_host_stall_in_a_wait_is_not_a_missing_reply(
    description: RobotDescription, monkeypatch: pytest.MonkeyPatch
) -> None:
    emu = make_emulator(description)
    bus = make_bus(emu, description, retries=0)
    try:
        bus.configure()
        read = bus._port_read
        stalls: list[float] = []

        def stalled_read(port: object, size: int) -> bytes:
            if stalls:
                time.sleep(bus.timeout_s + stalls.pop())
                return b""  # the replies are in the pty, the thread has not looked yet
            return read(port, size)

        monkeypatch.setattr(bus, "_port_read", stalled_read)
        stalls.append(0.15)  # the next wait's thread is descheduled 150 ms past its deadline
        js = bus.read()  # no retry left: only the grace can save it
        assert np.all(np.isfinite(js.position_rad))
        assert bus.stats.host_stalls == 1 and bus.stats.retries == 0
        # a servo that is really silent is still named after that one grace
        emu.silence()
        stalls.append(0.15)
        with pytest.raises(CommunicationError, match=r"id 1 \(joint J1\)"):
            bus.read()
        assert bus.stats.host_stalls == 2
    finally:
        bus.close()
        emu.close()


def test_silent_bus_is_a_named_error_then_recovers(
    rig: tuple[DynamixelEmulator, DynamixelBus],
) -> None:
    emu, bus = rig
    bus.configure()
    bus.activate()
    emu.silence()
    with pytest.raises(CommunicationError, match=r"no valid status on port .* id 1 \(joint J1\)"):
        bus.read()
    assert state(bus) is Lifecycle.FAULT
    with pytest.raises(CommunicationError, match="no servo answered"):
        bus.recover()
    assert state(bus) is Lifecycle.FAULT
    emu.silence(False)
    bus.recover()
    assert state(bus) is Lifecycle.INACTIVE
    bus.activate()


def test_servo_lost_while_running_is_named(rig: tuple[DynamixelEmulator, DynamixelBus]) -> None:
    emu, bus = rig
    bus.configure()
    emu.remove_servo(9)
    with pytest.raises(CommunicationError, match=r"id 9 \(joint J9\): no reply"):
        bus.read()
    assert state(bus) is Lifecycle.FAULT


def test_port_gone(rig: tuple[DynamixelEmulator, DynamixelBus]) -> None:
    emu, bus = rig
    bus.configure()
    bus.activate()
    emu.close_port()
    with pytest.raises(CommunicationError, match="failed"):
        for _ in range(3):  # the hang-up shows on the next I/O
            bus.read()
    assert state(bus) is Lifecycle.FAULT
    with pytest.raises(CommunicationError):
        bus.recover()
    with pytest.raises(CommunicationError, match="not open"):
        bus.deactivate()  # allowed in FAULT: says at once that torque-off cannot be sent
    bus.close()
    assert state(bus) is Lifecycle.UNCONFIGURED


def test_port_gone_during_a_poll_is_named_as_gone(
    rig: tuple[DynamixelEmulator, DynamixelBus], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A poll (voltage, temperature, error status) may fail and leave the last values; the
    port failing under it is not that: the read says the port failed, not later that it is
    "not open" (which loses the reason)."""
    emu, bus = rig
    bus.configure()
    bus.activate()
    poll_block = bus._read_block

    def the_adapter_goes(*args: object, **kwargs: object) -> dict[int, bytes]:
        emu.close_port()
        return poll_block(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(bus, "_read_block", the_adapter_goes)
    monkeypatch.setattr(bus, "_poll_period", 1)  # poll on the next read
    with pytest.raises(CommunicationError, match=r"failed \(adapter gone\?\)"):
        bus.read()
    assert state(bus) is Lifecycle.FAULT


def test_overheat_is_named_and_recovered_by_reboot(
    rig: tuple[DynamixelEmulator, DynamixelBus],
) -> None:
    emu, bus = rig
    bus.configure()
    bus.activate()
    goal = bus.read().position_rad.copy()
    emu.schedule_fault("J3", "overheat", at_s=emu.world.time_s + 0.05)
    with pytest.raises(DeviceFaultError, match=r"id 3 \(joint J3\): overheating") as info:
        cycle(emu, bus, goal, 0.5)
    assert info.value.joint == "J3"
    assert state(bus) is Lifecycle.FAULT
    assert bus.read_item("J3", 70, 1) == 0x04
    with pytest.raises(DeviceFaultError, match="J3"):
        bus.recover()  # still latched
    bus.reboot("J3")
    emu.run_for(0.01)  # still hot: it trips again
    with pytest.raises(DeviceFaultError, match="overheating"):
        bus.recover()
    emu.set_temperature("J3", 35.0)
    bus.reboot("J3")
    bus.recover()
    assert state(bus) is Lifecycle.INACTIVE
    bus.activate()
    cycle(emu, bus, bus.read().position_rad.copy(), 0.1)
    assert np.all(bus.read().error_flags == 0)


def test_overload_is_seen_within_a_cycle(rig: tuple[DynamixelEmulator, DynamixelBus]) -> None:
    emu, bus = rig
    bus.configure()
    bus.activate()
    goal = bus.read().position_rad.copy()
    emu.schedule_fault("J10", "overload")
    emu.run_for(0.002)
    bus.write(goal)
    with pytest.raises(DeviceFaultError, match=r"id 10 \(joint J10\): overload") as info:
        bus.read()  # the alert bit of the very next status
    assert info.value.joint == "J10"
    assert bus.state is Lifecycle.FAULT
    bus.deactivate()
    bus.reboot("J10")
    bus.recover()
    bus.activate()
    assert state(bus) is Lifecycle.ACTIVE


def test_temperature_is_polled(rig: tuple[DynamixelEmulator, DynamixelBus]) -> None:
    emu, bus = rig
    bus.configure()
    emu.set_temperature("J4", 50.0)
    for _ in range(40):
        s = bus.read()
    assert s.temperature_c[3] == 50.0
    assert s.temperature_c[0] == 25.0


# ---------------------------------------------------------------------- the bench


def test_bench_cycle_is_never_faster_than_the_wire() -> None:
    path = Path(__file__).resolve().parents[1] / "bench" / "bus_cycle.py"
    spec = importlib.util.spec_from_file_location("bench_bus_cycle", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.readme_limit_s(1_000_000) == pytest.approx(3.22e-3)  # README section 5
    r = bench.dynamixel_cycle(BAUD, cycles=30, warmup=5)
    assert r["limit_ms"] == pytest.approx((28 + 14 * 21 + 84) * 10 / BAUD * 1e3)
    assert r["cycle_ms"] >= 0.999 * r["limit_ms"]  # the emulator paces at the wire rate
    assert 0.0 < r["ratio"] <= 1.001 and r["cpu_us"] > 0.0
    # the emulator in a child process on this process's CPU paces the same wire
    r = bench.dynamixel_cycle(BAUD, cycles=30, warmup=5, separate_process=True, same_cpu=True)
    assert r["cycle_ms"] >= 0.999 * r["limit_ms"] and r["retries"] >= 0.0
    # through the in-process link: the same wire, and the driver's CPU without the emulator's
    r = bench.dynamixel_cycle(BAUD, cycles=30, warmup=5, transport="link")
    assert r["cycle_ms"] >= 0.999 * r["limit_ms"] and 0.0 < r["ratio"] <= 1.001
    assert 0.0 < r["cpu_us"] < 0.5 * r["cycle_ms"] * 1e3
    # the bare peer paces the same bytes: never faster than the wire either
    peer = bench.bare_peer_cycle(BAUD, cycles=30, warmup=5)
    assert peer["limit_ms"] == pytest.approx(r["limit_ms"])
    assert peer["cycle_ms"] >= 0.999 * peer["limit_ms"] and 0.0 < peer["ratio"] <= 1.001
