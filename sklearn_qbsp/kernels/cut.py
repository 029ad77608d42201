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
def route(X, left, right, feat_i, feat_j, coef_i, coef_j, threshold, out):
    """Write the leaf reached by every row of ``X`` to ``out`` (cuts in the units of ``X``)."""
    for r in range(X.shape[0]):
        node = 0
        while left[node] >= 0:
            if X[r, feat_i[node]] * coef_i[node] + X[r, feat_j[node]] * coef_j[node] \
                    <= threshold[node]:
                node = left[node]
            else:
                node = right[node]
        out[r] = node
