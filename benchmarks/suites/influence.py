"""Feature influence of the distilled student beside the oracle's: the thesis' tables 4.8, 4.9.

For every environment and seed the package's default student is streamed through the
thesis' fidelity protocol (the first 30,000 oracle transitions in batches of 5,000, as the
fidelity suite does) and :func:`sklearn_qbsp.rl.influence.policy_influence` measures, on the
next 10,000 transitions, the tree's impurity importance (of the advantage trees, which choose
the action), permutation importance on Q-fidelity and on action agreement, and the oracle's
Integrated Gradients (greedy Q and action gap, mean-state baseline). The table gives the rank
of the seed-averaged relative importance and the mean +- std over seeds; the thesis' columns
(GI, MDA, IG of its own DQN and QBSP forest) are quoted beside them. Rank agreement between
tree and network is Spearman's rho per seed, averaged.

Every environment gets every seed. Each
environment and seed is cached in ``benchmarks/.cache`` under the package's source digest, so
a stopped run resumes. Quick mode: CartPole-v1 only, 10,000 training and 2,000 test
transitions, 3 permutations.
"""

from __future__ import annotations

import json
import time

import numpy as np

from sklearn_qbsp.inspection import METHOD_LABELS
from sklearn_qbsp.rl import policy_influence
from sklearn_qbsp.rl.envs import env_names
from sklearn_qbsp.rl.oracle import load_oracle

from .._common import Context, log, markdown_table, mean_std
from ..data import CACHE_DIR, transitions
from .fidelity import fit_qbsp

#: Thesis tables 4.8 and 4.9 as published: feature -> (GI, MDA, IG), each (rank, relative).
THESIS = {
    "CartPole-v1": {
        "cart_position": ((2, 0.231), (1, 0.339), (1, 0.49)),
        "cart_velocity": ((3, 0.209), (3, 0.244), (3, 0.17)),
        "pole_angle": ((4, 0.106), (4, 0.123), (4, 0.06)),
        "pole_angular_velocity": ((1, 0.455), (2, 0.295), (2, 0.28)),
    },
    "MountainCar-v0": {
        "position": ((1, 0.784), (1, 0.521), (1, 0.53)),
        "velocity": ((2, 0.216), (2, 0.479), (2, 0.47)),
    },
}
#: Environments of a full run and how many of the run's seeds each gets (None: all).
FULL_ENVS = {"CartPole-v1": None, "MountainCar-v0": None, "Acrobot-v1": None}
BATCH = 5000


def _cached(env_id: str, seed: int, ctx: Context) -> dict:
    """:func:`_one`, kept in the benchmark cache by source digest so a stopped run resumes."""
    path = CACHE_DIR / f"influence_{env_id}_s{seed}_{'quick' if ctx.quick else 'full'}.json"
    if path.is_file():
        saved = json.loads(path.read_text())
        if saved.get("digest") == ctx.digest:
            log(f"influence {env_id} seed {seed}: cached")
            return saved["run"]
    log(f"influence {env_id} seed {seed}")
    result = _one(env_id, seed, ctx.quick)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"digest": ctx.digest, "run": result}))
    return result


def _one(env_id: str, seed: int, quick: bool) -> dict:
    """The influence of one seed's student, and the seconds it took."""
    n_train, n_test = (10_000, 2_000) if quick else (30_000, 10_000)
    data = transitions(env_id, seed, n_train, n_test)
    oracle = load_oracle(env_id)
    size = {"n_train": n_train, "n_test": n_test, "batch": BATCH}
    student = fit_qbsp(env_id, seed, size).model_
    features, _ = env_names(env_id, data.S_train.shape[1], data.n_actions)
    began = time.perf_counter()
    influence = policy_influence(student, oracle, data.S_test, feature_names=features,
                                 n_repeats=3 if quick else 10, random_state=seed)
    return {"seed": seed, "leaves": student.get_n_leaves(), **influence.to_dict(),
            "seconds": time.perf_counter() - began}


def _env_table(env_id: str, runs: list[dict]) -> tuple[str, dict]:
    """The table of one environment and its seed-averaged summary."""
    features = runs[0]["feature_names"]
    methods = list(runs[0]["relative"])
    relative = {m: np.array([r["relative"][m] for r in runs]) for m in methods}
    mean = {m: v.mean(axis=0) for m, v in relative.items()}
    ranks = {m: (-mean[m]).argsort().argsort() + 1 for m in methods}
    thesis = THESIS.get(env_id, {})
    header = ["feature", *(METHOD_LABELS[m] for m in methods)]
    if thesis:
        header += ["thesis GI (quoted)", "thesis MDA (quoted)", "thesis IG (quoted)"]
    rows = []
    for i, name in enumerate(features):
        row = [name] + [f"{ranks[m][i]} ({mean_std(relative[m][:, i])})" for m in methods]
        if thesis:
            row += [f"{rank} ({value:.3f})" for rank, value in thesis[name]]
        rows.append(row)
    summary = {"features": features, "mean_relative": {m: v.tolist() for m, v in mean.items()},
               "ranks": {m: v.tolist() for m, v in ranks.items()}}
    return markdown_table(header, rows), summary


def _agreement_table(per_env: dict[str, list[dict]]) -> tuple[str, dict]:
    """Spearman's rho of tree against network per environment, mean +- std over seeds."""
    rows, data = [], {}
    for env_id, runs in per_env.items():
        pairs = {}
        for run in runs:
            for row in run["rank_agreement"]:
                pairs.setdefault((row["tree"], row["network"]), []).append(row)
        for (tree, network), found in pairs.items():
            rho = [r["spearman"] for r in found]
            same_top = sum(r["same_top"] for r in found)
            same_order = sum(r["same_order"] for r in found)
            rows.append([env_id, METHOD_LABELS[tree], METHOD_LABELS[network],
                         mean_std(rho, ".2f"), f"{same_top}/{len(found)}",
                         f"{same_order}/{len(found)}"])
            data[f"{env_id}|{tree}|{network}"] = {"spearman": rho, "same_top": same_top,
                                                 "same_order": same_order, "n": len(found)}
    header = ["environment", "tree", "network", "Spearman rho", "same top feature",
              "same order"]
    return markdown_table(header, rows), data


def _figure(per_env: dict[str, list[dict]]):
    """Bars of the seed-averaged relative importances, one panel per environment."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(per_env), figsize=(5.5 * len(per_env), 3.8), squeeze=False)
    for ax, (env_id, runs) in zip(axes[0], per_env.items(), strict=True):
        features = runs[0]["feature_names"]
        methods = list(runs[0]["relative"])
        width = 0.8 / len(methods)
        for k, m in enumerate(methods):
            values = np.array([r["relative"][m] for r in runs])
            ax.bar(np.arange(len(features)) + (k - (len(methods) - 1) / 2) * width,
                   values.mean(axis=0), width, yerr=values.std(axis=0),
                   label=METHOD_LABELS[m])
        ax.set_xticks(np.arange(len(features)), features, rotation=20, ha="right")
        ax.set_ylabel("relative importance")
        ax.set_title(env_id)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def run(ctx: Context) -> dict:
    envs = {"CartPole-v1": None} if ctx.quick else FULL_ENVS
    per_env: dict[str, list[dict]] = {}
    for env_id in ctx.pick_envs(envs):
        n_seeds = envs[env_id]
        for seed in ctx.seeds[:n_seeds]:
            per_env.setdefault(env_id, []).append(_cached(env_id, seed, ctx))
    tables, summaries = {}, {}
    for env_id, runs in per_env.items():
        leaves = mean_std([r["leaves"] for r in runs], ".0f")
        title = (f"{env_id}: rank (relative importance, mean ± std over {len(runs)} seeds), "
                 f"student with {leaves} leaves")
        tables[title], summaries[env_id] = _env_table(env_id, runs)
    tables["Rank agreement, tree against network"], agreement = _agreement_table(per_env)
    data = {"runs": per_env, "summary": summaries, "agreement": agreement,
            "headline": ["CartPole-v1:", "MountainCar-v0:", "Rank agreement"],
            "thesis": {env: {f: list(v) for f, v in t.items()} for env, t in THESIS.items()}}
    ctx.save("influence", data, tables, {"bars": _figure(per_env)})
    return data
