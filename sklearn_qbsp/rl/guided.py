"""Verification-guided distillation: the verifier's counterexamples, labelled by the oracle,
fed back into the student until its property is proved (``distill(..., verify=...)``)."""

from __future__ import annotations

import copy
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import NamedTuple

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin

#: Short names of the verification presets, as ``distill(..., verify="cartpole")`` takes them.
PRESET_ALIASES = {"cartpole": "CartPole-v1", "mountaincar": "MountainCar-v0"}

#: How a guided run ended: a proof at the goal's horizon, or the budget spent without one.
#: (An inductive invariant, a third ending, is not searched: the real step's grid-cell search,
#: :func:`~sklearn_qbsp.verify.cartpole_invariant`, has found none for a distilled student.)
STATUSES = ("proved", "budget")


@dataclass(frozen=True)
class VerifyGoal:
    """What :func:`~sklearn_qbsp.rl.distill` proves of its student, and with what budget.

    Parameters
    ----------
    preset : str or None, default=None
        A key of :data:`sklearn_qbsp.verify.PRESETS` (``"CartPole-v1"``) or its short name
        (``"cartpole"``, ``"mountaincar"``); None: the preset of the distilled environment.
    horizon : int or None, default=None
        Steps the property must hold for; None: the preset's default.
    dynamics : str or None, default=None
        The dynamics the property is checked on (``"cartpole"`` or ``"linear"`` for
        CartPole); None: the preset's real dynamics.
    timeout : float, default=60.0
        Seconds for each verification call; a call that runs out ends the run (no
        counterexample to learn from).
    max_rounds : int, default=5
        Refits at most, each on one counterexample (round 0 verifies the distilled student
        as it is).
    max_seconds : float or None, default=None
        Seconds for the whole guided phase; checked before each refit.
    perturbations : int, default=8
        Oracle rollouts from perturbed copies of each counterexample's initial state, besides
        the one from the state itself.
    perturbation : float, default=0.01
        Standard deviation of the perturbations, in the state's units (for Mountain Car the
        position alone is perturbed: its initial states have velocity 0).
    weight : float, default=1.0
        The states a round adds weigh together as much as ``weight`` DAgger batches: a
        counterexample and its rollouts are a few hundred states among tens of thousands,
        and at the batches' mean weight of one they would move no cut of the trees.
    screen : bool, default=True
        When the iterate with the best return has a counterexample, first check the loop's
        other iterates, best return first, and return the first one proved; refit only if
        none is. An iterate the loop made keeps the return it was measured at, while a
        refit is one more draw of the iterates' swing, which on Mountain Car development
        seeds mostly cost return (user guide, *Verification-guided distillation*).
    samples : int, default=0
        Before each verification (and each screened iterate's), roll the student out from
        this many initial states sampled from the property's initial set, in the real
        environment (:func:`~sklearn_qbsp.verify.cartpole_falsify`); when some break the
        property within ``sample_horizon`` steps, the round learns from those starts
        instead of calling the verifier. 0: no sampling. Only presets with a sampler
        (:attr:`~sklearn_qbsp.verify.Preset.falsify`: CartPole-v1) take it.
    sample_horizon : int or None, default=None
        Steps of each sampled rollout, at least ``horizon``; None: ``horizon``. Longer than
        the horizon, the samples find where the student fails after the horizon too, and
        teach it the margin a proof at the horizon needs (user guide,
        *Verification-guided distillation*); such a failure is not a counterexample of the
        goal, so a round that finds only those is reported as ``"sampled"``.
    options : dict, default={}
        Keyword options of the preset's property, such as ``bound`` and ``init`` for
        CartPole-v1 (the pole-angle bound and the initial box's half-width).
    method : str or None, default=None
        The proof method, one of the preset's :attr:`~sklearn_qbsp.verify.Preset.methods`
        (CartPole-v1: ``"pieces"`` or ``"chained"``, which reaches horizons of 100 on the
        real step); None: the preset's default.
    """

    preset: str | None = None
    horizon: int | None = None
    dynamics: str | None = None
    timeout: float = 60.0
    max_rounds: int = 5
    max_seconds: float | None = None
    perturbations: int = 8
    perturbation: float = 0.01
    weight: float = 1.0
    screen: bool = True
    samples: int = 0
    sample_horizon: int | None = None
    options: dict = field(default_factory=dict)
    method: str | None = None

    def __post_init__(self):
        # None is "the default" for the optional fields horizon, sample_horizon, max_seconds.
        for name, low in (("horizon", 1), ("max_rounds", 0), ("perturbations", 0),
                          ("samples", 0), ("sample_horizon", 1)):
            value = getattr(self, name)
            if value is None and name in ("horizon", "sample_horizon"):
                continue
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise TypeError(f"VerifyGoal.{name} must be an int, got {value!r}")
            if value < low:
                raise ValueError(f"VerifyGoal.{name} must be >= {low}, got {value}")
        # (name, lowest value, whether the lowest itself is allowed)
        for name, low, closed in (("timeout", 0, False), ("max_seconds", 0, False),
                                  ("perturbation", 0, True), ("weight", 0, False)):
            value = getattr(self, name)
            if value is None and name == "max_seconds":
                continue
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise TypeError(f"VerifyGoal.{name} must be a number, got {value!r}")
            if not (np.isfinite(value) and (value >= low if closed else value > low)):
                raise ValueError(f"VerifyGoal.{name} must be a finite number "
                                 f"{'>=' if closed else '>'} {low}, got {value}")
        if not isinstance(self.screen, bool | np.bool_):
            raise TypeError(f"VerifyGoal.screen must be a bool, got {self.screen!r}")
        if not isinstance(self.options, dict):
            raise TypeError(f"VerifyGoal.options must be a dict, got {self.options!r}")
        if self.method is not None and not isinstance(self.method, str):
            raise TypeError(f"VerifyGoal.method must be a str or None, got {self.method!r}")


@dataclass
class VerifyRound:
    """One verification of :func:`~sklearn_qbsp.rl.distill`'s guided phase.

    ``status`` is the verifier's (``"proved"``, ``"counterexample"``, ``"unknown"``) or, with
    :attr:`VerifyGoal.samples`, ``"sampled"`` when sampled rollouts broke the property (then
    ``initial_state`` is the earliest such start and ``violation_step`` its step; within the
    goal's horizon it is a counterexample of the goal too)."""

    round: int
    status: str
    proved_horizon: int | None
    time: float
    mean_return: float
    n_added: int
    initial_state: list[float] | None
    violation_step: int | None = None


class Iterate(NamedTuple):
    """An iterate of the distillation loop that the guided phase may screen."""

    model: object
    mean_return: float
    iteration: int


@dataclass
class GuidedResult:
    """How the guided phase ended (``history.verification`` of
    :func:`~sklearn_qbsp.rl.distill`).

    Attributes
    ----------
    status : {"proved", "budget"}
        ``"proved"``: the returned student satisfies the property at ``horizon``;
        ``"budget"``: the rounds or seconds ran out, or a check ran out of time, first.
    preset, dynamics : str
        The property's environment and the dynamics it was checked on.
    horizon : int
        The horizon asked for.
    rounds : list of dict
        One :class:`VerifyRound` (as a dict) per verification, round 0 that of the distilled
        student.
    counterexample : ndarray or None
        With ``"budget"``, the initial state of the last counterexample or sampled violation
        (None if the last check found none).
    reason : str
        With ``"budget"``, what ran out.
    chosen_round : int
        The round whose iterate is returned: the proved one, or with ``"budget"`` the one
        with the best return (then the latest); 0 for an iterate proved by the screen.
    chosen_iteration : int or None
        The loop's iteration the returned student is, or was refitted from (None when
        :func:`guide` was not told).
    screened : list of dict
        With :attr:`VerifyGoal.screen`, one check per other iterate of the loop, in the
        order checked (best return first): ``iteration``, ``status``, ``time`` and
        ``mean_return``. The screen stops at the first proved one.
    time : float
        Seconds of the guided phase.
    """

    status: str
    preset: str
    dynamics: str
    horizon: int
    rounds: list[dict] = field(default_factory=list)
    counterexample: np.ndarray | None = None
    reason: str = ""
    chosen_round: int = 0
    chosen_iteration: int | None = None
    screened: list[dict] = field(default_factory=list)
    time: float = 0.0

    def to_dict(self) -> dict:
        """The result in JSON types, as ``qbsp distill`` saves it with the student."""
        out = asdict(self)
        if self.counterexample is not None:
            out["counterexample"] = [float(v) for v in self.counterexample]
        return out


class History(list):
    """:func:`~sklearn_qbsp.rl.distill`'s list of iteration records, with ``verification``:
    the :class:`GuidedResult` of a run with ``verify``, None otherwise."""

    verification: GuidedResult | None = None


def as_verify_goal(verify, env_id: str) -> VerifyGoal:
    """The :class:`VerifyGoal` that ``distill``'s ``verify`` argument means for ``env_id``.

    Parameters
    ----------
    verify : VerifyGoal, str, dict or True
        A goal; a preset name (``"cartpole"``, ``"CartPole-v1"``); a dict of
        :class:`VerifyGoal`'s fields; True: the preset of ``env_id`` with the defaults.
    env_id : str
        The distilled environment, which the preset must be about.

    Returns
    -------
    goal : VerifyGoal
        With ``preset``, ``horizon`` and ``dynamics`` filled in.

    Raises
    ------
    TypeError
        For a ``verify`` of another type or a dict with unknown keys.
    ValueError
        For an unknown preset, one of another environment, or an unknown dynamics.
    """
    presets = _presets()
    if verify is True:
        goal = VerifyGoal()
    elif isinstance(verify, str):
        goal = VerifyGoal(preset=verify)
    elif isinstance(verify, dict):
        unknown = set(verify) - {f.name for f in fields(VerifyGoal)}
        if unknown:
            raise TypeError(f"verify has unknown keys {sorted(unknown)}; VerifyGoal's fields "
                            f"are {[f.name for f in fields(VerifyGoal)]}")
        goal = VerifyGoal(**verify)
    elif isinstance(verify, VerifyGoal):
        goal = verify
    else:
        raise TypeError("verify must be a preset name, a dict, a VerifyGoal or True, got "
                        f"{type(verify).__name__}")
    name = env_id if goal.preset is None else PRESET_ALIASES.get(goal.preset, goal.preset)
    if name not in presets:
        raise ValueError(f"verify names no preset {name!r}; known: {', '.join(presets)} "
                         f"(or {', '.join(PRESET_ALIASES)})")
    if name != env_id:
        raise ValueError(f"verify preset {name!r} is about another environment than "
                         f"{env_id!r}")
    preset = presets[name]
    dynamics = preset.dynamics[0] if goal.dynamics is None else goal.dynamics
    if dynamics not in preset.dynamics:
        raise ValueError(f"verify dynamics of {name} must be one of {preset.dynamics}, got "
                         f"{dynamics!r}")
    preset.check_method(goal.method, "VerifyGoal.method")
    horizon = preset.horizon if goal.horizon is None else goal.horizon
    sample_horizon = horizon if goal.sample_horizon is None else goal.sample_horizon
    if sample_horizon < horizon:
        raise ValueError(f"VerifyGoal.sample_horizon must be >= the horizon {horizon}, got "
                         f"{sample_horizon}")
    if goal.samples and preset.falsify is None:
        raise ValueError(f"VerifyGoal.samples needs a preset that samples; {name} has none "
                         f"(its verifier finds counterexamples itself)")
    return replace(goal, preset=name, horizon=horizon, dynamics=dynamics,
                   sample_horizon=sample_horizon)


def _presets() -> dict:
    try:
        from ..verify import PRESETS
    except ModuleNotFoundError as exc:
        raise ModuleNotFoundError(
            f"distill(..., verify=...) needs the verify extra ({exc.name} is missing): "
            "pip install 'sklearn-qbsp[verify]'", name=exc.name) from exc
    return PRESETS


def added_capacity(goal: VerifyGoal) -> int:
    """States the guided phase adds at most: per round, the counterexample's replay and the
    oracle rollouts, each at most ``horizon + 1`` states (``sample_horizon + 1`` when the
    goal samples)."""
    steps = max(goal.horizon, goal.sample_horizon or 0) if goal.samples else goal.horizon
    return goal.max_rounds * (goal.perturbations + 2) * (steps + 1)


class _Greedy(RegressorMixin, BaseEstimator):
    """The oracle as a model, so that the verifier's replay helpers can let it act."""

    def __init__(self, q_function):
        self.q_function = q_function

    def predict(self, X):
        return np.asarray(self.q_function(np.asarray(X, dtype=np.float64)))


def counterexample_states(student, oracle, goal: VerifyGoal, result,
                          rng: np.random.Generator) -> np.ndarray:
    """The states a counterexample teaches: its trajectory replayed in gymnasium with the
    student acting, and the oracle's rollouts from its initial state and from
    ``goal.perturbations`` perturbations of it, each ``goal.horizon`` steps (DAgger's states:
    where the student goes, and what the oracle would do from there).

    Parameters
    ----------
    student : fitted model
        The student the counterexample is of.
    oracle : callable
        Maps (n, d) states to (n, n_actions) Q-values.
    goal : VerifyGoal
        A goal filled in by :func:`as_verify_goal`.
    result : SafetyResult or ReachResult
        A counterexample of the goal's preset.
    rng : numpy.random.Generator
        Draws the perturbations.

    Returns
    -------
    states : ndarray of shape (n, d)
        The float32 observations of the visited states (as the policies see them).
    """
    from ..verify import cartpole_rollout, mountain_car_rollout

    x0 = np.asarray(result.initial_state, dtype=np.float64)
    teacher = _Greedy(oracle)
    if goal.preset == "CartPole-v1":
        # To the violation: the states after it are ones the property has already lost.
        replay = cartpole_rollout(student, x0, int(result.violation_step))[0]
        starts = [x0] + [x0 + rng.normal(0.0, goal.perturbation, x0.shape)
                         for _ in range(goal.perturbations)]
        visited = [replay] + [cartpole_rollout(teacher, s, goal.horizon)[0] for s in starts]
    else:
        position = float(x0[0])
        replay = mountain_car_rollout(student, position, goal.horizon)[0]
        starts = [position, *(position + rng.normal(0.0, goal.perturbation,
                                                     goal.perturbations))]
        visited = [replay] + [mountain_car_rollout(teacher, s, goal.horizon)[0]
                              for s in starts]
    return np.concatenate(visited).astype(np.float32).astype(np.float64)


def sampled_states(student, oracle, goal: VerifyGoal, starts: np.ndarray,
                   steps: np.ndarray) -> np.ndarray:
    """The states a round of sampled violations teaches (CartPole): the student's replay of
    the earliest one to its violation, and the oracle's rollouts of ``goal.sample_horizon``
    steps from the ``goal.perturbations + 1`` earliest starts (sampled starts are many real
    failures, so they stand in for the perturbations of a verifier's counterexample).

    Parameters
    ----------
    student : fitted model
    oracle : callable
        Maps (n, d) states to (n, n_actions) Q-values.
    goal : VerifyGoal
        A goal filled in by :func:`as_verify_goal`.
    starts : ndarray of shape (n, 4)
        The violating starts, earliest violation first.
    steps : ndarray of shape (n,)
        Their violation steps.

    Returns
    -------
    states : ndarray of shape (n_states, 4)
        The float32 observations of the visited states.
    """
    from ..verify import cartpole_rollout

    teacher = _Greedy(oracle)
    visited = [cartpole_rollout(student, starts[0], int(steps[0]))[0]]
    visited += [cartpole_rollout(teacher, x0, goal.sample_horizon)[0]
                for x0 in starts[:goal.perturbations + 1]]
    return np.concatenate(visited).astype(np.float32).astype(np.float64)


class _Sampled(NamedTuple):
    """Sampled violations of a goal: the starts (earliest first), their steps, the seconds."""

    starts: np.ndarray
    steps: np.ndarray
    time: float


def _check(preset, model, goal: VerifyGoal, seed: int):
    """One check of ``model``: its sampled violations (a :class:`_Sampled`) when the goal
    samples and some start breaks the property, otherwise the verifier's result."""
    if goal.samples:
        start = time.perf_counter()
        starts, steps = preset.falsify(model, goal.sample_horizon, goal.samples, seed,
                                       **goal.options)
        if len(starts):
            return _Sampled(np.asarray(starts), np.asarray(steps), time.perf_counter() - start)
    return preset.run(model, goal.horizon, goal.dynamics, goal.timeout, goal.method,
                      **goal.options)


def guide(student, oracle, goal: VerifyGoal, *, batch_size: int, weight_by_gap: bool,
          measure: Callable[[object, int, int], dict], initial_return: float = np.nan,
          iteration: int | None = None, alternatives: Sequence[Iterate] = (), seed: int = 0,
          progress: bool = True) -> tuple[object, GuidedResult, list[dict]]:
    """Verify ``student``; if it is not proved, check ``alternatives`` (with
    ``goal.screen``), then teach it each counterexample's states labelled by the oracle and
    verify again, until a proof or the budget's end.

    Parameters
    ----------
    student : regressor with partial_fit
        The distilled student; it is refitted in place.
    oracle : callable
        Maps (n, d) states to (n, n_actions) Q-values.
    goal : VerifyGoal
        Filled in by :func:`as_verify_goal`.
    batch_size : int
        The DAgger batches' size, the unit of ``goal.weight``.
    weight_by_gap : bool
        Weight the added states by their Q-gap within the round, as the batches are.
    measure : callable
        ``measure(model, round, n_added) -> dict``: the iteration record of the iterate
        refitted in ``round`` on ``n_added`` more states (with ``mean_return``), as
        ``distill`` records its iterations.
    initial_return : float, default=nan
        The distilled student's return, which round 0 reports.
    iteration : int or None, default=None
        The loop's iteration ``student`` is, reported as ``chosen_iteration``.
    alternatives : sequence of Iterate, default=()
        The loop's other iterates in the order to screen them (best return first); they are
        checked, never refitted.
    seed : int, default=0
        Seeds the perturbations.
    progress : bool, default=True
        Print each round's verdict on stderr.

    Returns
    -------
    student : regressor
        The proved iterate, or with ``"budget"`` the one with the best return.
    result : GuidedResult
    records : list of dict
        The iteration records of the refitted iterates.
    """
    # Here, not at the top: distillation imports this module.
    from .distillation import q_gap_weights

    preset = _presets()[goal.preset]
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    outcome = GuidedResult("budget", goal.preset, goal.dynamics, goal.horizon,
                           chosen_iteration=iteration)
    records: list[dict] = []
    # The iterates that may be returned, as (return, round, model): the budget's answer.
    iterates: list[tuple[float, int, object]] = []
    current, mean_return = student, initial_return
    for r in range(goal.max_rounds + 1):
        result = _check(preset, current, goal, seed + r)
        sampled = result if isinstance(result, _Sampled) else None
        if sampled is not None:
            round_ = VerifyRound(r, "sampled", None, sampled.time, mean_return, 0,
                                 [float(v) for v in sampled.starts[0]], int(sampled.steps[0]))
        else:
            proved_horizon = getattr(result, "proved_horizon", goal.horizon
                                     if result.status == "proved" else None)
            broken = result.status == "counterexample"
            round_ = VerifyRound(r, result.status, proved_horizon, float(result.time),
                                 mean_return, 0,
                                 [float(v) for v in result.initial_state] if broken else None,
                                 getattr(result, "violation_step", None) if broken else None)
        cex = round_.status in ("counterexample", "sampled")
        outcome.rounds.append(asdict(round_))
        if progress:
            print(f"verify round {r}: {_verdict(result, goal)} in {round_.time:.2f} s",
                  file=sys.stderr)
        if round_.status == "proved":
            outcome.status, outcome.chosen_round = "proved", r
            outcome.time = time.perf_counter() - start
            return current, outcome, records
        if r == 0 and goal.screen:
            found = _screen(alternatives, preset, goal, outcome, start, progress, seed)
            if found is not None:
                outcome.status, outcome.chosen_iteration = "proved", found.iteration
                outcome.time = time.perf_counter() - start
                return found.model, outcome, records
        iterates.append((np.nan_to_num(mean_return, nan=-np.inf), r, copy.deepcopy(current)))
        outcome.counterexample = np.asarray(round_.initial_state) if cex else None
        if not cex:
            outcome.reason = f"round {r}'s check ended {result.status}: {result.reason}"
            break
        if r == goal.max_rounds:
            outcome.reason = f"{goal.max_rounds} rounds"
            break
        if _out_of_time(goal, start):
            outcome.reason = f"{goal.max_seconds} s"
            break
        S = (sampled_states(current, oracle, goal, sampled.starts, sampled.steps)
             if sampled is not None else counterexample_states(current, oracle, goal, result, rng))
        Q = np.asarray(oracle(S), dtype=np.float64)
        w = q_gap_weights(Q) if weight_by_gap else np.ones(len(S))
        current.partial_fit(S, Q, sample_weight=w * (goal.weight * batch_size / len(S)))
        outcome.rounds[-1]["n_added"] = len(S)
        record = measure(current, r + 1, len(S))
        records.append(record)
        mean_return = float(record["mean_return"])
    best = max(iterates, key=lambda item: (item[0], item[1]))
    outcome.chosen_round = best[1]
    outcome.time = time.perf_counter() - start
    return best[2], outcome, records


def _out_of_time(goal: VerifyGoal, start: float) -> bool:
    return goal.max_seconds is not None and time.perf_counter() - start > goal.max_seconds


def _screen(alternatives: Sequence[Iterate], preset, goal: VerifyGoal, outcome: GuidedResult,
            start: float, progress: bool, seed: int) -> Iterate | None:
    """Check ``alternatives`` in order (sampled rollouts first when the goal samples), each
    recorded in ``outcome.screened``; the first proved one, or None (also when
    ``goal.max_seconds`` runs out first)."""
    for alternative in alternatives:
        if _out_of_time(goal, start):
            return None
        result = _check(preset, alternative.model, goal, seed)
        status = "sampled" if isinstance(result, _Sampled) else result.status
        outcome.screened.append({"iteration": int(alternative.iteration),
                                 "status": status, "time": float(result.time),
                                 "mean_return": float(alternative.mean_return)})
        if progress:
            print(f"verify iterate {alternative.iteration}: {_verdict(result, goal)} in "
                  f"{result.time:.2f} s", file=sys.stderr)
        if status == "proved":
            return alternative
    return None


def _verdict(result, goal: VerifyGoal) -> str:
    if isinstance(result, _Sampled):
        state = np.array2string(result.starts[0], precision=4)
        return (f"{len(result.starts)} of {goal.samples} sampled starts break it within "
                f"{goal.sample_horizon} steps, the first from {state} at step "
                f"{int(result.steps[0])}")
    if result.status == "proved":
        return f"proved to horizon {goal.horizon}"
    if result.status == "counterexample":
        step = getattr(result, "violation_step", None)
        state = np.array2string(np.asarray(result.initial_state), precision=4)
        return f"counterexample from {state}" + ("" if step is None else f" at step {step}")
    return f"unknown ({result.reason})"
