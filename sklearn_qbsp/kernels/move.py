"""Resample-move: Metropolis-Hastings moves on the cuts of a grown tree (SPEC section 5).

A move changes one cut ``(pair, t, u)`` of node ``k`` and re-routes the points of ``k``'s
subtree; the rest of the tree, the cut times and every other cut stay. The target is the one
the sampler's selection scores (``sklearn_qbsp._smc.log_target``): the budgeted process prior
restricted to the data's hulls, times the leaf marginal likelihood, times the ranking term.
Given the tree's shape and cut order, each cut has density ``1 / sum PE`` (the total rate of
the leaves that could be cut just before it) with respect to ``(pair, t, u)``, on the cuts
that meet the node's hull, so a move's acceptance ratio is the ratio of

- the process prior over the whole tree: moving ``k``'s cut changes the hulls, hence the
  rates, of every node below ``k``, so the rate totals of all later cuts change (and with a
  budget the waits' ``exp(-integral sum PE dt)``);
- the leaf marginal likelihoods and the ranking term of ``k``'s subtree;
- the proposal densities. Two proposals are used. *Independence*: redraw ``(pair, t, u)``
  from the process restricted to ``k``'s hull, density ``(P_p / PE_k)(w(t) / P_p)(1 / w(t))
  = 1 / PE_k``, which does not depend on the cut (``k``'s points, so its hull, are fixed),
  so the ratio is the target's. *Pivot*: a random walk on ``(t, v)``, with ``v = u - m . e_t``
  the signed distance of the line from the centroid ``m`` of ``k``'s points on the pair,
  ``t`` wrapped modulo ``pi``; the map ``(t, u) -> (t, v)`` has unit Jacobian and the walk is
  symmetric, so again the ratio is the target's. Half the walks pivot about one of ``k``'s
  points drawn in proportion to weight instead of the (weighted) centroid (a mixture of such
  kernels, each valid).

A move is rejected (density zero) when the new cut misses ``k``'s hull, when a child of a node
below ``k`` comes out empty (its cut no longer meets its block's hull) or a cut node falls below
``min_split``, and, for a tree that stopped because no leaf could be cut, when some leaf
becomes cuttable. See docs/algorithm.rst, *Resample-move*.

Randomness comes from numba's generator, seeded from the caller's ``seed``.
"""

import numpy as np
from numba import njit

from .cut import draw_index, partition_by_line, projection_range, sample_direction
from .grow import _add_point, _segment_stats, cuttable
from .hull import monotone_chain, perimeter
from .stats import leaf_log_marginal, lin_log_marginal, posterior_mean

#: Probability that a move redraws the cut from the process (any pair) rather than pivoting.
INDEPENDENT_SHARE = 0.1
#: Standard deviations of the pivot's angle step (radians); a move picks one at random, so
#: that the walk suits posteriors of any width (the mixture of symmetric walks is symmetric).
ANGLE_STEPS = (0.1, 0.01, 0.001, 0.0001)
#: Standard deviations of the pivot's offset step, in units of the node's mean width on the
#: pair (``P_p / pi``, which the move does not change).
OFFSET_STEPS = (0.1, 0.01, 0.001, 0.0001)
#: Proposals per cut and sweep: a node's points are sorted once per visit.
PROPOSALS_PER_VISIT = 10


@njit(cache=True, nogil=True)
def log_prior(tree, n_nodes, tau, min_split, clock):
    """Log density of the tree under the budgeted process, and the rate left after its last
    cut.

    The same as ``sklearn_qbsp._smc.log_target``'s prior: with a finite ``tau`` the history's
    density ``-sum_j total_j (t_{j+1} - t_j)`` (waits up to ``clock``), without one the
    jump-chain density ``-sum_j log total_j``; ``total_j`` is the rate of the leaves that can
    be cut just before cut ``j``.
    """
    left = tree.left
    n_cuts = (n_nodes - 1) // 2
    out = 0.0
    total = 0.0
    for j in range(n_cuts + 1):
        total = 0.0
        for k in range(2 * j + 1):
            cut_step = (left[k] - 1) // 2 if left[k] >= 0 else n_cuts + 1
            if cut_step >= j and cuttable(tree.seg, tree.stats, tree.perim, k, min_split):
                total += tree.perim[k].sum()
        if np.isfinite(tau):
            t_prev = tree.times[2 * j - 1, 0] if j > 0 else 0.0
            t_next = tree.times[2 * j + 1, 0] if j < n_cuts else clock
            out -= total * (t_next - t_prev)
        elif j < n_cuts:
            out -= np.log(total)
    return out, total


@njit(cache=True, nogil=True)
def _linear_leaves_fit(points, settings, tree, k, in_sub, n_nodes, leaf_of, q):
    """Linear leaves' marginal likelihoods of ``k``'s subtree (the leaves marked in
    ``in_sub``), their points ``k``'s segment assigned by ``leaf_of``, their ``sum w y^2``
    in ``q[:, 2]``: one pass of ``O(p^2)`` per point, one factorisation per leaf."""
    p = points.XL.shape[1]
    xx = np.zeros((n_nodes, p, p))
    xy = np.zeros((n_nodes, p))
    for pos in range(tree.seg[k, 0], tree.seg[k, 1]):
        pt = tree.perm[0, pos]
        _add_point(points.XL, points.y, points.w, pt, xx[leaf_of[pt]], xy[leaf_of[pt]], 1.0)
    out = 0.0
    for d in range(k, n_nodes):
        if in_sub[d] and tree.left[d] < 0:
            out += lin_log_marginal(xx[d], xy[d], q[d, 2], settings.sigma2, settings.prior_var)
    return out


@njit(cache=True, nogil=True)
def _subtree_log_fit(points, ranking, settings, tree, in_sub, n_nodes, use_rank):
    """Leaf marginal likelihoods and ranking term of the leaves marked in ``in_sub``."""
    out = 0.0
    linear = points.XL.shape[1] > 0
    for k in range(n_nodes):
        if not in_sub[k] or tree.left[k] >= 0:
            continue
        n_k, s_k, q_k = tree.stats[k, 0], tree.stats[k, 1], tree.stats[k, 2]
        if linear:
            xx = np.zeros((points.XL.shape[1], points.XL.shape[1]))
            xy = np.zeros(points.XL.shape[1])
            for pos in range(tree.seg[k, 0], tree.seg[k, 1]):
                _add_point(points.XL, points.y, points.w, tree.perm[0, pos], xx, xy, 1.0)
            out += lin_log_marginal(xx, xy, q_k, settings.sigma2, settings.prior_var)
        else:
            out += leaf_log_marginal(n_k, s_k, q_k, settings.sigma2, settings.prior_var)
        if not use_rank:
            continue
        value = posterior_mean(n_k, s_k, settings.sigma2, settings.prior_var)
        for pos in range(tree.seg[k, 0], tree.seg[k, 1]):
            pt = tree.perm[0, pos]
            mode = ranking.mode[pt]
            if (mode > 0 and not value > ranking.thr[pt]) \
                    or (mode < 0 and not value < ranking.thr[pt]):
                out -= ranking.cost[pt]
    return out


@njit(cache=True, nogil=True)
def _route(points, tree, k, go_left, buf):
    """Partition node ``k``'s segments (sorted) by its cut into its children's; returns False
    if a child would be empty."""
    start = tree.seg[k, 0]
    end = tree.seg[k, 1]
    xs = points.XT[points.pair_i[tree.pair[k]]]
    ys = points.XT[points.pair_j[tree.pair[k]]]
    ct = tree.cut[k, 0]
    st = tree.cut[k, 1]
    u = tree.cut[k, 2]
    n_left = partition_by_line(tree.perm, start, end, xs, ys, ct, st, u, go_left, buf)
    if n_left == 0 or n_left == end - start:
        return False
    kl = tree.left[k]
    kr = tree.right[k]
    tree.seg[kl, 0] = start
    tree.seg[kl, 1] = start + n_left
    tree.seg[kr, 0] = start + n_left
    tree.seg[kr, 1] = end
    return True


@njit(cache=True, nogil=True)
def _rebuild(points, settings, tree, k, in_sub, n_nodes, go_left, buf, hull_buf, changed,
             kept, old_seg):
    """Re-route ``k``'s subtree from ``k``'s (sorted) segments after ``k``'s cut changed:
    segments, statistics and perimeters of every node below ``k``. Returns False if the tree is
    no longer one the process can make.

    A node whose points are the same as before (``changed`` False) keeps its subtree: its
    block of the layout before the move (``kept``, which started at ``old_seg[k, 0]``) is
    copied to its new place and its subtree's segments shifted, with no partition or hull.
    """
    if not _route(points, tree, k, go_left, buf):
        return False
    base = old_seg[k, 0]
    done = np.zeros(n_nodes, dtype=np.bool_)
    for d in range(k + 1, n_nodes):
        if not in_sub[d] or done[d]:
            continue
        start = tree.seg[d, 0]
        end = tree.seg[d, 1]
        if not changed[d]:
            tree.perm[:, start:end] = kept[:, old_seg[d, 0] - base:old_seg[d, 1] - base]
            shift = start - old_seg[d, 0]
            for e in range(d + 1, n_nodes):
                if done[e] or not in_sub[e]:
                    continue
                # Segments are nested or disjoint, so containment is descent.
                if old_seg[e, 0] >= old_seg[d, 0] and old_seg[e, 1] <= old_seg[d, 1]:
                    tree.seg[e, 0] = old_seg[e, 0] + shift
                    tree.seg[e, 1] = old_seg[e, 1] + shift
                    done[e] = True
            continue
        tree.stats[d, 0], tree.stats[d, 1], tree.stats[d, 2] = _segment_stats(
            points, tree.perm[0], start, end)
        for p in range(points.pair_i.shape[0]):
            xs = points.XT[points.pair_i[p]]
            ys = points.XT[points.pair_j[p]]
            nv = monotone_chain(xs, ys, tree.perm[p], start, end, hull_buf)
            tree.perim[d, p] = perimeter(xs, ys, hull_buf, nv)
        if tree.left[d] >= 0:
            if tree.stats[d, 0] < settings.min_split \
                    or not _route(points, tree, d, go_left, buf):
                return False
    return True


@njit(cache=True, nogil=True)
def _propose(points, tree, k, hull_k, nv_k, centroid):
    """A new cut ``(pair, cos, sin, u)`` for node ``k``, or pair -1 if it misses ``k``'s hull.

    ``hull_k[p, :nv_k[p]]`` is ``k``'s hull and ``centroid[p]`` the weighted mean of its
    points on pair ``p``. ``tree.perm[0]`` must hold ``k``'s points in its segment (in any
    order).
    """
    perim_k = tree.perim[k]
    if np.random.random() < INDEPENDENT_SHARE:
        p = draw_index(perim_k, perim_k.sum())
        xs = points.XT[points.pair_i[p]]
        ys = points.XT[points.pair_j[p]]
        t = sample_direction(xs, ys, hull_k[p], nv_k[p], np.random.random(),
                             np.random.random())
        ct = np.cos(t)
        st = np.sin(t)
        lo, hi = projection_range(xs, ys, hull_k[p], nv_k[p], ct, st)
        return p, ct, st, lo + np.random.random() * (hi - lo)
    p = tree.pair[k]
    xs = points.XT[points.pair_i[p]]
    ys = points.XT[points.pair_j[p]]
    # The pivot is the centroid or one of k's points drawn uniformly, neither of which depends
    # on k's cut: a point near one end of a chord pivots the line about that end.
    if np.random.random() < 0.5:
        mx = centroid[p, 0]
        my = centroid[p, 1]
    else:
        # In proportion to weight, so that an integer weight acts as repeated rows.
        target = np.random.random() * tree.stats[k, 0]
        acc = 0.0
        pt = tree.perm[0, tree.seg[k, 1] - 1]
        for pos in range(tree.seg[k, 0], tree.seg[k, 1]):
            acc += points.w[tree.perm[0, pos]]
            if target < acc:
                pt = tree.perm[0, pos]
                break
        mx = xs[pt]
        my = ys[pt]
    ct = tree.cut[k, 0]
    st = tree.cut[k, 1]
    v = tree.cut[k, 2] - (mx * ct + my * st)
    t = np.arctan2(st, ct)
    step = int(np.random.random() * 3)  # 0: angle only, 1: offset only, 2: both
    if step != 1:
        t = (t + ANGLE_STEPS[int(np.random.random() * len(ANGLE_STEPS))]
             * np.random.standard_normal()) % np.pi
    if step != 0:
        v += OFFSET_STEPS[int(np.random.random() * len(OFFSET_STEPS))] * perim_k[p] / np.pi \
            * np.random.standard_normal()
    ct = np.cos(t)
    st = np.sin(t)
    u = mx * ct + my * st + v
    lo, hi = projection_range(xs, ys, hull_k[p], nv_k[p], ct, st)
    if not lo <= u < hi:
        return -1, ct, st, u
    return p, ct, st, u


@njit(cache=True, nogil=True)
def _routed_fit(points, ranking, settings, tree, k, in_sub, n_nodes, use_rank, cut_k, pair_k,
                node_stats, node_count, leaf_of, parent, node_changed, in_left):
    """Leaf marginal likelihoods and ranking term of ``k``'s subtree with ``k``'s cut replaced
    by ``pair_k, cut_k`` (no partition, no hull).

    A point that stays on its side of ``k``'s cut stays in its leaf (the subtrees below are
    unchanged), so only the points that cross are routed, down the other child's subtree,
    and the statistics of the nodes they leave and enter are updated. ``in_left`` marks the
    nodes of ``k``'s left subtree. Returns ``(fit, changed)``: ``fit`` is ``-inf`` if a node
    that is cut gets an empty child or a node below ``k`` that is cut has less than
    ``min_split`` weight (the process cannot make that tree); ``changed`` is False when every
    point stays in its leaf (``leaf_of`` holds the current leaves on entry, the new ones on
    return). ``node_changed`` marks the nodes that gain or lose a point (``parent`` is every
    node's parent).
    """
    XT = points.XT
    changed = False
    for d in range(k, n_nodes):
        if in_sub[d]:
            node_changed[d] = False
            node_stats[d] = tree.stats[d]
            node_count[d] = tree.seg[d, 1] - tree.seg[d, 0]
    xs = XT[points.pair_i[pair_k]]
    ys = XT[points.pair_j[pair_k]]
    for pos in range(tree.seg[k, 0], tree.seg[k, 1]):
        pt = tree.perm[0, pos]
        go = xs[pt] * cut_k[0] + ys[pt] * cut_k[1] <= cut_k[2]
        if go == in_left[leaf_of[pt]]:
            continue
        changed = True
        w = points.w[pt]
        wy = w * points.y[pt]
        wyy = wy * points.y[pt]
        e = leaf_of[pt]
        while e != k:
            node_stats[e, 0] -= w
            node_stats[e, 1] -= wy
            node_stats[e, 2] -= wyy
            node_count[e] -= 1
            node_changed[e] = True
            e = parent[e]
        d = tree.left[k] if go else tree.right[k]
        while True:
            node_stats[d, 0] += w
            node_stats[d, 1] += wy
            node_stats[d, 2] += wyy
            node_count[d] += 1
            node_changed[d] = True
            if tree.left[d] < 0:
                break
            q = tree.pair[d]
            c = tree.cut[d]
            below = XT[points.pair_i[q], pt] * c[0] + XT[points.pair_j[q], pt] * c[1] <= c[2]
            d = tree.left[d] if below else tree.right[d]
        leaf_of[pt] = d
    out = 0.0
    linear = points.XL.shape[1] > 0
    for d in range(k, n_nodes):
        if not in_sub[d]:
            continue
        if tree.left[d] >= 0:
            if node_count[tree.left[d]] == 0 or node_count[tree.right[d]] == 0 \
                    or (d != k and node_stats[d, 0] < settings.min_split):
                return -np.inf, changed
        elif not linear:
            out += leaf_log_marginal(node_stats[d, 0], node_stats[d, 1], node_stats[d, 2],
                                     settings.sigma2, settings.prior_var)
    if linear:
        out = _linear_leaves_fit(points, settings, tree, k, in_sub, n_nodes, leaf_of,
                                 node_stats)
    if use_rank:
        for pos in range(tree.seg[k, 0], tree.seg[k, 1]):
            pt = tree.perm[0, pos]
            mode = ranking.mode[pt]
            if mode == 0:
                continue
            d = leaf_of[pt]
            value = posterior_mean(node_stats[d, 0], node_stats[d, 1], settings.sigma2,
                                   settings.prior_var)
            if (mode > 0 and not value > ranking.thr[pt]) \
                    or (mode < 0 and not value < ranking.thr[pt]):
                out -= ranking.cost[pt]
    return out, changed


@njit(cache=True, nogil=True)
def _sorted_segments(points, tree, rank, k):
    """Node ``k``'s points sorted on every pair (``(n_pairs, size)``), its hull on every pair
    ``hull_k[p, :nv_k[p]]`` and the weighted centroid of its points on every pair (summed in
    pair 0's order, so that every pair's centroid sums the same terms in the same order)."""
    start = tree.seg[k, 0]
    end = tree.seg[k, 1]
    n_pairs = points.pair_i.shape[0]
    ordered = np.empty((n_pairs, end - start), dtype=tree.perm.dtype)
    hull_k = np.empty((n_pairs, end - start + 1), dtype=np.int64)
    nv_k = np.empty(n_pairs, dtype=np.int64)
    centroid = np.zeros((n_pairs, 2))
    keys = np.empty(end - start, dtype=rank.dtype)
    for p in range(n_pairs):
        for a in range(end - start):
            keys[a] = rank[p, tree.perm[p, start + a]]
        o = np.argsort(keys)
        for a in range(end - start):
            ordered[p, a] = tree.perm[p, start + o[a]]
        xs = points.XT[points.pair_i[p]]
        ys = points.XT[points.pair_j[p]]
        nv_k[p] = monotone_chain(xs, ys, ordered[p], 0, end - start, hull_k[p])
        for a in range(end - start):
            pt = ordered[0, a]
            centroid[p, 0] += points.w[pt] * xs[pt]
            centroid[p, 1] += points.w[pt] * ys[pt]
    centroid /= tree.stats[k, 0]
    return ordered, hull_k, nv_k, centroid


@njit(cache=True, nogil=True)
def move_cuts(points, ranking, settings, tree, rank, n_nodes, clock, first_cut, stuck,
              n_sweeps, seed):
    """Metropolis-Hastings moves on the cuts of a grown tree, in place.

    Each of ``n_sweeps`` sweeps visits the cuts ``first_cut, ...`` in birth order and makes
    :data:`PROPOSALS_PER_VISIT` proposals on each (see the module's docstring). A proposal is
    screened by delayed acceptance: first accepted with probability ``min(1, exp(delta fit))``,
    the change in the subtree's likelihood and ranking term, found by routing the points;
    only then are the subtree's partitions and hulls rebuilt and the proposal accepted with
    probability ``min(1, exp(delta log prior))``. The product of the two is a valid
    acceptance probability for the full target (Christen and Fox 2005), and most proposals
    are turned down by the cheap first stage. A proposal that leaves every point in its leaf
    leaves every hull, so the prior, as it is: it is accepted without a rebuild. ``rank`` is
    the presorted rank of every point on every pair (``TreeData.sorted_rank``); leaves'
    segments must be sorted, and stay so. ``stuck`` says the tree stopped because no leaf
    could be cut (leaf-count stages short of their cap): a move must keep it so. Returns the
    number of accepted proposals.
    """
    np.random.seed(seed)
    n = points.XT.shape[1]
    use_rank = ranking.cost.shape[0] == n
    go_left = np.zeros(n, dtype=np.bool_)
    buf = np.empty(n, dtype=tree.perm.dtype)
    hull_buf = np.empty(n + 1, dtype=np.int64)
    leaf_of = np.empty(n, dtype=np.int64)
    current = np.empty(n, dtype=np.int64)  # every point's leaf in the current tree
    node_stats = np.zeros((n_nodes, 3))
    node_count = np.zeros(n_nodes, dtype=np.int64)
    in_left = np.zeros(n_nodes, dtype=np.bool_)
    n_cuts = (n_nodes - 1) // 2
    node_of_cut = np.empty(n_cuts, dtype=np.int64)
    for k in range(n_nodes):
        if tree.left[k] >= 0:
            node_of_cut[(tree.left[k] - 1) // 2] = k
    in_sub = np.zeros(n_nodes, dtype=np.bool_)
    node_changed = np.zeros(n_nodes, dtype=np.bool_)
    parent = np.full(n_nodes, -1, dtype=np.int64)
    for k in range(n_nodes):
        if tree.left[k] >= 0:
            parent[tree.left[k]] = k
            parent[tree.right[k]] = k
    prior, _ = log_prior(tree, n_nodes, settings.tau, settings.min_split, clock)
    new_cut = np.empty(3)
    accepted = 0
    for _ in range(n_sweeps):
        for j in range(first_cut, n_cuts):
            k = node_of_cut[j]
            start = tree.seg[k, 0]
            end = tree.seg[k, 1]
            in_sub[:] = False
            in_sub[k] = True
            for d in range(k, n_nodes):
                if in_sub[d] and tree.left[d] >= 0:
                    in_sub[tree.left[d]] = True
                    in_sub[tree.right[d]] = True
            in_left[:] = False
            in_left[tree.left[k]] = True
            for d in range(tree.left[k], n_nodes):
                if in_left[d] and tree.left[d] >= 0:
                    in_left[tree.left[d]] = True
                    in_left[tree.right[d]] = True
            # k's points sorted on every pair, which a rebuild partitions from; k's points
            # do not change while its cut moves.
            ordered, hull_k, nv_k, centroid = _sorted_segments(points, tree, rank, k)
            fit = _subtree_log_fit(points, ranking, settings, tree, in_sub, n_nodes, use_rank)
            for d in range(k, n_nodes):
                if in_sub[d] and tree.left[d] < 0:
                    for pos in range(tree.seg[d, 0], tree.seg[d, 1]):
                        current[tree.perm[0, pos]] = d
            for _ in range(PROPOSALS_PER_VISIT):
                p, new_cut[0], new_cut[1], new_cut[2] = _propose(points, tree, k, hull_k,
                                                                 nv_k, centroid)
                if p < 0:
                    continue
                for pos in range(start, end):
                    leaf_of[tree.perm[0, pos]] = current[tree.perm[0, pos]]
                new_fit, changed = _routed_fit(points, ranking, settings, tree, k, in_sub,
                                               n_nodes, use_rank, new_cut, p, node_stats,
                                               node_count, leaf_of, parent, node_changed,
                                               in_left)
                if not np.log(1.0 - np.random.random()) < new_fit - fit:
                    continue
                if not changed:
                    tree.pair[k] = p
                    tree.cut[k] = new_cut
                    accepted += 1
                    continue
                kept = tree.perm[:, start:end].copy()
                old_cut = tree.cut[k].copy()
                old_pair = tree.pair[k]
                old_seg = tree.seg[:n_nodes].copy()
                old_stats = tree.stats[:n_nodes].copy()
                old_perim = tree.perim[:n_nodes].copy()
                tree.perm[:, start:end] = ordered
                tree.pair[k] = p
                tree.cut[k] = new_cut
                ok = _rebuild(points, settings, tree, k, in_sub, n_nodes, go_left, buf,
                              hull_buf, node_changed, kept, old_seg)
                if ok:
                    new_prior, rest = log_prior(tree, n_nodes, settings.tau,
                                                settings.min_split, clock)
                    ok = not (stuck and rest > 0.0) and \
                        np.log(1.0 - np.random.random()) < new_prior - prior
                if ok:
                    prior = new_prior
                    # From the rebuilt statistics: the routed ones carry the rounding of
                    # their updates.
                    fit = _subtree_log_fit(points, ranking, settings, tree, in_sub, n_nodes,
                                           use_rank)
                    for pos in range(start, end):
                        current[tree.perm[0, pos]] = leaf_of[tree.perm[0, pos]]
                    accepted += 1
                    continue
                tree.pair[k] = old_pair
                tree.cut[k] = old_cut
                tree.seg[:n_nodes] = old_seg
                tree.stats[:n_nodes] = old_stats
                tree.perim[:n_nodes] = old_perim
                tree.perm[:, start:end] = kept
    return accepted
