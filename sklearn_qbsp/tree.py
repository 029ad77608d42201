"""The Q-BSP tree regressor: one Bayesian oblique BSP tree per output."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from numbers import Integral, Real

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, _fit_context
from sklearn.utils import check_random_state
from sklearn.utils._param_validation import Interval, RealNotInt, StrOptions
from sklearn.utils.validation import _check_sample_weight, check_is_fitted, validate_data

from ._online import STREAM_SETTINGS, OnlineLearner, Settings, augmented, data_priors
from ._pairs import draw_pairs
from ._tree import FlatTree
from .kernels.cut import route
from .kernels.linear import regressors

#: Attributes frozen at the first batch that every later batch is scaled with.
_FROZEN = ("x_center_", "x_scale_", "y_center_", "y_scale_")
#: A column whose standard deviation is at most this fraction of its largest magnitude is
#: constant: a relative test, so ``c * x`` is constant exactly when ``x`` is, and far above the
#: few ulps of spread that rounding leaves on a truly constant column.
CONSTANT_SPREAD = 1e-12
#: Largest magnitude of a scaled feature or standardised target, and largest total sample
#: weight of the stream, that a batch may bring. Within them every sum of weighted squares
#: and every product the kernels form (cross products, projections, ``S^2`` in the leaf model)
#: stays below about 1e200, far from overflow; past them the frozen scaling cannot represent
#: the batch, which is refused.
MAX_STANDARDISED = 1e50
MAX_TOTAL_WEIGHT = 1e50


def _finite(tree: FlatTree) -> bool:
    """Whether every statistic and leaf value of the tree, and its noise variance, is finite."""
    finite = bool(np.isfinite(tree.stats).all() and np.isfinite(tree.node_mean()).all()
                  and np.isfinite(tree.node_var()).all() and np.isfinite(tree.sigma2))
    if finite and tree.linear:
        finite = bool(np.isfinite(tree.lin_xx).all() and np.isfinite(tree.lin_xy).all()
                      and all(np.isfinite(part).all() for part in tree.node_coef()))
    return finite


def _predicting_trees(trees: list[FlatTree]) -> list[FlatTree] | None:
    """The learner's trees as the estimator predicts with them, or None if a leaf value would
    not be finite.

    Linear leaves predict with each node tied to its parent as the evidence says (the path
    model); the learner keeps the sampler's independent leaves. The sampler's trees are
    checked first, so the path model is only chosen on finite statistics, and a failure to
    factorise its posterior counts as non-finite leaf values.
    """
    try:
        if not all(_finite(tree) for tree in trees):
            return None
        predicting = [tree.with_path_prior() for tree in trees]
        return predicting if all(_finite(tree) for tree in predicting) else None
    except np.linalg.LinAlgError:
        return None


def resolved_sweeps(n_sweeps: int | str, leaf_model: str) -> tuple[int, int]:
    """The sampler's passes that ``n_sweeps`` gives with ``leaf_model`` (see
    :class:`QBSPRegressor`): in a fit or a stream's first refresh, and in every later
    refresh."""
    if n_sweeps == "auto":
        return (2, 1) if leaf_model == "linear" else (1, 1)
    return int(n_sweeps), int(n_sweeps)


@contextmanager
def undone_on_failure(estimator: BaseEstimator, active: bool) -> Iterator[None]:
    """Put ``estimator``'s attributes back as they were if the block fails (when ``active``).

    For a first ``partial_fit``, which sets the scaling, the feature count and the trees: a
    first batch that is refused must leave no attribute that makes the model look fitted.
    Later batches need no such copy, as the learner's update is built aside.
    """
    before = dict(vars(estimator)) if active else None
    try:
        yield
    except BaseException:
        if active:
            vars(estimator).clear()
            vars(estimator).update(before)
        raise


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
        Leaves per output tree at most after ``fit`` and after every refresh of
        ``partial_fit``. Between refreshes, extension may give points outside a node's hulls
        cells of their own (a stream that moves needs them), so a streamed tree can hold a
        few more until the next refresh regrows it within the cap. Required when ``budget``
        is None.
    min_samples_split : float, default=2
        Smallest total sample weight a leaf needs to be cut (with unit or integer weights,
        a count).
    rank_weight : float, default=1.0
        Weight ``alpha`` of the ranking term: a tree's target is multiplied by
        ``exp(-alpha * sum_i w_i * [argmax disagrees with the target's argmax on sample i])``.
        Only used with two or more outputs; 0 turns it off.
    n_candidates : int, default=32
        Directions drawn from the process per proposed cut (a multiple-try proposal; 1 is the
        plain prior proposal). 32 was chosen on development seeds 10 and 11 of the regression
        suite's six data sets (the suite reports seeds 0, 1 and 2): at 32 leaves it gave a
        higher held-out R^2 than 8 on every data set but diabetes, for about 1.5 to 2 times
        the fit time. :class:`DuelingQBSPRegressor` and :class:`QBSPForestRegressor` keep 8.
    n_bins : int, default=32
        Bins of the offset approximation inside the proposal.
    n_sweeps : int or "auto", default="auto"
        Passes of the sampler over the outputs; after each, the noise variance gets a Gibbs
        update and the next pass refines the trees with the current ones as reference.
        An integer applies to a fit and to every refresh of ``partial_fit``. ``"auto"``: 1
        with constant leaves; with linear leaves, 2 in a fit (and a stream's first refresh)
        and 1 in every later refresh. A fit's first pass scores cuts at the noise variance
        of a least-squares fit to all the data, which with linear leaves is the one-leaf
        model's own error: cuts are judged against a noise level that only the tree's first
        cut explains, and the second pass scores them at the noise the tree leaves. (Chosen
        on the regression suite's development seeds 10 to 12, linear leaves at M5P's leaf
        count: a second pass raised the held-out R^2 on the four data sets with more than
        one leaf; a third raised it on friedman1 only.) A later refresh starts at the noise
        variance the previous tree left, so its first pass already scores at that level;
        a stream whose first batch is too small to cut should pass an integer instead.
    n_moves : int, default=0
        Sweeps of Metropolis-Hastings moves (resample-move) over the cuts of each tree the
        sampler returns, each making 10 proposals per cut on its pair, angle and offset with
        the sampler's target invariant; they sharpen cuts whose posterior is too narrow for
        the proposal to hit. A refresh moves only the cuts it regrew, so a stream gains less
        from them than a fit on the same data; until it does they are off by default (0).
    prior_k : float, default=2.0
        BART's ``k``: leaf means have prior standard deviation
        ``range(y) / std(y) / (2 k)`` in standardised units.
    selection : {"map", "weight"}, default="map"
        How the tree is taken from the final particles: ``"map"`` the one with the highest
        target density (process prior times marginal likelihood times ranking term), a
        stochastic MAP search and not a posterior sample; ``"weight"`` a draw in proportion
        to the SMC weights, a posterior draw by conditional SMC. The multiple-try weights are
        exact but, with thousands of points, so peaked and so driven by one-step lookahead
        that a draw follows them rather than the trees' fit (see the docs).
    reservoir_size : int, default=128
        Points each leaf keeps in memory for later refreshes: a sample drawn with
        probability proportional to weight and weighted by Horvitz-Thompson, so that its
        weighted sums are unbiased for the stream's. The memory holds at most leaves x
        ``reservoir_size`` points, whatever the number of features and the geometry.
    refresh_every : "auto" or int, default="auto"
        When ``partial_fit`` resamples the trees. Between refreshes a batch only extends them
        (exact statistics, cost linear in the batch) and waits in memory. ``"auto"`` refreshes
        once the points that arrived since the last refresh are twice as many as the memory
        holds (half as many once extension inserted cuts, the sign that the data moved), so
        a refresh, whose cost is linear in memory plus new points, costs a bounded amount
        per point; an integer ``k`` refreshes on every ``k``-th batch. It may change between
        ``partial_fit`` calls (``set_params``): the next batch uses the new value.
    regrow_stages : int, default=2
        Stages a refresh regrows: the particles start from the current tree truncated
        ``n_stages - regrow_stages`` stages in (earlier if extension inserted a cut before
        that point), so the cells above keep their exact statistics and only the late cuts
        are resampled on the memory. ``n_stages`` or more
        regrows the whole tree; then every leaf's statistics become estimates from the
        memory, which is what made a long stationary stream worse than its first batch
        (see the docs). Like ``refresh_every`` it may change between ``partial_fit`` calls.
    max_pairs : int, float, "auto", "sqrt" or None, default="auto"
        Feature pairs the cuts may use, out of all ``d (d - 1) / 2``, chosen on the first
        batch: an int is a count, a float a fraction, ``"sqrt"`` the square root of the
        number of pairs, None every pair, and ``"auto"`` every pair up to 45 (10 features)
        and 45 beyond. Half of a choice are the pairs of the features that best explain the
        target by one axis split, the other half a uniform draw from the rest
        (:mod:`sklearn_qbsp._pairs`); ``feature_pairs_`` holds them. The sampler's memory and
        time grow with the pairs, not with ``d``.
    n_threads : int or None, default=None
        Threads the particles grow in (the kernels release the GIL). None uses every CPU,
        as scikit-learn's histogram gradient boosting does. The fitted model does not depend
        on it.
    leaf_model : {"constant", "linear"}, default="constant"
        What a leaf predicts. ``"constant"``: a Normal mean with a Normal prior. ``"linear"``:
        a conjugate Bayesian linear regression on every scaled real feature with an
        intercept, coefficients ``N(0, prior_var I)`` (the leaf-mean prior on standardised
        features), known noise; its posterior mean is the prediction and its posterior
        predictive the ``return_std``, with each node's coefficients tied to its parent's as
        strongly as the evidence says, averaged over the subsets of features the evidence
        keeps (see the docs: the path model, feature subsets). The sampler chooses
        the cuts by the linear leaves' marginal likelihood (the ranking term of several
        outputs excepted); ``partial_fit`` keeps each leaf's ``X'WX`` and ``X'Wy`` as
        exactly as the constant statistics (see the docs).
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
        Feature indices of every pair the cuts can use (see ``max_pairs``); with one feature
        the second index is ``n_features_in_``, a constant zero feature.
    x_center_, x_scale_ : ndarray of shape (n_features,)
        The frozen feature scaling ``(x - center) / scale``.
    y_center_, y_scale_ : ndarray of shape (n_outputs,)
        The frozen target standardisation.
    sigma2_ : ndarray of shape (n_outputs,)
        Noise variance of each output, standardised units.
    leaf_linear_models_ : list of (ndarray, ndarray)
        Per output, ``(intercept, slope)`` of every node's posterior-mean model in original
        feature and target units (with linear leaves, under the path model and averaged over
        its feature subsets: see the docs; where its ``path_rho`` is 0, each node's fit to
        its own points): ``intercept`` of
        shape (n_nodes,), ``slope`` of shape (n_nodes, ``n_features_in_``), so a row ``x``
        reaching leaf ``k`` is predicted ``intercept[k] + slope[k] @ x``. Constant leaves
        have zero slopes and their value as intercept.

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

    #: Set by a sum forest while it fits this tree (see ``OnlineLearner._set_ranking``): raw
    #: ``X`` to the other trees' summed predictions, ``(n_samples, n_outputs)``, original units.
    _rank_offset = None
    #: Set by a dueling student on its advantage tree for two actions, for each batch (see
    #: ``OnlineLearner._set_ranking``): the single output is the gap ``Q_0 - Q_1``, whose sign
    #: the ranking term then keeps.
    _rank_sign = False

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
        "n_sweeps": [Interval(Integral, 1, None, closed="left"), StrOptions({"auto"})],
        "n_moves": [Interval(Integral, 0, None, closed="left")],
        "prior_k": [Interval(Real, 0, None, closed="neither")],
        "selection": [StrOptions({"map", "weight"})],
        "reservoir_size": [Interval(Integral, 1, None, closed="left")],
        "refresh_every": [Interval(Integral, 1, None, closed="left"), StrOptions({"auto"})],
        "regrow_stages": [Interval(Integral, 1, None, closed="left")],
        "max_pairs": [Interval(Integral, 1, None, closed="left"),
                      Interval(RealNotInt, 0, 1, closed="right"), StrOptions({"auto", "sqrt"}),
                      None],
        "n_threads": [Interval(Integral, 1, None, closed="left"), None],
        "leaf_model": [StrOptions({"constant", "linear"})],
        "random_state": ["random_state"],
    }

    def __init__(self, *, n_particles=20, n_stages=8, budget=None, budget_scale=1.0,
                 max_leaf_nodes=32, min_samples_split=2, rank_weight=1.0, n_candidates=32,
                 n_bins=32, n_sweeps="auto", n_moves=0, prior_k=2.0, selection="map",
                 reservoir_size=128, refresh_every="auto", regrow_stages=2, max_pairs="auto",
                 n_threads=None, leaf_model="constant", random_state=None):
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
        self.n_moves = n_moves
        self.prior_k = prior_k
        self.selection = selection
        self.reservoir_size = reservoir_size
        self.refresh_every = refresh_every
        self.regrow_stages = regrow_stages
        self.max_pairs = max_pairs
        self.n_threads = n_threads
        self.leaf_model = leaf_model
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
            Non-negative weights, each counted as that many observations, as scikit-learn's
            Bayesian estimators count them: integer weights act exactly as repeated rows, and
            scaling every weight by ``c`` scales the evidence by ``c``. The counts enter the
            leaf model, the noise prior and ``min_samples_split``; weights normalised to mean
            one (as :func:`~sklearn_qbsp.rl.distillation.q_gap_weights` are) keep a batch's
            evidence at its row count.

        Returns
        -------
        self : QBSPRegressor
            The fitted estimator.

        Raises
        ------
        ValueError
            If the data cannot be represented after scaling (the weights' total exceeds
            ``MAX_TOTAL_WEIGHT`` times their smallest value) or the fitted leaf values are
            not finite.
        """
        X, Y, w = self._validate_batch(X, y, sample_weight, first=True)
        self._learn(X, Y, w, self._start(X, Y, w), refresh=True)
        return self

    @_fit_context(prefer_skip_nested_validation=True)
    def partial_fit(self, X, y, sample_weight=None):
        """Update the trees with a batch of a stream.

        The first call sets the feature scaling, the target standardisation and the priors,
        and fits the trees. Later calls extend each tree to the batch (new parent cuts that
        separate points outside the nodes' bounded hulls, at rates given by the perimeter
        gains; every node on a point's path updates its statistics exactly) and, when a refresh
        is due (see
        ``refresh_every``), resample the trees by conditional SMC on the memory plus the
        points that arrived since the last refresh, with the current trees as reference.
        Cells a refresh keeps keep their exact statistics. Memory stays bounded: per leaf,
        ``reservoir_size`` weighted points, and per node and pair ``K`` support values
        (:mod:`sklearn_qbsp.kernels.polygon`).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            A batch of inputs, with the feature count of the first batch.
        y : array-like of shape (n_samples,) or (n_samples, n_outputs)
            Its targets, with the output count of the first batch.
        sample_weight : array-like of shape (n_samples,), default=None
            Non-negative weights, counted as observations as in ``fit``.

        Returns
        -------
        self : QBSPRegressor
            The updated estimator. A batch that fails validation leaves it unchanged.

        Raises
        ------
        ValueError
            If the batch lies too far outside the frozen scaling to be represented: a scaled
            feature or standardised target above ``MAX_STANDARDISED`` in magnitude, or a
            stream's total weight above ``MAX_TOTAL_WEIGHT``; or if taking it in would
            make a leaf value non-finite. The estimator is then left unchanged.
        """
        first = not hasattr(self, "trees_")
        with undone_on_failure(self, first):
            X, Y, w = self._validate_batch(X, y, sample_weight, first=first)
            state = self._start(X, Y, w) if first else {"_learner": self._learner, **{
                name: getattr(self, name) for name in _FROZEN}}
            self._learn(X, Y, w, state)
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
        if first:
            self._y_1d = y.ndim == 1
        if sample_weight is None:
            w = np.ones(X.shape[0])
        else:
            w = _check_sample_weight(sample_weight, X, dtype=np.float64,
                                     ensure_non_negative=True)
            keep = w > 0
            X, Y, w = X[keep], Y[keep], w[keep]
        if not first:
            # Callers validate a batch this way before any model changes, so check here too.
            self._check_total(w, self._learner.n_seen)
            self._standardised(X, Y, {name: getattr(self, name) for name in _FROZEN})
        return X, Y, w

    def _start(self, X, Y, w) -> dict:
        """The scaling, the pairs, the priors and an empty learner, frozen on the first data.

        Returned as attributes to set, so that a first batch that fails leaves no trace.
        """
        rng = np.random.default_rng(check_random_state(self.random_state).randint(2**31 - 1))
        self._check_total(w, 0.0)
        state = {"n_outputs_": Y.shape[1], **self._scalers(X, Y, w)}
        XT, Ys = self._standardised(X, Y, state)
        XT = augmented(XT)
        pairs = draw_pairs(XT, Ys, w, self.max_pairs, rng)
        prior_var, noise_scale, sigma2_hat = data_priors(XT, Ys, w, self.prior_k)
        first_sweeps, refresh_sweeps = resolved_sweeps(self.n_sweeps, self.leaf_model)
        settings = Settings(
            n_particles=self.n_particles, n_stages=self.n_stages, budget=self.budget,
            budget_scale=self.budget_scale, max_leaf_nodes=self.max_leaf_nodes,
            min_split=float(self.min_samples_split), n_candidates=self.n_candidates,
            n_bins=self.n_bins,
            n_moves=self.n_moves, selection=self.selection,
            rank_weight=self.rank_weight, reservoir_size=self.reservoir_size,
            refresh_every=self.refresh_every, n_threads=self.n_threads, prior_k=self.prior_k,
            regrow_stages=self.regrow_stages, leaf_model=self.leaf_model,
            n_sweeps=first_sweeps, refresh_sweeps=refresh_sweeps)
        state["feature_pairs_"] = pairs
        state["_learner"] = OnlineLearner(
            settings, pairs, X.shape[1], state["y_center_"], state["y_scale_"], prior_var,
            noise_scale, sigma2_hat, rng)
        return state

    def _budget(self) -> float | None:
        return self._learner.budget()

    def _learn(self, X, Y, w, state: dict, refresh: bool = False) -> None:
        """Hand the scaled batch to the learner; set the new state only once it succeeded
        and its trees' leaf values are finite."""
        self._check_total(w, state["_learner"].n_seen)
        XT, Ys = self._standardised(X, Y, state)
        offset = None
        if self._rank_offset is not None:
            def offset(XT_memory, center=state["x_center_"], scale=state["x_scale_"]):
                return self._rank_offset(XT_memory.T * scale + center)
        rng = state["_learner"].rng
        saved = rng.bit_generator.state
        stream = {name: getattr(self, name) for name in STREAM_SETTINGS}
        learner = state["_learner"].update(XT, Ys, w, refresh=refresh, rank_offset=offset,
                                           stream=stream, rank_sign=self._rank_sign)
        trees = _predicting_trees(learner.trees)
        if trees is None:
            rng.bit_generator.state = saved
            raise ValueError("This batch would make the model's leaf values non-finite (its "
                             "targets are too large for the frozen standardisation); the "
                             "model is unchanged.")
        for name, value in state.items():
            setattr(self, name, value)
        self._learner = learner
        self.trees_ = trees
        self.sigma2_ = learner.sigma2.copy()
        self.n_seen_ = learner.n_seen
        self.n_batches_ = learner.n_batches

    @staticmethod
    def _check_total(w, n_seen: float) -> None:
        """Raise a ValueError, before anything has changed, if the stream's total weight would
        exceed :data:`MAX_TOTAL_WEIGHT`: such counts cannot be represented."""
        if not n_seen + w.sum() <= MAX_TOTAL_WEIGHT:
            raise ValueError(
                f"sample_weight would bring the stream's total weight above "
                f"{MAX_TOTAL_WEIGHT:.0e}; weights are counted as observations and such counts "
                "cannot be represented.")

    @staticmethod
    def _scalers(X, Y, w) -> dict:
        """Weighted mean and standard deviation of every feature and output.

        The moments are taken of each column divided by the power of two just above its
        largest magnitude (an exact division), then scaled back, so that squares neither
        overflow (``|x|`` above 1e154) nor underflow (standard deviations below 1e-154). A
        column is constant when its standard deviation is at most :data:`CONSTANT_SPREAD` of
        its largest magnitude; it is then scaled by that magnitude (1 for a column of zeros),
        so that ``c * x`` is scaled as ``x`` is, times ``c``.
        """
        total = w.sum()
        state = {}
        for name, Z in (("x", X), ("y", Y)):
            largest = np.abs(Z).max(axis=0)
            power = np.ldexp(1.0, np.frexp(largest)[1])
            center = w @ (Z / power) / total
            spread = np.sqrt(w @ (Z / power - center) ** 2 / total) * power
            state[f"{name}_center_"] = center * power
            state[f"{name}_scale_"] = np.where(spread > CONSTANT_SPREAD * largest, spread,
                                               np.where(largest > 0, largest, 1.0))
        return state

    @staticmethod
    def _standardised(X, Y, state: dict) -> tuple[np.ndarray, np.ndarray]:
        """Feature rows and targets in the frozen units of ``state``.

        Raises a ValueError, before anything has changed, if a value exceeds
        :data:`MAX_STANDARDISED` in magnitude: the frozen scaling cannot represent it.
        """
        with np.errstate(over="ignore"):
            XT = ((X - state["x_center_"]) / state["x_scale_"]).T
            Ys = (Y - state["y_center_"]) / state["y_scale_"]
        for what, Z in (("X", XT), ("y", Ys)):
            if Z.size and not np.abs(Z).max() <= MAX_STANDARDISED:
                raise ValueError(
                    f"{what} has values {np.abs(Z).max():.3g} standard deviations from the "
                    f"first batch's mean; the frozen scaling supports at most "
                    f"{MAX_STANDARDISED:.0e}.")
        return XT, Ys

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
        if self.trees_[0].linear:
            return self._predict_linear(X, leaves, return_std)
        mean = [(self.y_center_[j] + self.y_scale_[j] * tree.node_mean())[leaf]
                for j, (tree, leaf) in enumerate(zip(self.trees_, leaves, strict=True))]
        if not return_std:
            return self._shape_output(mean)
        std = [(self.y_scale_[j] * np.sqrt(tree.sigma2 + tree.node_var()))[leaf]
               for j, (tree, leaf) in enumerate(zip(self.trees_, leaves, strict=True))]
        return self._shape_output(mean), self._shape_output(std)

    def _predict_linear(self, X, leaves: list[np.ndarray], return_std: bool):
        """:meth:`predict` with linear leaves: ``x' m`` of the leaf's posterior mean ``m``,
        and ``sqrt(sigma^2 + |root x|^2)`` (the noise plus ``x' S x``) as the std."""
        design = regressors((X - self.x_center_) / self.x_scale_)
        mean, std = [], []
        for j, (tree, leaf) in enumerate(zip(self.trees_, leaves, strict=True)):
            coef, root = tree.node_coef()
            mean.append(self.y_center_[j]
                        + self.y_scale_[j] * np.einsum("ij,ij->i", coef[leaf], design))
            if return_std:
                spread = np.einsum("ijk,ik->ij", root[leaf], design)
                std.append(self.y_scale_[j] * np.sqrt(tree.sigma2 + (spread**2).sum(axis=1)))
        if not return_std:
            return self._shape_output(mean)
        return self._shape_output(mean), self._shape_output(std)

    @property
    def leaf_linear_models_(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per output, ``(intercept, slope)`` of every node in original units.

        ``intercept`` has shape (n_nodes,) and ``slope`` (n_nodes, ``n_features_in_``): a row
        ``x`` reaching node ``k`` is predicted ``intercept[k] + slope[k] @ x``. The feature
        scaling and target standardisation are undone exactly: with scaled coefficients
        ``(b0, b)``, ``slope = y_scale * b / x_scale`` and
        ``intercept = y_center + y_scale * b0 - slope @ x_center``. Constant leaves give their
        value as intercept and zero slopes.
        """
        check_is_fitted(self)
        models = []
        for j, tree in enumerate(self.trees_):
            if tree.linear:
                coef = tree.node_coef()[0]
            else:
                coef = np.zeros((tree.n_nodes, self.n_features_in_ + 1))
                coef[:, 0] = tree.node_mean()
            slope = self.y_scale_[j] * coef[:, 1:] / self.x_scale_
            intercept = self.y_center_[j] + self.y_scale_[j] * coef[:, 0] - slope @ self.x_center_
            models.append((intercept, slope))
        return models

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
        scaled units; the constant partner of a single feature gets nothing. With
        ``leaf_model="linear"`` it still scores the cuts by that constant-leaf error: what the
        leaves' slopes explain is not counted.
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
