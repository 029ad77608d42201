"""scikit-learn's estimator checks, with no expected failures."""

from sklearn.utils.estimator_checks import parametrize_with_checks

from sklearn_qbsp import QBSPRegressor


@parametrize_with_checks([QBSPRegressor(n_particles=5, random_state=0), QBSPRegressor()])
def test_sklearn_compatible(estimator, check):
    check(estimator)
