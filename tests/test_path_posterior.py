"""Linear leaves tied to their ancestors: the path model's exact message passing
(:func:`sklearn_qbsp.kernels.linear.path_posterior`) and its evidence-chosen ``rho``."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from sklearn_qbsp import QBSPRegressor
from sklearn_qbsp.kernels.linear import (
    PATH_RHO_GRID,
    PRIOR_SCALE_GRID,
    best_path_prior,
    linear_posterior,
    node_linear_stats,
    path_log_evidence,
    path_posterior,
    regressors,
)

# Root 0 with children 1 and 2; node 1 with children 3 and 4. Leaves: 2, 3, 4.
LEFT = np.array([1, 3, -1, -1, -1])
RIGHT = np.array([2, 4, -1, -1, -1])
#: Edges between nodes (path lengths), for the dense prior.
DIST = np.array([[0, 1, 1, 2, 2], [1, 0, 2, 1, 1], [1, 2, 0, 3, 3], [2, 1, 3, 0, 2],
                 [2, 1, 3, 2, 0]])
SIGMA2, PRIOR_VAR = 0.4, 1.7


def _small_tree(seed: int = 0):
    rng = np.random.default_rng(seed)
    leaf = rng.choice([2, 3, 4], size=18)
    X = regressors(rng.normal(size=(18, 1)))
    y = X @ np.array([0.3, -0.8]) + rng.normal(scale=0.6, size=18)
    w = np.ones(18)
    xx, xy = node_linear_stats(LEFT, RIGHT, leaf, X, y, w)
    return leaf, X, y, xx, xy


def _dense(leaf, X, y, rho):
    """The same model by brute force: the joint Gaussian of every node's coefficients, with
    ``Cov(beta_a, beta_b) = v rho^dist(a, b) I``, conditioned on every point."""
    p = X.shape[1]
    prior = np.kron(PRIOR_VAR * rho ** DIST, np.eye(p))
    design = np.zeros((y.shape[0], 5 * p))
    for i, k in enumerate(leaf):
        design[i, k * p:(k + 1) * p] = X[i]
    cov = np.linalg.inv(np.linalg.inv(prior) + design.T @ design / SIGMA2)
    mean = cov @ design.T @ y / SIGMA2
    evidence = multivariate_normal(np.zeros(y.shape[0]),
                                   SIGMA2 * np.eye(y.shape[0]) + design @ prior @ design.T)
    return mean.reshape(5, p), cov, evidence.logpdf(y)


@pytest.mark.parametrize("rho", [0.3, 0.9])
def test_message_passing_equals_the_dense_joint_posterior(rho):
    leaf, X, y, xx, xy = _small_tree()
    mean, root = path_posterior(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, rho)
    dense_mean, dense_cov, _ = _dense(leaf, X, y, rho)
    np.testing.assert_allclose(mean, dense_mean, rtol=1e-9, atol=1e-12)
    for k in range(5):
        np.testing.assert_allclose(root[k].T @ root[k], dense_cov[2 * k:2 * k + 2, 2 * k:2 * k + 2],
                                   rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.99])
def test_evidence_is_the_gaussian_marginal_of_the_targets(rho):
    leaf, X, y, xx, xy = _small_tree(1)
    *_, expected = _dense(leaf, X, y, rho)
    # path_log_evidence leaves out the rho-free terms of the leaves' points.
    free = -0.5 * y.shape[0] * np.log(2 * np.pi * SIGMA2) - (y @ y) / (2 * SIGMA2)
    got = path_log_evidence(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, rho) + free
    assert got == pytest.approx(expected, rel=1e-10)


def test_rho_zero_is_independent_leaves_and_rho_one_a_single_model():
    _, _, _, xx, xy = _small_tree(2)
    leaves = LEFT < 0
    alone, alone_root = linear_posterior(xx, xy, SIGMA2, PRIOR_VAR)
    mean, root = path_posterior(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, 0.0)
    np.testing.assert_allclose(mean[leaves], alone[leaves], rtol=1e-12, atol=1e-14)
    cov = np.einsum("mji,mjk->mik", root, root)
    alone_cov = np.einsum("mji,mjk->mik", alone_root, alone_root)
    np.testing.assert_allclose(cov[leaves], alone_cov[leaves], rtol=1e-12, atol=1e-14)
    pooled, _ = path_posterior(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, 1.0)
    np.testing.assert_allclose(pooled, np.broadcast_to(alone[0], pooled.shape), rtol=1e-12)


def test_best_prior_is_the_coordinate_ascent_of_the_evidence():
    _, _, _, xx, xy = _small_tree(3)

    def evidence(rho, scale):
        return path_log_evidence(LEFT, RIGHT, xx, xy, SIGMA2, scale * PRIOR_VAR, rho)

    rho, scale = best_path_prior(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR)
    assert rho in PATH_RHO_GRID and scale in PRIOR_SCALE_GRID
    # A grid optimum in each coordinate, and no worse than the sampler's model.
    assert evidence(rho, scale) >= max(evidence(r, scale) for r in PATH_RHO_GRID)
    assert evidence(rho, scale) >= max(evidence(rho, f) for f in PRIOR_SCALE_GRID) - 1e-9
    assert evidence(rho, scale) >= evidence(0.0, 1.0)


def _linear_data(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, 5))
    return X, X @ np.array([1.0, -2.0, 0.5, 0.0, 1.5]) + rng.normal(scale=0.3, size=n)


def test_a_target_linear_everywhere_is_pooled_across_leaves():
    """One linear model everywhere, cut into 16 leaves: each leaf alone estimates its six
    coefficients from a sixteenth of the points, the path model from all of them."""
    X, y = _linear_data(800, 0)
    X_test, y_test = _linear_data(2000, 1)
    model = QBSPRegressor(max_leaf_nodes=16, leaf_model="linear", n_particles=5,
                          n_stages=4, random_state=0).fit(X, y)
    tree = model.trees_[0]
    assert tree.path_rho > 0.99  # the evidence sees one model
    mse_path = np.mean((model.predict(X_test) - y_test) ** 2)
    model.trees_ = [replace(tree, path_rho=0.0, path_prior_scale=1.0)]
    mse_alone = np.mean((model.predict(X_test) - y_test) ** 2)
    # The noise alone costs 0.09; with 16 leaves of about 50 points and 6 coefficients, each
    # leaf's estimation error adds about 0.09 * 6 / 50 = 0.011, pooled about 0.09 * 6 / 800.
    assert mse_path < 0.09 * 1.05
    assert mse_alone > mse_path + 0.005


def test_the_learners_trees_keep_independent_leaves():
    """Only the estimator's trees predict with the path model: the sampler's trees, which
    its Gibbs step and later batches read, keep ``path_rho = 0``."""
    X, y = _linear_data(400, 2)
    model = QBSPRegressor(max_leaf_nodes=8, leaf_model="linear", n_particles=5, n_stages=4,
                          random_state=0).fit(X, y)
    assert model.trees_[0].path_rho > 0.0
    learner_tree = model._learner.trees[0]
    assert (learner_tree.path_rho, learner_tree.path_prior_scale) == (0.0, 1.0)
    constant = QBSPRegressor(max_leaf_nodes=8, n_particles=5, n_stages=4,
                             random_state=0).fit(X, y)
    assert constant.trees_[0].path_rho == 0.0


def test_a_path_model_that_fails_to_factorise_leaves_the_model_unchanged(monkeypatch):
    """A batch whose path posterior cannot be factorised is refused with a ValueError, and
    the model, its random state included, is as before: the next batch gives what it would
    have given without the refused one."""
    X, y = _linear_data(600, 4)
    params = {"max_leaf_nodes": 4, "leaf_model": "linear", "n_particles": 5, "n_stages": 4,
              "refresh_every": 1, "random_state": 0}
    model = QBSPRegressor(**params).partial_fit(X[:200], y[:200])
    twin = QBSPRegressor(**params).partial_fit(X[:200], y[:200])

    def fail(*args, **kwargs):
        raise np.linalg.LinAlgError("Matrix is not positive definite")

    with monkeypatch.context() as patch:
        patch.setattr("sklearn_qbsp._tree.best_path_prior", fail)
        with pytest.raises(ValueError, match="the model is unchanged"):
            model.partial_fit(X[200:400], y[200:400])
    assert model.n_batches_ == 1
    model.partial_fit(X[400:], y[400:])
    twin.partial_fit(X[400:], y[400:])
    np.testing.assert_array_equal(model.predict(X), twin.predict(X))
