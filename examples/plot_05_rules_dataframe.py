"""
Reading the rules of a tree fitted on a DataFrame
=================================================

A Q-BSP tree is small enough to read. Fitted on a pandas DataFrame, it remembers the column
names (``feature_names_in_``, as scikit-learn's estimators do), and
:func:`~sklearn_qbsp.export_text` and :func:`~sklearn_qbsp.plot_tree` print its cuts with
them, in the original units of the columns.
"""

# %%
# A table with named columns
# --------------------------
# A made-up cooling load: high when it is hot and humid, and the hotter it is, the less
# humidity it takes; wind brings it down a little. The threshold is a slanted line in
# (temperature, humidity), the kind of rule one oblique cut states.
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from sklearn_qbsp import QBSPRegressor, export_text, plot_tree

rng = np.random.default_rng(0)
n = 2000
weather = pd.DataFrame({
    "temperature": rng.uniform(10.0, 40.0, n),   # degrees Celsius
    "humidity": rng.uniform(20.0, 100.0, n),     # percent
    "wind": rng.uniform(0.0, 10.0, n),           # metres per second
})
hot = weather["temperature"] + 0.1 * weather["humidity"] > 32.0
load = 3.0 * hot - 0.1 * weather["wind"] + 0.2 * rng.normal(size=n)
print(weather.head())

# %%
# Fitting and printing the rules
# ------------------------------
# Four leaves keep the rules short. No feature names are passed: they come from the
# DataFrame's columns.
model = QBSPRegressor(max_leaf_nodes=4, random_state=0).fit(weather, load)
print("features:", list(model.feature_names_in_))
print(export_text(model))

# %%
# Each cut is one linear inequality in two columns, divided by its larger coefficient so that
# it reads as a threshold on one column corrected by a term in another; compare the first
# cut with the rule that made the data, ``temperature + 0.1 * humidity > 32``. Leaves show
# the posterior mean and the number of training rows they hold.
#
# Predicting from a DataFrame checks the columns against the ones seen in ``fit``, as
# scikit-learn does.
new_days = pd.DataFrame({"temperature": [25.0, 35.0], "humidity": [40.0, 80.0],
                         "wind": [2.0, 2.0]})
mean, std = model.predict(new_days, return_std=True)
print(new_days.assign(predicted_load=mean, predictive_std=std).round(2))

# %%
# The tree as a picture
# ---------------------
# :func:`~sklearn_qbsp.plot_tree` draws the same tree: each internal node shows its cut, the
# arrow marked ``yes`` leads to the rows that satisfy it, and leaves are shaded by their
# value.
plot_tree(model, output_names=["cooling load"])
plt.show()

# %%
# For a graph layout, :func:`~sklearn_qbsp.export_graphviz` writes the same tree as DOT
# source for Graphviz.
