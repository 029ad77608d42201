"""The qbsp command: distil a shipped DQN oracle into Q-BSP trees, then evaluate, read,
explain and verify the saved student.

Exit statuses: 0 success (for verify and distill --verify: proved), 1 verify found a
counterexample (distill --verify: its rounds ran out on one), 2 usage or input error (bad
option, unreadable or foreign model file, missing extra), 3 verify ran out of time (unknown),
70 internal error: a traceback follows, and it is a bug to report, not a
verdict on the model.
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap
import traceback
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from . import __version__

EXIT_OK = 0
EXIT_COUNTEREXAMPLE = 1
EXIT_USAGE = 2
EXIT_UNKNOWN = 3
#: EX_SOFTWARE of sysexits.h; distinct from every verdict, so a crash never reads as one.
EXIT_CRASH = 70

#: ``qbsp verify``'s status for each result of :func:`~sklearn_qbsp.verify.bounded_safety`.
_VERIFY_STATUS = {"proved": EXIT_OK, "counterexample": EXIT_COUNTEREXAMPLE,
                  "unknown": EXIT_UNKNOWN}

#: The extra that brings each optional package the commands import.
_EXTRAS = {"z3": "verify", "captum": "explain", "matplotlib": "explain", "gymnasium": "rl",
           "torch": "rl", "tqdm": "rl"}

_PICKLE_WARNING = ("loading a pickle can run any code the file names, so only pass it for "
                   "files from a source you trust")


class UsageError(Exception):
    """A problem with the command line or its input, reported in one line (status 2)."""


@contextmanager
def _user_input() -> Iterator[None]:
    """Report the ValueError of a call that validates the user's input as a usage error.

    Only around such calls: a ValueError anywhere else is a bug and gets a crash report.
    """
    try:
        yield
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


def _check_env(env_id: str):
    """The environment ``env_id``, or a usage error saying why it cannot be distilled."""
    from .rl.envs import make_env

    with _user_input():
        return make_env(env_id)


def _check_student(saved: dict, path: str) -> None:
    """A usage error unless the saved model takes the states and gives the Q-values of its
    environment (its feature and output counts)."""
    env = _check_env(saved["env_id"])
    n_states, n_actions = int(np.prod(env.observation_space.shape)), int(env.action_space.n)
    env.close()
    model = saved["model"]
    if (model.n_features_in_, model.n_outputs_) != (n_states, n_actions):
        raise UsageError(f"{path} holds a model of {model.n_features_in_} features and "
                         f"{model.n_outputs_} outputs; a {saved['env_id']} student has "
                         f"{n_states} and {n_actions}")


def _distill(args) -> int:
    _check_at_least(args, iterations=1, batch_size=1, eval_episodes=0, episodes=1, max_steps=1,
                    seed=0, n_envs=1, verify_horizon=1, verify_rounds=0, verify_samples=0,
                    verify_sample_horizon=1)
    if not (math.isfinite(args.verify_timeout) and args.verify_timeout > 0):
        raise UsageError(f"--verify-timeout must be a finite number > 0, got "
                         f"{args.verify_timeout}")
    from . import persist
    from .export import export_text
    from .rl import distill
    from .rl.envs import checked_q_values, env_names
    from .rl.evaluate import evaluate_policy
    from .rl.oracle import load_oracle

    source = args.oracle or args.env
    env = _check_env(args.env)
    with _user_input():
        oracle = load_oracle(source)
        # One state first, so that an oracle for another environment is a usage error
        # rather than a failure deep inside the first batch.
        checked_q_values(oracle(env.reset(seed=args.seed)[0][None, :]), 1,
                         int(env.action_space.n), f"oracle {source}", args.env)
    env.close()
    goal = None
    if args.verify:
        from .rl.guided import as_verify_goal

        with _user_input():
            goal = as_verify_goal({"horizon": args.verify_horizon,
                                   "max_rounds": args.verify_rounds,
                                   "timeout": args.verify_timeout,
                                   "samples": args.verify_samples,
                                   "sample_horizon": args.verify_sample_horizon,
                                   "method": args.verify_method}, args.env)
    model, history = distill(args.env, oracle, iterations=args.iterations,
                             batch_size=args.batch_size, eval_episodes=args.eval_episodes,
                             max_episode_steps=args.max_steps, seed=args.seed,
                             aggregate=args.aggregate, keep_best=args.keep_best, verify=goal,
                             **({} if args.n_envs is None else {"n_envs": args.n_envs}))
    print(f"\n{'iter':>4} {'acting':>7} {'samples':>8} {'MAE':>8} {'RMSE':>8} {'agree':>6} "
          f"{'leaves':>6} {'return':>14}")
    for h in history:
        print(f"{h['iteration']:>4} {h['acting']:>7} {h['n_samples']:>8} {h['mae']:8.3f} "
              f"{h['rmse']:8.3f} {h['agreement']:6.3f} {h['leaves']:>6} "
              f"{h['mean_return']:8.2f} ± {h['std_return']:<5.1f}")
    student = evaluate_policy(args.env, model, n_episodes=args.episodes, seed=args.seed + 7,
                              max_episode_steps=args.max_steps)
    teacher = evaluate_policy(args.env, oracle, n_episodes=args.episodes, seed=args.seed + 7,
                              max_episode_steps=args.max_steps)
    print(f"\nover {args.episodes} episodes: student {student[0]:.2f} ± {student[1]:.2f} "
          f"with {model.get_n_leaves()} leaves, oracle {teacher[0]:.2f} ± {teacher[1]:.2f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{args.env}.npz"
    features, actions = env_names(args.env, model.n_features_in_, model.n_outputs_)
    verification = history.verification
    persist.save(model, path, info={"env_id": args.env, "oracle": source,
                                    "feature_names": features, "action_names": actions,
                                    "history": list(history),
                                    **({} if verification is None
                                       else {"verification": verification.to_dict()})})
    rules = out / f"{args.env}.rules.txt"
    rules.write_text(export_text(model, feature_names=features, output_names=actions))
    print(f"saved {path} and {rules}")
    if verification is None:
        return EXIT_OK
    return _report_guided(verification)


def _report_guided(result) -> int:
    """Print how the guided phase ended; its exit status, as ``qbsp verify`` would give the
    saved student."""
    if result.status == "proved":
        # The loop stops at the first proof: its round is the number of refits it took.
        which = ("" if result.chosen_iteration is None
                 else f" (iterate {result.chosen_iteration} of the loop)")
        print(f"verification-guided: proved on {result.dynamics} to horizon {result.horizon} "
              f"after {result.chosen_round} refits on counterexamples{which}")
        return EXIT_OK
    print(f"verification-guided: budget ran out ({result.reason}); saved round "
          f"{result.chosen_round}'s iterate, the one with the best return")
    if result.counterexample is None:
        return EXIT_UNKNOWN
    state = np.array2string(result.counterexample, precision=6)
    last = result.rounds[-1]
    if last["status"] == "sampled":
        print(f"last sampled violation: initial state {state}, at step "
              f"{last['violation_step']}")
        # Past the horizon it breaks only the sampled rollouts' longer one, not the property.
        return EXIT_COUNTEREXAMPLE if last["violation_step"] <= result.horizon else EXIT_UNKNOWN
    print(f"last counterexample: initial state {state}")
    return EXIT_COUNTEREXAMPLE


def _load(path: str, trust_pickle: bool) -> dict:
    """What ``qbsp distill`` saved in ``path``: ``env_id``, ``model``, names and history.

    An ``.npz`` file is read by :func:`sklearn_qbsp.persist.load`, which runs no code; a
    joblib file (what ``qbsp distill`` wrote before) is unpickled only with ``trust_pickle``.
    """
    from . import persist

    file = Path(path)
    if not file.is_file():
        raise UsageError(f"no such model file: {path}")
    archive = zipfile.is_zipfile(file)
    if trust_pickle and not archive:
        import joblib

        try:
            saved = joblib.load(file)
        except Exception as exc:  # any unpickling failure means the same thing to the user
            raise UsageError(f"{path} is not a model saved by 'qbsp distill' "
                             f"({type(exc).__name__}: {exc})") from exc
        if not isinstance(saved, dict) or "model" not in saved:
            raise UsageError(f"{path} is not a model saved by 'qbsp distill'")
    else:
        try:
            model, info = persist.load(file, return_info=True)
        except ValueError as exc:
            hint = "" if archive else ("; if it is a joblib file of an older 'qbsp distill', "
                                       f"pass --trust-pickle to read it: {_PICKLE_WARNING}")
            raise UsageError(f"{exc}{hint}") from exc
        saved = {**info, "model": model}
    model = saved["model"]
    if type(model) not in persist.ESTIMATORS.values():
        raise UsageError(f"{path} holds a {type(model).__name__}, not one of "
                         f"{', '.join(persist.ESTIMATORS)}")
    if not isinstance(saved.get("env_id"), str):
        raise UsageError(f"{path} holds a {type(model).__name__} but no environment id; "
                         "save it with sklearn_qbsp.persist.save(model, path, "
                         "info={'env_id': ...})")
    return saved


def _names(saved: dict) -> tuple[list[str], list[str]]:
    """The feature and action names of a saved student: its own, or its environment's."""
    model = saved["model"]
    features, actions = saved.get("feature_names"), saved.get("action_names")
    if isinstance(features, list) and isinstance(actions, list) \
            and len(features) == model.n_features_in_ and len(actions) == model.n_outputs_:
        return [str(f) for f in features], [str(a) for a in actions]
    from .rl.envs import env_names

    return env_names(saved["env_id"], model.n_features_in_, model.n_outputs_)


def _evaluate(args) -> None:
    _check_at_least(args, episodes=1, max_steps=1, seed=0)
    from .rl.evaluate import evaluate_policy

    saved = _load(args.model, args.trust_pickle)
    _check_student(saved, args.model)
    mean, std = evaluate_policy(saved["env_id"], saved["model"], n_episodes=args.episodes,
                                seed=args.seed, max_episode_steps=args.max_steps)
    print(f"{saved['env_id']}: {mean:.2f} ± {std:.2f} over {args.episodes} episodes")


def _rules(args) -> None:
    from .export import export_text

    saved = _load(args.model, args.trust_pickle)
    features, actions = _names(saved)
    print(export_text(saved["model"], feature_names=features, output_names=actions), end="")


def _explain(args) -> None:
    _check_at_least(args, states=1, repeats=1, seed=0)
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .export import export_text
    from .plotting import plot_partition, plot_tree
    from .rl.influence import policy_influence
    from .rl.oracle import load_oracle
    from .rl.rollouts import RolloutStream

    saved = _load(args.model, args.trust_pickle)
    env_id, model = saved["env_id"], saved["model"]
    _check_student(saved, args.model)
    with _user_input():
        oracle = load_oracle(saved.get("oracle", env_id))
    features, actions = _names(saved)
    out = Path(args.out) if args.out else Path(args.model).parent
    out.mkdir(parents=True, exist_ok=True)
    stem = out / env_id

    rules = export_text(model, feature_names=features, output_names=actions)
    Path(f"{stem}.rules.txt").write_text(rules)
    states = RolloutStream(env_id, oracle, seed=args.seed).batch(args.states).S
    influence = policy_influence(model, oracle, states, feature_names=features,
                                 n_repeats=args.repeats, random_state=args.seed)
    text = (f"# Feature influence of {Path(args.model).name} ({env_id})\n\n"
            f"Measured on {args.states} transitions of the oracle playing (seed {args.seed}); "
            "rank (relative importance), 1 = most important.\n\n"
            + influence.to_markdown() + "\n## Rank agreement, tree against network\n\n"
            + influence.agreement_markdown())
    Path(f"{stem}.influence.md").write_text(text)
    Path(f"{stem}.influence.json").write_text(json.dumps(influence.to_dict(), indent=2))

    acting = 1 if hasattr(model, "advantage_") else 0
    ax = plot_tree(model, output=acting, feature_names=features, output_names=actions)
    ax.figure.savefig(f"{stem}.tree.png", dpi=120, bbox_inches="tight")
    top = np.argsort(-influence.relative["impurity"])[:2]
    pair = (int(min(top)), int(max(top)))
    figure = plot_partition(model, features=pair, oracle=oracle, feature_names=features,
                            action_names=actions)
    figure.savefig(f"{stem}.partition.png", dpi=120, bbox_inches="tight")
    plt.close("all")

    print(text)
    print(f"{model.get_n_leaves()} leaves; wrote {stem}.rules.txt, {stem}.influence.md, "
          f"{stem}.influence.json, {stem}.tree.png and {stem}.partition.png "
          f"(features {features[pair[0]]} and {features[pair[1]]}, the others at their means)")


def _check_verify_args(args) -> None:
    """The property's numbers, checked here so that a bad one is a usage error."""
    _check_at_least(args, horizon=1)
    for option, value, zero_ok in (("--bound", args.bound, False),
                                   ("--init", args.init, True),
                                   ("--timeout", args.timeout, False)):
        if not (math.isfinite(value) and (value >= 0 if zero_ok else value > 0)):
            raise UsageError(f"{option} must be a finite number {'>= 0' if zero_ok else '> 0'}"
                             f", got {value}")


def _verify(args) -> int:
    from .verify import PRESETS, find_invariant

    _check_verify_args(args)
    saved = _load(args.model, args.trust_pickle)
    env_id, model = saved["env_id"], saved["model"]
    preset = PRESETS.get(env_id)
    if preset is None:
        raise UsageError(f"no verification preset for {env_id!r} (only "
                         f"{', '.join(PRESETS)}); verify from Python with "
                         "sklearn_qbsp.verify.bounded_safety(policy, A, B, action_forces, ...)")
    if (model.n_features_in_, model.n_outputs_) != (preset.n_features, preset.n_actions):
        raise UsageError(f"{args.model} holds a model of {model.n_features_in_} features and "
                         f"{model.n_outputs_} outputs; a {env_id} student has "
                         f"{preset.n_features} and {preset.n_actions}")
    real, linear = preset.dynamics[0], "linear" in preset.dynamics
    if args.dynamics == "linear" and not linear:
        raise UsageError(f"{env_id} has no linearised model: its property is verified on the "
                         "real dynamics only")
    dynamics = real if args.dynamics == "real" else "linear"
    horizon = preset.horizon if args.horizon is None else args.horizon
    options = {"bound": args.bound, "init": args.init} if env_id == "CartPole-v1" else {}
    print(f"{env_id}, {model.get_n_leaves()} leaves: "
          f"{preset.describe(horizon, dynamics, **options)}")
    if args.method is not None and args.method not in preset.methods:
        raise UsageError(f"--method {args.method}: {env_id} is proved by its one method")
    result = preset.run(model, horizon, dynamics, args.timeout, args.method, **options)
    if env_id == "CartPole-v1":
        _report_safety(result)
    else:
        _report_reach(result)
    if args.invariant:
        if env_id != "CartPole-v1":
            raise UsageError("--invariant searches an invariant of CartPole's loop: use it "
                             "with a CartPole-v1 student")
        box = np.array([[-args.init, args.init]] * 4)
        if dynamics == "linear":
            from .verify import cartpole_linear

            A, B, forces = cartpole_linear()
            search = find_invariant(model, A, B, forces, box, 2, args.bound,
                                    timeout=args.timeout)
            print(f"inductive invariant: {'found' if search.found else 'not found'} "
                  f"({search.iterations} iterations, {search.time:.1f} s; "
                  f"{search.history[-1]})")
        else:
            from .verify import cartpole_invariant

            cells = cartpole_invariant(model, box, args.bound, timeout=args.timeout)
            verdict = {"invariant": "found: proved for every horizon",
                       "horizon": f"not found, proved to horizon {cells.proved_horizon}",
                       "counterexample": "not found: a rollout breaks the bound at step "
                                         f"{cells.violation_step}",
                       "unknown": "not found"}[cells.status]
            print(f"inductive invariant on the real step: {verdict} ({cells.n_cells} cells, "
                  f"{cells.time:.1f} s{'; ' + cells.reason if cells.reason else ''})")
    return _VERIFY_STATUS[result.status]


def _report_safety(result) -> None:
    times = ", ".join(f"{t}: {c:.2f}" for t, c in enumerate(result.cumulative_times, 1))
    print(f"{result.status} in {result.time:.2f} s (seconds to prove each horizon: {times})")
    if result.status == "counterexample":
        where = "in gymnasium" if result.dynamics == "cartpole" else "on the linear model"
        print(f"initial state {np.array2string(result.initial_state, precision=6)} breaks the "
              f"bound at step {result.violation_step} ({where}): pole angle "
              f"{np.array2string(result.trajectory[:, 2], precision=4)}")
    elif result.status == "unknown":
        print(f"proved up to horizon {result.proved_horizon}; {result.reason}")


def _report_reach(result) -> None:
    print(f"{result.status} in {result.time:.2f} s ({result.pieces} pieces)")
    if result.status == "proved":
        print(f"every initial state reaches the goal by step {result.reached_by}")
    elif result.status == "counterexample":
        print(f"initial state {np.array2string(result.initial_state, precision=8)} does not "
              f"reach the goal within {result.horizon} steps in gymnasium (final state "
              f"{np.array2string(result.trajectory[-1], precision=4)})")
    else:
        print(result.reason)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter,
                     argparse.RawDescriptionHelpFormatter):
    """Every option's default shown; descriptions (wrapped by :func:`_wrap`) and epilogs
    laid out as written, so that the exit status table keeps its lines."""


def _wrap(text: str) -> str:
    return textwrap.fill(text, 79)


_VERIFY_EPILOG = """\
exit status:
  0   proved: no initial state breaks the bound up to the horizon
  1   counterexample: an initial state that breaks it (printed) was found
  2   usage or input error: a bad option, an unreadable model file, no preset's student
  3   unknown: the time-out ran out before a proof or a counterexample
  70  internal error: the traceback printed is a bug to report, not a verdict
--invariant only adds a report; the status is that of the bounded proof."""

_DISTILL_EPILOG = """\
exit status:
  0   saved (with --verify: and proved to the horizon)
  1   --verify: the rounds ran out; the saved student has the counterexample printed
  2   usage or input error: a bad option, an unknown environment, a foreign oracle
  3   --verify: a check ran out of time (--verify-timeout) before a verdict
  70  internal error: the traceback printed is a bug to report, not a verdict"""

_TOP_EPILOG = """\
exit status: 0 success, 2 usage or input error, 70 internal error (a traceback follows);
verify and distill --verify have their own statuses (qbsp verify --help)."""


def _check_at_least(args, **least: int) -> None:
    """Integer options of at least the given values (None: not given), checked here so that a
    bad one is a one-line usage error before the command does anything."""
    for name, low in least.items():
        value = getattr(args, name)
        if value is not None and value < low:
            raise UsageError(f"--{name.replace('_', '-')} must be >= {low}, got {value}")


def _model_arguments(sub: argparse.ArgumentParser) -> None:
    """The MODEL file and the flag that allows reading a pickle, shared by the readers."""
    sub.add_argument("model", metavar="MODEL",
                     help="a model file written by 'qbsp distill' (.npz)")
    sub.add_argument("--trust-pickle", action="store_true",
                     help="also read a joblib/pickle file, as older versions of 'qbsp "
                     f"distill' wrote; {_PICKLE_WARNING}")


def parser() -> argparse.ArgumentParser:
    """The command-line interface of ``qbsp``.

    Returns
    -------
    parser : argparse.ArgumentParser
    """
    top = argparse.ArgumentParser(
        prog="qbsp", formatter_class=_HelpFormatter, epilog=_TOP_EPILOG,
        description=_wrap("Distil a DQN oracle into Q-BSP trees, then evaluate, read, "
                          "explain and verify the saved student."))
    top.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = top.add_subparsers(dest="command", required=True, metavar="COMMAND",
                             help="what to do; 'qbsp COMMAND --help' shows its options")

    def command(name: str, summary: str, run, **kwargs) -> argparse.ArgumentParser:
        description = _wrap(kwargs.pop("description", summary))
        p = sub.add_parser(name, help=summary, description=description,
                           formatter_class=_HelpFormatter, **kwargs)
        p.set_defaults(run=run)
        return p

    d = command("distill", "distil a DQN oracle into Q-BSP trees", _distill,
                epilog=_DISTILL_EPILOG,
                description="Distil a DQN oracle into Q-BSP trees by playing ENV; save the "
                "student to OUT/ENV.npz and its rules to OUT/ENV.rules.txt. With --verify, "
                "then prove the student's property (the preset of 'qbsp verify', on the "
                "real dynamics); if it is not proved, check the loop's other iterates, "
                "best return first, and keep the first proved one; if none is, on a "
                "counterexample replay it in gymnasium, label its states and the oracle's "
                "rollouts from its initial state with the oracle's Q-values, refit the "
                "student on them and verify again, until a proof at --verify-horizon or "
                "--verify-rounds refits.")
    d.add_argument("env", nargs="?", default="CartPole-v1", metavar="ENV",
                   help="gymnasium environment id")
    d.add_argument("--oracle", default=None,
                   help="oracle file (.pt); none: the shipped oracle of ENV")
    d.add_argument("--iterations", type=int, default=8, help="batches to collect and learn")
    d.add_argument("--batch-size", type=int, default=5000, help="steps per batch")
    d.add_argument("--eval-episodes", type=int, default=20,
                   help="episodes per iteration to pick the best iterate")
    d.add_argument("--episodes", type=int, default=100, help="episodes of the final table")
    d.add_argument("--max-steps", type=int, default=None,
                   help="episode cap; none: the environment's own")
    d.add_argument("--seed", type=int, default=0, help="seeds the rollouts and the student")
    d.add_argument("--n-envs", type=int, default=None,
                   help="environments the rollouts play at once; none: "
                   "the library's default")
    d.add_argument("--aggregate", action=argparse.BooleanOptionalAction, default=True,
                   help="keep every transition in the student's memory (DAgger's "
                   "aggregation); --no-aggregate bounds it as a stream does")
    d.add_argument("--keep-best", action=argparse.BooleanOptionalAction, default=True,
                   help="save the iterate with the best return; --no-keep-best saves the last")
    d.add_argument("--out", default="qbsp-output", help="directory of the saved files")
    d.add_argument("--verify", action="store_true",
                   help="verification-guided distillation (needs the verify extra)")
    d.add_argument("--verify-horizon", type=int, default=None, metavar="H",
                   help="with --verify: steps to prove (>= 1); none: the preset's")
    d.add_argument("--verify-rounds", type=int, default=5, metavar="R",
                   help="with --verify: refits on counterexamples at most (>= 0)")
    d.add_argument("--verify-timeout", type=float, default=60.0, metavar="SECONDS",
                   help="with --verify: seconds for each check (> 0)")
    d.add_argument("--verify-samples", type=int, default=0, metavar="N",
                   help="with --verify: before each check, roll the student out from N "
                   "sampled initial states in the real environment and learn from those "
                   "that break the property (CartPole; 0: no sampling)")
    d.add_argument("--verify-sample-horizon", type=int, default=None, metavar="H",
                   help="with --verify-samples: steps of each rollout (>= the horizon); "
                   "none: the horizon")
    d.add_argument("--verify-method", choices=("pieces", "chained"), default=None,
                   metavar="METHOD",
                   help="with --verify: CartPole's proof method, pieces (the default) or "
                   "chained (reaches further on the real step)")

    e = command("evaluate", "play a saved student", _evaluate)
    _model_arguments(e)
    e.add_argument("--episodes", type=int, default=100, help="episodes to play")
    e.add_argument("--max-steps", type=int, default=None,
                   help="episode cap; none: the environment's own")
    e.add_argument("--seed", type=int, default=0, help="episode i starts from seed + i")

    r = command("rules", "print a saved student's rules", _rules)
    _model_arguments(r)

    x = command("explain", "rules, feature influence and pictures of a saved student",
                _explain)
    _model_arguments(x)
    x.add_argument("--out", default=None, help="directory of the files; none: MODEL's")
    x.add_argument("--states", type=int, default=5000,
                   help="oracle transitions the influence is measured on")
    x.add_argument("--repeats", type=int, default=10, help="permutations per feature")
    x.add_argument("--seed", type=int, default=1,
                   help="seeds the transitions and permutations")

    v = command("verify", "prove a saved student's property, or find a counterexample",
                _verify, epilog=_VERIFY_EPILOG,
                description="Check the property of the student's environment "
                "(sklearn_qbsp.verify.PRESETS). CartPole-v1: |pole_angle| <= BOUND at every "
                "step up to HORIZON from every initial state in [-INIT, INIT]^4, on "
                "gymnasium's real CartPole step (or, with --dynamics linear, on the step "
                "linearised about the upright equilibrium), by splitting the initial box "
                "into pieces that share an action sequence (bounded_safety). "
                "MountainCar-v0: the goal within HORIZON steps from every reset state "
                "(position in [-0.6, -0.4], velocity 0) on gymnasium's real MountainCar "
                "step (mountain_car_reach). Counterexamples on the real dynamics replay in "
                "gymnasium.")
    _model_arguments(v)
    v.add_argument("--horizon", type=int, default=None,
                   help="steps (>= 1); none: the preset's (CartPole 10, MountainCar 200)")
    v.add_argument("--dynamics", choices=("real", "linear"), default="real", metavar="DYN",
                   help="real: the environment's own step; linear: CartPole's linearised "
                   "one")
    v.add_argument("--bound", type=float, default=0.1,
                   help="CartPole: pole angle bound in rad (> 0)")
    v.add_argument("--init", type=float, default=0.05,
                   help="CartPole: half-width of the initial box (>= 0)")
    v.add_argument("--timeout", type=float, default=600.0,
                   help="seconds for the proof (> 0); then the result is unknown")
    v.add_argument("--method", choices=("pieces", "chained"), default=None, metavar="METHOD",
                   help="CartPole: pieces (the default) splits the initial box into pieces "
                   "that share an action sequence; chained restarts that search every 10 "
                   "steps from certified hulls of its pieces, and reaches further")
    v.add_argument("--invariant", action="store_true",
                   help="CartPole: also search an inductive invariant (a proof for every "
                   "horizon): of grid cells on the real step (cartpole_invariant), of "
                   "template polytopes with --dynamics linear (find_invariant)")
    return top


def _missing_extra(exc: ModuleNotFoundError) -> str | None:
    """The extra that brings the module ``exc`` reports missing, if it is one of theirs."""
    return _EXTRAS.get((exc.name or "").split(".")[0])


def main(argv: list[str] | None = None) -> int:
    """Run ``qbsp`` with ``argv`` (default: the command line).

    Parameters
    ----------
    argv : list of str or None, default=None
        The arguments after ``qbsp``.

    Returns
    -------
    status : int
        The exit status: 0, 1 or 3 as the command's result, 2 for a usage or input error
        (one line on stderr), 70 for an internal error (a traceback on stderr).
    """
    args = parser().parse_args(argv)
    try:
        return args.run(args) or EXIT_OK
    except UsageError as exc:
        print(f"qbsp: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ModuleNotFoundError as exc:
        extra = _missing_extra(exc)
        if extra is None:
            return _crash()
        print(f"qbsp: error: {exc.name} is missing; install the {extra} extra: "
              f"pip install 'sklearn-qbsp[{extra}]'", file=sys.stderr)
        return EXIT_USAGE
    except Exception:
        return _crash()


def _crash() -> int:
    traceback.print_exc()
    print(f"qbsp: internal error (exit status {EXIT_CRASH}): the traceback above is a bug or "
          "an unexpected condition, not a verdict on the model; please report it",
          file=sys.stderr)
    return EXIT_CRASH


if __name__ == "__main__":
    sys.exit(main())
