"""
Learning a stream with ``partial_fit``
======================================

``partial_fit`` learns a stream batch by batch in bounded memory: each batch extends the
tree (exact leaf statistics, a cost linear in the batch) and, now and then, a refresh
resamples the tree's late stages on a memory of weighted points (see the user guide,
*Streaming with partial_fit*). Here a tree learns a stream of batches and, after each
batch, is compared on held-out data with a tree refitted from scratch with ``fit`` on every
row seen so far, which is what one would do without ``partial_fit``.
"""

# %%
# A stationary stream
# -------------------
# Two features, a smooth term in ``x0`` plus a step across the diagonal, and noise. The
# held-out error is measured against the noiseless target, so zero is the best possible.
from time import perf_counter

import matplotlib.pyplot as plt
import numpy as np
from sklearn.metrics import mean_squared_error

from sklearn_qbsp import QBSPRegressor


def make_data(rng, n):
    """Inputs, noisy targets and noiseless targets."""
    X = rng.uniform(-1.0, 1.0, size=(n, 2))
    f = np.sin(2.0 * X[:, 0]) + (X[:, 0] + X[:, 1] > 0.0)
    return X, f + 0.3 * rng.normal(size=n), f


rng = np.random.default_rng(0)
n_batches, batch_size = 20, 500
X_stream, y_stream, _ = make_data(rng, n_batches * batch_size)
X_test, _, f_test = make_data(rng, 5000)

# %%
# Streaming against refitting
# ---------------------------
# The same parameters and seed for both; only the way the data arrive differs.
params = {"max_leaf_nodes": 16, "random_state": 0}
online = QBSPRegressor(**params)
seen, errors, seconds = [], {"partial_fit": [], "fit": []}, {"partial_fit": 0.0, "fit": 0.0}
for b in range(n_batches):
    batch = slice(b * batch_size, (b + 1) * batch_size)
    start = perf_counter()
    online.partial_fit(X_stream[batch], y_stream[batch])
    seconds["partial_fit"] += perf_counter() - start

    # Without partial_fit, the only way to use every row is to refit on all of them.
    so_far = slice(0, (b + 1) * batch_size)
    start = perf_counter()
    refit = QBSPRegressor(**params).fit(X_stream[so_far], y_stream[so_far])
    seconds["fit"] += perf_counter() - start

    seen.append((b + 1) * batch_size)
    errors["partial_fit"].append(mean_squared_error(f_test, online.predict(X_test)))
    errors["fit"].append(mean_squared_error(f_test, refit.predict(X_test)))

for how in errors:
    print(f"{how:11}: held-out MSE {errors[how][-1]:.4f} after the last batch, "
          f"{seconds[how]:.2f} s of training over the whole stream")

# %%
# The first ``partial_fit`` is a ``fit`` on the first batch, so the two curves start at the
# same point. After that, a ``partial_fit`` costs in proportion to the batch it reads (its
# refreshes included, on average), while each refit reads the whole stream so far: the
# refits' total time grows with the square of the stream's length. The wall times above
# come from this build's machine.
fig, ax = plt.subplots(figsize=(7.5, 4.2), layout="constrained")
ax.plot(seen, errors["partial_fit"], "o-", label="one tree, partial_fit on each batch")
ax.plot(seen, errors["fit"], "s--", label="a new tree, fit on every row so far")
ax.set_xlabel("rows seen")
ax.set_ylabel("held-out MSE against the noiseless target")
ax.set_ylim(bottom=0.0)
ax.legend()
plt.show()

# %%
# The refitted trees are independent runs of a random search, so their error jumps from
# batch to batch; the streamed tree carries its cuts over, and keeps every leaf's
# statistics exact, so its error moves smoothly. With enough rows the refit, which regrows
# every cut on all the data, may end lower: ``partial_fit`` buys its bounded cost by
# regrowing only the late stages of the tree on a memory of the stream.
