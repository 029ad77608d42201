"""DQN oracles: shipped files, the oracle file format, the trainer and greedy evaluation."""

from importlib import resources

import numpy as np
import pytest

torch = pytest.importorskip("torch")
gym = pytest.importorskip("gymnasium")

from sklearn_qbsp.rl import QNetwork, TorchOracle, evaluate_policy, load_oracle, train_dqn  # noqa: E402
from sklearn_qbsp.rl.oracle import SHIPPED, as_oracle, save_oracle  # noqa: E402

SHAPES = {"CartPole-v1": (4, 2), "MountainCar-v0": (2, 3), "Acrobot-v1": (6, 3),
          "LunarLander-v3": (8, 4)}


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small networks run fastest on one thread, and the test machine may be shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("env_id", SHIPPED)
def test_shipped_oracle_loads_and_maps_states_to_q_values(env_id):
    path = resources.files("sklearn_qbsp.rl") / "pretrained" / f"{env_id}.pt"
    with resources.as_file(path) as file:
        data = torch.load(file, weights_only=True)
    assert data["format"] == 1 and data["env_id"] == env_id
    assert data["train"]["eval_episodes"] == 100

    oracle = load_oracle(env_id)
    d, m = SHAPES[env_id]
    assert (oracle.env_id, oracle.obs_dim, oracle.n_actions) == (env_id, d, m)
    assert isinstance(oracle.network, QNetwork)
    states = np.random.default_rng(0).normal(size=(7, d))
    Q = oracle(states)
    assert Q.shape == (7, m) and Q.dtype == np.float64 and np.isfinite(Q).all()
    np.testing.assert_allclose(oracle(states[3]), Q[3], rtol=1e-5, atol=1e-5)


def test_oracle_rejects_wrong_number_of_observations():
    oracle = load_oracle("CartPole-v1")
    with pytest.raises(ValueError, match="oracle for CartPole-v1 expects 4 observations, got 6"):
        oracle(np.zeros((3, 6)))


def test_unknown_env_id_is_rejected():
    with pytest.raises(ValueError, match=r"no shipped oracle for 'Foo-v0'; shipped: CartPole-v1"):
        load_oracle("Foo-v0")


def test_missing_corrupt_and_mismatched_files_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_oracle(tmp_path / "absent.pt")

    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"this is not a torch file")
    with pytest.raises(ValueError, match=r"corrupt\.pt is not a sklearn-qbsp oracle \("):
        load_oracle(corrupt)

    not_oracle = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(3)}, not_oracle)
    with pytest.raises(ValueError, match=r"is not a sklearn-qbsp oracle \(missing format"):
        load_oracle(not_oracle)

    mismatched = tmp_path / "mismatched.pt"
    save_oracle(QNetwork(4, 2, (8,)), mismatched, "CartPole-v1", {})
    data = torch.load(mismatched, weights_only=True)
    data["hidden"] = [16]
    torch.save(data, mismatched)
    with pytest.raises(ValueError, match="network does not match"):
        load_oracle(mismatched)


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    net = QNetwork(3, 2, (8, 8))
    path = tmp_path / "oracle.pt"
    info = {"seed": np.int64(3), "hidden": (8, 8), "torch": torch.__version__}
    save_oracle(net, path, "Custom-v0", info)
    oracle = load_oracle(path)
    assert oracle.env_id == "Custom-v0"
    assert oracle.train_info == {"seed": 3, "hidden": [8, 8], "torch": str(torch.__version__)}
    X = np.random.default_rng(1).normal(size=(5, 3))
    with torch.no_grad():
        expected = net(torch.as_tensor(X, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(oracle(X), expected, rtol=1e-6)


def test_from_module_and_as_oracle():
    module = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    oracle = TorchOracle.from_module(module)
    assert (oracle.obs_dim, oracle.n_actions) == (4, 2)
    assert oracle(np.zeros((2, 4))).shape == (2, 2)
    assert isinstance(as_oracle(module), TorchOracle)
    assert as_oracle("CartPole-v1").env_id == "CartPole-v1"

    def q_function(X):
        return np.zeros((len(X), 2))

    assert as_oracle(q_function) is q_function
    with pytest.raises(TypeError, match="cannot use a int as an oracle"):
        as_oracle(3)


def test_train_dqn_is_reproducible():
    first, history = train_dqn("CartPole-v1", total_steps=2000, seed=0, eval_episodes=3)
    second, _ = train_dqn("CartPole-v1", total_steps=2000, seed=0, eval_episodes=3)
    assert history["steps"] == 2000 and history["evals"]
    assert first.state_dict().keys() == second.state_dict().keys()
    for key, value in first.state_dict().items():
        assert torch.equal(value, second.state_dict()[key]), key


def test_shipped_cartpole_oracle_plays_well():
    mean, _ = evaluate_policy("CartPole-v1", load_oracle("CartPole-v1"), n_episodes=5)
    assert mean >= 450


class _ConstantRegressor:
    """A fitted-regressor stand-in whose Q-values always prefer ``action``."""

    def __init__(self, action, n_actions):
        self.action, self.n_actions = action, n_actions

    def predict(self, X):
        Q = np.zeros((len(X), self.n_actions))
        Q[:, self.action] = 1.0
        return Q


def test_evaluate_policy_accepts_regressors_and_callables():
    regressor = _ConstantRegressor(1, 2)
    from_predict = evaluate_policy("CartPole-v1", regressor, n_episodes=4, seed=3)
    from_callable = evaluate_policy("CartPole-v1", regressor.predict, n_episodes=4, seed=3)
    assert from_predict == from_callable
    capped, _ = evaluate_policy("CartPole-v1", load_oracle("CartPole-v1"), n_episodes=2,
                                max_episode_steps=200)
    assert capped <= 200


def _balance(states):
    """A fixed policy (push the way the pole falls) whose CartPole episodes last 168 to 278
    steps from seeds 11-17, so that they end at different steps of a vector env."""
    push_right = states[:, 3] > 0
    return np.column_stack([~push_right, push_right]).astype(float)


def test_evaluate_policy_plays_each_episode_from_its_seed_for_any_n_envs():
    returns = []
    for episode in range(7):
        env = gym.make("CartPole-v1", max_episode_steps=300)
        state, _ = env.reset(seed=11 + episode)
        done, total = False, 0.0
        while not done:
            state, reward, terminated, truncated, _ = env.step(int(_balance(state[None])[0, 1]))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    assert len(set(returns)) > 2
    expected = (np.mean(returns), np.std(returns))
    for n_envs in (1, 3, 7, 16):
        assert evaluate_policy("CartPole-v1", _balance, n_episodes=7, seed=11,
                               max_episode_steps=300, n_envs=n_envs) == pytest.approx(expected)
    with pytest.raises(ValueError, match="n_envs must be an integer >= 1, got 0"):
        evaluate_policy("CartPole-v1", _balance, n_episodes=2, n_envs=0)


def test_evaluate_policy_rejects_bad_environments_and_policies():
    with pytest.raises(ValueError, match=r"Pendulum-v1 has Box actions; .*Discrete"):
        evaluate_policy("Pendulum-v1", lambda X: np.zeros((len(X), 1)), n_episodes=1)
    with pytest.raises(ValueError, match="unknown environment 'Foo-v0'"):
        evaluate_policy("Foo-v0", lambda X: X, n_episodes=1)
    with pytest.raises(ValueError,
                       match=r"shape \(1, 3\) for 1 states; CartPole-v1 has 2 actions"):
        evaluate_policy("CartPole-v1", _ConstantRegressor(0, 3), n_episodes=1)


def test_small_batches_run_on_one_torch_thread_and_restore_the_count():
    seen = []

    class Probe(torch.nn.Module):
        def forward(self, x):
            seen.append(torch.get_num_threads())
            return torch.zeros(len(x), 2)

    oracle = TorchOracle(Probe(), obs_dim=3, n_actions=2)
    torch.set_num_threads(2)
    oracle(np.zeros((1, 3)))
    oracle(np.zeros((4096, 3)))
    assert seen == [1, 2] and torch.get_num_threads() == 2


class _Untrainable:
    """A student that fails the test if distill gets as far as training it."""

    def partial_fit(self, X, y, sample_weight=None):
        raise AssertionError("the student was trained on a broken oracle's output")


def _cartpole_q(S):
    return np.column_stack((S[:, 2], -S[:, 2]))


@pytest.mark.parametrize(("oracle", "message"), [
    (lambda S: np.column_stack((_cartpole_q(S), S[:, 0])),
     r"oracle <lambda> returned Q-values of shape \((\d+), 3\) for \1 states; CartPole-v1 has "
     r"2 actions"),
    (lambda S: S[:, 0], r"oracle <lambda> returned Q-values of shape \(\d+,\)"),
    (lambda S: np.full((len(S), 2), np.nan), "oracle <lambda> returned a Q-value of nan"),
    (lambda S: np.column_stack((np.full(len(S), 1e300), np.zeros(len(S)))),
     r"oracle <lambda> returned a Q-value of 1e\+300"),
])
def test_distill_names_a_broken_oracle_before_training(oracle, message):
    from sklearn_qbsp.rl import distill

    with pytest.raises(ValueError, match=message):
        distill("CartPole-v1", oracle, _Untrainable(), iterations=1, batch_size=50,
                test_size=50, eval_episodes=0, progress=False)


def test_a_torch_oracle_for_another_environment_is_named():
    from sklearn_qbsp.rl import distill

    three = TorchOracle.from_module(torch.nn.Linear(4, 3))
    with pytest.raises(ValueError, match=r"oracle TorchOracle\(.*n_actions=3\) returned .*"
                                         r"CartPole-v1 has 2 actions"):
        distill("CartPole-v1", three, _Untrainable(), iterations=1, batch_size=50,
                test_size=50, eval_episodes=0, progress=False)


def test_evaluate_policy_refuses_nan_q_values():
    # Every argmax of NaN is action 0, so this used to return a return.
    with pytest.raises(ValueError, match=r"policy .*<lambda> returned a Q-value of nan"):
        evaluate_policy("CartPole-v1", lambda S: np.full((len(S), 2), np.nan), n_episodes=2)
    with pytest.raises(ValueError, match=r"policy _ConstantRegressor\.predict returned"):
        evaluate_policy("CartPole-v1", _ConstantRegressor(0, 3), n_episodes=1)


def test_parameter_shapes_are_those_of_the_network():
    net = QNetwork(5, 3, (7, 6))
    assert QNetwork.parameter_shapes(5, 3, (7, 6)) == {
        k: tuple(v.shape) for k, v in net.state_dict().items()}


@pytest.mark.parametrize(("header", "message"), [
    ({"hidden": [10**9]}, r"hidden=\[1000000000\]: weights layers\.0\.bias"),
    ({"hidden": [8, 10**9]}, "network does not match"),
    ({"obs_dim": 10**9}, "network does not match obs_dim=1000000000"),
    ({"hidden": [-8]}, "must be positive integers"),
    ({"hidden": "8"}, "must be positive integers"),
    ({"n_actions": True}, "must be positive integers"),
])
def test_oracle_header_is_checked_against_the_weights_before_allocating(tmp_path, header,
                                                                        message):
    path = tmp_path / "huge.pt"
    save_oracle(QNetwork(4, 2, (8,)), path, "CartPole-v1", {})
    data = torch.load(path, weights_only=True)
    data.update(header)
    torch.save(data, path)
    # Building the network first would ask for 4 * 10**9 * 8 bytes and more.
    with pytest.raises(ValueError, match=message):
        load_oracle(path)
