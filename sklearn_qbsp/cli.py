"""The ``qbsp`` command: distil a shipped oracle, then evaluate, read, explain and verify the
saved student."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _distill(args) -> None:
    import joblib

    from .export import export_text
    from .rl.distill import distill
    from .rl.envs import env_names
    from .rl.evaluate import evaluate_policy
    from .rl.oracle import load_oracle

    oracle = load_oracle(args.oracle or args.env)
    model, history = distill(args.env, oracle, iterations=args.iterations,
                             batch_size=args.batch_size, eval_episodes=args.eval_episodes,
                             max_episode_steps=args.max_steps, seed=args.seed)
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
    path = out / f"{args.env}.joblib"
    joblib.dump({"env_id": args.env, "oracle": args.oracle or args.env, "model": model,
                 "history": history}, path)
    features, actions = env_names(args.env, model.n_features_in_, model.n_outputs_)
    rules = out / f"{args.env}.rules.txt"
    rules.write_text(export_text(model, feature_names=features, output_names=actions))
    print(f"saved {path} and {rules}")


def _load(path: str) -> dict:
    import joblib

    if not Path(path).is_file():
        raise ValueError(f"no such model file: {path}")
    try:
        saved = joblib.load(path)
    except Exception as exc:  # any unpickling failure means the same thing to the user
        raise ValueError(f"{path} is not a model saved by 'qbsp distill' ({exc})") from exc
    if not isinstance(saved, dict) or not {"env_id", "model"} <= saved.keys():
        raise ValueError(f"{path} is not a model saved by 'qbsp distill'")
    return saved


def _evaluate(args) -> None:
    from .rl.evaluate import evaluate_policy

    saved = _load(args.model)
    mean, std = evaluate_policy(saved["env_id"], saved["model"], n_episodes=args.episodes,
                                seed=args.seed, max_episode_steps=args.max_steps)
    print(f"{saved['env_id']}: {mean:.2f} ± {std:.2f} over {args.episodes} episodes")


def _rules(args) -> None:
    from .export import export_text
    from .rl.envs import env_names

    saved = _load(args.model)
    model = saved["model"]
    features, actions = env_names(saved["env_id"], model.n_features_in_, model.n_outputs_)
    print(export_text(model, feature_names=features, output_names=actions), end="")


#: The extra that brings each optional module the commands import.
_EXTRAS = {"z3": "verify", "captum": "explain", "matplotlib": "explain"}


def _explain(args) -> None:
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .export import export_text
    from .plotting import plot_partition, plot_tree
    from .rl.envs import env_names
    from .rl.influence import policy_influence
    from .rl.oracle import load_oracle
    from .rl.rollouts import RolloutStream

    saved = _load(args.model)
    env_id, model = saved["env_id"], saved["model"]
    oracle = load_oracle(saved.get("oracle", env_id))
    features, actions = env_names(env_id, model.n_features_in_, model.n_outputs_)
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


def _verify(args) -> int:
    from .verify import bounded_safety, cartpole_linear, find_invariant

    saved = _load(args.model)
    env_id, model = saved["env_id"], saved["model"]
    if env_id != "CartPole-v1":
        raise ValueError(f"no linearised dynamics preset for {env_id!r} (only CartPole-v1); "
                         "verify from Python with sklearn_qbsp.verify.bounded_safety(policy, "
                         "A, B, action_forces, ...) and your own A, B")
    if args.horizon < 1 or args.bound <= 0 or args.init < 0:
        raise ValueError("--horizon must be >= 1, --bound > 0 and --init >= 0")
    A, B, forces = cartpole_linear()
    box = np.array([[-args.init, args.init]] * 4)
    print(f"{env_id}, {model.get_n_leaves()} leaves: |pole_angle| <= {args.bound} for "
          f"{args.horizon} steps from [-{args.init}, {args.init}]^4 (linearised dynamics)")
    result = bounded_safety(model, A, B, forces, box, 2, args.bound, args.horizon,
                            timeout=args.timeout)
    times = ", ".join(f"{t}: {c:.2f}" for t, c in enumerate(result.cumulative_times, 1))
    print(f"{result.status} in {result.time:.2f} s (seconds to prove each horizon: {times})")
    if result.status == "counterexample":
        print(f"initial state {np.array2string(result.initial_state, precision=6)} breaks the "
              f"bound at step {result.violation_step}: pole angle "
              f"{np.array2string(result.trajectory[:, 2], precision=4)}")
    elif result.status == "unknown":
        print(f"proved up to horizon {result.proved_horizon}; {result.reason}")
    if args.invariant:
        search = find_invariant(model, A, B, forces, box, 2, args.bound, timeout=args.timeout)
        print(f"inductive invariant: {'found' if search.found else 'not found'} "
              f"({search.iterations} iterations, {search.time:.1f} s; {search.history[-1]})")
    return 0 if result.status == "proved" else 1


def parser() -> argparse.ArgumentParser:
    """The command-line interface of ``qbsp``."""
    top = argparse.ArgumentParser(prog="qbsp", description=__doc__)
    sub = top.add_subparsers(dest="command", required=True)
    d = sub.add_parser("distill", help="distil a DQN oracle into Q-BSP trees")
    d.add_argument("env", nargs="?", default="CartPole-v1")
    d.add_argument("--oracle", help="oracle file (default: the shipped one for ENV)")
    d.add_argument("--iterations", type=int, default=8)
    d.add_argument("--batch-size", type=int, default=5000)
    d.add_argument("--eval-episodes", type=int, default=20,
                   help="episodes per iteration to pick the best iterate")
    d.add_argument("--episodes", type=int, default=100, help="episodes of the final table")
    d.add_argument("--max-steps", type=int, default=None, help="episode cap")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default="qbsp-output")
    d.set_defaults(run=_distill)
    e = sub.add_parser("evaluate", help="play a saved student")
    e.add_argument("model")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--max-steps", type=int, default=None)
    e.add_argument("--seed", type=int, default=0)
    e.set_defaults(run=_evaluate)
    r = sub.add_parser("rules", help="print a saved student's rules")
    r.add_argument("model")
    r.set_defaults(run=_rules)
    x = sub.add_parser("explain", help="rules, feature influence and pictures of a saved student")
    x.add_argument("model")
    x.add_argument("--out", default=None, help="directory of the files (default: the model's)")
    x.add_argument("--states", type=int, default=5000,
                   help="oracle transitions the influence is measured on")
    x.add_argument("--repeats", type=int, default=10, help="permutations per feature")
    x.add_argument("--seed", type=int, default=1, help="seeds the transitions and permutations")
    x.set_defaults(run=_explain)
    v = sub.add_parser("verify", help="prove a saved CartPole student safe with Z3",
                       description="Prove |pole angle| <= BOUND at every step up to HORIZON "
                       "from every initial state in [-INIT, INIT]^4 on CartPole's linearised "
                       "dynamics. Exit status 0: proved; 1: counterexample or unknown.")
    v.add_argument("model")
    v.add_argument("--horizon", type=int, default=10)
    v.add_argument("--bound", type=float, default=0.1, help="pole angle bound in rad")
    v.add_argument("--init", type=float, default=0.05, help="half-width of the initial box")
    v.add_argument("--timeout", type=float, default=600.0, help="seconds for the proof")
    v.add_argument("--invariant", action="store_true",
                   help="also search an inductive invariant (a proof for every horizon)")
    v.set_defaults(run=_verify)
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        status = args.run(args)
    except ValueError as exc:
        print(f"qbsp: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        extra = _EXTRAS.get(exc.name, "rl")
        print(f"qbsp: error: {exc.name or exc} is missing; install the {extra} extra: "
              f"pip install 'sklearn-qbsp[{extra}]'", file=sys.stderr)
        return 2
    return status or 0


if __name__ == "__main__":
    sys.exit(main())
