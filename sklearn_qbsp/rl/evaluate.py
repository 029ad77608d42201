"""Greedy evaluation of a Q-function policy on a gymnasium environment."""

from __future__ import annotations

import numpy as np

from .envs import checked_q_values, q_function_name
from .rollouts import SeededEpisodes, check_n_envs


def _q_function(policy):
    """The callable that maps an (n, d) array of states to an (n, m) array of Q-values."""
    if hasattr(policy, "predict"):
        return policy.predict
    if not callable(policy):
        raise TypeError(f"policy must be callable or have a predict method, got "
                        f"{type(policy).__name__}")
    import torch

    if isinstance(policy, torch.nn.Module):
        from .oracle import TorchOracle

        return TorchOracle.from_module(policy)
    return policy


def evaluate_policy(env_id: str, policy, n_episodes: int = 100, seed: int = 0,
                    max_episode_steps: int | None = None,
                    n_envs: int | None = None) -> tuple[float, float]:
    """Mean and standard deviation of the return of the greedy policy of a Q-function.

    ``n_envs`` episodes run at once on gymnasium's vector API: at every step the policy is
    evaluated once on the states of all of them, so a regressor's ``predict`` is called on
    batches. Episode ``i`` starts from ``reset(seed=seed + i)`` whichever copy of the
    environment plays it, so the result is the same as playing the episodes one by one, for
    any ``n_envs``.

    Parameters
    ----------
    env_id : str
        A registered gymnasium id with Box observations and Discrete actions.
    policy : callable or estimator
        An oracle, a torch module or any callable mapping an (n, d) array of states to an
        (n, m) array of Q-values, or a fitted regressor whose ``predict`` does. The action is
        the argmax of the Q-values (the first one on ties).
    n_episodes : int, default=100
        Number of episodes.
    seed : int, default=0
        Episode ``i`` starts from ``env.reset(seed=seed + i)``.
    max_episode_steps : int or None, default=None
        Episode cap through gymnasium's ``TimeLimit`` (e.g. 200 for the CartPole of the
        thesis, *Policy Extraction via Online Q-Value Distillation*); None keeps the
        environment's own cap.
    n_envs : int or None, default=None
        Episodes played at once (at most ``n_episodes``); changes the speed and memory, not
        the result. None plays all of them at once: an episode that ends early leaves its
        copy idle, but fewer copies mean more policy calls, each of which costs about as
        much as a call on all copies.

    Returns
    -------
    mean : float
        Mean return over the episodes.
    std : float
        Standard deviation of the returns.

    Raises
    ------
    ValueError
        For an unknown environment, one that does not have Box observations and Discrete
        actions, or a policy whose Q-values do not have shape (n, n_actions) or are NaN,
        infinite or huge (see :func:`~sklearn_qbsp.rl.envs.checked_q_values`): a return
        played on such values would mean nothing; and for ``n_envs`` that is not an integer
        >= 1.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    n_envs = n_episodes if n_envs is None else min(check_n_envs(n_envs), n_episodes)
    q_function = _q_function(policy)
    source = f"policy {q_function_name(q_function)}"
    episodes = SeededEpisodes(env_id, n_envs, seed, max_episode_steps)
    n_actions = int(episodes.envs.single_action_space.n)
    returns = np.full(n_episodes, np.nan)
    try:
        while np.isnan(returns).any():
            # Copies past the last episode keep stepping (a vector env steps all of them)
            # but are not asked about: their episodes are not counted.
            wanted = episodes.episode < n_episodes
            actions = np.zeros(n_envs, dtype=np.int64)
            q_values = checked_q_values(q_function(episodes.states[wanted]), int(wanted.sum()),
                                        n_actions, source, env_id)
            actions[wanted] = q_values.argmax(axis=1)
            ended, ended_returns = episodes.step(actions)
            counted = ended < n_episodes
            returns[ended[counted]] = ended_returns[counted]
    finally:
        episodes.close()
    return float(returns.mean()), float(returns.std())
