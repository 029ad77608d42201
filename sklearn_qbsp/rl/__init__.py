"""Reinforcement-learning tools: DQN oracles, their files, and greedy policy evaluation.

Needs the ``rl`` extra (``pip install sklearn-qbsp[rl]``: gymnasium and torch).
"""

from .dqn import QNetwork, train_dqn
from .evaluate import evaluate_policy
from .oracle import TorchOracle, load_oracle

__all__ = ["QNetwork", "TorchOracle", "evaluate_policy", "load_oracle", "train_dqn"]
