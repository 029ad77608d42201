"""Readable exports of fitted Q-BSP trees, in original feature units."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from sklearn.utils.validation import check_is_fitted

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


def _format_rule(terms, threshold, decimals: int) -> str:
    if len(terms) == 1:
        coef, name = terms[0]
        op = "<=" if coef > 0 else ">="
        return f"{name} {op} {threshold / coef:.{decimals}f}"
    parts = []
    for a, (coef, name) in enumerate(terms):
        sign = "-" if coef < 0 else ("+" if a else "")
        sep = " " if a else ""
        parts.append(f"{sep}{sign}{' ' if a else ''}{abs(coef):.{decimals}f}*{name}")
    return f"{''.join(parts)} <= {threshold:.{decimals}f}"


def export_text(model, feature_names=None, output_names=None, decimals: int = 3) -> str:
    """Text rendering of every output tree of a fitted model, cuts in original units.

    Each cut reads ``a*x1 + b*x2 <= t`` with ``a^2 + b^2 = 1`` (a cut on a single feature reads
    ``x1 <= t``); the left branch holds the rows that satisfy it. Leaves show the posterior
    mean and the weighted number of training samples.

    Parameters
    ----------
    model : QBSPRegressor, DuelingQBSPRegressor or QBSPForestRegressor
        A fitted model. A dueling model prints its value tree, then its advantage trees; a
        forest prints one block per tree (and per output).
    feature_names : sequence of str, default=None
        Names of the features; ``x0, x1, ...`` when omitted.
    output_names : sequence of str, default=None
        Names of the outputs, one block each; ``output 0, ...`` when omitted.
    decimals : int, default=3
        Digits after the decimal point.

    Returns
    -------
    text : str
        The rules, one line per node.
    """
    check_is_fitted(model)
    if hasattr(model, "value_"):
        return _export_dueling(model, feature_names, output_names, decimals)
    if hasattr(model, "estimators_"):
        return _export_forest(model, feature_names, output_names, decimals)
    feature_names = _checked_names(feature_names, model.n_features_in_, "x{}", "feature_names",
                           "features")
    output_names = _checked_names(output_names, model.n_outputs_, "output {}", "output_names",
                          "outputs")
    names = [*feature_names, "1"]
    lines = []
    for j, tree in enumerate(model.trees_):
        if model.n_outputs_ > 1:
            lines.append(f"{output_names[j]}:")
        values = model.y_center_[j] + model.y_scale_[j] * tree.node_mean()
        stack = [(0, 0, "")]
        while stack:
            node, depth, prefix = stack.pop()
            pad = "|   " * depth
            if tree.left[node] < 0:
                lines.append(f"{pad}{prefix}value: {values[node]:.{decimals}f} "
                             f"(samples: {tree.stats[node, 0]:.6g})")
                continue
            terms, thr = oblique_rule(model, tree, node, names)
            rule = _format_rule(terms, thr, decimals)
            lines.append(f"{pad}{prefix}{rule}")
            stack.append((tree.right[node], depth + 1, "else: "))
            stack.append((tree.left[node], depth + 1, ""))
    return "\n".join(lines) + "\n"


def _export_dueling(model, feature_names, output_names, decimals: int) -> str:
    """Value tree, then advantage trees: ``Q(s, a) = V(s) + A(s, a)``."""
    n_actions = model.n_outputs_
    output_names = _checked_names(output_names, n_actions, "action {}", "output_names", "actions")
    text = ["Q(s, a) = V(s) + A(s, a); the greedy action maximises A.\n",
            "V (state value):\n", export_text(model.value_, feature_names, decimals=decimals)]
    if n_actions == 2:
        text += [f"{output_names[0]} - {output_names[1]} (the Q gap; A = +/- gap / 2):\n",
                 export_text(model.advantage_, feature_names, decimals=decimals)]
    else:
        text.append(export_text(model.advantage_, feature_names,
                                [f"A({name})" for name in output_names], decimals))
    return "".join(text)


def _export_forest(model, feature_names, output_names, decimals: int) -> str:
    """One block per tree of a forest, each holding one block per output."""
    n = len(model.estimators_)
    combined = "their mean" if model.combine == "mean" else "their sum"
    text = [f"{n} trees per output; the prediction is {combined}.\n"]
    for i, tree in enumerate(model.estimators_):
        block = export_text(tree, feature_names, output_names, decimals)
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


def _tree_blocks(model, output_names=None) -> list[tuple[str, QBSPRegressor, int]]:
    """Every tree of a fitted model, in the order :func:`export_text` prints them.

    Parameters
    ----------
    model : QBSPRegressor, DuelingQBSPRegressor or QBSPForestRegressor
        A fitted model.
    output_names : sequence of str, default=None
        Names of the outputs (actions, for a dueling model).

    Returns
    -------
    blocks : list of (str, QBSPRegressor, int)
        A title, the regressor that holds the tree and the tree's index in its ``trees_``:
        for a regressor its output trees; for a dueling model the value tree, then the
        advantage trees (one tree of the gap ``Q_0 - Q_1`` with two actions); for a forest
        the trees of each estimator in turn.
    """
    check_is_fitted(model)
    if hasattr(model, "value_"):
        names = _checked_names(output_names, model.n_outputs_, "action {}", "output_names",
                               "actions")
        if model.n_outputs_ == 2:
            advantage = [(f"{names[0]} - {names[1]} (Q gap)", model.advantage_, 0)]
        else:
            advantage = [(f"A({name})", model.advantage_, a) for a, name in enumerate(names)]
        return [("V (state value)", model.value_, 0), *advantage]
    names = _checked_names(output_names, model.n_outputs_, "output {}", "output_names",
                           "outputs")
    if hasattr(model, "estimators_"):
        return [(f"tree {i}" + (f": {name}" if model.n_outputs_ > 1 else ""), tree, j)
                for i, tree in enumerate(model.estimators_) for j, name in enumerate(names)]
    return [(name, model, j) for j, name in enumerate(names)]


def _node_labels(regressor: QBSPRegressor, j: int, feature_names, decimals: int) -> list[str]:
    """Text of every node of output tree ``j``: the cut of an internal node as
    :func:`export_text` prints it, ``value: v`` and ``samples: n`` lines for a leaf."""
    tree = regressor.trees_[j]
    names = [*feature_names, "1"]
    values = regressor.y_center_[j] + regressor.y_scale_[j] * tree.node_mean()
    return [f"value: {values[k]:.{decimals}f}\nsamples: {tree.stats[k, 0]:.6g}"
            if tree.left[k] < 0 else
            _format_rule(*oblique_rule(regressor, tree, k, names), decimals)
            for k in range(tree.n_nodes)]


def _dot_string(text: str) -> str:
    """A DOT quoted string; newlines become centred line breaks."""
    escaped = text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{escaped}"'


def export_graphviz(model, feature_names=None, output_names=None, decimals: int = 3) -> str:
    """DOT source of every tree of a fitted model, for Graphviz.

    Each tree is one cluster of the digraph: internal nodes show their cut as
    :func:`export_text` prints it, with the edge to the rows that satisfy it labelled
    ``yes`` and the other ``no``; leaves show the posterior mean and the weighted number of
    training samples. Render with ``dot -Tpng tree.dot -o tree.png``, or
    ``graphviz.Source(text)``.

    Parameters
    ----------
    model : QBSPRegressor, DuelingQBSPRegressor or QBSPForestRegressor
        A fitted model; a dueling model gets a cluster for its value tree and one per
        advantage tree, a forest one per tree and output.
    feature_names : sequence of str, default=None
        Names of the features; ``x0, x1, ...`` when omitted.
    output_names : sequence of str, default=None
        Names of the outputs (actions, for a dueling model), used in the cluster titles.
    decimals : int, default=3
        Digits after the decimal point.

    Returns
    -------
    dot : str
        The DOT source of one ``digraph``.
    """
    blocks = _tree_blocks(model, output_names)
    feature_names = _checked_names(feature_names, model.n_features_in_, "x{}",
                                   "feature_names", "features")
    lines = ["digraph QBSP {",
             '    graph [fontname="Helvetica"];',
             '    node [shape=box, style="rounded,filled", fillcolor=white, '
             'fontname="Helvetica"];',
             '    edge [fontname="Helvetica"];']
    for b, (title, regressor, j) in enumerate(blocks):
        tree = regressor.trees_[j]
        lines += [f"    subgraph cluster_{b} {{", f"        label={_dot_string(title)};"]
        for k, label in enumerate(_node_labels(regressor, j, feature_names, decimals)):
            fill = ', fillcolor="#dbe9f6"' if tree.left[k] < 0 else ""
            lines.append(f"        t{b}_n{k} [label={_dot_string(label)}{fill}];")
        for k in np.flatnonzero(tree.left >= 0):
            lines += [f'        t{b}_n{k} -> t{b}_n{tree.left[k]} [label="yes"];',
                      f'        t{b}_n{k} -> t{b}_n{tree.right[k]} [label="no"];']
        lines.append("    }")
    lines.append("}")
    return "\n".join(lines) + "\n"
