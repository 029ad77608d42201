"""sklearn_qbsp.verify with affine leaves: every method stays exact when the action is the
argmax of affine scores within a cell."""

from fractions import Fraction

import numpy as np
import pytest

z3 = pytest.importorskip("z3")

from gymnasium.envs.classic_control.cartpole import CartPoleEnv  # noqa: E402

from sklearn_qbsp.verify import (  # noqa: E402
    LinearTree,
    PolicyEncoder,
    TreePolicy,
    bounded_safety,
    cartpole_linear,
    cartpole_rollout,
    mountain_car_reach,
    mountain_car_rollout,
    simulate,
)
from sklearn_qbsp.verify.encode import z3_value  # noqa: E402
from sklearn_qbsp.verify.paths import PiecewiseSearch, _unlink  # noqa: E402

INIT = np.array([[-0.05, 0.05]] * 4)
#: The stabilising bang-bang rule of tests/test_verify.py: push right when theta + theta_dot / 4
#: > 0.
GAIN = (0.0, 0.0, 1.0, 0.25)


def _leaf(slope, value: float = 0.0) -> LinearTree:
    """A one-leaf tree whose value is ``value + slope @ x``."""
    slope = np.asarray(slope, dtype=np.float64)[None]
    return LinearTree(left=np.array([-1]), coef=np.zeros_like(slope), threshold=np.zeros(1),
                      value=np.array([value]), slope=slope)


def _affine_switches(gain) -> dict[str, TreePolicy]:
    """The rule "action 1 iff ``gain @ x > 0``" with affine scores ``0`` and ``gain @ x``: by
    one tree weighted into action 1, and by one tree per action (the first constant)."""
    d = len(gain)
    one = TreePolicy((_leaf(gain),), np.array([[0.0], [1.0]]), np.zeros(2), d)
    constant = LinearTree(left=np.array([-1]), coef=np.zeros((1, d)), threshold=np.zeros(1),
                          value=np.zeros(1))
    per_action = TreePolicy((constant, _leaf(gain)), np.eye(2), np.zeros(2), d)
    return {"one tree": one, "per action": per_action}


def _random_policy(seed: int, n_trees: int = 1) -> TreePolicy:
    """A small CartPole policy with affine leaves: ``n_trees`` trees of one or two random
    oblique cuts, whose leaves' slopes scatter around ``GAIN`` (so some are safe)."""
    rng = np.random.default_rng(seed)
    trees = []
    for _ in range(n_trees):
        if rng.random() < 0.5:  # one cut
            left = np.array([1, -1, -1])
        else:  # a cut and a cut under its right child
            left = np.array([1, -1, 3, -1, -1])
        n = left.shape[0]
        coef = np.where((left >= 0)[:, None], rng.normal(size=(n, 4)), 0.0)
        threshold = np.where(left >= 0, rng.normal(scale=0.02, size=n), 0.0)
        value = rng.normal(scale=0.01, size=n)
        slope = np.asarray(GAIN) * rng.uniform(0.3, 2.0, size=(n, 1)) \
            + rng.normal(scale=0.3, size=(n, 4)) * [0.1, 0.1, 1.0, 1.0]
        trees.append(LinearTree(left=left, coef=coef, threshold=threshold, value=value,
                                slope=slope))
    weight = np.vstack((np.zeros(n_trees), np.ones(n_trees)))
    return TreePolicy(tuple(trees), weight, np.zeros(2), 4)


def test_affine_scores_act_as_their_argmax():
    policy = _random_policy(3, n_trees=2)
    assert policy.affine and not TreePolicy.linear_switch(GAIN).affine
    X = np.random.default_rng(0).uniform(-0.2, 0.2, size=(2000, 4))
    # Leaf by leaf, the scores are the cells' affine maps.
    leaves = np.column_stack([tree.apply(X) for tree in policy.trees])
    expected = np.empty((X.shape[0], 2))
    for n, x in enumerate(X):
        S, s, _, _ = policy.cell_scores(leaves[n])
        expected[n] = S @ x + s
    np.testing.assert_allclose(policy.scores(X), expected, rtol=1e-12, atol=1e-15)
    actions = policy.act(X)
    assert 0.2 < actions.mean() < 0.8
    encoder = PolicyEncoder(policy)
    exact = [encoder.act([Fraction(v) for v in x]) for x in X[:300]]
    np.testing.assert_array_equal(exact, actions[:300])
    # On the tie gain @ x = 0 the lowest action wins, in floats, in rationals and in Z3.
    switch = _affine_switches(GAIN)["one tree"]
    encoder = PolicyEncoder(switch)
    x = [z3.Real(f"x{i}") for i in range(4)]
    step = encoder.encode(x, np.full(4, -1.0), np.full(4, 1.0), "t")
    for tie, above in (((0.0, 0.0, 0.25, -1.0), (0.0, 0.0, 0.25, -0.96875)),
                       ((0.5, -0.5, 0.0, 0.0), (0.5, -0.5, 2.0 ** -20, 0.0))):
        for state, action in ((tie, 0), (above, 1)):
            assert switch.act(np.array([state]))[0] == action
            assert encoder.act([Fraction(v) for v in state]) == action
            solver = z3.Solver()
            solver.add(*step.constraints,
                       *[xi == z3_value(v) for xi, v in zip(x, state, strict=True)])
            assert solver.check() == z3.sat
            model = solver.model()
            taken = [a for a, literal in step.actions.items()
                     if z3.is_true(model.eval(literal, model_completion=True))]
            assert taken == [action]
    with pytest.raises(ValueError, match="shape of coef"):
        LinearTree(np.array([-1]), np.zeros((1, 4)), np.zeros(1), np.zeros(1), np.zeros((1, 3)))


@pytest.mark.parametrize("dynamics", ["linear", "cartpole"])
@pytest.mark.parametrize("bound, horizon", [(0.1, 10), (0.06, 10)])
def test_an_affine_switch_gets_the_verdict_of_the_one_cut_switch(dynamics, bound, horizon):
    A, B, forces = cartpole_linear()
    reference = bounded_safety(TreePolicy.linear_switch(GAIN), A, B, forces, INIT, 2, bound,
                               horizon, dynamics=dynamics)
    assert reference.status in ("proved", "counterexample")
    for name, policy in _affine_switches(GAIN).items():
        result = bounded_safety(policy, A, B, forces, INIT, 2, bound, horizon,
                                dynamics=dynamics)
        assert result.status == reference.status, name
        assert result.proved_horizon == reference.proved_horizon, name
        assert result.violation_step == reference.violation_step, name
        if dynamics == "linear":
            smt = bounded_safety(policy, A, B, forces, INIT, 2, bound, min(horizon, 6),
                                 method="smt")
            short = bounded_safety(TreePolicy.linear_switch(GAIN), A, B, forces, INIT, 2,
                                   bound, min(horizon, 6), method="smt")
            assert (smt.status, smt.proved_horizon) == (short.status, short.proved_horizon)


def _linear_rollouts(policy, A, B, forces, X: np.ndarray, horizon: int) -> np.ndarray:
    """Largest ``|theta_t|``, ``t = 1..horizon``, of every row's float closed loop."""
    worst = np.zeros(X.shape[0])
    for _ in range(horizon):
        X = X @ A.T + np.outer(forces[policy.act(X)], B)
        worst = np.maximum(worst, np.abs(X[:, 2]))
    return worst


def _check_linear(policy, result, A, B, forces, bound: float, horizon: int, rng) -> None:
    """A counterexample replays in floats; a proof holds on 10,000 sampled initial states."""
    if result.status == "counterexample":
        assert result.replayed
        assert np.all(np.abs(result.initial_state) <= 0.05)
        states, actions = simulate(policy, A, B, forces, result.initial_state,
                                   result.violation_step)
        np.testing.assert_array_equal(states, result.trajectory)
        np.testing.assert_array_equal(actions, result.actions)
        assert abs(states[-1, 2]) > bound and np.all(np.abs(states[1:-1, 2]) <= bound)
    else:
        assert result.status == "proved"
        X = rng.uniform(INIT[:, 0], INIT[:, 1], size=(10_000, 4))
        assert _linear_rollouts(policy, A, B, forces, X, horizon).max() <= bound


@pytest.mark.parametrize("seed", range(6))
def test_random_affine_policies_on_the_linear_loop(seed):
    A, B, forces = cartpole_linear()
    policy = _random_policy(seed, n_trees=1 + seed % 2)
    rng = np.random.default_rng(100 + seed)
    for bound, horizon in ((0.1, 8), (0.07, 6)):
        result = bounded_safety(policy, A, B, forces, INIT, 2, bound, horizon, timeout=60)
        _check_linear(policy, result, A, B, forces, bound, horizon, rng)


def test_random_affine_policies_give_both_verdicts():
    A, B, forces = cartpole_linear()
    statuses = {bounded_safety(_random_policy(seed, 1 + seed % 2), A, B, forces, INIT, 2,
                               0.1, 8).status for seed in range(6)}
    assert statuses == {"proved", "counterexample"}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_affine_policies_on_the_real_step(seed):
    A, B, forces = cartpole_linear()
    policy = _random_policy(seed, n_trees=1 + seed % 2)
    horizon, bound = 6, 0.1
    result = bounded_safety(policy, A, B, forces, INIT, 2, bound, horizon, timeout=60,
                            dynamics="cartpole")
    assert result.status != "unknown"
    env = CartPoleEnv()
    if result.status == "counterexample":
        assert result.replayed
        states, actions = cartpole_rollout(policy, result.initial_state,
                                           result.violation_step, env)
        np.testing.assert_array_equal(states, result.trajectory)
        np.testing.assert_array_equal(actions, result.actions)
        assert abs(states[-1, 2]) > bound
        return
    rng = np.random.default_rng(200 + seed)
    for x0 in rng.uniform(INIT[:, 0], INIT[:, 1], size=(10_000, 4)):
        states, _ = cartpole_rollout(policy, x0, horizon, env)
        assert np.abs(states[1:, 2]).max() <= bound


@pytest.mark.parametrize("seed, bound, horizon",
                         [(0, 0.1, 6), (0, 0.07, 5), (2, 0.1, 6), (2, 0.07, 5), (5, 0.07, 5)])
def test_pieces_agree_with_smt_on_affine_policies(seed, bound, horizon):
    A, B, forces = cartpole_linear()
    policy = _random_policy(seed, n_trees=1 + seed % 2)
    fast = bounded_safety(policy, A, B, forces, INIT, 2, bound, horizon, timeout=60)
    smt = bounded_safety(policy, A, B, forces, INIT, 2, bound, horizon, timeout=60,
                         method="smt")
    assert smt.status != "unknown"
    assert (fast.status, fast.proved_horizon) == (smt.status, smt.proved_horizon)
    if fast.status == "counterexample":
        assert fast.replayed and smt.replayed
        assert fast.violation_step == smt.violation_step


@pytest.mark.parametrize("seed, bound, expected",
                         [(2, 0.1, "proved"), (2, 0.056, "counterexample"), (4, 0.056, "proved")])
def test_three_affine_scores_agree_with_smt(seed, bound, expected):
    """Three actions (forces -10, 0, 10): a cell splits into three parts by the tie rule."""
    A, B, _ = cartpole_linear()
    forces = np.array([-10.0, 0.0, 10.0])
    base = _random_policy(seed, n_trees=1 + seed % 2)
    rng = np.random.default_rng(50 + seed)
    weight = np.vstack((-base.weight[1], rng.normal(scale=0.3, size=base.weight.shape[1]),
                        base.weight[1]))
    policy = TreePolicy(base.trees, weight, np.array([0.0, 0.002, 0.0]), 4)
    taken = np.bincount(policy.act(np.random.default_rng(0).uniform(-0.1, 0.1, (2000, 4))),
                        minlength=3)
    assert taken.min() > 10  # every action wins somewhere
    fast = bounded_safety(policy, A, B, forces, INIT, 2, bound, 5, timeout=60)
    smt = bounded_safety(policy, A, B, forces, INIT, 2, bound, 5, timeout=60, method="smt")
    assert fast.status == smt.status == expected
    assert fast.proved_horizon == smt.proved_horizon
    _check_linear(policy, fast, A, B, forces, bound, 5, np.random.default_rng(seed))
    if expected == "counterexample":
        assert fast.violation_step == smt.violation_step and smt.replayed


@pytest.mark.parametrize("seed", [1, 4])
def test_the_exact_constraints_of_a_piece_take_its_actions(seed):
    """The Z3 fallback reads a piece's path, the score comparisons included: every state it
    finds in a piece takes the piece's actions in the exact replay."""
    A, B, forces = cartpole_linear()
    policy = _random_policy(seed, n_trees=1 + seed % 2)
    search = PiecewiseSearch(policy, A, B, forces, INIT[:, 0], INIT[:, 1], 2, 0.2)
    for _ in range(3):
        assert search.step(np.inf) is None
    search.bound_exact = Fraction(0)  # any state of the piece breaks "|theta_3| <= 0"
    split = found = 0
    for piece in search.frontier[:40]:
        split += any(i < 0 for _, i, _, _ in _unlink(piece.path))
        actions = _unlink(piece.actions)
        for sign in (1.0, -1.0):
            x0 = search._z3_piece(piece, sign, 3)
            if x0 is None:
                continue
            found += 1
            x = list(x0)
            for a in actions:
                assert search.encoder.act(x) == a
                x = [sum((search.A_exact[i][j] * x[j] for j in range(4)), Fraction(0))
                     + search.B_exact[i] * search.forces_exact[a] for i in range(4)]
    assert split > 0 and found > 0


def test_an_affine_energy_rule_reaches_the_goal_as_the_one_cut_rule():
    # Energy pumping (tests/test_verify_real.py): push right (2) when moving right, else
    # left (0). Affine scores -v, -1, v give the same actions: 0 at v <= 0 by the tie rule.
    cut = LinearTree(left=np.array([1, -1, -1]), coef=np.array([[0.0, 1.0], [0, 0], [0, 0]]),
                     threshold=np.zeros(3), value=np.array([0.0, -1.0, 1.0]))
    reference = TreePolicy((cut,), np.array([[-1.0], [0.0], [1.0]]), np.zeros(3), 2)
    affine = TreePolicy((_leaf([0.0, 1.0]),), np.array([[-1.0], [0.0], [1.0]]),
                        np.array([0.0, -1.0, 0.0]), 2)
    V = np.random.default_rng(0).uniform(-0.07, 0.07, size=(1000, 2))
    V[:10, 1] = 0.0
    np.testing.assert_array_equal(affine.act(V), reference.act(V))
    kwargs = {"init_range": (-0.45, -0.4), "n_screen": 0}
    expected = mountain_car_reach(reference, 200, **kwargs)
    result = mountain_car_reach(affine, 200, **kwargs)
    assert result.status == expected.status == "proved"
    assert result.reached_by == expected.reached_by
    for x in np.random.default_rng(3).uniform(-0.45, -0.4, 100):
        _, _, end = mountain_car_rollout(affine, x, 200)
        assert end is not None and end <= result.reached_by
    # Too short a horizon: a counterexample that replays in gymnasium.
    short = mountain_car_reach(affine, 60, **kwargs)
    assert short.status == "counterexample"
    assert mountain_car_rollout(affine, short.initial_state[0], 60)[2] is None


@pytest.mark.parametrize("dueling", [True, False])
def test_a_linear_leaf_student_is_verified_as_the_affine_policy_it_predicts(dueling):
    # as_policy reads leaf_model="linear" models as affine leaves in original units: the
    # policy takes the student's greedy actions, and a real-dynamics verdict on it holds (a
    # proof in gymnasium's rollouts, a counterexample in its replay).
    from sklearn_qbsp import DuelingQBSPRegressor, QBSPRegressor
    from sklearn_qbsp.rl import load_oracle
    from sklearn_qbsp.rl.rollouts import RolloutStream
    from sklearn_qbsp.verify import as_policy, policy_greedy_actions

    oracle = load_oracle("CartPole-v1")
    batch = RolloutStream("CartPole-v1", oracle, seed=0).batch(4000)
    student = (DuelingQBSPRegressor(8, 8, leaf_model="linear", random_state=0) if dueling
               else QBSPRegressor(max_leaf_nodes=8, leaf_model="linear", random_state=0))
    student.fit(batch.S, batch.Q)
    policy = as_policy(student)
    assert policy.affine
    states = np.random.default_rng(1).uniform(-0.3, 0.3, size=(5000, 4))
    np.testing.assert_array_equal(policy_greedy_actions(policy, states),
                                  student.predict(states).argmax(axis=1))
    A, B, forces = cartpole_linear()
    result = bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 5, timeout=60.0,
                            dynamics="cartpole")
    assert result.status in ("proved", "counterexample")
    if result.status == "counterexample":
        seen, _ = cartpole_rollout(policy, result.initial_state, result.violation_step)
        assert np.abs(seen[:, 2]).max() > 0.1
    else:
        starts = np.random.default_rng(2).uniform(-0.05, 0.05, size=(200, 4))
        for x0 in starts:
            assert np.abs(cartpole_rollout(policy, x0, 5)[0][:, 2]).max() <= 0.1
