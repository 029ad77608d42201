"""The oracle zoo: DQN oracles the package's defaults were not chosen on (issue 13).

Each member is ``train_dqn(env_id, seed=seed, hidden=hidden)`` with the environment's
``DEFAULTS`` otherwise, evaluated over :data:`N_EPISODES` greedy episodes seeded from
:data:`EVAL_SEED` (episodes no training run or distillation uses), and saved as an oracle
file ``benchmarks/oracle_zoo/<env>_<width>x<depth>_s<seed>.pt`` with that evaluation in its
header. The trained members are committed there (weights only, loaded with torch's
``weights_only`` reader, so a file is data), because the benchmarks run on fresh machines and
one member takes minutes to half an hour to train; each is still reproducible from its seed
(a member retrained from its seed here gave the same return as its committed header). The
zoo is a benchmark artefact, never shipped in the package. Which members serve to choose
defaults and which are held out is fixed by :data:`DEVELOPMENT_SEEDS`: the others are held
out.

Seeds 105 and 106 were added as development members for issue 13 (distillation that
generalises to oracles it was not tuned on): the held-out CartPole-v1 256x2 members that
distilled badly had heavy-tailed Q-gaps, and of the seed-100 members only 256x2 shows a
tail, so more development members were trained and their gaps measured on oracle states
before any distillation: 256x2 s106 has a tail, 256x2 s105 has none.

Run from the repository root; members already trained are skipped::

    python -m benchmarks.zoo --envs CartPole-v1 MountainCar-v0
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

#: Zoo seeds and network sizes, per environment: 7 seeds x 2 sizes.
SEEDS = (100, 101, 102, 103, 104, 105, 106)
SIZES = ((64, 64), (256, 256))
#: Seeds whose members may be used to choose defaults; every other member is held out.
DEVELOPMENT_SEEDS = (100, 105, 106)
ENVS = ("CartPole-v1", "MountainCar-v0", "Acrobot-v1", "LunarLander-v3")
N_EPISODES = 100
EVAL_SEED = 20_000
ZOO_DIR = Path(__file__).resolve().parent / "oracle_zoo"


def member_path(env_id: str, hidden: tuple[int, ...], seed: int) -> Path:
    """Where the member trained with ``hidden`` widths and ``seed`` is kept."""
    return ZOO_DIR / f"{env_id}_{hidden[0]}x{len(hidden)}_s{seed}.pt"


def train_member(env_id: str, hidden: tuple[int, ...], seed: int) -> dict:
    """Train, evaluate and cache one member (or read the cached one); its header's figures."""
    import torch

    from sklearn_qbsp.rl.dqn import train_dqn
    from sklearn_qbsp.rl.evaluate import evaluate_policy
    from sklearn_qbsp.rl.oracle import save_oracle

    path = member_path(env_id, hidden, seed)
    if path.is_file():
        return torch.load(path, map_location="cpu", weights_only=True)["train"]
    net, history = train_dqn(env_id, seed=seed, hidden=hidden)
    mean, std = evaluate_policy(env_id, net, n_episodes=N_EPISODES, seed=EVAL_SEED)
    info = {"seed": seed, "hidden": list(hidden), "steps": history["steps"],
            "best_step": history["best_step"], "train_time_s": history["train_time_s"],
            "hyperparameters": history["hyperparameters"], "eval_mean": mean,
            "eval_std": std, "eval_episodes": N_EPISODES, "eval_seed": EVAL_SEED,
            "role": "development" if seed in DEVELOPMENT_SEEDS else "held out"}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_oracle(net, path, env_id, info)
    return info


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point: train the missing members of the chosen environments."""
    import torch

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for env_id in args.envs:
        for hidden in SIZES:
            for seed in SEEDS:
                start = time.perf_counter()
                info = train_member(env_id, hidden, seed)
                print(f"{env_id} {hidden} seed {seed} ({info['role']}): "
                      f"{info['eval_mean']:.2f} +- {info['eval_std']:.2f} over "
                      f"{N_EPISODES} episodes, {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
