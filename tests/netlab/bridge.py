"""A user-space L2 bridge that impairs the links between the bench's hosts.

This kernel has no ``sch_netem``, so the impairment lives here: a process in the ``bridge``
namespace opens an AF_PACKET raw socket on each of its ports (one veth per host) and forwards
every Ethernet frame to the port of its destination MAC (learned from source addresses; unknown
and broadcast destinations go to every other port). On the way, each *direction* (``SRC>DST``,
named by the hosts, e.g. ``brain>body``) applies, in this order:

1. an **outage**: while the link is down (until a deadline, set by ``outage``) every frame is
   dropped. Frames already in the delay line when it starts were on the wire and still arrive.
2. **bursty loss**, a Gilbert-Elliott chain: per frame, a *good* state turns *bad* with
   probability ``enter`` and a bad one good with ``leave``; the frame is then lost with
   ``loss_bad`` (default 1) or ``loss_good`` (default 0). Mean burst length ``1/leave`` frames,
   mean loss ``enter/(enter+leave)`` with the defaults.
3. **random loss** with probability ``loss`` (independent per frame).
4. **delay** ``delay_ms`` plus **jitter** drawn uniformly in ``[-jitter_ms, +jitter_ms]``
   (never below zero). With ``reorder`` false (the default) a frame never overtakes the one
   before it in its direction (a FIFO: jitter only stretches gaps); with ``reorder`` true each
   frame keeps its own draw, so frames can arrive out of order.

With ``only`` set to ``"tcp"`` or ``"udp"``, all of the above (outage included) applies to the
IPv4 frames of that protocol only; every other frame of the direction crosses at once, unimpaired
(it counts in ``bypassed``).

Control: a unix stream socket (a path, so the test process in another namespace reaches it).
One JSON object a line in, one JSON object a line out, ``{"ok": true, ...}`` or ``{"ok": false,
"error": "..."}``. Operations (``dir`` is ``SRC>DST``, either side may be ``*``; default ``*``,
every direction):

- ``{"op": "ping"}``: ``now`` (CLOCK_MONOTONIC, s), the ports and directions;
- ``{"op": "set", "dir": D, "delay_ms": 20, "jitter_ms": 5, "reorder": false, "loss": 0.1,
  "burst": {"enter": 0.02, "leave": 0.25} | null, "only": "tcp" | "udp" | null}``: change only
  the keys given;
- ``{"op": "reset", "dir": D}``: no impairment (outage ended too);
- ``{"op": "outage", "dir": D, "ms": 500}``: link down from now for ``ms``; replies ``start``,
  ``end`` (CLOCK_MONOTONIC, s). ``{"op": "up", "dir": D}`` ends it early;
- ``{"op": "stats"}``: per-direction counters and settings; ``{"op": "clear"}`` zeroes counters;
- ``{"op": "quit"}``: the bridge exits (after replying).

Counters per direction: ``received`` (frames read from the source port), ``forwarded``,
``bytes``, ``dropped_outage``, ``dropped_burst``, ``dropped_loss``, ``delayed`` (frames held
more than zero), ``reordered`` (frames sent before one that arrived earlier), ``send_errors``,
``queued`` (now in the delay line) and ``max_queued``. Frames whose destination is their own
port, or that the bridge cannot deliver anywhere, count in ``stats.unroutable``.

Start: ``python -m tests.netlab.bridge --port body=IFACE --port brain=IFACE --control PATH
[--seed N]`` inside the bridge namespace. It turns the ports' offloads and IPv6 off, sets them
up and promiscuous, and prints ``{"event": "ready", ...}`` once the control socket listens.
SIGTERM or SIGINT end it cleanly.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import heapq
import json
import os
import random
import select
import signal
import socket
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from tests.netlab.offload import OffloadError, disable_ipv6, set_link, set_offloads

ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4
#: Largest frame read (an MTU of 1500 plus the header; offloads off, nothing bigger arrives).
MAX_FRAME = 65536
#: Frames read from one port per wake-up before the others get their turn.
BATCH = 64
SOCKET_BUFFER = 4 * 1024 * 1024
#: IPv4 protocol numbers of the protocols ``only`` may name.
IP_PROTOCOLS = {"tcp": 6, "udp": 17}


def ip_protocol(frame: bytes) -> int | None:
    """The IPv4 protocol number of an Ethernet ``frame``, or ``None`` (not IPv4)."""
    if len(frame) < 24 or frame[12:14] != b"\x08\x00":
        return None
    return frame[23]


class BridgeError(RuntimeError):
    """A control request was refused (the bridge's one-line reason) or the bridge is gone."""


@dataclass
class Burst:
    """Gilbert-Elliott loss: per-frame transition probabilities and the loss in each state."""

    enter: float
    leave: float
    loss_bad: float = 1.0
    loss_good: float = 0.0


@dataclass
class Impairment:
    """What one direction does to its frames (see the module docstring)."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder: bool = False
    loss: float = 0.0
    burst: Burst | None = None
    #: impair only the IPv4 frames of this protocol ("tcp", "udp"); None: every frame
    only: str | None = None


@dataclass
class Counters:
    """Per-direction frame counters (see the module docstring)."""

    received: int = 0
    forwarded: int = 0
    bytes: int = 0
    dropped_outage: int = 0
    dropped_burst: int = 0
    dropped_loss: int = 0
    delayed: int = 0
    reordered: int = 0
    send_errors: int = 0
    queued: int = 0
    max_queued: int = 0
    bypassed: int = 0


@dataclass
class Direction:
    """One direction's settings, state and counters."""

    name: str
    out_port: int
    impairment: Impairment = field(default_factory=Impairment)
    counters: Counters = field(default_factory=Counters)
    down_until: float = 0.0
    bad: bool = False
    last_due: float = 0.0
    #: arrival number of the last frame sent (to count overtakes)
    last_sent_seq: int = -1

    def report(self, now: float) -> dict[str, Any]:
        return {
            "settings": asdict(self.impairment),
            "down_for_ms": max(0.0, (self.down_until - now) * 1000.0),
            **asdict(self.counters),
        }


def _probability(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1:
        raise BridgeError(f"{key}: {value!r} is not a probability in 0..1")
    return float(value)


def _milliseconds(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 60_000:
        raise BridgeError(f"{key}: {value!r} is not a duration in 0..60000 ms")
    return float(value)


def _burst(value: Any) -> Burst | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise BridgeError(f"burst: {value!r} is not an object or null")
    known = {f.name for f in fields(Burst)}
    unknown = sorted(set(value) - known)
    if unknown:
        raise BridgeError(f"burst: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
    if "enter" not in value or "leave" not in value:
        raise BridgeError("burst: needs 'enter' and 'leave'")
    return Burst(**{k: _probability(f"burst.{k}", v) for k, v in value.items()})


def apply_settings(imp: Impairment, request: dict[str, Any]) -> None:
    """Change the keys of ``request`` that name settings of ``imp`` (validated first: a bad
    value changes nothing).

    Raises:
        BridgeError: naming the key and the value.
    """
    new = Impairment(**asdict(imp))
    new.burst = Burst(**asdict(imp.burst)) if imp.burst else None
    for key, value in request.items():
        if key in ("op", "dir"):
            continue
        if key in ("delay_ms", "jitter_ms"):
            setattr(new, key, _milliseconds(key, value))
        elif key == "loss":
            new.loss = _probability(key, value)
        elif key == "reorder":
            if not isinstance(value, bool):
                raise BridgeError(f"reorder: {value!r} is not true or false")
            new.reorder = value
        elif key == "burst":
            new.burst = _burst(value)
        elif key == "only":
            if value not in (None, *IP_PROTOCOLS):
                raise BridgeError(
                    f"only: {value!r} is not one of {', '.join(IP_PROTOCOLS)} or null"
                )
            new.only = value
        else:
            raise BridgeError(f"unknown setting {key!r}")
    for f in fields(Impairment):
        setattr(imp, f.name, getattr(new, f.name))


class Bridge:
    """The forwarding loop: ports, directions, the delay line and the control socket.

    Args:
        ports: host name -> interface name (at least two), in this namespace.
        control: path of the control socket (created; removed on exit).
        seed: seed of the loss and jitter draws.
    """

    def __init__(self, ports: dict[str, str], control: Path, seed: int = 0) -> None:
        if len(ports) < 2:
            raise BridgeError("a bridge needs at least two ports")
        self.names = list(ports)
        self.ifaces = list(ports.values())
        self.rng = random.Random(seed)
        self.socks: list[socket.socket] = []
        for iface in self.ifaces:
            sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
            sock.bind((iface, ETH_P_ALL))
            sock.setblocking(False)
            self.socks.append(sock)
        self.dirs: dict[tuple[int, int], Direction] = {
            (i, j): Direction(f"{a}>{b}", j)
            for i, a in enumerate(self.names)
            for j, b in enumerate(self.names)
            if i != j
        }
        self.macs: dict[bytes, int] = {}
        self.unroutable = 0
        #: the delay line: (due time, arrival number, direction key, frame)
        self.line: list[tuple[float, int, tuple[int, int], bytes]] = []
        self.seq = 0
        self.control_path = control
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        with contextlib.suppress(FileNotFoundError):
            control.unlink()
        self.listener.bind(str(control))
        self.listener.listen(8)
        self.listener.setblocking(False)
        self.clients: dict[socket.socket, bytearray] = {}
        self.running = True
        # a signal writes a byte here, so select wakes at once (see main)
        self.wakeup, self.wakeup_w = socket.socketpair()
        self.wakeup.setblocking(False)
        self.wakeup_w.setblocking(False)

    # ------------------------------------------------------------------ forwarding

    def _targets(self, port: int, frame: bytes) -> list[int]:
        dst, src = frame[0:6], frame[6:12]
        if not src[0] & 1:
            self.macs[src] = port
        out = self.macs.get(dst) if not dst[0] & 1 else None
        if out is None:
            return [j for j in range(len(self.socks)) if j != port]
        return [out] if out != port else []

    def _admit(self, d: Direction, now: float) -> bool:
        """Whether a frame entering ``d`` at ``now`` survives outage and loss (counted)."""
        imp, c = d.impairment, d.counters
        if now < d.down_until:
            c.dropped_outage += 1
            return False
        if imp.burst is not None:
            b = imp.burst
            if d.bad:
                d.bad = self.rng.random() >= b.leave
            else:
                d.bad = self.rng.random() < b.enter
            if self.rng.random() < (b.loss_bad if d.bad else b.loss_good):
                c.dropped_burst += 1
                return False
        if imp.loss > 0 and self.rng.random() < imp.loss:
            c.dropped_loss += 1
            return False
        return True

    def _receive(self, port: int, now: float) -> None:
        sock = self.socks[port]
        for _ in range(BATCH):
            try:
                frame, addr = sock.recvfrom(MAX_FRAME)
            except BlockingIOError:
                return
            except OSError:
                return  # e.g. ENETDOWN while a host's link is set down
            if addr[2] == PACKET_OUTGOING or len(frame) < 14:
                continue  # our own transmissions, seen on the socket too
            targets = self._targets(port, frame)
            if not targets:
                self.unroutable += 1
            for out in targets:
                key = (port, out)
                d = self.dirs[key]
                d.counters.received += 1
                imp = d.impairment
                if imp.only is not None and ip_protocol(frame) != IP_PROTOCOLS[imp.only]:
                    d.counters.bypassed += 1
                    self.seq += 1
                    heapq.heappush(self.line, (now, self.seq, key, frame))
                    d.counters.queued += 1
                    continue
                if not self._admit(d, now):
                    continue
                hold = imp.delay_ms
                if imp.jitter_ms:
                    hold += self.rng.uniform(-imp.jitter_ms, imp.jitter_ms)
                due = now + max(0.0, hold) / 1000.0
                if not imp.reorder:
                    due = max(due, d.last_due)
                d.last_due = max(d.last_due, due)
                if due > now:
                    d.counters.delayed += 1
                self.seq += 1
                heapq.heappush(self.line, (due, self.seq, key, frame))
                d.counters.queued += 1
                d.counters.max_queued = max(d.counters.max_queued, d.counters.queued)

    def _send_due(self, now: float) -> None:
        while self.line and self.line[0][0] <= now:
            _, seq, key, frame = heapq.heappop(self.line)
            d = self.dirs[key]
            d.counters.queued -= 1
            try:
                self.socks[d.out_port].send(frame)
            except OSError:
                d.counters.send_errors += 1
                continue
            d.counters.forwarded += 1
            d.counters.bytes += len(frame)
            if seq < d.last_sent_seq:
                d.counters.reordered += 1
            d.last_sent_seq = max(d.last_sent_seq, seq)

    # ------------------------------------------------------------------ control

    def _select(self, spec: Any) -> list[Direction]:
        spec = "*" if spec is None else spec
        if not isinstance(spec, str):
            raise BridgeError(f"dir: {spec!r} is not a string SRC>DST")
        if spec in ("*", "both"):
            return list(self.dirs.values())
        src, sep, dst = spec.partition(">")
        for side in (src, dst):
            if not sep or (side != "*" and side not in self.names):
                raise BridgeError(
                    f"dir: {spec!r} is not SRC>DST with SRC, DST in {self.names} or '*'"
                )
        return [
            d
            for (i, j), d in self.dirs.items()
            if src in ("*", self.names[i]) and dst in ("*", self.names[j])
        ]

    def handle(self, request: Any) -> dict[str, Any]:
        """The reply to one control request (see the module docstring)."""
        if not isinstance(request, dict) or not isinstance(request.get("op"), str):
            raise BridgeError('a request is a JSON object with "op"')
        op = request["op"]
        now = time.monotonic()
        if op == "ping":
            return {"now": now, "ports": dict(zip(self.names, self.ifaces, strict=True)),
                    "dirs": [d.name for d in self.dirs.values()]}  # fmt: skip
        if op == "stats":
            return {
                "now": now,
                "unroutable": self.unroutable,
                "dirs": {d.name: d.report(now) for d in self.dirs.values()},
            }
        if op == "clear":
            for d in self.dirs.values():
                queued = d.counters.queued
                d.counters = Counters(queued=queued, max_queued=queued)
            self.unroutable = 0
            return {}
        if op == "quit":
            self.running = False
            return {}
        chosen = self._select(request.get("dir"))
        if op == "set":
            for d in chosen:
                apply_settings(d.impairment, request)
            return {"dirs": {d.name: asdict(d.impairment) for d in chosen}}
        if op == "reset":
            for d in chosen:
                d.impairment = Impairment()
                d.down_until = 0.0
                d.bad = False
            return {}
        if op == "outage":
            ms = _milliseconds("ms", request.get("ms"))
            for d in chosen:
                d.down_until = now + ms / 1000.0
            return {"start": now, "end": now + ms / 1000.0, "dirs": [d.name for d in chosen]}
        if op == "up":
            for d in chosen:
                d.down_until = 0.0
            return {}
        raise BridgeError(f"unknown op {op!r}")

    def _serve(self, client: socket.socket) -> None:
        buf = self.clients[client]
        try:
            data = client.recv(65536)
        except OSError:
            data = b""
        if not data:
            del self.clients[client]
            client.close()
            return
        buf += data
        while b"\n" in buf:
            line, _, rest = bytes(buf).partition(b"\n")
            buf[:] = rest
            try:
                reply = {"ok": True, **self.handle(json.loads(line))}
            except (BridgeError, ValueError, TypeError) as exc:
                reply = {"ok": False, "error": str(exc)}
            with contextlib.suppress(OSError):
                client.sendall(json.dumps(reply).encode() + b"\n")

    # ------------------------------------------------------------------ loop

    def run(self) -> None:
        """Forward until ``quit`` or a signal sets :attr:`running` false."""
        readable: list[Any] = [*self.socks, self.listener, self.wakeup]
        while self.running:
            now = time.monotonic()
            self._send_due(now)
            timeout = max(0.0, self.line[0][0] - now) if self.line else 0.5
            try:
                ready, _, _ = select.select([*readable, *self.clients], [], [], timeout)
            except InterruptedError:
                continue
            now = time.monotonic()
            for r in ready:
                if r is self.wakeup:
                    with contextlib.suppress(BlockingIOError):
                        self.wakeup.recv(64)
                elif r is self.listener:
                    with contextlib.suppress(BlockingIOError):
                        client, _ = self.listener.accept()
                        self.clients[client] = bytearray()
                elif r in self.clients:
                    self._serve(r)
                else:
                    self._receive(self.socks.index(r), now)
        self.close()

    def close(self) -> None:
        for sock in [*self.socks, *self.clients, self.listener, self.wakeup, self.wakeup_w]:
            sock.close()
        with contextlib.suppress(FileNotFoundError):
            self.control_path.unlink()


# ---------------------------------------------------------------------- the client side


class BridgeControl:
    """The test's side of the control socket: one request, one reply.

    Args:
        path: the bridge's control socket.
        timeout_s: how long to wait for a reply (s).
    """

    def __init__(self, path: Path, timeout_s: float = 5.0) -> None:
        self.path = path
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._buf = b""

    def request(self, op: str, **params: Any) -> dict[str, Any]:
        """Send ``{"op": op, **params}``; the reply without ``ok``.

        Raises:
            BridgeError: the bridge refused (its reason) or did not answer.
        """
        if self._sock is None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(self.timeout_s)
            try:
                sock.connect(str(self.path))
            except OSError as exc:
                sock.close()
                raise BridgeError(f"bridge control {self.path}: {exc.strerror}") from exc
            self._sock = sock
        try:
            self._sock.sendall(json.dumps({"op": op, **params}).encode() + b"\n")
            while b"\n" not in self._buf:
                chunk = self._sock.recv(65536)
                if not chunk:
                    raise BridgeError(f"bridge control {self.path}: the bridge closed it")
                self._buf += chunk
        except OSError as exc:
            self.close()
            raise BridgeError(f"bridge control {self.path}: {exc}") from exc
        line, _, self._buf = self._buf.partition(b"\n")
        reply: dict[str, Any] = json.loads(line)
        if not reply.pop("ok", False):
            raise BridgeError(f"bridge refused {op}: {reply.get('error')}")
        return reply

    def set(self, direction: str = "*", **settings: Any) -> dict[str, Any]:
        """Change settings of the directions ``direction`` (``SRC>DST``, ``*`` allowed):
        ``delay_ms``, ``jitter_ms`` (ms), ``reorder``, ``loss`` (0..1), ``burst`` (a dict of
        :class:`Burst` fields, or ``None``)."""
        return self.request("set", dir=direction, **settings)

    def reset(self, direction: str = "*") -> None:
        """No impairment on ``direction``."""
        self.request("reset", dir=direction)

    def outage(self, ms: float, direction: str = "*") -> tuple[float, float]:
        """Link down on ``direction`` for ``ms`` from now; (start, end) in CLOCK_MONOTONIC s."""
        reply = self.request("outage", dir=direction, ms=ms)
        return float(reply["start"]), float(reply["end"])

    def up(self, direction: str = "*") -> None:
        """End an outage now."""
        self.request("up", dir=direction)

    def stats(self) -> dict[str, dict[str, Any]]:
        """Per-direction counters and settings, by direction name."""
        dirs: dict[str, dict[str, Any]] = self.request("stats")["dirs"]
        return dirs

    def clear(self) -> None:
        """Zero the counters."""
        self.request("clear")

    def quit(self) -> None:
        """Ask the bridge to exit."""
        self.request("quit")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            self._buf = b""


# ---------------------------------------------------------------------- the process


def _port(text: str) -> tuple[str, str]:
    name, sep, iface = text.partition("=")
    if not sep or not name or not iface:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=IFACE")
    return name, iface


def main(argv: list[str] | None = None) -> int:
    """Run a bridge (see the module docstring); exit 2 with one line on bad arguments or ports."""
    parser = argparse.ArgumentParser(prog="python -m tests.netlab.bridge")
    parser.add_argument("--port", type=_port, action="append", required=True, metavar="NAME=IF")
    parser.add_argument("--control", type=Path, required=True, metavar="PATH")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    ports = dict(args.port)
    try:
        for iface in ports.values():
            disable_ipv6(iface)
            set_offloads(iface, on=False)
            set_link(iface, up=True, promisc=True)
        bridge = Bridge(ports, args.control, args.seed)
    except (OffloadError, BridgeError, OSError) as exc:
        if isinstance(exc, OSError) and exc.errno == errno.ENODEV:
            exc = OffloadError(f"no such interface among {sorted(ports.values())}")
        print(f"bridge: {exc}", file=sys.stderr)
        return 2

    def stop(signum: int, frame: object) -> None:
        bridge.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    signal.set_wakeup_fd(bridge.wakeup_w.fileno())
    ready = {"event": "ready", "pid": os.getpid(), "ports": ports, "control": str(args.control)}
    print(json.dumps(ready), flush=True)
    bridge.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
