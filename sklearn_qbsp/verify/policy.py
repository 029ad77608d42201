"""Greedy policies of fitted Q-BSP models as plain linear-cut trees.

A :class:`TreePolicy` is what the verifier reads: trees whose every cut is one linear
inequality in the original features, and an action that is the argmax, ties to the lowest
index as :func:`numpy.argmax` breaks them, of a fixed linear combination of the trees' leaf
values. :func:`as_policy` builds one from a fitted :class:`~sklearn_qbsp.QBSPRegressor`,
:class:`~sklearn_qbsp.DuelingQBSPRegressor` or :class:`~sklearn_qbsp.QBSPForestRegressor`,
and from scikit-learn's axis-aligned decision trees (VIPER's policies).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.tree import DecisionTreeClassifier, DecisionTreeRegressor
from sklearn.utils.validation import check_is_fitted

from ..dueling import DuelingQBSPRegressor
from ..forest import QBSPForestRegressor
from ..inspection import estimator_greedy_actions
from ..tree import QBSPRegressor


@dataclass(frozen=True)
class LinearTree:
    """A binary tree whose cuts are linear inequalities.

    A row ``x`` at internal node ``k`` goes to child ``left[k]`` when
    ``coef[k] @ x <= threshold[k]`` and to ``left[k] + 1`` otherwise; node ``k`` is a leaf
    when ``left[k] < 0``.

    Parameters
    ----------
    left : ndarray of shape (n_nodes,)
        First child of every node, negative at leaves.
    coef : ndarray of shape (n_nodes, n_features)
        Cut coefficients, original feature units (rows of leaves are ignored).
    threshold : ndarray of shape (n_nodes,)
        Cut thresholds.
    value : ndarray of shape (n_nodes,)
        Leaf values, the constant part (intercept) of an affine leaf (entries of internal
        nodes are ignored).
    slope : ndarray of shape (n_nodes, n_features) or None, default=None
        Affine leaves: leaf ``k``'s value at ``x`` is ``value[k] + slope[k] @ x``, original
        feature units (rows of internal nodes are ignored). None: constant leaves.
    """

    left: np.ndarray
    coef: np.ndarray
    threshold: np.ndarray
    value: np.ndarray
    slope: np.ndarray | None = None

    def __post_init__(self):
        if self.slope is not None and np.shape(self.slope) != np.shape(self.coef):
            raise ValueError(f"slope must have the shape of coef {np.shape(self.coef)}, got "
                             f"{np.shape(self.slope)}")

    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return self.left.shape[0]

    def parents(self) -> np.ndarray:
        """Parent of every node (-1 at the root)."""
        parent = np.full(self.n_nodes, -1, dtype=np.int64)
        for k in np.flatnonzero(self.left >= 0):
            parent[self.left[k]] = parent[self.left[k] + 1] = k
        return parent

    def apply(self, X: np.ndarray) -> np.ndarray:
        """Leaf reached by every row of ``X``, in floating point as the fitted model routes."""
        node = np.zeros(X.shape[0], dtype=np.int64)
        active = self.left[node] >= 0
        while active.any():
            k = node[active]
            proj = (X[active] * self.coef[k]).sum(axis=1)
            node[active] = self.left[k] + (proj > self.threshold[k])
            active = self.left[node] >= 0
        return node

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Value of the leaf reached by every row of ``X``, affine in the row when the leaves
        are."""
        leaf = self.apply(X)
        if self.slope is None:
            return self.value[leaf]
        return self.value[leaf] + (X * self.slope[leaf]).sum(axis=1)


@dataclass(frozen=True)
class TreePolicy:
    """The greedy policy ``argmax_a (offset[a] + sum_k weight[a, k] * trees[k](x))``.

    Ties go to the lowest action, as :func:`numpy.argmax` breaks them. ``trees[k](x)`` is the
    value of the leaf ``x`` reaches, affine in ``x`` when the tree has a ``slope``: within one
    combination of leaves (a *cell*) the scores are then affine and the action changes on
    the hyperplanes where two scores are equal (:meth:`cell_scores`).

    Parameters
    ----------
    trees : tuple of LinearTree
        The trees whose leaf values make the action scores.
    weight : ndarray of shape (n_actions, n_trees)
        How much each tree adds to each action's score.
    offset : ndarray of shape (n_actions,)
        Constant part of each action's score.
    n_features : int
        Length of the state.
    """

    trees: tuple[LinearTree, ...]
    weight: np.ndarray
    offset: np.ndarray
    n_features: int

    @property
    def n_actions(self) -> int:
        """Number of actions."""
        return self.offset.shape[0]

    @property
    def affine(self) -> bool:
        """Whether some tree has affine leaves (the action may change within a cell)."""
        return any(tree.slope is not None for tree in self.trees)

    def cell_scores(self, leaves) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The action scores ``S @ x + s`` when tree ``k`` sits in leaf ``leaves[k]``.

        Parameters
        ----------
        leaves : sequence of int
            One leaf per tree.

        Returns
        -------
        S : ndarray of shape (n_actions, n_features)
        s : ndarray of shape (n_actions,)
        S_mag, s_mag : ndarray
            ``S`` and ``s`` summed with every term's absolute value: their float rounding is
            bounded relative to these.
        """
        S = np.zeros((self.n_actions, self.n_features))
        S_mag = np.zeros_like(S)
        s, s_mag = self.offset.copy(), np.abs(self.offset)
        for k, (tree, leaf) in enumerate(zip(self.trees, leaves, strict=True)):
            w = self.weight[:, k]
            s = s + w * tree.value[leaf]
            s_mag = s_mag + np.abs(w) * abs(tree.value[leaf])
            if tree.slope is not None:
                S = S + np.outer(w, tree.slope[leaf])
                S_mag = S_mag + np.outer(np.abs(w), np.abs(tree.slope[leaf]))
        return S, s, S_mag, s_mag

    @classmethod
    def constant(cls, action: int, n_actions: int, n_features: int) -> TreePolicy:
        """The policy that always takes ``action``.

        Parameters
        ----------
        action : int
            The action taken in every state.
        n_actions : int
            Number of actions.
        n_features : int
            Length of the state.

        Returns
        -------
        policy : TreePolicy
        """
        offset = np.zeros(n_actions)
        offset[action] = 1.0
        return cls((), np.zeros((n_actions, 0)), offset, n_features)

    @classmethod
    def linear_switch(cls, gain, threshold: float = 0.0) -> TreePolicy:
        """The two-action bang-bang rule "action 1 iff ``gain @ x > threshold``" as a one-cut tree.

        Parameters
        ----------
        gain : array-like of shape (n_features,)
            Normal of the switching hyperplane.
        threshold : float, default=0.0
            Its offset.

        Returns
        -------
        policy : TreePolicy
        """
        gain = np.asarray(gain, dtype=np.float64)
        d = gain.shape[0]
        tree = LinearTree(left=np.array([1, -1, -1]), coef=np.vstack((gain, np.zeros((2, d)))),
                          threshold=np.array([threshold, 0.0, 0.0]),
                          value=np.array([0.0, 1.0, -1.0]))
        return cls((tree,), np.array([[1.0], [-1.0]]), np.zeros(2), d)

    def scores(self, X: np.ndarray) -> np.ndarray:
        """Action scores of every row of ``X``, shape (n_samples, n_actions)."""
        X = np.asarray(X, dtype=np.float64)
        values = np.column_stack([tree.predict(X) for tree in self.trees]) \
            if self.trees else np.zeros((X.shape[0], 0))
        return self.offset + values @ self.weight.T

    def act(self, X: np.ndarray) -> np.ndarray:
        """Greedy action of every row of ``X``."""
        return self.scores(X).argmax(axis=1)


def _regressor_trees(model: QBSPRegressor) -> list[LinearTree]:
    """One :class:`LinearTree` per output tree of a fitted regressor, in original units
    (with ``leaf_model="linear"``, affine leaves: ``leaf_linear_models_``)."""
    trees = []
    d = model.n_features_in_
    linear = model.trees_[0].linear
    models = model.leaf_linear_models_ if linear else None
    for j, tree in enumerate(model.trees_):
        feat, coef, threshold = model._routing(tree)
        internal = tree.left >= 0
        dense = np.zeros((tree.n_nodes, d))
        rows = np.flatnonzero(internal)
        np.add.at(dense, (rows, feat[rows, 0]), coef[rows, 0])
        np.add.at(dense, (rows, feat[rows, 1]), coef[rows, 1])
        if linear:
            value, slope = models[j]
        else:
            value, slope = model.y_center_[j] + model.y_scale_[j] * tree.node_mean(), None
        trees.append(LinearTree(left=tree.left.copy(), coef=dense,
                                threshold=np.where(internal, threshold, 0.0), value=value,
                                slope=slope))
    return trees


def as_policy(model) -> TreePolicy:
    """The greedy policy of a fitted model, with its cuts as linear inequalities.

    Parameters
    ----------
    model : TreePolicy, QBSPRegressor, DuelingQBSPRegressor, QBSPForestRegressor, \
DecisionTreeClassifier or DecisionTreeRegressor
        A regressor of two or more outputs (one per action); a dueling model acts on its
        advantage trees alone, their leaf values read as fitted, in the compressed units of
        ``advantage_scale_`` (the map back to Q units is odd, increasing and shared by the
        actions, so the argmax is the same); a forest on the mean or sum of its trees (the
        same argmax).
        A scikit-learn :class:`~sklearn.tree.DecisionTreeClassifier` (VIPER's policies)
        acts by ``predict``, so its ``classes_`` must be the action indices ``0..n-1``; a
        multi-output :class:`~sklearn.tree.DecisionTreeRegressor` by the argmax of its
        outputs, ties to the lowest.

    Returns
    -------
    policy : TreePolicy
        Takes the action ``policy_greedy_actions(model, X)`` takes, reading the model's float cut
        coefficients and leaf values as exact numbers. A scikit-learn tree compares
        ``float32(x_j) <= threshold`` (it casts the states to float32); each threshold is
        replaced by the float64 that makes ``x_j <= threshold'`` the same test on every
        float64 state, so the policy agrees with ``predict`` on every float64 state. Linear
        leaves become affine leaves in original units (``leaf_linear_models_``), equal to
        ``predict``'s scaled-unit evaluation up to floating-point rounding, so the two can
        differ only where two actions' scores agree to about 1e-15 of their size.

    Raises
    ------
    ValueError
        For a classifier of several outputs or whose classes are not ``0..n-1``, and for a
        regressor of fewer than two outputs.
    """
    if isinstance(model, TreePolicy):
        return model
    check_is_fitted(model)
    if isinstance(model, DuelingQBSPRegressor):
        trees = _regressor_trees(model.advantage_)
        weight = np.array([[0.5], [-0.5]]) if model.n_outputs_ == 2 else np.eye(len(trees))
        return TreePolicy(tuple(trees), weight, np.zeros(model.n_outputs_),
                          model.n_features_in_)
    if isinstance(model, QBSPForestRegressor):
        m = model.n_outputs_
        _check_actions(m)
        trees = [t for est in model.estimators_ for t in _regressor_trees(est)]
        share = 1.0 / len(model.estimators_) if model.combine == "mean" else 1.0
        weight = np.tile(np.eye(m), len(model.estimators_)) * share
        return TreePolicy(tuple(trees), weight, np.zeros(m), model.n_features_in_)
    if isinstance(model, QBSPRegressor):
        _check_actions(model.n_outputs_)
        return TreePolicy(tuple(_regressor_trees(model)), np.eye(model.n_outputs_),
                          np.zeros(model.n_outputs_), model.n_features_in_)
    if isinstance(model, (DecisionTreeClassifier, DecisionTreeRegressor)):
        return _sklearn_policy(model)
    raise TypeError(f"cannot read a policy from {type(model).__name__}")


def _float32_threshold(threshold: float) -> float:
    """The float64 ``m`` with ``float32(x) <= threshold`` exactly when ``x <= m``, for every
    float64 ``x``: scikit-learn's trees cast the states to float32 before comparing.

    ``float32(x) <= threshold`` holds when ``x`` rounds to at most ``f``, the largest float32
    not above the threshold, that is below the midpoint of ``f`` and the next float32, and at
    the midpoint when the tie rounds to ``f`` (even significand). The midpoint is a float64;
    when the tie goes up, the float64 just below it.
    """
    f = np.float32(threshold)
    if not np.isfinite(f):
        return float(threshold)
    if float(f) > threshold:
        f = np.nextafter(f, np.float32(-np.inf))
    up = np.nextafter(f, np.float32(np.inf))
    if not np.isfinite(up):
        return float(threshold)
    mid = (float(f) + float(up)) / 2  # exact: 25 significant bits
    if int(f.view(np.uint32)) & 1:
        mid = float(np.nextafter(mid, -np.inf))
    return mid


def _sklearn_policy(model) -> TreePolicy:
    """A fitted scikit-learn decision tree as a one-tree :class:`TreePolicy`.

    The tree is renumbered so that the two children of a node are consecutive, each cut
    becomes ``x_feature <= m`` with ``m`` from :func:`_float32_threshold`, and a leaf's value is
    its action ``a``; the scores ``2 b a - b**2 = a**2 - (a - b)**2`` of the actions ``b`` are
    linear in that value and largest exactly at ``b = a``.
    """
    check_is_fitted(model)
    raw = model.tree_
    if isinstance(model, DecisionTreeClassifier):
        if model.n_outputs_ != 1:
            raise ValueError("a DecisionTreeClassifier policy must have a single output, got "
                             f"{model.n_outputs_}")
        classes = np.asarray(model.classes_)
        if (classes.dtype.kind not in "iub" or classes.shape[0] < 2
                or not np.array_equal(classes, np.arange(classes.shape[0]))):
            raise ValueError("a DecisionTreeClassifier policy needs classes_ equal to the "
                             f"action indices 0, 1, ..., n_actions - 1, got {classes!r}")
        leaf_action = raw.value[:, 0, :].argmax(axis=1)
        n_actions = classes.shape[0]
    else:
        _check_actions(model.n_outputs_)
        leaf_action = raw.value[:, :, 0].argmax(axis=1)
        n_actions = model.n_outputs_
    d = model.n_features_in_
    n = raw.node_count
    new_id = np.zeros(n, dtype=np.int64)
    order = [0]
    left = np.full(n, -1, dtype=np.int64)
    coef = np.zeros((n, d))
    threshold = np.zeros(n)
    value = np.zeros(n)
    for old in order:  # breadth first; appends while iterating
        k = new_id[old]
        a, b = raw.children_left[old], raw.children_right[old]
        if a < 0:
            value[k] = float(leaf_action[old])
            continue
        left[k] = len(order)
        new_id[a], new_id[b] = len(order), len(order) + 1
        order += [int(a), int(b)]
        coef[k, raw.feature[old]] = 1.0
        threshold[k] = _float32_threshold(float(raw.threshold[old]))
    tree = LinearTree(left=left, coef=coef, threshold=threshold, value=value)
    actions = np.arange(n_actions, dtype=np.float64)
    return TreePolicy((tree,), (2.0 * actions)[:, None], -actions ** 2, d)


def _check_actions(n_outputs: int) -> None:
    if n_outputs < 2:
        raise ValueError(f"a greedy policy needs one output per action (at least two), got "
                         f"{n_outputs}")


def policy_greedy_actions(policy, X) -> np.ndarray:
    """The action a tree policy or a fitted model takes in every row of ``X``.

    Parameters
    ----------
    policy : TreePolicy, fitted regressor or fitted classifier
        A :class:`TreePolicy` acts by :meth:`TreePolicy.act`; a model acts by itself, through
        :func:`~sklearn_qbsp.inspection.estimator_greedy_actions`.
    X : array-like of shape (n_samples, n_features)
        States.

    Returns
    -------
    actions : ndarray of shape (n_samples,)
    """
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    if isinstance(policy, TreePolicy):
        return policy.act(X)
    return estimator_greedy_actions(policy, X)
