"""Episodes of a gymnasium environment turned into streaming (states, Q-values) batches.

The acting policy is the oracle (the active play of the thesis, *Policy Extraction via
Online Q-Value Distillation*), the student, or a DAgger-style mixture that lets the oracle
act with probability ``beta`` at each step; every visited state is labelled with the
oracle's Q-values whoever acted.

Several copies of the environment run at once on gymnasium's vector API, so that the oracle
(a torch forward pass whose cost is mostly per call) is called once per vector step on the
states of all copies rather than once per state.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from numbers import Integral

import gymnasium as gym
import numpy as np

from .envs import checked_q_values, make_env, q_function_name

QFunction = Callable[[np.ndarray], np.ndarray]

#: Environments a stream runs at once unless told otherwise. More copies share each oracle
#: call among more states (the rollout table of the gameplay suite measures the throughput),
#: but the first finished episodes wait longer: 16 keeps a batch of a few thousand steps
#: spread over several episodes.
N_ENVS = 16


@dataclass
class Batch:
    """Consecutive transitions: states ``S`` (n, d), oracle Q-values ``Q`` (n, m), and the
    returns of the episodes that ended inside the batch."""

    S: np.ndarray
    Q: np.ndarray
    returns: list[float]


def greedy(q_function: QFunction) -> Callable[[np.ndarray], int]:
    """The greedy action of a Q-function for a single state."""
    return lambda state: int(np.argmax(q_function(state[None, :])[0]))


def check_n_envs(n_envs) -> int:
    """``n_envs`` as an int, or a ValueError unless it is a whole number >= 1."""
    if isinstance(n_envs, bool) or not isinstance(n_envs, Integral) or n_envs < 1:
        raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
    return int(n_envs)


class SeededEpisodes:
    """``n_envs`` copies of an environment whose episodes are seeded in the order they start.

    Episode ``k`` (counted over all copies, the first ``n_envs`` being the copies' first
    episodes) starts from ``reset(seed=seed + k)`` whichever copy plays it, so what an episode
    does depends on its number only, not on ``n_envs``; with one copy the episodes are those
    of a single environment reset with ``seed, seed + 1, ...``.

    Parameters
    ----------
    env_id : str
        A gymnasium environment with Box observations and Discrete actions.
    n_envs : int
        Copies to run at once.
    seed : int
        Seed of episode 0.
    max_episode_steps : int or None
        Episode cap (gymnasium's own when None).

    Attributes
    ----------
    envs : gymnasium.vector.SyncVectorEnv
        The copies.
    states : ndarray of shape (n_envs, d), float64
        Every copy's current state, always one of a running episode.
    episode : ndarray of shape (n_envs,), int
        The number of the episode each copy plays.
    """

    def __init__(self, env_id: str, n_envs: int, seed: int, max_episode_steps: int | None):
        n_envs = check_n_envs(n_envs)
        # Sync, not Async: a classic-control step costs microseconds, less than sending it to
        # a worker process and back, and the machines this runs on have few cores (2) that
        # the oracle's torch threads already use. NEXT_STEP is gymnasium's default, named so
        # that a gymnasium without it (< 1.1) fails here rather than recording its reset
        # steps; the finished copies are reset by step() before it can happen.
        self.envs = gym.vector.SyncVectorEnv(
            [partial(make_env, env_id, max_episode_steps)] * n_envs,
            autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
        self.episode = np.arange(n_envs)
        self._next_episode = n_envs
        self._seed = seed
        self._returns = np.zeros(n_envs)
        # A copy: the vector env writes every step's observations into the same array.
        self.states = np.array(self.envs.reset(seed=[seed + k for k in range(n_envs)])[0],
                               dtype=np.float64)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step every copy with its action; start the next episode on the copies whose
        episode ended.

        Parameters
        ----------
        actions : ndarray of shape (n_envs,), int

        Returns
        -------
        episodes : ndarray of int
            The numbers of the episodes that ended, by copy.
        returns : ndarray of float
            Their returns.
        """
        obs, reward, terminated, truncated, _ = self.envs.step(actions)
        self._returns += reward
        done = terminated | truncated
        episodes, returns = self.episode[done], self._returns[done]
        if done.any():
            # A seeded reset of just the finished copies, instead of gymnasium's autoreset on
            # the next step: that one would spend a step (whose action is ignored) returning
            # the reset state, and would seed the new episode from the copy's generator, so
            # episode k's start would depend on which copy plays it.
            n_done = int(done.sum())
            new = np.arange(self._next_episode, self._next_episode + n_done)
            self._next_episode += n_done
            self.episode[done] = new
            seeds: list[int | None] = [None] * len(done)
            for i, k in zip(np.flatnonzero(done), new, strict=True):
                seeds[i] = self._seed + int(k)
            obs, _ = self.envs.reset(seed=seeds, options={"reset_mask": done})
            self._returns[done] = 0.0
        self.states = np.array(obs, dtype=np.float64)
        return episodes, returns

    def close(self) -> None:
        """Close the copies."""
        self.envs.close()


class RolloutStream:
    """An endless stream of transitions from ``n_envs`` copies of an environment, cut into
    batches.

    At each vector step the oracle is called once on the states of all copies, which both
    labels them and gives the oracle's actions; a student is called once on the states it
    acts in. A step's transitions are in copy order; those beyond a batch's ``size`` open the
    next batch, so the data do not depend on how the stream is cut into batches.

    Parameters
    ----------
    env_id : str
        A gymnasium environment with Box observations and Discrete actions.
    oracle : callable
        Maps (n, d) states to (n, m) Q-values; labels every state. Every output is checked
        (:func:`~sklearn_qbsp.rl.envs.checked_q_values`): a ValueError naming the oracle
        reports a wrong shape or action count and NaN, infinite or huge Q-values.
    seed : int, default=0
        Seeds the episodes (episode ``k`` starts from ``reset(seed=seed + k)``, see
        :class:`SeededEpisodes`) and the mixture's coin flips.
    max_episode_steps : int or None, default=None
        Episode cap (gymnasium's own when None).
    n_envs : int, default=N_ENVS
        Copies of the environment played at once. One gives the transitions of a single
        environment; another number gives other (equally valid) batches.

    Raises
    ------
    ValueError
        For an unknown or unsuitable environment, or ``n_envs`` that is not an integer >= 1.
    """

    def __init__(self, env_id: str, oracle: QFunction, *, seed: int = 0,
                 max_episode_steps: int | None = None, n_envs: int = N_ENVS):
        self.episodes = SeededEpisodes(env_id, n_envs, seed, max_episode_steps)
        self.env_id = env_id
        self.oracle = oracle
        self.rng = np.random.default_rng(seed)
        d = self.episodes.states.shape[1]
        self._pending = (np.empty((0, d)), np.empty((0, self.n_actions)))

    @property
    def env(self) -> gym.Env:
        """The first copy of the environment; its spaces are every copy's."""
        return self.episodes.envs.envs[0]

    @property
    def n_actions(self) -> int:
        """The environment's number of actions."""
        return int(self.episodes.envs.single_action_space.n)

    def batch(self, size: int, student: QFunction | None = None, beta: float = 1.0) -> Batch:
        """The next ``size`` transitions; in every copy, the oracle acts with probability
        ``beta``, the student (greedy on its predicted Q-values) otherwise."""
        S, Q = [self._pending[0]], [self._pending[1]]
        n, returns = len(S[0]), []
        while n < size:
            states = self.episodes.states
            labels = self._q("oracle", self.oracle, states)
            actions = labels.argmax(axis=1)
            if student is not None:
                by_student = self.rng.random(len(states)) >= beta
                if by_student.any():
                    actions[by_student] = self._q("student", student,
                                                  states[by_student]).argmax(axis=1)
            returns += self.episodes.step(actions)[1].tolist()
            S.append(states)
            Q.append(labels)
            n += len(states)
        S_all, Q_all = np.concatenate(S), np.concatenate(Q)
        self._pending = (S_all[size:], Q_all[size:])
        return Batch(S_all[:size], Q_all[:size], returns)

    def _q(self, role: str, q_function: QFunction, states: np.ndarray) -> np.ndarray:
        """The checked Q-values of ``states``, so that a broken oracle is named before a
        student learns from (or acts on) its output."""
        return checked_q_values(q_function(states), len(states), self.n_actions,
                                f"{role} {q_function_name(q_function)}", self.env_id)

    def batches(self, size: int) -> Iterator[Batch]:
        """Oracle-driven batches of ``size`` consecutive transitions, forever."""
        while True:
            yield self.batch(size)
