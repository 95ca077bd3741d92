"""bench/link.py's peer for the split loop: the bare 200 Hz timer paces as the body does and
can be ended early with its figures so far."""

from __future__ import annotations

import importlib.util
import sys
import threading
from pathlib import Path
from types import ModuleType


def _bench() -> ModuleType:
    path = Path(__file__).resolve().parents[1] / "bench" / "link.py"
    if str(path.parent) not in sys.path:  # its helper: bench/benchtable.py, by its plain name
        sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location("bench_link", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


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
