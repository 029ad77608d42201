"""Episodes of a gymnasium environment turned into streaming (states, Q-values) batches.

The acting policy is the oracle (the thesis' active play), the student, or a DAgger-style
mixture that lets the oracle act with probability ``beta`` at each step; every visited state
is labelled with the oracle's Q-values whoever acted.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from .envs import checked_q_values, make_env, q_function_name

QFunction = Callable[[np.ndarray], np.ndarray]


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


class RolloutStream:
    """An endless stream of transitions from one environment, cut into batches.

    Parameters
    ----------
    env_id : str
        A gymnasium environment with Box observations and Discrete actions.
    oracle : callable
        Maps (n, d) states to (n, m) Q-values; labels every state. Every output is checked
        (:func:`~sklearn_qbsp.rl.envs.checked_q_values`): a ValueError naming the oracle
        reports a wrong shape or action count and NaN, infinite or huge Q-values.
    seed : int, default=0
        Seeds the environment's resets and the mixture's coin flips.
    max_episode_steps : int or None, default=None
        Episode cap (gymnasium's own when None).
    """

    def __init__(self, env_id: str, oracle: QFunction, *, seed: int = 0,
                 max_episode_steps: int | None = None):
        self.env = make_env(env_id, max_episode_steps)
        self.env_id = env_id
        self.oracle = oracle
        self.rng = np.random.default_rng(seed)
        self._episode_seed = seed
        self._state, _ = self.env.reset(seed=self._episode_seed)
        self._return = 0.0

    def batch(self, size: int, student: QFunction | None = None, beta: float = 1.0) -> Batch:
        """The next ``size`` transitions; the oracle acts with probability ``beta``, the
        student (greedy on its predicted Q-values) otherwise."""
        states = np.empty((size, self.env.observation_space.shape[0]))
        returns = []
        for t in range(size):
            states[t] = self._state
            if student is None or self.rng.random() < beta:
                action = int(np.argmax(self._q("oracle", self.oracle, self._state[None, :])))
            else:
                action = int(np.argmax(self._q("student", student, self._state[None, :])))
            self._state, reward, terminated, truncated, _ = self.env.step(action)
            self._return += float(reward)
            if terminated or truncated:
                returns.append(self._return)
                self._return = 0.0
                self._episode_seed += 1
                self._state, _ = self.env.reset(seed=self._episode_seed)
        return Batch(states, self._q("oracle", self.oracle, states), returns)

    def _q(self, role: str, q_function: QFunction, states: np.ndarray) -> np.ndarray:
        """The checked Q-values of ``states``, so that a broken oracle is named before a
        student learns from (or acts on) its output."""
        return checked_q_values(q_function(states), len(states), int(self.env.action_space.n),
                                f"{role} {q_function_name(q_function)}", self.env_id)

    def batches(self, size: int) -> Iterator[Batch]:
        """Oracle-driven batches of ``size`` consecutive transitions, forever."""
        while True:
            yield self.batch(size)
