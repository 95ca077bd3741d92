"""Every sub-command's ``--help`` prints its usage and exits 0 (a user's first command)."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from robot_runtime import cli


def _subcommands() -> list[str]:
    parser = cli._parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return sorted(action.choices)
    raise AssertionError("robot-runtime has no sub-commands")


def test_there_are_subcommands_to_check() -> None:
    assert {"sim", "run", "body", "brain", "dashboard", "reset"} <= set(_subcommands())


@pytest.mark.parametrize("name", _subcommands())
def test_help_of_every_subcommand(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        cli.main([name, "--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: "), out[:200]
    assert name in out.splitlines()[0]


def test_dashboard_module_help_as_typed() -> None:
    # `python -m robot_runtime.dashboard --help` (docs/dashboard.md) parses its own options
    done = subprocess.run(
        [sys.executable, "-m", "robot_runtime.dashboard", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "--memory-limit" in done.stdout and "25%" in done.stdout
