"""Resample-move (``sklearn_qbsp.kernels.move``): the moves leave the sampler's target invariant.

The chi-square test: a one-cut tree with a budget on ten points in three features. Given its
shape and cut time, the target of the cut ``(pair, t, u)`` is ``log_target`` (process prior
with the children's rates over the rest of the budget, marginal likelihood), which is constant
in ``u`` between consecutive projections of the points. Its mass per cell (pair, angle bin) is
integrated numerically: the midpoint rule over ``SUB`` angles per bin, exact in ``u``. Chains
start from that discretised target (a cell's probability under it is the midpoint rule's) and
run ``SWEEPS`` sweeps of moves; if the moves leave the target invariant the chains' final cells
keep the target's frequencies, up to the quadrature's error (far below the test's resolution
at ``N_CHAINS`` chains). The same samples must reject targets with a wrong ratio, which shows
that the test can fail: without the children's rates, and with an extra ``w(t')/w(t)``.
"""

import itertools

import numpy as np
import pytest
from scipy.stats import chisquare

from sklearn_qbsp import QBSPRegressor
from sklearn_qbsp._smc import log_target, rejuvenate, stage_limits
from sklearn_qbsp._tree import Particle, TreeData, presort
from sklearn_qbsp.kernels.move import log_prior
from sklearn_qbsp.kernels.stats import leaf_log_marginal

PAIR_I = np.array([0, 0, 1])
PAIR_J = np.array([1, 2, 2])
N_BINS = 6  # angle bins per pair
SUB = 40  # midpoint-rule angles per bin
N_CHAINS = 3000
SWEEPS = 20
T_CUT = 0.1
TAU = 1.5
#: Chi-square p-value under which the test fails. The seeds are fixed, so the test is
#: deterministic; at 1e-3 a correct kernel fails for one seed in a thousand, and the wrong
#: targets below come out with p-values many orders of magnitude smaller.
ALPHA = 1e-3


def _data(seed):
    rng = np.random.default_rng(seed)
    # Elongated, so that the width w(t) and the children's perimeters vary with the angle.
    X = rng.uniform(0.0, 1.0, (10, 3)) * np.array([3.0, 1.0, 0.5])
    y = 0.7 * (X[:, 0] > 1.5) + rng.normal(0.0, 0.5, 10)
    XT = np.ascontiguousarray(X.T)
    perm, rank = presort(XT, PAIR_I, PAIR_J)
    return X, TreeData(XT, PAIR_I, PAIR_J, y, np.ones(10), perm, rank, tau=TAU, min_split=2.0,
                       n_candidates=1, n_bins=1, sigma2=0.5, prior_var=1.0, n_real=3)


def _one_cut(data, p, t, u):
    cut = np.zeros((3, 3))
    cut[0] = (np.cos(t), np.sin(t), u)
    times = np.array([[0.0, T_CUT], [T_CUT, np.inf], [T_CUT, np.inf]])
    return Particle.from_tree(data, np.array([1, -1, -1]), np.array([2, -1, -1]),
                              np.array([p, -1, -1]), cut, times, TAU)


def _children_rate(part):
    return part.perim[1].sum() + part.perim[2].sum()


def _discretised_target(X, data):
    """Every (pair, angle, offset interval) of the midpoint rule, with its offset, log target,
    interval length, width ``w(t)`` and children's rate."""
    rows = []
    width = np.pi / N_BINS
    for p in range(3):
        for b in range(N_BINS):
            for t in b * width + (np.arange(SUB) + 0.5) * width / SUB:
                proj = np.unique(X[:, PAIR_I[p]] * np.cos(t) + X[:, PAIR_J[p]] * np.sin(t))
                for lo, hi in itertools.pairwise(proj):
                    part = _one_cut(data, p, t, 0.5 * (lo + hi))
                    rows.append((p * N_BINS + b, t, 0.5 * (lo + hi), log_target(part, data),
                                 hi - lo, proj[-1] - proj[0], _children_rate(part), p))
    return np.array(rows)


def _cell_probs(rows, log_weight):
    mass = rows[:, 4] * np.exp(log_weight - log_weight.max())
    probs = np.bincount(rows[:, 0].astype(int), weights=mass, minlength=3 * N_BINS)
    return probs / probs.sum()


def _chain_cells(rows, data, seed):
    rng = np.random.default_rng(seed)
    mass = rows[:, 4] * np.exp(rows[:, 3] - rows[:, 3].max())
    starts = rng.choice(rows.shape[0], size=N_CHAINS, p=mass / mass.sum())
    cells = np.empty(N_CHAINS, dtype=int)
    n_accepted = 0
    for c, r in enumerate(starts):
        part = _one_cut(data, int(rows[r, 7]), rows[r, 1], rows[r, 2])
        n_accepted += rejuvenate(part, data, np.inf, SWEEPS, int(rng.integers(2**31 - 1)))
        t = np.arctan2(part.cut[0, 1], part.cut[0, 0]) % np.pi
        cells[c] = part.pair[0] * N_BINS + min(int(t / (np.pi / N_BINS)), N_BINS - 1)
    return np.bincount(cells, minlength=3 * N_BINS), n_accepted


@pytest.mark.parametrize("seed", [0, 1])
def test_moves_keep_the_target(seed):
    X, data = _data(seed)
    rows = _discretised_target(X, data)
    counts, n_accepted = _chain_cells(rows, data, seed + 100)
    # The chains move: a kernel that rejected everything would pass trivially.
    assert n_accepted > 0.2 * N_CHAINS * SWEEPS * 10
    probs = _cell_probs(rows, rows[:, 3])
    assert chisquare(counts, N_CHAINS * probs).pvalue > ALPHA
    # The same samples reject wrong ratios.
    no_rates = rows[:, 3] + _children_rate_term(rows)
    assert chisquare(counts, N_CHAINS * _cell_probs(rows, no_rates)).pvalue < ALPHA
    with_width = rows[:, 3] + np.log(rows[:, 5])
    assert chisquare(counts, N_CHAINS * _cell_probs(rows, with_width)).pvalue < ALPHA


def _children_rate_term(rows):
    """What the children's rates add to the log target, negated (their waits to the budget)."""
    return rows[:, 6] * (TAU - T_CUT)


def _grown_particle(seed, budget):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (300, 3))
    y = np.sin(3 * X[:, 0]) + (X[:, 1] + X[:, 2] > 0) + rng.normal(0.0, 0.1, 300)
    XT = np.ascontiguousarray(X.T)
    perm, rank = presort(XT, PAIR_I, PAIR_J)
    data = TreeData(XT, PAIR_I, PAIR_J, (y - y.mean()) / y.std(), np.ones(300), perm, rank,
                    tau=np.inf if budget is None else budget, min_split=2.0, n_candidates=8,
                    n_bins=32, sigma2=0.1, prior_var=0.5, n_real=3)
    part = Particle.root(data, seed)
    for t_lim, l_lim in stage_limits(budget, 12, 4):
        part.grow(data, t_lim, l_lim, seed)
    return data, part


@pytest.mark.parametrize("budget", [None, 3.0])
def test_moved_tree_is_consistent(budget):
    """After moves the particle's partition, statistics and rates are those of its cuts
    routed from scratch, its leaves stay sorted, and the kernel's prior is log_target's."""
    data, part = _grown_particle(0, budget)
    before = log_target(part, data)
    assert rejuvenate(part, data, 12, 5, 1) > 0
    fresh = Particle.from_tree(data, part.left[:part.n_nodes], part.right[:part.n_nodes],
                               part.pair[:part.n_nodes], part.cut[:part.n_nodes],
                               part.times[:part.n_nodes], part.clock)
    n = part.n_nodes
    np.testing.assert_array_equal(part.seg[:n], fresh.seg[:n])
    np.testing.assert_allclose(part.stats[:n], fresh.stats[:n], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(part.perim[:n], fresh.perim[:n], rtol=1e-12)
    for k in np.flatnonzero(part.left[:n] < 0):
        for p in range(3):
            seg = part.perm[p, part.seg[k, 0]:part.seg[k, 1]]
            np.testing.assert_array_equal(np.diff(data.sorted_rank[p, seg]) > 0, True)
    prior, _ = log_prior(part.tree, n, float(data.tau), data.min_split, part.clock)
    # log_target splits into the kernel's prior and the leaves' marginal likelihood.
    n_l, s_l, q_l = part.stats[:n][part.left[:n] < 0].T
    np.testing.assert_allclose(
        log_target(part, data) - prior,
        np.sum(leaf_log_marginal(n_l, s_l, q_l, data.sigma2, data.prior_var)), rtol=1e-10)
    # Moves climb on average on this well-identified target.
    assert log_target(part, data) > before - 50.0


def test_regressor_moves_and_refuses_bad_values():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1.0, 1.0, (400, 3))
    y = (X[:, 0] + 0.8 * X[:, 2] > 0.15).astype(float)
    fitted = QBSPRegressor(max_leaf_nodes=4, n_moves=3, random_state=0).fit(X, y)
    again = QBSPRegressor(max_leaf_nodes=4, n_moves=3, random_state=0).fit(X, y)
    np.testing.assert_array_equal(fitted.predict(X), again.predict(X))
    with pytest.raises(ValueError, match="n_moves"):
        QBSPRegressor(n_moves=-1).fit(X, y)


def test_moves_sharpen_an_oblique_step():
    # Issue 14's step: one oblique line in 4 features; the right cut explains about 0.99 of
    # the variance, and a cut drawn by the proposal alone misses it by a few degrees.
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (10_000, 4))
    y = (X[:, 0] + 0.8 * X[:, 2] > 0.15).astype(float) + rng.normal(0, 0.05, 10_000)
    r2 = {n: QBSPRegressor(max_leaf_nodes=2, n_moves=n, random_state=0).fit(
        X[:6000], y[:6000]).score(X[6000:], y[6000:]) for n in (0, 10)}
    assert r2[10] >= 0.98 and r2[10] > r2[0], r2
