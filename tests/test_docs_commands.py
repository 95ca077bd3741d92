"""Docs as tests: every command of README.md and of the ```sh blocks of docs/*.md, run as typed.

The convention (also in README.md, "Documentation"):

* A command a reader is told to type is in a ```sh block, one command per line (a trailing
  backslash continues it; a line starting with ``#`` is a comment). Output, usage synopses and
  diagrams go in ```text (or untagged) blocks, a synopsis starting with ``usage:``; any other
  block whose lines look like commands fails :func:`test_no_command_outside_sh_blocks`.
* ``# needs WHAT: MESSAGE`` ending a command (``# needs hardware: cannot open port
  /dev/ttyUSB0``): it needs real hardware, a LAN or a machine that the test machine is not. The
  test runs it here as typed and checks that it fails (exit status not 0) printing MESSAGE, with
  no traceback.
* ``# manual: REASON`` ending a command: not run here, because it is the suite itself or changes
  the machine (root, a firewall, a device). Only the commands of :data:`MANUAL` may say so; each
  has its own check instead.
* Every other command runs in a temporary folder laid out as a clone's root (``dev``, ``.venv``,
  ``bench``, ``tests`` and ``pyproject.toml`` linked to the repository, ``configs`` copied, HOME
  there), with ``.venv/bin`` first on PATH, standard input closed and a timeout. Its check
  asserts the exit status and one fact that would be wrong if it broke. A command that runs
  alone has its check in :data:`SINGLE`; commands of several shells run together in a flow
  (``test_flow_*``, separate processes with a person's pauses), declared in :data:`FLOWS`.

:func:`test_every_doc_command_has_a_test` fails on a doc command with no check (a new one), and
on a check whose command is no longer in the docs. Commands are compared without their
trailing comment and with runs of blanks collapsed; one that appears in several docs is run
once.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOC_FILES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

#: Fence info strings of a shell block. Other tags are not run.
SHELL_TAG = "sh"
#: First words that make a line look like a command (in a block that is not ``sh``).
COMMAND_WORDS = ("./dev", "robot-runtime", ".venv/", "python", "python3", "sudo", "pytest", "$ ")

_FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```[ \t]*$", re.S | re.M)
_NEEDS = re.compile(r"(?:^|;\s*)needs ([^:]+):\s*(.*\S)\s*$")
_MANUAL = re.compile(r"(?:^|;\s*)manual:\s*(.*\S)\s*$")


@dataclass(frozen=True, slots=True)
class DocCommand:
    """One command of a doc's ``sh`` block.

    Attributes:
        text: the command as typed (continuations joined with one blank), without its comment.
        where: ``FILE:LINE`` of its first line, relative to the repository.
        comment: its trailing comment, without the ``#`` (empty if none).
    """

    text: str
    where: str
    comment: str

    @property
    def needs(self) -> tuple[str, str] | None:
        """(what it needs, the message it fails with here), from ``# needs WHAT: MESSAGE``."""
        m = _NEEDS.search(self.comment)
        return (m.group(1).strip(), m.group(2)) if m else None

    @property
    def manual(self) -> str | None:
        """The reason of ``# manual: REASON``, else ``None``."""
        m = _MANUAL.search(self.comment)
        return m.group(1) if m else None


def split_comment(line: str) -> tuple[str, str]:
    """(the command, its trailing comment) of one shell line; a ``#`` inside quotes, or not at a
    word's start, is part of the command."""
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i].rstrip(), line[i + 1 :].strip()
    return line.rstrip(), ""


def normalize(command: str) -> str:
    """The key a command is checked by: runs of blanks collapsed to one."""
    return " ".join(command.split())


def _blocks(path: Path) -> Iterator[tuple[str, str, int]]:
    """(info string, body, line number of the body's first line) of each fenced block."""
    text = path.read_text(encoding="utf-8")
    for m in _FENCE.finditer(text):
        yield m.group(1).strip(), m.group(2), text.count("\n", 0, m.start(2)) + 1


def doc_commands(paths: list[Path] = DOC_FILES, root: Path = REPO) -> list[DocCommand]:
    """Every command of the ``sh`` blocks of ``paths`` (under ``root``), in document order."""
    found: list[DocCommand] = []
    for path in paths:
        rel = path.relative_to(root)
        for tag, body, first in _blocks(path):
            if tag != SHELL_TAG:
                continue
            pending: list[str] = []
            start = first
            for n, raw in enumerate(body.splitlines(), start=first):
                line = raw.strip()
                if not pending:
                    start = n
                    if not line or line.startswith("#"):
                        continue
                if line.endswith("\\"):
                    pending.append(line[:-1].strip())
                    continue
                pending.append(line)
                command, comment = split_comment(" ".join(pending))
                found.append(DocCommand(normalize(command), f"{rel}:{start}", comment))
                pending = []
            assert not pending, f"{rel}:{start}: a continuation line ends the block"
    return found


# ---------------------------------------------------------------------------- running


@dataclass
class Result:
    """A finished command: its exit status and its standard output and error, merged."""

    command: str
    status: int
    output: str

    def explain(self) -> str:
        tail = "\n".join(self.output.splitlines()[-40:])
        return f"`{self.command}` exited {self.status}; output (last 40 lines):\n{tail}"


def _env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PATH"] = f"{REPO / '.venv' / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["HOME"] = str(home)
    env["PYTHONUNBUFFERED"] = "1"  # a background process's lines arrive as it prints them
    env["MPLBACKEND"] = "Agg"
    env.pop("PYTEST_ADDOPTS", None)
    return env


def make_clone_root(folder: Path) -> Path:
    """Lay ``folder`` out as a clone's root: the repository's ``dev``, ``.venv``, ``bench``,
    ``tests`` and ``pyproject.toml`` linked, ``configs`` copied (commands write into it)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("dev", ".venv", "bench", "tests", "pyproject.toml"):
        (folder / name).symlink_to(REPO / name)
    shutil.copytree(REPO / "configs", folder / "configs")
    return folder


class Shell:
    """The shells of one flow (or one command), all in one clone-root folder.

    ``run`` is a command typed in a shell and waited for; ``start`` one left running in its own
    shell (read its output with ``output``), ended with ``interrupt`` (Ctrl-C). Every command
    run is remembered, so a flow can check it ran exactly what it declares.
    """

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.env = _env(folder)
        self.ran: list[str] = []
        self._procs: dict[str, tuple[subprocess.Popen[bytes], Path]] = {}
        self._logs = 0

    def run(self, command: str, timeout_s: float = 240.0) -> Result:
        """Type ``command`` and wait for it (killed, and the test failed, after ``timeout_s``)."""
        self.ran.append(command)
        proc = subprocess.Popen(
            ["bash", "-c", command],
            cwd=self.folder,
            env=self.env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            out, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            out, _ = proc.communicate()
            pytest.fail(f"`{command}` did not end within {timeout_s:g} s:\n{out.decode()[-3000:]}")
        _no_leftovers(command, proc)
        return Result(command, proc.returncode, out.decode(errors="replace"))

    def start(self, command: str) -> str:
        """Start ``command`` in a shell of its own; its output goes to a log file."""
        self.ran.append(command)
        log = self.folder / f".shell-{self._logs}.log"
        self._logs += 1
        with log.open("wb") as fh:
            proc = subprocess.Popen(
                ["bash", "-c", f"exec {command}"],
                cwd=self.folder,
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=fh,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self._procs[command] = (proc, log)
        return command

    def output(self, command: str) -> str:
        return self._procs[command][1].read_text(errors="replace")

    def wait_for(
        self, command: str, what: str, ready: Callable[[], bool], timeout_s: float
    ) -> None:
        """Wait as a person does, watching ``command``'s shell, until ``ready()``."""
        proc = self._procs[command][0]
        deadline = time.monotonic() + timeout_s
        while not ready():
            if proc.poll() is not None:
                pytest.fail(
                    f"`{command}` ended ({proc.returncode}) before {what}:\n"
                    f"{self.output(command)[-3000:]}"
                )
            if time.monotonic() > deadline:
                pytest.fail(
                    f"no {what} within {timeout_s:g} s of `{command}`:\n"
                    f"{self.output(command)[-3000:]}"
                )
            time.sleep(0.2)

    def wait_line(self, command: str, pattern: str, timeout_s: float = 90.0) -> re.Match[str]:
        """Wait until ``command`` printed a line matching ``pattern``; the match."""
        found: list[re.Match[str]] = []

        def ready() -> bool:
            m = re.search(pattern, self.output(command), re.M)
            if m:
                found.append(m)
            return m is not None

        self.wait_for(command, f"line /{pattern}/", ready, timeout_s)
        return found[0]

    def wait_file(self, command: str, name: str, timeout_s: float = 90.0) -> None:
        path = self.folder / name
        self.wait_for(command, name, lambda: path.exists() and path.stat().st_size > 0, timeout_s)

    def interrupt(self, command: str, timeout_s: float = 60.0) -> Result:
        """Ctrl-C in ``command``'s shell; wait for it to end."""
        proc, _ = self._procs[command]
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        return self.wait_end(command, timeout_s)

    def wait_end(self, command: str, timeout_s: float = 240.0) -> Result:
        """Wait for a started command to end (by itself, or after ``interrupt``)."""
        proc, log = self._procs[command]
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            proc.wait()
            pytest.fail(
                f"`{command}` did not end within {timeout_s:g} s:\n"
                f"{log.read_text(errors='replace')[-3000:]}"
            )
        del self._procs[command]
        _no_leftovers(command, proc)
        return Result(command, proc.returncode, log.read_text(errors="replace"))

    def done(self, flow: str) -> None:
        """Check the flow ran exactly the commands :data:`FLOWS` declares for it."""
        assert set(self.ran) == set(FLOWS[flow]), (
            f"flow {flow} ran {sorted(set(self.ran))}, declares {sorted(FLOWS[flow])}"
        )

    def close(self) -> None:
        """Kill whatever a failed flow left running (by process group, ours only)."""
        for proc, _ in self._procs.values():
            if proc.poll() is None:
                _kill_group(proc)
                proc.wait()
        self._procs.clear()


def _no_leftovers(command: str, proc: subprocess.Popen[bytes], grace_s: float = 5.0) -> None:
    """Fail if ``command`` left a process of its own running after it ended (killing it)."""
    deadline = time.monotonic() + grace_s
    while True:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        if time.monotonic() > deadline:
            _kill_group(proc)
            pytest.fail(f"`{command}` ended but left a process running ({grace_s:g} s later)")
        time.sleep(0.1)


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)


def pause(seconds: float = 1.5) -> None:
    """The pause a person leaves before typing the next command in another shell."""
    time.sleep(seconds)


# ---------------------------------------------------------------------------- facts


def ok(result: Result, *statuses: int) -> Result:
    """``result`` if it exited with one of ``statuses`` (default 0), else fail explaining."""
    want = statuses or (0,)
    assert result.status in want, result.explain()
    assert "Traceback (most recent call last)" not in result.output, result.explain()
    return result


def summary(folder: Path, out: str) -> dict[str, object]:
    """The ``summary.json`` a run wrote into ``folder/out``."""
    path = folder / out / "summary.json"
    assert path.is_file(), f"no {out}/summary.json in {sorted(p.name for p in folder.iterdir())}"
    data: dict[str, object] = json.loads(path.read_text())
    return data


def steps(folder: Path, out: str) -> int:
    count = summary(folder, out)["step_count"]
    assert isinstance(count, int)
    return count


def printed_steps(result: Result) -> str:
    """The step letters of a sim's summary line (``steps: 4 FFBB``: F forward, B backward)."""
    m = re.search(r"^\s*steps: (\d+) ?([FB]*)$", result.output, re.M)
    assert m, result.explain()
    assert int(m.group(1)) == len(m.group(2)), result.explain()
    return m.group(2)


def port_of(folder: Path, ports_file: str, *keys: str) -> str:
    value: object = json.loads((folder / ports_file).read_text())
    for key in keys:
        assert isinstance(value, dict)
        value = value[key]
    assert isinstance(value, str)
    return value


# ---------------------------------------------------------------------------- single commands

#: Command (normalized) -> (timeout in s, check of its result in its clone-root folder).
SINGLE: dict[str, tuple[float, Callable[[Path, Result], None]]] = {}


def single(
    command: str, timeout_s: float = 240.0
) -> Callable[[Callable[[Path, Result], None]], Callable[[Path, Result], None]]:
    """Register the check of a doc command that runs on its own."""

    def register(check: Callable[[Path, Result], None]) -> Callable[[Path, Result], None]:
        key = normalize(command)
        assert key not in SINGLE, f"two checks for `{key}`"
        SINGLE[key] = (timeout_s, check)
        return check

    return register


@single("./dev sim --robot paper_humanoid --scenario paper --out results/paper")
def _paper(folder: Path, r: Result) -> None:
    ok(r)
    assert steps(folder, "results/paper") == 10, r.explain()  # docs/paper.md: 10 forward steps
    assert printed_steps(r) == "F" * 10
    for name in ("trace.npz", "fig6.png"):
        assert (folder / "results/paper" / name).stat().st_size > 0


def _small14(out: str, letters: str | None, minimum: int = 1) -> Callable[[Path, Result], None]:
    """A small14 sim: ok, at least ``minimum`` steps, each of them one of ``letters``."""

    def check(folder: Path, r: Result) -> None:
        ok(r)
        done = printed_steps(r)
        assert steps(folder, out) == len(done) >= minimum, r.explain()
        if letters is not None:
            assert set(done) <= set(letters), f"steps {done!r}, want only {letters!r}"
        assert summary(folder, out)["status"] == "ok"
        assert (folder / out / "trace.npz").is_file()

    return check


single("./dev sim --scenario push_forward")(_small14("results/push_forward", "F", 3))
single("./dev sim --scenario pull_backward")(_small14("results/pull_backward", "B", 2))
single("./dev sim --scenario stand")(_small14("results/stand", None, 0))
single("./dev sim --scenario random_push --seed 7")(_small14("results/random_push", "FB", 1))


@single("./dev sim --scenario push_then_pull")
def _push_then_pull(folder: Path, r: Result) -> None:
    _small14("results/push_then_pull", "FB", 2)(folder, r)
    assert set(printed_steps(r)) == {"F", "B"}, "push_then_pull steps both ways"


@single("./dev sim --scenario admittance")
def _admittance(folder: Path, r: Result) -> None:
    ok(r)
    ratio = summary(folder, "results/admittance")["tip_admittance_ratio"]
    assert isinstance(ratio, float) and 0.5 < ratio < 2.0, f"tip admittance ratio {ratio}"


@single("./dev sim --scenario push_forward --realtime --duration 5")
def _realtime(folder: Path, r: Result) -> None:
    ok(r)
    s = summary(folder, "results/push_forward")
    assert s["duration_s"] == 5.0
    wall = s["wall_s"]
    assert isinstance(wall, float) and wall >= 4.9, f"paced to wall time, yet took {wall} s"


@single("./dev sim --scenario push_forward --split --duration 5")
def _split(folder: Path, r: Result) -> None:
    ok(r)
    s = summary(folder, "results/push_forward")
    assert isinstance(s.get("link"), dict), "a split run's summary has a link section"
    # 5 s of the body's clock (a STATE merged at the very end may leave the last period out)
    duration = s["duration_s"]
    assert isinstance(duration, float) and abs(duration - 5.0) <= 0.0101, duration
    assert steps(folder, "results/push_forward") >= 1


@single("./dev sim --scenario push_forward --realtime --duration 5 --dashboard web")
def _dashboard_web(folder: Path, r: Result) -> None:
    ok(r)
    assert re.search(r"http://127\.0\.0\.1:\d+", r.output), r.explain()
    assert summary(folder, "results/push_forward")["duration_s"] == 5.0


@single("./dev sim --scenario push_forward --duration 5 --dashboard run.rrd")
def _dashboard_rrd(folder: Path, r: Result) -> None:
    ok(r)
    assert (folder / "run.rrd").stat().st_size > 10_000, r.explain()


@single("./dev sim --scenario paper_backward --duration 20")
def _paper_backward(folder: Path, r: Result) -> None:
    ok(r)
    done = printed_steps(r)
    assert done and set(done) == {"B"}, r.explain()


@single("./dev sim --scenario paper_pull_forward --duration 20")
def _paper_pull(folder: Path, r: Result) -> None:
    ok(r)
    done = printed_steps(r)
    assert done and set(done) == {"F"}, r.explain()


@single("./dev sim --scenario paper_stand --duration 20")
def _paper_stand(folder: Path, r: Result) -> None:
    ok(r)
    assert printed_steps(r) == "" and steps(folder, "results/paper_stand") == 0


@single(
    "./dev sim --scenario configs/scenarios/paper.toml --robot configs/robots/paper_humanoid.toml"
    " --controller configs/controllers/paper_table2.toml --duration 20 --arm-law eq2"
    " --trace-format csv --no-plots --out results/custom"
)
def _custom(folder: Path, r: Result) -> None:
    ok(r)
    out = folder / "results/custom"
    s = summary(folder, "results/custom")
    assert s["duration_s"] == 20.0 and s["arm_law"] == "eq2"
    assert (out / "trace.csv").is_file() and not list(out.glob("*.png"))


@single("./dev configs", 60)
def _configs(folder: Path, r: Result) -> None:
    ok(r)
    for name in ("small14", "paper_humanoid", "paper_table2", "push_forward"):
        assert re.search(rf"\b{name}\b", r.output), f"{name} not listed:\n{r.output}"


@single("./dev zenoh-certs --out certs --address 127.0.0.1", 60)
def _certs_loopback(folder: Path, r: Result) -> None:
    ok(r)
    for role in ("body", "brain", "dashboard"):
        assert "tls/127.0.0.1:7447" in (folder / "certs" / f"{role}.json5").read_text()


@single(
    "robot-runtime zenoh-certs --out ~/robot-secure --address 192.168.1.10 "
    "--install-dir /etc/robot/secure",
    60,
)
def _certs_install_dir(folder: Path, r: Result) -> None:
    ok(r)
    body = (folder / "robot-secure" / "body.json5").read_text()  # HOME is the folder
    assert "tls/192.168.1.10:7447" in body and "/etc/robot/secure/body.pem" in body


@single("robot-runtime zenoh-certs --out ~/robot-secure --address 192.168.1.10 --port 7447", 60)
def _certs_lan(folder: Path, r: Result) -> None:
    ok(r)
    body = (folder / "robot-secure" / "body.json5").read_text()  # HOME is the folder
    assert "tls/192.168.1.10:7447" in body
    assert oct((folder / "robot-secure" / "body-key.pem").stat().st_mode & 0o777) == "0o600"


@single(
    ".venv/bin/python -m robot_runtime.transport.certs --out ~/robot-secure --address "
    "192.168.1.10 --port 7447",
    60,
)
def _certs_module(folder: Path, r: Result) -> None:
    ok(r)
    for role in ("brain", "dashboard"):
        text = (folder / "robot-secure" / f"{role}.json5").read_text()
        assert "tls/192.168.1.10:7447" in text, f"{role}.json5 does not connect to the body"


# -- the benchmarks' short forms: each prints its figures beside its target, a limit or a peer.


def _bench(*patterns: str) -> Callable[[Path, Result], None]:
    def check(folder: Path, r: Result) -> None:
        ok(r)
        for pattern in patterns:
            assert re.search(pattern, r.output, re.M), f"/{pattern}/ not printed:\n{r.output}"

    return check


single(".venv/bin/python bench/controller_tick.py --repeat 1", 300)(
    _bench(r"target mean <= 50 us: [\d.]+ us \(ratio [\d.]+\)", r"x real time")
)
single(".venv/bin/python bench/sim_speed.py --repeat 1", 300)(
    _bench(r"^MuJoCo \d", r"closed loop / physics alone: [\d.]+")
)
single(".venv/bin/python bench/paper_variants.py --only C11 --duration 5", 300)(
    _bench(r"^C11 no prediction .* ok\s*$")
)
single(".venv/bin/python bench/push_envelope.py --random 1 --tolerance 0.4", 300)(
    _bench(r"^largest steady push followed: forward [\d.]+ N", r"^random pushes: \d+ falls")
)
single(".venv/bin/python bench/sessions.py --scenario push_forward --duration 2", 300)(
    _bench(r"^push_forward\s+ok\s+\d")
)
single(".venv/bin/python bench/bus_cycle.py --cycles 20 --repeat 1", 300)(
    _bench(r"wire limit [\d.]+ ms \(\d+ Hz\); achieved [\d.]+ ms")
)
single(".venv/bin/python bench/link.py --count 200 --split-seconds 5", 300)(
    _bench(r"^ratio through brain / raw \(to callback\), same run", r"^deadline misses\s+count")
)


# ---------------------------------------------------------------------------- manual commands


def _ci_runs_dev_test() -> None:
    """The suite cannot run inside itself: .ci/run runs it, and runs exactly `./dev test`."""
    lines = [
        ln.strip()
        for ln in (REPO / ".ci" / "run").read_text().splitlines()
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    assert lines[-1] == "./dev test", f".ci/run ends with {lines[-1]!r}, not `./dev test`"
    assert sum(ln == "./dev test" for ln in lines) == 1


def _dev_latest_runs_the_suite() -> None:
    """`./dev latest test` is the same suite in .venv-latest on the newest allowed versions."""
    dev = (REPO / "dev").read_text()
    assert re.search(r'"latest" \]; then\s+shift\s+mode=latest\s+venv="\$here/\.venv-latest"', dev)
    assert "--upgrade-strategy eager" in dev
    assert re.search(r'"\$\{1:-\}" = "test" \]; then\s+shift\s+cd "\$here"', dev)


def _syntax_only(command: str) -> Callable[[], None]:
    """A command that changes the machine (root): its syntax is checked, it is not run."""

    def check() -> None:
        r = subprocess.run(["bash", "-n", "-c", command], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr

    return check


#: Commands marked ``# manual:`` in the docs -> the check that stands in for running them.
MANUAL: dict[str, Callable[[], None]] = {
    "./dev test": _ci_runs_dev_test,
    "./dev latest test": _dev_latest_runs_the_suite,
}
for _cmd in (
    "sudo ip link set can0 up type can bitrate 1000000",
    "echo 1 | sudo tee /sys/bus/usb-serial/devices/ttyUSB0/latency_timer",
    "sudo ufw allow from 192.168.1.20 to any port 7447 proto tcp",
    "sudo ufw allow from 192.168.1.0/24 to any port 7447 proto tcp",
):
    MANUAL[_cmd] = _syntax_only(_cmd)
#: Manual commands a doc may show without the ``# manual:`` comment (the Quickstart's exact text).
UNMARKED_MANUAL = {"./dev test"}


# ---------------------------------------------------------------------------- flows

_PORT = "python3 -c \"import json; print(json.load(open('{file}'))['servo_bus']['{key}'])\""
EMULATE = (
    "./dev emulate --hardware emulated-dynamixel --scenario push_forward --ports-file ports.json"
)
EMULATE_FAULT = EMULATE + " --fault heat:J3@1 --fault crc:1%"
SCAN = f'./dev scan --port "$({_PORT.format(file="ports.json", key="port")})" --baud 1000000'
BUS_DOCTOR = "./dev bus-doctor --hardware emulated-dynamixel --emulated ports.json"
CP_CALIB = "cp configs/calibration/small14-sim.toml calib.toml"
_EMU_ARGS = "--hardware emulated-dynamixel --emulated ports.json --calib calib.toml"
VERIFY = f"./dev calibrate verify {_EMU_ARGS}"
TARE_FT = f"./dev calibrate ft {_EMU_ARGS} --yes"
RUN = f"./dev run {_EMU_ARGS} --scenario push_forward --yes --duration 5 --out results/run"
EMULATE_MIT = "./dev emulate --hardware emulated-mitcan --ports-file mit.json"
SCAN_MIT = f'./dev scan --can "slcan:$({_PORT.format(file="mit.json", key="channel")})" --ids 1-14'
BUS_DOCTOR_MIT = "./dev bus-doctor --hardware emulated-mitcan --emulated mit.json"

OP_EMULATE = "robot-runtime emulate --hardware emulated-dynamixel --ports-file ports.json"
OP_RUN = "robot-runtime run --hardware emulated-dynamixel --emulated ports.json --yes --duration 10"
OP_STATUS = "robot-runtime status --connect tcp/127.0.0.1:7447"
OP_ESTOP = "robot-runtime estop --connect tcp/127.0.0.1:7447"
HW_REHEARSAL = (
    ".venv/bin/python -m pytest -m hardware tests/test_hardware.py --hardware-config "
    f'emulated-dynamixel --serial-url "$({_PORT.format(file="ports.json", key="port")})" '
    "--ft-url \"$(python3 -c \"import json; print(json.load(open('ports.json'))"
    "['ft_sensor']['port'])\")\""
)

ENDPOINT = "--connect tcp/127.0.0.1:7447"
BODY = "./dev body --backend sim --scenario push_forward --events events.jsonl"
BRAIN = f"./dev brain {ENDPOINT} --scenario push_forward --enable --duration 5"
SERVICES = {
    name: f"./dev {name} {ENDPOINT}"
    for name in ("status", "disable", "enable", "tare", "estop", "clear-estop", "reset")
}
DASHBOARD_WEB = f"./dev dashboard {ENDPOINT} --web"
RECORD = f"./dev record {ENDPOINT} --scenario push_forward --out live.rrlog"
REPLAY_LIVE = "./dev replay live.rrlog"
SIM_RECORD = "./dev sim --scenario push_forward --duration 5 --record run.rrlog"
REPLAY_EXPORT = "./dev replay run.rrlog --export replay.rrd"

CERTS = "robot-runtime zenoh-certs --out certs --address 127.0.0.1"
SECURE_BODY = "robot-runtime body --zenoh-config certs/body.json5 --scenario push_forward"
SECURE_DASH = "robot-runtime dashboard --zenoh-config certs/dashboard.json5 --save run.rrd"
SECURE_BRAIN = (
    "robot-runtime brain --zenoh-config certs/brain.json5 --scenario push_forward --enable"
)
SECURE_STATUS = "robot-runtime status --zenoh-config certs/brain.json5"
SECURE_ESTOP = "robot-runtime estop --zenoh-config certs/brain.json5"

BODY_STAND = "robot-runtime body --backend sim --scenario stand --events body-events.jsonl"
BODY_EMULATED = "robot-runtime body --backend emulated --hardware emulated-dynamixel"
DASH_SAVE = "robot-runtime dashboard --save run.rrd"
DASH_WEB = "robot-runtime dashboard --web"
DASH_MODULE = ".venv/bin/python -m robot_runtime.dashboard --save module.rrd"

#: Flow name -> the doc commands it runs (each flow checks it ran exactly these).
FLOWS: dict[str, tuple[str, ...]] = {
    "emulated-robot": (EMULATE, SCAN, BUS_DOCTOR, CP_CALIB, VERIFY, TARE_FT, RUN),
    "emulated-fault": (EMULATE_FAULT, CP_CALIB, RUN),
    "emulated-mitcan": (EMULATE_MIT, SCAN_MIT, BUS_DOCTOR_MIT),
    "operator-estop": (OP_EMULATE, OP_RUN, OP_STATUS, OP_ESTOP),
    "hardware-rehearsal": (OP_EMULATE, HW_REHEARSAL),
    "body-brain": (BODY, DASHBOARD_WEB, RECORD, BRAIN, *SERVICES.values(), REPLAY_LIVE),
    "record-replay": (SIM_RECORD, REPLAY_EXPORT),
    "secure": (CERTS, SECURE_BODY, SECURE_DASH, SECURE_BRAIN, SECURE_STATUS, SECURE_ESTOP),
    "body-backends": (BODY_STAND, BODY_EMULATED, OP_STATUS),
    "dashboards": (BODY, DASH_SAVE, DASH_WEB, DASH_MODULE, BRAIN),
    "lock": ("./dev lock",),
}


@pytest.fixture
def shell(tmp_path: Path) -> Iterator[Shell]:
    """The shells of a flow in a fresh clone-root folder; kills what a failure left running."""
    sh = Shell(make_clone_root(tmp_path / "clone"))
    try:
        yield sh
    finally:
        sh.close()


def _json_out(r: Result) -> dict[str, object]:
    """The JSON object a command printed (status)."""
    start = r.output.find("{")
    assert start >= 0, r.explain()
    data: dict[str, object] = json.loads(r.output[start:])
    return data


def _bus_doctor(r: Result) -> None:
    """bus-doctor printed finite figures and its verdict; exit 1 only when the bus is slower
    than the control rate (a loaded machine), saying so."""
    ok(r, 0, 1)
    m = re.search(r"^  achievable loop rate: (\d+) Hz$", r.output, re.M)
    assert m and int(m.group(1)) > 0, r.explain()
    for value in re.findall(r"wire limit of ([^ ]+) ms \(ratio ([^)]+)\)", r.output):
        assert all(math.isfinite(float(v)) for v in value), f"not finite: {value}"
    assert re.search(r"wire limit of [\d.]+ ms", r.output), r.explain()
    if r.status == 1:
        assert "PROBLEM: the bus allows" in r.output, r.explain()


def _start_emulator(sh: Shell, command: str, ports: str) -> None:
    sh.start(command)
    sh.wait_file(command, ports, timeout_s=120)
    pause()


def test_flow_emulated_robot(shell: Shell) -> None:
    """emulate in one shell; scan, bus-doctor, calibrate, the operator's run in another."""
    sh, folder = shell, shell.folder
    _start_emulator(sh, EMULATE, "ports.json")
    r = ok(sh.run(SCAN, 60))
    assert len(re.findall(r"^\s+\d+ XL430-W250\s+1060\s", r.output, re.M)) == 14, r.explain()
    _bus_doctor(sh.run(BUS_DOCTOR, 90))
    ok(sh.run(CP_CALIB, 10))
    r = ok(sh.run(VERIFY, 90))
    assert "calibration small14-sim: ok" in r.output, r.explain()
    before = (folder / "calib.toml").read_text()
    r = ok(sh.run(TARE_FT, 90))
    assert "saved calib.toml" in r.output and (folder / "calib.toml").read_text() != before
    r = ok(sh.run(RUN, 240))
    assert steps(folder, "results/run") >= 1, f"no step under the emulated push\n{r.explain()}"
    assert summary(folder, "results/run")["hardware"], "a run's summary names its hardware"
    e = ok(sh.interrupt(EMULATE))
    assert "a run took control" in e.output, e.explain()
    sh.done("emulated-robot")


def test_flow_emulated_fault(shell: Shell) -> None:
    """A heating J3 from 1 s after the run takes control: protection acts during control."""
    sh, folder = shell, shell.folder
    _start_emulator(sh, EMULATE_FAULT, "ports.json")
    ok(sh.run(CP_CALIB, 10))
    r = ok(sh.run(RUN, 240), 1)
    fault = summary(folder, "results/run")["fault"]
    assert isinstance(fault, str) and "protection: J3" in fault, r.explain()
    assert "✓ control:" in r.output, "the fault must come during control, not at bring-up"
    ok(sh.interrupt(EMULATE_FAULT))
    sh.done("emulated-fault")


def test_flow_emulated_mitcan(shell: Shell) -> None:
    sh = shell
    _start_emulator(sh, EMULATE_MIT, "mit.json")
    r = ok(sh.run(SCAN_MIT, 90))
    assert len(re.findall(r"^\s+\d+\s+-?\d+\.\d+\s+-?\d+\.\d+\s+-?\d+\.\d+$", r.output, re.M)) == 14
    _bus_doctor(sh.run(BUS_DOCTOR_MIT, 90))
    ok(sh.interrupt(EMULATE_MIT))
    sh.done("emulated-mitcan")


def test_flow_operator_estop(shell: Shell) -> None:
    """docs/operator.md: the rehearsal run, its status and an e-stop from another shell."""
    sh, folder = shell, shell.folder
    _start_emulator(sh, OP_EMULATE, "ports.json")
    sh.start(OP_RUN)
    sh.wait_line(OP_RUN, r"^✓ control:", 120)
    pause()
    status = _json_out(ok(sh.run(OP_STATUS, 60)))
    assert status, "status printed an empty object"
    ok(sh.run(OP_ESTOP, 60))
    r = ok(sh.wait_end(OP_RUN, 120))  # an operator's stop, as Ctrl-C: not a fault
    assert "stopped by estop (service): held, then torque off" in r.output, r.explain()
    ran = summary(folder, "results/run")["duration_s"]
    assert isinstance(ran, float) and ran < 10.0, f"the e-stop ended the run, yet it ran {ran} s"
    ok(sh.interrupt(OP_EMULATE))
    sh.done("operator-estop")


def test_flow_hardware_rehearsal(shell: Shell) -> None:
    """docs/hardware-tests.md: the hardware tests against the emulated robot."""
    sh = shell
    _start_emulator(sh, OP_EMULATE, "ports.json")
    r = ok(sh.run(HW_REHEARSAL, 300))
    assert re.search(r"\b2 passed, 2 skipped\b", r.output), r.explain()
    ok(sh.interrupt(OP_EMULATE))
    sh.done("hardware-rehearsal")


def test_flow_body_brain(shell: Shell) -> None:
    """body; dashboard and recorder beside it; the brain; every service; replay the record."""
    sh, folder = shell, shell.folder
    sh.start(BODY)
    sh.wait_line(BODY, r'"event": "ready"', 120)
    sh.start(DASHBOARD_WEB)
    sh.wait_line(DASHBOARD_WEB, r"http://127\.0\.0\.1:\d+", 120)
    sh.start(RECORD)
    sh.wait_line(RECORD, r"STATE flowing", 120)
    pause()
    status = _json_out(ok(sh.run(SERVICES["status"], 60)))
    assert status["backend"] == "sim", status
    pause()
    r = ok(sh.run(SERVICES["tare"], 60))  # on its stand, before the first enable: still
    assert re.search(r"\bok\b", r.output), r.explain()
    pause()
    r = ok(sh.run(BRAIN, 240))
    s = summary(folder, "results/brain-push_forward")
    assert isinstance(s.get("link"), dict) and steps(folder, "results/brain-push_forward") >= 1
    pause()
    r = ok(sh.run(SERVICES["reset"], 60))  # the brain's run ended in torque off: it fell
    assert "initial standing pose" in r.output, r.explain()
    for name in ("enable", "disable", "estop", "clear-estop"):
        pause(2.0)  # typing the next one
        r = ok(sh.run(SERVICES[name], 60))
        assert re.search(r"\bok\b", r.output), r.explain()
    rec = ok(sh.interrupt(RECORD))
    assert re.search(r"^recorded [\d.]+ s into live\.rrlog", rec.output, re.M), rec.explain()
    dash = ok(sh.interrupt(DASHBOARD_WEB))
    m = re.search(r"(\d+) rows logged", dash.output)
    assert m and int(m.group(1)) >= 100, dash.explain()
    ok(sh.interrupt(BODY))
    assert (folder / "events.jsonl").read_text().strip(), "the body's event log is empty"
    r = ok(sh.run(REPLAY_LIVE, 120))
    assert "bit-identical" in r.output, r.explain()
    sh.done("body-brain")


def test_flow_record_replay(shell: Shell) -> None:
    sh, folder = shell, shell.folder
    ok(sh.run(SIM_RECORD))
    assert (folder / "run.rrlog").stat().st_size > 10_000
    r = ok(sh.run(REPLAY_EXPORT, 120))
    assert "bit-identical" in r.output and (folder / "replay.rrd").stat().st_size > 10_000
    sh.done("record-replay")


def test_flow_secure(shell: Shell) -> None:
    """docs/deploy.md on one machine: the secure set, then body, dashboard, brain, status and
    estop with its files only (endpoints and robot from the files and the body)."""
    sh, folder = shell, shell.folder
    ok(sh.run(CERTS, 60))
    assert "tls/127.0.0.1:7447" in (folder / "certs" / "body.json5").read_text()
    sh.start(SECURE_BODY)
    sh.wait_line(SECURE_BODY, r'"event": "ready", "endpoint": "tls/127\.0\.0\.1:7447"', 120)
    sh.start(SECURE_DASH)
    sh.wait_line(SECURE_DASH, r"waiting for telemetry", 120)
    pause()
    ok(sh.run(SECURE_BRAIN, 300))
    assert steps(folder, "results/brain-push_forward") >= 1
    pause()
    status = _json_out(ok(sh.run(SECURE_STATUS, 60)))
    assert status["backend"] == "sim", status
    r = ok(sh.run(SECURE_ESTOP, 60))
    assert re.search(r"\bok\b", r.output), r.explain()
    dash = ok(sh.interrupt(SECURE_DASH))
    m = re.search(r"(\d+) rows logged", dash.output)
    assert m and int(m.group(1)) >= 100 and (folder / "run.rrd").stat().st_size > 10_000
    ok(sh.interrupt(SECURE_BODY))
    sh.done("secure")


def test_flow_body_backends(shell: Shell) -> None:
    """docs/body.md: the body on the sim devices, then on the emulated robot."""
    sh, folder = shell, shell.folder
    for command, backend in ((BODY_STAND, "sim"), (BODY_EMULATED, "emulated")):
        sh.start(command)
        sh.wait_line(command, r'"event": "ready"', 120)
        pause()
        status = _json_out(ok(sh.run(OP_STATUS, 60)))
        assert status["backend"] == backend, status
        ok(sh.interrupt(command))
    assert (folder / "body-events.jsonl").read_text().strip()
    sh.done("body-backends")


def test_flow_dashboards(shell: Shell) -> None:
    """docs/dashboard.md: three dashboards on a running body while a brain runs."""
    sh, folder = shell, shell.folder
    sh.start(BODY)
    sh.wait_line(BODY, r'"event": "ready"', 120)
    for command in (DASH_SAVE, DASH_MODULE):
        sh.start(command)
        sh.wait_line(command, r"waiting for telemetry", 120)
    sh.start(DASH_WEB)
    sh.wait_line(DASH_WEB, r"http://127\.0\.0\.1:\d+", 120)
    pause()
    ok(sh.run(BRAIN, 240))
    pause()
    for command, rrd in ((DASH_SAVE, "run.rrd"), (DASH_MODULE, "module.rrd"), (DASH_WEB, None)):
        r = ok(sh.interrupt(command))
        m = re.search(r"(\d+) rows logged", r.output)
        assert m and int(m.group(1)) >= 100, r.explain()
        if rrd:
            assert (folder / rrd).stat().st_size > 10_000, r.explain()
    ok(sh.interrupt(BODY))
    sh.done("dashboards")


def test_flow_lock(tmp_path: Path) -> None:
    """`./dev lock` in a copy of dev, pyproject.toml and requirements.lock (.venv linked):
    it rewrites a lock of the same packages, every one pinned with hashes."""
    folder = tmp_path / "copy"
    folder.mkdir()
    for name in ("dev", "pyproject.toml", "requirements.lock"):
        shutil.copy2(REPO / name, folder / name)
    (folder / ".venv").symlink_to(REPO / ".venv")
    sh = Shell(folder)
    r = ok(sh.run("./dev lock", 300))
    sh.done("lock")
    assert "wrote requirements.lock" in r.output, r.explain()

    def pins(text: str) -> dict[str, str]:
        return dict(re.findall(r"^([A-Za-z0-9_.\-\[\]]+)==(\S+)", text, re.M))

    old = pins((REPO / "requirements.lock").read_text())
    new_text = (folder / "requirements.lock").read_text()
    new = pins(new_text)
    assert set(new) == set(old), f"packages added {set(new) - set(old)}, lost {set(old) - set(new)}"
    entries = re.split(r"^(?=[A-Za-z0-9])", new_text, flags=re.M)
    for entry in entries:
        if "==" in entry.split("\n", 1)[0]:
            assert "--hash=sha256:" in entry, f"no hash: {entry.splitlines()[0]}"
    assert not (folder / "requirements.lock.new").exists()


# ---------------------------------------------------------------------------- the docs' side

DOC_COMMANDS = doc_commands()
_BY_KEY: dict[str, list[DocCommand]] = {}
for _c in DOC_COMMANDS:
    _BY_KEY.setdefault(_c.text, []).append(_c)
NEEDS = {key: found[0] for key, found in _BY_KEY.items() if found[0].needs}


def _flow_commands() -> set[str]:
    return {normalize(c) for commands in FLOWS.values() for c in commands}


def coverage_problems(commands: list[DocCommand]) -> list[str]:
    """What keeps ``commands`` (the docs') and the checks of this file from matching one to one:
    a command with no check, a check of a command no doc shows, a ``needs`` command also run as
    if it had what it needs."""
    shown = {c.text for c in commands}
    needs = {c.text for c in commands if c.needs}
    ran = set(SINGLE) | _flow_commands() | set(MANUAL)
    problems = [
        f"{c.where}: no test runs `{c.text}`" for c in commands if c.text not in ran | needs
    ]
    problems += [f"a check of `{key}`, which no doc shows" for key in sorted(ran - shown)]
    problems += [f"`{key}` is marked needs, yet run" for key in sorted(needs & ran)]
    return problems


def test_every_doc_command_has_a_test() -> None:
    """A doc command with no check fails (add it to SINGLE or a flow, or mark it), and so does a
    check whose command is no longer in any doc."""
    problems = coverage_problems(DOC_COMMANDS)
    assert not problems, "\n".join(problems)


def test_a_new_doc_command_without_a_check_fails() -> None:
    new = DocCommand("./dev sim --scenario brand_new", "docs/x.md:3", "")
    assert coverage_problems([*DOC_COMMANDS, new]) == [
        "docs/x.md:3: no test runs `./dev sim --scenario brand_new`"
    ]
    gone = [c for c in DOC_COMMANDS if c.text != normalize(BUS_DOCTOR)]
    assert coverage_problems(gone) == [f"a check of `{BUS_DOCTOR}`, which no doc shows"]
    hardware = DocCommand(normalize(RUN), "docs/x.md:4", "needs hardware: cannot open port")
    assert f"`{normalize(RUN)}` is marked needs, yet run" in coverage_problems(
        [*DOC_COMMANDS, hardware]
    )


def test_manual_marks_match_the_allowlist() -> None:
    """`# manual:` only on the commands of MANUAL, and each of those says why in its doc."""
    for key, found in _BY_KEY.items():
        marked = [c for c in found if c.manual]
        if key in MANUAL and key not in UNMARKED_MANUAL:
            assert len(marked) == len(found), f"{found[0].where}: mark it `# manual: REASON`"
        else:
            assert not marked or key in MANUAL, f"{marked[0].where}: `manual` is not allowed here"


def test_no_command_outside_sh_blocks() -> None:
    """A block that is not ``sh`` holds no command to type (tag it sh to have it run)."""
    offenders = []
    for path in DOC_FILES:
        for tag, body, first in _blocks(path):
            if tag == SHELL_TAG or tag in ("python", "toml", "json", "json5"):
                continue
            if body.lstrip().startswith("usage:"):  # a synopsis, as `--help` prints it
                continue
            for n, line in enumerate(body.splitlines(), start=first):
                if line.strip().startswith(COMMAND_WORDS):
                    offenders.append(f"{path.relative_to(REPO)}:{n} ({tag or 'untagged'}): {line}")
    assert not offenders, "commands outside ```sh blocks:\n" + "\n".join(offenders)


def test_readme_quickstart_is_the_two_commands() -> None:
    text = (REPO / "README.md").read_text()
    quick = text[text.index("## Quickstart") :]
    quick = quick[: quick.index("\n## ", 3)]
    blocks = [body for tag, body in _FENCE.findall(quick)]
    assert blocks == [
        "./dev sim --robot paper_humanoid --scenario paper --out results/paper\n./dev test\n"
    ]


def test_the_parser_reads_what_the_convention_says(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text(
        "```sh\n# a comment\n./dev a \\\n    --b 'c # d'  # needs hardware: cannot open port X\n"
        "\n./dev e   f # manual: the suite\n```\n```text\n./dev not-a-command\n```\n"
    )
    found = doc_commands([doc], tmp_path)
    assert [(c.text, c.where, c.comment) for c in found] == [
        ("./dev a --b 'c # d'", "x.md:3", "needs hardware: cannot open port X"),
        ("./dev e f", "x.md:6", "manual: the suite"),
    ]
    assert found[0].needs == ("hardware", "cannot open port X") and found[0].manual is None
    assert found[1].manual == "the suite" and found[1].needs is None
    assert split_comment("a#b 'x' # c") == ("a#b 'x'", "c")


@pytest.mark.parametrize("key", sorted(SINGLE), ids=lambda k: k[:60])
def test_doc_command(key: str, tmp_path: Path) -> None:
    """One doc command, as typed, in a clone-root folder: its exit status and its fact."""
    timeout_s, check = SINGLE[key]
    folder = make_clone_root(tmp_path / "clone")
    check(folder, Shell(folder).run(key, timeout_s))


@pytest.mark.parametrize("key", sorted(NEEDS), ids=lambda k: k[:60])
def test_doc_command_needing_hardware_fails_as_documented(key: str, tmp_path: Path) -> None:
    """Here, without what it needs, the command fails, printing its documented message."""
    command = NEEDS[key]
    needs = command.needs
    assert needs is not None
    folder = make_clone_root(tmp_path / "clone")
    r = Shell(folder).run(key, 120)
    assert r.status != 0, f"{command.where}: it needs {needs[0]}, yet passed\n{r.explain()}"
    assert needs[1] in r.output, f"{command.where}: documented `{needs[1]}`\n{r.explain()}"
    if not key.startswith(".venv/bin/python -m pytest"):  # pytest prints its tests' tracebacks
        assert "Traceback (most recent call last)" not in r.output, r.explain()


@pytest.mark.parametrize("key", sorted(MANUAL))
def test_manual_command_check(key: str) -> None:
    MANUAL[key]()
