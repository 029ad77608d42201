"""Conjugate Bayesian linear leaf model (``leaf_model="linear"``).

A leaf holds the weighted sufficient statistics of the regressors ``x = [1, z]`` (``z`` the
scaled real features) and the standardised target: ``XX = sum w x x'`` of shape (p, p) and
``Xy = sum w y x`` of shape (p,), with ``XX[0, 0] = sum w`` and ``Xy[0] = sum w y`` the
constant leaf's ``n`` and ``s``; ``q = sum w y^2`` is the constant leaf's too. With
``y_i | beta ~ N(x_i' beta, sigma2 / w_i)`` and ``beta ~ N(0, prior_var I)`` the posterior is
``N(m, S)`` with precision ``P = XX / sigma2 + I / prior_var`` and ``m = S Xy / sigma2``; it is
the constant model of :mod:`.stats` when ``p = 1``. Every solve goes through the Cholesky
factor of ``P``, which is symmetric positive definite thanks to the prior: in exact
arithmetic. In floating point ``XX`` is positive semi-definite only up to rounding, a few ulps
of its largest entry, and where the data leave a direction without spread (states repeated or
on a line, as a replayed counterexample gives) and the fit is exact (``sigma2`` at its floor),
that rounding can outweigh ``I / prior_var``; so each node's prior variance is capped at
``sigma2 / (RIDGE_FLOOR * max diag XX)`` (:func:`effective_prior_var`), a prior precision
``RIDGE_FLOOR`` times the data's largest, which keeps ``P`` numerically definite and leaves
every node whose prior is not that weak as it was.
"""

from __future__ import annotations

from math import lgamma, log

import numpy as np
from numba import vectorize

#: Least prior precision of a coefficient, relative to the data precision ``max diag XX /
#: sigma2`` of its node: ten thousand times the rounding of ``XX`` (about ``1e-16`` of its
#: largest entry), and far below any prior the data priors set on ordinary data.
RIDGE_FLOOR = 1e-12


def regressors(Z: np.ndarray) -> np.ndarray:
    """The leaf model's regressors ``[1, z]`` of every point.

    Parameters
    ----------
    Z : ndarray of shape (n, d)
        Scaled real features, one row per point.

    Returns
    -------
    X : ndarray of shape (n, d + 1)
        A column of ones, then ``Z``.
    """
    return np.column_stack((np.ones(Z.shape[0]), Z))


def leaf_linear_stats(n_nodes: int, leaf: np.ndarray, X: np.ndarray, y: np.ndarray,
                      w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted ``(XX, Xy)`` of the points in each leaf (zero at every other node).

    Each leaf sums its points with one matrix product.

    Parameters
    ----------
    n_nodes : int
        Nodes of the tree.
    leaf : ndarray of shape (n,)
        The leaf each point reaches.
    X : ndarray of shape (n, p)
        Regressors of the points (:func:`regressors`).
    y, w : ndarray of shape (n,)
        Standardised targets and weights.

    Returns
    -------
    xx : ndarray of shape (n_nodes, p, p)
    xy : ndarray of shape (n_nodes, p)
    """
    p = X.shape[1]
    xx = np.zeros((n_nodes, p, p))
    xy = np.zeros((n_nodes, p))
    order = np.argsort(leaf, kind="stable")
    nodes, starts = np.unique(leaf[order], return_index=True)
    for k, idx in zip(nodes, np.split(order, starts[1:]), strict=True):
        Xw = X[idx] * w[idx, None]
        xx[k] = Xw.T @ X[idx]
        xy[k] = Xw.T @ y[idx]
    return xx, xy


def summed_up(left: np.ndarray, right: np.ndarray, xx: np.ndarray, xy: np.ndarray,
              which: np.ndarray | None = None) -> None:
    """Set internal nodes' ``(XX, Xy)`` to the sum of their children's, in place.

    Children come after their parent in the node order, so one backward pass suffices.

    Parameters
    ----------
    left, right : ndarray of shape (n_nodes,)
        Children of every node (-1 at a leaf); node 0 is the root.
    xx : ndarray of shape (n_nodes, p, p)
    xy : ndarray of shape (n_nodes, p)
    which : ndarray of bool of shape (n_nodes,), default=None
        The nodes to set (the others keep their statistics); every internal node when None.
    """
    for k in range(left.shape[0] - 1, -1, -1):
        if left[k] >= 0 and (which is None or which[k]):
            xx[k] = xx[left[k]] + xx[right[k]]
            xy[k] = xy[left[k]] + xy[right[k]]


def node_linear_stats(left: np.ndarray, right: np.ndarray, leaf: np.ndarray, X: np.ndarray,
                      y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted ``(XX, Xy)`` of every node of a tree, from the leaf each point reaches
    (:func:`leaf_linear_stats`, then :func:`summed_up`); arguments as there."""
    xx, xy = leaf_linear_stats(left.shape[0], leaf, X, y, w)
    summed_up(left, right, xx, xy)
    return xx, xy


@vectorize(["float64(float64, float64, float64)"], cache=True)
def capped_prior_var(scale: float, sigma2: float, prior_var: float) -> float:
    """A node's coefficient prior variance: ``prior_var``, capped at
    ``sigma2 / (RIDGE_FLOOR * scale)`` with ``scale = max diag XX`` (see the module docstring).

    A ufunc, so that the posterior here (over arrays of nodes) and the sampler's compiled split
    score (:func:`sklearn_qbsp.kernels.stats.lin_split_term`, one leaf at a time) apply the one
    rule.
    """
    if scale > 0.0:
        return min(prior_var, sigma2 / (RIDGE_FLOOR * scale))
    return prior_var


def effective_prior_var(xx: np.ndarray, sigma2: float, prior_var: float) -> np.ndarray:
    """Every node's coefficient prior variance (:func:`capped_prior_var` of its
    ``max diag XX``); shape ``xx.shape[:-2]``."""
    return capped_prior_var(np.max(np.diagonal(xx, axis1=-2, axis2=-1), axis=-1), sigma2,
                            prior_var)


def _precision_factor(xx: np.ndarray, sigma2: float, node_prior_var: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor ``L`` of every posterior precision ``XX / sigma2 + I / v``, ``v``
    the node's prior variance (:func:`effective_prior_var`)."""
    p = xx.shape[-1]
    # Symmetrised: sums of outer products in a different order can differ in the last ulp.
    precision = (xx + np.swapaxes(xx, -1, -2)) / (2.0 * sigma2) \
        + np.eye(p) / np.asarray(node_prior_var)[..., None, None]
    return np.linalg.cholesky(precision)


def linear_posterior(xx: np.ndarray, xy: np.ndarray, sigma2: float,
                     prior_var: float) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean of every node's coefficients and a square root of their covariance.

    Parameters
    ----------
    xx : ndarray of shape (m, p, p)
        Weighted ``sum w x x'`` per node.
    xy : ndarray of shape (m, p)
        Weighted ``sum w y x`` per node.
    sigma2 : float
        Noise variance (standardised units).
    prior_var : float or ndarray of shape (m,)
        Prior variance of every coefficient, or of each node's (capped per node by
        :func:`effective_prior_var`).

    Returns
    -------
    mean : ndarray of shape (m, p)
        ``S Xy / sigma2``: intercept, then slopes on the scaled features.
    root : ndarray of shape (m, p, p)
        ``L^{-1}`` for the Cholesky factor ``L`` of the precision, so the covariance is
        ``S = root' root`` and a point's predictive variance of ``x' beta`` is
        ``|root x|^2``.
    """
    factor = _precision_factor(xx, sigma2, effective_prior_var(xx, sigma2, prior_var))
    root = np.linalg.solve(factor, np.broadcast_to(np.eye(xx.shape[-1]), xx.shape))
    half = np.einsum("mij,mj->mi", root, xy / sigma2)
    return np.einsum("mji,mj->mi", root, half), root


def linear_log_marginal(xx: np.ndarray, xy: np.ndarray, q: np.ndarray, sigma2: float,
                        prior_var: float) -> np.ndarray:
    """Log marginal likelihood of every node's targets under the linear model.

    ``y ~ N(0, sigma2 W^{-1} + X V X')`` with ``V = prior_var I``, from the sufficient
    statistics alone (matrix determinant lemma and Woodbury):
    ``-n/2 log(2 pi sigma2) - q / (2 sigma2) + |L^{-1} b|^2 / 2 - log|V| / 2 - log|L|``
    with ``b = Xy / sigma2`` and ``L`` the Cholesky factor of the precision. Like
    :func:`sklearn_qbsp.kernels.stats.leaf_log_marginal`, it leaves out the ``sum log w_i / 2``
    constant, and equals it when ``p = 1``.

    Parameters
    ----------
    xx : ndarray of shape (m, p, p)
    xy : ndarray of shape (m, p)
    q : ndarray of shape (m,)
        Weighted ``sum w y^2`` per node.
    sigma2, prior_var : float
        Noise variance and coefficient prior variance (capped per node by
        :func:`effective_prior_var`).

    Returns
    -------
    log_ml : ndarray of shape (m,)
    """
    p = xx.shape[-1]
    node_prior_var = effective_prior_var(xx, sigma2, prior_var)
    factor = _precision_factor(xx, sigma2, node_prior_var)
    half = np.linalg.solve(factor, (xy / sigma2)[..., None])[..., 0]
    log_det = np.log(np.diagonal(factor, axis1=-2, axis2=-1)).sum(axis=-1)
    n = xx[:, 0, 0]
    return (-0.5 * n * np.log(2.0 * np.pi * sigma2) - q / (2.0 * sigma2)
            + 0.5 * (half * half).sum(axis=-1) - 0.5 * p * np.log(node_prior_var) - log_det)


def node_depths(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Depth of every node (the root's is 0); children come after their parent."""
    depth = np.zeros(left.shape[0], dtype=np.int64)
    for k in range(left.shape[0]):
        if left[k] >= 0:
            depth[left[k]] = depth[right[k]] = depth[k] + 1
    return depth


def node_parents(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Parent of every node (-1 at the root)."""
    parent = np.full(left.shape[0], -1, dtype=np.int64)
    internal = np.flatnonzero(left >= 0)
    parent[left[internal]] = internal
    parent[right[internal]] = internal
    return parent


def _levels(left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
    """Nodes grouped by depth, root first."""
    depth = node_depths(left, right)
    return [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]


def path_prior_var(xx: np.ndarray, sigma2: float, prior_var: float) -> float:
    """The path model's one prior variance: ``prior_var`` capped at every node's scale
    (:func:`effective_prior_var`), so that no node's precision loses definiteness. Capping
    the result again, on these statistics or on a subset of their regressors (whose scales
    are no larger), leaves it as it is."""
    return float(effective_prior_var(xx, sigma2, prior_var).min())


def _upward(levels, left, right, xx, xy, sigma2, prior_var, rho, keep=None):
    """Upward pass of the path model (:func:`path_posterior`) over the depth ``levels``:
    every node's subtree likelihood ``(J, h)`` in information form, the message
    ``(rho^2 M, rho a)`` it sends its parent, and the log evidence up to the leaves' terms
    free of ``rho`` and ``prior_var``.

    ``keep`` (k, p) of bool runs the pass for ``k`` subsets of the regressors at once, each a
    model whose other coefficients are 0: their prior variance is 0, and their statistics are
    0 so that they stay out of every solve (each node's matrices are then the subset's own,
    beside an identity block). None is every regressor (``k = 1``). Every array returned has
    a leading axis of subsets.
    """
    m, p = xy.shape
    keep = np.ones((1, p), dtype=bool) if keep is None else keep
    k = keep.shape[0]
    eye = np.eye(p)
    internal = left >= 0
    leaf_J = np.where(internal[:, None, None], 0.0, xx / sigma2)
    leaf_J = 0.5 * (leaf_J + np.swapaxes(leaf_J, -1, -2))
    leaf_h = np.where(internal[:, None], 0.0, xy / sigma2)
    J = np.where((keep[:, :, None] & keep[:, None, :])[:, None], leaf_J[None], 0.0)
    h = np.where(keep[:, None], leaf_h[None], 0.0)
    msg_J = np.zeros((k, m, p, p))
    msg_h = np.zeros((k, m, p))
    step = prior_var * (1.0 - rho * rho)
    log_ev = np.zeros(k)
    for nodes in reversed(levels):
        inner = nodes[internal[nodes]]
        J[:, inner] = msg_J[:, left[inner]] + msg_J[:, right[inner]]
        h[:, inner] = msg_h[:, left[inner]] + msg_h[:, right[inner]]
        # Link to the parent: beta = rho * beta_parent + N(0, S) with S the link variance on
        # the kept coefficients; the root's link is the prior N(0, prior_var I).
        S = np.where(nodes == 0, prior_var, step)[None, :, None] * keep[:, None, :]
        # (J^-1 + S)^-1 = (I + J S)^-1 J: the subtree seen through the link.
        A = eye + J[:, nodes] * S[:, :, None, :]
        # One factorisation solves for both: M = A^-1 J and a = A^-1 h.
        solved = np.linalg.solve(A, np.concatenate((J[:, nodes], h[:, nodes][..., None]), -1))
        M, a = solved[..., :p], solved[..., p]
        msg_J[:, nodes] = rho * rho * 0.5 * (M + np.swapaxes(M, -1, -2))
        msg_h[:, nodes] = rho * a
        log_ev += np.sum(-0.5 * np.linalg.slogdet(A)[1]
                         + 0.5 * np.einsum("kni,kni->kn", S * h[:, nodes], a), axis=1)
    return J, h, msg_J, msg_h, log_ev


def path_log_evidence(left: np.ndarray, right: np.ndarray, xx: np.ndarray, xy: np.ndarray,
                      sigma2: float, prior_var: float, rho: float) -> float:
    """Log marginal likelihood of the tree's targets under the path model of
    :func:`path_posterior` (arguments as there), up to the leaves' terms free of ``rho`` and
    ``prior_var``: the ``-n/2 log(2 pi sigma2) - q / (2 sigma2)`` of their points.

    Returns
    -------
    log_ev : float
        A sum over the links (the root's is the prior) of ``-log|I + sJ| / 2 +
        s h' (I + sJ)^{-1} h / 2``, with ``(J, h)`` the node's subtree likelihood and ``s``
        the link's variance.
    """
    return float(_upward(_levels(left, right), left, right, xx, xy, sigma2,
                         path_prior_var(xx, sigma2, prior_var), rho)[-1][0])


def path_posterior(left: np.ndarray, right: np.ndarray, xx: np.ndarray, xy: np.ndarray,
                   sigma2: float, prior_var: float,
                   rho: float) -> tuple[np.ndarray, np.ndarray]:
    """Posterior of every node's coefficients when each node's are tied to its parent's.

    The path model: the root's coefficients are ``N(0, v I)``, a child's are
    ``rho * beta_parent + N(0, v (1 - rho^2) I)`` (so every node's prior is ``N(0, v I)``,
    as in :func:`linear_posterior`), and a leaf's points are ``y ~ N(x' beta_leaf, sigma2 /
    w)``. ``rho = 0`` gives independent leaves (:func:`linear_posterior` at the leaves),
    ``rho = 1`` one model for the whole tree. Exact Gaussian message passing, ``O(p^3)`` per
    node: an upward pass of subtree likelihoods, then a downward pass of each node's prior
    given the points outside its subtree, which are its parent's prior and its sibling's
    subtree (the points sit in the leaves), carried over the link. ``v`` is ``prior_var``
    capped at every node's scale (:func:`effective_prior_var`).

    Parameters
    ----------
    left, right : ndarray of shape (m,)
        Children of every node (-1 at a leaf); node 0 is the root, children after parents.
    xx, xy : ndarray of shape (m, p, p) and (m, p)
        Every node's weighted statistics; only the leaves' are read.
    sigma2, prior_var : float
        Noise variance and coefficient prior variance.
    rho : float
        Correlation of a node's coefficients with its parent's, in ``[0, 1]``.

    Returns
    -------
    mean, root : ndarray of shape (m, p) and (m, p, p)
        As :func:`linear_posterior` returns them, for every node.
    """
    m, p = xy.shape
    eye = np.eye(p)
    levels = _levels(left, right)
    prior_var = path_prior_var(xx, sigma2, prior_var)
    J, h, msg_J, msg_h, _ = (part[0] for part in _upward(levels, left, right, xx, xy, sigma2,
                                                         prior_var, rho))
    step = prior_var * (1.0 - rho * rho)
    parent = node_parents(left, right)
    # Each node's prior given the points outside its subtree, in information form.
    prior_prec = np.empty((m, p, p))
    prior_info = np.zeros((m, p))
    prior_prec[0] = eye / prior_var
    for nodes in levels[1:]:
        up = parent[nodes]
        sibling = left[up] + right[up] - nodes
        outside_prec = prior_prec[up] + msg_J[sibling]
        outside_info = prior_info[up] + msg_h[sibling]
        # beta = rho * beta_parent + N(0, step I) with beta_parent ~ N(P^-1 eta, P^-1) has
        # precision P (rho^2 I + step P)^-1 and information rho (rho^2 I + step P)^-1 eta:
        # one solve, well conditioned as rho -> 1 (step -> 0).
        link = rho * rho * eye + step * outside_prec
        prec = np.linalg.solve(link, outside_prec)
        prior_prec[nodes] = 0.5 * (prec + np.swapaxes(prec, -1, -2))
        prior_info[nodes] = rho * np.linalg.solve(link, outside_info[..., None])[..., 0]
    factor = np.linalg.cholesky(prior_prec + J)
    root = np.linalg.solve(factor, np.broadcast_to(eye, (m, p, p)))
    half = np.einsum("mij,mj->mi", root, prior_info + h)
    return np.einsum("mji,mj->mi", root, half), root


#: Correlations ``rho`` that :func:`best_path_prior` compares: 0, then 24 values with
#: ``1 - rho`` log-spaced from 0.89 down to 1e-6, then 1.
PATH_RHO_GRID = np.concatenate(([0.0], 1.0 - np.logspace(-0.05, -6.0, 24), [1.0]))
#: Factors of the sampler's coefficient prior variance that :func:`best_path_prior` compares.
PRIOR_SCALE_GRID = 4.0 ** np.arange(-4, 2)


def best_path_prior(left: np.ndarray, right: np.ndarray, xx: np.ndarray, xy: np.ndarray,
                    sigma2: float, prior_var: float) -> tuple[float, float]:
    """The path model's ``rho`` (of :data:`PATH_RHO_GRID`) and prior-variance factor (of
    :data:`PRIOR_SCALE_GRID`) of largest evidence (:func:`path_log_evidence`): empirical
    Bayes on the fitted tree, by coordinate ascent (``rho`` at the factor 1, the factor at
    that ``rho``, then ``rho`` again at that factor), at most 58 upward passes.

    Parameters
    ----------
    left, right, xx, xy, sigma2, prior_var
        As :func:`path_posterior` takes them; ``prior_var`` is the sampler's.

    Returns
    -------
    rho, scale : float
        The path model then has prior variance ``scale * prior_var``.
    """
    levels = _levels(left, right)

    def evidence(rho, scale):
        return _upward(levels, left, right, xx, xy, sigma2,
                       path_prior_var(xx, sigma2, scale * prior_var), rho)[-1][0]

    def best_rho(scale):
        return max(PATH_RHO_GRID, key=lambda rho: evidence(rho, scale))

    rho = best_rho(1.0)
    scale = max(PRIOR_SCALE_GRID, key=lambda factor: evidence(rho, factor))
    if scale != 1.0:
        rho = best_rho(scale)
    return float(rho), float(scale)


#: Most real features whose subsets :func:`feature_subset_weights` enumerates (``2^10 = 1024``
#: models); with more, every leaf keeps all of them.
SUBSET_MAX_FEATURES = 10
#: Posterior mass the kept subsets must hold, most probable first ...
SUBSET_MASS = 1.0 - 1e-4
#: ... and the most subsets kept, which bounds the cost of a prediction.
SUBSET_MAX_KEPT = 16
#: Subsets whose evidence one upward pass computes together (larger chunks were no faster).
SUBSET_CHUNK = 64


def all_feature_subsets(p: int) -> np.ndarray:
    """Every subset of the ``p - 1`` real regressors, each with the intercept, as masks over
    the ``p`` regressors: shape ``(2^(p-1), p)``, the full model last; the full model alone
    when ``p - 1 > SUBSET_MAX_FEATURES``."""
    d = p - 1
    if d > SUBSET_MAX_FEATURES:
        return np.ones((1, p), dtype=bool)
    codes = np.arange(2**d)
    real = (codes[:, None] >> np.arange(d)) & 1 == 1
    return np.column_stack((np.ones(2**d, dtype=bool), real))


def subset_log_prior(features: np.ndarray) -> np.ndarray:
    """Beta-binomial log prior of feature subsets (masks of :func:`all_feature_subsets`):
    uniform over the number ``k`` of real features, then over the subsets of that size,
    ``-log(d + 1) - log C(d, k)``, which does not favour the middle sizes as independent
    inclusions would (Scott and Berger, *Bayes and empirical-Bayes multiplicity adjustment in
    the variable-selection problem*, Annals of Statistics, 2010)."""
    d = features.shape[1] - 1
    k = features[:, 1:].sum(axis=1)
    log_choose = np.array([lgamma(d + 1) - lgamma(j + 1) - lgamma(d - j + 1) for j in k])
    return -log(d + 1) - log_choose


def subset_stats(xx: np.ndarray, xy: np.ndarray,
                 mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every node's ``(XX, Xy)`` on the regressors of ``mask`` (shape (p,) of bool)."""
    return xx[:, mask][:, :, mask], xy[:, mask]


def feature_subset_weights(left: np.ndarray, right: np.ndarray, xx: np.ndarray,
                           xy: np.ndarray, sigma2: float, prior_var: float,
                           rho: float) -> tuple[np.ndarray, np.ndarray]:
    """Posterior weights of the subsets of features that enter every node's model.

    Under the path model of :func:`path_posterior` at ``(rho, prior_var)`` the leaves'
    regressors are the intercept and a subset of the features, one subset for the whole
    tree, with the beta-binomial prior of :func:`subset_log_prior`; a subset's weight is its
    prior times its evidence (:func:`path_log_evidence`, whose terms left out are the same
    for every subset; every subset takes the prior variance capped on all the features,
    :func:`path_prior_var`, as the prediction does).
    This is Bayesian variable selection, the counterpart of M5's attribute elimination.

    Parameters
    ----------
    left, right, xx, xy, sigma2, prior_var, rho
        As :func:`path_posterior` takes them.

    Returns
    -------
    features : ndarray of bool of shape (k, p)
        The kept subsets as masks over the regressors (the intercept always in), most
        probable first: the fewest most probable subsets whose weights sum to
        :data:`SUBSET_MASS`, at most :data:`SUBSET_MAX_KEPT` of them (ties in the order of
        :func:`all_feature_subsets`).
    weights : ndarray of shape (k,)
        Their posterior weights, renormalised over the kept subsets.
    """
    features = all_feature_subsets(xx.shape[-1])
    if len(features) == 1:
        return features, np.ones(1)
    levels = _levels(left, right)
    capped = path_prior_var(xx, sigma2, prior_var)
    # Chunks of subsets bound the memory of one pass: (chunk, n_nodes, p, p) per array.
    log_w = subset_log_prior(features) + np.concatenate([
        _upward(levels, left, right, xx, xy, sigma2, capped, rho,
                features[start:start + SUBSET_CHUNK])[-1]
        for start in range(0, len(features), SUBSET_CHUNK)])
    # A subset whose evidence is not finite (a failed factorisation) gets no weight, and
    # cannot turn the others' into NaN; with none finite the full model stands alone, and
    # the tree's own check refuses its posterior.
    log_w[~np.isfinite(log_w)] = -np.inf
    if np.isneginf(log_w).all():
        return features[-1:], np.ones(1)
    order = np.argsort(-log_w, kind="stable")
    weights = np.exp(log_w[order] - log_w[order[0]])
    weights /= weights.sum()
    kept = min(int(np.searchsorted(np.cumsum(weights), SUBSET_MASS)) + 1, SUBSET_MAX_KEPT,
               len(weights))
    return features[order[:kept]], weights[:kept] / weights[:kept].sum()


def mixture_posterior(means: list[np.ndarray], roots: list[np.ndarray], features: np.ndarray,
                      weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and a square root of the covariance of every node's coefficients under a mixture
    of feature subsets' posteriors.

    Parameters
    ----------
    means, roots : lists of ndarrays of shapes (m, p_s) and (m, p_s, p_s)
        Each subset's posterior (as :func:`linear_posterior` returns it) on its regressors.
    features : ndarray of bool of shape (k, p)
        The subsets' masks; a coefficient outside its subset is 0.
    weights : ndarray of shape (k,)
        The subsets' weights, summing to 1.

    Returns
    -------
    mean, root : ndarray of shape (m, p) and (m, p, p)
        The mixture's mean ``sum w_s m_s`` and a ``root`` with ``root' root`` its covariance
        ``sum w_s (S_s + m_s m_s') - mean mean'``, so that ``x' mean`` and ``|root x|^2`` are
        the mixture's exact mean and variance of ``x' beta``. One subset gives its posterior
        back, padded with zeros.
    """
    m, p = means[0].shape[0], features.shape[1]
    padded_means = np.zeros((len(means), m, p))
    padded_roots = np.zeros((len(means), m, p, p))
    for s, mask in enumerate(features):
        padded_means[s][:, mask] = means[s]
        padded_roots[s][:, mask[:, None] & mask[None, :]] = roots[s].reshape(m, -1)
    if len(means) == 1:
        return padded_means[0], padded_roots[0]
    mean = np.einsum("s,smi->mi", weights, padded_means)
    second = np.einsum("s,smki,smkj->mij", weights, padded_roots, padded_roots) \
        + np.einsum("s,smi,smj->mij", weights, padded_means, padded_means)
    cov = second - np.einsum("mi,mj->mij", mean, mean)
    values, vectors = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    # cov = Q diag(values) Q', so root = diag(sqrt(values)) Q' has root' root = cov; rounding
    # can leave the smallest eigenvalues a few ulps below zero.
    root = np.sqrt(np.maximum(values, 0.0))[..., None] * np.swapaxes(vectors, -1, -2)
    return mean, root
