"""bench/link.py's peer for the split loop: the bare 200 Hz timer paces as the body does and
can be ended early with its figures so far."""

from __future__ import annotations

import threading
from types import ModuleType

from tests.benchload import load_bench


def _bench() -> ModuleType:
    return load_bench("link")


def test_bare_timer_keeps_its_period_and_counts_late_cycles() -> None:
    bench = _bench()
    r = bench.bare_timer(0.3, 0.005)
    # 60 periods in 0.3 s; a stalled host may lose some, never add any
    assert 30 <= r["intervals"] <= 60, r
    assert 0 <= r["late"] <= r["intervals"]
    assert r["longest_ms"] >= 4.0
    # a late cycle is one over 1.5 periods: a longer one must be counted
    assert (r["late"] > 0) == (r["longest_ms"] > 1.5 * 5.0), r


def test_bare_timer_ends_early_on_stop() -> None:
    bench = _bench()
    stop = threading.Event()
    stop.set()
    r = bench.bare_timer(30.0, 0.005, stop)
    assert r["intervals"] == 0.0 and r["late"] == 0.0
