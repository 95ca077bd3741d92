"""The multi-host bench (tests/netlab, docs/netlab.md): hosts in network namespaces, joined by
the user-space impairment bridge.

Traffic stays in the lab's namespaces (10.77.0.0/24). A UDP echo server runs in ``body``, a
ping-like client in ``brain``:

- a clean link delivers every probe; 20 ms each way gives round trips of at least 40 ms;
  10 % random loss is binomial; Gilbert-Elliott loss comes in bursts; jitter reorders only when
  allowed; an outage drops everything for its duration and the link recovers after it;
- TCP (1 MB) crosses intact: the veths' offloads are off, so no frame has a partial checksum;
- the lab removes its namespaces, veths, processes and folder (also on an exception, at exit,
  and those of a dead run);
- ``robot-runtime body`` in ``body`` and ``robot-runtime status`` in ``brain`` talk across the
  bridge, on plain TCP and with the secure set (TLS, certificates, access list).

These tests need root (CI runs as root): without it they fail, saying so.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.netlab import BridgeError, Netlab, NetlabError, namespaces, require_root
from tests.netlab.hosts import REPO, Proc, sweep_stale

ECHO_PORT = 9000
SINK_PORT = 9001
ZENOH_PORT = 7447


@pytest.fixture(scope="module")
def lab() -> Iterator[Netlab]:
    require_root()
    with Netlab(("body", "brain"), seed=7) as lab:
        lab.spawn("body", [lab.python, "-m", "tests.netlab.tools", "udp-echo",
                           "--bind", f"{lab.address('body')}:{ECHO_PORT}"],
                  ready=("event", "ready"))  # fmt: skip
        yield lab


@pytest.fixture
def link(lab: Netlab) -> Netlab:
    """The module's lab with a clean link and zeroed counters."""
    return lab.clean_link()


@dataclass
class Probes:
    """The result of one ``udp-probe`` run: per probe (seq, sent at, received at or None), in
    CLOCK_MONOTONIC seconds, and the order the echoes arrived in."""

    probes: list[tuple[int, float, float | None]]
    order: list[int]

    @classmethod
    def parse(cls, result: dict[str, Any]) -> Probes:
        return cls([(int(s), float(t), r) for s, t, r in result["probes"]], result["order"])

    @property
    def lost(self) -> list[int]:
        return [s for s, _, r in self.probes if r is None]

    @property
    def rtts_ms(self) -> list[float]:
        return sorted((r - t) * 1000.0 for _, t, r in self.probes if r is not None)


def probe(
    lab: Netlab, count: int, interval_ms: float, wait_ms: float = 400.0, src: str = "brain"
) -> Probes:
    """``count`` probes from ``src`` to body's echo server, every ``interval_ms``."""
    result = lab.tool(src, "udp-probe", "--to", f"{lab.address('body')}:{ECHO_PORT}",
                      "--count", str(count), "--interval-ms", str(interval_ms),
                      "--wait-ms", str(wait_ms))  # fmt: skip
    return Probes.parse(result)


def runs_of_losses(lost: list[int]) -> list[int]:
    """Lengths of the runs of consecutive lost sequence numbers."""
    runs: list[int] = []
    for i, seq in enumerate(lost):
        if i and seq == lost[i - 1] + 1:
            runs[-1] += 1
        else:
            runs.append(1)
    return runs


# ---------------------------------------------------------------------- the link itself


def test_offloads_are_off_on_both_ends_of_every_veth(lab: Netlab) -> None:
    for name in lab.hosts:
        state = lab.offloads(name)
        assert len(state) == 2
        for iface, offloads in state.items():
            assert offloads == dict.fromkeys(offloads, False), f"{iface}: {offloads}"


def test_a_clean_link_delivers_every_probe(link: Netlab) -> None:
    result = probe(link, count=300, interval_ms=1.0)
    assert len(result.probes) == 300 and result.lost == []
    stats = link.bridge.stats()
    for name in ("brain>body", "body>brain"):
        d = stats[name]
        assert d["forwarded"] >= 300, (name, d)
        assert d["dropped_loss"] == d["dropped_burst"] == d["dropped_outage"] == 0
        assert d["send_errors"] == 0 and d["delayed"] == 0


def test_20_ms_each_way_makes_round_trips_of_at_least_40_ms(link: Netlab) -> None:
    link.bridge.set(delay_ms=20.0)
    result = probe(link, count=50, interval_ms=2.0)
    assert result.lost == []
    rtts = result.rtts_ms
    assert rtts[0] >= 40.0, rtts[:5]
    # and not much more: the bridge holds frames for their delay, no longer (loose: 2 cores)
    assert rtts[len(rtts) // 2] < 40.0 + 25.0, rtts
    stats = link.bridge.stats()
    assert stats["brain>body"]["delayed"] >= 50 and stats["body>brain"]["delayed"] >= 50


def test_10_percent_loss_is_within_its_binomial_tolerance(link: Netlab) -> None:
    n, p = 1000, 0.10
    link.bridge.set("brain>body", loss=p)  # the requests only: a lost probe is one drop
    result = probe(link, count=n, interval_ms=1.0)
    lost = len(result.lost)
    tolerance = 5.0 * math.sqrt(n * p * (1 - p))  # 5 sigma: 47 of 1000
    assert abs(lost - n * p) <= tolerance, f"lost {lost} of {n}, expected {n * p:.0f}"
    stats = link.bridge.stats()
    # the bridge's count is the client's (give or take an ARP frame)
    assert abs(stats["brain>body"]["dropped_loss"] - lost) <= 3, stats["brain>body"]
    assert stats["body>brain"]["dropped_loss"] == 0


def test_gilbert_elliott_loss_comes_in_bursts(link: Netlab) -> None:
    # mean loss 0.02 / (0.02 + 0.2) = 9 %, mean burst 1 / 0.2 = 5 frames; independent loss of
    # the same rate would give runs of 1.1 frames
    link.bridge.set("brain>body", burst={"enter": 0.02, "leave": 0.2})
    result = probe(link, count=1500, interval_ms=1.0)
    runs = runs_of_losses(result.lost)
    assert 0.03 <= len(result.lost) / 1500 <= 0.2, len(result.lost)
    assert sum(runs) / len(runs) >= 2.0, runs
    assert link.bridge.stats()["brain>body"]["dropped_burst"] >= len(result.lost) - 3


def test_jitter_reorders_only_when_allowed(link: Netlab) -> None:
    link.bridge.set(delay_ms=5.0, jitter_ms=5.0)
    fifo = probe(link, count=300, interval_ms=1.0)
    assert fifo.lost == []
    assert fifo.order == sorted(fifo.order)
    assert max(fifo.rtts_ms) - min(fifo.rtts_ms) > 2.0  # the jitter is there
    assert link.bridge.stats()["brain>body"]["reordered"] == 0

    link.bridge.set(reorder=True)
    link.bridge.clear()
    free = probe(link, count=300, interval_ms=1.0)
    assert free.lost == []
    inversions = sum(1 for a, b in zip(free.order, free.order[1:], strict=False) if b < a)
    assert inversions > 10, free.order
    assert link.bridge.stats()["brain>body"]["reordered"] > 0


def test_an_outage_drops_everything_for_its_duration_then_recovers(link: Netlab) -> None:
    outage_s, margin_s = 0.5, 0.05
    client = link.spawn(
        "brain",
        [link.python, "-m", "tests.netlab.tools", "udp-probe",
         "--to", f"{link.address('body')}:{ECHO_PORT}",
         "--count", "300", "--interval-ms", "5", "--wait-ms", "400"],
        ready=("event", "started"),
    )  # fmt: skip
    time.sleep(0.3)
    start, end = link.bridge.outage(outage_s * 1000.0)
    assert end - start == pytest.approx(outage_s)
    assert client.wait(30.0) == 0, client.text()
    result = Probes.parse(client.json_lines()[-1])
    before = [r for _, t, r in result.probes if t < start - margin_s]
    during = [r for _, t, r in result.probes if start + 0.01 < t < end - margin_s]
    after = [r for _, t, r in result.probes if t > end + margin_s]
    assert len(before) >= 20 and len(during) >= 50 and len(after) >= 50
    assert all(r is not None for r in before)
    assert all(r is None for r in during)
    assert all(r is not None for r in after), "the link did not recover"
    stats = link.bridge.stats()
    assert stats["brain>body"]["dropped_outage"] >= len(during)
    assert stats["brain>body"]["down_for_ms"] == 0.0


def test_a_host_link_taken_down_loses_everything_until_it_is_up(link: Netlab) -> None:
    link.set_link("brain", up=False)
    try:
        down = probe(link, count=20, interval_ms=2.0, wait_ms=200.0)
    finally:
        link.set_link("brain", up=True)
    assert len(down.lost) == 20
    assert link.bridge.stats()["brain>body"]["received"] == 0
    assert probe(link, count=50, interval_ms=2.0).lost == []


def test_tcp_carries_1_mb_intact_across_the_bridge(link: Netlab) -> None:
    sink = link.spawn("body", [link.python, "-m", "tests.netlab.tools", "tcp-sink",
                               "--bind", f"{link.address('body')}:{SINK_PORT}"],
                      ready=("event", "ready"))  # fmt: skip
    sent = link.tool("brain", "tcp-send", "--to", f"{link.address('body')}:{SINK_PORT}",
                     "--bytes", "1000000")  # fmt: skip
    assert sink.wait(10.0) == 0
    assert sent["reply"] == {"bytes": 1_000_000, "sha256": sent["sha256"]}
    stats = link.bridge.stats()
    # 1 MB in MTU-sized frames: nothing was merged (GRO) or sent as one super-segment (TSO)
    assert stats["brain>body"]["forwarded"] >= 1_000_000 // 1500
    assert stats["brain>body"]["bytes"] >= 1_000_000
    assert stats["brain>body"]["send_errors"] == 0


def test_the_bridge_refuses_bad_requests_and_changes_nothing(link: Netlab) -> None:
    link.bridge.set(delay_ms=3.0)
    bad: list[tuple[str, dict[str, Any], str]] = [
        ("set", {"loss": 1.5}, "loss: 1.5 is not a probability"),
        ("set", {"delay_ms": 5.0, "jitter_ms": -1}, "jitter_ms: -1 is not a duration"),
        ("set", {"dir": "body>dash"}, "dir: 'body>dash' is not SRC>DST"),
        ("set", {"burst": {"enter": 0.1}}, "burst: needs 'enter' and 'leave'"),
        ("set", {"latency": 3}, "unknown setting 'latency'"),
        ("outage", {"ms": "long"}, "ms: 'long' is not a duration"),
        ("teleport", {}, "unknown op 'teleport'"),
    ]
    for op, params, message in bad:
        with pytest.raises(BridgeError, match=message.replace("(", r"\(")):
            link.bridge.request(op, **params)
    settings = link.bridge.stats()["brain>body"]["settings"]
    assert settings["delay_ms"] == 3.0 and settings["jitter_ms"] == 0.0


def test_a_third_host_gets_only_its_own_frames() -> None:
    require_root()
    with Netlab(("body", "brain", "dash"), seed=3) as lab:
        assert lab.address("dash") == "10.77.0.3"
        lab.spawn("body", [lab.python, "-m", "tests.netlab.tools", "udp-echo",
                           "--bind", f"{lab.address('body')}:{ECHO_PORT}"],
                  ready=("event", "ready"))  # fmt: skip
        probe(lab, count=5, interval_ms=2.0, src="brain")  # both learn each other (ARP)
        probe(lab, count=5, interval_ms=2.0, src="dash")
        lab.bridge.set("dash>body", loss=1.0)  # per direction: dash loses, brain does not
        lab.bridge.clear()
        assert len(probe(lab, count=100, interval_ms=1.0, src="dash").lost) == 100
        assert probe(lab, count=100, interval_ms=1.0, src="brain").lost == []
        stats = lab.bridge.stats()
        # the bridge learned where each MAC is: unicast reaches its own port only
        assert stats["body>brain"]["forwarded"] >= 100
        assert stats["body>dash"]["forwarded"] == 0 and stats["brain>dash"]["forwarded"] == 0
        assert stats["dash>body"]["dropped_loss"] >= 100


# ---------------------------------------------------------------------- cleaning up


def _root_links() -> str:
    return subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, waiting for its parent to reap it, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_a_lab_removes_its_namespaces_links_and_processes() -> None:
    require_root()
    # a namespace left by a run whose process is gone is swept by the next lab
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = f"nl{dead.pid}-1-body"
    subprocess.run(["ip", "netns", "add", stale], check=True)

    with pytest.raises(RuntimeError, match="inside the lab"), Netlab(seed=1) as lab:
        assert stale not in namespaces()
        made = set(lab.namespaces)
        assert made <= set(namespaces())
        sleeper = lab.spawn("brain", ["sleep", "300"])
        assert lab.bridge_proc is not None
        pids = [sleeper.pid, lab.bridge_proc.pid]
        workdir = lab.workdir
        raise RuntimeError("a failure inside the lab")
    assert not made & set(namespaces())
    assert lab.tag not in _root_links()
    assert not any(_alive(pid) for pid in pids)
    assert not workdir.exists()


def test_a_lab_that_fails_to_start_leaves_nothing() -> None:
    require_root()
    lab = Netlab(python="/nonexistent/python")
    with pytest.raises(NetlabError, match="nonexistent"):
        lab.__enter__()
    assert not set(lab.namespaces) & set(namespaces())
    assert not lab.workdir.exists()


def test_a_lab_left_open_is_removed_at_exit() -> None:
    require_root()
    script = textwrap.dedent("""
        import json
        from tests.netlab import Netlab
        lab = Netlab()
        lab.start()
        print(json.dumps(lab.namespaces), flush=True)
    """)  # no close: the atexit hook must do it
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    made = json.loads(done.stdout.splitlines()[-1])
    assert len(made) == 3 and not set(made) & set(namespaces())


def test_a_killed_run_leaves_no_process_and_its_namespaces_are_swept() -> None:
    require_root()
    script = textwrap.dedent("""
        import json, time
        from tests.netlab import Netlab
        lab = Netlab()
        lab.start()
        sleeper = lab.spawn("body", ["sleep", "300"])
        print(json.dumps({"namespaces": lab.namespaces, "workdir": str(lab.workdir),
                          "pids": [sleeper.pid, lab.bridge_proc.pid]}), flush=True)
        time.sleep(300)
    """)
    run = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE,
                           text=True)  # fmt: skip
    try:
        assert run.stdout is not None
        made = json.loads(run.stdout.readline())
    finally:
        run.kill()  # SIGKILL: no atexit, no finally
        run.wait(10)
    deadline = time.monotonic() + 5.0
    while any(_alive(pid) for pid in made["pids"]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in made["pids"])
    assert set(made["namespaces"]) <= set(namespaces())  # left behind, until...
    assert set(made["namespaces"]) <= set(sweep_stale())  # ...the next lab sweeps them
    assert not set(made["namespaces"]) & set(namespaces())
    assert not Path(made["workdir"]).exists()


# ---------------------------------------------------------------------- the runtime across it


def _body(lab: Netlab, *args: str) -> Proc:
    return lab.spawn(
        "body",
        [lab.python, "-m", "robot_runtime", "body", "--backend", "sim", "--scenario", "stand",
         "--duration", "120", *args],
        ready=("event", "ready"),
        timeout_s=60.0,
    )  # fmt: skip


def _status_through_the_bridge(lab: Netlab, *args: str) -> dict[str, Any]:
    lab.bridge.clear()
    done = lab.run("brain", [lab.python, "-m", "robot_runtime", "status", *args], timeout_s=60)
    assert done.returncode == 0, done.stderr
    stats = lab.bridge.stats()
    assert stats["brain>body"]["forwarded"] > 0 and stats["body>brain"]["forwarded"] > 0
    status: dict[str, Any] = json.loads(done.stdout)
    return status


def test_body_and_status_talk_across_the_bridge(link: Netlab) -> None:
    endpoint = f"tcp/{link.address('body')}:{ZENOH_PORT}"
    body = _body(link, "--listen", endpoint)
    try:
        ready = body.wait_json("event", "ready", 1.0)
        assert ready["endpoint"] == endpoint
        status = _status_through_the_bridge(link, "--connect", endpoint)
        assert status["backend"] == "sim" and status["prefix"] == "robots/small14"
    finally:
        assert body.stop() == 0, body.text()


def test_the_secure_set_works_across_the_bridge(link: Netlab, tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    made = subprocess.run(
        [sys.executable, "-m", "robot_runtime", "zenoh-certs", "--out", str(certs),
         "--address", link.address("body"), "--port", str(ZENOH_PORT)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    body = _body(link, "--zenoh-config", str(certs / "body.json5"))
    try:
        ready = body.wait_json("event", "ready", 1.0)
        assert ready["endpoint"] == f"tls/{link.address('body')}:{ZENOH_PORT}"
        status = _status_through_the_bridge(link, "--zenoh-config", str(certs / "brain.json5"))
        assert status["backend"] == "sim"
    finally:
        assert body.stop() == 0, body.text()
