"""Online extension of a fitted tree to new points (SPEC section 6, Mondrian-style).

Every node holds its bounded hull on every pair (support values, see :mod:`.polygon`). For a
new point descending from the root, a node's extension gains ``dP_p`` (growth of each pair's
polygon perimeter) give a rate ``dPE``; events come at that rate from the node's birth, and
the first one before the node's own cut time (the tree's clock for a leaf) that separates the
point from the node's polygon inserts a new parent cut above the node. An event whose line
crosses only the polygon's growth away from the point separates nothing: it is a no-op of the
process on the larger set, and the next event is drawn. When no event inserts a cut, the
node's polygons absorb the point and it goes on into the child on its side of the cut.

With exact hulls this is the exact extension of the process; the bounded polygons contain the
hulls, and a point inside a polygon but outside the hull it bounds is absorbed where the
exact extension could have cut it off (the rate it misses is at most the polygon's perimeter
excess, ``(1 / cos(pi / K) - 1)`` of the hull's; docs/algorithm.rst, "Bounded hulls").
"""

import numpy as np
from numba import njit

from .cut import draw_index, sample_direction
from .polygon import add_point, contains, perimeter, projection_range, vertices

OK = 0
NEED_NODES = 1
#: Rejection rounds for the new cut's direction before the event counts as a no-op.
_MAX_DIRECTION_TRIES = 10_000


@njit(cache=True, nogil=True, inline="always")
def _goes_right(points, pair, cut, k, r):
    """Whether point ``r`` lies on the right (``> offset``) side of node ``k``'s cut."""
    p = pair[k]
    return points.XT[points.pair_i[p], r] * cut[k, 0] \
        + points.XT[points.pair_j[p], r] * cut[k, 1] > cut[k, 2]


@njit(cache=True, nogil=True, inline="always")
def _add_stats(stats, k, w, y):
    stats[k, 0] += w
    stats[k, 1] += w * y
    stats[k, 2] += w * y * y


@njit(cache=True, nogil=True)
def _copy_row(src, dst):
    """``dst[:] = src`` for two rows of one length.

    The kernels copy element by element because an array assignment makes numba compile its
    shape-mismatch error message (string formatting), seconds of a cold start.
    """
    for d in range(src.shape[0]):
        dst[d] = src[d]


@njit(cache=True, nogil=True)
def _copy_polygons(src, dst):
    """``dst[:] = src`` for two (n_pairs, K) support arrays (see :func:`_copy_row`)."""
    for p in range(src.shape[0]):
        _copy_row(src[p], dst[p])


@njit(cache=True, nogil=True)
def absorb_interior(points, tree, absorbed):
    """Take in the points that lie inside their leaf's polygons; flag them in ``absorbed``.

    A node's polygons contain its children's, so such a point lies inside every polygon on its
    path: it changes no polygon and makes no cut (its extension gains are all zero), and
    extending the tree to it only adds it to the statistics of the nodes on its path. It also
    stays on the same side of any parent inserted later for another point, since that cut
    leaves the node's old polygons whole on one side. So these points may be taken in first,
    and only the others need the full :func:`extend`. ``points`` is a
    :data:`~sklearn_qbsp.kernels._arrays.Points`, ``tree`` a
    :data:`~sklearn_qbsp.kernels._arrays.PackedTree` whose statistics are updated in place.
    """
    XT, pair_i, pair_j, y, w = points.XT, points.pair_i, points.pair_j, points.y, points.w
    left, pair, cut, stats, supports = tree
    n_pairs = pair_i.shape[0]
    for r in range(XT.shape[1]):
        k = 0
        while left[k] >= 0:
            k = left[k] + _goes_right(points, pair, cut, k, r)
        absorbed[r] = True
        for p in range(n_pairs):
            if not contains(supports[k, p], XT[pair_i[p], r], XT[pair_j[p], r]):
                absorbed[r] = False
                break
        if not absorbed[r]:
            continue
        k = 0
        while True:
            _add_stats(stats, k, w[r], y[r])
            if left[k] < 0:
                break
            k = left[k] + _goes_right(points, pair, cut, k, r)


@njit(cache=True, nogil=True)
def extend(points, tree, n_nodes, clock, seed):
    """Extend the tree to the points ``XT[:, r]`` one at a time, in order.

    Node 0 must be the root; a parent inserted above the root becomes the new root (the caller
    renumbers nodes by birth, which puts it back at 0). Returns ``(n_nodes, status)``; on
    ``NEED_NODES`` the arrays were too small and are left half-updated: call again on a fresh
    copy with more room and the same seed, which reproduces the result. ``points`` is a
    :data:`~sklearn_qbsp.kernels._arrays.Points` (the new points), ``tree`` a
    :data:`~sklearn_qbsp.kernels._arrays.DenseTree` updated in place.
    """
    XT, pair_i, pair_j, y, w = points.XT, points.pair_i, points.pair_j, points.y, points.w
    left, right, _, pair, cut, times, stats, supports = tree
    np.random.seed(seed)
    n_pairs = pair_i.shape[0]
    gain = np.empty(n_pairs)
    grown = np.empty((n_pairs, supports.shape[2]))
    # Typed int64 from the start: a literal 0 would make numba compile _insert twice, once
    # for the constant and once for the node index it unifies to.
    root = np.int64(0)
    for r in range(XT.shape[1]):
        k = root
        while True:
            total = 0.0
            for p in range(n_pairs):
                _copy_row(supports[k, p], grown[p])
                add_point(grown[p], XT[pair_i[p], r], XT[pair_j[p], r])
                gain[p] = max(perimeter(grown[p]) - perimeter(supports[k, p]), 0.0)
                total += gain[p]
            limit = times[k, 1] if left[k] >= 0 else clock
            inserted = False
            t_event = times[k, 0]
            while total > 0.0:
                t_event -= np.log(1.0 - np.random.random()) / total
                if t_event >= limit:
                    break
                if n_nodes + 2 > left.shape[0]:
                    return n_nodes, NEED_NODES
                if _insert(points, tree, r, k, t_event, gain, total, grown, n_nodes):
                    inserted = True
                    break
            if inserted:
                if k == root:
                    root = n_nodes
                n_nodes += 2
                break
            _copy_polygons(grown, supports[k])
            _add_stats(stats, k, w[r], y[r])
            if left[k] < 0:
                break
            k = right[k] if _goes_right(points, pair, cut, k, r) else left[k]
    return n_nodes, OK


@njit(cache=True, nogil=True)
def _insert(points, tree, r, k, t_new, gain, total, grown, n_nodes):
    """One event of node ``k``'s extension at ``t_new``: a line crossing its polygons' growth
    ``grown`` (the polygons with point ``r``) but not the polygons themselves.

    If the line separates the point from the node's polygon, a parent with that cut is
    inserted above ``k`` with a new leaf for the point, and True is returned; otherwise the
    event is a no-op and False is returned.
    """
    XT, pair_i, pair_j, y, w = points.XT, points.pair_i, points.pair_j, points.y, points.w
    left, right, parent, pair, cut, times, stats, supports = tree
    p = draw_index(gain, total)
    px = XT[pair_i[p], r]
    py = XT[pair_j[p], r]
    n_dirs = supports.shape[2]
    vx = np.empty(n_dirs)
    vy = np.empty(n_dirs)
    vertices(grown[p], vx, vy)
    verts = np.arange(n_dirs)
    ct = st = u = 0.0
    x_right = True
    found = False
    for _ in range(_MAX_DIRECTION_TRIES):
        # Density w_new - w_old: propose from w_new (exact sampler), accept the excess.
        t = sample_direction(vx, vy, verts, n_dirs, np.random.random(), np.random.random())
        ct = np.cos(t)
        st = np.sin(t)
        lo_new, hi_new = projection_range(grown[p], ct, st)
        lo_old, hi_old = projection_range(supports[k, p], ct, st)
        above = max(hi_new - hi_old, 0.0)
        below = max(lo_old - lo_new, 0.0)
        if np.random.random() * (hi_new - lo_new) < above + below:
            # The line's offset is uniform on the growth; it cuts the point off only between
            # the old polygon and the point.
            proj = px * ct + py * st
            offset = np.random.random() * (above + below)
            if offset < above:
                u = hi_old + offset
                x_right = True
                found = u < proj
            else:
                u = lo_old - (offset - above)
                x_right = False
                found = u >= proj
            break
    if not found:
        return False
    new_parent = n_nodes
    new_leaf = n_nodes + 1
    up = parent[k]
    if up >= 0:
        if left[up] == k:
            left[up] = new_parent
        else:
            right[up] = new_parent
    parent[new_parent] = up
    parent[k] = new_parent
    parent[new_leaf] = new_parent
    left[new_parent] = k if x_right else new_leaf
    right[new_parent] = new_leaf if x_right else k
    pair[new_parent] = p
    cut[new_parent, 0] = ct
    cut[new_parent, 1] = st
    cut[new_parent, 2] = u
    times[new_parent, 0] = times[k, 0]
    times[new_parent, 1] = t_new
    times[k, 0] = t_new
    times[new_leaf, 0] = t_new
    times[new_leaf, 1] = np.inf
    left[new_leaf] = -1
    right[new_leaf] = -1
    pair[new_leaf] = -1
    stats[new_leaf] = 0.0
    _add_stats(stats, new_leaf, w[r], y[r])
    for c in range(3):
        stats[new_parent, c] = stats[k, c] + stats[new_leaf, c]
    _copy_polygons(grown, supports[new_parent])
    for q in range(gain.shape[0]):
        supports[new_leaf, q] = -np.inf
        add_point(supports[new_leaf, q], XT[pair_i[q], r], XT[pair_j[q], r])
    return True
