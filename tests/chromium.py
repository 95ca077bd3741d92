"""Headless Chromium for tests: screenshots of a local page, loopback only.

Chromium is driven through the DevTools protocol over ``--remote-debugging-pipe`` (JSON messages
separated by NUL bytes on file descriptors 3 and 4 of the browser), so no extra dependency and no
extra listening port are needed. WebGL is software-rendered (SwiftShader), as in
``docs``/DESIGN: the rerun web viewer renders in a headless container.

Chromium must not touch any network but loopback: background networking, component updates,
sync, safe browsing, metrics and the like are switched off, every host name but ``localhost``
fails to resolve and every non-loopback connection goes to a dead proxy on 127.0.0.1 (loopback
is bypassed by Chromium's default rules). The page's own requests are recorded
(:attr:`Browser.requests`) so a test can check that nothing outside loopback ever answered.

    with Browser(find_chromium() or "chromium") as browser:
        page = browser.open("http://127.0.0.1:9090/")
        png = page.screenshot()
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import io
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from numpy.typing import NDArray
from PIL import Image

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1", "[::1]"})

# Switches that keep Chromium off every network but loopback, and quiet.
NETWORK_FLAGS = (
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
    "--disable-domain-reliability",
    "--disable-client-side-phishing-detection",
    "--disable-breakpad",
    "--disable-crash-reporter",
    "--metrics-recording-only",
    "--no-first-run",
    "--no-default-browser-check",
    "--no-pings",
    "--safebrowsing-disable-auto-update",
    "--password-store=basic",
    "--use-mock-keychain",
    "--disable-features=Translate,OptimizationHints,MediaRouter,DialMediaRouteProvider,"
    "CertificateTransparencyComponentUpdater,AutofillServerCommunication,"
    "InterestFeedContentSuggestions,PrivacySandboxSettings4,NetworkTimeServiceQuerying,"
    "SafeBrowsing,SpareRendererForSitePerProcess",
    # Name resolution: only loopback resolves; any other host name fails at once.
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE localhost, EXCLUDE 127.0.0.1, EXCLUDE [::1]",
    # Connections to non-loopback addresses (IP literals too) go to a closed port on loopback.
    "--proxy-server=http://127.0.0.1:9",
)
RENDER_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-dev-shm-usage",
    "--hide-scrollbars",
    "--mute-audio",
)


def _high_pipe() -> tuple[int, int]:
    """A pipe whose ends are above fd 9, so the shell can move them onto fds 3 and 4."""
    ends = []
    for fd in os.pipe():
        ends.append(fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10))
        os.close(fd)
    return ends[0], ends[1]


def find_chromium() -> str | None:
    """The Chromium executable: ``$CHROMIUM`` if set, else the first of CANDIDATES on PATH."""
    env = os.environ.get("CHROMIUM")
    if env:
        return env if Path(env).exists() else shutil.which(env)
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class DevToolsError(RuntimeError):
    pass


@dataclass
class Request:
    url: str
    loopback: bool
    status: int | None = None  # the HTTP status if an answer came
    error: str | None = None  # the network error if it failed


@dataclass
class _Pending:
    done: threading.Event = field(default_factory=threading.Event)
    reply: dict[str, Any] | None = None


class Browser:
    """One headless Chromium process (its own process group) and its DevTools pipe."""

    def __init__(
        self,
        executable: str,
        *,
        width: int = 1600,
        height: int = 1000,
        extra_flags: tuple[str, ...] = (),
    ) -> None:
        self.executable = executable
        self.width, self.height = width, height
        self.extra_flags = extra_flags
        self.requests: dict[str, Request] = {}
        self.stderr_path: Path | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._profile: tempfile.TemporaryDirectory[str] | None = None
        self._to_browser = -1
        self._from_browser = -1
        self._next_id = 0
        self._pending: dict[int, _Pending] = {}
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None
        self._closed = threading.Event()

    # -- process -------------------------------------------------------------------------------

    def __enter__(self) -> Browser:
        self.start()
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def start(self) -> None:
        self._profile = tempfile.TemporaryDirectory(prefix="chromium-profile-")
        self.stderr_path = Path(self._profile.name) / "stderr.log"
        cmd_r, cmd_w = _high_pipe()  # we write commands, Chromium reads them on fd 3
        out_r, out_w = _high_pipe()  # Chromium writes replies on fd 4, we read them
        flags = [
            *RENDER_FLAGS,
            *NETWORK_FLAGS,
            *self.extra_flags,
            f"--window-size={self.width},{self.height}",
            f"--user-data-dir={self._profile.name}",
            "--remote-debugging-pipe",
            "about:blank",
        ]
        # The pipe must be on fds 3 and 4 exactly: bash moves them there (dash only knows fds up
        # to 9), then execs Chromium.
        script = f'exec 3<&{cmd_r} 4>&{out_w} {cmd_r}<&- {out_w}>&-; exec "$0" "$@"'
        bash = shutil.which("bash") or "/bin/bash"
        with open(self.stderr_path, "wb") as err:
            self._proc = subprocess.Popen(
                [bash, "-c", script, self.executable, *flags],
                stdin=subprocess.DEVNULL,
                stdout=err,
                stderr=err,
                pass_fds=(cmd_r, out_w),
                start_new_session=True,
            )
        os.close(cmd_r)
        os.close(out_w)
        self._to_browser, self._from_browser = cmd_w, out_r
        self._reader = threading.Thread(target=self._read_loop, name="devtools", daemon=True)
        self._reader.start()
        self.call("Target.setDiscoverTargets", {"discover": False}, timeout=30.0)

    def close(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            try:
                self.call("Browser.close", timeout=5.0)
                proc.wait(timeout=5.0)
            except (DevToolsError, TimeoutError, OSError, subprocess.TimeoutExpired):
                pass
        if proc is not None:
            # Chromium's renderer, GPU and utility processes share its process group.
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, 9)
            proc.wait(timeout=10.0)
        self._closed.set()
        for fd in (self._to_browser, self._from_browser):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._to_browser = self._from_browser = -1
        if self._reader is not None:
            self._reader.join(timeout=5.0)
        if self._profile is not None:
            self._profile.cleanup()
            self._profile = None

    def stderr_tail(self, lines: int = 20) -> str:
        if self.stderr_path is None or not self.stderr_path.exists():
            return ""
        return "\n".join(self.stderr_path.read_text(errors="replace").splitlines()[-lines:])

    # -- protocol ------------------------------------------------------------------------------

    def call(
        self,
        method: str,
        params: dict[str, Any] | None = None,
        *,
        session: str | None = None,
        timeout: float = 30.0,
    ) -> dict[str, Any]:
        """Send one DevTools command and wait for its result."""
        with self._lock:
            self._next_id += 1
            mid = self._next_id
            pending = self._pending[mid] = _Pending()
        msg: dict[str, Any] = {"id": mid, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        data = json.dumps(msg).encode() + b"\0"
        try:
            while data:
                data = data[os.write(self._to_browser, data) :]
        except OSError as exc:
            raise DevToolsError(
                f"{method}: Chromium is gone ({exc}); {self.stderr_tail()}"
            ) from exc
        if not pending.done.wait(timeout):
            with self._lock:
                self._pending.pop(mid, None)
            raise TimeoutError(f"DevTools {method}: no answer in {timeout:.0f} s")
        reply = pending.reply
        if reply is None:
            raise DevToolsError(f"{method}: Chromium closed the pipe; {self.stderr_tail()}")
        if "error" in reply:
            raise DevToolsError(f"{method}: {reply['error']}")
        result: dict[str, Any] = reply.get("result", {})
        return result

    def _read_loop(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._from_browser, 1 << 20)
            except OSError:
                chunk = b""
            if not chunk:
                break
            buf += chunk
            *messages, buf = buf.split(b"\0")
            for raw in messages:
                if raw:
                    self._dispatch(json.loads(raw))
        with self._lock:  # wake every waiter: the browser is gone
            for pending in self._pending.values():
                pending.done.set()
            self._pending.clear()

    def _dispatch(self, msg: dict[str, Any]) -> None:
        if "id" in msg:
            with self._lock:
                pending = self._pending.pop(msg["id"], None)
            if pending is not None:
                pending.reply = msg
                pending.done.set()
            return
        method, params = msg.get("method"), msg.get("params", {})
        if method == "Network.requestWillBeSent":
            url = params["request"]["url"]
            if url.startswith("data:"):
                return
            host = urlsplit(url).hostname or ""
            loopback = url.startswith(("data:", "blob:", "about:")) or host in LOOPBACK_HOSTS
            self.requests[params["requestId"]] = Request(url, loopback)
        elif method == "Network.responseReceived":
            req = self.requests.get(params["requestId"])
            if req is not None:
                req.status = int(params["response"]["status"])
        elif method == "Network.loadingFailed":
            req = self.requests.get(params["requestId"])
            if req is not None:
                req.error = str(params.get("errorText", "failed"))

    # -- pages ---------------------------------------------------------------------------------

    def open(self, url: str) -> Page:
        """A new tab of the browser's window size, recording its requests, navigated to url."""
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})[
            "sessionId"
        ]
        page = Page(self, session)
        self.call("Network.enable", session=session)
        self.call("Page.enable", session=session)
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False},
            session=session,
        )
        self.call("Page.navigate", {"url": url}, session=session)
        return page

    def outside_requests(self) -> list[Request]:
        """The page's requests to anything but loopback (they are expected to fail)."""
        return [r for r in self.requests.values() if not r.loopback]


class Page:
    def __init__(self, browser: Browser, session: str) -> None:
        self.browser = browser
        self.session = session

    def evaluate(self, expression: str) -> Any:
        result = self.browser.call(
            "Runtime.evaluate",
            {"expression": expression, "returnByValue": True},
            session=self.session,
        )
        return result.get("result", {}).get("value")

    def screenshot(self, timeout: float = 60.0) -> bytes:
        """A PNG of the viewport; ``timeout`` (s): the page may not draw a frame that long (a
        software-rendered WebGL page busy on its main thread)."""
        data = self.browser.call(
            "Page.captureScreenshot", {"format": "png"}, session=self.session, timeout=timeout
        )["data"]
        return base64.b64decode(data)

    def wait_for(
        self,
        check: Callable[[NDArray[np.uint8]], bool],
        *,
        timeout: float,
        interval: float = 2.0,
        settle: float = 0.0,
        shot_timeout: float = 60.0,
    ) -> tuple[bool, NDArray[np.uint8], float]:
        """Screenshot every ``interval`` s until ``check(rgb)`` holds, no longer than ``timeout``.

        ``settle`` is the minimum wait before the first check. Returns (ok, the last screenshot as
        an H x W x 3 array, seconds waited)."""
        t0 = time.monotonic()
        if settle > 0:
            time.sleep(settle)
        while True:
            rgb = decode_png(self.screenshot(shot_timeout))
            waited = time.monotonic() - t0
            if check(rgb):
                return True, rgb, waited
            if waited + interval > timeout:
                return False, rgb, waited
            time.sleep(interval)


def decode_png(png: bytes) -> NDArray[np.uint8]:
    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def save_png(rgb: NDArray[np.uint8], path: Path) -> None:
    Image.fromarray(rgb).save(path)


# -- reading text off a screenshot ------------------------------------------------------------


def find_tesseract() -> str | None:
    """The Tesseract OCR executable (Debian's ``tesseract-ocr``): ``$TESSERACT`` or on PATH."""
    env = os.environ.get("TESSERACT")
    if env:
        return env if Path(env).exists() else shutil.which(env)
    return shutil.which("tesseract")


#: How much darker than its background a pixel must be to count as text (grey levels 0-255).
INK_CONTRAST = 40
#: Blank columns (px of the screenshot) that part two pieces of UI text read separately.
PIECE_GAP_PX = 12
#: White margin around each piece given to Tesseract (px of the screenshot).
PIECE_MARGIN_PX = 4


def read_text(rgb: NDArray[np.uint8], executable: str, *, scale: int = 4) -> str:
    """The text of one line of UI in ``rgb`` (a crop of a screenshot), by Tesseract.

    The crop is made black wherever it is darker than its background (its median grey) by
    more than ``INK_CONTRAST`` levels and white elsewhere (the viewer's warnings are light
    orange: too faint in grey for Tesseract); then each piece of text (ink parted from the
    next by ``PIECE_GAP_PX`` blank columns: the viewer's menu, its warning, its latency
    readout) is read on its own, enlarged ``scale`` times (the text is 11-13 px high), and the
    pieces are joined by a space.  Read as one line, a piece's first digit was doubled
    ("14.2 s latency" read as 114.2 after the warning)."""
    grey_px = np.asarray(Image.fromarray(rgb).convert("L"), dtype=np.int16)
    ink = grey_px < int(np.median(grey_px)) - INK_CONTRAST
    cols = np.flatnonzero(ink.any(axis=0))
    pieces: list[tuple[int, int]] = []
    for c in cols:
        if pieces and c - pieces[-1][1] <= PIECE_GAP_PX:
            pieces[-1] = (pieces[-1][0], int(c))
        else:
            pieces.append((int(c), int(c)))
    words = []
    for a, b in pieces:
        piece = ink[:, a : b + 1]
        h, w = piece.shape
        canvas = np.full((h + 2 * PIECE_MARGIN_PX, w + 2 * PIECE_MARGIN_PX), 255, np.uint8)
        canvas[PIECE_MARGIN_PX : PIECE_MARGIN_PX + h, PIECE_MARGIN_PX : PIECE_MARGIN_PX + w] = (
            np.where(piece, 0, 255)
        )
        with Image.fromarray(canvas) as im:
            big = im.resize((im.width * scale, im.height * scale), Image.Resampling.LANCZOS)
            buf = io.BytesIO()
            big.save(buf, format="PNG")
        done = subprocess.run(
            [executable, "stdin", "stdout", "--psm", "7"],
            input=buf.getvalue(),
            capture_output=True,
            timeout=60,
            check=False,
        )
        word = done.stdout.decode(errors="replace").strip()
        if word:
            words.append(word)
    return " ".join(words)
