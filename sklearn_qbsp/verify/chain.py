"""Bounded safety past the reach of one piecewise search: segments chained through hulls.

The pieces of :class:`~sklearn_qbsp.verify.paths.PiecewiseSearch` multiply with the horizon
(on CartPole's real step a minute's search reaches a few dozen steps: the verify suite's
tables). A chained search runs
the piecewise search for ``segment`` steps, then covers the states every piece can be in at
that step by ``parts`` convex *hulls* and starts a new piecewise search from each, so the
pieces start again from a few sets instead of multiplying on.

A hull is a template polytope: the box of its member pieces' certified reach boxes, cut by
``w @ x <= e_w`` for every direction ``w``, where ``e_w`` is the largest certified bound of
``w @ x_t`` over the members (:meth:`PiecewiseSearch.supports`, remainder box and outward
margin included). The directions are the normals of the largest facets of the convex hull
(Qhull, through :class:`scipy.spatial.ConvexHull`) of the members' vertex images, so each
hull's faces follow its own members; where Qhull gives fewer (a flat set), an octagon
template (every pair of coordinates) in coordinates whitened by the covariance of sampled
states fills them up. Directions only choose the faces, never a bound. The members of a hull
are a k-means cluster of the pieces' box centres: one hull of all pieces would join states
far apart.

Why a proof stays sound: every state the loop can be in at the end of a segment lies in some
piece's set, so in the hull of that piece's cluster; each later segment proves the bound for
every state of its start set for ``segment`` more steps (with the real dynamics' remainder
started again at zero, which is exact: the start set holds real states). By induction over the
segments, no initial state breaks the bound up to the horizon proved.

A hull that may break the bound is refined: the hulls of the two halves (k-means) of its
members are searched again from the segment's start, and split in turn where they fail. The
halves cover every member, so the induction above holds for them.

What it gives up: a hull holds states the loop never reaches, so a later segment can find a
start that breaks the bound without any initial state doing so. Where refinement cannot split
the hull further (one member, or members whose centres coincide), such a step is left
undecided, unless one of the sampled rollouts from the initial box breaks the bound there,
which is then a counterexample (replayed exactly, or in the environment).
"""

from __future__ import annotations

import time
import warnings
from fractions import Fraction

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.spatial import ConvexHull, QhullError

from .paths import _MAX_ROWS, PiecewiseSearch, Undecided
from .policy import policy_greedy_actions
from .real import _cartpole_steps

#: Sampled rollouts from the initial box: they whiten the filling template, and may refute.
N_SAMPLES = 20_000
#: Sampled starts that break the bound tried as counterexamples, at most, per step.
_CONFIRM = 8
#: Directions of a hull: half of a polytope's rows, so that the next segment's cuts fit.
N_DIRECTIONS = _MAX_ROWS // 2
#: Facets whose normals are closer than this cosine count as one direction.
_SAME_DIRECTION = 0.995


class HullUndecided(Undecided):
    """A hull started at step ``start`` may break the bound at step ``t``, its members
    cannot be split further, and no sampled rollout from the initial box breaks it."""

    def __init__(self, t: int, start: int):
        super().__init__(t)
        self.start = start


def whitened_template(X: np.ndarray, template: np.ndarray) -> np.ndarray:
    """Unit rows ``w`` such that ``w @ x`` is ``u @ z`` for every row ``u`` of ``template``,
    ``z`` the coordinates of ``x`` whitened by the covariance of the samples ``X``."""
    lam, U = np.linalg.eigh(np.cov(X.T))
    T = U * np.sqrt(np.maximum(lam, 1e-12 * max(lam.max(), 1e-300)))  # x - mean = T z
    W = np.linalg.solve(T.T, template.T).T
    return W / np.linalg.norm(W, axis=1, keepdims=True)


def facet_directions(points: np.ndarray, k: int) -> np.ndarray:
    """Unit outward normals of the ``k`` largest facets of the convex hull of ``points``
    (coplanar simplices summed, near-parallel normals kept once); fewer, or none, when the
    hull has fewer facets or the points are flat."""
    d = points.shape[1]
    try:
        hull = ConvexHull(points)
    except (QhullError, ValueError):
        return np.empty((0, d))
    normals = hull.equations[:, :d]
    simplices = points[hull.simplices]  # (m, d, d): each facet's vertices
    # d-volume of the edges and the unit normal: (d - 1)! times the facet's (d - 1)-volume.
    sizes = np.abs(np.linalg.det(np.concatenate(
        (simplices[:, 1:] - simplices[:, :1], normals[:, None]), axis=1)))
    planes, which = np.unique(np.round(hull.equations, 9), axis=0, return_inverse=True)
    area = np.bincount(which.ravel(), sizes, minlength=len(planes))
    chosen: list[np.ndarray] = []
    for i in np.argsort(-area):
        n = planes[i, :d] / np.linalg.norm(planes[i, :d])
        if all(n @ c < _SAME_DIRECTION for c in chosen):
            chosen.append(n)
            if len(chosen) == k:
                break
    return np.array(chosen).reshape(-1, d)


class ChainedSearch:
    """Piecewise searches chained every ``segment`` steps through ``parts`` hulls, a hull
    that fails split in two (see the module docstring).

    Parameters
    ----------
    policy, A, B, forces, lo, hi, angle_index, bound, remainder
        As for :class:`~sklearn_qbsp.verify.paths.PiecewiseSearch`.
    template : ndarray of shape (n_directions, n_features)
        Directions in whitened coordinates (an octagon:
        :func:`~sklearn_qbsp.verify.template_directions` of unit scale) that fill up a
        hull's directions where its facets (:func:`facet_directions`) are fewer than
        :data:`N_DIRECTIONS`.
    segment : int
        Steps of each piecewise search.
    parts : int
        Hulls at the end of each segment, before any is refined.
    seed : int, default=0
        Seeds the sampled initial states (they whiten the template and may refute; they
        bound nothing).
    """

    def __init__(self, policy, A, B, forces, lo, hi, angle_index: int, bound: float,
                 remainder, template: np.ndarray, segment: int, parts: int, seed: int = 0):
        self._args = (policy, A, B, forces)
        self.angle, self.bound = angle_index, float(bound)
        self.remainder = remainder
        self.template = template[:N_DIRECTIONS]
        self.segment, self.parts = segment, parts
        self.first = PiecewiseSearch(policy, A, B, forces, lo, hi, angle_index, bound,
                                     remainder)
        self.searches = [self.first]
        self.groups: list[np.ndarray] = []  # each hull's members (past the first)
        self.t = 0
        self.start = 0  # the step the current searches started from
        self.initial = np.random.default_rng(seed).uniform(lo, hi, (N_SAMPLES, lo.shape[0]))
        self.states = self.initial.copy()
        self.stats = {"segments": 1, "hulls": 1, "splits": 0}
        self._finished: dict = {}  # the counters of the earlier segments' searches
        self._ended: str | None = None  # why step may not be called again

    @property
    def n_pieces(self) -> int:
        return sum(len(s.frontier) for s in self.searches)

    def search_stats(self) -> dict:
        """The counters of every piecewise search so far, summed, with the chain's own."""
        out = dict(self._finished)
        for s in self.searches:
            for key, value in s.search_stats().items():
                out[key] = out.get(key, 0) + value
        return {**out, **self.stats}

    def replay_exact(self, x0, horizon: int) -> int | None:
        """:meth:`PiecewiseSearch.replay_exact` of the initial box's search."""
        return self.first.replay_exact(x0, horizon)

    def _advance_samples(self) -> None:
        policy, A, B, forces = self._args
        if self.remainder is None:
            actions = policy_greedy_actions(policy, self.states)
            self.states = self.states @ A.T + np.outer(forces[actions], B)
        else:  # the env's own float update on the float32 observation, as in cartpole_falsify
            obs = self.states.astype(np.float32).astype(np.float64)
            self.states = _cartpole_steps(self.remainder.env, self.states,
                                          policy_greedy_actions(policy, obs))

    def _restart(self, deadline: float) -> None:
        """New searches from the hulls of the current pieces; raises TimeoutError past
        ``deadline`` (the bounds of thousands of pieces take a while)."""
        items, lo, hi = [], [], []
        for s in self.searches:
            box_lo, box_hi = s._reach_boxes(s.bounder.xmax)
            items += [(s, piece) for piece in s.frontier]
            lo.append(box_lo)
            hi.append(box_hi)
        self._finished = {key: value for key, value in self.search_stats().items()
                          if key not in self.stats}
        self.start = self.t
        self.stats["segments"] += 1
        self.searches, self.groups = [], []
        if not items:  # every start set certified empty: nothing is reached
            return
        # The members of this segment's hulls; their searches are no longer stepped, so each
        # piece stays at the restart step and a hull can be rebuilt from any subset later.
        self._items, self._lo, self._hi = items, np.vstack(lo), np.vstack(hi)
        centres = (self._lo + self._hi) / 2
        self._centres = centres / (centres.std(axis=0) + 1e-12)
        self._filler = whitened_template(self.states, self.template)
        for group in self._clusters(np.arange(len(items)), self.parts):
            if time.perf_counter() > deadline:
                raise TimeoutError
            self._add_hull(group)

    def _clusters(self, group: np.ndarray, k: int) -> list[np.ndarray]:
        """At most ``k`` nonempty k-means clusters (seeded) of the members ``group``, by
        their reach boxes' centres."""
        k = min(k, len(group))
        with warnings.catch_warnings():  # an empty cluster only means fewer hulls
            warnings.simplefilter("ignore")
            _, label = kmeans2(self._centres[group], k, seed=0, minit="++")
        return [group[label == c] for c in range(k) if np.any(label == c)]

    def _add_hull(self, group: np.ndarray) -> PiecewiseSearch | None:
        """Start a search from the hull of the members ``group`` (None when its start set is
        certified empty)."""
        members = [self._items[i] for i in group]
        # Where the members' affine parts take their polytopes' vertices (remainder boxes at
        # their centres): the shape whose faces the hull should follow.
        points = np.vstack([piece.poly.V @ s.M.T + piece.c + (piece.r_lo + piece.r_hi) / 2
                            for s, piece in members])
        directions = facet_directions(points, N_DIRECTIONS)
        directions = np.vstack((directions, self._filler[:N_DIRECTIONS - len(directions)]))
        bounds = np.max([s.supports(piece, directions) for s, piece in members], axis=0)
        rows = list(zip(directions, bounds, strict=True))
        policy, A, B, forces = self._args
        search = PiecewiseSearch(policy, A, B, forces, self._lo[group].min(axis=0),
                                 self._hi[group].max(axis=0), self.angle, self.bound,
                                 self.remainder, rows)
        self.stats["hulls"] += 1
        if not search.frontier:
            return None
        self.searches.append(search)
        self.groups.append(group)
        return search

    def _refine(self, group: np.ndarray, t: int, deadline: float) -> None:
        """Replace a hull that may break the bound at step ``t`` by the hulls of two halves
        of its members, each searched again from the segment's start up to ``t`` and split
        again where it fails; raises :class:`HullUndecided` when a failing hull's members
        cannot be split (one member, or centres that coincide), TimeoutError past
        ``deadline``."""
        failing = [group]  # a worklist, not recursion: lopsided splits can go deep
        while failing:
            halves = self._clusters(failing.pop(), 2)
            if len(halves) < 2:
                raise HullUndecided(t, self.start)
            self.stats["splits"] += 1
            for half in halves:
                if time.perf_counter() > deadline:
                    raise TimeoutError
                search = self._add_hull(half)
                while search is not None and self.start + search.t < t:
                    if self._failed(search, deadline):
                        self._discard(self.searches.pop())
                        self.groups.pop()
                        failing.append(half)
                        break

    def _discard(self, search: PiecewiseSearch) -> None:
        """Keep the counters of a search that is dropped (its hull failed)."""
        for key, value in search.search_stats().items():
            self._finished[key] = self._finished.get(key, 0) + value

    def _failed(self, search: PiecewiseSearch, deadline: float) -> bool:
        """Step a hull's search once: whether the step may break the bound."""
        try:
            return search.step(deadline) is not None
        except Undecided:
            return True

    def _sampled_violation(self, t: int):
        """A sampled initial state whose rollout breaks the bound at step ``t``, confirmed
        by the exact replay of the linear loop or by a rollout of the environment."""
        policy = self._args[0]
        for i in np.flatnonzero(np.abs(self.states[:, self.angle]) > self.bound)[:_CONFIRM]:
            x0 = self.initial[i]
            if self.remainder is None:
                if self.first.replay_exact(x0, t) is not None:
                    return [Fraction(v) for v in x0]
            elif np.any(np.abs(self.remainder.rollout(policy, x0, t)[1:, self.angle])
                        > self.bound):
                return x0
        return None

    def step(self, deadline: float):
        """Prove step ``t + 1``: None when proved; an initial state (exact Fractions in the
        first segment, floats of a sampled start later) whose rollout breaks the bound; or
        raises TimeoutError, :class:`~sklearn_qbsp.verify.paths.Undecided` (first segment)
        or :class:`HullUndecided`.

        Anything but None ends the search: later calls raise RuntimeError. A step that
        raised has left its hulls half rebuilt, and going on from them could prove steps
        vacuously; start a new search instead (with a later deadline, say).
        """
        if self._ended is not None:
            raise RuntimeError(f"this ChainedSearch ended at step {self.t + 1} "
                               f"with {self._ended}; start a new one")
        self._ended = "an exception"
        x0 = self._step(deadline)
        self._ended = None if x0 is None else "a counterexample"
        return x0

    def _step(self, deadline: float):
        if self.t and self.t % self.segment == 0:
            self._restart(deadline)
        self._advance_samples()
        t = self.t + 1
        if self.start:
            x0 = self._sampled_violation(t)
            if x0 is not None:
                return x0
        if not self.start:  # the first segment: the initial box's own search, exact
            x0 = self.first.step(deadline)
            if x0 is not None:
                return x0
        else:
            searches, groups = self.searches, self.groups
            self.searches, self.groups = [], []
            for search, group in zip(searches, groups, strict=True):
                if self._failed(search, deadline):
                    self._discard(search)
                    self._refine(group, t, deadline)
                else:
                    self.searches.append(search)
                    self.groups.append(group)
        self.t = t
        return None
