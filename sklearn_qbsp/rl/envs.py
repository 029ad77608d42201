"""Gymnasium environments the distillation can use: Box observations, Discrete actions."""

from __future__ import annotations

import gymnasium as gym


def make_env(env_id: str, max_episode_steps: int | None = None) -> gym.Env:
    """A gymnasium environment checked for what distillation needs.

    Parameters
    ----------
    env_id : str
        A registered gymnasium id, such as ``"CartPole-v1"``.
    max_episode_steps : int or None, default=None
        Overrides the environment's episode cap (e.g. 200 for the thesis' CartPole).

    Returns
    -------
    env : gymnasium.Env

    Raises
    ------
    ValueError
        For an unknown id, observations that are not a flat Box, or actions that are not
        Discrete, with one line that says which.
    """
    if env_id not in gym.registry:
        raise ValueError(f"unknown environment {env_id!r}")
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    env = gym.make(env_id, **kwargs)
    obs, act = env.observation_space, env.action_space
    if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
        env.close()
        raise ValueError(f"{env_id} has {type(obs).__name__} observations of shape "
                         f"{getattr(obs, 'shape', None)}; distillation needs a flat Box")
    if not isinstance(act, gym.spaces.Discrete):
        env.close()
        raise ValueError(f"{env_id} has {type(act).__name__} actions; distillation needs "
                         "Discrete actions")
    return env
