"""The process prior inside ``log_target`` against an independent computation (SPEC section 3).

With a budget the density of a history (cut times and cuts) w.r.t. dt and the measure
(leaf, pair, theta, u) is ``exp(-integral_0^T sum_leaves PE(t) dt)``, each cut contributing 1,
with ``T`` the budget or, when the leaf cap stopped the process, the last cut time. Here the
integral is recomputed from scratch: every node's points by routing the data through the
tree's cuts, its rate from scipy's convex hulls, and the integral as the sum over nodes of
rate times the time the node spent as a cuttable leaf (its birth to its cut, or to ``T``).
The data have ``y = 0`` and ``sigma2 = prior_var = 1``, so the marginal likelihood that
``log_target`` adds is ``sum_leaves -n/2 log(2 pi) - 1/2 log(1 + n)`` and is subtracted in
closed form as well.
"""

import numpy as np
import pytest
from scipy.spatial import ConvexHull, QhullError

from sklearn_qbsp._smc import log_target, stage_limits
from sklearn_qbsp._tree import Particle, TreeData, presort

PAIRS = {2: (np.array([0]), np.array([1])), 3: (np.array([0, 0, 1]), np.array([1, 2, 2]))}
MIN_SPLIT = 2.0


def _tree_data(X, tau):
    XT = np.ascontiguousarray(X.T)
    pair_i, pair_j = PAIRS[X.shape[1]]
    perm, rank = presort(XT, pair_i, pair_j)
    n = XT.shape[1]
    return TreeData(XT, pair_i, pair_j, np.zeros(n), np.ones(n), perm, rank, tau=tau,
                    min_split=MIN_SPLIT, n_candidates=1, n_bins=1, sigma2=1.0, prior_var=1.0,
                    n_real=XT.shape[0])


def _perimeter(pts):
    """Perimeter of the 2-D convex hull of ``pts``: twice the length of a segment, 0 for a
    point (scipy's ``area`` of a 2-D hull is its perimeter)."""
    if len(np.unique(pts, axis=0)) < 2:
        return 0.0
    try:
        return ConvexHull(pts).area
    except QhullError:  # collinear: the hull is the segment between the farthest points
        return 2.0 * np.max(np.linalg.norm(pts[:, None] - pts[None], axis=-1))


def _node_points(part, X):
    """Indices of every node's points, routing ``X`` through the particle's cuts."""
    pair_i, pair_j = PAIRS[X.shape[1]]
    points = {0: np.arange(X.shape[0])}
    for k in range(part.n_nodes):
        if part.left[k] < 0:
            continue
        c, s, u = part.cut[k]
        pts = points[k]
        p = part.pair[k]
        go_left = X[pts, pair_i[p]] * c + X[pts, pair_j[p]] * s <= u
        points[part.left[k]], points[part.right[k]] = pts[go_left], pts[~go_left]
    return points


def _log_density(part, X, horizon):
    """``-integral_0^horizon sum_leaves PE(t) dt`` of the particle's history."""
    pair_i, pair_j = PAIRS[X.shape[1]]
    total = 0.0
    for k, pts in _node_points(part, X).items():
        rate = sum(_perimeter(X[pts][:, [i, j]]) for i, j in zip(pair_i, pair_j, strict=True))
        if len(pts) < 2 or len(pts) < MIN_SPLIT or rate == 0.0:
            continue
        born, cut = part.times[k]
        total += rate * (min(cut, horizon) - born)
    return -total


def _log_marginal(part, X):
    sizes = np.array([len(pts) for k, pts in _node_points(part, X).items() if part.left[k] < 0])
    return float(np.sum(-sizes / 2 * np.log(2 * np.pi) - 0.5 * np.log1p(sizes)))


def _grown(data, n_leaves_cap, seed):
    """A particle grown in stages, as the sampler grows its free particles."""
    part = Particle.root(data, seed)
    for s, (t_lim, l_lim) in enumerate(stage_limits(data.tau, n_leaves_cap, 4)):
        part.grow(data, t_lim, l_lim, seed + 1 + s)
    return part


@pytest.mark.parametrize("n_features", [2, 3])
@pytest.mark.parametrize("cap", [None, 6])
@pytest.mark.parametrize("seed", range(3))
def test_budgeted_prior_is_the_process_density(n_features, cap, seed):
    X = np.random.default_rng(seed).random((30, n_features))
    data = _tree_data(X, tau=1.0)
    part = _grown(data, cap, 10 * seed)
    assert part.n_leaves >= 3  # the history has several waits
    stopped_by_cap = cap is not None and part.n_leaves == cap
    horizon = part.cut_times()[-1] if stopped_by_cap else data.tau
    expected = _log_density(part, X, horizon)
    got = log_target(part, data) - _log_marginal(part, X)
    np.testing.assert_allclose(got, expected, rtol=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_truncated_reference_prior_is_the_process_density(seed):
    """The reference competes at its truncation: its cuts up to a stage end, at that time."""
    X = np.random.default_rng(100 + seed).random((30, 2))
    data = _tree_data(X, tau=1.0)
    full = _grown(data, None, 10 * seed)
    stage_end = 0.5
    n_cuts = int(np.searchsorted(full.cut_times(), stage_end, side="right"))
    part = full.truncated(data, n_cuts, stage_end, seed)
    expected = _log_density(part, X, stage_end)
    got = log_target(part, data) - _log_marginal(part, X)
    np.testing.assert_allclose(got, expected, rtol=1e-9)
