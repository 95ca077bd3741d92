"""Backend-independent contract suites for the HAL (:mod:`robot_runtime.hal`).

Every backend (the sim devices, the Dynamixel / MIT-CAN / F/T drivers against their emulators,
the real devices behind a marker) runs the same suite by subclassing a contract class in its
own test module and providing a fixture that yields a fresh, UNCONFIGURED device::

    class TestMyBus(ServoBusContract):
        @pytest.fixture
        def bus(self) -> Iterator[ServoBus]:
            bus = MyBus(...)
            yield bus
            bus.close()

The contract classes are not collected by themselves (their names do not start with
``Test``).  Hooks a backend may override (each has a safe default):

* :meth:`ServoBusContract.settle` / :meth:`ForceTorqueSensorContract.settle`: let device time
  pass (step the simulation, wait for a frame); default: nothing.
* ``break_next_read(device)``: make the next read's backend hook raise a ``HalError``;
  default: the tests that need it are skipped.
* :meth:`ServoBusContract.observed_goal`: what the device itself received on the last write,
  to check that ``write()`` returns what was actually sent; default ``None`` (not checked).
* ``unreadable_fields``: :class:`~robot_runtime.hal.JointStates` fields this backend cannot
  read (they must stay NaN); ``position_tolerance_rad``: how far a held joint may move while
  the suite lets time pass; ``goal_resolution_rad``: the device's goal quantisation.
* :meth:`ForceTorqueSensorContract.silent_sensor`: an UNCONFIGURED sensor that will never
  deliver a sample (to check NaN for never-read); default: those tests are skipped.

The F/T suite's tare test needs the fixture's sensor under a constant load.
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

import numpy as np
import pytest
from numpy.typing import NDArray

from robot_runtime.errors import CommunicationError, HalError, LifecycleError
from robot_runtime.hal import ForceTorqueSensor, JointStates, Lifecycle, ServoBus, Wrench

FloatArray = NDArray[np.float64]

_FLOAT_FIELDS = (
    "position_rad",
    "velocity_radps",
    "effort_nm",
    "temperature_c",
    "voltage_v",
    "load_ratio",
)


def state(device: ServoBus | ForceTorqueSensor) -> Lifecycle:
    """The device's lifecycle state, read afresh (a call, so type checkers do not narrow it
    across the calls that change it)."""
    return device.state


def _positions(bus: ServoBus) -> FloatArray:
    return np.array(bus.read().position_rad, dtype=np.float64)


class ServoBusContract:
    """The :class:`~robot_runtime.hal.ServoBus` contract; subclasses provide ``bus``."""

    unreadable_fields: ClassVar[tuple[str, ...]] = ()
    position_tolerance_rad: ClassVar[float] = 0.01
    goal_resolution_rad: ClassVar[float] = 1e-9

    # ------------------------------------------------------------------ backend hooks

    def settle(self, bus: ServoBus) -> None:
        """Let the device's time pass (a few control periods)."""

    def break_next_read(self, bus: ServoBus) -> None:
        """Make the next read's backend hook raise a HalError."""
        pytest.skip("this backend cannot inject a read failure")

    def observed_goal(self, bus: ServoBus) -> FloatArray | None:
        """What the device received on the last write, or None if it cannot be observed."""
        return None

    # ------------------------------------------------------------------ helpers

    def _active(self, bus: ServoBus) -> ServoBus:
        bus.configure()
        bus.activate()
        return bus

    # ------------------------------------------------------------------ lifecycle

    def test_starts_unconfigured(self, bus: ServoBus) -> None:
        assert state(bus) is Lifecycle.UNCONFIGURED
        assert bus.fault_reason is None
        assert len(bus.joint_names) > 0

    def test_read_before_configure_raises(self, bus: ServoBus) -> None:
        with pytest.raises(LifecycleError):
            bus.read()

    def test_activate_before_configure_raises(self, bus: ServoBus) -> None:
        with pytest.raises(LifecycleError):
            bus.activate()
        assert state(bus) is Lifecycle.UNCONFIGURED

    def test_configure_gives_inactive_and_finite_positions(self, bus: ServoBus) -> None:
        bus.configure()
        assert state(bus) is Lifecycle.INACTIVE
        states = bus.read()
        assert isinstance(states, JointStates)
        n = len(bus.joint_names)
        for name in _FLOAT_FIELDS:
            values = getattr(states, name)
            assert values.shape == (n,), name
            if name in self.unreadable_fields:
                assert np.all(np.isnan(values)), f"{name} is never read: must be NaN"
            else:
                assert np.all(np.isfinite(values)), f"{name} must be finite after a read"
        assert states.error_flags.shape == (n,)
        assert math.isfinite(states.stamp_s)

    def test_never_read_is_nan(self, bus: ServoBus) -> None:
        empty = JointStates.empty(len(bus.joint_names))
        for name in _FLOAT_FIELDS:
            assert np.all(np.isnan(getattr(empty, name))), name
        assert math.isnan(empty.stamp_s)

    def test_configure_twice_raises(self, bus: ServoBus) -> None:
        bus.configure()
        with pytest.raises(LifecycleError):
            bus.configure()
        assert state(bus) is Lifecycle.INACTIVE

    def test_write_while_inactive_raises(self, bus: ServoBus) -> None:
        bus.configure()
        goal = _positions(bus)
        with pytest.raises(LifecycleError):
            bus.write(goal)
        assert state(bus) is Lifecycle.INACTIVE

    def test_activate_holds_present_position(self, bus: ServoBus) -> None:
        bus.configure()
        before = _positions(bus)
        bus.activate()
        assert state(bus) is Lifecycle.ACTIVE
        self.settle(bus)
        after = _positions(bus)
        np.testing.assert_allclose(after, before, atol=self.position_tolerance_rad)

    def test_write_returns_what_was_sent(self, bus: ServoBus) -> None:
        self._active(bus)
        goal = _positions(bus)
        sent = bus.write(goal)
        assert sent.shape == goal.shape
        assert np.all(np.isfinite(sent))
        # The present position is always a safe goal: no limiter may move it.
        np.testing.assert_allclose(sent, goal, atol=self.goal_resolution_rad)
        observed = self.observed_goal(bus)
        if observed is not None:
            np.testing.assert_allclose(observed, sent, atol=self.goal_resolution_rad)
        self.settle(bus)
        np.testing.assert_allclose(_positions(bus), goal, atol=self.position_tolerance_rad)

    def test_write_wrong_length_raises_and_sends_nothing(self, bus: ServoBus) -> None:
        self._active(bus)
        goal = _positions(bus)
        first = bus.write(goal).copy()
        before = self.observed_goal(bus)
        with pytest.raises(ValueError, match="goals for"):
            bus.write(np.append(goal, 0.0))
        with pytest.raises(ValueError):
            bus.write(goal[:-1])
        assert state(bus) is Lifecycle.ACTIVE
        after = self.observed_goal(bus)
        if before is not None and after is not None:
            np.testing.assert_array_equal(after, before)
        np.testing.assert_array_equal(bus.write(goal), first)

    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_write_non_finite_raises_and_sends_nothing(self, bus: ServoBus, bad: float) -> None:
        self._active(bus)
        goal = _positions(bus)
        bus.write(goal)
        before = self.observed_goal(bus)
        broken = goal.copy()
        broken[-1] = bad
        with pytest.raises(ValueError, match=bus.joint_names[-1]):
            bus.write(broken)
        assert state(bus) is Lifecycle.ACTIVE
        after = self.observed_goal(bus)
        if before is not None and after is not None:
            np.testing.assert_array_equal(after, before)

    def test_deactivate_gives_inactive(self, bus: ServoBus) -> None:
        self._active(bus)
        bus.deactivate()
        assert state(bus) is Lifecycle.INACTIVE
        bus.read()  # states stay readable
        with pytest.raises(LifecycleError):
            bus.write(_positions(bus))

    def test_reactivate_after_deactivate(self, bus: ServoBus) -> None:
        self._active(bus)
        bus.deactivate()
        bus.activate()
        assert state(bus) is Lifecycle.ACTIVE

    @pytest.mark.parametrize("depth", ["unconfigured", "inactive", "active"])
    def test_close_from_any_state(self, bus: ServoBus, depth: str) -> None:
        if depth != "unconfigured":
            bus.configure()
        if depth == "active":
            bus.activate()
        bus.close()
        assert state(bus) is Lifecycle.UNCONFIGURED
        bus.close()  # idempotent
        assert state(bus) is Lifecycle.UNCONFIGURED
        with pytest.raises(LifecycleError):
            bus.read()

    def test_close_then_configure_again(self, bus: ServoBus) -> None:
        self._active(bus)
        bus.close()
        bus.configure()
        assert state(bus) is Lifecycle.INACTIVE
        assert np.all(np.isfinite(_positions(bus)))

    # ------------------------------------------------------------------ faults

    def test_hal_error_in_hook_gives_fault_with_reason(self, bus: ServoBus) -> None:
        self._active(bus)
        self.break_next_read(bus)
        with pytest.raises(HalError) as info:
            bus.read()
        assert state(bus) is Lifecycle.FAULT
        assert bus.fault_reason == str(info.value)
        with pytest.raises(LifecycleError):
            bus.read()
        with pytest.raises(LifecycleError):
            bus.write(np.zeros(len(bus.joint_names)))
        with pytest.raises(LifecycleError):
            bus.activate()

    def test_fault_then_recover_gives_inactive(self, bus: ServoBus) -> None:
        self._active(bus)
        self.break_next_read(bus)
        with pytest.raises(HalError):
            bus.read()
        bus.deactivate()  # allowed in FAULT; stays in FAULT
        assert state(bus) is Lifecycle.FAULT
        bus.recover()
        assert state(bus) is Lifecycle.INACTIVE
        assert bus.fault_reason is None
        assert np.all(np.isfinite(_positions(bus)))
        bus.activate()  # re-arming is explicit
        assert state(bus) is Lifecycle.ACTIVE

    def test_recover_outside_fault_raises(self, bus: ServoBus) -> None:
        bus.configure()
        with pytest.raises(LifecycleError):
            bus.recover()

    def test_close_from_fault(self, bus: ServoBus) -> None:
        self._active(bus)
        self.break_next_read(bus)
        with pytest.raises(HalError):
            bus.read()
        bus.close()
        assert state(bus) is Lifecycle.UNCONFIGURED


class ForceTorqueSensorContract:
    """The :class:`~robot_runtime.hal.ForceTorqueSensor` contract; subclasses provide
    ``sensor`` (under a constant load)."""

    tare_tolerance_n: ClassVar[float] = 1e-6
    tare_tolerance_nm: ClassVar[float] = 1e-6
    tare_samples: ClassVar[int] = 10

    # ------------------------------------------------------------------ backend hooks

    def settle(self, sensor: ForceTorqueSensor) -> None:
        """Let the device's time pass (one or a few frames)."""

    def break_next_read(self, sensor: ForceTorqueSensor) -> None:
        """Make the next read's backend hook raise a HalError."""
        pytest.skip("this backend cannot inject a read failure")

    def silent_sensor(self) -> ForceTorqueSensor:
        """An UNCONFIGURED sensor that will never deliver a sample."""
        pytest.skip("this backend cannot make a sensor that never delivers")

    # ------------------------------------------------------------------ tests

    def test_has_no_write_path(self, sensor: ForceTorqueSensor) -> None:
        for name in ("write", "command", "send"):
            assert not hasattr(sensor, name), name

    def test_starts_unconfigured(self, sensor: ForceTorqueSensor) -> None:
        assert state(sensor) is Lifecycle.UNCONFIGURED

    def test_read_before_configure_raises(self, sensor: ForceTorqueSensor) -> None:
        with pytest.raises(LifecycleError):
            sensor.read()
        with pytest.raises(LifecycleError):
            sensor.read_raw()
        with pytest.raises(LifecycleError):
            sensor.tare()

    def test_read_returns_stamped_wrench(self, sensor: ForceTorqueSensor) -> None:
        sensor.configure()
        assert state(sensor) is Lifecycle.INACTIVE
        self.settle(sensor)
        w = sensor.read()
        assert isinstance(w, Wrench)
        assert w.force_n.shape == (3,)
        assert w.torque_nm.shape == (3,)
        assert np.all(np.isfinite(w.force_n))
        assert np.all(np.isfinite(w.torque_nm))
        assert math.isfinite(w.stamp_s)
        raw = sensor.read_raw()
        assert math.isfinite(raw.stamp_s)

    def test_stamp_never_goes_back(self, sensor: ForceTorqueSensor) -> None:
        sensor.configure()
        self.settle(sensor)
        first = sensor.read().stamp_s
        self.settle(sensor)
        assert sensor.read().stamp_s >= first

    def test_never_read_is_nan(self, sensor: ForceTorqueSensor) -> None:
        w = Wrench()
        assert np.all(np.isnan(w.force_n))
        assert np.all(np.isnan(w.torque_nm))
        assert math.isnan(w.stamp_s)

    def test_silent_sensor_reads_nan_and_refuses_tare(self) -> None:
        sensor = self.silent_sensor()
        try:
            sensor.configure()
            w = sensor.read()
            assert np.all(np.isnan(w.force_n))
            assert np.all(np.isnan(w.torque_nm))
            assert math.isnan(w.stamp_s)
            with pytest.raises(HalError, match="tare"):
                sensor.tare(3)
            np.testing.assert_array_equal(sensor.bias_force_n, np.zeros(3))
            np.testing.assert_array_equal(sensor.bias_torque_nm, np.zeros(3))
        finally:
            sensor.close()

    def test_tare_zeroes_a_constant_load(self, sensor: ForceTorqueSensor) -> None:
        sensor.configure()
        self.settle(sensor)
        raw = sensor.read_raw()
        raw_force, raw_torque = raw.force_n.copy(), raw.torque_nm.copy()
        bias_f, bias_t = sensor.tare(self.tare_samples)
        assert bias_f.shape == (3,)
        assert bias_t.shape == (3,)
        w = sensor.read()
        np.testing.assert_allclose(w.force_n, 0.0, atol=self.tare_tolerance_n)
        np.testing.assert_allclose(w.torque_nm, 0.0, atol=self.tare_tolerance_nm)
        # Tare changes the tared reading only, never the raw one.
        raw = sensor.read_raw()
        np.testing.assert_allclose(raw.force_n, raw_force, atol=self.tare_tolerance_n)
        np.testing.assert_allclose(raw.torque_nm, raw_torque, atol=self.tare_tolerance_nm)

    @pytest.mark.parametrize("samples", [0, -1])
    def test_tare_needs_a_sample(self, sensor: ForceTorqueSensor, samples: int) -> None:
        sensor.configure()
        with pytest.raises(ValueError, match="sample"):
            sensor.tare(samples)
        np.testing.assert_array_equal(sensor.bias_force_n, np.zeros(3))

    def test_activate_and_close(self, sensor: ForceTorqueSensor) -> None:
        with pytest.raises(LifecycleError):
            sensor.activate()
        sensor.configure()
        sensor.activate()
        assert state(sensor) is Lifecycle.ACTIVE
        sensor.read()
        sensor.close()
        assert state(sensor) is Lifecycle.UNCONFIGURED
        with pytest.raises(LifecycleError):
            sensor.read()

    def test_hal_error_in_hook_gives_fault_then_recover(self, sensor: ForceTorqueSensor) -> None:
        sensor.configure()
        self.break_next_read(sensor)
        with pytest.raises(HalError) as info:
            sensor.read()
        assert state(sensor) is Lifecycle.FAULT
        assert sensor.fault_reason == str(info.value)
        with pytest.raises(LifecycleError):
            sensor.read()
        sensor.recover()
        assert state(sensor) is Lifecycle.INACTIVE
        assert sensor.fault_reason is None
        self.settle(sensor)
        assert math.isfinite(sensor.read().stamp_s)


def check_a_stalled_reader_is_not_a_silent_sensor(sensor: Any, silent_words: str) -> None:
    """The reader (or poller) thread of a configured serial F/T ``sensor`` (stale timeout
    0.5 s) stops looking at the port, as a host stall does, while frames wait: reads keep
    the newest sample, stamp unchanged, up to twice the stale timeout; then the silence is
    the sensor's (``silent_words`` in the error).  Closes the sensor."""
    try:
        sensor._stop.set()
        assert sensor._thread is not None
        sensor._thread.join(1.0)
        stopped = time.monotonic()
        last = sensor.read().stamp_s
        time.sleep(0.6)  # past the stale timeout, well within twice it
        assert sensor.read().stamp_s == last  # the newest sample, its stamp unchanged
        assert sensor.stalls_forgiven >= 1
        time.sleep(max(0.0, stopped + 1.1 - time.monotonic()))
        with pytest.raises(CommunicationError, match=silent_words):
            sensor.read()
    finally:
        sensor.close()
