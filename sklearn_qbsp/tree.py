"""The Q-BSP tree regressor: one Bayesian oblique BSP tree per output."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from itertools import combinations
from numbers import Integral, Real

import numpy as np
from joblib import cpu_count
from scipy.special import gammainccinv
from sklearn.base import BaseEstimator, RegressorMixin, _fit_context
from sklearn.utils import check_random_state
from sklearn.utils._param_validation import Interval, StrOptions
from sklearn.utils.validation import _check_sample_weight, check_is_fitted, validate_data

from ._online import Memory, extend_tree, leaf_memory
from ._smc import conditional_smc, stage_limits
from ._tree import FlatTree, Particle, TreeData, presort
from .kernels.cut import route
from .kernels.stats import leaf_sse

#: InvGamma shape of the noise prior (SPEC 4).
_NOISE_SHAPE = 1.5
#: Quantile of the noise prior placed at the least-squares residual variance.
_NOISE_QUANTILE = 0.9
#: Floor on the residual variance, standardised units (a target fitted exactly by a line).
_MIN_SIGMA2 = 1e-6


class QBSPRegressor(RegressorMixin, BaseEstimator):
    """Bayesian binary-space-partitioning tree regressor with oblique cuts.

    Each output gets one tree whose cuts are lines in a pair of features. An ordered
    conditional sequential Monte Carlo sampler targets the posterior over trees of the BSP
    process given the data; with several outputs, a ranking term in that target makes the
    trees agree with the target's argmax over outputs (the greedy action, when the outputs are
    Q-values). With the default ``selection="map"`` the fitted tree is the final particle, or
    reference, of highest target density: a stochastic MAP search over the particles, not a
    sample from the posterior. ``selection="weight"`` returns a posterior draw, by conditional
    SMC as specified.

    Parameters
    ----------
    n_particles : int, default=20
        Free particles of the sampler (a reference particle joins them when refining an
        existing tree).
    n_stages : int, default=8
        Stages the process is grown in; particles are reweighted after each stage and
        resampled when the effective sample size falls below half.
    budget : float, "grow" or None, default=None
        Lifetime ``tau`` of the BSP process in scaled feature units. ``None`` runs the process
        until each tree has ``max_leaf_nodes`` leaves (the process truncated at that stopping
        time), with stage ``i`` ending at ``ceil(max_leaf_nodes * i / n_stages)`` leaves.
        ``"grow"`` lets the budget grow with the weight ``n`` seen so far,
        ``tau_n = budget_scale * n ** (1 / (n_features + 1))``, as online BSP forests do.
    budget_scale : float, default=1.0
        The constant ``c`` of the growing budget.
    max_leaf_nodes : int or None, default=32
        Leaves per output tree at most. Required when ``budget`` is None.
    min_samples_split : float, default=2
        Smallest total sample weight a leaf needs to be cut (with unit weights, a count).
    rank_weight : float, default=1.0
        Weight ``alpha`` of the ranking term: a tree's target is multiplied by
        ``exp(-alpha * sum_i w_i * [argmax disagrees with the target's argmax on sample i])``.
        Only used with two or more outputs; 0 turns it off.
    n_candidates : int, default=8
        Directions drawn from the process per proposed cut (a multiple-try proposal; 1 is the
        plain prior proposal).
    n_bins : int, default=32
        Bins of the offset approximation inside the proposal.
    n_sweeps : int, default=1
        Passes of the sampler over the outputs; after each, the noise variance gets a Gibbs
        update and the next pass refines the trees with the current ones as reference.
    prior_k : float, default=2.0
        BART's ``k``: leaf means have prior standard deviation
        ``range(y) / std(y) / (2 k)`` in standardised units.
    selection : {"map", "weight"}, default="map"
        How the tree is taken from the final particles: ``"map"`` the one with the highest
        target density (process prior times marginal likelihood times ranking term), a
        stochastic MAP search and not a posterior sample; ``"weight"`` a draw in proportion
        to the SMC weights, a posterior draw by conditional SMC. The multiple-try weights are
        exact but, with thousands of points, so peaked and so driven by one-step lookahead
        that a draw follows them rather than the trees' fit; on a drifting stream ``"map"``
        halved the gap to a batch fit (see the docs).
    reservoir_size : int, default=128
        Weighted points each leaf keeps for later ``partial_fit`` calls (besides the points on
        its hulls, which carry the geometry but no weight).
    refresh_every : int, default=1
        ``partial_fit`` resamples the trees on every ``refresh_every``-th batch; in between it
        only extends them and merges the batch into their memory, which is much faster.
    n_threads : int or None, default=None
        Threads the particles grow in (the kernels release the GIL). None uses every CPU,
        as scikit-learn's histogram gradient boosting does. The fitted model does not depend
        on it.
    random_state : int, RandomState instance or None, default=None
        Seeds every random draw, in the kernels too.

    Attributes
    ----------
    trees_ : list of FlatTree
        One fitted tree per output.
    n_outputs_ : int
        Number of outputs.
    n_features_in_ : int
        Number of features seen in ``fit``.
    feature_pairs_ : ndarray of shape (n_pairs, 2)
        Feature indices of every pair the cuts can use; with one feature the second index is
        ``n_features_in_``, a constant zero feature.
    x_center_, x_scale_ : ndarray of shape (n_features,)
        The frozen feature scaling ``(x - center) / scale``.
    y_center_, y_scale_ : ndarray of shape (n_outputs,)
        The frozen target standardisation.
    sigma2_ : ndarray of shape (n_outputs,)
        Noise variance of each output, standardised units.

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn_qbsp import QBSPRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1, 1, size=(500, 2))
    >>> y = (X[:, 0] + X[:, 1] > 0).astype(float)
    >>> model = QBSPRegressor(max_leaf_nodes=4, random_state=0).fit(X, y)
    >>> model.get_n_leaves()
    4
    """

    #: Set by a sum forest while it fits this tree (see :meth:`_set_ranking`): raw ``X`` to
    #: the other trees' summed predictions, shape ``(n_samples, n_outputs)``, original units.
    _rank_offset = None

    _parameter_constraints: dict = {
        "n_particles": [Interval(Integral, 1, None, closed="left")],
        "n_stages": [Interval(Integral, 1, None, closed="left")],
        "budget": [Interval(Real, 0, None, closed="neither"), StrOptions({"grow"}), None],
        "budget_scale": [Interval(Real, 0, None, closed="neither")],
        "max_leaf_nodes": [Interval(Integral, 1, None, closed="left"), None],
        "min_samples_split": [Interval(Real, 0, None, closed="left")],
        "rank_weight": [Interval(Real, 0, None, closed="left")],
        "n_candidates": [Interval(Integral, 1, None, closed="left")],
        "n_bins": [Interval(Integral, 1, None, closed="left")],
        "n_sweeps": [Interval(Integral, 1, None, closed="left")],
        "prior_k": [Interval(Real, 0, None, closed="neither")],
        "selection": [StrOptions({"map", "weight"})],
        "reservoir_size": [Interval(Integral, 1, None, closed="left")],
        "refresh_every": [Interval(Integral, 1, None, closed="left")],
        "n_threads": [Interval(Integral, 1, None, closed="left"), None],
        "random_state": ["random_state"],
    }

    def __init__(self, *, n_particles=20, n_stages=8, budget=None, budget_scale=1.0,
                 max_leaf_nodes=32, min_samples_split=2, rank_weight=1.0, n_candidates=8,
                 n_bins=32, n_sweeps=1, prior_k=2.0, selection="map", reservoir_size=128,
                 refresh_every=1, n_threads=None, random_state=None):
        self.n_particles = n_particles
        self.n_stages = n_stages
        self.budget = budget
        self.budget_scale = budget_scale
        self.max_leaf_nodes = max_leaf_nodes
        self.min_samples_split = min_samples_split
        self.rank_weight = rank_weight
        self.n_candidates = n_candidates
        self.n_bins = n_bins
        self.n_sweeps = n_sweeps
        self.prior_k = prior_k
        self.selection = selection
        self.reservoir_size = reservoir_size
        self.refresh_every = refresh_every
        self.n_threads = n_threads
        self.random_state = random_state

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        return tags

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y, sample_weight=None):
        """Fit one tree per output to ``(X, y)``.

        With ``selection="map"`` each tree is the sampler's final particle of highest target
        density (a stochastic MAP search, not a posterior sample); with
        ``selection="weight"`` it is a posterior draw by conditional SMC.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Training inputs; finite numbers.
        y : array-like of shape (n_samples,) or (n_samples, n_outputs)
            Targets; one tree is fitted per column.
        sample_weight : array-like of shape (n_samples,), default=None
            Non-negative weights; an integer weight acts as that many copies of the sample.

        Returns
        -------
        self : QBSPRegressor
            The fitted estimator.
        """
        X, Y, w = self._validate_batch(X, y, sample_weight, first=True)
        self._start(X, Y, w)
        self._learn(X, Y, w)
        return self

    @_fit_context(prefer_skip_nested_validation=True)
    def partial_fit(self, X, y, sample_weight=None):
        """Update the trees with a batch of a stream.

        The first call sets the feature scaling, the target standardisation and the priors;
        later calls extend each tree to the batch (new parent cuts that separate points
        outside the hulls, at rates given by the perimeter gains) and then refresh it by
        conditional SMC on the batch together with the tree's memory, with the current tree as
        reference. Memory stays bounded: per leaf, ``reservoir_size`` weighted points plus the
        points on its hulls.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            A batch of inputs, with the feature count of the first batch.
        y : array-like of shape (n_samples,) or (n_samples, n_outputs)
            Its targets, with the output count of the first batch.
        sample_weight : array-like of shape (n_samples,), default=None
            Non-negative weights.

        Returns
        -------
        self : QBSPRegressor
            The updated estimator. A batch that fails validation leaves it unchanged.
        """
        first = not hasattr(self, "trees_")
        X, Y, w = self._validate_batch(X, y, sample_weight, first=first)
        if first:
            self._start(X, Y, w)
        self._learn(X, Y, w)
        return self

    def _validate_batch(self, X, y, sample_weight, first: bool):
        if self.budget is None and self.max_leaf_nodes is None:
            raise ValueError("QBSPRegressor needs max_leaf_nodes when budget is None: "
                             "the process would otherwise never stop.")
        X, y = validate_data(self, X, y, reset=first, multi_output=True, y_numeric=True,
                             dtype=np.float64)
        Y = y.reshape(len(y), -1)
        if not first and Y.shape[1] != self.n_outputs_:
            raise ValueError(f"y has {Y.shape[1]} outputs but {type(self).__name__} was fitted "
                             f"with {self.n_outputs_}.")
        w = _check_sample_weight(sample_weight, X, dtype=np.float64, ensure_non_negative=True)
        if first:
            self._y_1d = y.ndim == 1
        keep = w > 0
        return X[keep], Y[keep], w[keep]

    def _start(self, X, Y, w) -> None:
        """Freeze the scaling, the pairs and the priors on the first data."""
        self.n_outputs_ = Y.shape[1]
        self._rng = np.random.default_rng(
            check_random_state(self.random_state).randint(2**31 - 1))
        self._set_scalers(X, Y, w)
        XT = self._scaled_features(X)
        self.feature_pairs_ = np.array(list(combinations(range(XT.shape[0]), 2)), dtype=np.int64)
        self._prior_var, sigma2_hat = self._priors(XT, (Y - self.y_center_) / self.y_scale_, w)
        self._noise_scale = sigma2_hat * gammainccinv(_NOISE_SHAPE, _NOISE_QUANTILE)
        self.sigma2_ = sigma2_hat.copy()
        self.n_seen_ = 0.0
        self.n_batches_ = 0
        self._memories = [Memory.empty(self.n_features_in_, self.n_outputs_)
                          for _ in range(self.n_outputs_)]
        self.trees_: list[FlatTree | None] = [None] * self.n_outputs_

    def _budget(self) -> float | None:
        if self.budget == "grow":
            return self.budget_scale * self.n_seen_ ** (1.0 / (self.n_features_in_ + 1))
        return self.budget

    def _learn(self, X, Y, w) -> None:
        """Extend every output tree to the batch, merge the batch into its memory and, when a
        refresh is due, resample the tree on that memory."""
        rng = self._rng
        XT_batch = ((X - self.x_center_) / self.x_scale_).T
        Ys_batch = (Y - self.y_center_) / self.y_scale_
        pair_i, pair_j = self.feature_pairs_[:, 0].copy(), self.feature_pairs_[:, 1].copy()
        extended = [None if tree is None else extend_tree(
            tree, self._augmented(XT_batch), Ys_batch[:, j].copy(), w, pair_i, pair_j,
            int(rng.integers(2**31 - 1))) for j, tree in enumerate(self.trees_)]
        self.n_seen_ += w.sum()
        self.n_batches_ += 1
        refresh = extended[0] is None or self.n_batches_ % self.refresh_every == 0
        budget = self._budget()
        tau = np.inf if budget is None else float(budget)

        def tree_data(memory: Memory, j: int) -> TreeData:
            XT = self._augmented(memory.XT)
            perm, rank = presort(XT, pair_i, pair_j)
            return TreeData(XT, pair_i, pair_j, memory.Y[:, j].copy(), memory.w, perm, rank,
                            tau, float(self.min_samples_split), self.n_candidates, self.n_bins,
                            float(self.sigma2_[j]), float(self._prior_var[j]),
                            self.n_features_in_)

        def on_tree(memory: Memory, j: int, tree: FlatTree) -> tuple[Particle, TreeData]:
            data = tree_data(memory, j)
            return Particle.from_tree(data, tree.left, tree.right, tree.pair, tree.cut,
                                      tree.times, tree.clock), data

        memories = []
        for j, tree in enumerate(extended):
            merged = self._memories[j].with_batch(XT_batch, Ys_batch, w)
            if tree is None:
                memories.append(merged)
                continue
            part, data = on_tree(merged, j, tree)
            memories.append(merged.subset(*leaf_memory(part, data, self.reservoir_size, rng)))
            self.trees_[j] = FlatTree.from_particle(part, data)
        self._memories = memories
        if not refresh:
            return
        stages = stage_limits(budget, self.max_leaf_nodes, self.n_stages)
        particles: list[Particle | None] = [
            None if tree is None else on_tree(memories[j], j, tree)[0]
            for j, tree in enumerate(extended)]
        n_threads = cpu_count() if self.n_threads is None else self.n_threads
        with ThreadPoolExecutor(n_threads) if n_threads > 1 else nullcontext() as pool:
            for _ in range(self.n_sweeps):
                for j in range(self.n_outputs_):
                    data = tree_data(memories[j], j)
                    self._set_ranking(data, memories[j], j)
                    particles[j] = conditional_smc(data, stages, self.n_particles, rng,
                                                   reference=particles[j], pool=pool,
                                                   selection=self.selection)
                    self.sigma2_[j] = self._gibbs_sigma2(particles[j], j, rng)
                    data.sigma2 = float(self.sigma2_[j])
                    self.trees_[j] = FlatTree.from_particle(particles[j], data)
                    if _ == self.n_sweeps - 1:
                        self._memories[j] = memories[j].subset(
                            *leaf_memory(particles[j], data, self.reservoir_size, rng))

    def _set_scalers(self, X, Y, w) -> None:
        total = w.sum()
        self.x_center_ = w @ X / total
        scale = np.sqrt(w @ (X - self.x_center_) ** 2 / total)
        self.x_scale_ = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(self.x_center_)),
                                 scale, 1.0)
        self.y_center_ = w @ Y / total
        scale = np.sqrt(w @ (Y - self.y_center_) ** 2 / total)
        self.y_scale_ = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(self.y_center_)),
                                 scale, 1.0)

    def _scaled_features(self, X) -> np.ndarray:
        """Scaled features as rows, augmented (see :meth:`_augmented`)."""
        return self._augmented(((X - self.x_center_) / self.x_scale_).T)

    @staticmethod
    def _augmented(XT) -> np.ndarray:
        """Feature rows as the kernels take them: one feature is paired with a zero row."""
        if XT.shape[0] == 1:
            XT = np.vstack((XT, np.zeros_like(XT)))
        return np.ascontiguousarray(XT)

    def _priors(self, XT, Ys, w):
        """Leaf-mean prior variance (BART's rule) and least-squares residual variance."""
        span = Ys.max(axis=0) - Ys.min(axis=0)
        prior_sd = np.maximum(span, 1e-12) / (2.0 * self.prior_k)
        design = np.column_stack((np.ones(XT.shape[1]), XT.T)) * np.sqrt(w)[:, None]
        coef, *_ = np.linalg.lstsq(design, Ys * np.sqrt(w)[:, None], rcond=None)
        resid = Ys * np.sqrt(w)[:, None] - design @ coef
        sigma2_hat = np.maximum((resid**2).sum(axis=0) / w.sum(), _MIN_SIGMA2)
        return prior_sd**2, sigma2_hat

    def _set_ranking(self, data: TreeData, memory: Memory, j: int) -> None:
        """Per-sample thresholds that decide whether tree ``j``'s value keeps the argmax.

        The other outputs are valued by their current trees (their means before any tree).
        In a sum forest this tree fits the residual of the others, and the greedy action is
        the argmax of the forest's total; ``_rank_offset`` then adds the other trees' sum to
        targets and values alike, and the thresholds are moved back into this tree's units.
        """
        if self.n_outputs_ < 2 or self.rank_weight == 0:
            return
        Y = self.y_center_ + self.y_scale_ * memory.Y
        offset = np.zeros_like(Y) if self._rank_offset is None else \
            self._rank_offset(memory.XT.T * self.x_scale_ + self.x_center_)
        Y = Y + offset
        fitted = self.y_center_ + offset
        for z, tree in enumerate(self.trees_):
            if tree is not None and z != j:
                fitted[:, z] += self.y_scale_[z] * \
                    tree.node_mean()[self._scaled_leaves(tree, data.XT)]
        target = Y.argmax(axis=1)
        others = np.delete(fitted, j, axis=1)
        other_idx = np.delete(np.arange(self.n_outputs_), j)
        best_other = others.max(axis=1)
        mode = np.where(target == j, 1, -1).astype(np.int8)
        target_value = fitted[np.arange(len(target)), target]
        others_keep_target = other_idx[others.argmax(axis=1)] == target
        thr = np.where(target == j, best_other, target_value)
        mode[(target != j) & ~others_keep_target] = 0
        data.rank_thr = (thr - offset[:, j] - self.y_center_[j]) / self.y_scale_[j]
        data.rank_mode = mode
        data.rank_cost = self.rank_weight * data.w

    def _scaled_leaves(self, tree: FlatTree, XT) -> np.ndarray:
        """Leaves reached by the scaled (augmented) feature rows ``XT``."""
        leaf = np.empty(XT.shape[1], dtype=np.int64)
        route(np.ascontiguousarray(XT.T), np.column_stack((tree.left, self.feature_pairs_[
            np.maximum(tree.pair, 0)])), tree.cut, leaf)
        return leaf

    def _gibbs_sigma2(self, part: Particle, j: int, rng: np.random.Generator) -> float:
        """Draw the noise variance from InvGamma(1.5 + N / 2, lambda + SSE / 2)."""
        n = part.n_nodes
        sse, total = leaf_sse(part.stats[:n], part.left[:n] < 0)
        rate = self._noise_scale[j] + sse / 2.0
        return max(float(rate / rng.gamma(_NOISE_SHAPE + total / 2.0)), _MIN_SIGMA2)

    def _routing(self, tree: FlatTree):
        """The tree's cuts in original feature units, for :func:`route` on raw ``X``."""
        feat = self.feature_pairs_[np.maximum(tree.pair, 0)]
        scale = np.append(self.x_scale_, 1.0)
        center = np.append(self.x_center_, 0.0)
        coef = tree.cut[:, :2] / scale[feat]
        threshold = tree.cut[:, 2] + (coef * center[feat]).sum(axis=1)
        constant = feat[:, 1] == self.n_features_in_
        coef[constant, 1] = 0.0
        feat[constant, 1] = feat[constant, 0]
        return feat, coef, threshold

    def _leaves(self, X) -> list[np.ndarray]:
        """The leaf every row reaches, one array per output tree."""
        leaves = []
        for tree in self.trees_:
            feat, coef, threshold = self._routing(tree)
            leaf = np.empty(X.shape[0], dtype=np.int64)
            route(X, np.column_stack((tree.left, feat)), np.column_stack((coef, threshold)),
                  leaf)
            leaves.append(leaf)
        return leaves

    def _validate_for_predict(self, X) -> np.ndarray:
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)
        return np.ascontiguousarray(X)

    def _shape_output(self, columns: list[np.ndarray]) -> np.ndarray:
        return columns[0] if self._y_1d else np.column_stack(columns)

    def predict(self, X, return_std=False):
        """Posterior mean of each output, and optionally its predictive standard deviation.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Inputs; rows outside the training hull are routed by the cut lines too.
        return_std : bool, default=False
            Also return ``sqrt(sigma^2 + Var(mu_leaf))`` in target units.

        Returns
        -------
        mean : ndarray of shape (n_samples,) or (n_samples, n_outputs)
            Predictions, shaped like the training ``y``.
        std : ndarray of the same shape
            Posterior predictive standard deviation; only with ``return_std=True``.
        """
        X = self._validate_for_predict(X)
        leaves = self._leaves(X)
        mean = [(self.y_center_[j] + self.y_scale_[j] * tree.node_mean())[leaf]
                for j, (tree, leaf) in enumerate(zip(self.trees_, leaves, strict=True))]
        if not return_std:
            return self._shape_output(mean)
        std = [(self.y_scale_[j] * np.sqrt(tree.sigma2 + tree.node_var()))[leaf]
               for j, (tree, leaf) in enumerate(zip(self.trees_, leaves, strict=True))]
        return self._shape_output(mean), self._shape_output(std)

    def apply(self, X):
        """Index of the leaf each sample reaches.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Inputs.

        Returns
        -------
        leaves : ndarray of shape (n_samples,) or (n_samples, n_outputs)
            Node indices into each output tree's arrays (one column per output).
        """
        return self._shape_output(self._leaves(self._validate_for_predict(X)))

    def get_n_leaves(self) -> int:
        """Total number of leaves over all output trees."""
        check_is_fitted(self)
        return sum(tree.n_leaves for tree in self.trees_)

    def get_depth(self) -> int:
        """Largest depth over all output trees (a root-only tree has depth 0)."""
        check_is_fitted(self)
        return max(tree.depth() for tree in self.trees_)

    @property
    def feature_importances_(self) -> np.ndarray:
        """Impurity-decrease importance of each feature, normalised to sum to one.

        A cut's decrease in weighted squared error (standardised units, summed over outputs)
        is shared between its two features in proportion to the absolute cut coefficients in
        scaled units; the constant partner of a single feature gets nothing.
        """
        check_is_fitted(self)
        importance = np.zeros(self.n_features_in_ + 1)
        for tree in self.trees_:
            n, s, q = tree.stats.T
            sse = q - np.divide(s * s, n, out=np.zeros_like(s), where=n > 0)
            for k in np.flatnonzero(tree.left >= 0):
                gain = sse[k] - sse[tree.left[k]] - sse[tree.right[k]]
                share = np.abs(tree.cut[k, :2])
                feats = self.feature_pairs_[tree.pair[k]]
                if feats[1] == self.n_features_in_:
                    share = np.array([1.0, 0.0])
                importance[feats] += max(gain, 0.0) * share / share.sum()
        importance = importance[:self.n_features_in_]
        total = importance.sum()
        return importance / total if total > 0 else importance
