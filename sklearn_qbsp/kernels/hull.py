"""Planar convex hulls: Andrew's monotone chain on presorted points, perimeters, widths.

Every kernel works on index arrays into coordinate columns ``xs`` and ``ys`` so that the tree
builder can run them on a node's segment of a presorted permutation without copying points.
"""

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _cross(ox, oy, ax, ay, bx, by):
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


#: Below this many points the interior filter of :func:`monotone_chain` does not pay.
_FILTER_MIN_POINTS = 32


@njit(cache=True, nogil=True)
def monotone_chain(xs, ys, order, start, end, out):
    """Hull of the points ``order[start:end]``, which must be sorted lexicographically.

    Writes the hull's point indices to ``out[:nv]`` in counter-clockwise order, starting at
    the lexicographically smallest point, and returns ``nv``. Exact duplicates and collinear
    points are dropped, so one distinct point gives one vertex and collinear points give the
    two end points. ``out`` needs room for ``end - start + 1`` entries.

    Large inputs first drop the points strictly inside the quadrilateral of the four extreme
    points (Akl-Toussaint), which keeps the order and the hull but leaves the chain few points.
    """
    if end - start < _FILTER_MIN_POINTS:
        return _chain(xs, ys, order, start, end, out)
    west = order[start]
    east = order[end - 1]
    south = west
    north = west
    for pos in range(start, end):
        p = order[pos]
        if ys[p] < ys[south]:
            south = p
        if ys[p] > ys[north]:
            north = p
    kept = np.empty(end - start, dtype=order.dtype)
    n_kept = 0
    for pos in range(start, end):
        p = order[pos]
        px = xs[p]
        py = ys[p]
        inside = (_cross(xs[west], ys[west], xs[south], ys[south], px, py) > 0.0
                  and _cross(xs[south], ys[south], xs[east], ys[east], px, py) > 0.0
                  and _cross(xs[east], ys[east], xs[north], ys[north], px, py) > 0.0
                  and _cross(xs[north], ys[north], xs[west], ys[west], px, py) > 0.0)
        if not inside:
            kept[n_kept] = p
            n_kept += 1
    return _chain(xs, ys, kept, 0, n_kept, out)


@njit(cache=True, nogil=True)
def _chain(xs, ys, order, start, end, out):
    """Andrew's monotone chain proper (see :func:`monotone_chain`)."""
    k = 0
    prev = -1
    for pos in range(start, end):
        p = order[pos]
        if prev >= 0 and xs[p] == xs[prev] and ys[p] == ys[prev]:
            continue
        prev = p
        while k >= 2 and _cross(xs[out[k - 2]], ys[out[k - 2]], xs[out[k - 1]],
                                ys[out[k - 1]], xs[p], ys[p]) <= 0.0:
            k -= 1
        out[k] = p
        k += 1
    if k <= 1:
        return k
    lower = k + 1
    prev = order[end - 1]
    for pos in range(end - 2, start - 1, -1):
        p = order[pos]
        if prev >= 0 and xs[p] == xs[prev] and ys[p] == ys[prev]:
            continue
        prev = p
        while k >= lower and _cross(xs[out[k - 2]], ys[out[k - 2]], xs[out[k - 1]],
                                    ys[out[k - 1]], xs[p], ys[p]) <= 0.0:
            k -= 1
        out[k] = p
        k += 1
    return k - 1


@njit(cache=True, nogil=True)
def perimeter(xs, ys, verts, nv):
    """Perimeter of the closed polygon ``verts[:nv]`` (twice the length for a segment)."""
    total = 0.0
    for a in range(nv):
        b = verts[(a + 1) % nv]
        total += np.hypot(xs[b] - xs[verts[a]], ys[b] - ys[verts[a]])
    return total


@njit(cache=True, nogil=True)
def lexsort_indices(xs, ys, idx):
    """Sort the point indices ``idx`` in place by (x, y); used for small merged vertex sets."""
    keys = np.empty(idx.shape[0])
    for a in range(idx.shape[0]):
        keys[a] = ys[idx[a]]
    o = np.argsort(keys, kind="mergesort")
    tmp = idx[o]
    for a in range(idx.shape[0]):
        keys[a] = xs[tmp[a]]
    o = np.argsort(keys, kind="mergesort")
    for a in range(idx.shape[0]):
        idx[a] = tmp[o[a]]


@njit(cache=True, nogil=True)
def hull_of_points(xs, ys):
    """Hull vertex indices (counter-clockwise) of all points ``(xs[i], ys[i])``."""
    order = np.arange(xs.shape[0])
    lexsort_indices(xs, ys, order)
    out = np.empty(xs.shape[0] + 1, dtype=np.int64)
    nv = monotone_chain(xs, ys, order, 0, xs.shape[0], out)
    return out[:nv].copy()


@njit(cache=True, nogil=True)
def width(vx, vy, cos_t, sin_t):
    """Width of the vertex set ``(vx, vy)`` in the direction ``(cos_t, sin_t)``."""
    lo = np.inf
    hi = -np.inf
    for a in range(vx.shape[0]):
        p = vx[a] * cos_t + vy[a] * sin_t
        lo = min(lo, p)
        hi = max(hi, p)
    return hi - lo
