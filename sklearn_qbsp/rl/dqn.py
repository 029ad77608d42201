"""Deep Q-learning with experience replay and a target network (thesis Algorithm 2).

The trainer produces the oracles the trees are distilled from. It is a plain DQN (Double DQN
targets by default, Huber loss, gradient clipping) on the environment's own reward: no
reward shaping, so the oracle is a genuine policy of the real task. Episodes that end by
truncation (the time limit) bootstrap from the next state; only termination does not.
"""

from __future__ import annotations

import copy
import itertools
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from .envs import make_env
from .evaluate import evaluate_policy

# Per-environment defaults: the tuned DQN settings of rl-baselines3-zoo
# (hyperparams/dqn.yml, https://github.com/DLR-RM/rl-baselines3-zoo) translated to this
# trainer: ``exploration_fraction * n_timesteps`` becomes ``eps_decay_steps``,
# ``target_update_interval`` (env steps) becomes ``target_update``, ``gradient_steps=-1``
# becomes ``gradient_steps=train_freq``, and ``net_arch`` becomes ``hidden``. The zoo trains
# vanilla DQN; here Double DQN targets are on by default. ``total_steps`` for MountainCar is
# raised from the zoo's 120k to 150k: the best checkpoint is kept, so longer training only helps.
DEFAULTS: dict[str, dict] = {
    "CartPole-v1": dict(total_steps=50_000, hidden=(256, 256), lr=2.3e-3, gamma=0.99,
                        buffer_size=100_000, batch_size=64, learning_starts=1_000,
                        train_freq=256, gradient_steps=128, target_update=10,
                        eps_end=0.04, eps_decay_steps=8_000),
    "MountainCar-v0": dict(total_steps=150_000, hidden=(256, 256), lr=4e-3, gamma=0.98,
                           buffer_size=10_000, batch_size=128, learning_starts=1_000,
                           train_freq=16, gradient_steps=8, target_update=600,
                           eps_end=0.07, eps_decay_steps=24_000),
    "Acrobot-v1": dict(total_steps=100_000, hidden=(256, 256), lr=6.3e-4, gamma=0.99,
                       buffer_size=50_000, batch_size=128, learning_starts=0,
                       train_freq=4, gradient_steps=4, target_update=250,
                       eps_end=0.1, eps_decay_steps=12_000),
    # rl-baselines3-zoo's LunarLander settings run for 300,000 steps instead of its 100,000,
    # with its exploration fraction (0.12 of the run): the best checkpoint is kept.
    "LunarLander-v3": dict(total_steps=300_000, hidden=(256, 256), lr=6.3e-4, gamma=0.99,
                           buffer_size=50_000, batch_size=128, learning_starts=0,
                           train_freq=4, gradient_steps=4, target_update=250,
                           eps_end=0.1, eps_decay_steps=36_000),
}

# Used for environments without an entry in DEFAULTS.
_GENERIC = dict(total_steps=100_000, hidden=(128, 128), lr=1e-3, gamma=0.99,
                buffer_size=50_000, batch_size=64, learning_starts=1_000, train_freq=4,
                gradient_steps=1, target_update=500, eps_end=0.05, eps_decay_steps=10_000)


class QNetwork(nn.Module):
    """A ReLU multilayer perceptron mapping a state to one Q-value per action.

    Parameters
    ----------
    obs_dim : int
        Dimension of the observations.
    n_actions : int
        Number of discrete actions.
    hidden : sequence of int, default=(128, 128)
        Widths of the hidden layers.
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden: Sequence[int] = (128, 128)):
        super().__init__()
        self.obs_dim = int(obs_dim)
        self.n_actions = int(n_actions)
        self.hidden = tuple(int(h) for h in hidden)
        widths = (self.obs_dim, *self.hidden)
        layers: list[nn.Module] = []
        for n_in, n_out in itertools.pairwise(widths):
            layers += [nn.Linear(n_in, n_out), nn.ReLU()]
        layers.append(nn.Linear(widths[-1], self.n_actions))
        self.layers = nn.Sequential(*layers)

    @staticmethod
    def parameter_shapes(obs_dim: int, n_actions: int,
                         hidden: Sequence[int]) -> dict[str, tuple[int, ...]]:
        """The ``state_dict`` keys and tensor shapes of a network, without building it.

        Lets an oracle file's header be checked against its weights before a network of
        that size is allocated.
        """
        widths = (obs_dim, *hidden, n_actions)
        shapes = {}
        # Sequential numbers the Linear layers 0, 2, 4, ...: a ReLU sits between each pair.
        for i, (n_in, n_out) in enumerate(itertools.pairwise(widths)):
            shapes[f"layers.{2 * i}.weight"] = (n_out, n_in)
            shapes[f"layers.{2 * i}.bias"] = (n_out,)
        return shapes

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Q-values of shape (n, n_actions) for states of shape (n, obs_dim)."""
        return self.layers(x)


def train_dqn(env_id: str, *, seed: int = 0, total_steps: int | None = None,
              hidden: Sequence[int] | None = None, lr: float | None = None,
              gamma: float | None = None, buffer_size: int | None = None,
              batch_size: int | None = None, learning_starts: int | None = None,
              train_freq: int | None = None, gradient_steps: int | None = None,
              target_update: int | None = None, eps_start: float = 1.0,
              eps_end: float | None = None, eps_decay_steps: int | None = None,
              double_dqn: bool = True, max_grad_norm: float = 10.0,
              eval_every: int = 5_000, eval_episodes: int = 20, eval_seed: int = 1_000,
              progress: Callable[[dict], None] | None = None) -> tuple[QNetwork, dict]:
    """Train a DQN on a gymnasium environment and return its best greedy checkpoint.

    Parameters left at None take the value of ``DEFAULTS[env_id]`` (rl-baselines3-zoo's
    tuned settings for CartPole-v1, MountainCar-v0 and Acrobot-v1; longer for LunarLander-v3)
    or generic settings for other environments.

    Parameters
    ----------
    env_id : str
        A registered gymnasium id with Box observations and Discrete actions.
    seed : int, default=0
        Seeds torch, the numpy generator of exploration and replay sampling, the
        environment's first reset and its action space: the same seed gives the same network.
    total_steps : int, optional
        Number of environment steps.
    hidden : sequence of int, optional
        Hidden layer widths of the :class:`QNetwork`.
    lr : float, optional
        Adam learning rate.
    gamma : float, optional
        Discount factor.
    buffer_size : int, optional
        Capacity of the replay buffer (oldest transitions are overwritten).
    batch_size : int, optional
        Transitions per gradient step.
    learning_starts : int, optional
        Environment steps before the first gradient step.
    train_freq : int, optional
        Environment steps between training rounds.
    gradient_steps : int, optional
        Gradient steps per training round.
    target_update : int, optional
        Environment steps between copies of the online network into the target network.
    eps_start : float, default=1.0
        Initial exploration rate.
    eps_end : float, optional
        Final exploration rate.
    eps_decay_steps : int, optional
        Environment steps over which epsilon decays linearly from ``eps_start`` to ``eps_end``.
    double_dqn : bool, default=True
        Use Double DQN targets (online argmax, target network value) instead of the max of
        the target network.
    max_grad_norm : float, default=10.0
        Gradient norm clipping.
    eval_every : int, default=5000
        Environment steps between greedy evaluations (after ``learning_starts``); the best
        evaluated network is returned. A last evaluation runs at the end of training.
    eval_episodes : int, default=20
        Episodes per greedy evaluation.
    eval_seed : int, default=1000
        Evaluation episode ``i`` resets with ``eval_seed + i``; keep this range apart from
        the episodes of any final evaluation.
    progress : callable, optional
        Called with each evaluation record (a dict, see ``history["evals"]``).

    Returns
    -------
    network : QNetwork
        The network with the best mean greedy evaluation return (the earliest on ties).
    history : dict
        ``"hyperparameters"`` (the resolved settings), ``"seed"``, ``"steps"``,
        ``"train_time_s"``, ``"episode_returns"`` (training episodes, with exploration),
        ``"evals"`` (records with ``step``, ``eval_mean``, ``eval_std``, ``epsilon``,
        ``episodes``), ``"best_step"`` and ``"best_eval_mean"``.
    """
    given = dict(total_steps=total_steps, hidden=hidden, lr=lr, gamma=gamma,
                 buffer_size=buffer_size, batch_size=batch_size,
                 learning_starts=learning_starts, train_freq=train_freq,
                 gradient_steps=gradient_steps, target_update=target_update,
                 eps_end=eps_end, eps_decay_steps=eps_decay_steps)
    hp = dict(DEFAULTS.get(env_id, _GENERIC))
    hp.update({key: value for key, value in given.items() if value is not None})
    hp.update(eps_start=eps_start, double_dqn=double_dqn, max_grad_norm=max_grad_norm,
              eval_every=eval_every, eval_episodes=eval_episodes, eval_seed=eval_seed)
    hp["hidden"] = [int(h) for h in hp["hidden"]]

    env = make_env(env_id)
    obs_dim, n_actions = int(env.observation_space.shape[0]), int(env.action_space.n)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    online = QNetwork(obs_dim, n_actions, hp["hidden"])
    target = copy.deepcopy(online)
    optimizer = torch.optim.Adam(online.parameters(), lr=hp["lr"])

    size = int(hp["buffer_size"])
    buf_s = np.zeros((size, obs_dim), dtype=np.float32)
    buf_next = np.zeros((size, obs_dim), dtype=np.float32)
    buf_a = np.zeros(size, dtype=np.int64)
    buf_r = np.zeros(size, dtype=np.float32)
    buf_term = np.zeros(size, dtype=np.float32)
    n_stored = 0

    def epsilon(step: int) -> float:
        frac = min(1.0, step / max(1, hp["eps_decay_steps"]))
        return eps_start + frac * (hp["eps_end"] - eps_start)

    def gradient_step() -> None:
        idx = rng.integers(0, min(n_stored, size), size=hp["batch_size"])
        s, s_next = torch.from_numpy(buf_s[idx]), torch.from_numpy(buf_next[idx])
        a, r, term = (torch.from_numpy(buf_a[idx]), torch.from_numpy(buf_r[idx]),
                      torch.from_numpy(buf_term[idx]))
        with torch.no_grad():
            q_next = target(s_next)
            if double_dqn:
                best = online(s_next).argmax(dim=1, keepdim=True)
                v_next = q_next.gather(1, best).squeeze(1)
            else:
                v_next = q_next.max(dim=1).values
            y = r + hp["gamma"] * (1.0 - term) * v_next
        q = online(s).gather(1, a.unsqueeze(1)).squeeze(1)
        loss = nn.functional.smooth_l1_loss(q, y)
        optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(online.parameters(), max_grad_norm)
        optimizer.step()

    history: dict = {"hyperparameters": hp, "seed": seed, "episode_returns": [], "evals": []}
    best_state, best_mean, best_step = copy.deepcopy(online.state_dict()), -np.inf, 0

    def evaluate(step: int) -> None:
        nonlocal best_state, best_mean, best_step
        mean, std = evaluate_policy(env_id, online, n_episodes=eval_episodes, seed=eval_seed)
        record = dict(step=step, eval_mean=mean, eval_std=std, epsilon=epsilon(step),
                      episodes=len(history["episode_returns"]))
        history["evals"].append(record)
        if mean > best_mean:
            best_state, best_mean, best_step = copy.deepcopy(online.state_dict()), mean, step
        if progress is not None:
            progress(record)

    start = time.perf_counter()
    state, _ = env.reset(seed=seed)
    episode_return = 0.0
    for step in range(1, hp["total_steps"] + 1):
        if rng.random() < epsilon(step - 1):
            action = int(env.action_space.sample())
        else:
            with torch.no_grad():
                q_values = online(torch.as_tensor(state, dtype=torch.float32).unsqueeze(0))
            action = int(q_values.argmax())
        next_state, reward, terminated, truncated, _ = env.step(action)
        slot = n_stored % size
        buf_s[slot], buf_next[slot] = state, next_state
        buf_a[slot], buf_r[slot], buf_term[slot] = action, reward, float(terminated)
        n_stored += 1
        episode_return += float(reward)
        if terminated or truncated:
            history["episode_returns"].append(episode_return)
            episode_return = 0.0
            state, _ = env.reset()
        else:
            state = next_state

        if step > hp["learning_starts"] and step % hp["train_freq"] == 0:
            for _ in range(hp["gradient_steps"]):
                gradient_step()
        if step % hp["target_update"] == 0:
            target.load_state_dict(online.state_dict())
        if step > hp["learning_starts"] and step % eval_every == 0:
            evaluate(step)
    if not history["evals"] or history["evals"][-1]["step"] != hp["total_steps"]:
        evaluate(hp["total_steps"])
    env.close()

    online.load_state_dict(best_state)
    history.update(steps=hp["total_steps"], train_time_s=time.perf_counter() - start,
                   best_step=best_step, best_eval_mean=best_mean)
    return online, history
