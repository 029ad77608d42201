"""max_pairs: which feature pairs a tree may cut in, and trees on many features."""

import numpy as np
import pytest

from sklearn_qbsp import DuelingQBSPRegressor, QBSPForestRegressor, QBSPRegressor
from sklearn_qbsp._pairs import (
    AUTO_MAX_PAIRS,
    all_pairs,
    draw_pairs,
    n_pairs_kept,
    screening_scores,
)


@pytest.mark.parametrize(("max_pairs", "n_pairs", "kept"), [
    (None, 1225, 1225), ("auto", 45, 45), ("auto", 1225, AUTO_MAX_PAIRS), ("sqrt", 1225, 35),
    (10, 1225, 10), (5000, 1225, 1225), (0.1, 1225, 123), (1.0, 6, 6), (1e-9, 6, 1),
])
def test_number_of_pairs_kept(max_pairs, n_pairs, kept):
    assert n_pairs_kept(max_pairs, n_pairs) == kept


def test_screening_finds_the_features_that_carry_the_target():
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, size=(3000, 12))
    y = X[:, 3] + np.sin(X[:, 7]) + 0.1 * rng.normal(size=3000)
    scores = screening_scores(X.T.copy(), y[:, None], np.ones(3000))
    assert set(np.argsort(scores)[-2:]) == {3, 7}
    assert np.all(scores >= 0) and np.all(scores <= 1)
    # A constant feature explains nothing.
    X[:, 0] = 1.5
    assert screening_scores(X.T.copy(), y[:, None], np.ones(3000))[0] == 0.0


def test_weights_and_repeated_rows_draw_the_same_pairs():
    rng = np.random.default_rng(1)
    X = rng.uniform(size=(40, 16))
    y = rng.integers(0, 3, size=40).astype(float)
    w = rng.integers(1, 4, size=40).astype(float)
    weighted = draw_pairs(X.T.copy(), y[:, None], w, 20, np.random.default_rng(5))
    repeated = draw_pairs(np.repeat(X, w.astype(int), axis=0).T.copy(),
                          np.repeat(y, w.astype(int))[:, None], np.ones(int(w.sum())), 20,
                          np.random.default_rng(5))
    np.testing.assert_array_equal(weighted, repeated)


def test_half_the_draw_is_the_screened_pairs_and_the_rest_is_random():
    rng = np.random.default_rng(2)
    X = rng.uniform(-2, 2, size=(2000, 30))
    y = X[:, 4] + X[:, 11]
    pairs = [draw_pairs(X.T.copy(), y[:, None], np.ones(2000), 20, np.random.default_rng(s))
             for s in range(5)]
    for chosen in pairs:
        assert chosen.shape == (20, 2)
        assert len({tuple(p) for p in chosen}) == 20
        assert np.all(np.diff(chosen[:, 0] * 30 + chosen[:, 1]) > 0)  # sorted, distinct
        assert [4, 11] in chosen.tolist()
        # Ten pairs hold feature 4 or 11 (the screened half, led by (4, 11)), whatever else.
        assert np.sum(np.isin(chosen, (4, 11)).any(axis=1)) >= 10
    # The random half differs between draws.
    assert len({tuple(map(tuple, c)) for c in pairs}) == 5
    np.testing.assert_array_equal(draw_pairs(X[:, :6].T.copy(), y[:, None], np.ones(2000),
                                             "auto", np.random.default_rng(0)), all_pairs(6))


@pytest.mark.parametrize("make", [
    lambda: QBSPRegressor(max_leaf_nodes=8, n_particles=4, max_pairs=12, random_state=0),
    lambda: QBSPForestRegressor(n_estimators=2, max_leaf_nodes=8, n_particles=4, max_pairs=12,
                                random_state=0),
])
def test_a_tree_on_many_features_cuts_in_its_pairs_only(make):
    rng = np.random.default_rng(3)
    X = rng.uniform(-2, 2, size=(3000, 40))
    y = (X[:, 5] + 0.7 * X[:, 21] > 0.2).astype(float)
    model = make().fit(X, y)
    regressors = getattr(model, "estimators_", [model])
    for reg in regressors:
        assert reg.feature_pairs_.shape == (12, 2)
        tree = reg.trees_[0]
        assert np.all(tree.pair[tree.left >= 0] < 12)
        assert tree.supports.shape[1] == 12
    if len(regressors) == 2:  # each tree of a forest draws its own pairs
        assert not np.array_equal(regressors[0].feature_pairs_, regressors[1].feature_pairs_)
    X_test = rng.uniform(-2, 2, size=(2000, 40))
    truth = (X_test[:, 5] + 0.7 * X_test[:, 21] > 0.2)
    # The oblique pair is among the screened ones, so 8 leaves find the boundary.
    assert np.mean((model.predict(X_test) > 0.5) == truth) > 0.9
    model.partial_fit(X[:500], y[:500])
    assert np.isfinite(model.predict(X_test)).all()


def test_hundred_features_fit_and_predict():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(2000, 100))
    y = X[:, 0] + np.sin(X[:, 1])
    model = QBSPRegressor(max_leaf_nodes=16, n_particles=4, random_state=0).fit(X, y)
    assert model.feature_pairs_.shape == (AUTO_MAX_PAIRS, 2)
    assert np.isfinite(model.predict(X)).all()
    assert np.mean((model.predict(X) - y) ** 2) < 0.5 * np.var(y)


def test_dueling_student_takes_max_pairs():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(800, 12))
    Q = np.column_stack((X[:, 0], -X[:, 0] + X[:, 1]))
    model = DuelingQBSPRegressor(6, 6, n_particles=4, max_pairs=5, random_state=0).fit(X, Q)
    assert model.value_.feature_pairs_.shape == (5, 2)
    assert model.advantage_.feature_pairs_.shape == (5, 2)


def test_bad_max_pairs_is_refused():
    X = np.random.default_rng(0).normal(size=(50, 3))
    for bad in (0, -1, 1.5, "all"):
        with pytest.raises(ValueError, match="max_pairs"):
            QBSPRegressor(max_pairs=bad).fit(X, X[:, 0])
