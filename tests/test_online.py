"""The online learner: exact statistics, the unbiased memory, partial regrowth, transactions."""

import pickle

import numpy as np
import pytest
from sklearn.metrics import mean_absolute_error, r2_score

from sklearn_qbsp import DuelingQBSPRegressor, QBSPForestRegressor, QBSPRegressor, _online
from sklearn_qbsp._online import pps_sample
from sklearn_qbsp.kernels.stats import posterior_mean


def _target(X):
    return np.sin(2 * X[:, 0]) + X[:, 1] * X[:, 2] + 0.5 * X[:, 3]


def _batches(seed, n_batches, size):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_batches):
        X = rng.uniform(-1, 1, size=(size, 4))
        out.append((X, _target(X) + 0.3 * rng.normal(size=size)))
    return out


def test_pps_sample_has_its_inclusion_probabilities_and_exact_total():
    rng = np.random.default_rng(0)
    w = rng.exponential(size=60)
    w[:3] = [40.0, 25.0, 0.0]  # two points certain to be kept, one that never can be
    size = 15
    # The inclusion probabilities by their definition, min(1, c w) adding up to the size,
    # with c found by bisection.
    lo, hi = 0.0, 1e3
    for _ in range(200):
        c = 0.5 * (lo + hi)
        lo, hi = (c, hi) if np.minimum(1.0, c * w).sum() < size else (lo, c)
    pi = np.minimum(1.0, c * w)
    assert pi[0] == pi[1] == 1.0 and pi[2] == 0.0
    y = rng.normal(size=60)
    n_draws = 20_000
    counts = np.zeros(60)
    estimates = np.empty(n_draws)
    for d in range(n_draws):
        idx, ht = pps_sample(w, size, rng)
        assert idx.shape[0] == size and np.unique(idx).shape[0] == size
        assert ht.sum() == pytest.approx(w.sum(), rel=1e-12)
        counts[idx] += 1
        estimates[d] = ht @ y[idx]
    # Binomial counts: every point within 4.5 standard deviations of n * pi (60 points, so a
    # false alarm has probability below 1e-3).
    sd = np.sqrt(n_draws * pi * (1 - pi))
    assert np.all(np.abs(counts - n_draws * pi) <= 4.5 * np.maximum(sd, 1e-9))
    # Horvitz-Thompson: the weighted sum is unbiased for the full sum.
    se = estimates.std() / np.sqrt(n_draws)
    assert abs(estimates.mean() - w @ y) < 4.5 * se


def test_pps_sample_keeps_everything_when_there_is_room():
    w = np.array([1.0, 0.0, 2.5, 3.0])
    idx, ht = pps_sample(w, 3, np.random.default_rng(0))
    np.testing.assert_array_equal(idx, [0, 2, 3])
    np.testing.assert_array_equal(ht, [1.0, 2.5, 3.0])


def test_kept_leaves_hold_the_exact_posterior_mean_of_every_point_routed_to_them():
    batches = _batches(3, 6, 3000)
    model = QBSPRegressor(random_state=0)
    for X, y in batches:
        model.partial_fit(X, y)
    X = np.vstack([b[0] for b in batches])
    ys = (np.concatenate([b[1] for b in batches]) - model.y_center_[0]) / model.y_scale_[0]
    tree = model.trees_[0]
    exact = model._learner.exact[0]
    leaf = model.apply(X)
    n = np.bincount(leaf, minlength=tree.n_nodes).astype(float)
    s = np.bincount(leaf, weights=ys, minlength=tree.n_nodes)
    kept = np.flatnonzero(exact & (tree.left < 0))
    # Cells above the regrown stages survive every refresh (18 of 32 here).
    assert kept.shape[0] >= tree.n_leaves // 4
    np.testing.assert_allclose(tree.node_mean()[kept],
                               posterior_mean(n[kept], s[kept], tree.sigma2, tree.prior_var),
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tree.stats[kept, 0], n[kept], rtol=1e-12)
    # The root always holds every point.
    assert exact[0] and tree.stats[0, 0] == pytest.approx(len(X), rel=1e-12)
    assert tree.stats[0, 1] == pytest.approx(ys.sum(), rel=1e-9, abs=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_stationary_stream_does_not_make_the_tree_worse(seed):
    batches = _batches(seed, 6, 4000)
    X_test = np.random.default_rng(seed + 50).uniform(-1, 1, size=(10_000, 4))
    model = QBSPRegressor(random_state=seed)
    maes = []
    for X, y in batches:
        model.partial_fit(X, y)
        maes.append(mean_absolute_error(_target(X_test), model.predict(X_test)))
    # With the whole tree regrown on the memory at every refresh, this grew by 3-10%; the
    # fit of one batch varies by about 2% between seeds, hence the tolerance.
    assert maes[-1] <= 1.01 * maes[0]


def test_a_failure_inside_the_update_leaves_the_model_bit_identical(monkeypatch):
    (X0, y0), (X1, y1) = _batches(0, 2, 1500)
    model = QBSPRegressor(max_leaf_nodes=8, refresh_every=1, random_state=0).partial_fit(X0, y0)
    before = pickle.dumps(model)

    def broken(*args, **kwargs):
        raise RuntimeError("injected")

    monkeypatch.setattr(_online, "conditional_smc", broken)
    with pytest.raises(RuntimeError, match="injected"):
        model.partial_fit(X1, y1)
    assert pickle.dumps(model) == before
    monkeypatch.undo()
    # The same batch then gives what it gives a model that never failed.
    model.partial_fit(X1, y1)
    fresh = QBSPRegressor(max_leaf_nodes=8, refresh_every=1, random_state=0)
    fresh.partial_fit(X0, y0).partial_fit(X1, y1)
    np.testing.assert_array_equal(model.predict(X1), fresh.predict(X1))


@pytest.mark.parametrize(("leaf_model", "n_sweeps", "expected"), [
    ("linear", "auto", [2, 1, 1]), ("constant", "auto", [1, 1, 1]), ("linear", 3, [3, 3, 3])])
def test_sampler_passes_per_refresh(monkeypatch, leaf_model, n_sweeps, expected):
    """``n_sweeps="auto"`` gives linear leaves a second pass only where the noise variance
    starts at the one-leaf fit's (the first refresh); an integer holds for every refresh."""
    calls = []
    sampler = _online.conditional_smc

    def counted(*args, **kwargs):
        calls[-1] += 1
        return sampler(*args, **kwargs)

    monkeypatch.setattr(_online, "conditional_smc", counted)
    model = QBSPRegressor(max_leaf_nodes=4, refresh_every=1, leaf_model=leaf_model,
                          n_sweeps=n_sweeps, n_particles=3, random_state=0)
    for X, y in _batches(2, 3, 300):
        calls.append(0)
        model.partial_fit(X, y)
    assert calls == expected


def test_one_row_batches_are_extension_only_until_a_refresh_is_due():
    batches = _batches(1, 1, 1200)
    (X, y), = batches
    model = QBSPRegressor(random_state=0).partial_fit(X[:1000], y[:1000])
    refreshes = model._learner.n_refreshes
    memory = model._learner.memories[0].n_points
    for i in range(1000, 1200):
        model.partial_fit(X[i:i + 1], y[i:i + 1])
    assert model._learner.n_refreshes == refreshes  # 200 rows < half the memory
    assert memory > 400
    assert model._learner.pending.n_points == 200
    assert model.trees_[0].stats[0, 0] == pytest.approx(1200)


@pytest.mark.parametrize("first", ["one row", "constant"])
def test_a_stream_that_starts_with_one_row_or_a_constant_batch_learns_like_one_batch(first):
    X, y = _batches(2, 1, 2000)[0]
    if first == "constant":
        y = y.copy()
        y[:50] = 1.0
    step = 1 if first == "one row" else 50
    X_test = np.random.default_rng(9).uniform(-1, 1, size=(5000, 4))
    ratios = []
    # The ratio's spread between seeds is about 0.03 (seeds 0-3 measured 0.94-1.03 for the
    # constant start, before and after bounded hulls), so one seed against 0.95 is a coin
    # flip; the mean of three has a third of the variance.
    for seed in range(3):
        model = QBSPRegressor(random_state=seed)
        for i in range(0, 2000, step):
            model.partial_fit(X[i:i + step], y[i:i + step])
        batch = QBSPRegressor(random_state=seed).fit(X, y)
        ratios.append(r2_score(_target(X_test), model.predict(X_test))
                      / r2_score(_target(X_test), batch.predict(X_test)))
    assert np.mean(ratios) >= 0.95


@pytest.mark.parametrize("make", [
    lambda: QBSPRegressor(max_leaf_nodes=8, random_state=0),
    lambda: QBSPForestRegressor(n_estimators=2, max_leaf_nodes=8, random_state=0),
    lambda: DuelingQBSPRegressor(4, 4, random_state=0),
], ids=["tree", "forest", "dueling"])
def test_stream_settings_changed_between_batches_take_effect(make):
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (1200, 2))
    Y = np.column_stack((X[:, 0], -X[:, 0] + 0.1 * X[:, 1]))
    model = make().partial_fit(X[:1000], Y[:1000])
    trees = {"tree": lambda m: [m], "forest": lambda m: m.estimators_,
             "dueling": lambda m: [m.value_, m.advantage_]}

    def learners():
        kind = ("forest" if hasattr(model, "estimators_") else
                "dueling" if hasattr(model, "value_") else "tree")
        return [tree._learner for tree in trees[kind](model)]

    before = [learner.n_refreshes for learner in learners()]
    # 50 rows are far fewer than "auto" waits for, so only the new refresh_every refreshes.
    model.set_params(refresh_every=1, regrow_stages=3).partial_fit(X[1000:1050], Y[1000:1050])
    for learner, n in zip(learners(), before, strict=True):
        assert learner.settings.refresh_every == 1 and learner.settings.regrow_stages == 3
        assert learner.n_refreshes == n + 1
    model.set_params(refresh_every="auto").partial_fit(X[1050:1100], Y[1050:1100])
    assert [learner.n_refreshes for learner in learners()] == [n + 1 for n in before]


def test_only_stream_settings_may_change_in_a_learner():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (300, 2))
    model = QBSPRegressor(max_leaf_nodes=4, random_state=0).fit(X, X[:, 0])
    with pytest.raises(ValueError, match="n_stages"):
        model._learner.update(X.T, X[:, :1], np.ones(300), stream={"n_stages": 2})
