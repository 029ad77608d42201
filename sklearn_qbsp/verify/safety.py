"""Safety of a tree policy in a linear closed loop: bounded horizons and inductive invariants.

:func:`bounded_safety` decides safety of ``x_{t+1} = A x_t + B u_t``, ``u_t`` the force of
the policy's action, up to a horizon: by default over the loop's affine pieces
(:mod:`~sklearn_qbsp.verify.paths`); with ``method="smt"`` in one incremental Z3 solver:
step ``t`` is encoded once, pruned by sound interval bounds on ``x_t``, and the query "can
``x_t`` break the bound?" is asked under an assumption literal; once refuted, the bound at
step ``t`` is asserted as a proved lemma and the next step reuses everything learned.
:func:`inductive_invariant` checks in one query that a box or polytope is closed under one
closed-loop step, which proves the bound for every horizon; :func:`find_invariant` searches
for such a polytope.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from fractions import Fraction
from numbers import Integral

import numpy as np
import z3
from scipy.optimize import linprog

from .chain import ChainedSearch, HullUndecided
from .dynamics import ReachBounds, simulate
from .encode import PolicyEncoder, linear, rational, z3_value
from .paths import PiecewiseSearch, Undecided
from .policy import TreePolicy, as_policy, policy_greedy_actions
from .real import CartPoleRemainder


@dataclass
class SafetyResult:
    """The outcome of :func:`bounded_safety`.

    Attributes
    ----------
    status : {"proved", "counterexample", "unknown"}
        ``"proved"``: no initial state breaks the bound at any step up to ``horizon``;
        ``"counterexample"``: one does; ``"unknown"``: the solver gave up (time limit).
    horizon : int
        The horizon asked for.
    proved_horizon : int
        Steps ``1..proved_horizon`` are proved safe (all of them when proved).
    time : float
        Wall-clock seconds of the whole call (encoding and solving).
    step_times : list of float
        Seconds spent on each step ``1, 2, ...`` reached: extending the proof from horizon
        ``t - 1`` to ``t``. Their cumulative sum is the time to prove each horizon.
    step_leaves : list of int
        With ``method="smt"``, leaves kept at each step ``0, 1, ...`` after the interval
        pruning.
    initial_state : ndarray or None
        With a counterexample, the initial state.
    trajectory : ndarray or None
        With a counterexample, ``x_0, ..., x_violation_step`` replayed in floats by the
        policy's own evaluation.
    actions : ndarray or None
        The actions taken along ``trajectory``.
    violation_step : int or None
        The first step whose state breaks the bound.
    replayed : bool
        Whether the float replay of ``initial_state`` breaks the bound (it can fail only when
        the solver's counterexample lies within rounding distance of a cut or of the bound and
        no interior one could be found).
    reason : str
        The solver's reason when unknown.
    dynamics : {"linear", "cartpole"}
        What the result is about: ``"linear"``, the closed loop ``x' = A x + B u`` itself;
        ``"cartpole"``, gymnasium's real CartPole step (``A x + B u`` plus a rigorous bound of
        the rest, :class:`~sklearn_qbsp.verify.real.CartPoleRemainder`), the policy acting on
        the float32 observations, and a counterexample is a rollout of the environment.
    step_pieces : list of int
        With ``method="pieces"`` or ``"chained"``, the number of pieces (convex sets of
        initial states, or of a hull's states, with one action sequence) alive after each
        proved step ``1, 2, ...``.
    stats : dict
        With ``method="pieces"`` or ``"chained"``, counters of the search: ``candidates``
        (pieces whose vertices crossed the bound), ``fallback`` (Z3 calls),
        ``uncertified_cuts`` (branches kept because the certificate of their emptiness
        failed) and ``saturated`` (pieces left unrefined because they hit 64 inequalities);
        with ``"chained"`` summed over the segments' searches, and ``segments``, ``hulls``
        (the searches started, the first one and refined ones counted) and ``splits`` (hulls
        refined into two).
    """

    status: str
    horizon: int
    proved_horizon: int
    time: float
    step_times: list[float] = field(default_factory=list)
    step_leaves: list[int] = field(default_factory=list)
    initial_state: np.ndarray | None = None
    trajectory: np.ndarray | None = None
    actions: np.ndarray | None = None
    violation_step: int | None = None
    replayed: bool = False
    reason: str = ""
    dynamics: str = "linear"
    step_pieces: list[int] = field(default_factory=list)
    stats: dict = field(default_factory=dict)

    @property
    def cumulative_times(self) -> np.ndarray:
        """Seconds to prove each horizon ``1, 2, ...`` reached."""
        return np.cumsum(self.step_times)


def _box(box, d: int, *, finite: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``low`` and ``high`` of a box; infinite bounds only where ``finite`` is False (an
    invariant candidate may be unbounded, a set of initial states may not)."""
    box = np.asarray(box, dtype=np.float64)
    # NaN compares False, so "not low <= high" also refuses it.
    if box.shape != (d, 2) or not np.all(box[:, 0] <= box[:, 1]):
        raise ValueError(f"a box is an array of shape ({d}, 2) of [low, high] rows with "
                         "low <= high")
    if finite and not np.isfinite(box).all():
        raise ValueError(f"the initial box must be finite, got {box.tolist()}")
    return box[:, 0].copy(), box[:, 1].copy()


def _check_property(policy: TreePolicy, angle_index: int, bound: float,
                    horizon: int | None = None) -> None:
    """The bounded coordinate, the bound and the horizon of a safety property, checked.

    A horizon below 1 asks nothing and would be "proved" vacuously; a NaN or infinite bound
    would make every comparison with it meaningless.
    """
    if not isinstance(angle_index, Integral) or not 0 <= angle_index < policy.n_features:
        raise ValueError(f"angle_index must be a coordinate 0..{policy.n_features - 1}, got "
                         f"{angle_index!r}")
    if not (math.isfinite(bound) and bound > 0):
        raise ValueError(f"bound must be a finite number > 0, got {bound!r}")
    if horizon is not None and (not isinstance(horizon, Integral) or horizon < 1):
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")


def _problem(policy, A, B, action_forces):
    policy = as_policy(policy)
    d = policy.n_features
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64).reshape(-1)
    forces = np.asarray(action_forces, dtype=np.float64).reshape(-1)
    if A.shape != (d, d) or B.shape != (d,):
        raise ValueError(f"A must be ({d}, {d}) and B ({d},) for a policy of {d} features")
    if forces.shape != (policy.n_actions,):
        raise ValueError(f"action_forces needs one force per action ({policy.n_actions})")
    return policy, A, B, forces


def _step(A, B, forces, x, step, tag: str, constraints: list):
    """Successor terms ``A x + B u`` and the input's interval, ``u`` the chosen force."""
    possible = sorted(step.actions)
    if len(possible) == 1:
        u = z3_value(rational(forces[possible[0]]))
    else:
        u = z3.Real(f"{tag}_u")
        constraints.extend(z3.Implies(step.actions[a], u == z3_value(rational(forces[a])))
                           for a in possible)
    d = len(x)
    succ = [linear([(j, rational(A[i, j])) for j in range(d) if A[i, j] != 0.0], x)
            + z3_value(rational(B[i])) * u for i in range(d)]
    used = forces[possible]
    return succ, float(used.min()), float(used.max())


def _violates(value: z3.ArithRef, bound: float) -> z3.BoolRef:
    b = z3_value(rational(bound))
    return z3.Or(value > b, value < -b)


def bounded_safety(policy, A, B, action_forces, init_box, angle_index: int, bound: float,
                   horizon: int, *, timeout: float = 60.0, method: str = "pieces",
                   assert_bounds: bool = False, dynamics: str = "linear",
                   env=None, segment: int = 10, parts: int = 32) -> SafetyResult:
    """Prove ``|x_t[angle_index]| <= bound`` for ``t = 1..horizon`` from every initial state.

    The methods decide the same exact question (the policy's floats, the dynamics read by
    :func:`~sklearn_qbsp.verify.encode.rational`):

    ``"pieces"`` (default)
        :mod:`~sklearn_qbsp.verify.paths`: the closed loop is piecewise affine, so the
        initial box is split, step after step, into convex pieces that share an action
        sequence (a piece splits only where the policy's action changes over it), and
        ``theta_t`` is bounded over every piece. Vertices screen, and every pruned branch
        and every safe bound rests on a dual certificate with an outward margin far above
        float rounding (see that module's docstring); counterexamples are confirmed by an
        exact rational replay, or else by Z3. On the 44-leaf CartPole student it proves
        horizon 10 in about 0.1 s where the SMT encoding took 50-80 s, because each
        question is a tiny convex one instead of a case split over every leaf of every step.
        Its cost grows with the number of pieces, exponentially in the horizon, and with
        ``2**n_features`` vertices per box: meant for low-dimensional states.
    ``"chained"``
        :mod:`~sklearn_qbsp.verify.chain`: the piecewise search, restarted every
        ``segment`` steps from ``parts`` template polytopes that certifiably contain every
        state reached, so the pieces stop multiplying past a segment. It reaches further in
        the same time. A hull that may break the bound is split in two by its members and
        searched again from the segment's start; the price is that a step after the first
        segment which no split of the hulls proves is ``"unknown"``, unless a sampled
        rollout from the initial box breaks the bound there (then a counterexample,
        confirmed as above).
    ``"smt"``
        One incremental Z3 query per step over the whole unrolled loop. The states are
        linear terms in the initial state and the inputs ``u_0, u_1, ...`` (no variables
        per step), each ``u_t`` tied to the action literals of step ``t``. Step ``t``'s policy
        is pruned by the :class:`~sklearn_qbsp.verify.ReachBounds` box of ``x_t``; when that
        box already lies inside the bound no query is needed. Fully exact, no float step;
        kept for high-dimensional states and as the reference the tests compare to.

    Parameters
    ----------
    policy : TreePolicy or fitted regressor
        The controller, read by :func:`~sklearn_qbsp.verify.as_policy`.
    A : array-like of shape (n_features, n_features)
        State matrix of ``x_{t+1} = A x_t + B u_t``.
    B : array-like of shape (n_features,)
        Input vector.
    action_forces : array-like of shape (n_actions,)
        ``u_t = action_forces[pi(x_t)]``.
    init_box : array-like of shape (n_features, 2)
        ``[low, high]`` of every coordinate of the initial states.
    angle_index : int
        The bounded coordinate.
    bound : float
        The safe range is ``[-bound, bound]``.
    horizon : int
        Steps to prove, at least 1.
    timeout : float, default=60.0
        Seconds for the whole call; the result is ``"unknown"`` when they run out.
    method : {"pieces", "chained", "smt"}, default="pieces"
        The decision procedure (above).
    assert_bounds : bool, default=False
        With ``method="smt"``, also assert the interval box of every step (rounded outwards
        to multiples of ``2**-24``). They are implied, and on CartPole they made Z3 slower
        (more atoms to keep in the simplex tableau), so by default they serve the pruning
        only.
    dynamics : {"linear", "cartpole"}, default="linear"
        ``"linear"``: the property of ``x' = A x + B u`` itself. ``"cartpole"``: of
        gymnasium's real CartPole step (``sin``, ``cos``, ``theta_dot**2``, the coupled
        accelerations), ``A x + B u`` being the affine part of its enclosure: every piece
        carries a box of the remainder, recomputed each step from a certified box of the
        piece's states by :class:`~sklearn_qbsp.verify.real.CartPoleRemainder`, and the
        policy acts on the float32 observation. ``action_forces`` must then be the env's
        ``(-force_mag, force_mag)``; ``method="pieces"`` only. A piece that may break the
        bound and whose rollouts in the environment do not gives ``"unknown"``.
    env : gymnasium CartPoleEnv or None, default=None
        With ``dynamics="cartpole"``, the environment whose constants and step are meant;
        None: a default ``CartPoleEnv()``.
    segment : int, default=10
        With ``method="chained"``, the steps between restarts.
    parts : int, default=32
        With ``method="chained"``, the hulls each restart starts from (at most), before
        any is refined.

    Returns
    -------
    result : SafetyResult

    Raises
    ------
    ValueError
        For a horizon below 1, a bound that is not a finite positive number, an
        ``angle_index`` that is not a coordinate, an initial box that is not finite with
        ``low <= high`` in every row, dynamics of the wrong shapes, or an unknown
        ``dynamics`` (or ``"cartpole"`` with ``method="smt"``, forces other than the env's
        or a policy that is not CartPole's 4 features and 2 actions), or a ``segment`` or
        ``parts`` that is not an integer >= 1.

    Notes
    -----
    The dynamics, the initial box and the bound are read by
    :func:`~sklearn_qbsp.verify.encode.rational` (``0.02`` is ``1/50``), the policy's floats
    exactly. Small denominators in ``A`` matter: ``A^t`` enters every atom of step ``t``,
    and with the 53-bit rationals of arbitrary floats the simplex slowed several-fold.
    """
    start = time.perf_counter()
    policy, A, B, forces = _problem(policy, A, B, action_forces)
    _check_property(policy, angle_index, bound, horizon)
    lo, hi = _box(init_box, policy.n_features)
    if method not in ("pieces", "chained", "smt"):
        raise ValueError(f"method must be 'pieces', 'chained' or 'smt', got {method!r}")
    remainder = _real_dynamics(dynamics, method, policy, A, B, forces, env)
    if method == "smt":
        return _smt_safety(policy, A, B, forces, lo, hi, angle_index, bound, horizon,
                           timeout, start, assert_bounds)
    if method == "pieces":
        search = PiecewiseSearch(policy, A, B, forces, lo, hi, angle_index, bound, remainder)
    else:
        for name, value in (("segment", segment), ("parts", parts)):
            if not isinstance(value, Integral) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        search = ChainedSearch(policy, A, B, forces, lo, hi, angle_index, bound, remainder,
                               template_directions(np.ones(policy.n_features)), int(segment),
                               int(parts))
    return _pieces_safety(search, policy, A, B, forces, lo, hi, angle_index, bound, horizon,
                          timeout, start, remainder)


def _smt_safety(policy, A, B, forces, lo, hi, angle_index: int, bound: float, horizon: int,
                timeout: float, start: float, assert_bounds: bool) -> SafetyResult:
    """:func:`bounded_safety` by one incremental Z3 query per step."""
    encoder = PolicyEncoder(policy)
    solver = z3.Solver()
    x = [z3.Real(f"x0_{i}") for i in range(policy.n_features)]
    solver.add(*[z3.And(z3_value(rational(lo[i])) <= x[i], x[i] <= z3_value(rational(hi[i])))
                 for i in range(len(x))])
    states = [x]
    reach = ReachBounds(A, B, lo, hi)
    box = (lo, hi)
    result = SafetyResult("proved", horizon, 0, 0.0)
    for t in range(1, horizon + 1):
        step_start = time.perf_counter()
        constraints: list = []
        step = encoder.encode(states[-1], *box, f"s{t - 1}")
        result.step_leaves.append(step.n_leaves)
        constraints.extend(step.constraints)
        succ, u_min, u_max = _step(A, B, forces, states[-1], step, f"s{t - 1}", constraints)
        box = reach.step(u_min, u_max)
        x = [z3.simplify(term) for term in succ]
        if assert_bounds:
            constraints.extend(_within(x, *box))
        solver.add(*constraints)
        states.append(x)
        if -bound <= box[0][angle_index] and box[1][angle_index] <= bound:
            result.step_times.append(time.perf_counter() - step_start)
            result.proved_horizon = t
            continue
        remaining = timeout - (time.perf_counter() - start)
        if remaining <= 0:
            result.status, result.reason = "unknown", "timeout"
            break
        violation = z3.Bool(f"violation{t}")
        solver.add(violation == _violates(x[angle_index], bound))
        solver.set("timeout", max(1, int(remaining * 1000)))
        answer = solver.check(violation)
        result.step_times.append(time.perf_counter() - step_start)
        if answer == z3.unsat:
            solver.add(z3.Not(violation))
            reach.narrow(angle_index, -bound, bound)
            box = (reach.lo, reach.hi)
            result.proved_horizon = t
            continue
        if answer == z3.sat:
            result.status, result.violation_step = "counterexample", t
            _fill_counterexample(result, solver.model(), states, encoder, A, B, forces, lo,
                                 hi, angle_index, bound)
        else:
            result.status, result.reason = "unknown", solver.reason_unknown()
        break
    result.time = time.perf_counter() - start
    return result


def _real_dynamics(dynamics: str, method: str, policy: TreePolicy, A, B, forces, env):
    """The remainder model of ``dynamics`` (None for the linear loop itself), checked."""
    if dynamics == "linear":
        return None
    if dynamics != "cartpole":
        raise ValueError(f"dynamics must be 'linear' or 'cartpole', got {dynamics!r}")
    if method == "smt":
        raise ValueError("dynamics='cartpole' needs method='pieces' or 'chained' (the SMT "
                         "encoding is linear)")
    if (policy.n_features, policy.n_actions) != (4, 2):
        raise ValueError("dynamics='cartpole' needs a CartPole policy of 4 features and 2 "
                         f"actions, got {policy.n_features} and {policy.n_actions}")
    remainder = CartPoleRemainder(A, B, env)
    if not np.array_equal(forces, remainder.forces):
        raise ValueError("with dynamics='cartpole' action_forces must be the env's "
                         f"{remainder.forces.tolist()}, got {forces.tolist()}")
    return remainder


def _pieces_safety(search, policy, A, B, forces, lo, hi, angle_index: int, bound: float,
                   horizon: int, timeout: float, start: float,
                   remainder=None) -> SafetyResult:
    """:func:`bounded_safety` by a :class:`~sklearn_qbsp.verify.paths.PiecewiseSearch` or a
    :class:`~sklearn_qbsp.verify.chain.ChainedSearch`."""
    result = SafetyResult("proved", horizon, 0, 0.0,
                          dynamics="linear" if remainder is None else "cartpole")
    deadline = start + timeout
    for t in range(1, horizon + 1):
        step_start = time.perf_counter()
        try:
            x0 = search.step(deadline)
        except TimeoutError:
            result.status, result.reason = "unknown", "timeout"
            break
        except HullUndecided as exc:
            result.step_times.append(time.perf_counter() - step_start)
            result.status = "unknown"
            result.reason = (f"step {exc.t}: a hull of the reach set at step {exc.start} may "
                             "break the bound, it cannot be split further, and no sampled "
                             "rollout from the initial box does")
            break
        except Undecided as exc:
            result.step_times.append(time.perf_counter() - step_start)
            result.status = "unknown"
            result.reason = (f"step {exc.t}: the enclosure of the real dynamics may break the "
                             "bound and no rollout of the environment does")
            break
        result.step_times.append(time.perf_counter() - step_start)
        if x0 is None:
            result.proved_horizon = t
            result.step_pieces.append(search.n_pieces)
            continue
        result.status = "counterexample"
        initial = np.array([float(v) for v in x0])
        if remainder is not None:
            traj = remainder.rollout(policy, initial, t)
            acts = policy_greedy_actions(policy, traj[:-1].astype(np.float32))
            broken = np.flatnonzero(np.abs(traj[1:, angle_index]) > bound)
            stop = int(broken[0]) + 1  # _confirm_real returns only states that break it
            result.replayed = True
            result.initial_state, result.violation_step = initial, stop
            result.trajectory, result.actions = traj[:stop + 1], acts[:stop]
            break
        # The piece found breaks the bound at step t: replaying further than t would only
        # cost time (a horizon of 10^9 would run for hours past the timeout).
        exact_step = search.replay_exact(x0, t)
        traj, acts = simulate(policy, A, B, forces, initial, t)
        broken = np.flatnonzero(np.abs(traj[1:, angle_index]) > bound)
        stop = int(broken[0]) + 1 if broken.size else (exact_step or t)
        result.replayed = bool(broken.size)
        result.initial_state, result.violation_step = initial, stop
        result.trajectory, result.actions = traj[:stop + 1], acts[:stop]
        break
    result.time = time.perf_counter() - start
    result.stats = search.search_stats()
    return result


def _within(x, lo: np.ndarray, hi: np.ndarray) -> list:
    """``lo <= x <= hi`` on the finite bounds, rounded outwards to multiples of 2**-24."""
    grid = Fraction(1, 2**24)
    out = []
    for xi, a, b in zip(x, lo, hi, strict=True):
        if np.isfinite(a):
            out.append(z3_value(math.floor(Fraction(a) / grid) * grid) <= xi)
        if np.isfinite(b):
            out.append(xi <= z3_value(math.ceil(Fraction(b) / grid) * grid))
    return out


def _fractions(model: z3.ModelRef, x) -> list[Fraction]:
    return [model.eval(v, model_completion=True).as_fraction() for v in x]


def _fill_counterexample(result: SafetyResult, model, states, encoder: PolicyEncoder, A, B,
                         forces, lo, hi, angle_index: int, bound: float) -> None:
    """Read the counterexample, move it inside its cells (away from cuts and the bound) so
    that the float replay follows the exact one, and replay it."""
    t = result.violation_step
    exact = [_fractions(model, x) for x in states[:t + 1]]
    raw = np.array([float(v) for v in exact[0]])
    leaves = [encoder.leaves(x) for x in exact[:t]]
    actions = [encoder.action(leaf, x) for leaf, x in zip(leaves, exact[:t], strict=True)]
    sign = 1.0 if exact[t][angle_index] > 0 else -1.0
    candidates = [_interior(encoder.policy, A, B, forces, lo, hi, leaves, actions,
                            angle_index, sign * bound), raw]
    for x0 in candidates:
        if x0 is None:
            continue
        traj, acts = simulate(encoder.policy, A, B, forces, x0, t)
        broken = np.flatnonzero(np.abs(traj[1:, angle_index]) > bound)
        if broken.size:
            stop = int(broken[0]) + 1
            result.initial_state, result.trajectory = x0, traj[:stop + 1]
            result.actions, result.violation_step = acts[:stop], stop
            result.replayed = True
            return
    traj, acts = simulate(encoder.policy, A, B, forces, raw, t)
    result.initial_state, result.trajectory, result.actions = raw, traj, acts


def _interior(policy: TreePolicy, A, B, forces, lo, hi, leaves, actions, angle_index: int,
              signed_bound: float) -> np.ndarray | None:
    """The initial state deepest inside the cells the counterexample visits (a Chebyshev
    centre by linear programming), or None when those cells have no interior. With affine
    leaves a cell is also cut to where its action's score is at least every other's."""
    d = policy.n_features
    M, c = np.eye(d), np.zeros(d)
    rows, rhs = [], []
    for step_leaves, a in zip(leaves, actions, strict=True):
        for tree, leaf in zip(policy.trees, step_leaves, strict=True):
            parent = tree.parents()
            node = leaf
            while parent[node] >= 0:
                k = parent[node]
                side = 1.0 if node == tree.left[k] else -1.0
                rows.append(side * tree.coef[k] @ M)
                rhs.append(side * (tree.threshold[k] - tree.coef[k] @ c))
                node = k
        if policy.affine:  # score_b - score_a <= 0 at x_t = M x_0 + c for every b
            S, s, _, _ = policy.cell_scores(step_leaves)
            rows.extend((S - S[a]) @ M)
            rhs.extend(s[a] - s - (S - S[a]) @ c)
        M, c = A @ M, A @ c + B * forces[a]
    sign = np.sign(signed_bound)
    rows.append(-sign * M[angle_index])
    rhs.append(sign * c[angle_index] - abs(signed_bound))
    G = np.array(rows)
    norms = np.linalg.norm(G, axis=1)
    keep = norms > 0
    A_ub = np.column_stack((G[keep], norms[keep]))
    cost = np.zeros(d + 1)
    cost[-1] = -1.0
    bounds = [(lo[i], hi[i]) for i in range(d)] + [(0.0, float(np.max(hi - lo)))]
    solution = linprog(cost, A_ub=A_ub, b_ub=np.array(rhs)[keep], bounds=bounds,
                       method="highs")
    if solution.status != 0 or solution.x[-1] <= 1e-9:
        return None
    return solution.x[:d]


@dataclass
class InvariantResult:
    """The outcome of :func:`inductive_invariant`.

    Attributes
    ----------
    status : {"proved", "counterexample", "unknown"}
        ``"proved"``: the set contains the initial box, lies inside the safe set and maps into
        itself, so the bound holds at every step of every horizon.
    kind : str
        With a counterexample, what fails: ``"init"`` (an initial state outside the set),
        ``"unsafe"`` (a state of the set outside the safe set) or ``"leaves"`` (a state whose
        successor leaves the set).
    state : ndarray or None
        The offending state.
    next_state : ndarray or None
        Its successor, for ``kind="leaves"``.
    action : int or None
        The action taken at ``state``, for ``kind="leaves"``.
    time : float
        Wall-clock seconds.
    reason : str
        The solver's reason when unknown.
    """

    status: str
    kind: str = ""
    state: np.ndarray | None = None
    next_state: np.ndarray | None = None
    action: int | None = None
    time: float = 0.0
    reason: str = ""


def _polytope(region, d: int) -> tuple[np.ndarray, np.ndarray]:
    """``(H, h)`` of a box of shape (d, 2) or of a polytope given as ``(H, h)``."""
    if isinstance(region, tuple):
        H, h = (np.asarray(a, dtype=np.float64) for a in region)
        if H.ndim != 2 or H.shape[1] != d or h.shape != (H.shape[0],):
            raise ValueError(f"a polytope is (H, h) with H of shape (n, {d}) and h of (n,)")
        return H, h
    lo, hi = _box(region, d, finite=False)
    eye = np.eye(d)
    finite_hi, finite_lo = np.isfinite(hi), np.isfinite(lo)
    return (np.vstack((eye[finite_hi], -eye[finite_lo])),
            np.concatenate((hi[finite_hi], -lo[finite_lo])))


def _in_polytope(H, h, x) -> list:
    return [linear([(j, Fraction(H[i, j])) for j in range(len(x)) if H[i, j] != 0.0], x)
            <= z3_value(h[i]) for i in range(H.shape[0])]


def _outward(value: Fraction, up: bool) -> float:
    f = float(value)
    if up and Fraction(f) < value:
        return float(np.nextafter(f, np.inf))
    if not up and Fraction(f) > value:
        return float(np.nextafter(f, -np.inf))
    return f


def _support(row: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> Fraction:
    """Exact ``max row @ x`` over the box ``[lo, hi]``."""
    corner = np.where(row > 0, hi, lo)
    return sum((Fraction(r) * Fraction(c) for r, c in zip(row, corner, strict=True)),
               Fraction(0))


def _bounding_box(H, h, timeout_ms: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The exact bounding box of ``H x <= h`` (``inf`` where unbounded), None when empty."""
    d = H.shape[1]
    x = [z3.Real(f"b_{i}") for i in range(d)]
    lo, hi = np.full(d, -np.inf), np.full(d, np.inf)
    for i in range(d):
        for sign, out in ((1, hi), (-1, lo)):
            opt = z3.Optimize()
            opt.set("timeout", timeout_ms)
            opt.add(*_in_polytope(H, h, x))
            objective = opt.maximize(sign * x[i])
            answer = opt.check()
            if answer == z3.unsat:
                return None
            infinite, value, _ = opt.upper_values(objective)
            if answer == z3.sat and infinite.as_long() == 0:
                out[i] = sign * _outward(value.as_fraction(), up=True)
    return lo, hi


def inductive_invariant(policy, A, B, action_forces, box, angle_index: int, bound: float, *,
                        init_box=None, timeout: float = 60.0) -> InvariantResult:
    """Check that a box or polytope ``P`` is an inductive invariant of the closed loop.

    ``P`` proves ``|x_t[angle_index]| <= bound`` for every ``t`` when it contains the initial
    states, lies inside the safe set and is closed under one step. The closure is one Z3
    query, "is there ``x`` in ``P`` with ``A x + B u(x)`` outside ``P``?", with the policy
    pruned to ``P``'s bounding box.

    Parameters
    ----------
    policy : TreePolicy or fitted regressor
        The controller.
    A, B, action_forces
        The dynamics, as in :func:`bounded_safety`.
    box : array-like of shape (n_features, 2) or tuple (H, h)
        The candidate: a box of ``[low, high]`` rows (infinite bounds allowed), or the
        polytope ``H x <= h``.
    angle_index : int
        The bounded coordinate.
    bound : float
        The safe range is ``[-bound, bound]``.
    init_box : array-like of shape (n_features, 2) or None, default=None
        The initial states, checked to lie inside ``P`` (skipped when None).
    timeout : float, default=60.0
        Seconds for the solver.

    Returns
    -------
    result : InvariantResult
    """
    start = time.perf_counter()
    policy, A, B, forces = _problem(policy, A, B, action_forces)
    _check_property(policy, angle_index, bound)
    d = policy.n_features
    H, h = _polytope(box, d)
    ms = max(1, int(timeout * 1000))

    def done(result: InvariantResult) -> InvariantResult:
        result.time = time.perf_counter() - start
        return result

    if init_box is not None:
        lo, hi = _box(init_box, d)
        for row, limit in zip(H, h, strict=True):
            if _support(row, lo, hi) > Fraction(limit):
                return done(InvariantResult("counterexample", "init", np.where(row > 0, hi, lo)))
    bbox = _bounding_box(H, h, ms)
    if bbox is None:
        return done(InvariantResult("counterexample", "init" if init_box is not None else "",
                                    reason="the set is empty"))
    x = [z3.Real(f"x_{i}") for i in range(d)]
    inside = _in_polytope(H, h, x)
    solver = z3.SolverFor("QF_LRA")
    solver.set("timeout", ms)
    solver.add(*inside, _violates(x[angle_index], bound))
    answer = solver.check()
    if answer == z3.sat:
        state = np.array([float(v) for v in _fractions(solver.model(), x)])
        return done(InvariantResult("counterexample", "unsafe", state))
    if answer == z3.unknown:
        return done(InvariantResult("unknown", reason=solver.reason_unknown()))
    encoder = PolicyEncoder(policy)
    constraints: list = []
    step = encoder.encode(x, *bbox, "i")
    constraints.extend(step.constraints)
    succ, _, _ = _step(A, B, forces, x, step, "i", constraints)
    solver = z3.SolverFor("QF_LRA")
    solver.set("timeout", max(1, ms - int((time.perf_counter() - start) * 1000)))
    solver.add(*inside, *constraints, z3.Not(z3.And(_in_polytope(H, h, succ))))
    answer = solver.check()
    if answer == z3.unsat:
        return done(InvariantResult("proved"))
    if answer == z3.unknown:
        return done(InvariantResult("unknown", reason=solver.reason_unknown()))
    exact = _fractions(solver.model(), x)
    action = encoder.act(exact)
    state = np.array([float(v) for v in exact])
    return done(InvariantResult("counterexample", "leaves", state,
                                A @ state + B * forces[action], action))


def template_directions(scale, dims=None, n_angles: int = 4) -> np.ndarray:
    """Template rows: in every plane of two coordinates, the normals at ``n_angles`` evenly
    spaced angles of ``[0, pi)`` and their negatives, in the units ``x / scale``.

    ``n_angles=2`` gives a box (``+-e_i``), ``4`` an octagon (also ``+-e_i +- e_j``), more a
    finer polygon in each plane.

    Parameters
    ----------
    scale : array-like of shape (n_features,)
        Positive unit of each coordinate.
    dims : sequence of int or None, default=None
        The coordinates the template bounds (the others are left free); all when None.
    n_angles : int, default=4
        Even number of angles per plane.

    Returns
    -------
    H : ndarray of shape (n_directions, n_features)
    """
    scale = np.asarray(scale, dtype=np.float64)
    if n_angles < 2 or n_angles % 2:
        raise ValueError(f"n_angles must be an even number >= 2, got {n_angles}")
    d = scale.shape[0]
    dims = list(range(d)) if dims is None else list(dims)
    eye = np.eye(d)
    rows = [eye[dims], -eye[dims]]
    for a, i in enumerate(dims):
        for j in dims[a + 1:]:
            for k in range(1, n_angles):
                if 2 * k == n_angles:
                    continue
                phi = np.pi * k / n_angles
                row = np.cos(phi) * eye[i] + np.sin(phi) * eye[j]
                rows += [row[None], -row[None]]
    return np.vstack(rows) / scale


@dataclass
class InvariantSearch:
    """The outcome of :func:`find_invariant`.

    Attributes
    ----------
    found : bool
        Whether an inductive invariant was proved.
    H, h : ndarray
        The last candidate polytope ``H x <= h`` (the invariant when found).
    result : InvariantResult
        The check of the last candidate.
    iterations : int
        Iterations run.
    time : float
        Wall-clock seconds.
    history : list of str
        One line per iteration: the candidate's check and whether the image left the safe set.
    """

    found: bool
    H: np.ndarray
    h: np.ndarray
    result: InvariantResult
    iterations: int
    time: float
    history: list[str]


def _image_support(encoder: PolicyEncoder, A, B, forces, H, h, bbox,
                   deadline: float) -> np.ndarray | None:
    """``sup { H_i (A x + B u(x)) : H x <= h }`` for every row, by Z3's optimiser (None on
    timeout); unbounded rows give ``inf``."""
    d = H.shape[1]
    x = [z3.Real(f"x_{i}") for i in range(d)]
    constraints: list = []
    step = encoder.encode(x, *bbox, "p")
    constraints.extend(step.constraints)
    succ, _, _ = _step(A, B, forces, x, step, "p", constraints)
    opt = z3.Optimize()
    opt.add(*_in_polytope(H, h, x), *constraints)
    support = np.empty(H.shape[0])
    for i in range(H.shape[0]):
        remaining = deadline - time.perf_counter()
        if remaining <= 0:
            return None
        opt.set("timeout", max(1, int(remaining * 1000)))
        opt.push()
        objective = opt.maximize(linear([(j, Fraction(H[i, j])) for j in range(d)
                                         if H[i, j] != 0.0], succ))
        answer = opt.check()
        if answer != z3.sat:
            return None
        infinite, value, _ = opt.upper_values(objective)
        support[i] = np.inf if infinite.as_long() else _outward(value.as_fraction(), up=True)
        opt.pop()
    return support


def find_invariant(policy, A, B, action_forces, init_box, angle_index: int, bound: float, *,
                   dims=None, n_angles: int = 4, directions=None, inflation: float = 0.05,
                   max_iter: int = 30,
                   timeout: float = 300.0) -> InvariantSearch:
    """Search for a polytope invariant by Kleene iteration in a template domain.

    Starting from the template hull ``P_0`` of the initial box, each iteration first checks
    the inflated candidate ``h_k + inflation * |h_k|`` with :func:`inductive_invariant`, then
    sets ``P_{k+1}`` to the template hull of the initial box and of the exact one-step image
    of ``P_k`` (supports by Z3's optimiser), intersected with the safe set on the template
    rows ``+-e_angle``. It stops at a proved candidate, a fixpoint, ``max_iter`` or the time
    limit.

    A plain box can never be invariant here when a coordinate integrates another (CartPole's
    ``theta' = theta + tau theta_dot``): on the face ``theta = high`` some state of the box has
    ``theta_dot > 0`` and leaves. Hence the default octagon template, whose faces
    ``theta +- theta_dot`` tilt, and finer polygons (``n_angles``).

    Parameters
    ----------
    policy : TreePolicy or fitted regressor
        The controller.
    A, B, action_forces
        The dynamics, as in :func:`bounded_safety`.
    init_box : array-like of shape (n_features, 2)
        The initial states.
    angle_index : int
        The bounded coordinate.
    bound : float
        The safe range is ``[-bound, bound]``.
    dims : sequence of int or None, default=None
        Coordinates the default template bounds; None bounds all. A coordinate that neither
        the policy nor the bounded one depends on (CartPole's ``x`` and ``x_dot`` under a rule
        in ``theta`` alone) can be left free.
    n_angles : int, default=4
        Angles per plane of the default template (:func:`template_directions` in units of the
        initial box's half-widths): 2 a box, 4 an octagon.
    directions : ndarray of shape (n_directions, n_features) or None, default=None
        Template rows ``H`` that replace the default.
    inflation : float, default=0.05
        Relative margin added to each iterate before checking it.
    max_iter : int, default=30
        Iterations at most.
    timeout : float, default=300.0
        Seconds for the whole search.

    Returns
    -------
    search : InvariantSearch
    """
    start = time.perf_counter()
    deadline = start + timeout
    policy, A, B, forces = _problem(policy, A, B, action_forces)
    _check_property(policy, angle_index, bound)
    lo, hi = _box(init_box, policy.n_features)
    if directions is None:
        H = template_directions(np.maximum((hi - lo) / 2, 1e-12), dims, n_angles)
    else:
        H = np.asarray(directions, dtype=np.float64)
    h_init = np.array([_outward(_support(row, lo, hi), up=True) for row in H])
    angle_rows = [i for i, row in enumerate(H)
                  if np.count_nonzero(row) == 1 and row[angle_index] != 0]
    encoder = PolicyEncoder(policy)
    h = h_init.copy()
    candidate = h_init
    history: list[str] = []
    result = InvariantResult("unknown", reason="not run")
    for it in range(1, max_iter + 1):
        candidate = h + inflation * np.abs(h)
        for i in angle_rows:
            candidate[i] = min(candidate[i], abs(H[i, angle_index]) * bound)
        remaining = deadline - time.perf_counter()
        if remaining <= 0:
            break
        result = inductive_invariant(policy, A, B, forces, (H, candidate), angle_index,
                                     bound, init_box=init_box, timeout=remaining)
        line = f"iteration {it}: candidate {result.status}"
        line += f" ({result.kind})" if result.kind else ""
        if result.status == "proved":
            history.append(line)
            return InvariantSearch(True, H, candidate, result, it,
                                   time.perf_counter() - start, history)
        bbox = _bounding_box(H, h, max(1, int((deadline - time.perf_counter()) * 1000)))
        image = None if bbox is None else _image_support(encoder, A, B, forces, H, h, bbox,
                                                         deadline)
        if image is None:
            history.append(line + "; image support: timeout")
            break
        new = np.maximum(h_init, image)
        capped = [i for i in angle_rows if new[i] > abs(H[i, angle_index]) * bound]
        for i in capped:
            new[i] = abs(H[i, angle_index]) * bound
        if capped:
            line += "; the one-step image leaves the safe set"
        history.append(line)
        if np.all(new <= h + 1e-12 * (1 + np.abs(h))):
            break
        h = new
    return InvariantSearch(False, H, candidate, result, len(history),
                           time.perf_counter() - start, history)


def verification_time_curve(policy, A, B, action_forces, init_box, angle_index: int,
                            bound: float, horizons, *, time_limit: float = 60.0,
                            method: str = "pieces") -> list[tuple[int, str, float]]:
    """Status and seconds of :func:`bounded_safety` at every horizon of ``horizons``.

    Both methods work step after step, and the search for horizon ``h`` is exactly the first
    ``h`` steps of the search for any longer horizon, so one call up to ``max(horizons)``
    gives every horizon's time: the cumulative time of its first ``h`` steps.

    Parameters
    ----------
    policy : TreePolicy, fitted Q-BSP model or fitted scikit-learn decision tree
        The controller, read by :func:`~sklearn_qbsp.verify.as_policy`.
    A, B, action_forces
        The dynamics, as in :func:`bounded_safety`.
    init_box : array-like of shape (n_features, 2)
        ``[low, high]`` of every coordinate of the initial states.
    angle_index : int
        The bounded coordinate.
    bound : float
        The safe range is ``[-bound, bound]``.
    horizons : iterable of int
        Horizons to report (positive).
    time_limit : float, default=60.0
        Seconds for the whole curve; a horizon not settled by then is ``"unknown"``.
    method : {"pieces", "smt"}, default="pieces"
        Passed to :func:`bounded_safety`.

    Returns
    -------
    curve : list of (int, str, float)
        ``(horizon, status, seconds)`` in the order of ``horizons``: ``"proved"`` with the
        seconds to prove that horizon; ``"counterexample"`` (some initial state breaks the
        bound within the horizon) with the seconds until it was found; ``"unknown"`` with
        ``time_limit`` when the time ran out first.

    Examples
    --------
    >>> from sklearn_qbsp.verify import TreePolicy, cartpole_linear, verification_time_curve
    >>> A, B, forces = cartpole_linear()
    >>> policy = TreePolicy.linear_switch([0.0, 0.0, 1.0, 0.25])
    >>> curve = verification_time_curve(policy, A, B, forces, [[-0.05, 0.05]] * 4, 2, 0.1,
    ...                                 [5, 10])
    >>> [(h, status) for h, status, _ in curve]
    [(5, 'proved'), (10, 'proved')]
    """
    horizons = [int(h) for h in horizons]
    if not horizons or min(horizons) < 1:
        raise ValueError("horizons must be positive integers")
    result = bounded_safety(policy, A, B, action_forces, init_box, angle_index, bound,
                            max(horizons), timeout=time_limit, method=method)
    cumulative = result.cumulative_times
    curve = []
    for h in horizons:
        if h <= result.proved_horizon:
            curve.append((h, "proved", float(cumulative[h - 1])))
        elif result.status == "counterexample" and h >= result.violation_step:
            curve.append((h, "counterexample", float(result.time)))
        elif result.status == "proved":
            curve.append((h, "proved", float(result.time)))
        else:
            curve.append((h, "unknown", float(time_limit)))
    return curve
