"""Gameplay suite: the average return per episode (APER) of every model played greedily
(thesis table 4.7), and APER against leaves.

Per environment and seed: the shipped DQN oracle; Q-BSP distilled with
:func:`sklearn_qbsp.rl.distill` (DAgger, the package's defaults, best iterate chosen
on its own evaluation seeds); VIPER (:func:`benchmarks.peers.viper`) at Q-BSP's leaf count;
and the Q-function peers of the fidelity suite (trained on the same oracle transitions,
:func:`benchmarks.suites.fidelity.train_models`) played greedily on their Q-hat. Every model
plays the same ``episodes`` episodes, seeded ``10,000,000 + 1,000 * seed + k``, which no model
used to pick an iterate.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .._common import Context, log, markdown_table, mean_std, new_figure, summary
from ..data import ENVS
from ..peers import QBSP, TreePolicy, viper, weka_version
from . import fidelity

#: Sizes of a full and of a ``--quick`` run. ``distill`` and ``viper`` get ``iterations`` and
#: ``batch`` (the package's defaults in full mode).
FULL = {"envs": (*ENVS, "LunarLander-v3"), "peer_envs": ENVS, "episodes": 100,
        "iterations": 8, "batch": 5000, "test_size": 10_000,
        "select_episodes": 20,
        "fidelity": fidelity.FULL, "m5p_matched": True,
        "cart_sweep": (8, 16, 32, 64, 128, 256, 1024),
        # LunarLander goes further: issue 13 asks at how many leaves each method reaches its
        # reward threshold (200), which neither did by about 500.
        "viper_sweep": {**dict.fromkeys(ENVS, (8, 32, 128, 512)),
                        "LunarLander-v3": (8, 32, 128, 512, 2048)},
        "qbsp_sweep": {"CartPole-v1": ((4, 4), (8, 8)),
                       "MountainCar-v0": ((4, 4), (8, 8), (32, 32)),
                       "Acrobot-v1": ((4, 4), (8, 8)),
                       "LunarLander-v3": ((8, 8), (40, 40), (100, 100), (200, 200))},
        "rollout_envs": ("CartPole-v1", "LunarLander-v3"), "rollout_steps": 20_000,
        "rollout_repeats": 3}
QUICK = {"envs": ("CartPole-v1",), "peer_envs": ("CartPole-v1",), "episodes": 10,
         "iterations": 2, "batch": 2000,
         "test_size": 1000, "select_episodes": 5,
         "fidelity": fidelity.QUICK, "m5p_matched": False,
         "cart_sweep": (8, 32), "viper_sweep": {}, "qbsp_sweep": {},
         "rollout_envs": ("CartPole-v1",), "rollout_steps": 2000, "rollout_repeats": 1}
#: Episode cap of the thesis' CartPole; CartPole is also evaluated at it.
THESIS_CAP = 200
#: Thesis table 4.7 (its own DQNs; CartPole at a 200-step cap).
THESIS = {"DQN": (193.88, -126.43), "FIMT-DD": (40.54, -189.29), "LMUT": (147.91, -149.91),
          "Q-BSP tree": (200.00, -141.65)}
ORACLE = "DQN oracle (shipped)"
QBSP_DISTILL = "Q-BSP (distill, DAgger)"
VIPER = "VIPER (DAgger, Q-weighted)"


def eval_seed(seed: int) -> int:
    """First episode seed of the final evaluation of run seed ``seed``."""
    return 10_000_000 + 1_000 * seed


def play(env_id: str, policy, size: dict[str, Any], seed: int) -> dict[str, Any]:
    """APER of ``policy`` at the environment's cap, and for CartPole also at the thesis' cap."""
    from sklearn_qbsp.rl.evaluate import evaluate_policy

    start = time.perf_counter()
    mean, std = evaluate_policy(env_id, policy, n_episodes=size["episodes"],
                                seed=eval_seed(seed))
    out = {"mean": mean, "std": std}
    if env_id == "CartPole-v1":
        out["mean_cap200"], out["std_cap200"] = evaluate_policy(
            env_id, policy, n_episodes=size["episodes"], seed=eval_seed(seed),
            max_episode_steps=THESIS_CAP)
    out["play_seconds"] = time.perf_counter() - start
    return out


def _record(rows: dict, name: str, result: dict[str, Any], leaves: int | None,
            extra: dict | None = None) -> None:
    row = rows.setdefault(name, {"mean": [], "std": [], "mean_cap200": [], "leaves": [],
                                 "extra": []})
    row["mean"].append(result["mean"])
    row["std"].append(result["std"])
    row["mean_cap200"].append(result.get("mean_cap200"))
    row["leaves"].append(leaves)
    row["extra"].append(extra or {})


def run(ctx: Context) -> dict:
    """Distil, train, play every model on every environment and seed; save tables and plot."""
    from sklearn_qbsp.rl import distill, load_oracle

    size = dict(QUICK if ctx.quick else FULL)
    ctx.extra_stamp["weka"] = weka_version()
    envs: dict[str, Any] = {}
    skipped: dict[str, str] = {}
    for env_id in ctx.pick_envs(size["envs"]):
        try:
            load_oracle(env_id)
        except (ImportError, FileNotFoundError, ValueError) as exc:
            # LunarLander-v3 needs the box2d extra and its oracle file.
            skipped[env_id] = f"{type(exc).__name__}: {exc}"
            log(f"gameplay: {env_id} skipped: {exc}")
            continue
        rows: dict[str, dict] = {}
        sweeps: dict[str, list] = {"CART": [], "VIPER": [], "Q-BSP": []}
        unavailable: dict[str, str] = {}
        m5p_m = None
        for seed in ctx.seeds:
            log(f"gameplay: {env_id} seed {seed}: oracle")
            _record(rows, ORACLE, play(env_id, load_oracle(env_id), size, seed), None)
            start = time.perf_counter()
            student, history = distill(env_id, iterations=size["iterations"],
                                       batch_size=size["batch"], test_size=size["test_size"],
                                       eval_episodes=size["select_episodes"], seed=seed,
                                       progress=False)
            seconds = time.perf_counter() - start
            leaves = int(student.get_n_leaves())
            log(f"gameplay: {env_id} seed {seed}: distilled, {leaves} leaves, {seconds:.0f} s")
            _record(rows, QBSP_DISTILL, play(env_id, student, size, seed), leaves,
                    {"distill_seconds": seconds, "history": history})
            start = time.perf_counter()
            tree, vhist = viper(env_id, max_leaf_nodes=leaves, iterations=size["iterations"],
                                batch_size=size["batch"], seed=seed,
                                eval_episodes=size["select_episodes"], return_history=True)
            seconds = time.perf_counter() - start
            n_actions = int(student.predict(np.zeros((1, tree.n_features_in_))).shape[1])
            log(f"gameplay: {env_id} seed {seed}: VIPER, {tree.get_n_leaves()} leaves, "
                f"{seconds:.0f} s")
            _record(rows, VIPER, play(env_id, TreePolicy(tree, n_actions), size, seed),
                    int(tree.get_n_leaves()), {"viper_seconds": seconds, "history": vhist})
            data = None
            if env_id in size["peer_envs"]:
                if m5p_m is None and size["m5p_matched"] and weka_version() is not None:
                    fsize = size["fidelity"]
                    qbsp = fidelity.fit_qbsp(env_id, seed, fsize)
                    target = qbsp.n_leaves / qbsp.n_actions
                    m5p_m = fidelity.match_m5p(env_id, fsize, target, seed)["min_instances"]
                models, missing, data = fidelity.train_models(env_id, seed, size["fidelity"], m5p_m)
                unavailable.update(missing)
                for model in models:
                    if model.name == QBSP.name:
                        name = "Q-BSP (streamed on oracle transitions)"
                    else:
                        name = model.name
                    log(f"gameplay: {env_id} seed {seed}: playing {name}")
                    _record(rows, name, play(env_id, model, size, seed), int(model.n_leaves),
                            {"fit_seconds": model.fit_seconds})
                    model.close()
            if seed == ctx.seeds[0]:
                sweeps.update(sweep(env_id, seed, size, data, n_actions, distill))
        envs[env_id] = {"seeds": list(ctx.seeds), "models": rows, "sweeps": sweeps,
                        "unavailable": unavailable,
                        "summary": {n: {k: summary(r[k]) for k in ("mean", "mean_cap200",
                                                                     "leaves")}
                                    for n, r in rows.items()}}
    rollouts = rollout_throughput(size)
    data = {"sizes": {k: v for k, v in size.items() if k != "fidelity"},
            "fidelity_sizes": size["fidelity"], "envs": envs, "thesis": THESIS,
            "eval_seeds": {s: eval_seed(s) for s in ctx.seeds}, "rollouts": rollouts,
            "skipped_envs": skipped}
    tables = {"Average return per episode (APER)": aper_table(envs),
              "Last and best iterate of distill": iterate_table(envs),
              "Rollout throughput": rollout_table(rollouts, size),
              "Leaf sweeps (first seed)": sweep_table(envs),
              "Thesis table 4.7 (quoted)": thesis_table(), "Notes": notes(size, envs, ctx, skipped)}
    ctx.save("gameplay", data, tables, {"leaves": figure(envs)})
    return data


def sweep_student(n_actions: int, seed: int, size: dict[str, Any], value_leaves: int,
                  advantage_leaves: int):
    """The student of a Q-BSP sweep point: :func:`~sklearn_qbsp.rl.distillation.default_student`
    as ``distill`` builds it for the suite's run (every transition kept, whole trees regrown on
    every batch), with value and advantage trees of the given sizes, so that the sweep varies
    the leaves and nothing else."""
    from sklearn_qbsp.rl.distillation import default_student

    student = default_student(n_actions, seed, size["iterations"] * size["batch"])
    return student.set_params(value_leaves=value_leaves, advantage_leaves=advantage_leaves)


def sweep(env_id: str, seed: int, size: dict[str, Any], data, n_actions: int,
          distill) -> dict[str, list]:
    """APER at a few leaf budgets (first seed only): CART on the fidelity transitions (on the
    peer environments, whose transitions ``data`` are), VIPER, and Q-BSP distilled with value
    and advantage trees of other sizes (:func:`sweep_student`)."""
    from ..peers import CART

    out: dict[str, list] = {"CART": [], "VIPER": [], "Q-BSP": []}
    for budget in size["cart_sweep"] if data is not None else ():
        cart = CART(budget, seed).fit(data.S_train, data.Q_train)
        out["CART"].append({"budget": budget, "leaves": cart.n_leaves,
                            **play(env_id, cart, size, seed)})
    for budget in size["viper_sweep"].get(env_id, ()):
        tree = viper(env_id, max_leaf_nodes=budget, iterations=size["iterations"],
                     batch_size=size["batch"], seed=seed, eval_episodes=size["select_episodes"])
        out["VIPER"].append({"budget": budget, "leaves": int(tree.get_n_leaves()),
                             **play(env_id, TreePolicy(tree, n_actions), size, seed)})
        log(f"gameplay: {env_id} VIPER sweep {budget}: {out['VIPER'][-1]['mean']:.1f}")
    for value_leaves, advantage_leaves in size["qbsp_sweep"].get(env_id, ()):
        est = sweep_student(n_actions, seed, size, value_leaves, advantage_leaves)
        student, _ = distill(env_id, estimator=est, iterations=size["iterations"],
                             batch_size=size["batch"], test_size=size["test_size"],
                             eval_episodes=size["select_episodes"], seed=seed, progress=False)
        out["Q-BSP"].append({"budget": [value_leaves, advantage_leaves],
                             "leaves": int(student.get_n_leaves()),
                             **play(env_id, student, size, seed)})
        log(f"gameplay: {env_id} Q-BSP sweep {value_leaves}+{advantage_leaves}: "
            f"{out['Q-BSP'][-1]['mean']:.1f}")
    return out


def single_env_rollout(env_id: str, oracle, n_steps: int, seed: int) -> np.ndarray:
    """``n_steps`` oracle-labelled states of one environment stepped alone, one oracle call
    per state: how :class:`~sklearn_qbsp.rl.rollouts.RolloutStream` collected before it ran
    on gymnasium's vector API, kept here as the baseline of the throughput table."""
    from sklearn_qbsp.rl.envs import make_env

    env = make_env(env_id)
    state, _ = env.reset(seed=seed)
    episode = 0
    S, Q = [], []
    for _ in range(n_steps):
        q = np.asarray(oracle(state[None, :]))[0]
        S.append(state)
        Q.append(q)
        state, _, terminated, truncated, _ = env.step(int(q.argmax()))
        if terminated or truncated:
            episode += 1
            state, _ = env.reset(seed=seed + episode)
    env.close()
    return np.asarray(Q)


def environment_alone(env_id: str, n_envs: int, n_steps: int, seed: int) -> float:
    """Transitions per second of ``n_envs`` copies stepped with random actions and no oracle:
    about what the environment's own step costs in this process."""
    from sklearn_qbsp.rl.rollouts import SeededEpisodes

    episodes = SeededEpisodes(env_id, n_envs, seed, None)
    rng = np.random.default_rng(seed)
    n_actions = int(episodes.envs.single_action_space.n)
    start = time.perf_counter()
    for _ in range(-(-n_steps // n_envs)):
        episodes.step(rng.integers(n_actions, size=n_envs))
    seconds = time.perf_counter() - start
    episodes.close()
    return n_envs * -(-n_steps // n_envs) / seconds


def rollout_throughput(size: dict[str, Any]) -> dict[str, Any]:
    """Oracle-labelled transitions per second: one environment with one oracle call per
    state against :class:`~sklearn_qbsp.rl.rollouts.RolloutStream` (``N_ENVS`` copies, one
    oracle call per vector step), alternated ``rollout_repeats`` times in this process."""
    from sklearn_qbsp.rl import load_oracle
    from sklearn_qbsp.rl.rollouts import N_ENVS, RolloutStream

    out: dict[str, Any] = {"n_envs": N_ENVS, "envs": {}, "unavailable": {}}
    n = size["rollout_steps"]
    for env_id in size["rollout_envs"]:
        try:
            oracle = load_oracle(env_id)
            RolloutStream(env_id, oracle, seed=0).batch(100)  # imports and first calls
        except (ImportError, ModuleNotFoundError, FileNotFoundError, ValueError) as exc:
            out["unavailable"][env_id] = f"{type(exc).__name__}: {exc}"
            continue
        single, vector, alone = [], [], []
        for r in range(size["rollout_repeats"]):
            start = time.perf_counter()
            single_env_rollout(env_id, oracle, n, seed=r)
            single.append(n / (time.perf_counter() - start))
            start = time.perf_counter()
            RolloutStream(env_id, oracle, seed=r).batch(n)
            vector.append(n / (time.perf_counter() - start))
            alone.append(environment_alone(env_id, N_ENVS, n, seed=r))
        out["envs"][env_id] = {"single": single, "vector": vector, "environment_alone": alone,
                               "ratio": [v / s for v, s in zip(vector, single, strict=True)],
                               "ratio_alone": [a / s for a, s in zip(alone, single,
                                                                      strict=True)]}
        log(f"gameplay: {env_id} rollouts {np.median(single):.0f} -> "
            f"{np.median(vector):.0f} transitions/s")
    return out


def rollout_table(rollouts: dict[str, Any], size: dict[str, Any]) -> str:
    """Transitions per second of both collectors, and their ratio, per environment."""
    rows = [[env_id, mean_std(r["single"], ".0f"), mean_std(r["vector"], ".0f"),
             mean_std(r["ratio"], ".2f"), mean_std(r["environment_alone"], ".0f"),
             mean_std(r["ratio_alone"], ".2f")] for env_id, r in rollouts["envs"].items()]
    rows += [[env_id, "unavailable", reason, "", "", ""]
             for env_id, reason in rollouts["unavailable"].items()]
    return (markdown_table(["environment", "one env, one oracle call per state (/s)",
                            f"RolloutStream, {rollouts['n_envs']} envs (/s)", "ratio",
                            "the environment alone, random actions, no oracle (/s)",
                            "alone / one env"], rows)
            + f"\n\n{size['rollout_steps']:,} transitions of the shipped oracle acting, "
            "labelling included, per collector and repeat; the collectors alternate "
            f"{size['rollout_repeats']} times in one process (mean +- std over repeats). The "
            "environment alone is the same copies stepped with random actions and no oracle "
            "call: about what stepping the environment costs in this process, so its ratio to "
            "the one-environment collector is about the most a collector that steps it here "
            "can gain (random play ends episodes sooner than the oracle's, so it counts more "
            "resets).")


def iterate_shortfall(history: list[dict]) -> float:
    """How far distill's last iterate's return is below its best one's, as a share of the
    best's magnitude (returns can be negative)."""
    returns = [h["mean_return"] for h in history]
    best, last = max(returns), returns[-1]
    return (best - last) / abs(best) if best != 0 else 0.0


def iterate_table(envs: dict[str, Any]) -> str:
    """Per seed, the return of distill's last iterate against its best one (each iterate's
    return is distill's own evaluation, ``select_episodes`` episodes)."""
    rows = []
    for env_id, env in envs.items():
        row = env["models"].get(QBSP_DISTILL)
        if row is None:
            continue
        for seed, extra in zip(env["seeds"], row["extra"], strict=True):
            returns = [h["mean_return"] for h in extra["history"]]
            rows.append([env_id, seed, ", ".join(f"{r:.1f}" for r in returns),
                         f"{max(returns):.2f}", f"{returns[-1]:.2f}",
                         f"{100 * iterate_shortfall(extra['history']):.1f}%"])
    return markdown_table(["environment", "seed", "return per iterate", "best", "last",
                           "last below best"], rows)


def aper_table(envs: dict[str, Any]) -> str:
    """Rows: models; per environment, APER (mean ± std over seeds) and leaves."""
    names: list[str] = []
    for entry in envs.values():
        names += [n for n in entry["models"] if n not in names]
    header = ["Model"]
    for env_id, entry in envs.items():
        header += [f"{env_id} APER ({len(entry['seeds'])} seed(s))", f"{env_id} leaves"]
        if env_id == "CartPole-v1":
            header.insert(len(header) - 1, f"CartPole-v1 APER @ {THESIS_CAP}-step cap")
    rows = []
    for name in names:
        row: list[Any] = [name]
        for env_id, entry in envs.items():
            r = entry["models"].get(name)
            if r is None:
                row += ["n/a", "n/a"] + (["n/a"] if env_id == "CartPole-v1" else [])
                continue
            row.append(mean_std(r["mean"], ".2f"))
            if env_id == "CartPole-v1":
                row.append(mean_std(r["mean_cap200"], ".2f"))
            leaves = [v for v in r["leaves"] if v is not None]
            row.append(mean_std(leaves, ".0f") if leaves else "")
        rows.append(row)
    return markdown_table(header, rows)


def sweep_table(envs: dict[str, Any]) -> str:
    """Every leaf-sweep point, and per method the fewest leaves whose APER reaches the
    environment's reward threshold (gymnasium's registry)."""
    import gymnasium as gym

    rows = []
    for env_id, entry in envs.items():
        threshold = gym.spec(env_id).reward_threshold
        for name, points in entry["sweeps"].items():
            pts = sorted(points, key=lambda p: p["leaves"])
            if not pts:
                continue
            reach = [p["leaves"] for p in pts
                     if threshold is not None and p["mean"] >= threshold]
            rows.append([env_id, name, ", ".join(f"{p['leaves']}: {p['mean']:.1f}" for p in pts),
                         "n/a" if threshold is None else f"{threshold:g}",
                         str(reach[0]) if reach else "none of these"])
    return markdown_table(["environment", "method", "leaves: APER", "reward threshold",
                           "fewest leaves reaching it"], rows)


def thesis_table() -> str:
    """Thesis table 4.7, quoted."""
    rows = [[name, f"{cp:.2f}", f"{mc:.2f}", "quoted, thesis; its own DQN; CartPole capped "
             f"at {THESIS_CAP} steps"] for name, (cp, mc) in THESIS.items()]
    return markdown_table(["Model", "CartPole APER", "MountainCar APER", "Source"], rows)


def notes(size: dict[str, Any], envs: dict[str, Any], ctx: Context,
          skipped: dict[str, str]) -> str:
    """Protocol and caveats."""
    lines = [
        f"- APER: mean return over {size['episodes']} greedy episodes per seed (episode seeds "
        "10,000,000 + 1,000 seed + k, used by no model to pick an iterate); mean ± sample std "
        "over the seeds' APERs. Per-episode standard deviations are in the JSON. Episode caps "
        "are gymnasium's (CartPole-v1: 500); CartPole is also played at the thesis' "
        f"{THESIS_CAP}-step cap, the cap of its table 4.7.",
        f"- Q-BSP (distill): `distill(env_id, seed=seed)`: {size['iterations']} DAgger "
        f"iterations of {size['batch']:,} steps, the best iterate by return over "
        f"{size['select_episodes']} episodes of its own seeds. VIPER: {size['iterations']} "
        f"iterations of {size['batch']:,} steps (the first played by the oracle, the others "
        "by the previous tree), resampled with probability proportional to max_a Q - min_a Q, "
        "`DecisionTreeClassifier(max_leaf_nodes=<Q-BSP's leaves>)`, best iterate by return "
        f"over {size['select_episodes']} episodes of its own seeds.",
        "- The other rows are the fidelity suite's models, on "
        f"{', '.join(size['peer_envs'])} (trained on "
        f"{size['fidelity']['n_train']:,} oracle transitions, no DAgger) played greedily on "
        "their predicted Q-values. Leaves are summed over per-action models (AMF: over all "
        "trees of all forests).",
    ]
    if not ctx.quick:
        lines.append("- Leaf sweeps (the plot and the sweep table, first seed): CART at total "
                     "budgets "
                     f"{', '.join(map(str, size['cart_sweep']))}; VIPER at "
                     + "; ".join(f"{', '.join(map(str, budgets))} leaves on {env_id}"
                                 for env_id, budgets in size["viper_sweep"].items())
                     + "; Q-BSP distilled with other value+advantage tree sizes on "
                     + ", ".join(size["qbsp_sweep"]) + " (the default student's settings, "
                     "other tree sizes).")
    else:
        lines.append("- **Quick run**: CartPole only, 2 short iterations, 10 episodes, one "
                     "seed; the figures only check that the suite works.")
    lines += [f"- {env_id} not run: {reason}" for env_id, reason in skipped.items()]
    return "\n".join(lines) + "\n"


def figure(envs: dict[str, Any]):
    """APER against leaves (log scale), one panel per environment."""
    fig, axes = new_figure(1, len(envs), figsize=(5.5 * len(envs), 4.2), squeeze=False)
    markers = "osD^v<>ph*X"
    for ax, (env_id, entry) in zip(axes[0], envs.items(), strict=True):
        i = 0
        for name, r in entry["models"].items():
            mean = float(np.mean(r["mean"]))
            leaves = [v for v in r["leaves"] if v is not None]
            if not leaves:
                ax.axhline(mean, color="k", ls="--", lw=1, label=f"{name}: {mean:.1f}")
                continue
            ax.errorbar(float(np.mean(leaves)), mean,
                        yerr=float(np.std(r["mean"], ddof=1)) if len(r["mean"]) > 1 else None,
                        marker=markers[i % len(markers)], ls="none", ms=7, capsize=3,
                        label=name)
            i += 1
        for name, points in entry["sweeps"].items():
            if points:
                pts = sorted(points, key=lambda p: p["leaves"])
                ax.plot([p["leaves"] for p in pts], [p["mean"] for p in pts], ls=":",
                        marker=".", label=f"{name} leaf sweep (first seed)")
        ax.set_xscale("log")
        ax.set_xlabel("leaves (summed over per-action models)")
        ax.set_ylabel("APER")
        ax.set_title(env_id)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig
