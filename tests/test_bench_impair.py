"""bench/link_impair.py's verdicts: a run counts as met only for what it did."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest


def _bench() -> ModuleType:
    path = Path(__file__).resolve().parents[1] / "bench" / "link_impair.py"
    if str(path.parent) not in sys.path:  # its helper: bench/benchtable.py, by its plain name
        sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location("bench_link_impair", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


BENCH = _bench()


@pytest.mark.parametrize("cond", BENCH.CONDITIONS, ids=lambda c: c.name)
def test_a_run_whose_brain_never_drove_meets_no_row(cond: Any) -> None:
    """Nothing happened (no hold, no torque-off): without a brain that drove, that is a
    failed start, not a tolerated link."""
    quiet = BENCH.Run(cond, 0, steps=21, rtf=1.0)
    assert not BENCH.judge(quiet, 21)
    quiet.drove = True
    if cond.name == "outage2s":  # that row needs its hold and its relax to have happened
        assert not BENCH.judge(quiet, 21)
        quiet.holds, quiet.relaxes, quiet.relax_after_ms = 1, 1, [BENCH.RELAX_AFTER_MS]
    assert BENCH.judge(quiet, 21)
