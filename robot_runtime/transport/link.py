"""The zenoh session of a body, brain or dashboard: secure defaults, QoS per traffic class,
hand-over mailboxes, and a close that cannot hang.

Defaults (see ``docs/deploy.md``): multicast and gossip scouting off, explicit endpoints only,
the body listens on ``tcp/127.0.0.1:7447`` and the others connect to it; a listen endpoint
beyond loopback needs the secure set (:func:`check_endpoint`), and without a zenoh file both
sides present this account's secret (:mod:`robot_runtime.transport.local_auth`).  ``--zenoh-config
FILE`` loads a zenoh JSON5 file (TLS, user and password, access control); the runtime still
turns both kinds of scouting off in it.  Endpoints follow the project's precedence (command
line > file > built-in defaults): ``--listen``/``--connect`` replace the file's, the file's
replace the defaults (:attr:`LinkSettings.default_listen`, :attr:`LinkSettings.default_connect`),
and a file that names no listen endpoint never gets zenoh's own default (every interface).

Two links per session (``docs/deploy.md``, "Transport"): state and commands are newest-wins, so
their publishers are best-effort (:data:`REALTIME`) and zenoh sends them on the session's
best-effort (datagram) link; services, health, telemetry and declarations stay reliable, on the
TCP or TLS link.  Every ``tcp/HOST:PORT`` endpoint from the command line or the defaults gets
its *companion* ``udp/HOST:PORT``, every ``tls/HOST:PORT`` one ``quic/HOST:PORT?rel=0`` (QUIC
datagrams: the same certificates, mutual TLS), unless :attr:`LinkSettings.best_effort_link` is
false or the list already names a datagram endpoint; a connecting side opens both as one group
and, when the body answers on the reliable endpoint only, falls back to it with a warning.  A
file's endpoints are used as written (the secure set's files name both).  Zenoh retransmits
nothing on a best-effort link: a lost datagram is one lost sample, where TCP holds every later
one until it has retransmitted (200 ms at least on Linux).

Zenoh runs callbacks on its own threads.  Ours only hand data over: a :class:`Mailbox` keeps
the newest payload of a key (latest wins, older ones are counted as superseded), a
:class:`ServiceQueue` queues service calls for the owner's loop to answer.  Nothing blocks in
a callback.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from robot_runtime.errors import ConfigError, LinkError
from robot_runtime.transport import addresses, local_auth
from robot_runtime.transport.addresses import Protection
from robot_runtime.transport.keys import Keys

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: How long a peer's liveliness token outlives it when it dies without closing (ms): a killed
#: process is noticed in milliseconds (its socket closes), a stopped one after the lease.
DEFAULT_LEASE_MS = 1000
#: How long a connecting side tries its endpoints before it reports them unreachable (ms).
CONNECT_TIMEOUT_MS = 3000
#: Batches of the transmit queue of each priority we use (zenoh's default is 2, its most 16).
TX_QUEUE_BATCHES = 16
#: How long :meth:`Link.close` waits for zenoh to close the session (s).
CLOSE_TIMEOUT_S = 2.0

#: Environment variable that turns the best-effort companion link off (``0``).
BEST_EFFORT_ENV = "ROBOT_RUNTIME_BEST_EFFORT_LINK"
#: Keep-alive messages per lease on an idle link with a datagram companion (zenoh's default
#: is 4: one every 250 ms with our lease).
KEEP_ALIVES_PER_LEASE = 20
#: Links per transport when a session has a best-effort companion (zenoh's default is 1).
MAX_LINKS = 2
#: How long :func:`open_session` probes a reliable endpoint before it retries without the
#: companion (s).
PROBE_TIMEOUT_S = 1.5
#: The shortest time one link's handshake may take before it is tried again (ms), and the
#: first pause before that retry (ms), when a connect group has a datagram link.
OPEN_TIMEOUT_MIN_MS = 500
RETRY_PERIOD_MS = 100
#: Session opens tried over ``tls/`` when the body accepts a TCP connection but the handshake
#: does not finish in the connect timeout (a lossy link: at 10 % loss the secure set's TLS +
#: QUIC handshake missed 3 s in 2 of about 10 connects); nothing listening fails at the first.
HANDSHAKE_ATTEMPTS = 3

_log = logging.getLogger(__name__)
#: zenoh's own ``listen/endpoints`` when a file names none (every interface: never used).
_ZENOH_DEFAULT_LISTEN = zenoh.Config().get_json("listen/endpoints")


@dataclass(frozen=True, slots=True)
class TrafficClass:
    """Publisher QoS of one kind of traffic (DESIGN section 6).

    ``reliability`` picks the link of a session (zenoh retransmits nothing itself): best
    effort goes on the session's datagram link when it has one, reliable on the TCP/TLS one.
    """

    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    express: bool
    reliability: zenoh.Reliability


#: state and commands: real-time priority, dropped rather than ever blocking, sent at once, on
#: the best-effort link (newest wins: a lost sample is replaced by the next, never waited for).
REALTIME = TrafficClass(
    zenoh.Priority.REAL_TIME, zenoh.CongestionControl.DROP, True, zenoh.Reliability.BEST_EFFORT
)
#: telemetry rows: below the control traffic, dropped under congestion, batched.
TELEMETRY = TrafficClass(
    zenoh.Priority.DATA_HIGH, zenoh.CongestionControl.DROP, False, zenoh.Reliability.RELIABLE
)
#: health counters: lowest, dropped under congestion.
HEALTH = TrafficClass(
    zenoh.Priority.DATA_LOW, zenoh.CongestionControl.DROP, False, zenoh.Reliability.RELIABLE
)


def check_endpoint(
    endpoint: str,
    source: str = "<command line>",
    key: str = "endpoint",
    *,
    listening: bool | None = None,
    protection: Protection | None = None,
    decide: bool = True,
) -> str:
    """``endpoint`` if it is a well-formed zenoh endpoint that the guard lets through
    (:mod:`robot_runtime.transport.addresses`): a host read as the OS reads it (``0``, ``0x0``
    and ``[::ffff:0.0.0.0]`` are every interface); a listening one on loopback, on every
    interface only with the secure set, on one named non-loopback interface with the secure
    set or the ``ROBOT_RUNTIME_INSECURE_LAN=1`` opt-in.

    Args:
        endpoint: ``proto/host:port`` (``unixsock-stream/PATH``).
        source, key: where it came from, for the message.
        listening: a listening endpoint (default: ``"listen" in key``); a connecting one is
            not resolved, and only an unspecified or multicast address is refused.
        protection: what guards it besides its address (default: no zenoh file, the opt-in
            from the environment).
        decide: ``False``: parse and read the host only; whether it may listen is decided
            later, once the zenoh file is read (:func:`build_config`).

    Raises:
        ConfigError: naming the endpoint, where it came from and what is wrong.
    """
    try:
        parsed = addresses.parse_endpoint(endpoint)
        if listening is None:
            listening = "listen" in key
        if not listening:
            addresses.check_connect(parsed)
        elif not decide:
            if parsed.proto != "unixsock-stream":
                addresses.parse_host(parsed.host, parsed.port)
        else:
            addresses.check_listen(parsed, protection or Protection.defaults())
    except addresses.AddressError as exc:
        raise ConfigError(source, key, endpoint, str(exc)) from None
    return endpoint


@dataclass(frozen=True, slots=True)
class LinkSettings:
    """Where a session listens and connects, and from which zenoh file.

    Endpoints are resolved by :func:`build_config` in the order command line > file >
    defaults: ``listen``/``connect`` (given explicitly, e.g. by ``--listen``) win over the
    file's endpoints, which win over ``default_listen``/``default_connect``.

    Attributes:
        listen: endpoints to listen on, given explicitly (empty: not given).
        connect: endpoints to connect to, given explicitly (empty: not given).
        config_file: a zenoh JSON5 file, or ``None`` for the secure defaults.
        lease_ms: liveliness lease (ms).
        connect_timeout_ms: how long to try ``connect`` before failing (ms).
        default_listen: where to listen when neither ``listen`` nor the file says (the body:
            ``(DEFAULT_ENDPOINT,)``).
        default_connect: where to connect when neither ``connect`` nor the file says (brain,
            dashboard and the service commands: ``(DEFAULT_ENDPOINT,)``).
        best_effort_link: give each ``tcp/`` or ``tls/`` endpoint of ``listen``/``connect``
            or of the defaults its best-effort companion (:func:`companion`); ``False``: one
            TCP/TLS link carries everything (a file's endpoints are used as written anyway).
            Default: :func:`best_effort_default` (``ROBOT_RUNTIME_BEST_EFFORT_LINK``).
    """

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    lease_ms: int = DEFAULT_LEASE_MS
    connect_timeout_ms: int = CONNECT_TIMEOUT_MS
    default_listen: tuple[str, ...] = ()
    default_connect: tuple[str, ...] = ()
    best_effort_link: bool = field(default_factory=lambda: best_effort_default())

    def __post_init__(self) -> None:
        # with a zenoh file, whether an address beyond loopback may listen depends on the
        # file (the secure set or not): build_config decides once it has read it
        decide = self.config_file is None
        for e in (*self.listen, *self.default_listen):
            check_endpoint(e, key="listen", decide=decide)
        for e in (*self.connect, *self.default_connect):
            check_endpoint(e, key="connect")


def best_effort_default(environ: Mapping[str, str] | None = None) -> bool:
    """Whether sessions get their best-effort companion by default: :data:`BEST_EFFORT_ENV`
    in ``environ`` (default ``os.environ``) is unset, empty or ``1`` (yes) or ``0`` (no).

    Raises:
        ConfigError: any other value, naming the variable.
    """
    value = (os.environ if environ is None else environ).get(BEST_EFFORT_ENV, "").strip()
    if value not in ("", "0", "1"):
        raise ConfigError(
            "<environment>", BEST_EFFORT_ENV, value, "0 (one TCP/TLS link) or 1 (the default)"
        )
    return value != "0"


def is_best_effort(endpoint: str) -> bool:
    """Whether ``endpoint`` is a datagram link: ``udp/``, or ``quic/`` with ``rel=0``."""
    if endpoint.startswith("udp/"):
        return True
    if endpoint.startswith("quic/"):
        metadata = endpoint.partition("?")[2].partition("#")[0]
        return "rel=0" in metadata.split(";")
    return False


def companion(endpoint: str) -> str | None:
    """The best-effort companion of a reliable ``endpoint``, on the same host and port:
    ``tcp/H:P`` -> ``udp/H:P``, ``tls/H:P`` -> ``quic/H:P?rel=0`` (QUIC datagrams, the same
    TLS keys and mutual authentication); ``None`` for the other protocols."""
    proto, _, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if proto == "tcp":
        return f"udp/{address}"
    if proto == "tls":
        return f"quic/{address}?rel=0"
    return None


def _groups(endpoints: Sequence[str], protocols: Sequence[str] | None) -> list[tuple[str, ...]]:
    """``endpoints`` each with its companion, unless one of them is already best-effort (the
    user chose) or ``protocols`` (a file's ``transport/link/protocols``) leaves it out."""
    if any(is_best_effort(e) for e in endpoints):
        return [(e,) for e in endpoints]
    groups: list[tuple[str, ...]] = []
    for e in endpoints:
        twin = companion(e)
        if twin is not None and protocols is not None and twin.split("/", 1)[0] not in protocols:
            twin = None
        groups.append((e, twin) if twin is not None else (e,))
    return groups


def _primary(endpoints: Sequence[str]) -> tuple[str, ...]:
    """``endpoints`` without the companions of the others (for messages)."""
    twins = {companion(e) for e in endpoints}
    return tuple(e for e in endpoints if not (is_best_effort(e) and e in twins))


def build_config(settings: LinkSettings) -> zenoh.Config:
    """The zenoh config of ``settings`` (see the module docstring), its endpoints resolved.

    Raises:
        ConfigError: the zenoh file is missing or malformed (zenoh's words, with the file), or
            an endpoint is bad (naming where it came from).
    """
    if settings.config_file is not None:
        path = settings.config_file
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(str(path), "", None, f"cannot read the zenoh config: {exc}") from None
        try:
            config = zenoh.Config.from_json5(text)
        except Exception as exc:  # zenoh raises ZError with the parser's words
            raise ConfigError(str(path), "", None, f"not a valid zenoh config: {exc}") from None
        source = str(path)
        # zenoh's own listen default (every interface) means the file named none
        file_listens = config.get_json("listen/endpoints") != _ZENOH_DEFAULT_LISTEN
        file_connects = bool(_endpoints(config, "connect/endpoints"))
    else:
        config = zenoh.Config()
        source = "<defaults>"
        file_listens = file_connects = False
        # this account's secret on both sides: no other local account gets a session
        for key, value in local_auth.local_credential().zenoh_settings().items():
            _insert(config, key, value, source)
    # command line > file > defaults
    listen: tuple[str, ...] | None = settings.listen or (
        None if file_listens else settings.default_listen
    )
    connect: tuple[str, ...] | None = settings.connect or (
        None if file_connects else settings.default_connect
    )
    protocols = json.loads(config.get_json("transport/link/protocols"))
    if listen is not None:
        if settings.best_effort_link:
            listen = tuple(e for g in _groups(listen, protocols) for e in g)
        _insert(config, "listen/endpoints", list(listen), source)
    if connect is not None:
        groups = (
            _groups(connect, protocols) if settings.best_effort_link else [(e,) for e in connect]
        )
        # a client connects to the first group that answers: a reliable endpoint and its
        # companion are one group, so it opens both links (zenoh's "allOf")
        entries = [
            g[0] if len(g) == 1 else {"strategy": "allOf", "locators": list(g)} for g in groups
        ]
        _insert(config, "connect/endpoints", entries, source)
    listens = _endpoints(config, "listen/endpoints")
    connects = _endpoints(config, "connect/endpoints")
    if any(is_best_effort(e) for e in (*listens, *connects)):
        # one transport per peer, with a reliable link and a best-effort one
        links = json.loads(config.get_json("transport/unicast/max_links"))
        if not isinstance(links, int) or links < MAX_LINKS:
            _insert(config, "transport/unicast/max_links", MAX_LINKS, source)
        # A session ends when its last link does.  A peer killed closes its TCP link at once,
        # but a datagram link only notices when a send is refused (ICMP) or at the lease: an
        # idle one sends its first keep-alive after lease / keep_alive.  More of them make
        # the datagram link go about as fast as the TCP one (a few bytes, only when idle).
        key = "transport/link/tx/keep_alive"
        if config.get_json(key) == zenoh.Config().get_json(key):
            _insert(config, key, KEEP_ALIVES_PER_LEASE, source)
    # A side that only connects is a client: the body (a peer) routes between its clients,
    # so a dashboard connected to the body sees the brain's telemetry (peers do not forward
    # each other's traffic).  A mode the file sets is kept.
    mode = "client" if connects and not listens else "peer"
    _insert(config, "mode", mode, source, keep=True)
    _insert(config, "scouting/multicast/enabled", False, source)
    _insert(config, "scouting/gossip/enabled", False, source)
    _insert(config, "transport/link/tx/lease", settings.lease_ms, source)
    # zenoh keeps 2 batches per priority and drops a DROP message once it has waited 1 ms for
    # one: a sender descheduled for a millisecond (a loaded host) then loses control traffic.
    # More batches absorb such stalls without ever blocking the loop longer than before.
    for priority in ("real_time", "data_high", "data", "data_low"):
        _insert(config, f"transport/link/tx/queue/size/{priority}", TX_QUEUE_BATCHES, source)
    if settings.config_file is not None:
        _check_file_endpoints(config, source, settings)
    # endpoints from the file (e.g. tls/ ones of a secure set) get the same bounded connect
    if connects:
        _insert(config, "connect/timeout_ms", settings.connect_timeout_ms, source)
        _insert(config, "connect/exit_on_failure", True, source)
        if any(is_best_effort(e) for e in connects):
            _bound_link_open(config, settings.connect_timeout_ms, source)
    return config


def _bound_link_open(config: zenoh.Config, connect_timeout_ms: int, source: str) -> None:
    """Retry a link whose handshake was lost within the connect timeout.

    A datagram link's handshake is not retransmitted: one lost message of it waits for
    zenoh's ``open_timeout`` (10 s), longer than the whole connect timeout, so at 10 % loss
    most connects failed.  A third of the connect timeout per attempt (1 s: a TCP SYN
    retransmission, a TLS handshake over a few round trips) and a quick retry give each link
    several attempts.  Values a file sets (other than zenoh's defaults) are kept.
    """
    defaults = zenoh.Config()
    key = "transport/unicast/open_timeout"
    if config.get_json(key) == defaults.get_json(key):
        _insert(config, key, max(OPEN_TIMEOUT_MIN_MS, connect_timeout_ms // 3), source)
    if json.loads(config.get_json("connect/retry")) is None:
        _insert(config, "connect/retry", {"period_init_ms": RETRY_PERIOD_MS,
                                          "period_max_ms": RETRY_PERIOD_MS * 4,
                                          "period_increase_factor": 2.0}, source)  # fmt: skip


def resolved_endpoints(settings: LinkSettings) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The (listen, connect) endpoints a session of ``settings`` uses, after the command line >
    file > defaults precedence (for messages and the body's ready line).

    Raises:
        ConfigError: as :func:`build_config`.
    """
    config = build_config(settings)
    return (
        _primary(_endpoints(config, "listen/endpoints")),
        _primary(_endpoints(config, "connect/endpoints")),
    )


def best_effort_endpoints(settings: LinkSettings) -> tuple[str, ...]:
    """The datagram endpoints (listen and connect) a session of ``settings`` opens besides
    :func:`resolved_endpoints`' (their companions, or datagram endpoints given as such).

    Raises:
        ConfigError: as :func:`build_config`.
    """
    config = build_config(settings)
    found = [*_endpoints(config, "listen/endpoints"), *_endpoints(config, "connect/endpoints")]
    return tuple(e for e in found if is_best_effort(e))


def _insert(config: zenoh.Config, key: str, value: Any, source: str, keep: bool = False) -> None:
    if keep:
        with contextlib.suppress(Exception):
            if json.loads(config.get_json(key)) is not None:
                return
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:
        raise ConfigError(source, key, value, f"zenoh refused it: {exc}") from None


def _endpoints(config: zenoh.Config, key: str) -> list[str]:
    try:
        value = json.loads(config.get_json(key))
    except Exception:
        return []
    endpoints = value if isinstance(value, list) else []
    if isinstance(value, dict):  # per-mode form: {peer: [...], router: [...]}
        endpoints = [e for v in value.values() if isinstance(v, list) for e in v]
    flat: list[str] = []
    for e in endpoints:  # a group: {strategy: "allOf", locators: [...]}
        if isinstance(e, dict):
            flat.extend(str(x) for x in e.get("locators", []))
        else:
            flat.append(str(e))
    return flat


def _check_file_endpoints(config: zenoh.Config, source: str, settings: LinkSettings) -> None:
    protection = Protection.of_config(config.get_json)
    given_by_key = {"listen/endpoints": settings.listen, "connect/endpoints": settings.connect}
    for key, given in given_by_key.items():
        for e in _endpoints(config, key):
            where = "<command line>" if e in given else source
            check_endpoint(e, where, key, protection=protection)


def open_session(settings: LinkSettings, who: str) -> zenoh.Session:
    """Open a zenoh session for ``who`` (e.g. ``"body"``).

    Raises:
        ConfigError: a bad zenoh file or endpoint.
        LinkError: an endpoint that cannot be bound or reached, in one sentence naming it.
    """
    config = build_config(settings)
    connect = _endpoints(config, "connect/endpoints")
    for attempt in range(1, HANDSHAKE_ATTEMPTS + 1):
        try:
            return zenoh.open(config)
        except Exception as exc:
            words = str(exc).split(" at /", 1)[0]
        unreached = bool(connect) and "Unable to connect" in words
        secure = any(e.startswith("tls/") for e in connect)
        if unreached and secure and attempt < HANDSHAKE_ATTEMPTS and _answers(_primary(connect)):
            # the body accepts a connection but the TLS (and QUIC) handshake did not finish
            # in the connect timeout: a lossy link, each lost segment of a handshake waiting
            # for a retransmission; so the same again.  (Plain tcp/ + udp/ falls back to the
            # reliable link below instead: that is how an older body without the companion is
            # met, and its handshake has fewer round trips to lose.)
            _log.warning(
                "%s: %s answers but the handshake did not finish in %d ms (a lossy link?); "
                "trying again (attempt %d of %d)",
                who, ", ".join(_primary(connect)), settings.connect_timeout_ms, attempt + 1,
                HANDSHAKE_ATTEMPTS,
            )  # fmt: skip
            continue
        if unreached:
            reliable = replace(settings, best_effort_link=False)
            plain = _endpoints(build_config(reliable), "connect/endpoints")
            if plain != connect and _answers(plain):
                # the body listens on the reliable endpoint only (an older body, or its
                # companion turned off): one link then carries everything
                _log.warning(
                    "%s: %s answers but not its best-effort companion; state and commands "
                    "go over it too (a lost segment then waits for TCP's retransmission)",
                    who,
                    ", ".join(plain),
                )
                return open_session(reliable, who)
            where = ", ".join(_primary(connect))
            if secure and attempt == HANDSHAKE_ATTEMPTS:
                raise LinkError(
                    where,
                    f"{who}: it answers, but the TLS handshake did not finish in "
                    f"{settings.connect_timeout_ms} ms, {attempt} times (does the body accept "
                    "our certificate, user and password? a very lossy link?)",
                ) from None
            hint = "is the body running and listening on it?"
            if secure:
                hint += " does the body accept our certificate, user and password?"
            raise LinkError(
                where,
                f"{who}: nothing answers there after {settings.connect_timeout_ms} ms ({hint})",
            ) from None
        where = ", ".join(_endpoints(config, "listen/endpoints") or connect) or "zenoh"
        raise LinkError(where, f"{who}: zenoh could not open the session: {words}") from None
    raise AssertionError("unreachable: the last attempt returns or raises")


def _answers(endpoints: Sequence[str]) -> bool:
    """Whether a TCP connection to one of the ``tcp/``/``tls/`` ``endpoints`` is accepted within
    :data:`PROBE_TIMEOUT_S` (closed at once)."""
    for e in endpoints:
        if not e.startswith(("tcp/", "tls/")):
            continue
        try:
            parsed = addresses.parse_endpoint(e)
            with socket.create_connection((parsed.host, parsed.port), PROBE_TIMEOUT_S):
                return True
        except (addresses.AddressError, OSError):
            continue
    return False


class Mailbox:
    """The newest payload of one key, handed over from zenoh's thread (latest wins).

    ``put`` runs in the zenoh callback and only stores; the owner calls :meth:`take` or
    :meth:`wait`.  ``received`` counts every payload, ``superseded`` those replaced before
    they were taken.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._item: tuple[bytes, float] | None = None
        self.received = 0
        self.superseded = 0

    def put(self, payload: bytes) -> None:
        """Store ``payload`` with its arrival time (monotonic s) and wake a waiter."""
        now = time.monotonic()
        with self._cond:
            if self._item is not None:
                self.superseded += 1
            self._item = (payload, now)
            self.received += 1
            self._cond.notify()

    def take(self) -> tuple[bytes, float] | None:
        """The newest payload and its arrival time, or ``None``; empties the box."""
        with self._cond:
            item, self._item = self._item, None
            return item

    def wait(self, timeout_s: float) -> tuple[bytes, float] | None:
        """:meth:`take`, waiting up to ``timeout_s`` (s) for a payload."""
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout_s)
            item, self._item = self._item, None
            return item


class FifoBox:
    """Every payload of one key in order, up to ``capacity`` (oldest dropped and counted):
    for health and events, where each message counts."""

    def __init__(self, capacity: int = 1024) -> None:
        self._items: collections.deque[tuple[bytes, float]] = collections.deque(maxlen=capacity)
        self._lock = threading.Lock()
        self.received = 0
        self.dropped = 0

    def put(self, payload: bytes) -> None:
        """Append ``payload`` (zenoh's thread)."""
        with self._lock:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append((payload, time.monotonic()))
            self.received += 1

    def drain(self) -> list[tuple[bytes, float]]:
        """Everything queued so far, oldest first."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            return items


@dataclass(slots=True)
class ServiceCall:
    """A service call waiting for the owner's loop: its name, payload and the zenoh query to
    answer (with :meth:`Link.answer`)."""

    name: str
    payload: bytes
    query: Any
    received_s: float


@dataclass(slots=True)
class ServiceQueue:
    """Service calls handed over from zenoh's threads."""

    capacity: int = 64
    _items: collections.deque[ServiceCall] = field(default_factory=collections.deque)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    rejected: int = 0

    def put(self, call: ServiceCall) -> bool:
        """Queue ``call``; ``False`` (and counted) when the queue is full."""
        with self._lock:
            if len(self._items) >= self.capacity:
                self.rejected += 1
                return False
            self._items.append(call)
            return True

    def drain(self) -> list[ServiceCall]:
        """The queued calls, oldest first."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            return items


class Link:
    """One zenoh session with the keys of one robot; everything it declares is undeclared by
    :meth:`close` before the session closes, within a timeout.

    Args:
        settings: endpoints and zenoh file.
        keys: the robot's keys.
        who: who opens it, for messages (``"body"``, ``"brain"``, ``"dashboard"``, or a
            command's name such as ``"status"``).

    Attributes:
        listening: the endpoints it listens on, after the command line > file > defaults
            precedence.
        connecting: the endpoints it connects to, likewise.
        best_effort: the datagram endpoints it asks for besides (:func:`best_effort_endpoints`;
            a connect that fell back to the reliable link alone has none in fact).
    """

    def __init__(self, settings: LinkSettings, keys: Keys, who: str) -> None:
        self.settings = settings
        self.keys = keys
        self.who = who
        self.listening, self.connecting = resolved_endpoints(settings)
        self.best_effort = best_effort_endpoints(settings)
        self.session = open_session(settings, who)
        self._declared: list[Any] = []
        self._closed = False

    # ------------------------------------------------------------------ declarations

    def publisher(self, key: str, traffic: TrafficClass) -> zenoh.Publisher:
        """A publisher on ``key`` with the QoS of ``traffic``."""
        pub = self.session.declare_publisher(
            key,
            priority=traffic.priority,
            congestion_control=traffic.congestion,
            express=traffic.express,
            reliability=traffic.reliability,
        )
        self._declared.append(pub)
        return pub

    def subscribe(self, key: str, box: Mailbox | FifoBox) -> None:
        """Hand every payload on ``key`` to ``box``."""

        def handler(sample: zenoh.Sample) -> None:
            box.put(sample.payload.to_bytes())

        self._declared.append(self.session.declare_subscriber(key, handler))

    def serve(self, names: Sequence[str], calls: ServiceQueue) -> None:
        """Declare the queryables of services ``names``; each call goes to ``calls`` (a full
        queue is answered at once with a refusal)."""
        from robot_runtime.transport.messages import encode_ack

        for name in names:

            def handler(query: zenoh.Query, name: str = name) -> None:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                if not calls.put(ServiceCall(name, payload, query, time.monotonic())):
                    query.reply(query.key_expr, encode_ack(False, "busy: too many calls queued"))
                    query.drop()  # type: ignore[no-untyped-call]

            self._declared.append(self.session.declare_queryable(self.keys.service(name), handler))

    def answer(self, call: ServiceCall, payload: bytes) -> None:
        """Reply to a queued service call and finish it."""
        try:
            call.query.reply(call.query.key_expr, payload)
        finally:
            call.query.drop()

    def offer(self, key: str, payload: bytes) -> None:
        """Declare a queryable on ``key`` that answers every query with ``payload`` (fixed
        bytes: zenoh's thread replies at once, nothing is queued)."""

        def handler(query: zenoh.Query) -> None:
            try:
                query.reply(query.key_expr, payload)
            finally:
                query.drop()  # type: ignore[no-untyped-call]

        self._declared.append(self.session.declare_queryable(key, handler))

    def fetch(self, key: str, timeout_s: float = 1.0) -> bytes | None:
        """The payload of the first reply of a query on ``key`` (:meth:`offer`), or ``None``
        when nobody answered within ``timeout_s`` (s) or the answer was an error."""
        try:
            replies = self.session.get(key, timeout=timeout_s)
            for reply in replies:
                if reply.ok is not None:
                    return bytes(reply.ok.payload.to_bytes())
        except Exception:  # a closing session, a denied query: nothing to fetch
            return None
        return None

    def announce(self, role: str) -> None:
        """Declare the liveliness token of ``role`` under the robot's prefix."""
        self._declared.append(self.session.liveliness().declare_token(self.keys.presence(role)))

    def watch_presence(self, callback: Callable[[str, bool], None], key: str | None = None) -> None:
        """Call ``callback(key, alive)`` (zenoh's thread: hand over only) when a presence token
        of this robot appears or goes; tokens already there are reported too."""

        def handler(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(
            key or self.keys.presence_all, handler, history=True
        )
        self._declared.append(sub)

    def datagram_links(self) -> list[str]:
        """The far ends (``udp/H:P``, ``quic/H:P``) of the session's best-effort links now:
        empty when state and commands go over the reliable link (no companion, a body
        without one, or a datagram link that died while the reliable one lived on: zenoh
        does not reopen it until the session reconnects)."""
        try:
            links = list(self.session.info.links())
        except Exception:  # a closing session
            return []
        return [str(k.dst) for k in links if k.reliability == zenoh.Reliability.BEST_EFFORT]

    def present(self, key: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens matching ``key`` alive now."""
        replies = self.session.liveliness().get(key, timeout=timeout_s)
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]

    def call(
        self,
        name: str,
        args: str = "",
        timeout_s: float = 2.0,
        keys: Keys | None = None,
        *,
        deadline_s: float = math.nan,
    ) -> tuple[bool, str]:
        """Call service ``name`` of the robot (of ``keys``, default this link's); returns
        (ok, words).

        The call carries its deadline (docs/protocol.md, "Service calls"): the budget
        ``timeout_s`` from the body's receipt, and ``deadline_s``, the latest time the body
        may execute it on the body's own monotonic clock (s), when the caller knows that
        clock (:meth:`robot_runtime.remote.brain_node.StateFeed.body_clock`); NaN: not known.
        The body drops a call it takes past either and logs ``service_late``.

        Raises:
            LinkError: no body answered within ``timeout_s`` (or its reply was malformed).
        """
        from robot_runtime.errors import MessageError
        from robot_runtime.transport.messages import MAX_TTL_MS, decode_ack, encode_request

        key = (keys or self.keys).service(name)
        ttl_ms = min(max(timeout_s * 1e3, 1.0), MAX_TTL_MS)
        try:
            payload = encode_request(
                args, 0, time.monotonic(), deadline_s=deadline_s, ttl_ms=ttl_ms
            )
        except MessageError as exc:
            raise LinkError(key, f"bad call: {exc}") from None
        replies = self.session.get(key, payload=payload, timeout=timeout_s)
        for reply in replies:
            if reply.ok is None:
                err = reply.err.payload.to_bytes().decode("utf-8", "replace") if reply.err else ""
                raise LinkError(key, f"the call failed: {err or 'refused'}")
            try:
                _h, ok, text = decode_ack(reply.ok.payload.to_bytes())
            except MessageError as exc:
                raise LinkError(key, f"malformed reply: {exc}") from None
            return ok, text
        raise LinkError(
            key,
            f"no body answered within {timeout_s:.1f} s (not running, another prefix, or not "
            "allowed by the access-control list)",
        )

    # ----------------------------------------------------------------------- closing

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
        """Undeclare everything, then close the session; ``False`` if zenoh did not finish
        within ``timeout_s`` (the session is abandoned to the process's exit)."""
        if self._closed:
            return True
        self._closed = True
        done = threading.Event()

        def work() -> None:
            for entity in reversed(self._declared):
                with contextlib.suppress(Exception):
                    entity.undeclare()
            self._declared.clear()
            with contextlib.suppress(Exception):
                self.session.close()  # type: ignore[no-untyped-call]
            done.set()

        threading.Thread(target=work, name=f"{self.who} link close", daemon=True).start()
        return done.wait(timeout_s)

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def opened(settings: LinkSettings, keys: Keys, who: str) -> Iterator[Link]:
    """A :class:`Link` closed on exit."""
    link = Link(settings, keys, who)
    try:
        yield link
    finally:
        link.close()
