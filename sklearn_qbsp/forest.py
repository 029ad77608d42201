"""Forests of Q-BSP trees: averaged, or a BART-style sum fitted by backfitting."""

from __future__ import annotations

import functools
from numbers import Integral

import numpy as np
from joblib import Parallel, delayed
from sklearn.base import BaseEstimator, RegressorMixin, _fit_context
from sklearn.utils import check_random_state
from sklearn.utils._param_validation import Interval, StrOptions
from sklearn.utils.validation import check_is_fitted, validate_data

from ._online import STREAM_SETTINGS
from .tree import QBSPRegressor, undone_on_failure

#: Parameters handed to every tree of the forest.
_TREE_PARAMS = ("n_particles", "n_stages", "budget", "budget_scale", "max_leaf_nodes",
                "min_samples_split", "rank_weight", "n_candidates", "n_bins", "n_sweeps",
                "n_moves", "prior_k", "selection", "reservoir_size", "refresh_every",
                "regrow_stages", "max_pairs", "leaf_model")


def _unit(*parts: np.ndarray) -> np.ndarray:
    """Per sample and output, the largest magnitude over the trees of ``parts`` (1 where all
    are zero): the unit a variance is summed in so that its squares cannot overflow."""
    unit = np.max([np.abs(part).max(axis=0) for part in parts], axis=0)
    return np.where(unit > 0, unit, 1.0)


def _fit_tree(tree: QBSPRegressor, X, y, sample_weight, partial: bool) -> QBSPRegressor:
    return tree.partial_fit(X, y, sample_weight) if partial else tree.fit(X, y, sample_weight)


def _summed_prediction(trees: list[QBSPRegressor], n_outputs: int, X) -> np.ndarray:
    """The fitted ``trees``' summed prediction at raw ``X``, shape ``(n_samples, n_outputs)``;
    a tree not fitted yet contributes 0, as in backfitting."""
    total = np.zeros((X.shape[0], n_outputs))
    for tree in trees:
        if hasattr(tree, "trees_"):
            total += tree.predict(X).reshape(total.shape)
    return total


class QBSPForestRegressor(RegressorMixin, BaseEstimator):
    """A forest of Q-BSP trees, ``n_estimators`` per output.

    With ``combine="mean"`` the trees are fitted independently, each with its own seed, and
    the forest predicts their average, as online BSP forests and Mondrian forests do: with
    ``selection="weight"`` they are independent posterior draws, with the default ``"map"``
    the results of independent MAP searches (see :class:`QBSPRegressor`). They are fitted in
    parallel through joblib, so ``with joblib.parallel_backend("dask"):`` fits them on a Dask
    cluster.
    With ``combine="sum"`` the forest is a BART-style sum of trees fitted by Bayesian
    backfitting: each tree is refitted in turn to the residual of the others, with leaf priors
    shrunk by ``sqrt(n_estimators)``; this is sequential. With two or more outputs the greedy
    action is the argmax of the summed prediction, so each tree's ranking term scores the
    forest's total: the other trees' sum is added to the residual targets and to the tree's
    values before the argmax is taken. In ``partial_fit`` the memory of earlier batches holds
    residuals against the other trees as they were then; the total there is that residual
    plus the other trees' current sum.

    Parameters
    ----------
    n_estimators : int, default=10
        Trees per output.
    combine : {"mean", "sum"}, default="mean"
        How the trees' predictions are combined.
    n_backfit_sweeps : int, default=2
        Rounds of backfitting over all trees for ``combine="sum"`` (each ``fit``, and each
        ``partial_fit`` batch).
    n_jobs : int or None, default=None
        Parallel jobs for ``combine="mean"``, through the active joblib backend (threads by
        default: the kernels release the GIL). Each tree then runs on one thread.
    random_state : int, RandomState instance or None, default=None
        Seeds every tree; the forest does not depend on ``n_jobs`` or the backend.
    n_particles, n_stages, budget, budget_scale, max_leaf_nodes, min_samples_split, \
rank_weight, n_candidates, n_bins, n_sweeps, n_moves, prior_k, selection, reservoir_size, \
refresh_every, regrow_stages, max_pairs, leaf_model
        Passed to every :class:`QBSPRegressor` (each tree draws its own pairs).
        ``n_candidates`` defaults to 8 here, not to the regressor's 32: the forest's defaults
        were measured with 8, and 32 has not been measured on a forest.

    Attributes
    ----------
    estimators_ : list of QBSPRegressor
        The fitted trees (each holds one tree per output).
    n_outputs_ : int
        Number of outputs.
    n_features_in_ : int
        Number of features seen in the first ``fit`` or ``partial_fit``.
    """

    _parameter_constraints: dict = {
        **{name: QBSPRegressor._parameter_constraints[name] for name in _TREE_PARAMS},
        "n_estimators": [Interval(Integral, 1, None, closed="left")],
        "combine": [StrOptions({"mean", "sum"})],
        "n_backfit_sweeps": [Interval(Integral, 1, None, closed="left")],
        "n_jobs": [Integral, None],
        "random_state": ["random_state"],
    }

    def __init__(self, n_estimators=10, *, combine="mean", n_backfit_sweeps=2, n_jobs=None,
                 n_particles=20, n_stages=8, budget=None, budget_scale=1.0, max_leaf_nodes=32,
                 min_samples_split=2, rank_weight=1.0, n_candidates=8, n_bins=32, n_sweeps="auto",
                 n_moves=0, prior_k=2.0, selection="map", reservoir_size=128,
                 refresh_every="auto", regrow_stages=2, max_pairs="auto", leaf_model="constant",
                 random_state=None):
        self.n_estimators = n_estimators
        self.combine = combine
        self.n_backfit_sweeps = n_backfit_sweeps
        self.n_jobs = n_jobs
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
        self.leaf_model = leaf_model
        self.random_state = random_state

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        return tags

    def _new_trees(self) -> list[QBSPRegressor]:
        params = {name: getattr(self, name) for name in _TREE_PARAMS}
        if self.combine == "sum":
            params["prior_k"] = self.prior_k * np.sqrt(self.n_estimators)
        # Trees fitted one at a time use every CPU themselves; in parallel jobs, one each.
        one_at_a_time = self.combine == "sum" or self.n_jobs in (None, 1)
        seeds = check_random_state(self.random_state).randint(2**31 - 1, size=self.n_estimators)
        return [QBSPRegressor(**params, n_threads=None if one_at_a_time else 1,
                              random_state=int(s)) for s in seeds]

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y, sample_weight=None):
        """Fit every tree to ``(X, y)``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Training inputs.
        y : array-like of shape (n_samples,) or (n_samples, n_outputs)
            Targets.
        sample_weight : array-like of shape (n_samples,), default=None
            Non-negative weights.

        Returns
        -------
        self : QBSPForestRegressor
            The fitted forest.
        """
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        self.estimators_ = self._new_trees()
        self._learn(X, y, sample_weight, partial=False)
        return self

    @_fit_context(prefer_skip_nested_validation=True)
    def partial_fit(self, X, y, sample_weight=None):
        """Update every tree with a batch of a stream (see :meth:`QBSPRegressor.partial_fit`).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            A batch of inputs.
        y : array-like of shape (n_samples,) or (n_samples, n_outputs)
            Its targets.
        sample_weight : array-like of shape (n_samples,), default=None
            Non-negative weights.

        Returns
        -------
        self : QBSPForestRegressor
            The updated forest. A batch that fails validation leaves it unchanged.
        """
        first = not hasattr(self, "estimators_")
        with undone_on_failure(self, first):
            X, y = validate_data(self, X, y, reset=first, multi_output=True, y_numeric=True,
                                 dtype=np.float64)
            if first:
                self.estimators_ = self._new_trees()
            else:
                # Validate against the trees before any of them changes.
                self.estimators_[0]._validate_batch(X, y, sample_weight, first=False)
                stream = {name: getattr(self, name) for name in STREAM_SETTINGS}
                for tree in self.estimators_:
                    tree.set_params(**stream)
            self._learn(X, y, sample_weight, partial=True)
        return self

    def _learn(self, X, y, sample_weight, partial: bool) -> None:
        self.n_outputs_ = 1 if y.ndim == 1 else y.shape[1]
        if self.combine == "mean":
            self.estimators_ = Parallel(n_jobs=self.n_jobs, prefer="threads")(
                delayed(_fit_tree)(tree, X, y, sample_weight, partial)
                for tree in self.estimators_)
            return
        fitted = [tree.predict(X) if hasattr(tree, "trees_") else np.zeros(y.shape)
                  for tree in self.estimators_]
        total = np.sum(fitted, axis=0)
        # A stream sees each batch once: one backfitting round per partial_fit.
        for _ in range(1 if partial else self.n_backfit_sweeps):
            for i, tree in enumerate(self.estimators_):
                # The tree fits a residual, but the greedy action is the argmax of the total:
                # its ranking term adds the other trees' sum back (QBSPRegressor._set_ranking).
                tree._rank_offset = functools.partial(_summed_prediction, self.estimators_[:i]
                                                      + self.estimators_[i + 1:], self.n_outputs_)
                try:
                    _fit_tree(tree, X, y - (total - fitted[i]), sample_weight, partial)
                finally:
                    del tree._rank_offset
                new = tree.predict(X)
                total += new - fitted[i]
                fitted[i] = new

    def predict(self, X, return_std=False):
        """Combined prediction, and optionally the spread of the forest's predictive.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Inputs.
        return_std : bool, default=False
            Also return a standard deviation: for ``combine="mean"`` that of the equal-weight
            mixture of the trees' predictive distributions; for ``combine="sum"`` the noise
            plus the leaf-mean variances of all trees.

        Returns
        -------
        mean : ndarray of shape (n_samples,) or (n_samples, n_outputs)
            Predictions.
        std : ndarray of the same shape
            Only with ``return_std=True``.
        """
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)
        means, stds = zip(*(tree.predict(X, return_std=True) for tree in self.estimators_),
                          strict=True)
        means, stds = np.array(means), np.array(stds)
        if self.combine == "mean":
            mean = means.mean(axis=0)
            if not return_std:
                return mean
            # The mixture's variance, mean(std^2) + mean((mean_i - mean)^2), taken in units of
            # the largest term so that standard deviations above 1e154 do not overflow.
            spread = means - mean
            unit = _unit(stds, spread)
            return mean, unit * np.sqrt(((stds / unit) ** 2 + (spread / unit) ** 2).mean(axis=0))
        mean = means.sum(axis=0)
        if not return_std:
            return mean
        noise = np.array([np.sqrt(tree.sigma2_) * tree.y_scale_ for tree in self.estimators_])
        noise = np.broadcast_to(noise[:, None, 0] if means.ndim == 2 else noise[:, None, :],
                                stds.shape)
        unit = _unit(stds, noise)
        leaf_var = np.maximum((stds / unit) ** 2 - (noise / unit) ** 2, 0.0).sum(axis=0)
        return mean, unit * np.sqrt(((noise / unit) ** 2).mean(axis=0) + leaf_var)

    def apply(self, X):
        """Leaf index of every sample in every tree.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Inputs.

        Returns
        -------
        leaves : ndarray of shape (n_samples, n_estimators) or \
(n_samples, n_estimators, n_outputs)
            Node indices, one column per tree (and a last axis per output).
        """
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)
        return np.stack([tree.apply(X) for tree in self.estimators_], axis=1)

    def get_n_leaves(self) -> int:
        """Total number of leaves over all trees and outputs."""
        check_is_fitted(self)
        return sum(tree.get_n_leaves() for tree in self.estimators_)

    @property
    def feature_importances_(self) -> np.ndarray:
        """Mean of the trees' impurity-decrease importances."""
        check_is_fitted(self)
        return np.mean([tree.feature_importances_ for tree in self.estimators_], axis=0)
