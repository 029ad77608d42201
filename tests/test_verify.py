"""sklearn_qbsp.verify: exact Z3 encodings of tree policies and safety of a linear closed loop."""

import time
from fractions import Fraction

import numpy as np
import pytest

z3 = pytest.importorskip("z3")

from sklearn_qbsp import DuelingQBSPRegressor, QBSPForestRegressor, QBSPRegressor  # noqa: E402
from sklearn_qbsp.verify import (  # noqa: E402
    PolicyEncoder,
    ReachBounds,
    TreePolicy,
    as_policy,
    bounded_safety,
    cartpole_linear,
    find_invariant,
    inductive_invariant,
    policy_greedy_actions,
    sampled_violation,
    simulate,
    verification_time_curve,
)
from sklearn_qbsp.verify.encode import z3_value  # noqa: E402
from sklearn_qbsp.verify.policy import _float32_threshold  # noqa: E402

INIT = np.array([[-0.05, 0.05]] * 4)
#: A stabilising bang-bang rule: push right (action 1) when theta + theta_dot / 4 > 0.
GAIN = (0.0, 0.0, 1.0, 0.25)


def _q_data(seed: int = 0, n: int = 800):
    """CartPole-scale states and two Q-values whose argmax follows an oblique rule."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-0.15, 0.15, size=(n, 4))
    gap = X[:, 2] + 0.3 * X[:, 3] - 0.2 * X[:, 0] + 0.02 * rng.normal(size=n)
    base = 1.0 + X[:, 1]
    return X, np.column_stack((base - gap, base + gap))


@pytest.fixture(scope="module")
def models():
    X, Q = _q_data()
    return {
        "tree": QBSPRegressor(max_leaf_nodes=8, random_state=0).fit(X, Q),
        "dueling": DuelingQBSPRegressor(6, 8, random_state=0).fit(X, Q),
        "forest": QBSPForestRegressor(3, max_leaf_nodes=6, random_state=0).fit(X, Q),
    }


def _states(seed: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.2, 0.2, size=(n, 4))


def _pin(x, state):
    return [xi == z3_value(Fraction(v)) for xi, v in zip(x, state, strict=True)]


def _chosen(model, step) -> int:
    taken = [a for a, literal in step.actions.items()
             if z3.is_true(model.eval(literal, model_completion=True))]
    assert len(taken) == 1
    return taken[0]


@pytest.mark.parametrize("name", ["tree", "dueling", "forest"])
def test_encoding_takes_the_models_action(models, name):
    model = models[name]
    policy = as_policy(model)
    states = _states(1, 500)
    expected = policy_greedy_actions(model, states)
    assert 0.2 < expected.mean() < 0.8  # both actions occur
    np.testing.assert_array_equal(policy.act(states), expected)
    encoder = PolicyEncoder(policy)
    x = [z3.Real(f"x{i}") for i in range(4)]
    step = encoder.encode(x, np.full(4, -np.inf), np.full(4, np.inf), "t")
    assert set(step.actions) == {0, 1}
    solver = z3.Solver()
    solver.add(*step.constraints)
    for k, state in enumerate(states):
        solver.push()
        solver.add(*_pin(x, state))
        assert solver.check() == z3.sat
        assert _chosen(solver.model(), step) == expected[k]
        if k < 100:  # the action is forced, not merely allowed
            solver.add(z3.Not(step.actions[int(expected[k])]))
            assert solver.check() == z3.unsat
        solver.pop()


@pytest.mark.parametrize("name", ["tree", "dueling", "forest"])
def test_pruning_to_a_box_keeps_the_action(models, name):
    model = models[name]
    encoder = PolicyEncoder(as_policy(model))
    rng = np.random.default_rng(2)
    x = [z3.Real(f"x{i}") for i in range(4)]
    full = sum(tree.n_nodes for tree in encoder.policy.trees)
    kept = []
    for b in range(40):
        center = rng.uniform(-0.1, 0.1, size=4)
        half = rng.uniform(0.0, 0.05, size=4)
        step = encoder.encode(x, center - half, center + half, f"b{b}")
        kept.append(step.n_leaves)
        states = center + half * rng.uniform(-1, 1, size=(10, 4))
        expected = policy_greedy_actions(model, states)
        solver = z3.Solver()
        solver.add(*step.constraints)
        for state, a in zip(states, expected, strict=True):
            solver.push()
            solver.add(*_pin(x, state))
            assert solver.check() == z3.sat
            assert _chosen(solver.model(), step) == a
            solver.pop()
    assert min(kept) < full / 2  # the interval test drops most leaves of small boxes


def test_cartpole_linear_matches_gymnasium_jacobian():
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    A, B, forces = cartpole_linear()
    np.testing.assert_array_equal(forces, [-10.0, 10.0])
    env = CartPoleEnv()

    def step(state, action):
        env.reset(seed=0)
        env.state = np.array(state, dtype=np.float64)
        env.step(action)
        return np.asarray(env.state)

    h = 1e-6
    for a in (0, 1):
        jac = np.column_stack([(step(h * e, a) - step(-h * e, a)) / (2 * h) for e in np.eye(4)])
        np.testing.assert_allclose(jac, A, atol=1e-6)
        np.testing.assert_allclose(step(np.zeros(4), a), B * forces[a], atol=1e-12)


def test_reach_bounds_contain_sampled_trajectories():
    A, B, forces = cartpole_linear()
    policy = TreePolicy.linear_switch(GAIN)
    reach = ReachBounds(A, B, INIT[:, 0], INIT[:, 1])
    X = np.random.default_rng(3).uniform(-0.05, 0.05, size=(2000, 4))
    for _ in range(15):
        X = X @ A.T + np.outer(forces[policy.act(X)], B)
        lo, hi = reach.step(forces.min(), forces.max())
        assert np.all(X >= lo) and np.all(X <= hi)


def test_pushing_one_way_gives_a_replayable_counterexample():
    rng = np.random.default_rng(4)
    X = rng.uniform(-0.1, 0.1, size=(300, 4))
    Q = np.column_stack((np.zeros(300), 1.0 + 0.1 * X[:, 0]))  # action 1 (push right) wins
    model = QBSPRegressor(max_leaf_nodes=2, random_state=0).fit(X, Q)
    A, B, forces = cartpole_linear()
    horizon = 10
    result = bounded_safety(model, A, B, forces, INIT, 2, 0.1, horizon, timeout=30)
    assert result.status == "counterexample" and result.replayed
    assert 1 <= result.violation_step <= horizon
    assert np.all(np.abs(result.initial_state) <= 0.05)
    states, actions = simulate(model, A, B, forces, result.initial_state, horizon)
    assert np.all(actions == 1)
    broken = np.flatnonzero(np.abs(states[1:, 2]) > 0.1) + 1
    assert broken.size and broken[0] == result.violation_step
    np.testing.assert_allclose(states[:result.violation_step + 1], result.trajectory)
    # The constant policy object fails the same way.
    constant = bounded_safety(TreePolicy.constant(0, 2, 4), A, B, forces, INIT, 2, 0.1,
                              horizon)
    assert constant.status == "counterexample" and constant.replayed


@pytest.mark.parametrize("method, assert_bounds",
                         [("pieces", False), ("smt", False), ("smt", True)])
def test_bang_bang_controller_is_proved_at_horizon_10(method, assert_bounds):
    A, B, forces = cartpole_linear()
    policy = TreePolicy.linear_switch(GAIN)
    result = bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 10, timeout=30,
                            method=method, assert_bounds=assert_bounds)
    assert result.status == "proved" and result.proved_horizon == 10
    assert len(result.step_times) == 10 and result.cumulative_times[-1] <= result.time
    # Sampled rollouts agree.
    for x0 in np.random.default_rng(5).uniform(-0.05, 0.05, size=(200, 4)):
        states, _ = simulate(policy, A, B, forces, x0, 10)
        assert np.all(np.abs(states[:, 2]) <= 0.1)


@pytest.mark.parametrize("method", ["pieces", "smt"])
def test_timeout_gives_unknown(method):
    A, B, forces = cartpole_linear()
    result = bounded_safety(TreePolicy.linear_switch(GAIN), A, B, forces, INIT, 2, 0.1, 300,
                            timeout=0.3, method=method)
    assert result.status == "unknown" and result.proved_horizon < 300


@pytest.mark.parametrize(("change", "message"), [
    ({"horizon": 0}, "horizon must be an integer >= 1"),
    ({"horizon": -1}, "horizon must be an integer >= 1"),
    ({"horizon": 2.5}, "horizon must be an integer >= 1"),
    ({"bound": np.nan}, "bound must be a finite number > 0"),
    ({"bound": np.inf}, "bound must be a finite number > 0"),
    ({"bound": 0.0}, "bound must be a finite number > 0"),
    ({"angle_index": 4}, "angle_index must be a coordinate 0..3"),
    ({"init_box": [[-0.05, 0.05]] * 3 + [[-np.inf, 0.05]]}, "initial box must be finite"),
    ({"init_box": [[-0.05, 0.05]] * 3 + [[np.nan, 0.05]]}, "low <= high"),
    ({"init_box": [[0.05, -0.05]] * 4}, "low <= high"),
])
def test_bounded_safety_rejects_properties_that_ask_nothing(change, message):
    # A horizon of 0 or -1 used to come back "proved", vacuously.
    A, B, forces = cartpole_linear()
    args = {"init_box": INIT, "angle_index": 2, "bound": 0.1, "horizon": 5, **change}
    for method in ("pieces", "smt"):
        with pytest.raises(ValueError, match=message):
            bounded_safety(TreePolicy.linear_switch(GAIN), A, B, forces, method=method, **args)


def test_invariants_reject_a_bound_that_is_not_finite():
    A, B, forces = cartpole_linear()
    policy = TreePolicy.linear_switch(GAIN)
    with pytest.raises(ValueError, match="bound must be a finite number > 0"):
        inductive_invariant(policy, A, B, forces, INIT, 2, np.nan)
    with pytest.raises(ValueError, match="bound must be a finite number > 0"):
        find_invariant(policy, A, B, forces, INIT, 2, np.inf)
    # An invariant candidate may still be unbounded in some coordinates.
    free = np.array([[-np.inf, np.inf]] * 2 + [[-0.1, 0.1]] * 2)
    assert inductive_invariant(policy, A, B, forces, free, 2, 0.1).status in (
        "proved", "counterexample")


def _sklearn_trees():
    from sklearn.tree import DecisionTreeClassifier, DecisionTreeRegressor

    X, Q = _q_data(seed=6)
    y = Q.argmax(axis=1)
    Q3 = np.column_stack((Q, 1.0 + 0.5 * X[:, 0]))
    return (DecisionTreeClassifier(max_leaf_nodes=12, random_state=0).fit(X, y),
            DecisionTreeRegressor(max_leaf_nodes=12, random_state=0).fit(X, Q3))


def _threshold_states(model, n: int = 10) -> np.ndarray:
    """Random states with one feature set at, or one float64 step around, a threshold and
    the point where the float32 cast of a state changes side."""
    t = model.tree_
    base = _states(8, n)
    out = []
    for f, th in zip(t.feature[t.feature >= 0], t.threshold[t.feature >= 0], strict=True):
        m = _float32_threshold(float(th))
        for v in (th, m, np.nextafter(m, np.inf), np.nextafter(m, -np.inf),
                  float(np.float32(th))):
            states = base.copy()
            states[:, f] = v
            out.append(states)
    return np.vstack(out)


def test_sklearn_trees_take_the_models_action():
    for model in _sklearn_trees():
        policy = as_policy(model)
        assert len(policy.trees) == 1
        states = np.vstack((_states(9, 2000), _threshold_states(model)))
        expected = policy_greedy_actions(model, states)
        if hasattr(model, "classes_"):
            np.testing.assert_array_equal(expected, model.predict(states))
        else:
            np.testing.assert_array_equal(expected, model.predict(states).argmax(axis=1))
        assert len(np.unique(expected)) == policy.n_actions
        np.testing.assert_array_equal(policy.act(states), expected)
        encoder = PolicyEncoder(policy)
        x = [z3.Real(f"x{i}") for i in range(4)]
        step = encoder.encode(x, np.full(4, -np.inf), np.full(4, np.inf), "k")
        solver = z3.Solver()
        solver.add(*step.constraints)
        for k in range(0, states.shape[0], 7):
            solver.push()
            solver.add(*_pin(x, states[k]))
            assert solver.check() == z3.sat
            assert _chosen(solver.model(), step) == expected[k]
            solver.pop()


def test_float32_threshold_matches_the_cast():
    rng = np.random.default_rng(10)
    for th in np.concatenate((rng.uniform(-1, 1, 300), [0.0, 1.5, -0.25, 1e-40])):
        m = _float32_threshold(float(th))
        for v in (m, np.nextafter(m, np.inf), np.nextafter(m, -np.inf), th):
            assert (np.float32(v) <= th) == (v <= m)


def test_sklearn_tree_errors():
    from sklearn.tree import DecisionTreeClassifier, DecisionTreeRegressor

    X, Q = _q_data(seed=7, n=200)
    y = Q.argmax(axis=1)
    with pytest.raises(ValueError, match="classes_"):
        as_policy(DecisionTreeClassifier(max_depth=2).fit(X, y + 1))
    with pytest.raises(ValueError, match="classes_"):
        as_policy(DecisionTreeClassifier(max_depth=2).fit(X, np.array(["l", "r"])[y]))
    with pytest.raises(ValueError, match="single output"):
        as_policy(DecisionTreeClassifier(max_depth=2).fit(X, np.column_stack((y, y))))
    with pytest.raises(ValueError, match="one output per action"):
        as_policy(DecisionTreeRegressor(max_depth=2).fit(X, Q[:, 0]))


def _small_policies(models):
    rng = np.random.default_rng(4)
    X = rng.uniform(-0.1, 0.1, size=(300, 4))
    right = QBSPRegressor(max_leaf_nodes=2, random_state=0).fit(
        X, np.column_stack((np.zeros(300), 1.0 + 0.1 * X[:, 0])))
    return {**models, "right": right, "switch": TreePolicy.linear_switch(GAIN),
            "weak switch": TreePolicy.linear_switch((0.0, 0.0, 1.0, 0.02), 0.01),
            "classifier": _sklearn_trees()[0]}


def test_pieces_agree_with_smt(models):
    A, B, forces = cartpole_linear()
    statuses = set()
    for name, model in _small_policies(models).items():
        # The six-tree forest is slow for both methods: a short horizon.
        cases = ((0.1, 3),) if name == "forest" else ((0.1, 6), (0.06, 4))
        for bound, horizon in cases:
            fast = bounded_safety(model, A, B, forces, INIT, 2, bound, horizon, timeout=30)
            smt = bounded_safety(model, A, B, forces, INIT, 2, bound, horizon, timeout=30,
                                 method="smt")
            assert smt.status != "unknown"
            assert fast.status == smt.status, (name, bound)
            assert fast.proved_horizon == smt.proved_horizon, (name, bound)
            statuses.add(fast.status)
            if fast.status == "counterexample":
                assert fast.replayed and fast.violation_step == smt.violation_step
                assert np.all(np.abs(fast.initial_state) <= 0.05)
                states, actions = simulate(model, A, B, forces, fast.initial_state,
                                           fast.violation_step)
                np.testing.assert_array_equal(states, fast.trajectory)
                np.testing.assert_array_equal(actions, fast.actions)
                assert abs(states[-1, 2]) > bound
                assert np.all(np.abs(states[1:-1, 2]) <= bound)
            else:
                assert len(fast.step_pieces) == horizon
    assert statuses == {"proved", "counterexample"}


def test_verification_time_curve():
    A, B, forces = cartpole_linear()
    policy = TreePolicy.linear_switch(GAIN)
    start = time.perf_counter()
    curve = verification_time_curve(policy, A, B, forces, INIT, 2, 0.1, [3, 10, 6])
    elapsed = time.perf_counter() - start
    assert [(h, status) for h, status, _ in curve] == [(3, "proved"), (10, "proved"),
                                                       (6, "proved")]
    # Seconds, within the wall-clock time of the one search that produced all of them.
    assert all(0 < seconds <= elapsed for *_, seconds in curve)
    # Timing the first h steps of the longest search stands for a search to horizon h only
    # because that search is the same: the same pieces at every step.
    longest = bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 10)
    shorter = bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 6)
    assert len(longest.step_pieces) == 10
    assert shorter.status == "proved" and shorter.step_pieces == longest.step_pieces[:6]
    bad = verification_time_curve(TreePolicy.constant(0, 2, 4), A, B, forces, INIT, 2, 0.1,
                                  [1, 30])
    assert bad[0][1] == "proved" and bad[1][1] == "counterexample"
    slow = verification_time_curve(TreePolicy.linear_switch(GAIN), A, B, forces, INIT, 2,
                                   0.1, [300], time_limit=0.2)
    assert slow == [(300, "unknown", 0.2)]
    with pytest.raises(ValueError):
        verification_time_curve(TreePolicy.linear_switch(GAIN), A, B, forces, INIT, 2, 0.1,
                                [0])


def test_inductive_invariant_statuses():
    A, B, forces = cartpole_linear()
    policy = TreePolicy.linear_switch(GAIN)
    # A box cannot be invariant: theta' = theta + tau theta_dot leaves through theta = high.
    leaves = inductive_invariant(policy, A, B, forces, INIT, 2, 0.1, init_box=INIT)
    assert leaves.status == "counterexample" and leaves.kind == "leaves"
    assert np.all(np.abs(leaves.state) <= 0.05 + 1e-12)
    nxt = A @ leaves.state + B * forces[leaves.action]
    np.testing.assert_allclose(nxt, leaves.next_state)
    assert np.any(np.abs(nxt) > 0.05)
    unsafe = inductive_invariant(policy, A, B, forces, 2 * INIT + [[-0.2, 0.2]], 2, 0.1)
    assert unsafe.status == "counterexample" and unsafe.kind == "unsafe"
    small = inductive_invariant(policy, A, B, forces, INIT / 2, 2, 0.1, init_box=INIT)
    assert small.status == "counterexample" and small.kind == "init"
    # A contraction keeps every centred box: proved, as a box and as (H, h).
    A_half = 0.5 * np.eye(4)
    B_small = np.full(4, 1e-3)
    assert inductive_invariant(policy, A_half, B_small, forces, INIT, 2, 0.1,
                               init_box=INIT).status == "proved"
    H = np.vstack((np.eye(4), -np.eye(4)))
    assert inductive_invariant(policy, A_half, B_small, forces, (H, np.full(8, 0.06)), 2,
                               0.1, init_box=INIT).status == "proved"


def test_find_invariant_on_a_contraction():
    policy = TreePolicy.linear_switch(GAIN)
    search = find_invariant(policy, 0.5 * np.eye(4), np.full(4, 1e-3), [-10.0, 10.0], INIT,
                            2, 0.1, timeout=60)
    assert search.found and search.result.status == "proved"
    assert search.H.shape[0] == 32  # the octagon template in four coordinates


def test_sampled_violation_returns_a_replayable_initial_state():
    rng = np.random.default_rng(4)
    X = rng.uniform(-0.1, 0.1, size=(300, 4))
    Q = np.column_stack((np.zeros(300), 1.0 + 0.1 * X[:, 0]))  # always push right
    model = QBSPRegressor(max_leaf_nodes=2, random_state=0).fit(X, Q)
    A, B, forces = cartpole_linear()
    step, worst, x0 = sampled_violation(model, A, B, forces, INIT, 2, 0.1, n_samples=500,
                                        steps=100, seed=0)
    assert step is not None and worst > 0.1 and np.all(np.abs(x0) <= 0.05)
    states, _ = simulate(model, A, B, forces, x0, step)
    assert abs(states[step, 2]) > 0.1 and np.all(np.abs(states[1:step, 2]) <= 0.1)


@pytest.mark.parametrize("n_actions", [2, 3])
def test_verifier_acts_as_a_compressed_dueling_student(n_actions):
    # The advantage trees hold s * asinh(A / s), which the verifier reads as they are; the
    # map back to Q units is odd, increasing and shared, so the encoded policy still takes
    # the argmax of predict_advantage.
    rng = np.random.default_rng(3)
    X = rng.uniform(-0.2, 0.2, size=(1500, 4))
    d = X[:, 2] + 0.3 * X[:, 3] - 0.2 * X[:, 0]
    gap = np.where(rng.random(1500) < 0.04, 50.0, 1.0) * d  # a heavy tail of large gaps
    Q = np.column_stack((-gap / 2, gap / 2, 0.08 - np.abs(gap)))[:, :n_actions]
    model = DuelingQBSPRegressor(6, 8, random_state=0).fit(X, Q)
    assert np.isfinite(model.advantage_scale_)
    policy = as_policy(model)
    states = _states(4, 2000)
    expected = model.predict_advantage(states).argmax(axis=1)
    assert len(np.unique(expected)) == n_actions
    # The policy's scores are the compressed values, not predict_advantage's.
    assert not np.allclose(policy.scores(states), model.predict_advantage(states))
    np.testing.assert_array_equal(policy.act(states), expected)
    encoder = PolicyEncoder(policy)
    exact = [encoder.act([Fraction(v) for v in x]) for x in states[:300]]
    np.testing.assert_array_equal(exact, expected[:300])
