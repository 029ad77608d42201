"""Issue 11, items 1-2: the estimator at extreme scales of X, y and sample weights.

A fit on ``c * y`` predicts ``c`` times the fit on ``y``, a fit on ``c * X`` predicts on
``c * X`` what the fit on ``X`` predicts on ``X`` (its cuts' coefficients divided by ``c``),
sample weights count as observations (a tiny weight is a tiny observation), and batches the
frozen scaling cannot represent, or that would make a leaf value non-finite, are refused with
the model left as it was.
"""

from dataclasses import replace

import numpy as np
import pytest

from sklearn_qbsp import QBSPForestRegressor, QBSPRegressor
from sklearn_qbsp.tree import CONSTANT_SPREAD, MAX_STANDARDISED, MAX_TOTAL_WEIGHT

SCALES = [1e-200, 1e-100, 1e-13, 1e100, 1e200]
#: Scaling changes the standardised data by rounding only (a few ulps), which moves leaf means
#: and cut offsets by as much but changes no discrete choice of the sampler.
RTOL = 1e-9


def _data(n=300, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, size=(n, 3))
    y = np.sin(3.0 * X[:, 0]) + X[:, 1] * X[:, 2] + 0.1 * rng.normal(size=n)
    return X, y


def _model(**params):
    return QBSPRegressor(max_leaf_nodes=8, n_particles=5, n_stages=4, random_state=0,
                         n_threads=1, **params)


def _state(model):
    """Everything a refused batch must leave as it was."""
    X, _ = _data(50, seed=9)
    return (model.predict(X).copy(), model.n_batches_, model.n_seen_, model.get_n_leaves(),
            model._learner.rng.bit_generator.state)


def _assert_same_state(before, after):
    np.testing.assert_array_equal(before[0], after[0])
    assert before[1:] == after[1:]


@pytest.mark.parametrize("c", SCALES)
def test_target_scale(c):
    X, y = _data()
    reference = _model().fit(X, y)
    scaled = _model().fit(X, c * y)
    for tree, tree_c in zip(reference.trees_, scaled.trees_, strict=True):
        np.testing.assert_array_equal(tree.left, tree_c.left)
    np.testing.assert_allclose(scaled.predict(X), c * reference.predict(X), rtol=RTOL)
    _, std = reference.predict(X, return_std=True)
    _, std_c = scaled.predict(X, return_std=True)
    np.testing.assert_allclose(std_c, c * std, rtol=RTOL)


@pytest.mark.parametrize("c", SCALES)
def test_feature_scale(c):
    X, y = _data()
    reference = _model().fit(X, y)
    scaled = _model().fit(c * X, y)
    np.testing.assert_allclose(scaled.x_scale_, c * reference.x_scale_, rtol=RTOL)
    np.testing.assert_allclose(scaled.predict(c * X), reference.predict(X), rtol=RTOL)
    tree, tree_c = reference.trees_[0], scaled.trees_[0]
    np.testing.assert_array_equal(tree.left, tree_c.left)
    # Same cuts in scaled units; in original units the coefficients carry 1 / c.
    np.testing.assert_allclose(tree_c.cut, tree.cut, rtol=RTOL, atol=1e-12)
    _, coef, threshold = reference._routing(tree)
    _, coef_c, threshold_c = scaled._routing(tree_c)
    np.testing.assert_allclose(coef_c * c, coef, rtol=RTOL, atol=1e-12)
    np.testing.assert_allclose(threshold_c, threshold, rtol=RTOL, atol=1e-12)


@pytest.mark.parametrize("c", [1e-200, 1e-13, 1e13, 1e40])
def test_weights_count_as_observations(c):
    """Weights are counts: ``c * w`` is ``c`` times the evidence, finite at every scale."""
    X, y = _data()
    w = np.random.default_rng(1).integers(1, 4, size=y.shape[0]).astype(float)
    scaled = _model().fit(X, y, sample_weight=c * w)
    assert scaled.n_seen_ == pytest.approx(c * w.sum(), rel=1e-12)
    assert np.isfinite(scaled.predict(X)).all()
    if c * w.sum() < scaled.min_samples_split:
        # Too little weight to cut even the root: the prior's one leaf, at the weighted mean.
        assert scaled.get_n_leaves() == 1
        np.testing.assert_allclose(scaled.predict(X), np.average(y, weights=w), rtol=1e-9)
    else:
        assert scaled.get_n_leaves() > 1


def test_a_tiny_weight_is_a_tiny_observation():
    """One row weighted 1e-60 changes the fit by rounding only; it does not make the other
    rows count as 1e60 observations each."""
    X, y = _data()
    w = np.ones(y.shape[0])
    w[0] = 1e-60
    tiny = _model().fit(X, y, sample_weight=w)
    assert tiny.n_seen_ == pytest.approx(y.shape[0] - 1, rel=1e-12)
    w[0] = 0.0
    dropped = _model().fit(X, y, sample_weight=w)
    np.testing.assert_allclose(tiny.predict(X), dropped.predict(X), rtol=RTOL)


@pytest.mark.parametrize("c", [1e-200, 1e200])
def test_streamed_scale(c):
    """Later batches are scaled with the first batch's frozen units: the same invariance."""
    X, y = _data(400)
    reference, scaled = _model(refresh_every=2), _model(refresh_every=2)
    for rows in np.array_split(np.arange(400), 4):
        reference.partial_fit(X[rows], y[rows])
        scaled.partial_fit(c * X[rows], c * y[rows])
    np.testing.assert_allclose(scaled.predict(c * X), c * reference.predict(X), rtol=RTOL)


def test_huge_target_fit_is_finite():
    """Issue 11: ``fit(X, y * 1e200)`` predicted NaN (the variance overflowed)."""
    X, y = _data()
    model = _model().fit(X, y * 1e200)
    assert np.isfinite(model.y_scale_).all()
    assert np.isfinite(model.predict(X)).all()
    assert model.get_n_leaves() == 8


def test_huge_features_fit():
    """Issue 11: ``|X|`` above 1e154 gave ``x_scale_ = inf`` and a single leaf."""
    X, y = _data()
    model = _model().fit(X * 1e160, y)
    assert np.isfinite(model.x_scale_).all()
    assert model.get_n_leaves() == 8
    np.testing.assert_allclose(model.predict(X * 1e160), _model().fit(X, y).predict(X),
                               rtol=RTOL)


def test_tiny_target_spread_is_not_constant():
    """Issue 11: y with standard deviation under 1e-12 was fitted as a constant (R^2 0)."""
    X, y = _data()
    model = _model().fit(X, y * 1e-13)
    assert model.y_scale_[0] == pytest.approx(1e-13 * np.std(y), rel=1e-12)
    assert model.score(X, y * 1e-13) == pytest.approx(_model().fit(X, y).score(X, y),
                                                      rel=1e-9)


@pytest.mark.parametrize("value", [0.0, 3.0, -2e-200, 7e250])
def test_constant_columns(value):
    """A constant column (relative spread below CONSTANT_SPREAD) is scaled by its magnitude:
    it takes no part in the cuts and its target is predicted exactly."""
    X, y = _data()
    X[:, 1] = value
    model = _model().fit(X, np.full(y.shape[0], value))
    assert model.x_scale_[1] == (abs(value) if value else 1.0)
    np.testing.assert_allclose(model.predict(X), value, rtol=1e-12)
    noisy = value * (1.0 + CONSTANT_SPREAD / 10 * np.random.default_rng(0).normal(size=300))
    assert _model().fit(X, noisy).y_scale_[0] == (np.abs(noisy).max() if value else 1.0)


def test_integer_weights_are_repetitions():
    """Integer weights act exactly as repeated rows."""
    X, y = _data(100)
    w = np.random.default_rng(2).integers(0, 4, size=100)
    weighted = _model().fit(X, y, sample_weight=w)
    repeated = _model().fit(np.repeat(X, w, axis=0), np.repeat(y, w))
    np.testing.assert_allclose(weighted.predict(X), repeated.predict(X), rtol=1e-7)


def test_weights_beyond_the_count_limit_are_refused():
    """Issue 11: weights of 1e200 gave one leaf, silently; a total weight that cannot be
    represented is now refused, and a refused batch leaves the model as it was."""
    X, y = _data()
    w = np.full(y.shape[0], 1e200)
    with pytest.raises(ValueError, match="total weight"):
        _model().fit(X, y, sample_weight=w)
    model = _model().partial_fit(X, y)
    before = _state(model)
    with pytest.raises(ValueError, match="total weight"):
        model.partial_fit(X[:10], y[:10], sample_weight=np.full(10, MAX_TOTAL_WEIGHT))
    _assert_same_state(before, _state(model))


def test_partial_fit_of_huge_features_is_refused():
    """Issue 11: a 50-row batch scaled by 1e200 after a normal first batch aborted the process
    (hull buffer overrun) or raised ZeroDivisionError; it is now refused before any kernel."""
    X, y = _data()
    model = _model().partial_fit(X, y)
    before = _state(model)
    with pytest.raises(ValueError, match=r"X has values .* standard deviations"):
        model.partial_fit(X[:50] * 1e200, y[:50])
    _assert_same_state(before, _state(model))
    # The refused batch left no trace: the next batch gives what it gives on a fresh stream.
    model.partial_fit(X[50:100], y[50:100])
    np.testing.assert_array_equal(
        model.predict(X), _model().partial_fit(X, y).partial_fit(X[50:100], y[50:100])
        .predict(X))


def test_partial_fit_of_huge_targets_is_refused():
    """Issue 11: a batch with y scaled by 1e300 was accepted and the model predicted NaN for
    ever after."""
    X, y = _data()
    model = _model().partial_fit(X, y)
    before = _state(model)
    with pytest.raises(ValueError, match=r"y has values .* standard deviations"):
        model.partial_fit(X[:50], y[:50] * 1e300)
    _assert_same_state(before, _state(model))
    # Within MAX_STANDARDISED the batch is taken in and every prediction stays finite.
    model.partial_fit(X[:50], y[:50] * MAX_STANDARDISED / 10)
    assert np.isfinite(model.predict(X)).all()


def test_non_finite_leaf_values_are_refused(monkeypatch):
    """The last line of defence: a learner whose new trees hold a non-finite leaf value is
    never swapped in."""
    from sklearn_qbsp._online import OnlineLearner

    X, y = _data()
    model = _model().partial_fit(X, y)
    before = _state(model)
    update = OnlineLearner.update

    def poisoned(self, *args, **kwargs):
        new = update(self, *args, **kwargs)
        stats = new.trees[0].stats.copy()
        stats[-1, 1] = np.inf
        new.trees[0] = replace(new.trees[0], stats=stats)
        return new

    monkeypatch.setattr(OnlineLearner, "update", poisoned)
    with pytest.raises(ValueError, match="non-finite"):
        model.partial_fit(X[:50], y[:50])
    _assert_same_state(before, _state(model))
    with pytest.raises(ValueError, match="non-finite"):
        _model().fit(X, y)


@pytest.mark.parametrize("combine", ["mean", "sum"])
def test_forest_refuses_before_any_tree_changes(combine):
    """A forest validates a batch against its first tree's frozen scaling before any tree
    learns, so a refused batch leaves every tree as it was."""
    X, y = _data()
    forest = QBSPForestRegressor(n_estimators=2, combine=combine, max_leaf_nodes=8,
                                 n_particles=5, n_stages=4, random_state=0).partial_fit(X, y)
    before = [_state(tree) for tree in forest.estimators_]
    with pytest.raises(ValueError, match="standard deviations"):
        forest.partial_fit(X[:50], y[:50] * 1e300)
    for state, tree in zip(before, forest.estimators_, strict=True):
        _assert_same_state(state, _state(tree))
