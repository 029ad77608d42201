"""Conjugate Normal leaf model with the leaf mean integrated out.

A leaf holds weighted sufficient statistics ``(n, s, q) = (sum w, sum w y, sum w y^2)`` of
standardised targets. With ``y_i | mu ~ N(mu, sigma2 / w_i)`` and ``mu ~ N(0, prior_var)``
the marginal likelihood is closed form; a split's log ratio (children over parent) only needs
:func:`split_term` because the ``q`` and ``n log(2 pi sigma2)`` parts cancel.
"""

import numpy as np
from numba import njit

from .linear import capped_prior_var


@njit(cache=True, nogil=True)
def split_term(n, s, sigma2, prior_var):
    """The part of a leaf's log marginal likelihood that does not cancel in split ratios."""
    denom = sigma2 + n * prior_var
    return -0.5 * np.log(denom / sigma2) + prior_var * s * s / (2.0 * sigma2 * denom)


@njit(cache=True, nogil=True)
def leaf_log_marginal(n, s, q, sigma2, prior_var):
    """Log marginal likelihood of a leaf, up to the ``sum log w_i`` constant."""
    return (split_term(n, s, sigma2, prior_var) - q / (2.0 * sigma2)
            - 0.5 * n * np.log(2.0 * np.pi * sigma2))


@njit(cache=True, nogil=True)
def split_log_ratio(nl, sl, nr, sr, sigma2, prior_var):
    """Log marginal-likelihood ratio of two children against their union."""
    return (split_term(nl, sl, sigma2, prior_var) + split_term(nr, sr, sigma2, prior_var)
            - split_term(nl + nr, sl + sr, sigma2, prior_var))


@njit(cache=True, nogil=True)
def posterior_mean(n, s, sigma2, prior_var):
    return prior_var * s / (sigma2 + n * prior_var)


@njit(cache=True, nogil=True)
def posterior_var(n, sigma2, prior_var):
    return prior_var * sigma2 / (sigma2 + n * prior_var)


@njit(cache=True, nogil=True)
def leaf_sse(stats, is_leaf):
    """Sum of squared residuals about the leaf means, and the total weight, over the leaves."""
    sse = 0.0
    total = 0.0
    for k in range(is_leaf.shape[0]):
        if is_leaf[k] and stats[k, 0] > 0.0:
            sse += stats[k, 2] - stats[k, 1] * stats[k, 1] / stats[k, 0]
            total += stats[k, 0]
    return max(sse, 0.0), total


@njit(cache=True, nogil=True)
def lin_split_term(xx, xy, sigma2, prior_var):
    """The part of a linear leaf's log marginal likelihood (see
    :func:`sklearn_qbsp.kernels.linear.linear_log_marginal`) that does not cancel in split
    ratios: ``|L^{-1} b|^2 / 2 - log|L| - p log(v) / 2`` with ``b = xy / sigma2`` and ``L``
    the Cholesky factor of the precision ``xx / sigma2 + I / v``, ``v`` the leaf's prior
    variance: ``prior_var`` capped by :func:`sklearn_qbsp.kernels.linear.capped_prior_var`,
    so that the precision stays definite where rounding in ``xx`` would outweigh a weak prior.

    ``xx`` (p, p) and ``xy`` (p,) are a leaf's weighted ``sum w x x'`` and ``sum w y x``. One
    in-place Cholesky and forward solve of ``p^3 / 6`` flops; ``p = 1`` gives
    :func:`split_term`.
    """
    p = xy.shape[0]
    scale = 0.0
    for i in range(p):
        scale = max(scale, xx[i, i])
    prior_var = capped_prior_var(scale, sigma2, prior_var)
    fac = np.empty((p, p))
    half = np.empty(p)
    log_det = 0.0
    quad = 0.0
    for i in range(p):
        for j in range(i + 1):
            # Symmetrised, as linear_log_marginal does.
            acc = 0.5 * (xx[i, j] + xx[j, i]) / sigma2
            if i == j:
                acc += 1.0 / prior_var
            for k in range(j):
                acc -= fac[i, k] * fac[j, k]
            if i == j:
                d = np.sqrt(max(acc, 1e-300))
                fac[i, i] = d
                log_det += np.log(d)
            else:
                fac[i, j] = acc / fac[j, j]
        acc = xy[i] / sigma2
        for k in range(i):
            acc -= fac[i, k] * half[k]
        half[i] = acc / fac[i, i]
        quad += half[i] * half[i]
    return 0.5 * quad - log_det - 0.5 * p * np.log(prior_var)


@njit(cache=True, nogil=True)
def lin_log_marginal(xx, xy, q, sigma2, prior_var):
    """Log marginal likelihood of a linear leaf, up to the ``sum log w_i`` constant (equals
    :func:`sklearn_qbsp.kernels.linear.linear_log_marginal` of one node)."""
    return (lin_split_term(xx, xy, sigma2, prior_var) - q / (2.0 * sigma2)
            - 0.5 * xx[0, 0] * np.log(2.0 * np.pi * sigma2))


@njit(cache=True, nogil=True)
def lin_split_log_ratio(xxl, xyl, xxt, xyt, sigma2, prior_var):
    """Log marginal-likelihood ratio of a linear leaf's two children against their union:
    left ``(xxl, xyl)``, union ``(xxt, xyt)``, right their difference."""
    return (lin_split_term(xxl, xyl, sigma2, prior_var)
            + lin_split_term(xxt - xxl, xyt - xyl, sigma2, prior_var)
            - lin_split_term(xxt, xyt, sigma2, prior_var))
