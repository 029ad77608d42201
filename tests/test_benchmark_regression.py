"""The regression suite's oblique step: the cut direction it reads and the target it marks."""

import numpy as np
import pytest
from sklearn.tree import DecisionTreeRegressor

from benchmarks.suites.regression import (
    STEP_MODELS,
    STEP_NORMAL,
    _root_normal,
    oblique_step,
    step_table,
)
from sklearn_qbsp import QBSPRegressor


def test_oblique_step_is_the_issue_step():
    X, y = oblique_step(4000, 3)
    assert X.shape == (4000, 4) and X.min() >= -1.0 and X.max() <= 1.0
    above = X[:, 0] + 0.8 * X[:, 2] > 0.15
    # Noise N(0, 0.05^2): every point lies within 0.3 (6 sigma) of its side's level.
    assert np.all(np.abs(y - above) < 0.3)
    np.testing.assert_allclose(np.linalg.norm(STEP_NORMAL), 1.0)


def test_root_normal_of_cart_is_its_split_axis():
    X, _ = oblique_step(2000, 0)
    cart = DecisionTreeRegressor(max_leaf_nodes=2).fit(X, (X[:, 2] > 0.3).astype(float))
    np.testing.assert_array_equal(_root_normal(cart), [0.0, 0.0, 1.0, 0.0])


def test_root_normal_of_qbsp_follows_its_oblique_cut():
    # A clean step along x1 - x3 = 0: the root cut's normal must be (0, 1, 0, -1) / sqrt 2 up
    # to sign, in original units (the features are scaled differently to exercise the map).
    rng = np.random.default_rng(0)
    X = rng.uniform(-1.0, 1.0, (3000, 4)) * np.array([1.0, 3.0, 1.0, 3.0])
    y = (X[:, 1] - X[:, 3] > 0).astype(float)
    model = QBSPRegressor(max_leaf_nodes=2, n_moves=10, random_state=0).fit(X, y)
    normal = _root_normal(model)
    expected = np.array([0.0, 1.0, 0.0, -1.0]) / np.sqrt(2.0)
    assert abs(normal @ expected) > np.cos(np.radians(2.0)), normal


def _steps(r2_by_seed: dict[int, float]) -> list[dict]:
    models = {name: {"r2": 0.99, "angle_deg": 0.1, "fit_s": 0.2} for name in STEP_MODELS}
    return [{"seed": seed, "role": "held out" if seed >= 1000 else "development",
             "models": {**models, "qbsp": {"r2": r2, "angle_deg": 3.0, "fit_s": 0.1}}}
            for seed, r2 in r2_by_seed.items()]


@pytest.mark.parametrize("held_out_r2, expected", [(0.9801, "yes"), (0.9799, "no")])
def test_step_table_marks_the_target_on_every_seed(held_out_r2, expected):
    table = step_table(_steps({0: 0.99, 1: 0.985, 1000: 0.99, 1001: held_out_r2}))
    rows = {tuple(cell.strip() for cell in line.split("|")[1:3]): line
            for line in table.splitlines() if line.startswith("| QBSP")}
    default = STEP_MODELS["qbsp"]
    assert "| yes |" in rows[(default, "development")]
    assert f"| {expected} |" in rows[(default, "held out")]
    assert f"1001: {held_out_r2:.4f}" in rows[(default, "held out")]
