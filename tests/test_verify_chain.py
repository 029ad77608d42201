"""Chained piecewise searches (``bounded_safety(..., method="chained")``)."""

import numpy as np
import pytest

pytest.importorskip("z3")
pytest.importorskip("gymnasium")

from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from sklearn_qbsp.verify import (
    CartPoleRemainder,
    TreePolicy,
    bounded_safety,
    cartpole_falsify,
    cartpole_linear,
    cartpole_rollout,
    template_directions,
)
from sklearn_qbsp.verify.chain import facet_directions, whitened_template
from sklearn_qbsp.verify.paths import PiecewiseSearch
from sklearn_qbsp.verify.real import _cartpole_steps

INIT = np.array([[-0.05, 0.05]] * 4)
#: A stabilising bang-bang rule: push right (action 1) when theta + theta_dot / 4 > 0.
GAIN = (0.0, 0.0, 1.0, 0.25)


def test_support_bounds_every_real_state_of_the_pieces():
    """The hulls rest on PiecewiseSearch.supports: it must bound ``w @ x_t`` over every state
    the real step reaches from the box, in every direction."""
    policy = TreePolicy.linear_switch(GAIN)
    A, B, forces = cartpole_linear()
    env = CartPoleEnv()
    search = PiecewiseSearch(policy, A, B, forces, INIT[:, 0], INIT[:, 1], 2, 0.1,
                             CartPoleRemainder(A, B, env))
    for _ in range(6):
        assert search.step(np.inf) is None
    # Uniform starts and the pieces' vertices (where the extremes of the linear part are).
    X = np.vstack([np.random.default_rng(0).uniform(INIT[:, 0], INIT[:, 1], (5000, 4))]
                  + [np.clip(p.poly.V, INIT[:, 0], INIT[:, 1]) for p in search.frontier])
    for _ in range(6):
        obs = X.astype(np.float32).astype(np.float64)
        X = _cartpole_steps(env, X, policy.act(obs))
    W = whitened_template(X, template_directions(np.ones(4)))
    bounds = np.max([search.supports(p, W) for p in search.frontier], axis=0)
    values = X @ W.T
    reached = values.max(axis=0)
    assert np.all(reached <= bounds)
    # ... and not vacuously: within a tenth of the spread of the states reached.
    assert np.all(bounds - reached <= 0.1 * (reached - values.min(axis=0)))


def test_whitened_template_rows_are_unit_and_follow_the_samples():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4000, 2)) * [1.0, 0.01]  # thin along the second coordinate
    R = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    W = whitened_template(X @ R.T, template_directions(np.ones(2)))
    np.testing.assert_allclose(np.linalg.norm(W, axis=1), 1.0)
    # The rows that bound the thin direction are normal to it: along R's second column.
    thin = R[:, 1]
    assert np.max(np.abs(W @ thin)) == pytest.approx(1.0, abs=1e-3)


def test_facet_directions_are_the_largest_faces_first():
    import itertools

    sides = np.array([1.0, 2.0, 3.0, 4.0])
    corners = np.array(list(itertools.product((0, 1), repeat=4))) * sides
    rng = np.random.default_rng(0)
    points = np.vstack((corners, rng.uniform(0, sides, (200, 4))))  # inner points: no faces
    W = facet_directions(points, 8)
    # The faces normal to e_i have 3-volume prod(sides) / sides[i]: e_0's the largest.
    np.testing.assert_allclose(np.abs(W[:2]), np.tile(np.eye(4)[0], (2, 1)), atol=1e-12)
    np.testing.assert_allclose(W[0] + W[1], 0.0, atol=1e-12)  # both faces, outward
    np.testing.assert_allclose(np.abs(W).max(axis=1), 1.0, atol=1e-12)
    assert sorted(np.argmax(np.abs(W), axis=1).tolist()) == [0, 0, 1, 1, 2, 2, 3, 3]
    assert facet_directions(points, 3).shape == (3, 4)
    flat = np.column_stack((points[:, :3], np.zeros(len(points))))
    assert facet_directions(flat, 8).shape == (0, 4)


@pytest.mark.parametrize("dynamics", ["linear", "cartpole"])
def test_a_chained_proof_holds_in_rollouts(dynamics):
    policy = TreePolicy.linear_switch(GAIN)
    A, B, forces = cartpole_linear()
    result = bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 30, dynamics=dynamics,
                            method="chained", segment=5, parts=4, timeout=120)
    assert result.status == "proved" and result.proved_horizon == 30
    assert result.stats["segments"] == 6 and result.stats["hulls"] > 6
    assert len(result.step_pieces) == 30
    if dynamics == "cartpole":
        starts, _ = cartpole_falsify(policy, 30, n_samples=20_000, seed=5)
        assert starts.shape[0] == 0


#: A rule whose chained proof needs refinement: with 2 hulls per segment (1 on the linear
#: loop) a hull may break the bound, and its halves prove the step.
REFINED_GAIN = (0.05, 0.1, 1.0, 0.1)


@pytest.mark.parametrize(("dynamics", "parts"), [("linear", 1), ("cartpole", 2)])
def test_a_failing_hull_is_refined_and_the_proof_holds(dynamics, parts):
    from sklearn_qbsp.verify.chain import ChainedSearch

    policy = TreePolicy.linear_switch(REFINED_GAIN)
    A, B, forces = cartpole_linear()
    remainder = CartPoleRemainder(A, B, CartPoleEnv()) if dynamics == "cartpole" else None
    search = ChainedSearch(policy, A, B, forces, INIT[:, 0], INIT[:, 1], 2, 0.1, remainder,
                           template_directions(np.ones(4)), 5, parts)
    for _ in range(30):
        assert search.step(np.inf) is None
    assert search.stats["splits"] >= 1
    # The hulls of the last segment, refined ones included, are each at step 30, and their
    # members are disjoint: no member is searched twice, and each lies in one hull.
    assert all(search.start + s.t == 30 for s in search.searches)
    members = np.concatenate(search.groups)
    assert len(search.groups) == len(search.searches) and len(np.unique(members)) == len(members)
    starts, _ = cartpole_falsify(policy, 30, n_samples=20_000, seed=6)
    assert starts.shape[0] == 0


def test_the_counters_of_every_search_are_kept_when_hulls_are_refined(monkeypatch):
    """search_stats sums the counters of every piecewise search the chain ran, those of the
    hulls that failed and were replaced by their halves included."""
    from sklearn_qbsp.verify import chain

    searches = []

    class Recorded(PiecewiseSearch):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            searches.append(self)

    monkeypatch.setattr(chain, "PiecewiseSearch", Recorded)
    policy = TreePolicy.linear_switch(REFINED_GAIN)
    A, B, forces = cartpole_linear()
    search = chain.ChainedSearch(policy, A, B, forces, INIT[:, 0], INIT[:, 1], 2, 0.1, None,
                                 template_directions(np.ones(4)), 5, 1)
    for _ in range(30):
        assert search.step(np.inf) is None
    assert search.stats["splits"] >= 1 and len(searches) > len(search.searches) + 1
    totals: dict = {}
    for s in searches:
        for key, value in s.search_stats().items():
            totals[key] = totals.get(key, 0) + value
    stats = search.search_stats()
    assert totals and {key: stats[key] for key in totals} == totals


def test_chained_and_plain_searches_agree_within_the_first_segment():
    policy = TreePolicy.linear_switch(GAIN)
    A, B, forces = cartpole_linear()
    plain = bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 8, dynamics="cartpole")
    chained = bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 8, dynamics="cartpole",
                             method="chained", segment=8)
    assert plain.status == chained.status == "proved"
    assert plain.step_pieces == chained.step_pieces


@pytest.mark.parametrize("dynamics", ["linear", "cartpole"])
def test_a_violation_after_the_first_segment_is_a_replayed_counterexample(dynamics):
    """Always pushing right from one state: the pole leaves the bound after the first
    segment, so the chain must find it among its sampled rollouts, not call it unknown."""
    policy = TreePolicy.constant(1, 2, 4)
    A, B, forces = cartpole_linear()
    point = np.zeros((4, 2))
    plain = bounded_safety(policy, A, B, forces, point, 2, 0.1, 40, dynamics=dynamics)
    chained = bounded_safety(policy, A, B, forces, point, 2, 0.1, 40, dynamics=dynamics,
                             method="chained", segment=3, parts=2)
    assert plain.status == chained.status == "counterexample" and chained.replayed
    assert chained.violation_step == plain.violation_step > 3
    if dynamics == "cartpole":
        states, _ = cartpole_rollout(policy, chained.initial_state, chained.violation_step)
        np.testing.assert_array_equal(states, chained.trajectory)


def test_a_restart_past_the_deadline_is_a_timeout():
    from sklearn_qbsp.verify.chain import ChainedSearch

    policy = TreePolicy.linear_switch(GAIN)
    A, B, forces = cartpole_linear()
    search = ChainedSearch(policy, A, B, forces, INIT[:, 0], INIT[:, 1], 2, 0.1, None,
                           template_directions(np.ones(4)), 3, 4)
    for _ in range(3):
        assert search.step(np.inf) is None
    with pytest.raises(TimeoutError):
        search.step(0.0)  # the hulls of step 3 are built first, and the clock has run out
    # The restart itself stopped, before its first hull, not a search.
    assert search.start == 3 and search.stats["hulls"] == 1
    # Its hulls are half built (none here): going on would prove the later steps vacuously.
    with pytest.raises(RuntimeError, match="ended at step 4 with an exception"):
        search.step(np.inf)


def test_a_chained_search_ends_at_its_counterexample():
    from sklearn_qbsp.verify.chain import ChainedSearch

    policy = TreePolicy.constant(1, 2, 4)
    A, B, forces = cartpole_linear()
    point = np.zeros(4)
    search = ChainedSearch(policy, A, B, forces, point, point, 2, 0.1, None,
                           template_directions(np.ones(4)), 3, 2)
    for _ in range(40):  # always pushing right: the pole falls within 40 steps
        x0 = search.step(np.inf)
        if x0 is not None:
            break
    assert x0 is not None and search.t > 3  # found past the first segment
    with pytest.raises(RuntimeError,
                       match=f"ended at step {search.t + 1} with a counterexample"):
        search.step(np.inf)


def test_bad_chain_settings_are_value_errors():
    policy = TreePolicy.linear_switch(GAIN)
    A, B, forces = cartpole_linear()
    for name, value in (("segment", 0), ("parts", 1.5), ("segment", True)):
        with pytest.raises(ValueError, match=f"{name} must be an integer >= 1"):
            bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 3, method="chained",
                           **{name: value})
    with pytest.raises(ValueError, match="'pieces', 'chained' or 'smt'"):
        bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 3, method="chain")
