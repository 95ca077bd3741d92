"""Hosts in network namespaces joined through the impairment bridge: :class:`Netlab`.

``Netlab(("body", "brain"))`` makes, for this run only:

- one namespace per host plus one for the bridge, named ``nl<pid>-<n>-<host>`` and
  ``nl<pid>-<n>-bridge`` (the pid and a per-process counter keep parallel runs apart);
- one veth pair per host ``i`` (0, 1...), ``nl<pid>-<n><i>h`` in the host, ``nl<pid>-<n><i>x``
  in the bridge namespace, made directly in the namespaces (the caller's never sees them), with
  offloads and IPv6 off (:mod:`tests.netlab.offload`);
- the addresses ``10.77.0.<i+1>/24`` on the hosts' ends (body 10.77.0.1, brain 10.77.0.2,
  a third host 10.77.0.3), and ``lo`` up in every namespace;
- the bridge process (:mod:`tests.netlab.bridge`) and its control socket, :attr:`Netlab.bridge`.

Everything is removed by :meth:`Netlab.close`: the processes the lab started are ended by their
pid (SIGTERM, then SIGKILL), any other process left in a lab namespace too, then the namespaces
are deleted (which deletes the veths), then the work folder. ``close`` runs on leaving the
``with`` block (also on an exception), at interpreter exit for a lab still open, and a new lab
first deletes the namespaces of labs whose process is dead. Needs root (``ip netns``).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from tests.netlab.bridge import BridgeControl

REPO = Path(__file__).resolve().parents[2]
SUBNET = "10.77.0"
PREFIX_LEN = 24
#: A lab's namespaces: ``nl<pid>-<n>-<name>``.
_NAMESPACE = re.compile(r"^nl(\d+)-(\d+)-[a-z0-9]+$")
TERM_TIMEOUT_S = 3.0
READY_TIMEOUT_S = 20.0

#: labs not closed yet (held strongly: a lab nobody references is still closed at exit)
_open_labs: set[Netlab] = set()
_counter = 0


class NetlabError(RuntimeError):
    """The bench could not be built, a command in it failed, or a process did not start."""


def root_problem() -> str | None:
    """Why this process cannot build a lab (not root, no ``ip``), or ``None`` if it can."""
    if os.geteuid() != 0:
        return "the netlab tests need root (network namespaces and veths): run them as root"
    if shutil.which("ip") is None:
        return "the netlab tests need iproute2's `ip` on PATH"
    return None


def _ip(*args: str, stdin: str | None = None, check: bool = True) -> str:
    done = subprocess.run(["ip", *args], input=stdin, capture_output=True, text=True, timeout=30.0)
    if check and done.returncode != 0:
        what = " ".join(args) if stdin is None else f"{' '.join(args)} <<{stdin!r}"
        raise NetlabError(f"`ip {what}` failed: {done.stderr.strip()}")
    return done.stdout


def namespaces() -> list[str]:
    """The names of every network namespace (``ip netns list``)."""
    return [line.split()[0] for line in _ip("netns", "list").splitlines() if line.strip()]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale() -> list[str]:
    """Delete the namespaces and work folders of labs whose process has died (a run killed
    before it could clean up: its processes died with it, see :meth:`Netlab.spawn`); the
    namespaces deleted."""
    gone = []
    for ns in namespaces():
        m = _NAMESPACE.match(ns)
        if m and not _pid_alive(int(m.group(1))):
            _ip("netns", "del", ns, check=False)
            gone.append(ns)
    for folder in Path(tempfile.gettempdir()).glob("nl*-*-*"):
        m = re.match(r"^nl(\d+)-\d+-", folder.name)
        if m and folder.is_dir() and not _pid_alive(int(m.group(1))):
            shutil.rmtree(folder, ignore_errors=True)
    return gone


_libc = ctypes.CDLL(None, use_errno=True)
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child, before ``ip netns exec`` (which execs the command, keeping the setting):
    SIGKILL when the thread that started it ends, so a killed test leaves no process."""
    _libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


@dataclass(frozen=True, slots=True)
class Host:
    """One host of a lab.

    Attributes:
        name: the host's name (``body``, ``brain``...), also its side of the bridge's directions.
        netns: its network namespace.
        iface: its end of the veth pair, inside ``netns``.
        bridge_iface: the bridge's end, inside the bridge namespace.
        address: its IPv4 address (``10.77.0.x``), on ``iface``.
    """

    name: str
    netns: str
    iface: str
    bridge_iface: str
    address: str


class Proc:
    """A process started in a host's namespace; its stdout and stderr go to one log file.

    Attributes:
        popen: the process (``ip netns exec`` execs the command, so its pid is the command's).
        log: the file its output goes to.
    """

    def __init__(self, popen: subprocess.Popen[bytes], log: Path, out: IO[bytes]) -> None:
        self.popen = popen
        self.log = log
        self._out = out

    @property
    def pid(self) -> int:
        return self.popen.pid

    def text(self) -> str:
        """Everything it printed so far."""
        return self.log.read_text(encoding="utf-8", errors="replace")

    def json_lines(self) -> list[dict[str, Any]]:
        """Its output lines that are JSON objects, in order."""
        found = []
        for line in self.text().splitlines():
            with contextlib.suppress(ValueError):
                obj = json.loads(line)
                if isinstance(obj, dict):
                    found.append(obj)
        return found

    def wait_json(self, key: str, value: Any, timeout_s: float) -> dict[str, Any]:
        """The first JSON line whose ``key`` is ``value``, waited for.

        Raises:
            NetlabError: it ended, or printed none within ``timeout_s`` (its output included).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            for obj in self.json_lines():
                if obj.get(key) == value:
                    return obj
            code = self.popen.poll()
            if code is not None or time.monotonic() > deadline:
                what = f"exited with status {code}" if code is not None else "timed out"
                raise NetlabError(
                    f"{self.popen.args!r} {what} before printing {key}={value!r}; output:\n"
                    f"{self.text()[-3000:]}"
                )
            time.sleep(0.02)

    def wait(self, timeout_s: float) -> int:
        """Its exit status, waited for (:class:`subprocess.TimeoutExpired` after the timeout)."""
        return self.popen.wait(timeout_s)

    def stop(self, timeout_s: float = TERM_TIMEOUT_S) -> int:
        """End it by its pid: SIGTERM, then SIGKILL after ``timeout_s``; its exit status."""
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.popen.pid, signal.SIGTERM)
            try:
                self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.popen.pid, signal.SIGKILL)
                self.popen.wait(timeout_s)
        self._out.close()
        return int(self.popen.returncode)


class Netlab:
    """Hosts in namespaces behind the impairment bridge (see the module docstring).

    Args:
        hosts: host names, 2 or 3 (lower-case letters and digits).
        seed: seed of the bridge's loss and jitter draws.
        python: the interpreter the bridge and the tools run with.

    Use as a context manager; :attr:`bridge` controls the impairment, :meth:`spawn` and
    :meth:`run` start commands inside a host, :meth:`address` gives its IPv4 address.
    """

    def __init__(
        self, hosts: Sequence[str] = ("body", "brain"), seed: int = 0, python: str = sys.executable
    ) -> None:
        global _counter
        if not 2 <= len(hosts) <= 3 or len(set(hosts)) != len(hosts):
            raise NetlabError(f"hosts: {list(hosts)!r}: two or three distinct names")
        for name in hosts:
            if not re.fullmatch(r"[a-z][a-z0-9]{0,9}", name) or name == "bridge":
                raise NetlabError(f"host name {name!r}: a-z and digits, 1..10, not 'bridge'")
        _counter += 1
        self.tag = f"nl{os.getpid()}-{_counter}"
        self.hosts = {
            name: Host(
                name=name,
                netns=f"{self.tag}-{name}",
                iface=f"{self.tag}{i}h",
                bridge_iface=f"{self.tag}{i}x",
                address=f"{SUBNET}.{i + 1}",
            )
            for i, name in enumerate(hosts)
        }
        for host in self.hosts.values():
            if len(host.iface) > 15:
                raise NetlabError(f"interface name {host.iface!r} is over 15 characters")
        self.bridge_netns = f"{self.tag}-bridge"
        self.seed = seed
        self.python = python
        self.workdir = Path(tempfile.mkdtemp(prefix=f"{self.tag}-"))
        self.control_path = self.workdir / "bridge.sock"
        self.bridge = BridgeControl(self.control_path)
        self.bridge_proc: Proc | None = None
        self._procs: list[Proc] = []
        self._made: list[str] = []
        self._closed = False
        _open_labs.add(self)  # from here on, close() (or the exit hook) removes the folder

    # ------------------------------------------------------------------ building

    def __enter__(self) -> Netlab:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def namespaces(self) -> list[str]:
        """Every namespace of this lab (hosts, then the bridge's)."""
        return [h.netns for h in self.hosts.values()] + [self.bridge_netns]

    @property
    def interfaces(self) -> list[str]:
        """Every veth end of this lab."""
        return [n for h in self.hosts.values() for n in (h.iface, h.bridge_iface)]

    def start(self) -> None:
        """Build the namespaces, links and addresses and start the bridge.

        Raises:
            NetlabError: not root, or a step failed (its command and message).
        """
        problem = root_problem()
        if problem:
            raise NetlabError(problem)
        sweep_stale()
        for ns in self.namespaces:
            _ip("netns", "add", ns)
            self._made.append(ns)
        for host in self.hosts.values():
            _ip("link", "add", host.iface, "netns", host.netns, "type", "veth",
                "peer", "name", host.bridge_iface, "netns", self.bridge_netns)  # fmt: skip
        _ip("-n", self.bridge_netns, "link", "set", "lo", "up")
        for host in self.hosts.values():
            # offloads and IPv6 off before the link is up: no frame leaves with either
            self.run(host.name, [self.python, "-m", "tests.netlab.offload", "off", "--no-ipv6",
                                 host.iface], check=True)  # fmt: skip
            _ip("-n", host.netns, "-batch", "-", stdin=(
                "link set lo up\n"
                f"addr add {host.address}/{PREFIX_LEN} dev {host.iface}\n"
                f"link set {host.iface} up\n"
            ))  # fmt: skip
        ports = [f"--port={h.name}={h.bridge_iface}" for h in self.hosts.values()]
        self.bridge_proc = self._spawn_in(
            self.bridge_netns,
            [self.python, "-m", "tests.netlab.bridge", *ports,
             f"--control={self.control_path}", f"--seed={self.seed}"],
            "bridge",
        )  # fmt: skip
        self.bridge_proc.wait_json("event", "ready", READY_TIMEOUT_S)
        self.bridge.request("ping")

    # ------------------------------------------------------------------ running

    def host(self, name: str) -> Host:
        """The host ``name``.

        Raises:
            NetlabError: no such host in this lab.
        """
        try:
            return self.hosts[name]
        except KeyError:
            raise NetlabError(f"no host {name!r} in this lab ({', '.join(self.hosts)})") from None

    def clean_link(self) -> Netlab:
        """No impairment on any direction and the bridge's counters zeroed (a test's fresh
        start in a lab its module shares); returns this lab."""
        self.bridge.reset()
        self.bridge.clear()
        return self

    def address(self, name: str) -> str:
        """The IPv4 address of host ``name`` (``10.77.0.x``)."""
        return self.host(name).address

    def command(self, name: str, argv: Sequence[str]) -> list[str]:
        """``argv`` as run inside host ``name``'s namespace."""
        return ["ip", "netns", "exec", self.host(name).netns, *argv]

    def _env(self, extra: dict[str, str] | None) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        env["PYTHONUNBUFFERED"] = "1"
        # the lab's 10.77.0.x addresses are a LAN: plain tcp/ on them needs the explicit opt-in
        # (docs/deploy.md, "Addresses"); a test of the guard itself passes extra={...: "0"}
        env["ROBOT_RUNTIME_INSECURE_LAN"] = "1"
        env.update(extra or {})
        return env

    def _spawn_in(
        self, netns: str, argv: Sequence[str], label: str, env: dict[str, str] | None = None
    ) -> Proc:
        log = self.workdir / f"{label}-{len(self._procs)}.log"
        out = log.open("wb")
        popen = subprocess.Popen(
            ["ip", "netns", "exec", netns, *argv],
            cwd=REPO,
            env=self._env(env),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent,  # one libc call in the child, no lock taken
        )
        proc = Proc(popen, log, out)
        self._procs.append(proc)
        return proc

    def spawn(
        self,
        name: str,
        argv: Sequence[str],
        ready: tuple[str, Any] | None = None,
        timeout_s: float = READY_TIMEOUT_S,
        env: dict[str, str] | None = None,
    ) -> Proc:
        """Start ``argv`` in host ``name`` (cwd the repository, ``PYTHONPATH`` including it);
        with ``ready=(key, value)``, wait for a JSON line with that key and value.

        The process gets SIGKILL if the thread that spawned it ends (``PR_SET_PDEATHSIG``), so
        a test killed outright leaves nothing running: spawn from a thread that outlives it.
        End it with :meth:`Proc.stop` (by its pid), or leave it to :meth:`close`.

        Raises:
            NetlabError: it ended or printed no ready line within ``timeout_s``.
        """
        proc = self._spawn_in(self.host(name).netns, argv, name, env)
        if ready is not None:
            try:
                proc.wait_json(*ready, timeout_s)
            except BaseException:
                proc.stop()
                raise
        return proc

    def run(
        self,
        name: str,
        argv: Sequence[str],
        timeout_s: float = 60.0,
        check: bool = False,
        env: dict[str, str] | None = None,
    ) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` in host ``name`` to its end (killed after ``timeout_s``).

        Raises:
            NetlabError: with ``check``, it exited non-zero (its output included).
        """
        return self._run_in(self.host(name).netns, argv, timeout_s, check, env)

    def _run_in(
        self,
        netns: str,
        argv: Sequence[str],
        timeout_s: float,
        check: bool,
        env: dict[str, str] | None,
    ) -> subprocess.CompletedProcess[str]:
        done = subprocess.run(
            ["ip", "netns", "exec", netns, *argv],
            cwd=REPO,
            env=self._env(env),
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        if check and done.returncode != 0:
            raise NetlabError(
                f"{' '.join(argv)} in {netns} exited {done.returncode}: "
                f"{(done.stderr or done.stdout).strip()[-2000:]}"
            )
        return done

    def tool(self, name: str, *args: str, timeout_s: float = 60.0) -> dict[str, Any]:
        """Run ``python -m tests.netlab.tools ARGS`` in host ``name``; its last JSON line."""
        done = self.run(name, [self.python, "-m", "tests.netlab.tools", *args],
                        timeout_s=timeout_s, check=True)  # fmt: skip
        result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
        return result

    def offloads(self, name: str) -> dict[str, dict[str, bool]]:
        """The offloads of both ends of host ``name``'s veth pair, each read inside its own
        namespace: interface -> offload -> on."""
        host = self.host(name)
        state: dict[str, dict[str, bool]] = {}
        for netns, iface in ((host.netns, host.iface), (self.bridge_netns, host.bridge_iface)):
            done = self._run_in(netns, [self.python, "-m", "tests.netlab.offload", "show", iface],
                                30.0, True, None)  # fmt: skip
            state.update(json.loads(done.stdout))
        return state

    def set_link(self, name: str, up: bool) -> None:
        """Set host ``name``'s veth end up or down (a cable pulled out, seen by the host)."""
        host = self.host(name)
        _ip("-n", host.netns, "link", "set", host.iface, "up" if up else "down")

    # ------------------------------------------------------------------ cleaning up

    def close(self) -> None:
        """End every process of the lab by its pid, delete its namespaces and work folder.
        Safe to call twice; runs every step even when one fails."""
        if self._closed:
            return
        self._closed = True
        self.bridge.close()
        for proc in reversed(self._procs):
            with contextlib.suppress(Exception):
                proc.stop()
        for ns in reversed(self._made):
            # anything still running in the lab's namespaces was started in them by this lab
            pids = _ip("netns", "pids", ns, check=False).split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            _ip("netns", "del", ns, check=False)
        self._made.clear()
        shutil.rmtree(self.workdir, ignore_errors=True)
        _open_labs.discard(self)


@atexit.register
def _close_open_labs() -> None:
    for lab in list(_open_labs):
        lab.close()
