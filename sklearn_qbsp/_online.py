"""Streaming support for partial_fit: hull extension of a fitted tree and the bounded memory.

The memory of a tree is a weighted point set that stands in for the stream seen so far: per
leaf, a weighted sample of at most ``reservoir_size`` points whose weights add up to the leaf's
total weight, plus the points on the leaf's hulls with weight zero, which carry the geometry
(so a refreshed tree's hulls still cover every point ever seen) but no statistics.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ._tree import FlatTree, Particle, TreeData
from .kernels import online as K


@dataclass
class Memory:
    """Weighted points standing in for the stream: scaled feature rows ``XT`` (not augmented),
    standardised targets ``Y`` of every output, and weights ``w``."""

    XT: np.ndarray
    Y: np.ndarray
    w: np.ndarray

    @classmethod
    def empty(cls, n_features: int, n_outputs: int) -> Memory:
        return cls(np.empty((n_features, 0)), np.empty((0, n_outputs)), np.empty(0))

    def with_batch(self, XT, Y, w) -> Memory:
        return Memory(np.concatenate((self.XT, XT), axis=1), np.concatenate((self.Y, Y)),
                      np.concatenate((self.w, w)))

    def subset(self, keep: np.ndarray, w: np.ndarray) -> Memory:
        return Memory(self.XT[:, keep], self.Y[keep], w)

    @property
    def n_points(self) -> int:
        return self.w.shape[0]


def _parents(left, right):
    parent = np.full(left.shape[0], -1, dtype=np.int64)
    internal = np.flatnonzero(left >= 0)
    parent[left[internal]] = internal
    parent[right[internal]] = internal
    return parent


def extend_tree(tree: FlatTree, XT, y, w, pair_i, pair_j, seed: int) -> FlatTree:
    """The tree extended to the new points (scaled rows ``XT``, standardised ``y``)."""
    n_pairs = pair_i.shape[0]
    spare_nodes = 64
    v_max = max(32, 2 * int(np.diff(tree.hull_offsets, axis=1).max()))
    while True:
        cap = tree.n_nodes + spare_nodes
        left = np.full(cap, -1, dtype=np.int64)
        right = np.full(cap, -1, dtype=np.int64)
        parent = np.full(cap, -1, dtype=np.int64)
        pair = np.full(cap, -1, dtype=np.int64)
        cut = np.zeros((cap, 3))
        times = np.zeros((cap, 2))
        stats = np.zeros((cap, 3))
        hv = np.zeros((cap, n_pairs, v_max, 2))
        hn = np.zeros((cap, n_pairs), dtype=np.int64)
        n = tree.n_nodes
        left[:n], right[:n], pair[:n] = tree.left, tree.right, tree.pair
        parent[:n] = _parents(tree.left, tree.right)
        cut[:n], times[:n], stats[:n] = tree.cut, tree.times, tree.stats
        for k in range(n):
            for p in range(n_pairs):
                verts = tree.hull(k, p)
                hv[k, p, :len(verts)] = verts
                hn[k, p] = len(verts)
        n_nodes, status = K.extend(XT, y, w, pair_i, pair_j, left, right, parent, pair, cut,
                                   times, stats, hv, hn, n, tree.clock, seed)
        if status == K.OK:
            break
        if status == K.NEED_NODES:
            spare_nodes *= 4
        else:
            v_max *= 2
    order = _birth_order(left[:n_nodes], right[:n_nodes], times[:n_nodes, 0])
    return _renumbered(tree, order, left, right, pair, cut, times, stats, hv, hn)


def _birth_order(left, right, birth) -> np.ndarray:
    """Nodes sorted by birth time, each left child just before its sibling.

    The kernels rely on it: the tree truncated at any time is a prefix, and the children of
    node ``k`` are ``left[k]`` and ``left[k] + 1``.
    """
    side = np.zeros(left.shape[0], dtype=np.int64)
    side[right[left >= 0]] = 1
    return np.lexsort((side, birth))


def _renumbered(tree, order, left, right, pair, cut, times, stats, hv, hn) -> FlatTree:
    new_id = np.empty(order.shape[0], dtype=np.int64)
    new_id[order] = np.arange(order.shape[0])
    old_left = left[order]
    old_right = right[order]
    counts = hn[order].ravel()
    offsets = np.concatenate(([0], np.cumsum(counts)))
    mask = np.arange(hv.shape[2])[None, :] < counts[:, None]
    vertices = hv[order].reshape(-1, hv.shape[2], 2)[mask]
    n_pairs = hv.shape[1]
    hull_offsets = np.empty((order.shape[0], n_pairs + 1), dtype=np.int64)
    hull_offsets[:, :n_pairs] = offsets[:-1].reshape(order.shape[0], n_pairs)
    hull_offsets[:, n_pairs] = offsets[n_pairs::n_pairs]
    return replace(
        tree, left=np.where(old_left >= 0, new_id[np.maximum(old_left, 0)], -1),
        right=np.where(old_right >= 0, new_id[np.maximum(old_right, 0)], -1),
        pair=pair[order].copy(), cut=cut[order].copy(), times=times[order].copy(),
        stats=stats[order].copy(), hull_offsets=hull_offsets, hull_vertices=vertices)


def leaf_memory(part: Particle, data: TreeData, reservoir_size: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Which of ``data``'s points to keep after a refresh, and their new weights.

    Per leaf: a sample drawn without replacement with probability proportional to weight
    (Efraimidis-Spirakis keys), reweighted to keep the leaf's total weight, and the points on
    the leaf's hulls (weight zero unless sampled).
    """
    offsets, idx = part.hulls(data)
    n_pairs = data.n_pairs
    keep = []
    weights = []
    for k in np.flatnonzero(part.left[:part.n_nodes] < 0):
        points = part.perm[0, part.seg[k, 0]:part.seg[k, 1]]
        weighted = points[data.w[points] > 0]
        new_w = dict.fromkeys(np.unique(idx[offsets[k, 0]:offsets[k, n_pairs]]).tolist(), 0.0)
        if weighted.shape[0] > reservoir_size:
            keys = rng.random(weighted.shape[0]) ** (1.0 / data.w[weighted])
            chosen = weighted[np.argsort(-keys)[:reservoir_size]]
            new_w.update(dict.fromkeys(chosen.tolist(),
                                       data.w[weighted].sum() / reservoir_size))
        else:
            new_w.update(zip(weighted.tolist(), data.w[weighted].tolist(), strict=True))
        keep.extend(new_w.keys())
        weights.extend(new_w.values())
    return np.asarray(keep, dtype=np.int64), np.asarray(weights, dtype=np.float64)
