"""Rows of the closed-loop trace into a rerun recording: the 3D scene, the sagittal view of the
paper's Fig. 2, the time series, and the default blueprint that lays them out.

Timelines: ``t`` (body time of the tick, s, a duration: the default timeline of the blueprint,
so time axes read in seconds of the run) and ``tick`` (a sequence: the row's index in the
stream this logger saw, from 0).  The time series get every row, or ``plot_hz`` of them (Hz of
body time: the live viewers); the 3D and 2D entities are decimated to ``visual_hz``.  One
entity per vector: e.g. all servo temperatures are one :class:`rerun.Scalars` entity with one
series per joint; one entity per kind of primitive in each view (lines, points, arrow).

Entities (world frame, m, N, see ``docs/dashboard.md``):

``world/robot`` (line strips: the skeleton from ``q_meas_*``, the soles, the support polygon of
the soles in contact, the controller's support region along x), ``world/points`` (joints;
static ZMP, desired ZMP, measured CoP, CoM on the ground), ``world/force`` (bar force at the
tip); ``sagittal/*`` (the x-z plane drawn as 2D in a frame that follows the robot: x from the
hip, image y is ``-z``; a static legend names the colours); ``series/*`` (scalars);
``events/steps`` (a text line per step decision).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from robot_runtime.dashboard import DEFAULT_VISUAL_HZ
from robot_runtime.dashboard.scene import (
    SagittalBounds,
    SceneGeometry,
    contact_soles,
    support_polygon,
)
from robot_runtime.description import RobotDescription

FloatArray = NDArray[np.float64]

#: Length of the force arrow per newton (m/N).
DEFAULT_FORCE_SCALE_M_PER_N = 0.02

RGB = tuple[int, int, int]
#: Colours shared by the 3D and the sagittal view (the sagittal legend names them).
LEFT_LEG_RGB: RGB = (40, 110, 230)
RIGHT_LEG_RGB: RGB = (230, 110, 30)
LEFT_SOLE_RGB: RGB = (80, 160, 255)
RIGHT_SOLE_RGB: RGB = (255, 160, 80)
BODY_RGB: RGB = (40, 150, 40)  # trunk, pelvis, shoulders, arms
BAR_RGB: RGB = (150, 80, 200)
SUPPORT_RGB: RGB = (0, 200, 0)
REGION_RGB: RGB = (255, 200, 0)
JOINT_RGB: RGB = (110, 110, 110)
SHOULDER_RGB: RGB = (0, 0, 0)
TIP_RGB: RGB = (220, 0, 0)
DESIRED_TIP_RGB: RGB = (255, 140, 140)
SWING_RGB: RGB = (150, 0, 200)
ZMP_RGB: RGB = (255, 0, 255)
DESIRED_ZMP_RGB: RGB = (255, 150, 255)
COP_RGB: RGB = (0, 160, 255)
COM_RGB: RGB = (0, 0, 0)
FORCE_RGB: RGB = (200, 120, 0)


def ui_points(size: float) -> float:
    """A radius of ``size`` UI points of the viewer (rerun's convention: a negative radius),
    which stays the same on screen at any zoom; positive radii are in scene units (m)."""
    return -abs(size)


# Stroke widths of the 2D view (UI points); 3D sizes are in metres (the robot is 0.3 m tall).
LINE_UI = ui_points(1.5)
REGION_UI = ui_points(3.0)
POINT_UI = ui_points(4.0)
GROUND_UI = ui_points(0.75)

#: The sagittal view's legend: a label per colour, in this order, top to bottom.
SAGITTAL_LEGEND: tuple[tuple[str, RGB], ...] = (
    ("left leg", LEFT_LEG_RGB),
    ("right leg", RIGHT_LEG_RGB),
    ("trunk, arm", BODY_RGB),
    ("r_s shoulder", SHOULDER_RGB),
    ("r_e tip", TIP_RGB),
    ("r_ed desired tip", DESIRED_TIP_RGB),
    ("r_w swing ankle", SWING_RGB),
    ("static ZMP", ZMP_RGB),
    ("CoP (measured)", COP_RGB),
    ("support region", REGION_RGB),
    ("bar force", FORCE_RGB),
)
#: Width of the legend's column right of the robot's bounds (m of the view).
LEGEND_WIDTH_M = 0.2


@dataclass(frozen=True, slots=True)
class SagittalLayout:
    """Where the sagittal view's parts go (m, the view's 2D frame: x from the hip, image y =
    -z): the visual bounds of the view and the legend's anchor points.

    Attributes:
        robot: where the robot can be (:meth:`SceneGeometry.sagittal_bounds`).
        x_range, y_range: the view's visual bounds (image coordinates, y down).
        legend: one anchor ``(x, y)`` per :data:`SAGITTAL_LEGEND` entry, evenly spaced down
            the column right of the robot.
        legend_step: the vertical distance between two legend entries (m of the view).
    """

    robot: SagittalBounds
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    legend: tuple[tuple[float, float], ...]
    legend_step: float


def sagittal_layout(bounds: SagittalBounds) -> SagittalLayout:
    """The sagittal view's visual bounds and legend for a robot of ``bounds`` (m)."""
    n = len(SAGITTAL_LEGEND)
    step = bounds.height / (n + 1)
    x = bounds.x_max + 0.5 * LEGEND_WIDTH_M
    top = -bounds.z_max
    legend = tuple((x, top + (i + 1) * step) for i in range(n))
    return SagittalLayout(
        robot=bounds,
        x_range=(bounds.x_min, bounds.x_max + LEGEND_WIDTH_M),
        y_range=(-bounds.z_max, -bounds.z_min),
        legend=legend,
        legend_step=step,
    )


#: How a live series reduces its columns (one value per row): per joint, the largest value
#: and the median (``"max"``), or the largest magnitude and the median magnitude
#: (``"max_abs"``).
REDUCTIONS = ("max", "max_abs")


@dataclass(frozen=True, slots=True)
class SeriesSpec:
    """One time-series entity: its path, the trace columns it plots (one series each) and
    their legend names; with ``reduce`` (one of :data:`REDUCTIONS`), two series computed over
    the columns instead (``names``: theirs)."""

    path: str
    columns: tuple[str, ...]
    names: tuple[str, ...]
    reduce: str | None = None


def series_specs(joint_names: tuple[str, ...], live: bool = False) -> tuple[SeriesSpec, ...]:
    """The scalar entities of the dashboard for a robot with joints ``joint_names``.

    A recording (``live=False``) gets every series.  A live viewer gets what its views show,
    one entity per view (each entity is one chunk per batch, and a viewer without a GPU
    ingests a few chunks per frame; see ``docs/dashboard.md``): the shoulder joins the tip's
    entity, the servos' temperature and load are the hottest (most loaded) joint and the
    median of the joints (two lines for fourteen), and the series no view shows (phase, bar
    moment, ZMP x, servo voltage) are left out.
    """

    def s(path: str, *cols: str) -> SeriesSpec:
        return SeriesSpec(path, cols, cols)

    def per_joint(path: str, kind: str) -> SeriesSpec:
        return SeriesSpec(path, tuple(f"{kind}_{j}" for j in joint_names), joint_names)

    if live:
        return (
            SeriesSpec(
                "series/tip_x",
                ("re_x", "red_x", "tip_true_x", "rs_x"),
                ("tip", "desired", "true", "shoulder"),
            ),
            s("series/w_norm", "w_norm"),
            s("series/margin", "margin_static", "cop_margin"),
            s("series/u", "u_a", "u_z", "u_b"),
            s("series/u_m", "u_m1", "u_m2_forward", "u_m2_backward"),
            s("series/bar_force", "f_x", "f_z", "push_x", "push_z"),
            SeriesSpec(
                "series/servo/temp",
                tuple(f"temp_{j}" for j in joint_names),
                ("hottest", "median"),
                "max",
            ),
            SeriesSpec(
                "series/servo/load",
                tuple(f"load_{j}" for j in joint_names),
                ("most loaded |load|", "median |load|"),
                "max_abs",
            ),
            s("series/loop/timing_us", "tick_us", "period_us"),
            s("series/loop/overruns", "overruns"),
            s("series/link/rtt_ms", "rtt_ms"),
            s("series/link/drops", "link_drops"),
        )

    return (
        SeriesSpec("series/tip_x", ("re_x", "red_x", "tip_true_x"), ("tip", "desired", "true")),
        SeriesSpec("series/shoulder_x", ("rs_x",), ("shoulder",)),
        s("series/w_norm", "w_norm"),
        s("series/margin", "margin_static", "cop_margin"),
        s("series/u", "u_a", "u_z", "u_b"),
        s("series/u_m", "u_m1", "u_m2_forward", "u_m2_backward"),
        s("series/phase", "phase", "support_leg", "step_count", "support"),
        s("series/bar_force", "f_x", "f_z", "push_x", "push_z"),
        s("series/bar_moment", "m_y"),
        s("series/zmp_x", "zmp_static_x", "zmp_desired_x", "cop_x", "com_x"),
        per_joint("series/servo/temp", "temp"),
        per_joint("series/servo/load", "load"),
        per_joint("series/servo/volt", "volt"),
        s("series/loop/timing_us", "tick_us", "period_us"),
        s("series/loop/overruns", "overruns"),
        s("series/link/rtt_ms", "rtt_ms"),
        s("series/link/drops", "link_drops"),
    )


def reduce_joints(data: FloatArray, how: str) -> FloatArray:
    """``(k, 2)``: per row of ``data`` (k rows, one column per joint), the largest value and
    the median (``how="max"``), or the largest and the median magnitude (``"max_abs"``),
    over the joints that report one (NaN where none does)."""
    if how not in REDUCTIONS:
        raise ValueError(f"reduce {how!r}: one of {', '.join(REDUCTIONS)}")
    values = np.abs(data) if how == "max_abs" else data
    out = np.full((data.shape[0], 2), math.nan)
    some = np.isfinite(values).any(axis=1)
    if some.any():
        out[some, 0] = np.nanmax(values[some], axis=1)
        out[some, 1] = np.nanmedian(values[some], axis=1)
    return out


#: The marker series of step decisions (u_m1 at the tick a step starts).
STEP_MARKERS = "series/u_m_steps"
#: The text log of step decisions.
STEP_EVENTS = "events/steps"
#: Visual entities (decimated).
SKELETON = "world/robot"


def default_blueprint(
    layout: SagittalLayout | None = None, window_s: float | None = None
) -> rrb.Blueprint:
    """The dashboard's layout: 3D scene and sagittal view on the left, the controller's plots
    in the middle, servo, loop and link health on the right; the ``t`` timeline (s) selected.

    Args:
        layout: the sagittal view's visual bounds (:func:`sagittal_layout`); ``None``: the
            viewer fits the view to what is drawn.
        window_s: the plots show the last ``window_s`` seconds before the time cursor (s of
            ``t``; the live viewers: what is drawn each frame stays bounded), ``None``: all.
    """
    ranges = (
        rrb.VisibleTimeRange(
            "t",
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
        if window_s is not None
        else None
    )

    def ts(name: str, *paths: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin="/", contents=list(paths), time_ranges=ranges)

    bounds = (
        rrb.VisualBounds2D(x_range=layout.x_range, y_range=layout.y_range)
        if layout is not None
        else None
    )
    left = rrb.Vertical(
        rrb.Spatial3DView(name="robot (3D)", origin="world"),
        rrb.Spatial2DView(
            name="sagittal (Fig. 2), x from the hip", origin="sagittal", visual_bounds=bounds
        ),
        rrb.TextLogView(name="steps", origin="events"),
        row_shares=[3.0, 2.0, 1.0],
    )
    middle = rrb.Vertical(
        ts("tip x: actual, desired; shoulder x (m)", "series/tip_x", "series/shoulder_x"),
        ts("w / w_max", "series/w_norm"),
        ts("stability margin (m)", "series/margin"),
        ts("U parts (J)", "series/u"),
        ts("U_m1 vs U_m2 (J), step decisions", "series/u_m", STEP_MARKERS),
        ts("bar force (N)", "series/bar_force"),
    )
    right = rrb.Vertical(
        ts("servo temperature (degC)", "series/servo/temp"),
        ts("servo load (fraction of stall)", "series/servo/load"),
        ts("loop timing (us)", "series/loop/timing_us"),
        ts("overruns", "series/loop/overruns"),
        ts("link round trip (ms)", "series/link/rtt_ms"),
        ts("link drops", "series/link/drops"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, middle, right, column_shares=[2.0, 2.0, 1.5]),
        rrb.TimePanel(timeline="t", state="collapsed"),
        collapse_panels=True,
    )


class RateGate:
    """Lets rows through at ``hz`` of body time on average (every row for ``hz`` <= 0).

    Args:
        hz: the rate (Hz of body time).
    """

    def __init__(self, hz: float) -> None:
        self.period_s = 1.0 / hz if hz > 0.0 else 0.0
        self._next_t = -math.inf

    def due(self, t: float) -> bool:
        """Whether the row at body time ``t`` (s) goes through; a row without a finite time
        does not (unless every row does)."""
        if self.period_s <= 0.0:
            return True
        if not math.isfinite(t) or t + 1e-9 < self._next_t:
            return False
        # keep the average rate (the next slot is one period after this one), unless the
        # stream starts or jumps (a gap, a restart) and that slot is already past
        self._next_t += self.period_s
        if self._next_t <= t:
            self._next_t = t + self.period_s
        return True


class TelemetryLogger:
    """Logs rows of the closed-loop trace (columns ``columns``) to a rerun recording.

    Args:
        columns: the trace's columns (``robot_runtime.loop.trace_columns``); any subset of the
            documented ones works, entities with none of their columns are left out.
        description: the robot (geometry of the scene, joint names).
        recording: where to log.
        visual_hz: rate of the 3D and 2D entities (Hz of body time; 0 or less: every row).
        force_scale_m_per_n: length of the force arrow per newton (m/N).
        plot_hz: rate of the time series (Hz of body time; 0 or less: every row).  Step
            decisions are logged whatever the rate.
        live: log the live viewer's series (:func:`series_specs`: one entity per view,
            servos reduced to their hottest, most loaded and median joint), not every one.

    Rows are copied out of what is passed in; :meth:`log_rows` sends the scalars of a batch of
    rows as columns (one call per entity), which keeps up with thousands of rows per second.
    """

    def __init__(
        self,
        columns: tuple[str, ...],
        description: RobotDescription,
        recording: rr.RecordingStream,
        visual_hz: float = DEFAULT_VISUAL_HZ,
        force_scale_m_per_n: float = DEFAULT_FORCE_SCALE_M_PER_N,
        plot_hz: float = 0.0,
        live: bool = False,
    ) -> None:
        self.columns = columns
        self.rec = recording
        self.geometry = SceneGeometry(description)
        self.layout = sagittal_layout(self.geometry.sagittal_bounds())
        self._visual_gate = RateGate(visual_hz)
        self._plot_gate = RateGate(plot_hz)
        self.force_scale = force_scale_m_per_n
        self._col = {c: i for i, c in enumerate(columns)}
        self._specs: list[tuple[SeriesSpec, list[int]]] = []
        for spec in series_specs(description.joint_names, live):
            idx = [self._col.get(c, -1) for c in spec.columns]
            if any(i >= 0 for i in idx):
                self._specs.append((spec, idx))
        joints = description.joint_names
        self._q_meas = [self._col.get(f"q_meas_{j}", -1) for j in joints]
        self._q_sent = [self._col.get(f"q_sent_{j}", -1) for j in joints]
        self._n_cols = len(columns)
        # colours of world/robot's strips: the skeleton's, the soles, then the polygon
        colour = {"left leg": LEFT_LEG_RGB, "right leg": RIGHT_LEG_RGB, "bar": BAR_RGB}
        self._skeleton_rgb = [colour.get(n, BODY_RGB) for n in self.geometry.strip_names]
        sag = {"left leg": LEFT_LEG_RGB, "right leg": RIGHT_LEG_RGB}
        self._sagittal_rgb = [sag.get(n, BODY_RGB) for n in self.geometry.sagittal_names]
        #: rows logged so far (the ``tick`` of the next row).
        self.rows = 0
        #: rows whose time series were logged (all of them when ``plot_hz`` <= 0).
        self.plot_rows = 0
        #: rows whose 3D and 2D entities were logged.
        self.visual_rows = 0
        #: body time of the newest row logged (s; 0 before any).
        self.last_t = 0.0
        #: step decisions seen (step_count went up).
        self.steps = 0
        self._last_step_count = math.nan
        self._setup()

    # ----------------------------------------------------------------------- helpers

    def _v(self, row: FloatArray, name: str) -> float:
        i = self._col.get(name, -1)
        return float(row[i]) if i >= 0 else math.nan

    def _setup(self) -> None:
        """Static parts: legends of every series, the ground line and the legend of the
        sagittal view."""
        rec = self.rec
        for spec, _ in self._specs:
            rec.log(spec.path, rr.SeriesLines(names=list(spec.names)), static=True)
        rec.log(
            STEP_MARKERS,
            rr.SeriesPoints(names=["step decision"], markers=["Diamond"], marker_sizes=[6.0]),
            static=True,
        )
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        lay = self.layout
        x0, x1 = lay.robot.x_min, lay.robot.x_max
        rec.log(
            "sagittal/ground",
            rr.LineStrips2D([[[x0, 0.0], [x1, 0.0]]], colors=[[120, 120, 120]], radii=GROUND_UI),
            static=True,
        )
        rec.log(
            "sagittal/legend",
            rr.Points2D(
                [list(p) for p in lay.legend],
                labels=[name for name, _ in SAGITTAL_LEGEND],
                colors=[list(c) for _, c in SAGITTAL_LEGEND],
                radii=POINT_UI,
                show_labels=True,
            ),
            static=True,
        )

    # ----------------------------------------------------------------------- logging

    def log_row(self, row: FloatArray) -> None:
        """Log one row (``len(columns)`` values, units of ``docs/outputs.md``)."""
        self.log_rows(np.asarray(row, dtype=np.float64).reshape(1, -1))

    def log_rows(self, rows: FloatArray) -> None:
        """Log a batch of rows ``(k, len(columns))``, oldest first.

        Raises:
            ValueError: the rows do not have ``len(columns)`` values.
        """
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != self._n_cols:
            raise ValueError(f"rows of shape {rows.shape}; expected (k, {self._n_cols})")
        k = rows.shape[0]
        if k == 0:
            return
        ticks = np.arange(self.rows, self.rows + k, dtype=np.int64)
        t = rows[:, self._col["t"]] if "t" in self._col else ticks * 0.0
        keep = np.fromiter((self._plot_gate.due(float(x)) for x in t), dtype=bool, count=k)
        if keep.any():
            self._series(rows[keep], ticks[keep], t[keep])
            self.plot_rows += int(np.count_nonzero(keep))
        for j in range(k):
            row = rows[j]
            tick = int(ticks[j])
            tj = float(t[j])
            self._step_decision(row, tick, tj)
            if math.isfinite(tj) and self._visual_gate.due(tj):
                self.rec.set_time("tick", sequence=tick)
                self.rec.set_time("t", duration=tj)
                self._visual(row)
                self.visual_rows += 1
        self.rows += k
        if math.isfinite(float(t[-1])):
            self.last_t = float(t[-1])

    def _series(self, rows: FloatArray, ticks: NDArray[np.int64], t: FloatArray) -> None:
        """Every time series of ``rows``, one ``send_columns`` per entity."""
        indexes = [rr.TimeColumn("tick", sequence=ticks), rr.TimeColumn("t", duration=t)]
        nan = np.full(rows.shape[0], math.nan)
        for spec, idx in self._specs:
            data = np.stack([rows[:, i] if i >= 0 else nan for i in idx], axis=1)
            if spec.reduce is not None:
                data = reduce_joints(data, spec.reduce)
            scalars = data[:, 0] if data.shape[1] == 1 else data
            self.rec.send_columns(
                spec.path, indexes=indexes, columns=rr.Scalars.columns(scalars=scalars)
            )

    def _step_decision(self, row: FloatArray, tick: int, t: float) -> None:
        sc = self._v(row, "step_count")
        if not math.isfinite(sc):
            return
        last = self._last_step_count
        self._last_step_count = sc
        if not math.isfinite(last) or sc <= last:
            return
        self.steps += 1
        u1 = self._v(row, "u_m1")
        uf = self._v(row, "u_m2_forward")
        ub = self._v(row, "u_m2_backward")
        direction = "forward" if (uf <= ub or not math.isfinite(ub)) else "backward"
        self.rec.set_time("tick", sequence=tick)
        self.rec.set_time("t", duration=t)
        self.rec.log(
            STEP_EVENTS,
            rr.TextLog(
                f"step {int(sc)} at t = {t:.3f} s: U_m1 = {u1:.4g} J, U_m2 forward = {uf:.4g} J, "
                f"backward = {ub:.4g} J ({direction})",
                level="INFO",
            ),
        )
        self.rec.log(STEP_MARKERS, rr.Scalars([u1 if math.isfinite(u1) else 0.0]))

    def _joints(self, row: FloatArray) -> FloatArray | None:
        for idx in (self._q_meas, self._q_sent):
            if all(i >= 0 for i in idx):
                q = row[idx]
                if np.all(np.isfinite(q)):
                    return np.asarray(q, dtype=np.float64)
        return None

    def _visual(self, row: FloatArray) -> None:
        """The 3D and 2D entities of one row: three entities per view."""
        v = self._v
        rec = self.rec
        g = self.geometry
        hip_x = v(row, "rs_x")
        hip_z = v(row, "rs_z") - g.shoulder_from_hip
        q = self._joints(row)
        strips: list[FloatArray] = []
        colours: list[RGB] = []
        radii: list[float] = []
        points: list[list[float]] = []
        point_rgb: list[RGB] = []
        point_radii: list[float] = []
        sag_strips: list[FloatArray] = []
        sag_rgb: list[RGB] = []
        sag_radii: list[float] = []
        pelvis_y = 0.0
        have_hip = math.isfinite(hip_x) and math.isfinite(hip_z)
        # the sagittal view follows the robot: its x is measured from the hip
        x_ref = hip_x if have_hip else 0.0
        flip = np.array([1.0, -1.0])
        shift = np.array([x_ref, 0.0])
        if q is not None and have_hip:
            sk = g.skeleton(hip_x, hip_z, q)
            pelvis_y = sk.pelvis_y
            strips += list(sk.strips)
            colours += self._skeleton_rgb
            radii += [0.003] * len(sk.strips)
            strips += list(sk.soles)
            colours += [LEFT_SOLE_RGB, RIGHT_SOLE_RGB]
            radii += [0.002, 0.002]
            left, right = contact_soles(v(row, "support"), v(row, "support_leg"))
            on = tuple(s for s, c in zip(sk.soles, (left, right), strict=True) if c)
            poly = support_polygon(on)
            if len(poly):
                strips.append(poly)
                colours.append(SUPPORT_RGB)
                radii.append(0.002)
            points += [list(p) for p in sk.joints]
            point_rgb += [JOINT_RGB] * len(sk.joints)
            point_radii += [0.004] * len(sk.joints)
            sg = g.sagittal(hip_x, hip_z, q)
            sag_strips += [(st - shift) * flip for st in sg.strips]
            sag_rgb += self._sagittal_rgb
            sag_radii += [LINE_UI] * len(sg.strips)
        for x, y, c in (
            (v(row, "zmp_static_x"), 0.0, ZMP_RGB),
            (v(row, "zmp_desired_x"), 0.0, DESIRED_ZMP_RGB),
            (v(row, "cop_x"), v(row, "cop_y"), COP_RGB),
            (v(row, "com_x"), pelvis_y, COM_RGB),
        ):
            if math.isfinite(x):
                points.append([x, y if math.isfinite(y) else 0.0, 0.0])
                point_rgb.append(c)
                point_radii.append(0.006)
        lo, hi = v(row, "region_lo_x"), v(row, "region_hi_x")
        if math.isfinite(lo) and math.isfinite(hi):
            strips.append(np.array([[lo, 0.0, 0.0], [hi, 0.0, 0.0]]))
            colours.append(REGION_RGB)
            radii.append(0.003)
            sag_strips.append(np.array([[lo - x_ref, 0.0], [hi - x_ref, 0.0]]))
            sag_rgb.append(REGION_RGB)
            sag_radii.append(REGION_UI)
        rec.log(SKELETON, rr.LineStrips3D(strips, colors=colours, radii=radii))
        rec.log("world/points", rr.Points3D(points, colors=point_rgb, radii=point_radii))
        rec.log("sagittal/robot", rr.LineStrips2D(sag_strips, colors=sag_rgb, radii=sag_radii))
        rex, rez = v(row, "re_x"), v(row, "re_z")
        fx, fz = v(row, "f_x"), v(row, "f_z")
        if math.isfinite(rex) and math.isfinite(rez):
            f = (fx if math.isfinite(fx) else 0.0, fz if math.isfinite(fz) else 0.0)
            s = self.force_scale
            rec.log(
                "world/force",
                rr.Arrows3D(
                    origins=[[rex, 0.0, rez]],
                    vectors=[[s * f[0], 0.0, s * f[1]]],
                    colors=[FORCE_RGB],
                    labels=[f"f = ({f[0]:.2f}, {f[1]:.2f}) N"],
                ),
            )
            rec.log(
                "sagittal/force",
                rr.Arrows2D(
                    origins=[[rex - x_ref, -rez]],
                    vectors=[[s * f[0], -s * f[1]]],
                    colors=[FORCE_RGB],
                    radii=LINE_UI,
                ),
            )
        p2: list[list[float]] = []
        c2: list[RGB] = []
        for x, z, c in (
            (v(row, "rs_x"), v(row, "rs_z"), SHOULDER_RGB),
            (v(row, "red_x"), v(row, "red_z"), DESIRED_TIP_RGB),
            (rex, rez, TIP_RGB),
            (v(row, "rw_x"), v(row, "rw_z"), SWING_RGB),
            (v(row, "zmp_static_x"), 0.0, ZMP_RGB),
            (v(row, "cop_x"), 0.0, COP_RGB),
        ):
            if math.isfinite(x) and math.isfinite(z):
                p2.append([x - x_ref, -z])
                c2.append(c)
        rec.log("sagittal/points", rr.Points2D(p2, colors=c2, radii=POINT_UI))
