"""bench/link_impair.py's verdicts: a run counts as met only for what it did."""

from __future__ import annotations

from types import ModuleType
from typing import Any

import pytest

from tests.benchload import load_bench


def _bench() -> ModuleType:
    return load_bench("link_impair")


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
