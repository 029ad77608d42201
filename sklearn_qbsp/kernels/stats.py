"""Conjugate Normal leaf model with the leaf mean integrated out.

A leaf holds weighted sufficient statistics ``(n, s, q) = (sum w, sum w y, sum w y^2)`` of
standardised targets. With ``y_i | mu ~ N(mu, sigma2 / w_i)`` and ``mu ~ N(0, prior_var)``
the marginal likelihood is closed form; a split's log ratio (children over parent) only needs
:func:`split_term` because the ``q`` and ``n log(2 pi sigma2)`` parts cancel.
"""

import numpy as np
from numba import njit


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
