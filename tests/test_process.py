"""Self-consistency of the budgeted BSP process on data (SPEC section 3).

With ``n_candidates = 1`` and ``n_bins = 1`` the sampler's proposal is the process prior: a cell
``C`` (a set of data points) is cut at rate ``PE(C) = sum_p perimeter(hull_p(C))``, on pair
``p`` with probability ``P_p / PE``, by a line drawn from the invariant line measure
``dt du`` restricted to the lines that meet ``hull_p(C)`` (direction density ``w(t) / P_p``,
offset uniform on the width). By Crofton's formula the lines meeting a convex set ``K`` have
measure ``perimeter(K)``.

Restriction test: take a point set ``A`` and a subset ``B``. In a cell ``C`` of the process on
``A``, the cuts arrive as a Poisson process of rate ``P_p(hull(A & C))`` per pair, with lines
from the line measure on ``hull_p(A & C)``. A line separates the points of ``B & C`` exactly
when it meets the interior of ``hull_p(B & C)`` (a line through the interior of the hull of
finitely many points has points strictly on both sides; the other lines meeting it, through a
vertex or along an edge, have measure 0). Those lines are a Poisson thinning of the cell's cuts:
a Poisson process of rate ``perimeter(hull_p(B & C))`` (Crofton again) whose lines follow the
line measure restricted to ``hull_p(B & C)``. Cuts that miss ``hull(B & C)`` move ``B & C`` whole
into one child, whose rate on ``B`` is unchanged, and by memorylessness nothing else about them
matters. So the partition that the process on ``A`` induces on ``B`` has the law of the process
grown on ``B`` alone: the direct process's rates and cut laws. This is exact on discrete points,
needs no convexity of ``B`` and no continuum limit (the budget is the same time in both).
``min_samples_split = 2`` cannot break it: a cell of ``A`` with two points of ``B`` has two
points. Two samplers of the two sides are compared through the number of cells that ``B`` ends in.

The chi-square threshold ``P_MIN = 1e-3`` was fixed before any run: with random seeds a correct
sampler would fail once in a thousand runs; the seeds are fixed, so the tests are deterministic.
"""

import dataclasses

import numpy as np
import pytest
from scipy import stats

from sklearn_qbsp._tree import Particle, TreeData, presort
from sklearn_qbsp.kernels import hull_perimeter

P_MIN = 1e-3
PAIRS_2D = (np.array([0], dtype=np.int64), np.array([1], dtype=np.int64))
PAIRS_3D = (np.array([0, 0, 1], dtype=np.int64), np.array([1, 2, 2], dtype=np.int64))


def _tree_data(X, pairs, tau):
    """The sampler's data for points ``X`` (n, d), with the prior as the proposal."""
    XT = np.ascontiguousarray(X.T, dtype=np.float64)
    pair_i, pair_j = pairs
    n = XT.shape[1]
    perm, rank = presort(XT, pair_i, pair_j)
    extra = {}
    if "n_real" in {f.name for f in dataclasses.fields(TreeData)}:
        extra["n_real"] = XT.shape[0]  # no constant partner feature here
    return TreeData(XT, pair_i, pair_j, np.zeros(n), np.ones(n), perm, rank, tau=tau,
                    min_split=2.0, n_candidates=1, n_bins=1, sigma2=1.0, prior_var=1.0,
                    **extra)


def _grow(data, tau, seed):
    part = Particle.root(data, 2 * seed)
    part.grow(data, tau, np.inf, 2 * seed + 1)
    return part


def _leaf_of_points(part, n):
    leaf = np.full(n, -1, dtype=np.int64)
    for k in range(part.n_nodes):
        if part.left[k] < 0:
            leaf[part.perm[0, part.seg[k, 0]:part.seg[k, 1]]] = k
    return leaf


def _rate(X, pairs):
    """``PE``: the sum over pairs of the perimeters of the projections' hulls."""
    return sum(hull_perimeter(X[:, [i, j]]) for i, j in zip(*pairs, strict=True))


def _pooled_table(a, b, min_expected=5.0):
    """2 x k contingency table of the counts ``a`` and ``b``, with adjacent values pooled so that
    every expected count is at least ``min_expected``."""
    values = np.arange(1, max(a.max(), b.max()) + 1)
    table = np.array([[np.count_nonzero(a == v) for v in values],
                      [np.count_nonzero(b == v) for v in values]], dtype=np.float64)
    share = table.sum(axis=1).min() / table.sum()
    cols = []
    acc = np.zeros(2)
    for col in table.T:
        acc = acc + col
        if acc.sum() * share >= min_expected:
            cols.append(acc)
            acc = np.zeros(2)
    if acc.sum() > 0:
        cols[-1] = cols[-1] + acc
    return np.array(cols).T


def _square_grid(nx, ny, width, height):
    gx, gy = np.meshgrid(np.linspace(0.0, width, nx), np.linspace(0.0, height, ny))
    return np.column_stack((gx.ravel(), gy.ravel()))


def _in_triangle(X, a, b, c):
    def side(p, q):
        return (q[0] - p[0]) * (X[:, 1] - p[1]) - (q[1] - p[1]) * (X[:, 0] - p[0])
    return (side(a, b) >= 0) & (side(b, c) >= 0) & (side(c, a) >= 0)


def _subset_2d(name, X):
    r = np.hypot(X[:, 0] - 1.3, X[:, 1] - 0.5)
    if name == "disc":
        return r <= 0.3
    if name == "annulus":  # not convex: the argument does not need convexity
        return (r <= 0.3) & (r >= 0.12)
    if name == "triangle":
        return _in_triangle(X, (0.3, 0.15), (0.9, 0.2), (0.5, 0.85))
    if name == "strip":  # two grid columns: thin across A's long side, so w_B / w_A varies most
        return (np.abs(X[:, 0] - 1.0) <= 0.03) & (X[:, 1] >= 0.1) & (X[:, 1] <= 0.9)
    raise AssertionError(name)


def _restriction_vs_direct(X, members, pairs, tau, n_seeds, seed_base):
    """Cells of ``B = X[members]`` in trees grown on ``X``, and leaves of trees grown on ``B``."""
    data_a = _tree_data(X, pairs, tau)
    data_b = _tree_data(X[members], pairs, tau)
    n = X.shape[0]
    restricted = np.empty(n_seeds, dtype=np.int64)
    direct = np.empty(n_seeds, dtype=np.int64)
    for s in range(n_seeds):
        part = _grow(data_a, tau, seed_base + s)
        leaf = _leaf_of_points(part, n)
        restricted[s] = np.unique(leaf[members]).shape[0]
        # Disjoint seeds, so that the two samples are independent.
        direct[s] = _grow(data_b, tau, seed_base + 500_000 + s).n_leaves
    return restricted, direct


def _assert_same_law(restricted, direct, rate_b, tau):
    # The budget makes B a few cells on average, so that the comparison has power.
    assert 2.0 <= direct.mean() <= 5.0
    table = _pooled_table(restricted, direct)
    assert table.shape[1] >= 4
    assert stats.chi2_contingency(table).pvalue > P_MIN
    # B stays one cell when no line meets its hulls before the budget: probability
    # exp(-tau PE(B)), a check of the rate itself on both sides.
    p_whole = np.exp(-tau * rate_b)
    for counts in (restricted, direct):
        whole = np.count_nonzero(counts == 1)
        assert stats.binomtest(whole, counts.shape[0], p_whole).pvalue > P_MIN


SUBSETS_2D = [("disc", 1.0, 0), ("triangle", 0.9, 10_000), ("annulus", 1.0, 20_000),
              ("strip", 1.0, 40_000)]


@pytest.mark.parametrize(("name", "tau", "seed_base"), SUBSETS_2D)
def test_restriction_2d(name, tau, seed_base):
    """A = a 40 x 40 grid on [0, 2] x [0, 1], B = its points inside a sub-region.

    Round sets barely tell direction laws apart (their widths vary little with ``t``); the thin
    strip across A's long side does: with uniformly drawn directions instead of ``w(t) / P`` the
    share of A's cuts that split B depends on ``t`` and its restriction test fails.
    """
    X = _square_grid(40, 40, 2.0, 1.0)
    members = np.flatnonzero(_subset_2d(name, X))
    assert 50 <= members.shape[0] <= 400
    restricted, direct = _restriction_vs_direct(X, members, PAIRS_2D, tau, 3000, seed_base)
    _assert_same_law(restricted, direct, _rate(X[members], PAIRS_2D), tau)


def test_restriction_3d():
    """A = 1500 uniform points in the unit cube, all three pairs; B = the points of a sub-box."""
    X = np.random.default_rng(1).random((1500, 3))
    members = np.flatnonzero(np.all((X >= [0.2, 0.3, 0.1]) & (X <= [0.6, 0.7, 0.5]), axis=1))
    assert 60 <= members.shape[0] <= 130
    tau = 0.3
    restricted, direct = _restriction_vs_direct(X, members, PAIRS_3D, tau, 3000, 30_000)
    _assert_same_law(restricted, direct, _rate(X[members], PAIRS_3D), tau)


def _check_tree(part, data, limit):
    """Structure of a tree grown up to time ``limit``: times, partition, sorted leaves."""
    n_nodes = part.n_nodes
    n = data.XT.shape[1]
    left = part.left[:n_nodes]
    right = part.right[:n_nodes]
    times = part.times[:n_nodes]
    internal = np.flatnonzero(left >= 0)
    leaves = np.flatnonzero(left < 0)
    assert n_nodes == 2 * internal.shape[0] + 1
    assert part.n_leaves == leaves.shape[0] == internal.shape[0] + 1
    assert times[0, 0] == 0.0
    # No cut past the budget (SPEC 8.3): a cut is made at its time, which is <= the limit,
    # and both children are born then; a leaf has no cut time within the limit.
    assert np.all(times[internal, 1] <= limit)
    assert np.all(times[internal, 0] <= times[internal, 1])
    np.testing.assert_array_equal(times[left[internal], 0], times[internal, 1])
    np.testing.assert_array_equal(times[right[internal], 0], times[internal, 1])
    assert not np.any(times[leaves, 1] <= limit)
    # Node ids are in order of birth.
    assert np.all(np.diff(part.cut_times()) >= 0.0)

    # The leaves partition the points, the same on every pair's permutation, and each leaf's
    # points stay lexicographically sorted on every pair.
    leaf = _leaf_of_points(part, n)
    assert np.all(leaf >= 0)
    sizes = part.seg[leaves, 1] - part.seg[leaves, 0]
    assert sizes.sum() == n and np.all(sizes >= 1)
    for p in range(data.n_pairs):
        xs, ys = data.XT[data.pair_i[p]], data.XT[data.pair_j[p]]
        for k in leaves:
            pts = part.perm[p, part.seg[k, 0]:part.seg[k, 1]]
            assert np.all(leaf[pts] == k)
            np.testing.assert_array_equal(np.lexsort((ys[pts], xs[pts])), np.arange(pts.shape[0]))
    # Every internal node's children hold its points on the two sides of its cut.
    for k in internal:
        xs, ys = data.XT[data.pair_i[part.pair[k]]], data.XT[data.pair_j[part.pair[k]]]
        c, s, u = part.cut[k]
        assert part.seg[left[k], 0] == part.seg[k, 0] and part.seg[right[k], 1] == part.seg[k, 1]
        assert part.seg[left[k], 1] == part.seg[right[k], 0]
        lp = part.perm[0, part.seg[left[k], 0]:part.seg[left[k], 1]]
        rp = part.perm[0, part.seg[right[k], 0]:part.seg[right[k], 1]]
        assert np.all(xs[lp] * c + ys[lp] * s <= u)
        assert np.all(xs[rp] * c + ys[rp] * s > u)


@pytest.mark.parametrize("time_limit", ["tau", "inf"])
@pytest.mark.parametrize("n_features", [2, 3])
def test_no_cut_past_budget(n_features, time_limit):
    tau = 2.0
    X = np.random.default_rng(9).random((300, n_features))
    pairs = PAIRS_2D if n_features == 2 else PAIRS_3D
    data = _tree_data(X, pairs, tau)
    limit = tau if time_limit == "tau" else np.inf
    n_leaves = []
    for seed in range(40):
        part = _grow(data, limit, 100 + seed)
        _check_tree(part, data, tau)
        n_leaves.append(part.n_leaves)
    assert np.mean(n_leaves) > 5.0  # the trees are not trivial


@pytest.mark.parametrize("n_features", [2, 3])
def test_staged_growth_stops_at_each_limit(n_features):
    """Growth in two stages makes the cuts up to the first limit, then continues from it."""
    tau = 2.0
    stage = 0.8
    X = np.random.default_rng(11).random((300, n_features))
    pairs = PAIRS_2D if n_features == 2 else PAIRS_3D
    data = _tree_data(X, pairs, tau)
    for seed in range(30):
        part = Particle.root(data, 3 * seed)
        part.grow(data, stage, np.inf, 3 * seed + 1)
        _check_tree(part, data, stage)
        assert part.clock == stage
        first = part.n_nodes
        before = {name: getattr(part, name)[:first].copy()
                  for name in ("left", "right", "pair", "cut", "times")}
        part.grow(data, tau, np.inf, 3 * seed + 2)
        _check_tree(part, data, tau)
        was_internal = before["left"] >= 0
        for name, old in before.items():
            np.testing.assert_array_equal(getattr(part, name)[:first][was_internal],
                                          old[was_internal])
        np.testing.assert_array_equal(part.times[:first, 0], before["times"][:, 0])
        assert np.all(part.cut_times()[first // 2:] > stage)
