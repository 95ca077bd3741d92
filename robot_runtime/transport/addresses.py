"""Where an endpoint really listens, and whether the runtime lets it (``docs/deploy.md``,
"Addresses").

zenoh hands the host of ``proto/host:port`` to the operating system's resolver, which accepts
far more than dotted quads: ``0`` and ``0x0`` are ``0.0.0.0`` (every IPv4 interface), ``0177.1``
and ``127.1`` are ``127.0.0.1``, ``[::ffff:0.0.0.0]`` is again every IPv4 interface, and a host
name is whatever the resolver says today.  So an address is judged here after the OS's own
reading of it (:func:`parse_host`, with ``getaddrinfo``), never by its spelling.

The rule (:func:`check_listen`), from the safest to the least safe address:

- **loopback** (``127.0.0.0/8``, ``::1``, and names that resolve only to them): allowed;
- **a named non-loopback address** (a LAN, link-local, public address, or a name resolving to
  one): only with the secure set (TLS or QUIC with mutual TLS, user/password and a default-deny
  access-control list), or with the explicit opt-in ``ROBOT_RUNTIME_INSECURE_LAN=1`` (a test
  bench such as ``tests/netlab``, a closed lab network);
- **unspecified** (every interface: ``0.0.0.0``, ``::`` in any spelling, or a name resolving to
  it): only with the secure set; the opt-in does not cover it;
- **multicast**: never (the runtime talks unicast only).

Connecting endpoints (:func:`check_connect`) are not resolved (the body may not be up, or the
name not resolvable yet); an unspecified or multicast literal is refused there too.
"""

from __future__ import annotations

import enum
import ipaddress
import json
import os
import re
import socket
from collections.abc import Callable, Mapping
from dataclasses import dataclass

#: zenoh link protocols an endpoint may use.
PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws")
#: protocols that carry the secure set's mutual TLS.
SECURE_PROTOCOLS = ("tls", "quic")
#: the environment variable of the opt-in for named non-loopback addresses without the secure
#: set (``1`` to opt in).
INSECURE_LAN_ENV = "ROBOT_RUNTIME_INSECURE_LAN"

_ENDPOINT = re.compile(r"^([a-z][a-z0-9-]*)/(.+)$", re.DOTALL)
_BAD_HOST_CHARS = re.compile(r"[\s\x00-\x1f\x7f/]")

IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address


class AddressError(ValueError):
    """An endpoint that is malformed or that the rule refuses; ``str()`` is the reason, worded to
    follow ``endpoint: `` (the caller names the endpoint and where it came from)."""


class AddressKind(enum.IntEnum):
    """What an address reaches, ordered from the safest to the least safe (a name resolving to
    several addresses takes the least safe of them)."""

    LOOPBACK = 0  #: this machine only
    NAMED = 1  #: one non-loopback interface (or an address that is not this machine's)
    UNSPECIFIED = 2  #: every interface
    MULTICAST = 3  #: a multicast group


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A zenoh endpoint split into its parts.

    Attributes:
        text: the endpoint as written.
        proto: the link protocol (``tcp``, ``tls``...).
        host: the host as written, brackets removed (``""`` for ``unixsock-stream``).
        port: the port 1..65535 (0 for ``unixsock-stream``).
        bracketed: the host was written ``[...]`` (an IPv6 literal).
    """

    text: str
    proto: str
    host: str
    port: int
    bracketed: bool


@dataclass(frozen=True, slots=True)
class HostAddress:
    """A host as the OS reads it.

    Attributes:
        text: the host as written.
        addresses: what it stands for, normalised (IPv4-mapped IPv6 as IPv4, no scope); empty
            for a name that was not resolved.
        kind: the least safe kind among ``addresses`` (``NAMED`` for an unresolved name).
        name: it is a host name (resolved by ``getaddrinfo``), not a numeric address.
    """

    text: str
    addresses: tuple[IPAddress, ...]
    kind: AddressKind
    name: bool

    def describe(self) -> str:
        """``'0x0' is 0.0.0.0`` and the like: the host and what it stands for, for messages."""
        shown = ", ".join(str(a) for a in self.addresses) or "unresolved"
        if self.addresses and shown == self.text:
            return repr(self.text)
        verb = "resolves to" if self.name else "is"
        return f"{self.text!r} {verb} {shown}"


def parse_endpoint(text: str) -> Endpoint:
    """Split ``proto/host:port[?metadata][#config]`` (or ``unixsock-stream/PATH``).

    Raises:
        AddressError: not an endpoint of a known protocol, or no port 1..65535.
    """
    m = _ENDPOINT.match(text)
    if m is None or m.group(1) not in PROTOCOLS:
        raise AddressError("not a zenoh endpoint (expected e.g. tcp/127.0.0.1:7447)")
    proto, rest = m.groups()
    if proto == "unixsock-stream":
        return Endpoint(text, proto, "", 0, False)
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise AddressError("needs a port 1..65535 after the last ':'")
    bracketed = host.startswith("[") and host.endswith("]")
    if bracketed:
        host = host[1:-1]
    if not host:
        raise AddressError("no host before the port (name the interface, e.g. 127.0.0.1)")
    if _BAD_HOST_CHARS.search(host) or "[" in host or "]" in host:
        raise AddressError(f"the host {host!r} is not an address nor a host name")
    return Endpoint(text, proto, host, int(port), bracketed)


def normalise(address: IPAddress) -> IPAddress:
    """``address`` as the kernel treats it: an IPv4-mapped IPv6 address (``::ffff:a.b.c.d``)
    is the IPv4 address (a dual-stack socket bound to it serves IPv4), a scope is dropped."""
    if isinstance(address, ipaddress.IPv6Address):
        if address.ipv4_mapped is not None:
            return address.ipv4_mapped
        if address.scope_id is not None:
            return ipaddress.IPv6Address(address.packed)
    return address


def classify(address: IPAddress) -> AddressKind:
    """The kind of one normalised address.  An IPv4-compatible IPv6 address (``::a.b.c.d``,
    deprecated) is not this machine's loopback: ``NAMED`` unless it is ``::``."""
    if address.is_unspecified:
        return AddressKind.UNSPECIFIED
    if address.is_multicast:
        return AddressKind.MULTICAST
    if address.is_loopback:
        return AddressKind.LOOPBACK
    return AddressKind.NAMED


Resolver = Callable[[str, int], list[str]]


def system_resolver(host: str, port: int) -> list[str]:
    """The addresses ``getaddrinfo`` gives for ``host`` (a stream socket, as zenoh asks).

    Raises:
        OSError: the name does not resolve.
    """
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return [str(info[4][0]) for info in infos]


def _numeric(host: str, port: int) -> list[IPAddress] | None:
    """``host`` read as a numeric address the way the OS reads it (``AI_NUMERICHOST``: every
    ``inet_aton`` form, IPv6 with a scope), or ``None`` if it is not numeric."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_NUMERICHOST)
    except (socket.gaierror, UnicodeError):
        pass
    else:
        return [ipaddress.ip_address(str(info[4][0])) for info in infos]
    try:  # forms the OS refuses but Python reads (``::1%lo``): judged all the same
        return [ipaddress.ip_address(host)]
    except ValueError:
        return None


def parse_host(
    host: str, port: int, resolve: bool = True, resolver: Resolver = system_resolver
) -> HostAddress:
    """Read ``host`` (brackets removed) as the OS would and classify it.

    Args:
        host: a numeric address in any form the OS accepts, or a host name.
        port: the port (passed to the resolver, as zenoh does).
        resolve: resolve a host name (``False``: a name stays unresolved, kind ``NAMED``).
        resolver: how names are resolved (``getaddrinfo`` by default; tests pass their own).

    Raises:
        AddressError: a name that does not resolve, or resolves to nothing usable.
    """
    numeric = _numeric(host, port)
    if numeric is not None:
        addresses = tuple(dict.fromkeys(normalise(a) for a in numeric))
        return HostAddress(host, addresses, max(classify(a) for a in addresses), False)
    if not resolve:
        return HostAddress(host, (), AddressKind.NAMED, True)
    try:
        found = resolver(host, port)
    except (OSError, UnicodeError) as exc:
        raise AddressError(f"the host name {host!r} does not resolve ({exc})") from None
    try:
        addresses = tuple(dict.fromkeys(normalise(ipaddress.ip_address(a)) for a in found))
    except ValueError as exc:
        raise AddressError(f"the host name {host!r} resolves to {found!r}: {exc}") from None
    if not addresses:
        raise AddressError(f"the host name {host!r} resolves to no address")
    return HostAddress(host, addresses, max(classify(a) for a in addresses), True)


# --------------------------------------------------------------------------- protection


@dataclass(frozen=True, slots=True)
class Protection:
    """What guards a listening endpoint besides its address.

    Attributes:
        secure_set: the zenoh file is the secure set (:func:`secure_set_missing` is empty).
        missing: what the zenoh file lacks to be the secure set (empty without a file).
        insecure_lan: the explicit opt-in (:data:`INSECURE_LAN_ENV`) for named non-loopback
            addresses without the secure set.
    """

    secure_set: bool
    missing: tuple[str, ...]
    insecure_lan: bool

    @classmethod
    def defaults(cls, insecure_lan: bool | None = None) -> Protection:
        """No zenoh file (the built-in config); the opt-in from the environment if ``None``."""
        lan = insecure_lan_opted_in() if insecure_lan is None else insecure_lan
        return cls(False, (), lan)

    @classmethod
    def of_config(
        cls, get_json: Callable[[str], str], insecure_lan: bool | None = None
    ) -> Protection:
        """The protection of a loaded zenoh config, read through its ``get_json`` (e.g.
        ``zenoh.Config.get_json``); the opt-in from the environment if ``None``."""
        missing = secure_set_missing(get_json)
        lan = insecure_lan_opted_in() if insecure_lan is None else insecure_lan
        return cls(not missing, missing, lan)


def insecure_lan_opted_in(environ: Mapping[str, str] | None = None) -> bool:
    """Whether :data:`INSECURE_LAN_ENV` is ``1`` in ``environ`` (default ``os.environ``).

    Raises:
        AddressError: it is set to anything but ``0``, ``1`` or empty.
    """
    value = (os.environ if environ is None else environ).get(INSECURE_LAN_ENV, "").strip()
    if value not in ("", "0", "1"):
        raise AddressError(f"{INSECURE_LAN_ENV}={value!r}: expected 1 (opt in) or 0")
    return value == "1"


def secure_set_missing(get_json: Callable[[str], str]) -> tuple[str, ...]:
    """What a zenoh config lacks to be the secure set (empty: it is one): mutual TLS with a
    CA, a user/password dictionary that peers must match, and a default-deny access-control
    list, all enabled.  ``get_json`` reads one key as JSON (``zenoh.Config.get_json``)."""

    def value(key: str) -> object:
        try:
            return json.loads(get_json(key))
        except Exception:  # zenoh raises on unknown keys
            return None

    missing = []
    if value("transport/link/tls/enable_mtls") is not True:
        missing.append("transport/link/tls/enable_mtls is not true")
    if not (
        value("transport/link/tls/root_ca_certificate")
        or value("transport/link/tls/root_ca_certificate_base64")
    ):
        missing.append("no transport/link/tls/root_ca_certificate")
    if not value("transport/auth/usrpwd/dictionary_file"):
        missing.append("no transport/auth/usrpwd/dictionary_file")
    if value("access_control/enabled") is not True:
        missing.append("access_control is not enabled")
    elif value("access_control/default_permission") != "deny":
        missing.append("access_control/default_permission is not deny")
    return tuple(missing)


# ------------------------------------------------------------------------------- the rule


def check_listen(
    endpoint: Endpoint, protection: Protection, resolver: Resolver = system_resolver
) -> HostAddress | None:
    """Apply the rule of the module docstring to a listening endpoint; what it listens on
    (``None`` for ``unixsock-stream``, whose socket file's permissions guard it).

    Raises:
        AddressError: a name that does not resolve, or an address the rule refuses (the
            reason says what the address really is and what would allow it).
    """
    if endpoint.proto == "unixsock-stream":
        return None
    host = parse_host(endpoint.host, endpoint.port, True, resolver)
    secure = protection.secure_set and endpoint.proto in SECURE_PROTOCOLS
    if host.kind is AddressKind.LOOPBACK or (secure and host.kind is not AddressKind.MULTICAST):
        return host
    if host.kind is AddressKind.MULTICAST:
        raise AddressError(
            f"{host.describe()}, a multicast group: the runtime listens unicast only"
        )
    if protection.secure_set:
        why = f" (plain {endpoint.proto}/ is not its protocol: tls/ or quic/)"
    elif protection.missing:
        why = " (the zenoh file is not it: " + "; ".join(protection.missing) + ")"
    else:
        why = " (its --zenoh-config file)"
    if host.kind is AddressKind.UNSPECIFIED:
        raise AddressError(
            f"{host.describe()}, which listens on every interface; name the one to use "
            f"(127.0.0.1 on one machine), or use the secure set{why}; see docs/deploy.md"
        )
    if protection.insecure_lan:
        return host
    raise AddressError(
        f"{host.describe()}, not loopback: a link there needs encryption and an access list. "
        f"Use the secure set{why}, or opt in with {INSECURE_LAN_ENV}=1 on a network you "
        "trust; see docs/deploy.md"
    )


def check_connect(endpoint: Endpoint) -> HostAddress | None:
    """Check a connecting endpoint: a numeric host is read as the OS reads it and must be one
    peer's address; a host name is not resolved.  ``None`` for ``unixsock-stream``.

    Raises:
        AddressError: an unspecified or multicast address.
    """
    if endpoint.proto == "unixsock-stream":
        return None
    host = parse_host(endpoint.host, endpoint.port, resolve=False)
    if host.kind is AddressKind.UNSPECIFIED:
        raise AddressError(
            f"{host.describe()}, every interface, not a peer's address: connect to the body's "
            "address (127.0.0.1 on one machine)"
        )
    if host.kind is AddressKind.MULTICAST:
        raise AddressError(
            f"{host.describe()}, a multicast group: the runtime connects unicast only"
        )
    return host
