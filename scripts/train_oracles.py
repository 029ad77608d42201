"""Train, select and ship the DQN oracles of CartPole-v1, MountainCar-v0 and Acrobot-v1.

For each environment, seeds are tried in order. Each run keeps its best checkpoint by greedy
evaluations on episodes seeded from 1000 (see ``train_dqn``); the run is then scored over 100
episodes seeded from 5000 and the best-scoring run is kept, stopping early once a run's score
reaches the gate. The kept network is evaluated once more over 100 episodes seeded from
10000, episodes used for no selection: that is the number in the table and the gate
(CartPole-v1 >= 495, MountainCar-v0 >= -110, Acrobot-v1 >= -85). The oracle files and a
README with the table are written to ``sklearn_qbsp/rl/pretrained``; the README lists every
oracle file present there, so environments can be trained by separate runs::

    python scripts/train_oracles.py --envs MountainCar-v0 --seeds 0 1 2 3
    python scripts/train_oracles.py --envs CartPole-v1 Acrobot-v1
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path

import torch

from sklearn_qbsp.rl.dqn import train_dqn
from sklearn_qbsp.rl.evaluate import evaluate_policy
from sklearn_qbsp.rl.oracle import SHIPPED, save_oracle

GATES = {"CartPole-v1": 495.0, "MountainCar-v0": -110.0, "Acrobot-v1": -85.0,
         "LunarLander-v3": 200.0}
SELECTION_SEED = 5_000
FINAL_SEED = 10_000
N_EPISODES = 100
PRETRAINED = Path(__file__).resolve().parents[1] / "sklearn_qbsp" / "rl" / "pretrained"


def train_env(env_id: str, seeds: list[int], total_steps: int | None) -> dict:
    """Train one run per seed until one passes the gate on the selection episodes."""
    best = None
    tried = []
    for seed in seeds:
        def progress(record, seed=seed):
            print(f"  {env_id} seed {seed} step {record['step']:>7}: "
                  f"eval {record['eval_mean']:8.2f} +- {record['eval_std']:6.2f} "
                  f"eps {record['epsilon']:.3f}", flush=True)

        net, history = train_dqn(env_id, seed=seed, total_steps=total_steps, progress=progress)
        sel_mean, sel_std = evaluate_policy(env_id, net, n_episodes=N_EPISODES,
                                            seed=SELECTION_SEED)
        print(f"{env_id} seed {seed}: selection {sel_mean:.2f} +- {sel_std:.2f} "
              f"(best step {history['best_step']}, {history['train_time_s']:.0f} s)", flush=True)
        tried.append({"seed": seed, "selection_mean": sel_mean, "selection_std": sel_std,
                      "train_time_s": history["train_time_s"]})
        if best is None or sel_mean > best[2]:
            best = (net, history, sel_mean, sel_std)
        if sel_mean >= GATES[env_id]:
            break
    net, history, sel_mean, sel_std = best
    mean, std = evaluate_policy(env_id, net, n_episodes=N_EPISODES, seed=FINAL_SEED)
    info = {
        "command": " ".join(shlex.quote(a) for a in ["python", *sys.argv]),
        "hyperparameters": history["hyperparameters"],
        "seed": history["seed"],
        "steps": history["steps"],
        "best_step": history["best_step"],
        "train_time_s": history["train_time_s"],
        "selection_mean": sel_mean, "selection_std": sel_std, "selection_seed": SELECTION_SEED,
        "eval_mean": mean, "eval_std": std, "eval_episodes": N_EPISODES,
        "eval_seed": FINAL_SEED, "gate": GATES[env_id],
        "evals": history["evals"],
        "seeds_tried": tried,
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
    }
    save_oracle(net, PRETRAINED / f"{env_id}.pt", env_id, info)
    return info


def write_readme() -> str:
    """Write ``pretrained/README.md`` from the oracle files present; return the table."""
    rows, details = [], []
    for env_id in SHIPPED:
        path = PRETRAINED / f"{env_id}.pt"
        if not path.is_file():
            continue
        data = torch.load(path, map_location="cpu", weights_only=True)
        t = data["train"]
        verdict = "pass" if t["eval_mean"] >= t["gate"] else "FAIL"
        rows.append(f"| {env_id} | {t['seed']} | {t['steps']:,} | {t['best_step']:,} | "
                    f"{t['train_time_s']:.0f} | {t['eval_mean']:.2f} +- {t['eval_std']:.2f} | "
                    f">= {t['gate']:g} ({verdict}) | {path.stat().st_size / 1024:.0f} KiB |")
        hp = ", ".join(f"{k}={v}" for k, v in t["hyperparameters"].items())
        tried = ", ".join(f"seed {s['seed']}: {s['selection_mean']:.2f}"
                          for s in t["seeds_tried"])
        details.append(f"### {env_id}\n\n- command: `{t['command']}`\n- hyperparameters: {hp}\n"
                       f"- runs tried (mean return over {N_EPISODES} selection episodes "
                       f"seeded from {t['selection_seed']}): {tried}\n"
                       f"- torch {t['torch']}, one torch thread, {t['cpus']} CPUs "
                       "(training times are wall-clock and depend on the machine's load)\n")
    table = ("| environment | seed | steps | best checkpoint | training time (s) | "
             f"return over {N_EPISODES} episodes | gate | file |\n"
             "|---|---|---|---|---|---|---|---|\n" + "\n".join(rows))
    text = (
        "# Shipped DQN oracles\n\n"
        "Written by `scripts/train_oracles.py` (rl-baselines3-zoo DQN settings, Double DQN "
        "targets, `sklearn_qbsp.rl.dqn.DEFAULTS`). Each run keeps its best checkpoint by greedy "
        "evaluations on episodes seeded from 1000; runs (seeds) are compared on 100 episodes "
        f"seeded from {SELECTION_SEED}; the kept network is then evaluated on {N_EPISODES} "
        f"episodes seeded from {FINAL_SEED} (`evaluate_policy(env_id, oracle, "
        f"n_episodes={N_EPISODES}, seed={FINAL_SEED})`, the environments' own time limits), "
        "which served no selection. Returns are the environments' own rewards.\n\n"
        f"{table}\n\n" + "\n".join(details))
    (PRETRAINED / "README.md").write_text(text)
    return table


def main() -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(SHIPPED), choices=SHIPPED)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--total-steps", type=int, default=None,
                        help="override the environment steps of DEFAULTS")
    args = parser.parse_args()
    torch.set_num_threads(1)
    PRETRAINED.mkdir(parents=True, exist_ok=True)
    for env_id in args.envs:
        start = time.perf_counter()
        info = train_env(env_id, args.seeds, args.total_steps)
        print(f"{env_id}: seed {info['seed']}, {info['eval_mean']:.2f} +- "
              f"{info['eval_std']:.2f} over {N_EPISODES} episodes (gate {info['gate']:g}), "
              f"{time.perf_counter() - start:.0f} s in all", flush=True)
    print(write_readme())


if __name__ == "__main__":
    main()
