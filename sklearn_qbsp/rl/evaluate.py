"""Greedy evaluation of a Q-function policy on a gymnasium environment."""

from __future__ import annotations

import numpy as np

from .envs import checked_q_values, make_env, q_function_name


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
                    max_episode_steps: int | None = None) -> tuple[float, float]:
    """Mean and standard deviation of the return of the greedy policy of a Q-function.

    The episodes run in lockstep: at every step the policy is evaluated once on the states
    of all unfinished episodes, so a regressor's ``predict`` is called on batches. Each
    episode has its own environment, so the result is the same as playing them one by one.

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
        Episode cap through gymnasium's ``TimeLimit`` (e.g. 200 for the thesis' CartPole);
        None keeps the environment's own cap.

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
        played on such values would mean nothing.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    q_function = _q_function(policy)
    source = f"policy {q_function_name(q_function)}"
    envs = [make_env(env_id, max_episode_steps) for _ in range(n_episodes)]
    n_actions = int(envs[0].action_space.n)
    states = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
    states = states.astype(np.float64)
    returns = np.zeros(n_episodes)
    running = np.ones(n_episodes, dtype=bool)
    while running.any():
        idx = np.flatnonzero(running)
        q_values = checked_q_values(q_function(states[idx]), idx.size, n_actions, source,
                                    env_id)
        for i, action in zip(idx, q_values.argmax(axis=1), strict=True):
            state, reward, terminated, truncated, _ = envs[i].step(int(action))
            states[i] = state
            returns[i] += reward
            if terminated or truncated:
                running[i] = False
                envs[i].close()
    return float(returns.mean()), float(returns.std())
