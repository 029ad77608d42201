"""The budgeted BSP process on data, grown top-down one cut at a time.

A particle is a tree and its candidates (the bundles of flat arrays in
:mod:`sklearn_qbsp.kernels._arrays`) with room for ``capacity`` nodes; node ids are given in order
of birth, so the tree truncated at any time is a prefix of the arrays. Points live in one
permutation per feature pair (``perm[p]``), presorted lexicographically on that pair; a node owns
the segment ``seg[k, 0]:seg[k, 1]`` of every permutation, and a cut stably partitions the segment,
so the points of every leaf stay sorted and a hull costs one monotone-chain pass.

The process: with leaf rates ``PE_k`` (sums of hull perimeters) the next cut comes after an
``Exp(sum_k PE_k)`` wait, on leaf ``k`` with probability ``PE_k / sum PE``, on pair ``p`` with
probability ``P_p / PE_k``, in a direction with density ``w(t) / P_p`` and at a uniform offset.
The sampler keeps the wait from the process and proposes the rest with importance weights:

- each leaf holds ``n_candidates`` directions drawn at its birth (from the process, near the
  axis of a feature drawn from the leaf's screening with probability ``AXIS_MIX``, or on a pair
  of screened features, see :func:`_node_candidates`), each Rao-Blackwellised over the offset
  with a binned likelihood ratio ``rt``; ``zbar`` is their mean ratio;
- the leaf is chosen with probability proportional to ``PE_k * zbar_k``, a candidate in
  proportion to its ratio, a bin in proportion to ``rt``, and the offset inside the bin in
  proportion to the exact ratio;
- the incremental log weight is ``log(sum_k PE_k zbar_k / sum PE) + log(exact mean ratio over
  the bin) - log rt(bin) + ranking term``, an unbiased estimate of the target's ratio whatever
  ``rt`` is (a nested multiple-try), so the approximations cost variance only.

With ``n_candidates == 1`` and ``n_bins == 1`` this is the process itself (prior proposal).

Randomness comes from numba's generator, seeded from the caller's ``seed`` (``seed < 0`` goes on
with the stream of the previous call on this thread, which is how a growth that ran out of
capacity resumes without changing the result).
"""

import numpy as np
from numba import njit

from ._arrays import Candidates, Scratch
from .cut import draw_index, partition_by_line, projection_range, sample_direction
from .hull import lexsort_indices, monotone_chain, perimeter
from .polygon import supports_of
from .stats import lin_split_log_ratio, lin_split_term, posterior_mean, split_log_ratio

OK = 0
NEED_CAPACITY = 1
#: Probability that an axis slot's candidate cuts its feature alone (up to
#: ``AXIS_HALF_WIDTH``); otherwise it draws from the process, which keeps the proposal's
#: support that of the process.
AXIS_MIX = 0.99
#: Half-width (radians) of the axis component of the direction proposal.
AXIS_HALF_WIDTH = 0.001
#: Share of an axis slot's feature choice spread evenly over the features (the rest follows
#: the node's screening, see ``_screen``), so that every feature stays on offer.
UNIFORM_SHARE = 0.2
#: Probability that a process slot draws its pair from the screening's pairs ``rho`` rather
#: than in proportion to perimeter.
PAIR_MIX = 0.5
#: Equal bins of a node's range on a feature for the screening's axis splits.
SCREEN_BINS = 32


@njit(cache=True, nogil=True)
def _logsumexp(a):
    top = -np.inf
    for v in a:
        top = max(top, v)
    if top == -np.inf:
        return -np.inf
    acc = 0.0
    for v in a:
        acc += np.exp(v - top)
    return top + np.log(acc)


@njit(cache=True, nogil=True)
def _choose(log_p):
    """Index drawn with probability proportional to ``exp(log_p)``."""
    top = -np.inf
    for v in log_p:
        top = max(top, v)
    acc = np.empty(log_p.shape[0])
    total = 0.0
    for a in range(log_p.shape[0]):
        total += np.exp(log_p[a] - top)
        acc[a] = total
    target = np.random.random() * total
    for a in range(log_p.shape[0]):
        if target < acc[a]:
            return a
    return log_p.shape[0] - 1


@njit(cache=True, nogil=True)
def _segment_stats(points, perm0, start, end):
    """Weighted ``(n, sum y, sum y^2)`` of the points ``perm0[start:end]``."""
    y = points.y
    w = points.w
    n = 0.0
    s = 0.0
    q = 0.0
    for pos in range(start, end):
        p = perm0[pos]
        n += w[p]
        s += w[p] * y[p]
        q += w[p] * y[p] * y[p]
    return n, s, q


@njit(cache=True, nogil=True)
def node_perimeters(points, perm, start, end, hull_buf, out):
    """Perimeter of the node's hull on every pair (its segments must be sorted)."""
    for p in range(points.pair_i.shape[0]):
        xs = points.XT[points.pair_i[p]]
        ys = points.XT[points.pair_j[p]]
        nv = monotone_chain(xs, ys, perm[p], start, end, hull_buf)
        out[p] = perimeter(xs, ys, hull_buf, nv)


@njit(cache=True, nogil=True)
def _candidate(points, settings, xs, ys, verts, nv, ct, st, perm0, start, end, n_tot, s_tot,
               log_rt, refine):
    """Project the node's hull on ``(ct, st)`` and bin its points; fills ``log_rt`` and returns
    ``(lo, hi, log Z)``."""
    lo, hi = projection_range(xs, ys, verts, nv, ct, st)
    return lo, hi, _candidate_bins(points, settings, xs, ys, lo, hi, ct, st, perm0, start, end,
                                   n_tot, s_tot, log_rt, refine)


@njit(cache=True, nogil=True)
def _candidate_bins(points, settings, xs, ys, lo, hi, ct, st, perm0, start, end, n_tot, s_tot,
                    log_rt, refine):
    """Log ratio ``log_rt[b]`` of offsets in each of ``len(log_rt)`` equal bins of ``[lo, hi]``
    and ``log Z``, its mean.

    A bin's value is the larger of the exact ratios at its two edges; with ``refine`` the two
    best bins get their exact mean ratio instead, since a boundary that falls between two
    edges is what makes candidates differ.
    """
    if points.XL.shape[1] > 0:
        return _candidate_bins_lin(points, settings, xs, ys, lo, hi, ct, st, perm0, start, end,
                                   log_rt, refine)
    y = points.y
    w = points.w
    n_bins = log_rt.shape[0]
    if not hi - lo > 1e-12 * max(1.0, abs(lo), abs(hi)):
        return -np.inf
    m = end - start
    cnt = np.zeros(n_bins)
    sm = np.zeros(n_bins)
    pts = np.zeros(n_bins, dtype=np.int64)
    refine = refine and n_bins > 1
    proj = np.empty(m if refine else 0)
    bidx = np.empty(m if refine else 0, dtype=np.int64)
    scale = n_bins / (hi - lo)
    for pos in range(start, end):
        p = perm0[pos]
        v = xs[p] * ct + ys[p] * st
        b = min(max(int((v - lo) * scale), 0), n_bins - 1)
        cnt[b] += w[p]
        sm[b] += w[p] * y[p]
        pts[b] += 1
        if refine:
            proj[pos - start] = v
            bidx[pos - start] = b
    nl = 0.0
    sl = 0.0
    kl = 0
    prev_edge = 0.0
    for b in range(n_bins):
        nl += cnt[b]
        sl += sm[b]
        kl += pts[b]
        if kl == 0 or kl == m:
            edge = 0.0
        else:
            edge = split_log_ratio(nl, sl, max(n_tot - nl, 0.0), s_tot - sl, settings.sigma2,
                                   settings.prior_var)
        log_rt[b] = max(prev_edge, edge)
        prev_edge = edge
    if refine:
        order = np.argsort(log_rt)
        for b in (order[n_bins - 1], order[n_bins - 2]):
            vs = np.empty(pts[b])
            ws = np.empty(pts[b])
            ss = np.empty(pts[b])
            a = 0
            for pos in range(m):
                if bidx[pos] == b:
                    p = perm0[start + pos]
                    vs[a] = proj[pos]
                    ws[a] = w[p]
                    ss[a] = w[p] * y[p]
                    a += 1
            e_lo, e_hi = _bin_edges(lo, hi, b, n_bins)
            log_rt[b] = _bin_pieces(settings, vs, ws, ss, cnt[:b].sum(), sm[:b].sum(),
                                    pts[:b].sum(), m, e_lo, e_hi, n_tot, s_tot)[2]
    return _logsumexp(log_rt) - np.log(n_bins)


@njit(cache=True, nogil=True)
def _bin_edges(lo, hi, b, n_bins):
    step = (hi - lo) / n_bins
    return lo + b * step, (hi if b == n_bins - 1 else lo + (b + 1) * step)


@njit(cache=True, nogil=True)
def _bin_pieces(settings, vs, ws, ss, nl, sl, kl, n_pts, e_lo, e_hi, n_tot, s_tot):
    """The exact likelihood ratio of offsets inside one bin, constant between consecutive
    projections.

    ``vs, ws, ss`` are the projections, weights and weighted targets of the bin's points and
    ``nl, sl, kl`` the weight, weighted target sum and count below the bin. Returns
    ``(log_terms, bounds, log_mean)``: piece ``a`` is ``[bounds[a], bounds[a + 1])`` with
    ``log_terms[a] = log(length) + log ratio``, and ``log_mean`` is the log of the ratio's
    mean over the bin.
    """
    m = vs.shape[0]
    order = np.argsort(vs)
    log_terms = np.empty(m + 1)
    bounds = np.empty(m + 2)
    bounds[0] = e_lo
    for a in range(m):
        bounds[a + 1] = min(max(vs[order[a]], e_lo), e_hi)
    bounds[m + 1] = e_hi
    for a in range(m + 1):
        if a > 0:
            nl += ws[order[a - 1]]
            sl += ss[order[a - 1]]
            kl += 1
        length = bounds[a + 1] - bounds[a]
        if length <= 0.0 or kl == 0 or kl == n_pts:
            log_terms[a] = -np.inf
        else:
            log_terms[a] = np.log(length) + split_log_ratio(
                nl, sl, max(n_tot - nl, 0.0), s_tot - sl, settings.sigma2, settings.prior_var)
    return log_terms, bounds, _logsumexp(log_terms) - np.log(e_hi - e_lo)


@njit(cache=True, nogil=True)
def _bin_offsets(points, settings, xs, ys, ct, st, perm0, start, end, lo, hi, b, n_bins, n_tot,
                 s_tot):
    """:func:`_bin_pieces` of bin ``b`` of the projections on ``(ct, st)``."""
    if points.XL.shape[1] > 0:
        return _bin_offsets_lin(points, settings, xs, ys, ct, st, perm0, start, end, lo, hi, b,
                                n_bins)
    y = points.y
    w = points.w
    scale = n_bins / (hi - lo)
    v_buf = np.empty(end - start)
    w_buf = np.empty(end - start)
    s_buf = np.empty(end - start)
    nl = 0.0
    sl = 0.0
    # Typed int64 from the start: a literal 0 would make numba compile _bin_pieces once more,
    # for the constant.
    kl = np.int64(0)
    m = 0
    for pos in range(start, end):
        p = perm0[pos]
        v = xs[p] * ct + ys[p] * st
        bi = min(max(int((v - lo) * scale), 0), n_bins - 1)
        if bi < b:
            nl += w[p]
            sl += w[p] * y[p]
            kl += 1
        elif bi == b:
            v_buf[m] = v
            w_buf[m] = w[p]
            s_buf[m] = w[p] * y[p]
            m += 1
    e_lo, e_hi = _bin_edges(lo, hi, b, n_bins)
    return _bin_pieces(settings, v_buf[:m], w_buf[:m], s_buf[:m], nl, sl, kl, end - start, e_lo,
                       e_hi, n_tot, s_tot)


# Linear leaves (``points.XL`` has columns): the same bins and pieces, scored by the linear
# leaves' marginal likelihood (:func:`sklearn_qbsp.kernels.stats.lin_split_term`) from
# per-bin sums of ``w x x'`` and ``w y x``: O(m p^2) to bin a candidate's m points, O(p^3) per
# bin edge and per piece of a refined bin.


@njit(cache=True, nogil=True)
def _add_point(XL, y, w, pt, xx, xy, sign):
    """Add (``sign = 1``) or remove (``sign = -1``) point ``pt``'s ``w x x'`` and ``w y x``."""
    p = XL.shape[1]
    wp = sign * w[pt]
    for i in range(p):
        xi = wp * XL[pt, i]
        xy[i] += xi * y[pt]
        for j in range(p):
            xx[i, j] += xi * XL[pt, j]


@njit(cache=True, nogil=True)
def lin_segment_stats(points, perm0, start, end):
    """Weighted ``(XX, Xy)`` of the regressors of the points ``perm0[start:end]``."""
    p = points.XL.shape[1]
    xx = np.zeros((p, p))
    xy = np.zeros(p)
    for pos in range(start, end):
        _add_point(points.XL, points.y, points.w, perm0[pos], xx, xy, 1.0)
    return xx, xy


@njit(cache=True, nogil=True)
def _candidate_bins_lin(points, settings, xs, ys, lo, hi, ct, st, perm0, start, end, log_rt,
                        refine):
    """:func:`_candidate_bins` with linear leaves."""
    XL = points.XL
    y = points.y
    w = points.w
    n_bins = log_rt.shape[0]
    if not hi - lo > 1e-12 * max(1.0, abs(lo), abs(hi)):
        return -np.inf
    p = XL.shape[1]
    m = end - start
    bxx = np.zeros((n_bins, p, p))
    bxy = np.zeros((n_bins, p))
    pts = np.zeros(n_bins, dtype=np.int64)
    refine = refine and n_bins > 1
    proj = np.empty(m if refine else 0)
    bidx = np.empty(m if refine else 0, dtype=np.int64)
    scale = n_bins / (hi - lo)
    for pos in range(start, end):
        pt = perm0[pos]
        v = xs[pt] * ct + ys[pt] * st
        b = min(max(int((v - lo) * scale), 0), n_bins - 1)
        _add_point(XL, y, w, pt, bxx[b], bxy[b], 1.0)
        pts[b] += 1
        if refine:
            proj[pos - start] = v
            bidx[pos - start] = b
    txx = bxx.sum(axis=0)
    txy = bxy.sum(axis=0)
    t_tot = lin_split_term(txx, txy, settings.sigma2, settings.prior_var)
    cxx = np.zeros((p, p))
    cxy = np.zeros(p)
    kl = 0
    prev_edge = 0.0
    for b in range(n_bins):
        cxx += bxx[b]
        cxy += bxy[b]
        kl += pts[b]
        if kl == 0 or kl == m:
            edge = 0.0
        else:
            edge = (lin_split_term(cxx, cxy, settings.sigma2, settings.prior_var)
                    + lin_split_term(txx - cxx, txy - cxy, settings.sigma2, settings.prior_var)
                    - t_tot)
        log_rt[b] = max(prev_edge, edge)
        prev_edge = edge
    if refine:
        order = np.argsort(log_rt)
        for b in (order[n_bins - 1], order[n_bins - 2]):
            vs = np.empty(pts[b])
            idx = np.empty(pts[b], dtype=np.int64)
            a = 0
            for pos in range(m):
                if bidx[pos] == b:
                    vs[a] = proj[pos]
                    idx[a] = perm0[start + pos]
                    a += 1
            e_lo, e_hi = _bin_edges(lo, hi, b, n_bins)
            log_rt[b] = _bin_pieces_lin(points, settings, vs, idx, bxx[:b].sum(axis=0),
                                        bxy[:b].sum(axis=0), pts[:b].sum(), m, e_lo, e_hi,
                                        txx, txy)[2]
    return _logsumexp(log_rt) - np.log(n_bins)


@njit(cache=True, nogil=True)
def _bin_pieces_lin(points, settings, vs, idx, cxx, cxy, kl, n_pts, e_lo, e_hi, txx, txy):
    """:func:`_bin_pieces` with linear leaves: ``idx`` are the bin's points, ``cxx, cxy`` the
    statistics below the bin (updated in place) and ``txx, txy`` the node's."""
    m = vs.shape[0]
    order = np.argsort(vs)
    log_terms = np.empty(m + 1)
    bounds = np.empty(m + 2)
    bounds[0] = e_lo
    for a in range(m):
        bounds[a + 1] = min(max(vs[order[a]], e_lo), e_hi)
    bounds[m + 1] = e_hi
    t_tot = lin_split_term(txx, txy, settings.sigma2, settings.prior_var)
    for a in range(m + 1):
        if a > 0:
            _add_point(points.XL, points.y, points.w, idx[order[a - 1]], cxx, cxy, 1.0)
            kl += 1
        length = bounds[a + 1] - bounds[a]
        if length <= 0.0 or kl == 0 or kl == n_pts:
            log_terms[a] = -np.inf
        else:
            log_terms[a] = np.log(length) + (
                lin_split_term(cxx, cxy, settings.sigma2, settings.prior_var)
                + lin_split_term(txx - cxx, txy - cxy, settings.sigma2, settings.prior_var)
                - t_tot)
    return log_terms, bounds, _logsumexp(log_terms) - np.log(e_hi - e_lo)


@njit(cache=True, nogil=True)
def _bin_offsets_lin(points, settings, xs, ys, ct, st, perm0, start, end, lo, hi, b, n_bins):
    """:func:`_bin_offsets` with linear leaves."""
    XL = points.XL
    p = XL.shape[1]
    scale = n_bins / (hi - lo)
    v_buf = np.empty(end - start)
    i_buf = np.empty(end - start, dtype=np.int64)
    cxx = np.zeros((p, p))
    cxy = np.zeros(p)
    txx = np.zeros((p, p))
    txy = np.zeros(p)
    kl = np.int64(0)
    m = 0
    for pos in range(start, end):
        pt = perm0[pos]
        v = xs[pt] * ct + ys[pt] * st
        bi = min(max(int((v - lo) * scale), 0), n_bins - 1)
        _add_point(XL, points.y, points.w, pt, txx, txy, 1.0)
        if bi < b:
            _add_point(XL, points.y, points.w, pt, cxx, cxy, 1.0)
            kl += 1
        elif bi == b:
            v_buf[m] = v
            i_buf[m] = pt
            m += 1
    e_lo, e_hi = _bin_edges(lo, hi, b, n_bins)
    return _bin_pieces_lin(points, settings, v_buf[:m], i_buf[:m], cxx, cxy, kl, end - start,
                           e_lo, e_hi, txx, txy)


@njit(cache=True, nogil=True)
def _split_log_ratio_of(points, settings, perm0, start, mid, end, left_stats, right_stats):
    """The split's exact log marginal-likelihood ratio: of the constant leaves from their
    ``stats`` rows, of the linear leaves from the segments' regressors."""
    if points.XL.shape[1] > 0:
        xxl, xyl = lin_segment_stats(points, perm0, start, mid)
        xxt, xyt = lin_segment_stats(points, perm0, start, end)
        return lin_split_log_ratio(xxl, xyl, xxt, xyt, settings.sigma2, settings.prior_var)
    return split_log_ratio(left_stats[0], left_stats[1], right_stats[0], right_stats[1],
                           settings.sigma2, settings.prior_var)


@njit(cache=True, nogil=True)
def _log_rank(ranking, settings, perm0, start, end, go_left, parent, left, right):
    """Ranking term of a split: minus the change in the weighted count of greedy-action
    disagreements, from the ``stats`` rows of the parent and its two children."""
    mean_parent = posterior_mean(parent[0], parent[1], settings.sigma2, settings.prior_var)
    mean_left = posterior_mean(left[0], left[1], settings.sigma2, settings.prior_var)
    mean_right = posterior_mean(right[0], right[1], settings.sigma2, settings.prior_var)
    delta = 0.0
    for pos in range(start, end):
        p = perm0[pos]
        mode = ranking.mode[p]
        if mode == 0:
            continue
        new = mean_left if go_left[p] else mean_right
        if mode > 0:
            old_ok = mean_parent > ranking.thr[p]
            new_ok = new > ranking.thr[p]
        else:
            old_ok = mean_parent < ranking.thr[p]
            new_ok = new < ranking.thr[p]
        if old_ok != new_ok:
            delta += ranking.cost[p] if old_ok else -ranking.cost[p]
    return -delta


@njit(cache=True, nogil=True)
def _feature_perimeter(perim_k, pair_i, pair_j, f):
    """Sum of the node's perimeters over the pairs that contain feature ``f``."""
    total = 0.0
    for p in range(perim_k.shape[0]):
        if pair_i[p] == f or pair_j[p] == f:
            total += perim_k[p]
    return total


@njit(cache=True, nogil=True)
def _screen(points, settings, perm0, start, end, stats_k, perim_k, pi, rho):
    """The informed parts of a node's proposal: over features ``pi``, over pairs ``rho``.

    ``pi[f]`` is ``1 - UNIFORM_SHARE`` shared in proportion to the best axis split's
    between-sides sum of squares on feature ``f`` (over ``SCREEN_BINS`` equal bins of the
    node's range, as a share of the node's sum of squares rounded down to 9 digits) plus
    ``UNIFORM_SHARE`` shared equally, over the features whose pairs have a positive perimeter
    (0 for the others). ``rho[p]`` is proportional to ``pi[i] pi[j]``
    over the pairs of positive perimeter: the pairs of two features that each explain the
    target. Both are functions of the node's data only, so the slots stay independent draws
    and the multiple-try weights exact.
    """
    n_real = settings.n_real
    y = points.y
    w = points.w
    mean = stats_k[1] / stats_k[0] if stats_k[0] > 0 else 0.0
    sst = stats_k[2] - stats_k[1] * mean if stats_k[0] > 0 else 0.0
    if not sst > 1e-9 * stats_k[2]:
        sst = 0.0  # a constant target, up to rounding
    cnt = np.empty(SCREEN_BINS)
    sm = np.empty(SCREEN_BINS)
    pts = np.empty(SCREEN_BINS, dtype=np.int64)
    gain_total = 0.0
    n_open = 0
    for f in range(n_real):
        pi[f] = 0.0
        # pi < 0 marks a feature of no open pair until the shares below are set.
        if _feature_perimeter(perim_k, points.pair_i, points.pair_j, f) <= 0.0:
            pi[f] = -1.0
            continue
        n_open += 1
        xs = points.XT[f]
        lo = np.inf
        hi = -np.inf
        for pos in range(start, end):
            v = xs[perm0[pos]]
            lo = min(lo, v)
            hi = max(hi, v)
        if not hi > lo:
            continue
        cnt[:] = 0.0
        sm[:] = 0.0
        pts[:] = 0
        scale = SCREEN_BINS / (hi - lo)
        for pos in range(start, end):
            q = perm0[pos]
            b = min(int((xs[q] - lo) * scale), SCREEN_BINS - 1)
            cnt[b] += w[q]
            sm[b] += w[q] * (y[q] - mean)
            pts[b] += 1
        nl = 0.0
        sl = 0.0
        kl = 0
        best = 0.0
        for b in range(SCREEN_BINS - 1):
            nl += cnt[b]
            sl += sm[b]
            kl += pts[b]
            # Sides are empty by their point counts: the weights' rounding would leave a
            # hair of weight on an empty side and a huge score.
            if 0 < kl < end - start and nl > 0.0:
                best = max(best, sl * sl / nl + sl * sl / max(stats_k[0] - nl, 1e-300))
        # On the node's sum of squares, to 9 digits: a node whose target is constant has
        # gains of pure rounding, which must not steer the proposal (nor differ between a
        # weight and that many repeated rows).
        pi[f] = np.floor(best / sst * 1e9) / 1e9 if sst > 0.0 else 0.0
        gain_total += pi[f]
    for f in range(n_real):
        if pi[f] < 0.0:
            pi[f] = 0.0
            continue
        share = pi[f] / gain_total if gain_total > 0.0 else 1.0 / n_open
        pi[f] = (1.0 - UNIFORM_SHARE) * share + UNIFORM_SHARE / n_open
    rho_total = 0.0
    for p in range(rho.shape[0]):
        i = points.pair_i[p]
        j = points.pair_j[p]
        rho[p] = 0.0
        if perim_k[p] > 0.0 and i < n_real and j < n_real:
            rho[p] = pi[i] * pi[j]
        rho_total += rho[p]
    if rho_total > 0.0:
        rho /= rho_total


@njit(cache=True, nogil=True)
def _axis_feature(pair_i, pair_j, p, t):
    """The feature that direction ``t`` on pair ``p`` cuts alone (within
    ``AXIS_HALF_WIDTH``), or -1."""
    if min(t, np.pi - t) < AXIS_HALF_WIDTH:
        return pair_i[p]
    if abs(t - 0.5 * np.pi) < AXIS_HALF_WIDTH:
        return pair_j[p]
    return -1


@njit(cache=True, nogil=True)
def _log_slot_ratio(width_t, perim_k, pair_i, pair_j, p, t, axis_slot, pi, rho):
    """``log p / q`` of direction ``t`` on pair ``p`` for a candidate slot.

    The process draws ``(p, t)`` with density ``w_p(t) / PE``. An axis slot's proposal is
    ``q = (1 - AXIS_MIX) p + AXIS_MIX sum_f pi_f A_f``, where ``A_f`` picks a pair containing
    ``f`` in proportion to its perimeter and ``t`` uniformly within ``AXIS_HALF_WIDTH`` of the
    direction that cuts ``f`` alone; a process slot's is ``q = ((1 - PAIR_MIX) P_p / PE +
    PAIR_MIX rho_p) w_p(t) / P_p`` (``rho`` all zero: the process itself).
    """
    total = perim_k.sum()
    prior = width_t / total
    if axis_slot:
        axis = 0.0
        f = _axis_feature(pair_i, pair_j, p, t)
        if f >= 0 and f < pi.shape[0] and pi[f] > 0.0:
            axis = pi[f] * perim_k[p] / _feature_perimeter(perim_k, pair_i, pair_j, f) \
                / (2.0 * AXIS_HALF_WIDTH)
        return np.log(prior) - np.log((1.0 - AXIS_MIX) * prior + AXIS_MIX * axis)
    if rho.sum() <= 0.0:
        return 0.0
    pair_prior = perim_k[p] / total
    return np.log(pair_prior) - np.log((1.0 - PAIR_MIX) * pair_prior + PAIR_MIX * rho[p])


@njit(cache=True, nogil=True)
def _draw_pair(perim_k, pair_i, pair_j, f, weights):
    """A pair drawn in proportion to its perimeter, among those containing ``f`` if
    ``f >= 0``; ``weights`` is scratch of one entry per pair."""
    if f < 0:
        return draw_index(perim_k, perim_k.sum())
    for q in range(perim_k.shape[0]):
        weights[q] = perim_k[q] if pair_i[q] == f or pair_j[q] == f else 0.0
    return draw_index(weights, weights.sum())


@njit(cache=True, nogil=True)
def new_candidates(capacity, n_candidates):
    """Zeroed :class:`Candidates` for ``capacity`` nodes of ``n_candidates`` slots each."""
    return Candidates(np.zeros((capacity, n_candidates), dtype=np.int64),
                      np.zeros((capacity, n_candidates, 2)),
                      np.zeros((capacity, n_candidates, 2)),
                      np.zeros((capacity, n_candidates)), np.zeros(capacity))


@njit(cache=True, nogil=True)
def _scratch(points, settings):
    """Work buffers for the candidates of one node at a time."""
    n_pairs = points.pair_i.shape[0]
    return Scratch(np.empty((n_pairs, points.XT.shape[1] + 1), dtype=np.int64),
                   np.empty(n_pairs, dtype=np.int64),
                   np.empty((settings.n_candidates, settings.n_bins)), np.empty(n_pairs))


@njit(cache=True, nogil=True)
def _node_screen(points, settings, tree, k, perim_k):
    """Node ``k``'s screening ``(pi, rho)`` (see :func:`_screen`; zeros when not informed)."""
    pi = np.zeros(settings.n_real)
    rho = np.zeros(perim_k.shape[0])
    if settings.n_candidates > 1:
        _screen(points, settings, tree.perm[0], tree.seg[k, 0], tree.seg[k, 1], tree.stats[k],
                perim_k, pi, rho)
    return pi, rho


@njit(cache=True, nogil=True)
def _node_candidates(points, settings, tree, k, perim_k, pi, rho, cand, scratch, skip):
    """Fill every candidate slot of node ``k`` but ``skip`` (which the caller filled) with a
    direction from its proposal, and set the node's log mean ratio ``cand.zbar[k]``.

    Without ``informed`` proposals (one candidate) a slot draws from the process (pair
    ``P_p / PE``, direction ``w(t) / P_p``). Informed, the first ``n_candidates // 2`` slots
    are axis slots: a feature ``f`` drawn from the node's screening ``pi`` (see
    :func:`_screen`) is cut alone, up to a tilt of at most ``AXIS_HALF_WIDTH``, with
    probability ``AXIS_MIX``; the other slots draw their pair from the screening's pairs
    ``rho`` with probability ``PAIR_MIX`` and in proportion to perimeter otherwise, and their
    direction from the process. Every proposal covers the process; slots are independent
    draws, so the multiple-try weights stay exact, and ``cand.logz`` carries each slot's
    ``log p / q``. ``perim_k`` is the node's perimeter on every pair, ``pi, rho`` its
    screening (:func:`_node_screen`) and ``scratch.hull_nv[p] < 0`` marks hulls still to
    compute from the (sorted) segment.
    """
    pair_i = points.pair_i
    pair_j = points.pair_j
    hull_vs, hull_nv, log_rt = scratch.hull_vs, scratch.hull_nv, scratch.log_rt
    perm = tree.perm
    start = tree.seg[k, 0]
    end = tree.seg[k, 1]
    n_cand = settings.n_candidates
    informed = n_cand > 1
    rho_total = rho.sum()
    log_z = cand.logz[k]
    for c in range(n_cand):
        if c == skip:
            continue
        axis_slot = informed and c < n_cand // 2
        f = draw_index(pi, 1.0) if axis_slot else -1
        axis_cut = f >= 0 and np.random.random() < AXIS_MIX
        if axis_cut:
            p = _draw_pair(perim_k, pair_i, pair_j, f, scratch.pair_w)
        elif not axis_slot and informed and rho_total > 0.0 \
                and np.random.random() < PAIR_MIX:
            p = draw_index(rho, 1.0)
        else:
            # np.int64: a literal -1 would make numba compile _draw_pair once more, for the
            # constant.
            p = _draw_pair(perim_k, pair_i, pair_j, np.int64(-1), scratch.pair_w)
        xs = points.XT[pair_i[p]]
        ys = points.XT[pair_j[p]]
        if hull_nv[p] < 0:
            hull_nv[p] = monotone_chain(xs, ys, perm[p], start, end, hull_vs[p])
        if axis_cut:
            axis = 0.0 if pair_i[p] == f else 0.5 * np.pi
            t = (axis + (2.0 * np.random.random() - 1.0) * AXIS_HALF_WIDTH) % np.pi
        else:
            t = sample_direction(xs, ys, hull_vs[p], hull_nv[p], np.random.random(),
                                 np.random.random())
        ct = np.cos(t)
        st = np.sin(t)
        lo, hi, log_z[c] = _candidate(points, settings, xs, ys, hull_vs[p], hull_nv[p], ct, st,
                                      perm[0], start, end, tree.stats[k, 0], tree.stats[k, 1],
                                      log_rt[c], informed)
        if log_z[c] > -np.inf and informed:
            log_z[c] += _log_slot_ratio(hi - lo, perim_k, pair_i, pair_j, p, t, axis_slot, pi,
                                        rho)
        cand.pair[k, c] = p
        cand.dir[k, c, 0] = ct
        cand.dir[k, c, 1] = st
        cand.lohi[k, c, 0] = lo
        cand.lohi[k, c, 1] = hi
    cand.zbar[k] = _logsumexp(log_z) - np.log(n_cand)


@njit(cache=True, nogil=True)
def _new_leaf(points, settings, tree, k, cand, scratch):
    """Perimeters and fresh candidates of leaf ``k`` (its segments must be sorted)."""
    node_perimeters(points, tree.perm, tree.seg[k, 0], tree.seg[k, 1], scratch.hull_vs[0],
                    tree.perim[k])
    scratch.hull_nv[:] = -1
    pi, rho = _node_screen(points, settings, tree, k, tree.perim[k])
    # np.int64: reference_log_weights passes a slot here, and a literal -1 would make numba
    # compile _node_candidates (and all it calls) once more, for the constant.
    _node_candidates(points, settings, tree, k, tree.perim[k], pi, rho, cand, scratch,
                     np.int64(-1))


@njit(cache=True, nogil=True)
def cuttable(seg, stats, perim, k, min_split):
    """Whether the process may cut node ``k``: at least two points, weight ``min_split`` and
    a positive rate (SPEC section 3). The one definition of the target's cuttable leaves."""
    return seg[k, 1] - seg[k, 0] >= 2 and stats[k, 0] >= min_split and perim[k].sum() > 0.0


@njit(cache=True, nogil=True)
def cuttable_nodes(seg, stats, perim, n_nodes, min_split):
    """:func:`cuttable` of nodes ``0 .. n_nodes - 1``, as a boolean array."""
    out = np.zeros(n_nodes, dtype=np.bool_)
    for k in range(n_nodes):
        out[k] = cuttable(seg, stats, perim, k, min_split)
    return out


@njit(cache=True, nogil=True)
def _eligible(tree, zbar, k, min_split):
    """A leaf the sampler may cut: cuttable, with a candidate of positive weight."""
    return (tree.left[k] < 0 and cuttable(tree.seg, tree.stats, tree.perim, k, min_split)
            and zbar[k] > -np.inf)


@njit(cache=True, nogil=True)
def _offset_terms(points, settings, xs, ys, ct, st, perm0, start, end, lo, hi, n_tot, s_tot,
                  log_rt, b, informed):
    """Pieces of the offset proposal inside bin ``b`` (see :func:`_bin_offsets`); without
    refinement the bin is one piece of uniform density."""
    if informed:
        return _bin_offsets(points, settings, xs, ys, ct, st, perm0, start, end, lo, hi, b,
                            log_rt.shape[0], n_tot, s_tot)
    e_lo, e_hi = _bin_edges(lo, hi, b, log_rt.shape[0])
    return np.zeros(1), np.array([e_lo, e_hi]), np.nan


@njit(cache=True, nogil=True)
def prepare_leaves(points, settings, tree, cand, n_nodes, seed):
    """Perimeters and fresh candidates for every leaf (their segments must be sorted)."""
    np.random.seed(seed)
    scratch = _scratch(points, settings)
    for k in range(n_nodes):
        if tree.left[k] < 0:
            _new_leaf(points, settings, tree, k, cand, scratch)


@njit(cache=True, nogil=True)
def grow(points, ranking, settings, tree, cand, n_nodes, n_leaves, clock, time_limit,
         leaf_limit, seed):
    """Make the particle's cuts until the clock passes ``min(time_limit, settings.tau)`` or it
    has ``leaf_limit`` leaves.

    Returns ``(n_nodes, n_leaves, log_weight_increment, clock, status)``; ``status`` is
    ``NEED_CAPACITY`` when the arrays are full (grow them and call again with ``seed=-1``).
    """
    if seed >= 0:
        np.random.seed(seed)
    perm, seg, left, right, pair, cut, times, perim, stats = tree
    XT = points.XT
    n = XT.shape[1]
    informed = settings.n_candidates > 1
    use_rank = ranking.cost.shape[0] == n
    go_left = np.zeros(n, dtype=np.bool_)
    buf = np.empty(n, dtype=perm.dtype)
    scratch = _scratch(points, settings)
    log_rt = scratch.log_rt
    log_p = np.empty(left.shape[0])
    limit = min(time_limit, settings.tau)
    log_w = 0.0
    while n_leaves < leaf_limit:
        total = 0.0
        for k in range(n_nodes):
            log_p[k] = -np.inf
            if _eligible(tree, cand.zbar, k, settings.min_split):
                rate = perim[k].sum()
                total += rate
                log_p[k] = np.log(rate) + cand.zbar[k]
        if total == 0.0:
            break
        if n_nodes + 2 > left.shape[0]:
            return n_nodes, n_leaves, log_w, clock, NEED_CAPACITY
        t_next = clock - np.log(1.0 - np.random.random()) / total
        if t_next > limit:
            if limit < np.inf:
                clock = limit
            break
        log_leaf = _logsumexp(log_p[:n_nodes]) - np.log(total)
        k = _choose(log_p[:n_nodes])
        c = _choose(cand.logz[k])
        start = seg[k, 0]
        end = seg[k, 1]
        n_tot = stats[k, 0]
        s_tot = stats[k, 1]
        p = cand.pair[k, c]
        xs = XT[points.pair_i[p]]
        ys = XT[points.pair_j[p]]
        ct = cand.dir[k, c, 0]
        st = cand.dir[k, c, 1]
        lo = cand.lohi[k, c, 0]
        hi = cand.lohi[k, c, 1]
        _candidate_bins(points, settings, xs, ys, lo, hi, ct, st, perm[0], start, end, n_tot,
                        s_tot, log_rt[0], informed)
        b = _choose(log_rt[0])
        log_terms, bounds, log_offset = _offset_terms(
            points, settings, xs, ys, ct, st, perm[0], start, end, lo, hi, n_tot, s_tot,
            log_rt[0], b, informed)
        if log_offset == -np.inf:
            cand.zbar[k] = -np.inf
            continue
        a = _choose(log_terms)
        u = bounds[a] + np.random.random() * (bounds[a + 1] - bounds[a])
        n_left_pts = partition_by_line(perm, start, end, xs, ys, ct, st, u, go_left, buf)
        if n_left_pts == 0 or n_left_pts == end - start:
            cand.zbar[k] = -np.inf  # a cut lost to rounding: the leaf stays a leaf
            continue
        mid = start + n_left_pts
        kl = n_nodes
        kr = n_nodes + 1
        stats[kl, 0], stats[kl, 1], stats[kl, 2] = _segment_stats(points, perm[0], start, mid)
        stats[kr, 0] = stats[k, 0] - stats[kl, 0]
        stats[kr, 1] = stats[k, 1] - stats[kl, 1]
        stats[kr, 2] = stats[k, 2] - stats[kl, 2]
        if not informed:
            log_offset = _split_log_ratio_of(points, settings, perm[0], start, mid, end,
                                             stats[kl], stats[kr])
        log_rank = 0.0
        if use_rank:
            log_rank = _log_rank(ranking, settings, perm[0], start, end, go_left, stats[k],
                                 stats[kl], stats[kr])
        log_w += log_leaf + log_offset + log_rank - log_rt[0, b]
        seg[kl, 0] = start
        seg[kl, 1] = mid
        seg[kr, 0] = mid
        seg[kr, 1] = end
        for child in (kl, kr):
            _new_leaf(points, settings, tree, child, cand, scratch)
            left[child] = -1
            right[child] = -1
            pair[child] = -1
            times[child, 0] = t_next
            times[child, 1] = np.inf
        left[k] = kl
        right[k] = kr
        pair[k] = p
        cut[k, 0] = ct
        cut[k, 1] = st
        cut[k, 2] = u
        times[k, 1] = t_next
        n_nodes += 2
        n_leaves += 1
        clock = t_next
    return n_nodes, n_leaves, log_w, clock, OK


@njit(cache=True, nogil=True)
def reference_log_weights(points, ranking, settings, tree, hull_offsets, hull_idx, n_cuts,
                          seed):
    """Incremental log weight of each cut of a reference tree under the sampler's proposal.

    Every node gets candidates as it would in :func:`grow`, except that a node the reference
    cuts holds that cut in one slot (the conditional multiple-try construction). Cut ``j`` is
    the one that created nodes ``2j + 1`` and ``2j + 2``; ``hull_idx`` holds each node's hull
    (see :func:`node_hulls`). Only the tree's ``perm, seg, left, right, pair, cut, stats`` are
    read: perimeters come from the hulls.
    """
    np.random.seed(seed)
    XT = points.XT
    pair_i = points.pair_i
    pair_j = points.pair_j
    perm = tree.perm
    seg = tree.seg
    left = tree.left
    right = tree.right
    cut = tree.cut
    stats = tree.stats
    n = XT.shape[1]
    n_pairs = pair_i.shape[0]
    n_nodes = 2 * n_cuts + 1
    n_cand = settings.n_candidates
    n_bins = settings.n_bins
    informed = n_cand > 1
    use_rank = ranking.cost.shape[0] == n
    go_left = np.zeros(n, dtype=np.bool_)
    scratch = _scratch(points, settings)
    hull_vs, hull_nv, log_rt = scratch.hull_vs, scratch.hull_nv, scratch.log_rt
    cand = new_candidates(n_nodes, n_cand)
    perim = np.zeros((n_nodes, n_pairs))
    cut_step = np.full(n_nodes, n_cuts + 1, dtype=np.int64)
    log_corr = np.zeros(n_cuts)
    for k in range(n_nodes):
        for p in range(n_pairs):
            a = hull_offsets[k, p]
            nv = hull_offsets[k, p + 1] - a
            hull_vs[p, :nv] = hull_idx[a:a + nv]
            hull_nv[p] = nv
            perim[k, p] = perimeter(XT[pair_i[p]], XT[pair_j[p]], hull_vs[p], nv)
        start = seg[k, 0]
        end = seg[k, 1]
        n_tot = stats[k, 0]
        s_tot = stats[k, 1]
        pi, rho = _node_screen(points, settings, tree, k, perim[k])
        # The reference cut takes a uniformly chosen slot, as in the extended target.
        slot = int(np.random.random() * n_cand) if left[k] >= 0 else -1
        p = max(tree.pair[k], 0)
        xs = XT[pair_i[p]]
        ys = XT[pair_j[p]]
        if slot >= 0:
            cand.pair[k, slot] = p
            cand.dir[k, slot, 0] = cut[k, 0]
            cand.dir[k, slot, 1] = cut[k, 1]
            lo, hi, cand.logz[k, slot] = _candidate(
                points, settings, xs, ys, hull_vs[p], hull_nv[p], cut[k, 0], cut[k, 1], perm[0],
                start, end, n_tot, s_tot, log_rt[slot], informed)
            cand.lohi[k, slot, 0] = lo
            cand.lohi[k, slot, 1] = hi
            if cand.logz[k, slot] > -np.inf and informed:
                t = np.arctan2(cut[k, 1], cut[k, 0]) % np.pi
                cand.logz[k, slot] += _log_slot_ratio(hi - lo, perim[k], pair_i, pair_j, p, t,
                                                      slot < n_cand // 2, pi, rho)
        _node_candidates(points, settings, tree, k, perim[k], pi, rho, cand, scratch, slot)
        if slot < 0:
            continue
        j = (left[k] - 1) // 2
        cut_step[k] = j
        lo = cand.lohi[k, slot, 0]
        hi = cand.lohi[k, slot, 1]
        if not hi > lo:
            log_corr[j] = -np.inf
            continue
        _candidate_bins(points, settings, xs, ys, lo, hi, cut[k, 0], cut[k, 1], perm[0], start,
                        end, n_tot, s_tot, log_rt[0], informed)
        b = min(max(int((cut[k, 2] - lo) / (hi - lo) * n_bins), 0), n_bins - 1)
        kl = left[k]
        kr = right[k]
        if informed:
            log_offset = _bin_offsets(points, settings, xs, ys, cut[k, 0], cut[k, 1], perm[0],
                                      start, end, lo, hi, b, n_bins, n_tot, s_tot)[2]
        else:
            log_offset = _split_log_ratio_of(points, settings, perm[0], start, seg[kl, 1], end,
                                             stats[kl], stats[kr])
        log_rank = 0.0
        if use_rank:
            for pos in range(seg[kl, 0], seg[kl, 1]):
                go_left[perm[0, pos]] = True
            for pos in range(seg[kr, 0], seg[kr, 1]):
                go_left[perm[0, pos]] = False
            log_rank = _log_rank(ranking, settings, perm[0], start, end, go_left, stats[k],
                                 stats[kl], stats[kr])
        log_corr[j] = log_offset + log_rank - log_rt[0, b]
    out = np.empty(n_cuts)
    log_p = np.empty(n_nodes)
    for j in range(n_cuts):
        total = 0.0
        for k in range(2 * j + 1):
            log_p[k] = -np.inf
            if cut_step[k] >= j and cuttable(seg, stats, perim, k, settings.min_split) \
                    and cand.zbar[k] > -np.inf:
                total += perim[k].sum()
                log_p[k] = np.log(perim[k].sum()) + cand.zbar[k]
        out[j] = _logsumexp(log_p[:2 * j + 1]) - np.log(total) + log_corr[j]
    return out


@njit(cache=True, nogil=True)
def node_hulls(points, tree, n_nodes):
    """Hull vertex indices of every node on every pair, children merged into parents.

    Leaves' segments must be sorted. Returns ``(offsets, idx)``: node ``k``'s hull on pair ``p``
    is ``idx[offsets[k, p]:offsets[k, p + 1]]`` (offsets has ``n_pairs + 1`` columns, and
    ``offsets[k, n_pairs] == offsets[k + 1, 0]``).
    """
    n_pairs = points.pair_i.shape[0]
    n = points.XT.shape[1]
    left = tree.left
    right = tree.right
    per_node = [np.empty(0, dtype=np.int64) for _ in range(n_nodes * n_pairs)]
    hull_buf = np.empty(n + 1, dtype=np.int64)
    for k in range(n_nodes - 1, -1, -1):
        for p in range(n_pairs):
            xs = points.XT[points.pair_i[p]]
            ys = points.XT[points.pair_j[p]]
            if left[k] < 0:
                nv = monotone_chain(xs, ys, tree.perm[p], tree.seg[k, 0], tree.seg[k, 1],
                                    hull_buf)
                per_node[k * n_pairs + p] = hull_buf[:nv].copy()
            else:
                a = per_node[left[k] * n_pairs + p]
                b = per_node[right[k] * n_pairs + p]
                merged = np.concatenate((a, b))
                lexsort_indices(xs, ys, merged)
                nv = monotone_chain(xs, ys, merged, 0, merged.shape[0], hull_buf)
                per_node[k * n_pairs + p] = hull_buf[:nv].copy()
    offsets = np.zeros((n_nodes, n_pairs + 1), dtype=np.int64)
    total = 0
    for k in range(n_nodes):
        for p in range(n_pairs):
            offsets[k, p] = total
            total += per_node[k * n_pairs + p].shape[0]
        offsets[k, n_pairs] = total
    idx = np.empty(total, dtype=np.int64)
    for k in range(n_nodes):
        for p in range(n_pairs):
            a = offsets[k, p]
            v = per_node[k * n_pairs + p]
            idx[a:a + v.shape[0]] = v
    return offsets, idx


@njit(cache=True, nogil=True)
def node_supports(points, tree, n_nodes, out):
    """Bounded hull (support values, :mod:`.polygon`) of every node on every pair into ``out``
    (n_nodes, n_pairs, K): from the points for a leaf, the children's maximum for a parent."""
    for k in range(n_nodes - 1, -1, -1):
        for p in range(points.pair_i.shape[0]):
            if tree.left[k] < 0:
                supports_of(points.XT[points.pair_i[p]], points.XT[points.pair_j[p]],
                            tree.perm[0], tree.seg[k, 0], tree.seg[k, 1], out[k, p])
            else:
                # Element by element: an array assignment makes numba compile its shape-mismatch
                # error message (string formatting), seconds of a cold fit.
                for d in range(out.shape[2]):
                    out[k, p, d] = np.maximum(out[tree.left[k], p, d], out[tree.right[k], p, d])


@njit(cache=True, nogil=True)
def hull_perimeters(points, offsets, idx, out):
    """Perimeter of every node's hull on every pair, from :func:`node_hulls`' output."""
    for k in range(offsets.shape[0]):
        for p in range(points.pair_i.shape[0]):
            verts = idx[offsets[k, p]:offsets[k, p + 1]]
            out[k, p] = perimeter(points.XT[points.pair_i[p]], points.XT[points.pair_j[p]],
                                  verts, verts.shape[0])


@njit(cache=True, nogil=True)
def partition_tree(points, tree, n_nodes):
    """Route the data down an existing tree: fill every node's segment and statistics from its
    ``left, right, pair, cut``.

    The root's segments must be sorted; stable partitions keep every leaf's sorted.
    """
    perm = tree.perm
    seg = tree.seg
    cut = tree.cut
    stats = tree.stats
    n = points.XT.shape[1]
    go_left = np.zeros(n, dtype=np.bool_)
    buf = np.empty(n, dtype=perm.dtype)
    seg[0, 0] = 0
    seg[0, 1] = n
    stats[0, 0], stats[0, 1], stats[0, 2] = _segment_stats(points, perm[0], 0, n)
    for k in range(n_nodes):
        if tree.left[k] < 0:
            continue
        start = seg[k, 0]
        end = seg[k, 1]
        xs = points.XT[points.pair_i[tree.pair[k]]]
        ys = points.XT[points.pair_j[tree.pair[k]]]
        n_left = partition_by_line(perm, start, end, xs, ys, cut[k, 0], cut[k, 1], cut[k, 2],
                                   go_left, buf)
        kl = tree.left[k]
        kr = tree.right[k]
        seg[kl, 0] = start
        seg[kl, 1] = start + n_left
        seg[kr, 0] = start + n_left
        seg[kr, 1] = end
        stats[kl, 0], stats[kl, 1], stats[kl, 2] = _segment_stats(points, perm[0], start,
                                                                  start + n_left)
        stats[kr, 0], stats[kr, 1], stats[kr, 2] = _segment_stats(points, perm[0],
                                                                  start + n_left, end)


@njit(cache=True, nogil=True)
def resort_leaves(tree, rank, n_nodes):
    """Sort every leaf's segment of every permutation by the presorted rank of its points."""
    perm = tree.perm
    for k in range(n_nodes):
        if tree.left[k] >= 0:
            continue
        start = tree.seg[k, 0]
        end = tree.seg[k, 1]
        for p in range(perm.shape[0]):
            part = perm[p, start:end].copy()
            keys = np.empty(end - start, dtype=rank.dtype)
            for a in range(end - start):
                keys[a] = rank[p, part[a]]
            o = np.argsort(keys)
            for a in range(end - start):
                perm[p, start + a] = part[o[a]]
