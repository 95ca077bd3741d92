"""Rows of the closed-loop trace into a rerun recording: the 3D scene, the sagittal view of the
paper's Fig. 2, the time series, and the default blueprint that lays them out.

Timelines: ``t`` (body time of the tick, s, a duration) and ``tick`` (a sequence: the row's
index in the stream this logger saw, from 0).  Every row is logged to every time-series entity;
the 3D and 2D entities are decimated to ``visual_hz`` (body time).  One entity per vector: e.g.
all servo temperatures are one :class:`rerun.Scalars` entity with one series per joint.

Entities (world frame, m, N, see ``docs/dashboard.md``):

``world/robot`` (skeleton from ``q_meas_*``), ``world/soles``, ``world/support`` (polygon of the
soles in contact), ``world/zmp`` (static ZMP, desired ZMP, measured CoP, CoM on the ground),
``world/region`` (the controller's support region along x), ``world/force`` (bar force at the
tip); ``sagittal/*`` (x-z plane drawn as 2D: image y is ``-z``); ``series/*`` (scalars);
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
from robot_runtime.dashboard.scene import SceneGeometry, contact_soles, support_polygon
from robot_runtime.description import RobotDescription

FloatArray = NDArray[np.float64]

#: Length of the force arrow per newton (m/N).
DEFAULT_FORCE_SCALE_M_PER_N = 0.02


@dataclass(frozen=True, slots=True)
class SeriesSpec:
    """One time-series entity: its path, the trace columns it plots (one series each) and
    their legend names."""

    path: str
    columns: tuple[str, ...]
    names: tuple[str, ...]


def series_specs(joint_names: tuple[str, ...]) -> tuple[SeriesSpec, ...]:
    """The scalar entities of the dashboard for a robot with joints ``joint_names``."""

    def s(path: str, *cols: str) -> SeriesSpec:
        return SeriesSpec(path, cols, cols)

    def per_joint(path: str, kind: str) -> SeriesSpec:
        return SeriesSpec(path, tuple(f"{kind}_{j}" for j in joint_names), joint_names)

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


#: The marker series of step decisions (u_m1 at the tick a step starts).
STEP_MARKERS = "series/u_m_steps"
#: The text log of step decisions.
STEP_EVENTS = "events/steps"
#: Visual entities (decimated).
SKELETON = "world/robot"


def default_blueprint() -> rrb.Blueprint:
    """The dashboard's layout: 3D scene and sagittal view on the left, the controller's plots
    in the middle, servo, loop and link health on the right."""

    def ts(name: str, *paths: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin="/", contents=list(paths))

    left = rrb.Vertical(
        rrb.Spatial3DView(name="robot (3D)", origin="world"),
        rrb.Spatial2DView(name="sagittal (Fig. 2)", origin="sagittal"),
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
        collapse_panels=True,
    )


class TelemetryLogger:
    """Logs rows of the closed-loop trace (columns ``columns``) to a rerun recording.

    Args:
        columns: the trace's columns (``robot_runtime.loop.trace_columns``); any subset of the
            documented ones works, entities with none of their columns are left out.
        description: the robot (geometry of the scene, joint names).
        recording: where to log.
        visual_hz: rate of the 3D and 2D entities (Hz of body time; 0 or less: every row).
        force_scale_m_per_n: length of the force arrow per newton (m/N).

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
    ) -> None:
        self.columns = columns
        self.rec = recording
        self.geometry = SceneGeometry(description)
        self.visual_period_s = 1.0 / visual_hz if visual_hz > 0.0 else 0.0
        self.force_scale = force_scale_m_per_n
        self._col = {c: i for i, c in enumerate(columns)}
        self._specs: list[tuple[SeriesSpec, list[int]]] = []
        for spec in series_specs(description.joint_names):
            idx = [self._col.get(c, -1) for c in spec.columns]
            if any(i >= 0 for i in idx):
                self._specs.append((spec, idx))
        joints = description.joint_names
        self._q_meas = [self._col.get(f"q_meas_{j}", -1) for j in joints]
        self._q_sent = [self._col.get(f"q_sent_{j}", -1) for j in joints]
        self._n_cols = len(columns)
        #: rows logged so far (the ``tick`` of the next row).
        self.rows = 0
        #: rows whose 3D and 2D entities were logged.
        self.visual_rows = 0
        #: body time of the newest row logged (s; 0 before any).
        self.last_t = 0.0
        #: step decisions seen (step_count went up).
        self.steps = 0
        self._next_visual_t = -math.inf
        self._last_step_count = math.nan
        self._setup()

    # ----------------------------------------------------------------------- helpers

    def _v(self, row: FloatArray, name: str) -> float:
        i = self._col.get(name, -1)
        return float(row[i]) if i >= 0 else math.nan

    def _setup(self) -> None:
        """Static parts: legends of every series, the ground line of the sagittal view."""
        rec = self.rec
        for spec, _ in self._specs:
            rec.log(spec.path, rr.SeriesLines(names=list(spec.names)), static=True)
        rec.log(
            STEP_MARKERS,
            rr.SeriesPoints(names=["step decision"], markers=["Diamond"], marker_sizes=[6.0]),
            static=True,
        )
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        # styles once (static), geometry per frame
        names = self.geometry.strip_names
        rec.log(SKELETON, rr.LineStrips3D.from_fields(labels=list(names), radii=0.003), static=True)
        rec.log("world/joints", rr.Points3D.from_fields(radii=0.005), static=True)
        rec.log(
            "world/soles",
            rr.LineStrips3D.from_fields(
                colors=[[80, 160, 255], [255, 160, 80]],
                labels=["left sole", "right sole"],
                radii=0.002,
            ),
            static=True,
        )
        rec.log(
            "world/support",
            rr.LineStrips3D.from_fields(
                colors=[[0, 200, 0]], labels=["support polygon"], radii=0.002
            ),
            static=True,
        )
        rec.log(
            "sagittal/robot",
            rr.LineStrips2D.from_fields(labels=list(self.geometry.sagittal_names), radii=0.002),
            static=True,
        )
        rec.log(
            "sagittal/ground",
            rr.LineStrips2D([[[-5.0, 0.0], [5.0, 0.0]]], colors=[[120, 120, 120]], radii=0.001),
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
        indexes = [rr.TimeColumn("tick", sequence=ticks), rr.TimeColumn("t", duration=t)]
        nan = np.full(k, math.nan)
        for spec, idx in self._specs:
            data = np.stack([rows[:, i] if i >= 0 else nan for i in idx], axis=1)
            scalars = data[:, 0] if data.shape[1] == 1 else data
            self.rec.send_columns(
                spec.path, indexes=indexes, columns=rr.Scalars.columns(scalars=scalars)
            )
        for j in range(k):
            row = rows[j]
            tick = int(ticks[j])
            tj = float(t[j])
            self._step_decision(row, tick, tj)
            if self._due(tj):
                self.rec.set_time("tick", sequence=tick)
                self.rec.set_time("t", duration=tj)
                self._visual(row)
                self.visual_rows += 1
        self.rows += k
        if math.isfinite(float(t[-1])):
            self.last_t = float(t[-1])

    def _due(self, t: float) -> bool:
        if not math.isfinite(t):
            return False
        if self.visual_period_s <= 0.0:
            return True
        if t + 1e-9 < self._next_visual_t:
            return False
        # keep the average rate (the next slot is one period after this one), unless the
        # stream starts or jumps (a gap, a restart) and that slot is already past
        self._next_visual_t += self.visual_period_s
        if self._next_visual_t <= t:
            self._next_visual_t = t + self.visual_period_s
        return True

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
        v = self._v
        rec = self.rec
        g = self.geometry
        hip_x = v(row, "rs_x")
        hip_z = v(row, "rs_z") - g.shoulder_from_hip
        q = self._joints(row)
        pelvis_y = 0.0
        if q is not None and math.isfinite(hip_x) and math.isfinite(hip_z):
            sk = g.skeleton(hip_x, hip_z, q)
            pelvis_y = sk.pelvis_y
            rec.log(SKELETON, rr.LineStrips3D(list(sk.strips)))
            rec.log("world/joints", rr.Points3D(sk.joints))
            rec.log("world/soles", rr.LineStrips3D(list(sk.soles)))
            left, right = contact_soles(v(row, "support"), v(row, "support_leg"))
            on = tuple(s for s, c in zip(sk.soles, (left, right), strict=True) if c)
            poly = support_polygon(on)
            rec.log("world/support", rr.LineStrips3D([poly] if len(poly) else []))
            sg = g.sagittal(hip_x, hip_z, q)
            flip = np.array([1.0, -1.0])
            rec.log("sagittal/robot", rr.LineStrips2D([st * flip for st in sg.strips]))
        self._points(row, pelvis_y)

    def _points(self, row: FloatArray, pelvis_y: float) -> None:
        v = self._v
        rec = self.rec
        names = ("static ZMP", "desired ZMP", "CoP (measured)", "CoM on the ground")
        xs = (v(row, "zmp_static_x"), v(row, "zmp_desired_x"), v(row, "cop_x"), v(row, "com_x"))
        ys = (0.0, 0.0, v(row, "cop_y"), pelvis_y)
        colors = ([255, 0, 0], [255, 0, 255], [0, 120, 255], [0, 0, 0])
        pts, labels, cols = [], [], []
        for x, y, n, c in zip(xs, ys, names, colors, strict=True):
            if math.isfinite(x):
                pts.append([x, y if math.isfinite(y) else 0.0, 0.0])
                labels.append(n)
                cols.append(c)
        rec.log("world/zmp", rr.Points3D(pts, labels=labels, colors=cols, radii=0.006))
        lo, hi = v(row, "region_lo_x"), v(row, "region_hi_x")
        region = (
            [[[lo, 0.0, 0.0], [hi, 0.0, 0.0]]] if math.isfinite(lo) and math.isfinite(hi) else []
        )
        rec.log("world/region", rr.LineStrips3D(region, colors=[[255, 200, 0]], radii=0.003))
        rec.log(
            "sagittal/region",
            rr.LineStrips2D(
                [[[lo, 0.0], [hi, 0.0]]] if region else [], colors=[[255, 200, 0]], radii=0.004
            ),
        )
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
                    colors=[[220, 0, 0]],
                    labels=[f"f = ({f[0]:.2f}, {f[1]:.2f}) N"],
                ),
            )
            rec.log(
                "sagittal/force",
                rr.Arrows2D(
                    origins=[[rex, -rez]], vectors=[[s * f[0], -s * f[1]]], colors=[[220, 0, 0]]
                ),
            )
        p2, l2, c2 = [], [], []
        for name, x, z, c in (
            ("r_s (shoulder)", v(row, "rs_x"), v(row, "rs_z"), [0, 0, 0]),
            ("r_e (tip)", rex, rez, [220, 0, 0]),
            ("r_ed (desired tip)", v(row, "red_x"), v(row, "red_z"), [255, 120, 120]),
            ("r_w (swing ankle)", v(row, "rw_x"), v(row, "rw_z"), [0, 150, 0]),
            ("ZMP", v(row, "zmp_static_x"), 0.0, [255, 0, 0]),
            ("CoP", v(row, "cop_x"), 0.0, [0, 120, 255]),
        ):
            if math.isfinite(x) and math.isfinite(z):
                p2.append([x, -z])
                l2.append(name)
                c2.append(c)
        rec.log("sagittal/points", rr.Points2D(p2, labels=l2, colors=c2, radii=0.004))
