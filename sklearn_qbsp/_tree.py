"""Particles of the budgeted BSP process and the fitted flat tree.

:class:`TreeData` is everything one output's sampler reads; :class:`Particle` is a growing tree
with its data partition (the kernels in :mod:`sklearn_qbsp.kernels.grow` do the work); a
:class:`FlatTree` is the fitted result: flat arrays only, so it pickles and predicts in one
jitted loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from operator import attrgetter

import numpy as np

from .kernels import grow as K
from .kernels._arrays import Candidates, Points, Ranking, Settings, TreeArrays
from .kernels.linear import (
    best_path_prior,
    effective_prior_var,
    feature_subset_weights,
    linear_posterior,
    mixture_posterior,
    node_depths,
    path_posterior,
    path_prior_var,
    subset_stats,
)
from .kernels.polygon import N_DIRECTIONS
from .kernels.polygon import vertices as polygon_vertices
from .kernels.stats import posterior_mean, posterior_var

_INITIAL_CAPACITY = 63


@dataclass
class TreeData:
    """Scaled data and sampler settings for one output tree."""

    XT: np.ndarray  # (n_features_aug, n) scaled features, one row per feature
    pair_i: np.ndarray  # (n_pairs,) first feature of each pair
    pair_j: np.ndarray  # (n_pairs,) second feature of each pair
    y: np.ndarray  # (n,) standardised target of this output
    w: np.ndarray  # (n,) sample weights
    sorted_perm: np.ndarray  # (n_pairs, n) points sorted lexicographically on each pair
    sorted_rank: np.ndarray  # (n_pairs, n) position of each point in sorted_perm
    tau: float
    min_split: float
    n_candidates: int
    n_bins: int
    sigma2: float
    prior_var: float
    n_real: int  # features that are not the constant partner of a single feature
    rank_thr: np.ndarray = field(default_factory=lambda: np.empty(0))
    rank_mode: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int8))
    rank_cost: np.ndarray = field(default_factory=lambda: np.empty(0))
    #: (n, p) regressors of linear leaves (:func:`sklearn_qbsp.kernels.linear.regressors`),
    #: which the sampler's scores then use; no columns for constant leaves.
    XL: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def linear(self) -> bool:
        """Whether the sampler scores linear leaves."""
        return self.XL.shape[1] > 0

    @property
    def n_pairs(self) -> int:
        return self.pair_i.shape[0]

    # The kernels' bundles are built on each access: the estimator sets the ranking arrays and
    # sigma2 after construction.
    @property
    def points(self) -> Points:
        """The scaled data, as the kernels take it."""
        return Points(self.XT, self.pair_i, self.pair_j, self.y, self.w, self.XL)

    @property
    def ranking(self) -> Ranking:
        """The ranking-term arrays (empty when ranking is off)."""
        return Ranking(self.rank_thr, self.rank_mode, self.rank_cost)

    @property
    def settings(self) -> Settings:
        """The sampler's scalar settings."""
        # Fixed scalar types, so that every call matches one compiled (and cached) signature.
        return Settings(float(self.tau), float(self.min_split), float(self.sigma2),
                        float(self.prior_var), int(self.n_bins), int(self.n_candidates),
                        int(self.n_real))


def presort(XT: np.ndarray, pair_i: np.ndarray, pair_j: np.ndarray):
    """Per pair, the lexicographic order of the points and each point's rank in it."""
    n = XT.shape[1]
    perm = np.empty((pair_i.shape[0], n), dtype=np.int32)
    rank = np.empty_like(perm)
    for p, (i, j) in enumerate(zip(pair_i, pair_j, strict=True)):
        perm[p] = np.lexsort((XT[j], XT[i]))
        rank[p, perm[p]] = np.arange(n, dtype=np.int32)
    return perm, rank


class Particle:
    """A tree of the budgeted process together with its partition of the data.

    The kernels' arrays are held as two bundles, ``tree`` (:class:`TreeArrays`) and ``cand``
    (:class:`Candidates`); the tree's arrays also read as attributes (``part.left``, ...).
    """

    def __init__(self, perm, capacity, n_pairs, n_candidates):
        self.tree = TreeArrays(
            perm=perm,
            seg=np.zeros((capacity, 2), dtype=np.int64),
            left=np.full(capacity, -1, dtype=np.int64),
            right=np.full(capacity, -1, dtype=np.int64),
            pair=np.full(capacity, -1, dtype=np.int64),
            cut=np.zeros((capacity, 3)),
            times=np.zeros((capacity, 2)),
            perim=np.zeros((capacity, n_pairs)),
            stats=np.zeros((capacity, 3)))
        self.cand = K.new_candidates(capacity, n_candidates)
        self.n_nodes = 1
        self.n_leaves = 1
        self.clock = 0.0

    @classmethod
    def root(cls, data: TreeData, seed: int) -> Particle:
        part = cls(data.sorted_perm.copy(), _INITIAL_CAPACITY, data.n_pairs, data.n_candidates)
        n = data.XT.shape[1]
        part.seg[0] = (0, n)
        part.stats[0] = K._segment_stats(data.points, part.perm[0], 0, n)
        part.times[0] = (0.0, np.inf)
        part.prepare_leaves(data, seed)
        return part

    @classmethod
    def from_tree(cls, data: TreeData, left, right, pair, cut, times, clock) -> Particle:
        """A fully grown particle for an existing tree structure on ``data``, at ``clock``."""
        n_nodes = left.shape[0]
        part = cls(data.sorted_perm.copy(), n_nodes, data.n_pairs, data.n_candidates)
        part.left[:] = left
        part.right[:] = right
        part.pair[:] = pair
        part.cut[:] = cut
        part.times[:] = times
        part.n_nodes = n_nodes
        part.n_leaves = int((left < 0).sum())
        part.clock = clock
        K.partition_tree(data.points, part.tree, n_nodes)
        K.hull_perimeters(data.points, *part.hulls(data), part.perim)
        return part

    def prepare_leaves(self, data: TreeData, seed: int) -> None:
        """Perimeters and fresh proposal candidates for every leaf."""
        K.prepare_leaves(data.points, data.settings, self.tree, self.cand, self.n_nodes, seed)

    def copy(self) -> Particle:
        new = object.__new__(Particle)
        new.tree = TreeArrays(*(arr.copy() for arr in self.tree))
        new.cand = Candidates(*(arr.copy() for arr in self.cand))
        new.n_nodes, new.n_leaves, new.clock = self.n_nodes, self.n_leaves, self.clock
        return new

    def _grow_capacity(self) -> None:
        """Double the node capacity (plus one); the points' permutations keep their size."""
        extra = self.left.shape[0] + 1

        def padded(arr: np.ndarray, value: int) -> np.ndarray:
            pad = np.full((extra, *arr.shape[1:]), value, dtype=arr.dtype)
            return np.concatenate((arr, pad))

        self.tree = self.tree._replace(**{
            name: padded(getattr(self.tree, name), -1 if name in ("left", "right", "pair") else 0)
            for name in TreeArrays._fields if name != "perm"})
        self.cand = Candidates(*(padded(arr, 0) for arr in self.cand))

    def grow(self, data: TreeData, time_limit: float, leaf_limit: float, seed: int) -> float:
        """Make the cuts of one stage; returns the stage's incremental log weight."""
        log_w = 0.0
        while True:
            self.n_nodes, self.n_leaves, inc, self.clock, status = K.grow(
                data.points, data.ranking, data.settings, self.tree, self.cand, self.n_nodes,
                self.n_leaves, self.clock, time_limit, leaf_limit, seed)
            log_w += inc
            if status != K.NEED_CAPACITY:
                return log_w
            self._grow_capacity()
            seed = -1

    def hulls(self, data: TreeData):
        return K.node_hulls(data.points, self.tree, self.n_nodes)

    def truncated(self, data: TreeData, n_cuts: int, clock: float, seed: int) -> Particle:
        """Copy holding only the first ``n_cuts`` cuts, at time ``clock``, with fresh candidates
        (the reference's own candidates are not draws from the proposal)."""
        new = self.copy()
        n_nodes = 2 * n_cuts + 1
        cut_off = new.left[:n_nodes] >= n_nodes
        for name in ("left", "right", "pair"):
            getattr(new, name)[:n_nodes][cut_off] = -1
            getattr(new, name)[n_nodes:] = -1
        new.times[:n_nodes, 1][cut_off] = np.inf
        new.n_nodes = n_nodes
        new.n_leaves = n_cuts + 1
        new.clock = clock
        K.resort_leaves(new.tree, data.sorted_rank, n_nodes)
        new.prepare_leaves(data, seed)
        return new

    def cut_times(self) -> np.ndarray:
        """Time of cut ``j`` (the birth time of node ``2j + 1``), in order."""
        return self.times[1:self.n_nodes:2, 0].copy()

    def leaf_values(self, data: TreeData) -> np.ndarray:
        """Posterior mean of every point's leaf, in standardised units."""
        n = self.n_nodes
        is_leaf = self.left[:n] < 0
        means = np.where(
            is_leaf,
            posterior_mean(self.stats[:n, 0], self.stats[:n, 1], data.sigma2, data.prior_var),
            0.0)
        out = np.empty(data.XT.shape[1])
        for k in np.flatnonzero(is_leaf):
            out[self.perm[0, self.seg[k, 0]:self.seg[k, 1]]] = means[k]
        return out


# The tree's arrays read as attributes of the particle (other modules read part.left, ...).
for _name in TreeArrays._fields:
    setattr(Particle, _name, property(attrgetter(f"tree.{_name}"),
                                      doc=f"The tree's ``{_name}`` array."))
del _name


@dataclass
class FlatTree:
    """A fitted Q-BSP tree for one output, in the estimator's scaled feature space.

    Node ``k`` is a leaf when ``left[k] < 0``; otherwise points with
    ``x[feature[pair[k], 0]] * cut[k, 0] + x[feature[pair[k], 1]] * cut[k, 1] <= cut[k, 2]`` go
    to ``left[k]``. ``times[k]`` holds the birth and cut times, ``stats[k]`` the weighted
    ``(n, sum y, sum y^2)`` of standardised targets, and ``supports[k, p]`` node ``k``'s bounded
    hull on pair ``p`` (support values in scaled coordinates, :mod:`sklearn_qbsp.kernels.polygon`),
    an outer polygon of at most ``K`` vertices that contains the points of the node.

    With ``leaf_model="linear"``, ``lin_xx[k]`` (p, p) and ``lin_xy[k]`` (p,) hold node ``k``'s
    weighted ``sum w x x'`` and ``sum w y x`` of the regressors ``x = [1, z]``, ``z`` the
    ``p - 1`` scaled real features (:mod:`sklearn_qbsp.kernels.linear`); ``lin_xx[k, 0, 0]``
    and ``lin_xy[k, 0]`` equal ``stats[k, 0]`` and ``stats[k, 1]``. Both are None for constant
    leaves. ``path_rho`` ties each node's coefficients to its parent's in the posterior the
    tree predicts with, whose prior variance is ``path_prior_scale * prior_var``
    (:func:`sklearn_qbsp.kernels.linear.path_posterior`); ``path_rho = 0`` with
    ``path_prior_scale = 1`` and ``path_features`` None is the sampler's own model, every
    node on its own data under the sampler's prior. ``path_features`` (k, p) of bool and
    ``path_weights`` (k,) are the subsets of regressors the prediction averages over and
    their posterior weights (:func:`sklearn_qbsp.kernels.linear.feature_subset_weights`);
    None for both is every regressor, alone.
    """

    left: np.ndarray
    right: np.ndarray
    pair: np.ndarray
    cut: np.ndarray
    times: np.ndarray
    stats: np.ndarray
    supports: np.ndarray
    sigma2: float
    prior_var: float
    clock: float  # time of the process the tree stands at (its last cut, or the budget)
    lin_xx: np.ndarray | None = None
    lin_xy: np.ndarray | None = None
    path_rho: float = 0.0
    path_prior_scale: float = 1.0
    path_features: np.ndarray | None = None
    path_weights: np.ndarray | None = None
    # node_coef's result: predict asks for it at every call (an episode's every step), and
    # the fields it reads are never changed after construction. Neither pickled nor saved
    # (persist skips fields outside __init__); replace() starts a new tree without it.
    _coef: tuple[np.ndarray, np.ndarray] | None = field(default=None, init=False, repr=False,
                                                         compare=False)

    def __getstate__(self) -> dict:
        # A copy or an unpickled tree recomputes the cache: a pickle holds only what defines
        # the tree, so that it does not depend on whether the tree has predicted yet.
        return {k: v for k, v in self.__dict__.items() if k != "_coef"}

    @classmethod
    def from_particle(cls, part: Particle, data: TreeData) -> FlatTree:
        n = part.n_nodes
        supports = np.empty((n, data.n_pairs, N_DIRECTIONS))
        K.node_supports(data.points, part.tree, n, supports)
        return cls(left=part.left[:n].copy(), right=part.right[:n].copy(),
                   pair=part.pair[:n].copy(), cut=part.cut[:n].copy(),
                   times=part.times[:n].copy(), stats=part.stats[:n].copy(),
                   supports=supports, sigma2=float(data.sigma2),
                   prior_var=float(data.prior_var), clock=float(part.clock))

    @property
    def n_nodes(self) -> int:
        return self.left.shape[0]

    @property
    def n_leaves(self) -> int:
        return int((self.left < 0).sum())

    def depth(self) -> int:
        return int(node_depths(self.left, self.right).max())

    def node_mean(self) -> np.ndarray:
        """Posterior mean of every node's value, standardised units."""
        return posterior_mean(self.stats[:, 0], self.stats[:, 1], self.sigma2, self.prior_var)

    def node_var(self) -> np.ndarray:
        """Posterior variance of every node's value, standardised units."""
        return posterior_var(self.stats[:, 0], self.sigma2, self.prior_var)

    @property
    def linear(self) -> bool:
        """Whether the leaves are linear models (``leaf_model="linear"``)."""
        return self.lin_xx is not None

    def node_coef(self) -> tuple[np.ndarray, np.ndarray]:
        """Posterior of every node's linear coefficients (see
        :func:`sklearn_qbsp.kernels.linear.linear_posterior`, or
        :func:`~sklearn_qbsp.kernels.linear.path_posterior` when ``path_rho > 0``), averaged
        over the feature subsets of ``path_features`` by ``path_weights``
        (:func:`~sklearn_qbsp.kernels.linear.mixture_posterior`): the mean, shape
        (n_nodes, p), intercept first, and a square root ``root`` of the covariance, shape
        (n_nodes, p, p); standardised target units on scaled features. Computed once per
        tree; both arrays are read-only."""
        if self._coef is None:
            mean, root = self._mixture_coef()
            mean.setflags(write=False)
            root.setflags(write=False)
            self._coef = mean, root
        return self._coef

    def _mixture_coef(self) -> tuple[np.ndarray, np.ndarray]:
        features, weights = self.path_features, self.path_weights
        if features is None:
            features = np.ones((1, self.lin_xx.shape[-1]), dtype=bool)
            weights = np.ones(1)
        # Every subset takes the prior variance capped on all the features, as its weight
        # did (capping again on a subset leaves it as it is).
        prior_var = self.path_prior_scale * self.prior_var
        if self.path_rho > 0.0:
            prior_var = path_prior_var(self.lin_xx, self.sigma2, prior_var)
        else:
            prior_var = effective_prior_var(self.lin_xx, self.sigma2, prior_var)
        means, roots = [], []
        for mask in features:
            xx, xy = subset_stats(self.lin_xx, self.lin_xy, mask)
            if self.path_rho > 0.0:
                mean, root = path_posterior(self.left, self.right, xx, xy, self.sigma2,
                                            prior_var, self.path_rho)
            else:
                mean, root = linear_posterior(xx, xy, self.sigma2, prior_var)
            means.append(mean)
            roots.append(root)
        return mixture_posterior(means, roots, features, weights)

    def with_path_prior(self) -> FlatTree:
        """The tree with the path model of largest evidence (``path_rho`` and
        ``path_prior_scale`` by :func:`sklearn_qbsp.kernels.linear.best_path_prior`) and the
        posterior over feature subsets under it (``path_features`` and ``path_weights`` by
        :func:`~sklearn_qbsp.kernels.linear.feature_subset_weights`); itself with constant
        leaves."""
        if not self.linear:
            return self
        rho, scale = best_path_prior(self.left, self.right, self.lin_xx, self.lin_xy,
                                     self.sigma2, self.prior_var)
        features, weights = feature_subset_weights(self.left, self.right, self.lin_xx,
                                                   self.lin_xy, self.sigma2,
                                                   scale * self.prior_var, rho)
        return replace(self, path_rho=rho, path_prior_scale=scale, path_features=features,
                       path_weights=weights)

    def hull(self, node: int, pair: int) -> np.ndarray:
        """Vertices (counter-clockwise, scaled coordinates) of node ``node``'s bounded hull on
        pair ``pair``, shape (n_vertices, 2), without repeats."""
        vx = np.empty(N_DIRECTIONS)
        vy = np.empty(N_DIRECTIONS)
        polygon_vertices(self.supports[node, pair], vx, vy)
        verts = np.column_stack((vx, vy))
        step = np.abs(verts - np.roll(verts, 1, axis=0)).max(axis=1)
        distinct = step > 1e-12 * max(1.0, float(np.abs(verts).max()))
        return verts[distinct] if distinct.any() else verts[:1]
