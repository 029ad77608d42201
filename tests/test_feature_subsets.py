"""Bayesian variable selection of the linear leaves' regressors: the posterior over feature
subsets (:func:`sklearn_qbsp.kernels.linear.feature_subset_weights`) and the mixture the
tree predicts with (:func:`~sklearn_qbsp.kernels.linear.mixture_posterior`)."""

import copy
import pickle
from dataclasses import replace
from math import comb

import numpy as np
import pytest
from scipy.stats import multivariate_normal
from test_path_posterior import DIST, LEFT, RIGHT  # the five-node tree of the path model

from sklearn_qbsp import QBSPRegressor
from sklearn_qbsp.kernels import linear
from sklearn_qbsp.kernels.linear import (
    all_feature_subsets,
    feature_subset_weights,
    mixture_posterior,
    node_linear_stats,
    path_posterior,
    regressors,
    subset_log_prior,
    subset_stats,
)

SIGMA2, PRIOR_VAR, RHO = 0.5, 1.3, 0.8


def _small_tree(seed: int = 0, n: int = 24):
    """Three features, the second one unrelated to the target, weak enough signal that
    several subsets keep weight."""
    rng = np.random.default_rng(seed)
    leaf = rng.choice([2, 3, 4], size=n)
    X = regressors(rng.normal(size=(n, 3)))
    y = X @ np.array([0.2, 0.5, 0.0, -0.3]) + rng.normal(scale=0.7, size=n)
    xx, xy = node_linear_stats(LEFT, RIGHT, leaf, X, y, np.ones(n))
    return leaf, X, y, xx, xy


def _dense_log_evidence(leaf, X, y, mask):
    """The targets' Gaussian marginal when the leaves regress on ``mask``'s columns, under
    the path model's joint prior ``Cov(beta_a, beta_b) = v rho^dist(a, b) I``."""
    Xs = X[:, mask]
    p = Xs.shape[1]
    prior = np.kron(PRIOR_VAR * RHO ** DIST, np.eye(p))
    design = np.zeros((y.shape[0], 5 * p))
    for i, k in enumerate(leaf):
        design[i, k * p:(k + 1) * p] = Xs[i]
    return multivariate_normal(np.zeros(y.shape[0]),
                               SIGMA2 * np.eye(y.shape[0]) + design @ prior @ design.T
                               ).logpdf(y)


def test_subsets_are_every_mask_with_the_intercept_and_the_full_model_last():
    features = all_feature_subsets(4)
    assert features.shape == (8, 4)
    assert features[:, 0].all() and features[-1].all()
    assert len(np.unique(features, axis=0)) == 8
    assert all_feature_subsets(linear.SUBSET_MAX_FEATURES + 2).shape == (
        1, linear.SUBSET_MAX_FEATURES + 2)


def test_beta_binomial_prior_is_uniform_over_the_size_then_the_subset():
    features = all_feature_subsets(5)
    prior = np.exp(subset_log_prior(features))
    assert prior.sum() == pytest.approx(1.0)
    sizes = features[:, 1:].sum(axis=1)
    for k in range(5):
        assert prior[sizes == k] == pytest.approx(np.full(comb(4, k), 1 / (5 * comb(4, k))))


def test_weights_are_prior_times_the_dense_evidence(monkeypatch):
    # Keep every subset, so the weights can be compared with all of them.
    monkeypatch.setattr(linear, "SUBSET_MASS", 1.0)
    leaf, X, y, xx, xy = _small_tree()
    features, weights = feature_subset_weights(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, RHO)
    assert len(features) == 8
    log_post = np.array([_dense_log_evidence(leaf, X, y, mask) for mask in features]) \
        + subset_log_prior(features)
    expected = np.exp(log_post - log_post.max())
    np.testing.assert_allclose(weights, expected / expected.sum(), rtol=1e-8)
    assert np.all(np.diff(weights) <= 0.0)  # most probable first


def test_the_kept_subsets_hold_the_mass_asked_for():
    leaf, X, y, xx, xy = _small_tree()
    features, weights = feature_subset_weights(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, RHO)
    every = np.array([_dense_log_evidence(leaf, X, y, mask)
                      for mask in all_feature_subsets(4)]) \
        + subset_log_prior(all_feature_subsets(4))
    every = np.sort(np.exp(every - every.max()))[::-1]
    every /= every.sum()
    held = np.cumsum(every)
    # The fewest that reach SUBSET_MASS, so one fewer falls short of it.
    assert held[len(features) - 1] >= linear.SUBSET_MASS > (held[len(features) - 2]
                                                             if len(features) > 1 else 0.0)
    assert weights.sum() == pytest.approx(1.0)


def test_mixture_moments_are_the_weighted_subset_moments():
    _, X, _, xx, xy = _small_tree(1)
    features = all_feature_subsets(4)[[7, 5, 1]]
    weights = np.array([0.5, 0.3, 0.2])
    means, roots = zip(*(path_posterior(LEFT, RIGHT, *subset_stats(xx, xy, mask), SIGMA2,
                                        PRIOR_VAR, RHO) for mask in features), strict=True)
    mean, root = mixture_posterior(list(means), list(roots), features, weights)
    # x' beta at one point of every node, by the law of total expectation and variance.
    x = X[0]
    parts_mean = np.array([m @ x[mask] for m, mask in zip(means, features, strict=True)])
    parts_var = np.array([np.sum((r @ x[mask]) ** 2, axis=-1)
                          for r, mask in zip(roots, features, strict=True)])
    np.testing.assert_allclose(mean @ x, weights @ parts_mean, rtol=1e-12)
    total_var = weights @ (parts_var + parts_mean**2) - (weights @ parts_mean) ** 2
    np.testing.assert_allclose(np.sum((root @ x) ** 2, axis=-1), total_var, rtol=1e-9)


def test_one_subset_is_its_posterior_padded_with_zeros():
    _, _, _, xx, xy = _small_tree(2)
    mask = np.array([True, False, True, True])
    sub_mean, sub_root = path_posterior(LEFT, RIGHT, *subset_stats(xx, xy, mask), SIGMA2,
                                        PRIOR_VAR, RHO)
    mean, root = mixture_posterior([sub_mean], [sub_root], mask[None], np.ones(1))
    assert np.array_equal(mean[:, mask], sub_mean) and not mean[:, ~mask].any()
    assert np.array_equal(root[:, mask][:, :, mask], sub_root)
    assert not root[:, ~mask].any() and not root[:, :, ~mask].any()


def test_a_feature_unrelated_to_the_target_is_left_out():
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, size=(2000, 3))
    y = 2.0 * X[:, 0] - X[:, 2] + rng.normal(scale=0.3, size=2000)
    tree = QBSPRegressor(max_leaf_nodes=2, leaf_model="linear", random_state=0).fit(X, y)
    fitted = tree.trees_[0]
    relevant = np.array([True, True, False, True])
    assert np.array_equal(fitted.path_features[0], relevant)
    # Feature 1's inclusion probability, from a 2,000-point Bayes factor against a zero
    # coefficient: under the beta-binomial prior (odds 3 to 1 for a third feature beside two)
    # it exceeds 1/2 only for a chance correlation of about 2.9 standard errors.
    assert fitted.path_weights[fitted.path_features[:, 2]].sum() < 0.5
    # Every leaf's slope on feature 1 is then near 0 in original units.
    _, slope = tree.leaf_linear_models_[0]
    assert np.abs(slope[fitted.left < 0, 1]).max() < 0.05


def test_more_features_than_enumerated_keep_them_all():
    p = linear.SUBSET_MAX_FEATURES + 2
    rng = np.random.default_rng(4)
    X = regressors(rng.normal(size=(40, p - 1)))
    y = X[:, 1] + rng.normal(size=40)
    xx, xy = node_linear_stats(LEFT, RIGHT, rng.choice([2, 3, 4], size=40), X, y, np.ones(40))
    features, weights = feature_subset_weights(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, RHO)
    assert features.shape == (1, p) and features.all() and np.array_equal(weights, [1.0])


def test_at_most_the_kept_count_and_the_most_probable(monkeypatch):
    _, _, _, xx, xy = _small_tree()
    monkeypatch.setattr(linear, "SUBSET_MASS", 1.0)
    every, every_w = feature_subset_weights(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, RHO)
    monkeypatch.setattr(linear, "SUBSET_MAX_KEPT", 2)
    features, weights = feature_subset_weights(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, RHO)
    assert np.array_equal(features, every[:2])
    np.testing.assert_allclose(weights, every_w[:2] / every_w[:2].sum(), rtol=1e-12)


def test_a_subset_without_finite_evidence_gets_no_weight(monkeypatch):
    _, _, _, xx, xy = _small_tree()
    monkeypatch.setattr(linear, "SUBSET_MASS", 1.0)
    every, _ = feature_subset_weights(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, RHO)
    upward = linear._upward

    def failing_first(*args):
        *parts, log_ev = upward(*args)
        return (*parts, np.where(np.arange(len(log_ev)) == 0, np.nan, log_ev))

    monkeypatch.setattr(linear, "_upward", failing_first)
    features, weights = feature_subset_weights(LEFT, RIGHT, xx, xy, SIGMA2, PRIOR_VAR, RHO)
    # Subset 0 (the intercept alone) is left out; the others keep finite weights.
    assert len(features) == 7 and np.isfinite(weights).all()
    assert not any(np.array_equal(mask, every[every[:, 1:].sum(axis=1) == 0][0])
                   for mask in features)


@pytest.mark.parametrize("rho", [0.0, RHO])
def test_node_coef_mixes_the_subsets_at_the_full_models_prior(rho):
    """The tree's posterior is the mixture of its subsets' posteriors, each at the prior
    variance capped on all the features, the one their weights were computed at. The noise
    variance is tiny and one feature's scale large, so that the cap binds."""
    rng = np.random.default_rng(5)
    X = regressors(rng.normal(size=(24, 3)) * np.array([1.0, 1e3, 1.0]))
    y = X @ np.array([0.2, 0.5, 0.0, -0.3])
    leaf = rng.choice([2, 3, 4], size=24)
    xx, xy = node_linear_stats(LEFT, RIGHT, leaf, X, y, np.ones(24))
    sigma2 = 1e-12
    tree = QBSPRegressor(max_leaf_nodes=3, leaf_model="linear", random_state=0).fit(
        rng.normal(size=(30, 3)), rng.normal(size=30)).trees_[0]
    features = all_feature_subsets(4)[[5, 7]]  # without feature 1 (the large one), then all
    weights = np.array([0.6, 0.4])
    tree = replace(tree, left=LEFT, right=RIGHT, lin_xx=xx, lin_xy=xy, sigma2=sigma2,
                   prior_var=PRIOR_VAR, path_rho=rho, path_prior_scale=1.0,
                   path_features=features, path_weights=weights)
    mean, root = tree.node_coef()
    if rho > 0.0:
        v = linear.path_prior_var(xx, sigma2, PRIOR_VAR)
        assert v < PRIOR_VAR  # the cap binds
        parts = [path_posterior(LEFT, RIGHT, *subset_stats(xx, xy, mask), sigma2, v, rho)
                 for mask in features]
    else:
        v = linear.effective_prior_var(xx, sigma2, PRIOR_VAR)
        parts = [linear.linear_posterior(*subset_stats(xx, xy, mask), sigma2, v)
                 for mask in features]
    expected = mixture_posterior([m for m, _ in parts], [r for _, r in parts], features,
                                 weights)
    np.testing.assert_array_equal(mean, expected[0])
    np.testing.assert_array_equal(root, expected[1])


def test_node_coef_is_computed_once_per_tree_and_a_replaced_tree_recomputes():
    """``predict`` asks for the posterior at every call; the tree keeps it, read-only, and a
    tree made from it by ``replace`` (another path model) does not inherit it."""
    rng = np.random.default_rng(2)
    X = rng.normal(size=(200, 3))
    tree = QBSPRegressor(max_leaf_nodes=4, leaf_model="linear", random_state=0).fit(
        X, X @ np.array([1.0, -0.5, 0.0]) + rng.normal(scale=0.1, size=200)).trees_[0]
    mean, root = tree.node_coef()
    again = tree.node_coef()
    assert again[0] is mean and again[1] is root
    assert not mean.flags.writeable and not root.flags.writeable
    other = replace(tree, path_rho=0.0, path_prior_scale=1.0, path_features=None,
                    path_weights=None)
    fresh = replace(other)
    assert other.node_coef()[0] is not mean
    np.testing.assert_array_equal(other.node_coef()[0], fresh.node_coef()[0])
    assert not np.array_equal(other.node_coef()[0], mean)
    # A copy or a pickle holds the tree, not the cache: the same bytes before and after.
    assert copy.deepcopy(tree)._coef is None
    assert pickle.dumps(tree) == pickle.dumps(replace(tree))
