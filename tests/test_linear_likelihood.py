"""The sampler scores linear leaves by their marginal likelihood (issue 14)."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from sklearn_qbsp import QBSPRegressor
from sklearn_qbsp._smc import log_target
from sklearn_qbsp._tree import Particle, TreeData, presort
from sklearn_qbsp.kernels._arrays import Points, Settings
from sklearn_qbsp.kernels.grow import _bin_offsets, _candidate_bins, lin_segment_stats
from sklearn_qbsp.kernels.linear import linear_log_marginal, regressors
from sklearn_qbsp.kernels.stats import leaf_log_marginal, lin_log_marginal, lin_split_log_ratio

NOISE = 0.05


def _suff(X, y, w):
    return (X.T * w) @ X, (X.T * w) @ y, float(w @ y**2)


def _lml(X, y, w, sigma2, prior_var):
    xx, xy, q = _suff(X, y, w)
    return linear_log_marginal(xx[None], xy[None], np.array([q]), sigma2, prior_var)[0]


def test_kernel_marginal_is_linear_log_marginal_and_the_gaussian_evidence():
    rng = np.random.default_rng(3)
    X = regressors(rng.normal(size=(40, 3)))
    y = X @ np.array([0.2, 1.0, -0.5, 0.3]) + rng.normal(scale=0.3, size=40)
    w = rng.uniform(0.5, 2.0, 40)
    sigma2, prior_var = 0.2, 1.5
    xx, xy, q = _suff(X, y, w)
    got = lin_log_marginal(xx, xy, q, sigma2, prior_var)
    assert got == pytest.approx(_lml(X, y, w, sigma2, prior_var), rel=1e-12)
    # Unit weights: the Gaussian evidence (weights count as repeated points).
    xx1, xy1, q1 = _suff(X, y, np.ones(40))
    evidence = multivariate_normal(mean=np.zeros(40), cov=sigma2 * np.eye(40)
                                   + prior_var * X @ X.T).logpdf(y)
    assert lin_log_marginal(xx1, xy1, q1, sigma2, prior_var) == pytest.approx(evidence,
                                                                             rel=1e-10)
    # Intercept only: the constant leaf's.
    n, s = w.sum(), w @ y
    assert lin_log_marginal(np.array([[n]]), np.array([s]), q, sigma2, prior_var) \
        == pytest.approx(leaf_log_marginal(n, s, q, sigma2, prior_var), rel=1e-12)


def _points(n=200, seed=4):
    rng = np.random.default_rng(seed)
    Z = rng.uniform(-1, 1, (n, 2))
    y = np.where(Z[:, 1] <= 0, Z[:, 0], -2 * Z[:, 0] + 1) + NOISE * rng.normal(size=n)
    w = rng.uniform(0.5, 2.0, n)
    XT = np.ascontiguousarray(Z.T)
    XL = regressors(Z)
    return Points(XT, np.array([0]), np.array([1]), y, w, XL), Z, XL, y, w


def test_split_ratio_of_candidate_bins_and_pieces_is_the_marginal_ratio():
    points, Z, XL, y, w = _points()
    sigma2, prior_var = 0.05, 0.5
    settings = Settings(np.inf, 1.0, sigma2, prior_var, 2, 1, 2)
    perm = np.argsort(Z[:, 1], kind="stable").astype(np.int32)
    n = len(y)
    # Direction (0, 1): the projection is z1; two bins of [-1, 1] split at 0.
    log_rt = np.empty(2)
    lo, hi = Z[:, 1].min(), Z[:, 1].max()
    _candidate_bins(points, settings, points.XT[0], points.XT[1], lo, hi, 0.0, 1.0, perm, 0, n,
                    0.0, 0.0, log_rt, False)
    left = Z[:, 1] < 0.5 * (lo + hi)
    expected = (_lml(XL[left], y[left], w[left], sigma2, prior_var)
                + _lml(XL[~left], y[~left], w[~left], sigma2, prior_var)
                - _lml(XL, y, w, sigma2, prior_var))
    assert expected > 0.0
    np.testing.assert_allclose(log_rt, expected, rtol=1e-9)
    # The kernel ratio from segment statistics, and inside a bin the exact pieces.
    mid = int(left.sum())
    xxl, xyl = lin_segment_stats(points, perm, 0, mid)
    xxt, xyt = lin_segment_stats(points, perm, 0, n)
    assert lin_split_log_ratio(xxl, xyl, xxt, xyt, sigma2, prior_var) \
        == pytest.approx(expected, rel=1e-9)
    terms, bounds, _ = _bin_offsets(points, settings, points.XT[0], points.XT[1], 0.0, 1.0,
                                    perm, 0, n, lo, hi, 1, 2, 0.0, 0.0)
    a = 3  # a piece: offsets in [bounds[a], bounds[a + 1]) put a + mid points left
    below = np.zeros(n, dtype=bool)
    below[perm[:mid + a]] = True
    piece = (_lml(XL[below], y[below], w[below], sigma2, prior_var)
             + _lml(XL[~below], y[~below], w[~below], sigma2, prior_var)
             - _lml(XL, y, w, sigma2, prior_var))
    assert terms[a] - np.log(bounds[a + 1] - bounds[a]) == pytest.approx(piece, rel=1e-9)


def test_log_target_uses_the_linear_leaves_marginal():
    points, Z, XL, y, w = _points()
    XT = points.XT
    pair_i, pair_j = np.array([0]), np.array([1])
    perm, rank = presort(XT, pair_i, pair_j)
    args = (XT, pair_i, pair_j, y, w, perm, rank, np.inf, 1.0, 1, 1, 0.05, 0.5, 2)
    const, lin = TreeData(*args), TreeData(*args, XL=XL)
    left, right = np.array([1, -1, -1]), np.array([2, -1, -1])
    part = Particle.from_tree(const, left, right, np.array([0, -1, -1]),
                              np.array([[0.0, 1.0, 0.0], [0, 0, 0], [0, 0, 0]]),
                              np.zeros((3, 2)), 1.0)
    side = Z[:, 1] <= 0.0
    lin_fit = sum(_lml(XL[m], y[m], w[m], 0.05, 0.5) for m in (side, ~side))
    const_fit = sum(leaf_log_marginal(w[m].sum(), w[m] @ y[m], w[m] @ y[m] ** 2, 0.05, 0.5)
                    for m in (side, ~side))
    assert log_target(part, lin) - log_target(part, const) \
        == pytest.approx(lin_fit - const_fit, rel=1e-9)


def test_linear_likelihood_finds_the_one_cut_of_a_piecewise_linear_target():
    rng = np.random.default_rng(0)

    def draw(n):
        X = rng.uniform(-1, 1, (n, 2))
        y = np.where(X[:, 1] <= 0, X[:, 0], -2 * X[:, 0] + 1)
        return X, y + NOISE * rng.normal(size=n)

    X, y = draw(2000)
    Xt, yt = draw(2000)

    def r2(model):
        return 1.0 - np.mean((model.predict(Xt) - yt) ** 2) / np.var(yt)

    # The noise alone caps held-out R^2 at 1 - NOISE^2 / Var(y); allow three times as much
    # error again for the fit.
    bound = 1.0 - 4.0 * NOISE**2 / np.var(yt)
    linear = QBSPRegressor(leaf_model="linear", max_leaf_nodes=2, random_state=0).fit(X, y)
    assert r2(linear) > bound
    constant = QBSPRegressor(max_leaf_nodes=2, random_state=0).fit(X, y)
    assert r2(constant) < 0.9
