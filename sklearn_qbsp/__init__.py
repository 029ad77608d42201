"""Q-BSP trees: Bayesian oblique binary-space-partitioning trees with a scikit-learn API."""

from .dueling import DuelingQBSPRegressor
from .export import export_graphviz, export_text
from .forest import QBSPForestRegressor
from .tree import QBSPRegressor

__all__ = ["DuelingQBSPRegressor", "QBSPForestRegressor", "QBSPRegressor", "export_graphviz",
           "export_text", "plot_partition", "plot_tree"]
__version__ = "0.1.0"

#: Names served by :mod:`sklearn_qbsp.plotting`, imported on first use so that importing the
#: package does not import matplotlib.
_PLOTTING = ("plot_partition", "plot_tree")


def __getattr__(name: str):
    if name in _PLOTTING:
        from . import plotting

        return getattr(plotting, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
