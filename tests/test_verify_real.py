"""sklearn_qbsp.verify on the real environments: CartPole's real step, Mountain Car's reach."""

import itertools

import numpy as np
import pytest

pytest.importorskip("z3")
gymnasium = pytest.importorskip("gymnasium")

from gymnasium.envs.classic_control.cartpole import CartPoleEnv  # noqa: E402
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv  # noqa: E402

from sklearn_qbsp import QBSPRegressor  # noqa: E402
from sklearn_qbsp.verify import (  # noqa: E402
    PRESETS,
    CartPoleRemainder,
    TreePolicy,
    bounded_safety,
    cartpole_linear,
    cartpole_rollout,
    mountain_car_reach,
    mountain_car_rollout,
)
from sklearn_qbsp.verify.policy import LinearTree  # noqa: E402
from sklearn_qbsp.verify.reach import _Form, _Search  # noqa: E402

INIT = np.array([[-0.05, 0.05]] * 4)
#: A stabilising bang-bang rule: push right (action 1) when theta + theta_dot / 4 > 0.
GAIN = (0.0, 0.0, 1.0, 0.25)


def _energy_policy() -> TreePolicy:
    """Mountain Car's energy pumping: push right (action 2) when moving right, else left."""
    tree = LinearTree(left=np.array([1, -1, -1]), coef=np.array([[0.0, 1.0], [0, 0], [0, 0]]),
                      threshold=np.zeros(3), value=np.array([0.0, -1.0, 1.0]))
    return TreePolicy((tree,), np.array([[-1.0], [0.0], [1.0]]), np.zeros(3), 2)


def test_the_remainder_encloses_gymnasiums_cartpole_step():
    env = CartPoleEnv()
    A, B, forces = cartpole_linear(env)
    remainder = CartPoleRemainder(A, B, env)
    rng = np.random.default_rng(0)
    largest = 0.0
    for k in range(120):
        center = rng.uniform(-1, 1, 4) * [1.0, 1.0, 0.15, 1.0]
        half = rng.uniform(0, 0.1, 4) * [1.0, 1.0, 0.5, 1.0]
        lo, hi = center - half, center + half
        a = k % 2
        d_lo, d_hi = remainder.bounds(lo[None], hi[None], np.array([forces[a]]))
        X = rng.uniform(lo, hi, size=(100, 4))
        X[:16] = np.where(rng.random((16, 4)) < 0.5, lo, hi)  # corners too
        for x in X:
            env.state = x.copy()
            env.steps_beyond_terminated = None
            env.step(a)
            d = np.asarray(env.state) - (A @ x + B * forces[a])
            assert np.all(d_lo[0] <= d) and np.all(d <= d_hi[0])
            largest = max(largest, float(np.abs(d).max()))
    # The nonlinear part is really there: a zero remainder would have failed.
    assert largest > 1e-3


def test_a_proof_on_the_real_step_holds_in_gymnasium_rollouts():
    policy = TreePolicy.linear_switch(GAIN)
    A, B, forces = cartpole_linear()
    result = bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 8, dynamics="cartpole")
    assert result.status == "proved" and result.proved_horizon == 8
    assert result.dynamics == "cartpole"
    rng = np.random.default_rng(1)
    env = CartPoleEnv()
    for x0 in rng.uniform(INIT[:, 0], INIT[:, 1], size=(200, 4)):
        states, _ = cartpole_rollout(policy, x0, 8, env)
        assert np.abs(states[1:, 2]).max() <= 0.1


def test_a_fitted_tree_gets_the_same_verdict_on_real_and_linear_dynamics():
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.15, 0.15, size=(800, 4))
    gap = X[:, 2] + 0.3 * X[:, 3] - 0.2 * X[:, 0] + 0.02 * rng.normal(size=800)
    model = QBSPRegressor(max_leaf_nodes=8, random_state=0).fit(
        X, np.column_stack((1 - gap, 1 + gap)))
    A, B, forces = cartpole_linear()
    linear = bounded_safety(model, A, B, forces, INIT, 2, 0.1, 6)
    real = bounded_safety(model, A, B, forces, INIT, 2, 0.1, 6, dynamics="cartpole")
    assert linear.dynamics == "linear" and real.dynamics == "cartpole"
    assert real.status == linear.status == "proved"


def test_a_counterexample_on_the_real_step_replays_in_gymnasium():
    policy = TreePolicy.constant(1, 2, 4)  # always push right: the pole falls left
    A, B, forces = cartpole_linear()
    result = bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 40, dynamics="cartpole")
    assert result.status == "counterexample" and result.replayed
    x0 = result.initial_state
    assert np.all(INIT[:, 0] <= x0) and np.all(x0 <= INIT[:, 1])
    states, actions = cartpole_rollout(policy, x0, result.violation_step)
    np.testing.assert_array_equal(states, result.trajectory)
    assert abs(states[-1, 2]) > 0.1 and np.all(np.abs(states[1:-1, 2]) <= 0.1)
    np.testing.assert_array_equal(actions, result.actions)


def test_bad_real_dynamics_requests_are_value_errors():
    policy = TreePolicy.linear_switch(GAIN)
    A, B, forces = cartpole_linear()
    with pytest.raises(ValueError, match="dynamics must be 'linear' or 'cartpole'"):
        bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 3, dynamics="real")
    with pytest.raises(ValueError, match="needs method='pieces' or 'chained'"):
        bounded_safety(policy, A, B, forces, INIT, 2, 0.1, 3, dynamics="cartpole",
                       method="smt")
    with pytest.raises(ValueError, match="action_forces must be the env's"):
        bounded_safety(policy, A, B, 2 * forces, INIT, 2, 0.1, 3, dynamics="cartpole")
    env = CartPoleEnv()
    env.kinematics_integrator = "semi-implicit euler"
    with pytest.raises(ValueError, match="Euler integrator only"):
        CartPoleRemainder(A, B, env)
    with pytest.raises(TypeError, match="CartPoleEnv"):
        CartPoleRemainder(A, B, MountainCarEnv())


def test_mountain_car_enclosures_contain_gymnasiums_states():
    env = MountainCarEnv()
    search = _Search(_energy_policy(), env)
    edges = np.linspace(-0.6, -0.4, 9)
    frontier = [_Form((a + b) / 2, (b - a) / 2, 0.0, 0.0, ((1e-13, 0.0),), (a + b) / 2,
                      (b - a) / 2) for a, b in itertools.pairwise(edges)]
    starts = np.random.default_rng(2).uniform(-0.6, -0.4, 60)
    p, v = starts.copy(), np.zeros_like(starts)
    for _ in range(60):
        new = []
        for f in frontier:
            for action, lo, hi in search.cells(f):
                new += search.step(f.restrict(lo, hi), action)
        frontier = search.merge_points(new)
        for i, s in enumerate(starts):
            env.state = np.array([p[i], v[i]])
            obs = np.asarray(env.state, dtype=np.float32).astype(np.float64)
            env.step(int(_energy_policy().act(obs[None])[0]))
            p[i], v[i] = env.state

            def holds(f, i=i, s=s):
                lo, hi = f.s_range()
                if not lo <= s <= hi:
                    return False
                u = (s - f.s_c) / f.s_r if f.s_r else 0.0
                return (abs(p[i] - f.p0 - f.p1 * u) <= f.pe
                        and abs(v[i] - f.v0 - f.v1 * u) <= f.ve)

            assert any(holds(f) for f in frontier)


def test_mountain_car_reach_is_proved_and_holds_in_gymnasium():
    policy = _energy_policy()
    result = mountain_car_reach(policy, 200, init_range=(-0.45, -0.4), n_screen=0)
    assert result.status == "proved" and result.dynamics == "mountaincar"
    for x in np.random.default_rng(3).uniform(-0.45, -0.4, 100):
        _, _, end = mountain_car_rollout(policy, x, 200)
        assert end is not None and end <= result.reached_by


@pytest.mark.parametrize("n_screen", [0, 101])
def test_mountain_car_counterexamples_replay_in_gymnasium(n_screen):
    # Energy pumping needs up to ~185 steps near the separatrix around -0.49.
    policy = _energy_policy()
    result = mountain_car_reach(policy, 150, n_screen=n_screen, timeout=120)
    assert result.status == "counterexample"
    x0 = result.initial_state
    assert -0.6 <= x0[0] <= -0.4 and x0[1] == 0.0
    _, _, end = mountain_car_rollout(policy, x0[0], 150)
    assert end is None
    assert mountain_car_rollout(policy, x0[0], 250)[2] is not None  # it is only slow


def test_mountain_car_bad_input_is_a_value_error():
    policy = _energy_policy()
    with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
        mountain_car_reach(policy, 0)
    with pytest.raises(ValueError, match="init_range must be finite"):
        mountain_car_reach(policy, 10, init_range=(-0.4, -0.6))
    with pytest.raises(ValueError, match="init_range must lie within"):
        mountain_car_reach(policy, 10, init_range=(-0.6, 0.55))
    with pytest.raises(ValueError, match="2 features and 3 actions"):
        mountain_car_reach(TreePolicy.linear_switch(GAIN), 10)


def test_presets_name_their_property_and_dynamics():
    assert set(PRESETS) == {"CartPole-v1", "MountainCar-v0"}
    cartpole = PRESETS["CartPole-v1"]
    assert cartpole.dynamics[0] == "cartpole" and "linear" in cartpole.dynamics
    result = cartpole.run(TreePolicy.linear_switch(GAIN), 4, "cartpole", 60.0)
    assert result.status == "proved" and result.dynamics == "cartpole"
    assert "real CartPole" in cartpole.describe(4, "cartpole")
    with pytest.raises(ValueError, match="verified on dynamics"):
        PRESETS["MountainCar-v0"].run(_energy_policy(), 10, "linear", 60.0)
    reach = PRESETS["MountainCar-v0"].run(TreePolicy.constant(1, 3, 2), 50, "mountaincar", 60.0)
    assert reach.status == "counterexample"  # never pushing never climbs the hill
