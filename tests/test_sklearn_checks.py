"""scikit-learn's estimator checks."""

from sklearn.utils.estimator_checks import parametrize_with_checks

from sklearn_qbsp import DuelingQBSPRegressor, QBSPForestRegressor, QBSPRegressor


@parametrize_with_checks([
    QBSPRegressor(n_particles=5, random_state=0),
    QBSPRegressor(),
    QBSPRegressor(n_particles=5, leaf_model="linear", random_state=0),
    QBSPForestRegressor(n_estimators=3, n_particles=5, random_state=0),
    # Its later trees fit residuals of rounding noise where the first fits the check's 15
    # samples exactly; the proposal's screening ignores such noise (a leaf whose sum of
    # squares is below 1e-9 of its sum of squared targets counts as constant, and shares are
    # cut to 9 digits), so repeated rows and integer weights grow the same trees.
    QBSPForestRegressor(n_estimators=3, combine="sum", n_particles=5, random_state=0),
    # Multi-output only: the checks fit it Q-values of one action, shape (n, 1).
    DuelingQBSPRegressor(n_particles=5, random_state=0),
    DuelingQBSPRegressor(n_particles=5, value_leaf_model="linear", random_state=0),
])
def test_sklearn_compatible(estimator, check):
    check(estimator)
