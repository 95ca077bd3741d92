"""The web viewer's latency under software rendering: the dashboard against a bare viewer.

In one run, in the same headless Chromium (``tests/chromium.py``: SwiftShader, loopback only) and
window size, two cases are watched for ``--seconds`` each once their data shows:

* ``peer``: a bare rerun web viewer, served the way the dashboard serves it
  (``robot_runtime.dashboard.app``: a ``rerun --serve-web`` child bound to 127.0.0.1), fed by a
  minimal Python process (this file with ``--feed``) that logs ONE scalar at 20 Hz; its one
  time-series view is what any live rerun page costs this machine: the floor;
* ``dashboard``: ``robot-runtime sim --scenario push_forward --realtime --dashboard web``, as a
  user runs it.

A screenshot every ``--every`` s; Tesseract reads the viewer's top bar (the readers of
``tests/test_dashboard_web.py``): rerun shows ``<x> s latency`` there when the end-to-end latency
of live data is above 1 s, nothing below.  Per case it prints the readings (s after data shown
-> latency s; ``<1`` when none is shown), the growth rate of the latency (s/s, the median
slope between two readings that show one, robust to an OCR misread; 0 when none does), the
viewer's ingestion as a fraction of real time (1 - growth) and the ratio dashboard / peer of the
ingestion.  A peer that falls behind is said so: that is this machine's floor for software
rendering.

``--markdown`` prints the header line of ``bench/benchtable.py`` and one table.

    .venv/bin/python bench/dashboard_latency.py [--seconds 60] [--every 4] [--cases peer,dashboard]
        [--markdown]
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from benchtable import header, print_markdown
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # tests/ is a package of the repository, not of the wheel
    sys.path.insert(0, str(ROOT))

from tests.chromium import (  # noqa: E402
    Browser,
    decode_png,
    find_chromium,
    find_tesseract,
    read_text,
)
from tests.test_dashboard_web import (  # noqa: E402
    BOTTOM_PX,
    HEIGHT,
    MIN_LINE_PIXELS,
    RENDER_TIMEOUT_S,
    SETTLE_S,
    SHOT_TIMEOUT_S,
    TIME_AXIS_PX,
    TOP_PX,
    VIEW_TITLE_PX,
    WIDTH,
    Lines,
    TopBar,
    coloured,
    failures,
    latency_s,
    measure,
    reads_top_bar,
    sim_web_command,
    stop,
    wait_serving,
)

#: The peer's one scalar: its rate (Hz of wall time) and entity.
PEER_HZ = 20.0
PEER_ENTITY = "scalar"
CASES = ("peer", "dashboard")
HEAD = (
    "case",
    "readings (s after data shown -> latency s)",
    "growth (s/s)",
    "ingestion (x real time)",
    "vs peer",
)


@dataclass
class Watch:
    """One case's readings: ``(s after data shown, OCR text, latency s or None)``."""

    case: str
    shown_after_s: float = math.nan  # s from the page's opening to data shown
    readings: list[tuple[float, str, float | None]] = field(default_factory=list)
    error: str = ""

    def shown(self) -> list[tuple[float, float]]:
        """(s after data, latency s) of the readings that show a finite latency."""
        return [(a, v) for a, _, v in self.readings if v is not None and math.isfinite(v)]

    def unread(self) -> int:
        """Screenshots whose top bar OCR did not read (no "Software rasterizer")."""
        return sum(1 for _, t, _ in self.readings if not reads_top_bar(t))

    def growth(self) -> float:
        """The latency's growth rate (s/s) over the readings that show one: the median of the
        slopes between every two readings (Theil-Sen: a digit OCR misread, ``371.0`` for
        ``37.1``, does not move it); 0 when fewer than two show one (under 1 s throughout)."""
        return theil_sen(self.shown())

    def ingestion(self) -> float:
        """The viewer's ingestion as a fraction of real time: 1 - growth."""
        return 1.0 - self.growth()

    def readings_text(self) -> str:
        out = []
        for a, text, v in self.readings:
            if v is None:
                cell = "<1" if reads_top_bar(text) else "unread"
            else:
                cell = f"{v:.1f}" if math.isfinite(v) else "?"
            out.append(f"{a:.0f}->{cell}")
        return ", ".join(out)


def theil_sen(points: list[tuple[float, float]]) -> float:
    """The median slope over every pair of ``points`` (x, y) with distinct x; 0 for fewer than
    two."""
    a = np.array(points, dtype=np.float64).reshape(-1, 2)
    i, j = np.triu_indices(len(a), k=1)
    dx = a[j, 0] - a[i, 0]
    ok = dx > 0
    if not ok.any():
        return 0.0
    return float(np.median((a[j, 1] - a[i, 1])[ok] / dx[ok]))


# --------------------------------------------------------------------------- the peer's feeder


def feed(seconds: float) -> int:
    """The peer process: serve a web viewer as the dashboard does and log one scalar at PEER_HZ
    (the ``t`` timeline: s since the start, a duration) for ``seconds`` or until SIGINT/SIGTERM.
    Prints the dashboard's ``{"event": "serving", ...}`` line."""
    import rerun as rr
    import rerun.blueprint as rrb

    from robot_runtime.dashboard.app import DashboardOptions, _Viewer

    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    rec = rr.RecordingStream("dashboard_latency_peer")
    blueprint = rrb.Blueprint(
        rrb.TimeSeriesView(name="one scalar", origin="/"),
        rrb.TimePanel(timeline="t", state="collapsed"),
        collapse_panels=True,
    )
    viewer = _Viewer(DashboardOptions(mode="web", web_port=0, grpc_port=0), rec, blueprint)
    try:
        print(
            json.dumps(
                {"event": "serving", "web_url": viewer.web_url, "grpc_url": viewer.grpc_url}
            ),
            flush=True,
        )
        t0 = time.monotonic()
        k = 0
        while not done.is_set() and time.monotonic() - t0 < seconds:
            t = k / PEER_HZ
            rec.set_time("t", duration=t)
            rec.log(PEER_ENTITY, rr.Scalars(math.sin(2.0 * math.pi * 0.2 * t)))
            k += 1
            done.wait(max(0.0, t0 + k / PEER_HZ - time.monotonic()))
    finally:
        rec.disconnect()
        viewer.close()
    return 0


# --------------------------------------------------------------------------- watching a case


def peer_shows_data(rgb: NDArray[np.uint8]) -> bool:
    """Whether the peer's one time series is drawn: a line's worth of coloured pixels in its
    view (below its title, above its time axis, right of its y labels)."""
    h, w = rgb.shape[:2]
    view = rgb[TOP_PX + VIEW_TITLE_PX : h - BOTTOM_PX - TIME_AXIS_PX, w // 10 : w - 12]
    return coloured(view) >= MIN_LINE_PIXELS


def command(case: str, seconds: float, out: Path) -> list[str]:
    """The process of ``case``, told to run a little longer than the bench watches it."""
    run_s = SETTLE_S + RENDER_TIMEOUT_S + 2 * SHOT_TIMEOUT_S + seconds
    if case == "peer":
        return [sys.executable, str(Path(__file__).resolve()), "--feed", "--seconds", f"{run_s:g}"]
    return sim_web_command(run_s, out)


def watch(
    case: str,
    chromium: str,
    tesseract: str,
    seconds: float,
    every: float,
    size: tuple[int, int],
    shots: Path | None = None,
) -> Watch:
    """Start ``case``, open its viewer, wait for its data, then read the top bar every ``every``
    s for ``seconds`` s (each screenshot saved to ``shots`` when given); the case's process
    group is ended before this returns."""
    w = Watch(case)
    with tempfile.TemporaryDirectory(prefix="dashboard-latency-") as tmp:
        proc = subprocess.Popen(
            command(case, seconds, Path(tmp) / "out"),
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        try:
            lines = Lines(proc)
            url = str(wait_serving(proc, lines)["web_url"])
            with Browser(chromium, width=size[0], height=size[1]) as browser:
                page = browser.open(url)
                check = (
                    peer_shows_data if case == "peer" else (lambda rgb: not failures(measure(rgb)))
                )
                ok, _last, waited = page.wait_for(
                    check,
                    timeout=RENDER_TIMEOUT_S,
                    interval=2.0,
                    settle=SETTLE_S,
                    shot_timeout=SHOT_TIMEOUT_S,
                )
                if not ok:
                    w.error = f"no data shown after {waited:.0f} s"
                    return w
                w.shown_after_s = waited
                t0 = time.monotonic()
                while time.monotonic() - t0 < seconds:
                    png = page.screenshot(SHOT_TIMEOUT_S)
                    rgb = decode_png(png)
                    at = time.monotonic() - t0
                    if shots is not None:
                        shots.mkdir(parents=True, exist_ok=True)
                        (shots / f"{case}-{at:03.0f}s.png").write_bytes(png)
                    text = read_text(TopBar.crop(rgb), tesseract)
                    w.readings.append((at, text, latency_s(text)))
                    time.sleep(every)
        except (Exception, pytest.fail.Exception) as exc:  # wait_serving's fail(), DevTools
            w.error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        finally:
            stop(proc)
    return w


def verdict(w: Watch) -> str:
    if w.error:
        return f"{w.case}: not measured ({w.error})"
    g = w.growth()
    if not w.shown():
        state = "kept up (no latency shown: under 1 s throughout)"
    elif g > 0.02:
        state = f"falls behind: ingests {w.ingestion():.0%} of real time"
    else:
        state = "latency shown but not growing"
    return f"{w.case}: {state}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="watch each case this long (s)")
    ap.add_argument("--every", type=float, default=4.0, help="s between screenshots")
    ap.add_argument("--cases", default=",".join(CASES), help="peer,dashboard (in this order)")
    ap.add_argument("--width", type=int, default=WIDTH, help="window width (px)")
    ap.add_argument("--height", type=int, default=HEIGHT, help="window height (px)")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table")
    ap.add_argument("--shots", type=Path, metavar="DIR", help="save every screenshot in DIR")
    ap.add_argument("--feed", action="store_true", help=argparse.SUPPRESS)  # the peer's feeder
    args = ap.parse_args(argv)
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        ap.error(f"--seconds {args.seconds}: must be a positive number of s")
    if not (math.isfinite(args.every) and args.every >= 0):
        ap.error(f"--every {args.every}: must be >= 0 s")
    if args.feed:
        return feed(args.seconds)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [c for c in cases if c not in CASES]
    if bad or not cases:
        ap.error(f"--cases {args.cases!r}: a comma-separated list of {', '.join(CASES)}")
    chromium, tesseract = find_chromium(), find_tesseract()
    if chromium is None or tesseract is None:
        missing = "Chromium ($CHROMIUM, chromium)" if chromium is None else "tesseract"
        print(f"dashboard_latency: {missing} not found (Debian: chromium, tesseract-ocr)")
        return 2
    first = header(sys.argv if argv is None else [sys.argv[0], *argv])
    size = (args.width, args.height)
    watches = []
    for case in cases:
        print(f"{case}: watching for {args.seconds:g} s...", file=sys.stderr, flush=True)
        watches.append(watch(case, chromium, tesseract, args.seconds, args.every, size, args.shots))
    peer = next((w for w in watches if w.case == "peer" and not w.error), None)

    def ratio(w: Watch) -> str:
        if w.error or peer is None or w is peer:
            return "-" if w is peer else "n/a"
        return f"{w.ingestion() / peer.ingestion():.2f}"

    rows = [
        (
            w.case,
            w.readings_text() or "-",
            "n/a" if w.error else f"{w.growth():.2f}",
            "n/a" if w.error else f"{w.ingestion():.2f}",
            ratio(w),
        )
        for w in watches
    ]
    notes = [
        f"Window {size[0]} x {size[1]}, a screenshot every {args.every:g} s for "
        f"{args.seconds:g} s after data shows; `<1`: no latency shown (under 1 s)."
    ]
    notes += [
        verdict(w) + (f"; {w.unread()} top bars unread" if w.unread() else "") for w in watches
    ]
    if peer is not None and peer.shown() and peer.growth() > 0.02:
        notes.append(
            "The peer itself falls behind: this is the machine's floor for software rendering."
        )
    if args.markdown:
        print_markdown(first, [(HEAD, rows)], notes)
    else:
        for w, row in zip(watches, rows, strict=True):
            print(f"{w.case}: data shown after {w.shown_after_s:.0f} s; readings: {row[1]}")
            print(f"  growth {row[2]} s/s, ingestion {row[3]} of real time, vs peer {row[4]}")
        print("\n".join(notes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
