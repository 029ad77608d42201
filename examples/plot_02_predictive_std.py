r"""
Posterior predictive uncertainty
================================

``predict(X, return_std=True)`` returns, with the posterior mean, the posterior predictive
standard deviation. For one tree it is
:math:`\sqrt{\sigma^2 + \operatorname{Var}(\mu_\text{leaf})}`, the noise level plus the
uncertainty about the mean of the leaf a point falls into; for a forest it is the spread of
the mixture of its trees' predictive distributions, which also counts how much the trees
disagree. This example draws both on a 1-D problem whose data leave a gap and thin out on one
side.
"""

# %%
# Data
# ----
# Many points on the left, a gap, and a handful on the right, around a sine curve.
import matplotlib.pyplot as plt
import numpy as np

from sklearn_qbsp import QBSPForestRegressor, QBSPRegressor


def truth(x):
    """The noiseless target."""
    return np.sin(3.0 * x)


rng = np.random.default_rng(0)
x = np.concatenate([rng.uniform(-1.0, 0.0, 200), rng.uniform(0.4, 1.0, 12)])
y = truth(x) + 0.1 * rng.normal(size=x.size)
# Estimators take a 2-D ``X`` of shape (n_samples, n_features), here one feature.
X = x[:, np.newaxis]

# %%
# A tree and a forest
# -------------------
# The same leaf budget for the tree and for each of the forest's trees. The forest averages
# independently fitted trees (``combine="mean"``), each with its own seed drawn from
# ``random_state``.
tree = QBSPRegressor(max_leaf_nodes=10, random_state=0).fit(X, y)
forest = QBSPForestRegressor(n_estimators=20, max_leaf_nodes=10, random_state=0).fit(X, y)

x_plot = np.linspace(-1.2, 1.2, 600)
curves = {name: model.predict(x_plot[:, np.newaxis], return_std=True)
          for name, model in [("tree", tree), ("forest of 20 trees", forest)]}

# %%
# Bands of two standard deviations
# --------------------------------
fig, axes = plt.subplots(3, 1, figsize=(8.0, 8.5), sharex=True, layout="constrained")
for ax, (name, (mean, std)) in zip(axes, curves.items(), strict=False):
    ax.fill_between(x_plot, mean - 2 * std, mean + 2 * std, alpha=0.3,
                    label="mean $\\pm$ 2 std")
    ax.plot(x_plot, mean, label="posterior mean")
    ax.plot(x_plot, truth(x_plot), "k--", lw=1, label="noiseless target")
    ax.plot(x, y, "k.", ms=3, label="training data")
    ax.set_title(f"Q-BSP {name}")
    ax.set_ylabel("y")
axes[0].legend(loc="upper left", fontsize=8)
for name, (_, std) in curves.items():
    axes[2].plot(x_plot, std, label=name)
# A rug of the training inputs, to read the standard deviation against the data density.
axes[2].plot(x, np.zeros_like(x), "|", color="k", ms=8, label="training inputs")
axes[2].set_ylim(bottom=0.0)
axes[2].set_ylabel("predictive std")
axes[2].set_xlabel("x")
axes[2].legend(loc="upper left", fontsize=8)
plt.show()

# %%
# Reading the pictures
# --------------------
# The tree's standard deviation is the noise level almost everywhere and grows only in the
# leaves that hold few points, on the sparse right. Every point, inside the data or not, is
# routed to some leaf, so the tree is no less certain in the gap or beyond the data than in
# the leaf it lands in. The forest's trees place their cuts differently where the data say
# little, so their mixture widens in the gap and at the edges of the sparse region: use a
# forest when the uncertainty away from the data matters.
for name, (_, std) in curves.items():
    dense = std[(x_plot > -1.0) & (x_plot < 0.0)].mean()
    gap = std[(x_plot > 0.05) & (x_plot < 0.35)].mean()
    print(f"{name:18}: mean std {dense:.3f} among the dense data, {gap:.3f} in the gap")
