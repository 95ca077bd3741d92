"""``sim_backend.emulators.link``: the in-process ``emu://`` serial line.

A toy far end (it answers each write with the bytes reversed, due a set time after the write)
pins the port semantics a driver relies on: reads end when their bytes have arrived or at
the timeout, never before an answer is due; ``in_waiting`` and ``reset_input_buffer`` see
only what has arrived; a hang-up or an emulator failure is a ``SerialException`` on the
host's side and the failure comes back from ``close``.  Then the Dynamixel emulator through a
link: its replies are never earlier than the wire time, at a rate slow enough to measure.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
import serial

from drivers.dynamixel import DynamixelBus, codec
from robot_runtime.description import load_description
from robot_runtime.errors import CommunicationError
from sim_backend.emulators.dynamixel import DynamixelEmulator
from sim_backend.emulators.link import SerialLink
from sim_backend.mjcf import build_model
from sim_backend.world import SimWorld

DELAY_S = 0.02


class Reverser:
    """A far end answering every write with its bytes reversed, ``delay_s`` after it."""

    def __init__(self, delay_s: float = DELAY_S) -> None:
        self.delay_s = delay_s
        self.fail = False
        self.link = SerialLink(self.on_data, name="reverser")

    def on_data(self, data: bytes, t: float) -> None:
        if self.fail:
            raise RuntimeError("emulator bug")
        self.link.send_at(data[::-1], t + self.delay_s)


@pytest.fixture
def far() -> Iterator[Reverser]:
    end = Reverser()
    yield end
    end.link.close()


def open_port(link: SerialLink, timeout: float | None = 0.5) -> serial.SerialBase:
    return serial.serial_for_url(link.path, baudrate=115_200, timeout=timeout, exclusive=True)


def test_a_read_ends_when_its_bytes_arrive_never_before(far: Reverser) -> None:
    port = open_port(far.link)
    t0 = time.perf_counter()
    port.write(b"abc")
    assert port.in_waiting == 0  # on the wire, not arrived
    assert port.read(3) == b"cba"
    elapsed = time.perf_counter() - t0
    assert DELAY_S <= elapsed < DELAY_S + 0.015  # not early, and not at the 0.5 s timeout
    assert far.link.host_baud() == 115_200
    port.baudrate = 57_600
    assert far.link.host_baud() == 57_600
    port.close()
    assert far.link.host_baud() is None


def test_timeouts_give_what_has_arrived(far: Reverser) -> None:
    port = open_port(far.link, timeout=0.0)
    port.write(b"xy")
    assert port.read(2) == b""  # timeout 0: nothing has arrived yet
    port.timeout = 0.005
    t0 = time.perf_counter()
    assert port.read(2) == b""  # ends at its timeout, before the answer
    assert time.perf_counter() - t0 < DELAY_S
    port.timeout = 0.5
    assert port.read(5) == b"yx"  # fewer than asked: what arrived when the timeout ended
    assert port.read(1) == b""


def test_reset_drops_what_arrived_and_keeps_what_is_on_the_wire(far: Reverser) -> None:
    port = open_port(far.link)
    port.write(b"12")
    time.sleep(DELAY_S * 1.5)
    port.write(b"34")
    assert port.in_waiting == 2
    port.reset_input_buffer()
    assert port.in_waiting == 0
    assert port.read(2) == b"43"  # was still on the wire


def test_a_late_answer_is_overtaken(far: Reverser) -> None:
    port = open_port(far.link)
    t = time.perf_counter()
    far.link.send_at(b"late", t + 0.05)
    far.link.send_at(b"soon", t + 0.01)
    assert port.read(4) == b"soon"
    assert port.read(4) == b"late"


def test_one_host_at_a_time_and_unknown_urls(far: Reverser) -> None:
    port = open_port(far.link)
    with pytest.raises(serial.SerialException, match="already open"):
        open_port(far.link)
    port.close()
    open_port(far.link).close()  # free again
    with pytest.raises(serial.SerialException, match="emu://nobody-0: no emulator"):
        serial.serial_for_url("emu://nobody-0")
    url = far.link.path
    far.link.close()
    with pytest.raises(serial.SerialException, match="no emulator"):
        serial.serial_for_url(url)  # an emulator's URL ends with it


def test_hang_up_fails_the_host_and_wakes_a_waiting_read(far: Reverser) -> None:
    port = open_port(far.link, timeout=None)
    errors: list[BaseException] = []

    def wait() -> None:
        try:
            port.read(1)  # nothing will come: only the hang-up ends this
        except serial.SerialException as exc:
            errors.append(exc)

    reader = threading.Thread(target=wait)
    reader.start()
    time.sleep(0.02)
    far.link.hang_up()
    reader.join(2.0)
    assert not reader.is_alive()
    assert len(errors) == 1 and "hung up" in str(errors[0])
    with pytest.raises(serial.SerialException, match="hung up"):
        port.write(b"x")
    assert not far.link.master_open


def test_an_emulator_failure_reaches_the_host_and_close(far: Reverser) -> None:
    port = open_port(far.link)
    far.fail = True
    with pytest.raises(serial.SerialException, match="the emulator failed: RuntimeError"):
        port.write(b"boom")
    with pytest.raises(serial.SerialException, match="hung up"):
        port.read(1)
    with pytest.raises(RuntimeError, match="emulator bug"):
        far.link.close()


def test_bad_spin_is_refused() -> None:
    with pytest.raises(ValueError, match="spin_s"):
        SerialLink(lambda data, t: None, spin_s=-1.0)


def test_dynamixel_replies_through_a_link_take_their_wire_time() -> None:
    description = load_description("small14")
    world = SimWorld(build_model(description), keyframe="home")
    baud = 57_600  # slow enough that early would show: 10 bits a byte, 174 µs a byte
    emu = DynamixelEmulator(
        world, description, baud=baud, return_delay_time=0, transport="link"
    ).start()
    try:
        assert emu.port.startswith("emu://")
        port = serial.serial_for_url(emu.port, baudrate=baud, timeout=0.5)
        ping = codec.ping(3)
        reply_size = codec.STATUS_OVERHEAD + 3  # model number, firmware version
        t0 = time.perf_counter()
        port.write(ping)
        reply = port.read(reply_size)
        elapsed = time.perf_counter() - t0
        assert codec.parse_status(reply).id == 3
        wire = (len(ping) + reply_size) * 10.0 / baud
        assert wire <= elapsed < wire + 0.01
        port.close()
        # the driver runs on it as on a pty
        bus = DynamixelBus(emu.port, description, baud=baud, timeout_s=0.05)
        bus.configure()
        t0 = time.perf_counter()
        bus.read()
        assert time.perf_counter() - t0 >= 0.999 * (28 + 14 * 21) * 10.0 / baud
        bus.close()
    finally:
        emu.close()
    bus = DynamixelBus(emu.port, description, baud=baud)
    with pytest.raises(CommunicationError, match=f"cannot open port {emu.port}"):
        bus.configure()  # the emulator is gone: one clear message naming the URL
    bus.close()


def test_the_emulated_robot_puts_its_servo_chain_on_a_link_when_asked() -> None:
    from drivers.factories import open_dynamixel_bus
    from robot_runtime.control.paper import PaperController
    from robot_runtime.control.params import load_params
    from robot_runtime.control.whole_body import initial_pose
    from robot_runtime.hardware import load_hardware
    from robot_runtime.model.sagittal import SagittalModel
    from sim_backend.emulated import EmulatedOptions, start_emulated
    from sim_backend.operator import OperatorProfile

    description = load_description("small14")
    controller = PaperController(
        SagittalModel.from_description(description), load_params("small14")
    )
    hip, q0 = initial_pose(description, controller)
    hw = load_hardware("emulated-dynamixel")
    options = EmulatedOptions(servo_transport="link")
    robot = start_emulated(description, hw, OperatorProfile(), 0.005, hip, q0, options)
    try:
        wired = robot.hardware_for_drivers()
        assert wired.servo_bus.port.startswith("emu://")
        assert robot.ports()["servo_bus"]["port"] == wired.servo_bus.port
        bus = open_dynamixel_bus(wired.servo_bus, description, None)
        try:
            bus.configure()
            js = bus.read()
            with robot.servo_emulator.lock:
                qpos = [robot.world.data.joint(j).qpos[0] for j in bus.joint_names]
            assert js.position_rad == pytest.approx(qpos, abs=0.005)
        finally:
            bus.close()
    finally:
        robot.close()
    with pytest.raises(ValueError, match="transport 'pty' or 'link', got 'usb'"):
        start_emulated(
            description,
            hw,
            OperatorProfile(),
            0.005,
            hip,
            q0,
            EmulatedOptions(servo_transport="usb"),
        )
