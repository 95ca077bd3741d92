"""The body's event log: one JSON object per line per transition, flushed at once.

Each line has at least ``wall_time`` (Unix time, s, :func:`time.time`), ``t`` (body time, s:
the plant's time in simulation, time since start on hardware), ``event``, ``reason`` and
``mode`` (the mode after the event); extra keys may follow.  The records are also kept in
memory (the newest :attr:`EventLog.keep`), for the ``status`` service and for tests.

A file that cannot be written is not a reason to stop a robot: after a write error the log
keeps the records in memory, counts the failures and says so in :attr:`EventLog.error`.
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from pathlib import Path
from typing import IO, Any

from robot_runtime.errors import ConfigError


class EventLog:
    """Events of one body process.

    Args:
        path: the JSON-lines file (appended to), or ``None`` to keep events in memory only.
        keep: how many records stay in memory (oldest dropped).

    Raises:
        ConfigError: the file cannot be opened for appending.
    """

    def __init__(self, path: Path | None, keep: int = 10_000) -> None:
        self.path = path
        self.keep = keep
        self.records: collections.deque[dict[str, Any]] = collections.deque(maxlen=keep)
        self.write_errors = 0
        self.error: str | None = None
        self._lock = threading.Lock()
        self._file: IO[str] | None = None
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                self._file = path.open("a", encoding="utf-8")
            except OSError as exc:
                raise ConfigError(
                    str(path), "", None, f"cannot open the event log: {exc.strerror or exc}"
                ) from None

    def record(self, t: float, event: str, reason: str, mode: str, **extra: Any) -> dict[str, Any]:
        """Append one event (``t``: body time, s) and write its line at once; returns it."""
        rec: dict[str, Any] = {
            "wall_time": time.time(),
            "t": t if math.isfinite(t) else None,
            "event": event,
            "reason": reason,
            "mode": mode,
        }
        rec.update(extra)
        line = json.dumps(rec, default=str) + "\n"
        with self._lock:
            self.records.append(rec)
            f = self._file
            if f is not None:
                try:
                    f.write(line)
                    f.flush()
                except (OSError, ValueError) as exc:
                    self.write_errors += 1
                    self.error = f"{self.path}: {exc}"
        return rec

    def last(self, n: int = 10) -> list[dict[str, Any]]:
        """The newest ``n`` records, oldest first."""
        with self._lock:
            return list(self.records)[-n:] if n > 0 else []

    def names(self) -> list[str]:
        """The event names kept in memory, oldest first."""
        with self._lock:
            return [r["event"] for r in self.records]

    def close(self) -> None:
        """Close the file (records stay in memory).  Idempotent."""
        with self._lock:
            f, self._file = self._file, None
        if f is not None:
            try:
                f.close()
            except OSError as exc:
                self.write_errors += 1
                self.error = f"{self.path}: {exc}"


def read_events(path: Path) -> list[dict[str, Any]]:
    """Every record of an event-log file (a half-written last line is skipped)."""
    out: list[dict[str, Any]] = []
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return out
    for line in text.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out
