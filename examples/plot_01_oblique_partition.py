"""
An oblique boundary in two features
===================================

The target of this example jumps across a slanted line, ``x0 + 0.7 * x1 = 0.1``. A Q-BSP
tree cuts along lines in pairs of features, so one cut can follow that boundary; an
axis-aligned tree such as scikit-learn's CART has to approximate it by a staircase of
thresholds. We fit both with the same number of leaves and draw their partitions.
"""

# %%
# Data
# ----
# Two features drawn uniformly on the square, a step of height one across the slanted line,
# and a little noise. The test set is drawn from the same distribution, for the errors below.
import matplotlib.pyplot as plt
import numpy as np
from sklearn.metrics import mean_squared_error
from sklearn.tree import DecisionTreeRegressor

from sklearn_qbsp import QBSPRegressor, export_text, plot_partition


def make_data(rng, n):
    """Points of the square ``[-1, 1]^2`` and their noisy step target."""
    X = rng.uniform(-1.0, 1.0, size=(n, 2))
    y = np.where(X[:, 0] + 0.7 * X[:, 1] > 0.1, 1.0, 0.0) + 0.1 * rng.normal(size=n)
    return X, y


rng = np.random.default_rng(0)
X, y = make_data(rng, 3000)
X_test, y_test = make_data(rng, 5000)

# %%
# Fitting
# -------
# Four leaves each: enough for CART to place a few steps of its staircase, and more than the
# Q-BSP tree needs. Fitting is random (a sequential Monte Carlo sampler grows the tree), so
# ``random_state`` is fixed to make the tree, and this page, reproducible.
leaves = 4
qbsp = QBSPRegressor(max_leaf_nodes=leaves, random_state=0).fit(X, y)
cart = DecisionTreeRegressor(max_leaf_nodes=leaves, random_state=0).fit(X, y)

for name, model in [("Q-BSP", qbsp), ("CART", cart)]:
    mse = mean_squared_error(y_test, model.predict(X_test))
    print(f"{name:5} {model.get_n_leaves()} leaves, test MSE {mse:.4f}")

# %%
# The rules of the Q-BSP tree, in the original units of the features. Each cut tests one
# linear inequality in a pair of features (see :func:`~sklearn_qbsp.export_text`).
print(export_text(qbsp, feature_names=["x0", "x1"]))

# %%
# Partitions
# ----------
# :func:`~sklearn_qbsp.plot_partition` draws the tree's exact cells (polygons clipped by its
# cuts) coloured by the predicted value. CART's cells are drawn from its predictions on a
# grid, in the same colours, and the true boundary is dashed on both.
fig, axes = plt.subplots(1, 2, figsize=(10.5, 4.4), sharey=True, layout="constrained")
plot_partition(qbsp, feature_names=["x0", "x1"], ax=axes[0],
               ranges=[(-1.0, 1.0), (-1.0, 1.0)])
axes[0].set_title(f"Q-BSP, {qbsp.get_n_leaves()} leaves")

# The colour limits of the Q-BSP cells, so that equal colours mean equal values on both panels.
clim = axes[0].collections[0].get_clim()
grid = np.linspace(-1.0, 1.0, 300)
g0, g1 = np.meshgrid(grid, grid)
cart_values = cart.predict(np.column_stack([g0.ravel(), g1.ravel()])).reshape(g0.shape)
axes[1].pcolormesh(g0, g1, cart_values, cmap="viridis", vmin=clim[0], vmax=clim[1],
                   shading="auto")
axes[1].set_title(f"CART, {cart.get_n_leaves()} leaves")
axes[1].set_xlabel("x0")

for ax in axes:
    ax.plot(0.1 - 0.7 * grid, grid, "w--", lw=1.2, label="true boundary")
    ax.set_xlim(-1.0, 1.0)
    ax.set_ylim(-1.0, 1.0)
axes[1].legend(loc="lower left")
plt.show()

# %%
# The Q-BSP cuts lie along the slanted line, so the tree's cells follow the boundary; CART's
# cells are rectangles, and with four of them its staircase has few steps. The comparison at
# several leaf counts, with a forest, is in
# :ref:`sphx_glr_auto_examples_plot_04_forest_tree_cart.py`.
