"""Reinforcement-learning tools: DQN oracles, their files, distillation into Q-BSP trees
(verification-guided with the ``verify`` extra), greedy policy evaluation and the oracle's
side of feature influence.

Needs the ``rl`` extra (``pip install sklearn-qbsp[rl]``: gymnasium and torch).
"""

from .distillation import distill
from .dqn import QNetwork, train_dqn
from .evaluate import evaluate_policy
from .guided import VerifyGoal
from .influence import policy_influence
from .oracle import TorchOracle, as_oracle, load_oracle

__all__ = ["QNetwork", "TorchOracle", "VerifyGoal", "as_oracle", "distill", "evaluate_policy",
           "load_oracle", "policy_influence", "train_dqn"]
