"""Support polygon of the soles in contact, and the signed distance of a point to it.

Plain-float geometry (a handful of points per tick: cheaper than numpy's per-call cost); used for
the true centre of pressure's margin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Point = tuple[float, float]


def box_sole_corners(
    xpos: Sequence[float], xmat: Sequence[float], size: Sequence[float]
) -> list[Point]:
    """The four bottom corners (x, y) in m of a box geom (centre ``xpos``, rotation ``xmat`` as
    9 numbers, row-major, half sizes ``size``), projected on the floor."""
    r0, r1, r2, r3, r4, r5 = (float(v) for v in xmat[:6])
    cx, cy = float(xpos[0]), float(xpos[1])
    sx, sy, sz = float(size[0]), float(size[1]), float(size[2])
    corners = []
    for a in (-sx, sx):
        for b in (-sy, sy):
            corners.append((cx + r0 * a + r1 * b - r2 * sz, cy + r3 * a + r4 * b - r5 * sz))
    return corners


def _cross(o: Point, a: Point, b: Point) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def convex_hull(points: Sequence[Point]) -> list[Point]:
    """Convex hull (counter-clockwise, no repeated first point) of 2-D points (monotone chain)."""
    pts = sorted(set(points))
    if len(pts) <= 2:
        return list(pts)
    lower: list[Point] = []
    for p in pts:
        while len(lower) >= 2 and _cross(lower[-2], lower[-1], p) <= 0.0:
            lower.pop()
        lower.append(p)
    upper: list[Point] = []
    for p in reversed(pts):
        while len(upper) >= 2 and _cross(upper[-2], upper[-1], p) <= 0.0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


def signed_distance(hull: Sequence[Point], x: float, y: float) -> float:
    """Distance (m) from (x, y) to the polygon's boundary: positive inside, negative outside.
    NaN for a degenerate polygon (fewer than 3 corners) or a NaN point."""
    n = len(hull)
    if n < 3 or not (math.isfinite(x) and math.isfinite(y)):
        return math.nan
    inside = True
    best = math.inf
    for i in range(n):
        ax, ay = hull[i]
        bx, by = hull[(i + 1) % n]
        ex, ey = bx - ax, by - ay
        # counter-clockwise: inside is on the left of every edge
        if ex * (y - ay) - ey * (x - ax) < 0.0:
            inside = False
        length2 = ex * ex + ey * ey
        s = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((x - ax) * ex + (y - ay) * ey) / length2))
        best = min(best, math.hypot(x - (ax + s * ex), y - (ay + s * ey)))
    return best if inside else -best
