"""Loss tolerance by design (issue 13, item 2; docs/deploy.md "Transport"): state and commands
ride a best-effort datagram link of the session (``udp/`` beside ``tcp/``, QUIC datagrams
beside ``tls/`` in the secure set), services and the rest the reliable one.

Across the netlab bridge (body and brain in their own network namespaces):

- a split ``push_forward`` run at 2 % random loss and 20 +- 10 ms each way, with a 400 ms
  outage of the TCP frames only in its middle, has no hold and no e-stop: on TCP, commands
  (100 ms body watchdog) and state (the brain's state timeout) would stop for the outage;
- state keeps arriving while only TCP is cut, with the companion link (plain and secure set);
  without it (``best_effort_link=False``) it stops for the outage, so the check can fail;
- a service call made while every UDP frame is dropped is answered: services stay on TCP;
- state and command messages fit in one datagram (no IP fragment to lose);
- a body without the companion still serves a brain that asks for it (one link, a warning).

These tests need root (CI runs as root): without it they fail, saying so.
"""

from __future__ import annotations

import itertools
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from robot_runtime.errors import ConfigError
from robot_runtime.transport import certs, messages
from robot_runtime.transport.link import (
    BEST_EFFORT_ENV,
    LinkSettings,
    best_effort_endpoints,
    build_config,
    companion,
    resolved_endpoints,
)
from tests.netlab import Netlab, Proc, require_root

pytestmark = pytest.mark.slow

PORT = 7447
#: the guard lets plain tcp/ listen beyond loopback only with this opt-in (docs/deploy.md)
LAN_ENV = {"ROBOT_RUNTIME_INSECURE_LAN": "1"}
#: largest payload that crosses as one datagram on a 1500-byte MTU with room for zenoh's
#: framing (IPv4 20 + UDP 8 + zenoh's frame and message headers, well under 72 bytes)
ONE_DATAGRAM_B = 1400
#: how long only TCP is cut (ms): longer than the body's command timeout and the brain's
#: state timeout, shorter than the link lease (1 s) with TCP's retransmissions (0.2 s, then
#: 0.4 s later).  State over the datagram link has gaps of a few ms; the checks allow 60 % of
#: the cut (a loaded machine stalls a process for tens of ms), the control needs 90 % of it.
TCP_CUT_MS = 400.0

#: in the brain's namespace: subscribe to state (and send nothing), print when ready, keep
#: every arrival time (CLOCK_MONOTONIC, the bridge's clock too) and payload size for DURATION s
PROBE = """
import json, sys, time
from pathlib import Path
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import FifoBox, Link, LinkSettings
spec = json.loads(sys.argv[1])
settings = LinkSettings(
    connect=tuple(spec["connect"]),
    config_file=Path(spec["config"]) if spec["config"] else None,
    best_effort_link=spec["best_effort"],
)
keys = Keys.for_robot("small14", None)
box = FifoBox(capacity=100000)
with Link(settings, keys, "probe") as link:
    link.subscribe(keys.state, box)
    while not box.received:
        time.sleep(0.01)
    print(json.dumps({"event": "receiving", "best_effort": list(link.best_effort),
                      "datagram_links": link.datagram_links()}), flush=True)
    time.sleep(spec["duration"])
    items = box.drain()
print(json.dumps({"event": "done", "t": [t for _, t in items],
                  "sizes": sorted({len(p) for p, _ in items})}), flush=True)
"""

#: in the brain's namespace: open a link with its companion, print when ready, wait for the
#: file argv[2] to exist, then call ``status`` (0.8 s timeout, under the datagram link's lease)
SERVICE_PROBE = """
import json, sys, time
from pathlib import Path
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import Link, LinkSettings
go = Path(sys.argv[2])
with Link(LinkSettings(connect=(sys.argv[1],)), Keys.for_robot("small14", None), "probe") as link:
    print(json.dumps({"event": "ready", "datagram_links": link.datagram_links()}), flush=True)
    while not go.exists():
        time.sleep(0.005)
    t0 = time.monotonic()
    try:
        ok, words = link.call("status", timeout_s=0.8)
        result = {"ok": ok, "words": words[:80]}
    except Exception as exc:
        result = {"ok": False, "words": str(exc)}
    print(json.dumps({"event": "done", "took_s": time.monotonic() - t0,
                      "datagram_links": link.datagram_links(), **result}), flush=True)
"""


@pytest.fixture(scope="module")
def lab() -> Iterator[Netlab]:
    require_root()
    with Netlab(("body", "brain"), seed=13) as lab:
        yield lab


@pytest.fixture
def link(lab: Netlab) -> Netlab:
    return lab.clean_link()


def _cli(lab: Netlab) -> list[str]:
    return [lab.python, "-m", "robot_runtime"]


def _body(lab: Netlab, scenario: str, *link_args: str) -> Proc:
    return lab.spawn(
        "body",
        [*_cli(lab), "body", "--backend", "sim", "--scenario", scenario, "--duration", "300",
         *link_args],
        ready=("event", "ready"),
        timeout_s=60.0,
        env=LAN_ENV,
    )  # fmt: skip


def _status(lab: Netlab, *link_args: str) -> dict[str, Any]:
    done = lab.run("brain", [*_cli(lab), "status", *link_args], timeout_s=60, env=LAN_ENV)
    assert done.returncode == 0, done.stderr
    status: dict[str, Any] = json.loads(done.stdout)
    return status


def _cut_tcp(lab: Netlab, ms: float) -> tuple[float, float]:
    """An outage of the TCP frames only, both ways, waited for; then every frame is impaired
    again (``only`` off).  Its (start, end) in CLOCK_MONOTONIC s."""
    lab.bridge.set(only="tcp")
    try:
        start, end = lab.bridge.outage(ms)
        time.sleep(ms / 1000.0)
    finally:
        lab.bridge.set(only=None)
    return start, end


def _probe_during_tcp_cut(
    lab: Netlab, connect: list[str], config: Path | None, best_effort: bool
) -> tuple[float, list[int], dict[str, Any]]:
    """The longest gap of state arrivals (s) from the start of a TCP-only cut to 300 ms after
    its end, the payload sizes, and the probe's ready line."""
    spec = {"connect": connect, "config": str(config) if config else None,
            "best_effort": best_effort, "duration": 2.0}  # fmt: skip
    probe = lab.spawn("brain", [lab.python, "-c", PROBE, json.dumps(spec)],
                      ready=("event", "receiving"), timeout_s=30.0, env=LAN_ENV)  # fmt: skip
    try:
        ready = probe.wait_json("event", "receiving", 1.0)
        time.sleep(0.5)
        start, end = _cut_tcp(lab, TCP_CUT_MS)
        done = probe.wait_json("event", "done", 30.0)
    finally:
        probe.stop()
        lab.bridge.reset()
    arrivals = [t for t in done["t"] if start - 0.05 <= t <= end + 0.3]
    marks = [start, *arrivals, end + 0.3]
    gap = max(b - a for a, b in itertools.pairwise(marks))
    return gap, done["sizes"], ready


# ---------------------------------------------------------------------- configuration


def test_every_tcp_and_tls_endpoint_gets_its_companion_unless_turned_off() -> None:
    assert companion("tcp/10.0.0.5:7447") == "udp/10.0.0.5:7447"
    assert companion("tls/robot.lan:7447") == "quic/robot.lan:7447?rel=0"
    assert companion("udp/10.0.0.5:7447") is None
    body = LinkSettings(default_listen=("tcp/127.0.0.1:7447",))
    assert best_effort_endpoints(body) == ("udp/127.0.0.1:7447",)
    assert resolved_endpoints(body) == (("tcp/127.0.0.1:7447",), ())  # messages: the primary
    config = build_config(body)
    assert json.loads(config.get_json("transport/unicast/max_links")) == 2
    brain = build_config(LinkSettings(connect=("tcp/127.0.0.1:7447",)))
    group = {"strategy": "allOf", "locators": ["tcp/127.0.0.1:7447", "udp/127.0.0.1:7447"]}
    assert json.loads(brain.get_json("connect/endpoints")) == [group]
    off = LinkSettings(connect=("tcp/127.0.0.1:7447",), best_effort_link=False)
    assert best_effort_endpoints(off) == ()
    assert json.loads(build_config(off).get_json("transport/unicast/max_links")) == 1
    # a datagram endpoint given by the user: taken as the choice, nothing added
    chosen = LinkSettings(listen=("tcp/127.0.0.1:7447", "udp/127.0.0.1:7500"))
    assert best_effort_endpoints(chosen) == ("udp/127.0.0.1:7500",)


def test_the_environment_turns_the_companion_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(BEST_EFFORT_ENV, "0")
    assert best_effort_endpoints(LinkSettings(connect=("tcp/127.0.0.1:7447",))) == ()
    monkeypatch.setenv(BEST_EFFORT_ENV, "1")
    assert best_effort_endpoints(LinkSettings(connect=("tcp/127.0.0.1:7447",))) != ()
    monkeypatch.setenv(BEST_EFFORT_ENV, "off")
    with pytest.raises(ConfigError, match=f"{BEST_EFFORT_ENV} = 'off'"):
        LinkSettings(connect=("tcp/127.0.0.1:7447",))


def test_a_files_endpoints_are_used_as_written(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    assert best_effort_endpoints(LinkSettings(config_file=f)) == ()
    # ...but a --listen given with it gets its companion
    flagged = LinkSettings(listen=("tcp/127.0.0.1:7600",), config_file=f)
    assert best_effort_endpoints(flagged) == ("udp/127.0.0.1:7600",)


def test_the_secure_set_carries_both_links_with_mutual_tls(tmp_path: Path) -> None:
    made = certs.write_secure_set(tmp_path, "10.77.0.1", PORT, "robots/small14")
    body = LinkSettings(config_file=made.configs["body"])
    brain = LinkSettings(config_file=made.configs["brain"])
    assert best_effort_endpoints(body) == ("quic/10.77.0.1:7447?rel=0",)
    assert best_effort_endpoints(brain) == ("quic/10.77.0.1:7447?rel=0",)
    assert resolved_endpoints(brain)[1] == (made.endpoint,)
    for settings in (body, brain):
        config = build_config(settings)
        assert json.loads(config.get_json("transport/link/protocols")) == ["tls", "quic"]
        assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
        assert json.loads(config.get_json("transport/unicast/max_links")) == 2


def test_state_and_commands_of_small14_fit_in_one_datagram() -> None:
    # an IP fragment lost is the whole message lost (and zenoh's own fragmentation over UDP
    # was reported to close sessions): every newest-wins message stays under the MTU
    wire = messages.STATE_WIRE_VERSION
    assert messages.state_size(14, True, wire, text_bytes=62) <= ONE_DATAGRAM_B
    assert messages.command_size(14) <= ONE_DATAGRAM_B
    # docs/deploy.md: "up to 49 joints" with the longest fall text
    assert messages.state_size(49, True, wire, 62) <= ONE_DATAGRAM_B
    assert messages.state_size(50, True, wire, 62) > ONE_DATAGRAM_B


# ---------------------------------------------------------------------- across the bridge


def test_state_rides_the_udp_link_and_fits_one_datagram(link: Netlab) -> None:
    endpoint = f"tcp/{link.address('body')}:{PORT}"
    body = _body(link, "stand", "--listen", endpoint)
    try:
        gap, sizes, ready = _probe_during_tcp_cut(link, [endpoint], None, best_effort=True)
        assert ready["best_effort"] == [f"udp/{link.address('body')}:{PORT}"]
        assert ready["datagram_links"] == [f"udp/{link.address('body')}:{PORT}"]
        assert gap < TCP_CUT_MS / 1000.0 * 0.6, f"state stopped for {gap * 1e3:.0f} ms"
        assert sizes and max(sizes) <= ONE_DATAGRAM_B, sizes
        # the body publishes the compact version (482 B here, standing: no fall text)
        assert set(sizes) == {messages.state_size(14, True, messages.STATE_WIRE_VERSION)}, sizes
        # the control: on the TCP link alone the same cut stops the state
        gap, _, ready = _probe_during_tcp_cut(link, [endpoint], None, best_effort=False)
        assert ready["best_effort"] == []
        assert ready["datagram_links"] == []
        assert gap >= TCP_CUT_MS / 1000.0 * 0.9, f"state went on for a TCP cut ({gap:.3f} s)"
    finally:
        assert body.stop() == 0, body.text()


def test_services_stay_on_the_tcp_link(link: Netlab) -> None:
    """A call made while every UDP frame is dropped is answered (over TCP): services never
    depend on the datagram link."""
    endpoint = f"tcp/{link.address('body')}:{PORT}"
    go = link.workdir / "go"
    body = _body(link, "stand", "--listen", endpoint)
    try:
        probe = link.spawn("brain", [link.python, "-c", SERVICE_PROBE, endpoint, str(go)],
                           ready=("event", "ready"), timeout_s=30.0, env=LAN_ENV)  # fmt: skip
        try:
            ready = probe.wait_json("event", "ready", 1.0)
            assert ready["datagram_links"] == [f"udp/{link.address('body')}:{PORT}"]
            link.bridge.set(only="udp")
            link.bridge.outage(700.0)
            go.touch()
            done = probe.wait_json("event", "done", 30.0)
        finally:
            link.bridge.reset()
            probe.stop()
    finally:
        assert body.stop() == 0, body.text()
    assert done["ok"] is True, done
    # it was answered while the datagram link was still there (not after it died)
    assert done["took_s"] < 0.7 and done["datagram_links"], done


def test_the_secure_set_sends_state_as_quic_datagrams(link: Netlab, tmp_path: Path) -> None:
    made = certs.write_secure_set(tmp_path, link.address("body"), PORT, "robots/small14")
    body = _body(link, "stand", "--zenoh-config", str(made.configs["body"]))
    try:
        gap, _, ready = _probe_during_tcp_cut(link, [], made.configs["brain"], best_effort=True)
        assert ready["best_effort"] == [f"quic/{link.address('body')}:{PORT}?rel=0"]
        assert len(ready["datagram_links"]) == 1, ready
        assert ready["datagram_links"][0].startswith(f"quic/{link.address('body')}:{PORT}")
        assert gap < TCP_CUT_MS / 1000.0 * 0.6, f"state stopped for {gap * 1e3:.0f} ms"
    finally:
        assert body.stop() == 0, body.text()


def test_a_body_without_the_companion_still_serves_a_brain_that_asks(
    link: Netlab, tmp_path: Path
) -> None:
    endpoint = f"tcp/{link.address('body')}:{PORT}"
    only_tcp = tmp_path / "tcp.json5"
    only_tcp.write_text(json.dumps({"listen": {"endpoints": [endpoint]}}))
    # a zenoh file on both sides (without one, both present this account's secret instead)
    empty = tmp_path / "empty.json5"
    empty.write_text("{}")
    body = _body(link, "stand", "--zenoh-config", str(only_tcp))
    try:
        argv = [*_cli(link), "status", "--zenoh-config", str(empty), "--connect", endpoint]
        t0 = time.monotonic()
        done = link.run("brain", argv, timeout_s=60, env=LAN_ENV)
        took = time.monotonic() - t0
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout)["backend"] == "sim"
        assert "answers but not its best-effort companion" in done.stderr
        assert took < 20.0  # the connect timeout (3 s), then the TCP link alone
    finally:
        assert body.stop() == 0, body.text()


def test_push_forward_at_2_percent_loss_and_a_tcp_cut_has_no_hold(
    link: Netlab, tmp_path: Path
) -> None:
    endpoint = f"tcp/{link.address('body')}:{PORT}"
    body = _body(link, "push_forward", "--listen", endpoint)
    try:
        link.bridge.set(delay_ms=20.0, jitter_ms=10.0, loss=0.02)
        brain = link.spawn(
            "brain",
            [*_cli(link), "brain", "--connect", endpoint, "--scenario", "push_forward",
             "--enable", "--duration", "10", "--out", str(tmp_path / "brain"), "--no-plots",
             "--quiet"],
            env=LAN_ENV,
        )  # fmt: skip
        time.sleep(8.0)  # well into the run (the brain starts and enables in ~2 s)
        _cut_tcp(link, TCP_CUT_MS)
        assert brain.wait(90.0) == 0, brain.text()
        stats = link.bridge.stats()
        link.bridge.reset()
        status = _status(link, "--connect", endpoint)
    finally:
        link.bridge.reset()
        body_rc = body.stop()
    assert body_rc == 0, body.text()
    counters = status["counters"]
    assert counters["watchdog_holds"] == 0, counters
    assert counters["relaxes"] == 0 and counters["torque_off_timeouts"] == 0, counters
    assert status["estop_reason"] is None, status
    assert counters["rx_ok"] > 1000, counters  # it ran (10 s of commands at 200 Hz)
    # the impairment was there: random loss both ways, and TCP frames cut
    for name in ("brain>body", "body>brain"):
        assert stats[name]["dropped_loss"] > 20, stats[name]
        assert stats[name]["dropped_outage"] > 0, stats[name]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
