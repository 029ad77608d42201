"""Value-plus-advantage Q-BSP trees: the greedy action from the advantage trees alone."""

from __future__ import annotations

from numbers import Integral, Real

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, _fit_context
from sklearn.utils import check_random_state
from sklearn.utils._param_validation import Interval, StrOptions
from sklearn.utils.validation import check_is_fitted, validate_data

from ._online import STREAM_SETTINGS
from .tree import QBSPRegressor, undone_on_failure

#: Parameters handed to both the value and the advantage regressors.
_SHARED = ("n_particles", "n_stages", "min_samples_split", "n_candidates", "n_bins",
           "n_sweeps", "n_moves", "prior_k", "selection", "reservoir_size", "refresh_every",
           "regrow_stages", "max_pairs", "n_threads", "leaf_model")
#: ``advantage_scale="auto"`` takes this multiple of the median ``|A|`` with two actions (one
#: tree of the gap ``Q_0 - Q_1``); chosen on the development oracles 256x2 s100 and s106 of
#: CartPole-v1 of the benchmark zoo, where smaller factors lost return.
_AUTO_SCALE_FACTOR_GAP = 2.0
#: The multiple with three or more actions (one tree of ``Q_a - mean_b Q_b`` per action):
#: a stronger compression, closer to fitting which actions are above the mean than by how
#: much. Chosen with ``benchmarks.levers`` on development oracles of MountainCar-v0 and
#: LunarLander-v3, where the gap factor's trees, fitted better in squared error, played
#: worse as the data grew; on Acrobot-v1's it was within a point of the gap factor.
_AUTO_SCALE_FACTOR_ACTIONS = 0.1
#: Below this ``|t|`` ``sinh(t)`` and ``cosh(t)`` are finite (they overflow past 710.5);
#: beyond it they equal ``exp(|t|) / 2`` (up to sign) to double precision, which is taken in
#: logarithms so that ``scale * sinh(t)`` stays finite wherever it is representable.
_SINH_FINITE = 700.0
#: Below this ``|t|``, ``asinh(t)`` and ``sinh(t)`` equal ``t`` to double precision (the cubic
#: term is ``t**2 / 6 < 2e-17`` of it), so the map is the identity there, which also keeps
#: the advantages that ``A / s`` would underflow.
_IDENTITY_BELOW = 1e-8


def _auto_scale(advantage: np.ndarray, factor: float) -> float:
    """``advantage_scale="auto"``'s scale: ``factor`` times the median ``|A|`` over every
    output, times the mean ``|A|`` where the median is 0, and ``inf`` (no compression) where
    both are."""
    magnitude = np.abs(advantage).ravel()
    median = float(np.median(magnitude))
    if median > 0:
        return factor * median
    top = float(magnitude.max())
    if top == 0:
        return np.inf
    # Divided by the largest first, so that the sum cannot overflow.
    return factor * float(np.mean(magnitude / top)) * top


def _compress_advantage(advantage: np.ndarray, scale: float) -> np.ndarray:
    """The advantage trees' target ``scale * asinh(advantage / scale)``; ``advantage`` itself
    (the same array) for ``scale = inf``.

    Near 0 the map is the identity and far out it grows as ``scale * log(2 |A| / scale)``, so
    a heavy tail of large advantages is pulled in while the sign and the order are kept.
    """
    if np.isinf(scale):
        return advantage
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        t = advantage / scale
        # Where A / scale overflows, asinh(t) = sign(t) (log 2 + log |t|) to double precision.
        far = np.sign(advantage) * (np.log(2.0) + np.log(np.abs(advantage)) - np.log(scale))
        return np.where(np.abs(t) < _IDENTITY_BELOW, advantage,
                        scale * np.where(np.isfinite(t), np.arcsinh(t), far))


def _expand_advantage(target: np.ndarray, scale: float) -> np.ndarray:
    """Inverse of :func:`_compress_advantage`: ``scale * sinh(target / scale)``, in Q units;
    ``target`` itself for ``scale = inf``."""
    if np.isinf(scale):
        return target
    with np.errstate(over="ignore", divide="ignore"):
        t = target / scale
        far = np.sign(t) * np.exp(np.abs(t) + np.log(scale / 2))
        return np.where(np.abs(t) < _IDENTITY_BELOW, target,
                        np.where(np.abs(t) > _SINH_FINITE, far, scale * np.sinh(t)))


def _expand_advantage_std(target: np.ndarray, std: np.ndarray, scale: float) -> np.ndarray:
    """Standard deviation in Q units of a compressed target predicted as ``target`` with
    standard deviation ``std``, by the delta method: ``cosh(target / scale) * std``."""
    if np.isinf(scale):
        return std
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        t = np.abs(target / scale)
        far = np.exp(t + np.log(std / 2))
        return np.where(t > _SINH_FINITE, far, np.cosh(t) * std)


def _expanded_equation(equation: str, scale: float, digits: int) -> str:
    """How an export prints a linear leaf ``equation`` of the compressed target in Q units:
    ``s*sinh((equation)/s)``, or ``equation`` itself for ``scale = inf``."""
    if np.isinf(scale):
        return equation
    s = f"{scale:.{digits}g}"
    return f"{s}*sinh(({equation})/{s})"


class DuelingQBSPRegressor(RegressorMixin, BaseEstimator):
    """Q-values as ``Q(s, a) = V(s) + A(s, a)`` with Q-BSP trees for ``V`` and ``A``.

    Per-action regression trees fit each ``Q(., a)`` well, yet where the actions' values are
    close their independent errors swamp the gap and the greedy action is lost. As in a
    dueling network, this estimator fits one tree to the state value ``V = mean_a Q`` and the
    advantages ``A = Q - V`` separately: with two actions a single tree fits the gap
    ``Q_0 - Q_1``; with more, one tree per action fits ``A_a`` (with the ranking term across
    them). The greedy action is the argmax of the advantage trees alone. A single action is
    accepted: its advantage is zero and the value tree is the model.

    Parameters
    ----------
    value_leaves : int, default=22
        Leaves of the value tree.
    advantage_leaves : int, default=22
        Leaves of each advantage tree.
    rank_weight : float, default=1.0
        Ranking term of the advantage trees: across them with three or more actions; with
        two, on the gap tree's sign (a sample whose predicted gap has the wrong sign counts
        against the tree, in proportion to its weight). 0 turns it off.
    advantage_scale : "auto", float or None, default="auto"
        The advantage trees fit the compressed advantages ``s * asinh(A / s)`` rather than
        ``A`` itself, with one scale ``s`` shared by all of them. Some DQN oracles have
        heavy-tailed Q gaps: a few states whose gaps are tens of times the typical one. Fit
        raw, those dominate the squared-error likelihood and the target's standardisation,
        and the typical states, where the greedy action is decided, are lumped together. The
        map is the identity for ``|A|`` well below ``s`` and logarithmic beyond, so it pulls
        the tail in; it is odd, increasing and the same for every action, so the greedy
        action (the argmax of the advantages) reads the same off the compressed values.
        ``"auto"`` takes ``s`` as a multiple of the median ``|A|`` of the first batch (all
        advantage outputs pooled; the mean ``|A|`` if the median is 0, and no compression if
        that is 0 too): twice it with two actions, chosen on the development oracles 256x2
        s100 and s106 of CartPole-v1 of the benchmark zoo; a tenth of it with three or more
        and constant leaves, chosen on development oracles of MountainCar-v0 and
        LunarLander-v3, where with the factor 2 the trees fitting the advantages more closely
        in squared error played worse (on Acrobot-v1's the two factors were within a point).
        Linear leaves keep twice the median: an affine leaf extrapolates, and the map back
        grows exponentially in ``g / s``.
        A float is ``s`` itself; None fits the raw
        advantages. ``s`` is fixed by ``fit`` or the first ``partial_fit``, and later batches
        reuse it, as they reuse the target's standardisation. Predictions and the exports
        (:func:`~sklearn_qbsp.export_text` and the others) map the trees' values back to Q
        units with ``s * sinh(g / s)``.
    value_leaf_model : {"constant", "linear"} or None, default=None
        ``leaf_model`` of the value tree alone; None gives it the advantage trees'
        ``leaf_model``. The greedy action is read off the advantage trees, so the value
        tree's leaf model changes the Q-values and not the actions: ``"linear"`` with
        constant-leaf advantage trees keeps the policy's rules constant per cell while the
        state value, the bulk of each Q-value, follows the data within its cells.
    random_state : int or None, default=None
        Seeds both regressors.
    n_particles, n_stages, min_samples_split, n_candidates, n_bins, n_sweeps, n_moves, \
prior_k, selection, reservoir_size, refresh_every, regrow_stages, max_pairs, n_threads, \
leaf_model
        Passed to both :class:`QBSPRegressor` instances. ``n_candidates`` defaults to 8
        here, not to the regressor's 32: :func:`~sklearn_qbsp.rl.distill`'s student and every
        gameplay, fidelity and verification figure were measured with 8.

    Attributes
    ----------
    value_ : QBSPRegressor
        The tree of ``V``.
    advantage_ : QBSPRegressor
        The tree of ``Q_0 - Q_1`` (two actions) or the trees of ``A_a``, compressed by
        ``advantage_scale_``: its own ``predict`` returns ``s * asinh(A / s)``.
    advantage_scale_ : float
        The scale ``s`` of the compressed advantages; ``inf`` when they are not compressed.
    n_outputs_ : int
        Number of actions.
    """

    _parameter_constraints: dict = {
        **{name: QBSPRegressor._parameter_constraints[name] for name in _SHARED},
        "value_leaves": [Interval(Integral, 1, None, closed="left")],
        "advantage_leaves": [Interval(Integral, 1, None, closed="left")],
        "rank_weight": QBSPRegressor._parameter_constraints["rank_weight"],
        "advantage_scale": [StrOptions({"auto"}), Interval(Real, 0, None, closed="neither"),
                            None],
        "value_leaf_model": [StrOptions({"constant", "linear"}), None],
        "random_state": ["random_state"],
    }

    def __init__(self, value_leaves=22, advantage_leaves=22, *, rank_weight=1.0,
                 advantage_scale="auto", n_particles=20, n_stages=8, min_samples_split=2,
                 n_candidates=8, n_bins=32, n_sweeps="auto", n_moves=0, prior_k=2.0,
                 selection="map", reservoir_size=128, refresh_every="auto", regrow_stages=2,
                 max_pairs="auto", n_threads=None, leaf_model="constant",
                 value_leaf_model=None, random_state=None):
        self.value_leaves = value_leaves
        self.advantage_leaves = advantage_leaves
        self.rank_weight = rank_weight
        self.advantage_scale = advantage_scale
        self.n_particles = n_particles
        self.n_stages = n_stages
        self.min_samples_split = min_samples_split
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
        self.value_leaf_model = value_leaf_model
        self.random_state = random_state

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        tags.target_tags.single_output = False
        return tags

    def _targets(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # One action is a Markov reward process: V = Q and the advantage tree fits zeros.
        value = Q.mean(axis=1)
        if Q.shape[1] == 2:
            return value, Q[:, 0] - Q[:, 1]
        return value, Q - value[:, None]

    def _validate(self, X, Q, first: bool):
        X, Q = validate_data(self, X, Q, reset=first, multi_output=True, y_numeric=True,
                             dtype=np.float64)
        if Q.ndim != 2:
            raise ValueError("DuelingQBSPRegressor needs Q-values of shape (n_samples, "
                             f"n_actions), got y of shape {Q.shape}")
        if not first and Q.shape[1] != self.n_outputs_:
            raise ValueError(f"y has {Q.shape[1]} actions but DuelingQBSPRegressor was fitted "
                             f"with {self.n_outputs_}.")
        return X, Q

    def _scale(self, advantage: np.ndarray) -> float:
        """The scale ``s`` that ``advantage_scale`` gives on the first batch's advantages."""
        if self.advantage_scale is None:
            return np.inf
        if isinstance(self.advantage_scale, str):  # "auto", the only string allowed
            # Linear leaves keep the gap factor: their affine g extrapolates past the data,
            # and s * sinh(g / s) grows like exp(|g| / s), so a small s turns a modest
            # extrapolation into a huge Q (held-out Acrobot states reached 10^6 with 0.1).
            few = self.n_outputs_ == 2 or self.leaf_model == "linear"
            return _auto_scale(advantage, _AUTO_SCALE_FACTOR_GAP if few
                               else _AUTO_SCALE_FACTOR_ACTIONS)
        return float(self.advantage_scale)

    def _new(self) -> None:
        shared = {name: getattr(self, name) for name in _SHARED}
        seed = check_random_state(self.random_state).randint(2**31 - 1, size=2)
        value_leaf_model = self.leaf_model if self.value_leaf_model is None \
            else self.value_leaf_model
        self.value_ = QBSPRegressor(max_leaf_nodes=self.value_leaves, random_state=seed[0],
                                    **{**shared, "leaf_model": value_leaf_model})
        self.advantage_ = QBSPRegressor(max_leaf_nodes=self.advantage_leaves,
                                        rank_weight=self.rank_weight, random_state=seed[1],
                                        **shared)

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y, sample_weight=None):
        """Fit the value and advantage trees to Q-values ``y`` of shape (n, n_actions).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            States.
        y : array-like of shape (n_samples, n_actions)
            Q-values.
        sample_weight : array-like of shape (n_samples,), default=None
            Non-negative weights.

        Returns
        -------
        self : DuelingQBSPRegressor
            The fitted estimator.
        """
        X, Q = self._validate(X, y, first=True)
        self.n_outputs_ = Q.shape[1]
        self._new()
        value, advantage = self._targets(Q)
        self.advantage_scale_ = self._scale(advantage)
        self.value_.fit(X, value, sample_weight)
        self.advantage_._rank_sign = self.n_outputs_ == 2
        self.advantage_.fit(X, _compress_advantage(advantage, self.advantage_scale_),
                            sample_weight)
        return self

    @_fit_context(prefer_skip_nested_validation=True)
    def partial_fit(self, X, y, sample_weight=None):
        """Update both regressors with a batch (see :meth:`QBSPRegressor.partial_fit`).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            States.
        y : array-like of shape (n_samples, n_actions)
            Their Q-values.
        sample_weight : array-like of shape (n_samples,), default=None
            Non-negative weights.

        Returns
        -------
        self : DuelingQBSPRegressor
            The updated estimator; a batch that fails validation leaves it unchanged. The
            first batch fixes ``advantage_scale_``; later ones reuse it.
        """
        first = not hasattr(self, "value_")
        with undone_on_failure(self, first):
            X, Q = self._validate(X, y, first=first)
            value, advantage = self._targets(Q)
            if first:
                self.n_outputs_ = Q.shape[1]
                self.advantage_scale_ = self._scale(advantage)
                self._new()
            advantage = _compress_advantage(advantage, self.advantage_scale_)
            if not first:
                self.value_._validate_batch(X, value, sample_weight, first=False)
                self.advantage_._validate_batch(X, advantage, sample_weight, first=False)
                stream = {name: getattr(self, name) for name in STREAM_SETTINGS}
                self.value_.set_params(**stream)
                self.advantage_.set_params(**stream)
            self.value_.partial_fit(X, value, sample_weight)
            self.advantage_._rank_sign = self.n_outputs_ == 2
            self.advantage_.partial_fit(X, advantage, sample_weight)
        return self

    def predict_advantage(self, X) -> np.ndarray:
        """Advantages ``A(s, a)`` of shape (n, n_actions); their argmax is the greedy action.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            States.

        Returns
        -------
        A : ndarray of shape (n_samples, n_actions)
            In Q units: the trees' compressed values mapped back with
            ``s * sinh(g / s)``, ``s = advantage_scale_``, which keeps their argmax.
        """
        check_is_fitted(self)
        return self._actions(_expand_advantage(self.advantage_.predict(X), self.advantage_scale_))

    def _actions(self, advantage: np.ndarray) -> np.ndarray:
        """Per-action advantages from the advantage trees' outputs in Q units: with two
        actions the one tree is the gap ``A0 - A1``, split as ``(gap / 2, -gap / 2)``."""
        if self.n_outputs_ == 2:
            return np.column_stack((advantage / 2, -advantage / 2))
        return advantage

    def predict(self, X, return_std=False):
        """Q-values ``V + A`` of shape (n, n_actions), optionally with a standard deviation.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            States.
        return_std : bool, default=False
            Also return the predictive standard deviation, the value and advantage trees'
            taken as independent; an advantage tree's, of its compressed target, is mapped
            to Q units by the delta method, ``cosh(g / s) * std``.

        Returns
        -------
        Q : ndarray of shape (n_samples, n_actions)
        std : ndarray of shape (n_samples, n_actions)
            Only with ``return_std=True``.
        """
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)
        if not return_std:
            return self.value_.predict(X)[:, None] + self.predict_advantage(X)
        value, value_std = self.value_.predict(X, return_std=True)
        target, adv_std = self.advantage_.predict(X, return_std=True)
        q = value[:, None] + self._actions(_expand_advantage(target, self.advantage_scale_))
        adv_std = _expand_advantage_std(target, adv_std, self.advantage_scale_)
        if self.n_outputs_ == 2:
            adv_std = np.column_stack((adv_std, adv_std)) / 2
        # hypot, not sqrt of squares: standard deviations above 1e154 would overflow.
        return q, np.hypot(value_std[:, None], adv_std)

    def apply(self, X) -> np.ndarray:
        """Index of the leaf each sample reaches in the value tree and in the advantage trees.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            States.

        Returns
        -------
        leaves : ndarray of shape (n_samples, 1 + n_advantage_trees)
            Column 0 indexes the nodes of ``value_``'s tree, the others those of
            ``advantage_``'s trees in order: one column (the gap ``Q_0 - Q_1``) with two
            actions, one per action otherwise.
        """
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)
        return np.column_stack((self.value_.apply(X), self.advantage_.apply(X)))

    def get_n_leaves(self) -> int:
        """Leaves of the value and advantage trees together."""
        check_is_fitted(self)
        return self.value_.get_n_leaves() + self.advantage_.get_n_leaves()

    @property
    def feature_importances_(self) -> np.ndarray:
        """Impurity importances of the advantage trees, which decide the greedy action."""
        check_is_fitted(self)
        return self.advantage_.feature_importances_
