"""Compile the package's numba kernels once, at set-up, so that no user process has to.

numba compiles a kernel on its first call and keeps the machine code in its on-disk cache
(``cache=True``, next to the package's modules), so the first fit in a fresh install pays for
compiling every kernel of the sampler, the online extension and prediction, and every later
process loads them. The README's set-up commands (``scripts/main.sh``, ``scripts/test.sh``) run
this script after installing, so the first fit a user makes loads the cache instead. It fits
a tree, streams into it, and fits a forest and a dueling student on small data, which calls
every kernel with the argument types the estimators use; it prints the seconds it took.
"""

import time

import numpy as np

from sklearn_qbsp import DuelingQBSPRegressor, QBSPForestRegressor, QBSPRegressor


def main() -> None:
    start = time.perf_counter()
    rng = np.random.default_rng(0)
    X = rng.normal(size=(400, 3))
    y = X[:, 0] + 0.1 * rng.normal(size=400)
    tree = QBSPRegressor(max_leaf_nodes=8, n_particles=4, random_state=0).fit(X, y)
    tree.predict(X, return_std=True)
    tree.apply(X)
    # Far points make the extension insert cuts; near ones take the fast path.
    tree.partial_fit(np.vstack((X[:50], X[:50] + 10.0)), np.concatenate((y[:50], y[:50])))
    QBSPForestRegressor(n_estimators=2, combine="sum", max_leaf_nodes=4, n_particles=4,
                        random_state=0).fit(X, y).predict(X, return_std=True)
    Q = np.column_stack((X[:, 0], -X[:, 0], X[:, 1]))
    DuelingQBSPRegressor(4, 4, n_particles=4, selection="weight",
                         random_state=0).fit(X, Q).predict(X)
    print(f"numba kernels compiled and cached in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
