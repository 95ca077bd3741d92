"""Bad input: every config error names the file, the dotted key and the value; the CLI exits 2.

Each bad file is the real config (``configs/...``) with one line changed, so the test fails
when the check in question is removed, not because some other part of the file is off.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from robot_runtime.cli import main
from robot_runtime.control.params import load_params
from robot_runtime.description import load_description
from robot_runtime.errors import ConfigError, UnknownNameError
from robot_runtime.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
ROBOT = CONFIGS / "robots" / "paper_humanoid.toml"
CONTROLLER = CONFIGS / "controllers" / "paper_table2.toml"
SCENARIO = CONFIGS / "scenarios" / "paper.toml"

Loader = Callable[[str], object]


def mutate(text: str, section: str, key: str, value: str | None) -> str:
    """Replace (``value``) or delete (``None``) the line ``key = ...`` of table ``[section]``."""
    lines = text.splitlines()
    header = f"[{section}]"
    inside = False
    for i, line in enumerate(lines):
        stripped = line.strip()
        if stripped.startswith("["):
            inside = stripped.split("#")[0].strip() == header
            continue
        if inside and re.match(rf"{re.escape(key)}\s*=", stripped):
            if value is None:
                del lines[i]
            else:
                lines[i] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
    raise AssertionError(f"{section}.{key} not found: the test's base config changed")


def write(tmp_path: Path, source: Path, text: str) -> Path:
    path = tmp_path / source.name
    path.write_text(text)
    return path


def raised(loader: Loader, path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        loader(str(path))
    return info.value


def test_base_configs_load() -> None:
    """The unmutated files load: every failure below is caused by the one changed line."""
    assert load_description(str(ROBOT)).total_mass_kg == pytest.approx(129.8)
    assert load_params(str(CONTROLLER)).step_time == 3.0
    assert load_scenario(str(SCENARIO)).duration_s == 60.0


# --------------------------------------------------------------------------- bad values
CASES = [
    # (file, loader, section, key, new value, dotted key in the message, value in the message)
    (ROBOT, load_description, "links.shank", "mass_kg", "-1.0", "links.shank.mass_kg", "-1.0"),
    (ROBOT, load_description, "links.thigh", "mass_kg", "nan", "links.thigh.mass_kg", "nan"),
    (ROBOT, load_description, "links.thigh", "length_m", "inf", "links.thigh.length_m", "inf"),
    (ROBOT, load_description, "links.trunk", "mass_kg", "-inf", "links.trunk.mass_kg", "-inf"),
    (ROBOT, load_description, "links.thigh", "mass_kg", '"11.5"', "links.thigh.mass_kg", "11.5"),
    (ROBOT, load_description, "foot", "length_m", "0.0", "foot.length_m", "0.0"),
    (ROBOT, load_description, "robot", "gravity_mps2", "true", "robot.gravity_mps2", "True"),
    (
        ROBOT,
        load_description,
        "links.upper_arm",
        "inertia_kgm2",
        "[0.46513, nan, 0.0]",
        "links.upper_arm.inertia_kgm2[1]",
        "nan",
    ),
    (CONTROLLER, load_params, "arm", "damping_nspm", "[8.0, -8.0]", "arm.damping_nspm[1]", "-8.0"),
    (CONTROLLER, load_params, "evaluation", "k_z_npm", "nan", "evaluation.k_z_npm", "nan"),
    (CONTROLLER, load_params, "step", "time_s", "inf", "step.time_s", "inf"),
    (CONTROLLER, load_params, "step", "length_m", '"0.3"', "step.length_m", "0.3"),
    (CONTROLLER, load_params, "arm", "law", '"eq3"', "arm.law", "eq3"),
    (CONTROLLER, load_params, "filters", "force_tau_s", "-0.05", "filters.force_tau_s", "-0.05"),
    (SCENARIO, load_scenario, "scenario", "duration_s", "-1.0", "scenario.duration_s", "-1.0"),
    (SCENARIO, load_scenario, "scenario", "duration_s", "nan", "scenario.duration_s", "nan"),
    (
        SCENARIO,
        load_scenario,
        "scenario",
        "control_rate_hz",
        "inf",
        "scenario.control_rate_hz",
        "inf",
    ),
    (SCENARIO, load_scenario, "scenario", "duration_s", '"60"', "scenario.duration_s", "60"),
    (
        SCENARIO,
        load_scenario,
        "task",
        "tip_velocity_mps",
        "[nan, 0.0]",
        "task.tip_velocity_mps[0]",
        "nan",
    ),
    (SCENARIO, load_scenario, "force", "profile", '"sine"', "force.profile", "sine"),
]


@pytest.mark.parametrize(
    ("source", "loader", "section", "key", "value", "dotted", "shown"),
    CASES,
    ids=[f"{c[0].stem}:{c[5]}={c[4]}" for c in CASES],
)
def test_bad_value_names_file_key_and_value(
    tmp_path: Path,
    source: Path,
    loader: Loader,
    section: str,
    key: str,
    value: str,
    dotted: str,
    shown: str,
) -> None:
    path = write(tmp_path, source, mutate(source.read_text(), section, key, value))
    err = raised(loader, path)
    msg = str(err)
    assert str(path) in msg
    assert dotted in msg
    assert shown in msg
    assert err.path == str(path)
    assert err.key == dotted


@pytest.mark.parametrize(
    ("source", "loader", "section", "key", "dotted"),
    [
        (ROBOT, load_description, "links.thigh", "mass_kg", "links.thigh.mass_kg"),
        (ROBOT, load_description, "robot", "name", "robot.name"),
        (CONTROLLER, load_params, "evaluation", "k_z_npm", "evaluation.k_z_npm"),
        (SCENARIO, load_scenario, "scenario", "duration_s", "scenario.duration_s"),
    ],
)
def test_missing_required_value(
    tmp_path: Path, source: Path, loader: Loader, section: str, key: str, dotted: str
) -> None:
    path = write(tmp_path, source, mutate(source.read_text(), section, key, None))
    err = raised(loader, path)
    msg = str(err)
    assert str(path) in msg
    assert dotted in msg
    assert "missing" in msg


def insert(text: str, section: str, line: str) -> str:
    """Add ``line`` just below the header ``[section]``."""
    header = f"[{section}]"
    lines = text.splitlines()
    for i, existing in enumerate(lines):
        if existing.split("#")[0].strip() == header:
            lines.insert(i + 1, line)
            return "\n".join(lines) + "\n"
    raise AssertionError(f"[{section}] not found: the test's base config changed")


@pytest.mark.parametrize(
    ("source", "loader", "section", "line", "dotted", "shown"),
    [
        (ROBOT, load_description, "links.thigh", "mas_kg = 11.5", "links.thigh.mas_kg", "11.5"),
        (CONTROLLER, load_params, "step", "tme_s = 3.25", "step.tme_s", "3.25"),
        (SCENARIO, load_scenario, "scenario", 'clok = "lockstep"', "scenario.clok", "lockstep"),
    ],
)
def test_unknown_key_names_file_key_and_value(
    tmp_path: Path,
    source: Path,
    loader: Loader,
    section: str,
    line: str,
    dotted: str,
    shown: str,
) -> None:
    """A misspelt key added beside the real ones: refused, with file, key and value named."""
    path = write(tmp_path, source, insert(source.read_text(), section, line))
    err = raised(loader, path)
    msg = str(err)
    assert str(path) in msg
    assert dotted in msg
    assert "unknown" in msg
    assert shown in msg, f"the unknown key's value is not shown: {msg!r}"


@pytest.mark.parametrize(
    ("source", "loader"),
    [(ROBOT, load_description), (CONTROLLER, load_params), (SCENARIO, load_scenario)],
)
def test_malformed_toml(tmp_path: Path, source: Path, loader: Loader) -> None:
    lines = source.read_text().splitlines()
    target = next(i for i, line in enumerate(lines) if re.match(r"\w+\s*=", line))
    lines[target] = lines[target] + " ]["  # garbage after a value
    path = write(tmp_path, source, "\n".join(lines) + "\n")
    err = raised(loader, path)
    msg = str(err)
    assert str(path) in msg
    assert "malformed" in msg
    assert f"line {target + 1}" in msg  # the parser's position is kept


@pytest.mark.parametrize(
    ("loader", "known"),
    [(load_description, "paper_humanoid"), (load_params, "paper_table2"), (load_scenario, "paper")],
)
def test_unknown_name_lists_known_names(loader: Loader, known: str) -> None:
    with pytest.raises(UnknownNameError) as info:
        loader("no_such_config_xyz")
    msg = str(info.value)
    assert "no_such_config_xyz" in msg
    assert "known" in msg
    assert known in msg


def test_missing_file_path(tmp_path: Path) -> None:
    path = tmp_path / "absent.toml"
    with pytest.raises(ConfigError) as info:
        load_description(str(path))
    assert str(path) in str(info.value)


@pytest.mark.parametrize("single", ["3.0", "3.5"])
def test_single_support_not_shorter_than_step_time(tmp_path: Path, single: str) -> None:
    text = mutate(CONTROLLER.read_text(), "step", "single_support_s", single)
    path = write(tmp_path, CONTROLLER, text)
    err = raised(load_params, path)
    msg = str(err)
    assert str(path) in msg
    assert "step.single_support_s" in msg
    assert single in msg


def test_single_support_just_shorter_is_accepted(tmp_path: Path) -> None:
    text = mutate(CONTROLLER.read_text(), "step", "single_support_s", "2.99")
    params = load_params(str(write(tmp_path, CONTROLLER, text)))
    assert params.single_support_time == 2.99
    assert params.phase_i_time + params.phase_iii_time == pytest.approx(0.01)


def test_force_window_must_be_ordered(tmp_path: Path) -> None:
    text = SCENARIO.read_text().replace(
        'profile = "none"', 'profile = "none"\nstart_s = 5.0\nend_s = 2.0'
    )
    path = write(tmp_path, SCENARIO, text)
    err = raised(load_scenario, path)
    assert "force.end_s" in str(err)
    assert "2.0" in str(err)


# --------------------------------------------------------------------------- command line
def check_one_line_error(capsys: pytest.CaptureFixture[str], *needles: str) -> None:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("robot-runtime: error: ")
    assert "Traceback" not in captured.err
    for needle in needles:
        assert needle in lines[0]
    assert captured.out == ""


def test_cli_unknown_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["sim", "--scenario", "nope", "--out", str(out)]) == 2
    check_one_line_error(capsys, "nope", "paper_backward")
    assert not out.exists()


def test_cli_negative_duration_in_scenario_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, SCENARIO, mutate(SCENARIO.read_text(), "scenario", "duration_s", "-5.0"))
    out = tmp_path / "out"
    assert main(["sim", "--scenario", str(path), "--out", str(out)]) == 2
    check_one_line_error(capsys, str(path), "scenario.duration_s", "-5.0")
    assert not out.exists()


def test_cli_scenario_naming_unknown_robot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = mutate(SCENARIO.read_text(), "scenario", "robot", '"robo_nobody"')
    path = write(tmp_path, SCENARIO, text)
    assert main(["sim", "--scenario", str(path), "--out", str(tmp_path / "out")]) == 2
    check_one_line_error(capsys, "robo_nobody", "paper_humanoid")


def test_cli_negative_duration_argument(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["sim", "--scenario", "paper", "--duration", "-1", "--out", str(tmp_path / "o")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--duration" in err
    assert "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("bad", ["0", "nan", "inf", "abc"])
def test_cli_bad_duration_argument(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["sim", "--duration", bad])
    assert info.value.code == 2
    assert "--duration" in capsys.readouterr().err


def test_cli_malformed_robot_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, ROBOT, ROBOT.read_text().replace("[links.thigh]", "[links.thigh"))
    out = tmp_path / "out"
    assert main(["sim", "--robot", str(path), "--duration", "1", "--out", str(out)]) == 2
    check_one_line_error(capsys, str(path), "malformed")
    assert not out.exists()


def test_cli_robot_file_with_bad_value(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, ROBOT, mutate(ROBOT.read_text(), "links.shank", "mass_kg", "-1.0"))
    assert main(["sim", "--robot", str(path), "--duration", "1", "--out", str(tmp_path)]) == 2
    check_one_line_error(capsys, str(path), "links.shank.mass_kg", "-1.0")


def test_cli_subprocess_unknown_scenario(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "robot_runtime", "sim", "--scenario", "nope"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.startswith("robot-runtime: error: ")
    assert "nope" in proc.stderr
    assert not (tmp_path / "results").exists()
