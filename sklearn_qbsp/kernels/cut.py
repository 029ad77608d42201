"""Oblique cuts: the exact direction sampler, stable partitions and routing.

A cut on feature pair ``(i, j)`` is the line ``x_i cos t + x_j sin t = u``; points on or below
it go left.
"""

import numpy as np
from numba import njit

from .hull import hull_of_points


@njit(cache=True, nogil=True)
def sample_direction(xs, ys, verts, nv, u_edge, u_psi):
    """Draw ``t`` in ``[0, pi)`` with density proportional to the hull's width ``w(t)``.

    By Cauchy's formula ``w(t) = 1/2 sum_e l_e |cos(t - b_e)|``, a mixture over edges: pick edge
    ``e`` with probability ``l_e / P`` (``u_edge``), then ``t = b_e + arcsin(2 u_psi - 1)``
    modulo ``pi``. ``u_edge`` and ``u_psi`` are uniforms on ``[0, 1)``.
    """
    total = 0.0
    for a in range(nv):
        b = verts[(a + 1) % nv]
        total += np.hypot(xs[b] - xs[verts[a]], ys[b] - ys[verts[a]])
    target = u_edge * total
    acc = 0.0
    chosen = nv - 1
    for a in range(nv):
        b = verts[(a + 1) % nv]
        acc += np.hypot(xs[b] - xs[verts[a]], ys[b] - ys[verts[a]])
        if target < acc:
            chosen = a
            break
    b = verts[(chosen + 1) % nv]
    edge_angle = np.arctan2(ys[b] - ys[verts[chosen]], xs[b] - xs[verts[chosen]])
    t = (edge_angle + np.arcsin(2.0 * u_psi - 1.0)) % np.pi
    return t


@njit(cache=True, nogil=True)
def sample_directions(xs, ys, n_samples, seed):
    """``n_samples`` directions for the hull of the points ``(xs, ys)``; for tests and users."""
    np.random.seed(seed)
    verts = hull_of_points(xs, ys)
    out = np.empty(n_samples)
    for a in range(n_samples):
        out[a] = sample_direction(xs, ys, verts, verts.shape[0], np.random.random(),
                                  np.random.random())
    return out


@njit(cache=True, nogil=True)
def stable_partition(perm, start, end, go_left, buf):
    """Reorder ``perm[start:end]`` so points with ``go_left`` come first, keeping each side's
    order; returns the number that go left."""
    nl = 0
    nr = 0
    for pos in range(start, end):
        p = perm[pos]
        if go_left[p]:
            perm[start + nl] = p
            nl += 1
        else:
            buf[nr] = p
            nr += 1
    for a in range(nr):
        perm[start + nl + a] = buf[a]
    return nl


@njit(cache=True, nogil=True)
def projection_range(xs, ys, verts, nv, ct, st):
    """``(lo, hi)``: the range of ``x cos t + y sin t`` over the hull ``verts[:nv]``, the offsets
    ``u`` at which a cut of direction ``t`` meets it."""
    lo = np.inf
    hi = -np.inf
    for a in range(nv):
        v = xs[verts[a]] * ct + ys[verts[a]] * st
        lo = min(lo, v)
        hi = max(hi, v)
    return lo, hi


@njit(cache=True, nogil=True)
def draw_index(weights, total):
    """Index drawn in proportion to the non-negative ``weights``, which sum to ``total``."""
    target = np.random.random() * total
    acc = 0.0
    last = -1
    for a in range(weights.shape[0]):
        if weights[a] > 0.0:
            last = a
            acc += weights[a]
            if target < acc:
                return a
    return last


@njit(cache=True, nogil=True)
def partition_by_line(perm, start, end, xs, ys, ct, st, u, go_left, buf):
    """Split the points of ``perm[:, start:end]`` by the cut ``xs cos + ys sin <= u``: every
    row of ``perm`` is stably partitioned, the points that go left first. Returns the number
    that go left; when that is 0 or all of them (the line misses the points, or a cut lost to
    rounding) nothing is reordered."""
    n_left = 0
    for pos in range(start, end):
        pt = perm[0, pos]
        go_left[pt] = xs[pt] * ct + ys[pt] * st <= u
        n_left += go_left[pt]
    if n_left == 0 or n_left == end - start:
        return n_left
    for q in range(perm.shape[0]):
        stable_partition(perm[q], start, end, go_left, buf)
    return n_left


@njit(cache=True, nogil=True, inline="always")
def _step(X, r, k, nodes_int, nodes_float):
    """One step of row ``r`` from node ``k`` (a leaf stays where it is)."""
    left = nodes_int[k, 0]
    if left < 0:
        return k
    proj = X[r, nodes_int[k, 1]] * nodes_float[k, 0] + X[r, nodes_int[k, 2]] * nodes_float[k, 1]
    return left + (proj > nodes_float[k, 2])


@njit(cache=True, nogil=True)
def route(X, nodes_int, nodes_float, out):
    """Write the leaf reached by every row of ``X`` to ``out`` (cuts in the units of ``X``).

    Node ``k`` is ``nodes_int[k] = (left, feature_i, feature_j)`` and ``nodes_float[k] =
    (coef_i, coef_j, threshold)``; its children are ``left`` and ``left + 1`` and a leaf has
    ``left < 0``. Rows go four at a time: the four independent paths keep the processor's
    loads in flight where one row's path is a chain of dependent loads.
    """
    n = X.shape[0]
    r = 0
    while r + 4 <= n:
        k0 = k1 = k2 = k3 = 0
        while max(nodes_int[k0, 0], nodes_int[k1, 0], nodes_int[k2, 0], nodes_int[k3, 0]) >= 0:
            k0 = _step(X, r, k0, nodes_int, nodes_float)
            k1 = _step(X, r + 1, k1, nodes_int, nodes_float)
            k2 = _step(X, r + 2, k2, nodes_int, nodes_float)
            k3 = _step(X, r + 3, k3, nodes_int, nodes_float)
        out[r] = k0
        out[r + 1] = k1
        out[r + 2] = k2
        out[r + 3] = k3
        r += 4
    for q in range(r, n):
        k = 0
        while nodes_int[k, 0] >= 0:
            k = _step(X, q, k, nodes_int, nodes_float)
        out[q] = k
