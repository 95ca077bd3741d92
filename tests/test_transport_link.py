"""Unit tests of ``robot_runtime.transport.link``: endpoint checks, config building, failures
to bind or reach, the hand-over boxes and a close that returns.  Sessions use plain TCP on
127.0.0.1 with a free port each."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import pytest

from robot_runtime.errors import ConfigError, LinkError
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import (
    CLOSE_TIMEOUT_S,
    HEALTH,
    REALTIME,
    FifoBox,
    Link,
    LinkSettings,
    Mailbox,
    ServiceCall,
    ServiceQueue,
    build_config,
    check_endpoint,
)

KEYS = Keys("robots/unit")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def get(config: object, key: str) -> object:
    return json.loads(config.get_json(key))  # type: ignore[attr-defined]


# ----------------------------------------------------------------------- check_endpoint


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1:7447",
        "tls/192.168.1.10:7447",
        "tcp/[::1]:7447",
        "tcp/robot.local:7447",
        "tcp/127.0.0.1:7447#iface=lo",
        "udp/10.0.0.2:1",
        "unixsock-stream//tmp/robot.sock",
    ],
)
def test_check_endpoint_accepts_named_addresses(endpoint: str) -> None:
    assert check_endpoint(endpoint) == endpoint


@pytest.mark.parametrize(
    ("endpoint", "reason"),
    [
        ("127.0.0.1:7447", "not a zenoh endpoint"),
        ("http/127.0.0.1:80", "not a zenoh endpoint"),
        ("", "not a zenoh endpoint"),
        ("tcp/127.0.0.1", "needs a port"),
        ("tcp/127.0.0.1:0", "needs a port"),
        ("tcp/127.0.0.1:65536", "needs a port"),
        ("tcp/127.0.0.1:http", "needs a port"),
        ("tcp/0.0.0.0:7447", "every interface"),
        ("tcp/[::]:7447", "every interface"),
        ("tls/0.0.0.0:7447", "every interface"),
    ],
)
def test_check_endpoint_names_the_bad_value(endpoint: str, reason: str) -> None:
    with pytest.raises(ConfigError, match=reason) as err:
        check_endpoint(endpoint, "robot.toml", "zenoh.listen")
    text = str(err.value)
    assert repr(endpoint) in text and "robot.toml" in text and "zenoh.listen" in text


def test_link_settings_check_their_endpoints() -> None:
    with pytest.raises(ConfigError, match="listen"):
        LinkSettings(listen=("tcp/0.0.0.0:7447",))
    with pytest.raises(ConfigError, match="connect"):
        LinkSettings(connect=("tcp/localhost",))


# ------------------------------------------------------------------------- build_config


def test_defaults_turn_scouting_off_and_use_only_the_given_endpoints() -> None:
    config = build_config(LinkSettings(listen=("tcp/127.0.0.1:7000",)))
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "scouting/gossip/enabled") is False
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7000", "udp/127.0.0.1:7000"]
    assert get(config, "connect/endpoints") == []
    assert get(config, "mode") == "peer"


def test_a_file_keeps_its_endpoints_unless_told_but_never_its_scouting(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text(
        "// comment\n{ mode: 'peer', listen: { endpoints: ['tls/127.0.0.1:7001'] },\n"
        "  scouting: { multicast: { enabled: true }, gossip: { enabled: true } } }\n"
    )
    config = build_config(LinkSettings(config_file=f))
    assert get(config, "listen/endpoints") == ["tls/127.0.0.1:7001"]
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "scouting/gossip/enabled") is False
    config = build_config(LinkSettings(listen=("tcp/127.0.0.1:7002",), config_file=f))
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7002", "udp/127.0.0.1:7002"]


def test_connect_endpoints_of_a_file_get_the_connect_timeout(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text("{ connect: { endpoints: ['tls/127.0.0.1:7003'] } }")
    config = build_config(LinkSettings(config_file=f, connect_timeout_ms=1234))
    assert get(config, "connect/timeout_ms") == 1234
    assert get(config, "connect/exit_on_failure") is True


@pytest.mark.parametrize(
    "text", ["{ mode: 'peer', listen: ", "{ no_such_section: { x: 1 } }", "[1, 2]"]
)
def test_a_malformed_zenoh_file_is_one_config_error_naming_it(tmp_path: Path, text: str) -> None:
    f = tmp_path / "broken.json5"
    f.write_text(text)
    with pytest.raises(ConfigError, match="not a valid zenoh config") as err:
        build_config(LinkSettings(config_file=f))
    assert str(err.value).startswith(str(f))


def test_a_missing_zenoh_file_is_a_config_error_naming_it(tmp_path: Path) -> None:
    f = tmp_path / "absent.json5"
    with pytest.raises(ConfigError, match="cannot read") as err:
        build_config(LinkSettings(config_file=f))
    assert str(f) in str(err.value)


# ------------------------------------------------------------------ binding and reaching


def test_an_unreachable_endpoint_fails_within_the_connect_timeout() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="nothing answers") as err:
        Link(LinkSettings(connect=(endpoint,), connect_timeout_ms=300), KEYS, "brain")
    assert time.monotonic() - t0 < 3.0
    assert endpoint in str(err.value) and "brain" in str(err.value)


def test_a_port_in_use_is_a_link_error_naming_it() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        with pytest.raises(LinkError, match="in use") as err:
            Link(LinkSettings(listen=(endpoint,)), KEYS, "body")
    assert endpoint in str(err.value)


def test_pub_sub_and_a_full_service_queue_over_loopback() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    body = Link(LinkSettings(listen=(endpoint,)), KEYS, "body")
    brain = Link(LinkSettings(connect=(endpoint,)), KEYS, "brain")
    try:
        commands = Mailbox()
        body.subscribe(KEYS.command, commands)
        body.serve(["enable"], ServiceQueue(capacity=0))  # every call finds it full
        pub = brain.publisher(KEYS.command, REALTIME)
        deadline = time.monotonic() + 3.0
        got = None
        while got is None and time.monotonic() < deadline:
            pub.put(b"goal")
            got = commands.wait(0.02)
        assert got is not None and got[0] == b"goal"
        ok, words = brain.call("enable", timeout_s=2.0)
        assert not ok and "busy" in words
    finally:
        assert brain.close()
        assert body.close()


def test_close_returns_within_its_timeout_and_twice() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    body = Link(LinkSettings(listen=(endpoint,)), KEYS, "body")
    brain = Link(LinkSettings(connect=(endpoint,)), KEYS, "brain")
    body.subscribe(KEYS.command, Mailbox())
    body.serve(["status"], ServiceQueue())
    body.announce("body")
    body.publisher(KEYS.health("body"), HEALTH)
    brain.subscribe(KEYS.state, FifoBox())
    brain.watch_presence(lambda key, alive: None)
    for link in (brain, body):
        t0 = time.monotonic()
        assert link.close(timeout_s=CLOSE_TIMEOUT_S)
        assert time.monotonic() - t0 < CLOSE_TIMEOUT_S + 0.5
        assert link.close()  # a second close is a no-op


# -------------------------------------------------------------------------- hand-over


def test_mailbox_keeps_the_latest_and_counts_the_superseded() -> None:
    box = Mailbox()
    assert box.take() is None
    for payload in (b"1", b"2", b"3"):
        box.put(payload)
    item = box.take()
    assert item is not None and item[0] == b"3"
    assert (box.received, box.superseded) == (3, 2)
    assert box.take() is None
    box.put(b"4")
    assert box.take() is not None
    assert (box.received, box.superseded) == (4, 2)  # taken before the next: not superseded


def test_mailbox_wait_times_out_and_wakes_on_put() -> None:
    box = Mailbox()
    t0 = time.monotonic()
    assert box.wait(0.05) is None
    assert time.monotonic() - t0 >= 0.04
    threading.Timer(0.05, box.put, args=(b"x",)).start()
    item = box.wait(2.0)
    assert item is not None and item[0] == b"x"


def test_fifo_box_keeps_order_and_counts_what_it_drops() -> None:
    box = FifoBox(capacity=2)
    for payload in (b"a", b"b", b"c"):
        box.put(payload)
    assert [p for p, _t in box.drain()] == [b"b", b"c"]
    assert (box.received, box.dropped) == (3, 1)
    assert box.drain() == []


def test_service_queue_refuses_when_full() -> None:
    queue = ServiceQueue(capacity=2)
    calls = [ServiceCall("enable", b"", None, float(i)) for i in range(3)]
    assert [queue.put(c) for c in calls] == [True, True, False]
    assert queue.rejected == 1
    assert queue.drain() == calls[:2]
    assert queue.put(calls[2]) and queue.drain() == [calls[2]]


def test_a_file_without_listen_endpoints_listens_nowhere(tmp_path: Path) -> None:
    """Not zenoh's default (every interface, which would be refused)."""
    f = tmp_path / "z.json5"
    f.write_text("{ mode: 'peer' }")
    assert get(build_config(LinkSettings(config_file=f)), "listen/endpoints") == []
