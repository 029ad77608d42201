"""Q-BSP trees: Bayesian oblique binary-space-partitioning trees with a scikit-learn API."""

from .dueling import DuelingQBSPRegressor
from .export import export_text
from .forest import QBSPForestRegressor
from .tree import QBSPRegressor

__all__ = ["DuelingQBSPRegressor", "QBSPForestRegressor", "QBSPRegressor", "export_text"]
__version__ = "0.1.0"
