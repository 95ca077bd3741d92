"""The live dashboard in a browser: a real-time sim run served on the web viewer, rendered by
headless Chromium (software WebGL), checked on pixels.

``robot-runtime sim --scenario push_forward --realtime --dashboard web`` runs the scenario and
spawns the dashboard process, which serves rerun's web viewer on 127.0.0.1 and prints one JSON
line ``{"event": "serving", "web_url": ..., "grpc_url": ...}``. Chromium (``tests/chromium.py``:
loopback only) opens ``web_url`` and takes a screenshot every few seconds until the 3D view and
the plots show data, or the time runs out.

The pixel check crops the views where the dashboard's default blueprint
(``robot_runtime.dashboard.logger.default_blueprint``) puts them and counts, in each crop,
pixels that are clearly coloured (max - min channel >= 80): the viewer's own background, grid,
axes and text are white, grey or black, the data is coloured. In the 3D view there must be
many of them (the skeleton), plus pixels of the two colours the logger gives the soles; in each
of the controller's time-series views (crop right of the legend, below the title, above the
time axis) there must be enough to be a drawn line. An empty viewer with the same blueprint
(unit test below) shows none. Screenshots are kept in pytest's tmp_path for a look on failure.

Needs Chromium: skipped when absent, except under CI (env ``CI``), where it fails and names
``.ci/run``, which installs Debian's ``chromium``.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from tests.chromium import Browser, find_chromium, save_png

ROOT = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 1600, 1000

# The viewer's chrome at device scale 1 (rerun 0.41 web viewer, side panels collapsed): the top
# bar down to y = 36, the time panel from 29 px above the bottom.
TOP_PX, BOTTOM_PX = 36, 29
# Each view's title bar, and a time series' time axis labels.
VIEW_TITLE_PX, TIME_AXIS_PX = 30, 24
# The fraction of a time series' width on the left that holds the y labels and the legend
# (legend dots are coloured even when there is no data).
LEGEND_FRACTION = 0.36

# default_blueprint(): columns 2 : 2 : 1.5; left column rows 3 : 2 : 1 (3D, sagittal, steps);
# middle and right columns six time series each.
COLUMN_SHARES = (2.0, 2.0, 1.5)
LEFT_ROW_SHARES = (3.0, 2.0, 1.0)
N_SERIES_ROWS = 6
MIDDLE_SERIES = ("tip x", "w / w_max", "stability margin", "U parts", "U_m1 vs U_m2", "bar force")
RIGHT_SERIES = ("servo temperature", "servo load", "loop timing", "overruns", "link rtt", "drops")
# The plots that have data all along a push_forward run (U_m is only logged around steps,
# link health only in split runs).
MUST_PLOT = ("tip x", "w / w_max", "stability margin", "U parts", "bar force", "loop timing")

# The colours logger.TelemetryLogger gives the left and the right sole.
LEFT_SOLE_RGB = (80, 160, 255)
RIGHT_SOLE_RGB = (255, 160, 80)

SATURATION_MIN = 80  # max - min channel of a "coloured" pixel
COLOUR_TOLERANCE = 40  # per channel, around a logged colour
MIN_3D_COLOURED = 1500  # the skeleton, soles, support polygon, points, force arrow
MIN_SOLE_PIXELS = 40
MIN_LINE_PIXELS = 120  # a line across the crop is a few hundred

SETTLE_S = 12.0  # before the first screenshot: the wasm viewer loads, data arrives
RENDER_TIMEOUT_S = 60.0
SERVE_TIMEOUT_S = 30.0
RUN_S = 90.0


@dataclass(frozen=True)
class Box:
    """A crop in pixels: [x0, x1) x [y0, y1)."""

    name: str
    x0: int
    y0: int
    x1: int
    y1: int

    def crop(self, rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
        return rgb[self.y0 : self.y1, self.x0 : self.x1]


def _splits(start: int, stop: int, shares: tuple[float, ...]) -> list[tuple[int, int]]:
    edges = np.concatenate([[0.0], np.cumsum(shares)]) / sum(shares)
    pos = [round(start + (stop - start) * e) for e in edges]
    return list(itertools.pairwise(pos))


def layout(width: int = WIDTH, height: int = HEIGHT) -> dict[str, Box]:
    """Crops of the 3D view and of every time series, where default_blueprint() puts them."""
    top, bottom = TOP_PX, height - BOTTOM_PX
    (lx0, lx1), (mx0, mx1), (rx0, rx1) = _splits(0, width, COLUMN_SHARES)
    boxes: dict[str, Box] = {}
    (y0, y1), _, _ = _splits(top, bottom, LEFT_ROW_SHARES)
    boxes["3d"] = Box("3d", lx0 + 4, y0 + VIEW_TITLE_PX, lx1 - 4, y1 - 4)
    rows = _splits(top, bottom, (1.0,) * N_SERIES_ROWS)
    for names, (x0, x1) in ((MIDDLE_SERIES, (mx0, mx1)), (RIGHT_SERIES, (rx0, rx1))):
        for name, (y0, y1) in zip(names, rows, strict=True):
            left = x0 + round((x1 - x0) * LEGEND_FRACTION)
            boxes[name] = Box(name, left, y0 + VIEW_TITLE_PX, x1 - 12, y1 - TIME_AXIS_PX)
    return boxes


def coloured(rgb: NDArray[np.uint8]) -> int:
    """Pixels that are clearly coloured (the viewer's chrome is white, grey or black)."""
    a = rgb.astype(np.int16)
    return int(np.count_nonzero(a.max(axis=-1) - a.min(axis=-1) >= SATURATION_MIN))


def near(rgb: NDArray[np.uint8], colour: tuple[int, int, int]) -> int:
    """Pixels within COLOUR_TOLERANCE of ``colour`` in every channel."""
    d = np.abs(rgb.astype(np.int16) - np.array(colour, dtype=np.int16))
    return int(np.count_nonzero(d.max(axis=-1) <= COLOUR_TOLERANCE))


def measure(rgb: NDArray[np.uint8]) -> dict[str, int]:
    """The counts the check is made of, by name."""
    boxes = layout(rgb.shape[1], rgb.shape[0])
    view = boxes["3d"].crop(rgb)
    counts = {
        "3d coloured": coloured(view),
        "3d left sole": near(view, LEFT_SOLE_RGB),
        "3d right sole": near(view, RIGHT_SOLE_RGB),
    }
    for name in MIDDLE_SERIES + RIGHT_SERIES:
        counts[name] = coloured(boxes[name].crop(rgb))
    return counts


def failures(counts: dict[str, int]) -> list[str]:
    """What the screenshot lacks (empty: the 3D view and the plots show data)."""
    out = []
    if counts["3d coloured"] < MIN_3D_COLOURED:
        out.append(f"3D view: {counts['3d coloured']} coloured pixels < {MIN_3D_COLOURED}")
    for side in ("left sole", "right sole"):
        if counts[f"3d {side}"] < MIN_SOLE_PIXELS:
            out.append(f"3D view: {counts[f'3d {side}']} {side} pixels < {MIN_SOLE_PIXELS}")
    for name in MUST_PLOT:
        if counts[name] < MIN_LINE_PIXELS:
            out.append(f"plot {name!r}: {counts[name]} line pixels < {MIN_LINE_PIXELS}")
    return out


# --------------------------------------------------------------------------- the run


class _Lines:
    """Reads a process's stdout and stderr lines on threads; finds the "serving" JSON line."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        self.serving: queue.Queue[dict[str, Any]] = queue.Queue()
        for stream in (proc.stdout, proc.stderr):
            assert stream is not None
            threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            self.lines.append(line.rstrip("\n"))
            text = line.strip()
            if text.startswith("{"):
                try:
                    msg = json.loads(text)
                except json.JSONDecodeError:
                    continue
                if isinstance(msg, dict) and msg.get("event") == "serving":
                    self.serving.put(msg)

    def tail(self, n: int = 30) -> str:
        return "\n".join(self.lines[-n:])


def _wait_serving(proc: subprocess.Popen[str], lines: _Lines) -> dict[str, Any]:
    """The dashboard's "serving" line; fails if the run ends or SERVE_TIMEOUT_S passes first."""
    deadline = time.monotonic() + SERVE_TIMEOUT_S
    while time.monotonic() < deadline:
        try:
            return lines.serving.get(timeout=0.5)
        except queue.Empty:
            if proc.poll() is not None:
                time.sleep(0.5)  # let the readers catch the last lines
                if not lines.serving.empty():
                    return lines.serving.get()
                pytest.fail(
                    f"the run ended (exit {proc.returncode}) before serving:\n{lines.tail()}"
                )
    pytest.fail(f"no serving line in {SERVE_TIMEOUT_S:.0f} s:\n{lines.tail()}")


def _stop(proc: subprocess.Popen[str]) -> None:
    """End the sim and everything it spawned (its own process group)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=10.0)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10.0)


def _chromium_or_skip() -> str:
    exe = find_chromium()
    if exe is not None:
        return exe
    msg = (
        "Chromium not found (looked for $CHROMIUM, chromium, chromium-browser, google-chrome): "
        "the web dashboard test needs it; .ci/run installs Debian's chromium with apt-get"
    )
    if os.environ.get("CI"):
        pytest.fail(msg + " (CI is set: this test must run, see .ci/run)")
    pytest.skip(msg)


@pytest.mark.slow
def test_web_dashboard_shows_the_robot_and_the_plots(tmp_path: Path) -> None:
    exe = _chromium_or_skip()
    cmd = [
        sys.executable,
        "-m",
        "robot_runtime",
        "sim",
        "--scenario",
        "push_forward",
        "--realtime",
        "--dashboard",
        "web",
        # longer than the scenario's 16 s: the web viewer ends with the run, and must outlive
        # the wait for a rendered screenshot; the run is stopped once the check is done
        "--duration",
        str(RUN_S),
        "--out",
        str(tmp_path / "out"),
        "--no-plots",
    ]
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        lines = _Lines(proc)
        serving = _wait_serving(proc, lines)
        url = str(serving["web_url"])
        assert url.startswith(("http://127.0.0.1:", "http://localhost:")), serving
        with Browser(exe, width=WIDTH, height=HEIGHT) as browser:
            page = browser.open(url)
            shots: list[NDArray[np.uint8]] = []

            def check(rgb: NDArray[np.uint8]) -> bool:
                shots.append(rgb)
                save_png(rgb, tmp_path / f"shot{len(shots):02d}.png")
                return not failures(measure(rgb))

            ok, last, waited = page.wait_for(
                check, timeout=RENDER_TIMEOUT_S, interval=2.0, settle=SETTLE_S
            )
            outside = browser.outside_requests()
            answered = [r for r in outside if r.status is not None]
        counts = measure(last)
        report = (
            f"after {waited:.0f} s and {len(shots)} screenshots (in {tmp_path}), "
            f"{time.monotonic() - t0:.0f} s in all: {counts}"
        )
        assert ok, "the dashboard shows no data: " + "; ".join(failures(counts)) + "; " + report
        # Nothing outside loopback answered (the viewer asks for web fonts, its analytics and
        # version checks: those requests fail, by design).
        assert not answered, [(r.url, r.status) for r in answered]
        print(report)
        print("requests outside loopback (all failed):", sorted({r.url for r in outside}))
    finally:
        _stop(proc)


# --------------------------------------------------------------------------- the check itself


def _canvas() -> NDArray[np.uint8]:
    """An empty viewer: white views, grey separators and grid, black text."""
    rgb = np.full((HEIGHT, WIDTH, 3), 255, dtype=np.uint8)
    rgb[TOP_PX - 1, :] = 223
    rgb[HEIGHT - BOTTOM_PX, :] = 223
    rgb[::40, :] = 235
    rgb[:, ::40] = 235
    rgb[10:20, 10:200] = 0
    return rgb


def test_pixel_check_rejects_an_empty_viewer_and_accepts_drawn_data() -> None:
    empty = _canvas()
    assert len(failures(measure(empty))) == 3 + len(MUST_PLOT)
    drawn = empty.copy()
    boxes = layout()
    b = boxes["3d"]
    drawn[b.y0 + 50 : b.y0 + 90, b.x0 + 50 : b.x0 + 100] = (60, 170, 60)  # skeleton
    drawn[b.y1 - 40 : b.y1 - 35, b.x0 + 50 : b.x0 + 100] = LEFT_SOLE_RGB
    drawn[b.y1 - 30 : b.y1 - 25, b.x0 + 50 : b.x0 + 100] = RIGHT_SOLE_RGB
    for name in MUST_PLOT:
        b = boxes[name]
        drawn[(b.y0 + b.y1) // 2, b.x0 : b.x1] = (200, 60, 160)  # a line across
    assert failures(measure(drawn)) == []
    # a legend alone (coloured dots left of the crop) is not data
    legend = empty.copy()
    for name in MUST_PLOT:
        b = boxes[name]
        legend[b.y1 - 20 : b.y1 - 10, b.x0 - 150 : b.x0 - 140] = (200, 60, 160)
    assert len(failures(measure(legend))) == 3 + len(MUST_PLOT)
