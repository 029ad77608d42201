"""Distillation figures: the thesis' fidelity protocol against CART, and gameplay.

``python -m benchmarks.bench_distill [--quick] [--out benchmarks/results/distill.json]``

Fidelity: 30,000 consecutive transitions of the oracle playing, streamed through
``partial_fit`` in batches of 5,000, tested on the next 10,000; CART gets the same total
number of leaves (one tree per action, leaves split evenly). Gameplay: ``distill`` with its
defaults, then 100 episodes of the best iterate (seeds not used to pick it).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from sklearn.tree import DecisionTreeRegressor

from sklearn_qbsp.rl.distill import default_student, distill, fidelity
from sklearn_qbsp.rl.evaluate import evaluate_policy
from sklearn_qbsp.rl.oracle import load_oracle
from sklearn_qbsp.rl.rollouts import RolloutStream

from .bench_core import source_digest, stamp

ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1")


def fidelity_protocol(env_id: str, n_train: int, n_test: int, batch: int,
                      seed: int = 0) -> dict:
    """Q-BSP streamed against per-action CARTs with the same total leaves, same data."""
    oracle = load_oracle(env_id)
    stream = RolloutStream(env_id, oracle, seed=seed)
    train = [stream.batch(batch) for _ in range(n_train // batch)]
    test = stream.batch(n_test)
    student = default_student(oracle.n_actions, seed)
    start = time.perf_counter()
    for b in train:
        student.partial_fit(b.S, b.Q)
    seconds = time.perf_counter() - start
    S = np.concatenate([b.S for b in train])
    Q = np.concatenate([b.Q for b in train])
    leaves = student.get_n_leaves()
    per_action = max(2, leaves // oracle.n_actions)
    cart = np.column_stack([
        DecisionTreeRegressor(max_leaf_nodes=per_action, random_state=seed).fit(S, Q[:, a])
        .predict(test.S) for a in range(oracle.n_actions)])

    class Fixed:
        def predict(self, _):
            return cart

    return {"env": env_id, "qbsp": fidelity(student, test.S, test.Q), "qbsp_leaves": leaves,
            "cart": fidelity(Fixed(), test.S, test.Q),
            "cart_leaves": per_action * oracle.n_actions, "qbsp_seconds": seconds}


def gameplay(env_id: str, iterations: int, episodes: int, max_steps: int | None,
             seed: int = 0) -> dict:
    """``distill`` with its defaults, then the best iterate over ``episodes`` episodes."""
    start = time.perf_counter()
    model, history = distill(env_id, iterations=iterations, max_episode_steps=max_steps,
                             seed=seed, progress=False)
    seconds = time.perf_counter() - start
    student = evaluate_policy(env_id, model, n_episodes=episodes, seed=seed + 50_000,
                              max_episode_steps=max_steps)
    oracle = evaluate_policy(env_id, load_oracle(env_id), n_episodes=episodes,
                             seed=seed + 50_000, max_episode_steps=max_steps)
    return {"env": env_id, "max_episode_steps": max_steps, "leaves": model.get_n_leaves(),
            "student": student, "oracle": oracle, "history": history, "seconds": seconds}


def markdown(results: dict) -> str:
    lines = ["| Environment | Q-BSP MAE / RMSE / leaves | CART MAE / RMSE / leaves | "
             "Q-BSP / CART action agreement |", "|---|---|---|---|"]
    for f in results["fidelity"]:
        q, c = f["qbsp"], f["cart"]
        lines.append(f"| {f['env']} | {q['mae']:.3f} / {q['rmse']:.3f} / {f['qbsp_leaves']} | "
                     f"{c['mae']:.3f} / {c['rmse']:.3f} / {f['cart_leaves']} | "
                     f"{q['agreement']:.3f} / {c['agreement']:.3f} |")
    lines += ["", "| Environment | episode cap | leaves | Q-BSP return | oracle return | "
              "distill time (s) |", "|---|---|---|---|---|---|"]
    for g in results["gameplay"]:
        cap = g["max_episode_steps"] or "env"
        lines.append(f"| {g['env']} | {cap} | {g['leaves']} | {g['student'][0]:.2f} ± "
                     f"{g['student'][1]:.2f} | {g['oracle'][0]:.2f} ± {g['oracle'][1]:.2f} | "
                     f"{g['seconds']:.0f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default="benchmarks/results/distill.json")
    args = parser.parse_args()
    n_train, n_test, episodes, iterations = (6000, 2000, 10, 2) if args.quick else \
        (30_000, 10_000, 100, 8)
    sizes = {"n_train": n_train, "n_test": n_test, "episodes": episodes,
             "iterations": iterations}
    results = {"stamp": stamp(sizes, args.quick, source_digest()), "fidelity": [],
               "gameplay": []}
    for env_id in ENVS[:2]:
        results["fidelity"].append(fidelity_protocol(env_id, n_train, n_test, 5000 if not
                                                     args.quick else 3000))
    plays = [("CartPole-v1", 500), ("CartPole-v1", 200), ("MountainCar-v0", None),
             ("Acrobot-v1", None)]
    for env_id, cap in plays:
        results["gameplay"].append(gameplay(env_id, iterations, episodes, cap))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=float))
    table = markdown(results)
    out.with_suffix(".md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
