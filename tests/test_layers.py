"""The import rules of docs/architecture.md, checked on the source of every module."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("robot_runtime", "drivers", "calib", "sim_backend")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


# Modules with no clock, no randomness, no I/O and no transport: the tick's code.
PURE = ("robot_runtime/model/", "robot_runtime/control/")
PURE_FORBIDDEN = (
    "time", "os", "random", "socket", "io", "logging", "threading", "subprocess", "pathlib",
    "serial", "can", "zenoh", "rerun", "matplotlib", "mujoco", "sim_backend", "drivers", "calib",
    "robot_runtime.runner", "robot_runtime.report", "robot_runtime.cli", "robot_runtime.analysis",
)  # fmt: skip


def _top(name: str) -> str:
    return name.split(".")[0]


@pytest.mark.parametrize("path", [p for pkg in PACKAGES for p in _modules(pkg)], ids=str)
def test_import_rules(path: Path) -> None:
    rel = path.relative_to(ROOT).as_posix()
    names = _imports(path)
    if rel.startswith(PURE):
        bad = sorted(n for n in names if n in PURE_FORBIDDEN or _top(n) in PURE_FORBIDDEN)
        assert not bad, f"{rel} is tick code and must not import {bad}"
    if rel.startswith("robot_runtime/") and rel != "robot_runtime/cli.py":
        backends = sorted(n for n in names if _top(n) in ("sim_backend", "drivers"))
        assert not backends, f"{rel} imports {backends}: backends go through registry.py"
    if rel.startswith("sim_backend/"):
        assert not any(_top(n) == "drivers" for n in names), f"{rel} imports drivers"
    if "matplotlib" in {_top(n) for n in names}:
        assert rel == "robot_runtime/report.py", f"{rel}: only report.py may import matplotlib"
    for lib, owners in (
        ("zenoh", ("robot_runtime/transport",)),
        ("rerun", ("robot_runtime/telemetry", "robot_runtime/dashboard")),
    ):
        if lib in {_top(n) for n in names}:
            assert rel.startswith(owners), f"{rel}: only {owners} may import {lib}"


def test_rules_can_fail(tmp_path: Path) -> None:
    """The checker sees a forbidden import (so a green run means something)."""
    bad = tmp_path / "m.py"
    bad.write_text("import time\nfrom zenoh import Session\n")
    assert {"time", "zenoh"} <= _imports(bad)
