"""Feature influence: the tree's importances, permutation importance, Integrated Gradients."""

import json

import numpy as np
import pytest
import torch

from sklearn_qbsp import DuelingQBSPRegressor, QBSPRegressor
from sklearn_qbsp.inspection import (
    action_agreement_score,
    estimator_greedy_actions,
    feature_influence,
    q_fidelity_score,
)
from sklearn_qbsp.rl.influence import integrated_gradients, policy_influence
from sklearn_qbsp.rl.oracle import TorchOracle


def _graded_problem(n=3000, seed=0):
    """Q-values driven strongly by x0, weakly by x1, not at all by x2."""
    X = np.random.default_rng(seed).uniform(-1, 1, size=(n, 3))
    gap = 2.0 * X[:, 0] + 0.5 * X[:, 1]
    return X, np.c_[gap, -gap]


def _oracle(weights=(2.0, 0.5, 0.0), seed=0):
    """A small ReLU network whose action gap is a known function of the state."""
    torch.manual_seed(seed)
    w = torch.tensor(weights, dtype=torch.float32)
    net = torch.nn.Sequential(torch.nn.Linear(3, 2))
    with torch.no_grad():
        net[0].weight.copy_(torch.stack([w, -w]))
        net[0].bias.zero_()
    return TorchOracle.from_module(net.eval())


def test_scores_match_their_definitions():
    X, Q = _graded_problem(500)
    model = QBSPRegressor(n_particles=4, max_leaf_nodes=8, random_state=0).fit(X, Q)
    assert q_fidelity_score(model, X, Q) == pytest.approx(-np.abs(model.predict(X) - Q).mean())
    agree = np.mean(model.predict(X).argmax(1) == Q.argmax(1))
    assert action_agreement_score(model, X, Q) == pytest.approx(agree)


def test_influence_ranks_the_features_by_their_effect():
    X, Q = _graded_problem()
    model = QBSPRegressor(n_particles=5, max_leaf_nodes=16, random_state=0).fit(X, Q)
    influence = feature_influence(model, X, Q, feature_names=["a", "b", "c"], n_repeats=3,
                                  random_state=0)
    assert influence.methods == ["impurity", "permutation_fidelity", "permutation_agreement"]
    for method, ranks in influence.ranks.items():
        assert np.isclose(influence.relative[method].sum(), 1.0)
        assert ranks.tolist() == [1, 2, 3], method
        # x2 plays no part: shuffling it cannot change a score by more than rounding noise.
        assert influence.relative[method][2] < 0.05, method
    assert -influence.baselines["permutation_fidelity"] < 0.5
    assert influence.baselines["permutation_agreement"] > 0.9


def test_dueling_impurity_comes_from_the_trees_that_act():
    X, Q = _graded_problem(800)
    Q = Q + 5.0 * X[:, [2]]  # a value term in x2 that no action depends on
    model = DuelingQBSPRegressor(8, 8, n_particles=4, random_state=0).fit(X, Q)
    influence = feature_influence(model, X, Q, n_repeats=2, random_state=0)
    assert np.array_equal(estimator_greedy_actions(model, X), model.predict_advantage(X).argmax(1))
    assert influence.ranks["impurity"][2] == 3
    assert influence.ranks["permutation_fidelity"][2] == 1  # the Q-values do depend on it


def test_integrated_gradients_are_complete_and_follow_the_weights():
    oracle = _oracle()
    X = np.random.default_rng(1).uniform(-1, 1, size=(200, 3))
    base = X.mean(axis=0)
    Q, Qb = oracle(X), oracle(base)
    act = Q.argmax(1)
    for target, value in [("q", Q[np.arange(200), act] - Qb[act]),
                          ("gap", (Q[np.arange(200), act] - Q[np.arange(200), 1 - act])
                           - (Qb[act] - Qb[1 - act]))]:
        attr = integrated_gradients(oracle, X, target=target, n_steps=16, batch_size=64)
        # Completeness: attributions sum to the target's change from the baseline; a linear
        # network makes the path integral exact, so only float32 rounding remains.
        np.testing.assert_allclose(attr.sum(axis=1), value, atol=1e-4)
        assert np.abs(attr[:, 2]).max() < 1e-6
    zeros = integrated_gradients(oracle, X, baseline="zeros", n_steps=8)
    np.testing.assert_allclose(zeros, integrated_gradients(oracle, X, baseline=np.zeros(3),
                                                           n_steps=8))


def test_policy_influence_puts_tree_and_network_side_by_side():
    X, _ = _graded_problem(1500)
    oracle = _oracle()
    model = QBSPRegressor(n_particles=5, max_leaf_nodes=12, random_state=0).fit(X, oracle(X))
    influence = policy_influence(model, oracle, X, n_repeats=2, random_state=0, n_steps=8)
    assert influence.ranks["ig_q"].tolist() == [1, 2, 3]
    rows = influence.rank_agreement()
    assert len(rows) == 3 * 2
    assert all(r["same_top"] and r["same_order"] and r["spearman"] == pytest.approx(1.0)
               for r in rows)
    table = influence.to_markdown()
    assert table.count("\n") == 2 + 3 and "| x0 | 1 (" in table
    assert "Spearman" in influence.agreement_markdown()
    json.dumps(influence.to_dict())


def test_influence_rejects_bad_input():
    X, Q = _graded_problem(300)
    model = QBSPRegressor(n_particles=2, max_leaf_nodes=4, random_state=0).fit(X, Q)
    with pytest.raises(ValueError, match="different numbers of rows"):
        feature_influence(model, X, Q[:-1])
    with pytest.raises(ValueError, match="one column per action"):
        feature_influence(model, X, Q[:, :1])
    with pytest.raises(ValueError, match="one value per feature"):
        feature_influence(model, X, Q, attributions={"ig_q": np.ones(2)})
    with pytest.raises(ValueError, match="feature_names has 2 names"):
        feature_influence(model, X, Q, feature_names=["a", "b"])
    oracle = _oracle()
    with pytest.raises(ValueError, match="target must be"):
        integrated_gradients(oracle, X, target="value")
    with pytest.raises(ValueError, match="baseline must"):
        integrated_gradients(oracle, X, baseline=np.zeros(2))
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        integrated_gradients(oracle, X[:, :2])
    with pytest.raises(TypeError, match="torch oracle"):
        integrated_gradients(lambda S: np.zeros((len(S), 2)), X)
