"""The secure link on loopback: mutual TLS, user/password and the body's access-control list
(``configs/zenoh/lan-secure.json5``, ``robot_runtime.transport.certs``), and the loopback-only
default of the plain link.

Every test makes its own certificates in its own folder and uses its own free port on
127.0.0.1.  A "nothing arrives" check keeps sending for a while, and the same check with the
access-control list switched off shows that it is the list, not the timing, that stops it.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID

from robot_runtime.errors import ConfigError, LinkError
from robot_runtime.transport import certs
from robot_runtime.transport.keys import SERVICES, Keys
from robot_runtime.transport.link import (
    DEFAULT_ENDPOINT,
    REALTIME,
    TELEMETRY,
    Link,
    LinkSettings,
    Mailbox,
    ServiceQueue,
    build_config,
)
from robot_runtime.transport.messages import encode_ack

KEYS = Keys("robots/small14")
#: short enough to keep a refused connection fast, long enough for a TLS handshake under load
CONNECT_MS = 1000
#: how long a negative check keeps sending before it concludes nothing gets through (s)
QUIET_S = 1.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.fixture
def secure(tmp_path: Path) -> certs.SecureSet:
    return certs.write_secure_set(tmp_path / "set", "127.0.0.1", free_port(), KEYS.prefix)


class Body:
    """A body on a zenoh file: command mailbox, every service answered ``(True, name)``."""

    def __init__(self, config_file: Path) -> None:
        self.link = Link(LinkSettings(config_file=config_file), KEYS, "body")
        self.commands = Mailbox()
        self.link.subscribe(KEYS.command, self.commands)
        self.calls = ServiceQueue()
        self.link.serve(SERVICES, self.calls)
        self.link.announce("body")
        self.state = self.link.publisher(KEYS.state, REALTIME)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._answer, daemon=True)
        self._thread.start()

    def _answer(self) -> None:
        while not self._stop.wait(0.01):
            for call in self.calls.drain():
                self.link.answer(call, encode_ack(True, call.name))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        assert self.link.close()


@pytest.fixture
def body(secure: certs.SecureSet) -> Iterator[Body]:
    b = Body(secure.configs["body"])
    yield b
    b.close()


def peer(config_file: Path, who: str) -> Link:
    return Link(LinkSettings(config_file=config_file, connect_timeout_ms=CONNECT_MS), KEYS, who)


def edited(secure: certs.SecureSet, role: str, tmp_path: Path, **changes: Any) -> Path:
    """A copy of ``role``'s zenoh file with ``changes`` (``a__b`` = key ``a/b``; None deletes)."""
    text = secure.configs[role].read_text()
    data = json.loads("\n".join(line for line in text.splitlines() if not line.startswith("//")))
    for dotted, value in changes.items():
        *path, last = dotted.split("__")
        node = data
        for part in path:
            node = node[part]
        if value is None:
            del node[last]
        else:
            node[last] = value
    out = tmp_path / f"{role}-edited.json5"
    out.write_text(json.dumps(data))
    return out


def command_arrives(sender: Link, body: Body, timeout_s: float) -> bool:
    """Put a command every 20 ms until the body has one or ``timeout_s`` passed."""
    pub = sender.publisher(KEYS.command, REALTIME)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pub.put(b"goal")
        if body.commands.wait(0.02) is not None:
            return True
    return False


def wait_for(box: Mailbox, send: Any, timeout_s: float) -> bytes | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        send()
        item = box.wait(0.02)
        if item is not None:
            return item[0]
    return None


# ------------------------------------------------------------------------ the right peers


def test_brain_commands_reach_the_body_and_its_calls_are_answered(
    secure: certs.SecureSet, body: Body
) -> None:
    brain = peer(secure.configs["brain"], "brain")
    try:
        assert command_arrives(brain, body, 3.0)
        assert brain.call("enable", timeout_s=2.0) == (True, "enable")
        assert brain.call("estop", timeout_s=2.0) == (True, "estop")
        state = Mailbox()
        brain.subscribe(KEYS.state, state)
        assert wait_for(state, lambda: body.state.put(b"state"), 3.0) == b"state"
        brain.announce("brain")
        assert KEYS.presence("body") in brain.present(KEYS.presence_all)
    finally:
        assert brain.close()


def test_dashboard_reads_state_but_cannot_command_nor_call(
    secure: certs.SecureSet, body: Body
) -> None:
    dashboard = peer(secure.configs["dashboard"], "dashboard")
    try:
        state = Mailbox()
        dashboard.subscribe(KEYS.state, state)
        assert wait_for(state, lambda: body.state.put(b"state"), 3.0) == b"state"
        assert KEYS.presence("body") in dashboard.present(KEYS.presence_all)
        assert not command_arrives(dashboard, body, QUIET_S)
        with pytest.raises(LinkError, match="no body answered"):
            dashboard.call("enable", timeout_s=0.5)
        with pytest.raises(LinkError, match="no body answered"):
            dashboard.call("clear_estop", timeout_s=0.5)
        assert body.commands.received == 0
    finally:
        assert dashboard.close()


def test_the_brains_telemetry_reaches_a_dashboard_through_the_body(
    secure: certs.SecureSet, body: Body
) -> None:
    """Brain and dashboard are clients of the body, which routes between them."""
    brain = peer(secure.configs["brain"], "brain")
    dashboard = peer(secure.configs["dashboard"], "dashboard")
    try:
        telemetry = Mailbox()
        dashboard.subscribe(KEYS.telemetry, telemetry)
        pub = brain.publisher(KEYS.telemetry, TELEMETRY)
        assert wait_for(telemetry, lambda: pub.put(b"row"), 3.0) == b"row"
    finally:
        assert dashboard.close()
        assert brain.close()


def test_without_the_access_control_list_the_dashboard_could_command(
    secure: certs.SecureSet, tmp_path: Path
) -> None:
    """The control of the test above: the same set with the list off lets the dashboard in."""
    text = secure.configs["body"].read_text()
    open_text = text.replace(
        "enabled: true,\n    default_permission", "enabled: false,\n    default_permission"
    )
    assert open_text != text
    (tmp_path / "open.json5").write_text(open_text)
    body = Body(tmp_path / "open.json5")
    dashboard = peer(secure.configs["dashboard"], "dashboard")
    try:
        assert command_arrives(dashboard, body, 3.0)
        assert dashboard.call("enable", timeout_s=2.0) == (True, "enable")
    finally:
        assert dashboard.close()
        body.close()


def test_brain_password_with_the_dashboard_certificate_moves_nothing(
    secure: certs.SecureSet, body: Body, tmp_path: Path
) -> None:
    """Subjects need the user name AND the certificate's common name."""
    f = edited(
        secure,
        "brain",
        tmp_path,
        transport__link__tls__connect_certificate=str(secure.cert("dashboard")),
        transport__link__tls__connect_private_key=str(secure.key("dashboard")),
    )
    mixed = peer(f, "brain")
    try:
        assert not command_arrives(mixed, body, QUIET_S)
        with pytest.raises(LinkError, match="no body answered"):
            mixed.call("enable", timeout_s=0.5)
    finally:
        assert mixed.close()


# ---------------------------------------------------------------------- the wrong peers


@pytest.mark.parametrize(
    "case", ["wrong password", "unknown user", "no credentials", "no client certificate"]
)
def test_a_brain_without_the_right_credentials_cannot_connect(
    secure: certs.SecureSet, body: Body, tmp_path: Path, case: str
) -> None:
    table: dict[str, dict[str, Any]] = {
        "wrong password": {"transport__auth__usrpwd__password": "not-the-password"},
        "unknown user": {"transport__auth__usrpwd__user": "intruder"},
        "no credentials": {"transport__auth__usrpwd": None},
        "no client certificate": {
            "transport__link__tls__connect_certificate": None,
            "transport__link__tls__connect_private_key": None,
        },
    }
    f = edited(secure, "brain", tmp_path, **table[case])
    t0 = time.monotonic()
    with pytest.raises(LinkError, match=secure.endpoint):
        peer(f, "brain")
    assert time.monotonic() - t0 < CONNECT_MS / 1000 + 2.5
    assert body.commands.received == 0


def test_a_certificate_from_another_ca_cannot_connect(
    secure: certs.SecureSet, body: Body, tmp_path: Path
) -> None:
    other = certs.write_secure_set(tmp_path / "other", "127.0.0.1", 7447, KEYS.prefix)
    for trust in (secure.ca, other.ca):  # the other CA's cert, trusting either CA
        f = edited(
            secure,
            "brain",
            tmp_path,
            transport__link__tls__root_ca_certificate=str(trust),
            transport__link__tls__connect_certificate=str(other.cert("brain")),
            transport__link__tls__connect_private_key=str(other.key("brain")),
        )
        with pytest.raises(LinkError, match=secure.endpoint):
            peer(f, "brain")
    assert body.commands.received == 0


def test_plain_tcp_to_the_secure_body_is_refused(secure: certs.SecureSet, body: Body) -> None:
    tcp = secure.endpoint.replace("tls/", "tcp/")
    with pytest.raises(LinkError, match="nothing answers"):
        Link(LinkSettings(connect=(tcp,), connect_timeout_ms=CONNECT_MS), KEYS, "brain")


# ------------------------------------------------------------- loopback only by default


def _our_sockets() -> list[tuple[str, str, str]]:
    """(table, local address as hex, state) of every TCP/UDP socket this process holds."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        path = Path("/proc/net") / table
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                found.append((table, fields[1], fields[3]))
    return found


def _unspecified(local: str) -> bool:
    host = local.split(":")[0]
    return set(host) == {"0"}  # 00000000 (0.0.0.0) or 32 zeros (::)


def _listening(sockets: list[tuple[str, str, str]]) -> set[tuple[str, str, str]]:
    # TCP state 0A is LISTEN; any UDP socket is a receiving one
    return {s for s in sockets if s[0].startswith("udp") or s[2] == "0A"}


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net")
def test_the_default_link_listens_on_loopback_only(tmp_path: Path) -> None:
    assert DEFAULT_ENDPOINT.startswith("tcp/127.0.0.1:")
    before = _listening(_our_sockets())
    port = free_port()
    secure = certs.write_secure_set(tmp_path / "set", "127.0.0.1", free_port(), KEYS.prefix)
    links = [
        Link(LinkSettings(), KEYS, "body"),  # nothing given: listens nowhere
        Link(LinkSettings(listen=(f"tcp/127.0.0.1:{port}",)), KEYS, "body"),
        Link(LinkSettings(config_file=secure.configs["body"]), KEYS, "body"),
    ]
    try:
        new = _listening(_our_sockets()) - before
        assert not [s for s in new if _unspecified(s[1])], new
        locals_ = {s[1] for s in new}
        secure_port = int(secure.endpoint.rsplit(":", 1)[1])
        assert locals_ == {f"0100007F:{port:04X}", f"0100007F:{secure_port:04X}"}
    finally:
        for link in links:
            assert link.close()


@pytest.mark.parametrize("endpoint", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tls/0.0.0.0:7447"])
def test_build_config_refuses_every_interface_endpoints(endpoint: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="every interface") as err:
        build_config(LinkSettings(listen=(endpoint,)))
    assert endpoint in str(err.value)
    f = tmp_path / "open.json5"
    f.write_text(json.dumps({"listen": {"endpoints": [endpoint]}}))
    with pytest.raises(ConfigError, match="every interface") as err:
        build_config(LinkSettings(config_file=f))
    assert str(f) in str(err.value) and endpoint in str(err.value)


# ----------------------------------------------------------------------- the secure set


def test_the_secure_set_is_complete_and_private(secure: certs.SecureSet) -> None:
    d = secure.folder
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for role in ("body", "brain", "dashboard"):
        cert = x509.load_pem_x509_certificate(secure.cert(role).read_bytes())
        cert.verify_directly_issued_by(ca)
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == role
        assert stat.S_IMODE(secure.key(role).stat().st_mode) == 0o600
        assert stat.S_IMODE(secure.configs[role].stat().st_mode) == 0o600
    body = x509.load_pem_x509_certificate(secure.cert("body").read_bytes())
    sans = body.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    lines = secure.passwords_file.read_text().splitlines()
    assert sorted(line.split(":")[0] for line in lines) == ["brain", "dashboard"]
    assert stat.S_IMODE(secure.passwords_file.stat().st_mode) == 0o600
    text = secure.configs["body"].read_text()
    assert not [p for p in certs.PLACEHOLDERS if p in text]
    assert f'"{secure.endpoint}"' in text and f"{KEYS.prefix}/cmd" in text
    for role in ("body", "brain", "dashboard"):  # zenoh parses each one
        build_config(LinkSettings(config_file=secure.configs[role]))


def test_the_raw_template_is_refused_with_its_placeholder() -> None:
    template = certs.find_template()
    with pytest.raises(ConfigError, match="<PORT>") as err:
        build_config(LinkSettings(config_file=template))
    assert str(template) in str(err.value)


def test_the_command_line_writes_a_set_and_refuses_every_interface(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "set"
    argv = ["--out", str(out), "--address", "192.168.1.10", "--port", "7447", "--robot", "r2"]
    assert certs.main(argv) == 0
    assert "tls/192.168.1.10:7447" in capsys.readouterr().out
    assert '"robots/r2/cmd"' in (out / "body.json5").read_text()
    assert "tls/192.168.1.10:7447" in (out / "brain.json5").read_text()
    assert certs.main(["--out", str(tmp_path / "x"), "--address", "0.0.0.0"]) == 2
    assert "every interface" in capsys.readouterr().err
    assert certs.main(["--out", str(tmp_path / "y"), "--address", "::1", "--port", "0"]) == 2


def test_a_secure_handshake_that_does_not_finish_is_tried_again(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Something accepts TCP on the body's ``tls/`` port but the handshake never finishes (what
    a lossy link does to a TLS + QUIC handshake now and then): the connect is tried
    ``HANDSHAKE_ATTEMPTS`` times, warning each time, then one error says so; a port where
    nothing listens fails at the first try (the other tests here)."""
    from robot_runtime.transport.link import HANDSHAKE_ATTEMPTS

    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(16)
    port = silent.getsockname()[1]
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        silent.settimeout(0.1)
        while not stop.is_set():
            try:
                held.append(silent.accept()[0])  # accepted, never answered
            except OSError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    made = certs.write_secure_set(tmp_path / "set", "127.0.0.1", port, KEYS.prefix)
    t0 = time.monotonic()
    try:
        with (
            caplog.at_level("WARNING", logger="robot_runtime.transport.link"),
            pytest.raises(LinkError, match=f"did not finish in {CONNECT_MS} ms, 3 times"),
        ):
            peer(made.configs["brain"], "brain")
    finally:
        stop.set()
        thread.join(2.0)
        for s in held:
            s.close()
        silent.close()
    took = time.monotonic() - t0
    again = [r for r in caplog.records if "trying again" in r.getMessage()]
    assert HANDSHAKE_ATTEMPTS == 3 and len(again) == 2, [r.getMessage() for r in again]
    assert 3 * CONNECT_MS / 1000 <= took < 3 * CONNECT_MS / 1000 + 6.0, took
