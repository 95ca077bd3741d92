"""The dashboard: scene geometry, the rerun logger (rows counted back through rerun's own
reader), the dashboard process against a fake publisher, and ``sim --dashboard FILE.rrd``'s
composition (robot_runtime.dashboard.attach) on a real 30 s sim run."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from robot_runtime.dashboard import scene  # noqa: E402
from robot_runtime.dashboard.logger import (  # noqa: E402
    SKELETON,
    STEP_EVENTS,
    TelemetryLogger,
    default_blueprint,
)
from robot_runtime.description import load_description  # noqa: E402
from robot_runtime.errors import ConfigError as ConfigErrorT  # noqa: E402
from robot_runtime.loop import trace_columns  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DESC = load_description("small14")
COLUMNS = trace_columns(DESC.joint_names)
SIM_S = 30.0


def _rows_by_entity(path: Path) -> tuple[dict[str, int], dict[str, int], dict[str, Any]]:
    """Rows per entity on the ``tick`` timeline, distinct ticks per entity, and one sample
    record batch per entity, read back with rerun's own reader."""
    store = RrdReader(path).stream().collect()
    rows: dict[str, int] = defaultdict(int)
    ticks: dict[str, set[int]] = defaultdict(set)
    sample: dict[str, Any] = {}
    for ch in store.stream():
        if ch.is_static or "tick" not in ch.timeline_names:
            continue
        rb = ch.to_record_batch()
        rows[ch.entity_path] += ch.num_rows
        ticks[ch.entity_path].update(rb.column("tick").to_pylist())
        sample.setdefault(ch.entity_path, rb)
    return dict(rows), {k: len(v) for k, v in ticks.items()}, sample


def _verify(path: Path) -> None:
    from robot_runtime.dashboard.app import rerun_command

    cmd = [*rerun_command(), "rrd", "verify", str(path)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def _synthetic_rows(n: int, dt: float) -> np.ndarray:
    """Rows of a robot standing in its initial pose, the tip moving, a step every second."""
    from robot_runtime.control.paper import PaperController
    from robot_runtime.control.params import load_params
    from robot_runtime.control.whole_body import initial_pose
    from robot_runtime.model.sagittal import SagittalModel

    ctrl = PaperController(SagittalModel.from_description(DESC), load_params("small14"))
    (hx, hz), q0 = initial_pose(DESC, ctrl)
    c = {name: i for i, name in enumerate(COLUMNS)}
    rows = np.full((n, len(COLUMNS)), math.nan)
    for k in range(n):
        t = k * dt
        r = rows[k]
        r[c["t"]] = t
        r[c["step_count"]] = math.floor(t)
        r[c["support_leg"]] = -1.0
        r[c["rs_x"]], r[c["rs_z"]] = hx, hz + DESC.shoulder_from_hip_m
        r[c["re_x"]], r[c["re_z"]] = hx + 0.1 + 0.01 * t, hz + 0.05
        r[c["red_x"]] = hx + 0.1
        r[c["zmp_static_x"]] = hx + 0.005
        r[c["region_lo_x"]], r[c["region_hi_x"]] = hx - 0.05, hx + 0.05
        r[c["f_x"]], r[c["f_z"]] = 1.0, 0.0
        r[c["w_norm"]] = 0.8
        for kind, value in (("temp", 30.0), ("load", 0.1), ("volt", 11.1)):
            for j in DESC.joint_names:
                r[c[f"{kind}_{j}"]] = value
        for i, j in enumerate(DESC.joint_names):
            r[c[f"q_meas_{j}"]] = q0[i]
    return rows


# ----------------------------------------------------------------------------------- scene


def test_skeleton_stands_on_its_soles() -> None:
    from robot_runtime.control.paper import PaperController
    from robot_runtime.control.params import load_params
    from robot_runtime.control.whole_body import initial_pose
    from robot_runtime.model.sagittal import SagittalModel

    ctrl = PaperController(SagittalModel.from_description(DESC), load_params("small14"))
    (hx, hz), q0 = initial_pose(DESC, ctrl)
    geo = scene.SceneGeometry(DESC)
    sk = geo.skeleton(hx, hz, q0)
    # ankles at the hips' lateral offsets, at ankle height; soles flat on the ground
    assert sk.ankles[0, 1] == pytest.approx(DESC.hip_half_width_m, abs=1e-6)
    assert sk.ankles[1, 1] == pytest.approx(-DESC.hip_half_width_m, abs=1e-6)
    assert sk.ankles[:, 2] == pytest.approx([DESC.foot.ankle_height_m] * 2, abs=2e-3)
    for sole in sk.soles:
        assert np.allclose(sole[:, 2], 0.0, atol=2e-3)
    # hands at the shoulders' offsets, the bar between them
    assert len(sk.strips) == len(geo.strip_names)
    bar = sk.strips[geo.strip_names.index("bar")]
    assert bar[:, 1] == pytest.approx([DESC.shoulder_half_width_m, -DESC.shoulder_half_width_m])
    # support polygon of both soles: their hull, closed, the area of the two soles and between
    # (the same pitch on both legs: soles side by side)
    q = q0.copy()
    for il, ir in zip(*geo.leg_index, strict=True):
        if il >= 0 and ir >= 0:
            q[ir] = -q[il] if DESC.joints[il].role.endswith("roll") else q[il]
    q[[i for i in geo.leg_index[0] + geo.leg_index[1] if DESC.joints[i].role.endswith("roll")]] = 0
    sk = geo.skeleton(hx, hz, q)
    poly = scene.support_polygon(sk.soles)
    assert np.allclose(poly[0], poly[-1]) and np.allclose(poly[:, 2], 0.0)
    x, y = poly[:-1, 0], poly[:-1, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
    span = 2 * DESC.hip_half_width_m + DESC.foot.width_m
    assert area == pytest.approx(DESC.foot.length_m * span, rel=0.05)
    assert scene.contact_soles(2.0, math.nan) == (False, True)
    assert scene.contact_soles(math.nan, 0.0) == (True, False)
    assert scene.contact_soles(math.nan, -1.0) == (True, True)
    assert len(scene.support_polygon(())) == 0


# ---------------------------------------------------------------------------------- logger


def test_logger_logs_every_row_decimates_visuals_one_entity_per_vector(tmp_path: Path) -> None:
    n, dt, hz = 600, 0.01, 10.0  # 6 s of body time
    rows = _synthetic_rows(n, dt)
    path = tmp_path / "synthetic.rrd"
    rec = rr.RecordingStream("test_dashboard")
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=default_blueprint())
    logger = TelemetryLogger(COLUMNS, DESC, rec, visual_hz=hz)
    for a in range(0, n, 37):  # batches of uneven size
        logger.log_rows(rows[a : a + 37])
    with pytest.raises(ValueError):
        logger.log_rows(rows[:2, :5])
    rec.flush()
    rec.disconnect()
    _verify(path)
    counts, distinct, sample = _rows_by_entity(path)
    for entity in ("/series/w_norm", "/series/tip_x", "/series/servo/temp", "/series/u_m"):
        assert counts[entity] == n, entity
        assert distinct[entity] == n, entity
    # the 3D skeleton at ~hz of body time (6 s), not every row
    assert logger.visual_rows == counts["/" + SKELETON]
    assert abs(counts["/" + SKELETON] - n * dt * hz) <= 2
    # one entity per vector: 14 temperatures in one row, no per-joint entity
    temps = sample["/series/servo/temp"].column("Scalars:scalars")[0].as_py()
    assert len(temps) == len(DESC.joint_names) and temps[0] == pytest.approx(30.0)
    assert not any(e.startswith("/series/servo/temp/") for e in counts)
    # a step decision each second: text log rows
    assert logger.steps == 5 and counts["/" + STEP_EVENTS] == 5


def _log_synthetic(path: Path, n: int, dt: float, **kwargs: Any) -> TelemetryLogger:
    """``n`` synthetic rows through a logger into ``path`` with the dashboard's blueprint for
    a live viewer (sagittal layout, a 20 s window), then flushed."""
    from robot_runtime.dashboard.logger import sagittal_layout

    rec = rr.RecordingStream("test_dashboard")
    layout = sagittal_layout(scene.SceneGeometry(DESC).sagittal_bounds())
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=default_blueprint(layout, 20.0))
    logger = TelemetryLogger(COLUMNS, DESC, rec, **kwargs)
    logger.log_rows(_synthetic_rows(n, dt))
    rec.flush()
    rec.disconnect()
    return logger


def _blueprint_values(path: Path) -> dict[str, list[Any]]:
    """Every component of the recording's blueprint store, by column name."""
    reader = RrdReader(path)
    out: dict[str, list[Any]] = defaultdict(list)
    for entry in reader.blueprints():
        for ch in reader.stream(store=entry).collect().stream():
            rb = ch.to_record_batch()
            for name in rb.schema.names:
                if ":" in name:
                    out[name].extend(rb.column(name).to_pylist())
    return dict(out)


def _sagittal_drawing(path: Path) -> tuple[dict[str, np.ndarray], set[str]]:
    """The 2D positions drawn under ``/sagittal`` (m, image frame), by entity, and the
    entities whose per-frame (not static) data carry labels."""
    store = RrdReader(path).stream().collect()
    pts: dict[str, list[np.ndarray]] = defaultdict(list)
    labelled: set[str] = set()
    for ch in store.stream():
        if not ch.entity_path.startswith("/sagittal"):
            continue
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            if name.endswith(":labels") and not ch.is_static:
                if any(rb.column(name).to_pylist()):
                    labelled.add(ch.entity_path)
            elif name.endswith((":strips", ":positions", ":origins")):
                values = rb.column(name).to_pylist()
                pts[ch.entity_path].append(np.array(list(_pairs(values)), dtype=float))
    return {k: np.concatenate(v).reshape(-1, 2) for k, v in pts.items()}, labelled


def _pairs(cell: Any) -> Any:
    """The (x, y) pairs in nested lists (a cell of strips, of points)."""
    if isinstance(cell, list) and len(cell) == 2 and all(isinstance(v, float) for v in cell):
        yield cell
    elif isinstance(cell, list):
        for item in cell:
            yield from _pairs(item)


# The sagittal view at the web viewer's default window (tests/test_dashboard_web.py: 1600 x
# 1000, side panels collapsed): the left column (2 of 5.5 shares), the 2nd of its rows
# (shares 3 : 2 : 1), less its title bar (px).
SAGITTAL_VIEW_PX = (1600 * 2.0 / 5.5, (1000 - 36 - 29) * 2.0 / 6.0 - 30)
LABEL_PX = 18  # the height of a label with its background, rerun 0.41 web viewer


def test_sagittal_view_fits_the_robot_and_its_labels_do_not_overlap(tmp_path: Path) -> None:
    """The sagittal view's default zoom (its blueprint bounds; without them the viewer fits
    everything drawn) shows the robot large, and its only labels are a static legend whose
    rows are further apart on screen than a label is high."""
    path = tmp_path / "sagittal.rrd"
    logger = _log_synthetic(path, 200, 0.01, visual_hz=10.0)
    drawn, labelled = _sagittal_drawing(path)
    bp = _blueprint_values(path)
    every = np.concatenate(list(drawn.values()))
    if bp.get("VisualBounds2D:range"):
        ((bounds,),) = bp["VisualBounds2D:range"]
        (x0, x1), (y0, y1) = bounds["x_range"], bounds["y_range"]
        assert np.all((every[:, 0] >= x0) & (every[:, 0] <= x1)), "drawn outside the bounds"
        assert np.all((every[:, 1] >= y0) & (every[:, 1] <= y1)), "drawn outside the bounds"
    else:
        (x0, y0), (x1, y1) = every.min(axis=0), every.max(axis=0)
    robot = drawn["/sagittal/robot"]
    height = robot[:, 1].max() - robot[:, 1].min()
    # the view keeps its aspect: metres per pixel is the larger of the two ratios
    m_per_px = max((x1 - x0) / SAGITTAL_VIEW_PX[0], (y1 - y0) / SAGITTAL_VIEW_PX[1])
    assert height / m_per_px > 0.6 * SAGITTAL_VIEW_PX[1], (height, m_per_px)
    assert not labelled, f"per-frame labels pile up on each other: {sorted(labelled)}"
    legend = drawn["/sagittal/legend"]
    gaps = np.diff(np.sort(legend[:, 1]))
    assert len(legend) >= 8 and gaps.min() / m_per_px > LABEL_PX, gaps.min() / m_per_px
    assert logger.layout.legend_step == pytest.approx(gaps.min())


def test_time_axes_are_seconds_of_the_run(tmp_path: Path) -> None:
    """The blueprint selects the ``t`` timeline (a duration in seconds of body time) and the
    live plots show a window of it; the ``t`` of the data is the rows' body time."""
    path = tmp_path / "time.rrd"
    _log_synthetic(path, 300, 0.01)
    bp = _blueprint_values(path)
    assert bp["TimePanelBlueprint:timeline"] == [["t"]]
    windows = [r for cell in bp["VisibleTimeRanges:ranges"] for r in cell]
    assert len(windows) == 12 and all(r["timeline"] == "t" for r in windows)
    assert {r["range"]["start"] for r in windows} == {-20_000_000_000}  # ns: 20 s
    store = RrdReader(path).stream().collect()
    for ch in store.stream():
        if ch.entity_path == "/series/w_norm" and not ch.is_static:
            col = ch.to_record_batch().column("t")
            assert str(col.type).startswith("duration"), col.type
            assert col.cast("int64").to_pylist()[-1] == pytest.approx(2.99e9, rel=1e-6)
            break
    else:
        raise AssertionError("no /series/w_norm data")


def test_live_rates_decimate_plots_and_visuals_and_keep_every_step(tmp_path: Path) -> None:
    from robot_runtime.dashboard import LIVE_PLOT_HZ, LIVE_VISUAL_HZ
    from robot_runtime.dashboard.app import DashboardOptions

    path = tmp_path / "live.rrd"
    n, dt = 600, 0.01  # 6 s
    logger = _log_synthetic(path, n, dt, visual_hz=LIVE_VISUAL_HZ, plot_hz=LIVE_PLOT_HZ)
    counts, _, _ = _rows_by_entity(path)
    assert abs(counts["/series/w_norm"] - n * dt * LIVE_PLOT_HZ) <= 2
    assert logger.plot_rows == counts["/series/w_norm"] and logger.rows == n
    assert abs(counts["/" + SKELETON] - n * dt * LIVE_VISUAL_HZ) <= 2
    # three entities per view and frame (lines, points, arrow), no more
    frame = {e for e in counts if e.startswith(("/world", "/sagittal"))}
    assert len(frame) == 6, sorted(frame)
    assert logger.steps == 5 and counts["/" + STEP_EVENTS] == 5  # events are never decimated
    # the modes' defaults: a recording gets every plot row, a live viewer the decimated rates
    assert DashboardOptions(mode="save", save_path=path).rates_hz() == (30.0, 0.0)
    assert DashboardOptions(mode="web").rates_hz() == (LIVE_VISUAL_HZ, LIVE_PLOT_HZ)
    assert DashboardOptions(mode="web", plot_hz=0.0).rates_hz()[1] == 0.0
    with pytest.raises(ConfigErrorT):
        DashboardOptions(mode="web", plot_hz=-1.0)


# ------------------------------------------------------------- a real sim run, via attach


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """30 s push_forward in lockstep, its rows published to a dashboard child saving a .rrd
    (the ``sim --dashboard FILE.rrd`` composition)."""
    from robot_runtime.config import Table
    from robot_runtime.control.paper import PaperController
    from robot_runtime.control.params import load_params
    from robot_runtime.dashboard.attach import attach_dashboard
    from robot_runtime.loop import run_closed_loop
    from robot_runtime.model.sagittal import SagittalModel
    from robot_runtime.registry import body_backend, body_options
    from robot_runtime.scenario import load_scenario
    from sim_backend.operator import parse_operator

    out = tmp_path_factory.mktemp("dash")
    path = out / "sim.rrd"
    sc = load_scenario("push_forward")
    params = load_params(sc.controller)
    operator = parse_operator(
        sc.operator or Table({}, sc.source, "operator"),
        seed=sc.seed,
        envelope_n=params.push_envelope_n,
    )
    ctrl = PaperController(SagittalModel.from_description(DESC), params)
    opts = body_options("sim")(physics_dt_s=sc.physics_dt_s, seed=sc.seed)
    robot = body_backend("sim")(DESC, ctrl, operator, sc.control_dt_s, opts)
    log = (out / "dash.out").open("w+")
    att = attach_dashboard(str(path), DESC.name, DESC.joint_names, stdout=log, stderr=log)
    try:
        result = run_closed_loop(
            DESC, params, robot.body, robot.plant, robot.mount, SIM_S, sc.control_dt_s,
            controller=ctrl, on_tick=att.on_tick,
        )  # fmt: skip
    finally:
        rc = att.close()
    log.seek(0)
    text = log.read()
    return {"path": path, "result": result, "rc": rc, "att": att, "text": text, "dir": out}


def test_live_viewer_gets_one_entity_per_view_and_the_servos_reduced(tmp_path: Path) -> None:
    """A live viewer gets only what its views show, one time-series entity per view (each is
    one chunk per batch: a software-rendered viewer ingests a few per frame), with the servos'
    temperature and load as hottest / most loaded and median joint; a recording gets all."""
    from robot_runtime.dashboard.logger import reduce_joints, sagittal_layout

    path = tmp_path / "live.rrd"
    rows = _synthetic_rows(200, 0.01)
    c = {n: i for i, n in enumerate(COLUMNS)}
    hot = c[f"temp_{DESC.joint_names[3]}"]
    rows[:, hot] = 61.5  # one hot servo among 30 degC ones
    rows[:, c[f"load_{DESC.joint_names[5]}"]] = -0.7  # one pushing hard, the other way
    rec = rr.RecordingStream("test_dashboard")
    layout = sagittal_layout(scene.SceneGeometry(DESC).sagittal_bounds())
    blueprint = default_blueprint(layout, 20.0)
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=blueprint)
    TelemetryLogger(COLUMNS, DESC, rec, live=True).log_rows(rows)
    rec.flush()
    rec.disconnect()
    counts, _, sample = _rows_by_entity(path)
    series = {e for e in counts if e.startswith("/series/") and counts[e] > 1}
    shown = {
        "/" + q.lstrip("+ /")
        for cell in _blueprint_values(path)["ViewContents:query"]
        for q in cell
        if q.lstrip("+ /").startswith("series/")
    }
    assert series <= shown, sorted(series - shown)  # nothing logged that no view shows
    assert len(series) == 12, sorted(series)  # one per time-series view
    temp = sample["/series/servo/temp"].column("Scalars:scalars")[0].as_py()
    load = sample["/series/servo/load"].column("Scalars:scalars")[0].as_py()
    assert temp == pytest.approx([61.5, 30.0]) and load == pytest.approx([0.7, 0.1])
    tip = sample["/series/tip_x"].column("Scalars:scalars")[0].as_py()
    assert len(tip) == 4 and tip[3] == pytest.approx(rows[0, c["rs_x"]])  # the shoulder joined
    # NaN where no joint reports, the median over those that do
    data = np.array([[np.nan, np.nan, np.nan], [1.0, np.nan, -3.0]])
    out = reduce_joints(data, "max_abs")
    assert np.isnan(out[0]).all() and out[1] == pytest.approx([3.0, 2.0])
    with pytest.raises(ValueError, match="one of max, max_abs"):
        reduce_joints(data, "mean")


def test_sim_dashboard_rrd_has_every_tick(sim_run: dict[str, Any]) -> None:
    path, result, att = sim_run["path"], sim_run["result"], sim_run["att"]
    ticks = len(result.trace)
    assert result.fault is None and ticks == round(SIM_S / 0.005)
    assert sim_run["rc"] == 0, sim_run["text"]
    assert att.published == ticks and att.put_errors == 0
    _verify(path)
    counts, distinct, _ = _rows_by_entity(path)
    assert counts["/series/w_norm"] == ticks and distinct["/series/w_norm"] == ticks
    assert counts["/series/servo/temp"] == ticks
    assert abs(counts["/" + SKELETON] - SIM_S * 30.0) <= 0.02 * SIM_S * 30.0
    stopped = [json.loads(x) for x in sim_run["text"].splitlines() if x.startswith("{")][-1]
    assert stopped["event"] == "stopped" and stopped["rows"] == ticks
    assert stopped["steps"] >= 1 and counts["/" + STEP_EVENTS] == stopped["steps"]


def test_logger_in_process_matches_the_dashboard(sim_run: dict[str, Any]) -> None:
    """The same trace logged in-process (as a test, never in the control loop) gives the same
    row counts as the dashboard process did."""
    result = sim_run["result"]
    path = sim_run["dir"] / "direct.rrd"
    rec = rr.RecordingStream("test_dashboard")
    rec.set_sinks(rr.FileSink(str(path)))
    logger = TelemetryLogger(result.columns, DESC, rec)
    logger.log_rows(result.trace)
    rec.flush()
    rec.disconnect()
    counts, _, _ = _rows_by_entity(path)
    dash, _, _ = _rows_by_entity(sim_run["path"])
    assert counts["/series/margin"] == dash["/series/margin"] == len(result.trace)
    assert counts["/" + SKELETON] == dash["/" + SKELETON]


# --------------------------------------------------------- the dashboard process, faked brain


def _dashboard(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "robot_runtime.dashboard", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_health(
    box: Any, proc: subprocess.Popen[str], timeout_s: float = 30.0
) -> dict[str, float]:
    from robot_runtime.transport import messages

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for payload, _ in box.drain():
            _h, role, _m, values = messages.decode_health(payload)
            if role == "dashboard":
                return values
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("the dashboard never reported")


def test_dashboard_process_counts_rows_and_drops_malformed(tmp_path: Path) -> None:
    from robot_runtime.dashboard.app import free_port
    from robot_runtime.transport import messages
    from robot_runtime.transport.keys import Keys
    from robot_runtime.transport.link import TELEMETRY, FifoBox, Link, LinkSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys.for_robot("small14")
    path = tmp_path / "fake.rrd"
    with Link(LinkSettings(listen=(endpoint,)), keys, "body") as link:
        pub = link.publisher(keys.telemetry, TELEMETRY)
        health = FifoBox()
        link.subscribe(keys.health("dashboard"), health)
        proc = _dashboard(["--connect", endpoint, "--save", str(path), "--exit-after-idle", "3"])
        _wait_health(health, proc)
        crc = messages.columns_crc(COLUMNS)
        rows = _synthetic_rows(400, 0.005)
        for k, row in enumerate(rows):
            pub.put(messages.encode_telemetry(row, crc, k + 1, time.monotonic()))
            if k % 100 == 50:
                time.sleep(0.01)  # stay well inside the DROP class's buffers
        pub.put(messages.encode_telemetry(rows[0], crc ^ 1, 999, 0.0))  # another layout
        pub.put(messages.encode_telemetry(rows[0][:10], crc, 1000, 0.0))  # too few values
        pub.put(b"RR\x03 garbage")  # truncated
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    stopped = json.loads(out.strip().splitlines()[-1])
    assert stopped["rows"] == 400 and stopped["malformed"] == 3, err
    assert "no telemetry for 3 s" in stopped["reason"]
    _verify(path)
    counts, _, _ = _rows_by_entity(path)
    assert counts["/series/tip_x"] == 400


def test_dashboard_waits_for_telemetry_and_exits_when_idle(tmp_path: Path) -> None:
    from robot_runtime.dashboard.app import free_port
    from robot_runtime.transport.keys import Keys
    from robot_runtime.transport.link import Link, LinkSettings

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Link(LinkSettings(listen=(endpoint,)), Keys.for_robot("small14"), "body"):
        proc = _dashboard(
            ["--connect", endpoint, "--save", str(tmp_path / "idle.rrd"), "--exit-after-idle", "2"]
        )
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert f"waiting for telemetry on robots/small14/telemetry at {endpoint}..." in err
    assert json.loads(out.strip().splitlines()[-1])["rows"] == 0
    # no body at all: it says so and still ends cleanly
    proc = _dashboard(
        ["--connect", f"tcp/127.0.0.1:{free_port()}", "--save", str(tmp_path / "x.rrd"),
         "--exit-after-idle", "1"]
    )  # fmt: skip
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "waiting for the body at" in err


def test_parsing_and_attach_import_no_rerun() -> None:
    """``robot-runtime`` builds its parser with the dashboard's options and ``sim`` imports
    attach: neither may pull rerun into the control process."""
    code = (
        "import sys, argparse\n"
        "from robot_runtime.dashboard.cli import add_dashboard_arguments\n"
        "import robot_runtime.dashboard.attach\n"
        "add_dashboard_arguments(argparse.ArgumentParser())\n"
        "assert 'rerun' not in sys.modules, 'rerun imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    from robot_runtime.dashboard import DEFAULT_CONNECT
    from robot_runtime.transport.link import DEFAULT_ENDPOINT

    assert DEFAULT_CONNECT == DEFAULT_ENDPOINT


def test_bad_input() -> None:
    from robot_runtime.dashboard.app import DashboardOptions
    from robot_runtime.dashboard.attach import dashboard_args
    from robot_runtime.dashboard.cli import main
    from robot_runtime.errors import ConfigError

    with pytest.raises(ConfigError):
        DashboardOptions(mode="save", save_path=None)
    with pytest.raises(ConfigError):
        DashboardOptions(mode="web", visual_hz=-1.0)
    with pytest.raises(ValueError):
        dashboard_args("screen")
    assert dashboard_args("run.rrd")[0] == "save"
    with pytest.raises(SystemExit) as exc:
        main(["--web", "--viewer"])
    assert exc.value.code == 2
    assert main(["--save", "x.rrd", "--robot", "no_such_robot"]) == 2


def test_the_web_server_serves_a_late_page_newest_first_and_keeps_its_memory_limit() -> None:
    """A page opened after the run started gets the newest data first (without it, a page
    that loads in 15 s under software rendering starts 8-11 s behind: docs/dashboard.md), and
    the server's buffer for late pages is capped; the native viewer gets its own limit."""
    from robot_runtime.dashboard.app import DashboardOptions, viewer_command

    web = viewer_command(DashboardOptions(mode="web", memory_limit="1GB"), 9877, 9090)
    assert "--serve-web" in web and "--newest-first" in web
    assert web[web.index("--server-memory-limit") + 1] == "1GB"
    assert web[web.index("--web-viewer-port") + 1] == "9090"
    assert web[web.index("--port") + 1] == "9877"
    native = viewer_command(DashboardOptions(mode="viewer"), 9877, 0)
    assert "--newest-first" not in native and "--serve-web" not in native
    assert native[native.index("--memory-limit") + 1] == DashboardOptions(mode="web").memory_limit
