"""Distillation: rollouts, the dueling student, distill's loop and the qbsp command."""

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("gymnasium")

from sklearn_qbsp import DuelingQBSPRegressor, QBSPRegressor, persist
from sklearn_qbsp.cli import main
from sklearn_qbsp.rl.distillation import default_student, distill, q_gap_weights
from sklearn_qbsp.rl.envs import make_env
from sklearn_qbsp.rl.oracle import load_oracle
from sklearn_qbsp.rl.rollouts import RolloutStream


def _push_left(states):
    return np.tile([1.0, 0.0], (len(states), 1))


def test_rollouts_are_reproducible_and_labelled_by_the_oracle():
    oracle = load_oracle("CartPole-v1")
    a = RolloutStream("CartPole-v1", oracle, seed=3).batch(600)
    b = RolloutStream("CartPole-v1", oracle, seed=3).batch(600)
    np.testing.assert_array_equal(a.S, b.S)
    np.testing.assert_allclose(a.Q, oracle(a.S))
    assert a.S.shape == (600, 4) and a.Q.shape == (600, 2)
    # The shipped oracle balances the pole for the whole first episode, which ends in the batch.
    assert RolloutStream("CartPole-v1", oracle, seed=3, n_envs=1).batch(600).returns[:1] \
        == [500.0]
    # A student that always pushes left fails fast: many short episodes in the batch.
    left = RolloutStream("CartPole-v1", oracle, seed=3).batch(600, student=_push_left, beta=0.0)
    assert len(left.returns) > 10 and max(left.returns) < 30
    # Same seed, same calls: same batches, also with the DAgger mixture's coin flips.
    mixed = [RolloutStream("CartPole-v1", oracle, seed=5, n_envs=4).batch(300, _push_left, 0.5)
             for _ in range(2)]
    np.testing.assert_array_equal(mixed[0].S, mixed[1].S)
    assert mixed[0].returns == mixed[1].returns


def test_one_environment_rolls_out_like_a_plain_loop():
    """Episodes seeded seed, seed + 1, ...; the terminal state of an episode is not a
    transition, and neither is the step a vector env would spend resetting it."""
    oracle = load_oracle("CartPole-v1")
    batch = RolloutStream("CartPole-v1", oracle, seed=3, n_envs=1).batch(
        100, student=_push_left, beta=0.0)
    env = make_env("CartPole-v1")
    states, returns, episode = [], [], 0
    state, _ = env.reset(seed=3)
    while len(states) < 100:
        states.append(state)
        state, _, terminated, truncated, _ = env.step(0)
        if terminated or truncated:
            returns.append(float(len(states) - sum(returns)))
            episode += 1
            state, _ = env.reset(seed=3 + episode)
    np.testing.assert_array_equal(batch.S, np.array(states, dtype=np.float64))
    assert batch.returns == returns


def test_vector_rollouts_record_no_terminal_state_and_do_not_depend_on_batch_cuts():
    oracle = load_oracle("CartPole-v1")
    left = RolloutStream("CartPole-v1", oracle, seed=0, n_envs=4).batch(
        400, student=_push_left, beta=0.0)
    # CartPole ends an episode when the pole passes 12 degrees: a recorded terminal state (or
    # the repeat of one a next-step autoreset would give) lies beyond it.
    assert np.abs(left.S[:, 2]).max() < 12 * np.pi / 180
    # One reward per step: the finished episodes account for all but the running ones' steps.
    assert 400 - 4 * 30 < sum(left.returns) <= 400 and len(left.returns) > 30
    whole = RolloutStream("CartPole-v1", oracle, seed=0, n_envs=3).batch(400)
    cut = RolloutStream("CartPole-v1", oracle, seed=0, n_envs=3)
    parts = [cut.batch(250), cut.batch(150)]
    np.testing.assert_array_equal(whole.S, np.vstack([p.S for p in parts]))
    np.testing.assert_array_equal(whole.Q, np.vstack([p.Q for p in parts]))


@pytest.mark.parametrize("n_envs", [0, -2, 2.5, True, "4"])
def test_bad_n_envs_are_refused(n_envs):
    with pytest.raises(ValueError, match="n_envs must be an integer >= 1"):
        RolloutStream("CartPole-v1", load_oracle("CartPole-v1"), n_envs=n_envs)


def test_dueling_regressor_keeps_the_greedy_action_where_per_action_trees_lose_it():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(4000, 3))
    base = 3 * np.sin(2 * X[:, 0]) + 2 * X[:, 1] ** 2
    Q = np.column_stack([base, base + 0.2 * np.tanh(5 * (X[:, 2] - 0.3 * X[:, 0]))])
    X_test = rng.uniform(-1, 1, size=(4000, 3))
    b = 3 * np.sin(2 * X_test[:, 0]) + 2 * X_test[:, 1] ** 2
    Q_test = np.column_stack([b, b + 0.2 * np.tanh(5 * (X_test[:, 2] - 0.3 * X_test[:, 0]))])
    dueling = DuelingQBSPRegressor(8, 8, random_state=0).fit(X, Q)
    per_action = QBSPRegressor(max_leaf_nodes=8, random_state=0).fit(X, Q)

    def agreement(model):
        return (model.predict(X_test).argmax(axis=1) == Q_test.argmax(axis=1)).mean()

    assert dueling.get_n_leaves() <= 16 == per_action.get_n_leaves()
    # Measured: 0.96 against 0.52 (chance is 0.5).
    assert agreement(dueling) > 0.9 > 0.6 > agreement(per_action)
    mean, std = dueling.predict(X_test, return_std=True)
    assert mean.shape == std.shape == Q_test.shape and np.all(std > 0)
    leaves = dueling.apply(X_test)
    assert leaves.shape == (len(X_test), 2)
    np.testing.assert_array_equal(leaves[:, 0], dueling.value_.apply(X_test))
    np.testing.assert_array_equal(leaves[:, 1], dueling.advantage_.apply(X_test))
    with pytest.raises(ValueError, match=r"shape \(n_samples, n_actions\)"):
        DuelingQBSPRegressor().fit(X, Q[:, 0])


def test_default_student_shares_the_leaf_budget():
    assert default_student(2).get_params()["value_leaves"] == 22
    three = default_student(3)
    assert 4 * three.get_params()["advantage_leaves"] <= 68


def test_default_student_has_a_linear_value_tree_and_constant_advantage_trees():
    student = default_student(3, seed=0, n_samples=600)
    S = np.random.default_rng(0).uniform(-1, 1, (600, 4))
    student.partial_fit(S, np.column_stack((S[:, 0], S[:, 1], -S[:, 0])) + 1.0)
    assert student.value_.trees_[0].linear
    assert not any(tree.linear for tree in student.advantage_.trees_)


def test_an_aggregating_student_keeps_every_transition():
    rng = np.random.default_rng(0)
    student = default_student(2, seed=0, n_samples=1800)
    for _ in range(3):
        S = rng.uniform(-1, 1, (600, 4))
        student.partial_fit(S, np.column_stack((S[:, 2], -S[:, 2])) + 1.0)
    for tree in (student.value_, student.advantage_):
        learner = tree._learner
        assert sum(m.n_points for m in learner.memories) + learner.pending.n_points == 1800
    # The stream's bounded memory subsamples the same data (22 leaves x 16 points < 1,800).
    bounded = default_student(2, seed=0).set_params(reservoir_size=16)
    bounded.partial_fit(S, np.column_stack((S[:, 2], -S[:, 2])) + 1.0)
    assert sum(m.n_points for m in bounded.value_._learner.memories) <= 22 * 16


@pytest.mark.parametrize("aggregate", [True, False])
def test_distill_aggregates_only_when_asked(aggregate):
    model, _ = distill("CartPole-v1", iterations=2, batch_size=500, test_size=200,
                       eval_episodes=0, aggregate=aggregate, progress=False, seed=0)
    expected = 1000 if aggregate else DuelingQBSPRegressor().reservoir_size
    assert model.value_.reservoir_size == model.advantage_.reservoir_size == expected


def test_the_value_trees_leaf_model_leaves_the_iterates_unchanged():
    """distill's default student (linear value tree) and the same student with a constant
    value tree, same seed: every iterate acts alike (same returns, agreement, advantage
    trees), and only the Q-values differ."""
    kwargs = {"iterations": 2, "batch_size": 400, "test_size": 200, "eval_episodes": 2,
              "progress": False, "seed": 0}
    student = default_student(2, seed=0, n_samples=800)
    constant = default_student(2, seed=0, n_samples=800).set_params(value_leaf_model=None)
    linear, linear_history = distill("CartPole-v1", estimator=student, **kwargs)
    flat, flat_history = distill("CartPole-v1", estimator=constant, **kwargs)
    for a, b in zip(linear_history, flat_history, strict=True):
        assert (a["mean_return"], a["agreement"]) == (b["mean_return"], b["agreement"])
        assert a["mae"] != b["mae"]
    S = RolloutStream("CartPole-v1", load_oracle("CartPole-v1"), seed=5).batch(300).S
    np.testing.assert_array_equal(linear.predict_advantage(S), flat.predict_advantage(S))


def test_q_gap_weights():
    Q = np.array([[1.0, 1.0], [0.0, 2.0], [5.0, 3.0]])
    np.testing.assert_allclose(q_gap_weights(Q), [0.0, 1.5, 1.5])


@pytest.mark.parametrize(("beta", "decay"), [(0.8, 0.8), (0.5, 1.0)])
def test_the_oracle_share_follows_daggers_geometric_schedule(monkeypatch, beta, decay):
    """Batch 0 is the oracle's alone, batch k >= 1 gives it the share beta * decay**(k-1)."""
    shares = []
    original = RolloutStream.batch

    def recording(self, size, student=None, beta=1.0):
        if size == 300:  # the training batches, not the held-out test set
            shares.append(beta)
        return original(self, size, student=student, beta=beta)

    monkeypatch.setattr(RolloutStream, "batch", recording)
    distill("CartPole-v1", iterations=4, batch_size=300, test_size=100, eval_episodes=0,
            beta=beta, beta_decay=decay, progress=False, seed=0)
    np.testing.assert_allclose(shares, [1.0, beta, beta * decay, beta * decay**2])


@pytest.mark.parametrize(("name", "value"), [("beta", 1.5), ("beta", -0.1), ("beta_decay", 0.0),
                                             ("beta_decay", 2.0), ("beta", True)])
def test_bad_dagger_shares_are_refused(name, value):
    with pytest.raises(ValueError, match=name):
        distill("CartPole-v1", progress=False, **{name: value})


def test_distill_short_run_records_history():
    model, history = distill("CartPole-v1", iterations=2, batch_size=800, test_size=500,
                             eval_episodes=2, progress=False, seed=0)
    assert [h["iteration"] for h in history] == [0, 1]
    assert history[0]["acting"] == "oracle" and history[1]["acting"] == "dagger"
    # Measured: the student takes the oracle's action on 0.75 then 0.81 of the 500 held-out
    # states (a standard error of about 0.02; a constant action agrees on about half).
    assert all(h["leaves"] <= 44 and h["agreement"] > 0.65 for h in history)
    assert model.predict(np.zeros((3, 4))).shape == (3, 2)
    with pytest.raises(ValueError, match="acting"):
        distill("CartPole-v1", acting="random", progress=False)


def test_qbsp_command_end_to_end(tmp_path, capsys):
    assert main(["distill", "CartPole-v1", "--iterations", "2", "--batch-size", "800",
                 "--eval-episodes", "2", "--episodes", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "student" in out and "oracle" in out and "MAE" in out
    model = tmp_path / "CartPole-v1.npz"
    assert model.is_file() and (tmp_path / "CartPole-v1.rules.txt").is_file()
    student, info = persist.load(model, return_info=True)
    assert isinstance(student, DuelingQBSPRegressor)
    assert info["env_id"] == info["oracle"] == "CartPole-v1"
    assert info["action_names"] == ["push_left", "push_right"] and len(info["history"]) == 2
    assert main(["evaluate", str(model), "--episodes", "2"]) == 0
    assert "CartPole-v1:" in capsys.readouterr().out
    assert main(["rules", str(model)]) == 0
    assert "pole_angle" in capsys.readouterr().out
    assert main(["explain", str(model), "--states", "400", "--repeats", "2"]) == 0
    out = capsys.readouterr().out
    assert "IG (oracle, greedy Q)" in out and "Spearman" in out
    for suffix in ("rules.txt", "influence.md", "influence.json", "tree.png", "partition.png"):
        assert (tmp_path / f"CartPole-v1.{suffix}").stat().st_size > 0
    # Two steps from |theta| <= 0.05 cannot tip the pole past 0.1 rad: a proof, exit status 0.
    status = main(["verify", str(model), "--horizon", "2", "--timeout", "120"])
    out = capsys.readouterr().out
    assert status == 0 and out.split("\n")[1].startswith("proved in "), out


@pytest.mark.parametrize(("argv", "message"), [
    (["distill", "Foo-v0"], "unknown environment 'Foo-v0'"),
    (["distill", "MountainCar-v0", "--oracle", "CartPole-v1"],
     "oracle for CartPole-v1 expects 4 observations, got 2"),
    (["distill", "Acrobot-v1", "--oracle", "missing.pt"], "oracle file missing.pt does not exist"),
    (["evaluate", "missing.npz"], "no such model file"),
])
def test_qbsp_command_errors_are_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("qbsp: error:") and message in err and err.count("\n") == 1


def test_qbsp_rejects_a_file_that_is_not_a_model(tmp_path, capsys):
    bogus = tmp_path / "bogus.npz"
    bogus.write_text("not a model")
    assert main(["rules", str(bogus)]) == 2
    assert "is not a sklearn-qbsp model file (.npz)" in capsys.readouterr().err
    assert main(["rules", str(bogus), "--trust-pickle"]) == 2
    assert "is not a model saved by 'qbsp distill'" in capsys.readouterr().err


def test_qbsp_distill_names_an_oracle_for_another_action_count(tmp_path, capsys):
    from sklearn_qbsp.rl.dqn import QNetwork
    from sklearn_qbsp.rl.oracle import save_oracle

    path = tmp_path / "three.pt"
    save_oracle(QNetwork(4, 3, (8,)), path, "CartPole-v1", {})
    assert main(["distill", "CartPole-v1", "--oracle", str(path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"oracle {path} returned Q-values of shape (1, 3)" in err


def _heavy_tailed_gap(rng, n):
    """Two actions whose gap is a 0.2-high oblique step almost everywhere, and 50 times that,
    varying, in a corner holding 1% of the states (the heavy tail of some DQNs' gaps)."""
    X = rng.uniform(-1, 1, size=(n, 3))
    base = 3 * np.sin(2 * X[:, 0]) + 2 * X[:, 1] ** 2
    gap = 0.2 * np.tanh(5 * (X[:, 2] - 0.3 * X[:, 0]))
    corner = (X[:, 0] > 0.8) & (X[:, 1] > 0.9)
    gap[corner] = 10.0 * np.sin(8 * X[corner, 2])
    return X, np.column_stack([base + gap, base])


def test_the_sign_ranking_keeps_two_actions_greedy_action_under_a_heavy_tailed_gap():
    rng = np.random.default_rng(1)
    X, Q = _heavy_tailed_gap(rng, 4000)
    X_test, Q_test = _heavy_tailed_gap(rng, 5000)

    def agreement(rank_weight):
        # Raw gaps: the default compression of the advantages pulls the tail in by itself
        # (measured: 0.984 with either rank_weight), which would hide the ranking term's work.
        return np.mean([(DuelingQBSPRegressor(8, 8, rank_weight=rank_weight,
                                              advantage_scale=None, random_state=s)
                         .fit(X, Q).predict(X_test).argmax(axis=1)
                         == Q_test.argmax(axis=1)).mean() for s in (0, 1, 2)])

    # An agreement rate near 0.95 on 5,000 states has a standard error of about 0.003, so a
    # gain of 0.02 in the mean over 3 seeds is several of them (measured: 0.952 -> 0.981).
    assert agreement(1.0) > agreement(0.0) + 0.02


def test_the_sign_ranking_sets_a_zero_threshold_in_original_units(monkeypatch):
    from sklearn_qbsp._online import OnlineLearner

    seen = []
    set_ranking = OnlineLearner._set_ranking

    def spy(learner, data, points, j, rank_offset=None, rank_sign=False):
        set_ranking(learner, data, points, j, rank_offset, rank_sign)
        if rank_sign:
            gap = learner.y_center[0] + learner.y_scale[0] * points.Y[:, 0]
            seen.append((gap, data.rank_mode.copy(),
                         learner.y_center[0] + learner.y_scale[0] * data.rank_thr))

    monkeypatch.setattr(OnlineLearner, "_set_ranking", spy)
    rng = np.random.default_rng(0)
    X, Q = _heavy_tailed_gap(rng, 500)
    DuelingQBSPRegressor(4, 4, random_state=0).fit(X, Q)
    assert seen, "the gap tree of a two-action student is ranked on its sign"
    for gap, mode, thr in seen:
        np.testing.assert_array_equal(mode, np.where(gap >= 0, 1, -1))
        np.testing.assert_allclose(thr, 0.0, atol=1e-9)
    # Three actions: the advantage trees rank across each other, no sign term.
    seen.clear()
    DuelingQBSPRegressor(4, 4, random_state=0).fit(X, np.column_stack([Q, Q[:, 1]]))
    assert not seen
