"""Small traffic tools the bench runs inside its hosts (``ip netns exec NS python -m
tests.netlab.tools ...``). Each prints JSON lines on stdout; a server prints
``{"event": "ready", ...}`` once it listens. Times are CLOCK_MONOTONIC seconds, the same clock
in every namespace, so the test can compare them with the bridge's.

- ``udp-echo --bind HOST:PORT``: send every datagram back to its sender, until killed.
- ``udp-probe --to HOST:PORT --count N --interval-ms I --wait-ms W [--size B]``: ping-like:
  print ``{"event": "started", "t": ...}``, send N probes (sequence number and send time
  inside) every I ms without waiting for replies, collect the echoes, wait W ms after the
  last for stragglers, print one result
  ``{"sent": N, "probes": [[seq, t_sent, t_received_or_null], ...], "order": [seq, ...]}``
  (``order``: the sequence numbers in the order their echoes arrived).
- ``tcp-sink --bind HOST:PORT``: accept one connection, read to its end, answer
  ``{"bytes": n, "sha256": hex}`` on it, print the same, exit.
- ``tcp-send --to HOST:PORT --bytes N [--seed S]``: send N pseudo-random bytes, half-close,
  read the sink's answer, print ``{"bytes": N, "sha256": hex, "reply": {...}, "seconds": s}``.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import random
import select
import socket
import struct
import sys
import time
from typing import Any

#: A probe's header: sequence number (u32) and send time (f64, CLOCK_MONOTONIC s).
PROBE = struct.Struct("!Id")


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host, int(port)


def _emit(obj: dict[str, Any]) -> None:
    print(json.dumps(obj), flush=True)


def udp_echo(bind: tuple[str, int]) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(bind)
        _emit({"event": "ready", "bind": f"{bind[0]}:{sock.getsockname()[1]}"})
        while True:
            data, peer = sock.recvfrom(65536)
            sock.sendto(data, peer)


def udp_probe(to: tuple[str, int], count: int, interval_s: float, wait_s: float, size: int) -> int:
    sent_at: list[float] = []
    got_at: dict[int, float] = {}
    order: list[int] = []
    pad = bytes(max(0, size - PROBE.size))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setblocking(False)  # not connected: a host without a route still sends (and loses)
        start = time.monotonic()
        _emit({"event": "started", "t": start})
        end: float | None = None
        while True:
            now = time.monotonic()
            if len(sent_at) < count and now >= start + len(sent_at) * interval_s:
                sent_at.append(now)
                # an error (e.g. ENETUNREACH while the link is down) loses this one
                with contextlib.suppress(OSError):
                    sock.sendto(PROBE.pack(len(sent_at) - 1, now) + pad, to)
                continue
            if len(sent_at) == count and end is None:
                end = now + wait_s
            if end is not None and (now >= end or len(got_at) == count):
                break
            due = end if end is not None else start + len(sent_at) * interval_s
            ready, _, _ = select.select([sock], [], [], max(0.0, due - now))
            while ready:
                try:
                    data = sock.recv(65536)
                except BlockingIOError:
                    break
                except OSError:
                    continue
                seq, _ = PROBE.unpack_from(data)
                if seq not in got_at:
                    got_at[seq] = time.monotonic()
                    order.append(seq)
    probes = [[i, t, got_at.get(i)] for i, t in enumerate(sent_at)]
    _emit({"sent": count, "probes": probes, "order": order})
    return 0


def tcp_sink(bind: tuple[str, int]) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(bind)
        server.listen(1)
        _emit({"event": "ready", "bind": f"{bind[0]}:{server.getsockname()[1]}"})
        conn, _ = server.accept()
        with conn:
            digest = hashlib.sha256()
            n = 0
            while chunk := conn.recv(65536):
                digest.update(chunk)
                n += len(chunk)
            answer = {"bytes": n, "sha256": digest.hexdigest()}
            conn.sendall(json.dumps(answer).encode() + b"\n")
    _emit(answer)
    return 0


def tcp_send(to: tuple[str, int], nbytes: int, seed: int, timeout_s: float) -> int:
    data = random.Random(seed).randbytes(nbytes)
    t0 = time.monotonic()
    with socket.create_connection(to, timeout=timeout_s) as sock:
        sock.sendall(data)
        sock.shutdown(socket.SHUT_WR)
        reply = b""
        while chunk := sock.recv(4096):
            reply += chunk
    seconds = time.monotonic() - t0
    _emit({"bytes": nbytes, "sha256": hashlib.sha256(data).hexdigest(),
           "reply": json.loads(reply), "seconds": seconds})  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run one tool (see the module docstring); exit 2 with one line on bad arguments."""
    parser = argparse.ArgumentParser(prog="python -m tests.netlab.tools")
    sub = parser.add_subparsers(dest="tool", required=True)
    p = sub.add_parser("udp-echo")
    p.add_argument("--bind", type=_address, required=True)
    p = sub.add_parser("udp-probe")
    p.add_argument("--to", type=_address, required=True)
    p.add_argument("--count", type=int, default=100)
    p.add_argument("--interval-ms", type=float, default=2.0)
    p.add_argument("--wait-ms", type=float, default=500.0)
    p.add_argument("--size", type=int, default=64, help="datagram size (bytes)")
    p = sub.add_parser("tcp-sink")
    p.add_argument("--bind", type=_address, required=True)
    p = sub.add_parser("tcp-send")
    p.add_argument("--to", type=_address, required=True)
    p.add_argument("--bytes", type=int, default=1_000_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout-s", type=float, default=20.0)
    args = parser.parse_args(argv)
    try:
        if args.tool == "udp-echo":
            return udp_echo(args.bind)
        if args.tool == "udp-probe":
            return udp_probe(
                args.to, args.count, args.interval_ms / 1000, args.wait_ms / 1000, args.size
            )
        if args.tool == "tcp-sink":
            return tcp_sink(args.bind)
        return tcp_send(args.to, args.bytes, args.seed, args.timeout_s)
    except OSError as exc:
        print(f"{args.tool}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
