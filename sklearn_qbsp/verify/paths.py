"""Bounded safety by enumerating the affine pieces of the closed loop.

Under a tree policy the closed loop ``x_{t+1} = A x_t + B u(x_t)`` is piecewise affine: along
a fixed sequence of actions, ``x_t = M_t x_0 + c_t`` with ``M_t = A^t`` and ``c_t`` fixed by
the actions. :func:`piecewise_safety` walks the horizon level by level over *pieces*: convex
polytopes of initial states that share an action sequence. A piece at step ``t`` is cut by the
policy's tree cuts, each a linear inequality in ``x_0`` once ``x_t`` is substituted, into the
convex cells where the action is constant; a subtree whose reachable leaves all take the same
action is not split, so a piece splits only where the action really changes. With affine
leaves the scores are affine within a cell, so the cell is cut further by the hyperplanes
``score_a = score_b``: action ``a``'s part is where ``score_b <= score_a`` for every other
``b``, kept closed as the right side of a tree cut is (its exact sides, strict against lower
actions for the lowest-index tie rule, are recorded on the piece's path for the exact
fallback). At every step each piece's ``theta_t`` is bounded over the piece.

Every piece is kept both as inequalities and as its vertices (incremental double
description in the initial-state space, usually four dimensions). The vertices answer every
question cheaply (which side of a cut is empty, how large ``theta_t`` gets) but only to
*screen*: a branch is dropped, and a piece declared safe, only on a certificate, a
nonnegative combination of the piece's inequalities (read off the optimal vertex) that bounds
the linear form over the piece, evaluated with an outward margin. Soundness therefore does
not rest on the vertices being right; a wrong vertex set can only cost precision, and a
failed certificate keeps the branch.

What is exact and what is a margin
----------------------------------
The policy's floats, the dynamics read by :func:`~sklearn_qbsp.verify.encode.rational` and
the bound define the exact system, as for the SMT encoding. Rows and bounds are computed in
float64 and every one is moved outwards by ``_MARGIN = 1e-9`` times the sum of the
magnitudes of its terms (``|w| |A|^t |x_0|``, ``|w| |c_t|``, ...). A float product of ``t``
4x4 steps is within ``(d + 1) t 2^-53`` of its exact value relative to those magnitudes, so
the margin dominates the rounding error by more than 10^4 up to horizons of 10^3 (and
remains sound up to about 10^5): every polytope kept contains the exact set of initial
states it stands for, and every certified bound holds exactly. A counterexample is confirmed
by an exact rational replay of the closed loop (the policy routed exactly, as the SMT encoding
routes it) and replayed in floats; a candidate that no exact replay confirms is decided by Z3
on the piece's exact constraints (a pure conjunction).
"""

from __future__ import annotations

import itertools
import time
from fractions import Fraction

import numpy as np
import z3

from .encode import PolicyEncoder, linear, rational, z3_value
from .real import OBS_ROUNDING

#: Relative outward margin of every float row and bound (see the module docstring).
_MARGIN = 1e-9
#: Relative tolerance of the vertex screen (on which side of a cut a vertex lies).
_TOL = 1e-12
#: Incidence sets are 64-bit masks: a polytope keeps at most this many inequalities.
_MAX_ROWS = 64


class _Poly:
    """A bounded polytope ``G x <= h``, its vertices ``V`` and, per vertex, the bit mask of
    the rows tight at it."""

    __slots__ = ("G", "V", "h", "inc")

    def __init__(self, G, h, V, inc):
        self.G, self.h, self.V, self.inc = G, h, V, inc


def _box_poly(lo: np.ndarray, hi: np.ndarray) -> _Poly:
    d = lo.shape[0]
    G = np.vstack((np.eye(d), -np.eye(d)))
    h = np.concatenate((hi, -lo))
    corners = np.array(list(itertools.product((0, 1), repeat=d)), dtype=bool)
    V = np.where(corners, hi, lo)
    bits = np.where(corners, np.arange(d), d + np.arange(d)).astype(np.uint64)
    inc = np.bitwise_or.reduce(np.uint64(1) << bits, axis=1)
    return _Poly(G, h, V, inc)


class _Bounder:
    """Certified bounds of linear forms over polytopes contained in the box ``[lo, hi]``."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray):
        self.lo, self.hi = lo, hi
        self.xmax = np.maximum(np.abs(lo), np.abs(hi))
        self.failed = 0

    def upper(self, P: _Poly, q: np.ndarray, vertex: int) -> float:
        """A certified upper bound of ``q @ x`` over ``G x <= h`` within the box, from the
        rows tight at ``vertex`` (the screen's maximiser): ``q = G_S^T y + r`` with
        ``y >= 0``, so ``q @ x <= y @ h_S + max_box r @ x``, minus nothing and plus the
        rounding margin."""
        return float(self.upper_many(P, q[:, None], np.array([vertex]))[0])

    def upper_many(self, P: _Poly, Q: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """:meth:`upper` of every column of ``Q`` (shape (d, k)), column ``j`` from the rows
        tight at ``vertices[j]``: one solve per distinct vertex. Any ``y >= 0`` gives a sound
        bound, so how the solve rounds costs precision only."""
        out = np.empty(Q.shape[1])
        for vertex in np.unique(vertices):
            cols = np.flatnonzero(vertices == vertex)
            rows = _bits(int(P.inc[vertex]))
            GS, hS, Qc = P.G[rows], P.h[rows], Q[:, cols]
            Y = np.zeros((len(rows), len(cols)))
            if len(rows) == Q.shape[0]:
                try:
                    Y = np.linalg.solve(GS.T, Qc)
                except np.linalg.LinAlgError:
                    Y = np.linalg.lstsq(GS.T, Qc, rcond=None)[0]
            elif rows:
                Y = np.linalg.lstsq(GS.T, Qc, rcond=None)[0]
            Y = np.maximum(Y, 0.0)
            R = Qc - GS.T @ Y
            value = hS @ Y + np.maximum(R * self.lo[:, None], R * self.hi[:, None]).sum(axis=0)
            mag = (np.abs(hS) @ Y + self.xmax @ np.abs(R)
                   + self.xmax @ (np.abs(GS).T @ Y + np.abs(Qc)))
            out[cols] = value + _MARGIN * (mag + 1e-300)
        return out


def _bits(mask: int) -> list[int]:
    out = []
    while mask:
        low = mask & -mask
        out.append(low.bit_length() - 1)
        mask ^= low
    return out


def _cut(P: _Poly, g: np.ndarray, e: float, bounder: _Bounder, stats: dict) -> _Poly | None:
    """``P`` intersected with ``g @ x <= e``: None when certified empty, otherwise a polytope
    that contains the intersection (``P`` itself when the screen finds the half-space
    redundant or cannot certify that it is empty)."""
    s = P.V @ g - e
    tol = _TOL * (np.abs(P.V) @ np.abs(g) + abs(e))
    keep = s <= tol
    if keep.all():
        return P
    if not keep.any():
        if -bounder.upper(P, -g, int(np.argmin(s))) > e:
            return None
        bounder.failed += 1
        return P
    inside = np.flatnonzero(s < -tol)
    outside = np.flatnonzero(~keep)
    m = P.G.shape[0]
    if m >= _MAX_ROWS:
        stats["saturated"] += 1
        return P
    d = P.V.shape[1]
    common = P.inc[inside][:, None] & P.inc[outside][None, :]
    ii, jj = np.nonzero(np.bitwise_count(common) >= d - 1)
    new_V = np.empty((0, d))
    new_inc = np.empty(0, dtype=np.uint64)
    if ii.size:
        shared = common[ii, jj]
        holders = ((P.inc[None, :] & shared[:, None]) == shared[:, None]).sum(axis=1)
        adjacent = holders == 2
        i, j = inside[ii[adjacent]], outside[jj[adjacent]]
        lam = (s[i] / (s[i] - s[j]))[:, None]
        new_V = P.V[i] + lam * (P.V[j] - P.V[i])
        new_inc = shared[adjacent] | np.uint64(1 << m)
    on = keep & (s >= -tol)
    old_inc = P.inc[keep] | np.where(on[keep], np.uint64(1 << m), np.uint64(0))
    V = np.vstack((P.V[keep], new_V))
    inc = np.concatenate((old_inc, new_inc))
    G = np.vstack((P.G, g))
    h = np.append(P.h, e)
    used = int(np.bitwise_or.reduce(inc))
    if used != (1 << (m + 1)) - 1:  # drop the rows no vertex lies on: they are redundant
        rows = _bits(used)
        remapped = np.zeros_like(inc)
        for new, old in enumerate(rows):
            remapped |= ((inc >> np.uint64(old)) & np.uint64(1)) << np.uint64(new)
        G, h, inc = G[rows], h[rows], remapped
    return _Poly(G, h, V, inc)


class _Piece:
    """Initial states that share an action sequence: the polytope, ``c_t`` of
    ``x_t = M_t x_0 + c_t + r`` with the magnitude of its terms, the box ``[r_lo, r_hi]`` of
    the remainder ``r`` (zero for linear dynamics), and the actions and cuts taken (as linked
    tuples, for the exact fallback: ``(t, i, k, side)``, tree ``i`` went to the ``side`` (0
    left) of node ``k`` at step ``t``, or ``(t, -1, leaves, a)``, action ``a`` won the affine
    scores of the cell ``leaves``)."""

    __slots__ = ("actions", "c", "cmag", "path", "poly", "r_hi", "r_lo")

    def __init__(self, poly, c, cmag, actions, path, r_lo, r_hi):
        self.poly, self.c, self.cmag, self.actions, self.path = poly, c, cmag, actions, path
        self.r_lo, self.r_hi = r_lo, r_hi


class Undecided(Exception):
    """A piece may break the bound at step ``t`` on the enclosure of the real dynamics, and
    no rollout of the environment from it does."""

    def __init__(self, t: int):
        super().__init__(t)
        self.t = t


def _unlink(chain) -> list:
    out = []
    while chain is not None:
        chain, item = chain
        out.append(item)
    return out[::-1]


class PiecewiseSearch:
    """The level-by-level search of :func:`piecewise_safety` (see the module docstring).

    Parameters
    ----------
    policy : TreePolicy
    A, B, forces : ndarray
        The closed loop, as :func:`~sklearn_qbsp.verify.bounded_safety` reads it.
    lo, hi : ndarray
        The initial box.
    angle_index : int
    bound : float
    remainder : CartPoleRemainder or None, default=None
        The real dynamics' remainder; None for the linear loop itself.
    start_rows : sequence of (ndarray, float), default=()
        Further inequalities ``g @ x <= e`` of the initial set, which is then the box cut by
        them (each cut certified as in the search, so the set kept contains the exact one).
    """

    def __init__(self, policy, A, B, forces, lo, hi, angle_index: int, bound: float,
                 remainder=None, start_rows=()):
        self.policy, self.A, self.B, self.forces = policy, A, B, forces
        self.remainder = remainder
        self.encoder = PolicyEncoder(policy)
        self.angle, self.bound = angle_index, float(bound)
        self.bound_exact = rational(bound)
        d = policy.n_features
        # The exact box is rational(lo), rational(hi); one ulp outwards contains it.
        self.lo = np.nextafter(lo, -np.inf)
        self.hi = np.nextafter(hi, np.inf)
        self.box_exact = [(rational(a), rational(b)) for a, b in zip(lo, hi, strict=True)]
        self.bounder = _Bounder(self.lo, self.hi)
        self.absA = np.abs(A)
        self.M = np.eye(d)
        self.Mmag = np.eye(d)
        self.t = 0
        self.stats = {"saturated": 0, "fallback": 0, "candidates": 0}
        start = _box_poly(self.lo, self.hi)
        for g, e in start_rows:
            start = _cut(start, g, e, self.bounder, self.stats)
            if start is None:
                break
        # A start set certified empty has nothing to prove: an empty frontier.
        self.frontier = [] if start is None else [
            _Piece(start, np.zeros(d), np.zeros(d), None, None, np.zeros(d), np.zeros(d))]
        self._subtree: dict = {}
        self.affine = policy.affine
        self._score_rows: dict = {}
        self.A_exact = [[rational(a) for a in row] for row in A]
        self.B_exact = [rational(b) for b in B]
        self.forces_exact = [rational(f) for f in forces]

    # -- the policy's cells --------------------------------------------------------------
    def _subtree_actions(self, i: int, k: int, leaves: tuple) -> frozenset:
        """Actions of the leaves under node ``k`` of the last tree, the earlier trees' leaves
        fixed."""
        key = (i, k, leaves)
        if key not in self._subtree:
            tree = self.policy.trees[i]
            stack, acts = [k], set()
            while stack:
                n = stack.pop()
                if tree.left[n] < 0:
                    acts.add(self.encoder.action([*leaves, n]))
                else:
                    stack += [int(tree.left[n]), int(tree.left[n]) + 1]
            self._subtree[key] = frozenset(acts)
        return self._subtree[key]

    def _cells(self, piece: _Piece, rows, t: int, noise) -> list:
        """``(polytope, action, cuts)`` covering the piece, one per reachable cell (and per
        action of a cell with affine scores); ``noise`` as in :meth:`_rows`."""
        trees = self.policy.trees
        n_trees = len(trees)

        def descend(i, k, Q, leaves, cuts):
            if i == n_trees:
                if self.affine:
                    return self._argmax_cells(Q, leaves, cuts, piece, noise, t)
                return [(Q, self.encoder.action(list(leaves)), cuts)]
            tree = trees[i]
            if tree.left[k] < 0:
                return descend(i + 1, 0, Q, (*leaves, k), cuts)
            if i == n_trees - 1 and not self.affine:
                acts = self._subtree_actions(i, k, leaves)
                if len(acts) == 1:
                    return [(Q, next(iter(acts)), cuts)]
            g, e = rows[i][0][k], rows[i][1][k]
            found = []
            left = int(tree.left[k])
            Q_left = _cut(Q, g, e + rows[i][2][k], self.bounder, self.stats)
            if Q_left is not None:
                found += descend(i, left, Q_left, leaves, (cuts, (t, i, k, 0)))
            Q_right = _cut(Q, -g, -e + rows[i][3][k], self.bounder, self.stats)
            if Q_right is not None:
                found += descend(i, left + 1, Q_right, leaves, (cuts, (t, i, k, 1)))
            if len(found) > 1 and len({a for _, a, _ in found}) == 1:
                return [(Q, found[0][1], cuts)]  # one action over the node's whole cell
            return found

        return descend(0, 0, piece.poly, (), piece.path)

    def _argmax_cells(self, Q: _Poly, leaves: tuple, cuts, piece: _Piece, noise,
                      t: int) -> list:
        """``(polytope, action, cuts)`` of every action that may win over ``Q``, the trees
        in ``leaves`` and the scores affine there: action ``a``'s polytope is ``Q`` cut by
        ``score_b <= score_a`` for every ``b != a`` (closed; the exact, partly strict, sides
        are the path's ``(t, -1, leaves, a)`` entry)."""
        if leaves not in self._score_rows:
            S, s, S_mag, s_mag = self.policy.cell_scores(leaves)
            # Row a * n_actions + b: score_b - score_a <= 0, that is W x_t <= thr.
            W = (S[None, :, :] - S[:, None, :]).reshape(-1, S.shape[1])
            W_mag = (S_mag[None, :, :] + S_mag[:, None, :]).reshape(W.shape)
            thr = (s[:, None] - s[None, :]).ravel()
            thr_mag = (s_mag[:, None] + s_mag[None, :]).ravel()
            self._score_rows[leaves] = (W, W_mag, thr, thr_mag, W @ self.M,
                                        W_mag @ self.Mmag @ self.bounder.xmax)
        G, e, slack, _ = self._rows(*self._score_rows[leaves], piece, noise)
        n_actions = self.policy.n_actions
        found = []
        for a in range(n_actions):
            R = Q
            for b in range(n_actions):
                j = a * n_actions + b
                if b != a and R is not None:
                    R = _cut(R, G[j], e[j] + slack[j], self.bounder, self.stats)
            if R is not None:
                found.append((R, a, (cuts, (t, -1, leaves, a))))
        if len(found) == 1:  # the others are certified empty: one action over all of Q
            return [(Q, found[0][1], cuts)]
        return found

    @staticmethod
    def _rows(W, W_mag, thr, thr_mag, G, G_mag, piece: _Piece, noise):
        """``W @ x_t <= thr`` and ``W @ x_t > thr`` as rows in ``x_0`` over the piece.

        Returns ``(G, e, slack_le, slack_gt)``: every state of the piece on the first side
        has ``G x_0 <= e + slack_le``, on the second ``-G x_0 <= -e + slack_gt``. ``G = W M_t``
        and ``G_mag`` bound the magnitudes of ``W M_t x_0``, ``W_mag`` and ``thr_mag`` those
        of ``W`` and ``thr`` (above ``|W|`` where ``W`` is a difference). ``noise`` is None for
        linear dynamics, else ``(rc, rr, obs)``: the centre and radius of the remainder box
        and the observation's rounding, over which both sides are widened.
        """
        e = thr - W @ piece.c
        slack = _MARGIN * (G_mag + W_mag @ piece.cmag + thr_mag)
        if noise is None:
            return G, e, slack, slack
        rc, rr, obs = noise
        # w @ (r + eta) over the remainder box and the observation's rounding
        wr, spread = W @ rc, W_mag @ (rr + obs)
        slack = slack + _MARGIN * (W_mag @ np.abs(rc))
        return G, e, slack - wr + spread, slack + wr + spread

    # -- one step ------------------------------------------------------------------------
    def _reach_boxes(self, xmax: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Certified boxes of ``x_t`` over every piece of the frontier, shape (n, d): the
        piece's bound of every ``+-M_t[i] @ x_0``, plus ``c_t`` and the remainder box."""
        d = self.M.shape[0]
        lo = np.empty((len(self.frontier), d))
        hi = np.empty_like(lo)
        rowmag = self.Mmag @ xmax
        Q = np.hstack((self.M.T, -self.M.T))  # column i bounds x_t[i], column d + i -x_t[i]
        for n, piece in enumerate(self.frontier):
            P = piece.poly
            values = P.V @ self.M.T
            vertices = np.concatenate((np.argmax(values, axis=0), np.argmin(values, axis=0)))
            bounds = self.bounder.upper_many(P, Q, vertices)
            slack = _MARGIN * (rowmag + piece.cmag)
            hi[n] = bounds[:d] + piece.c + piece.r_hi + slack
            lo[n] = -bounds[d:] + piece.c + piece.r_lo - slack
        if self.t > 0:  # step t is proved: every real state has |theta_t| <= bound
            lo[:, self.angle] = np.maximum(lo[:, self.angle], -self.bound)
            hi[:, self.angle] = np.minimum(hi[:, self.angle], self.bound)
        return lo, hi

    @property
    def n_pieces(self) -> int:
        return len(self.frontier)

    def search_stats(self) -> dict:
        """The search's counters, with the bounder's uncertified cuts."""
        return dict(self.stats, uncertified_cuts=self.bounder.failed)

    def supports(self, piece: _Piece, W: np.ndarray) -> np.ndarray:
        """Certified upper bounds of ``w @ x_t`` for every row ``w`` of ``W`` over the states
        of ``piece`` at the current step ``t``: ``x_t = M_t x_0 + c_t + r`` with ``x_0`` in
        the piece and ``r`` in its remainder box."""
        Q = self.M.T @ W.T
        P = piece.poly
        absW = np.abs(W)
        value = (self.bounder.upper_many(P, Q, np.argmax(P.V @ Q, axis=0)) + W @ piece.c
                 + np.maximum(W * piece.r_lo, W * piece.r_hi).sum(axis=1))
        mag = (absW @ (self.Mmag @ self.bounder.xmax) + absW @ piece.cmag
               + absW @ np.maximum(np.abs(piece.r_lo), np.abs(piece.r_hi)))
        return value + _MARGIN * mag

    def step(self, deadline: float):
        """Extend every piece by one step and bound ``theta`` there. Returns None when the
        step is proved, a counterexample initial state (exact Fractions) otherwise, or
        raises TimeoutError; with real dynamics, raises :class:`Undecided` when a piece may
        break the bound but no replay in the environment confirms it."""
        A, B = self.A, self.B
        xmax = self.bounder.xmax
        t = self.t
        real = self.remainder is not None
        # The cuts of every tree at step t as rows in x_0: (w M_t) x_0 <= thr - w c_t - w r.
        base = []
        for tree in self.policy.trees:
            Gt = tree.coef @ self.M
            Gmag = np.abs(tree.coef) @ self.Mmag @ xmax
            base.append((Gt, Gmag, np.abs(tree.coef), np.abs(tree.threshold)))
        if real:
            box_lo, box_hi = self._reach_boxes(xmax)
            obs = OBS_ROUNDING * np.maximum(np.abs(box_lo), np.abs(box_hi))
            # delta[a, n]: the remainder of one real step from piece n's box under action a
            delta = [self.remainder.bounds(box_lo, box_hi, np.full(len(self.frontier), f))
                     for f in self.forces]
        M_next = A @ self.M
        Mmag_next = self.absA @ self.Mmag
        q = M_next[self.angle]
        qmag = Mmag_next[self.angle] @ xmax
        new_frontier = []
        self._score_rows.clear()  # their rows in x_0 hold for M_t only
        for n, piece in enumerate(self.frontier):
            if n % 64 == 0 and time.perf_counter() > deadline:
                raise TimeoutError
            rc = (piece.r_lo + piece.r_hi) / 2
            rr = (piece.r_hi - piece.r_lo) / 2
            noise = (rc, rr, obs[n]) if real else None
            rows = [self._rows(tree.coef, absw, tree.threshold, thr_mag, Gt, Gmag, piece, noise)
                    for tree, (Gt, Gmag, absw, thr_mag) in zip(self.policy.trees, base,
                                                              strict=True)]
            for Q, action, cuts in self._cells(piece, rows, t, noise):
                f = self.forces[action]
                c = A @ piece.c + B * f
                cmag = self.absA @ piece.cmag + np.abs(B) * abs(f)
                if real:
                    d_lo, d_hi = delta[action][0][n], delta[action][1][n]
                    center = A @ rc + (d_lo + d_hi) / 2
                    radius = self.absA @ rr + (d_hi - d_lo) / 2
                    radius = radius + _MARGIN * (self.absA @ np.abs(rc) + np.abs(d_lo)
                                                 + np.abs(d_hi) + self.absA @ rr)
                    r_lo, r_hi = center - radius, center + radius
                else:
                    r_lo = r_hi = piece.r_lo
                child = _Piece(Q, c, cmag, (piece.actions, action), cuts, r_lo, r_hi)
                slack = _MARGIN * (qmag + cmag[self.angle] + self.bound)
                spread = np.abs(q) @ xmax
                for sign, r in ((1.0, r_hi[self.angle]), (-1.0, r_lo[self.angle])):
                    offset = c[self.angle] + r
                    values = Q.V @ q + offset
                    vertex = int(np.argmax(values) if sign > 0 else np.argmin(values))
                    if spread + sign * offset + slack <= self.bound:
                        continue  # the whole initial box is safe at this step
                    if sign * values[vertex] > self.bound + slack:
                        x0 = (self._confirm_real(child, sign * q, sign * offset, t + 1) if real
                              else self._confirm(child, sign, sign * q, sign * offset, t + 1))
                    elif (self.bounder.upper(Q, sign * q, vertex) + sign * offset + slack
                          <= self.bound):
                        continue
                    elif real:
                        x0 = self._confirm_real(child, sign * q, sign * offset, t + 1)
                    else:  # too close to the bound for the float certificate
                        x0 = self._z3_piece(child, sign, t + 1)
                    if x0 is not None:
                        return x0
                new_frontier.append(child)
        self.frontier = new_frontier
        self.M, self.Mmag = M_next, Mmag_next
        self.t = t + 1
        return None

    def _confirm_real(self, piece: _Piece, q: np.ndarray, offset: float, t: int):
        """An initial state of the piece whose rollout in the real environment breaks the
        bound within ``t`` steps; raises :class:`Undecided` when no candidate does (the
        enclosure may be too loose there, so neither a proof nor a counterexample)."""
        self.stats["candidates"] += 1
        Q = piece.poly
        candidates = list(self._candidates(piece, q, offset))
        candidates += [*Q.V, Q.V.mean(axis=0)]
        for x0 in candidates:
            x0 = np.clip(x0, self.lo, self.hi)
            if not self._in_box(x0):
                continue
            states = self.remainder.rollout(self.policy, x0, t)
            if np.any(np.abs(states[1:, self.angle]) > self.bound):
                return [Fraction(v) for v in x0]
        raise Undecided(t)

    # -- exact confirmation --------------------------------------------------------------
    def replay_exact(self, x0, horizon: int) -> int | None:
        """First step ``1..horizon`` at which the exact closed loop from the rational ``x0``
        breaks the bound, or None."""
        x = [Fraction(v) for v in x0]
        d = len(x)
        for step in range(1, horizon + 1):
            a = self.encoder.act(x)
            u = self.forces_exact[a]
            x = [sum((self.A_exact[i][j] * x[j] for j in range(d)), Fraction(0))
                 + self.B_exact[i] * u for i in range(d)]
            if abs(x[self.angle]) > self.bound_exact:
                return step
        return None

    def _in_box(self, x0) -> bool:
        return all(a <= Fraction(v) <= b for v, (a, b) in zip(x0, self.box_exact, strict=True))

    def _confirm(self, piece: _Piece, sign: float, q: np.ndarray, offset: float, t: int):
        """An initial state of the piece with ``q @ x_0 + offset > bound`` (``+-theta_t``),
        found in floating point and confirmed by exact replay, else by Z3; None when there is
        none."""
        self.stats["candidates"] += 1
        for x0 in self._candidates(piece, q, offset):
            if self._in_box(x0) and self.replay_exact(x0, t) is not None:
                return [Fraction(v) for v in x0]
        return self._z3_piece(piece, sign, t)

    def _candidates(self, piece: _Piece, q: np.ndarray, offset: float):
        from scipy.optimize import linprog

        Q = piece.poly
        values = Q.V @ q + offset
        over = Q.V[values > self.bound]
        # A Chebyshev centre of the part of the piece beyond the bound.
        G = np.vstack((Q.G, -q))
        h = np.append(Q.h, offset - self.bound)
        norms = np.linalg.norm(G, axis=1)
        d = Q.V.shape[1]
        res = linprog(np.append(np.zeros(d), -1.0), A_ub=np.column_stack((G, norms)), b_ub=h,
                      bounds=[(a, b) for a, b in zip(self.lo, self.hi, strict=True)]
                      + [(0, None)], method="highs")
        if res.status == 0 and res.x[-1] > 0:
            yield res.x[:d]
        if over.shape[0]:
            yield over.mean(axis=0)
            yield from over[np.argsort(-values[values > self.bound])][:3]

    def _z3_piece(self, piece: _Piece, sign: float, t: int):
        """Z3 on the piece's exact constraints and the violation at step ``t``: an exact
        initial state, or None."""
        self.stats["fallback"] += 1
        d = self.policy.n_features
        x = [z3.Real(f"p{i}") for i in range(d)]
        solver = z3.SolverFor("QF_LRA")
        for xi, (a, b) in zip(x, self.box_exact, strict=True):
            solver.add(z3_value(a) <= xi, xi <= z3_value(b))
        actions = _unlink(piece.actions)
        cuts = _unlink(piece.path)
        # cuts are recorded per step in order; rebuild the states step by step
        states = [x]
        for a in actions:
            prev = states[-1]
            states.append([z3.simplify(linear([(j, self.A_exact[i][j]) for j in range(d)
                                               if self.A_exact[i][j] != 0], prev)
                                       + z3_value(self.B_exact[i] * self.forces_exact[a]))
                           for i in range(d)])
        for step, i, k, side in cuts:
            if i < 0:  # action ``side`` wins with the trees in the leaves ``k``
                solver.add(*self.encoder.wins(self.encoder.score_terms(k, states[step]), side))
                continue
            lhs = linear(self.encoder._terms[i][k], states[step])
            thr = z3_value(self.encoder._threshold[i][k])
            solver.add(lhs <= thr if side == 0 else lhs > thr)
        theta = states[t][self.angle]
        b = z3_value(self.bound_exact)
        solver.add(theta > b if sign > 0 else theta < -b)
        if solver.check() == z3.sat:
            model = solver.model()
            return [model.eval(v, model_completion=True).as_fraction() for v in x]
        return None
