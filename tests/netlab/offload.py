"""Offloads and link flags of a network interface, set with ioctls (there is no ethtool binary).

A frame a local socket sends on a veth normally leaves with its checksum only *partly* computed
(``CHECKSUM_PARTIAL``: the "hardware", here the peer veth, is trusted to finish it) and, with
TSO/GSO, as one 64 KiB super-segment. A user-space bridge that reads such a frame from an
AF_PACKET socket and writes it on another veth forwards a wrong checksum (the receiver drops
it) or a frame larger than the MTU (the send fails). So every veth of the bench has tx checksum,
scatter-gather, TSO, GSO and GRO turned off: the kernel then finishes every frame in software.

Everything here acts on the interfaces of the *calling process's* network namespace; run it in
another one with ``ip netns exec NS python -m tests.netlab.offload off IFACE...`` (which also
prints the resulting state as JSON).
"""

from __future__ import annotations

import argparse
import ctypes
import fcntl
import json
import socket
import struct
import sys
from pathlib import Path

SIOCETHTOOL = 0x8946
SIOCGIFFLAGS = 0x8913
SIOCSIFFLAGS = 0x8914
IFF_UP = 0x1
IFF_PROMISC = 0x100
IFNAMSIZ = 16
#: sizeof(struct ifreq) on Linux (16 bytes of name + a 24-byte union).
IFREQ_SIZE = 40

#: offload name -> (ETHTOOL_G* command, ETHTOOL_S* command) of the legacy ``ethtool_value``
#: ioctls (linux/ethtool.h). Turned off in this order: the ones that need others go first.
OFFLOADS: dict[str, tuple[int, int]] = {
    "gro": (0x2B, 0x2C),
    "gso": (0x23, 0x24),
    "tso": (0x1E, 0x1F),
    "sg": (0x18, 0x19),
    "tx-checksum": (0x16, 0x17),
}


class OffloadError(OSError):
    """An ioctl on an interface failed; the message names the interface and the setting."""


def _ifname(name: str) -> bytes:
    raw = name.encode()
    if not 0 < len(raw) < IFNAMSIZ:
        raise OffloadError(f"interface name {name!r}: 1..{IFNAMSIZ - 1} bytes")
    return raw


def _ethtool(sock: socket.socket, ifname: str, cmd: int, data: int = 0) -> int:
    """One ``struct ethtool_value`` ioctl on ``ifname``; the ``data`` field after it."""
    value = ctypes.create_string_buffer(struct.pack("II", cmd, data), 8)
    ifr = struct.pack("16sP", _ifname(ifname), ctypes.addressof(value))
    ifr += bytes(IFREQ_SIZE - len(ifr))
    try:
        fcntl.ioctl(sock.fileno(), SIOCETHTOOL, ifr)
    except OSError as exc:
        raise OffloadError(exc.errno, f"ethtool 0x{cmd:02x} on {ifname}: {exc.strerror}") from exc
    return int(struct.unpack("II", value.raw)[1])


def get_offloads(ifname: str) -> dict[str, bool]:
    """The offloads of :data:`OFFLOADS` of ``ifname``: name -> on.

    Raises:
        OffloadError: the interface does not exist here or refused the ioctl.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        return {name: bool(_ethtool(sock, ifname, get)) for name, (get, _) in OFFLOADS.items()}


def set_offloads(ifname: str, on: bool) -> dict[str, bool]:
    """Turn every offload of :data:`OFFLOADS` of ``ifname`` on or off; the state read back.

    Raises:
        OffloadError: an ioctl failed, or an offload did not take the asked state.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        order = [set_cmd for _, set_cmd in OFFLOADS.values()]
        for set_cmd in reversed(order) if on else order:
            _ethtool(sock, ifname, set_cmd, int(on))
    state = get_offloads(ifname)
    wrong = [name for name, value in state.items() if value != on]
    if wrong:
        raise OffloadError(f"{ifname}: {', '.join(wrong)} still {'off' if on else 'on'}")
    return state


def set_link(ifname: str, up: bool, promisc: bool = False) -> None:
    """Set ``ifname`` up or down (and promiscuous or not) with ``SIOCSIFFLAGS``.

    Raises:
        OffloadError: the interface does not exist here or refused.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        ifr = bytearray(struct.pack("16sH", _ifname(ifname), 0) + bytes(IFREQ_SIZE - 18))
        try:
            fcntl.ioctl(sock.fileno(), SIOCGIFFLAGS, ifr)
            flags = struct.unpack_from("H", ifr, IFNAMSIZ)[0]
            flags = (flags | IFF_UP) if up else (flags & ~IFF_UP)
            flags = (flags | IFF_PROMISC) if promisc else (flags & ~IFF_PROMISC)
            struct.pack_into("H", ifr, IFNAMSIZ, flags)
            fcntl.ioctl(sock.fileno(), SIOCSIFFLAGS, bytes(ifr))
        except OSError as exc:
            raise OffloadError(exc.errno, f"link flags of {ifname}: {exc.strerror}") from exc


def disable_ipv6(ifname: str) -> None:
    """Turn IPv6 off on ``ifname`` (no router solicitations or DAD frames on the bench's links:
    the bridge's counters then count only the test's own traffic and ARP).

    Raises:
        OffloadError: the interface has no IPv6 settings here.
    """
    path = Path("/proc/sys/net/ipv6/conf") / ifname / "disable_ipv6"
    try:
        path.write_text("1\n")
    except OSError as exc:
        raise OffloadError(exc.errno, f"disable IPv6 on {ifname}: {exc.strerror}") from exc


def main(argv: list[str] | None = None) -> int:
    """``off IFACE...`` (offloads off, optionally IPv6 off) or ``show IFACE...``: the state of
    each interface as one JSON object on stdout; exit 2 with one line on an error."""
    parser = argparse.ArgumentParser(prog="python -m tests.netlab.offload")
    parser.add_argument("action", choices=("off", "on", "show"))
    parser.add_argument("ifaces", nargs="+", metavar="IFACE")
    parser.add_argument("--no-ipv6", action="store_true", help="also turn IPv6 off")
    args = parser.parse_args(argv)
    try:
        state: dict[str, dict[str, bool]] = {}
        for name in args.ifaces:
            if args.no_ipv6:
                disable_ipv6(name)
            if args.action == "show":
                state[name] = get_offloads(name)
            else:
                state[name] = set_offloads(name, args.action == "on")
    except OffloadError as exc:
        print(f"offload: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(state))
    return 0


if __name__ == "__main__":
    sys.exit(main())
