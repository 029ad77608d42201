"""Planar convex hulls (SPEC section 2) against Qhull (``scipy.spatial.ConvexHull``).

Qhull reports the vertices of a 2-D hull counter-clockwise and, by default, keeps no collinear
points on the edges, which is what Andrew's monotone chain here does too. Qhull cannot handle
fewer than three distinct points or collinear inputs; those degenerate cases are checked against
their closed forms (one vertex and perimeter 0; two end points and perimeter 2 x length).
"""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from sklearn_qbsp.kernels import MAX_COORDINATE, convex_hull_2d, hull_perimeter
from sklearn_qbsp.kernels.hull import monotone_chain


def _from_lexmin(coords):
    """Rotate a cyclic sequence of vertices so that it starts at the lexicographic minimum."""
    start = np.lexsort((coords[:, 1], coords[:, 0]))[0]
    return np.roll(coords, -start, axis=0)


def _qhull(points):
    """Qhull's hull of the distinct points: vertex coordinates from the lexicographic minimum,
    counter-clockwise, and the perimeter (``ConvexHull.area`` in 2-D)."""
    unique = np.unique(points, axis=0)
    hull = ConvexHull(unique)
    return _from_lexmin(unique[hull.vertices]), hull.area


def _cross(o, a, b):
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (
        b[..., 0] - o[..., 0])


def _assert_strictly_ccw(coords):
    """Positive signed area and a strict left turn at every vertex."""
    assert coords.shape[0] >= 3
    x, y = coords[:, 0], coords[:, 1]
    signed_area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert signed_area > 0.0
    turns = _cross(coords, np.roll(coords, -1, axis=0), np.roll(coords, -2, axis=0))
    assert np.all(turns > 0.0)


def _assert_contains(points, coords, tol):
    """Every point lies on the left of, or on, every directed edge."""
    a = coords
    b = np.roll(coords, -1, axis=0)
    side = _cross(a[None, :, :], b[None, :, :], points[:, None, :])
    assert side.min() >= -tol


def _cloud(kind, n, seed):
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        return rng.uniform(-3.0, 5.0, size=(n, 2))
    if kind == "gaussian":
        return rng.normal(size=(n, 2)) * [4.0, 0.5] + [10.0, -2.0]
    if kind == "small_grid":  # 25 sites: heavy duplication, collinear points on every edge
        return rng.integers(0, 5, size=(n, 2)).astype(np.float64)
    if kind == "wide_grid":
        return rng.integers(-20, 21, size=(n, 2)).astype(np.float64)
    if kind == "disc_grid":  # integer points of a disc: long runs of collinear boundary points
        pts = rng.integers(-15, 16, size=(n, 2)).astype(np.float64)
        return pts[np.hypot(pts[:, 0], pts[:, 1]) <= 15.0]
    if kind == "circle":  # every point is a vertex
        angle = np.sort(rng.uniform(0.0, 2.0 * np.pi, size=n))
        return np.column_stack((np.cos(angle), np.sin(angle))) * 7.0
    raise AssertionError(kind)


CLOUDS = [(kind, n, seed)
          for kind, sizes in [("uniform", (3, 4, 10, 100, 1000, 20000)),
                              ("gaussian", (5, 50, 500, 5000)),
                              ("small_grid", (50, 500, 5000)),
                              ("wide_grid", (30, 300, 3000)),
                              ("disc_grid", (400, 4000)),
                              ("circle", (10, 300))]
          for n in sizes for seed in (0, 1, 2)]


@pytest.mark.parametrize(("kind", "n", "seed"), CLOUDS)
def test_matches_qhull(kind, n, seed):
    points = _cloud(kind, n, seed)
    verts = convex_hull_2d(points)
    assert np.issubdtype(verts.dtype, np.integer)
    assert np.unique(verts).shape[0] == verts.shape[0]
    assert verts.min() >= 0 and verts.max() < points.shape[0]

    ours = points[verts]
    expected, expected_perimeter = _qhull(points)
    # Starts at the lexicographically smallest point, as documented, then follows Qhull's cycle.
    np.testing.assert_array_equal(ours, expected)
    np.testing.assert_allclose(hull_perimeter(points), expected_perimeter, rtol=1e-12)

    _assert_strictly_ccw(ours)
    scale = np.ptp(points, axis=0).max()
    exact = kind.endswith("grid")
    _assert_contains(points, ours, tol=0.0 if exact else 1e-12 * scale * scale)


def test_accepts_lists_and_integers():
    points = [[0, 0], [2, 0], [1, 1], [2, 2], [0, 2], [1, 0]]
    np.testing.assert_array_equal(convex_hull_2d(points), [0, 1, 3, 4])
    assert hull_perimeter(points) == pytest.approx(8.0, rel=1e-15)


def test_square_grid_keeps_only_corners():
    g = np.arange(10.0)
    points = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    coords = points[convex_hull_2d(points)]
    np.testing.assert_array_equal(coords, [[0, 0], [9, 0], [9, 9], [0, 9]])
    assert hull_perimeter(points) == pytest.approx(36.0, rel=1e-15)


def test_single_point():
    points = np.array([[1.5, -2.0]])
    np.testing.assert_array_equal(convex_hull_2d(points), [0])
    assert hull_perimeter(points) == 0.0


def test_all_points_identical():
    points = np.tile([[3.25, -7.5]], (9, 1))
    verts = convex_hull_2d(points)
    assert verts.shape == (1,)
    assert 0 <= verts[0] < 9
    assert hull_perimeter(points) == 0.0


@pytest.mark.parametrize("reverse", [False, True])
def test_two_distinct_points(reverse):
    points = np.array([[0.5, 1.0], [3.5, 5.0]])
    if reverse:
        points = points[::-1].copy()
    verts = convex_hull_2d(points)
    # Lexicographically smallest first.
    np.testing.assert_array_equal(points[verts], [[0.5, 1.0], [3.5, 5.0]])
    assert hull_perimeter(points) == pytest.approx(10.0, rel=1e-15)


def test_two_distinct_points_with_duplicates():
    rng = np.random.default_rng(3)
    points = np.array([[-1.0, 2.0], [4.0, 14.0]])[rng.integers(0, 2, size=40)]
    points[:2] = [[4.0, 14.0], [-1.0, 2.0]]  # both present
    verts = convex_hull_2d(points)
    np.testing.assert_array_equal(points[verts], [[-1.0, 2.0], [4.0, 14.0]])
    assert hull_perimeter(points) == pytest.approx(26.0, rel=1e-15)


@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0), (3.0, -1.0), (-2.0, 5.0),
                                       (0.25, 0.125)])
def test_exactly_collinear_points(direction):
    """Collinear points that floating point represents exactly: only the two end points."""
    rng = np.random.default_rng(4)
    steps = rng.integers(-6, 11, size=60).astype(np.float64)
    steps[:2] = [-6.0, 10.0]
    d = np.array(direction)
    points = np.array([1.0, -3.0]) + steps[:, None] * d
    ends = points[[np.argmin(steps), np.argmax(steps)]]
    ends = ends[np.lexsort((ends[:, 1], ends[:, 0]))]
    verts = convex_hull_2d(points)
    np.testing.assert_array_equal(points[verts], ends)
    assert hull_perimeter(points) == pytest.approx(2.0 * 16.0 * np.hypot(*d), rel=1e-14)


def test_inexactly_collinear_points():
    """Points on a line that floating point cannot represent exactly.

    The orientation test is floating point, so rounding may leave points off the line by an ulp
    and keep them as (flat) vertices; only the geometry is asserted: the two end points are
    vertices, every vertex is on the line to rounding, and the perimeter is 2 x span.
    """
    s = np.linspace(0.0, 1.0, 50)
    points = np.column_stack((0.1 + 0.3 * s, 0.2 + 0.7 * s))
    coords = points[convex_hull_2d(points)]
    np.testing.assert_array_equal(coords[0], points[0])
    assert any(np.array_equal(c, points[-1]) for c in coords)
    off_line = 0.7 * (coords[:, 0] - 0.1) - 0.3 * (coords[:, 1] - 0.2)
    np.testing.assert_allclose(off_line, 0.0, atol=1e-14)
    assert hull_perimeter(points) == pytest.approx(2.0 * np.hypot(0.3, 0.7), rel=1e-12)


BAD_INPUTS = [
    (np.array([[0.0, 0.0], [np.nan, 1.0], [1.0, 1.0]]), "finite|nan"),
    (np.array([[0.0, 0.0], [1.0, np.inf], [1.0, 1.0]]), "finite|inf"),
    (np.array([[-np.inf, 0.0]]), "finite|inf"),
    (np.zeros((4, 3)), "shape"),
    (np.zeros((4, 1)), "shape"),
    (np.zeros(4), "shape"),
    (np.zeros(2), "shape"),
    (np.zeros((2, 2, 2)), "shape"),
    (np.empty((0, 2)), "at least one|empty"),
]


@pytest.mark.parametrize("func", [convex_hull_2d, hull_perimeter])
@pytest.mark.parametrize(("points", "message"), BAD_INPUTS)
def test_invalid_input_raises(func, points, message):
    with pytest.raises(ValueError, match=f"(?i){message}"):
        func(points)


@pytest.mark.parametrize("order_dtype", [np.int32, np.int64])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_monotone_chain_on_presorted_segment(order_dtype, seed):
    """The tree builder's kernel on one node's segment of a partitioned, presorted permutation
    gives the public function's hull of that node's points, in the same point indices."""
    rng = np.random.default_rng(seed)
    n = 400
    points = np.round(rng.normal(size=(n, 2)), 1)  # rounding makes duplicates and collinear runs
    xs = np.ascontiguousarray(points[:, 0])
    ys = np.ascontiguousarray(points[:, 1])
    groups = np.split(rng.permutation(n), [120, 170, 390])  # the last node has 10 points
    segments = []
    for g in groups:
        g = np.sort(g)  # a stable presort keeps ties in index order, as presort() does
        segments.append(g[np.lexsort((ys[g], xs[g]))])
    order = np.concatenate(segments).astype(order_dtype)
    bounds = np.cumsum([0] + [s.shape[0] for s in segments])
    for start, end, subset in zip(bounds[:-1], bounds[1:], segments, strict=True):
        room = end - start + 1
        out = np.full(room + 8, -7, dtype=np.int64)
        nv = monotone_chain(xs, ys, order, start, end, out)
        assert np.all(out[room:] == -7)  # wrote nothing past the documented room
        np.testing.assert_array_equal(out[:nv], subset[convex_hull_2d(points[subset])])
        np.testing.assert_array_equal(points[out[:nv]], _qhull(points[subset])[0])


# Magnitudes from 1e-300 to 1e300. Qhull's default tolerances fail on tiny inputs (its initial
# simplex looks flat against absolute round-off), so the reference runs with 'QbB', which scales
# the input to the unit box first; its vertices are reported in the input's indices.
SCALES = [1e-300, 1e-200, 1e-100, 1e-13, 1e13, 1e100, 1e200, 1e300]
SCALED_CLOUDS = [("uniform", 10, 0), ("gaussian", 20, 1), ("circle", 25, 2),  # unfiltered
                 ("uniform", 1000, 0), ("uniform", 20000, 1), ("gaussian", 50, 2),
                 ("gaussian", 5000, 0), ("circle", 300, 1)]


def _perimeter_of(coords):
    """Reference perimeter of a closed polygon: correctly rounded edges summed exactly."""
    edges = np.hypot(*(np.roll(coords, -1, axis=0) - coords).T)
    return math.fsum(edges)


def _perimeter_rtol(nv):
    """Bound on the relative gap between :func:`hull_perimeter` and :func:`_perimeter_of`.

    An edge is ``hypot`` of two correctly rounded differences: relative error at most 2u
    (u = eps / 2) for the differences and 1u for ``hypot``, 3u in all, in both functions. The
    reference then sums exactly; the kernel sums ``nv`` positive terms left to right, adding at
    most ``(nv - 1) u``. So the gap is at most ``(nv + 5) u``; the test allows twice that.
    """
    return (nv + 5) * np.finfo(float).eps


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize(("kind", "n", "seed"), SCALED_CLOUDS)
def test_matches_qhull_at_any_magnitude(kind, n, seed, scale):
    points = _cloud(kind, n, seed) * scale
    verts = convex_hull_2d(points)
    qhull = ConvexHull(points, qhull_options="QbB")
    np.testing.assert_array_equal(np.sort(verts), np.sort(qhull.vertices))
    _assert_strictly_ccw(points[verts] / scale)
    reference = _perimeter_of(points[qhull.vertices])
    np.testing.assert_allclose(hull_perimeter(points), reference,
                               rtol=_perimeter_rtol(verts.shape[0]))


@pytest.mark.parametrize("exponent", [-990, -500, -60, 60, 500, 1000])
@pytest.mark.parametrize("n", [20, 500])
@pytest.mark.parametrize("kind", ["uniform", "small_grid", "disc_grid", "circle"])
def test_power_of_two_scale_changes_nothing(kind, n, exponent):
    """The orientation tests scale by a power of two, so ``2**e * points`` (exact) gives the
    very same vertices as ``points``, grids with their collinear edges included."""
    points = _cloud(kind, n, 3)
    scaled = points * 2.0**exponent
    np.testing.assert_array_equal(convex_hull_2d(scaled), convex_hull_2d(points))
    assert hull_perimeter(scaled) == hull_perimeter(points) * 2.0**exponent


def test_huge_coordinates_do_not_write_out_of_bounds():
    """Issue 11: at 1e200 the unscaled cross products were inf - inf = NaN, the chain never
    popped and wrote 32 "vertices" of 31 points past its buffer."""
    points = np.random.default_rng(0).normal(size=(31, 2)) * 1e200
    verts = convex_hull_2d(points)
    assert verts.shape[0] <= 31
    qhull = ConvexHull(points, qhull_options="QbB")
    np.testing.assert_array_equal(np.sort(verts), np.sort(qhull.vertices))
    xs = np.ascontiguousarray(points[:, 0])
    ys = np.ascontiguousarray(points[:, 1])
    order = np.lexsort((ys, xs))
    out = np.full(31 + 1 + 8, -7, dtype=np.int64)
    nv = monotone_chain(xs, ys, order, 0, 31, out)
    assert np.all(out[32:] == -7)
    np.testing.assert_array_equal(out[:nv], verts)


@pytest.mark.parametrize("value", [2.0**1020, -1e308, np.finfo(float).max])
@pytest.mark.parametrize("func", [convex_hull_2d, hull_perimeter])
def test_refuses_coordinates_past_the_limit(func, value):
    with pytest.raises(ValueError, match="magnitudes at most"):
        func(np.array([[0.0, 0.0], [value, 1.0], [1.0, 1.0]]))
    func(np.array([[0.0, 0.0], [MAX_COORDINATE, 1.0], [1.0, -MAX_COORDINATE]]))


def test_kernels_stay_in_bounds_under_numba_boundscheck(tmp_path):
    """Every hull test again in a fresh process with NUMBA_BOUNDSCHECK=1, where an index out of
    bounds raises IndexError instead of corrupting memory. numba reads the variable at import
    and caches compiled code without the checks, hence a fresh process and cache directory."""
    env = {**os.environ, "NUMBA_BOUNDSCHECK": "1", "NUMBA_CACHE_DIR": str(tmp_path)}
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__,
         "-k", "not boundscheck"],
        cwd=Path(__file__).resolve().parents[1], env=env, capture_output=True, text=True,
        timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
