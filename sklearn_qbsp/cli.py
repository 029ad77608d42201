"""The ``qbsp`` command: distil a shipped oracle, evaluate a saved student, print its rules."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: Feature and action names of the environments the package ships oracles for.
NAMES = {
    "CartPole-v1": (["cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"],
                    ["push_left", "push_right"]),
    "MountainCar-v0": (["position", "velocity"],
                       ["accelerate_left", "no_accelerate", "accelerate_right"]),
    "Acrobot-v1": (["cos_theta1", "sin_theta1", "cos_theta2", "sin_theta2", "theta1_dot",
                    "theta2_dot"], ["torque_-1", "torque_0", "torque_+1"]),
}


def names(env_id: str, n_features: int, n_actions: int) -> tuple[list[str], list[str]]:
    """Feature and action names for ``env_id`` (generic ones for other environments)."""
    features, actions = NAMES.get(env_id, ([], []))
    if len(features) != n_features or len(actions) != n_actions:
        return [f"s{i}" for i in range(n_features)], [f"action_{a}" for a in range(n_actions)]
    return features, actions


def _distill(args) -> None:
    import joblib

    from .export import export_text
    from .rl.distill import distill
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
    joblib.dump({"env_id": args.env, "model": model, "history": history}, path)
    features, actions = names(args.env, model.n_features_in_, model.n_outputs_)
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

    saved = _load(args.model)
    model = saved["model"]
    features, actions = names(saved["env_id"], model.n_features_in_, model.n_outputs_)
    print(export_text(model, feature_names=features, output_names=actions), end="")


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
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        args.run(args)
    except ValueError as exc:
        print(f"qbsp: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"qbsp: error: {exc.name or exc} is missing; install the rl extra: "
              "pip install 'sklearn-qbsp[rl]'", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
