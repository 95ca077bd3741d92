"""The wheel works outside the repository: built, installed into a clean venv, run from elsewhere.

A user who installs the package (not the checkout) gets the named configs from inside the wheel
(``robot_runtime/_configs``), so nothing may reach back into the source tree: the commands run in
a folder that is neither the repository nor below it, with the repository off ``sys.path``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ROBOT_RUNTIME_CONFIGS")}
    return subprocess.run(
        cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )


@pytest.mark.slow
def test_the_wheel_runs_from_a_clean_venv_in_another_folder(tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    built = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--disable-pip-version-check",
            "-q",
            "-w",
            str(dist),
            str(REPO),
        ],
        cwd=tmp_path,
        timeout=300,
    )
    assert built.returncode == 0, built.stderr
    wheels = sorted(dist.glob("robot_runtime-*.whl"))
    assert len(wheels) == 1, list(dist.iterdir())

    env_dir = tmp_path / "clean-venv"
    venv.EnvBuilder(with_pip=True, system_site_packages=False).create(env_dir)
    py = env_dir / "bin" / "python"
    # The runtime's dependencies from the lock (hash-checked), then the wheel itself.
    deps = _run(
        [
            str(py),
            "-m",
            "pip",
            "install",
            "-q",
            "--disable-pip-version-check",
            "--require-hashes",
            "--no-deps",
            "-r",
            str(REPO / "requirements.lock"),
        ],
        cwd=tmp_path,
        timeout=900,
    )
    assert deps.returncode == 0, deps.stderr[-3000:]
    wheel = [str(wheels[0])]
    inst = _run(
        [str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", "--no-deps", *wheel],
        cwd=tmp_path,
        timeout=300,
    )
    assert inst.returncode == 0, inst.stderr

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = _run(
        [str(py), "-c", "import robot_runtime; print(robot_runtime.__file__)"], elsewhere, 60
    )
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(env_dir), where.stdout

    exe = str(env_dir / "bin" / "robot-runtime")
    configs = _run([exe, "configs"], elsewhere, 120)
    assert configs.returncode == 0, configs.stderr
    assert "push_forward" in configs.stdout and "small14" in configs.stdout, configs.stdout

    out = elsewhere / "out"
    sim = _run(
        [exe, "sim", "--scenario", "push_forward", "--no-plots", "--out", str(out)], elsewhere, 600
    )
    assert sim.returncode == 0, sim.stdout + sim.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["step_count"] >= 1, summary
