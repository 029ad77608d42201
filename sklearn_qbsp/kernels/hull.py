"""Planar convex hulls: Andrew's monotone chain on presorted points, perimeters, widths.

Every kernel works on index arrays into coordinate columns ``xs`` and ``ys`` so that the tree
builder can run them on a node's segment of a presorted permutation without copying points.

Orientation tests multiply every coordinate by a power of two that brings the largest magnitude
of the hull's points into ``[0.5, 1)`` before taking differences and products. The scaling is
exact (short of subnormal results), so the tests decide the same on ``c * points`` as on
``points`` when ``c`` is a power of two, and the cross products can neither overflow (to
``inf - inf = NaN``, which never pops the chain) nor underflow to zero on tiny coordinates.
Where the scaling could change no decision (magnitudes within ``2**+-250``) it is skipped.
The tests stay floating point: points within rounding of a line may be kept as vertices.
"""

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def unit_scale(largest):
    """The power of two that maps ``largest`` (a maximum of magnitudes) into ``[0.5, 1)``.

    Returns 1 for 0 (all points at the origin) and for non-finite input, which the callers'
    validation refuses before any kernel runs.
    """
    if largest == 0.0 or not np.isfinite(largest):
        return 1.0
    return math.ldexp(1.0, -math.frexp(largest)[1])


@njit(cache=True, nogil=True)
def _cross(ox, oy, ax, ay, bx, by, s):
    """Orientation of ``(o, a, b)`` on coordinates scaled by ``s`` (see the module notes)."""
    ox *= s
    oy *= s
    return (ax * s - ox) * (by * s - oy) - (ay * s - oy) * (bx * s - ox)


#: Below this many points the interior filter of :func:`monotone_chain` does not pay.
_FILTER_MIN_POINTS = 32
#: Largest magnitudes for which the orientation tests run unscaled. Coordinates up to 2**250
#: keep cross products below 2**503, far from overflow; and a power-of-two scaling changes a
#: product only if it over- or underflows, which from 2**-250 up needs both of its
#: differences below about 2**-260 of the largest coordinate, so unscaled tests decide
#: exactly as scaled ones would on any hull that is not a sliver at the limit of precision.
_UNSCALED_MIN = 2.0**-250
_UNSCALED_MAX = 2.0**250


@njit(cache=True, nogil=True)
def monotone_chain(xs, ys, order, start, end, out):
    """Hull of the points ``order[start:end]``, which must be sorted lexicographically.

    Writes the hull's point indices to ``out[:nv]`` in counter-clockwise order, starting at
    the lexicographically smallest point, and returns ``nv``. Exact duplicates and collinear
    points are dropped, so one distinct point gives one vertex and collinear points give the
    two end points. ``out`` needs room for ``end - start + 1`` entries.

    Large inputs first drop the points strictly inside the quadrilateral of the four extreme
    points (Akl-Toussaint), which keeps the order and the hull but leaves the chain few points.

    The orientation tests run on coordinates scaled by :func:`unit_scale`, and the chain
    never holds more than ``end - start`` points before its closing one, so it writes at most
    ``end - start + 1`` entries whatever rounding does.
    """
    west = order[start]
    east = order[end - 1]
    # Sorted by x: the end points hold the largest |x|.
    largest = max(abs(xs[west]), abs(xs[east]))
    if end - start < _FILTER_MIN_POINTS:
        for pos in range(start, end):
            largest = max(largest, abs(ys[order[pos]]))
        if _UNSCALED_MIN <= largest <= _UNSCALED_MAX:
            # Scaling would change no decision, and multiplying by 1 is exact.
            return _chain(xs, ys, order, start, end, out, 1.0)
        return _chain(xs, ys, order, start, end, out, unit_scale(largest))
    south = west
    north = west
    for pos in range(start, end):
        p = order[pos]
        if ys[p] < ys[south]:
            south = p
        if ys[p] > ys[north]:
            north = p
    largest = max(largest, abs(ys[south]), abs(ys[north]))
    if _UNSCALED_MIN <= largest <= _UNSCALED_MAX:
        return _filtered(xs, ys, order, start, end, out, west, east, south, north, 1.0)
    return _filtered(xs, ys, order, start, end, out, west, east, south, north,
                     unit_scale(largest))


@njit(cache=True, nogil=True)
def _filtered(xs, ys, order, start, end, out, west, east, south, north, s):
    """The chain on the points outside the extreme points' quadrilateral (orientation scale
    ``s``)."""
    kept = np.empty(end - start, dtype=order.dtype)
    # Typed int64 from the start: literal 0s would make numba compile _chain once more for
    # each combination of constants.
    n_kept = np.int64(0)
    for pos in range(start, end):
        p = order[pos]
        px = xs[p]
        py = ys[p]
        inside = (_cross(xs[west], ys[west], xs[south], ys[south], px, py, s) > 0.0
                  and _cross(xs[south], ys[south], xs[east], ys[east], px, py, s) > 0.0
                  and _cross(xs[east], ys[east], xs[north], ys[north], px, py, s) > 0.0
                  and _cross(xs[north], ys[north], xs[west], ys[west], px, py, s) > 0.0)
        if not inside:
            kept[n_kept] = p
            n_kept += 1
    return _chain(xs, ys, kept, np.int64(0), n_kept, out, s)


@njit(cache=True, nogil=True)
def _chain(xs, ys, order, start, end, out, s):
    """Andrew's monotone chain proper (see :func:`monotone_chain`), orientation scale ``s``.

    Before each push of the upper chain the stack holds distinct points, so with consistent
    orientation tests it has at most ``end - start`` entries; popping whenever it has more
    (which exact tests never trigger) bounds the writes to ``out[:end - start + 1]`` even if
    rounding made the tests inconsistent.
    """
    room = end - start
    k = 0
    prev = -1
    for pos in range(start, end):
        p = order[pos]
        if prev >= 0 and xs[p] == xs[prev] and ys[p] == ys[prev]:
            continue
        prev = p
        while k >= 2 and _cross(xs[out[k - 2]], ys[out[k - 2]], xs[out[k - 1]],
                                ys[out[k - 1]], xs[p], ys[p], s) <= 0.0:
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
        while k >= lower and (k > room or _cross(xs[out[k - 2]], ys[out[k - 2]],
                                                 xs[out[k - 1]], ys[out[k - 1]], xs[p],
                                                 ys[p], s) <= 0.0):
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
