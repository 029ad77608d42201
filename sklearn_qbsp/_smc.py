"""Ordered conditional SMC over the stages of the budgeted BSP process (SPEC section 5)."""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ._tree import Particle, TreeData
from .kernels.grow import cuttable_nodes, reference_log_weights
from .kernels.linear import leaf_linear_stats, linear_log_marginal
from .kernels.move import move_cuts
from .kernels.stats import leaf_log_marginal

_SEED_MAX = 2**31 - 1


def stage_limits(budget: float | None, max_leaf_nodes: int | None,
                 n_stages: int) -> list[tuple[float, float]]:
    """``(time_limit, leaf_limit)`` of every stage.

    With a budget, stages split it evenly (``B_i = budget * i / S``) and ``max_leaf_nodes``
    caps every stage. Without one the process runs on an unbounded clock and stage ``i`` ends
    when the tree reaches ``ceil(max_leaf_nodes * i / S)`` leaves: the process truncated at a
    stopping time, which makes every stage cut however the data are scaled.
    """
    if budget is None:
        return [(np.inf, float(np.ceil(max_leaf_nodes * i / n_stages)))
                for i in range(1, n_stages + 1)]
    cap = np.inf if max_leaf_nodes is None else float(max_leaf_nodes)
    return [(budget * i / n_stages, cap) for i in range(1, n_stages + 1)]


class _Reference:
    """The current tree as the conditional particle: its stage prefixes and, when ``weighted``,
    their weights.

    Only conditional SMC (``selection="weight"``) weighs the reference's path; the weights
    cost a candidate pass over the whole tree, so without ``weighted`` they are not computed
    (``cut_log_w`` is None).
    """

    def __init__(self, particle: Particle, data: TreeData, stages, seed: int, weighted: bool):
        self.particle = particle
        n_cuts = (particle.n_nodes - 1) // 2
        self.cut_log_w = None
        if weighted:
            offsets, idx = particle.hulls(data)
            self.cut_log_w = reference_log_weights(data.points, data.ranking, data.settings,
                                                   particle.tree, offsets, idx, n_cuts, seed)
        times = particle.cut_times()
        self.n_cuts = [min(int(np.searchsorted(times, t_lim, side="right")), int(l_lim - 1)
                       if np.isfinite(l_lim) else n_cuts) for t_lim, l_lim in stages]
        self.clocks = []
        for (t_lim, l_lim), c in zip(stages, self.n_cuts, strict=True):
            stopped_by_leaves = np.isfinite(l_lim) and c >= l_lim - 1
            if np.isfinite(t_lim) and not stopped_by_leaves:
                self.clocks.append(t_lim)
            else:
                self.clocks.append(times[c - 1] if c > 0 else 0.0)

    def stage_log_weight(self, stage: int) -> float:
        before = self.n_cuts[stage - 1] if stage > 0 else 0
        return float(self.cut_log_w[before:self.n_cuts[stage]].sum())

    def at_stage(self, data: TreeData, stage: int, seed: int) -> Particle:
        return self.particle.truncated(data, self.n_cuts[stage], self.clocks[stage], seed)


def _normalised(log_w: np.ndarray) -> np.ndarray:
    w = np.exp(log_w - log_w.max())
    return w / w.sum()


def conditional_smc(data: TreeData, stages: Sequence[tuple[float, float]], n_particles: int,
                    rng: np.random.Generator, reference: Particle | None = None,
                    pool: ThreadPoolExecutor | None = None, selection: str = "map",
                    kept_stages: int = 0, kept_cuts: int | None = None,
                    n_moves: int = 0) -> Particle:
    """A tree from ``n_particles`` free particles (plus ``reference`` if given).

    With a reference and ``kept_stages > 0`` the particles start from the reference's tree
    at the end of stage ``kept_stages`` (its cuts up to then are kept, and with them their
    cells) and regrow only the later stages; the shared prefix has the same weight in every
    particle, so it cancels. This is how a refresh costs what the late stages cost.
    ``kept_cuts`` caps the kept prefix at that many of the reference's cuts (a refresh
    regrows from the first cut that the new data changed).

    Resampling is multinomial and happens when the effective sample size falls below half
    the number of particles. With ``selection="weight"`` this is conditional SMC as specified:
    the reference path takes part in resampling, is never resampled away, and the tree is drawn
    in proportion to the final weights. With ``selection="map"`` the free particles resample
    among themselves and the tree is the final particle, or the reference, of highest target
    density (:func:`log_target`): the multiple-try weights estimate one-step-ahead potential,
    and a reference whose cut order is not greedy looks better by them than its fit warrants,
    so in that mode it competes on its fit alone. Particles grow in ``pool``'s threads when
    given (the kernels release the GIL); every call gets its seed up front, so the result
    does not depend on the threads.

    The tree taken then gets ``n_moves`` sweeps of Metropolis-Hastings moves on its cuts
    (:func:`rejuvenate`), except on the kept prefix, whose cells a refresh keeps as they are.
    """
    def seed() -> int:
        return int(rng.integers(_SEED_MAX))

    def each(fn, items):
        return list(pool.map(fn, items)) if pool is not None else [fn(i) for i in items]

    conditional = reference is not None and selection == "weight"
    # The reference's seed is drawn whether or not its weights are computed, so that the
    # random stream, and so the result, does not depend on it.
    ref = _Reference(reference, data, stages, seed(), conditional) if reference is not None \
        else None
    kept_stages = kept_stages if ref is not None else 0
    if kept_stages > 0 and kept_cuts is not None:
        kept_stages = min(kept_stages, sum(c <= kept_cuts for c in ref.n_cuts))
    if kept_stages > 0:
        # Copies share the truncated reference's candidates until their next cut, as
        # resampled copies do.
        start = ref.at_stage(data, kept_stages - 1, seed())
        particles = [start] + [start.copy() for _ in range(n_particles - 1)]
    else:
        particles = each(lambda s: Particle.root(data, s), [seed() for _ in range(n_particles)])
    n_total = n_particles + conditional
    log_w = np.zeros(n_total)
    for stage, (t_lim, l_lim) in enumerate(stages):
        if stage < kept_stages:
            continue
        jobs = [(part, t_lim, l_lim, seed()) for part in particles]
        log_w[:n_particles] += each(lambda job: job[0].grow(data, *job[1:]), jobs)
        if conditional:
            log_w[-1] += ref.stage_log_weight(stage)
        if stage == len(stages) - 1:
            break
        weights = _normalised(log_w)
        if 1.0 / np.sum(weights**2) < n_total / 2.0:
            particles = _resample(particles, ref, data, stage, rng.choice(
                n_total, size=n_particles, p=weights), seed)
            log_w[:] = 0.0
    final = particles + ([ref.at_stage(data, len(stages) - 1, seed())] if ref else [])
    if selection == "map":
        chosen = final[int(np.argmax([log_target(part, data) for part in final]))]
    else:
        chosen = final[int(rng.choice(n_total, p=_normalised(log_w)))]
    if n_moves > 0:
        first_cut = ref.n_cuts[kept_stages - 1] if kept_stages > 0 else 0
        rejuvenate(chosen, data, stages[-1][1], n_moves, seed(), first_cut)
    return chosen


def rejuvenate(part: Particle, data: TreeData, leaf_limit: float, n_sweeps: int, seed: int,
               first_cut: int = 0) -> int:
    """Metropolis-Hastings moves on a particle's cuts that leave :func:`log_target`
    invariant (:func:`sklearn_qbsp.kernels.move.move_cuts`), in place; returns the number
    accepted.

    ``n_sweeps`` sweeps visit cuts ``first_cut, ...`` in birth order. ``leaf_limit`` is the
    leaf cap the particle grew under: without a budget, a tree short of it stopped because no
    leaf could be cut, and moves must keep it so. The particle's proposal candidates are not
    updated: it must not grow further without :meth:`Particle.prepare_leaves`.
    """
    stuck = not np.isfinite(data.tau) and part.n_leaves < leaf_limit
    return move_cuts(data.points, data.ranking, data.settings, part.tree, data.sorted_rank,
                     part.n_nodes, float(part.clock), first_cut, stuck, n_sweeps, seed)


def log_target(part: Particle, data: TreeData) -> float:
    """Log of the sampler's target at a particle's tree: process prior, marginal likelihood
    and ranking term, up to a constant.

    Each cut has density ``(PE_k / sum PE)(P_p / PE_k)(w(t) / P_p)(1 / w(t)) = 1 / sum PE``
    over (leaf, pair, t, u) given that a cut happens, where ``sum PE`` is the total rate of
    the leaves that can be cut (at least two points, weight ``min_split``, positive rate).

    With a budget (``data.tau`` finite) the cut times are part of the tree, and the prior is
    the density of the history (cut times and cuts) w.r.t. dt and (leaf, pair, t, u): each
    cut contributes its rate ``sum PE`` times the ``1 / sum PE`` above, i.e. 1, and the waits
    contribute ``exp(-integral_0^T sum PE(t) dt)``, with ``T = part.clock``: the budget for a
    particle that ran to it, the last cut time when the leaf cap stopped it (SPEC section 3).
    Without a budget (leaf-count stages) the times are not part of the target: the process
    stopped at ``max_leaf_nodes`` leaves on an unbounded clock has the jump-chain density of
    the cut order, ``-sum_j log(sum PE before cut j)``.
    """
    n = part.n_nodes
    rate = part.perim[:n].sum(axis=1)
    left = part.left[:n]
    eligible = cuttable_nodes(part.seg, part.stats, part.perim, n, data.min_split)
    n_cuts = (n - 1) // 2
    cut_step = np.where(left >= 0, (left - 1) // 2, n_cuts + 1)
    # total[j]: rate of the cuttable leaves just before cut j (j = n_cuts: after the last cut).
    total = np.array([rate[:2 * j + 1][eligible[:2 * j + 1] & (cut_step[:2 * j + 1] >= j)].sum()
                      for j in range(n_cuts + 1)])
    if np.isfinite(data.tau):
        waits = np.diff(np.concatenate(([0.0], part.cut_times(), [part.clock])))
        log_prior = -float(total @ waits)
    else:
        log_prior = -float(np.log(total[:n_cuts]).sum())
    leaf = left < 0
    n_l, s_l, q_l = part.stats[:n][leaf].T
    if data.linear:
        # Linear leaves: their marginal likelihood, from each leaf's regressors.
        of = np.empty(data.XT.shape[1], dtype=np.int64)
        for k in np.flatnonzero(leaf):
            of[part.perm[0, part.seg[k, 0]:part.seg[k, 1]]] = k
        xx, xy = leaf_linear_stats(n, of, data.XL, data.y, data.w)
        log_lik = float(np.sum(linear_log_marginal(xx[leaf], xy[leaf], q_l, data.sigma2,
                                                   data.prior_var)))
    else:
        log_lik = float(np.sum(leaf_log_marginal(n_l, s_l, q_l, data.sigma2, data.prior_var)))
    log_rank = 0.0
    if data.rank_cost.shape[0] == data.XT.shape[1]:
        value = part.leaf_values(data)
        ok = np.where(data.rank_mode > 0, value > data.rank_thr, value < data.rank_thr)
        log_rank = -float(data.rank_cost[(data.rank_mode != 0) & ~ok].sum())
    return log_prior + log_lik + log_rank


def _resample(particles, ref, data, stage, ancestors, seed) -> list[Particle]:
    """New free particles from the chosen ancestors; a repeated one is copied.

    Copies keep their ancestor's proposal candidates (shared auxiliary draws are valid); they
    diverge at their next cut, whose children draw their own. The reference is truncated once
    per stage, with fresh candidates, and copied for further picks.
    """
    taken: dict[int, Particle] = {}
    out = []
    for a in ancestors:
        if a in taken:
            out.append(taken[a].copy())
        else:
            taken[a] = ref.at_stage(data, stage, seed()) if a == len(particles) \
                else particles[a]
            out.append(taken[a])
    return out
