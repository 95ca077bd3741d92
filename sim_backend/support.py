"""Support polygon of the soles in contact, and the signed distance of a point to it.

Pure geometry on numpy arrays; used for the true centre of pressure's margin.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def box_sole_corners(xpos: FloatArray, xmat: FloatArray, size: FloatArray) -> FloatArray:
    """The four bottom corners (x, y) in m of a box geom (centre ``xpos``, rotation ``xmat``
    as 9 numbers, half sizes ``size``), projected on the floor."""
    r = np.asarray(xmat, dtype=float).reshape(3, 3)
    corners = []
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            local = np.array([sx * size[0], sy * size[1], -size[2]])
            p = xpos + r @ local
            corners.append((p[0], p[1]))
    return np.array(corners)


def convex_hull(points: FloatArray) -> FloatArray:
    """Convex hull (counter-clockwise, no repeated first point) of 2-D points (monotone chain)."""
    pts = sorted({(float(x), float(y)) for x, y in points})
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0.0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0.0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def signed_distance(hull: FloatArray, x: float, y: float) -> float:
    """Distance (m) from (x, y) to the polygon's boundary: positive inside, negative outside.
    NaN for a degenerate polygon (fewer than 3 corners) or a NaN point."""
    if len(hull) < 3 or not (math.isfinite(x) and math.isfinite(y)):
        return math.nan
    inside = True
    best = math.inf
    n = len(hull)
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
