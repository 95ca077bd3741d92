"""Thermal and overload protection: thresholds, hysteresis, the derate factor, error flags,
the ``[protection]`` table, the safety stage's speed scale, and a closed loop on the sim where
a knee servo heats up (warn, then derate, then stop: hold, then torque off)."""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from robot_runtime.control.paper import PaperController
from robot_runtime.control.params import ControllerParams, load_params
from robot_runtime.description import RobotDescription, load_description
from robot_runtime.errors import ConfigError
from robot_runtime.hal import JointStates, Lifecycle
from robot_runtime.loop import TruthSample, run_closed_loop
from robot_runtime.model.sagittal import SagittalModel
from robot_runtime.protection import Level, Protection, ProtectionLimits, family_of
from robot_runtime.safety import SafetyLimits, SafetyStage
from sim_backend.backend import SimPlant, make_sim
from sim_backend.operator import OperatorProfile

FloatArray = NDArray[np.float64]
ROOT = Path(__file__).resolve().parents[1]
XL430 = ProtectionLimits.for_model("XL430-W250")


@functools.cache
def _small14() -> RobotDescription:
    return load_description("small14")


@functools.cache
def _params() -> ControllerParams:
    return load_params("small14")


def states(n: int, temp: float = 40.0, load: float = 0.1, flags: int = 0) -> JointStates:
    js = JointStates.empty(n)
    js.temperature_c[:] = temp
    js.load_ratio[:] = load
    js.error_flags[:] = flags
    return js


def one_joint(limits: ProtectionLimits = XL430) -> Protection:
    return Protection(("J3",), limits, ("left knee",))


def feed(p: Protection, t: float, temp: float, load: float = 0.1, flags: int = 0) -> Level:
    s = p.update(t, states(1, temp, load, flags))
    return Level(int(s.levels[0]))


# --------------------------------------------------------------------------- limits


def test_defaults_from_the_vendor_limits() -> None:
    assert family_of("XL430-W250-T") == "XL430" and family_of("xl330-m288") == "XL330"
    assert family_of("MX-28") is None
    assert (XL430.shutdown_c, XL430.temp_warn_c, XL430.temp_derate_c, XL430.temp_stop_c) == (
        72.0,
        57.0,
        64.0,
        69.0,
    )
    xl330 = ProtectionLimits.for_model("XL330-M288-T")
    assert (xl330.shutdown_c, xl330.temp_stop_c) == (70.0, 67.0)
    generic = ProtectionLimits.for_model(None)
    assert generic.model == "generic" and generic.shutdown_c == 70.0


def test_inconsistent_limits_refused() -> None:
    with pytest.raises(ValueError, match="temp_stop_c"):
        ProtectionLimits(temp_stop_c=80.0)  # above the shutdown
    with pytest.raises(ValueError, match="load_derate"):
        ProtectionLimits(load_derate=0.5)  # below load_warn


def test_from_description_uses_the_servo_model_and_labels() -> None:
    p = Protection.from_description(_small14())
    assert p.limits[0] == XL430
    assert p.name(2) == "J3 (left knee)"


# --------------------------------------------------------------------------- levels


def test_levels_at_each_threshold() -> None:
    for temp, level in ((56.9, Level.OK), (57.0, Level.WARN), (64.0, Level.DERATE)):
        assert feed(one_joint(), 0.0, temp) is level, temp
    p = one_joint()
    s = p.update(0.0, states(1, 69.0))
    assert s.stop and s.levels[0] == Level.STOP and s.speed_scale[0] == 0.0
    assert s.stop_reason is not None and "J3 (left knee) at 69.0 °C" in s.stop_reason
    assert "72 °C" in s.stop_reason
    assert [e.event for e in s.events] == ["protection_stop"]


def test_derate_factor_is_linear_between_derate_and_stop() -> None:
    for temp, scale in ((60.0, 1.0), (64.0, 1.0), (66.5, 0.5), (68.0, 0.2)):
        p = one_joint()
        assert p.update(0.0, states(1, temp)).speed_scale[0] == pytest.approx(scale), temp


def test_derate_message_in_words() -> None:
    s = one_joint().update(1.0, states(1, 68.0))
    (ev,) = s.events
    assert ev.joint == "J3" and ev.level is Level.DERATE and ev.value == 68.0
    assert ev.message == (
        "J3 (left knee) at 68.0 °C: derating to 20 % speed; the servo shuts itself down at 72 °C"
    )


def test_levels_have_hysteresis() -> None:
    p = one_joint()  # 2 °C of hysteresis
    assert feed(p, 0.0, 64.0) is Level.DERATE
    assert feed(p, 1.0, 62.5) is Level.DERATE  # less than 2 °C below: stays
    assert feed(p, 2.0, 61.9) is Level.WARN
    assert feed(p, 3.0, 55.5) is Level.WARN
    assert feed(p, 4.0, 54.9) is Level.OK
    assert p.state.events[0].message == "J3 (left knee) at 54.9 °C: back to normal"


def test_a_value_hovering_at_a_threshold_does_not_chatter() -> None:
    p = one_joint()
    scales, n_events = [], 0
    for k in range(200):
        temp = 66.5 + (0.3 if k % 2 else -0.3)  # noise around 66.5 °C
        s = p.update(k * 0.005, states(1, temp))
        scales.append(float(s.speed_scale[0]))
        n_events += len(s.events)
    assert n_events == 1  # derate, once
    assert len(set(scales[1:])) == 1  # the factor settled at the hottest reading's
    assert scales[-1] == pytest.approx((69.0 - 66.8) / 5.0)


def test_derate_factor_recovers_only_past_the_hysteresis() -> None:
    p = one_joint()
    assert p.update(0.0, states(1, 67.0)).speed_scale[0] == pytest.approx(0.4)
    assert p.update(1.0, states(1, 66.0)).speed_scale[0] == pytest.approx(0.4)  # 1 °C cooler
    # 3 °C cooler: rises to the factor of 2 °C above the reading (66 °C)
    assert p.update(2.0, states(1, 64.0)).speed_scale[0] == pytest.approx(0.6)
    assert p.update(3.0, states(1, 60.0)).speed_scale[0] == 1.0


def test_stop_latches_until_reset() -> None:
    p = one_joint()
    assert feed(p, 0.0, 69.5) is Level.STOP
    assert feed(p, 1.0, 40.0) is Level.STOP and p.state.stop and not p.state.events
    p.reset()
    assert feed(p, 2.0, 40.0) is Level.OK and not p.state.stop


def test_nan_readings_change_nothing() -> None:
    p = one_joint()
    feed(p, 0.0, 66.5)
    s = p.update(1.0, states(1, float("nan"), float("nan")))
    assert s.levels[0] == Level.DERATE and s.speed_scale[0] == pytest.approx(0.5)
    assert not s.events


def test_load_is_filtered_then_derates_and_stops() -> None:
    p = one_joint()  # load filtered over 1 s
    dt = 0.005
    t = 0.0
    for _ in range(10):  # a 50 ms spike at 120 % of stall is not an overload
        t += dt
        assert feed(p, t, 40.0, load=1.2) is Level.OK
    levels = []
    for _ in range(int(5.0 / dt)):  # 80 % held for 5 s
        t += dt
        levels.append(feed(p, t, 40.0, load=0.8))
    assert levels[-1] is Level.DERATE and Level.WARN in levels
    assert p.state.speed_scale[0] == pytest.approx((0.95 - 0.8) / 0.2, abs=0.03)  # ~settled
    for _ in range(int(5.0 / dt)):
        t += dt
        level = feed(p, t, 40.0, load=1.0)
    assert level is Level.STOP
    assert p.state.stop_reason is not None and "stall torque" in p.state.stop_reason


def test_worst_of_temperature_and_load() -> None:
    p = Protection(("J1", "J2"), XL430)
    js = states(2, 40.0, 0.1)
    js.temperature_c[1] = 67.0
    s = p.update(0.0, js)
    assert list(s.levels) == [Level.OK, Level.DERATE]
    assert list(s.speed_scale) == pytest.approx([1.0, 0.4])


def test_hardware_error_flag_is_a_stop_with_the_recovery() -> None:
    p = Protection(("J1", "J7"), XL430, ("left hip roll", "left elbow"))
    js = states(2)
    js.error_flags[1] = 0x24
    s = p.update(0.0, js)
    assert s.stop and list(s.levels) == [Level.OK, Level.STOP]
    (ev,) = s.events
    assert ev.event == "servo_error" and ev.joint == "J7"
    assert s.stop_reason == ev.message
    assert "J7 (left elbow)" in ev.message and "overheating, overload, 0x24" in ev.message
    assert "torque is off" in ev.message
    assert "reboot the servo (power-cycle, or the Dynamixel Reboot instruction)" in ev.message
    assert not p.update(1.0, js).events  # reported once


def test_wrong_length_refused() -> None:
    with pytest.raises(ValueError, match="readings"):
        one_joint().update(0.0, states(2))
    with pytest.raises(ValueError, match="limits"):
        Protection(("J1", "J2"), (XL430,))


# --------------------------------------------------------------------------- [protection]


def _robot_with(tmp_path: Path, table: str) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text((ROOT / "configs/robots/small14.toml").read_text() + "\n" + table)
    return path


def test_protection_table_overrides_the_defaults(tmp_path: Path) -> None:
    d = load_description(
        str(_robot_with(tmp_path, "[protection]\ntemp_stop_c = 68.0\nload_filter_s = 0.5\n"))
    )
    assert d.protection is not None
    assert d.protection.model == "XL430-W250"
    assert d.protection.temp_stop_c == 68.0 and d.protection.load_filter_s == 0.5
    assert d.protection.temp_derate_c == 64.0  # the model's default
    assert Protection.from_description(d).limits[0] == d.protection
    assert load_description("small14").protection is None


def test_protection_table_model_picks_the_family(tmp_path: Path) -> None:
    d = load_description(str(_robot_with(tmp_path, '[protection]\nmodel = "XL330-M288"\n')))
    assert d.protection is not None and d.protection.shutdown_c == 70.0


@pytest.mark.parametrize(
    ("table", "key", "words"),
    [
        ("temp_stop = 60.0", "protection.temp_stop", "unknown key"),
        ("temp_stop_c = 75.0", "protection.temp_stop_c", "<= shutdown_c"),
        ('load_warn = "high"', "protection.load_warn", "must be a number"),
        ("load_filter_s = -1.0", "protection.load_filter_s", "must be >= 0"),
        ("temp_warn_c = 66.0", "protection.temp_warn_c", "temp_warn_c (66.0) < temp_derate_c"),
    ],
)
def test_protection_table_errors_name_file_key_value(
    tmp_path: Path, table: str, key: str, words: str
) -> None:
    path = _robot_with(tmp_path, "[protection]\n" + table + "\n")
    with pytest.raises(ConfigError) as info:
        load_description(str(path))
    err = info.value
    assert err.path == str(path) and err.key == key, str(err)
    assert words in str(err) and table.split(" = ")[1].strip('"') in str(err)


# --------------------------------------------------------------------------- safety stage


def _stage() -> SafetyStage:
    n = 3
    lim = SafetyLimits(("a", "b", "c"), np.full(n, -1.0), np.full(n, 1.0), np.full(n, 2.0))
    stage = SafetyStage(lim)
    stage.resync(np.zeros(n))
    return stage


def test_speed_scale_scales_the_step_limit_and_is_clamped() -> None:
    stage = _stage()
    buf = stage.speed_scale
    stage.set_speed_scale(np.array([1.5, 0.5, -1.0]))
    assert stage.speed_scale is buf  # written in place
    assert list(stage.speed_scale) == [1.0, 0.5, 0.0]
    sent = stage.apply(np.ones(3), 0.1)  # full step 0.2 rad
    assert list(sent) == pytest.approx([0.2, 0.1, 0.0])


def test_speed_scale_default_is_one_and_bad_input_refused() -> None:
    stage = _stage()
    assert list(stage.speed_scale) == [1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="one per joint"):
        stage.set_speed_scale(np.ones(2))
    with pytest.raises(ValueError, match="NaN"):
        stage.set_speed_scale(np.array([1.0, np.nan, 1.0]))
    assert list(stage.speed_scale) == [1.0, 1.0, 1.0]


# --------------------------------------------------------------------------- closed loop


class HeatingKnee:
    """A plant whose J3 servo heats at ``rate_c_per_s`` from ``t0_s`` (sim time)."""

    def __init__(
        self, plant: SimPlant, set_temp: Callable[[str, float], None], t0_s: float, rate: float
    ) -> None:
        self.plant = plant
        self.set_temp = set_temp
        self.t0_s = t0_s
        self.rate = rate

    @property
    def time_s(self) -> float:
        return self.plant.time_s

    def advance(self, dt: float) -> None:
        self.plant.advance(dt)
        t = self.plant.time_s
        if t >= self.t0_s:
            self.set_temp("J3", 50.0 + self.rate * (t - self.t0_s))

    def truth(self, out: TruthSample) -> None:
        self.plant.truth(out)


def test_closed_loop_warn_derate_then_stop_hold_and_torque_off() -> None:
    d = _small14()
    dt = 0.005
    controller = PaperController(SagittalModel.from_description(d), _params())
    sim = make_sim(d, controller, OperatorProfile(), dt)
    plant = HeatingKnee(sim.plant, sim.bus.set_temperature, 0.5, 10.0)  # 50 °C at 0.5 s
    i = d.joint_names.index("J3")
    scale: list[float] = []
    result = run_closed_loop(
        d,
        _params(),
        sim.body,
        plant,
        sim.mount,
        4.0,
        dt,
        controller=controller,
        on_tick=lambda row: scale.append(float(sim.body.safety.speed_scale[i])),
        protection=Protection.from_description(d),
    )
    names = [e[1] for e in result.events]
    prot = [e for e in result.events if e[1].startswith("protection_")]
    assert [e[1] for e in prot] == ["protection_warn", "protection_derate", "protection_stop"]
    assert all("J3 (left knee)" in e[2] for e in prot)
    assert "derating to" in prot[1][2] and "72 °C" in prot[1][2]
    # the commanded speed limit of J3 fell while derating, the others' stayed whole
    assert scale[0] == 1.0 and 0.0 < min(scale) < 0.2
    assert all(a >= b for a, b in itertools.pairwise(scale))
    assert float(sim.body.safety.speed_scale[i]) == 0.0
    others = np.delete(sim.body.safety.speed_scale, i)
    assert np.all(others == 1.0)
    # stop at 69 °C, before the servo's own latch (the sim latches at 70 °C)
    assert result.fault is not None and "protection" in result.fault and "J3" in result.fault
    assert result.fell is None
    assert not sim.bus.latched_flags.any()
    assert names.index("protection_stop") < names.index("hold") < names.index("torque_off")
    assert "end of run after a hold" in result.events[-1][2]
    assert "estop" not in names
    assert sim.bus.state is Lifecycle.INACTIVE and not sim.bus.torque_enabled.any()
    # 50 -> 69 °C at 10 °C/s from 0.5 s of sim time (0.1 s of it is the tare)
    assert result.column("t")[-1] == pytest.approx(0.5 + 1.9 - 0.1, abs=0.02)
