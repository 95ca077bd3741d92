"""The guard on listen addresses and the local account's credential (issue 13, item 5;
``docs/deploy.md``, "Addresses" and "One machine").

- Every spelling of "every interface" that the OS accepts (``0``, ``0x0``,
  ``[::ffff:0.0.0.0]``...) is refused, by the function and at the command line, with one line
  that says what the address really is; loopback spellings pass; a LAN address needs the secure
  set or the explicit opt-in; a host name is judged by what it resolves to (a test resolver, and
  the system's own resolver reading an ``/etc/hosts`` bind-mounted in a private mount
  namespace).
- Sessions without a zenoh file present and require this account's secret: two sessions with
  different secrets never meet, and a throwaway system account cannot command a body that root
  started on the default endpoint, while root can.  That test runs in a network namespace of
  its own (``unshare --net``: its loopback, so port 7447 is free and nothing is left behind).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import sysconfig
import tempfile
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from robot_runtime.errors import ConfigError, LinkError
from robot_runtime.transport import addresses, certs, local_auth
from robot_runtime.transport.addresses import (
    INSECURE_LAN_ENV,
    AddressError,
    AddressKind,
    Protection,
    check_listen,
    parse_endpoint,
    parse_host,
)
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import DEFAULT_ENDPOINT, Link, LinkSettings, build_config
from robot_runtime.transport.link import check_endpoint as link_check_endpoint

REPO = Path(__file__).resolve().parents[1]
KEYS = Keys("robots/guard")

#: every-interface spellings that bypassed the old check (issue 13), and their kin
BYPASSES = [
    "tcp/0:7447",
    "tcp/0x0:7447",
    "tcp/[::ffff:0.0.0.0]:7447",
    "tcp/00:7447",
    "tcp/0.0:7447",
    "tcp/0x00000000:7447",
    "tcp/000.0.0:7447",
    "tcp/[::ffff:0:0]:7447",
    "tcp/[0:0:0:0:0:ffff:0.0.0.0]:7447",
    "tcp/[0:0:0:0:0:0:0:0]:7447",
    "tcp/[::0.0.0.0]:7447",
    "tcp/0.0.0.0:7447",
    "tcp/[::]:7447",
    "udp/0x0:7447",
    "tls/0:7447",
    "quic/[::ffff:0.0.0.0]:7447",
    "tcp/0:7447#iface=lo",
]
LOOPBACK = [
    "tcp/127.0.0.1:7447",
    "tcp/127.1:7447",
    "tcp/0177.1:7447",
    "tcp/0x7f.1:7447",
    "tcp/2130706433:7447",
    "tcp/127.0.0.2:7447",
    "tcp/[::1]:7447",
    "tcp/[::ffff:127.0.0.1]:7447",
    "tcp/localhost:7447",
    "udp/127.0.0.1:7447",
    "unixsock-stream//tmp/robot.sock",
]
LAN = [
    "tcp/10.77.0.1:7447",
    "tcp/192.168.1.10:7447",
    "tcp/012.077.0.1:7447",  # octal: 10.63.0.1
    "tcp/[::ffff:10.77.0.1]:7447",
    "tcp/[fe80::1%1]:7447",
    "tcp/[2001:db8::1]:7447",
    "tcp/4294967295:7447",  # 255.255.255.255
]


@pytest.fixture(autouse=True)
def no_opt_in(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No opt-in from the caller's environment (the netlab sets one); a private state folder
    for the credential."""
    monkeypatch.delenv(INSECURE_LAN_ENV, raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != INSECURE_LAN_ENV}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    env.update(extra)
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


# ------------------------------------------------------------------------ the function


@pytest.mark.parametrize("endpoint", BYPASSES)
def test_every_spelling_of_every_interface_is_refused(endpoint: str) -> None:
    with pytest.raises(ConfigError, match="listens on every interface") as err:
        link_check_endpoint(endpoint, "robot.toml", "zenoh.listen")
    text = str(err.value)
    assert repr(endpoint) in text and "robot.toml" in text and "zenoh.listen" in text
    assert ("0.0.0.0" in text) or ("'::'" in text) or (" is ::" in text), text
    assert "\n" not in text


@pytest.mark.parametrize("endpoint", BYPASSES[:3])
def test_the_lan_opt_in_does_not_open_every_interface(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(INSECURE_LAN_ENV, "1")
    with pytest.raises(ConfigError, match="every interface"):
        link_check_endpoint(endpoint, key="listen")
    with pytest.raises(ConfigError, match="every interface"):
        LinkSettings(listen=(endpoint,))


@pytest.mark.parametrize("endpoint", LOOPBACK)
def test_loopback_in_any_spelling_may_listen(endpoint: str) -> None:
    assert link_check_endpoint(endpoint, key="listen") == endpoint


@pytest.mark.parametrize("endpoint", LAN)
def test_a_lan_address_needs_the_secure_set_or_the_opt_in(
    endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(ConfigError, match="not loopback") as err:
        link_check_endpoint(endpoint, key="listen")
    assert INSECURE_LAN_ENV in str(err.value) and "secure set" in str(err.value)
    monkeypatch.setenv(INSECURE_LAN_ENV, "1")
    assert link_check_endpoint(endpoint, key="listen") == endpoint


def test_a_bad_opt_in_value_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(INSECURE_LAN_ENV, "yes")
    with pytest.raises(ConfigError, match=f"{INSECURE_LAN_ENV}='yes'"):
        link_check_endpoint("tcp/10.77.0.1:7447", key="listen")


def test_multicast_is_refused_listening_and_connecting(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(INSECURE_LAN_ENV, "1")
    for key in ("listen", "connect"):
        with pytest.raises(ConfigError, match="multicast"):
            link_check_endpoint("udp/224.0.0.224:7447", key=key)


@pytest.mark.parametrize("endpoint", ["tcp/0:7447", "tcp/0x0:7447", "tcp/[::ffff:0.0.0.0]:7447"])
def test_connecting_to_every_interface_is_refused(endpoint: str) -> None:
    with pytest.raises(ConfigError, match="not a peer's address"):
        link_check_endpoint(endpoint, key="connect")


def test_connecting_names_are_not_resolved() -> None:
    # the body may not be up yet, nor its name resolvable: zenoh reports it unreachable
    assert link_check_endpoint("tls/robot.invalid:7447", key="connect")


@pytest.mark.parametrize(
    ("host", "kind", "shown"),
    [
        ("0", AddressKind.UNSPECIFIED, "0.0.0.0"),
        ("0x0", AddressKind.UNSPECIFIED, "0.0.0.0"),
        ("::ffff:0.0.0.0", AddressKind.UNSPECIFIED, "0.0.0.0"),
        ("0177.1", AddressKind.LOOPBACK, "127.0.0.1"),
        ("127.1", AddressKind.LOOPBACK, "127.0.0.1"),
        ("::ffff:7f00:1", AddressKind.LOOPBACK, "127.0.0.1"),
        ("::1", AddressKind.LOOPBACK, "::1"),
        ("::1%lo", AddressKind.LOOPBACK, "::1"),
        ("fe80::1%1", AddressKind.NAMED, "fe80::1"),
        ("::10.0.0.1", AddressKind.NAMED, "::a00:1"),  # IPv4-compatible: not loopback
        ("012.0.0.1", AddressKind.NAMED, "10.0.0.1"),
        ("239.1.2.3", AddressKind.MULTICAST, "239.1.2.3"),
    ],
)
def test_hosts_are_read_as_the_os_reads_them(host: str, kind: AddressKind, shown: str) -> None:
    parsed = parse_host(host, 7447)
    assert parsed.kind is kind and [str(a) for a in parsed.addresses] == [shown]
    assert not parsed.name


def _resolver(table: dict[str, list[str]]) -> addresses.Resolver:
    def resolve(host: str, port: int) -> list[str]:
        if host not in table:
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return table[host]

    return resolve


@pytest.mark.parametrize(
    ("found", "match"),
    [
        (["0.0.0.0"], "every interface"),
        (["::"], "every interface"),
        (["::ffff:0.0.0.0"], "every interface"),
        (["127.0.0.1", "0.0.0.0"], "every interface"),  # the least safe of them counts
        (["127.0.0.1", "10.0.0.5"], "not loopback"),
        (["10.0.0.5"], "not loopback"),
    ],
)
def test_a_name_is_judged_by_what_it_resolves_to(found: list[str], match: str) -> None:
    resolve = _resolver({"robot.lan": found})
    with pytest.raises(AddressError, match=match) as err:
        check_listen(parse_endpoint("tcp/robot.lan:7447"), Protection.defaults(False), resolve)
    assert "'robot.lan' resolves to" in str(err.value)


def test_a_name_that_resolves_to_loopback_may_listen_and_an_unknown_one_not() -> None:
    resolve = _resolver({"me": ["127.0.0.1", "::1"]})
    host = check_listen(parse_endpoint("tcp/me:7447"), Protection.defaults(False), resolve)
    assert host is not None and host.kind is AddressKind.LOOPBACK and host.name
    with pytest.raises(AddressError, match="does not resolve"):
        check_listen(parse_endpoint("tcp/who:7447"), Protection.defaults(False), resolve)


@pytest.mark.parametrize("endpoint", ["tcp/:7447", "tcp/[]:7447", "tcp/0 :7447", "tcp/a b:7447"])
def test_a_malformed_host_is_named(endpoint: str) -> None:
    with pytest.raises(ConfigError, match="host") as err:
        link_check_endpoint(endpoint, key="listen")
    assert repr(endpoint) in str(err.value)


# ---------------------------------------------------------------------- the secure set


@pytest.fixture
def secure(tmp_path: Path) -> certs.SecureSet:
    return certs.write_secure_set(tmp_path / "set", "10.77.0.1", free_port(), KEYS.prefix)


def test_the_secure_set_may_listen_on_a_lan_address_and_on_every_interface(
    secure: certs.SecureSet,
) -> None:
    build_config(LinkSettings(config_file=secure.configs["body"]))  # tls/10.77.0.1
    for endpoint in ("tls/0:7447", "tls/[::ffff:0.0.0.0]:7447", "tls/0.0.0.0:7447"):
        settings = LinkSettings(listen=(endpoint,), config_file=secure.configs["body"])
        build_config(settings)


def test_plain_tcp_beside_the_secure_set_is_refused(secure: certs.SecureSet) -> None:
    settings = LinkSettings(listen=("tcp/0:7447",), config_file=secure.configs["body"])
    with pytest.raises(ConfigError, match="plain tcp/ is not its protocol") as err:
        build_config(settings)
    assert "<command line>" in str(err.value)


@pytest.mark.parametrize(
    ("old", "new", "missing"),
    [
        ("enabled: true,\n    default_permission", "enabled: false,\n    default_permission",
         "access_control is not enabled"),
        ('default_permission: "deny"', 'default_permission: "allow"',
         "default_permission is not deny"),
        ("enable_mtls: true", "enable_mtls: false", "enable_mtls is not true"),
        ("usrpwd: { dictionary_file:", "usrpwd: { user: 'x', password:",
         "no transport/auth/usrpwd/dictionary_file"),
    ],
)  # fmt: skip
def test_a_file_short_of_the_secure_set_may_not_listen_beyond_loopback(
    secure: certs.SecureSet, tmp_path: Path, old: str, new: str, missing: str
) -> None:
    text = secure.configs["body"].read_text()
    assert old in text
    f = tmp_path / "weak.json5"
    f.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError, match="not loopback") as err:
        build_config(LinkSettings(config_file=f))
    assert missing in str(err.value) and str(f) in str(err.value)


# ------------------------------------------------------------------- at the command line


def _body(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robot_runtime", "body", "--backend", "sim", "--duration", "1",
         *args],
        cwd=REPO, env=env or _env(), capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def _one_line(done: subprocess.CompletedProcess[str]) -> str:
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert not done.stdout.strip(), done.stdout  # never ready
    return lines[0]


@pytest.mark.parametrize(
    ("endpoint", "reading"),
    [
        ("tcp/0:7447", "'0' is 0.0.0.0"),
        ("tcp/0x0:7447", "'0x0' is 0.0.0.0"),
        ("tcp/[::ffff:0.0.0.0]:7447", "'::ffff:0.0.0.0' is 0.0.0.0"),
    ],
)
def test_the_bypasses_are_refused_at_the_command_line(endpoint: str, reading: str) -> None:
    line = _one_line(_body("--listen", endpoint))
    assert repr(endpoint) in line and reading in line and "every interface" in line, line


def test_a_lan_address_at_the_command_line_says_how_to_allow_it() -> None:
    line = _one_line(_body("--listen", "tcp/10.77.0.1:7447"))
    assert "not loopback" in line and INSECURE_LAN_ENV in line and "secure set" in line, line


def test_a_name_that_the_system_resolves_to_every_interface_is_refused(tmp_path: Path) -> None:
    """The system's resolver (glibc, ``/etc/hosts``) says ``rrguard-null`` is 0.0.0.0: an
    ``/etc/hosts`` bind-mounted in a private mount namespace of this one command."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.fail("this test needs root and util-linux's unshare", pytrace=False)
    hosts = tmp_path / "hosts"
    hosts.write_text("127.0.0.1 localhost\n0.0.0.0 rrguard-null\n10.77.0.9 rrguard-lan\n")
    script = 'mount --bind "$0" /etc/hosts && exec "$@"'
    for name, words in (("rrguard-null", "every interface"), ("rrguard-lan", "not loopback")):
        done = subprocess.run(
            ["unshare", "--mount", "--propagation", "private", "sh", "-c", script, str(hosts),
             sys.executable, "-m", "robot_runtime", "body", "--backend", "sim", "--duration",
             "1", "--listen", f"tcp/{name}:7447"],
            cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        line = _one_line(done)
        assert f"'{name}' resolves to" in line and words in line, line


# ------------------------------------------------------------------ the local credential


def test_the_credential_is_made_once_and_private(tmp_path: Path) -> None:
    path = local_auth.credential_path()
    assert path == tmp_path / "state" / "robot-runtime" / "local-auth"
    first = local_auth.local_credential()
    assert first.path == path and first.user == local_auth.LOCAL_USER
    assert len(first.password) >= 40
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert local_auth.local_credential() == first  # read again, not remade
    config = build_config(LinkSettings(default_listen=(DEFAULT_ENDPOINT,)))
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == str(path)
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "local"


def test_a_credential_other_accounts_could_read_is_refused() -> None:
    path = local_auth.local_credential().path
    path.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600") as err:
        build_config(LinkSettings(default_connect=(DEFAULT_ENDPOINT,)))
    assert str(path) in str(err.value)


def test_a_zenoh_file_brings_its_own_authentication(secure: certs.SecureSet) -> None:
    config = build_config(LinkSettings(config_file=secure.configs["brain"]))
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "brain"
    assert not local_auth.credential_path().exists()


@pytest.fixture
def two_states(tmp_path: Path) -> Iterator[tuple[str, str]]:
    yield str(tmp_path / "a"), str(tmp_path / "b")


def _meet(
    monkeypatch: pytest.MonkeyPatch, proto: str, body_state: str, brain_state: str
) -> bytes | None:
    endpoint = f"{proto}/127.0.0.1:{free_port()}"
    monkeypatch.setenv("XDG_STATE_HOME", body_state)
    body = Link(LinkSettings(listen=(endpoint,)), KEYS, "body")
    try:
        body.offer(KEYS.prefix + "/probe", b"here")
        monkeypatch.setenv("XDG_STATE_HOME", brain_state)
        settings = LinkSettings(connect=(endpoint,), connect_timeout_ms=800)
        try:
            brain = Link(settings, KEYS, "brain")
        except LinkError:
            return None
        try:
            return brain.fetch(KEYS.prefix + "/probe", 2.0)
        finally:
            assert brain.close()
    finally:
        assert body.close()


@pytest.mark.parametrize("proto", ["tcp", "udp"])
def test_sessions_of_one_credential_meet_and_of_two_never(
    monkeypatch: pytest.MonkeyPatch, two_states: tuple[str, str], proto: str
) -> None:
    a, b = two_states
    assert _meet(monkeypatch, proto, a, a) == b"here"
    assert _meet(monkeypatch, proto, a, b) is None  # refused in the handshake: no session


# --------------------------------------------------------------- a second local account

#: Run as root inside ``unshare --net`` (its own loopback): a body on the defaults, then
#: ``status`` and ``enable`` as the other account, a raw zenoh client as that account, and
#: ``status`` as root.  Prints one JSON line of what happened.
_DRIVER = textwrap.dedent("""
    import ctypes, json, os, signal, subprocess, sys
    user, user_home, root_home, user_python, user_path = sys.argv[1:6]
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    env = {k: v for k, v in os.environ.items()
           if k not in ("XDG_STATE_HOME", "ROBOT_RUNTIME_INSECURE_LAN")}
    env["HOME"] = root_home
    libc = ctypes.CDLL(None)
    body = subprocess.Popen(
        [sys.executable, "-m", "robot_runtime", "body", "--backend", "sim", "--scenario", "stand",
         "--duration", "90"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: libc.prctl(1, signal.SIGKILL))
    out = {}
    try:
        out["ready"] = json.loads(body.stdout.readline())
        def as_user(*argv):
            cmd = ["runuser", "-u", user, "--", "env", "-i", "HOME=" + user_home,
                   "PATH=/usr/bin:/bin", "PYTHONPATH=" + user_path, user_python, *argv]
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
            return {"rc": done.returncode, "out": done.stdout, "err": done.stderr}
        out["user_status"] = as_user("-m", "robot_runtime", "status")
        out["user_enable"] = as_user("-m", "robot_runtime", "enable")
        out["user_raw"] = as_user("-c", RAW)
        out["user_reads_secret"] = as_user(
            "-c", "import sys; print(open(sys.argv[1]).read())",
            os.path.join(root_home, ".local/state/robot-runtime/local-auth"))
        done = subprocess.run([sys.executable, "-m", "robot_runtime", "status"], env=env,
                              capture_output=True, text=True, timeout=60)
        out["root_status"] = {"rc": done.returncode, "out": done.stdout, "err": done.stderr}
    finally:
        body.send_signal(signal.SIGTERM)
        try:
            body.wait(20)
        except subprocess.TimeoutExpired:
            body.kill()
            body.wait(5)
    out["body_rc"] = body.returncode
    print(json.dumps(out))
""")
#: A zenoh client with no credential at all, straight to the default endpoint.
_RAW = textwrap.dedent("""
    import json, zenoh
    c = zenoh.Config()
    for k, v in {"mode": "client", "connect/endpoints": ["tcp/127.0.0.1:7447"],
                 "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                 "connect/timeout_ms": 1500, "connect/exit_on_failure": True}.items():
        c.insert_json5(k, json.dumps(v))
    try:
        s = zenoh.open(c)
    except Exception as e:
        print("refused:", str(e).split(" at /")[0])
        raise SystemExit(3)
    replies = [r for r in s.get("robots/small14/svc/status", timeout=2.0) if r.ok]
    print("got a session;", len(replies), "replies")
""")


def _user_python(user: str, tmp: Path) -> tuple[str, str]:
    """An interpreter and a ``PYTHONPATH`` with which ``user`` can import ``robot_runtime``
    and ``zenoh``: this one if it can, else one of the same version from the system; the
    repository and the site-packages as they are if it can read them, else a copy."""
    purelib = sysconfig.get_paths()["purelib"]
    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    pythons = [sys.executable, *(f"{d}/{version}" for d in ("/usr/bin", "/usr/local/bin"))]

    def works(python: str, path: str) -> bool:
        probe = ["runuser", "-u", user, "--", "env", "-i", f"PYTHONPATH={path}", python, "-c",
                 "import numpy, zenoh, robot_runtime.cli"]  # fmt: skip
        return subprocess.run(probe, capture_output=True, timeout=60).returncode == 0

    paths = [f"{REPO}{os.pathsep}{purelib}"]
    copy = tmp / "pkgs"
    tried = []
    for path in [*paths, str(copy)]:
        if path == str(copy) and not copy.exists():
            copy.mkdir(mode=0o755)
            shutil.copytree(REPO / "robot_runtime", copy / "robot_runtime")
            shutil.copytree(REPO / "configs", copy / "configs")
            for name in os.listdir(purelib):
                if name.split("-")[0].split(".")[0] in ("zenoh", "numpy", "numpy_libs"):
                    src = Path(purelib) / name
                    (shutil.copytree if src.is_dir() else shutil.copy2)(src, copy / name)
            subprocess.run(["chmod", "-R", "a+rX", str(tmp)], check=True)
        for python in pythons:
            if Path(python).exists() and works(python, path):
                return python, path
            tried.append(f"{python} with {path}")
    pytest.fail(f"account {user} cannot run robot_runtime: tried {tried}", pytrace=False)


def test_another_local_account_cannot_command_the_robot() -> None:
    if os.geteuid() != 0 or not all(shutil.which(t) for t in ("useradd", "runuser", "unshare")):
        pytest.fail("this test needs root, useradd, runuser and unshare", pytrace=False)
    user = f"rrtest{os.getpid()}"
    made = subprocess.run(
        ["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", user],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    tmp = Path(tempfile.mkdtemp(prefix="rrguard-"))  # under /tmp: the account can traverse it
    try:
        tmp.chmod(0o755)
        user_home, root_home = tmp / "user", tmp / "root"
        user_home.mkdir()
        shutil.chown(user_home, user, user)
        root_home.mkdir(mode=0o755)  # open folder: the credential's own modes must do the work
        python, path = _user_python(user, tmp)
        done = subprocess.run(
            ["unshare", "--net", sys.executable, "-c", _DRIVER.replace("RAW", repr(_RAW)),
             user, str(user_home), str(root_home), python, path],
            cwd=REPO, env=_env(), capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        out = json.loads(done.stdout.strip().splitlines()[-1])
    finally:
        subprocess.run(["userdel", user], capture_output=True, timeout=30)
        shutil.rmtree(tmp, ignore_errors=True)
    assert out["ready"]["endpoint"] == DEFAULT_ENDPOINT
    for what in ("user_status", "user_enable"):
        r = out[what]
        assert r["rc"] != 0 and "nothing answers" in r["err"] and "Traceback" not in r["err"], r
    assert out["user_raw"]["rc"] == 3 and "refused:" in out["user_raw"]["out"], out["user_raw"]
    assert out["user_reads_secret"]["rc"] != 0, out["user_reads_secret"]
    assert "Permission denied" in out["user_reads_secret"]["err"]
    root = out["root_status"]
    assert root["rc"] == 0, root
    assert json.loads(root["out"])["backend"] == "sim"
    assert out["body_rc"] == 0
