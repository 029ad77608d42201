"""
A forest, a tree and CART at equal leaves
=========================================

How much do oblique cuts and averaging buy over an axis-aligned tree of the same size? A
Q-BSP tree (:class:`~sklearn_qbsp.QBSPRegressor`), a forest of Q-BSP trees
(:class:`~sklearn_qbsp.QBSPForestRegressor`) and scikit-learn's
:class:`~sklearn.tree.DecisionTreeRegressor` (CART) are fitted with the same
``max_leaf_nodes`` on a problem with oblique structure, and their held-out errors compared
per tree and per leaf in the whole model.
"""

# %%
# Data
# ----
# Four features: a smooth ridge along ``x0 + x1`` and a step across a slanted line in
# ``(x2, x3)``, two structures that lie in pairs of features, as Q-BSP cuts do. The error is
# measured against the noiseless target on held-out points.
import matplotlib.pyplot as plt
import numpy as np
from sklearn.metrics import mean_squared_error
from sklearn.tree import DecisionTreeRegressor

from sklearn_qbsp import QBSPForestRegressor, QBSPRegressor


def make_data(rng, n):
    """Inputs, noisy targets and noiseless targets."""
    X = rng.uniform(-1.0, 1.0, size=(n, 4))
    f = np.sin(1.5 * (X[:, 0] + X[:, 1])) + (X[:, 2] - 0.5 * X[:, 3] > 0.0)
    return X, f + 0.3 * rng.normal(size=n), f


rng = np.random.default_rng(0)
X, y, _ = make_data(rng, 3000)
X_test, _, f_test = make_data(rng, 5000)

# %%
# Fitting at each leaf budget
# ---------------------------
# The forest averages 5 independently fitted trees of ``max_leaf_nodes`` leaves each, so it
# holds 5 times the leaves of the tree; ``get_n_leaves`` counts them all. Its trees are
# fitted in parallel (``n_jobs=-1``); the fitted forest does not depend on ``n_jobs``.
models = {
    "Q-BSP tree": lambda leaves: QBSPRegressor(max_leaf_nodes=leaves, random_state=0),
    "Q-BSP forest, 5 trees": lambda leaves: QBSPForestRegressor(
        n_estimators=5, max_leaf_nodes=leaves, n_jobs=-1, random_state=0),
    "CART": lambda leaves: DecisionTreeRegressor(max_leaf_nodes=leaves, random_state=0),
}
budgets = [4, 8, 16, 32]
results = {name: {"leaves": [], "mse": []} for name in models}
for leaves in budgets:
    for name, make_model in models.items():
        model = make_model(leaves).fit(X, y)
        results[name]["leaves"].append(model.get_n_leaves())
        results[name]["mse"].append(mean_squared_error(f_test, model.predict(X_test)))

print(f"{'max_leaf_nodes':>14}" + "".join(f"{name:>24}" for name in models))
for i, leaves in enumerate(budgets):
    print(f"{leaves:>14}" + "".join(f"{results[name]['mse'][i]:>24.4f}" for name in models))

# %%
# Two views of "equal leaves"
# ---------------------------
# On the left, every model has the same ``max_leaf_nodes`` per tree; on the right, the
# errors are drawn against the leaves of the whole model, the size that matters for reading
# or verifying it.
fig, axes = plt.subplots(1, 2, figsize=(10.5, 4.2), sharey=True, layout="constrained")
for (name, result), marker in zip(results.items(), "os^", strict=True):
    axes[0].plot(budgets, result["mse"], marker=marker, label=name)
    axes[1].plot(result["leaves"], result["mse"], marker=marker, label=name)
axes[0].set_xlabel("max_leaf_nodes (leaves per tree)")
axes[1].set_xlabel("leaves in the whole model")
axes[0].set_ylabel("held-out MSE against the noiseless target")
for ax, ticks in zip(axes, [budgets, [4, 8, 16, 32, 64, 128]], strict=True):
    # Leaf counts double from point to point: a log axis spaces them evenly, and plain
    # numbers read better than powers of two.
    ax.set_xscale("log", base=2)
    ax.set_xticks(ticks, labels=[str(t) for t in ticks])
    ax.set_ylim(bottom=0.0)
axes[0].legend()
plt.show()

# %%
# The left panel shows what oblique cuts buy at a fixed tree size (the Q-BSP tree against
# CART) and what averaging differently cut trees adds to them (the forest against the
# tree). The right panel shows what the forest's gain costs in size: compare the forest with
# the single tree that holds about as many leaves. A forest suits prediction; a model to
# read or to verify is better a single tree.
