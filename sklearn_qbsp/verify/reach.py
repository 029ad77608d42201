"""Reach the goal of gymnasium's Mountain Car, proved on its real dynamics or refuted.

The property: from every initial state of gymnasium's reset range (position in
``[-0.6, -0.4]``, velocity 0) the policy's greedy actions make ``MountainCarEnv.step``
terminate (``position >= goal_position`` and ``velocity >= goal_velocity``) within ``N``
steps. The step is the env's own, constants read from the env object::

    velocity += (action - 1) * force - cos(3 position) * gravity
    velocity = clip(velocity, -max_speed, max_speed)
    position = clip(position + velocity, min_position, max_position)
    velocity = 0 if position == min_position and velocity < 0

The initial set is a segment, ``position = s_c + s_r u`` with ``u`` in ``[-1, 1]``. Every
*piece* is a sub-interval of it whose states are enclosed as affine forms in ``u`` plus a
remainder radius, ``p_t = p_0 + p_1 u + [-p_e, p_e]`` and the same for the velocity. A step
encloses ``cos(3 p)`` by its first-order Taylor expansion at the centre and the Lagrange bound
``9 / 2 (p - p_c)**2`` of the rest. The policy's cuts, tested on the float32 observation,
restrict ``u`` to an interval per branch, so a piece splits exactly where the action may
change, with an overlap of the remainder's width; with affine leaves the action's scores are
affine in the state within a cell, and each action keeps the part of ``u`` where its score may
be at least every other's, found the same way; clipping and the left wall split it the same
way, the clipped part enclosed by a box. The part of a piece that has certainly reached
the goal is dropped. "proved" needs every piece gone within ``N`` steps; a counterexample is
an initial position whose rollout in gymnasium (:func:`mountain_car_rollout`) does not
terminate within ``N`` steps. Every float bound is padded outwards by ``_PAD`` times the
magnitudes of its terms, far above the rounding of the env and of the bounds themselves.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from numbers import Integral

import numpy as np

from .encode import PolicyEncoder
from .policy import as_policy, policy_greedy_actions
from .real import OBS_ROUNDING

#: Relative outward pad of every float bound (see the module docstring).
_PAD = 1e-9
#: Initial positions of gymnasium's MountainCar reset.
RESET_RANGE = (-0.6, -0.4)


@dataclass
class ReachResult:
    """The outcome of :func:`mountain_car_reach`.

    Attributes
    ----------
    status : {"proved", "counterexample", "unknown"}
        ``"proved"``: every initial state reaches the goal within ``horizon`` steps;
        ``"counterexample"``: the rollout of ``initial_state`` in gymnasium does not;
        ``"unknown"``: neither was settled (time or piece limit, or an enclosure too loose).
    horizon : int
        The number of steps ``N``.
    time : float
        Wall-clock seconds.
    dynamics : str
        ``"mountaincar"``: gymnasium's real MountainCarEnv step.
    init_range : tuple of float
        The initial positions (velocity 0).
    reached_by : int or None
        When proved, the step by which every initial state has reached the goal.
    pieces : int
        Pieces processed (sub-intervals of initial states, one per action sequence).
    initial_state : ndarray of shape (2,) or None
        With a counterexample, the initial ``(position, velocity)``.
    trajectory : ndarray or None
        With a counterexample, its ``horizon + 1`` states in gymnasium.
    actions : ndarray or None
        The actions taken along ``trajectory``.
    reason : str
        Why the result is unknown.
    """

    status: str
    horizon: int
    time: float = 0.0
    dynamics: str = "mountaincar"
    init_range: tuple = RESET_RANGE
    reached_by: int | None = None
    pieces: int = 0
    initial_state: np.ndarray | None = None
    trajectory: np.ndarray | None = None
    actions: np.ndarray | None = None
    reason: str = ""
    live: list = field(default_factory=list, repr=False)


def _mountain_car_env(env):
    if env is None:
        from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

        env = MountainCarEnv()
    env = getattr(env, "unwrapped", env)
    for name in ("force", "gravity", "max_speed", "min_position", "max_position",
                 "goal_position", "goal_velocity"):
        if not hasattr(env, name):
            raise TypeError(f"env must be a gymnasium MountainCarEnv, got {type(env).__name__}")
    return env


def mountain_car_rollout(policy, position: float, horizon: int, env=None
                         ) -> tuple[np.ndarray, np.ndarray, int | None]:
    """Play gymnasium's Mountain Car from ``(position, 0)`` with the policy's greedy actions.

    Parameters
    ----------
    policy : TreePolicy or fitted model
        Acts through :func:`~sklearn_qbsp.verify.policy_greedy_actions` on the float32
        observation, as in gameplay.
    position : float
        Initial position; the velocity starts at 0, as after ``reset``.
    horizon : int
        Steps at most.
    env : gymnasium MountainCarEnv or None, default=None
        The environment; None makes a default ``MountainCarEnv()``.

    Returns
    -------
    states : ndarray of shape (n_steps + 1, 2)
        The env's float64 states, up to termination or ``horizon`` steps.
    actions : ndarray of shape (n_steps,)
    terminated_at : int or None
        The step at which the env terminated (the goal), None if not within ``horizon``.
    """
    env = _mountain_car_env(env)
    env.reset(seed=0)
    env.state = np.array([float(position), 0.0])
    states, actions = [np.array(env.state, dtype=np.float64)], []
    for t in range(1, horizon + 1):
        obs = np.asarray(env.state, dtype=np.float32).astype(np.float64)
        a = int(policy_greedy_actions(policy, obs[None])[0])
        actions.append(a)
        _, _, terminated, _, _ = env.step(a)
        states.append(np.array(env.state, dtype=np.float64))
        if terminated:
            return np.array(states), np.array(actions, dtype=np.int64), t
    return np.array(states), np.array(actions, dtype=np.int64), None


def _batch_rollout(policy, positions: np.ndarray, horizon: int, env) -> np.ndarray:
    """Whether each initial position terminates within ``horizon`` steps, by the env's
    formulas in lockstep (a screen: failures are confirmed with the env itself)."""
    p = positions.astype(np.float64).copy()
    v = np.zeros_like(p)
    done = np.zeros(p.shape[0], dtype=bool)
    for _ in range(horizon):
        live = ~done
        if not live.any():
            break
        obs = np.column_stack((p[live], v[live])).astype(np.float32).astype(np.float64)
        a = policy_greedy_actions(policy, obs)
        vl = v[live] + (a - 1) * env.force + np.cos(3 * p[live]) * (-env.gravity)
        vl = np.clip(vl, -env.max_speed, env.max_speed)
        pl = np.clip(p[live] + vl, env.min_position, env.max_position)
        vl = np.where((pl == env.min_position) & (vl < 0), 0.0, vl)
        p[live], v[live] = pl, vl
        done[live] = (pl >= env.goal_position) & (vl >= env.goal_velocity)
    return done


#: Remainder generators kept per piece; more are merged into a box (order reduction).
_MAX_GENERATORS = 4


class _Form:
    """``p_0 + p_1 u + sum_j g_j^p e_j`` and ``v_0 + v_1 u + sum_j g_j^v e_j`` over ``u`` and
    every ``e_j`` in ``[-1, 1]``, with ``s_c + s_r u`` the initial positions it stands for.

    The remainder is a zonotope, not a box: one step maps its generators by the step's
    linear part, which a box would wrap into a growing square at every step (the remainder
    of a box grew by about 8% a step on Mountain Car's valley; the zonotope's only as the
    dynamics stretch it)."""

    __slots__ = ("gens", "p0", "p1", "s_c", "s_r", "v0", "v1")

    def __init__(self, p0, p1, v0, v1, gens, s_c, s_r):
        self.p0, self.p1, self.v0, self.v1 = p0, p1, v0, v1
        self.gens, self.s_c, self.s_r = gens, s_c, s_r

    @property
    def pe(self) -> float:
        return sum(abs(gp) for gp, _ in self.gens)

    @property
    def ve(self) -> float:
        return sum(abs(gv) for _, gv in self.gens)

    def restrict(self, lo: float, hi: float) -> _Form:
        """The form over the part ``u`` in ``[lo, hi]``, re-parametrised to ``[-1, 1]``."""
        c, r = (lo + hi) / 2, (hi - lo) / 2
        pad_p = _PAD * (abs(self.p0) + abs(self.p1)) * 1e-3
        pad_v = _PAD * (abs(self.v0) + abs(self.v1)) * 1e-3
        return _Form(self.p0 + self.p1 * c, self.p1 * r, self.v0 + self.v1 * c, self.v1 * r,
                     (*self.gens, (pad_p, pad_v)), self.s_c + self.s_r * c, self.s_r * r
                     ).reduced()

    def reduced(self) -> _Form:
        """At most ``_MAX_GENERATORS`` generators: the smallest are boxed into two."""
        if len(self.gens) <= _MAX_GENERATORS:
            return self
        gens = sorted(self.gens, key=lambda g: abs(g[0]) + abs(g[1]))
        small = gens[:len(gens) - _MAX_GENERATORS + 2]
        bp = sum(abs(gp) for gp, _ in small) * (1 + 1e-12)
        bv = sum(abs(gv) for _, gv in small) * (1 + 1e-12)
        return _Form(self.p0, self.p1, self.v0, self.v1,
                     (*gens[len(small):], (bp, 0.0), (0.0, bv)), self.s_c, self.s_r)

    def p_range(self) -> tuple[float, float]:
        w = abs(self.p1) + self.pe
        return self.p0 - w, self.p0 + w

    def v_range(self) -> tuple[float, float]:
        w = abs(self.v1) + self.ve
        return self.v0 - w, self.v0 + w

    def s_range(self) -> tuple[float, float]:
        return self.s_c - abs(self.s_r), self.s_c + abs(self.s_r)


def _interval(alpha: float, beta: float, gamma: float, lo: float, hi: float, below: bool,
              level: float) -> tuple[float, float] | None:
    """The part of ``u`` in ``[lo, hi]`` where ``alpha + beta u + [-gamma, gamma]`` may lie
    at or below ``level`` (``below``) or above it; None when empty. Widened by a pad."""
    if below:
        rhs = level - alpha + gamma  # beta u <= rhs
        if beta == 0.0:
            return (lo, hi) if rhs >= 0 else None
        cut = rhs / beta
        pad = _PAD * (abs(cut) + 1.0)
        lo, hi = (lo, min(hi, cut + pad)) if beta > 0 else (max(lo, cut - pad), hi)
    else:
        rhs = level - alpha - gamma  # beta u > rhs
        if beta == 0.0:
            return (lo, hi) if rhs < 0 else None
        cut = rhs / beta
        pad = _PAD * (abs(cut) + 1.0)
        lo, hi = (max(lo, cut - pad), hi) if beta > 0 else (lo, min(hi, cut + pad))
    return (lo, hi) if lo <= hi else None


class _Search:
    """The piece search of :func:`mountain_car_reach`."""

    def __init__(self, policy, env):
        self.policy = as_policy(policy)
        self.encoder = PolicyEncoder(self.policy)
        self.env = env
        self.trees = [(t.left.tolist(), t.coef.tolist(), t.threshold.tolist())
                      for t in self.policy.trees]
        self._actions: dict[tuple, int] = {}
        self._scores: dict[tuple, tuple] = {}
        self.affine = self.policy.affine

    # -- the policy --------------------------------------------------------------------
    def cells(self, f: _Form) -> list[tuple[int, float, float]]:
        """``(action, lo, hi)``: the actions the policy may take over the piece, each with
        the parts of ``u`` where it may be taken, overlapping parts merged (a cut is tested
        on the float32 observation). Parts of one action are kept apart when disjoint: a
        hull would add the states between them under the wrong action, whose futures would
        only multiply the pieces."""
        pmag = abs(f.p0) + abs(f.p1) + f.pe
        vmag = abs(f.v0) + abs(f.v1) + f.ve
        ep, ev = OBS_ROUNDING * pmag, OBS_ROUNDING * vmag
        gens = f.gens
        found: dict[int, list[tuple[float, float]]] = {}

        def form(w0, w1, m0, m1, thr_mag):
            """``alpha + beta u + [-gamma, gamma]`` encloses ``w0 p + w1 v`` on the piece's
            observations; ``m0, m1, thr_mag`` bound the magnitudes of the terms."""
            alpha = w0 * f.p0 + w1 * f.v0
            beta = w0 * f.p1 + w1 * f.v1
            gamma = (sum(abs(w0 * gp + w1 * gv) for gp, gv in gens) + m0 * ep + m1 * ev
                     + _PAD * (m0 * pmag + m1 * vmag + thr_mag))
            return alpha, beta, gamma

        def argmax(lo, hi, leaves):
            """Where each action may win the cell's affine scores: ``score_a > score_b``
            may hold for every lower ``b`` and ``score_a >= score_b`` for every higher one
            (the strict side kept as a cut's right side is)."""
            if leaves not in self._scores:
                self._scores[leaves] = self.policy.cell_scores(leaves)
            S, s, S_mag, s_mag = self._scores[leaves]
            for a in range(S.shape[0]):
                part = (lo, hi)
                for b in range(S.shape[0]):
                    if b != a and part is not None:
                        # (S_a - S_b) x > s_b - s_a for b < a; (S_b - S_a) x <= s_a - s_b
                        sign = 1.0 if b < a else -1.0
                        w, m = sign * (S[a] - S[b]), S_mag[a] + S_mag[b]
                        enclosure = form(w[0], w[1], m[0], m[1], s_mag[a] + s_mag[b])
                        part = _interval(*enclosure, *part, b > a, sign * (s[b] - s[a]))
                if part is not None:
                    found.setdefault(a, []).append(part)

        def descend(i, k, lo, hi, leaves):
            if i == len(self.trees):
                if self.affine:
                    argmax(lo, hi, leaves)
                    return
                if leaves not in self._actions:
                    self._actions[leaves] = self.encoder.action(list(leaves))
                found.setdefault(self._actions[leaves], []).append((lo, hi))
                return
            left, coef, thr = self.trees[i]
            if left[k] < 0:
                descend(i + 1, 0, lo, hi, (*leaves, k))
                return
            w0, w1 = coef[k]
            alpha, beta, gamma = form(w0, w1, abs(w0), abs(w1), abs(thr[k]))
            part = _interval(alpha, beta, gamma, lo, hi, True, thr[k])
            if part is not None:
                descend(i, left[k], *part, leaves)
            part = _interval(alpha, beta, gamma, lo, hi, False, thr[k])
            if part is not None:
                descend(i, left[k] + 1, *part, leaves)

        descend(0, 0, -1.0, 1.0, ())
        cells = []
        for action, parts in found.items():
            parts.sort()
            lo, hi = parts[0]
            for a, b in parts[1:]:
                if a <= hi:
                    hi = max(hi, b)
                else:
                    cells.append((action, lo, hi))
                    lo, hi = a, b
            cells.append((action, lo, hi))
        return cells

    # -- one step ----------------------------------------------------------------------
    def step(self, f: _Form, action: int) -> list[_Form]:
        """Enclosures of the next states of the piece under ``action`` (clipping and the
        wall split it), before the goal test."""
        env = self.env
        g, vmax = float(env.gravity), float(env.max_speed)
        pmin = float(env.min_position)
        # cos(3p) = cos(3c) - 3 sin(3c) (p - c) + R with |R| <= 9/2 (p - c)^2
        c = f.p0
        dev = abs(f.p1) + f.pe
        cos_c, sin_c = math.cos(3 * c), math.sin(3 * c)
        k1 = -3 * sin_c * f.p1
        ke = 4.5 * dev * dev + _PAD * (1 + 3 * abs(c) + abs(k1))
        push = (action - 1) * float(env.force)
        v0 = f.v0 + push - g * cos_c
        v1 = f.v1 - g * k1
        # The linear part maps the remainder's generators: v gains 3 g sin(3c) of p's.
        gens = tuple((gp, gv + 3 * g * sin_c * gp) for gp, gv in f.gens)
        fresh = g * ke + _PAD * (abs(f.v0) + abs(f.v1) + abs(push) + g + f.ve)
        new = _Form(f.p0, f.p1, v0, v1, (*gens, (0.0, fresh)), f.s_c, f.s_r).reduced()
        # Velocity clipping: where |v| < max_speed for sure the form is exact; elsewhere a
        # state is either unclipped (the form) or clipped to exactly +-max_speed.
        free = self._sure(v0, v1, new.ve, (-1.0, 1.0), -vmax, vmax)
        out = [] if free is None else [new.restrict(*free)]
        for part in self._complement(free):
            sub = new.restrict(*part)
            lo, hi = sub.v_range()
            if lo < vmax and hi > -vmax:
                out.append(sub)
            for level in (vmax, -vmax):
                if (hi >= vmax) if level > 0 else (lo <= -vmax):
                    out.append(_Form(sub.p0, sub.p1, level, 0.0,
                                     tuple((gp, 0.0) for gp, _ in sub.gens), sub.s_c,
                                     sub.s_r))
        result = []
        for piece in out:
            p0 = piece.p0 + piece.v0
            p1 = piece.p1 + piece.v1
            fresh = _PAD * (abs(piece.p0) + abs(piece.v0) + abs(p1) + piece.pe + piece.ve)
            gens = tuple((gp + gv, gv) for gp, gv in piece.gens)
            moved = _Form(p0, p1, piece.v0, piece.v1, (*gens, (fresh, 0.0)), piece.s_c,
                          piece.s_r).reduced()
            result.extend(self._wall(moved, pmin))
        return result

    @staticmethod
    def _sure(a0, a1, ae, part, low, high):
        """``part`` narrowed to where ``low < a0 + a1 u +- ae < high`` holds for sure."""
        lo, hi = part
        for level, keep_below in ((high, True), (low, False)):
            if math.isinf(level):
                continue
            # Where the value may cross the level: remove it (the form is monotone in u).
            other = _interval(a0, a1, ae, lo, hi, not keep_below, level)
            if other is None:
                continue
            if other[0] <= lo and other[1] >= hi:
                return None
            if other[0] <= lo:
                lo = other[1]
            elif other[1] >= hi:
                hi = other[0]
            else:
                return None
        return (lo, hi) if lo < hi else None

    @staticmethod
    def _complement(part):
        if part is None:
            return [(-1.0, 1.0)]
        return [piece for piece in ((-1.0, part[0]), (part[1], 1.0)) if piece[0] < piece[1]]

    def _wall(self, f: _Form, pmin: float) -> list[_Form]:
        """Clipping at the left wall: where ``p > min_position`` for sure the form is
        exact; elsewhere a state is either unclipped (the form) or exactly
        ``(min_position, 0)`` (it hit the wall moving left, ``v <= 0``). Clipping at
        ``max_position`` matters only past the goal, whose test reads the unclipped position
        the same way."""
        free = self._sure(f.p0, f.p1, f.pe, (-1.0, 1.0), pmin, math.inf)
        out = [] if free is None else [f.restrict(*free)]
        for part in self._complement(free):
            sub = f.restrict(*part)
            over = _interval(sub.p0, sub.p1, sub.pe, -1.0, 1.0, False, pmin)
            if over is not None:
                out.append(sub.restrict(*over))
            out.append(_Form(pmin, 0.0, 0.0, 0.0, (), sub.s_c, sub.s_r))
        return out

    @staticmethod
    def merge_points(frontier: list[_Form]) -> list[_Form]:
        """One piece for every group of pieces that are the same single state (the wall's
        ``(min_position, 0)``): their futures are the same."""
        points: dict[tuple[float, float], list[_Form]] = {}
        out = []
        for f in frontier:
            if f.p1 == 0.0 and f.v1 == 0.0 and not f.gens:
                points.setdefault((f.p0, f.v0), []).append(f)
            else:
                out.append(f)
        for (p, v), group in points.items():
            lo = min(g.s_range()[0] for g in group)
            hi = max(g.s_range()[1] for g in group)
            out.append(_Form(p, 0.0, v, 0.0, (), (lo + hi) / 2, (hi - lo) / 2))
        return out

    def unreached(self, f: _Form) -> list[_Form]:
        """The piece without its part that has certainly terminated."""
        env = self.env
        # Strictly above both levels for sure: a subset of the env's >= test.
        done = self._sure(f.p0, f.p1, f.pe, (-1.0, 1.0), float(env.goal_position), math.inf)
        done = done and self._sure(f.v0, f.v1, f.ve, done, float(env.goal_velocity),
                                   math.inf)
        if done is None:
            return [f]
        return [f.restrict(*part) for part in self._complement(done)]


def mountain_car_reach(policy, horizon: int = 200, *, init_range=RESET_RANGE, env=None,
                       timeout: float = 60.0, max_pieces: int = 200_000,
                       n_initial: int = 256, max_width: float = 1e-3, n_screen: int = 2001,
                       seed: int = 0) -> ReachResult:
    """Prove that the policy drives gymnasium's Mountain Car to the goal within ``horizon``
    steps from every initial state of ``init_range``, or find an initial state that does not.

    First a screen: ``n_screen`` initial positions (a grid and random draws) are played in
    lockstep; a failure is replayed in the env (:func:`mountain_car_rollout`) and, confirmed,
    returned as a counterexample. Then the proof: the initial segment is split into pieces
    of one action sequence, each enclosed soundly on the real dynamics (module docstring),
    until every piece has reached the goal.

    Parameters
    ----------
    policy : TreePolicy or fitted model
        A Mountain Car policy: 2 features (position, velocity), 3 actions.
    horizon : int, default=200
        Steps allowed (``MountainCar-v0``'s time limit is 200).
    init_range : tuple of float, default=(-0.6, -0.4)
        Initial positions; the velocity starts at 0.
    env : gymnasium MountainCarEnv or None, default=None
        The environment whose constants and step are meant; None: ``MountainCarEnv()``.
    timeout : float, default=60.0
        Seconds; then the result is ``"unknown"``.
    max_pieces : int, default=200_000
        Pieces processed at most; then ``"unknown"``.
    n_initial : int, default=256
        Equal pieces the initial segment starts as (the enclosure's remainder grows with
        the square of a piece's width).
    max_width : float, default=1e-3
        A piece whose positions spread wider than this is bisected before its next step
        (the Taylor remainder grows as the square of the spread).
    n_screen : int, default=2001
        Initial positions played before the proof (0 skips the screen).
    seed : int, default=0
        Seeds the screen's random draws.

    Returns
    -------
    result : ReachResult

    Raises
    ------
    ValueError
        For a horizon below 1, an ``init_range`` that is not finite with low <= high, or a
        policy that is not of 2 features and 3 actions.
    """
    start = time.perf_counter()
    if not isinstance(horizon, Integral) or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    low, high = (float(v) for v in init_range)
    if not (math.isfinite(low) and math.isfinite(high) and low <= high):
        raise ValueError(f"init_range must be finite with low <= high, got {init_range!r}")
    tree_policy = as_policy(policy)
    if not isinstance(n_initial, Integral) or n_initial < 1:
        raise ValueError(f"n_initial must be an integer >= 1, got {n_initial!r}")
    if (tree_policy.n_features, tree_policy.n_actions) != (2, 3):
        raise ValueError("a Mountain Car policy has 2 features and 3 actions, got "
                         f"{tree_policy.n_features} and {tree_policy.n_actions}")
    env = _mountain_car_env(env)
    if not (env.min_position < low and high < env.goal_position):
        raise ValueError(f"init_range must lie within ({env.min_position}, "
                         f"{env.goal_position}), got {init_range!r}")
    result = ReachResult("unknown", int(horizon), init_range=(low, high))

    def done(res: ReachResult) -> ReachResult:
        res.time = time.perf_counter() - start
        return res

    def refute(positions) -> bool:
        for x in positions:
            states, actions, end = mountain_car_rollout(policy, float(x), horizon, env)
            if end is None:
                result.status, result.initial_state = "counterexample", states[0]
                result.trajectory, result.actions = states, actions
                return True
        return False

    if n_screen:
        rng = np.random.default_rng(seed)
        grid = np.concatenate((np.linspace(low, high, (n_screen + 1) // 2),
                               rng.uniform(low, high, n_screen // 2)))
        failed = grid[~_batch_rollout(policy, grid, horizon, env)]
        if refute(failed[:20]):
            return done(result)
    search = _Search(tree_policy, env)
    # Start from n_initial equal pieces: the Taylor remainder grows with the square of a
    # piece's width, so narrow pieces keep the enclosure tight over hundreds of steps.
    edges = np.linspace(low, high, n_initial + 1)
    pad = _PAD * 1e-3 * (abs(low) + abs(high))
    frontier = [_Form((a + b) / 2, (b - a) / 2, 0.0, 0.0, ((pad, 0.0),), (a + b) / 2,
                      (b - a) / 2) for a, b in itertools.pairwise(edges)]
    for t in range(1, horizon + 1):
        new = []
        todo = list(frontier)
        while todo:
            f = todo.pop()
            if abs(f.p1) > max_width:  # bisect: the Taylor remainder grows as width^2
                todo += [f.restrict(-1.0, 0.0), f.restrict(0.0, 1.0)]
                continue
            result.pieces += 1
            if result.pieces > max_pieces or time.perf_counter() - start > timeout:
                result.reason = ("piece limit" if result.pieces > max_pieces else "timeout") \
                    + f" at step {t}"
                return done(result)
            for action, lo, hi in search.cells(f):
                for g in search.step(f.restrict(lo, hi), action):
                    new.extend(search.unreached(g))
        frontier = search.merge_points(new)
        if not frontier:
            result.status, result.reached_by = "proved", t
            return done(result)
    # Pieces left at the horizon: their initial states are candidates for a counterexample.
    rng = np.random.default_rng(seed + 1)
    for f in frontier[:50]:
        lo, hi = f.s_range()
        lo, hi = max(lo, low), min(hi, high)
        if lo <= hi and refute([(lo + hi) / 2, lo, hi, *rng.uniform(lo, hi, 5)]):
            return done(result)
    result.live = frontier
    result.reason = (f"{len(frontier)} pieces may not reach the goal within {horizon} steps "
                     "and no rollout from them fails")
    return done(result)
