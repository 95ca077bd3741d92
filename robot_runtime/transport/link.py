"""The zenoh session of a body, brain or dashboard: secure defaults, QoS per traffic class,
hand-over mailboxes, and a close that cannot hang.

Defaults (see ``docs/deploy.md``): multicast and gossip scouting off, explicit endpoints only,
the body listens on ``tcp/127.0.0.1:7447`` and the others connect to it; an endpoint on an
unspecified address (``0.0.0.0``, ``[::]``) is refused: name the interface.  ``--zenoh-config
FILE`` loads a zenoh JSON5 file (TLS, user and password, access control); the runtime still
turns both kinds of scouting off in it.  Endpoints follow the project's precedence (command
line > file > built-in defaults): ``--listen``/``--connect`` replace the file's, the file's
replace the defaults (:attr:`LinkSettings.default_listen`, :attr:`LinkSettings.default_connect`),
and a file that names no listen endpoint never gets zenoh's own default (every interface).

Zenoh runs callbacks on its own threads.  Ours only hand data over: a :class:`Mailbox` keeps
the newest payload of a key (latest wins, older ones are counted as superseded), a
:class:`ServiceQueue` queues service calls for the owner's loop to answer.  Nothing blocks in
a callback.
"""

from __future__ import annotations

import collections
import contextlib
import ipaddress
import json
import re
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from robot_runtime.errors import ConfigError, LinkError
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

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/(.+)$")
#: zenoh's own ``listen/endpoints`` when a file names none (every interface: never used).
_ZENOH_DEFAULT_LISTEN = zenoh.Config().get_json("listen/endpoints")


@dataclass(frozen=True, slots=True)
class TrafficClass:
    """Publisher QoS of one kind of traffic (DESIGN section 6)."""

    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    express: bool


#: state and commands: real-time priority, dropped rather than ever blocking, sent at once.
REALTIME = TrafficClass(zenoh.Priority.REAL_TIME, zenoh.CongestionControl.DROP, True)
#: telemetry rows: below the control traffic, dropped under congestion, batched.
TELEMETRY = TrafficClass(zenoh.Priority.DATA_HIGH, zenoh.CongestionControl.DROP, False)
#: health counters: lowest, dropped under congestion.
HEALTH = TrafficClass(zenoh.Priority.DATA_LOW, zenoh.CongestionControl.DROP, False)


def check_endpoint(endpoint: str, source: str = "<command line>", key: str = "endpoint") -> str:
    """``endpoint`` if it is ``proto/host:port`` on a named address (never ``0.0.0.0``/``[::]``).

    Raises:
        ConfigError: naming the endpoint and what is wrong.
    """
    m = _ENDPOINT.match(endpoint)
    if m is None:
        raise ConfigError(
            source, key, endpoint, "not a zenoh endpoint (expected e.g. tcp/127.0.0.1:7447)"
        )
    proto, rest = m.groups()
    if proto == "unixsock-stream":
        return endpoint
    address = rest.split("#", 1)[0]
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(source, key, endpoint, "needs a port 1..65535 after the last ':'")
    host = host.strip("[]")
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return endpoint  # a host name: resolved by zenoh
    if ip.is_unspecified:
        raise ConfigError(
            source,
            key,
            endpoint,
            "listens on every interface; name the one to use (127.0.0.1 on one machine, the "
            "robot's LAN address otherwise, see docs/deploy.md)",
        )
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
    """

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    lease_ms: int = DEFAULT_LEASE_MS
    connect_timeout_ms: int = CONNECT_TIMEOUT_MS
    default_listen: tuple[str, ...] = ()
    default_connect: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for e in (*self.listen, *self.default_listen):
            check_endpoint(e, key="listen")
        for e in (*self.connect, *self.default_connect):
            check_endpoint(e, key="connect")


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
    # command line > file > defaults
    listen: tuple[str, ...] | None = settings.listen or (
        None if file_listens else settings.default_listen
    )
    connect: tuple[str, ...] | None = settings.connect or (
        None if file_connects else settings.default_connect
    )
    if listen is not None:
        _insert(config, "listen/endpoints", list(listen), source)
    if connect is not None:
        _insert(config, "connect/endpoints", list(connect), source)
    listens = _endpoints(config, "listen/endpoints")
    connects = _endpoints(config, "connect/endpoints")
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
        _check_file_endpoints(config, source)
    # endpoints from the file (e.g. tls/ ones of a secure set) get the same bounded connect
    if connects:
        _insert(config, "connect/timeout_ms", settings.connect_timeout_ms, source)
        _insert(config, "connect/exit_on_failure", True, source)
    return config


def resolved_endpoints(settings: LinkSettings) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The (listen, connect) endpoints a session of ``settings`` uses, after the command line >
    file > defaults precedence (for messages and the body's ready line).

    Raises:
        ConfigError: as :func:`build_config`.
    """
    config = build_config(settings)
    return (
        tuple(_endpoints(config, "listen/endpoints")),
        tuple(_endpoints(config, "connect/endpoints")),
    )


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
    return [str(e) for e in endpoints]


def _check_file_endpoints(config: zenoh.Config, source: str) -> None:
    for key in ("listen/endpoints", "connect/endpoints"):
        for e in _endpoints(config, key):
            check_endpoint(e, source, key)


def open_session(settings: LinkSettings, who: str) -> zenoh.Session:
    """Open a zenoh session for ``who`` (e.g. ``"body"``).

    Raises:
        ConfigError: a bad zenoh file or endpoint.
        LinkError: an endpoint that cannot be bound or reached, in one sentence naming it.
    """
    config = build_config(settings)
    connect = _endpoints(config, "connect/endpoints")
    try:
        return zenoh.open(config)
    except Exception as exc:
        words = str(exc).split(" at /", 1)[0]
        if connect and "Unable to connect" in words:
            where = ", ".join(connect)
            hint = "is the body running and listening on it?"
            if any(e.startswith("tls/") for e in connect):
                hint += " does the body accept our certificate, user and password?"
            raise LinkError(
                where,
                f"{who}: nothing answers there after {settings.connect_timeout_ms} ms ({hint})",
            ) from None
        where = ", ".join(_endpoints(config, "listen/endpoints") or connect) or "zenoh"
        raise LinkError(where, f"{who}: zenoh could not open the session: {words}") from None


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
    """

    def __init__(self, settings: LinkSettings, keys: Keys, who: str) -> None:
        self.settings = settings
        self.keys = keys
        self.who = who
        self.listening, self.connecting = resolved_endpoints(settings)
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

    def present(self, key: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens matching ``key`` alive now."""
        replies = self.session.liveliness().get(key, timeout=timeout_s)
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]

    def call(
        self, name: str, args: str = "", timeout_s: float = 2.0, keys: Keys | None = None
    ) -> tuple[bool, str]:
        """Call service ``name`` of the robot (of ``keys``, default this link's); returns
        (ok, words).

        Raises:
            LinkError: no body answered within ``timeout_s`` (or its reply was malformed).
        """
        from robot_runtime.errors import MessageError
        from robot_runtime.transport.messages import decode_ack, encode_request

        key = (keys or self.keys).service(name)
        replies = self.session.get(key, payload=encode_request(args), timeout=timeout_s)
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
