"""The deployments of ``docs/deploy.md`` and the README as a user runs them: separate
processes, started one after the other with a pause between them, on 127.0.0.1 only.

- the secure set: ``zenoh-certs``, then the body with only ``--zenoh-config body.json5`` and
  brain, ``status``, ``estop``, ``enable`` and the dashboard with only their own zenoh file (no
  ``--listen``, no ``--connect``: the endpoints come from the files);
- ``brain`` without ``--robot``: the robot is the body's (asked through its ``status``), and a
  ``--robot`` or a scenario of another robot is one clear error;
- the service commands' messages: the verdict said once, labelled with the command's name.

Every process a test starts is ended by its pid in a finally (SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from robot_runtime.remote.brain_cli import free_port

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-m", "robot_runtime"]
#: How long a body may take to print its ready line (imports MuJoCo on a loaded machine).
READY_S = 90.0
#: A pause between starting the body and typing the next command, as a user does (s).
USER_PAUSE_S = 1.0
#: Bad input is one line "within a few seconds" (3 s of connect timeout plus start-up).
BAD_INPUT_S = 12.0


def run(
    cwd: Path, *args: str, timeout: float = 90.0
) -> tuple[subprocess.CompletedProcess[str], float]:
    t0 = time.monotonic()
    done = subprocess.run(
        [*CLI, *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )
    return done, time.monotonic() - t0


class Body:
    """``robot-runtime body ARGS`` started in ``cwd``; its ready line and stderr."""

    def __init__(self, cwd: Path, *args: str) -> None:
        self.proc = subprocess.Popen(
            [*CLI, "body", *args, "--duration", "600"],
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=os.environ | {"PYTHONUNBUFFERED": "1"},
        )
        self.ready: dict[str, Any] | None = None
        self.stderr: list[str] = []
        self._got = threading.Event()
        threading.Thread(target=self._out, daemon=True).start()
        threading.Thread(target=self._err, daemon=True).start()

    def _out(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if self.ready is None and line.startswith("{"):
                self.ready = json.loads(line)
                self._got.set()
        self._got.set()

    def _err(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr.append(line.rstrip("\n"))

    def wait_ready(self) -> dict[str, Any]:
        self._got.wait(READY_S)
        assert self.ready is not None, (self.proc.poll(), self.stderr)
        assert self.ready["event"] == "ready", self.ready
        return self.ready

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10.0)


def one_error_line(done: subprocess.CompletedProcess[str], took: float, *words: str) -> str:
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    assert took < BAD_INPUT_S, took
    assert "Traceback" not in done.stderr, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------------ the secure set


def test_the_secure_set_starts_as_docs_deploy_md_says(tmp_path: Path) -> None:
    port = free_port()
    done, _ = run(tmp_path, "zenoh-certs", "--out", "certs", "--address", "127.0.0.1",
                  "--port", str(port))  # fmt: skip
    assert done.returncode == 0, done.stderr
    endpoint = f"tls/127.0.0.1:{port}"
    assert endpoint in done.stdout
    # without the fix: "Unsupported protocol: tcp" (the default --listen replaced the file's)
    body = Body(tmp_path, "--zenoh-config", "certs/body.json5", "--scenario", "stand",
                "--cmd-timeout-ms", "500")  # fmt: skip
    try:
        assert body.wait_ready()["endpoint"] == endpoint
        time.sleep(USER_PAUSE_S)
        # without the fix: "the following arguments are required: --connect"
        done, _ = run(tmp_path, "status", "--zenoh-config", "certs/brain.json5")
        assert done.returncode == 0, done.stderr
        status = json.loads(done.stdout)
        assert status["robot"] == "small14" and status["mode"] == "inactive"
        # the dashboard's credentials may not command
        done, took = run(tmp_path, "estop", "--zenoh-config", "certs/dashboard.json5")
        one_error_line(done, took, "robot-runtime: error:", "svc/estop")
        done, _ = run(tmp_path, "estop", "--zenoh-config", "certs/brain.json5")
        assert done.returncode == 0 and done.stdout.startswith("estop: ok"), done
        # refused: the verdict once (it read "enable: refused: refused: the e-stop ...")
        done, _ = run(tmp_path, "enable", "--zenoh-config", "certs/brain.json5")
        assert done.returncode == 1, done
        assert done.stdout.startswith("enable: refused: the e-stop is latched"), done.stdout
        assert done.stdout.count("refused") == 1, done.stdout
        done, _ = run(
            tmp_path, "brain", "--zenoh-config", "certs/brain.json5", "--scenario", "stand",
            "--duration", "1", "--enable", "--no-plots", "--out", "refused", timeout=120.0,
        )  # fmt: skip
        assert done.returncode == 1 and (tmp_path / "refused" / "summary.json").exists(), done
        fault = json.loads((tmp_path / "refused" / "summary.json").read_text())["fault"]
        assert "refused to enable: the e-stop is latched" in fault, fault
        assert fault.count("refused") == 1, fault
        done, _ = run(tmp_path, "clear-estop", "--zenoh-config", "certs/brain.json5")
        assert done.returncode == 0, done
        # the brain and the dashboard, each with only its own file
        dashboard = subprocess.Popen(
            [*CLI, "dashboard", "--zenoh-config", "certs/dashboard.json5", "--save",
             "watch.rrd", "--exit-after-idle", "20", "--nice", "0"],
            cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            done, _ = run(
                tmp_path, "brain", "--zenoh-config", "certs/brain.json5", "--scenario",
                "stand", "--duration", "2", "--enable", "--no-plots", "--out", "brain",
                "--state-timeout-ms", "1000", timeout=120.0,
            )  # fmt: skip
            assert done.returncode == 0, done.stderr
            summary = json.loads((tmp_path / "brain" / "summary.json").read_text())
            assert summary["status"] == "ok" and summary["robot"] == "small14"
            assert summary["link"]["commands"] >= 200, summary["link"]
        finally:
            if dashboard.poll() is None:
                os.kill(dashboard.pid, signal.SIGTERM)
            _, err = dashboard.communicate(timeout=30.0)
        # it watched the brain's telemetry through the body, at the file's endpoint
        assert f"at {endpoint}" in err and "waiting for the body" not in err, err
        assert (tmp_path / "watch.rrd").stat().st_size > 10_000
        assert re.search(r"\b[1-9]\d* rows", err), err
    finally:
        body.stop()
    assert body.proc.returncode == 0, body.stderr


# ------------------------------------------------------------- brain without --robot


@pytest.fixture(scope="module")
def small14_body(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    tmp = tmp_path_factory.mktemp("plain")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    body = Body(tmp, "--listen", endpoint, "--scenario", "push_forward", "--cmd-timeout-ms", "500")
    try:
        assert body.wait_ready()["endpoint"] == endpoint
        time.sleep(USER_PAUSE_S)
        yield tmp, endpoint
    finally:
        body.stop()


def test_the_readme_brain_command_takes_the_robot_from_the_body(
    small14_body: tuple[Path, str],
) -> None:
    tmp, endpoint = small14_body
    # the README's command, on this test's port; without the fix: "--robot is required"
    done, _ = run(
        tmp, "brain", "--connect", endpoint, "--scenario", "push_forward", "--enable",
        "--duration", "1.5", "--no-plots", "--out", "readme", "--state-timeout-ms", "1000",
        timeout=120.0,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp / "readme" / "summary.json").read_text())
    assert summary["robot"] == "small14" and summary["status"] == "ok", summary


def test_a_robot_other_than_the_bodys_is_one_clear_error(small14_body: tuple[Path, str]) -> None:
    tmp, endpoint = small14_body
    done, took = run(
        tmp, "brain", "--connect", endpoint, "--robot", "paper_humanoid", "--scenario",
        "paper_stand", "--enable", "--out", "conflict",
    )  # fmt: skip
    one_error_line(done, took, "--robot", "'paper_humanoid'", "'small14'", "robots/small14")
    # without --robot, a scenario written for another robot than the body's
    done, took = run(
        tmp, "brain", "--connect", endpoint, "--scenario", "paper_stand", "--enable",
        "--out", "conflict",
    )  # fmt: skip
    one_error_line(done, took, "paper_stand", "'paper_humanoid'", "'small14'")
    assert not (tmp / "conflict" / "summary.json").exists()


def test_a_body_alone_on_another_prefix_is_found(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    body = Body(tmp_path, "--listen", endpoint, "--robot", "small14", "--prefix", "lab/one",
                "--scenario", "stand", "--cmd-timeout-ms", "500")  # fmt: skip
    try:
        body.wait_ready()
        time.sleep(USER_PAUSE_S)
        done, _ = run(
            tmp_path, "brain", "--connect", endpoint, "--scenario", "stand", "--enable",
            "--duration", "1", "--no-plots", "--out", "found", "--state-timeout-ms", "1000",
            timeout=120.0,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        summary = json.loads((tmp_path / "found" / "summary.json").read_text())
        assert summary["status"] == "ok" and summary["link"]["commands"] >= 100
    finally:
        body.stop()


# -------------------------------------------------------------------------- messages


@pytest.mark.parametrize("command", ["status", "estop"])
def test_a_service_command_error_is_labelled_with_its_name(command: str, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    done, took = run(tmp_path, command, "--connect", endpoint)
    line = one_error_line(done, took, endpoint, f"{command}: nothing answers")
    assert "dashboard" not in line, line
