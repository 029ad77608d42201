"""Numba kernels of the BSP process: hulls, cuts, sufficient statistics and tree growth.

Kernels take and return plain numpy arrays. The two functions here are the public entry
points for users who want the geometry; they validate their input.
"""

import numpy as np

from .hull import hull_of_points, perimeter

#: Largest coordinate magnitude the public functions take: a convex polygon inside the square
#: of half-side ``2**1019`` has edges and perimeter below ``8 * 2**1019 = 2**1022``, finite.
MAX_COORDINATE = 2.0**1019


def _as_points(points) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must have shape (k, 2), got {pts.shape}.")
    if pts.shape[0] == 0:
        raise ValueError("points must hold at least one point.")
    if not np.isfinite(pts).all():
        raise ValueError("points must be finite (no NaN or inf).")
    if np.abs(pts).max() > MAX_COORDINATE:
        raise ValueError(f"points must have magnitudes at most {MAX_COORDINATE:.3g}, so that "
                         "hull edges and perimeters are finite.")
    return np.ascontiguousarray(pts)


def convex_hull_2d(points) -> np.ndarray:
    """Indices of the convex hull's vertices, counter-clockwise.

    Andrew's monotone chain: exact duplicates and collinear points are dropped, so a single
    distinct point gives one index and collinear points give the two end points. Orientation
    tests run on the points scaled by a power of two into ``[-1, 1]``, so the result is the
    same for ``c * points`` as for ``points`` when ``c`` is a power of two, and any finite
    magnitude up to :data:`MAX_COORDINATE` works (subnormal coordinates lose precision).

    Parameters
    ----------
    points : array-like of shape (k, 2)
        Finite planar points, of magnitude at most :data:`MAX_COORDINATE` (about 5.6e306).

    Returns
    -------
    vertices : ndarray of shape (n_vertices,)
        Row indices into ``points``, counter-clockwise from the lexicographically smallest.
    """
    pts = _as_points(points)
    return hull_of_points(pts[:, 0].copy(), pts[:, 1].copy())


def hull_perimeter(points) -> float:
    """Perimeter of the convex hull of ``points`` (twice the length of a segment hull).

    Parameters
    ----------
    points : array-like of shape (k, 2)
        Finite planar points, of magnitude at most :data:`MAX_COORDINATE` (about 5.6e306).

    Returns
    -------
    perimeter : float
        Sum of the hull's edge lengths.
    """
    pts = _as_points(points)
    xs, ys = pts[:, 0].copy(), pts[:, 1].copy()
    verts = hull_of_points(xs, ys)
    return float(perimeter(xs, ys, verts, verts.shape[0]))


__all__ = ["MAX_COORDINATE", "convex_hull_2d", "hull_perimeter"]
