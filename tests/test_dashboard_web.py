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

Then, on screenshots read with Tesseract OCR (``tests/chromium.py``: ``read_text``):

- the sagittal view is legible: the legs (the logger's leg colours, left of the legend) span a
  good part of the view's height, not a dot;
- the time axes are in seconds of the run (``+10s``), not tick numbers (``#100``);
- the viewer's own latency readout can be read: rerun's top bar shows ``<x> s latency`` right
  of its "Software rasterizer" warning when, and only when, the end-to-end latency of live data
  is above 1 s (its ``warn_e2e_latency``); the test checks that OCR finds the warning (so a
  reading of "no latency" means one), and prints what it reads. The bound on the latency itself
  is a speed target, measured against a bare viewer on the same machine by
  ``bench/dashboard_latency.py`` (which imports the readers below), not asserted here.

Needs Chromium and Tesseract: skipped when absent, except under CI (env ``CI``), where it fails
and names ``.ci/run``, which installs Debian's ``chromium`` and ``tesseract-ocr``.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import queue
import re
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

from tests.chromium import Browser, decode_png, find_chromium, find_tesseract, read_text, save_png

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

# The colours logger.TelemetryLogger gives the left and the right sole, and legs.
LEFT_SOLE_RGB = (80, 160, 255)
RIGHT_SOLE_RGB = (255, 160, 80)
LEFT_LEG_RGB = (40, 110, 230)
RIGHT_LEG_RGB = (230, 110, 30)
# The sagittal view's legend is in the right part of the view (logger.sagittal_layout).
SAGITTAL_ROBOT_FRACTION = 0.6
MIN_SAGITTAL_HEIGHT = 0.3  # the legs' drawn height over the view's: the robot, not a dot
# The top bar left of the navigation arrows: rerun's menu, its warnings, the latency readout.
TOP_BAR_TEXT = (0, 0, 530, TOP_PX)
# (OCR reads "s" as "5" at times)
LATENCY_RE = re.compile(r"(\d+(?:[.,]\d+)?)\s*(ms|s|5|min)\s*latency", re.IGNORECASE)

SATURATION_MIN = 80  # max - min channel of a "coloured" pixel
COLOUR_TOLERANCE = 40  # per channel, around a logged colour
MIN_3D_COLOURED = 1500  # the skeleton, soles, support polygon, points, force arrow
MIN_SOLE_PIXELS = 40
MIN_LINE_PIXELS = 120  # a line across the crop is a few hundred

SETTLE_S = 12.0  # before the first screenshot: the wasm viewer loads, data arrives
RENDER_TIMEOUT_S = 90.0
SERVE_TIMEOUT_S = 30.0
# The first frames with data can keep a software-rendered viewer's main thread busy for over a
# minute on a loaded 2-core machine (measured 70 s): a screenshot waits for a frame that long.
SHOT_TIMEOUT_S = 150.0
TOP_BAR_TRIES = 3  # screenshots whose top bar OCR may read before the test gives up
RUN_S = SETTLE_S + RENDER_TIMEOUT_S + (1 + TOP_BAR_TRIES) * SHOT_TIMEOUT_S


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


def sagittal_box(width: int = WIDTH, height: int = HEIGHT) -> Box:
    """The sagittal view's drawing, left of its legend (default_blueprint(): the left column's
    second row)."""
    (lx0, lx1), _, _ = _splits(0, width, COLUMN_SHARES)
    _, (y0, y1), _ = _splits(TOP_PX, height - BOTTOM_PX, LEFT_ROW_SHARES)
    x1 = lx0 + round((lx1 - lx0) * SAGITTAL_ROBOT_FRACTION)
    return Box("sagittal", lx0 + 4, y0 + VIEW_TITLE_PX, x1, y1 - 4)


def sagittal_height(rgb: NDArray[np.uint8]) -> float:
    """The drawn height of the legs in the sagittal view over the view's height (0: none)."""
    b = sagittal_box(rgb.shape[1], rgb.shape[0])
    view = b.crop(rgb).astype(np.int16)
    legs = np.zeros(view.shape[:2], dtype=bool)
    for colour in (LEFT_LEG_RGB, RIGHT_LEG_RGB):
        d = np.abs(view - np.array(colour, dtype=np.int16)).max(axis=-1)
        legs |= d <= COLOUR_TOLERANCE
    rows = np.flatnonzero(legs.sum(axis=1) > 0)
    return 0.0 if len(rows) == 0 else float(rows[-1] - rows[0] + 1) / view.shape[0]


def time_axis_text(rgb: NDArray[np.uint8], tesseract: str, plot: str = "tip x") -> str:
    """The time axis labels under a time series view, as OCR reads them."""
    boxes = layout(rgb.shape[1], rgb.shape[0])
    b = boxes[plot]
    mx0, mx1 = _splits(0, rgb.shape[1], COLUMN_SHARES)[1]
    return read_text(rgb[b.y1 : b.y1 + TIME_AXIS_PX, mx0:mx1], tesseract)


def in_seconds(axis: str) -> bool:
    """Whether OCR'd time axis labels are rerun's durations (``+10s``), not ticks (``#100``).
    A label read on its own may come back with its ``s`` as a ``5`` (``+10s`` as ``+105``): a
    tick label has no ``+``, so that still tells the two apart."""
    seconds = re.findall(r"\+\s?[\dOo]+(?:\.\d+)?\s?[s5]", axis)
    ticks = re.findall(r"#\s?\d{3,}", axis)
    return bool(seconds) and not ticks


def reads_top_bar(text: str) -> bool:
    """Whether OCR'd top bar text is the viewer's top bar: its "Software rasterizer" warning
    (shown under software WebGL) was read, so a missing latency readout means none is shown."""
    return "raster" in text.lower()


def latency_s(text: str) -> float | None:
    """The latency the top bar's text shows (s), or None when it shows none."""
    m = LATENCY_RE.search(text)
    if m is None:
        return math.inf if "latency" in text.lower() else None
    value = float(m.group(1).replace(",", "."))
    return value * {"ms": 1e-3, "s": 1.0, "5": 1.0, "min": 60.0}[m.group(2).lower()]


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


class Lines:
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


def wait_serving(proc: subprocess.Popen[str], lines: Lines) -> dict[str, Any]:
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


def stop(proc: subprocess.Popen[str]) -> None:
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


def _tesseract_or_skip() -> str:
    exe = find_tesseract()
    if exe is not None:
        return exe
    msg = (
        "tesseract not found ($TESSERACT, tesseract): the web dashboard test reads the "
        "viewer's latency and time axes with it; .ci/run installs Debian's tesseract-ocr"
    )
    if os.environ.get("CI"):
        pytest.fail(msg + " (CI is set: this test must run, see .ci/run)")
    pytest.skip(msg)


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


def sim_web_command(duration_s: float, out: Path) -> list[str]:
    """A real-time ``push_forward`` sim with the web dashboard, as a user runs it, for
    ``duration_s`` s of body time, writing to ``out`` (also run by
    ``bench/dashboard_latency.py``)."""
    return [
        sys.executable,
        "-m",
        "robot_runtime",
        "sim",
        "--scenario",
        "push_forward",
        "--realtime",
        "--dashboard",
        "web",
        "--duration",
        f"{duration_s:g}",
        "--out",
        str(out),
        "--no-plots",
    ]


@pytest.mark.slow
def test_web_dashboard_shows_the_robot_and_the_plots(tmp_path: Path) -> None:
    exe = _chromium_or_skip()
    tesseract = _tesseract_or_skip()
    # longer than the scenario's 16 s: the web viewer ends with the run, and must outlive the
    # wait for a rendered screenshot; the run is stopped once the check is done
    cmd = sim_web_command(RUN_S, tmp_path / "out")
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
        lines = Lines(proc)
        serving = wait_serving(proc, lines)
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
                check,
                timeout=RENDER_TIMEOUT_S,
                interval=2.0,
                settle=SETTLE_S,
                shot_timeout=SHOT_TIMEOUT_S,
            )
            # the top bar of the shot that showed data, else of a fresh shot or two (OCR of
            # a UI line misses now and then)
            texts = [read_text(TopBar.crop(last), tesseract)] if ok else []
            while ok and len(texts) < TOP_BAR_TRIES and not reads_top_bar(texts[-1]):
                rgb = decode_png(page.screenshot(SHOT_TIMEOUT_S))
                save_png(rgb, tmp_path / f"top_bar{len(texts):02d}.png")
                texts.append(read_text(TopBar.crop(rgb), tesseract))
            outside = browser.outside_requests()
            answered = [r for r in outside if r.status is not None]
        counts = measure(last)
        report = (
            f"after {waited:.0f} s and {len(shots)} screenshots (in {tmp_path}), "
            f"{time.monotonic() - t0:.0f} s in all: {counts}"
        )
        assert ok, "the dashboard shows no data: " + "; ".join(failures(counts)) + "; " + report
        print("top bar:", texts, "latency (s):", [latency_s(t) for t in texts])
        assert any(reads_top_bar(t) for t in texts), (
            f"OCR did not read the top bar (no 'Software rasterizer'): {texts}"
        )
        height = sagittal_height(last)
        assert height >= MIN_SAGITTAL_HEIGHT, f"sagittal view: legs {height:.0%} of its height"
        axis = time_axis_text(last, tesseract)
        assert in_seconds(axis), f"time axis reads {axis!r}"
        # Nothing outside loopback answered (the viewer asks for web fonts, its analytics and
        # version checks: those requests fail, by design).
        assert not answered, [(r.url, r.status) for r in answered]
        print(report)
        print("requests outside loopback (all failed):", sorted({r.url for r in outside}))
    finally:
        stop(proc)


TopBar = Box("top bar", *TOP_BAR_TEXT)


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


def _text_image(
    text: str,
    width: int = 530,
    height: int = TOP_PX,
    ink: tuple[int, int, int] = (90, 90, 90),
) -> NDArray[np.uint8]:
    from PIL import Image, ImageDraw, ImageFont

    im = Image.new("RGB", (width, height), (255, 255, 255))
    ImageDraw.Draw(im).text((8, 10), text, fill=ink, font=ImageFont.load_default(13))
    return np.asarray(im, dtype=np.uint8)


def test_latency_time_axis_and_sagittal_checks_read_what_they_claim() -> None:
    """The readers of the screenshot checks: the latency text (as OCR gives it), the sagittal
    view's drawn height, and OCR itself on a line like the viewer's top bar."""
    assert latency_s("rerun ~ A Software rasterizer 76.4 s latency < Q Search") == 76.4
    assert latency_s("A Software rasterizer 850 ms latency") == pytest.approx(0.85)
    assert latency_s("A Software rasterizer 1.2 min latency") == pytest.approx(72.0)
    assert latency_s("rerun ~ A Software rasterizer < Q Search commands") is None
    assert latency_s("A Software rasterizer ?? latency") == math.inf  # shown, unreadable
    # the sagittal check: a dot fails, legs across most of the view pass
    rgb = _canvas()
    b = sagittal_box()
    rgb[b.y0 + 100 : b.y0 + 106, b.x0 + 100 : b.x0 + 104] = LEFT_LEG_RGB
    assert sagittal_height(rgb) < MIN_SAGITTAL_HEIGHT
    rgb[b.y0 + 20 : b.y1 - 20, b.x0 + 150 : b.x0 + 153] = RIGHT_LEG_RGB
    assert sagittal_height(rgb) > 0.7
    exe = find_tesseract()
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("tesseract not found under CI (see .ci/run)")
        pytest.skip("tesseract not found")
    text = read_text(_text_image("Software rasterizer    19.6 s latency"), exe)
    assert latency_s(text) == pytest.approx(19.6), text
    assert reads_top_bar(text), text
    text = read_text(_text_image("Software rasterizer"), exe)
    assert latency_s(text) is None and reads_top_bar(text), text
    # the viewer's warning colour (light orange on white: faint once grey)
    bar = _text_image("Software rasterizer", ink=(240, 160, 70)).copy()
    bar[:, 160:] = _text_image("14.2 s latency")[:, : bar.shape[1] - 160]
    bar[:, 150] = 223  # the viewer's rule between the two
    text = read_text(bar, exe)
    assert latency_s(text) == pytest.approx(14.2) and reads_top_bar(text), text
    assert not reads_top_bar(read_text(_text_image("Q Search commands"), exe))
    axis = read_text(_text_image("+0s        +5s        +10s        +15s", 580, 24), exe)
    assert in_seconds(axis), axis
    ticks = read_text(_text_image("#0        #100        #200", 580, 24), exe)
    assert not in_seconds(ticks), ticks
    assert in_seconds("+105 |") and not in_seconds("#100 #105")  # the misread above
    assert in_seconds("#08 +10s") and in_seconds("+0Os") and not in_seconds("#0 #100 ee OS")
