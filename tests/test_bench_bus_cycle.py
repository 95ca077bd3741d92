"""bench/bus_cycle.py's bare pty peer, the floor its table is read against, measures paced
cycles even when the loaded machine stalls its server process mid-run."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from types import ModuleType
from typing import Any

import pytest

from tests.benchload import load_bench


def _bench() -> ModuleType:
    return load_bench("bus_cycle")


def test_bare_peer_stays_in_step_through_a_stall_and_never_beats_the_wire(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    bench = _bench()
    started: list[subprocess.Popen[str]] = []
    real_popen = bench.subprocess.Popen

    def popen(*args: Any, **kwargs: Any) -> subprocess.Popen[str]:
        child: subprocess.Popen[str] = real_popen(*args, **kwargs)
        started.append(child)
        return child

    def stall() -> None:
        # the server stops for 1.5 s mid-run, longer than a cycle's 1 s stall limit: the
        # reply the host waited for comes late, and taken for the next request's, every
        # later cycle would read shorter than the wire allows
        while not started:
            time.sleep(0.01)
        end = time.monotonic() + 60.0
        while writes[0] < 600 and time.monotonic() < end:  # 300 cycles measured
            time.sleep(0.01)
        os.kill(started[0].pid, signal.SIGSTOP)
        time.sleep(1.5)
        os.kill(started[0].pid, signal.SIGCONT)

    writes = [0]  # the host's writes to the pty: two a cycle

    class CountingOs(ModuleType):
        def __getattr__(self, name: str) -> Any:
            return getattr(os, name)

        @staticmethod
        def write(fd: int, data: bytes) -> int:
            writes[0] += 1
            return os.write(fd, data)

    monkeypatch.setattr(bench.subprocess, "Popen", popen)
    monkeypatch.setattr(bench, "os", CountingOs("os"))
    stopper = threading.Thread(target=stall, daemon=True)
    stopper.start()
    # 3000 cycles of about 1.1 ms at 4 Mbaud: the stall falls inside them
    r = bench.bare_peer_cycle(4_000_000, cycles=3000, warmup=5)
    stopper.join(5.0)
    assert not stopper.is_alive()
    assert r["out_of_step"] == 0, r  # no cycle under half the wire time
    assert r["cycle_ms"] >= r["limit_ms"], r  # slower than the wire (host stalls), never faster


def _can_bench() -> ModuleType:
    return load_bench("bus_cycle_can")


def test_can_cycle_survives_a_host_stall_of_the_emulator(monkeypatch: pytest.MonkeyPatch) -> None:
    """The MIT emulator stalls once for 0.3 s mid-run (the loaded host descheduling it): the
    run goes on, the stall shows in the longest cycles, not in the median."""
    bench = _can_bench()
    from sim_backend.emulators.mitcan import MitCanEmulator

    real = MitCanEmulator._handle
    frames = [0]

    def handle(self: MitCanEmulator, msg: Any) -> None:
        frames[0] += 1
        if frames[0] == 14 * 35:  # in the measured cycles, after the 20 of the warm-up
            time.sleep(0.3)
        real(self, msg)

    monkeypatch.setattr(MitCanEmulator, "_handle", handle)
    r = bench.can_cycle(cycles=40)
    assert frames[0] > 14 * 40
    assert r["mean_cycle_ms"] > r["cycle_ms"] + 0.3e3 / 40 * 0.5, r  # the stall is in the mean
    assert 0.0 < r["ratio"] <= 1.0, r
