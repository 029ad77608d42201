"""The distillation loop: collect, partial_fit, evaluate, keep the best iterate."""

from __future__ import annotations

import copy
import numbers
from dataclasses import asdict, dataclass

import numpy as np

from ..dueling import DuelingQBSPRegressor
from .evaluate import evaluate_policy
from .guided import History, Iterate, added_capacity, as_verify_goal, guide
from .oracle import as_oracle
from .rollouts import N_ENVS, RolloutStream

#: The default student's leaf budget per action: 2 x 22 = 44 for CartPole (the tree of the
#: thesis, *Policy Extraction via Online Q-Value Distillation*, had 45) and 3 x 22 = 66 for
#: MountainCar (thesis: 68), shared evenly by its trees.
LEAVES_PER_ACTION = 22


@dataclass
class Iteration:
    """What one iteration of :func:`distill` measured."""

    iteration: int
    acting: str
    n_samples: int
    mae: float
    rmse: float
    agreement: float
    leaves: int
    mean_return: float
    std_return: float


def default_student(n_actions: int, seed: int = 0,
                    n_samples: int | None = None) -> DuelingQBSPRegressor:
    """The student :func:`distill` uses when given none: value and advantage trees sharing
    ``LEAVES_PER_ACTION * n_actions`` leaves (one advantage tree for two actions, one per
    action otherwise).

    With ``n_samples`` (the transitions the student will be given) every leaf's memory can
    hold them all (``reservoir_size=n_samples``): nothing is subsampled, so every refresh
    refits the whole data set seen so far, DAgger's aggregation. Without it the memory is the
    stream's bounded reservoir.

    Value and advantage trees rather than one tree per action: a tree then splits on where
    the action changes, not on the state value the actions share (the fidelity suite's
    "(V, gap)" rows compare the two parameterisations with the same peers). The advantage
    trees fit compressed advantages (``advantage_scale="auto"``), so that the few states of
    a heavy-tailed Q gap do not draw their cuts away from the typical states where the
    action is decided.

    The value tree has linear leaves (``value_leaf_model="linear"``), the advantage trees
    constant ones: the state value is the bulk of every Q-value and varies within any cell a
    22-leaf tree can afford, while the actions, read off the advantage trees alone, keep one
    rule per cell. The trees are fitted independently and seeded apart, so the value tree's
    leaf model leaves the advantage trees, and with them the iterates, their returns and
    the proofs, exactly as they are; only the Q-values move. Chosen on development seeds 10
    to 12 of the fidelity suite's protocol on CartPole-v1, MountainCar-v0 and Acrobot-v1
    (scratch runs; the suite reports seeds 0 to 2): constant value leaves fitted the
    Q-values worse on all three with the same action agreement.

    Unlike a stream's defaults, the student regrows its whole trees on every batch
    (``refresh_every=1``, ``regrow_stages=n_stages``): DAgger moves the state distribution
    with every iterate, so the cuts chosen on the oracle's own states in the first batch are
    not the ones later states need, and :func:`distill` keeps the best iterate, which needs
    iterates that differ. Chosen on development seeds 10 and 11 of CartPole-v1 (the gameplay
    suite reports seeds 0-2): with the stream defaults the iterates stopped changing after
    four batches.
    """
    n_trees = 2 if n_actions == 2 else n_actions + 1
    leaves = round(LEAVES_PER_ACTION * n_actions / n_trees)
    student = DuelingQBSPRegressor(leaves, leaves, random_state=seed, refresh_every=1,
                                   value_leaf_model="linear")
    if n_samples is not None:
        student.set_params(reservoir_size=max(int(n_samples), 1))
    return student.set_params(regrow_stages=student.n_stages)


def q_gap_weights(Q: np.ndarray) -> np.ndarray:
    """Per-state weights ``max_a Q - min_a Q``, normalised to mean one (VIPER's weighting):
    states where the action matters count more."""
    gap = Q.max(axis=1) - Q.min(axis=1)
    mean = gap.mean()
    return gap / mean if mean > 0 else np.ones(len(Q))


def fidelity(model, S: np.ndarray, Q: np.ndarray) -> dict[str, float]:
    """MAE and RMSE of the predicted Q-values and the share of states with the oracle's
    greedy action."""
    pred = np.asarray(model.predict(S)).reshape(Q.shape)
    return {"mae": float(np.abs(pred - Q).mean()),
            "rmse": float(np.sqrt(((pred - Q) ** 2).mean())),
            "agreement": float((pred.argmax(axis=1) == Q.argmax(axis=1)).mean())}


def distill(env_id: str, oracle=None, estimator=None, *, iterations: int = 8,
            batch_size: int = 5000, acting: str = "dagger", beta: float = 0.8,
            beta_decay: float = 0.8, weight_by_gap: bool = True, aggregate: bool = True,
            test_size: int = 10_000,
            eval_episodes: int = 20, max_episode_steps: int | None = None,
            keep_best: bool = True, seed: int = 0, progress: bool = True,
            n_envs: int = N_ENVS, verify=None):
    """Distil an oracle's Q-function into ``estimator`` by playing ``env_id``.

    Each iteration plays ``batch_size`` steps, labels every visited state with the oracle's
    Q-values, feeds them to ``estimator.partial_fit`` and measures fidelity on a held-out set
    of oracle transitions and the student's return.

    Parameters
    ----------
    env_id : str
        A gymnasium environment with Box observations and Discrete actions.
    oracle : str, callable, torch module or None, default=None
        The teacher: None loads the shipped oracle of ``env_id``; a path loads an oracle file;
        a torch module or any callable maps (n, d) states to (n, m) Q-values.
    estimator : regressor with partial_fit, default=None
        The student, any regressor with ``partial_fit`` and a ``predict`` that returns
        (n, n_actions) Q-values; None uses :func:`default_student`.
    iterations : int, default=8
        Batches to collect and learn.
    batch_size : int, default=5000
        Steps per batch.
    acting : {"dagger", "oracle", "student"}, default="dagger"
        Who acts after the first batch (always the oracle's): a mixture where the oracle acts
        with probability ``beta`` at each step, the oracle alone, or the student alone.
    beta : float, default=0.8
        The oracle's share of the steps of the first DAgger batch (the second batch) for
        ``acting="dagger"``.
    beta_decay : float, default=0.8
        Factor by which the oracle's share shrinks with each later DAgger batch: batch
        ``k >= 1`` is played with share ``beta * beta_decay ** (k - 1)``, DAgger's geometric
        schedule (Ross, Gordon and Bagnell, 2011), so that the later iterates are trained
        more and more on the states their own play visits; 1 keeps ``beta`` constant. Chosen
        on development oracles of CartPole-v1 (zoo 256x2 seeds 100 and 106, run seeds 10 to
        14) and the shipped MountainCar-v0 oracle (run seeds 10 to 12).
    weight_by_gap : bool, default=True
        Weight states by their Q-gap (see :func:`q_gap_weights`).
    aggregate : bool, default=True
        With the default student, keep every transition of every iteration in its memory
        (:func:`default_student` with ``n_samples=iterations * batch_size``), so that each
        iterate is refitted on all the data so far, as DAgger aggregates its data sets, and
        the iterates rest on more data as the run goes on; False bounds the memory as a
        stream does, and each iterate then rests on a sample. A given ``estimator`` keeps its
        own memory. Chosen on development seeds 10 to 12 of CartPole-v1 and 11 and 12 of
        MountainCar-v0 (the gameplay suite reports seeds 0 to 2); the iterates still differ
        (the suite's iterate table shows by how much).
    test_size : int, default=10000
        Held-out oracle transitions for MAE, RMSE and action agreement.
    eval_episodes : int, default=20
        Episodes of the student's return per iteration (0 skips the evaluation).
    max_episode_steps : int or None, default=None
        Episode cap for collection and evaluation (gymnasium's own when None).
    keep_best : bool, default=True
        Return the iterate with the best return (then agreement) rather than the last.
    seed : int, default=0
        Seeds the rollouts, the evaluation episodes and the default student.
    progress : bool, default=True
        Show a progress bar (tqdm) with each iteration's figures.
    n_envs : int, default=N_ENVS
        Copies of the environment the rollouts play at once (see
        :class:`~sklearn_qbsp.rl.rollouts.RolloutStream`); the batches depend on it. The
        evaluations play all their episodes at once whatever it is.
    verify : VerifyGoal, str, dict, True or None, default=None
        Verification-guided distillation (needs the ``verify`` extra): after the iterations,
        prove the student's property (:data:`sklearn_qbsp.verify.PRESETS`) at the goal's
        horizon. If it is not proved (and ``keep_best``), check the loop's other iterates,
        best return first, and return the first one proved (``VerifyGoal.screen``). If none
        is, on a counterexample replay it in gymnasium with the student acting, label the
        visited states and those of the oracle's rollouts from the counterexample's initial
        state and perturbations of it with the oracle's Q-values, ``partial_fit`` them (with
        the weight of ``VerifyGoal.weight`` batches), and verify again, until a proof or the
        budget's end. With ``VerifyGoal.samples``, sampled rollouts in the real environment
        come before each verification, and their failures are taught the same way
        (see :class:`~sklearn_qbsp.rl.guided.VerifyGoal`, which a preset name
        such as ``"cartpole"``, a dict of its fields or True stand for). The refits start
        from the iterate the loop would return; the proved iterate is returned, or with no
        proof the one with the best return; ``history.verification`` says which.

    Returns
    -------
    estimator : regressor
        The distilled student.
    history : History (a list of dict)
        One :class:`Iteration` (as a dict) per iteration, then one per guided refit
        (``acting="guided"``); ``history.verification`` is the
        :class:`~sklearn_qbsp.rl.guided.GuidedResult` of a run with ``verify``, else None.
    """
    if acting not in ("dagger", "oracle", "student"):
        raise ValueError(f"acting must be 'dagger', 'oracle' or 'student', got {acting!r}")
    for name, value, low_open in (("beta", beta, False), ("beta_decay", beta_decay, True)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) \
                or not (0.0 < value <= 1.0 if low_open else 0.0 <= value <= 1.0):
            interval = "(0, 1]" if low_open else "[0, 1]"
            raise ValueError(f"{name} must be a number in {interval}, got {value!r}")
    # Checked before any play, so that a bad goal fails fast.
    goal = None if verify is None else as_verify_goal(verify, env_id)
    teacher = as_oracle(env_id if oracle is None else oracle)
    train = RolloutStream(env_id, teacher, seed=seed, max_episode_steps=max_episode_steps,
                          n_envs=n_envs)
    test = RolloutStream(env_id, teacher, seed=seed + 1_000_000,
                         max_episode_steps=max_episode_steps, n_envs=n_envs).batch(test_size)
    if estimator is None:
        # Room for the guided phase's states too, so that aggregation keeps all of them.
        capacity = iterations * batch_size + (0 if goal is None else added_capacity(goal))
        student = default_student(train.n_actions, seed, capacity if aggregate else None)
    else:
        student = estimator

    def measure(model, it: int, mode: str, n_samples: int) -> dict:
        scores = fidelity(model, test.S, test.Q)
        mean_ret, std_ret = (evaluate_policy(env_id, model, n_episodes=eval_episodes,
                                             seed=seed + 2_000_000,
                                             max_episode_steps=max_episode_steps)
                             if eval_episodes else (np.nan, np.nan))
        return asdict(Iteration(it, mode, n_samples, scores["mae"], scores["rmse"],
                                scores["agreement"], int(model.get_n_leaves()),
                                float(mean_ret), float(std_ret)))

    history = History()
    best, best_key, best_record = student, None, None
    # With a goal to screen every iterate is kept, as (key, iterate); else only the best.
    screen = goal is not None and goal.screen and keep_best
    kept: list[tuple[tuple, Iterate]] = []
    bar = _progress(iterations, env_id) if progress else None
    for it in range(iterations):
        mode = "oracle" if it == 0 or acting == "oracle" else acting
        share = {"oracle": 1.0, "dagger": beta * beta_decay ** max(it - 1, 0),
                 "student": 0.0}[mode]
        batch = train.batch(batch_size, student=None if it == 0 else student.predict,
                            beta=share)
        weights = q_gap_weights(batch.Q) if weight_by_gap else None
        student.partial_fit(batch.S, batch.Q, sample_weight=weights)
        record = measure(student, it, mode, (it + 1) * batch_size)
        history.append(record)
        key = (np.nan_to_num(record["mean_return"], nan=-np.inf), record["agreement"])
        snapshot = None
        if screen:
            snapshot = copy.deepcopy(student)
            kept.append((key, Iterate(snapshot, record["mean_return"], it)))
        if keep_best and (best_key is None or key > best_key):
            best = snapshot if snapshot is not None else copy.deepcopy(student)
            best_key, best_record = key, record
        if bar is not None:
            bar.set_postfix(ret=f"{record['mean_return']:.1f}",
                            agree=f"{record['agreement']:.3f}", leaves=record["leaves"])
            bar.update()
    if bar is not None:
        bar.close()
    chosen, chosen_record = (best, best_record) if keep_best else (student, history[-1])
    if goal is None:
        return chosen, history
    n_seen = chosen_record["n_samples"]

    def measure_guided(model, rnd: int, n_added: int) -> dict:
        nonlocal n_seen
        n_seen += n_added
        return measure(model, iterations - 1 + rnd, "guided", n_seen)

    # Best key first; sorted is stable, so among equal keys the earlier iterate comes first,
    # as keep-best chose it.
    alternatives = [iterate for _, iterate in sorted(kept, key=lambda item: item[0],
                                                     reverse=True) if iterate.model is not chosen]
    chosen, history.verification, records = guide(
        chosen, teacher, goal, batch_size=batch_size, weight_by_gap=weight_by_gap,
        measure=measure_guided, initial_return=chosen_record["mean_return"],
        iteration=chosen_record["iteration"], alternatives=alternatives, seed=seed,
        progress=progress)
    history.extend(records)
    return chosen, history


def _progress(total: int, env_id: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"distilling {env_id}", unit="batch")
