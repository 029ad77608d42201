"""Verification-guided distillation: distill(..., verify=...) and qbsp distill --verify."""

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("gymnasium")
pytest.importorskip("z3")

import sklearn_qbsp.rl
from sklearn_qbsp import DuelingQBSPRegressor
from sklearn_qbsp.cli import main, parser
from sklearn_qbsp.rl import distill, evaluate_policy, guided
from sklearn_qbsp.rl.distillation import default_student
from sklearn_qbsp.rl.guided import (
    STATUSES,
    GuidedResult,
    History,
    Iterate,
    VerifyGoal,
    added_capacity,
    as_verify_goal,
    guide,
)
from sklearn_qbsp.rl.oracle import load_oracle
from sklearn_qbsp.verify import PRESETS, TreePolicy

ENV = "CartPole-v1"


@pytest.fixture
def fits(monkeypatch):
    """Every partial_fit call of a dueling student, as (X, Q, sample_weight)."""
    calls = []
    original = DuelingQBSPRegressor.partial_fit

    def recording(self, X, y, sample_weight=None):
        calls.append((np.array(X), np.array(y), sample_weight))
        return original(self, X, y, sample_weight=sample_weight)

    monkeypatch.setattr(DuelingQBSPRegressor, "partial_fit", recording)
    return calls


def _held(model) -> int:
    """Points in the memory of both trees of a dueling student (the same in each)."""
    held = {sum(m.n_points for m in tree._learner.memories) + tree._learner.pending.n_points
            for tree in (model.value_, model.advantage_)}
    assert len(held) == 1
    return held.pop()


def test_counterexample_states_are_added_oracle_labelled_and_weighted(fits):
    # From [-0.15, 0.15]^4 some pole angles start past 0.1 rad, so every student has a
    # counterexample at step 1 and the guided phase runs all its rounds.
    oracle = load_oracle(ENV)
    goal = {"horizon": 5, "max_rounds": 2, "timeout": 30, "perturbations": 2,
            "options": {"init": 0.15}}
    model, history = distill(ENV, iterations=2, batch_size=300, test_size=200,
                             eval_episodes=2, n_envs=2, progress=False, seed=0, verify=goal)
    result = history.verification
    assert isinstance(history, History) and isinstance(result, GuidedResult)
    assert result.status == "budget" and result.reason == "2 rounds"
    assert [r["status"] for r in result.rounds] == ["counterexample"] * 3
    assert [h["acting"] for h in history] == ["oracle", "dagger", "guided", "guided"]
    # The screen checked the loop's other iterate, which has a counterexample too.
    start = result.chosen_iteration
    assert start == max(range(2), key=lambda i: (history[i]["mean_return"],
                                                 history[i]["agreement"], -i))
    assert [(x["iteration"], x["status"]) for x in result.screened] == [(1 - start,
                                                                         "counterexample")]
    # Two DAgger batches, then one fit per refit, each of exactly the states that round added.
    seen = (start + 1) * 300
    assert len(fits) == 4 and [len(f[0]) for f in fits[:2]] == [300, 300]
    for (S, Q, w), r, record in zip(fits[2:], result.rounds[:-1], history[2:], strict=True):
        assert len(S) == r["n_added"] > 0
        np.testing.assert_allclose(Q, oracle(S))
        # The replay starts at the counterexample (as the float32 observation the policy sees).
        np.testing.assert_allclose(S[0], np.float32(r["initial_state"]), rtol=0, atol=1e-7)
        # Together as heavy as one batch of 300 states (weight=1).
        assert w.sum() == pytest.approx(300.0)
        assert record["n_samples"] == seen + sum(x["n_added"]
                                                 for x in result.rounds[:r["round"] + 1])
    # Returned: the best return among the three iterates, each verified once; its memory
    # (the default student's aggregates) holds its batches and the rounds before it.
    chosen = result.chosen_round
    assert _held(model) == seen + sum(r["n_added"] for r in result.rounds[:chosen])
    returns = [r["mean_return"] for r in result.rounds]
    assert returns[chosen] == max(returns)
    independent = PRESETS[ENV].run(model, 5, "cartpole", 30, init=0.15)
    assert independent.status == "counterexample"


def test_guided_status_agrees_with_an_independent_check():
    """A student that always pushes right tips the pole within 10 steps; the guided phase
    refits it on the counterexamples, and what it returns is what a fresh check says."""
    oracle = load_oracle(ENV)
    rng = np.random.default_rng(4)
    X = rng.uniform(-0.1, 0.1, size=(300, 4))
    student = default_student(2, seed=0, n_samples=5000)
    student.partial_fit(X, np.column_stack((np.zeros(300), 1.0 + 0.1 * X[:, 0])))
    horizon = 10
    before = PRESETS[ENV].run(student, horizon, "cartpole", 30)
    assert before.status == "counterexample"

    def measure(model, rnd, n_added):
        return {"mean_return": evaluate_policy(ENV, model, n_episodes=2, seed=1)[0]}

    goal = as_verify_goal({"horizon": horizon, "max_rounds": 3, "timeout": 30}, ENV)
    model, result, records = guide(student, oracle, goal, batch_size=300,
                                   weight_by_gap=True, measure=measure, progress=False)
    assert result.status in STATUSES and len(records) == len(result.rounds) - 1
    # Refitted in place: the student now holds its 300 states and every round's.
    assert _held(student) == 300 + sum(r["n_added"] for r in result.rounds) > 300
    assert result.rounds[0]["status"] == "counterexample"
    after = PRESETS[ENV].run(model, horizon, "cartpole", 30)
    if result.status == "proved":
        assert after.status == "proved" and result.rounds[-1]["status"] == "proved"
        assert result.chosen_round == len(result.rounds) - 1
    else:
        assert after.status == result.rounds[result.chosen_round]["status"] != "proved"


def _pushes_right(seed: int):
    """A student that always pushes right: the pole tips past 0.1 rad within 10 steps."""
    X = np.random.default_rng(seed).uniform(-0.1, 0.1, size=(300, 4))
    student = default_student(2, seed=seed, n_samples=5000)
    return student.partial_fit(X, np.column_stack((np.zeros(300), 1.0 + 0.1 * X[:, 0])))


def _oracle_fitted(seed: int):
    """A student fitted on the oracle's Q-values around the upright state."""
    X = np.random.default_rng(seed).uniform(-0.2, 0.2, size=(2000, 4))
    student = default_student(2, seed=seed, n_samples=5000)
    return student.partial_fit(X, np.asarray(load_oracle(ENV)(X)))


def _no_return(model, rnd, n_added):
    return {"mean_return": 0.0}


def test_the_screen_returns_the_first_proved_iterate_without_refits(fits):
    horizon = 10
    best, worse = _pushes_right(0), _pushes_right(1)
    good, also_good = _oracle_fitted(2), _oracle_fitted(3)
    for model, status in ((best, "counterexample"), (worse, "counterexample"),
                          (good, "proved"), (also_good, "proved")):
        assert PRESETS[ENV].run(model, horizon, "cartpole", 30).status == status
    held = _held(best)
    fits.clear()
    goal = as_verify_goal({"horizon": horizon, "timeout": 30}, ENV)
    alternatives = [Iterate(worse, 30.0, 5), Iterate(good, 20.0, 2),
                    Iterate(also_good, 10.0, 0)]
    model, result, records = guide(best, load_oracle(ENV), goal, batch_size=300,
                                   weight_by_gap=True, measure=_no_return, iteration=7,
                                   alternatives=alternatives, progress=False)
    assert model is good and result.status == "proved"
    assert (result.chosen_round, result.chosen_iteration) == (0, 2)
    # Checked in the given order, up to the first proof; nothing refitted.
    assert [(x["iteration"], x["status"], x["mean_return"]) for x in result.screened] == [
        (5, "counterexample", 30.0), (2, "proved", 20.0)]
    assert [r["status"] for r in result.rounds] == ["counterexample"]
    assert fits == [] and records == [] and _held(best) == held


@pytest.fixture
def runs(monkeypatch):
    """The students the CartPole preset's verifier is called on (the sampler is the real
    one)."""
    called = []
    preset = PRESETS[ENV]

    def run(model, *args, **kwargs):
        called.append(model)
        return preset.run(model, *args, **kwargs)

    monkeypatch.setattr(guided, "_presets", lambda: {ENV: replace(preset, run=run)})
    return called


def test_sampled_violations_are_taught_before_the_verifier_is_called(fits, runs):
    """A student that pushes right breaks the property from every sampled start: round 0
    learns from the earliest starts without a verifier call, each oracle rollout as long as
    the sample horizon."""
    oracle = load_oracle(ENV)
    student = _pushes_right(0)
    fits.clear()
    goal = as_verify_goal({"horizon": 10, "max_rounds": 1, "timeout": 30, "samples": 200,
                           "sample_horizon": 20, "perturbations": 2}, ENV)
    _, result, records = guide(student, oracle, goal, batch_size=300, weight_by_gap=True,
                               measure=_no_return, progress=False)
    first = result.rounds[0]
    assert first["status"] == "sampled" and 1 <= first["violation_step"] <= 10
    assert np.all(np.abs(first["initial_state"]) <= 0.05)
    assert first["n_added"] == first["violation_step"] + 1 + 3 * (20 + 1)
    (S, Q, w), = fits
    assert len(S) == first["n_added"]
    np.testing.assert_allclose(S[0], np.float32(first["initial_state"]), rtol=0, atol=1e-7)
    np.testing.assert_allclose(Q, oracle(S))
    assert w.sum() == pytest.approx(300.0)
    # The verifier ran only in the rounds whose samples found nothing.
    assert len(runs) == sum(r["status"] != "sampled" for r in result.rounds)
    assert result.status in STATUSES and len(records) == 1


def test_the_screen_samples_each_iterate_before_verifying_it(fits, runs):
    best, worse, good = _pushes_right(0), _pushes_right(1), _oracle_fitted(2)
    fits.clear()
    goal = as_verify_goal({"horizon": 10, "timeout": 30, "samples": 200}, ENV)
    model, result, _ = guide(best, load_oracle(ENV), goal, batch_size=300, weight_by_gap=True,
                             measure=_no_return, alternatives=[Iterate(worse, 2.0, 1),
                                                               Iterate(good, 1.0, 0)],
                             progress=False)
    assert model is good and result.status == "proved" and fits == []
    assert [(x["iteration"], x["status"]) for x in result.screened] == [(1, "sampled"),
                                                                         (0, "proved")]
    assert runs == [good]  # the pushers were refuted by their samples alone


def test_a_sampling_goal_is_filled_in_and_sized():
    goal = as_verify_goal({"horizon": 30, "samples": 100}, ENV)
    assert goal.sample_horizon == 30
    plain = as_verify_goal({"horizon": 30}, ENV)
    long = as_verify_goal({"horizon": 30, "samples": 100, "sample_horizon": 500}, ENV)
    assert added_capacity(plain) == plain.max_rounds * (plain.perturbations + 2) * 31
    assert added_capacity(long) == long.max_rounds * (long.perturbations + 2) * 501
    with pytest.raises(ValueError, match="MountainCar-v0 has none"):
        as_verify_goal({"samples": 100}, "MountainCar-v0")


def test_without_the_screen_the_best_iterate_is_refitted(fits):
    best, good = _pushes_right(0), _oracle_fitted(2)
    fits.clear()
    goal = as_verify_goal({"horizon": 10, "timeout": 30, "max_rounds": 1, "screen": False},
                          ENV)
    model, result, records = guide(best, load_oracle(ENV), goal, batch_size=300,
                                   weight_by_gap=True, measure=_no_return, iteration=7,
                                   alternatives=[Iterate(good, 20.0, 2)], progress=False)
    assert model is not good and result.screened == [] and result.chosen_iteration == 7
    assert len(fits) == len(records) == 1 and len(result.rounds) == 2


@pytest.mark.parametrize(("verify", "error", "message"), [
    ("acrobot", ValueError, "no preset 'acrobot'"),
    ("mountaincar", ValueError, "another environment"),
    ({"horizon": 0}, ValueError, "VerifyGoal.horizon must be >= 1"),
    ({"timeout": float("nan")}, ValueError, "VerifyGoal.timeout must be a finite number"),
    ({"max_rounds": 1.5}, TypeError, "VerifyGoal.max_rounds must be an int"),
    ({"screen": 1}, TypeError, "VerifyGoal.screen must be a bool"),
    ({"dynamics": "mountaincar"}, ValueError, "dynamics of CartPole-v1 must be one of"),
    ({"horizn": 5}, TypeError, "unknown keys ['horizn']"),
    ({"samples": -1}, ValueError, "VerifyGoal.samples must be >= 0"),
    ({"samples": 10, "sample_horizon": 2.0}, TypeError, "VerifyGoal.sample_horizon must be"),
    ({"horizon": 10, "sample_horizon": 5}, ValueError, "sample_horizon must be >= the horizon"),
    ({"method": "smt"}, ValueError, "VerifyGoal.method of CartPole-v1 must be one of"),
    ({"method": 1}, TypeError, "VerifyGoal.method must be a str or None"),
    (3, TypeError, "verify must be a preset name, a dict, a VerifyGoal or True, got int"),
])
def test_bad_verify_values_are_named_before_any_play(verify, error, message):
    with pytest.raises(error, match=message.replace("[", r"\[").replace("]", r"\]")):
        distill(ENV, iterations=1, batch_size=10, progress=False, verify=verify)


def test_a_goal_is_filled_in_from_the_preset():
    assert as_verify_goal(True, ENV) == VerifyGoal(preset=ENV, horizon=10, dynamics="cartpole",
                                                   sample_horizon=10)
    assert as_verify_goal("cartpole", ENV).horizon == PRESETS[ENV].horizon
    goal = as_verify_goal(VerifyGoal(horizon=30, dynamics="linear"), ENV)
    assert (goal.preset, goal.horizon, goal.dynamics) == (ENV, 30, "linear")
    assert as_verify_goal({"method": "chained"}, ENV).method == "chained"
    with pytest.raises(ValueError, match="MountainCar-v0 has one proof method"):
        as_verify_goal({"method": "pieces"}, "MountainCar-v0")


def test_a_preset_names_a_method_it_does_not_have():
    """``Preset.run`` and ``VerifyGoal`` check the method by the same rule, ``check_method``;
    ``run`` names its own argument, before any proof starts."""
    cartpole, mountain_car = PRESETS[ENV], PRESETS["MountainCar-v0"]
    assert cartpole.check_method(None) == "pieces" and cartpole.check_method("chained")
    assert mountain_car.check_method(None) is None
    with pytest.raises(ValueError, match=r"^method of CartPole-v1 must be one of"):
        cartpole.run(None, 5, "cartpole", 1.0, "smt")
    with pytest.raises(ValueError, match="MountainCar-v0 has one proof method; method must"):
        mountain_car.run(None, 5, "mountaincar", 1.0, "pieces")


def test_the_goals_method_reaches_the_verifier(monkeypatch):
    """``VerifyGoal.method`` is the method bounded_safety runs, and a result of it."""
    import sklearn_qbsp.verify as verify

    seen = []
    real = verify.bounded_safety
    monkeypatch.setattr(verify, "bounded_safety",
                        lambda *a, **k: seen.append(k["method"]) or real(*a, **k))
    model = TreePolicy.linear_switch((0.0, 0.0, 1.0, 0.25))
    for method in ("pieces", "chained"):
        goal = as_verify_goal({"horizon": 12, "method": method}, ENV)
        result = guided._check(PRESETS[ENV], model, goal, 0)
        assert result.status == "proved" and result.proved_horizon == 12
    assert seen == ["pieces", "chained"]


def _fake_distill(status, seen):
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.1, 0.1, (200, 4))
    model = DuelingQBSPRegressor(2, 2, random_state=0).fit(X, np.column_stack((X[:, 2],
                                                                               -X[:, 2])))

    def fake(env_id, oracle, **kwargs):
        seen.update(kwargs)
        history = History([{"iteration": 0, "acting": "oracle", "n_samples": 1, "mae": 0.0,
                            "rmse": 0.0, "agreement": 1.0, "leaves": 4, "mean_return": 9.0,
                            "std_return": 0.0}])
        if kwargs["verify"] is None:
            return model, history
        history.verification = GuidedResult(
            status, ENV, "cartpole", kwargs["verify"].horizon,
            rounds=[{"round": 0, "status": "proved" if status == "proved" else
                     "counterexample", "proved_horizon": 3, "time": 0.1, "mean_return": 9.0,
                     "n_added": 0, "initial_state": [0.0] * 4}],
            counterexample=None if status == "proved" else np.zeros(4),
            reason="" if status == "proved" else "2 rounds", chosen_iteration=3)
        return model, history

    return fake


@pytest.mark.parametrize(("status", "exit_status"), [("proved", 0), ("budget", 1)])
def test_cli_verify_flags_reach_distill(status, exit_status, monkeypatch, tmp_path, capsys):
    seen: dict = {}
    monkeypatch.setattr(sklearn_qbsp.rl, "distill", _fake_distill(status, seen))
    argv = ["distill", ENV, "--verify", "--verify-horizon", "7", "--verify-rounds", "2",
            "--episodes", "1", "--out", str(tmp_path)]
    assert main(argv) == exit_status
    goal = seen["verify"]
    assert (goal.preset, goal.horizon, goal.max_rounds, goal.dynamics) == (ENV, 7, 2,
                                                                            "cartpole")
    assert (goal.samples, goal.sample_horizon) == (0, 7)
    assert main([*argv, "--verify-samples", "50", "--verify-sample-horizon", "40"]) == (
        exit_status)
    assert (seen["verify"].samples, seen["verify"].sample_horizon) == (50, 40)
    assert goal.method is None
    assert main([*argv, "--verify-method", "chained"]) == exit_status
    assert seen["verify"].method == "chained"
    out = capsys.readouterr().out
    assert ("proved on cartpole to horizon 7 after 0 refits on counterexamples (iterate 3 "
            "of the loop)" if status == "proved" else "last counterexample") in out
    # Without --verify, no goal reaches distill.
    seen.clear()
    assert main(argv[:2] + argv[7:]) == 0 and seen["verify"] is None


def test_cli_verify_options_are_checked_and_described(capsys):
    assert main(["distill", ENV, "--verify", "--verify-horizon", "0"]) == 2
    assert "--verify-horizon must be >= 1" in capsys.readouterr().err
    assert main(["distill", ENV, "--verify", "--verify-samples", "-1"]) == 2
    assert "--verify-samples must be >= 0" in capsys.readouterr().err
    text = parser()._subparsers._group_actions[0].choices["distill"].format_help()
    assert "--verify-rounds" in text and "counterexample" in text


@pytest.mark.parametrize(("step", "exit_status"), [(7, 1), (40, 3)])
def test_cli_reports_a_last_sampled_violation(step, exit_status, capsys):
    """A sampled violation within the horizon is a counterexample of the property (exit 1);
    past it, the property is only not proved (exit 3)."""
    from sklearn_qbsp.cli import _report_guided

    result = GuidedResult("budget", ENV, "cartpole", 10, reason="1 rounds",
                          rounds=[{"round": 0, "status": "sampled", "violation_step": step}],
                          counterexample=np.zeros(4))
    assert _report_guided(result) == exit_status
    assert f"last sampled violation: initial state [0. 0. 0. 0.], at step {step}" in (
        capsys.readouterr().out)
