"""Checks of the scale benchmark suite (benchmarks/suites/scale.py): its registration, its
figure logic, the worker's memory guard, and one end-to-end run at tiny sizes whose result
files are checked and published into a scratch README."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from benchmarks import publish, run
from benchmarks._common import Context
from benchmarks.suites import scale

#: Sizes of the end-to-end test: every part and every kind of worker, each on a few hundred
#: rows (the oblique target needs d >= 18).
TINY = dataclasses.replace(
    scale.QUICK, curve_batches=4, curve_batch=200, curve_window=2, curve_test=200,
    n_train=300, n_test=100, d=18, d_max=20, fit_timeout_s=300.0, distill_iterations=1,
    distill_batch=300, distill_test_size=100, distill_eval_episodes=1, episodes=2,
    distill_timeout_s=300.0)


def test_scale_suite_is_run_and_published():
    assert "scale" in run.SUITES and "scale" in publish.ORDER
    assert publish.HEADLINES["scale"] == ("Targets and ratios of the scale suite",)
    assert scale.FULL.curve_batches == 20 and scale.FULL.curve_batch == 5_000
    assert (scale.FULL.d, scale.FULL.d_max, scale.FULL.n_train) == (50, 100, 30_000)
    # a full run gives distill nothing but the seed: the package's defaults
    assert scale.FULL.distill_iterations is None and scale.FULL.episodes == 100


def test_distill_kwargs_follow_the_signature():
    def today(env_id, oracle=None, *, iterations=8, batch_size=5000, test_size=10_000,
              eval_episodes=20, seed=0, progress=True):
        """The current ``distill``."""

    def renamed(env_id, *, iterations=8, batch_size=5000, test_size=10_000,
                eval_episodes=20, random_state=None):
        """A ``distill`` after a rename of its seed, without a progress bar."""

    assert scale.distill_kwargs(today, 2, scale.FULL) == {"seed": 2, "progress": False}
    assert scale.distill_kwargs(renamed, 2, scale.FULL) == {"random_state": 2}
    assert scale.distill_budget(today, scale.FULL) == {
        "iterations": 8, "batch_size": 5000, "test_size": 10_000, "eval_episodes": 20}
    quick = scale.distill_kwargs(renamed, 0, scale.QUICK)
    assert quick["iterations"] == scale.QUICK.distill_iterations
    assert quick["batch_size"] == scale.QUICK.distill_batch


def _seed(seed, cost_ratio, rss_gb, succeeded, distill=True):
    """One seed's results carrying only the figures of the headline table."""
    entry = {"seed": seed,
             "curve": {"cost_ratio": cost_ratio, "pickle_ratio": 1.0, "pickle_band_ratio": 1.0,
                       "mae_over_cart": 0.9},
             "highdim": {key: {"fit_over_rf": 2.0, "peak_rss_gb": rss_gb, "mae_over_cart": 0.8,
                               "succeeded": succeeded} for key, _, _ in scale.HIGHDIM}}
    if distill:
        entry["distill"] = {"seconds": 100.0, "aper_shortfall": -0.01,
                            "over_viper_seconds": 3.0}
    return entry


def test_figures_are_met_only_when_every_seed_meets_them():
    per_seed = [_seed(0, 1.1, 1.5, True), _seed(1, 1.4, 2.5, False, distill=False)]
    rows = {tuple(r["path"]): r for r in scale.figure_rows(per_seed, scale.FULL)}
    assert len(rows) == len(scale.FIGURES)
    cost = rows["curve", "cost_ratio"]
    assert cost["per_seed"] == [1.1, 1.4] and cost["target"] == "<= 1.3"
    assert not cost["met"]  # seed 1 above the target
    assert "last 5 / the first 5" in cost["figure"]
    assert rows["curve", "pickle_ratio"]["met"] is None  # reported, no target
    assert rows["curve", "pickle_ratio"]["target"] == "(reported)"
    assert rows["curve", "pickle_band_ratio"]["met"] and \
        rows["curve", "pickle_band_ratio"]["target"] == "<= 1.3"
    assert not rows["highdim", "smooth", "peak_rss_gb"]["met"]
    assert "d = 50" in rows["highdim", "smooth", "peak_rss_gb"]["figure"]
    flag = rows["highdim", "smooth_max", "succeeded"]
    assert flag["target"] == "succeeds" and not flag["met"]
    assert "d = 100" in flag["figure"]
    # a part that did not run on a seed is missing there, so its target is not met
    assert rows["distill", "seconds"]["per_seed"] == [100.0, None]
    assert not rows["distill", "seconds"]["met"]

    data = {"sizes": dataclasses.asdict(scale.FULL), "per_seed": per_seed,
            "figures": scale.figure_rows(per_seed, scale.FULL), "complete": False,
            "parts_done": ["curve", "highdim"]}
    tables = scale.tables(data)
    headline = tables[publish.HEADLINES["scale"][0]]
    assert "| (a) x0 + sin(x1), d = 100: Q-BSP fit and predict succeed | 1 of 2 seeds | " \
           "succeeds | no |" in headline
    assert "Incomplete run" in headline
    assert "n/a" in tables["Acrobot-v1 distillation"]


def test_a_worker_past_the_memory_cap_stops_and_is_reported():
    # a 1-byte cap: the guard stops the worker at its first poll, long before the forest on
    # 5,000 rows is grown
    args = ["fit", "--model", "rf", "--target", "smooth", "--d", "4", "--n-train", "5000",
            "--n-test", "10", "--rss-limit", "1"]
    result = scale.run_worker(args, timeout_s=120)
    assert "passed the cap" in result["error"] and scale.RSS_LIMIT_ENV in result["error"]
    assert "mae" not in result


def test_highdim_data_are_shared_by_the_workers_and_noise_free_when_held_out():
    X, y, X_test, y_test = scale.highdim_data("oblique", 18, 50, 20, seed=3)
    assert X.shape == (50, 18) and X_test.shape == (20, 18)
    assert np.abs(X).max() <= scale.CUBE
    assert set(np.unique(y_test)) <= {0.0, 1.0}  # the held-out step has no noise
    assert not np.isin(y, [0.0, 1.0]).any()  # the training step has
    np.testing.assert_array_equal(y_test, X_test[:, 3] + 0.7 * X_test[:, 17] > 0.2)
    again = scale.highdim_data("oblique", 18, 50, 20, seed=3)  # as another worker draws it
    np.testing.assert_array_equal(again[0], X)
    smooth = scale.highdim_data("smooth", 18, 50, 20, seed=3)
    assert not np.array_equal(smooth[0], X)  # each target its own stream
    np.testing.assert_allclose(smooth[3], smooth[2][:, 0] + np.sin(smooth[2][:, 1]))
    with pytest.raises(ValueError, match="unknown target"):
        scale.highdim_target("nope", X)


def test_tiny_run_writes_stamped_results_and_publishes(monkeypatch, tmp_path):
    pytest.importorskip("gymnasium")
    pytest.importorskip("torch")
    monkeypatch.setattr(scale, "QUICK", TINY)
    # one high-dimensional configuration: the workers of the others run the same code, and
    # each worker costs an interpreter start (the headline shows the others as n/a)
    monkeypatch.setattr(scale, "HIGHDIM", (("oblique", "oblique", "d"),))
    ctx = Context.make(quick=True, out=tmp_path / "results")
    scale.run(ctx)

    payload = json.loads((ctx.out / "scale.json").read_text())
    st, data = payload["stamp"], payload["data"]
    assert st["quick"] is True and st["seeds"] == [0] and st["sklearn_qbsp_source_sha256"]
    assert data["complete"] and data["parts_done"] == ["curve", "highdim", "distill"]
    assert data["sizes"] == dataclasses.asdict(TINY)
    (entry,) = data["per_seed"]
    curve = entry["curve"]
    assert curve["n_batches"] == 4 and len(curve["batch_seconds"]) == 4
    assert len(curve["pickle_bytes"]) == 4 and all(b > 0 for b in curve["pickle_bytes"])
    assert curve["cost_ratio"] > 0 and curve["pickle_ratio"] > 0 and curve["mae"] >= 0
    assert curve["pickle_band_ratio"] > 0
    for key, target, dim in scale.HIGHDIM:
        config = entry["highdim"][key]
        assert config["target"] == target and config["d"] == getattr(TINY, dim)
        for model in ("qbsp", "rf", "cart"):
            assert "error" not in config[model], config[model]
            for field in ("seconds", "peak_rss_bytes", "baseline_rss_bytes",
                          "peak_growth_bytes", "predict_seconds", "mae", "n_leaves"):
                assert config[model][field] is not None
        assert config["cart"]["n_leaves"] <= config["qbsp"]["n_leaves"]
        assert config["succeeded"] and config["fit_over_rf"] > 0
        assert config["peak_rss_gb"] == pytest.approx(config["qbsp"]["peak_rss_bytes"] / 1e9)
    distill = entry["distill"]
    assert "error" not in distill["qbsp"], distill["qbsp"]
    assert distill["budget"]["iterations"] == 1 and len(distill["qbsp"]["history"]) == 1
    assert distill["seconds"] > 0 and distill["over_viper_seconds"] > 0
    assert distill["aper_shortfall"] is not None and distill["viper"]["aper"]["mean"] < 0
    assert set(entry["highdim"]) == {"oblique"}
    rows = {tuple(r["path"]): r for r in data["figures"]}
    assert len(rows) == len(scale.FIGURES)
    assert rows["highdim", "oblique", "fit_over_rf"]["per_seed"] == [config["fit_over_rf"]]
    assert rows["highdim", "smooth", "fit_over_rf"]["per_seed"] == [None]  # not run
    assert rows["curve", "cost_ratio"]["per_seed"] == [curve["cost_ratio"]]

    md = (ctx.out / "scale.md").read_text()
    for title in scale.tables({**data, "figures": data["figures"]}):
        assert f"## {title}" in md
    assert (ctx.out / "scale_curve.png").read_bytes()[:4] == b"\x89PNG"

    readme = tmp_path / "README.md"
    readme.write_text(f"{publish.START}\n{publish.END}\n")
    assert publish.publish(ctx.out, readme, tmp_path / "gen") == ["scale"]
    text = readme.read_text()
    assert f"### {publish.TITLES['scale']}" in text
    assert "**Targets and ratios of the scale suite**" in text
    assert "Curved stream (features on a circle)" not in text  # not a headline section
    assert "![scale_curve.png](benchmarks/results/scale_curve.png)" in text
    assert (tmp_path / "gen" / "scale_curve.png").is_file()
