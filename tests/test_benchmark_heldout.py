"""The held-out gameplay suite's plumbing: which zoo members play, and the issue-13 targets it
checks (no distillation is run here)."""

from __future__ import annotations

import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("torch")

from benchmarks import publish, run, zoo
from benchmarks.suites import heldout


def _save_member(path, env_id, eval_mean):
    from sklearn_qbsp.rl.dqn import QNetwork
    from sklearn_qbsp.rl.oracle import save_oracle

    path.parent.mkdir(parents=True, exist_ok=True)
    save_oracle(QNetwork(4, 2, hidden=(8,)), path, env_id, {"eval_mean": eval_mean})


def test_only_held_out_members_above_the_reward_threshold_play(tmp_path, monkeypatch):
    monkeypatch.setattr(zoo, "ZOO_DIR", tmp_path)
    env_id = "CartPole-v1"
    threshold = heldout.reward_threshold(env_id)
    assert threshold == 475.0  # gymnasium's registry, not a figure of this package
    dev, strong, weak = zoo.DEVELOPMENT_SEEDS[0], zoo.SEEDS[1], zoo.SEEDS[2]
    hidden = zoo.SIZES[0]
    _save_member(zoo.member_path(env_id, hidden, dev), env_id, 500.0)
    _save_member(zoo.member_path(env_id, hidden, strong), env_id, threshold)
    _save_member(zoo.member_path(env_id, hidden, weak), env_id, threshold - 0.01)
    playing, left_out = heldout.members(env_id, dict(heldout.FULL))
    assert [m["name"] for m in playing] == [f"{hidden[0]}x{len(hidden)} s{strong}"]
    reasons = {m["name"]: m["reason"] for m in left_out}
    assert reasons[f"{hidden[0]}x{len(hidden)} s{dev}"] == "development member"
    assert "below the reward threshold" in reasons[f"{hidden[0]}x{len(hidden)} s{weak}"]
    # Every other (size, seed) is missing on this machine and says how to train it.
    assert len(playing) + len(left_out) == len(zoo.SEEDS) * len(zoo.SIZES)
    # Every size's development seed is left out, whether trained or not.
    n_development = len(zoo.SIZES) * len(zoo.DEVELOPMENT_SEEDS)
    assert sum(r == "development member" for r in reasons.values()) == n_development
    assert sum("not trained" in r for r in reasons.values()) == len(left_out) - n_development - 1


@pytest.mark.parametrize(("env_id", "oracle", "qbsp", "met"), [
    ("CartPole-v1", 500.0, {"mean": 495.0, "leaves": 45}, True),
    ("CartPole-v1", 500.0, {"mean": 495.0, "leaves": 46}, False),
    ("CartPole-v1", 500.0, {"mean": 494.9, "leaves": 44}, False),
    ("MountainCar-v0", -100.0, {"mean": -105.0, "leaves": 64}, True),
    ("MountainCar-v0", -100.0, {"mean": -105.1, "leaves": 64}, False),
    # Within 5% of a negative return: -80 * 1.05 = -84.
    ("Acrobot-v1", -80.0, {"mean": -84.0, "leaves": 64}, True),
    ("Acrobot-v1", -80.0, {"mean": -84.1, "leaves": 64}, False),
    ("LunarLander-v3", 250.0, {"mean": 199.9, "leaves": 90}, False),
])
def test_targets_are_issue_13s(env_id, oracle, qbsp, met):
    assert heldout._target(env_id, oracle, qbsp) is met


def test_heldout_is_a_published_suite():
    assert "heldout" in run.SUITES and "heldout" in publish.ORDER


def _without_timings(result):
    if isinstance(result, dict):
        return {k: _without_timings(v) for k, v in result.items() if "seconds" not in k}
    if isinstance(result, list):
        return [_without_timings(v) for v in result]
    return result


def test_a_pool_of_workers_gives_the_sequential_runs(tmp_path):
    from sklearn_qbsp.rl import load_oracle

    env_id = "CartPole-v1"
    _save_member(tmp_path / "member.pt", env_id, 500.0)
    oracles = {(env_id, "tiny"): load_oracle(tmp_path / "member.pt")}
    size = {"episodes": 2, "iterations": 1, "batch": 300, "test_size": 100,
            "select_episodes": 1}
    tasks = [(env_id, "tiny", 0), (env_id, "tiny", 1)]
    sequential = heldout.run_tasks(tasks, oracles, size, jobs=1)
    pooled = heldout.run_tasks(tasks, oracles, size, jobs=2)
    assert [r["seed"] for r in pooled] == [0, 1]
    assert _without_timings(pooled) == _without_timings(sequential)
    # The two seeds are different runs, so the comparison above could fail.
    assert _without_timings(sequential[0]) != _without_timings(sequential[1])


@pytest.mark.parametrize("jobs", ["0", "-1", "two"])
def test_jobs_must_be_a_positive_integer(jobs, capsys):
    with pytest.raises(SystemExit):
        run.parse_args(["--suite", "heldout", "--jobs", jobs])
    assert "--jobs" in capsys.readouterr().err
