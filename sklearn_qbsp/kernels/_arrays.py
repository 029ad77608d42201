"""The bundles of arrays the kernels take, so a kernel's signature says what it works on.

They are plain namedtuples defined at module level: numba types them as tuples of their fields
(arrays are passed by reference, so a kernel writes into a bundle's arrays in place) and can
pickle their class for its on-disk cache.
"""

from collections import namedtuple

import numpy as np

#: The scaled data of one output tree: feature rows ``XT`` (n_features_aug, n), the two
#: features of every pair ``pair_i, pair_j`` (n_pairs,), the standardised target ``y`` (n,),
#: the sample weights ``w`` (n,) and, with linear leaves, the leaf model's regressors ``XL``
#: (n, p) (:func:`sklearn_qbsp.kernels.linear.regressors`); with constant leaves ``XL`` has
#: no columns (the default, of the same numba type), and every split score is the constant
#: leaves' one.
Points = namedtuple("Points", ["XT", "pair_i", "pair_j", "y", "w", "XL"],
                    defaults=(np.zeros((0, 0)),))

#: The ranking term, per point: the threshold ``thr`` the leaf value must beat, ``mode`` (+1:
#: stay above it, -1: stay below it, 0: no term) and the ``cost`` of getting it wrong. Empty
#: arrays when ranking is off.
Ranking = namedtuple("Ranking", ["thr", "mode", "cost"])

#: A particle's tree and its partition of the data, with room for ``capacity`` nodes: one
#: presorted permutation of the points per pair ``perm`` (n_pairs, n), each node's segment of
#: them ``seg`` (capacity, 2), its children ``left, right`` and cut pair ``pair`` (-1 for a
#: leaf), its cut ``(cos, sin, offset)`` in ``cut`` (capacity, 3), its birth and cut times
#: ``times`` (capacity, 2), its hull perimeter on every pair ``perim`` (capacity, n_pairs) and
#: its weighted ``(n, sum y, sum y^2)`` in ``stats`` (capacity, 3).
TreeArrays = namedtuple("TreeArrays",
                        ["perm", "seg", "left", "right", "pair", "cut", "times", "perim", "stats"])

#: Every leaf's proposal candidates (see :mod:`sklearn_qbsp.kernels.grow`): per node and slot
#: the pair ``pair`` (capacity, n_candidates), direction ``(cos, sin)`` in ``dir``
#: (capacity, n_candidates, 2), projected extent ``lohi`` (capacity, n_candidates, 2) and log
#: mean likelihood ratio ``logz`` (capacity, n_candidates), and per node the log mean ratio of
#: its candidates ``zbar`` (capacity,).
Candidates = namedtuple("Candidates", ["pair", "dir", "lohi", "logz", "zbar"])

#: The sampler's scalar settings: the process budget ``tau``, the least weight a leaf needs to
#: be cut ``min_split``, the noise variance ``sigma2``, the prior variance of a leaf mean
#: ``prior_var``, the offset bins ``n_bins`` and candidates ``n_candidates`` per leaf, and the
#: number of real (not constant partner) features ``n_real``.
Settings = namedtuple("Settings",
                      ["tau", "min_split", "sigma2", "prior_var", "n_bins", "n_candidates",
                       "n_real"])

#: Work buffers of one kernel call: hull vertex indices per pair ``hull_vs`` (n_pairs, n + 1)
#: and their counts ``hull_nv`` (n_pairs,; negative for a hull still to compute), the binned
#: log ratios of every candidate slot ``log_rt`` (n_candidates, n_bins), and per-pair draw
#: weights ``pair_w`` (n_pairs,).
Scratch = namedtuple("Scratch", ["hull_vs", "hull_nv", "log_rt", "pair_w"])

#: A fitted tree as :class:`sklearn_qbsp._tree.FlatTree` holds it, for the kernels that route
#: points through it: children ``left`` (the right child is ``left + 1``), cut pair ``pair``,
#: cut ``(cos, sin, offset)`` in ``cut``, ``(n, sum y, sum y^2)`` in ``stats`` and every node's
#: bounded hull on every pair, ``supports`` (n_nodes, n_pairs, K) (see
#: :mod:`sklearn_qbsp.kernels.polygon`).
PackedTree = namedtuple("PackedTree", ["left", "pair", "cut", "stats", "supports"])

#: A tree being extended, with room for ``capacity`` nodes: ``left, right, parent, pair``
#: (capacity,), ``cut`` (capacity, 3), birth and cut ``times`` (capacity, 2), ``stats``
#: (capacity, 3), and the bounded hulls ``supports`` (capacity, n_pairs, K).
DenseTree = namedtuple("DenseTree",
                       ["left", "right", "parent", "pair", "cut", "times", "stats", "supports"])
