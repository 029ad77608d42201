"""partial_fit: drift, hull coverage, bounded memory, and batches that must not change a model."""

import pickle

import numpy as np
import pytest
from sklearn.metrics import mean_absolute_error

from sklearn_qbsp import QBSPRegressor
from sklearn_qbsp.kernels import hull_perimeter
from sklearn_qbsp.kernels.polygon import DIR_COS, DIR_SIN, PERIMETER_BOUND, perimeter


def _target(X):
    return np.sin(2 * X[:, 0] + X[:, 1]) + 0.3 * X[:, 2]


def _stream(seed, n_batches, size, drift):
    """Batches whose inputs move from N(0, 1) to N(drift, 1): later ones leave the first's hull."""
    rng = np.random.default_rng(seed)
    batches = []
    for i in range(n_batches):
        X = rng.normal(size=(size, 3)) + drift * i / max(n_batches - 1, 1)
        batches.append((X, _target(X) + 0.1 * rng.normal(size=size)))
    return batches


def _arrays(model):
    return [(t.left, t.right, t.pair, t.cut, t.stats, t.supports) for t in model.trees_]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_drifting_stream_matches_a_batch_fit_and_hulls_cover_it(seed):
    batches = _stream(seed, 10, 2000, drift=3.0)
    X_test = np.concatenate([X for X, _ in _stream(seed + 100, 10, 500, drift=3.0)])
    streamed = QBSPRegressor(random_state=seed)
    for X, y in batches:
        streamed.partial_fit(X, y)
    X_all = np.concatenate([X for X, _ in batches])
    y_all = np.concatenate([y for _, y in batches])
    batch = QBSPRegressor(random_state=seed).fit(X_all, y_all)
    streamed_mae = mean_absolute_error(_target(X_test), streamed.predict(X_test))
    batch_mae = mean_absolute_error(_target(X_test), batch.predict(X_test))
    # Three seeds measured 0.296/0.292/0.286 streamed against 0.314/0.302/0.285 in batch; a
    # tree refreshed on the latest batch alone scores about 0.6 on the whole range.
    assert streamed_mae < 1.15 * batch_mae
    # The root's bounded hulls are those of every point ever seen.
    scaled = (X_all - streamed.x_center_) / streamed.x_scale_
    tree = streamed.trees_[0]
    for p, (i, j) in enumerate(streamed.feature_pairs_):
        _assert_bounds(tree.supports[0, p], scaled[:, [i, j]])


def _assert_bounds(supports, points):
    """The bounded hull ``supports`` is that of ``points``: each support value is attained by
    a point (so it is no larger than it must be) and the perimeter is within the stated
    bound of the exact hull's."""
    proj = points @ np.vstack((DIR_COS, DIR_SIN))
    np.testing.assert_allclose(supports, proj.max(axis=0), rtol=0, atol=1e-12)
    exact = hull_perimeter(points)
    assert exact * (1 - 1e-12) <= perimeter(supports) <= PERIMETER_BOUND * exact


def test_first_partial_fit_is_fit():
    (X, y), = _stream(0, 1, 1500, drift=0.0)
    a = QBSPRegressor(random_state=7).partial_fit(X, y)
    b = QBSPRegressor(random_state=7).fit(X, y)
    np.testing.assert_array_equal(a.predict(X), b.predict(X))


def test_memory_and_pickle_stay_bounded():
    model = QBSPRegressor(max_leaf_nodes=16, reservoir_size=64, random_state=0)
    sizes = {}
    for i, (X, y) in enumerate(_stream(0, 24, 2000, drift=2.0), start=1):
        model.partial_fit(X, y)
        if i in (4, 24):
            sizes[i] = (model._learner.memories[0].n_points, len(pickle.dumps(model)))
    # Per leaf: the reservoir, nothing more.
    tree = model.trees_[0]
    assert sizes[24][0] <= tree.n_leaves * 64
    # Six times the data, at most 1.5 times the memory and the pickle.
    assert sizes[24][0] < 1.5 * sizes[4][0]
    assert sizes[24][1] < 1.5 * sizes[4][1]


def test_points_far_outside_get_their_own_cells():
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, size=(2000, 2))
    # A refresh on this batch (the default waits for more data, see test_online.py).
    model = QBSPRegressor(max_leaf_nodes=8, refresh_every=1, random_state=0).fit(X, X[:, 0])
    far = rng.uniform(9, 10, size=(500, 2))
    model.partial_fit(far, np.full(500, 5.0))
    assert model.predict(far) == pytest.approx(np.full(500, 5.0), abs=0.05)
    assert np.abs(model.predict(X[:200]) - X[:200, 0]).mean() < 0.1


def test_growing_budget_grows_the_tree():
    model = QBSPRegressor(budget="grow", budget_scale=0.05, max_leaf_nodes=None, random_state=0)
    leaves = []
    for X, y in _stream(0, 6, 1000, drift=0.0):
        model.partial_fit(X, y)
        leaves.append(model.get_n_leaves())
    assert model._budget() == pytest.approx(0.05 * 6000 ** 0.25)
    assert leaves[-1] > leaves[0]


@pytest.mark.parametrize(("X", "y", "error"), [
    (np.zeros((10, 4)), np.zeros(10), "X has 4 features, but QBSPRegressor is expecting 3"),
    (np.full((10, 3), np.nan), np.zeros(10), "NaN"),
    (np.zeros((10, 3)), np.full(10, np.inf), "infinity"),
    (np.zeros((0, 3)), np.zeros(0), "0 sample"),
    (np.zeros((10, 3)), np.zeros((10, 2)), "y has 2 outputs but QBSPRegressor was fitted with 1"),
    (np.zeros((10, 3)), np.zeros(9), "inconsistent numbers of samples"),
])
def test_bad_batch_raises_and_leaves_the_model_unchanged(X, y, error):
    (X0, y0), (X1, y1) = _stream(0, 2, 1000, drift=1.0)
    model = QBSPRegressor(max_leaf_nodes=8, random_state=0).partial_fit(X0, y0)
    before = model.predict(X1)
    arrays = _arrays(model)
    memory = model._learner.memories[0].w.copy()
    with pytest.raises(ValueError, match=error):
        model.partial_fit(X, y)
    np.testing.assert_array_equal(model.predict(X1), before)
    for old, new in zip(arrays, _arrays(model), strict=True):
        for u, v in zip(old, new, strict=True):
            np.testing.assert_array_equal(u, v)
    np.testing.assert_array_equal(model._learner.memories[0].w, memory)
    # And it still learns from the next good batch, exactly as if the bad one never came.
    model.partial_fit(X1, y1)
    reference = QBSPRegressor(max_leaf_nodes=8, random_state=0).partial_fit(X0, y0)
    np.testing.assert_array_equal(model.predict(X1), reference.partial_fit(X1, y1).predict(X1))
    assert model.n_seen_ == 2000
    assert np.mean((model.predict(X1) - y1) ** 2) < np.mean((before - y1) ** 2)


def test_extension_keeps_every_node_consistent():
    # After extension alone, each node holds exactly the points routed through it, and the
    # root's bounded hull is that of all of them: a far batch makes parents above the root.
    from sklearn_qbsp._online import extend_tree

    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, size=(1000, 2))
    model = QBSPRegressor(max_leaf_nodes=6, random_state=0).fit(X, X[:, 0])
    new = np.vstack([rng.uniform(0, 1, size=(200, 2)), rng.uniform(3, 4, size=(200, 2))])
    scaled = (np.vstack([X, new]) - model.x_center_) / model.x_scale_
    pairs = model.feature_pairs_
    n = model.trees_[0].n_nodes
    tree, exact, inserted = extend_tree(
        model.trees_[0], np.ones(n, dtype=bool), np.zeros(n, dtype=bool),
        np.ascontiguousarray(scaled[1000:].T), np.zeros(400), np.ones(400), pairs[:, 0].copy(),
        pairs[:, 1].copy(), 1)
    assert exact.all()
    assert inserted.sum() == (tree.n_nodes - n) // 2
    assert tree.n_nodes > model.trees_[0].n_nodes
    assert np.all(tree.right[tree.left >= 0] == tree.left[tree.left >= 0] + 1)
    node = np.zeros(len(scaled), dtype=int)
    active = np.ones(len(scaled), dtype=bool)
    counts = np.zeros(tree.n_nodes)
    while active.any():
        np.add.at(counts, node[active], 1)
        active &= tree.left[node] >= 0
        k = node[active]
        proj = (scaled[active, pairs[tree.pair[k], 0]] * tree.cut[k, 0]
                + scaled[active, pairs[tree.pair[k], 1]] * tree.cut[k, 1])
        node[active] = tree.left[k] + (proj > tree.cut[k, 2])
    np.testing.assert_array_equal(tree.stats[:, 0], counts)
    _assert_bounds(tree.supports[0, 0], scaled)


def test_a_new_parent_inherits_the_flag_of_the_node_it_was_inserted_above():
    # Extension inserts a parent above a node with a new leaf for the point; a later point of
    # the same batch can insert another parent above that new leaf. A new parent holds what
    # the topmost old node below it held (plus new points), so it is exact iff that node is;
    # above new leaves alone it holds new points only, and is exact.
    from sklearn_qbsp._online import extend_tree

    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, size=(1000, 2))
    model = QBSPRegressor(max_leaf_nodes=6, random_state=0).fit(X, X[:, 0])
    pairs = model.feature_pairs_
    n = model.trees_[0].n_nodes
    above_new_leaves = 0
    for seed in range(8):
        new = rng.uniform(-3, 4, size=(60, 2))
        scaled = (new - model.x_center_) / model.x_scale_
        old_exact = rng.random(n) < 0.5
        # The batch's targets are 0, so a new leaf (new points only) is a leaf whose sum of
        # targets is 0; an old one holds fitted points too.
        tree, exact, made = extend_tree(
            model.trees_[0], old_exact, np.zeros(n, dtype=bool), np.ascontiguousarray(scaled.T),
            np.zeros(len(new)), np.ones(len(new)), pairs[:, 0].copy(), pairs[:, 1].copy(), seed)
        new_leaf = (tree.left < 0) & (tree.stats[:, 1] == 0.0)
        old = ~made & ~new_leaf
        assert old.sum() == n
        for p in np.flatnonzero(made):
            level, expected = [p], True
            while level:
                found = [k for k in level if old[k]]
                if found:
                    assert len(found) == 1
                    expected = exact[found[0]]
                    break
                level = [c for k in level if tree.left[k] >= 0
                         for c in (tree.left[k], tree.right[k])]
            else:
                above_new_leaves += 1
            assert exact[p] == expected, (seed, p)
    assert above_new_leaves > 0, "no parent was inserted above a new leaf: the case is untested"
