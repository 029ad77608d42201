"""``benchmarks.levers``: settings tried on development oracles only."""

from __future__ import annotations

import json
import re

import pytest

from benchmarks import levers, zoo


def test_settings_are_read_as_literals_or_kept_as_strings():
    assert levers.parse_settings(["rank_weight=4", "advantage_scale=None", "prior_k=2.5",
                                  "selection=map"]) == {
        "rank_weight": 4, "advantage_scale": None, "prior_k": 2.5, "selection": "map"}
    assert levers.parse_settings([]) == {}


@pytest.mark.parametrize("pair", ["rank_weight", "=4"])
def test_a_setting_without_name_and_value_is_refused(pair):
    with pytest.raises(ValueError, match="name=value"):
        levers.parse_settings([pair])


@pytest.mark.parametrize("name", ["64x2", "64:100", "wide x2:100", "64x2:s100"])
def test_a_malformed_oracle_name_is_refused(name):
    with pytest.raises(ValueError, match="<width>x<depth>:<seed>"):
        levers.development_oracle("CartPole-v1", name)


def test_a_held_out_member_is_refused_whether_trained_or_not():
    held_out = next(seed for seed in zoo.SEEDS if seed not in zoo.DEVELOPMENT_SEEDS)
    with pytest.raises(ValueError, match="held out"):
        levers.development_oracle("CartPole-v1", f"64x2:{held_out}")


def test_an_untrained_development_member_says_how_to_train_it(tmp_path, monkeypatch):
    monkeypatch.setattr(zoo, "ZOO_DIR", tmp_path)
    with pytest.raises(ValueError, match=re.escape("python -m benchmarks.zoo --envs CartPole-v1")):
        levers.development_oracle("CartPole-v1", f"64x2:{zoo.DEVELOPMENT_SEEDS[0]}")


def test_main_checks_every_oracle_before_the_first_run(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(levers, "run_one", lambda *args: ran.append(args))
    monkeypatch.setattr(levers, "development_oracle",
                        lambda env_id, name: levers.SHIPPED if name == levers.SHIPPED
                        else (_ for _ in ()).throw(ValueError(f"{name} is held out")))
    out = tmp_path / "runs.jsonl"
    with pytest.raises(ValueError, match="held out"):
        levers.main(["--env", "CartPole-v1", "--oracles", "shipped", "64x2:101",
                     "--out", str(out)])
    assert ran == [] and not out.exists()


def test_a_run_distils_the_changed_default_student_and_records_it(tmp_path):
    pytest.importorskip("gymnasium")
    pytest.importorskip("torch")
    from benchmarks._common import source_digest

    size = {"iterations": 1, "batch": 300, "test_size": 100, "select_episodes": 1,
            "episodes": 2}
    result = levers.run_one("CartPole-v1", levers.SHIPPED, 3,
                            {"value_leaves": 2, "advantage_leaves": 3}, size)
    assert result["settings"] == {"value_leaves": 2, "advantage_leaves": 3}
    # Two actions: one value tree and one gap tree, at most 2 + 3 leaves.
    assert 2 <= result["leaves"] <= 5
    assert len(result["iterate_returns"]) == 1
    assert len(result["iterate_mae"]) == len(result["iterate_agreement"]) == 1
    assert result["iterate_mae"][0] >= 0 and 0 <= result["iterate_agreement"][0] <= 1
    assert 1.0 <= result["mean"] <= 500.0  # CartPole returns one per step, capped at 500
    assert result["source_sha256"] == source_digest()
    json.dumps(result)  # one JSON line per run
