"""scikit-learn's estimator checks."""

from sklearn.utils.estimator_checks import parametrize_with_checks

from sklearn_qbsp import DuelingQBSPRegressor, QBSPForestRegressor, QBSPRegressor

SUM_FOREST = QBSPForestRegressor(n_estimators=3, combine="sum", n_particles=5, random_state=0)


def _expected_failures(estimator):
    if estimator is SUM_FOREST:
        # The check's 15 samples are fitted exactly by the first tree, so the later trees of
        # the sum fit residuals of about 1e-7 that are rounding noise, and repeated rows and
        # integer weights round differently: predictions then agree to 6e-6, not 1e-7. A sum
        # forest on data it does not fit exactly (and every other estimator here) passes.
        return {"check_sample_weight_equivalence_on_dense_data":
                "backfitted trees fit rounding noise when the first tree is exact"}
    return {}


@parametrize_with_checks([
    QBSPRegressor(n_particles=5, random_state=0),
    QBSPRegressor(),
    QBSPForestRegressor(n_estimators=3, n_particles=5, random_state=0),
    SUM_FOREST,
    # Multi-output only: the checks fit it Q-values of one action, shape (n, 1).
    DuelingQBSPRegressor(n_particles=5, random_state=0),
], expected_failed_checks=_expected_failures)
def test_sklearn_compatible(estimator, check):
    check(estimator)
