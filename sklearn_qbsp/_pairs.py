"""Which feature pairs a tree's cuts may use: every pair for a few features, a screened draw of
``max_pairs`` of them beyond.

The process on ``d`` features cuts in all ``d (d - 1) / 2`` pairs; the sampler keeps a sorted
order of the points per pair, so its memory and time grow with their number, and with eight
candidate directions per node it finds the one pair that matters among a thousand by luck
alone. ``max_pairs`` (like scikit-learn's ``max_features``) restricts a tree to a draw of pairs
made once, on the first batch: half of them are the pairs whose two features score highest in
a screening (the best single axis split's share of the target's variance, over the outputs),
so the pairs of the features that carry the target are kept, and the other half is drawn
uniformly from the remaining pairs, so no feature is ruled out. The tree is then the process
on the chosen pairs, and the sampler's weights are exact for it; a forest draws per tree.
"""

from __future__ import annotations

from itertools import combinations
from numbers import Integral, Real

import numpy as np

#: ``max_pairs="auto"`` keeps every pair up to this many (all pairs of 10 features).
AUTO_MAX_PAIRS = 45
#: Bins of the screening's axis splits (quantiles of each feature).
SCREEN_BINS = 32


def all_pairs(n_features_aug: int) -> np.ndarray:
    """Every pair of the (augmented) feature rows, in lexicographic order."""
    return np.array(list(combinations(range(n_features_aug), 2)), dtype=np.int64)


def n_pairs_kept(max_pairs, n_pairs: int) -> int:
    """The number of pairs ``max_pairs`` asks for, out of ``n_pairs`` (at least one)."""
    if max_pairs is None:
        return n_pairs
    if isinstance(max_pairs, str):
        if max_pairs == "auto":
            return min(n_pairs, AUTO_MAX_PAIRS)
        return min(n_pairs, int(np.ceil(np.sqrt(n_pairs))))  # "sqrt"
    if isinstance(max_pairs, Integral):
        return min(n_pairs, int(max_pairs))
    if isinstance(max_pairs, Real):
        return max(1, min(n_pairs, int(np.ceil(float(max_pairs) * n_pairs))))
    raise TypeError(f"max_pairs must be an int, a float, 'auto', 'sqrt' or None; got "
                    f"{max_pairs!r}")


def screening_scores(XT: np.ndarray, Ys: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per feature row of ``XT``, the largest share of an output's weighted variance that one
    axis split of that feature explains (0 for a constant feature).

    Splits are at the edges of ``SCREEN_BINS`` equal bins of the feature's range (as the
    proposal's per-leaf screening, ``kernels.grow._screen``), so a weight and that many repeated
    rows score the same; cost ``O(n d)``.
    """
    n_features = XT.shape[0]
    total = w.sum()
    centred = Ys - (w @ Ys) / total
    sst = w @ centred**2
    scores = np.zeros(n_features)
    for f in range(n_features):
        lo, hi = XT[f].min(), XT[f].max()
        if not hi > lo:
            continue
        bins = np.minimum(((XT[f] - lo) * (SCREEN_BINS / (hi - lo))).astype(np.int64),
                          SCREEN_BINS - 1)
        count = np.bincount(bins, weights=w, minlength=SCREEN_BINS)
        points = np.bincount(bins, minlength=SCREEN_BINS)
        sums = np.stack([np.bincount(bins, weights=w * centred[:, j], minlength=SCREEN_BINS)
                         for j in range(Ys.shape[1])], axis=1)
        n_left = np.cumsum(count)[:-1, None]
        s_left = np.cumsum(sums, axis=0)[:-1]
        # Sides are empty by their point counts, not by rounded weights.
        split = (np.cumsum(points)[:-1] > 0) & (np.cumsum(points)[:-1] < XT.shape[1])
        with np.errstate(divide="ignore", invalid="ignore"):
            # Between-sides sum of squares of a split (the centred total is zero).
            gain = np.where(split[:, None], s_left**2 / n_left
                            + s_left**2 / np.maximum(total - n_left, 1e-300), 0.0)
            share = np.where(sst > 0, gain / sst, 0.0)
        scores[f] = float(share.max())
    return scores


def draw_pairs(XT: np.ndarray, Ys: np.ndarray, w: np.ndarray, max_pairs,
               rng: np.random.Generator) -> np.ndarray:
    """The pairs of the augmented feature rows ``XT`` a tree may cut in (all of them when
    ``max_pairs`` allows), sorted.

    The first half (rounded up) are the pairs of highest ``s_i + s_j`` (``s`` from
    :func:`screening_scores`; ties in random order), the rest a uniform draw without
    replacement from the others.
    """
    pairs = all_pairs(XT.shape[0])
    keep = n_pairs_kept(max_pairs, pairs.shape[0])
    if keep >= pairs.shape[0]:
        return pairs
    # Shares that are equal but for rounding (the same split found in repeated rows and in
    # their weights, say) must tie, so that the random order alone ranks them.
    scores = np.round(screening_scores(XT, Ys, w), 12)
    order = rng.permutation(pairs.shape[0])
    ranked = order[np.argsort(-(scores[pairs[order, 0]] + scores[pairs[order, 1]]),
                              kind="stable")]
    n_top = (keep + 1) // 2
    rest = rng.choice(ranked[n_top:], size=keep - n_top, replace=False)
    return pairs[np.sort(np.concatenate((ranked[:n_top], rest)))]
