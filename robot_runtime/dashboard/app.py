"""The dashboard process: the brain's TELEMETRY from zenoh into a rerun recording.

A zenoh client of the body's endpoint (the body routes the brain's telemetry to it), through
:class:`robot_runtime.transport.link.Link`.  Zenoh's callback only appends the payload to a
:class:`~robot_runtime.transport.link.FifoBox` (every row, never blocking); this process's
own loop drains it, decodes, checks the column CRC, counts and drops what is malformed, and
logs the rows in batches (:class:`robot_runtime.dashboard.logger.TelemetryLogger`).

Where the recording goes (one of):

- ``save``: an ``.rrd`` file, flushed and closed on exit (SIGINT, SIGTERM, ``duration_s``,
  ``exit_after_idle_s``);
- ``web``: a ``rerun --serve-web`` child bound to ``bind`` (127.0.0.1 unless told) hosts the
  gRPC server and the web viewer; one JSON line on stdout says where
  (``{"event": "serving", "web_url": ..., "grpc_url": ...}``); the child ends with us.  It
  serves a page opened late newest data first (``--newest-first``), then the history: a page
  that loads in 15 s under software rendering otherwise starts 8-11 s behind the run and
  drains that backlog for most of a minute (``bench/dashboard_latency.py``);
- ``viewer``: a native ``rerun`` viewer child, its gRPC server bound to ``bind``; it stays open
  after we end.

Both children get a memory limit (``memory_limit``: rerun's syntax, e.g. ``"25%"`` of the
machine or ``"2GB"``); the viewer drops the oldest data past it.

The dashboard announces its presence (``P/presence/dashboard``) and publishes its HEALTH on
``P/health/dashboard`` twice a second: ``rx_ok`` rows logged, ``rx_bad`` malformed,
``rx_stale`` rows lost in the queue.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from robot_runtime.dashboard import (
    DEFAULT_GRPC_PORT,
    DEFAULT_MEMORY_LIMIT,
    DEFAULT_VISUAL_HZ,
    DEFAULT_WEB_PORT,
    LIVE_BATCH_S,
    LIVE_PLOT_HZ,
    LIVE_PLOT_WINDOW_S,
    LIVE_VISUAL_HZ,
)
from robot_runtime.dashboard.logger import TelemetryLogger, default_blueprint, sagittal_layout
from robot_runtime.dashboard.scene import SceneGeometry
from robot_runtime.description import load_description
from robot_runtime.errors import ConfigError, LinkError, MessageError, RobotRuntimeError
from robot_runtime.loop import trace_columns
from robot_runtime.transport import messages
from robot_runtime.transport.keys import Keys
from robot_runtime.transport.link import (
    DEFAULT_ENDPOINT,
    HEALTH,
    FifoBox,
    Link,
    LinkSettings,
    resolved_endpoints,
)

#: Application id of the recordings (groups them in the viewer).
APPLICATION_ID = "robot_runtime_dashboard"
#: Rows the queue between zenoh and the logger holds before the oldest is dropped.
QUEUE_ROWS = 65536
#: How long rows gather before they are logged together in a recording (s).
SAVE_BATCH_S = 0.05
#: How often the dashboard publishes its HEALTH (s).
HEALTH_PERIOD_S = 0.5
#: How long a viewer child may take to listen on its gRPC port (s).
VIEWER_START_TIMEOUT_S = 20.0
MODES = ("web", "viewer", "save")


class DashboardError(RobotRuntimeError):
    """The viewer could not be started (its port in use, rerun missing)."""


@dataclass(frozen=True, slots=True)
class DashboardOptions:
    """What the dashboard does (see ``docs/dashboard.md``).

    Attributes:
        robot: robot description name or path (joint names, geometry).
        connect: the body's zenoh endpoint, or ``None``: the ``zenoh_config`` file's, else
            ``DEFAULT_ENDPOINT`` (command line > file > defaults).
        prefix: the robot's key prefix (``None``: ``robots/<robot>``).
        zenoh_config: a zenoh JSON5 file (TLS, access control), or ``None``.
        mode: ``"web"``, ``"viewer"`` or ``"save"``.
        save_path: the ``.rrd`` file of ``"save"``.
        bind: the address the viewer's servers listen on.
        web_port: HTTP port of the web viewer (0: a free one).
        grpc_port: port of the viewer's gRPC server (0: a free one).
        memory_limit: memory limit of the served or spawned viewer (e.g. ``"25%"``).
        visual_hz: rate of the 3D and 2D entities (Hz of body time; 0: every row), or
            ``None``: ``DEFAULT_VISUAL_HZ`` in a recording, ``LIVE_VISUAL_HZ`` live.
        plot_hz: rate of the time series (Hz of body time; 0: every row), or ``None``: every
            row in a recording, ``LIVE_PLOT_HZ`` live (a viewer without a GPU keeps up).
        duration_s: stop after this long (s, wall clock), or ``None``.
        exit_after_idle_s: stop when no telemetry came for this long (s), or ``None``.
        status_every_s: period of the status line on stderr (s).
        batch_s: how long rows gather before they are logged together (s), or ``None``:
            ``SAVE_BATCH_S`` in a recording, ``LIVE_BATCH_S`` live (fewer, larger chunks: a
            viewer without a GPU ingests a few chunks per frame).
    """

    robot: str = "small14"
    connect: str | None = None
    prefix: str | None = None
    zenoh_config: Path | None = None
    mode: str = "save"
    save_path: Path | None = None
    bind: str = "127.0.0.1"
    web_port: int = DEFAULT_WEB_PORT
    grpc_port: int = DEFAULT_GRPC_PORT
    memory_limit: str = DEFAULT_MEMORY_LIMIT
    visual_hz: float | None = None
    plot_hz: float | None = None
    duration_s: float | None = None
    exit_after_idle_s: float | None = None
    status_every_s: float = 3.0
    batch_s: float | None = None

    def rates_hz(self) -> tuple[float, float]:
        """(visual, plot) rates in Hz of body time, 0 for every row: the options', else the
        mode's defaults (a recording: every plot row; a live viewer: what it keeps up with)."""
        live = self.mode != "save"
        visual = self.visual_hz
        if visual is None:
            visual = LIVE_VISUAL_HZ if live else DEFAULT_VISUAL_HZ
        plot = self.plot_hz
        if plot is None:
            plot = LIVE_PLOT_HZ if live else 0.0
        return visual, plot

    def link_settings(self) -> LinkSettings:
        """The dashboard's link: ``connect`` > the zenoh file's endpoints > the default."""
        return LinkSettings(
            connect=(self.connect,) if self.connect else (),
            config_file=self.zenoh_config,
            default_connect=(DEFAULT_ENDPOINT,),
        )

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError("<command line>", "mode", self.mode, f"one of {', '.join(MODES)}")
        if self.mode == "save" and self.save_path is None:
            raise ConfigError("<command line>", "save", None, "--save needs a file name")
        for key, hz in (("visual-hz", self.visual_hz), ("plot-hz", self.plot_hz)):
            if hz is not None and not (math.isfinite(hz) and hz >= 0.0):
                raise ConfigError("<command line>", key, hz, "must be >= 0 (Hz)")
        for name in ("duration_s", "exit_after_idle_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0.0):
                raise ConfigError("<command line>", name, v, "must be a positive number of s")


@dataclass(slots=True)
class DashboardStats:
    """Counters of a dashboard run.

    Attributes:
        rows: telemetry rows logged.
        malformed: telemetry messages dropped: undecodable, another column layout (CRC), or
            a value count other than the columns'.
        queue_dropped: rows lost because the queue was full (the logger fell behind).
        health: HEALTH messages logged; ``health_bad`` those dropped as malformed.
        visual_rows: rows whose 3D/2D entities were logged; ``steps`` step decisions.
        stop_reason: why it ended.
        web_url, grpc_url: where the viewer is, if served.
    """

    rows: int = 0
    malformed: int = 0
    queue_dropped: int = 0
    health: int = 0
    health_bad: int = 0
    visual_rows: int = 0
    steps: int = 0
    stop_reason: str = ""
    web_url: str | None = None
    grpc_url: str | None = None
    malformed_reasons: dict[str, int] = field(default_factory=dict)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (it may be taken before it is used)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def rerun_command() -> list[str]:
    """The rerun executable itself (not the Python wrapper, whose child would outlive a
    signal to it): ``RERUN_CLI_PATH``, the binary of the ``rerun_cli`` package, ``rerun`` on
    the PATH, else ``python -m rerun``."""
    import importlib.util
    import os
    import shutil

    if os.environ.get("RERUN_CLI_PATH"):
        return [os.environ["RERUN_CLI_PATH"]]
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        exe = Path(spec.origin).parent / (
            "rerun.exe" if sys.platform.startswith("win") else "rerun"
        )
        if exe.is_file():
            return [str(exe)]
    found = shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun"]


def _host(addr: str) -> str:
    return f"[{addr}]" if ":" in addr and not addr.startswith("[") else addr


def _wait_listening(host: str, port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    target = "127.0.0.1" if host in ("0.0.0.0", "") else ("::1" if host == "::" else host)
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DashboardError(
                f"the rerun viewer exited with status {proc.returncode} before listening on "
                f"{host}:{port} (port in use?)"
            )
        try:
            with socket.create_connection((target, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise DashboardError(f"the rerun viewer did not listen on {host}:{port} in {timeout_s:.0f} s")


def viewer_command(options: DashboardOptions, grpc_port: int, web_port: int) -> list[str]:
    """The ``rerun`` child's command line: the web server (mode ``web``: its gRPC server on
    ``grpc_port``, the page on ``web_port``, a page that connects late served newest data
    first) or the native viewer (``viewer``)."""
    o = options
    cmd = [*rerun_command(), "--bind", o.bind, "--port", str(grpc_port)]
    if o.mode == "web":
        return [
            *cmd,
            "--serve-web",
            "--web-viewer-port",
            str(web_port),
            "--server-memory-limit",
            o.memory_limit,
            "--newest-first",
        ]
    return [*cmd, "--memory-limit", o.memory_limit, "--expect-data-soon"]


class _Viewer:
    """Where the recording goes; owns the rerun child process, if any."""

    def __init__(
        self, options: DashboardOptions, rec: rr.RecordingStream, blueprint: rrb.Blueprint
    ) -> None:
        self.proc: subprocess.Popen[bytes] | None = None
        self.web_url: str | None = None
        self.grpc_url: str | None = None
        o = options
        if o.mode == "save":
            assert o.save_path is not None
            o.save_path.parent.mkdir(parents=True, exist_ok=True)
            rec.set_sinks(rr.FileSink(str(o.save_path)), default_blueprint=blueprint)
            return
        grpc_port = o.grpc_port or free_port(o.bind)
        web_port = (o.web_port or free_port(o.bind)) if o.mode == "web" else 0
        cmd = viewer_command(o, grpc_port, web_port)
        try:
            self.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL if o.mode == "web" else None,
                # the native viewer outlives the dashboard; the web server ends with it
                start_new_session=o.mode == "viewer",
            )
        except OSError as exc:
            raise DashboardError(f"cannot start the rerun viewer: {exc}") from None
        try:
            _wait_listening(o.bind, grpc_port, self.proc, VIEWER_START_TIMEOUT_S)
        except DashboardError:
            self.close()
            raise
        self.grpc_url = f"rerun+http://{_host(o.bind)}:{grpc_port}/proxy"
        rec.set_sinks(rr.GrpcSink(self.grpc_url), default_blueprint=blueprint)
        if o.mode == "web":
            q = urllib.parse.quote(self.grpc_url, safe="")
            self.web_url = f"http://{_host(o.bind)}:{web_port}/?url={q}"

    def close(self) -> None:
        """End the web server child (by pid); leave a native viewer open."""
        proc = self.proc
        self.proc = None
        if proc is None or proc.poll() is not None:
            return
        if self.web_url is None and self.grpc_url is not None:
            return  # native viewer: the operator closes it
        proc.terminate()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)


def _open_link(
    o: DashboardOptions, keys: Keys, stop: threading.Event, status: Any, t_start: float
) -> Link | None:
    """A session with the body, retried every second (the body may start later) until
    ``stop``, ``duration_s`` or ``exit_after_idle_s``."""
    settings = o.link_settings()
    where = ", ".join(resolved_endpoints(settings)[1])
    limits = [v for v in (o.duration_s, o.exit_after_idle_s) if v is not None]
    while not stop.is_set():
        if limits and time.monotonic() - t_start >= min(limits):
            return None
        try:
            return Link(settings, keys, "dashboard")
        except LinkError as exc:
            status(f"waiting for the body at {where} ({exc})")
            stop.wait(1.0)
    return None


def run(
    options: DashboardOptions,
    out: TextIO | None = None,
    err: TextIO | None = None,
    stop: threading.Event | None = None,
) -> DashboardStats:
    """Run the dashboard until ``stop`` is set, SIGINT/SIGTERM (when called from the main
    thread), ``duration_s`` or ``exit_after_idle_s``.

    Args:
        options: what to do.
        out: where the JSON event lines go (default stdout).
        err: where the status lines go (default stderr).
        stop: set it to end the run from another thread.

    Raises:
        ConfigError: an unknown robot, a bad prefix, endpoint or zenoh file.
        DashboardError: the viewer could not be started.
    """
    out = out or sys.stdout
    err = err or sys.stderr
    stop = stop or threading.Event()
    o = options
    description = load_description(o.robot)
    keys = Keys.for_robot(description.name, o.prefix)
    columns = trace_columns(description.joint_names)
    crc = messages.columns_crc(columns)
    stats = DashboardStats()
    t_start = time.monotonic()
    last_rx = t_start
    # a bad zenoh file or endpoint is bad input, found before the viewer starts
    where = ", ".join(resolved_endpoints(o.link_settings())[1])

    def status(text: str) -> None:
        print(f"dashboard: {text}", file=err, flush=True)

    def event(**fields: object) -> None:
        print(json.dumps(fields), file=out, flush=True)

    installed: list[tuple[signal.Signals, Any]] = []
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            installed.append((sig, signal.signal(sig, lambda *_: stop.set())))

    # live: the SDK's batcher closes chunks as seldom as the rows are gathered (fewer chunks
    # for a viewer that ingests a few per frame); a recording keeps rerun's default
    batcher = rr.ChunkBatcherConfig(flush_tick=LIVE_BATCH_S) if o.mode != "save" else None
    rec = rr.RecordingStream(APPLICATION_ID, batcher_config=batcher)
    viewer: _Viewer | None = None
    link: Link | None = None
    try:
        layout = sagittal_layout(SceneGeometry(description).sagittal_bounds())
        window = None if o.mode == "save" else LIVE_PLOT_WINDOW_S
        viewer = _Viewer(o, rec, default_blueprint(layout, window))
        stats.web_url, stats.grpc_url = viewer.web_url, viewer.grpc_url
        if o.mode == "web":
            event(event="serving", web_url=viewer.web_url, grpc_url=viewer.grpc_url)
            status(f"web viewer at {viewer.web_url}")
        elif o.mode == "viewer":
            event(event="viewer", grpc_url=viewer.grpc_url)
        visual_hz, plot_hz = o.rates_hz()
        batch_s = (
            o.batch_s
            if o.batch_s is not None
            else LIVE_BATCH_S
            if o.mode != "save"
            else SAVE_BATCH_S
        )
        logger = TelemetryLogger(
            columns,
            description,
            rec,
            visual_hz=visual_hz,
            plot_hz=plot_hz,
            live=o.mode != "save",
        )
        box = FifoBox(QUEUE_ROWS)
        hbox = FifoBox(256)
        link = _open_link(o, keys, stop, status, t_start)
        if link is None:
            stats.stop_reason = f"no body answered at {where}"
            return stats
        link.subscribe(keys.telemetry, box)
        link.subscribe(keys.health_all, hbox)
        link.announce("dashboard")
        health_pub = link.publisher(keys.health("dashboard"), HEALTH)
        health_seq = 0
        roles_seen: set[str] = set()
        next_status = t_start + min(1.0, o.status_every_s)
        next_health = t_start
        status(f"waiting for telemetry on {keys.telemetry} at {where}...")

        def publish_health(now: float) -> None:
            nonlocal health_seq
            health_seq += 1
            values = {
                "uptime_s": now - t_start,
                "cycles": float(stats.rows),
                "rx_ok": float(stats.rows),
                "rx_bad": float(stats.malformed),
                "rx_stale": float(box.dropped),
            }
            # best effort: a closing session may refuse it
            with contextlib.suppress(Exception):
                health_pub.put(
                    messages.encode_health("dashboard", "active", values, health_seq, now)
                )

        def drain() -> None:
            nonlocal last_rx
            items = box.drain()
            rows: list[np.ndarray[Any, np.dtype[np.float64]]] = []
            for payload, _arrived in items:
                try:
                    _h, _crc, values = messages.decode_telemetry(payload, crc)
                    if len(values) != len(columns):
                        raise MessageError(
                            f"telemetry of {len(values)} values, {len(columns)} columns"
                        )
                except MessageError as exc:
                    stats.malformed += 1
                    reason = str(exc).split(" 0x")[0][:60]
                    stats.malformed_reasons[reason] = stats.malformed_reasons.get(reason, 0) + 1
                    continue
                rows.append(values)
            if rows:
                logger.log_rows(np.stack(rows))
                stats.rows = logger.rows
                last_rx = time.monotonic()
            for payload, _arrived in hbox.drain():
                try:
                    _h, role, _mode, health = messages.decode_health(payload)
                except MessageError:
                    stats.health_bad += 1
                    continue
                if role == "dashboard":
                    continue
                stats.health += 1
                path = f"series/health/{role}"
                if role not in roles_seen:
                    roles_seen.add(role)
                    rec.log(path, rr.SeriesLines(names=list(messages.HEALTH_FIELDS)), static=True)
                # at the newest row's time (the body's uptime is another clock)
                rec.send_columns(
                    path,
                    indexes=[
                        rr.TimeColumn("tick", sequence=[max(logger.rows - 1, 0)]),
                        rr.TimeColumn("t", duration=[logger.last_t]),
                    ],
                    columns=rr.Scalars.columns(
                        scalars=np.array([[float(health[f]) for f in messages.HEALTH_FIELDS]])
                    ),
                )
            stats.queue_dropped = box.dropped

        while not stop.is_set():
            drain()
            now = time.monotonic()
            if now >= next_health:
                publish_health(now)
                next_health = now + HEALTH_PERIOD_S
            if o.duration_s is not None and now - t_start >= o.duration_s:
                stats.stop_reason = f"duration {o.duration_s:g} s"
                break
            if o.exit_after_idle_s is not None and now - last_rx >= o.exit_after_idle_s:
                stats.stop_reason = f"no telemetry for {o.exit_after_idle_s:g} s"
                break
            if now >= next_status:
                next_status = now + o.status_every_s
                if stats.rows == 0:
                    status(
                        f"waiting for telemetry on {keys.telemetry} at {where}... "
                        f"({stats.malformed} malformed)"
                    )
                else:
                    status(
                        f"{stats.rows} rows, {stats.malformed} malformed, "
                        f"{stats.queue_dropped} dropped; last {now - last_rx:.1f} s ago"
                    )
            stop.wait(batch_s)
        else:
            stats.stop_reason = stats.stop_reason or "signal"
        drain()  # what came before the stop
        publish_health(time.monotonic())
        stats.visual_rows, stats.steps = logger.visual_rows, logger.steps
        return stats
    finally:
        if link is not None:
            link.close()
        try:
            rec.flush(timeout_sec=10.0)
            rec.disconnect()
        except Exception as exc:  # the viewer went away: nothing left to flush to
            status(f"could not flush the recording: {exc}")
        if viewer is not None:
            viewer.close()
        for sig, old in installed:
            signal.signal(sig, old)
        status(
            f"stopped ({stats.stop_reason or 'error'}): {stats.rows} rows logged, "
            f"{stats.malformed} malformed, {stats.queue_dropped} dropped"
            + (f", saved {o.save_path}" if o.mode == "save" else "")
        )
        event(
            event="stopped",
            reason=stats.stop_reason,
            rows=stats.rows,
            malformed=stats.malformed,
            queue_dropped=stats.queue_dropped,
            visual_rows=stats.visual_rows,
            steps=stats.steps,
        )
