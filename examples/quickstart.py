"""Quick start: an oblique boundary that CART needs a staircase for.

Run with ``python examples/quickstart.py``; prints the fitted rules and a comparison with
scikit-learn's CART at several leaf counts.
"""

import numpy as np
from sklearn.metrics import mean_squared_error
from sklearn.tree import DecisionTreeRegressor

from sklearn_qbsp import QBSPRegressor, export_text


def make_data(rng: np.random.Generator, n: int):
    X = rng.uniform(-1, 1, size=(n, 2))
    y = np.where(X[:, 0] + 0.7 * X[:, 1] > 0.1, 1.0, 0.0) + 0.1 * rng.normal(size=n)
    return X, y


def main() -> None:
    rng = np.random.default_rng(0)
    X, y = make_data(rng, 3000)
    X_test, y_test = make_data(rng, 5000)
    model = QBSPRegressor(max_leaf_nodes=4, random_state=0).fit(X, y)
    print("Q-BSP tree with 4 leaves:")
    print(export_text(model, feature_names=["speed", "angle"]))
    mean, std = model.predict(X_test[:3], return_std=True)
    for row, m, s in zip(X_test[:3], mean, std, strict=True):
        print(f"  x = {np.round(row, 2)}: prediction {m:.3f} +/- {s:.3f}")
    print("\nTest MSE by number of leaves")
    print(f"{'leaves':>6} {'Q-BSP':>8} {'CART':>8}")
    for leaves in (2, 4, 8, 16, 32):
        qbsp = QBSPRegressor(max_leaf_nodes=leaves, random_state=0).fit(X, y)
        cart = DecisionTreeRegressor(max_leaf_nodes=leaves, random_state=0).fit(X, y)
        print(f"{leaves:>6} {mean_squared_error(y_test, qbsp.predict(X_test)):8.4f} "
              f"{mean_squared_error(y_test, cart.predict(X_test)):8.4f}")


if __name__ == "__main__":
    main()
