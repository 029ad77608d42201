"""Readable exports of fitted Q-BSP trees, in original feature units."""

from __future__ import annotations

import numpy as np
from sklearn.utils.validation import check_is_fitted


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
    model : QBSPRegressor
        A fitted model.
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
    d = model.n_features_in_
    if feature_names is None:
        feature_names = [f"x{i}" for i in range(d)]
    feature_names = list(feature_names)
    if len(feature_names) != d:
        raise ValueError(f"feature_names has {len(feature_names)} names but the model has "
                         f"{d} features.")
    if output_names is None:
        output_names = [f"output {j}" for j in range(model.n_outputs_)]
    output_names = list(output_names)
    if len(output_names) != model.n_outputs_:
        raise ValueError(f"output_names has {len(output_names)} names but the model has "
                         f"{model.n_outputs_} outputs.")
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
    if output_names is None:
        output_names = [f"action {a}" for a in range(n_actions)]
    output_names = list(output_names)
    if len(output_names) != n_actions:
        raise ValueError(f"output_names has {len(output_names)} names but the model has "
                         f"{n_actions} actions.")
    text = ["Q(s, a) = V(s) + A(s, a); the greedy action maximises A.\n",
            "V (state value):\n", export_text(model.value_, feature_names, decimals=decimals)]
    if n_actions == 2:
        text += [f"{output_names[0]} - {output_names[1]} (the Q gap; A = +/- gap / 2):\n",
                 export_text(model.advantage_, feature_names, decimals=decimals)]
    else:
        text.append(export_text(model.advantage_, feature_names,
                                [f"A({name})" for name in output_names], decimals))
    return "".join(text)
