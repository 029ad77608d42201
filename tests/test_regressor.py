"""Behaviour of QBSPRegressor: accuracy against CART, reproducibility, errors, exports."""

import pickle
import re

import numpy as np
import pytest
from sklearn.metrics import mean_squared_error
from sklearn.tree import DecisionTreeRegressor

from sklearn_qbsp import QBSPRegressor, export_text
from sklearn_qbsp.export import oblique_rule

SEEDS = (0, 1, 2)


def _oblique(rng, n):
    X = rng.uniform(-1, 1, size=(n, 2))
    return X, (X[:, 0] + 0.7 * X[:, 1] > 0.1).astype(float)


def _axis_grid(rng, n):
    X = rng.uniform(-1, 1, size=(n, 3))
    return X, np.floor(2 * X[:, 0] + 2) % 2 + (X[:, 1] > 0.3)


def _test_mse(model, make, seed=0):
    rng = np.random.default_rng(seed)
    X, y = make(rng, 2000)
    X_test, y_test = make(rng, 5000)
    model.fit(X, y + 0.1 * rng.normal(size=len(y)))
    return mean_squared_error(y_test, model.predict(X_test))


def test_oblique_boundary_needs_far_fewer_leaves_than_cart():
    # CART needs a staircase of axis cuts along an oblique boundary: with 64 leaves it still
    # misclassifies a band along it, while 4 oblique cells can hold the boundary exactly.
    cart = _test_mse(DecisionTreeRegressor(max_leaf_nodes=64, random_state=0), _oblique)
    for seed in SEEDS:
        qbsp = _test_mse(QBSPRegressor(max_leaf_nodes=4, random_state=seed), _oblique)
        assert qbsp < cart, (seed, qbsp, cart)


@pytest.mark.xfail(strict=True, reason="known gap: on axis-aligned steps a sampled tree's test "
                   "MSE is above CART's at the same leaf count (see docs/algorithm.rst)")
def test_axis_aligned_not_worse_than_cart_at_same_leaf_count():
    for leaves in (16, 32):
        cart = _test_mse(DecisionTreeRegressor(max_leaf_nodes=leaves, random_state=0),
                         _axis_grid)
        qbsp = np.mean([_test_mse(QBSPRegressor(max_leaf_nodes=leaves, random_state=s),
                                  _axis_grid) for s in SEEDS])
        # The spread of CART's test MSE over fresh noise draws is about 10%.
        assert qbsp <= 1.1 * cart, (leaves, qbsp, cart)


def test_axis_aligned_learns_the_structure():
    # What the sampler does reach on the axis-aligned grid: within a few times the noise-free
    # error of CART, far below the variance of the target (0.5).
    for seed in SEEDS:
        assert _test_mse(QBSPRegressor(max_leaf_nodes=32, random_state=seed), _axis_grid) < 0.02


def _fit_small(**params):
    rng = np.random.default_rng(5)
    X = rng.normal(size=(600, 3))
    y = np.sin(X[:, 0]) + X[:, 1] * X[:, 2] + 0.1 * rng.normal(size=600)
    return QBSPRegressor(max_leaf_nodes=12, **params).fit(X, y), X


def _tree_arrays(model):
    return [(t.left, t.right, t.pair, t.cut, t.times, t.stats) for t in model.trees_]


def test_same_random_state_same_tree_and_threads_do_not_matter():
    a, X = _fit_small(random_state=3, n_threads=1)
    b, _ = _fit_small(random_state=3, n_threads=2)
    c, _ = _fit_small(random_state=4)
    for arrays_a, arrays_b in zip(_tree_arrays(a), _tree_arrays(b), strict=True):
        for u, v in zip(arrays_a, arrays_b, strict=True):
            np.testing.assert_array_equal(u, v)
    assert not np.array_equal(a.predict(X), c.predict(X))


def test_pickle_round_trip_is_exact():
    model, X = _fit_small(random_state=0)
    clone = pickle.loads(pickle.dumps(model))
    np.testing.assert_array_equal(model.predict(X), clone.predict(X))
    mean, std = model.predict(X, return_std=True)
    mean2, std2 = clone.predict(X, return_std=True)
    np.testing.assert_array_equal(std, std2)
    np.testing.assert_array_equal(mean, mean2)


def test_multioutput_shapes_counts_and_std():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(800, 2))
    Y = np.column_stack([X[:, 0] > 0, X[:, 0] + X[:, 1], np.sin(3 * X[:, 1])]).astype(float)
    model = QBSPRegressor(max_leaf_nodes=6, random_state=0).fit(X, Y)
    assert model.n_outputs_ == 3
    assert model.predict(X).shape == Y.shape
    _, std = model.predict(X, return_std=True)
    assert std.shape == Y.shape and np.all(std > 0) and np.all(np.isfinite(std))
    leaves = model.apply(X)
    assert leaves.shape == Y.shape
    per_tree = [tree.n_leaves for tree in model.trees_]
    assert model.get_n_leaves() == sum(per_tree) and max(per_tree) <= 6
    for j, tree in enumerate(model.trees_):
        assert np.all(tree.left[leaves[:, j]] < 0)
        np.testing.assert_allclose(np.bincount(leaves[:, j], minlength=tree.n_nodes)[
            tree.left < 0], tree.stats[tree.left < 0, 0])
    assert 1 <= model.get_depth() <= 5
    # A single-column y keeps its shape, a 1-D y gives 1-D predictions.
    assert QBSPRegressor(max_leaf_nodes=3, random_state=0).fit(X, Y[:, :1]).predict(X).shape \
        == (800, 1)
    assert QBSPRegressor(max_leaf_nodes=3, random_state=0).fit(X, Y[:, 0]).predict(X).shape \
        == (800,)


def test_predictive_std_tracks_the_noise():
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, size=(2000, 2))
    clean = X[:, 0] > 0
    stds = []
    for noise in (0.05, 0.5):
        y = clean + noise * rng.normal(size=2000)
        stds.append(QBSPRegressor(max_leaf_nodes=4, random_state=0).fit(X, y)
                    .predict(X, return_std=True)[1].mean())
    # The predictive std estimates the noise (plus a small leaf-mean variance).
    assert stds[0] == pytest.approx(0.05, rel=0.3)
    assert stds[1] == pytest.approx(0.5, rel=0.1)


def test_feature_importances_find_the_informative_pair():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(3000, 4))
    y = (X[:, 1] - X[:, 3] > 0).astype(float)
    imp = QBSPRegressor(max_leaf_nodes=8, random_state=0).fit(X, y).feature_importances_
    assert imp.shape == (4,) and imp.sum() == pytest.approx(1.0)
    assert imp[1] + imp[3] > 0.9


def test_ranking_term_improves_greedy_action_agreement():
    # Two outputs whose difference is small beside their common part: the argmax hinges on a
    # 0.2-high step that regression alone resolves poorly.
    rng = np.random.default_rng(0)

    def data(n):
        X = rng.uniform(-1, 1, size=(n, 3))
        base = 3 * np.sin(2 * X[:, 0]) + 2 * X[:, 1] ** 2
        return X, np.column_stack([base, base + 0.2 * np.tanh(5 * (X[:, 2] - 0.3 * X[:, 0]))])

    X, Y = data(3000)
    X_test, Y_test = data(5000)

    def agreement(rank_weight):
        return np.mean([
            (QBSPRegressor(max_leaf_nodes=16, rank_weight=rank_weight, random_state=s)
             .fit(X, Y).predict(X_test).argmax(axis=1) == Y_test.argmax(axis=1)).mean()
            for s in SEEDS])

    # An agreement rate on 5000 points has a standard error below 0.008.
    assert agreement(5.0) > agreement(0.0) + 0.02


def test_single_feature_cuts_are_thresholds():
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 10, size=(500, 1))
    y = (X[:, 0] > 6.0).astype(float)
    model = QBSPRegressor(max_leaf_nodes=2, random_state=0).fit(X, y)
    text = export_text(model, feature_names=["speed"])
    match = re.match(r"\|--- speed (<=|>=) (-?[\d.]+)", text)
    assert match is not None, text
    assert float(match.group(2)) == pytest.approx(6.0, abs=0.1)
    assert model.feature_importances_ == pytest.approx([1.0])


def test_export_text_rules_hold_for_the_rows_they_route():
    rng = np.random.default_rng(3)
    X = rng.normal(loc=[10.0, -5.0, 0.0], scale=[3.0, 0.01, 1.0], size=(1500, 3))
    y = X[:, 0] * 100 * X[:, 1] + X[:, 2]
    model = QBSPRegressor(max_leaf_nodes=10, random_state=0).fit(X, y)
    tree = model.trees_[0]
    names = ["a", "b", "c", "1"]
    # Route every row from the root and check each printed inequality on the raw features.
    node = np.zeros(len(X), dtype=int)
    for _ in range(model.get_depth()):
        for k in np.flatnonzero(tree.left >= 0):
            rows = node == k
            terms, threshold = oblique_rule(model, tree, k, names)
            lhs = sum(c * X[rows, names.index(name)] for c, name in terms)
            go_left = lhs <= threshold + 1e-9 * max(1.0, abs(threshold))
            node[np.flatnonzero(rows)[go_left]] = tree.left[k]
            node[np.flatnonzero(rows)[~go_left]] = tree.right[k]
    np.testing.assert_array_equal(node, model.apply(X))
    text = export_text(model, feature_names=names[:3])
    assert text.count("value:") == model.get_n_leaves()


def test_budget_mode_respects_the_budget():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(1000, 2))
    y = np.sin(3 * X[:, 0]) * X[:, 1]
    leaves = []
    for budget in (0.3, 3.0):
        model = QBSPRegressor(budget=budget, max_leaf_nodes=None, random_state=0).fit(X, y)
        tree = model.trees_[0]
        assert np.all(tree.times[tree.left >= 0, 1] <= budget)
        leaves.append(model.get_n_leaves())
    assert leaves[0] < leaves[1]


@pytest.mark.parametrize(("X", "y", "message"), [
    ([[0.0, np.nan], [1.0, 2.0]], [1.0, 2.0], "NaN"),
    ([[0.0, np.inf], [1.0, 2.0]], [1.0, 2.0], "infinity"),
    ([[0.0, 1.0], [1.0, 2.0]], [1.0, np.nan], "NaN"),
    (np.zeros((2, 2, 2)), [1.0, 2.0], "dim 3"),
    ([0.0, 1.0, 2.0], [1.0, 2.0, 3.0], "Expected 2D array"),
    (np.empty((0, 2)), np.empty(0), "0 sample"),
    ([[0.0, 1.0], [1.0, 2.0]], [1.0, 2.0, 3.0], "inconsistent numbers of samples"),
    ([["a", "b"], ["c", "d"]], [1.0, 2.0], "could not convert"),
])
def test_bad_input_raises_a_clear_error(X, y, message):
    with pytest.raises(ValueError, match=message):
        QBSPRegressor().fit(X, y)


def test_bad_parameters_and_predict_input():
    X = np.random.default_rng(0).normal(size=(50, 2))
    y = X[:, 0]
    with pytest.raises(ValueError, match="max_leaf_nodes when budget is None"):
        QBSPRegressor(max_leaf_nodes=None).fit(X, y)
    with pytest.raises(ValueError, match="n_particles"):
        QBSPRegressor(n_particles=0).fit(X, y)
    with pytest.raises(ValueError, match="non-zero"):
        QBSPRegressor().fit(X, y, sample_weight=np.zeros(50))
    model = QBSPRegressor(max_leaf_nodes=3, random_state=0).fit(X, y)
    with pytest.raises(ValueError, match="3 features"):
        model.predict(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="NaN"):
        model.predict([[np.nan, 0.0]])
