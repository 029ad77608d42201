"""The exact direction sampler of SPEC section 2.

``sample_directions`` must draw ``t`` in ``[0, pi)`` with density ``w(t) / P``, where
``w(t) = max_v v.e(t) - min_v v.e(t)`` is the width of the hull in direction
``e(t) = (cos t, sin t)`` and ``P`` the hull's perimeter (Cauchy: ``integral_0^pi w = P``).

The goodness-of-fit tests draw ``N_SAMPLES`` directions with a fixed seed, bin them in
``N_BINS`` equal bins on ``[0, pi)`` and compare with bin probabilities obtained by integrating
``w(t) / P`` numerically (midpoint rule, ``POINTS_PER_BIN`` points per bin) from the width of the
raw point set, which involves neither the hull code nor Cauchy's formula. The threshold
``P_MIN = 1e-3`` was fixed before any result was seen: under the null hypothesis a test with a
random seed would fail once in a thousand runs; the seeds are fixed, so the tests are
deterministic.
"""

import numpy as np
import pytest
from scipy import stats

from sklearn_qbsp.kernels import convex_hull_2d, hull_perimeter
from sklearn_qbsp.kernels.cut import sample_directions
from sklearn_qbsp.kernels.hull import width

N_SAMPLES = 200_000
N_BINS = 36
POINTS_PER_BIN = 200
P_MIN = 1e-3
SEED = 20240611
EDGES = np.linspace(0.0, np.pi, N_BINS + 1)


def _width(points, t):
    """Width of the point set in the directions ``t`` (numpy, no hull)."""
    proj = np.outer(np.cos(t), points[:, 0]) + np.outer(np.sin(t), points[:, 1])
    return proj.max(axis=1) - proj.min(axis=1)


def _midpoints(n_per_bin):
    h = np.pi / (N_BINS * n_per_bin)
    return (np.arange(N_BINS * n_per_bin) + 0.5) * h, h


def _bin_integrals(points):
    """``integral of w`` over each bin, by the midpoint rule."""
    t, h = _midpoints(POINTS_PER_BIN)
    return _width(points, t).reshape(N_BINS, POINTS_PER_BIN).sum(axis=1) * h


def _draw(points, n=N_SAMPLES, seed=SEED):
    xs = np.ascontiguousarray(points[:, 0], dtype=np.float64)
    ys = np.ascontiguousarray(points[:, 1], dtype=np.float64)
    t = sample_directions(xs, ys, n, seed)
    assert t.shape == (n,)
    assert np.all(np.isfinite(t))
    assert t.min() >= 0.0 and t.max() < np.pi
    return t


def _gof_pvalue(samples, probs):
    counts, _ = np.histogram(samples, bins=EDGES)
    assert counts.sum() == samples.shape[0]
    expected = probs * samples.shape[0]
    assert expected.min() > 5.0
    return stats.chisquare(counts, expected).pvalue


def _rectangle(length, height, seed=0):
    """Corners, points on the edges and interior points of ``[0, length] x [0, height]``."""
    rng = np.random.default_rng(seed)
    corners = np.array([[0.0, 0.0], [length, 0.0], [length, height], [0.0, height]])
    on_edges = np.array([[length / 2, 0.0], [length, height / 3], [length / 4, height]])
    inside = rng.uniform([0.0, 0.0], [length, height], size=(50, 2))
    return np.vstack((inside[:25], corners, on_edges, inside[25:]))


def _abs_cos_antiderivative(x):
    """An antiderivative of ``|cos x|``: ``sin x`` on ``[-pi/2, pi/2]``, plus 2 per period."""
    k = np.floor((x + np.pi / 2) / np.pi)
    return 2.0 * k + np.sin(x - k * np.pi)


def test_rectangle():
    """An elongated rectangle, ``L x h`` with ``L = 10, h = 1``: ``w(t) = L |cos t| + h |sin t|``.

    The density is largest at ``t = atan(h / L)`` and ``pi - atan(h / L)`` (``e`` along a
    diagonal, width = the diagonal) and smallest at ``t = pi / 2`` (width ``h``): most cut lines
    are steep, i.e. they cross the long side. The mass of ``|cos t| >= 1/sqrt 2`` is
    ``(L sqrt 2 + h (2 - sqrt 2)) / (2 (L + h))``, about 0.669.
    """
    length, height = 10.0, 1.0
    points = _rectangle(length, height)
    integrals = _bin_integrals(points)
    # The numerical integration against the closed form of this width.
    closed = length * np.diff(_abs_cos_antiderivative(EDGES)) + height * np.diff(-np.cos(EDGES))
    np.testing.assert_allclose(integrals, closed, rtol=1e-5)
    assert integrals.sum() == pytest.approx(2.0 * (length + height), rel=1e-6)
    peak = np.arctan(height / length)
    assert set(np.argsort(integrals)[-2:]) == {int(peak // (np.pi / N_BINS)),
                                               int((np.pi - peak) // (np.pi / N_BINS))}
    assert np.argmin(integrals) in (N_BINS // 2 - 1, N_BINS // 2)

    t = _draw(points)
    assert _gof_pvalue(t, integrals / integrals.sum()) > P_MIN

    steep = np.count_nonzero(np.abs(np.cos(t)) >= 1.0 / np.sqrt(2.0))
    p_steep = (length * np.sqrt(2.0) + height * (2.0 - np.sqrt(2.0))) / (2.0 * (length + height))
    assert stats.binomtest(steep, t.shape[0], p_steep).pvalue > P_MIN


def test_triangle():
    points = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0], [1.0, 1.0], [2.0, 0.0]])
    integrals = _bin_integrals(points)
    t = _draw(points)
    assert _gof_pvalue(t, integrals / integrals.sum()) > P_MIN


def test_random_hull():
    rng = np.random.default_rng(7)
    points = rng.normal(size=(40, 2)) @ np.array([[3.0, 1.0], [0.0, 0.4]]) + [5.0, -1.0]
    assert convex_hull_2d(points).shape[0] >= 6
    integrals = _bin_integrals(points)
    t = _draw(points, seed=SEED + 1)
    assert _gof_pvalue(t, integrals / integrals.sum()) > P_MIN


@pytest.mark.parametrize(("points", "b"), [
    (np.array([[1.0, 2.0], [1.0 + 3.0 * np.cos(0.7), 2.0 + 3.0 * np.sin(0.7)]]), 0.7),
    (np.array([[0.0, -1.0], [0.0, 4.0]]), np.pi / 2),
    (np.array([[5.0, 1.0]]) + np.array([[0.0, 0.0], [2.0, 0.0]]), 0.0),
    # Collinear, exactly representable, with duplicates and interior points.
    (np.array([[0.0, 0.0], [4.0, 2.0], [2.0, 1.0], [4.0, 2.0], [1.0, 0.5], [0.0, 0.0]]),
     np.arctan(0.5)),
])
def test_segment(points, b):
    """A segment of direction ``b`` and length ``L``: ``w(t) = L |cos(t - b)|``, ``P = 2 L``, so
    the density is ``|cos(t - b)| / 2``."""
    closed = np.diff(_abs_cos_antiderivative(EDGES - b)) / 2.0
    np.testing.assert_allclose(closed.sum(), 1.0, rtol=1e-12)
    integrals = _bin_integrals(points)
    # The midpoint rule is least accurate in the bin holding the kink of |cos| at its zero; an
    # error of 1e-7 in a bin probability moves that bin's expected count by 0.02.
    np.testing.assert_allclose(integrals / integrals.sum(), closed, rtol=0.0, atol=1e-7)
    t = _draw(points)
    assert _gof_pvalue(t, closed) > P_MIN


@pytest.mark.parametrize("seed", range(6))
def test_cauchy_formula(seed):
    """``integral_0^pi w(t) dt = P`` and ``w(t) = 1/2 sum_e l_e |cos(t - b_e)|``."""
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(3, 60))
    points = rng.normal(size=(n, 2)) * rng.uniform(0.1, 10.0, size=2) + rng.normal(size=2)
    perimeter = hull_perimeter(points)

    t, h = _midpoints(5000)
    w = _width(points, t)
    assert w.sum() * h == pytest.approx(perimeter, rel=1e-6)

    verts = points[convex_hull_2d(points)]
    edges = np.roll(verts, -1, axis=0) - verts
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    angles = np.arctan2(edges[:, 1], edges[:, 0])
    cauchy = 0.5 * (lengths[None, :] * np.abs(np.cos(t[:, None] - angles[None, :]))).sum(axis=1)
    np.testing.assert_allclose(cauchy, w, rtol=1e-10, atol=1e-12 * perimeter)

    # The kernel's width on the hull's vertices is the width of the whole point set.
    for tt in t[::997]:
        assert width(verts[:, 0].copy(), verts[:, 1].copy(), np.cos(tt), np.sin(tt)) == \
            pytest.approx(_width(points, np.array([tt]))[0], rel=1e-12, abs=1e-12 * perimeter)


def test_reproducible_for_a_seed():
    points = np.random.default_rng(1).uniform(size=(30, 2))
    a = _draw(points, n=5000, seed=11)
    b = _draw(points, n=5000, seed=11)
    np.testing.assert_array_equal(a, b)
    c = _draw(points, n=5000, seed=12)
    assert np.count_nonzero(a == c) < 50


def _circular_gap(a, b):
    """Distance between directions modulo ``pi`` (``t`` near 0 and near ``pi`` are neighbours)."""
    d = np.abs(a - b) % np.pi
    return np.minimum(d, np.pi - d)


@pytest.mark.parametrize("scale", [1e3, 1e-3, 1e-6])
@pytest.mark.parametrize("shape", ["random", "rectangle", "segment"])
def test_scale_free(scale, shape):
    """The width and the perimeter scale together, so ``w / P`` and the sampler are
    scale-free: the same seed gives the same directions on a scaled copy. The public BSP-Forest
    rejection sampler (SPEC 8.2) is only valid at unit scale and accepts almost nothing on
    small blocks."""
    if shape == "random":
        points = np.random.default_rng(5).normal(size=(25, 2)) * [2.0, 0.7]
    elif shape == "rectangle":
        points = _rectangle(10.0, 1.0)
    else:
        points = np.array([[0.3, 0.2], [1.9, -0.5]])
    base = _draw(points, n=20_000, seed=3)
    scaled = _draw(points * scale, n=20_000, seed=3)
    assert _circular_gap(base, scaled).max() < 1e-9
