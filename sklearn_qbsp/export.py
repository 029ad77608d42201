"""Readable exports of fitted Q-BSP trees, in original feature units."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from sklearn.utils.validation import check_is_fitted

from .dueling import _expand_advantage, _expanded_equation

if TYPE_CHECKING:
    from .tree import QBSPRegressor


def oblique_rule(model, tree, node: int, feature_names) -> tuple[list[tuple[float, str]], float]:
    """Cut of ``node`` as ``(coefficient, feature name)`` terms and a threshold, original units,
    scaled so the coefficients have unit norm."""
    feat, coef, threshold = model._routing(tree)
    names = [feature_names[f] for f in feat[node]]
    c = coef[node].copy()
    t = threshold[node]
    if feat[node, 0] == feat[node, 1]:
        c = np.array([c[0], 0.0])
    norm = np.hypot(*c)
    c, t = c / norm, t / norm
    terms = [(float(ci), name) for ci, name in zip(c, names, strict=True) if ci != 0.0]
    return terms, float(t)


def _format_rule(terms, threshold: float, digits: int) -> tuple[str, str]:
    """A cut as the rule its left rows satisfy and the rule its right rows satisfy.

    The rule is divided by its largest coefficient, so it reads ``x <= t`` with a correction
    ``+ b*y`` of ``|b| <= 1``; dividing by a negative coefficient turns ``<=`` into ``>=``.
    Numbers keep ``digits`` significant digits, so a small coefficient prints as what it is.
    """
    lead = max(range(len(terms)), key=lambda i: abs(terms[i][0]))
    scale, name = terms[lead]
    ratios = [(coef / scale, other) for i, (coef, other) in enumerate(terms) if i != lead]
    others = "".join(f" {'-' if ratio < 0 else '+'} {abs(ratio):.{digits}g}*{other}"
                     for ratio, other in ratios)
    # Adding 0.0 turns a threshold of -0.0 into 0.0, which prints without the sign.
    bound = f"{threshold / scale + 0.0:.{digits}g}"
    satisfied, violated = ("<=", ">") if scale > 0 else (">=", "<")
    return (f"{name}{others} {satisfied} {bound}", f"{name}{others} {violated} {bound}")


def _node_texts(regressor: QBSPRegressor, j: int, feature_names, digits: int,
                scale: float = np.inf) -> list[tuple[str, str]]:
    """Text of every node of output tree ``j``: an internal node's rules for its left and
    right rows (:func:`_format_rule`), a leaf's ``value: v`` and its weight.

    A leaf's weight reads ``samples: n`` when every leaf of the tree holds an integer weight
    (unit or repeat-count sample weights) and ``weight: w`` otherwise. ``scale`` is a dueling
    model's ``advantage_scale_`` for its advantage trees (see :func:`_leaf_equations`).
    """
    tree = regressor.trees_[j]
    names = [*feature_names, "1"]
    values = _leaf_equations(regressor, j, feature_names, digits, scale)
    weights = tree.stats[:, 0]
    counted = np.array_equal(weights, np.round(weights))
    return [(f"value: {values[k]}",
             f"samples: {weights[k]:.0f}" if counted else f"weight: {weights[k]:.{digits}g}")
            if tree.left[k] < 0 else
            _format_rule(*oblique_rule(regressor, tree, k, names), digits)
            for k in range(tree.n_nodes)]


def _leaf_values(regressor: QBSPRegressor, j: int, scale: float = np.inf) -> np.ndarray:
    """Every node's posterior mean of output tree ``j`` in the user's units: a dueling
    model's advantage trees (``scale`` its ``advantage_scale_``) mapped back to Q units."""
    tree = regressor.trees_[j]
    return _expand_advantage(regressor.y_center_[j] + regressor.y_scale_[j] * tree.node_mean(),
                             scale)


def _leaf_equations(regressor: QBSPRegressor, j: int, feature_names, digits: int,
                    scale: float = np.inf) -> list[str]:
    """Every node's value of output tree ``j`` as printed: the posterior mean, or with linear
    leaves the equation ``b0 + b1*x1 - b2*x2 ...`` in original units (terms whose slope is
    exactly zero left out).

    With a finite ``scale`` (a dueling model's compressed advantages) the mean is mapped back
    to Q units, and an equation, affine in the compressed target but not in Q, prints as
    ``s*sinh((b0 + b1*x1 ...)/s)``.
    """
    tree = regressor.trees_[j]
    if not tree.linear:
        return [f"{v:.{digits}g}" for v in _leaf_values(regressor, j, scale)]
    intercept, slope = regressor.leaf_linear_models_[j]
    return [_expanded_equation(f"{b0:.{digits}g}" + "".join(
        f" {'-' if c < 0 else '+'} {abs(c):.{digits}g}*{name}"
        for c, name in zip(row, feature_names, strict=True) if c != 0.0), scale, digits)
        for b0, row in zip(intercept, slope, strict=True)]


def _feature_names(model, feature_names) -> list[str]:
    """``feature_names``, else the model's ``feature_names_in_``, else ``x0, x1, ...``."""
    if feature_names is None:
        feature_names = getattr(model, "feature_names_in_", None)
    return _checked_names(feature_names, model.n_features_in_, "x{}", "feature_names",
                          "features")


def export_text(model, feature_names=None, output_names=None, digits: int = 4) -> str:
    """Text rendering of every output tree of a fitted model, cuts in original units.

    Every internal node prints two branch lines in the style of
    :func:`sklearn.tree.export_text`: the rule of its left rows, then, after the left
    subtree, the rule of its right rows. A cut reads ``x1 + b*x2 <= t`` (or ``>=``) with
    ``|b| <= 1``, ``x1`` the feature of the larger coefficient, and a cut on one feature
    ``x1 <= t``; a term whose coefficient is exactly zero is left out. Leaves show the
    posterior mean (with ``leaf_model="linear"`` the leaf's equation in original units,
    ``value: 1.23 + 0.5*x0 - 2.1*x3``) and the weight of their training rows:
    ``samples: n`` when every leaf of the tree holds an integer weight, ``weight: w``
    otherwise.

    A dueling model's advantage trees fit compressed advantages ``g = s * asinh(A / s)``
    (``s = advantage_scale_``, see :class:`~sklearn_qbsp.DuelingQBSPRegressor`), and their
    leaves print in Q units: a constant leaf its value mapped back, ``s * sinh(g / s)``; a
    linear leaf, affine in ``g`` but not in ``A``, as ``value: s*sinh((b0 + b1*x1 ...)/s)``
    with the number ``s`` written out. Without compression (``s = inf``) they print as any
    other leaf.

    Parameters
    ----------
    model : QBSPRegressor, DuelingQBSPRegressor or QBSPForestRegressor
        A fitted model. A dueling model prints its value tree, then its advantage trees; a
        forest prints one block per tree (and per output).
    feature_names : sequence of str, default=None
        Names of the features; the model's ``feature_names_in_`` (a fit on a pandas
        DataFrame) when omitted, else ``x0, x1, ...``.
    output_names : sequence of str, default=None
        Names of the outputs, one block each; ``output 0, ...`` when omitted.
    digits : int, default=4
        Significant digits of every printed number.

    Returns
    -------
    text : str
        The rules, one line per branch and leaf.
    """
    check_is_fitted(model)
    feature_names = _feature_names(model, feature_names)
    if hasattr(model, "value_"):
        return _export_dueling(model, feature_names, output_names, digits)
    if hasattr(model, "estimators_"):
        return _export_forest(model, feature_names, output_names, digits)
    return _export_regressor(model, feature_names, output_names, digits)


def _export_regressor(model: QBSPRegressor, feature_names, output_names, digits: int,
                      scale: float = np.inf) -> str:
    """:func:`export_text` of a regressor, its leaves mapped back by ``scale`` (a dueling
    model's ``advantage_scale_``, for its advantage trees)."""
    output_names = _checked_names(output_names, model.n_outputs_, "output {}", "output_names",
                                  "outputs")
    lines = []
    for j in range(model.n_outputs_):
        if model.n_outputs_ > 1:
            lines.append(f"{output_names[j]}:")
        tree = model.trees_[j]
        texts = _node_texts(model, j, feature_names, digits, scale)
        # Pending lines and nodes, last first: a right branch's line waits for the left
        # subtree, as in scikit-learn's export_text.
        stack: list[tuple[int, int] | str] = [(0, 0)]
        while stack:
            item = stack.pop()
            if isinstance(item, str):
                lines.append(item)
                continue
            node, depth = item
            pad = "|   " * depth + "|--- "
            first, second = texts[node]
            if tree.left[node] < 0:
                lines.append(f"{pad}{first} ({second})")
                continue
            lines.append(f"{pad}{first}")
            stack += [(tree.right[node], depth + 1), f"{pad}{second}",
                      (tree.left[node], depth + 1)]
    return "\n".join(lines) + "\n"


def _export_dueling(model, feature_names, output_names, digits: int) -> str:
    """Value tree, then advantage trees: ``Q(s, a) = V(s) + A(s, a)``."""
    n_actions = model.n_outputs_
    output_names = _checked_names(output_names, n_actions, "action {}", "output_names", "actions")
    text = ["Q(s, a) = V(s) + A(s, a); the greedy action maximises A.\n",
            "V (state value):\n", export_text(model.value_, feature_names, digits=digits)]
    scale = model.advantage_scale_
    if n_actions == 2:
        text += [f"{output_names[0]} - {output_names[1]} (the Q gap; A = +/- gap / 2):\n",
                 _export_regressor(model.advantage_, feature_names, None, digits, scale)]
    else:
        text.append(_export_regressor(model.advantage_, feature_names,
                                      [f"A({name})" for name in output_names], digits, scale))
    return "".join(text)


def _export_forest(model, feature_names, output_names, digits: int) -> str:
    """One block per tree of a forest, each holding one block per output."""
    n = len(model.estimators_)
    combined = "their mean" if model.combine == "mean" else "their sum"
    text = [f"{n} trees per output; the prediction is {combined}.\n"]
    for i, tree in enumerate(model.estimators_):
        block = export_text(tree, feature_names, output_names, digits)
        text += [f"tree {i}:\n", *(f"    {line}\n" for line in block.splitlines())]
    return "".join(text)


def _checked_names(names, n: int, default: str, what: str, unit: str) -> list[str]:
    """``names`` as a list of ``n`` strings, ``default.format(i)`` when omitted."""
    if names is None:
        return [default.format(i) for i in range(n)]
    names = list(names)
    if len(names) != n:
        raise ValueError(f"{what} has {len(names)} names but the model has {n} {unit}.")
    return names


def _tree_blocks(model, output_names=None) -> list[tuple[str, QBSPRegressor, int, float]]:
    """Every tree of a fitted model, in the order :func:`export_text` prints them.

    Parameters
    ----------
    model : QBSPRegressor, DuelingQBSPRegressor or QBSPForestRegressor
        A fitted model.
    output_names : sequence of str, default=None
        Names of the outputs (actions, for a dueling model).

    Returns
    -------
    blocks : list of (str, QBSPRegressor, int, float)
        A title, the regressor that holds the tree, the tree's index in its ``trees_`` and
        the scale its leaves are mapped back by (see :func:`_leaf_equations`): for a
        regressor its output trees; for a dueling model the value tree, then the advantage
        trees (one tree of the gap ``Q_0 - Q_1`` with two actions), those with the model's
        ``advantage_scale_``; for a forest the trees of each estimator in turn. The scale is
        ``inf`` (values as fitted) but for a dueling model's advantage trees.
    """
    check_is_fitted(model)
    if hasattr(model, "value_"):
        names = _checked_names(output_names, model.n_outputs_, "action {}", "output_names",
                               "actions")
        scale = model.advantage_scale_
        if model.n_outputs_ == 2:
            advantage = [(f"{names[0]} - {names[1]} (Q gap)", model.advantage_, 0, scale)]
        else:
            advantage = [(f"A({name})", model.advantage_, a, scale)
                         for a, name in enumerate(names)]
        return [("V (state value)", model.value_, 0, np.inf), *advantage]
    names = _checked_names(output_names, model.n_outputs_, "output {}", "output_names",
                           "outputs")
    if hasattr(model, "estimators_"):
        return [(f"tree {i}" + (f": {name}" if model.n_outputs_ > 1 else ""), tree, j, np.inf)
                for i, tree in enumerate(model.estimators_) for j, name in enumerate(names)]
    return [(name, model, j, np.inf) for j, name in enumerate(names)]


def _node_labels(regressor: QBSPRegressor, j: int, feature_names, digits: int,
                 scale: float = np.inf) -> list[str]:
    """Label of every node of output tree ``j``: an internal node's cut as the rule of its
    left rows, a leaf's value and weight on two lines (see :func:`export_text`; ``scale`` as
    in :func:`_leaf_equations`)."""
    return [f"{first}\n{second}" if regressor.trees_[j].left[k] < 0 else first
            for k, (first, second) in enumerate(_node_texts(regressor, j, feature_names,
                                                            digits, scale))]


def _dot_string(text: str) -> str:
    """A DOT quoted string; newlines become centred line breaks."""
    escaped = text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{escaped}"'


def export_graphviz(model, feature_names=None, output_names=None, digits: int = 4) -> str:
    """DOT source of every tree of a fitted model, for Graphviz.

    Each tree is one cluster of the digraph: internal nodes show their cut as
    :func:`export_text` prints it, with the edge to the rows that satisfy it labelled
    ``yes`` and the other ``no``; leaves show the posterior mean and the weight of their
    training rows, a dueling model's advantage leaves in Q units as :func:`export_text`
    prints them (a linear leaf as ``s*sinh((b0 + b1*x1 ...)/s)``). Render with
    ``dot -Tpng tree.dot -o tree.png``, or ``graphviz.Source(text)``.

    Parameters
    ----------
    model : QBSPRegressor, DuelingQBSPRegressor or QBSPForestRegressor
        A fitted model; a dueling model gets a cluster for its value tree and one per
        advantage tree, a forest one per tree and output.
    feature_names : sequence of str, default=None
        Names of the features; the model's ``feature_names_in_`` when omitted, else
        ``x0, x1, ...``.
    output_names : sequence of str, default=None
        Names of the outputs (actions, for a dueling model), used in the cluster titles.
    digits : int, default=4
        Significant digits of every printed number.

    Returns
    -------
    dot : str
        The DOT source of one ``digraph``.
    """
    blocks = _tree_blocks(model, output_names)
    feature_names = _feature_names(model, feature_names)
    lines = ["digraph QBSP {",
             '    graph [fontname="Helvetica"];',
             '    node [shape=box, style="rounded,filled", fillcolor=white, '
             'fontname="Helvetica"];',
             '    edge [fontname="Helvetica"];']
    for b, (title, regressor, j, scale) in enumerate(blocks):
        tree = regressor.trees_[j]
        lines += [f"    subgraph cluster_{b} {{", f"        label={_dot_string(title)};"]
        for k, label in enumerate(_node_labels(regressor, j, feature_names, digits, scale)):
            fill = ', fillcolor="#dbe9f6"' if tree.left[k] < 0 else ""
            lines.append(f"        t{b}_n{k} [label={_dot_string(label)}{fill}];")
        for k in np.flatnonzero(tree.left >= 0):
            lines += [f'        t{b}_n{k} -> t{b}_n{tree.left[k]} [label="yes"];',
                      f'        t{b}_n{k} -> t{b}_n{tree.right[k]} [label="no"];']
        lines.append("    }")
    lines.append("}")
    return "\n".join(lines) + "\n"
