"""cartpole_falsify: sampled violations of CartPole's property on gymnasium's real step."""

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("z3")

from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from sklearn_qbsp.verify import PRESETS, TreePolicy, cartpole_falsify, cartpole_rollout
from sklearn_qbsp.verify.real import _cartpole_replays, _cartpole_steps


def test_the_lockstep_update_is_the_envs_own_step():
    """Row by row, the vectorised update gives the env's float64 state bit for bit (so that
    a sampled violation replays in the env)."""
    env = CartPoleEnv()
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.3, 0.3, size=(200, 4))
    actions = rng.integers(0, 2, size=200)
    expected = []
    for x, a in zip(X, actions, strict=True):
        env.reset(seed=0)
        env.state = x.copy()
        env.step(int(a))
        expected.append(np.array(env.state, dtype=np.float64))
    np.testing.assert_array_equal(_cartpole_steps(env, X, actions), np.array(expected))


def test_lockstep_replays_are_each_starts_own_rollout():
    """The starts replayed together (one policy call per step) end where each one's own
    cartpole_rollout ends, bit for bit, whatever their step counts (0 included)."""
    policy = TreePolicy.linear_switch([0.1, 0.3, 1.0, 0.2])
    rng = np.random.default_rng(3)
    X0 = rng.uniform(-0.05, 0.05, size=(60, 4))
    steps = rng.integers(0, 80, size=60)
    expected = np.array([cartpole_rollout(policy, x0, int(t))[0][-1]
                         for x0, t in zip(X0, steps, strict=True)])
    np.testing.assert_array_equal(_cartpole_replays(policy, X0, steps), expected)


def test_a_constant_push_breaks_the_property_from_every_start():
    """Pushing right tips the pole left of -0.1 rad within 30 steps from every start: each
    is returned, earliest first, and its replay in the env breaks the bound at exactly that
    step and not before."""
    policy = TreePolicy.constant(1, 2, 4)
    starts, steps = cartpole_falsify(policy, 30, n_samples=300, seed=1)
    assert starts.shape == (300, 4) and steps.shape == (300,)
    assert np.all(np.abs(starts) <= 0.05)
    assert np.all(np.diff(steps) >= 0) and 1 <= steps.min() and steps.max() <= 30
    for x0, t in zip(starts[::37], steps[::37], strict=True):
        angles = np.abs(cartpole_rollout(policy, x0, int(t))[0][:, 2])
        assert angles[t] > 0.1 and np.all(angles[1:t] <= 0.1)


def test_a_balancing_rule_has_no_violation_to_find():
    """The rule "push towards where the pole falls" (theta + 0.2 theta_dot) keeps
    |theta| <= 0.1 from [-0.05, 0.05]^4 on 2,000 samples for 100 steps, so nothing is
    returned; with a smaller bound the same samples break it."""
    policy = TreePolicy.linear_switch([0.0, 0.0, 1.0, 0.2])
    starts, steps = cartpole_falsify(policy, 100, n_samples=2000, seed=2)
    assert starts.shape == (0, 4) and steps.shape == (0,)
    assert len(cartpole_falsify(policy, 100, bound=0.02, n_samples=2000, seed=2)[0]) > 0


def test_the_cartpole_preset_samples_with_its_options():
    policy = TreePolicy.constant(0, 2, 4)
    starts, steps = PRESETS["CartPole-v1"].falsify(policy, 20, 50, 3, init=0.01, bound=0.05)
    assert len(starts) == len(steps) == 50 and np.all(np.abs(starts) <= 0.01)
    assert PRESETS["MountainCar-v0"].falsify is None


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"horizon": 0}, "horizon must be an integer >= 1"),
    ({"n_samples": True}, "n_samples must be an integer >= 1"),
    ({"bound": float("nan")}, "bound must be a finite number > 0"),
    ({"init": -0.1}, "init must be a finite number > 0"),
])
def test_bad_falsify_arguments_are_named(kwargs, message):
    args = {"horizon": 10, **kwargs}
    with pytest.raises(ValueError, match=message):
        cartpole_falsify(TreePolicy.constant(0, 2, 4), args.pop("horizon"), **args)
