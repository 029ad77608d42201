"""Formal verification time against horizon, for Q-BSP and VIPER CartPole policies.

The property is VIPER's: from every initial state in [-0.05, 0.05]^4 the pole angle stays
within 0.1 rad at every step, proved twice: on CartPole's Euler step linearised about the
upright equilibrium (:func:`sklearn_qbsp.verify.cartpole_linear`) and on gymnasium's real
step (``bounded_safety(..., dynamics="cartpole")``: the linear step plus a rigorous bound of
the rest, so the proof is about ``CartPoleEnv.step``), side by side. For every seed the suite
distils the package's default CartPole student (``distill(..., iterations=6)``, 44 leaves, as
:mod:`benchmarks.cartpole_proof` does), the same student with ``leaf_model="linear"`` (affine
leaves, verified exactly as such), a verification-guided student whose rounds first sample
rollouts of the real environment far past the proved horizon (:data:`GUIDED_CARTPOLE`,
each round's proof limited to :data:`GUIDED_LIMIT` seconds), and
fits VIPER's decision-tree policy
(:func:`benchmarks.peers.viper`) at a small and at the student's leaf count, then proves
horizon after horizon with one incremental :func:`~sklearn_qbsp.verify.bounded_safety` call
limited to :data:`TIME_LIMIT` seconds per dynamics. Reported per policy and dynamics: the
time to prove horizon 10, the longest horizon proved within the limit (or the first
counterexample); per policy, the first violation among sampled rollouts of the linear
dynamics, the return in the real environment, and :data:`REAL_ROLLOUTS` rollouts of
gymnasium's (vectorised) CartPole from the initial box to the horizon proved on the real
step, which must never break the bound. The default and the sampled-guided students are
proved once more on the real step by the chained search (``method="chained"``, for
:data:`CHAINED_LIMIT` seconds), which restarts the piecewise search from certified hulls and
reaches further; its horizons are checked by the same rollouts.

Mountain Car, the thesis' second environment: per seed, the package's default MountainCar
student (``distill("MountainCar-v0", seed=seed)``), the verification-guided one
(``distill(..., verify=VerifyGoal(horizon=200))``: counterexamples fed back until the
property is proved or :data:`GUIDED_ROUNDS` refits are spent) and VIPER at the default
student's leaf count are checked
with :func:`~sklearn_qbsp.verify.mountain_car_reach`: from every initial position of the
environment's reset range (velocity 0) the car reaches the goal within :data:`MC_HORIZON`
steps of gymnasium's real step, or a counterexample, replayed in gymnasium, says how many steps
that start needs.

The thesis' 492 s for an 8-step property and VIPER's 1.5 s for 10 steps on a 3-node tree are
quoted as published: other policies, other machines.

Unbounded proofs: per policy, :func:`~sklearn_qbsp.verify.cartpole_invariant` searches an
inductive invariant of grid cells on the real step for :data:`INVARIANT_LIMIT` seconds
(``INVARIANT_SEARCH``'s grid): an invariant, the horizon its rounds proved, or a
counterexample replayed in gymnasium, each checked by rollouts of the vectorised CartPole.

Quick mode: one seed, a 2-iteration student of 1,000-step batches, VIPER at 8 leaves only, a
10 s limit.
"""

from __future__ import annotations

import inspect

import numpy as np
from sklearn.tree import DecisionTreeClassifier

from sklearn_qbsp.rl import VerifyGoal, distill
from sklearn_qbsp.rl.distillation import default_student
from sklearn_qbsp.rl.evaluate import evaluate_policy
from sklearn_qbsp.verify import (
    as_policy,
    bounded_safety,
    cartpole_invariant,
    cartpole_linear,
    sampled_violation,
)

from .._common import Context, log, markdown_table, mean_std
from ..peers import TreePolicy, viper

ENV = "CartPole-v1"
INIT = np.array([[-0.05, 0.05]] * 4)
ANGLE, BOUND = 2, 0.1
TIME_LIMIT = 60.0
#: The dynamics every policy is verified on: the linearised step, then the real one.
DYNAMICS = ("linear", "cartpole")
DYNAMICS_NAME = {"linear": "linearised", "cartpole": "real"}
MAX_HORIZON = 200
MC_ENV = "MountainCar-v0"
#: Steps the Mountain Car reach property allows: MountainCar-v0's time limit.
MC_HORIZON = 200
#: Refits a verification-guided student may spend on counterexamples.
GUIDED_ROUNDS = 5
#: The sampled-guided CartPole student's goal: a horizon the real-step proof reaches within
#: the time limit, and sampled rollouts far past it (CartPole's episodes are 500 steps), which
#: teach the student the margin a longer proof needs (user guide, *Sampled rounds*).
GUIDED_CARTPOLE = {"horizon": 25, "samples": 5000, "sample_horizon": 500}
GUIDED_CARTPOLE_QUICK = {"horizon": 5, "samples": 500, "sample_horizon": 50}
#: Seconds each proof of the sampled-guided CartPole rounds may take (full size): four times
#: the proof tables' limit. A round's proof to its horizon took most of 60 s on a quiet
#: machine, so that a busy one timed it out and chose another student than a quiet one did.
GUIDED_LIMIT = 240.0
#: Seconds of the chained search (``bounded_safety(..., method="chained")``, its default
#: segments and hulls) on the real step, for the Q-BSP students in :data:`CHAINED`.
CHAINED_LIMIT = 240.0
#: The policies also proved by the chained search (name prefixes): the default and the
#: sampled-guided students (its time limit is four times the others').
CHAINED = ("QBSP (default student)", "QBSP (guided")
#: Real-environment rollouts that check every real-dynamics proof, to its proved horizon.
REAL_ROLLOUTS = 100_000
#: Seconds of the invariant search (:func:`~sklearn_qbsp.verify.cartpole_invariant`) per
#: policy on the real step, and its grid: cells of 1/16 in the cart's coordinates, 1/128 in
#: the angle, 1/64 in its rate, pushed 4 steps per round.
INVARIANT_LIMIT = 10.0
INVARIANT_SEARCH = {"cell": [1 / 16, 1 / 16, 1 / 128, 1 / 64], "steps": 4}
QUOTED = [
    ["QBSP tree (thesis, quoted)", "45", "8 steps proved in about 492 s", "", "", ""],
    ["VIPER (paper, quoted)", "3 nodes", "10 steps proved in 1.5 s", "", "", ""],
]


def _proof(policy, dynamics: str, limit: float, method: str = "pieces") -> dict:
    """One incremental bounded_safety call to :data:`MAX_HORIZON`, summarised."""
    A, B, forces = cartpole_linear()
    result = bounded_safety(policy, A, B, forces, INIT, ANGLE, BOUND, MAX_HORIZON,
                            timeout=limit, dynamics=dynamics, method=method)
    cumulative = result.cumulative_times.tolist()
    reached = result.proved_horizon
    return {"status": result.status, "proved_horizon": reached,
            "cumulative_seconds": cumulative,
            "horizon10_seconds": cumulative[9] if reached >= 10 else None,
            "violation_step": result.violation_step, "reason": result.reason,
            "seconds": result.time, "stats": result.stats}


def _measure(name: str, model, leaves: int, seed: int, limit: float, quick: bool) -> dict:
    """Verification figures of one policy, on the linear and on the real dynamics (and by
    the chained search on the real step, for the policies in :data:`CHAINED`)."""
    A, B, forces = cartpole_linear()
    log(f"verify {name} ({leaves} leaves) seed {seed}")
    policy = as_policy(model)
    row = {"policy": name, "seed": seed, "leaves": leaves}
    for dynamics in DYNAMICS:
        row[dynamics] = _proof(policy, dynamics, limit)
    player = TreePolicy(model, 2) if isinstance(model, DecisionTreeClassifier) else model
    mean_return, _ = evaluate_policy(ENV, player, n_episodes=10 if quick else 50,
                                     seed=50_000 + seed)
    row["sampled_violation"] = sampled_violation(
        policy, A, B, forces, INIT, ANGLE, BOUND, n_samples=20_000 if quick else 100_000,
        steps=MAX_HORIZON, seed=seed)[0]
    row["return"] = mean_return
    proved = row["cartpole"]["proved_horizon"]
    row["real_rollouts"] = real_rollouts(policy, proved, 10_000 if quick else REAL_ROLLOUTS,
                                         seed) if proved > 0 else None
    if name.startswith(CHAINED):
        chained = _proof(policy, "cartpole", limit if quick else CHAINED_LIMIT, "chained")
        log(f"verify {name} seed {seed}: chained search proved {chained['proved_horizon']} "
            f"steps ({chained['status']}, {chained['seconds']:.0f} s)")
        proved = chained["proved_horizon"]
        chained["real_rollouts"] = real_rollouts(
            policy, proved, 10_000 if quick else REAL_ROLLOUTS, seed) if proved > 0 else None
        row["chained"] = chained
    row["invariant"] = _invariant(policy, 3.0 if quick else INVARIANT_LIMIT, seed, quick)
    return row


def _invariant(policy, limit: float, seed: int, quick: bool) -> dict:
    """The grid-cell invariant search on the real step, its horizon checked by rollouts."""
    found = cartpole_invariant(policy, INIT, BOUND, ANGLE, timeout=limit, **INVARIANT_SEARCH)
    horizon = (MAX_HORIZON if found.status == "invariant"
               else int(found.proved_horizon))
    return {"status": found.status, "proved_horizon": found.proved_horizon,
            "cells": found.n_cells, "rounds": found.rounds, "boxes": found.boxes,
            "seconds": found.time, "reason": found.reason,
            "violation_step": found.violation_step,
            "rollouts": real_rollouts(policy, horizon, 2_000 if quick else 20_000, seed)
            if horizon > 0 else None}


def _invariant_table(rows: list[dict]) -> str:
    table = []
    for r in rows:
        inv = r["invariant"]
        verdict = {"invariant": "invariant (every horizon)",
                   "horizon": f"proved to horizon {inv['proved_horizon']}",
                   "counterexample": f"counterexample at step {inv['violation_step']}",
                   "unknown": "unknown"}[inv["status"]]
        table.append([r["policy"], str(r["seed"]), verdict, str(inv["cells"]),
                      f"{inv['seconds']:.1f}", inv["reason"],
                      _rollout_outcome(inv["rollouts"])])
    return markdown_table(["policy", "seed", "result", "cells", "seconds",
                           "where the search stopped", "real rollouts to that horizon"],
                          table)


def _chained_table(rows: list[dict], limit: float) -> str:
    """Per policy proved by the chained search: how far it got and how fast, beside the
    plain search's reach on the same step, and the rollouts that check it."""
    defaults = inspect.signature(bounded_safety).parameters
    table = []
    for r in rows:
        chained = r.get("chained")
        if chained is None:
            continue
        times = chained["cumulative_seconds"]
        at = [f"{times[h - 1]:.1f}" if len(times) >= h else "" for h in (50, 100)]
        table.append([r["policy"], str(r["seed"]), str(r["leaves"]), _outcome(chained),
                      *at, str(r["cartpole"]["proved_horizon"]),
                      f"{chained['stats'].get('segments', 0)} / "
                      f"{chained['stats'].get('hulls', 0)}",
                      _rollout_outcome(chained["real_rollouts"])])
    return (markdown_table(["policy", "seed", "leaves", f"longest horizon within {limit:.0f} s",
                            "seconds to 50", "seconds to 100",
                            "plain search's horizon (other limit)", "segments / hulls",
                            "real rollouts to that horizon"], table)
            + f"\n\nThe chained search (``bounded_safety(..., dynamics=\"cartpole\", "
            f"method=\"chained\")``, {defaults['segment'].default}-step segments from "
            f"{defaults['parts'].default} hulls each) restarts the piecewise search from "
            "certified hulls of its pieces, and splits a hull that may break the bound in "
            "two; past the first segment, a step no split of the hulls proves is unknown, "
            "and the reason names the hull. The hulls column counts every hull searched, "
            "refined ones included.")


def real_rollouts(policy, horizon: int, n_samples: int, seed: int) -> dict:
    """Rollouts of gymnasium's vectorised CartPole (``CartPoleVectorEnv``: the equations of
    ``CartPoleEnv.step`` on arrays) from ``n_samples`` initial states uniform in ``INIT``,
    ``horizon`` steps, the policy acting on the float32 observations: how many leave the
    bound, and the largest ``|theta|`` seen. A real-dynamics proof to ``horizon`` says none."""
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    from sklearn_qbsp.verify import policy_greedy_actions

    env = CartPoleVectorEnv(num_envs=n_samples, max_episode_steps=horizon + 1)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    env.state = rng.uniform(INIT[:, 0], INIT[:, 1], size=(n_samples, 4)).T.copy()
    broken = np.abs(env.state[ANGLE]) > BOUND
    worst = float(np.abs(env.state[ANGLE]).max())
    for _ in range(horizon):
        obs = env.state.T.astype(np.float32).astype(np.float64)
        env.step(policy_greedy_actions(policy, obs).astype(np.int64))
        # A copy that broke the bound stays counted even if the env resets it later.
        theta = np.abs(env.state[ANGLE])
        broken |= theta > BOUND
        worst = max(worst, float(theta[~broken].max(initial=0.0)))
    env.close()
    return {"horizon": horizon, "n_samples": n_samples, "violations": int(broken.sum()),
            "max_abs_angle": worst}


def _policies(seed: int, quick: bool):
    """(name, policy, leaves) of the policies verified for one seed."""
    iterations, batch, episodes = (2, 1000, 5) if quick else (6, 5000, 20)
    student, _ = distill(ENV, iterations=iterations, batch_size=batch, progress=False,
                         eval_episodes=episodes, seed=seed)
    yield "QBSP (default student)", student, student.get_n_leaves()
    linear = default_student(2, seed, iterations * batch).set_params(leaf_model="linear")
    linear, _ = distill(ENV, estimator=linear, iterations=iterations, batch_size=batch,
                        progress=False, eval_episodes=episodes, seed=seed)
    yield "QBSP (linear leaves)", linear, linear.get_n_leaves()
    goal = GUIDED_CARTPOLE_QUICK if quick else GUIDED_CARTPOLE
    guided, history = distill(ENV, iterations=iterations, batch_size=batch, progress=False,
                              eval_episodes=episodes, seed=seed,
                              verify=VerifyGoal(**goal, max_rounds=GUIDED_ROUNDS,
                                                timeout=TIME_LIMIT if quick else GUIDED_LIMIT))
    result = history.verification
    log(f"verify CartPole seed {seed}: sampled-guided distill {result.status} after "
        f"{len(result.rounds)} rounds ({', '.join(r['status'] for r in result.rounds)})")
    yield (f"QBSP (guided, sampled to {goal['sample_horizon']} steps)", guided,
           guided.get_n_leaves())
    for leaves in ((8,) if quick else (8, student.get_n_leaves())):
        tree = viper(ENV, max_leaf_nodes=leaves, iterations=iterations, batch_size=batch,
                     eval_episodes=episodes, seed=seed)
        yield f"VIPER (max_leaf_nodes={leaves})", tree, tree.get_n_leaves()


def _mc_policies(seed: int, quick: bool, limit: float):
    """(name, model) of the Mountain Car policies checked for one seed."""
    iterations, batch, episodes = (2, 1000, 5) if quick else (8, 5000, 20)
    student, _ = distill(MC_ENV, iterations=iterations, batch_size=batch, progress=False,
                         eval_episodes=episodes, seed=seed)
    yield "QBSP (default student)", student, None
    guided, history = distill(MC_ENV, iterations=iterations, batch_size=batch, progress=False,
                              eval_episodes=episodes, seed=seed,
                              verify=VerifyGoal(horizon=MC_HORIZON, timeout=limit,
                                                max_rounds=GUIDED_ROUNDS))
    result = history.verification
    log(f"verify Mountain Car seed {seed}: guided distill {result.status} with iterate "
        f"{result.chosen_iteration} after {len(result.screened)} screened, "
        f"{result.chosen_round} refit(s)")
    guide = {"status": result.status, "chosen_iteration": result.chosen_iteration,
             "refits": result.chosen_round, "screened": result.screened,
             "iterate_returns": [h["mean_return"] for h in history if h["acting"] != "guided"],
             "refit_returns": [h["mean_return"] for h in history if h["acting"] == "guided"]}
    yield "QBSP (verification-guided distill)", guided, guide
    tree = viper(MC_ENV, max_leaf_nodes=student.get_n_leaves(), iterations=iterations,
                 batch_size=batch, eval_episodes=episodes, seed=seed)
    yield f"VIPER (max_leaf_nodes={student.get_n_leaves()})", tree, None


def _reach(name: str, model, guide: dict | None, seed: int, limit: float,
           quick: bool) -> dict:
    """The reach check of one Mountain Car policy, its counterexample's replay and its
    return; ``guide``, how a guided distillation ended, is kept with it."""
    from sklearn_qbsp.rl import load_oracle
    from sklearn_qbsp.verify import mountain_car_reach, mountain_car_rollout

    policy = as_policy(model)
    leaves = int(model.get_n_leaves())
    log(f"verify {name} ({leaves} leaves) seed {seed}: Mountain Car reach")
    result = mountain_car_reach(policy, MC_HORIZON, timeout=limit, seed=seed)
    row = {"policy": name, "seed": seed, "leaves": leaves, "status": result.status,
           "seconds": result.time, "reached_by": result.reached_by, "pieces": result.pieces,
           "reason": result.reason, "guide": guide}
    if result.status == "counterexample":
        start = float(result.initial_state[0])
        # How many steps that start needs: the same policy played past the horizon.
        _, _, needed = mountain_car_rollout(policy, start, 10 * MC_HORIZON)
        row.update(initial_position=start, steps_needed=needed)
    player = TreePolicy(model, 3) if isinstance(model, DecisionTreeClassifier) else model
    episodes = 10 if quick else 100
    row["return"] = evaluate_policy(MC_ENV, player, n_episodes=episodes,
                                    seed=50_000 + seed)[0]
    row["oracle_return"] = evaluate_policy(MC_ENV, load_oracle(MC_ENV), n_episodes=episodes,
                                           seed=50_000 + seed)[0]
    return row


def _reach_table(rows: list[dict]) -> str:
    """Per policy: the verdict per seed (proof time and the step by which every start has
    arrived, or the counterexample's start and the steps it needs) and the returns."""
    table = []
    for name in dict.fromkeys(r["policy"] for r in rows):
        mine = [r for r in rows if r["policy"] == name]
        verdicts = []
        for r in mine:
            if r["status"] == "proved":
                verdicts.append(f"proved in {r['seconds']:.1f} s, all arrived by step "
                                f"{r['reached_by']}")
            elif r["status"] == "counterexample":
                needed = r["steps_needed"]
                verdicts.append(f"counterexample: start {r['initial_position']:.4f} needs "
                                f"{needed if needed is not None else '> 2000'} steps "
                                f"({r['seconds']:.1f} s)")
            else:
                verdicts.append(f"unknown after {r['seconds']:.1f} s, {r['pieces']:,} pieces "
                                f"({r['reason']})")
        table.append([name, mean_std([r["leaves"] for r in mine], ".0f"),
                      "; ".join(verdicts), mean_std([r["return"] for r in mine], ".2f"),
                      mean_std([r["oracle_return"] for r in mine], ".2f")])
    return (markdown_table(["policy", "leaves", f"goal within {MC_HORIZON} steps from every "
                            "start in [-0.6, -0.4] (per seed)", "return",
                            "shipped oracle's return, same episodes"], table)
            + "\n\nReal dynamics (gymnasium's MountainCarEnv step, cos(3x) and the clipping), "
            "velocity 0 at the start; a counterexample is replayed in gymnasium, and its start "
            "is played on to say how many steps it needs.")


def _guided_table(rows: list[dict]) -> str:
    """Per guided run: the loop's iterates' returns, the iterate returned, the screen's
    checks and the refits."""
    table = []
    for r in rows:
        guide = r["guide"]
        if guide is None:
            continue
        screened = ", ".join(f"{x['iteration']}: {x['status']}" for x in guide["screened"])
        table.append([r["seed"], " ".join(f"{v:.1f}" for v in guide["iterate_returns"]),
                      guide["status"], guide["chosen_iteration"], screened or "none",
                      guide["refits"],
                      " ".join(f"{v:.1f}" for v in guide["refit_returns"]) or "none",
                      f"{r['return']:.2f}"])
    return (markdown_table(["seed", "iterates' returns (distill's episodes, iterate 0 first)",
                            "status", "iterate returned", "other iterates screened",
                            "refits", "refits' returns", "return"], table)
            + "\n\nThe iterate with the best return is verified first; if it is not proved, "
            "the screen checks the others, best return first, and a refit on counterexamples "
            "follows only if none is proved.")


def _figure(rows: list[dict], limit: float, chained_limit: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    colours = {}
    for row in rows:
        colour = colours.setdefault(row["policy"], f"C{len(colours)}")
        curves = [(row[dynamics], DYNAMICS_NAME[dynamics], style)
                  for dynamics, style in zip(DYNAMICS, ("-", "--"), strict=True)]
        if "chained" in row:
            curves.append((row["chained"], "real, chained", "-."))
        for proof, what, style in curves:
            times = proof["cumulative_seconds"]
            label = f"{row['policy']}, {what}" if row["seed"] == rows[0]["seed"] else None
            ax.plot(np.arange(1, len(times) + 1), np.maximum(times, 1e-3), color=colour,
                    linestyle=style, label=label)
    ax.axhline(limit, color="grey", linestyle=":", label=f"{limit:.0f} s limit")
    if chained_limit != limit and any("chained" in row for row in rows):
        ax.axhline(chained_limit, color="black", linestyle=":",
                   label=f"{chained_limit:.0f} s limit (chained)")
    ax.set_yscale("log")
    ax.set_xlabel("horizon (steps proved)")
    ax.set_ylabel("cumulative solver time (s)")
    ax.set_title(f"{ENV}: |theta| <= {BOUND} from [-0.05, 0.05]^4, linearised and real")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _rollout_outcome(check: dict | None) -> str:
    if check is None:
        return "nothing proved"
    return (f"{check['violations']} of {check['n_samples']:,} to step {check['horizon']} "
            f"(max abs theta {check['max_abs_angle']:.4f})")


def _outcome(result: dict) -> str:
    if result["status"] == "counterexample":
        return f"counterexample at step {result['violation_step']}"
    if result["status"] == "proved":
        return f"proved all {MAX_HORIZON}"
    if result["reason"] == "timeout":
        return f"{result['proved_horizon']} (time limit)"
    return f"{result['proved_horizon']} (unknown: {result['reason']})"


def run(ctx: Context) -> dict:
    limit = 10.0 if ctx.quick else TIME_LIMIT
    rows = [_measure(name, policy, leaves, seed, limit, ctx.quick)
            for seed in ctx.seeds for name, policy, leaves in _policies(seed, ctx.quick)]
    table = []
    for name in dict.fromkeys(r["policy"] for r in rows):
        mine = [r for r in rows if r["policy"] == name]
        for dynamics in DYNAMICS:
            h10 = [r[dynamics]["horizon10_seconds"] for r in mine]
            proved10 = sum(t is not None for t in h10)
            table.append([
                name, DYNAMICS_NAME[dynamics], mean_std([r["leaves"] for r in mine], ".0f"),
                f"{proved10}/{len(mine)} proved, "
                f"{mean_std([t for t in h10 if t is not None], '.2f')} s"
                if proved10 else "not proved",
                "; ".join(_outcome(r[dynamics]) for r in mine),
                ", ".join(str(r["sampled_violation"] or f"none in {MAX_HORIZON}")
                          for r in mine) if dynamics == "linear" else
                ", ".join(_rollout_outcome(r["real_rollouts"]) for r in mine),
                mean_std([r["return"] for r in mine], ".1f") if dynamics == "linear" else "",
            ])
    header = ["policy", "dynamics", "leaves", "horizon 10",
              f"longest horizon within {limit:.0f} s",
              "sampled rollouts: linearised, first violation (step); real, violations to "
              "the proved horizon", "return (real CartPole)"]
    quoted = [[q[0], "linearised", *q[1:]] for q in QUOTED]
    tables = {f"Verification time, {len(ctx.seeds)} seeds (values per seed)":
              markdown_table(header, table + quoted)}
    data = {"rows": rows, "time_limit": limit, "max_horizon": MAX_HORIZON,
            "dynamics": list(DYNAMICS),
            "property": {"init_box": INIT.tolist(), "angle_index": ANGLE, "bound": BOUND}}
    chained_limit = limit if ctx.quick else CHAINED_LIMIT
    tables[f"Longer horizons on the real step: the chained search ({chained_limit:.0f} s)"] = (
        _chained_table(rows, chained_limit))
    data["chained_time_limit"] = chained_limit
    tables["Inductive invariant of grid cells on the real step"] = _invariant_table(rows)
    reach = [_reach(name, model, guide, seed, limit, ctx.quick)
             for seed in ctx.seeds
             for name, model, guide in _mc_policies(seed, ctx.quick, limit)]
    tables["Mountain Car: reaching the goal from the whole initial range"] = _reach_table(
        reach)
    tables["Mountain Car: how each verification-guided distillation ended"] = _guided_table(
        reach)
    data["mountain_car"] = {"rows": reach, "horizon": MC_HORIZON}
    ctx.save("verify", data, tables, {"horizon": _figure(rows, limit, chained_limit)})
    return data
