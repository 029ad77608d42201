"""The learner behind ``fit`` and ``partial_fit``: extension, exact statistics, an unbiased
memory and the SMC refresh (SPEC sections 5 and 6).

State kept between batches, per output tree:

- the fitted tree, whose node statistics (weighted count, sum and sum of squares of the
  standardised target) are updated exactly as every point descends, and a flag per node saying
  whether they are exact sums over the whole stream (nodes made by a refresh hold estimates);
  its nodes' bounded hulls (``K`` support values per pair, :mod:`.kernels.polygon`) contain
  every point of the stream that reached them;
- a bounded memory: per leaf, a sample of at most ``reservoir_size`` points drawn with
  probability proportional to weight (systematic sampling) and weighted by Horvitz-Thompson,
  so weighted sums over it are unbiased for the stream's: leaves x ``reservoir_size`` points
  at most, whatever the features and the geometry of the stream;

and, shared by the outputs, every point that arrived since the last refresh (``pending``).

A batch is taken in by extension alone (Mondrian-style on the bounded hulls, exact statistics,
cost linear in the batch and in ``K`` per node and pair). A
refresh regrows the trees by conditional SMC on memory + pending points with the extended tree
as reference, and runs when the pending points are at least as many as the memory holds
(``refresh_every="auto"``), so that its cost, linear in memory + pending, is paid for by the
points it takes in. Nodes of the refreshed tree whose cells are cells of the extended tree
keep the exact statistics and bounded hulls; only regrown cells get estimates from the memory.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass, replace

import numpy as np
from joblib import cpu_count
from scipy.special import gammainccinv

from ._smc import conditional_smc, stage_limits
from ._tree import FlatTree, Particle, TreeData, presort
from .kernels import online as K
from .kernels._arrays import DenseTree, PackedTree, Points
from .kernels.cut import route
from .kernels.linear import node_linear_stats, node_parents, regressors, summed_up
from .kernels.polygon import clipped
from .kernels.stats import leaf_sse

#: InvGamma shape of the noise prior (SPEC 4).
NOISE_SHAPE = 1.5
#: Quantile of the noise prior placed at the least-squares residual variance.
NOISE_QUANTILE = 0.9
#: Floor on the residual variance, standardised units (a target fitted exactly by a line).
MIN_SIGMA2 = 1e-6
#: ``refresh_every="auto"`` refreshes once the pending points are this many times the memory,
#: or :data:`MOVED_REFRESH_RATIO` times once extension has inserted cuts (the data moved).
AUTO_REFRESH_RATIO = 2.0
MOVED_REFRESH_RATIO = 0.5
#: An inserted cut means the data moved when both its sides took in at least this fraction of
#: a leaf's share of the pending weight (the boundary slivers of a stationary stream do not).
MOVED_SHARE = 1.0 / 32.0


#: Settings a stream may change between batches: when to refresh and how much of the tree a
#: refresh regrows. The others (the process, the priors, the memory) are fixed by the first.
STREAM_SETTINGS = ("refresh_every", "regrow_stages")


@dataclass(frozen=True)
class Settings:
    """The sampler's and the memory's settings, as the estimator's parameters give them."""

    n_particles: int
    n_stages: int
    budget: float | str | None
    budget_scale: float
    max_leaf_nodes: int | None
    min_split: float
    n_candidates: int
    n_bins: int
    n_sweeps: int
    n_moves: int
    selection: str
    rank_weight: float
    reservoir_size: int
    refresh_every: int | str
    n_threads: int | None
    regrow_stages: int
    prior_k: float
    leaf_model: str = "constant"
    # Passes of every refresh after the first; None (an archive from before the field) is
    # n_sweeps, as those learners refreshed.
    refresh_sweeps: int | None = None


@dataclass
class Memory:
    """Weighted points standing in for the stream: scaled feature rows ``XT`` (not augmented),
    standardised targets ``Y`` of every output, and weights ``w``."""

    XT: np.ndarray
    Y: np.ndarray
    w: np.ndarray

    @classmethod
    def empty(cls, n_features: int, n_outputs: int) -> Memory:
        return cls(np.empty((n_features, 0)), np.empty((0, n_outputs)), np.empty(0))

    def with_batch(self, XT, Y, w) -> Memory:
        return Memory(np.concatenate((self.XT, XT), axis=1), np.concatenate((self.Y, Y)),
                      np.concatenate((self.w, w)))

    def subset(self, keep: np.ndarray, w: np.ndarray) -> Memory:
        return Memory(self.XT[:, keep], self.Y[keep], w)

    @property
    def n_points(self) -> int:
        return self.w.shape[0]


def augmented(XT: np.ndarray) -> np.ndarray:
    """Feature rows as the kernels take them: a single feature is paired with a zero row."""
    if XT.shape[0] == 1:
        XT = np.vstack((XT, np.zeros_like(XT)))
    return np.ascontiguousarray(XT)


def data_priors(XT: np.ndarray, Ys: np.ndarray, w: np.ndarray,
                prior_k: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Priors of every output from weighted data (augmented scaled rows ``XT``, standardised
    ``Ys``): the leaf-mean prior variance (BART's rule, ``(range / 2k)^2``), the InvGamma scale
    of the noise prior (its 0.9 quantile at the least-squares residual variance) and that
    residual variance."""
    span = Ys.max(axis=0) - Ys.min(axis=0)
    prior_sd = np.maximum(span, 1e-12) / (2.0 * prior_k)
    root_w = np.sqrt(w)[:, None]
    design = np.column_stack((np.ones(XT.shape[1]), XT.T)) * root_w
    coef, *_ = np.linalg.lstsq(design, Ys * root_w, rcond=None)
    resid = Ys * root_w - design @ coef
    sigma2_hat = np.maximum((resid**2).sum(axis=0) / w.sum(), MIN_SIGMA2)
    return prior_sd**2, sigma2_hat * gammainccinv(NOISE_SHAPE, NOISE_QUANTILE), sigma2_hat


def pps_sample(w: np.ndarray, size: int,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A sample of ``size`` of the positive-weight points, with Horvitz-Thompson weights.

    Inclusion probabilities are ``pi_i = min(1, c w_i)`` with ``c`` such that they add up to
    ``size``; the sample is systematic over a random order, so each point is in it with
    probability exactly ``pi_i`` and the sample has exactly ``size`` points. Weighting a kept
    point by ``w_i / pi_i`` makes every weighted sum over the sample an unbiased estimate of the
    sum over all points, and the total weight exact.

    Returns
    -------
    idx : ndarray of int
        Indices into ``w`` of the kept points.
    weights : ndarray
        Their Horvitz-Thompson weights.
    """
    positive = np.flatnonzero(w > 0)
    if positive.shape[0] <= size:
        return positive, w[positive]
    wp = w[positive]
    certain = np.zeros(wp.shape[0], dtype=bool)
    while True:
        pi = (size - certain.sum()) * wp / wp[~certain].sum()
        newly = ~certain & (pi >= 1.0)
        if not newly.any():
            break
        certain |= newly
    pi[certain] = 1.0
    order = rng.permutation(wp.shape[0])
    upper = np.cumsum(pi[order])
    lower = upper - pi[order]
    start = rng.random()
    chosen = order[np.floor(upper - start) > np.floor(lower - start)]
    return positive[chosen], wp[chosen] / pi[chosen]


def extend_tree(tree: FlatTree, exact: np.ndarray, inserted: np.ndarray, XT, y, w, pair_i,
                pair_j, seed: int) -> tuple[FlatTree, np.ndarray, np.ndarray]:
    """The tree extended to the new points (scaled rows ``XT``, standardised ``y``).

    Points inside every bounded hull on their path are taken in by a fast kernel; the others by the
    full extension (:func:`sklearn_qbsp.kernels.online.extend`).

    ``exact`` flags the nodes whose statistics are exact sums over the stream, ``inserted``
    the parents that extension made; the flags of the extended tree are returned with it. A
    new leaf holds only its new point and a new parent holds what its old child held, so
    both inherit exactness. Linear leaf statistics, when the tree has them, are exact in the
    same way (:func:`_with_batch_linear`).
    """
    batch = (XT, y, w, np.column_stack((pair_i, pair_j)))
    stats = tree.stats.copy()
    absorbed = np.empty(XT.shape[1], dtype=bool)
    K.absorb_interior(Points(XT, pair_i, pair_j, y, w),
                      PackedTree(tree.left, tree.pair, tree.cut, stats, tree.supports), absorbed)
    tree = replace(tree, stats=stats)
    if absorbed.all():
        if tree.linear:
            tree = _with_batch_linear(tree, tree.lin_xx, tree.lin_xy, *batch)
        return tree, exact, inserted
    outside = ~absorbed
    XT, y, w = np.ascontiguousarray(XT[:, outside]), y[outside], w[outside]
    n = tree.n_nodes
    spare_nodes = 64
    while True:
        cap = n + spare_nodes
        left = np.full(cap, -1, dtype=np.int64)
        right = np.full(cap, -1, dtype=np.int64)
        pair = np.full(cap, -1, dtype=np.int64)
        cut = np.zeros((cap, 3))
        times = np.zeros((cap, 2))
        stats = np.zeros((cap, 3))
        supports = np.empty((cap, *tree.supports.shape[1:]))
        left[:n], right[:n], pair[:n] = tree.left, tree.right, tree.pair
        parent = node_parents(left, right)
        cut[:n], times[:n], stats[:n] = tree.cut, tree.times, tree.stats
        supports[:n] = tree.supports
        n_nodes, status = K.extend(
            Points(XT, pair_i, pair_j, y, w),
            DenseTree(left, right, parent, pair, cut, times, stats, supports), n, tree.clock,
            seed)
        if status == K.OK:
            break
        spare_nodes *= 4
    flags = np.ones(n_nodes, dtype=bool)  # new leaves hold exactly their point
    flags[:n] = exact
    made = np.zeros(n_nodes, dtype=bool)
    made[:n] = inserted
    made[n::2] = True

    def is_new_parent(node: int) -> bool:
        return node >= n and (node - n) % 2 == 0

    def bottom(node: int) -> int:
        """The old node or new leaf that ``node`` stands on, down past new parents."""
        while is_new_parent(node):
            # A new parent's new leaf is ``node + 1``, unless a later insertion put new
            # parents above it too: the kept child is the branch not standing on it.
            node = right[node] if bottom(left[node]) == node + 1 else left[node]
        return node

    for new_parent in range(n, n_nodes, 2):
        # A new parent holds what the node it was inserted above held (plus exact points), so
        # it inherits the flag of the old node or new leaf (exact) it stands on.
        flags[new_parent] = flags[bottom(new_parent)]
    if n_nodes == n:
        order = np.arange(n)
    else:
        order = _birth_order(left[:n_nodes], right[:n_nodes], times[:n_nodes, 0])
    extended = _renumbered(tree, order, left, right, pair, cut, times, stats, supports)
    if tree.linear:
        # Before the batch an old node held its statistics, a new leaf nothing and a new
        # parent what its children held, as the kernel's insertion adds them.
        old = order < n
        before_xx = np.zeros((n_nodes, *tree.lin_xx.shape[1:]))
        before_xy = np.zeros((n_nodes, tree.lin_xy.shape[1]))
        before_xx[old] = tree.lin_xx[order[old]]
        before_xy[old] = tree.lin_xy[order[old]]
        summed_up(extended.left, extended.right, before_xx, before_xy, ~old)
        extended = _with_batch_linear(extended, before_xx, before_xy, *batch)
    return extended, flags[order], made[order]


def linear_stats(tree: FlatTree, XT: np.ndarray, y: np.ndarray, w: np.ndarray,
                 pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear leaf statistics ``(lin_xx, lin_xy)`` of every node of ``tree`` on the points
    with scaled feature rows ``XT`` (not augmented), standardised ``y`` and weights ``w``."""
    leaf = scaled_leaves(tree, augmented(XT), pairs)
    return node_linear_stats(tree.left, tree.right, leaf, regressors(XT.T), y, w)


def _with_batch_linear(tree: FlatTree, before_xx: np.ndarray, before_xy: np.ndarray, XT, y, w,
                       pairs: np.ndarray) -> FlatTree:
    """``tree`` with linear statistics ``before`` (what each node held before the batch) plus
    the batch's points (augmented rows ``XT``) on every node of their paths, as the
    extension adds them to the constant statistics.

    Node by node, not summed from the leaves: after a refresh, a kept cell holds exact
    statistics while its regrown children hold estimates from the memory.
    """
    d = before_xy.shape[1] - 1
    xx, xy = linear_stats(tree, XT[:d], y, w, pairs)
    return replace(tree, lin_xx=before_xx + xx, lin_xy=before_xy + xy)


def _birth_order(left, right, birth) -> np.ndarray:
    """Nodes sorted by birth time, each left child just before its sibling.

    The kernels rely on it: the tree truncated at any time is a prefix, and the children of
    node ``k`` are ``left[k]`` and ``left[k] + 1``.
    """
    side = np.zeros(left.shape[0], dtype=np.int64)
    side[right[left >= 0]] = 1
    return np.lexsort((side, birth))


def _renumbered(tree, order, left, right, pair, cut, times, stats, supports) -> FlatTree:
    new_id = np.empty(order.shape[0], dtype=np.int64)
    new_id[order] = np.arange(order.shape[0])
    old_left = left[order]
    old_right = right[order]
    return replace(
        tree, left=np.where(old_left >= 0, new_id[np.maximum(old_left, 0)], -1),
        right=np.where(old_right >= 0, new_id[np.maximum(old_right, 0)], -1),
        pair=pair[order], cut=cut[order], times=times[order], stats=stats[order],
        supports=supports[order])


def matching_nodes(new: FlatTree, old: FlatTree) -> np.ndarray:
    """For every node of ``new``, the node of ``old`` with the same cell, or -1.

    Both trees are in birth order (parents before children). Roots match; the children of
    matched internal nodes with the same cut match in turn.
    """
    match = np.full(new.n_nodes, -1, dtype=np.int64)
    match[0] = 0
    for k in range(new.n_nodes):
        o = match[k]
        if o < 0 or new.left[k] < 0 or old.left[o] < 0:
            continue
        if new.pair[k] == old.pair[o] and np.array_equal(new.cut[k], old.cut[o]):
            match[new.left[k]] = old.left[o]
            match[new.right[k]] = old.right[o]
    return match


def with_exact_cells(new: FlatTree, old: FlatTree,
                     old_exact: np.ndarray) -> tuple[FlatTree, np.ndarray]:
    """``new`` with the statistics and bounded hulls of ``old`` wherever a cell is the same.

    ``new`` was scored on the memory, so its statistics and polygons are the memory's; where
    it kept a cell of ``old`` (the extended tree), that cell's exact statistics and its
    polygons (and linear statistics), which contain every point of the stream that reached
    it, replace them. A
    regrown cell's polygons are its parent's, cut by the parent's cut on that cut's pair: they
    contain the stream's points in the cell too, where the memory's polygons would leave out
    all but the sampled ones. Returns the tree and its exactness flags.
    """
    match = matching_nodes(new, old)
    kept = match >= 0
    stats = new.stats.copy()
    stats[kept] = old.stats[match[kept]]
    exact = np.zeros(new.n_nodes, dtype=bool)
    exact[kept] = old_exact[match[kept]]
    supports = new.supports.copy()
    supports[kept] = old.supports[match[kept]]
    linear = {}
    if new.linear:
        linear = {"lin_xx": new.lin_xx.copy(), "lin_xy": new.lin_xy.copy()}
        linear["lin_xx"][kept] = old.lin_xx[match[kept]]
        linear["lin_xy"][kept] = old.lin_xy[match[kept]]
    parent = node_parents(new.left, new.right)
    for k in np.flatnonzero(~kept):
        up = parent[k]
        supports[k] = supports[up]
        p = new.pair[up]
        clipped(supports[up, p], new.cut[up, 0], new.cut[up, 1], new.cut[up, 2],
                new.left[up] == k, supports[k, p])
    return replace(new, stats=stats, supports=supports, **linear), exact


def leaf_memory(part: Particle, data: TreeData, reservoir_size: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, bool]:
    """Which of ``data``'s points to keep after a refresh, their new weights, and whether any
    leaf had more than ``reservoir_size`` weighted points (so that some were dropped).

    Per leaf: a :func:`pps_sample` of ``reservoir_size`` points with Horvitz-Thompson
    weights, so the memory holds at most leaves x ``reservoir_size`` points whatever the
    number of features and the geometry of the stream (the cells' extents live on in the
    tree's bounded hulls, not in the memory).
    """
    keep, weights = [], []
    dropped = False
    for k in np.flatnonzero(part.left[:part.n_nodes] < 0):
        points = part.perm[0, part.seg[k, 0]:part.seg[k, 1]]
        dropped |= int((data.w[points] > 0).sum()) > reservoir_size
        sampled, ht = pps_sample(data.w[points], reservoir_size, rng)
        keep.append(points[sampled])
        weights.append(ht)
    return np.concatenate(keep).astype(np.int64), np.concatenate(weights), dropped


def scaled_leaves(tree: FlatTree, XT: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Leaves reached by the scaled (augmented) feature rows ``XT``."""
    leaf = np.empty(XT.shape[1], dtype=np.int64)
    route(np.ascontiguousarray(XT.T), np.column_stack((tree.left, pairs[
        np.maximum(tree.pair, 0)])), tree.cut, leaf)
    return leaf


class OnlineLearner:
    """Trees, memories and pending points of one estimator between batches.

    :meth:`update` never changes the learner it is called on: it returns the learner after
    the batch, so a failure anywhere leaves the estimator's state as it was.

    Parameters
    ----------
    settings : Settings
        The sampler's settings.
    pairs : ndarray of shape (n_pairs, 2)
        Feature pairs the cuts use (indices into the augmented feature rows).
    n_features : int
        Features of the data (not augmented).
    y_center, y_scale : ndarray of shape (n_outputs,)
        The target standardisation; the ranking term compares outputs in original units.
    prior_var, noise_scale, sigma2 : ndarray of shape (n_outputs,)
        Leaf-mean prior variance, InvGamma scale of the noise prior and the starting noise
        variance of each output, standardised units.
    rng : numpy.random.Generator
        Source of every random draw.
    """

    def __init__(self, settings: Settings, pairs: np.ndarray, n_features: int,
                 y_center: np.ndarray, y_scale: np.ndarray, prior_var: np.ndarray,
                 noise_scale: np.ndarray, sigma2: np.ndarray, rng: np.random.Generator):
        n_outputs = y_center.shape[0]
        self.settings = settings
        self.pairs = pairs
        self.pair_i = pairs[:, 0].copy()
        self.pair_j = pairs[:, 1].copy()
        self.n_features = n_features
        self.y_center, self.y_scale = y_center, y_scale
        self.prior_var, self.noise_scale = prior_var, noise_scale
        self.sigma2 = sigma2.copy()
        self.rng = rng
        self.trees: list[FlatTree | None] = [None] * n_outputs
        self.exact: list[np.ndarray | None] = [None] * n_outputs
        self.inserted: list[np.ndarray | None] = [None] * n_outputs
        self.memories = [Memory.empty(n_features, n_outputs) for _ in range(n_outputs)]
        self.pending = Memory.empty(n_features, n_outputs)
        self.n_seen = 0.0
        self.n_batches = 0
        self.n_refreshes = 0
        # Whether the memory still holds every point seen, at its own weight.
        self.complete = True

    @property
    def n_outputs(self) -> int:
        return len(self.trees)

    def budget(self) -> float | None:
        """The process' lifetime ``tau`` now (it grows with the weight seen for ``"grow"``)."""
        s = self.settings
        if s.budget == "grow":
            return s.budget_scale * self.n_seen ** (1.0 / (self.n_features + 1))
        return s.budget

    def update(self, XT: np.ndarray, Y: np.ndarray, w: np.ndarray, refresh: bool = False,
               rank_offset: Callable[[np.ndarray], np.ndarray] | None = None,
               stream: dict | None = None, rank_sign: bool = False) -> OnlineLearner:
        """The learner after a batch of scaled feature rows ``XT`` and standardised ``Y``.

        The trees are extended to the batch and the batch joins the pending points; a
        refresh follows when ``refresh`` is set, when there is no tree yet, or when
        :meth:`refresh_due` says so. ``rank_offset`` is for sum forests (see
        :meth:`_set_ranking`) and ``rank_sign`` for a single output whose sign is the greedy
        action; both are used by this call only, never kept. ``stream`` holds
        new values of the settings in :data:`STREAM_SETTINGS`, for this batch and later ones.
        """
        new = copy.copy(self)
        if stream:
            unknown = set(stream) - set(STREAM_SETTINGS)
            if unknown:
                raise ValueError(f"only {STREAM_SETTINGS} may change during a stream, "
                                 f"not {sorted(unknown)}")
            new.settings = replace(self.settings, **stream)
        new.sigma2 = self.sigma2.copy()
        new.trees, new.exact, new.inserted, new.memories = (
            list(self.trees), list(self.exact), list(self.inserted), list(self.memories))
        # The generator is shared with the new learner; a failure puts its state back.
        saved = self.rng.bit_generator.state
        try:
            new._take(XT, Y, w)
            if refresh or new.trees[0] is None or new.refresh_due():
                new._refresh(rank_offset, rank_sign)
        except BaseException:
            self.rng.bit_generator.state = saved
            raise
        return new

    def refresh_due(self) -> bool:
        """Whether the points that arrived since the last refresh warrant one.

        ``refresh_every="auto"``: when they are :data:`AUTO_REFRESH_RATIO` times as many as the
        largest memory holds (:data:`MOVED_REFRESH_RATIO` times once extension inserted cuts,
        which is the sign that the data moved), so a refresh (linear in memory + pending)
        costs a bounded amount per point taken in.
        An integer ``k``: on every ``k``-th batch.
        """
        every = self.settings.refresh_every
        if every == "auto":
            moved = any(self._unchanged_cuts(j) is not None for j in range(self.n_outputs))
            ratio = MOVED_REFRESH_RATIO if moved else AUTO_REFRESH_RATIO
            return self.pending.n_points >= ratio * max(m.n_points for m in self.memories)
        return self.n_batches % every == 0

    def _take(self, XT, Y, w) -> None:
        XT_aug = augmented(XT)
        for j, tree in enumerate(self.trees):
            if tree is not None:
                self.trees[j], self.exact[j], self.inserted[j] = extend_tree(
                    tree, self.exact[j], self.inserted[j], XT_aug, Y[:, j].copy(), w,
                    self.pair_i, self.pair_j, int(self.rng.integers(2**31 - 1)))
        self.pending = self.pending.with_batch(XT, Y, w)
        self.n_seen += float(w.sum())
        self.n_batches += 1

    def _tree_data(self, points: Memory, j: int) -> TreeData:
        """Output ``j``'s sampler data on ``points``: only the feature rows that the pairs use
        (with ``max_pairs`` a tree cuts in a few of many features), the pairs renumbered into
        them, so the tree's pair indices still index :attr:`pairs`."""
        s = self.settings
        used, local = np.unique(self.pairs, return_inverse=True)
        local = local.reshape(self.pairs.shape)
        XT = np.ascontiguousarray(augmented(points.XT)[used])
        pair_i, pair_j = local[:, 0].copy(), local[:, 1].copy()
        perm, rank = presort(XT, pair_i, pair_j)
        budget = self.budget()
        XL = regressors(points.XT.T) if s.leaf_model == "linear" else np.zeros((0, 0))
        return TreeData(XT, pair_i, pair_j, points.Y[:, j].copy(), points.w, perm, rank,
                        np.inf if budget is None else float(budget), s.min_split,
                        s.n_candidates, s.n_bins, float(self.sigma2[j]),
                        float(self.prior_var[j]), int((used < self.n_features).sum()), XL=XL)

    def _refresh(self, rank_offset: Callable[[np.ndarray], np.ndarray] | None,
                 rank_sign: bool = False) -> None:
        """Regrow every tree on its memory + the pending points, extended tree as reference."""
        s = self.settings
        stages = stage_limits(self.budget(), s.max_leaf_nodes, s.n_stages)
        points = [m.with_batch(self.pending.XT, self.pending.Y, self.pending.w)
                  for m in self.memories]
        extended, exact = list(self.trees), list(self.exact)
        # The priors follow the data seen so far (memory + pending), so that a first batch of
        # one row, or of a constant target, does not freeze them.
        self.prior_var, self.noise_scale = self.prior_var.copy(), self.noise_scale.copy()
        for j in range(self.n_outputs):
            prior_var, noise_scale, _ = data_priors(augmented(points[j].XT), points[j].Y,
                                                    points[j].w, s.prior_k)
            self.prior_var[j], self.noise_scale[j] = prior_var[j], noise_scale[j]
        reference: list[Particle | None] = [None] * self.n_outputs
        # While the memory holds every point, regrowing the whole tree loses no exactness.
        kept_stages = 0 if self.complete else max(s.n_stages - s.regrow_stages, 0)
        complete = self.complete
        n_threads = cpu_count() if s.n_threads is None else s.n_threads
        with ThreadPoolExecutor(n_threads) if n_threads > 1 else nullcontext() as pool:
            # Later refreshes start at the noise variance the previous tree left, the level a
            # fit's second pass exists to reach (QBSPRegressor's n_sweeps).
            n_sweeps = s.n_sweeps if self.n_refreshes == 0 or s.refresh_sweeps is None \
                else s.refresh_sweeps
            for sweep in range(n_sweeps):
                for j in range(self.n_outputs):
                    data = self._tree_data(points[j], j)
                    if extended[j] is not None and reference[j] is None:
                        tree = extended[j]
                        reference[j] = Particle.from_tree(data, tree.left, tree.right,
                                                          tree.pair, tree.cut, tree.times,
                                                          tree.clock)
                    self._set_ranking(data, points[j], j, rank_offset, rank_sign)
                    part = conditional_smc(data, stages, s.n_particles, self.rng,
                                           reference=reference[j], pool=pool,
                                           selection=s.selection,
                                           kept_stages=kept_stages,
                                           kept_cuts=self._unchanged_cuts(j),
                                           n_moves=s.n_moves)
                    reference[j] = part
                    tree = FlatTree.from_particle(part, data)
                    if s.leaf_model == "linear":
                        lin_xx, lin_xy = linear_stats(tree, points[j].XT, points[j].Y[:, j],
                                                      points[j].w, self.pairs)
                        tree = replace(tree, lin_xx=lin_xx, lin_xy=lin_xy)
                    if extended[j] is not None and not self.complete:
                        tree, self.exact[j] = with_exact_cells(tree, extended[j], exact[j])
                    else:
                        # Fitted on every point there is: the statistics are exact.
                        self.exact[j] = np.ones(tree.n_nodes, dtype=bool)
                    self.inserted[j] = np.zeros(tree.n_nodes, dtype=bool)
                    self.sigma2[j] = self._gibbs_sigma2(tree, j)
                    self.trees[j] = replace(tree, sigma2=float(self.sigma2[j]))
                    if sweep == n_sweeps - 1:
                        data.sigma2 = float(self.sigma2[j])
                        keep, weights, dropped = leaf_memory(part, data, s.reservoir_size,
                                                             self.rng)
                        self.memories[j] = points[j].subset(keep, weights)
                        complete &= not dropped
        self.pending = Memory.empty(self.n_features, self.n_outputs)
        self.complete = complete
        self.n_refreshes += 1

    def _unchanged_cuts(self, j: int) -> int | None:
        """Cuts of tree ``j``, in birth order, before the first one that extension inserted
        since the last refresh and whose sides both took in :data:`MOVED_SHARE` of a leaf's
        share of the pending weight (None if there is none): the part of the tree the new
        data left as it was, which a refresh may keep. Slivers that extension cuts off at the
        hulls' edges, as it does on any stationary stream, do not count; a region the stream
        moved into does."""
        tree, inserted = self.trees[j], self.inserted[j]
        if tree is None or inserted is None:
            return None
        share = MOVED_SHARE * self.pending.w.sum() / tree.n_leaves
        made = np.flatnonzero(inserted & (tree.left >= 0))
        made = made[np.minimum(tree.stats[tree.left[made], 0],
                               tree.stats[tree.right[made], 0]) >= share]
        return int((tree.left[made].min() - 1) // 2) if made.size else None

    def _set_ranking(self, data: TreeData, points: Memory, j: int,
                     rank_offset: Callable[[np.ndarray], np.ndarray] | None = None,
                     rank_sign: bool = False) -> None:
        """Per-sample thresholds that decide whether tree ``j``'s value keeps the argmax.

        The other outputs are valued by their current trees (their means before any tree).
        In a sum forest this tree fits the residual of the others, and the greedy action is
        the argmax of the forest's total; ``rank_offset`` (scaled feature rows to the other
        trees' summed predictions, original units) then adds the other trees' sum to targets
        and values alike, and the thresholds are moved back into this tree's units.

        With ``rank_sign`` and one output, the output is a gap ``Q_0 - Q_1`` whose sign is
        the greedy action (a dueling student's advantage tree for two actions): the
        threshold is 0 in original units, and a sample counts against the tree when its
        value's sign differs from the target's (a zero target, a tie that argmax gives to
        action 0, wants a positive value).
        """
        s = self.settings
        if s.rank_weight == 0:
            return
        if self.n_outputs == 1 and rank_sign:
            target = self.y_center[0] + self.y_scale[0] * points.Y[:, 0]
            data.rank_mode = np.where(target >= 0.0, 1, -1).astype(np.int8)
            data.rank_thr = np.full(len(target), -self.y_center[0] / self.y_scale[0])
            data.rank_cost = s.rank_weight * data.w
            return
        if self.n_outputs < 2:
            return
        Y = self.y_center + self.y_scale * points.Y
        offset = np.zeros_like(Y) if rank_offset is None else rank_offset(points.XT)
        Y = Y + offset
        fitted = self.y_center + offset
        for z, tree in enumerate(self.trees):
            if tree is not None and z != j:
                fitted[:, z] += self.y_scale[z] * \
                    tree.node_mean()[scaled_leaves(tree, augmented(points.XT), self.pairs)]
        target = Y.argmax(axis=1)
        others = np.delete(fitted, j, axis=1)
        other_idx = np.delete(np.arange(self.n_outputs), j)
        best_other = others.max(axis=1)
        mode = np.where(target == j, 1, -1).astype(np.int8)
        target_value = fitted[np.arange(len(target)), target]
        others_keep_target = other_idx[others.argmax(axis=1)] == target
        thr = np.where(target == j, best_other, target_value)
        mode[(target != j) & ~others_keep_target] = 0
        data.rank_thr = (thr - offset[:, j] - self.y_center[j]) / self.y_scale[j]
        data.rank_mode = mode
        data.rank_cost = s.rank_weight * data.w

    def _gibbs_sigma2(self, tree: FlatTree, j: int) -> float:
        """Draw the noise variance from InvGamma(1.5 + N / 2, lambda + SSE / 2)."""
        sse, total = leaf_sse(tree.stats, tree.left < 0)
        if tree.linear:
            # About the linear leaves' posterior means: the residuals of the fitted model.
            leaf = tree.left < 0
            mean = tree.node_coef()[0][leaf]
            xx, xy = tree.lin_xx[leaf], tree.lin_xy[leaf]
            sse = max(float(np.sum(tree.stats[leaf, 2] - 2.0 * np.einsum("mi,mi->m", mean, xy)
                                   + np.einsum("mi,mij,mj->m", mean, xx, mean))), 0.0)
        rate = self.noise_scale[j] + sse / 2.0
        return max(float(rate / self.rng.gamma(NOISE_SHAPE + total / 2.0)), MIN_SIGMA2)
