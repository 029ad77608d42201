"""sklearn_qbsp.verify.invariant: invariants of grid cells on CartPole's real step, checked."""

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv  # noqa: E402

from sklearn_qbsp.verify import TreePolicy, cartpole_invariant  # noqa: E402
from sklearn_qbsp.verify.invariant import _BoxPolicy, _Step  # noqa: E402
from sklearn_qbsp.verify.policy import LinearTree  # noqa: E402

INIT = np.array([[-0.05, 0.05]] * 4)
BOUND = 0.1
#: A stabilising bang-bang rule: push right (action 1) when theta + 0.3 theta_dot > 0.
GAIN = (0.0, 0.0, 1.0, 0.3)
SEARCH = dict(cell=[1.0, 1.0, 1 / 64, 1 / 32], steps=10, timeout=120.0)


def _vector_env(states: np.ndarray) -> CartPoleVectorEnv:
    """gymnasium's vectorised CartPole (the equations of ``CartPoleEnv.step`` on arrays) set
    to ``states``, its termination thresholds lifted so that no copy is reset."""
    env = CartPoleVectorEnv(num_envs=states.shape[0], max_episode_steps=10**9)
    env.reset(seed=0)
    env.x_threshold = env.theta_threshold_radians = np.inf
    env.state = np.asarray(states, dtype=np.float64).T.copy()
    return env


def _env_step(env, policy: TreePolicy) -> np.ndarray:
    obs = env.state.T.astype(np.float32).astype(np.float64)
    env.step(policy.act(obs).astype(np.int64))
    return env.state.T.copy()


@pytest.fixture(scope="module")
def switch_invariant():
    policy = TreePolicy.linear_switch(GAIN)
    return policy, cartpole_invariant(policy, INIT, BOUND, **SEARCH)


def test_a_stabilising_switch_gets_an_invariant_that_gymnasium_confirms(switch_invariant):
    policy, result = switch_invariant
    assert result.status == "invariant" and result.proved_horizon == np.inf
    assert result.n_cells > 0 and result.time > 0 and result.boxes > 0
    # The rule reads the angle and its rate only: the cart's coordinates are left out.
    assert result.free.tolist() == [0, 1]
    assert np.all(np.abs(result.lo[:, 2]) <= BOUND) and np.all(np.abs(result.hi[:, 2]) <= BOUND)
    rng = np.random.default_rng(1)
    # init ⊆ S.
    X0 = rng.uniform(INIT[:, 0], INIT[:, 1], size=(100_000, 4))
    assert result.contains(X0).all()
    # States sampled in S (any cart position and velocity), stepped `steps` times by
    # gymnasium: every step stays in the safe band and the last lands in S again.
    n = 50_000
    cell = rng.integers(0, result.n_cells, size=n)
    X = rng.uniform(result.lo[cell], result.hi[cell])
    X[:, :2] = rng.uniform(-3, 3, size=(n, 2))
    assert result.contains(X).all()
    env = _vector_env(X)
    for _ in range(result.steps):
        X = _env_step(env, policy)
        assert np.all(np.abs(X[:, 2]) <= BOUND)
    assert result.contains(X).all()
    env.close()
    # 100,000 rollouts from the initial box: in the safe band at every step, in S at every
    # multiple of `steps`.
    env = _vector_env(X0)
    for t in range(1, 201):
        X = _env_step(env, policy)
        assert np.all(np.abs(X[:, 2]) <= BOUND), t
        if t % result.steps == 0:
            assert result.contains(X).all(), t
    env.close()


def test_the_tube_is_a_one_step_invariant():
    policy = TreePolicy.linear_switch(GAIN)
    result = cartpole_invariant(policy, INIT, BOUND, keep_tube=True, **SEARCH)
    assert result.status == "invariant"
    lo, hi = result.tube_lo, result.tube_hi
    rng = np.random.default_rng(2)
    pick = rng.integers(0, lo.shape[0], size=100)
    X = rng.uniform(lo[pick], hi[pick])
    X[:, :2] = rng.uniform(-3, 3, size=(X.shape[0], 2))
    env = _vector_env(X)
    Y = _env_step(env, policy)
    env.close()
    Y[:, :2] = 0.0  # the free coordinates are points of the tube's boxes
    assert np.all(np.abs(Y[:, 2]) <= BOUND)
    # Only the angle and its rate matter (the cart's coordinates are free).
    l, h, y = lo[:, 2:], hi[:, 2:], Y[:, 2:]
    inside = result.contains(Y)
    for i in np.flatnonzero(~inside):
        inside[i] = np.any(np.all((y[i] >= l) & (y[i] <= h), axis=1))
    assert inside.all()


@pytest.mark.parametrize("action", [0, 1])
def test_a_constant_push_is_never_proved(action):
    policy = TreePolicy.constant(action, 2, 4)
    result = cartpole_invariant(policy, INIT, BOUND, steps=5, timeout=60.0)
    assert result.status == "counterexample"
    # The counterexample replays in gymnasium; the horizon proved comes before it.
    env = _vector_env(result.initial_state[None])
    for _ in range(result.violation_step):
        X = _env_step(env, policy)
    env.close()
    assert abs(X[0, 2]) > BOUND
    assert result.proved_horizon < result.violation_step


def test_proved_horizons_hold_in_gymnasium():
    """A rule that falls slowly: whatever horizon is proved, no rollout breaks it before."""
    policy = TreePolicy.linear_switch((0.0, 0.0, 1.0, -0.05))
    result = cartpole_invariant(policy, INIT, BOUND, steps=2, timeout=60.0,
                                cell=[1.0, 1.0, 1 / 64, 1 / 32])
    assert result.status != "invariant"
    rng = np.random.default_rng(3)
    env = _vector_env(rng.uniform(INIT[:, 0], INIT[:, 1], size=(20_000, 4)))
    for _ in range(int(result.proved_horizon)):
        X = _env_step(env, policy)
        assert np.all(np.abs(X[:, 2]) <= BOUND)
    env.close()


def test_box_actions_cover_every_state_of_the_box():
    """The action bound on a box includes the action the policy takes at every sample."""
    tree = LinearTree(left=np.array([1, 3, -1, -1, -1]),
                      coef=np.array([[0.3, 0.1, 1.0, 0.5], [0.0, 1.0, -0.2, 0.1],
                                     [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]),
                      threshold=np.array([0.01, -0.02, 0, 0, 0]),
                      value=np.array([0.0, 0.0, 1.0, -1.0, 0.5]))
    policy = TreePolicy((tree,), np.array([[1.0], [-1.0]]), np.array([0.0, 0.2]), 4)
    rng = np.random.default_rng(4)
    c = rng.uniform(-0.1, 0.1, size=(300, 4))
    r = rng.uniform(0, 0.03, size=(300, 4))
    possible = _BoxPolicy(policy).actions(c - r, c + r)
    for i in range(300):
        X = rng.uniform(c[i] - r[i], c[i] + r[i], size=(200, 4))
        acts = policy.act(X.astype(np.float32).astype(np.float64))
        assert possible[i, acts].all()


def test_box_images_enclose_gymnasiums_step():
    step = _Step()
    rng = np.random.default_rng(5)
    c = rng.uniform(-0.2, 0.2, size=(200, 4))
    r = rng.uniform(0, 0.05, size=(200, 4))
    for action in (0, 1):
        lo, hi = step.image(c - r, c + r, action)
        X = rng.uniform(c - r, c + r)
        env = _vector_env(X)
        env.step(np.full(X.shape[0], action, dtype=np.int64))
        Y = env.state.T
        env.close()
        assert np.all((Y >= lo) & (Y <= hi))


@pytest.mark.parametrize("kwargs, match", [
    (dict(init_box=[[0, 1]] * 3), "init_box"),
    (dict(init_box=[[0.1, 0.0]] * 4), "init_box"),
    (dict(init_box=[[-0.2, 0.2]] * 4), "safe band"),
    (dict(bound=-1.0), "bound"),
    (dict(steps=0), "steps"),
    (dict(max_splits=-1), "max_splits"),
    (dict(timeout=0.0), "timeout"),
    (dict(cell=[0.1, 0.1]), "cell"),
    (dict(angle_index=7), "angle_index"),
])
def test_bad_input_is_a_clear_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        cartpole_invariant(TreePolicy.linear_switch(GAIN), **kwargs)


def test_a_policy_of_the_wrong_shape_is_a_value_error():
    with pytest.raises(ValueError, match="4 features and 2 actions"):
        cartpole_invariant(TreePolicy.constant(0, 3, 4))


def test_qbsp_verify_invariant_searches_on_the_real_step(tmp_path, capsys):
    """``qbsp verify --invariant`` on the default (real) dynamics: an always-right student
    is never given an invariant."""
    pytest.importorskip("z3")
    from sklearn_qbsp import QBSPRegressor, persist
    from sklearn_qbsp.cli import main

    rng = np.random.default_rng(4)
    X = rng.uniform(-0.1, 0.1, size=(300, 4))
    Q = np.column_stack((np.zeros(300), 1.0 + 0.1 * X[:, 0]))
    model = QBSPRegressor(max_leaf_nodes=2, n_particles=3, random_state=0).fit(X, Q)
    path = tmp_path / "CartPole-v1.npz"
    persist.save(model, path, info={"env_id": "CartPole-v1"})
    assert main(["verify", str(path), "--horizon", "10", "--timeout", "30",
                 "--invariant"]) == 1
    out = capsys.readouterr().out
    assert "inductive invariant on the real step: not found" in out and "cells" in out
