"""DuelingQBSPRegressor's compressed advantage target (``advantage_scale``)."""

import numpy as np
import pytest

from sklearn_qbsp import DuelingQBSPRegressor
from sklearn_qbsp.dueling import (
    _AUTO_SCALE_FACTOR_ACTIONS,
    _AUTO_SCALE_FACTOR_GAP,
    _auto_scale,
    _compress_advantage,
    _expand_advantage,
    _expand_advantage_std,
)

FAST = {"n_particles": 4, "n_stages": 4}


def _heavy(n: int, seed: int, heavy: bool = True, n_actions: int = 2):
    """States in [-1, 1]^2 whose greedy action switches on the line ``x0 + 0.6 x1 = 0.1``.

    The gap is the signed distance to the line, so typical gaps are a few tenths; with
    ``heavy``, 8% of the states farther than 0.4 from the line (about 4% of all) carry 50
    times their gap. A third action, when asked for, is best in the band ``|d| < 0.15``.
    """
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, 2))
    d = (X[:, 0] + 0.6 * X[:, 1] - 0.1) / np.hypot(1.0, 0.6)
    gap = d.copy()
    if heavy:
        tail = (np.abs(d) > 0.4) & (rng.random(n) < 0.08)
        gap[tail] *= 50
    value = X[:, 0] ** 2 + X[:, 1]
    Q = np.column_stack([value + gap / 2, value - gap / 2])
    if n_actions == 3:
        Q = np.column_stack([Q, value + 0.15 - np.abs(gap)])
    return X, Q


def test_the_map_is_odd_increasing_and_inverted_safely():
    a = np.array([-1e300, -50.0, -1.0, -1e-300, -0.0, 0.0, 1e-300, 1.0, 50.0, 1e300])
    for s in (1e-300, 0.5, 3.0, 1e300):
        g = _compress_advantage(a, s)
        assert np.all(np.isfinite(g)) and np.all(np.diff(g) >= 0)
        np.testing.assert_array_equal(g, -_compress_advantage(-a, s))
        np.testing.assert_allclose(_expand_advantage(g, s), a, rtol=1e-12)
        # |g| <= |A|: the map pulls the tail in and is the identity near 0.
        assert np.all(np.abs(g) <= np.abs(a) * (1 + 1e-15))
    np.testing.assert_allclose(_compress_advantage(np.array([1e-3]), 10.0), 1e-3, rtol=1e-8)
    np.testing.assert_allclose(_compress_advantage(np.array([1e6]), 1.0),
                               np.log(2e6), rtol=1e-12)
    # No compression is the identity, the very array.
    assert _compress_advantage(a, np.inf) is a and _expand_advantage(a, np.inf) is a


def test_the_std_is_mapped_by_the_delta_method():
    g, std, s = np.array([-3.0, 0.0, 0.5, 4.0]), np.array([1e-6, 1e-6, 2e-6, 1e-6]), 2.0
    step = (_expand_advantage(g + std, s) - _expand_advantage(g - std, s)) / 2
    np.testing.assert_allclose(_expand_advantage_std(g, std, s), step, rtol=1e-6)
    # Where cosh(g / s) alone would overflow, the product is still finite when it is.
    wide = _expand_advantage_std(np.array([800.0, -800.0]), np.array([1e-300, 0.0]), 1.0)
    np.testing.assert_allclose(wide[0], np.exp(800.0 - 300 * np.log(10)) / 2, rtol=1e-9)
    assert wide[1] == 0.0
    np.testing.assert_allclose(_expand_advantage(np.array([-800e-300]), 1e-300),
                               -np.exp(800.0 - 300 * np.log(10)) / 2, rtol=1e-9)


def test_auto_scale_is_a_multiple_of_the_median_else_the_mean():
    assert _auto_scale(np.array([[-1.0, 3.0], [2.0, -100.0]]), 2.0) == 2 * 2.5
    assert _auto_scale(np.array([0.0, 0.0, 0.0, 4.0]), 3.0) == 3 * 1.0
    assert _auto_scale(np.zeros((5, 3)), 2.0) == np.inf
    # The mean is taken without overflow.
    assert _auto_scale(np.array([0.0, 0.0, 0.0, 1e308, 1e308]), 2.0) == pytest.approx(0.8e308)


@pytest.mark.parametrize(("n_actions", "leaf_model", "factor"), [
    (2, "constant", _AUTO_SCALE_FACTOR_GAP), (3, "constant", _AUTO_SCALE_FACTOR_ACTIONS),
    (4, "constant", _AUTO_SCALE_FACTOR_ACTIONS), (2, "linear", _AUTO_SCALE_FACTOR_GAP),
    (3, "linear", _AUTO_SCALE_FACTOR_GAP)])
def test_auto_scale_factor_depends_on_the_actions_and_leaves(n_actions, leaf_model, factor):
    """The small factor only with three or more actions and constant leaves: linear leaves
    extrapolate, and the map back grows exponentially in g / s."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 2))
    Q = rng.normal(size=(200, n_actions)) * np.arange(1, n_actions + 1)
    model = DuelingQBSPRegressor(2, 2, random_state=0, leaf_model=leaf_model).fit(X, Q)
    advantage = Q[:, 0] - Q[:, 1] if n_actions == 2 else Q - Q.mean(axis=1, keepdims=True)
    assert model.advantage_scale_ == pytest.approx(factor * np.median(np.abs(advantage)))
    assert _AUTO_SCALE_FACTOR_ACTIONS != _AUTO_SCALE_FACTOR_GAP


@pytest.mark.parametrize("n_actions", [2, 3])
def test_scale_is_fixed_on_the_first_batch_and_predictions_are_in_q_units(n_actions):
    X, Q = _heavy(600, 0, n_actions=n_actions)
    value = Q.mean(axis=1, keepdims=True)
    A = Q[:, 0] - Q[:, 1] if n_actions == 2 else Q - value
    model = DuelingQBSPRegressor(6, 6, random_state=0, **FAST).fit(X, Q)
    factor = _AUTO_SCALE_FACTOR_GAP if n_actions == 2 else _AUTO_SCALE_FACTOR_ACTIONS
    assert model.advantage_scale_ == factor * np.median(np.abs(A))
    g = model.advantage_.predict(X)
    s = model.advantage_scale_
    adv = model.predict_advantage(X)
    expected = s * np.sinh(g / s)
    if n_actions == 2:
        expected = np.column_stack((expected / 2, -expected / 2))
    np.testing.assert_allclose(adv, expected, rtol=1e-12, atol=1e-15)
    # The trees fit the compressed target: their values are far inside the raw tail.
    assert np.abs(g).max() < 0.3 * np.abs(A).max()
    # The map keeps the greedy action of the trees' own values.
    trees = np.column_stack((g, -g)) if n_actions == 2 else g
    np.testing.assert_array_equal(adv.argmax(axis=1), trees.argmax(axis=1))
    mean, std = model.predict(X, return_std=True)
    np.testing.assert_allclose(mean, model.value_.predict(X)[:, None] + adv, rtol=1e-12)
    _, g_std = model.advantage_.predict(X, return_std=True)
    adv_std = np.cosh(g / s) * g_std
    if n_actions == 2:
        adv_std = np.column_stack((adv_std, adv_std)) / 2
    _, v_std = model.value_.predict(X, return_std=True)
    np.testing.assert_allclose(std, np.sqrt(v_std[:, None] ** 2 + adv_std ** 2), rtol=1e-12)

    stream = DuelingQBSPRegressor(6, 6, random_state=0, **FAST).partial_fit(X[:300], Q[:300])
    first = stream.advantage_scale_
    # A later batch with ten times the gaps reuses the first batch's scale.
    stream.partial_fit(X[300:], 10 * Q[300:])
    assert stream.advantage_scale_ == first == factor * np.median(np.abs(A[:300]))


def test_a_float_scale_and_none():
    X, Q = _heavy(300, 1)
    fixed = DuelingQBSPRegressor(4, 4, advantage_scale=0.25, random_state=0, **FAST).fit(X, Q)
    assert fixed.advantage_scale_ == 0.25
    raw = DuelingQBSPRegressor(4, 4, advantage_scale=None, random_state=0, **FAST).fit(X, Q)
    assert raw.advantage_scale_ == np.inf
    # Raw advantages: predict_advantage is the gap tree's own prediction.
    np.testing.assert_array_equal(raw.predict_advantage(X)[:, 0], raw.advantage_.predict(X) / 2)
    # One action: the advantages are all zero, and nothing is compressed.
    single = DuelingQBSPRegressor(3, 3, random_state=0, **FAST).fit(X, Q[:, :1])
    assert single.advantage_scale_ == np.inf


@pytest.mark.parametrize("scale", [0, -1.0, "median", np.inf, np.nan])
def test_bad_advantage_scale_is_refused(scale):
    X, Q = _heavy(50, 0)
    with pytest.raises(ValueError, match="advantage_scale"):
        DuelingQBSPRegressor(2, 2, advantage_scale=scale, **FAST).fit(X, Q)


def test_a_refused_first_batch_leaves_no_scale():
    X, Q = _heavy(50, 0)
    model = DuelingQBSPRegressor(2, 2, random_state=0, **FAST)
    with pytest.raises(ValueError):
        model.partial_fit(X, Q, sample_weight=-np.ones(len(X)))
    assert not hasattr(model, "advantage_scale_") and not hasattr(model, "value_")
    model.partial_fit(X, Q)
    assert np.isfinite(model.advantage_scale_)


def _agreements(heavy: bool, scale) -> np.ndarray:
    X_test, Q_test = _heavy(4000, 999, heavy=False)
    want = Q_test.argmax(axis=1)
    out = []
    for seed in range(5):
        X, Q = _heavy(1000, seed, heavy)
        model = DuelingQBSPRegressor(8, 8, advantage_scale=scale, random_state=seed).fit(X, Q)
        out.append((model.predict_advantage(X_test).argmax(axis=1) == want).mean())
    return np.array(out)


def test_compression_recovers_the_greedy_action_under_heavy_tailed_gaps():
    # Measured on seeds 0-19 (the test uses 0-4): "auto" beat None on every seed, by 0.011
    # to 0.167 (mean 0.096; means of blocks of 5 seeds 0.059 to 0.138, 0.069 on seeds 0-4).
    # The 0.03 margin is half the lowest block mean, about 1.5 standard errors of a mean of
    # 5 seeds below it.
    auto, raw = _agreements(True, "auto"), _agreements(True, None)
    assert np.all(auto > raw)
    assert auto.mean() - raw.mean() > 0.03
    # Light tails: measured +0.001 to +0.031 on seeds 0-19 (0.013 on 0-4), never negative;
    # the compression must not cost agreement there.
    assert _agreements(False, "auto").mean() >= _agreements(False, None).mean() - 0.01


def test_inner_trees_take_the_duelling_defaults_not_the_regressors():
    # distill's student is a DuelingQBSPRegressor; its trees must draw the candidates its own
    # parameters say (default 8), whatever QBSPRegressor's own default is.
    from sklearn_qbsp import QBSPRegressor

    X, Q = _heavy(300, 0, heavy=False)
    model = DuelingQBSPRegressor(4, 4, random_state=0, **FAST).fit(X, Q)
    own = DuelingQBSPRegressor().get_params()["n_candidates"]
    assert own != QBSPRegressor().get_params()["n_candidates"]
    assert model.value_.n_candidates == model.advantage_.n_candidates == own
    wider = DuelingQBSPRegressor(4, 4, n_candidates=3, random_state=0, **FAST).fit(X, Q)
    assert wider.value_.n_candidates == wider.advantage_.n_candidates == 3
