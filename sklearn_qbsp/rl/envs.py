"""Gymnasium environments the distillation can use (Box observations, Discrete actions), the
names of their features and actions, and the check of a Q-function's output against them."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

#: Feature and action names of the environments the package ships oracles for.
ENV_NAMES = {
    "CartPole-v1": (["cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"],
                    ["push_left", "push_right"]),
    "MountainCar-v0": (["position", "velocity"],
                       ["accelerate_left", "no_accelerate", "accelerate_right"]),
    "Acrobot-v1": (["cos_theta1", "sin_theta1", "cos_theta2", "sin_theta2", "theta1_dot",
                    "theta2_dot"], ["torque_-1", "torque_0", "torque_+1"]),
    # gymnasium's LunarLander observation: position, velocity, angle, angular velocity and
    # the two legs' ground contacts; its actions fire no engine, the left, main or right one.
    "LunarLander-v3": (["x", "y", "x_velocity", "y_velocity", "angle", "angular_velocity",
                        "left_leg_contact", "right_leg_contact"],
                       ["noop", "fire_left", "fire_main", "fire_right"]),
}

#: Largest magnitude of a Q-value a student is trained on. The estimators standardise their
#: targets by summing squared deviations over a batch; below this bound those sums stay finite
#: for any batch that fits in memory (1e100 squared is 1e200, far from the float64 limit of
#: 1.8e308), while values beyond it (1e300) would make the student predict NaN. No reward
#: scale comes near it, so a larger Q-value is a broken oracle.
MAX_ABS_Q = 1e100


def env_names(env_id: str, n_features: int, n_actions: int) -> tuple[list[str], list[str]]:
    """Feature and action names for ``env_id``.

    Parameters
    ----------
    env_id : str
        An environment id; ``ENV_NAMES`` has the names of the shipped ones.
    n_features, n_actions : int
        The model's counts; generic names (``s0``, ``action_0``, ...) are returned when they
        do not match the known names or the environment is not known.

    Returns
    -------
    features, actions : list of str
    """
    features, actions = ENV_NAMES.get(env_id, ([], []))
    if len(features) != n_features or len(actions) != n_actions:
        return [f"s{i}" for i in range(n_features)], [f"action_{a}" for a in range(n_actions)]
    return list(features), list(actions)


def q_function_name(q_function) -> str:
    """How errors name a Q-function: a function's or method's qualified name
    (``"MyNet.predict"``), else the object's repr (an oracle's names its environment)."""
    name = getattr(q_function, "__qualname__", None)
    return name if isinstance(name, str) else repr(q_function)


def checked_q_values(Q, n_states: int, n_actions: int, source: str, env_id: str) -> np.ndarray:
    """A Q-function's output, checked to be finite Q-values of every action of ``env_id``.

    Parameters
    ----------
    Q : array-like
        What the Q-function returned for ``n_states`` states.
    n_states : int
        Number of states it was given.
    n_actions : int
        The environment's number of actions.
    source : str
        Names the Q-function in errors (``"oracle TorchOracle(...)"``, ``"policy"``).
    env_id : str
        Names the environment in errors.

    Returns
    -------
    Q : ndarray of shape (n_states, n_actions), float64

    Raises
    ------
    ValueError
        For another shape, or a NaN, infinite or larger than ``MAX_ABS_Q`` Q-value.
    """
    try:
        Q = np.asarray(Q, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source} returned something that is not an array of numbers on "
                         f"{env_id}: {type(Q).__name__} ({exc})") from None
    if Q.shape != (n_states, n_actions):
        raise ValueError(f"{source} returned Q-values of shape {Q.shape} for {n_states} "
                         f"states; {env_id} has {n_actions} actions, so it needs "
                         f"({n_states}, {n_actions})")
    bad = ~(np.abs(Q) <= MAX_ABS_Q)  # NaN compares False, so it counts as bad
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(f"{source} returned a Q-value of {float(Q[row, col])!r} (action "
                         f"{col}; {int(bad.any(axis=1).sum())} of {n_states} states had such "
                         f"values) on {env_id}; Q-values must be finite and at most "
                         f"{MAX_ABS_Q:g} in magnitude")
    return Q


def make_env(env_id: str, max_episode_steps: int | None = None) -> gym.Env:
    """A gymnasium environment checked for what distillation needs.

    Parameters
    ----------
    env_id : str
        A registered gymnasium id, such as ``"CartPole-v1"``.
    max_episode_steps : int or None, default=None
        Overrides the environment's episode cap (e.g. 200 for the CartPole of the thesis,
        *Policy Extraction via Online Q-Value Distillation*).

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
