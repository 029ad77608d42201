"""Fast tests of the benchmark plumbing: ``benchmarks._common``, ``benchmarks.run`` and
``benchmarks.publish`` (no suite is actually run)."""

from __future__ import annotations

import dataclasses
import json
import sys
import types

import numpy as np
import pytest

from benchmarks import _common, publish, run
from benchmarks._common import Context, markdown_table, mean_std


@pytest.fixture
def ctx(tmp_path):
    return Context.make(quick=True, out=tmp_path / "results")


def test_context_defaults(tmp_path):
    assert Context.make().seeds == (0, 1, 2)
    assert Context.make(quick=True).seeds == (0,)
    assert Context.make(seeds=[4, 5], out=tmp_path).seeds == (4, 5)
    assert Context.make().out == _common.DEFAULT_OUT
    assert Context.make(quick=True).out == _common.QUICK_OUT != _common.DEFAULT_OUT
    assert Context.make(quick=True, out=tmp_path).out == tmp_path


def test_save_writes_json_md_png_with_stamp(ctx):
    fig, ax = _common.new_figure()
    ax.plot([0, 1], [1, 0])
    data = {"a": np.float32(1.5), "b": np.arange(3), "c": (1, 2), "nan": float("nan"),
            "flag": np.bool_(True)}
    table = markdown_table(["x", "y"], [[1, 2.5]])
    paths = ctx.save("demo", data, {"Title one": table}, {"plot": fig})

    payload = json.loads((ctx.out / "demo.json").read_text())
    assert payload["data"] == {"a": 1.5, "b": [0, 1, 2], "c": [1, 2], "nan": None,
                               "flag": True}
    st = payload["stamp"]
    for key in ("sklearn_qbsp", "git", "python", "versions", "cpu_model", "cpu_count",
                "platform", "seeds", "quick", "date_utc", "run_seconds"):
        assert key in st
    assert st["seeds"] == [0] and st["quick"] is True
    assert st["versions"]["numpy"] == np.__version__

    md = (ctx.out / "demo.md").read_text()
    assert "## Title one" in md and "| x | y |" in md and "seeds 0" in md
    assert (ctx.out / "demo_plot.png").read_bytes()[:4] == b"\x89PNG"
    assert set(paths) == {"json", "md", "png:plot"}


def test_mean_std():
    assert mean_std([0.076, 0.079, 0.073]) == "0.076 ± 0.003"
    assert mean_std([2.0]) == "2.000"
    assert mean_std([1.0, None, float("nan")], ".1f") == "1.0"
    assert mean_std([]) == "n/a"
    assert mean_std([1000, 3000], ",.0f") == "2,000 ± 1,414"


def test_markdown_table():
    table = markdown_table(["Model", "R^2", "n"],
                           [["a|b", "0.5 ± 0.1", 1234], ["c", None, 2.5]])
    lines = table.splitlines()
    assert lines[0] == "| Model | R^2 | n |"
    assert lines[1] == "|---|---:|---:|"
    assert lines[2] == "| a\\|b | 0.5 ± 0.1 | 1,234 |"
    assert lines[3] == "| c |  | 2.5 |"
    assert table.endswith("\n")


def _fake_suite(monkeypatch, name, body):
    module = types.ModuleType(f"benchmarks.suites.{name}")
    module.run = body
    monkeypatch.setitem(sys.modules, module.__name__, module)


def test_run_reports_missing_and_failing_suites(monkeypatch, tmp_path, capsys):
    ran = []

    def ok(ctx):
        ran.append(ctx)
        ctx.save("fake_ok", {"x": 1}, {"T": markdown_table(["a"], [[1]])})

    def fail(ctx):
        raise RuntimeError("boom")

    _fake_suite(monkeypatch, "fake_ok", ok)
    _fake_suite(monkeypatch, "fake_fail", fail)
    monkeypatch.setattr(run, "SUITES", ("fake_fail", "fake_missing", "fake_ok"))
    out = tmp_path / "res"
    code = run.main(["--suite", "all", "--quick", "--out", str(out)])

    assert code == 1
    assert len(ran) == 1 and ran[0].quick and ran[0].out == out
    summary = json.loads((out / "run.json").read_text())["data"]
    suites = summary["suites"]
    assert list(suites) == ["fake_fail", "fake_missing", "fake_ok"]
    assert suites["fake_fail"]["status"] == "failed"
    assert "RuntimeError: boom" in suites["fake_fail"]["error"]
    assert any("boom" in line for line in suites["fake_fail"]["traceback"])
    assert suites["fake_missing"]["status"] == "missing"
    assert suites["fake_ok"]["status"] == "ok"
    assert summary["total_seconds"] >= 0
    assert (out / "fake_ok.json").is_file()
    md = (out / "run.md").read_text()
    assert "fake_fail failed" in md and "| fake_missing | missing |" in md
    assert "FAILED" in capsys.readouterr().err


def test_a_run_stopped_part_way_records_the_suites_it_finished(monkeypatch, tmp_path):
    def stopped(ctx):
        raise KeyboardInterrupt  # what stopping the run does to the suite in progress

    _fake_suite(monkeypatch, "fake_ok", lambda ctx: None)
    _fake_suite(monkeypatch, "fake_stopped", stopped)
    monkeypatch.setattr(run, "SUITES", ("fake_ok", "fake_stopped"))
    with pytest.raises(KeyboardInterrupt):
        run.main(["--suite", "fake_ok", "fake_stopped", "--out", str(tmp_path)])
    suites = json.loads((tmp_path / "run.json").read_text())["data"]["suites"]
    assert list(suites) == ["fake_ok"] and suites["fake_ok"]["status"] == "ok"
    assert "| fake_ok | ok |" in (tmp_path / "run.md").read_text()


def test_run_single_ok_suite_exits_zero(monkeypatch, tmp_path):
    _fake_suite(monkeypatch, "fake_ok", lambda ctx: None)
    monkeypatch.setattr(run, "SUITES", ("fake_ok",))
    assert run.main(["--suite", "fake_ok", "--out", str(tmp_path), "--seeds", "3"]) == 0
    assert json.loads((tmp_path / "run.json").read_text())["stamp"]["seeds"] == [3]


def test_quick_runs_never_write_the_published_results(monkeypatch, tmp_path):
    published, quick, explicit = tmp_path / "results", tmp_path / "quick", tmp_path / "mine"
    monkeypatch.setattr(_common, "DEFAULT_OUT", published)
    monkeypatch.setattr(run, "DEFAULT_OUT", published)
    monkeypatch.setattr(_common, "QUICK_OUT", quick)
    _fake_suite(monkeypatch, "fake_ok", lambda ctx: ctx.save("fake_ok", {}, {}))
    monkeypatch.setattr(run, "SUITES", ("fake_ok",))

    assert run.main(["--suite", "all", "--quick"]) == 0
    assert (quick / "fake_ok.json").is_file() and (quick / "run.json").is_file()
    assert not published.exists()
    assert run.main(["--suite", "all", "--quick", "--out", str(explicit)]) == 0
    assert (explicit / "fake_ok.json").is_file() and not published.exists()
    assert run.main(["--suite", "fake_ok"]) == 0  # a full run writes the published directory
    assert not json.loads((published / "fake_ok.json").read_text())["stamp"]["quick"]


def test_import_error_inside_a_suite_is_a_failure(monkeypatch, tmp_path):
    def boom(ctx):
        import benchmarks_no_such_dependency  # noqa: F401

    _fake_suite(monkeypatch, "fake_dep", boom)
    entry = run.run_suite("fake_dep", Context.make(quick=True, out=tmp_path))
    assert entry["status"] == "failed"
    assert "benchmarks_no_such_dependency" in entry["error"]


def test_publish_replaces_readme_block_and_writes_docs(ctx, tmp_path):
    table = markdown_table(["Model", "R^2"], [["QBSP `fit`", "0.9 ± 0.1"]])
    ctx.save("regression", {"x": 1}, {"Held-out R^2": table + "\nA note with n_leaves_.\n",
                                      "Other": table})
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{publish.START}\nold\n{publish.END}\nrest\n")
    docs = tmp_path / "gen"
    assert publish.publish(ctx.out, readme, docs) == ["regression"]

    text = readme.read_text()
    assert "old" not in text and text.startswith("intro\n") and text.endswith("rest\n")
    assert "### General regression" in text and "| QBSP `fit` | 0.9 ± 0.1 |" in text
    assert "Other" not in text  # only the headline section goes to the README
    source = ("Tables from `benchmarks/results/regression.md`, stamp from "
              "`benchmarks/results/regression.json`: ")
    assert source in text
    inc = (docs / "benchmarks.inc").read_text()
    assert source.replace("`", "``") in inc
    assert ".. csv-table:: Held-out R^2" in inc and ".. csv-table:: Other" in inc
    assert '"QBSP ``fit``","0.9 ± 0.1"' in inc
    assert "n_leaves\\_" in inc


def test_published_total_sums_each_suites_latest_run(ctx, tmp_path):
    run.write_summary(ctx, {"fake_a": {"status": "ok", "seconds": 100.0}}, 100.0,
                      ["--suite", "fake_a"])
    run.write_summary(ctx, {"fake_b": {"status": "ok", "seconds": 20.0}}, 20.0,
                      ["--suite", "fake_b"])
    summary = json.loads((ctx.out / "run.json").read_text())["data"]
    assert summary["total_seconds"] == 20.0  # the last invocation only
    readme = tmp_path / "README.md"
    readme.write_text(f"{publish.START}\n{publish.END}\n")
    publish.publish(ctx.out, readme, tmp_path / "gen")

    text = readme.read_text()
    assert "| sum of the latest runs |  | 120 |" in text
    for name in ("fake_a", "fake_b"):
        entry = summary["suites"][name]
        assert f"| {name} | ok |" in text and entry["finished"] in text
        assert entry["command"] == f"python -m benchmarks.run --suite {name}"
    assert text.count("sum of the latest runs") == 1
    assert "| sum of the latest runs |  | 120 |" in (ctx.out / "run.md").read_text()


def test_publish_says_whether_results_are_stale(ctx, tmp_path, capsys):
    ctx.save("regression", {}, {"Held-out R^2": markdown_table(["a"], [[1]])})
    ctx.save("verify", {}, {"Verification time": markdown_table(["a"], [[1]])})
    path = ctx.out / "verify.json"
    payload = json.loads(path.read_text())
    payload["stamp"]["sklearn_qbsp_source_sha256"] = "0" * 64  # measured on another source
    path.write_text(json.dumps(payload))
    readme = tmp_path / "README.md"
    readme.write_text(f"{publish.START}\n{publish.END}\n")
    publish.publish(ctx.out, readme, tmp_path / "gen")

    regression, verify = readme.read_text().split("### Formal verification")
    fresh = "Measured on the current package source (checked when published): "
    assert fresh + "yes." in regression
    assert fresh + "**no: the package changed since, these results may be stale**." in verify
    err = capsys.readouterr().err
    assert "regression: measured on the current package source: yes" in err
    assert "verify: measured on the current package source: no" in err


def test_cartpole_proof_is_stamped_and_published(tmp_path):
    for extra in ("z3", "torch", "gymnasium"):
        pytest.importorskip(extra)
    from benchmarks import cartpole_proof

    ctx = Context.make(seeds=(cartpole_proof.SEED,), out=tmp_path / "results")
    rows = [("distilled student", "44 leaves", "1 s"), ("  pieces alive per step", "3, 3", "")]
    cartpole_proof.save(ctx, rows)
    payload = json.loads((ctx.out / "cartpole_proof.json").read_text())
    assert payload["stamp"]["seeds"] == [0] and payload["stamp"]["versions"]["z3"]
    assert payload["data"]["checks"][1] == {"check": "pieces alive per step",
                                            "result": "3, 3", "figures": ""}
    readme = tmp_path / "README.md"
    readme.write_text(f"{publish.START}\n{publish.END}\n")
    assert publish.publish(ctx.out, readme, tmp_path / "gen") == ["cartpole_proof"]
    text = readme.read_text()
    assert "Tables from `benchmarks/results/cartpole_proof.md`" in text
    assert "| pieces alive per step | 3, 3 |  |" in text and cartpole_proof.NOTES[:40] in text


def test_publish_without_results_keeps_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"{publish.START}\n{publish.END}\n")
    assert publish.publish(tmp_path / "none", readme, tmp_path / "gen") == []
    text = readme.read_text()
    assert publish.START in text and publish.END in text and "No benchmark results" in text


def test_stream_suite_is_run_and_published():
    assert "stream" in run.SUITES and "stream" in publish.ORDER


def test_stream_ratios_and_call_stats():
    from benchmarks.suites import stream

    assert stream.ratio(3.0, 2.0) == 1.5
    assert stream.ratio(None, 2.0) is None and stream.ratio(1.0, 0.0) is None
    # first two mean 1.5, last two mean 3.5
    assert stream.window_ratio([1.0, 2.0, 9.0, 3.0, 4.0], 2) == pytest.approx(3.5 / 1.5)
    assert stream.window_ratio([1.0, 2.0, 3.0], 2) is None  # the windows would overlap
    stats = stream.call_stats([0.1, 0.3, 0.1, 0.5])
    assert stats["n_calls"] == 4 and stats["total_s"] == pytest.approx(1.0)
    assert stats["rows_per_s"] == pytest.approx(4.0)
    assert stats["median_call_s"] == pytest.approx(0.2) and stats["slowest_call_s"] == 0.5


def _stream_seed(seed, mae_last, cost_ratio, speedup, pickle_ratio):
    """A per-seed result of the stream suite with the given figures (2 quality batches)."""
    calls = {"n_calls": 10, "total_s": 1.0, "rows_per_s": 10.0, "median_call_s": 0.1,
             "slowest_call_s": 0.2}
    run_ = {"n_samples": 0, "peak_growth_bytes": 2**20, "pickle_bytes": 1000, "n_leaves": 32}
    return {"seed": seed,
            "quality": {"mae_curve": [0.2, mae_last], "leaves_curve": [32, 32], "fit_mae": 0.2,
                        "fit_n_leaves": 32, "river_mae": 0.25,
                        "last_over_first": mae_last / 0.2, "last_over_fit": mae_last / 0.2,
                        "last_over_river": mae_last / 0.25},
            "cost": {"batch_seconds": [1.0] * 4, "first_window_mean_s": 1.0,
                     "last_window_mean_s": cost_ratio, "last_over_first": cost_ratio,
                     "n_leaves": 32},
            "one_row": {"qbsp": calls, "sgd": calls, "qbsp_over_sgd": speedup},
            "memory": {"short": run_, "long": run_, "pickle_ratio": pickle_ratio,
                       "peak_growth_ratio": 1.0}}


def test_stream_targets_met_only_when_every_seed_meets_them():
    from benchmarks.suites import stream

    sizes = dataclasses.replace(stream.QUICK, quality_batches=2, cost_batches=4,
                                cost_window=2)
    per_seed = [_stream_seed(0, 0.2, 1.2, 2.0, 1.0), _stream_seed(1, 0.21, 1.4, 0.5, 1.0)]
    rows = {(r["section"], r["key"]): r for r in stream.target_rows(per_seed, sizes)}
    assert len(rows) == len(stream.TARGETS)
    assert rows["quality", "last_over_first"]["per_seed"] == [1.0, pytest.approx(1.05)]
    assert not rows["quality", "last_over_first"]["met"]  # seed 1 got worse
    assert rows["cost", "last_over_first"]["mean"] == pytest.approx(1.3)
    assert not rows["cost", "last_over_first"]["met"]  # mean on target, seed 1 above it
    assert not rows["one_row", "qbsp_over_sgd"]["met"]  # an at-least target
    assert rows["memory", "pickle_ratio"]["met"]
    assert rows["one_row", "qbsp_over_sgd"]["target"] == ">= 1"
    assert "last 2 / the first 2" in rows["cost", "last_over_first"]["figure"]

    data = {"sizes": dataclasses.asdict(sizes), "per_seed": per_seed,
            "targets": stream.target_rows(per_seed, sizes)}
    tables = stream.tables(data)
    assert next(iter(tables)) == publish.HEADLINES["stream"][0]
    assert "| Held-out MAE, last batch / first batch | 1.025 ± 0.03536 | <= 1 | no |" in (
        tables["Targets of the online learner"])


def test_gameplay_iterate_table_measures_the_last_iterate_against_the_best():
    from benchmarks.suites.gameplay import QBSP_DISTILL, iterate_table

    def env(returns):
        return {"seeds": [0], "models": {QBSP_DISTILL: {"extra": [
            {"history": [{"mean_return": r} for r in returns]}]}}}

    table = iterate_table({"CartPole-v1": env([400.0, 500.0, 490.0]),
                           "MountainCar-v0": env([-120.0, -110.0, -121.0])})
    cartpole, mountaincar = (line for line in table.splitlines() if "-v" in line)
    assert "| 500.00 | 490.00 | 2.0% |" in cartpole
    # Negative returns: 11 below a best of -110 is 10% of its magnitude.
    assert "| -110.00 | -121.00 | 10.0% |" in mountaincar


@pytest.mark.parametrize("n_actions", [2, 3])
def test_gameplay_sweep_varies_the_default_students_leaves_only(n_actions):
    """A Q-BSP sweep point is distill's own default student with other tree sizes: the same
    memory (every transition of the run), refresh and regrowth, not the stream defaults."""
    from benchmarks.suites.gameplay import FULL, sweep_student
    from sklearn_qbsp.rl.distillation import default_student

    student = sweep_student(n_actions, 3, FULL, 8, 40).get_params()
    default = default_student(n_actions, 3, FULL["iterations"] * FULL["batch"]).get_params()
    assert (student.pop("value_leaves"), student.pop("advantage_leaves")) == (8, 40)
    assert (default.pop("value_leaves"), default.pop("advantage_leaves")) != (8, 40)
    assert student == default
    assert student["reservoir_size"] == FULL["iterations"] * FULL["batch"]


@pytest.mark.parametrize("env_id", ["CartPole-v1", "LunarLander-v3"])
def test_gameplay_viper_sweep_runs_each_environments_own_budgets(env_id, monkeypatch):
    """The VIPER sweep fits one tree per budget of the environment's own list (LunarLander's
    goes on to 2048 leaves), and the notes name the budgets of every environment."""
    from benchmarks.suites import gameplay

    class Tree:
        def __init__(self, budget):
            self.budget = budget

        def get_n_leaves(self):
            return self.budget

    asked = []
    monkeypatch.setattr(gameplay, "viper",
                        lambda env, max_leaf_nodes, **kw: asked.append(max_leaf_nodes)
                        or Tree(max_leaf_nodes))
    monkeypatch.setattr(gameplay, "play", lambda *a: {"mean": 0.0})
    size = {**gameplay.FULL, "qbsp_sweep": {}}
    out = gameplay.sweep(env_id, 0, size, None, 2, distill=None)
    assert asked == list(gameplay.FULL["viper_sweep"][env_id])
    assert [p["leaves"] for p in out["VIPER"]] == asked
    assert (2048 in asked) == (env_id == "LunarLander-v3")

    class Ctx:
        quick = False

    text = gameplay.notes(gameplay.FULL, {}, Ctx(), {})
    assert "8, 32, 128, 512, 2048 leaves on LunarLander-v3" in text
    assert "8, 32, 128, 512 leaves on CartPole-v1" in text


def test_single_env_rollout_labels_every_state_with_the_oracle():
    pytest.importorskip("gymnasium")
    from benchmarks.suites.gameplay import single_env_rollout
    from sklearn_qbsp.rl import load_oracle

    oracle = load_oracle("CartPole-v1")
    Q = single_env_rollout("CartPole-v1", oracle, 300, seed=0)
    assert Q.shape == (300, 2)
    # Replaying the recorded greedy actions from the same seed reaches the same states.
    from sklearn_qbsp.rl.envs import make_env

    env = make_env("CartPole-v1")
    state, _ = env.reset(seed=0)
    np.testing.assert_allclose(Q[0], oracle(state[None, :])[0])
    state, *_ = env.step(int(Q[0].argmax()))
    np.testing.assert_allclose(Q[1], oracle(state[None, :])[0])


def test_verify_suite_real_rollouts_count_the_states_that_break_the_bound():
    pytest.importorskip("gymnasium")
    from benchmarks.suites.verify import real_rollouts
    from sklearn_qbsp import QBSPRegressor
    from sklearn_qbsp.verify import as_policy

    X = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 4))
    # Always push right: the pole falls back past 0.1 rad within a few dozen steps.
    pushing = as_policy(QBSPRegressor(max_leaf_nodes=2, random_state=0).fit(
        X, np.c_[np.zeros(200), np.ones(200)]))
    short = real_rollouts(pushing, 2, 2000, seed=0)
    long = real_rollouts(pushing, 40, 2000, seed=0)
    assert short["violations"] == 0 and short["max_abs_angle"] <= 0.1
    assert long["violations"] == 2000 and long["n_samples"] == 2000


def test_zoo_member_is_trained_once_cached_and_labelled(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from benchmarks import zoo
    from sklearn_qbsp.rl import dqn, load_oracle

    monkeypatch.setattr(zoo, "ZOO_DIR", tmp_path)
    short = {**dqn.DEFAULTS["CartPole-v1"], "total_steps": 600, "learning_starts": 100}
    monkeypatch.setitem(dqn.DEFAULTS, "CartPole-v1", short)
    monkeypatch.setattr(zoo, "N_EPISODES", 3)
    info = zoo.train_member("CartPole-v1", (8, 8), 101)
    path = zoo.member_path("CartPole-v1", (8, 8), 101)
    assert path.is_file() and info["role"] == "held out" and info["hidden"] == [8, 8]
    assert load_oracle(path)(np.zeros((2, 4))).shape == (2, 2)
    # Cached: a second call reads the file instead of training again.
    monkeypatch.setattr(dqn, "train_dqn", None)
    assert zoo.train_member("CartPole-v1", (8, 8), 101)["eval_mean"] == info["eval_mean"]
