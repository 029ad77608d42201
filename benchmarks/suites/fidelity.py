"""Fidelity suite: how well each model reproduces the oracle's Q-values (thesis tables 4.5/4.6).

Protocol (the thesis'): the shipped DQN oracle plays; its first ``n_train`` consecutive
transitions train every model, the next ``n_test`` test it (:func:`benchmarks.data.transitions`).
Q-BSP is the package's default student streamed through ``partial_fit`` in batches of 5,000;
the peers (:mod:`benchmarks.peers`) get the same transitions, one model per action where they
are single-output learners, and each again fitted on the student's own targets, the state
value and the action gap (:class:`benchmarks.peers.ValueGap`), so that a row differs from
Q-BSP either in the model or in the parameterisation of Q, not in both. Reported per
environment, mean ± std over the seeds: MAE and RMSE of the Q-values, leaves (summed over
per-action models), the share of test states where the model's greedy action is the
oracle's, and the fit time.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

# The package's own fidelity metrics, those distill reports, score every row alike.
from sklearn_qbsp.rl.distillation import fidelity as q_fidelity

from .._common import Context, log, markdown_table, mean_std, summary
from ..data import ENVS, transitions
from ..peers import M5P, QBSP, Peer, PeerUnavailable, QBSPLinear, fidelity_peers, weka_version

#: Sizes of a full and of a ``--quick`` run.
FULL = {"envs": ENVS, "n_train": 30_000, "n_test": 10_000, "batch": 5000, "match_m5p": True}
QUICK = {"envs": ("CartPole-v1",), "n_train": 5_000, "n_test": 2_000, "batch": 2500,
         "match_m5p": False}

#: Starting points of the search for M5P's leaf-matching ``-M`` (minimum instances per leaf),
#: from a calibration on seed 0's 30,000 training transitions of action 0 (CartPole -M 100
#: gave 55 leaves and -M 300 gave 16; MountainCar -M 100 gave 69).
M5P_START = {"CartPole-v1": 220, "MountainCar-v0": 300, "Acrobot-v1": 300}
#: Leaf counts within this fraction of the target end the search.
M5P_TOLERANCE = 0.2

#: Rows quoted from the thesis (its own DQN oracles, so a different Q scale): MAE, RMSE, leaves.
THESIS = {
    "CartPole-v1": {"FIMT-DD": (32.744, 62.862, 2195), "LMUT": (14.230, 43.847, 416),
                    "Q-BSP tree": (2.222, 3.700, 45)},
    "MountainCar-v0": {"FIMT-DD": (3.735, 5.002, 1021), "LMUT": (0.475, 1.015, 453),
                       "Q-BSP tree": (0.461, 0.984, 68)},
}
QUOTED = "quoted, thesis; its own DQN so different Q scale"


def sizes(ctx: Context) -> dict[str, Any]:
    """The sizes of this run (:data:`QUICK` or :data:`FULL`), its environments restricted by
    ``--envs``."""
    size = dict(QUICK if ctx.quick else FULL)
    size["envs"] = ctx.pick_envs(size["envs"])
    return size


#: Q-BSP students fitted in this process, by (environment, seed, sizes): the M5P leaf
#: matching and :func:`train_models` (and the gameplay suite) share one fit.
_QBSP_FITS: dict[tuple, QBSP] = {}


def fit_qbsp(env_id: str, seed: int, size: dict[str, Any]) -> QBSP:
    """The Q-BSP student streamed on the transitions of ``(env_id, seed)`` (fitted once)."""
    key = (env_id, seed, size["n_train"], size["n_test"], size["batch"])
    if key not in _QBSP_FITS:
        data = transitions(env_id, seed, size["n_train"], size["n_test"])
        _QBSP_FITS[key] = QBSP(seed, size["batch"]).fit(data.S_train, data.Q_train)
        log(f"{env_id} seed {seed}: Q-BSP fitted, {_QBSP_FITS[key].n_leaves} leaves, "
            f"{_QBSP_FITS[key].fit_seconds:.1f} s")
    return _QBSP_FITS[key]


def match_m5p(env_id: str, size: dict[str, Any], target: float, seed: int) -> dict:
    """The M5P ``-M`` whose tree on action 0 of ``seed``'s training data has about ``target``
    leaves (Q-BSP's leaves per action): at most three fits, each step moving ``-M`` by the
    ratio of leaves found to leaves wanted; the closest is kept. Chosen by leaf count on the
    training data only, never by test error. The fitted trees are cached, so the chosen one
    is not refitted.
    """
    data = transitions(env_id, seed, size["n_train"], size["n_test"])
    tried: dict[int, int] = {}
    m = M5P_START[env_id]
    for _ in range(3):
        peer = M5P(m).fit(data.S_train, data.Q_train[:, :1])
        tried[m] = peer.n_leaves
        peer.close()
        log(f"{env_id}: M5P -M {m} grows {peer.n_leaves} leaves on action 0 "
            f"(target {target:.0f})")
        if abs(peer.n_leaves - target) <= M5P_TOLERANCE * target:
            break
        m = max(4, round(m * peer.n_leaves / target))
        if m in tried:
            break
    best = min(tried, key=lambda k: abs(tried[k] - target))
    return {"min_instances": best, "target_leaves_per_action": target,
            "tried": {str(k): v for k, v in tried.items()}}


def train_models(env_id: str, seed: int, size: dict[str, Any], m5p_m: int | None = None,
                 include: tuple[str, ...] = ("cart", "cart_full", "m5p", "htr", "amf"),
                 value_gap: bool = False,
                 linear: bool = False) -> tuple[list[Peer], dict[str, str], Any]:
    """Q-BSP and the peers trained on the transitions of ``(env_id, seed)``.

    ``value_gap`` adds every peer fitted on the student's (V, gap) targets beside it;
    ``linear`` adds the student with linear leaves (:class:`benchmarks.peers.QBSPLinear`) at
    the same leaf budget.

    Returns
    -------
    models : list of Peer
        Q-BSP first, then the peers of :func:`benchmarks.peers.fidelity_peers` that could run
        (with an extra M5P at ``-M m5p_m`` when given, and the (V, gap) peers).
    unavailable : dict
        Peer name (or family) to the reason it did not run.
    data : benchmarks.data.Transitions
    """
    data = transitions(env_id, seed, size["n_train"], size["n_test"])
    qbsp = fit_qbsp(env_id, seed, size)
    models: list[Peer] = [qbsp]
    if linear:
        models.append(QBSPLinear(seed, size["batch"]).fit(data.S_train, data.Q_train))
        log(f"{env_id} seed {seed}: Q-BSP (linear leaves) fitted, {models[-1].n_leaves} "
            f"leaves, {models[-1].fit_seconds:.1f} s")
    unavailable: dict[str, str] = {}
    for peer in fidelity_peers(qbsp.n_leaves, seed, m5p_m, include, value_gap):
        start = time.perf_counter()
        try:
            peer.fit(data.S_train, data.Q_train)
        except PeerUnavailable as exc:
            unavailable[peer.name] = str(exc)
            log(f"fidelity: {peer.name} unavailable: {exc}")
            continue
        log(f"{env_id} seed {seed}: {peer.name} fitted, {peer.n_leaves} leaves, "
            f"{time.perf_counter() - start:.1f} s")
        models.append(peer)
    return models, unavailable, data


def run(ctx: Context) -> dict:
    """Fit and score every model on every environment and seed; save the tables."""
    size = sizes(ctx)
    ctx.extra_stamp["weka"] = weka_version()
    envs: dict[str, Any] = {}
    matched: dict[str, Any] = {}
    for env_id in size["envs"]:
        rows: dict[str, dict[str, list]] = {}
        unavailable: dict[str, str] = {}
        m5p_m = None
        for seed in ctx.seeds:
            log(f"fidelity: {env_id} seed {seed}")
            if m5p_m is None and size["match_m5p"] and weka_version() is not None:
                qbsp = fit_qbsp(env_id, seed, size)
                target = qbsp.n_leaves / qbsp.n_actions
                matched[env_id] = {"seed": seed, **match_m5p(env_id, size, target, seed)}
                m5p_m = matched[env_id]["min_instances"]
            models, missing, data = train_models(env_id, seed, size, m5p_m, value_gap=True,
                                                 linear=True)
            unavailable.update(missing)
            for model in models:
                s = q_fidelity(model, data.S_test, data.Q_test)
                row = rows.setdefault(model.name, {k: [] for k in
                                                   ("mae", "rmse", "agreement", "leaves",
                                                    "fit_seconds", "info")})
                for k in ("mae", "rmse", "agreement"):
                    row[k].append(s[k])
                row["leaves"].append(int(model.n_leaves))
                row["fit_seconds"].append(float(model.fit_seconds))
                row["info"].append(model.info)
                model.close()
        envs[env_id] = {"models": rows, "unavailable": unavailable,
                        "summary": {name: {k: summary(r[k]) for k in
                                           ("mae", "rmse", "agreement", "leaves",
                                            "fit_seconds")}
                                    for name, r in rows.items()}}
    data = {"sizes": {k: v for k, v in size.items()},
            "m5p_matched": matched,
            "envs": envs, "thesis": THESIS, "comparisons": comparisons(envs)}
    tables = {f"Fidelity on {env_id}": env_table(env_id, envs[env_id], ctx)
              for env_id in envs}
    tables["Where Q-BSP does not beat a peer"] = losses_table(data["comparisons"])
    tables["Notes"] = notes(size, ctx, data)
    ctx.save("fidelity", data, tables)
    return data


def _mean(values: list) -> float:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else float("nan")


def env_table(env_id: str, entry: dict, ctx: Context) -> str:
    """Markdown table of one environment: measured rows, then the thesis' quoted rows."""
    header = ["Model", "MAE", "RMSE", "Leaves", "Greedy-action agreement", "Fit time (s)",
              "Source"]
    rows = []
    for name, r in entry["models"].items():
        rows.append([name, mean_std(r["mae"]), mean_std(r["rmse"]),
                     mean_std(r["leaves"], ".0f"), mean_std(r["agreement"]),
                     mean_std(r["fit_seconds"], ".2f"),
                     f"measured, {len(r['mae'])} seed(s)"])
    for name, why in entry["unavailable"].items():
        rows.append([name, "n/a", "n/a", "n/a", "n/a", "n/a", f"not run: {why}"])
    for name, (mae, rmse, leaves) in THESIS.get(env_id, {}).items():
        rows.append([name, f"{mae:.3f}", f"{rmse:.3f}", str(leaves), "", "", QUOTED])
    return markdown_table(header, rows)


def comparisons(envs: dict[str, Any]) -> list[dict[str, Any]]:
    """Every (environment, peer) where the peer's mean MAE or RMSE is below Q-BSP's."""
    out = []
    for env_id, entry in envs.items():
        models = entry["models"]
        q = models.get(QBSP.name)
        if q is None:
            continue
        q_leaves, q_mae, q_rmse = _mean(q["leaves"]), _mean(q["mae"]), _mean(q["rmse"])
        for name, r in models.items():
            if name == QBSP.name:
                continue
            leaves, mae, rmse = _mean(r["leaves"]), _mean(r["mae"]), _mean(r["rmse"])
            better = [m for m, a, b in (("MAE", mae, q_mae), ("RMSE", rmse, q_rmse)) if a < b]
            if better:
                out.append({"env": env_id, "peer": name, "better_on": better,
                            "peer_leaves": leaves, "qbsp_leaves": q_leaves,
                            "matched_or_fewer_leaves": leaves <= 1.1 * q_leaves,
                            "leaf_ratio": leaves / q_leaves if q_leaves else None,
                            "peer_mae": mae, "qbsp_mae": q_mae, "peer_rmse": rmse,
                            "qbsp_rmse": q_rmse})
    return out


def losses_table(comps: list[dict[str, Any]]) -> str:
    """The peers that beat Q-BSP on MAE or RMSE, matched-or-fewer leaves first."""
    if not comps:
        return "Q-BSP has the lowest mean MAE and RMSE on every environment.\n"
    ordered = sorted(comps, key=lambda c: (not c["matched_or_fewer_leaves"], c["env"]))
    rows = [[c["env"], c["peer"], " and ".join(c["better_on"]),
             "yes" if c["matched_or_fewer_leaves"] else "no",
             f"{c['peer_leaves']:.0f} vs {c['qbsp_leaves']:.0f}",
             f"{c['peer_mae']:.3f} vs {c['qbsp_mae']:.3f}",
             f"{c['peer_rmse']:.3f} vs {c['qbsp_rmse']:.3f}"] for c in ordered]
    return markdown_table(["Environment", "Peer better than Q-BSP", "On",
                           "At matched or fewer leaves (<= 1.1x)", "Leaves (peer vs Q-BSP)",
                           "MAE (peer vs Q-BSP)", "RMSE (peer vs Q-BSP)"], rows)


def notes(size: dict[str, Any], ctx: Context, data: dict[str, Any]) -> str:
    """The protocol and caveats, as a bullet list."""
    m = ", ".join(f"{e} -M {v['min_instances']}" for e, v in data["m5p_matched"].items())
    m = (f"and a leaf-matching minimum leaf size ({m}; chosen on the first seed's action-0 "
         "training data by leaf count, never by test error)") if m else \
        "(the leaf-matching setting is skipped in this run)"
    lines = [
        f"- Data: {size['n_train']:,} consecutive transitions of the shipped oracle playing "
        f"(episodes seeded from the run seed) train every model; the next {size['n_test']:,} "
        "test it. Q is the oracle's Q-values of every action; MAE and RMSE are over all "
        "(state, action) pairs.",
        f"- Q-BSP: `default_student` (value and advantage trees), `partial_fit` in batches of "
        f"{size['batch']:,}. Q-BSP (linear leaves): the same student with "
        "`leaf_model=\"linear\"` (a Bayesian linear model on all features in every leaf; "
        "the cuts are scored by the linear leaves' marginal likelihood). CART @ Q-BSP "
        "leaves: one `DecisionTreeRegressor` per action with Q-BSP's leaf count split evenly. "
        "CART (unrestricted): scikit-learn's defaults.",
        "- M5P: Weka's M5P, one per action, Weka's defaults (pruned, smoothed model tree, "
        f"-M 4) {m}. Leaves = rules; each leaf holds a linear model, so an M5P leaf carries "
        "more than a constant Q-BSP or CART leaf. Fit time = model building inside the JVM.",
        "- HTR: River `HoeffdingTreeRegressor(leaf_prediction=\"model\")`, one per action, "
        "streamed one transition at a time (River's defaults otherwise). AMF: River "
        "`AMFRegressor` (10 Mondrian trees, features min-max scaled on the training set), one "
        "per action; its leaves are summed over all trees of all actions' forests (the JSON "
        "has per-tree counts); Mondrian trees keep splitting, so its leaf count is of the "
        "order of the stream length per tree.",
        "- Rows \"on (V, gap)\": the peer above, fitted instead on the Q-BSP student's own "
        "targets (those of `DuelingQBSPRegressor`): the state value V = mean_a Q and the gap "
        "Q_0 - Q_1 (two actions) or the advantages A_a = Q_a - V (more actions), one model "
        "per target; its Q-values are composed as the student's (V ± gap / 2, or V + A_a). "
        "CART's leaf budget is split across those targets (the M5P -M is the same as above). "
        "Against the row above only the target changes; against Q-BSP the model (and how it "
        "learns), not the target.",
        "- Greedy-action agreement: share of test states where the argmax of the model's "
        "Q-values is the oracle's.",
        f"- Thesis rows are {QUOTED}: they cannot be compared number for number with the "
        "measured rows, only in their ordering and leaf counts.",
        "- Mean ± sample std over seeds " + ", ".join(map(str, ctx.seeds)) + ".",
    ]
    skipped = [e for e in ENVS if e not in size["envs"]]
    if ctx.quick:
        lines.append("- **Quick run**: CartPole only, small sizes, one seed; the figures only "
                     "check that the suite works.")
    elif skipped:
        lines.append(f"- Not measured in this run: {', '.join(skipped)} (environments "
                     "restricted with `--envs`).")
    return "\n".join(lines) + "\n"
