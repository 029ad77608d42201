"""Exact linear-real-arithmetic encodings of a tree policy, pruned by interval bounds.

Every float of the policy (cut coefficients and thresholds, leaf values, score weights) is read
as the exact rational it stores, so the encoding decides the action exactly as the policy's
arithmetic would with no rounding; the model's own float evaluation differs only for states
within rounding distance of a cut or of a tie between actions.

One step encodes each tree by Booleans, not nested ``If`` terms: ``c_k <=> coef_k . x <=
threshold_k`` for every cut and ``r_child <=> r_k and (not) c_k`` for reaching a node, so the
size is linear in the number of nodes. Given a box that contains every state the step can
see, a cut whose linear form lies on one side of its threshold over the whole box is not
encoded and its other subtree is dropped, and an action that cannot win within the box gets
no literal at all.

Affine leaves (:attr:`~sklearn_qbsp.verify.LinearTree.slope`) are encoded exactly too: the
tree's value is a real term equal to the leaf's ``value + slope . x`` under the leaf's literal,
so the scores are linear terms in the state and the argmax is the same comparisons, with the
lowest-index tie rule, as for constant leaves.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import z3

from .policy import TreePolicy

#: Relative slack of the float interval test; far above the rounding error of a short sum.
_SLACK = 1e-9


def exact(value) -> Fraction:
    """The exact rational value of a float (or of an int or Fraction)."""
    return Fraction(value)


def rational(value) -> Fraction:
    """The rational of smallest denominator (searched by powers of ten) that rounds to the
    float ``value``: ``0.02`` is ``1/50``, and a float computed from a rational formula with
    small terms gives back that rational. Fractions are returned unchanged."""
    if isinstance(value, Fraction):
        return value
    target = float(value)
    whole = Fraction(target)
    for digits in range(1, 18):
        q = whole.limit_denominator(10**digits)
        if float(q) == target:
            return q
    return whole


def z3_value(value) -> z3.RatNumRef:
    """A Z3 real numeral equal to the exact value of a float, int or Fraction."""
    q = Fraction(value)
    return z3.RealVal(f"{q.numerator}/{q.denominator}")


def linear(terms: Sequence[tuple[int, Fraction]], x: Sequence[z3.ArithRef]) -> z3.ArithRef:
    """``sum_j c_j * x[j]`` over the ``(j, c_j)`` of ``terms``."""
    if not terms:
        return z3.RealVal(0)
    return z3.Sum([z3_value(c) * x[j] for j, c in terms])


@dataclass
class StepEncoding:
    """The policy at one state: constraints and the literal of every action it may take.

    Attributes
    ----------
    constraints : list of z3.BoolRef
        Assertions that define the literals.
    actions : dict of int to z3.BoolRef
        For each action the policy can take within the box, a literal true exactly when it
        takes it; actions missing from the dict are never taken there.
    n_leaves : int
        Leaves kept over all trees after the interval pruning.
    """

    constraints: list
    actions: dict
    n_leaves: int


class PolicyEncoder:
    """Encodes a :class:`TreePolicy` at symbolic states.

    Parameters
    ----------
    policy : TreePolicy
        The policy.
    """

    def __init__(self, policy: TreePolicy):
        self.policy = policy
        self._terms = []
        self._threshold = []
        self._value = []
        self._slope = []
        for tree in policy.trees:
            self._terms.append(_sparse(tree.coef))
            self._threshold.append([exact(t) for t in tree.threshold])
            self._value.append([exact(v) for v in tree.value])
            self._slope.append(None if tree.slope is None else _sparse(tree.slope))
        self._weight = [[exact(w) for w in row] for row in policy.weight]
        self._offset = [exact(o) for o in policy.offset]

    def leaves(self, x: Sequence[Fraction]) -> list[int]:
        """Leaf of every tree reached by the exact state ``x``."""
        out = []
        for terms, threshold, tree in zip(self._terms, self._threshold, self.policy.trees,
                                          strict=True):
            k = 0
            while tree.left[k] >= 0:
                proj = sum((c * x[j] for j, c in terms[k]), Fraction(0))
                k = int(tree.left[k]) + (proj > threshold[k])
            out.append(k)
        return out

    def _exact_value(self, i: int, leaf: int, x: Sequence[Fraction] | None) -> Fraction:
        """Exact value of leaf ``leaf`` of tree ``i`` at the exact state ``x``."""
        if self._slope[i] is None:
            return self._value[i][leaf]
        if x is None:
            raise ValueError("a policy with affine leaves needs the state")
        return self._value[i][leaf] + sum((c * x[j] for j, c in self._slope[i][leaf]),
                                          Fraction(0))

    def _value_term(self, i: int, leaf: int, x: Sequence[z3.ArithRef]) -> z3.ArithRef:
        """Value of leaf ``leaf`` of tree ``i`` at the symbolic state ``x``, a linear term."""
        value = z3_value(self._value[i][leaf])
        return value if self._slope[i] is None else value + linear(self._slope[i][leaf], x)

    def scores(self, leaves: Sequence[int], x: Sequence[Fraction] | None = None
               ) -> list[Fraction]:
        """Exact action scores when tree ``i`` sits in leaf ``leaves[i]``, at the exact state
        ``x`` (needed with affine leaves only)."""
        values = [self._exact_value(i, leaf, x) for i, leaf in enumerate(leaves)]
        return [o + sum((w * v for w, v in zip(row, values, strict=True)), Fraction(0))
                for o, row in zip(self._offset, self._weight, strict=True)]

    def score_terms(self, leaves: Sequence[int], x: Sequence[z3.ArithRef]) -> list:
        """The action scores as Z3 terms at the symbolic state ``x``, the trees in
        ``leaves``."""
        values = [self._value_term(i, leaf, x) for i, leaf in enumerate(leaves)]
        return self._score_terms(values)

    def _score_terms(self, values: list) -> list:
        return [z3_value(o) + z3.Sum([z3_value(w) * v for w, v in zip(row, values, strict=True)
                                      if w != 0] or [z3.RealVal(0)])
                for o, row in zip(self._offset, self._weight, strict=True)]

    @staticmethod
    def wins(score: Sequence, a: int) -> list:
        """The comparisons under which action ``a`` is the argmax of ``score``, ties to the
        lowest index: strictly above every lower action, at least every higher one."""
        return ([score[a] > score[b] for b in range(a)]
                + [score[a] >= score[b] for b in range(a + 1, len(score))])

    def action(self, leaves: Sequence[int], x: Sequence[Fraction] | None = None) -> int:
        """Greedy action, ties to the lowest index, when the trees sit in ``leaves``, at the
        exact state ``x`` (needed with affine leaves only)."""
        scores = self.scores(leaves, x)
        return scores.index(max(scores))

    def act(self, x: Sequence[Fraction]) -> int:
        """Greedy action at the exact state ``x``."""
        return self.action(self.leaves(x), x)

    def _side(self, tree: int, node: int, lo: np.ndarray, hi: np.ndarray) -> int:
        """-1 when every state of the box goes left at ``node``, 1 when every one goes right,
        0 when the box straddles the cut (a float interval test with a safe slack)."""
        low = high = 0.0
        low_mag = high_mag = 0.0
        for j, c in self._terms[tree][node]:
            a, b = float(c) * lo[j], float(c) * hi[j]
            low, high = low + min(a, b), high + max(a, b)
            low_mag, high_mag = low_mag + abs(min(a, b)), high_mag + abs(max(a, b))
        threshold = float(self._threshold[tree][node])
        if high + _SLACK * (high_mag + abs(threshold)) <= threshold:
            return -1
        if low - _SLACK * (low_mag + abs(threshold)) > threshold:
            return 1
        return 0

    def _tree(self, i: int, x, lo, hi, tag: str, constraints: list) -> dict[int, z3.BoolRef]:
        """The leaves of tree ``i`` reachable within the box, each with its literal."""
        left = self.policy.trees[i].left
        reach: dict[int, z3.BoolRef] = {0: z3.BoolVal(True)}
        leaves = {}
        stack = [0]
        while stack:
            k = stack.pop()
            r = reach.pop(k)
            if left[k] < 0:
                leaves[k] = r
                continue
            side = self._side(i, k, lo, hi)
            if side:
                reach[int(left[k]) + (side > 0)] = r
                stack.append(int(left[k]) + (side > 0))
                continue
            c = z3.Bool(f"{tag}_c{i}_{k}")
            constraints.append(c == (linear(self._terms[i][k], x)
                                     <= z3_value(self._threshold[i][k])))
            for child, literal in ((int(left[k]), c), (int(left[k]) + 1, z3.Not(c))):
                if z3.is_true(r):
                    reach[child] = literal
                else:
                    reach[child] = z3.Bool(f"{tag}_r{i}_{child}")
                    constraints.append(reach[child] == z3.And(r, literal))
                stack.append(child)
        return leaves

    def encode(self, x: Sequence[z3.ArithRef], lo, hi, tag: str) -> StepEncoding:
        """The policy's action at the symbolic state ``x``, known to lie in ``[lo, hi]``.

        Parameters
        ----------
        x : sequence of z3.ArithRef
            The state, one real term per feature.
        lo, hi : array-like of shape (n_features,)
            A box that contains every value ``x`` can take (``-inf``/``inf`` allowed).
        tag : str
            Unique prefix of the Boolean names of this step.

        Returns
        -------
        step : StepEncoding
        """
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        constraints: list = []
        trees = [self._tree(i, x, lo, hi, tag, constraints)
                 for i in range(len(self.policy.trees))]
        n_leaves = sum(len(t) for t in trees)
        if len(trees) == 1 and not self.policy.affine:
            return StepEncoding(constraints, self._by_leaves(trees[0], tag, constraints),
                                n_leaves)
        return StepEncoding(constraints, self._by_scores(trees, x, lo, hi, tag, constraints),
                            n_leaves)

    def _by_leaves(self, leaves: dict, tag: str, constraints: list) -> dict:
        """One tree: an action's literal is the disjunction of its leaves' literals."""
        by_action: dict[int, list] = {}
        for leaf, literal in leaves.items():
            by_action.setdefault(self.action([leaf]), []).append(literal)
        if len(by_action) == 1:
            return {a: z3.BoolVal(True) for a in by_action}
        out = {}
        for a, literals in by_action.items():
            out[a] = z3.Bool(f"{tag}_a{a}")
            constraints.append(out[a] == z3.Or(literals))
        return out

    def _range(self, i: int, leaf: int, lo: np.ndarray, hi: np.ndarray):
        """Exact ``(min, max)`` of leaf ``leaf``'s value over the box, None when unbounded."""
        low = high = self._value[i][leaf]
        for j, c in (self._slope[i][leaf] if self._slope[i] is not None else ()):
            if not (np.isfinite(lo[j]) and np.isfinite(hi[j])):
                return None
            a, b = c * exact(lo[j]), c * exact(hi[j])
            low, high = low + min(a, b), high + max(a, b)
        return low, high

    def _by_scores(self, trees: list[dict], x, lo, hi, tag: str, constraints: list) -> dict:
        """Several trees (or none), or affine leaves: real tree values, linear scores, and
        the argmax."""
        values, ranges = [], []
        for i, leaves in enumerate(trees):
            leaf_ranges = [self._range(i, leaf, lo, hi) for leaf in leaves]
            ranges.append(None if None in leaf_ranges else
                          (min(r[0] for r in leaf_ranges), max(r[1] for r in leaf_ranges)))
            leaf_values = {leaf: self._value_term(i, leaf, x) for leaf in leaves}
            if len(leaves) == 1:
                values.append(next(iter(leaf_values.values())))
                continue
            v = z3.Real(f"{tag}_v{i}")
            values.append(v)
            constraints.extend(z3.Implies(literal, v == leaf_values[leaf])
                               for leaf, literal in leaves.items())
            constraints.append(z3.Or(list(leaves.values())))
        n_actions = self.policy.n_actions
        possible = list(range(n_actions))
        if None not in ranges:  # the box bounds every score: drop actions that cannot win
            low, high = [], []
            for o, row in zip(self._offset, self._weight, strict=True):
                low.append(o + sum((w * (lo_v if w > 0 else hi_v)
                                    for w, (lo_v, hi_v) in zip(row, ranges, strict=True)),
                                   Fraction(0)))
                high.append(o + sum((w * (hi_v if w > 0 else lo_v)
                                     for w, (lo_v, hi_v) in zip(row, ranges, strict=True)),
                                    Fraction(0)))
            possible = [a for a in possible
                        if not any(low[b] >= high[a] for b in range(a))
                        and not any(low[b] > high[a] for b in range(a + 1, n_actions))]
        if len(possible) == 1:
            return {possible[0]: z3.BoolVal(True)}
        score = self._score_terms(values)
        out = {}
        for a in possible:
            out[a] = z3.Bool(f"{tag}_a{a}")
            constraints.append(out[a] == z3.And(self.wins(score, a)))
        return out


def _sparse(rows: np.ndarray) -> list[list[tuple[int, Fraction]]]:
    """The nonzero ``(j, exact(c))`` of every row."""
    return [[(int(j), exact(c)) for j, c in enumerate(row) if c != 0.0] for row in rows]
