"""QBSPForestRegressor: accuracy, parallel backends, Dask, and scikit-learn / dask-ml tools."""

import joblib
import numpy as np
import pytest
from sklearn.model_selection import GridSearchCV, cross_val_score
from sklearn.multioutput import MultiOutputRegressor

from sklearn_qbsp import QBSPForestRegressor, QBSPRegressor
from sklearn_qbsp import forest as forest_module
from sklearn_qbsp._online import OnlineLearner
from sklearn_qbsp.kernels.cut import route


def _data(seed, n, noise=0.3):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3))
    f = np.sin(2 * X[:, 0] + X[:, 1]) + 0.3 * X[:, 2]
    return X, f + noise * rng.normal(size=n), f


def _mse(model, seed=0):
    X, y, _ = _data(seed, 3000)
    X_test, _, f_test = _data(seed + 1, 3000)
    return np.mean((model.fit(X, y).predict(X_test) - f_test) ** 2)


def test_forests_beat_a_single_tree():
    # Measured: one tree 0.095, a mean of 5 trees 0.064, a backfitted sum of 5 trees 0.068.
    single = _mse(QBSPRegressor(random_state=0))
    assert _mse(QBSPForestRegressor(5, random_state=0)) < 0.85 * single
    assert _mse(QBSPForestRegressor(5, combine="sum", random_state=0)) < 0.85 * single


@pytest.mark.parametrize("combine", ["mean", "sum"])
def test_shapes_std_and_attributes(combine):
    X, y, _ = _data(0, 600)
    Y = np.column_stack([y, -y])
    forest = QBSPForestRegressor(3, combine=combine, max_leaf_nodes=8, random_state=0).fit(X, Y)
    mean, std = forest.predict(X, return_std=True)
    assert mean.shape == std.shape == Y.shape and np.all(std > 0)
    assert forest.apply(X).shape == (600, 3, 2)
    assert len(forest.estimators_) == 3 and forest.n_outputs_ == 2
    assert forest.get_n_leaves() == sum(t.get_n_leaves() for t in forest.estimators_)
    assert forest.feature_importances_.sum() == pytest.approx(1.0)


def test_mean_forest_std_is_the_mixture_spread():
    X, y, _ = _data(0, 600)
    forest = QBSPForestRegressor(4, max_leaf_nodes=8, random_state=0).fit(X, y)
    means, stds = zip(*(t.predict(X[:5], return_std=True) for t in forest.estimators_),
                      strict=True)
    draws = np.random.default_rng(0).normal(np.array(means), np.array(stds),
                                            size=(200_000, 4, 5))
    _, std = forest.predict(X[:5], return_std=True)
    np.testing.assert_allclose(std, draws.reshape(-1, 5).std(axis=0), rtol=0.01)


def _predictions(forest, X, y):
    return forest.fit(X, y).predict(X)


def test_model_does_not_depend_on_jobs_or_backend():
    X, y, _ = _data(0, 800)
    make = lambda **kw: QBSPForestRegressor(4, max_leaf_nodes=8, random_state=3, **kw)  # noqa: E731
    sequential = _predictions(make(n_jobs=1), X, y)
    np.testing.assert_array_equal(_predictions(make(n_jobs=2), X, y), sequential)
    with joblib.parallel_backend("loky", n_jobs=2):
        np.testing.assert_array_equal(_predictions(make(n_jobs=2), X, y), sequential)


def test_dask_backend_on_a_local_cluster_equals_the_sequential_fit():
    distributed = pytest.importorskip("distributed")
    X, y, _ = _data(0, 800)
    make = lambda: QBSPForestRegressor(4, max_leaf_nodes=8, n_jobs=-1, random_state=3)  # noqa: E731
    sequential = _predictions(make(), X, y)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        with joblib.parallel_backend("dask"), distributed.get_task_stream(client) as tasks:
            forest = make().fit(X, y)
        # The trees really ran on the workers: the scheduler recorded the fit's tasks there.
        workers = set(client.scheduler_info()["workers"])
        ran_on = {task["worker"] for task in tasks.data}
        assert tasks.data and ran_on <= workers, (ran_on, workers)
    np.testing.assert_array_equal(forest.predict(X), sequential)


def test_dask_ml_incremental_streams_blocks_into_partial_fit():
    da = pytest.importorskip("dask.array")
    wrappers = pytest.importorskip("dask_ml.wrappers")
    X, y, _ = _data(0, 4000)
    dX = da.from_array(X, chunks=(1000, 3))
    dy = da.from_array(y, chunks=1000)
    inc = wrappers.Incremental(QBSPRegressor(max_leaf_nodes=8, random_state=0),
                               shuffle_blocks=False)
    inc.fit(dX, dy)
    manual = QBSPRegressor(max_leaf_nodes=8, random_state=0)
    for start in range(0, 4000, 1000):
        manual.partial_fit(X[start:start + 1000], y[start:start + 1000])
    np.testing.assert_array_equal(inc.estimator_.predict(X), manual.predict(X))


def test_scikit_learn_tools():
    X, y, _ = _data(0, 600)
    scores = cross_val_score(QBSPRegressor(max_leaf_nodes=8, random_state=0), X, y, cv=3)
    assert np.all(scores > 0.5)
    search = GridSearchCV(QBSPRegressor(random_state=0), {"max_leaf_nodes": [2, 16]}, cv=3)
    assert search.fit(X, y).best_params_ == {"max_leaf_nodes": 16}
    Y = np.column_stack([y, 2 * y])
    multi = MultiOutputRegressor(QBSPRegressor(max_leaf_nodes=8, random_state=0)).fit(X, Y)
    assert multi.predict(X).shape == (600, 2)


def test_forest_partial_fit_and_bad_batches():
    X, y, _ = _data(0, 2000)
    forest = QBSPForestRegressor(3, max_leaf_nodes=8, random_state=0)
    forest.partial_fit(X[:1000], y[:1000])
    before = forest.predict(X)
    with pytest.raises(ValueError, match="X has 2 features"):
        forest.partial_fit(X[:10, :2], y[:10])
    with pytest.raises(ValueError, match="NaN"):
        forest.partial_fit(np.full((10, 3), np.nan), y[:10])
    with pytest.raises(ValueError, match="outputs"):
        forest.partial_fit(X[:10], np.column_stack([y[:10], y[:10]]))
    np.testing.assert_array_equal(forest.predict(X), before)
    forest.partial_fit(X[1000:], y[1000:])
    assert not np.array_equal(forest.predict(X), before)


def _output_values(learner, X):
    """Each output's value by the learner's current trees, its target mean where it has no
    tree yet, with ``X`` standardised here (as the estimator does on its first batch)."""
    scaled = (X - X.mean(axis=0)) / X.std(axis=0)
    values = np.tile(learner.y_center, (len(X), 1))
    for z, flat in enumerate(learner.trees):
        if flat is not None:
            feat = learner.pairs[np.maximum(flat.pair, 0)]
            leaf = np.empty(len(X), dtype=np.int64)
            route(scaled, np.column_stack((flat.left, feat)), flat.cut, leaf)
            values[:, z] = learner.y_center[z] + learner.y_scale[z] * flat.node_mean()[leaf]
    return values


def test_sum_forest_ranks_the_total_q(monkeypatch):
    """Every tree of a sum forest gets the ranking thresholds of the forest's total: with
    ``O`` the other trees' sum and ``Q = O + this tree's values``, output ``j`` keeps the
    target's argmax where it is ``j`` when ``O_j + v > max_{z != j} Q_z``, and elsewhere when
    ``O_j + v < Q_target``, the other outputs already ranking the target first."""
    rng = np.random.default_rng(3)
    X = rng.normal(size=(300, 2))
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1]), 0.5 * X[:, 0] * X[:, 1]])
    Y += 0.1 * rng.normal(size=Y.shape)
    forest = QBSPForestRegressor(3, combine="sum", n_backfit_sweeps=2, max_leaf_nodes=6,
                                 n_particles=4, n_stages=3, random_state=0)
    set_ranking = OnlineLearner._set_ranking
    fit_tree = forest_module._fit_tree
    checked, fitting = [], []

    def spy_fit(tree, *args):
        fitting.append(tree)
        return fit_tree(tree, *args)

    def spy(learner, data, points, j, rank_offset=None, rank_sign=False):
        set_ranking(learner, data, points, j, rank_offset, rank_sign)
        tree = fitting[-1]
        others = [t for t in forest.estimators_ if t is not tree and hasattr(t, "trees_")]
        offset = sum((t.predict(X) for t in others), np.zeros_like(Y))
        q = offset + _output_values(learner, X)
        q_others = np.delete(q, j, axis=1)
        other_idx = np.delete(np.arange(Y.shape[1]), j)
        target = Y.argmax(axis=1)
        mode = np.where(target == j, 1, -1)
        mode[(target != j) & (other_idx[q_others.argmax(axis=1)] != target)] = 0
        thr = np.where(target == j, q_others.max(axis=1), q[np.arange(len(X)), target])
        thr = (thr - offset[:, j] - learner.y_center[j]) / learner.y_scale[j]
        np.testing.assert_array_equal(data.rank_mode, mode)
        np.testing.assert_allclose(data.rank_thr[mode != 0], thr[mode != 0], rtol=1e-9,
                                   atol=1e-9)
        checked.append(np.abs(offset).max() > 0)

    monkeypatch.setattr(OnlineLearner, "_set_ranking", spy)
    monkeypatch.setattr(forest_module, "_fit_tree", spy_fit)
    forest.fit(X, Y)
    # 3 trees x 2 sweeps x 3 outputs, all but the very first tree's with a nonzero offset.
    assert len(checked) == 18 and sum(checked) == 15
    assert not any(hasattr(t, "_rank_offset") and t._rank_offset is not None
                   for t in forest.estimators_)
