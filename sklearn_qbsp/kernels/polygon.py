"""Bounded hulls: the outer polygon given by support values in ``K`` fixed directions.

A node's points on a feature pair are summarised by ``h[m] = max_i (x_i cos phi_m + y_i sin
phi_m)`` for the ``K = N_DIRECTIONS`` directions ``phi_m = 2 pi m / K``. The polygon ``{z :
z . u_m <= h[m] for all m}`` contains the points' convex hull ``C`` and has at most ``K``
vertices; every one of its constraints touches ``C``, so its vertex ``v_m`` is where the lines
``m`` and ``m + 1`` meet. Adding a point, merging two polygons and testing a point cost
``O(K)``, whatever the geometry of the data (on a circle every point is a vertex of the exact
hull, here there are never more than ``K``).

Error bounds (``delta = 2 pi / K``), proved in docs/algorithm.rst ("Bounded hulls"):

- perimeter: ``P(C) <= P(polygon) = 2 tan(delta / 2) sum_m h[m] <= P(C) / cos(pi / K)``
  (0.0196 relative at ``K = 16``);
- widths: ``w_C(t) <= w_polygon(t) <= w_C(t) + tan(pi / K) diam(C)`` in every direction, and
  the widths' integral over ``t`` exceeds ``C``'s by at most the perimeter's excess.

The BSP process may run on any domain that contains the data's hull: by its self-consistency,
its restriction to the hull is the process on the hull, so a cut of the polygon that misses
every point is a no-op (time passes, nothing is cut) and the cuts that split the points have
exactly the law they have on the exact hull.

Axis directions are exact (``cos`` and ``sin`` are 0 or +-1 there), so the polygon's range on
each feature is the points' range. ``K`` is a multiple of 4 for that reason.
"""

import numpy as np
from numba import njit

#: Number of support directions ``K`` of a bounded hull.
N_DIRECTIONS = 16


def _directions(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Cosines and sines of ``2 pi m / k``, exact on the axes."""
    m = np.arange(k)
    cos = np.cos(2.0 * np.pi * m / k)
    sin = np.sin(2.0 * np.pi * m / k)
    quarter = k // 4
    for a, (c, s) in enumerate(((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))):
        cos[a * quarter] = c
        sin[a * quarter] = s
    return cos, sin


#: The directions' cosines and sines (numba freezes these module arrays into the kernels).
DIR_COS, DIR_SIN = _directions(N_DIRECTIONS)
#: ``sin(delta)`` and ``cos(delta)`` of the angle between consecutive directions.
_SIN_STEP = float(np.sin(2.0 * np.pi / N_DIRECTIONS))
_COS_STEP = float(np.cos(2.0 * np.pi / N_DIRECTIONS))
#: Largest ratio of a bounded hull's perimeter to the exact hull's, ``1 / cos(pi / K)``.
PERIMETER_BOUND = float(1.0 / np.cos(np.pi / N_DIRECTIONS))
#: Largest excess of a bounded hull's width over the exact hull's, per unit of its diameter.
WIDTH_BOUND = float(np.tan(np.pi / N_DIRECTIONS))


@njit(cache=True, nogil=True)
def empty_supports(out):
    """An empty polygon: every support value ``-inf`` (the first point sets them)."""
    out[:] = -np.inf


@njit(cache=True, nogil=True)
def add_point(h, px, py):
    """Grow the support values ``h`` (in place) to include the point ``(px, py)``."""
    for m in range(h.shape[0]):
        v = px * DIR_COS[m] + py * DIR_SIN[m]
        if v > h[m]:
            h[m] = v


@njit(cache=True, nogil=True)
def supports_of(xs, ys, idx, start, end, out):
    """Support values of the points ``idx[start:end]`` of columns ``xs, ys`` into ``out``."""
    out[:] = -np.inf
    for pos in range(start, end):
        add_point(out, xs[idx[pos]], ys[idx[pos]])


@njit(cache=True, nogil=True)
def contains(h, px, py):
    """Whether the point lies in the closed polygon of ``h``."""
    for m in range(h.shape[0]):
        if px * DIR_COS[m] + py * DIR_SIN[m] > h[m]:
            return False
    return True


@njit(cache=True, nogil=True)
def edge_length(h, m):
    """Length of the polygon's edge on line ``m`` (0 for a constraint that only touches it)."""
    k = h.shape[0]
    length = (h[(m - 1) % k] + h[(m + 1) % k] - 2.0 * h[m] * _COS_STEP) / _SIN_STEP
    # Rounding can leave a touching constraint a hair negative; it is an empty edge.
    return max(length, 0.0)


@njit(cache=True, nogil=True)
def perimeter(h):
    """Perimeter of the polygon of ``h`` (twice the length of a segment, 0 for a point)."""
    total = 0.0
    for m in range(h.shape[0]):
        total += edge_length(h, m)
    return total


@njit(cache=True, nogil=True)
def vertices(h, vx, vy):
    """The polygon's vertices, counter-clockwise: ``v_m`` on lines ``m`` and ``m + 1``."""
    k = h.shape[0]
    for m in range(k):
        n = (m + 1) % k
        vx[m] = (h[m] * DIR_SIN[n] - h[n] * DIR_SIN[m]) / _SIN_STEP
        vy[m] = (DIR_COS[m] * h[n] - DIR_COS[n] * h[m]) / _SIN_STEP


@njit(cache=True, nogil=True)
def projection_range(h, ct, st):
    """``(lo, hi)`` of the polygon projected on the direction ``(ct, st)``."""
    k = h.shape[0]
    lo = np.inf
    hi = -np.inf
    for m in range(k):
        n = (m + 1) % k
        v = ((h[m] * DIR_SIN[n] - h[n] * DIR_SIN[m]) * ct
             + (DIR_COS[m] * h[n] - DIR_COS[n] * h[m]) * st) / _SIN_STEP
        lo = min(lo, v)
        hi = max(hi, v)
    return lo, hi


@njit(cache=True, nogil=True)
def clipped(h, ct, st, u, keep_below, out):
    """Support values of the polygon of ``h`` cut by the line ``z . (ct, st) = u``, on the side
    ``<= u`` (``keep_below``) or ``> u``; returns False (and leaves ``out`` as ``h``) when that
    side holds none of the polygon.

    Sutherland-Hodgman against one half-plane: the clipped polygon has at most ``K + 1``
    vertices, and its support values bound it from outside.
    """
    k = h.shape[0]
    vx = np.empty(k)
    vy = np.empty(k)
    vertices(h, vx, vy)
    sign = 1.0 if keep_below else -1.0
    out[:] = -np.inf
    kept = 0
    for m in range(k):
        n = (m + 1) % k
        a = sign * (vx[m] * ct + vy[m] * st - u)
        b = sign * (vx[n] * ct + vy[n] * st - u)
        if a <= 0.0:
            add_point(out, vx[m], vy[m])
            kept += 1
        if (a < 0.0 < b) or (b < 0.0 < a):
            f = a / (a - b)
            add_point(out, vx[m] + f * (vx[n] - vx[m]), vy[m] + f * (vy[n] - vy[m]))
            kept += 1
    if kept == 0:
        out[:] = h
        return False
    # The clipped polygon lies inside the original: rounding must not make it larger.
    for m in range(k):
        out[m] = min(out[m], h[m])
    return True
