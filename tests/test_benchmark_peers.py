"""Small, fast checks of the benchmark peers (benchmarks/peers.py) and data (benchmarks/data.py)."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

peers = pytest.importorskip("benchmarks.peers")


def _toy(n=300, seed=0):
    rng = np.random.default_rng(seed)
    S = rng.normal(size=(n, 2))
    Q = np.column_stack([2 * S[:, 0] + (S[:, 1] > 0), S[:, 1] - S[:, 0]])
    return S, Q


def test_cart_splits_the_budget_across_actions():
    S, Q = _toy()
    cart = peers.CART(10, seed=0).fit(S, Q)
    assert cart.predict(S).shape == Q.shape
    assert cart.info["leaves_per_action"] == [5, 5] and cart.n_leaves == 10
    assert peers.CART(None).fit(S, Q).n_leaves > 10


def _weka_ready() -> bool:
    try:
        peers.weka_jar()
    except peers.PeerUnavailable:
        return False
    return shutil.which("java") is not None and shutil.which("javac") is not None


@pytest.mark.skipif(not _weka_ready(), reason="Weka, java or javac not installed "
                    "(bash benchmarks/install_peers.sh)")
def test_m5p_round_trip_matches_weka_own_predictions(tmp_path, monkeypatch):
    monkeypatch.setattr(peers, "CACHE_DIR", tmp_path)
    S, Q = _toy(200)
    S_test, _ = _toy(30, seed=1)
    m5p = peers.M5P(min_instances=10, cache=False).fit(S, Q)
    try:
        pred = m5p.predict(S_test)
        assert pred.shape == (30, 2) and np.isfinite(pred).all()
        assert m5p.n_leaves == sum(m5p.info["leaves_per_action"]) >= 2
        assert "LM1" in m5p.model_texts_[0]
        # Weka's own command line, on the same serialized model, prints 3 decimals.
        test = tmp_path / "test.arff"
        test.write_text(peers._arff(S_test, np.zeros(len(S_test))))
        out = subprocess.run(["java", "-cp", peers.weka_jar(), "weka.classifiers.trees.M5P",
                              "-l", m5p.model_files_[0], "-T", str(test), "-p", "0"],
                             capture_output=True, text=True, check=True).stdout
        weka = [float(m.group(1)) for m in
                re.finditer(r"^\s*\d+\s+\S+\s+(\S+)\s+\S+\s*$", out, re.MULTILINE)]
        assert len(weka) == 30
        np.testing.assert_allclose(pred[:, 0], weka, atol=1e-3)
        # a second predict reuses the running helper
        np.testing.assert_array_equal(m5p.predict(S_test[:3]), pred[:3])
    finally:
        m5p.close()


def test_river_wrappers_stream_and_predict():
    pytest.importorskip("river")
    S, Q = _toy(400)
    htr = peers.HTR().fit(S, Q)
    assert htr.predict(S[:7]).shape == (7, 2)
    assert htr.n_leaves == sum(htr.info["leaves_per_action"]) >= 2
    amf = peers.AMF(n_estimators=3, seed=0).fit(S, Q)
    pred = amf.predict(S)
    assert pred.shape == Q.shape
    assert np.abs(pred - Q).mean() < np.abs(Q - Q.mean(axis=0)).mean()
    per_tree = amf.info["leaves_per_tree_per_action"]
    assert len(per_tree) == 2 and all(len(t) == 3 for t in per_tree)
    assert amf.n_leaves == sum(sum(t) for t in per_tree)
    # scaling uses the training range and clips outside it
    assert amf.inputs(np.array([[1e6, -1e6]])) == [{"x0": 1.0, "x1": 0.0}]


def test_river_peers_stream_in_batches_as_fit_does():
    pytest.importorskip("river")
    S, Q = _toy(300)
    whole = peers.HTR().fit(S, Q)
    batched = peers.HTR()
    for lo in range(0, len(S), 100):
        batched.partial_fit(S[lo:lo + 100], Q[lo:lo + 100])
    np.testing.assert_array_equal(batched.predict(S), whole.predict(S))
    assert batched.fit_seconds > 0 and batched.convert_seconds > 0
    # partial_fit cannot know the stream's range from its first batch: it needs fixed bounds
    with pytest.raises(ValueError, match="feature_range"):
        peers.AMF(n_estimators=2).partial_fit(S, Q)
    fixed = peers.AMF(n_estimators=2, feature_range=(-4.0, 4.0)).partial_fit(S, Q)
    assert fixed.inputs(np.array([[0.0, 8.0]])) == [{"x0": 0.5, "x1": 1.0}]
    assert fixed.predict(S[:5]).shape == (5, 2)


def test_single_output_fits_a_peer_on_one_target():
    S, Q = _toy()
    model = peers.SingleOutput(peers.CART(8, seed=0)).fit(S, Q[:, 0])
    assert model.predict(S).shape == (len(S),) and model.n_leaves == 8
    np.testing.assert_array_equal(
        model.predict(S), peers.CART(8, seed=0).fit(S, Q[:, :1]).predict(S)[:, 0])


def test_viper_returns_a_tree_that_plays():
    pytest.importorskip("gymnasium")
    pytest.importorskip("torch")
    from sklearn.tree import DecisionTreeClassifier

    from sklearn_qbsp.rl.evaluate import evaluate_policy

    tree, history = peers.viper("CartPole-v1", max_leaf_nodes=8, iterations=2,
                                batch_size=400, seed=0, eval_episodes=2,
                                return_history=True)
    assert isinstance(tree, DecisionTreeClassifier)
    assert tree.get_n_leaves() <= 8 and set(tree.classes_) <= {0, 1}
    assert [h["n_samples"] for h in history] == [400, 800]
    policy = peers.TreePolicy(tree, 2)
    q = policy.predict(np.zeros((3, 4)))
    assert q.shape == (3, 2) and (q.sum(axis=1) == 1).all()
    mean, _ = evaluate_policy("CartPole-v1", policy, n_episodes=3, seed=123)
    # Measured: 250 (std 63 over the 3 episodes). A uniformly random policy averages 21
    # (std 10 over 50 episodes), so three of its episodes do not average 100.
    assert mean > 100


def test_transitions_are_consecutive_and_cached(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium")
    pytest.importorskip("torch")
    from benchmarks import data

    monkeypatch.setattr(data, "CACHE_DIR", tmp_path)
    first = data.transitions("CartPole-v1", 0, n_train=60, n_test=20)
    S_train, Q_train, S_test, _ = first
    assert S_train.shape == (60, 4) and Q_train.shape == (60, 2) and S_test.shape == (20, 4)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    again = data.transitions("CartPole-v1", 0, n_train=60, n_test=20)
    np.testing.assert_array_equal(again.S_test, S_test)
    np.testing.assert_array_equal(again.Q_train, Q_train)
    # the test states continue the training stream (one longer draw, uncached, agrees)
    long = data.transitions("CartPole-v1", 0, n_train=80, n_test=1, cache=False)
    np.testing.assert_allclose(long.S_train[60:], S_test)


def test_value_gap_targets_and_q_reconstruction_on_a_tiny_example():
    # two actions: V = mean, gap = Q_0 - Q_1; Q_0 = V + gap / 2, Q_1 = V - gap / 2
    Q2 = np.array([[3.0, 1.0], [0.0, 2.0]])
    targets = peers.value_gap_targets(Q2)
    np.testing.assert_array_equal(targets, [[2.0, 2.0], [1.0, -2.0]])
    np.testing.assert_array_equal(peers.q_from_value_gap(targets, 2), Q2)
    # three actions: V and the advantages A_a = Q_a - V; Q_a = V + A_a
    Q3 = np.array([[3.0, 0.0, 6.0], [1.0, 1.0, 4.0]])
    targets = peers.value_gap_targets(Q3)
    np.testing.assert_array_equal(targets, [[3.0, 0.0, -3.0, 3.0], [2.0, -1.0, -1.0, 2.0]])
    np.testing.assert_array_equal(peers.q_from_value_gap(targets, 3), Q3)


def test_value_gap_peer_composes_q_as_the_dueling_student_does():
    from sklearn_qbsp import DuelingQBSPRegressor
    from sklearn_qbsp.dueling import _expand_advantage

    rng = np.random.default_rng(0)
    S = rng.uniform(-1, 1, size=(60, 2))
    for Q in (np.column_stack([S[:, 0], S[:, 0] + np.sign(S[:, 1])]),
              np.column_stack([S[:, 0], -S[:, 1], S[:, 0] * S[:, 1]])):
        n_actions = Q.shape[1]
        # unrestricted CART memorises its targets: the peer returns the training Q exactly
        peer = peers.ValueGap(peers.CART(None, seed=0)).fit(S, Q)
        np.testing.assert_allclose(peer.predict(S), Q, atol=1e-12)
        n_targets = 2 if n_actions == 2 else 1 + n_actions
        assert len(peer.info["leaves_per_action"]) == n_targets
        assert peer.n_leaves == sum(peer.info["leaves_per_action"])
        assert peer.name == "CART (unrestricted) on (V, gap)"
        # the student's own value and advantage trees (the advantages mapped back from the
        # compressed target its trees fit), composed by the peers' function
        student = DuelingQBSPRegressor(2, 2, n_particles=2, random_state=0).fit(S, Q)
        advantage = _expand_advantage(student.advantage_.predict(S), student.advantage_scale_)
        trees = np.column_stack((student.value_.predict(S), advantage))
        np.testing.assert_allclose(peers.q_from_value_gap(trees, n_actions),
                                   student.predict(S), rtol=0, atol=1e-12)


def test_fidelity_peers_pair_each_peer_with_its_value_gap_twin():
    names = [p.name for p in peers.fidelity_peers(44, 0, include=("cart", "htr"),
                                                  value_gap=True)]
    assert names == ["CART @ Q-BSP leaves", "CART @ Q-BSP leaves on (V, gap)",
                     "HTR (River, model leaves)", "HTR (River, model leaves) on (V, gap)"]
    S, Q = _toy()
    # the leaf budget is split across V and the gap as it is across the two actions
    cart = peers.ValueGap(peers.CART(10, seed=0)).fit(S, Q)
    assert cart.info["leaves_per_action"] == [5, 5] and cart.n_leaves == 10
