"""The printed rules, read back as a person would: parsed, evaluated in original units, and
compared with ``predict``."""

import re

import numpy as np
import pandas as pd
import pytest

from sklearn_qbsp import DuelingQBSPRegressor, QBSPForestRegressor, QBSPRegressor, export_text

FEATURES = ["cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"]
#: CartPole-like scales, so that a rule in scaled rather than original units would show.
SCALE = np.array([1.0, 2.0, 0.05, 0.5])
DIGITS = 4
#: Largest relative error of a number printed with DIGITS significant digits.
ROUNDING = 0.5 * 10.0 ** (1 - DIGITS)

RULE = re.compile(r"(?P<lead>\S+)(?P<rest>(?: [+-] \S+\*\S+)*) (?P<op><=|>=|<|>) (?P<t>\S+)")
#: A leaf: its value, or with linear leaves its equation ``b0 + b1*x1 - b2*x2 ...``, which a
#: dueling model's compressed advantage trees wrap as ``s*sinh((b0 + b1*x1 ...)/s)``.
LEAF = re.compile(r"value: (?:(?P<s>[^\s*()]+)\*sinh\(\()?(?P<v>[^\s()]+)"
                  r"(?P<terms>(?: [+-] [^\s()]+\*[^\s()]+)*)(?(s)\)/(?P=s)\)) "
                  r"\((?P<what>samples|weight): (?P<w>\S+)\)")
TERM = re.compile(r" ([+-]) (\S+)\*(\S+)")
OPS = {"<=": np.less_equal, ">=": np.greater_equal, "<": np.less, ">": np.greater}


def _blocks(text: str) -> list[tuple[str, list[str]]]:
    """Every tree of a printed model as (the header line above it, its branch lines)."""
    blocks = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("|"):
            if not blocks or blocks[-1][1] is None:
                blocks[-1:] = [(blocks[-1][0] if blocks else "", [])]
            blocks[-1][1].append(line)
        else:
            if blocks and blocks[-1][1] is None:
                blocks.pop()
            blocks.append((line, None))
    return [(header, lines) for header, lines in blocks if lines is not None]


def _evaluate(lines: list[str], X: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each row's printed leaf value, that value's rounding bound, and whether the row lies
    within the rounding of a printed threshold on its way down (its branch is then ambiguous).
    """
    n = len(X)
    value, bound = np.full(n, np.nan), np.zeros(n)
    near = np.zeros(n, dtype=bool)
    # Rows still descending, and the depth whose branch lines they read next: a row takes
    # the first branch at its depth whose rule it satisfies, and skips deeper lines until then.
    depth = np.zeros(n, dtype=int)
    for line in lines:
        level = line.count("|   ")
        body = line[line.index("|--- ") + 5:]
        here = np.isnan(value) & (depth == level)
        leaf = LEAF.fullmatch(body)
        if leaf:
            v = np.full(n, float(leaf["v"]))
            size = np.abs(v)
            for sign, c, name in TERM.findall(leaf["terms"]):
                term = float(c) * (-1 if sign == "-" else 1) * X[name].to_numpy()
                v, size = v + term, size + np.abs(term)
            # Every printed number is rounded: the bound adds up each term's rounding.
            error = ROUNDING * size
            if leaf["s"]:
                # s*sinh(u/s) moves by cosh(u/s) per unit of u and by sinh(t) - t*cosh(t)
                # per unit of s (t = u/s); the 1.01 covers the second-order terms.
                s = float(leaf["s"])
                t = v / s
                error = 1.01 * (np.cosh(t) * error
                                + ROUNDING * s * np.abs(np.sinh(t) - t * np.cosh(t)))
                v = s * np.sinh(t)
            value[here] = v[here]
            bound[here] = error[here]
            continue
        rule = RULE.fullmatch(body)
        assert rule, body
        terms = [(1.0, rule["lead"])] + [
            (float(c) * (-1 if s == "-" else 1), name)
            for s, c, name in TERM.findall(rule["rest"])]
        assert all(c != 0 for c, _ in terms), body
        threshold = float(rule["t"])
        lhs = sum(c * X[name].to_numpy() for c, name in terms)
        slack = 2 * ROUNDING * (sum(abs(c) * np.abs(X[name].to_numpy())
                                    for c, name in terms[1:]) + abs(threshold))
        near |= here & (np.abs(lhs - threshold) <= slack)
        depth[here & OPS[rule["op"]](lhs, threshold)] += 1
    assert not np.isnan(value).any()
    return value, bound, near


def _data(n: int, seed: int) -> tuple[pd.DataFrame, np.ndarray]:
    S = np.random.default_rng(seed).normal(size=(n, 4)) * SCALE
    Q = np.column_stack([S[:, 0] + 20 * S[:, 2] + S[:, 3], -S[:, 0] - 20 * S[:, 2],
                         np.sin(S[:, 1]) + 5 * S[:, 2] * S[:, 3]])
    return pd.DataFrame(S, columns=FEATURES), Q


def _tree(leaf_model="constant"):
    return (QBSPRegressor(max_leaf_nodes=8, n_particles=5, leaf_model=leaf_model,
                          random_state=0), 2, None)


def _forest(combine, leaf_model="constant"):
    return (QBSPForestRegressor(3, combine=combine, max_leaf_nodes=6, n_particles=5,
                                leaf_model=leaf_model, random_state=0), 2, None)


def _dueling(n_actions, leaf_model="constant"):
    # Fractional weights, as distill's Q-gap weights are: the leaves print a weight.
    return (DuelingQBSPRegressor(6, 6, n_particles=5, leaf_model=leaf_model, random_state=0),
            n_actions, np.random.default_rng(1).uniform(0.5, 1.5, 800))


def _combination(model, blocks) -> np.ndarray:
    """How the printed trees make the prediction, as (n_outputs, n_blocks), read from the
    headers the text prints."""
    headers = [header for header, _ in blocks]
    if isinstance(model, DuelingQBSPRegressor):
        assert headers[0] == "V (state value):"
        if model.n_outputs_ == 2:
            assert headers[1].endswith("(the Q gap; A = +/- gap / 2):")
            return np.array([[1.0, 0.5], [1.0, -0.5]])
        assert headers[1:] == [f"A(action {a}):" for a in range(model.n_outputs_)]
        return np.column_stack([np.ones(model.n_outputs_), np.eye(model.n_outputs_)])
    n_trees = getattr(model, "n_estimators", 1)
    assert headers[-1] == f"output {model.n_outputs_ - 1}:"
    share = 1 / n_trees if getattr(model, "combine", "sum") == "mean" else 1.0
    return np.tile(np.eye(model.n_outputs_), n_trees) * share


@pytest.mark.parametrize("leaf_model", ["constant", "linear"])
@pytest.mark.parametrize("make", [_tree, lambda lm: _forest("mean", lm),
                                  lambda lm: _forest("sum", lm), lambda lm: _dueling(2, lm),
                                  lambda lm: _dueling(3, lm)],
                         ids=["tree", "forest-mean", "forest-sum", "dueling-2", "dueling-3"])
def test_printed_rules_reproduce_predict(make, leaf_model):
    model, n_outputs, weight = make(leaf_model)
    X, Q = _data(800, 0)
    model.fit(X, Q[:, :n_outputs], sample_weight=weight)
    text = export_text(model, digits=DIGITS)
    # Linear leaves print their equation, constant leaves a number.
    equations = [m["terms"] for m in LEAF.finditer(text)]
    assert all(equations) if leaf_model == "linear" else not any(equations)
    # Only linear leaves of compressed advantages need the sinh to be read in Q units.
    assert ("sinh" in text) == (isinstance(model, DuelingQBSPRegressor)
                                and leaf_model == "linear")
    # The DataFrame's column names, not x0, x1, ...
    assert "x0" not in text and "pole_angle" in text
    assert ("weight: " in text) == (weight is not None) != ("samples: " in text)
    blocks = _blocks(text)
    M = _combination(model, blocks)
    X_test, _ = _data(1000, 1)
    leaves = [_evaluate(lines, X_test) for _, lines in blocks]
    values = np.column_stack([v for v, _, _ in leaves])
    bounds = np.column_stack([b for _, b, _ in leaves])
    near = np.any([n for _, _, n in leaves], axis=0)
    # Measured: 1 to 10 of the 1,000 rows lie that close to a printed threshold.
    assert near.mean() < 0.02
    printed = values @ M.T
    tolerance = bounds @ np.abs(M).T + 1e-9 * np.abs(printed)
    error = np.abs(printed - model.predict(X_test))[~near]
    assert np.all(error <= tolerance[~near])


def test_samples_count_integer_weights_and_rules_read_forwards():
    X, Q = _data(300, 2)
    model = QBSPRegressor(max_leaf_nodes=4, n_particles=5, random_state=0).fit(
        X, Q[:, 0], sample_weight=np.full(300, 2.0))
    text = export_text(model)
    counts = [int(m["w"]) for m in LEAF.finditer(text) if m["what"] == "samples"]
    assert sum(counts) == 600 == 2 * len(X)
    # Every cut starts with the feature of the largest coefficient, written without one.
    assert all(RULE.fullmatch(line.split("|--- ")[1])["lead"] in FEATURES
               for line in text.splitlines() if "value:" not in line)
