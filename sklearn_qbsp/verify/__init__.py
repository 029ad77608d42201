"""Formal verification of tree policies in linear real arithmetic.

Needs the ``verify`` extra (``pip install sklearn-qbsp[verify]``: z3-solver). A fitted Q-BSP
tree, forest or dueling model, or a scikit-learn decision tree, becomes a :class:`TreePolicy`
(:func:`as_policy`) whose cuts are linear inequalities and whose action is the argmax of its
action scores, ties to the lowest action as :func:`numpy.argmax` breaks them. Leaves may be
constant or affine in the state (:attr:`LinearTree.slope`); every method below decides the
same exact question for both.
:func:`bounded_safety` proves a bound on one coordinate of the linear closed loop
``x' = A x + B u`` up to a horizon, or finds a replayable counterexample: by default over the
loop's affine pieces (:mod:`sklearn_qbsp.verify.paths`), or by one Z3 encoding
(``method="smt"``). :func:`verification_time_curve` times it per horizon;
:func:`inductive_invariant` proves the bound for every horizon from an invariant set and
:func:`find_invariant` searches for one. :func:`cartpole_linear` is CartPole's linearised
Euler step.

Proofs about the real environments: ``bounded_safety(..., dynamics="cartpole")`` encloses
gymnasium's CartPole step by ``A x + B u`` plus a rigorous remainder
(:class:`~sklearn_qbsp.verify.real.CartPoleRemainder`), and :func:`mountain_car_reach` proves
that Mountain Car reaches its goal on its real step; their counterexamples replay in
gymnasium (:func:`cartpole_rollout`, :func:`mountain_car_rollout`); :func:`cartpole_falsify`
samples starts to refute CartPole's property quickly. :func:`cartpole_invariant`
proves CartPole's property for every horizon on the real step, from an inductive invariant of
grid cells (:mod:`sklearn_qbsp.verify.invariant`), or to the horizon its search reached.
:data:`PRESETS` holds the property and dynamics of each environment's students, as
``qbsp verify`` applies them.
"""

from .dynamics import ReachBounds, cartpole_linear, sampled_violation, simulate
from .encode import PolicyEncoder, StepEncoding
from .invariant import CellInvariantResult, cartpole_invariant
from .policy import LinearTree, TreePolicy, as_policy, policy_greedy_actions
from .presets import PRESETS, Preset
from .reach import ReachResult, mountain_car_reach, mountain_car_rollout
from .real import CartPoleRemainder, cartpole_falsify, cartpole_rollout
from .safety import (
    InvariantResult,
    InvariantSearch,
    SafetyResult,
    bounded_safety,
    find_invariant,
    inductive_invariant,
    template_directions,
    verification_time_curve,
)

__all__ = [
    "PRESETS",
    "CartPoleRemainder",
    "CellInvariantResult",
    "InvariantResult",
    "InvariantSearch",
    "LinearTree",
    "PolicyEncoder",
    "Preset",
    "ReachBounds",
    "ReachResult",
    "SafetyResult",
    "StepEncoding",
    "TreePolicy",
    "as_policy",
    "bounded_safety",
    "cartpole_falsify",
    "cartpole_invariant",
    "cartpole_linear",
    "cartpole_rollout",
    "find_invariant",
    "inductive_invariant",
    "mountain_car_reach",
    "mountain_car_rollout",
    "policy_greedy_actions",
    "sampled_violation",
    "simulate",
    "template_directions",
    "verification_time_curve",
]
