"""Online extension of a fitted tree to new points (SPEC section 6, Mondrian-style).

Hulls are held as ``hv[k, p, :hn[k, p]]`` (node, pair, vertex, xy) while the kernel runs. For a
new point descending from the root, a node's extension gains ``dP_p`` (growth of each pair's
hull perimeter) give a rate ``dPE``; with ``E ~ Exp(dPE)``, a new parent cut separating the
point from the node's old block is inserted above the node at time ``birth + E`` if that comes
before the node's own cut time (the tree's clock for a leaf). Otherwise the node's hulls absorb
the point and it goes on into the child on its side of the cut.
"""

import numpy as np
from numba import njit

from ._arrays import NewHulls
from .cut import sample_direction
from .hull import hull_of_points, perimeter, unit_scale

OK = 0
NEED_NODES = 1
NEED_VERTICES = 2
#: Rejection rounds for the new cut's direction before giving up on the insertion.
_MAX_DIRECTION_TRIES = 10_000


@njit(cache=True, nogil=True)
def _hull_with(vx, vy, nv, px, py, out_x, out_y):
    """Hull of the vertices ``(vx, vy)[:nv]`` plus the point; returns its vertex count."""
    xs = np.empty(nv + 1)
    ys = np.empty(nv + 1)
    xs[:nv] = vx[:nv]
    ys[:nv] = vy[:nv]
    xs[nv] = px
    ys[nv] = py
    verts = hull_of_points(xs, ys)
    for a in range(verts.shape[0]):
        out_x[a] = xs[verts[a]]
        out_y[a] = ys[verts[a]]
    return verts.shape[0]


@njit(cache=True, nogil=True)
def _inside(vx, vy, nv, px, py):
    """Whether the point lies in the closed convex polygon ``(vx, vy)[:nv]`` (CCW).

    The side tests run on coordinates scaled by a power of two, as the hull kernels' do (see
    :mod:`.hull`), so that a product of differences neither overflows to NaN (which would
    call every point inside) nor underflows to zero.
    """
    if nv < 3:
        return False
    largest = max(abs(px), abs(py))
    for a in range(nv):
        largest = max(largest, abs(vx[a]), abs(vy[a]))
    s = unit_scale(largest)
    px *= s
    py *= s
    for a in range(nv):
        b = (a + 1) % nv
        ax = vx[a] * s
        ay = vy[a] * s
        if (vx[b] * s - ax) * (py - ay) - (vy[b] * s - ay) * (px - ax) < 0.0:
            return False
    return True


@njit(cache=True, nogil=True)
def _range(vx, vy, nv, ct, st):
    lo = np.inf
    hi = -np.inf
    for a in range(nv):
        v = vx[a] * ct + vy[a] * st
        lo = min(lo, v)
        hi = max(hi, v)
    return lo, hi


@njit(cache=True, nogil=True)
def unpack_hulls(offsets, vertices, hv, hn):
    """Packed hulls (a fitted tree's ``hull_offsets``/``hull_vertices``) into ``hv``/``hn``."""
    for k in range(offsets.shape[0]):
        for p in range(offsets.shape[1] - 1):
            a = offsets[k, p]
            m = offsets[k, p + 1] - a
            hn[k, p] = m
            for v in range(m):
                hv[k, p, v, 0] = vertices[a + v, 0]
                hv[k, p, v, 1] = vertices[a + v, 1]


@njit(cache=True, nogil=True)
def pack_hulls(hv, hn, order):
    """The hulls of nodes ``order`` packed as a fitted tree holds them: ``(offsets, vertices)``."""
    n_pairs = hn.shape[1]
    offsets = np.empty((order.shape[0], n_pairs + 1), dtype=np.int64)
    total = 0
    for a in range(order.shape[0]):
        for p in range(n_pairs):
            offsets[a, p] = total
            total += hn[order[a], p]
        offsets[a, n_pairs] = total
    vertices = np.empty((total, 2))
    for a in range(order.shape[0]):
        for p in range(n_pairs):
            start = offsets[a, p]
            for v in range(hn[order[a], p]):
                vertices[start + v, 0] = hv[order[a], p, v, 0]
                vertices[start + v, 1] = hv[order[a], p, v, 1]
    return offsets, vertices


@njit(cache=True, nogil=True)
def absorb_interior(points, tree, absorbed):
    """Take in the points that lie inside their leaf's hulls; flag them in ``absorbed``.

    A node's hulls contain its children's, so such a point lies inside every hull on its
    path: it changes no hull and makes no cut (its extension gains are all zero), and
    extending the tree to it only adds it to the statistics of the nodes on its path. It also
    stays on the same side of any parent inserted later for another point, since that cut
    leaves the node's old hulls whole on one side. So these points may be taken in first, and
    only the others need the full :func:`extend`. ``points`` is a
    :data:`~sklearn_qbsp.kernels._arrays.Points`, ``tree`` a
    :data:`~sklearn_qbsp.kernels._arrays.PackedTree` whose statistics are updated in place.
    """
    XT, pair_i, pair_j, y, w = points
    left, pair, cut, stats, hull_offsets, hull_vertices = tree
    n_pairs = pair_i.shape[0]
    for r in range(XT.shape[1]):
        k = 0
        while left[k] >= 0:
            p = pair[k]
            if XT[pair_i[p], r] * cut[k, 0] + XT[pair_j[p], r] * cut[k, 1] <= cut[k, 2]:
                k = left[k]
            else:
                k = left[k] + 1
        absorbed[r] = True
        for p in range(n_pairs):
            a = hull_offsets[k, p]
            b = hull_offsets[k, p + 1]
            if not _inside(hull_vertices[a:b, 0], hull_vertices[a:b, 1], b - a,
                           XT[pair_i[p], r], XT[pair_j[p], r]):
                absorbed[r] = False
                break
        if not absorbed[r]:
            continue
        k = 0
        while True:
            stats[k, 0] += w[r]
            stats[k, 1] += w[r] * y[r]
            stats[k, 2] += w[r] * y[r] * y[r]
            if left[k] < 0:
                break
            p = pair[k]
            if XT[pair_i[p], r] * cut[k, 0] + XT[pair_j[p], r] * cut[k, 1] <= cut[k, 2]:
                k = left[k]
            else:
                k = left[k] + 1


@njit(cache=True, nogil=True)
def extend(points, tree, n_nodes, clock, seed):
    """Extend the tree to the points ``XT[:, r]`` one at a time, in order.

    Node 0 must be the root; a parent inserted above the root becomes the new root (the caller
    renumbers nodes by birth, which puts it back at 0). Returns ``(n_nodes, status)``; on
    ``NEED_NODES`` or ``NEED_VERTICES`` the arrays were too small and are left half-updated:
    call again on a fresh copy with more room and the same seed, which reproduces the result.
    ``points`` is a :data:`~sklearn_qbsp.kernels._arrays.Points` (the new points), ``tree`` a
    :data:`~sklearn_qbsp.kernels._arrays.DenseTree` updated in place.
    """
    XT, pair_i, pair_j, y, w = points
    left, right, _, pair, cut, times, stats, hv, hn = tree
    np.random.seed(seed)
    n_pairs = pair_i.shape[0]
    v_max = hv.shape[2]
    gain = np.empty(n_pairs)
    mx = np.empty((n_pairs, v_max + 1))
    my = np.empty((n_pairs, v_max + 1))
    mn = np.empty(n_pairs, dtype=np.int64)
    root = 0
    for r in range(XT.shape[1]):
        k = root
        while True:
            total = 0.0
            for p in range(n_pairs):
                px = XT[pair_i[p], r]
                py = XT[pair_j[p], r]
                nv = hn[k, p]
                if _inside(hv[k, p, :, 0], hv[k, p, :, 1], nv, px, py):
                    gain[p] = 0.0
                    mn[p] = -1
                    continue
                mn[p] = _hull_with(hv[k, p, :, 0], hv[k, p, :, 1], nv, px, py, mx[p], my[p])
                if mn[p] > v_max:
                    return n_nodes, NEED_VERTICES
                gain[p] = max(perimeter(mx[p], my[p], np.arange(mn[p]), mn[p])
                              - perimeter(hv[k, p, :, 0], hv[k, p, :, 1], np.arange(nv), nv),
                              0.0)
                total += gain[p]
            limit = times[k, 1] if left[k] >= 0 else clock
            if total > 0.0:
                t_new = times[k, 0] - np.log(1.0 - np.random.random()) / total
                if t_new < limit:
                    if n_nodes + 2 > left.shape[0]:
                        return n_nodes, NEED_NODES
                    if _insert(points, tree, r, k, t_new, gain, total, NewHulls(mx, my, mn),
                               n_nodes):
                        if k == root:
                            root = n_nodes
                        n_nodes += 2
                        break
            for p in range(n_pairs):
                if mn[p] >= 0:
                    hv[k, p, :mn[p], 0] = mx[p, :mn[p]]
                    hv[k, p, :mn[p], 1] = my[p, :mn[p]]
                    hn[k, p] = mn[p]
            stats[k, 0] += w[r]
            stats[k, 1] += w[r] * y[r]
            stats[k, 2] += w[r] * y[r] * y[r]
            if left[k] < 0:
                break
            p = pair[k]
            if XT[pair_i[p], r] * cut[k, 0] + XT[pair_j[p], r] * cut[k, 1] <= cut[k, 2]:
                k = left[k]
            else:
                k = right[k]
    return n_nodes, OK


@njit(cache=True, nogil=True)
def _insert(points, tree, r, k, t_new, gain, total, new_hulls, n_nodes):
    """Insert a parent above ``k`` at ``t_new`` whose cut separates point ``r`` from ``k``'s
    block, with a new leaf for the point; returns False if no direction was found.
    ``new_hulls`` are node ``k``'s hulls with the point (a
    :data:`~sklearn_qbsp.kernels._arrays.NewHulls`)."""
    XT, pair_i, pair_j, y, w = points
    left, right, parent, pair, cut, times, stats, hv, hn = tree
    mx, my, mn = new_hulls
    target = np.random.random() * total
    p = gain.shape[0] - 1
    acc = 0.0
    for q in range(gain.shape[0]):
        acc += gain[q]
        if target < acc:
            p = q
            break
    px = XT[pair_i[p], r]
    py = XT[pair_j[p], r]
    nv_new = mn[p]
    verts = np.arange(nv_new)
    found = False
    ct = st = u = 0.0
    x_right = True
    for _ in range(_MAX_DIRECTION_TRIES):
        # Density w_new - w_old: propose from w_new (exact sampler), accept the excess.
        t = sample_direction(mx[p], my[p], verts, nv_new, np.random.random(),
                             np.random.random())
        ct = np.cos(t)
        st = np.sin(t)
        lo_new, hi_new = _range(mx[p], my[p], nv_new, ct, st)
        lo_old, hi_old = _range(hv[k, p, :, 0], hv[k, p, :, 1], hn[k, p], ct, st)
        excess = (hi_new - lo_new) - (hi_old - lo_old)
        if np.random.random() * (hi_new - lo_new) < excess:
            proj = px * ct + py * st
            x_right = proj > hi_old
            if x_right:
                u = hi_old + np.random.random() * (proj - hi_old)
            else:
                u = proj + np.random.random() * (lo_old - proj)
            found = True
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
    stats[new_leaf, 0] = w[r]
    stats[new_leaf, 1] = w[r] * y[r]
    stats[new_leaf, 2] = w[r] * y[r] * y[r]
    for c in range(3):
        stats[new_parent, c] = stats[k, c] + stats[new_leaf, c]
    for q in range(gain.shape[0]):
        hv[new_leaf, q, 0, 0] = XT[pair_i[q], r]
        hv[new_leaf, q, 0, 1] = XT[pair_j[q], r]
        hn[new_leaf, q] = 1
        if mn[q] >= 0:
            hv[new_parent, q, :mn[q], 0] = mx[q, :mn[q]]
            hv[new_parent, q, :mn[q], 1] = my[q, :mn[q]]
            hn[new_parent, q] = mn[q]
        else:
            hv[new_parent, q, :hn[k, q]] = hv[k, q, :hn[k, q]]
            hn[new_parent, q] = hn[k, q]
    return True
