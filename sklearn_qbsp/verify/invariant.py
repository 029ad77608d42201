"""Unbounded proofs on gymnasium's real CartPole step: an inductive invariant of grid cells.

:func:`cartpole_invariant` runs an abstraction-based reachability on the real Euler step of
``CartPoleEnv`` (enclosed as in :mod:`sklearn_qbsp.verify.real`: the affine part ``A x + B F``
plus :class:`~sklearn_qbsp.verify.real.CartPoleRemainder`'s rigorous remainder, every
operation rounded outwards). The state space is cut into a grid of boxes (*cells*) whose
widths are powers of two, so that their bounds are exact floats. From the cells that meet the
initial box, every cell is pushed ``steps`` steps forward as a set of boxes:

* the actions the policy can take on a box are bounded soundly (every cut of every tree
  tested on the box's interval with a slack covering the float32 observation and the float
  sums; a tie counts as both actions), and a box where the policy may take either action is
  bisected (along its widest side, in cell units) up to ``max_splits`` times; a box still
  undecided then takes both images;
* each box's image is the interval image of the affine part plus the remainder;
* every box of every intermediate step must lie within the safe band ``|theta| <= bound``
  (else the search reports where the abstraction escaped) and within the ``domain`` grid.

The boxes reached after ``steps`` steps are snapped to the cells that cover them; new cells
join the search, until no cell is new (a fixpoint) or a budget runs out. At a fixpoint the
union ``S`` of the cells (clipped to the safe band) satisfies ``init ⊆ S ⊆ Safe``,
``Step^steps(S) ⊆ S`` and ``Step^i(S) ⊆ Safe`` for ``i < steps``, so the union of the
intermediate boxes is a one-step inductive invariant: the property holds for every horizon
(``status="invariant"``). Short of a fixpoint, the cells reached after ``r`` complete rounds
hold every state of steps ``0, steps, ..., r steps``, and every step up to ``r * steps`` was
checked: the property is proved to that horizon (``status="horizon"``).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from .dynamics import cartpole_linear
from .policy import TreePolicy, as_policy
from .real import OBS_ROUNDING, CartPoleRemainder, _down, _up

#: Relative slack of a cut or score test on a box: covers the float32 observation (2**-24)
#: and float32 or float64 sums of a few terms, with a wide margin.
_CUT_SLACK = 1e-6
#: Relative pad of the interval matrix products (float64 sums of 4 terms: about 1e-15).
_PRODUCT_PAD = 1e-12


@dataclass
class CellInvariantResult:
    """The outcome of :func:`cartpole_invariant`.

    Attributes
    ----------
    status : str
        ``"invariant"``: the property holds for every horizon (a fixpoint of the cells was
        reached); ``"horizon"``: it is proved up to :attr:`proved_horizon` only (the search
        escaped the safe band or the domain, or ran out of budget, after that);
        ``"counterexample"``: a rollout of gymnasium's CartPole from the initial box breaks
        the bound (:attr:`initial_state`, :attr:`violation_step`); ``"unknown"``: not even
        one round was completed.
    proved_horizon : int or float
        Steps ``1..proved_horizon`` are proved safe; ``inf`` for an invariant.
    steps : int
        Steps each cell is pushed forward per round.
    rounds : int
        Complete rounds of the search.
    lo, hi : ndarray of shape (n_cells, 4)
        The cells reached, clipped to the safe band: with an invariant, the set ``S``.
    cell_width : ndarray of shape (4,)
        The grid's cell widths (powers of two).
    domain : ndarray of shape (4, 2)
        The box the grid covers.
    boxes : int
        Boxes imaged in all (after splitting).
    time : float
        Wall-clock seconds.
    reason : str
        Why the search stopped short of an invariant (empty for an invariant).
    escape : ndarray of shape (2, 4) or None
        The box that left the safe band or the domain, as ``[lo, hi]``.
    tube_lo, tube_hi : ndarray or None
        With ``keep_tube=True`` and an invariant: every box of every intermediate step, whose
        union is a one-step inductive invariant.
    round_cells : list of int
        Cells known after every round.
    initial_state, violation_step : ndarray of shape (4,) and int, or None
        A counterexample, replayed in gymnasium's ``CartPoleEnv``.
    free : ndarray of int
        Coordinates left out (read by no cut and no other coordinate's step): the set is
        unbounded along them and :meth:`contains` ignores them.
    """

    status: str
    proved_horizon: float
    steps: int
    rounds: int
    lo: np.ndarray
    hi: np.ndarray
    cell_width: np.ndarray
    domain: np.ndarray
    boxes: int = 0
    time: float = 0.0
    reason: str = ""
    escape: np.ndarray | None = None
    tube_lo: np.ndarray | None = None
    tube_hi: np.ndarray | None = None
    round_cells: list[int] = field(default_factory=list)
    free: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    initial_state: np.ndarray | None = None
    violation_step: int | None = None

    @property
    def n_cells(self) -> int:
        """Number of cells reached."""
        return int(self.lo.shape[0])

    def contains(self, X) -> np.ndarray:
        """Whether every row of ``X`` lies in the union of the cells (clipped)."""
        X = np.atleast_2d(np.asarray(X, dtype=np.float64)).copy()
        X[:, self.free] = 0.0
        keys = np.unique(_keys(self.lo + self.cell_width / 2, self.cell_width))
        # A point on a cell face belongs to both cells: test the neighbours below too.
        out = np.zeros(X.shape[0], dtype=bool)
        idx = np.floor(X / self.cell_width)
        for shift in range(16):
            offs = np.array([(shift >> d) & 1 for d in range(4)], dtype=np.float64)
            cand = idx - offs
            c_lo = cand * self.cell_width
            ok = np.all((X >= c_lo) & (X <= c_lo + self.cell_width), axis=1)
            ok &= np.all(np.abs(cand) < _OFFSET - 1, axis=1)
            out[ok] |= np.isin(_index_keys(cand[ok]), keys)
        clip = np.all((X >= self.lo.min(axis=0)) & (X <= self.hi.max(axis=0)), axis=1)
        return out & clip


def _pow2_floor(w: np.ndarray) -> np.ndarray:
    return 2.0 ** np.floor(np.log2(w))


_OFFSET = 2 ** 14  # cell indices are shifted by this to make non-negative key digits


def _index_keys(idx: np.ndarray) -> np.ndarray:
    """One int64 per cell of integer indices ``idx`` (n, 4), |index| < 2**14 (60 bits)."""
    i = idx.astype(np.int64) + _OFFSET
    return ((i[:, 0] * (2 * _OFFSET) + i[:, 1]) * (2 * _OFFSET) + i[:, 2]) * (2 * _OFFSET) \
        + i[:, 3]


def _keys(centers: np.ndarray, width: np.ndarray) -> np.ndarray:
    return _index_keys(np.floor(centers / width))


def _key_index(keys: np.ndarray) -> np.ndarray:
    k = keys.astype(np.int64)
    out = np.empty((k.size, 4), dtype=np.int64)
    for d in (3, 2, 1, 0):
        out[:, d] = k % (2 * _OFFSET) - _OFFSET
        k = k // (2 * _OFFSET)
    return out


class _BoxPolicy:
    """Sound bounds of the actions a :class:`TreePolicy` takes on boxes of states."""

    def __init__(self, policy: TreePolicy):
        self.policy = policy
        self.orders = []
        for tree in policy.trees:
            order, stack = [], [0]
            while stack:  # parents before children
                k = stack.pop()
                order.append(k)
                if tree.left[k] >= 0:
                    stack.extend((int(tree.left[k]), int(tree.left[k]) + 1))
            self.orders.append(order)

    def actions(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """``possible[i, a]``: whether the policy may take action ``a`` somewhere in box i."""
        n = lo.shape[0]
        pol = self.policy
        c, r = (lo + hi) / 2, (hi - lo) / 2
        mag = np.maximum(np.abs(lo), np.abs(hi))
        s_lo = np.tile(pol.offset, (n, 1)).astype(np.float64)
        s_hi = s_lo.copy()
        s_mag = np.tile(np.abs(pol.offset), (n, 1)).astype(np.float64)
        for k, (tree, order) in enumerate(zip(pol.trees, self.orders, strict=True)):
            reach = np.zeros((n, tree.n_nodes), dtype=bool)
            reach[:, 0] = True
            for node in order:
                left = tree.left[node]
                if left < 0:
                    continue
                w = tree.coef[node]
                proj_c, proj_r = c @ w, r @ np.abs(w)
                slack = (_CUT_SLACK + OBS_ROUNDING) * (mag @ np.abs(w)
                                                        + abs(tree.threshold[node])) + 1e-300
                thr = tree.threshold[node]
                on = reach[:, node]
                reach[:, left] |= on & (proj_c - proj_r - slack <= thr)
                reach[:, left + 1] |= on & (proj_c + proj_r + slack > thr)
            leaves = np.flatnonzero(tree.left < 0)
            # The tree's value on each reachable leaf, as an interval over the box.
            val = np.broadcast_to(tree.value[leaves], (n, leaves.size)).astype(np.float64)
            v_lo, v_hi = val.copy(), val.copy()
            v_mag = np.abs(val)
            if tree.slope is not None:
                S = tree.slope[leaves]  # (L, d)
                sc, sr = c @ S.T, r @ np.abs(S).T
                v_lo, v_hi = v_lo + sc - sr, v_hi + sc + sr
                v_mag = v_mag + mag @ np.abs(S).T
            ok = reach[:, leaves]
            for a in range(pol.n_actions):
                wa = pol.weight[a, k]
                lo_a, hi_a = (wa * v_lo, wa * v_hi) if wa >= 0 else (wa * v_hi, wa * v_lo)
                s_lo[:, a] += np.where(ok, lo_a, np.inf).min(axis=1)
                s_hi[:, a] += np.where(ok, hi_a, -np.inf).max(axis=1)
                s_mag[:, a] += np.where(ok, abs(wa) * v_mag, 0.0).max(axis=1)
        slack = _CUT_SLACK * (s_mag + 1e-300)
        s_lo, s_hi = s_lo - slack, s_hi + slack
        # Action a is impossible only when some other action's score surely beats it.
        best_lo = s_lo.max(axis=1, keepdims=True)
        return s_hi >= best_lo


class _Step:
    """Interval images of boxes under gymnasium's real CartPole step."""

    def __init__(self, env=None):
        A, B, forces = cartpole_linear(env)
        self.A, self.B, self.forces = A, B, forces
        self.absA = np.abs(A)
        self.remainder = CartPoleRemainder(A, B, env)

    def image(self, lo: np.ndarray, hi: np.ndarray, action: int):
        c, r = (lo + hi) / 2, (hi - lo) / 2
        F = self.forces[action]
        center = c @ self.A.T + F * self.B
        radius = r @ self.absA.T
        pad = _PRODUCT_PAD * (np.maximum(np.abs(lo), np.abs(hi)) @ self.absA.T
                              + abs(F) * np.abs(self.B)) + 1e-300
        # (lo + hi) / 2 and (hi - lo) / 2 may round: c +- r covers [lo, hi] up to an ulp of the
        # magnitudes, inside the pad.
        rl, rh = self.remainder.bounds(lo, hi, np.full(lo.shape[0], F))
        new_lo = _down(_down(center - radius - pad) + rl)
        new_hi = _up(_up(center + radius + pad) + rh)
        return new_lo, new_hi


def _check_box(name: str, box, d: int = 4) -> np.ndarray:
    box = np.asarray(box, dtype=np.float64)
    if box.shape != (d, 2) or not np.all(np.isfinite(box)) or np.any(box[:, 0] > box[:, 1]):
        raise ValueError(f"{name} must be a finite array of shape ({d}, 2) with low <= high, "
                         f"got {box.tolist() if box.size <= 16 else box.shape}")
    return box


def _default_domain(policy, init: np.ndarray, bound: float, angle: int, env) -> np.ndarray:
    """A grid domain from sampled rollouts of the real step: twice their range."""
    from .real import _cartpole_env

    env = _cartpole_env(env)
    step = _Step(env)
    rng = np.random.default_rng(0)
    X = rng.uniform(init[:, 0], init[:, 1], size=(1000, 4))
    lo, hi = X.min(0), X.max(0)
    for _ in range(200):
        a = np.asarray(_acts(policy, X.astype(np.float32).astype(np.float64)))
        nxt = np.empty_like(X)
        for act in (0, 1):
            m = a == act
            if m.any():
                nxt[m] = step.image(X[m], X[m], act)[0]
        X = nxt[np.abs(nxt[:, angle]) <= bound]
        if X.shape[0] == 0:
            break
        lo, hi = np.minimum(lo, X.min(0)), np.maximum(hi, X.max(0))
    center, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, init[:, 1] - init[:, 0])
    dom = np.column_stack([center - 2 * half, center + 2 * half])
    dom[angle] = (-bound, bound)
    return dom


def _acts(policy, X):
    from .policy import policy_greedy_actions

    return policy_greedy_actions(policy, X)


def cartpole_invariant(policy, init_box=None, bound: float = 0.1, angle_index: int = 2, *,
                       cell=None, domain=None, steps: int = 10, max_splits: int = 6,
                       max_cells: int = 200_000, max_rounds: int = 10_000,
                       max_boxes: int = 400_000, timeout: float = 300.0,
                       keep_tube: bool = False, falsify_samples: int = 2000, env=None,
                       progress: bool = False) -> CellInvariantResult:
    """Search an inductive invariant of ``|x[angle_index]| <= bound`` on CartPole's real step.

    See the module docstring for the method and why its verdicts are sound.

    Parameters
    ----------
    policy : TreePolicy or fitted model
        A two-action CartPole policy (:func:`~sklearn_qbsp.verify.as_policy`).
    init_box : array-like of shape (4, 2) or None, default=None
        Initial states; None is ``[-0.05, 0.05]^4``.
    bound : float, default=0.1
        The safe band of the angle.
    angle_index : int, default=2
        The bounded coordinate.
    cell : array-like of shape (4,) or None, default=None
        Cell widths, rounded down to powers of two; None: an eighth of the initial box's
        sides (at most ``bound / 8`` in the angle).
    domain : array-like of shape (4, 2) or None, default=None
        The box the grid covers (the angle's row is clipped to the safe band); a cell image
        leaving it stops the search. None: twice the range of 1,000 sampled rollouts of 200
        steps.
    steps : int, default=10
        Steps each cell is pushed forward before its image is snapped to cells.
    max_splits : int, default=6
        Bisections of a box on which the policy may take either action, per step.
    max_cells, max_rounds : int
        Budgets: cells known, rounds.
    max_boxes : int, default=400_000
        Boxes carried from one step to the next; above it they are merged into the cells
        that cover them (sound, coarser).
    timeout : float, default=300.0
        Seconds, checked after every step of a round: the step in progress, and the
        falsifying rollouts after an escape, finish first.
    keep_tube : bool, default=False
        With an invariant, keep every intermediate box (:attr:`CellInvariantResult.tube_lo`).
    falsify_samples : int, default=2000
        When a box leaves the safe band, rollouts from the initial box (and its corners) of
        gymnasium's CartPole looking for a real violation (``status="counterexample"``).
    env : gymnasium CartPoleEnv or None
        Where to read the constants.
    progress : bool, default=False
        Print a line per round to stderr.

    Returns
    -------
    result : CellInvariantResult
    """
    start = time.perf_counter()
    if not isinstance(policy, TreePolicy):
        policy = as_policy(policy)
    if (policy.n_features, policy.n_actions) != (4, 2):
        raise ValueError("cartpole_invariant needs a CartPole policy of 4 features and 2 "
                         f"actions, got {policy.n_features} and {policy.n_actions}")
    init = _check_box("init_box", [[-0.05, 0.05]] * 4 if init_box is None else init_box)
    if angle_index not in range(4):
        raise ValueError(f"angle_index must be in 0..3, got {angle_index!r}")
    if not (np.isfinite(bound) and bound > 0):
        raise ValueError(f"bound must be a finite number > 0, got {bound!r}")
    if np.any(np.abs(init[angle_index]) > bound):
        raise ValueError("the initial box leaves the safe band")
    for name, v in (("steps", steps), ("max_cells", max_cells), ("max_rounds", max_rounds)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if int(max_splits) != max_splits or max_splits < 0:
        raise ValueError(f"max_splits must be an integer >= 0, got {max_splits!r}")
    if not (np.isfinite(timeout) and timeout > 0):
        raise ValueError(f"timeout must be a finite number > 0, got {timeout!r}")
    if cell is None:
        width = (init[:, 1] - init[:, 0]) / 8
        width[angle_index] = min(width[angle_index], bound / 8)
        width = np.where(width > 0, width, bound / 8)
    else:
        width = np.asarray(cell, dtype=np.float64)
        if width.shape != (4,) or not np.all(np.isfinite(width) & (width > 0)):
            raise ValueError(f"cell must be 4 finite widths > 0, got {cell!r}")
    width = _pow2_floor(width)
    dom = (_default_domain(policy, init, bound, angle_index, env) if domain is None
           else _check_box("domain", domain).copy())
    dom[angle_index] = (max(dom[angle_index, 0], -bound), min(dom[angle_index, 1], bound))
    if np.any(np.abs(dom).max(axis=1) / width >= _OFFSET - 2) and not np.isinf(dom).any():
        raise ValueError(f"the domain spans more than {_OFFSET - 2} cells from 0 in some "
                         "coordinate: widen cell or narrow domain")
    if np.any(init[:, 0] < dom[:, 0]) or np.any(init[:, 1] > dom[:, 1]):
        raise ValueError("the initial box must lie within the domain")
    step = _Step(env)
    acts = _BoxPolicy(policy)
    # A coordinate no cut, no affine leaf and no other coordinate's step reads (CartPole's
    # cart position) is left out: the set found is then unbounded along it.
    used = np.zeros(4, dtype=bool)
    for tree in policy.trees:
        inner = tree.left >= 0
        used |= np.any(tree.coef[inner] != 0, axis=0)
        if tree.slope is not None:
            used |= np.any(tree.slope[~inner] != 0, axis=0)
    used[angle_index] = True
    # The remainder of the velocities reads the angle and its rate only (real.py).
    reads = (step.A - np.diag(np.diag(step.A))) != 0
    reads[[1, 3]] |= np.isin(np.arange(4), [2, 3])
    while True:
        grown = used | np.any(reads[used], axis=0)
        if np.array_equal(grown, used):
            break
        used = grown
    free = np.flatnonzero(~used)
    if free.size:
        dom[free] = (-np.inf, np.inf)
        init = init.copy()
        init[free] = 0.0
    band = np.array([-bound, bound])

    def cells_of(lo, hi):
        """Keys of every cell meeting one of the boxes (cell bounds are exact floats)."""
        i_lo = np.floor(lo / width)
        i_hi = np.floor(hi / width)
        counts = (i_hi - i_lo + 1).astype(np.int64)
        out = []
        # Enumerate the index offsets per box in a vectorised product.
        m = counts.max(axis=0)
        grids = np.stack(np.meshgrid(*[np.arange(v) for v in m], indexing="ij"),
                         -1).reshape(-1, 4)
        for off in np.array_split(grids, max(1, grids.shape[0] // 64)):
            cand = i_lo[:, None, :] + off[None, :, :]
            ok = np.all(off[None, :, :] < counts[:, None, :], axis=2)
            out.append(_index_keys(cand[ok]))
        return np.unique(np.concatenate(out)) if out else np.zeros(0, dtype=np.int64)

    def cell_boxes(keys):
        idx = _key_index(keys).astype(np.float64)
        lo, hi = idx * width, (idx + 1) * width
        lo[:, angle_index] = np.maximum(lo[:, angle_index], -bound)
        hi[:, angle_index] = np.minimum(hi[:, angle_index], bound)
        return lo, hi

    def escaped(lo, hi):
        bad = np.any((lo < dom[:, 0]) | (hi > dom[:, 1]), axis=1)
        return bad

    known = cells_of(init[:, 0][None], init[:, 1][None])
    frontier = known
    result = CellInvariantResult("unknown", 0, steps, 0, *cell_boxes(known), width, dom,
                                 free=free)
    tube_lo, tube_hi = [], []
    n_boxes = 0
    deadline = start + timeout
    while True:
        if result.rounds >= max_rounds:
            result.reason = f"max_rounds={max_rounds} reached"
            break
        lo, hi = cell_boxes(frontier)
        stop = None
        for s in range(steps):
            if keep_tube:
                tube_lo.append(lo), tube_hi.append(hi)
            possible = acts.actions(lo, hi)
            for _ in range(max_splits):
                both = possible.all(axis=1)
                if not both.any() or lo.shape[0] > 4_000_000:
                    break
                bl, bh = lo[both], hi[both]
                dim = np.argmax((bh - bl) / width, axis=1)
                rows = np.arange(bl.shape[0])
                mid = (bl[rows, dim] + bh[rows, dim]) / 2
                l2, h2 = bl.copy(), bh.copy()
                bh = bh.copy()
                bh[rows, dim] = mid
                l2[rows, dim] = mid
                lo = np.concatenate([lo[~both], bl, l2])
                hi = np.concatenate([hi[~both], bh, h2])
                possible = np.concatenate([possible[~both], acts.actions(bl, bh),
                                           acts.actions(l2, h2)])
            images = [step.image(lo[possible[:, a]], hi[possible[:, a]], a) for a in (0, 1)]
            n_boxes += int(possible.sum())
            lo = np.concatenate([im[0] for im in images])
            hi = np.concatenate([im[1] for im in images])
            if free.size:  # nothing depends on a free coordinate: keep it a point
                lo[:, free] = hi[:, free] = 0.0
            unsafe = (lo[:, angle_index] < band[0]) | (hi[:, angle_index] > band[1])
            out = escaped(lo, hi)
            if unsafe.any() or out.any():
                j = int(np.flatnonzero(unsafe if unsafe.any() else out)[0])
                what = "the safe band" if unsafe.any() else "the domain"
                stop = (f"round {result.rounds + 1}, step {s + 1}: a box left {what}",
                        np.array([lo[j], hi[j]]))
                break
            if time.perf_counter() > deadline:
                stop = ("timeout", None)
                break
            if s + 1 < steps and lo.shape[0] > max_boxes:
                # Too many boxes: merge them into the cells covering them (a superset).
                lo, hi = cell_boxes(cells_of(lo, hi))
        if stop is not None:
            result.reason, result.escape = stop
            break
        new = np.setdiff1d(cells_of(lo, hi), known, assume_unique=True)
        result.rounds += 1
        result.proved_horizon = result.rounds * steps
        known = np.union1d(known, new)
        result.round_cells.append(int(known.size))
        if progress:
            print(f"[invariant] round {result.rounds}: {new.size} new cells, {known.size} "
                  f"known, {n_boxes} boxes, {time.perf_counter() - start:.1f} s",
                  file=sys.stderr, flush=True)
        if new.size == 0:
            result.status, result.proved_horizon = "invariant", float("inf")
            break
        if known.size > max_cells:
            result.reason = f"max_cells={max_cells} exceeded"
            break
        frontier = new
    if result.escape is not None and "safe band" in result.reason:
        _falsify(result, policy, init, bound, angle_index, env, falsify_samples)
    if result.status == "unknown" and result.rounds > 0:
        result.status = "horizon"
    result.lo, result.hi = cell_boxes(known)
    if keep_tube and result.status == "invariant":
        result.tube_lo, result.tube_hi = np.concatenate(tube_lo), np.concatenate(tube_hi)
    result.boxes = n_boxes
    result.time = time.perf_counter() - start
    return result


def _falsify(result: CellInvariantResult, policy, init, bound, angle, env, n: int) -> None:
    """Look for a real violation by rollouts; a hit is replayed in gymnasium itself."""
    from .real import cartpole_rollout

    if n <= 0:
        return
    horizon = max(500, 2 * int(result.rounds + 1) * result.steps)
    step = _Step(env)
    rng = np.random.default_rng(0)
    corners = np.array([[init[d, (c >> d) & 1] for d in range(4)] for c in range(16)])
    X0 = np.concatenate([corners, rng.uniform(init[:, 0], init[:, 1], size=(n, 4))])
    X, first = X0.copy(), np.full(X0.shape[0], -1)
    for t in range(horizon):
        a = policy.act(X.astype(np.float32).astype(np.float64))
        nxt = np.empty_like(X)
        for act in (0, 1):
            m = a == act
            if m.any():
                nxt[m] = (step.image(X[m], X[m], act)[0] + step.image(X[m], X[m], act)[1]) / 2
        X = nxt
        first[(np.abs(X[:, angle]) > bound) & (first < 0)] = t + 1
        if (first > 0).any():
            break
    for i in np.flatnonzero(first > 0):
        traj = cartpole_rollout(policy, X0[i], int(first[i]) + 2, env)[0]
        broken = np.flatnonzero(np.abs(traj[:, angle]) > bound)
        if broken.size:
            result.status = "counterexample"
            result.initial_state, result.violation_step = X0[i], int(broken[0])
            return
