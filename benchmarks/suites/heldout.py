"""Held-out gameplay suite: ``distill`` and VIPER on oracles no default was chosen on.

The oracles are the held-out members of the zoo (:mod:`benchmarks.zoo`: DQNs trained by the
package's own ``train_dqn`` at 5 held-out seeds and 2 network sizes per environment, committed
in ``benchmarks/oracle_zoo``). A member plays as an oracle only if its own 100-episode return
reaches the environment's ``reward_threshold`` in gymnasium's registry (the environment authors'
"solved" line, not a figure chosen here); members under it are listed with their returns and not
distilled, since a student of a policy that does not solve the task measures nothing about
distillation. Per member and seed: the oracle, ``distill(env_id, oracle=member, seed=seed)``
with the package's defaults, and VIPER (:func:`benchmarks.peers.viper`) at Q-BSP's leaf count,
all played on the gameplay suite's evaluation episodes (seeds ``10,000,000 + 1,000 * seed +
k``). The targets of issue 13 are checked in their own table.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .. import zoo
from .._common import Context, log, markdown_table, mean_std, new_figure
from ..peers import TreePolicy, viper
from .gameplay import iterate_shortfall, play

#: Sizes of a full and of a ``--quick`` run. A quick run trains one short CartPole member in
#: memory (no zoo on a fresh machine) and plays it whatever its return.
FULL = {"envs": zoo.ENVS, "episodes": 100, "iterations": 8, "batch": 5000,
        "test_size": 10_000, "select_episodes": 20, "gate": True}
QUICK = {"envs": ("CartPole-v1",), "episodes": 10, "iterations": 2, "batch": 2000,
         "test_size": 1000, "select_episodes": 5, "gate": False, "member_steps": 3000}
#: Issue 13's targets on held-out oracles (CartPole: return and leaf budget; the others
#: relative to the member's own return on the same episodes).
CARTPOLE_RETURN, CARTPOLE_LEAVES = 495.0, 45
MOUNTAINCAR_MARGIN = 5.0
ACROBOT_SHARE = 0.05
LUNARLANDER_RETURN = 200.0
LAST_WITHIN = 0.02


def reward_threshold(env_id: str) -> float | None:
    """gymnasium's registered ``reward_threshold`` of ``env_id``."""
    import gymnasium as gym

    return gym.spec(env_id).reward_threshold


def members(env_id: str, size: dict[str, Any]) -> tuple[list[dict], list[dict]]:
    """The held-out members that play, and the ones left out with the reason."""
    import torch

    from sklearn_qbsp.rl import load_oracle

    if "member_steps" in size:
        from sklearn_qbsp.rl.dqn import train_dqn

        net, _ = train_dqn(env_id, seed=zoo.SEEDS[1], hidden=zoo.SIZES[0],
                           total_steps=size["member_steps"], eval_every=size["member_steps"])
        return [{"name": f"{zoo.SIZES[0][0]}x{len(zoo.SIZES[0])} s{zoo.SEEDS[1]} (quick)",
                 "oracle": net, "zoo_return": None}], []
    threshold = reward_threshold(env_id)
    playing, left_out = [], []
    for hidden in zoo.SIZES:
        for seed in zoo.SEEDS:
            name = f"{hidden[0]}x{len(hidden)} s{seed}"
            path = zoo.member_path(env_id, hidden, seed)
            if seed in zoo.DEVELOPMENT_SEEDS:
                left_out.append({"name": name, "reason": "development member"})
                continue
            if not path.is_file():
                left_out.append({"name": name, "reason": "not trained yet "
                                 f"(python -m benchmarks.zoo --envs {env_id})"})
                continue
            info = torch.load(path, map_location="cpu", weights_only=True)["train"]
            if size["gate"] and threshold is not None and info["eval_mean"] < threshold:
                left_out.append({"name": name, "zoo_return": info["eval_mean"],
                                 "reason": f"below the reward threshold {threshold:g}"})
                continue
            playing.append({"name": name, "oracle": load_oracle(path),
                            "zoo_return": info["eval_mean"]})
    return playing, left_out


def run_member(env_id: str, member: dict, size: dict[str, Any], seed: int) -> dict[str, Any]:
    """Oracle, distilled student and VIPER of one member and seed, played on the same
    episodes."""
    from sklearn_qbsp.rl import distill

    oracle = member["oracle"]
    out: dict[str, Any] = {"seed": seed, "oracle": play(env_id, oracle, size, seed)}
    start = time.perf_counter()
    student, history = distill(env_id, oracle=oracle, iterations=size["iterations"],
                               batch_size=size["batch"], test_size=size["test_size"],
                               eval_episodes=size["select_episodes"], seed=seed,
                               progress=False)
    leaves = int(student.get_n_leaves())
    out["qbsp"] = {**play(env_id, student, size, seed), "leaves": leaves,
                   "seconds": time.perf_counter() - start, "history": history}
    start = time.perf_counter()
    tree = viper(env_id, oracle=oracle, max_leaf_nodes=leaves, iterations=size["iterations"],
                 batch_size=size["batch"], seed=seed, eval_episodes=size["select_episodes"])
    n_actions = int(student.predict(np.zeros((1, tree.n_features_in_))).shape[1])
    out["viper"] = {**play(env_id, TreePolicy(tree, n_actions), size, seed),
                    "leaves": int(tree.get_n_leaves()), "seconds": time.perf_counter() - start}
    log(f"heldout: {env_id} {member['name']} seed {seed}: oracle {out['oracle']['mean']:.1f}, "
        f"Q-BSP {out['qbsp']['mean']:.1f} ({leaves} leaves), VIPER {out['viper']['mean']:.1f}")
    return out


def _init_worker() -> None:
    """One torch thread per worker process, so that ``--jobs`` workers share the cores."""
    import torch

    torch.set_num_threads(1)


def run_tasks(tasks: list[tuple[str, str, int]], oracles: dict[tuple[str, str], Any],
              size: dict[str, Any], jobs: int) -> list[dict[str, Any]]:
    """:func:`run_member` of every ``(env_id, member name, seed)``, in ``tasks``' order, the
    member's oracle read from ``oracles[env_id, name]``.

    With ``jobs > 1`` the runs go to a pool of that many fresh (spawned) processes. Each run
    seeds everything it draws from its own seed, so the results are the same as a sequential
    run's. The environments with the longest episodes are submitted first, so that the pool
    does not end on one long run while the other workers idle.
    """
    def member(env_id: str, name: str) -> dict[str, Any]:
        return {"name": name, "oracle": oracles[env_id, name]}

    if jobs <= 1:
        return [run_member(env_id, member(env_id, name), size, seed)
                for env_id, name, seed in tasks]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    import gymnasium as gym

    order = sorted(range(len(tasks)),
                   key=lambda i: -(gym.spec(tasks[i][0]).max_episode_steps or 0))
    with ProcessPoolExecutor(max_workers=jobs, initializer=_init_worker,
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {i: pool.submit(run_member, tasks[i][0], member(*tasks[i][:2]), size,
                                  tasks[i][2]) for i in order}
        return [futures[i].result() for i in range(len(tasks))]


def run(ctx: Context) -> dict:
    """Distil and play every held-out member that solves its task; save tables and plot."""
    size = dict(QUICK if ctx.quick else FULL)
    envs: dict[str, Any] = {}
    oracles: dict[tuple[str, str], Any] = {}
    for env_id in ctx.pick_envs(size["envs"]):
        try:
            playing, left_out = members(env_id, size)
        except (ImportError, ModuleNotFoundError) as exc:
            envs[env_id] = {"members": {}, "left_out": [{"name": "all",
                                                           "reason": f"{exc}"}]}
            continue
        envs[env_id] = {"members": {m["name"]: {"zoo_return": m["zoo_return"], "seeds": []}
                                    for m in playing},
                        "left_out": left_out, "reward_threshold": reward_threshold(env_id)}
        oracles.update({(env_id, m["name"]): m["oracle"] for m in playing})
    tasks = [(env_id, name, seed) for env_id, name in oracles for seed in ctx.seeds]
    for (env_id, name, _), result in zip(tasks, run_tasks(tasks, oracles, size, ctx.jobs),
                                         strict=True):
        envs[env_id]["members"][name]["seeds"].append(result)
    data = {"sizes": size, "envs": envs, "development_seeds": list(zoo.DEVELOPMENT_SEEDS),
            "zoo": {"seeds": list(zoo.SEEDS), "sizes": [list(s) for s in zoo.SIZES],
                    "eval_seed": zoo.EVAL_SEED, "episodes": zoo.N_EPISODES}}
    tables = {"Held-out oracles": member_table(envs), "Targets on held-out oracles":
              target_table(envs), "Members left out": left_out_table(envs),
              "Notes": notes(size, ctx)}
    ctx.save("heldout", data, tables, {"aper": figure(envs)})
    return data


def member_table(envs: dict[str, Any]) -> str:
    """Per member: the oracle, Q-BSP and VIPER (mean +- std over seeds) and the leaves."""
    rows = []
    for env_id, env in envs.items():
        for name, m in env["members"].items():
            runs = m["seeds"]
            rows.append([
                env_id, name, "" if m["zoo_return"] is None else f"{m['zoo_return']:.2f}",
                mean_std([r["oracle"]["mean"] for r in runs], ".2f"),
                mean_std([r["qbsp"]["mean"] for r in runs], ".2f"),
                mean_std([r["qbsp"]["leaves"] for r in runs], ".0f"),
                mean_std([r["viper"]["mean"] for r in runs], ".2f"),
                mean_std([r["viper"]["leaves"] for r in runs], ".0f"),
                ", ".join(f"{100 * iterate_shortfall(r['qbsp']['history']):.1f}%"
                          for r in runs)])
    return markdown_table(["environment", "member (held out)", "member's zoo return",
                           "oracle APER", "Q-BSP distill APER", "Q-BSP leaves",
                           "VIPER APER (same budget)", "VIPER leaves",
                           "last iterate below best, per seed"], rows)


def _target(env_id: str, oracle: float, qbsp: dict) -> bool:
    """Whether one run of a held-out member meets issue 13's return target."""
    if env_id == "CartPole-v1":
        return qbsp["mean"] >= CARTPOLE_RETURN and qbsp["leaves"] <= CARTPOLE_LEAVES
    if env_id == "MountainCar-v0":
        return qbsp["mean"] >= oracle - MOUNTAINCAR_MARGIN
    if env_id == "Acrobot-v1":
        return qbsp["mean"] >= oracle - ACROBOT_SHARE * abs(oracle)
    return qbsp["mean"] >= LUNARLANDER_RETURN


TARGET_TEXT = {
    "CartPole-v1": f">= {CARTPOLE_RETURN:g} at <= {CARTPOLE_LEAVES} leaves",
    "MountainCar-v0": f">= oracle - {MOUNTAINCAR_MARGIN:g}",
    "Acrobot-v1": f"within {100 * ACROBOT_SHARE:g}% of the oracle",
    "LunarLander-v3": f">= {LUNARLANDER_RETURN:g}",
}


def target_table(envs: dict[str, Any]) -> str:
    """Per environment: runs meeting the return target, Q-BSP against VIPER on the mean over
    members and seeds, and runs whose last iterate is within 2% of the best."""
    rows = []
    for env_id, env in envs.items():
        runs = [r for m in env["members"].values() for r in m["seeds"]]
        if not runs:
            rows.append([env_id, TARGET_TEXT.get(env_id, ""), "no member played", "", ""])
            continue
        met = sum(_target(env_id, r["oracle"]["mean"], r["qbsp"]) for r in runs)
        qbsp = float(np.mean([r["qbsp"]["mean"] for r in runs]))
        vip = float(np.mean([r["viper"]["mean"] for r in runs]))
        within = sum(iterate_shortfall(r["qbsp"]["history"]) <= LAST_WITHIN for r in runs)
        rows.append([env_id, TARGET_TEXT.get(env_id, ""), f"{met} of {len(runs)}",
                     f"{qbsp:.2f} vs {vip:.2f} ({'met' if qbsp >= vip else 'not met'})",
                     f"{within} of {len(runs)}"])
    return markdown_table(["environment", "return target", "runs meeting it",
                           "Q-BSP vs VIPER, mean over members and seeds",
                           f"last iterate within {100 * LAST_WITHIN:g}% of the best"], rows)


def left_out_table(envs: dict[str, Any]) -> str:
    """The zoo members that did not play, and why."""
    rows = [[env_id, m["name"], "" if m.get("zoo_return") is None else
             f"{m['zoo_return']:.2f}", m["reason"]]
            for env_id, env in envs.items() for m in env["left_out"]]
    return markdown_table(["environment", "member", "zoo return", "why it did not play"],
                          rows)


def notes(size: dict[str, Any], ctx: Context) -> str:
    """Protocol and caveats."""
    lines = [
        "- Members: `benchmarks.zoo` (train_dqn with the environment's DEFAULTS at seeds "
        f"{', '.join(map(str, zoo.SEEDS))} and hidden sizes "
        f"{', '.join('x'.join(map(str, s)) for s in zoo.SIZES)}); seed(s) "
        f"{', '.join(map(str, zoo.DEVELOPMENT_SEEDS))} are for choosing defaults, every other "
        "member is held out. A member's zoo return is its own evaluation (100 episodes from "
        f"seed {zoo.EVAL_SEED:,}); the oracle APER column is the same member on this "
        "suite's episodes.",
        f"- Per member and seed: `distill(env_id, oracle=member, seed=seed)`, "
        f"{size['iterations']} iterations of {size['batch']:,} steps, the package's defaults; "
        "VIPER at Q-BSP's leaf count with the same iterations; both played on "
        f"{size['episodes']} episodes seeded 10,000,000 + 1,000 seed + k.",
        "- Last iterate below best: (best - last) / |best| over distill's own per-iterate "
        "evaluations.",
    ]
    if ctx.quick:
        lines.append("- **Quick run**: one CartPole member trained for "
                     f"{size['member_steps']:,} steps in memory and played whatever its "
                     "return; the figures only check that the suite works.")
    return "\n".join(lines) + "\n"


def figure(envs: dict[str, Any]):
    """Per environment and held-out member: the oracle's, Q-BSP's and VIPER's APER (mean over
    seeds, bars: std), side by side."""
    shown = {e: env for e, env in envs.items() if env["members"]}
    fig, axes = new_figure(1, max(1, len(shown)), figsize=(5.5 * max(1, len(shown)), 4.2),
                           squeeze=False)
    for ax, (env_id, env) in zip(axes[0], shown.items(), strict=False):
        names = list(env["members"])
        x = np.arange(len(names))
        for shift, (key, label, marker) in zip((-0.2, 0.0, 0.2), (
                ("oracle", "oracle", "x"), ("qbsp", "Q-BSP distill", "o"),
                ("viper", "VIPER, same leaves", "s")), strict=True):
            vals = [[r[key]["mean"] for r in m["seeds"]] for m in env["members"].values()]
            ax.errorbar(x + shift, [np.mean(v) for v in vals],
                        yerr=[np.std(v, ddof=1) if len(v) > 1 else 0.0 for v in vals],
                        marker=marker, ls="none", capsize=3, label=label)
        ax.set_xticks(x, names, rotation=20)
        ax.set_xlabel("held-out member (hidden sizes, seed)")
        ax.set_ylabel("APER")
        ax.set_title(env_id)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
