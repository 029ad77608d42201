"""Bounded hulls (support values in K directions) against scipy's Qhull, the direction sampler
on them, and the extension's no-op events.

The stated bounds (``sklearn_qbsp.kernels.polygon``): the bounded hull contains the exact hull,
its perimeter is at most ``PERIMETER_BOUND`` times the exact one's, and its width in every
direction exceeds the exact width by at most ``WIDTH_BOUND`` times the exact hull's diameter.
"""

import numpy as np
import pytest
from numba import njit
from scipy import stats
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from sklearn_qbsp.kernels._arrays import DenseTree, Points
from sklearn_qbsp.kernels.cut import sample_direction
from sklearn_qbsp.kernels.online import OK, extend
from sklearn_qbsp.kernels.polygon import (
    DIR_COS,
    DIR_SIN,
    N_DIRECTIONS,
    PERIMETER_BOUND,
    WIDTH_BOUND,
    add_point,
    clipped,
    contains,
    perimeter,
    projection_range,
    supports_of,
    vertices,
)

P_MIN = 1e-3  # fixed before any result was seen, as in test_direction_sampler.py
RNG_SEED = 20261218


def _cloud(kind, n, seed):
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        return rng.uniform(-1, 1, size=(n, 2))
    if kind == "gaussian":
        return rng.normal(size=(n, 2)) * [3.0, 0.2] @ [[0.8, 0.6], [-0.6, 0.8]]
    if kind == "grid":
        side = int(np.sqrt(n))
        g = np.arange(side, dtype=float)
        return np.array(np.meshgrid(g, 0.5 * g)).reshape(2, -1).T
    if kind == "circle":
        t = rng.uniform(0, 2 * np.pi, n)
        return np.column_stack((np.cos(t), np.sin(t))) * 5.0 + [2.0, -1.0]
    if kind == "segment":
        return np.outer(rng.uniform(0, 1, n), [np.cos(0.3), np.sin(0.3)])
    raise ValueError(kind)


CLOUDS = [(kind, n, seed) for kind in ("uniform", "gaussian", "grid", "circle", "segment")
          for n, seed in ((50, 0), (2000, 1))]


def _supports(points):
    h = np.empty(N_DIRECTIONS)
    xs, ys = np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1])
    supports_of(xs, ys, np.arange(len(points)), 0, len(points), h)
    return h


def _polygon(h):
    vx, vy = np.empty(N_DIRECTIONS), np.empty(N_DIRECTIONS)
    vertices(h, vx, vy)
    return np.column_stack((vx, vy))


def _exact_perimeter(points):
    if np.linalg.matrix_rank(points - points[0]) < 2:
        return 2.0 * pdist(points).max()  # a segment: twice its length
    return ConvexHull(points).area  # in 2-D, Qhull's "area" is the perimeter


def _widths(points, t):
    proj = np.outer(np.cos(t), points[:, 0]) + np.outer(np.sin(t), points[:, 1])
    return proj.max(axis=1) - proj.min(axis=1)


@pytest.mark.parametrize(("kind", "n", "seed"), CLOUDS)
def test_bounded_hull_against_qhull(kind, n, seed):
    points = _cloud(kind, n, seed)
    h = _supports(points)
    scale = np.abs(points).max()
    # Support values are attained (to rounding of the projections, which numpy's product
    # sums in another order): the polygon is the smallest with these edge normals.
    np.testing.assert_allclose(h, (points @ np.vstack((DIR_COS, DIR_SIN))).max(axis=0),
                               rtol=0, atol=4 * np.finfo(float).eps * scale)
    exact = _exact_perimeter(points)
    assert exact * (1 - 1e-12) <= perimeter(h) <= PERIMETER_BOUND * exact * (1 + 1e-12)
    polygon = _polygon(h)
    assert all(contains(h + 1e-12 * scale, x, y) for x, y in points)
    # Widths in 720 directions, from the polygon's vertices and from the raw points.
    t = np.linspace(0, np.pi, 720, endpoint=False)
    exact_w = _widths(points, t)
    bounded_w = _widths(polygon, t)
    diameter = pdist(points).max()
    assert np.all(bounded_w >= exact_w - 1e-9 * diameter)
    assert np.all(bounded_w <= exact_w + WIDTH_BOUND * diameter + 1e-9 * diameter)
    for ct, st, w in zip(np.cos(t[::40]), np.sin(t[::40]), bounded_w[::40], strict=True):
        lo, hi = projection_range(h, ct, st)
        assert hi - lo == pytest.approx(w, rel=1e-9, abs=1e-12 * scale)


@pytest.mark.parametrize("kind", ["uniform", "circle", "grid"])
def test_adding_points_and_merging_give_the_union_polygon(kind):
    points = _cloud(kind, 400, 3)
    h = _supports(points[:1])
    for x, y in points[1:]:
        add_point(h, x, y)
    np.testing.assert_array_equal(h, _supports(points))
    merged = np.maximum(_supports(points[:150]), _supports(points[150:]))
    np.testing.assert_array_equal(merged, h)


def test_point_and_segment_polygons():
    h = _supports(np.array([[1.5, -2.0]]))
    assert perimeter(h) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(_polygon(h), np.tile([1.5, -2.0], (N_DIRECTIONS, 1)), atol=1e-12)
    # An axis-aligned segment is exact: its directions are among the K.
    h = _supports(np.array([[0.0, 0.0], [3.0, 0.0]]))
    assert perimeter(h) == pytest.approx(6.0, rel=1e-12)


@pytest.mark.parametrize("scale", [1e-300, 1.0, 1e300])
def test_polygon_kernels_at_any_magnitude(scale):
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]) * scale
    h = _supports(square)
    assert contains(h, 0.5 * scale, 0.25 * scale)
    assert contains(h, scale, 0.5 * scale)  # on an edge
    assert not contains(h, 1.5 * scale, 0.5 * scale)
    assert perimeter(h) / scale == pytest.approx(4.0, rel=1e-12)
    add_point(h, 2.0 * scale, 0.5 * scale)
    assert np.isfinite(perimeter(h)) and perimeter(h) > 4.0 * scale


@pytest.mark.parametrize("keep_below", [True, False])
@pytest.mark.parametrize("kind", ["uniform", "circle"])
def test_clipped_polygon_holds_the_points_on_its_side(kind, keep_below):
    points = _cloud(kind, 1000, 4)
    h = _supports(points)
    ct, st, u = np.cos(0.7), np.sin(0.7), 0.3 * float(np.abs(points).max())
    out = np.empty(N_DIRECTIONS)
    assert clipped(h, ct, st, u, keep_below, out)
    side = points @ [ct, st] <= u
    side = side if keep_below else ~side
    assert side.any()
    tol = 1e-9 * float(np.abs(points).max())
    assert all(contains(out + tol, x, y) for x, y in points[side])
    assert np.all(out <= h)
    assert perimeter(out) < perimeter(h)
    assert not clipped(h, ct, st, 1e6 if not keep_below else -1e6, keep_below, out)


@njit(cache=True)
def _polygon_directions(h, uniforms):
    """Directions drawn as the extension kernel draws them: on the polygon's K vertices, zero
    edges included, one per row of ``uniforms``."""
    vx = np.empty(h.shape[0])
    vy = np.empty(h.shape[0])
    vertices(h, vx, vy)
    verts = np.arange(h.shape[0])
    out = np.empty(uniforms.shape[0])
    for a in range(uniforms.shape[0]):
        out[a] = sample_direction(vx, vy, verts, h.shape[0], uniforms[a, 0], uniforms[a, 1])
    return out


@pytest.mark.parametrize("kind", ["gaussian", "circle", "segment"])
def test_direction_sampler_is_exact_on_the_bounded_polygon(kind):
    """Directions have density w(t) / P of the polygon (chi-square, 36 bins, 200,000 draws);
    the bin probabilities come from the polygon's widths by the midpoint rule."""
    h = _supports(_cloud(kind, 300, 5))
    t = _polygon_directions(h, np.random.default_rng(RNG_SEED).random((200_000, 2)))
    assert t.min() >= 0 and t.max() < np.pi
    edges = np.linspace(0, np.pi, 37)
    mid = (np.arange(36 * 200) + 0.5) * np.pi / (36 * 200)
    mass = _widths(_polygon(h), mid).reshape(36, 200).sum(axis=1)
    counts, _ = np.histogram(t, bins=edges)
    assert stats.chisquare(counts, mass / mass.sum() * t.size).pvalue > P_MIN


def _one_leaf(points):
    """A tree of one leaf born at 0 holding ``points`` (one pair), with room for three nodes."""
    h = _supports(points)
    supports = np.empty((3, 1, N_DIRECTIONS))
    supports[0, 0] = h
    return DenseTree(np.full(3, -1), np.full(3, -1), np.full(3, -1), np.full(3, -1),
                     np.zeros((3, 3)), np.array([[0.0, np.inf]] * 3), np.zeros((3, 3)),
                     supports)


@pytest.mark.parametrize(("kind", "new_point"), [("uniform", (1.6, 0.2)),
                                                 ("circle", (8.0, 4.0))])
def test_extension_inserts_at_the_rate_of_lines_that_cut_the_point_off(kind, new_point):
    """A new point outside a leaf's polygon ``D`` gets its own cell with probability
    ``1 - exp(-T (P(conv(D + x)) - P(D)))``: by Crofton's formula the lines that separate it
    from ``D`` have measure ``P(conv(D + x)) - P(D)``; events on the rest of the polygon's
    growth must be no-ops. Checked with a binomial test over 4,000 seeds."""
    points = _cloud(kind, 200, 6)
    base = _one_leaf(points)
    h = base.supports[0, 0]
    hull = np.vstack((_polygon(h), new_point))
    separating = ConvexHull(hull).area - perimeter(h)
    clock = 0.7 / separating  # about half the trials insert
    x = Points(np.array([[new_point[0]], [new_point[1]]]), np.array([0]), np.array([1]),
               np.zeros(1), np.ones(1))
    inserted = 0
    n_trials = 4000
    for seed in range(n_trials):
        tree = DenseTree(*(a.copy() for a in base))
        n_nodes, status = extend(x, tree, 1, clock, seed)
        assert status == OK
        if n_nodes == 3:
            inserted += 1
            # The new cut separates the point from the old polygon.
            ct, st, u = tree.cut[1]
            lo, hi = projection_range(h, ct, st)
            proj = new_point[0] * ct + new_point[1] * st
            assert (hi <= u < proj) or (proj <= u <= lo)
    expected = 1 - np.exp(-clock * separating)
    assert stats.binomtest(inserted, n_trials, expected).pvalue > P_MIN
