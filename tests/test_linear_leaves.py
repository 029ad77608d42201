"""``leaf_model="linear"``: conjugate Bayesian linear leaves (issue 14)."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from sklearn_qbsp import DuelingQBSPRegressor, QBSPForestRegressor, QBSPRegressor
from sklearn_qbsp._online import linear_stats
from sklearn_qbsp.kernels.linear import (
    effective_prior_var,
    linear_log_marginal,
    linear_posterior,
    node_linear_stats,
    path_posterior,
    regressors,
)
from sklearn_qbsp.kernels.stats import (
    leaf_log_marginal,
    lin_log_marginal,
    posterior_mean,
    posterior_var,
)

FAST = {"n_particles": 5, "n_stages": 4}


def _suff(X, y, w):
    return (X.T * w) @ X, (X.T * w) @ y, float(w @ y**2)


def test_posterior_is_the_weighted_ridge_solve():
    rng = np.random.default_rng(0)
    X = regressors(rng.normal(size=(60, 3)))
    y = rng.normal(size=60)
    w = rng.uniform(0.2, 3.0, 60)
    sigma2, prior_var = 0.7, 1.3
    xx, xy, _ = _suff(X, y, w)
    mean, root = linear_posterior(xx[None], xy[None], sigma2, prior_var)
    ridge = np.linalg.solve(xx + sigma2 / prior_var * np.eye(4), xy)
    cov = np.linalg.inv(xx / sigma2 + np.eye(4) / prior_var)
    np.testing.assert_allclose(mean[0], ridge, rtol=1e-10)
    np.testing.assert_allclose(root[0].T @ root[0], cov, rtol=1e-10, atol=1e-14)


def test_log_marginal_is_the_gaussian_evidence():
    rng = np.random.default_rng(1)
    X = regressors(rng.normal(size=(25, 2)))
    y = X @ np.array([0.5, -1.0, 2.0]) + rng.normal(scale=0.4, size=25)
    sigma2, prior_var = 0.3, 2.0
    xx, xy, q = _suff(X, y, np.ones(25))
    expected = multivariate_normal(mean=np.zeros(25),
                                   cov=sigma2 * np.eye(25) + prior_var * X @ X.T).logpdf(y)
    got = linear_log_marginal(xx[None], xy[None], np.array([q]), sigma2, prior_var)[0]
    assert got == pytest.approx(expected, rel=1e-10)


def test_degenerate_leaf_with_an_exact_fit_stays_finite():
    """Repeated states (no spread but along one line) fitted exactly: sigma2 at its floor and
    a weak prior leave I / prior_var below the rounding of XX / sigma2. The capped prior
    keeps the posterior and the evidence finite, and the fit exact."""
    rng = np.random.default_rng(5)
    direction = rng.normal(size=4)
    Z = np.outer(rng.uniform(-1, 1, 200), direction)  # rank one
    X = regressors(Z)
    y = 0.5 + 0.05 * Z[:, 0]
    w = rng.uniform(50.0, 60.0, 200)
    xx, xy, q = _suff(X, y, w)
    sigma2, prior_var = 1e-6, 4e7
    with pytest.raises(np.linalg.LinAlgError):  # the uncapped precision is not definite
        np.linalg.cholesky(xx / sigma2 + np.eye(5) / prior_var)
    mean, root = linear_posterior(xx[None], xy[None], sigma2, prior_var)
    log_ml = linear_log_marginal(xx[None], xy[None], np.array([q]), sigma2, prior_var)
    assert np.isfinite(mean).all() and np.isfinite(root).all() and np.isfinite(log_ml).all()
    np.testing.assert_allclose(X @ mean[0], y, atol=1e-6)
    # The sampler's compiled score caps the prior alike (uncapped, it returned inf here).
    np.testing.assert_allclose(lin_log_marginal(xx, xy, q, sigma2, prior_var), log_ml[0],
                               rtol=1e-8)


def test_the_prior_cap_leaves_ordinary_leaves_alone():
    rng = np.random.default_rng(6)
    X = regressors(rng.normal(size=(100, 3)))
    xx, _, _ = _suff(X, rng.normal(size=100), np.ones(100))
    assert effective_prior_var(xx[None], 0.5, 2.0)[0] == 2.0


def test_intercept_only_is_the_constant_leaf():
    rng = np.random.default_rng(2)
    y, w = rng.normal(size=30), rng.uniform(0.5, 2.0, 30)
    sigma2, prior_var = 0.5, 0.8
    n, s, q = w.sum(), w @ y, w @ y**2
    mean, root = linear_posterior(np.array([[[n]]]), np.array([[s]]), sigma2, prior_var)
    assert mean[0, 0] == pytest.approx(posterior_mean(n, s, sigma2, prior_var), rel=1e-12)
    assert root[0, 0, 0] ** 2 == pytest.approx(posterior_var(n, sigma2, prior_var), rel=1e-12)
    lml = linear_log_marginal(np.array([[[n]]]), np.array([[s]]), np.array([q]), sigma2,
                              prior_var)[0]
    assert lml == pytest.approx(leaf_log_marginal(n, s, q, sigma2, prior_var), rel=1e-12)


def test_node_stats_sum_children_into_parents():
    left, right = np.array([1, -1, 3, -1, -1]), np.array([2, -1, 4, -1, -1])
    rng = np.random.default_rng(3)
    X, y, w = regressors(rng.normal(size=(40, 2))), rng.normal(size=40), rng.uniform(size=40)
    leaf = rng.choice([1, 3, 4], size=40)
    xx, xy = node_linear_stats(left, right, leaf, X, y, w)
    for node, members in ((0, leaf >= 0), (2, leaf >= 3), (3, leaf == 3)):
        ref_xx, ref_xy, _ = _suff(X[members], y[members], w[members])
        np.testing.assert_allclose(xx[node], ref_xx, rtol=1e-12)
        np.testing.assert_allclose(xy[node], ref_xy, rtol=1e-12)


def _piecewise(n, seed):
    X = np.random.default_rng(seed).uniform(-1, 1, size=(n, 3))
    # A jump of 6 at x0 = 0 (the constant likelihood's one clear cut), linear on each side.
    return X, np.where(X[:, 0] > 0, 3.0 + 2.0 * X[:, 1], -3.0 - 2.0 * X[:, 1])


def test_noise_free_piecewise_linear_target_is_recovered():
    X, y = _piecewise(2000, 0)
    X_test, y_test = _piecewise(2000, 1)
    rmse = {}
    for leaf_model in ("constant", "linear"):
        model = QBSPRegressor(max_leaf_nodes=2, leaf_model=leaf_model, random_state=0,
                              **FAST).fit(X, y)
        rmse[leaf_model] = np.sqrt(np.mean((model.predict(X_test) - y_test) ** 2))
    # Two constant leaves leave at least the within-side spread of 2 x1, 2 / sqrt(3) = 1.15.
    # Linear leaves are exact on each side up to the prior's shrinkage (of order
    # sigma2 / (n prior_var), 1e-3 here) and the rows the fitted cut puts on the wrong side:
    # with the jump of 6, a cut that misplaces a fraction f of the rows costs 6 sqrt(f), and
    # those rows pull the leaf fits too; f = 0.1% gives 0.19, a fifth of the constant error.
    # Measured 0.12 against 1.15.
    assert rmse["constant"] >= 2 / np.sqrt(3) - 0.05
    assert rmse["linear"] < 0.2 * rmse["constant"]


def _stream_model(**params):
    return QBSPRegressor(max_leaf_nodes=6, leaf_model="linear", random_state=0, **FAST,
                         **params)


def _one_pass(model, tree, X, y, w):
    XT = ((X - model.x_center_) / model.x_scale_).T
    ys = (y - model.y_center_[0]) / model.y_scale_[0]
    return linear_stats(tree, XT, ys, w, model.feature_pairs_)


def test_streaming_without_refresh_keeps_exact_linear_stats():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(3000, 3)) * [1.0, 10.0, 0.1] + [0.0, 5.0, -2.0]
    y = np.where(X[:, 0] > 0, X[:, 1], -20 * X[:, 2]) + rng.normal(scale=0.1, size=3000)
    # Later batches spread wider than the first, so extension inserts cuts and new leaves.
    X[1000:] *= 1.5
    w = rng.uniform(0.5, 2.0, 3000)
    model = _stream_model(refresh_every=10**6)
    for batch in np.array_split(np.arange(3000), 6):
        model.partial_fit(X[batch], y[batch], sample_weight=w[batch])
    assert model._learner.n_refreshes == 1
    tree = model.trees_[0]
    xx, xy = _one_pass(model, tree, X, y, w)
    np.testing.assert_allclose(tree.lin_xx, xx, rtol=1e-9, atol=1e-9 * np.abs(xx).max())
    np.testing.assert_allclose(tree.lin_xy, xy, rtol=1e-9, atol=1e-9 * np.abs(xy).max())
    np.testing.assert_allclose(tree.lin_xx[:, 0, 0], tree.stats[:, 0], rtol=1e-12)
    # The streamed tree predicts as a fit of its leaves on all the data would, under the
    # path model it chose (tests/test_path_posterior.py checks that model on its own).
    assert tree.path_rho > 0.0
    coef, _ = path_posterior(tree.left, tree.right, xx, xy, tree.sigma2,
                             tree.path_prior_scale * tree.prior_var, tree.path_rho)
    design = regressors((X - model.x_center_) / model.x_scale_)
    leaf = model.apply(X)
    expected = model.y_center_[0] + model.y_scale_[0] * (coef[leaf] * design).sum(axis=1)
    np.testing.assert_allclose(model.predict(X), expected, rtol=1e-9, atol=1e-9)


def test_refreshed_cells_hold_linear_stats_of_the_same_points_as_their_constant_stats():
    X, y = _piecewise(4000, 5)
    model = _stream_model(refresh_every=2, reservoir_size=32, regrow_stages=2)
    for batch in np.array_split(np.arange(4000), 8):
        model.partial_fit(X[batch], y[batch])
    assert model._learner.n_refreshes >= 4 and not model._learner.complete
    for tree in model.trees_:
        np.testing.assert_allclose(tree.lin_xx[:, 0, 0], tree.stats[:, 0], rtol=1e-9)
        np.testing.assert_allclose(tree.lin_xy[:, 0], tree.stats[:, 1], rtol=1e-9, atol=1e-9)


def test_original_unit_models_reproduce_predict_and_std():
    rng = np.random.default_rng(6)
    X = rng.normal(size=(800, 4)) * [1.0, 2.0, 0.05, 0.5] + [3.0, 0.0, -1.0, 0.0]
    Y = np.column_stack((X[:, 0] + 20 * X[:, 2], -X[:, 1] * X[:, 3])) * 100 + 7
    model = QBSPRegressor(max_leaf_nodes=5, leaf_model="linear", random_state=0,
                          **FAST).fit(X, Y)
    mean, std = model.predict(X, return_std=True)
    leaves = model.apply(X)
    for j, (intercept, slope) in enumerate(model.leaf_linear_models_):
        assert intercept.shape == (model.trees_[j].n_nodes,)
        assert slope.shape == (model.trees_[j].n_nodes, 4)
        leaf = leaves[:, j]
        np.testing.assert_allclose(intercept[leaf] + (slope[leaf] * X).sum(axis=1),
                                   mean[:, j], rtol=1e-10, atol=1e-10 * np.abs(Y).max())
        tree = model.trees_[j]
        assert np.all(std[:, j] > model.y_scale_[j] * np.sqrt(tree.sigma2))
    # Noise-free linear parts: the fit is far closer than the target's spread.
    assert np.abs(mean[:, 0] - Y[:, 0]).mean() < 0.05 * Y[:, 0].std()


def test_constant_leaves_have_no_linear_stats_and_flat_models():
    X, y = _piecewise(300, 7)
    model = QBSPRegressor(max_leaf_nodes=3, random_state=0, **FAST).fit(X, y)
    assert model.trees_[0].lin_xx is None and model.trees_[0].lin_xy is None
    intercept, slope = model.leaf_linear_models_[0]
    assert not slope.any()
    np.testing.assert_array_equal(intercept[model.apply(X)], model.predict(X))


@pytest.mark.parametrize("make", [
    lambda: QBSPForestRegressor(3, max_leaf_nodes=2, leaf_model="linear", random_state=0,
                                **FAST),
    lambda: QBSPForestRegressor(2, combine="sum", max_leaf_nodes=2, leaf_model="linear",
                                random_state=0, **FAST),
], ids=["forest-mean", "forest-sum"])
def test_forest_accepts_linear_leaves(make):
    X, y = _piecewise(1500, 8)
    model = make().fit(X, y)
    assert all(est.leaf_model == "linear" and est.trees_[0].linear
               for est in model.estimators_)
    X_test, y_test = _piecewise(1000, 9)
    mean, std = model.predict(X_test, return_std=True)
    assert np.isfinite(std).all()
    # Two constant leaves cannot get below 1.15 (see the single-tree test).
    assert np.sqrt(np.mean((mean - y_test) ** 2)) < 0.5


def test_dueling_accepts_linear_leaves_and_keeps_streaming():
    X, y = _piecewise(1500, 10)
    Q = np.column_stack((y, -y + X[:, 2]))
    model = DuelingQBSPRegressor(2, 2, leaf_model="linear", random_state=0, **FAST)
    model.partial_fit(X[:1000], Q[:1000]).partial_fit(X[1000:], Q[1000:])
    assert model.value_.trees_[0].linear and model.advantage_.trees_[0].linear
    q, std = model.predict(X, return_std=True)
    assert q.shape == std.shape == (1500, 2) and np.isfinite(std).all()
    assert np.abs(q - Q).mean() < 0.1 * np.abs(Q).mean()


def test_dueling_value_leaf_model_changes_the_value_tree_alone():
    """A linear value tree beside constant advantage trees: the value tree's leaves are
    linear, the advantage trees' constant, and the advantage trees, so the actions, are the
    same as those of the all-constant model with the same seed, while the Q-values fit
    better (the target's value is piecewise linear)."""
    X, y = _piecewise(1500, 12)
    Q = np.column_stack((y, y + np.sign(X[:, 1])))
    kwargs = {"random_state": 4, **FAST}
    constant = DuelingQBSPRegressor(3, 2, **kwargs)
    mixed = DuelingQBSPRegressor(3, 2, value_leaf_model="linear", **kwargs)
    for model in (constant, mixed):
        model.partial_fit(X[:1000], Q[:1000]).partial_fit(X[1000:], Q[1000:])
    assert mixed.value_.leaf_model == "linear" and mixed.value_.trees_[0].linear
    assert mixed.advantage_.leaf_model == "constant" and not mixed.advantage_.trees_[0].linear
    np.testing.assert_array_equal(mixed.predict_advantage(X), constant.predict_advantage(X))
    np.testing.assert_array_equal(mixed.predict(X).argmax(axis=1),
                                  constant.predict(X).argmax(axis=1))
    error = {name: np.abs(model.predict(X) - Q).mean()
             for name, model in (("constant", constant), ("mixed", mixed))}
    assert error["mixed"] < 0.5 * error["constant"]


def test_dueling_value_leaf_model_none_follows_leaf_model():
    X, y = _piecewise(300, 13)
    model = DuelingQBSPRegressor(2, 2, leaf_model="linear", random_state=0, **FAST)
    model.fit(X, np.column_stack((y, -y)))
    assert model.value_.leaf_model == model.advantage_.leaf_model == "linear"


@pytest.mark.parametrize("cls", [QBSPRegressor, QBSPForestRegressor, DuelingQBSPRegressor])
def test_bad_leaf_model_is_refused(cls):
    X, y = _piecewise(50, 11)
    Y = np.column_stack((y, -y))
    with pytest.raises(ValueError, match="leaf_model"):
        cls(leaf_model="quadratic").fit(X, Y)
    if cls is DuelingQBSPRegressor:
        with pytest.raises(ValueError, match="value_leaf_model"):
            cls(value_leaf_model="quadratic").fit(X, Y)
