"""The zenoh recorder: a session of its own that writes every message of a robot to a file.

It connects to the body like a dashboard (a client: the body routes the brain's traffic to
it) and subscribes to ``P/state``, ``P/cmd``, ``P/telemetry``, ``P/health/body`` and
``P/health/brain``, each into a :class:`~robot_runtime.transport.link.FifoBox` (every
message, in order, never latest-wins), and to the presence tokens of ``P`` (written as
events).  Zenoh's threads only queue; a writer thread drains the boxes every
``drain_period_s``, merges them in arrival order and appends them to a
:class:`~robot_runtime.recording.RecordingWriter` (flushed at least every 0.2 s).  Each
message is written as it arrived, malformed ones included; the header ``seq`` of each stream
is checked on the way (:class:`~robot_runtime.recording.SeqCheck`).

When a brain's presence token appears, the writer thread asks it what its run is
(``P/info/brain``: robot, scenario, controller parameters, control period) and writes the
answer as a ``brain_info`` event, so that ``replay`` rebuilds the run without being told
(``docs/recording.md``); a brain that does not answer gets a ``brain_info_missing`` event.

Times are the recorder's ``time.monotonic`` (s) at the moment zenoh handed the payload over.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robot_runtime.errors import MessageError
from robot_runtime.recording import COMMAND as COMMAND_STREAM
from robot_runtime.recording import (
    EVENT,
    HEALTH_BODY,
    HEALTH_BRAIN,
    STATE,
    STREAM_NAMES,
    TELEMETRY,
    RecordingWriter,
    SeqCheck,
    StreamCount,
)
from robot_runtime.transport import messages as msg
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import FifoBox, Link, LinkSettings

#: Messages a stream's box holds between two drains before the oldest are dropped (counted):
#: 5 s of STATE at 1 kHz.
BOX_CAPACITY = 5000
#: How often the writer thread drains the boxes (s).
DRAIN_PERIOD_S = 0.02
#: How long the writer thread waits for a brain to describe its run (s).
INFO_TIMEOUT_S = 1.0


@dataclass(slots=True)
class StreamStats:
    """One stream as the recorder saw it.

    Attributes:
        received: payloads handed over by zenoh.
        dropped: payloads lost because the box was full (the writer fell behind).
        malformed: payloads that are not even a message header (recorded as they came).
        seq: the header ``seq`` continuity (missing, gaps, repeats, restarts).
        written: messages and bytes written.
    """

    received: int = 0
    dropped: int = 0
    malformed: int = 0
    seq: SeqCheck = field(default_factory=SeqCheck)
    written: StreamCount = field(default_factory=StreamCount)

    def as_dict(self) -> dict[str, Any]:
        """Counts for printing or JSON."""
        return {
            "messages": self.written.messages,
            "bytes": self.written.bytes,
            "dropped": self.dropped,
            "malformed": self.malformed,
            "missing": self.seq.missing,
            "gaps": self.seq.gaps,
            "repeats": self.seq.repeats,
            "restarts": self.seq.restarts,
        }


class _EventBox(FifoBox):
    """Presence changes, as JSON event payloads; a brain that appeared is also noted for the
    writer thread, which asks it for its run."""

    def __init__(self, capacity: int, brain_key: str) -> None:
        super().__init__(capacity)
        self.brain_key = brain_key
        self.brain_appeared = threading.Event()

    def presence(self, key: str, alive: bool) -> None:
        """Queue one presence change (zenoh's thread)."""
        self.put(json.dumps({"event": "presence", "key": key, "alive": alive}).encode())
        if alive and key == self.brain_key:
            self.brain_appeared.set()


class Recorder:
    """Records every message of the robot under ``keys`` into ``path``.

    Args:
        settings: where to connect (the body's endpoint) and the zenoh file.
        keys: the robot's keys.
        path: the recording file (created or truncated).
        header: the recording's JSON header (:func:`robot_runtime.recording.make_header`).
        drain_period_s: how often the writer thread drains the boxes (s).

    Raises:
        ConfigError: a bad zenoh file or endpoint.
        LinkError: the endpoint cannot be reached.
        RecordingError: the file cannot be created.
    """

    def __init__(
        self,
        settings: LinkSettings,
        keys: Keys,
        path: Path,
        header: dict[str, Any],
        drain_period_s: float = DRAIN_PERIOD_S,
    ) -> None:
        self.keys = keys
        self.path = path
        self.drain_period_s = drain_period_s
        self.stats = {STREAM_NAMES[s]: StreamStats() for s in STREAM_NAMES}
        self._boxes: dict[int, FifoBox] = {
            s: FifoBox(BOX_CAPACITY)
            for s in (STATE, COMMAND_STREAM, TELEMETRY, HEALTH_BODY, HEALTH_BRAIN)
        }
        self._events = _EventBox(BOX_CAPACITY, keys.presence("brain"))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: str | None = None
        self.started_s = time.monotonic()
        # the link first: an unreachable body leaves no empty recording behind
        self.link = Link(settings, keys, "recorder")
        try:
            self.writer = RecordingWriter(path, header)
        except BaseException:
            self.link.close()
            raise
        try:
            link = self.link
            link.subscribe(keys.state, self._boxes[STATE])
            link.subscribe(keys.command, self._boxes[COMMAND_STREAM])
            link.subscribe(keys.telemetry, self._boxes[TELEMETRY])
            link.subscribe(keys.health("body"), self._boxes[HEALTH_BODY])
            link.subscribe(keys.health("brain"), self._boxes[HEALTH_BRAIN])
            link.watch_presence(self._events.presence)
        except BaseException:
            link.close()
            self.writer.close()
            raise
        self.writer.event(time.monotonic(), "start", wall_time=time.time(), prefix=keys.prefix)

    def start(self) -> None:
        """Start the writer thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
            self._thread.start()

    def wait_first_state(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` (s) for the first STATE: the body's traffic reaches us."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._boxes[STATE].received:
                return True
            time.sleep(0.01)
        return bool(self._boxes[STATE].received)

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.drain_period_s):
                self.drain()
                if self._events.brain_appeared.is_set():
                    self._events.brain_appeared.clear()
                    self.fetch_brain_info()
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"

    def fetch_brain_info(self, timeout_s: float = INFO_TIMEOUT_S) -> dict[str, Any] | None:
        """Ask the brain for its run (``P/info/brain``) and write it as a ``brain_info``
        event; ``None`` (and a ``brain_info_missing`` event) when no valid answer came."""
        payload = self.link.fetch(self.keys.info("brain"), timeout_s)
        info: dict[str, Any] | None = None
        why = "no answer"
        if payload is not None:
            try:
                _h, ok, text = msg.decode_ack(payload)
                value = json.loads(text) if ok else None
                if isinstance(value, dict):
                    info = value
                else:
                    why = "not a JSON object"
            except (MessageError, ValueError) as exc:
                why = str(exc)
        # through the event box: written by the next drain, in arrival order, and counted
        if info is None:
            self._events.put(json.dumps({"event": "brain_info_missing", "reason": why}).encode())
            return None
        self._events.put(json.dumps({"event": "brain_info", "info": info}).encode())
        return info

    def drain(self) -> int:
        """Write everything queued, in arrival order; returns how many records."""
        items: list[tuple[float, int, bytes]] = []
        for stream, box in self._boxes.items():
            st = self.stats[STREAM_NAMES[stream]]
            st.received = box.received
            st.dropped = box.dropped
            for payload, t in box.drain():
                items.append((t, stream, payload))
        for payload, t in self._events.drain():
            items.append((t, EVENT, payload))
        items.sort(key=lambda x: x[0])
        for t, stream, payload in items:
            st = self.stats[STREAM_NAMES[stream]]
            if stream != EVENT:
                try:
                    st.seq.add(msg.peek_header(payload).seq)
                except MessageError:
                    st.malformed += 1
            else:
                st.received += 1
            self.writer.write(stream, t, payload)
            st.written.messages += 1
            st.written.bytes += len(payload)
        return len(items)

    def stop(self) -> dict[str, StreamStats]:
        """Stop the writer thread, close the link, write what is left, close the file."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self._events.brain_appeared.is_set() and self.error is None:
            self._events.brain_appeared.clear()
            self.fetch_brain_info()  # a brain that came just before the stop
        self.link.close()
        try:
            self.drain()
            self.writer.event(
                time.monotonic(),
                "stop",
                wall_time=time.time(),
                streams={name: s.as_dict() for name, s in self.stats.items()},
            )
        finally:
            self.writer.close()
        return self.stats

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
