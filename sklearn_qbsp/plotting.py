"""Matplotlib pictures of fitted Q-BSP trees: the tree itself and its cells on a 2-D slice.

Importing this module imports matplotlib (the ``plot`` extra); ``import sklearn_qbsp`` does
not.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from sklearn.utils.validation import check_is_fitted

from ._tree import FlatTree
from .export import _checked_names, _feature_names, _leaf_values, _node_labels, _tree_blocks
from .inspection import action_scores
from .tree import QBSPRegressor

#: Cells (and cell halves) smaller than this share of the plot rectangle are dropped: they are
#: slivers where a cut grazes a vertex.
_MIN_AREA_SHARE = 1e-12
#: Colours of the greedy actions, in order: the Okabe-Ito palette, readable with colour-blind
#: vision; they repeat beyond seven actions.
_ACTION_COLORS = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442")


def plot_tree(model, output: int = 0, feature_names=None, ax: Axes | None = None, *,
              output_names=None, digits: int = 4) -> Axes:
    """Draw one tree of a fitted model as boxes and arrows.

    Leaves are spread evenly in their left-to-right order and each internal node sits above
    the middle of its children, one row per depth. Internal nodes show their cut as
    :func:`~sklearn_qbsp.export_text` prints it (broken over lines), the arrow to the rows
    that satisfy it labelled ``yes``; leaves show the posterior mean and the weight of their
    training rows, shaded by the mean (a dueling model's advantage leaves in Q units, as
    :func:`~sklearn_qbsp.export_text` prints them).

    Parameters
    ----------
    model : QBSPRegressor, DuelingQBSPRegressor or QBSPForestRegressor
        A fitted model.
    output : int, default=0
        Which tree, in the order :func:`~sklearn_qbsp.export_text` prints them: the output
        trees of a regressor; the value tree (0) then the advantage trees of a dueling
        model; the trees of each forest estimator in turn, one per output.
    feature_names : sequence of str, default=None
        Names of the features; the model's ``feature_names_in_`` when omitted, else
        ``x0, x1, ...``.
    ax : matplotlib Axes, default=None
        Where to draw; a new figure sized to the tree when omitted.
    output_names : sequence of str, default=None
        Names of the outputs (actions, for a dueling model), for the title.
    digits : int, default=4
        Significant digits of every printed number.

    Returns
    -------
    ax : matplotlib Axes
        The axes drawn on.
    """
    blocks = _tree_blocks(model, output_names)
    if not 0 <= output < len(blocks):
        raise ValueError(f"output must be in [0, {len(blocks)}), got {output}.")
    feature_names = _feature_names(model, feature_names)
    title, regressor, j, scale = blocks[output]
    tree = regressor.trees_[j]
    x, depth = _tree_layout(tree)
    labels = [re.sub(r" (\+|-|<=|>=) ", r"\n\1 ", label)
              for label in _node_labels(regressor, j, feature_names, digits, scale)]
    n_leaves, max_depth = tree.n_leaves, int(depth.max())
    if ax is None:
        _, ax = plt.subplots(figsize=(max(6.0, 1.3 * n_leaves), 1.0 + 1.1 * (max_depth + 1)),
                             layout="constrained")
    is_leaf = tree.left < 0
    parent = np.full(tree.n_nodes, -1)
    parent[tree.left[~is_leaf]] = parent[tree.right[~is_leaf]] = np.flatnonzero(~is_leaf)
    values = _leaf_values(regressor, j, scale)
    span = np.ptp(values[is_leaf])
    shade = (values - values[is_leaf].min()) / span if span > 0 else np.zeros_like(values)
    cmap = plt.get_cmap("Blues")
    for k in range(tree.n_nodes):
        style = {"boxstyle": "round,pad=0.35", "ec": "0.35", "lw": 0.8,
                 "fc": cmap(0.08 + 0.45 * shade[k]) if is_leaf[k] else "white"}
        # Deeper nodes below: an arrow ends under its parent's box, not across it.
        common = {"ha": "center", "va": "center", "fontsize": 8, "bbox": style,
                  "zorder": 3 + max_depth - depth[k]}
        if k == 0:
            ax.text(x[k], -depth[k], labels[k], **common)
            continue
        up = parent[k]
        ax.annotate(labels[k], xy=(x[up], -depth[up]), xytext=(x[k], -depth[k]),
                    arrowprops={"arrowstyle": "<|-", "color": "0.35", "lw": 0.8,
                                "shrinkA": 0, "shrinkB": 0}, **common)
        side = "yes" if tree.left[up] == k else "no"
        ax.text((x[k] + x[up]) / 2, -(depth[k] + depth[up]) / 2, side, fontsize=7,
                color="0.3", ha="right" if side == "yes" else "left", va="bottom",
                zorder=2)
    ax.set_xlim(-0.7, n_leaves - 0.3)
    ax.set_ylim(-max_depth - 0.6, 0.6)
    ax.set_axis_off()
    ax.set_title(title)
    return ax


def _tree_layout(tree: FlatTree) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal position (leaves at 0, 1, ... left to right; a parent midway between its
    children) and depth of every node."""
    x = np.zeros(tree.n_nodes)
    depth = np.zeros(tree.n_nodes, dtype=np.int64)
    preorder, stack = [], [0]
    while stack:
        k = stack.pop()
        preorder.append(k)
        if tree.left[k] >= 0:
            depth[tree.left[k]] = depth[tree.right[k]] = depth[k] + 1
            stack += [tree.right[k], tree.left[k]]
    leaves = [k for k in preorder if tree.left[k] < 0]
    x[leaves] = np.arange(len(leaves))
    for k in reversed(preorder):
        if tree.left[k] >= 0:
            x[k] = (x[tree.left[k]] + x[tree.right[k]]) / 2
    return x, depth


def _polygon_area(poly: np.ndarray) -> float:
    """Area of a polygon given by its vertices in order (shoelace formula)."""
    if len(poly) < 3:
        return 0.0
    u, v = poly.T
    return 0.5 * abs(float(u @ np.roll(v, -1) - v @ np.roll(u, -1)))


def _polygon_centroid(poly: np.ndarray) -> np.ndarray:
    """Centroid of a non-degenerate polygon."""
    u, v = poly.T
    un, vn = np.roll(u, -1), np.roll(v, -1)
    cross = u * vn - un * v
    return np.array([(u + un) @ cross, (v + vn) @ cross]) / (3.0 * cross.sum())


def _split_polygon(poly: np.ndarray, normal: np.ndarray, offset: float):
    """Split a convex polygon by the line ``normal @ p = offset``.

    One Sutherland-Hodgman pass for each side: the part with ``normal @ p <= offset``, the
    part with ``>=``, and the points of the polygon's boundary on the line (0, 1 or 2).
    """
    side = poly @ normal - offset
    below, above, on = [], [], []
    for p, q, sp, sq in zip(poly, np.roll(poly, -1, axis=0), side, np.roll(side, -1),
                            strict=True):
        if sp <= 0:
            below.append(p)
        if sp >= 0:
            above.append(p)
        if sp == 0:
            on.append(p)
        if sp * sq < 0:
            crossing = p + sp / (sp - sq) * (q - p)
            below.append(crossing)
            above.append(crossing)
            on.append(crossing)
    return (np.reshape(below, (-1, 2)), np.reshape(above, (-1, 2)), np.reshape(on, (-1, 2)))


def _slice_cuts(regressor: QBSPRegressor, tree: FlatTree, features: tuple[int, int],
                point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every node's cut as a line ``normal @ (u, v) <= offset`` on the slice where features
    ``features`` are ``(u, v)`` and the others are those of ``point``."""
    feat, coef, threshold = regressor._routing(tree)
    normal = np.zeros((tree.n_nodes, 2))
    offset = threshold.astype(np.float64)
    for s in range(2):
        on_slice = np.isin(feat[:, s], features)
        for axis, f in enumerate(features):
            normal[:, axis] += np.where(feat[:, s] == f, coef[:, s], 0.0)
        offset -= np.where(on_slice, 0.0, coef[:, s] * point[feat[:, s]])
    # A cut on held features alone sends the whole slice one way (rows on the line go left).
    held = ~normal.any(axis=1)
    offset[held] = np.where(offset[held] >= 0, 1.0, -1.0)
    return normal, offset


def slice_cells(model, features: tuple[int, int], point: np.ndarray, ranges):
    """Cells of a model's partition on a 2-D slice, by clipping the plot rectangle.

    Each tree's root region, the rectangle, is split by its cuts down to the leaves; with
    several trees (outputs, advantage trees or forest estimators), every cell of the trees so
    far is split by the next one, giving the cells on which every tree is constant.

    Parameters
    ----------
    model : QBSPRegressor, DuelingQBSPRegressor or QBSPForestRegressor
        A fitted model; for a dueling model, its advantage trees.
    features : (int, int)
        The features on the horizontal and vertical axes.
    point : ndarray of shape (n_features,)
        The values of the other features (those of ``features`` are ignored).
    ranges : ((float, float), (float, float))
        The rectangle ``[lo0, hi0] x [lo1, hi1]`` of the slice.

    Returns
    -------
    cells : list of (tuple of int, ndarray of shape (k, 2))
        Per cell, the leaf it lies in in every tree and its convex polygon.
    segments : list of ndarray of shape (2, 2)
        The pieces of the cut lines inside the cells they split.
    """
    (u0, u1), (v0, v1) = ranges
    rect = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], dtype=np.float64)
    min_area = _MIN_AREA_SHARE * _polygon_area(rect)
    cells: list[tuple[tuple[int, ...], np.ndarray]] = [((), rect)]
    segments: list[np.ndarray] = []
    for regressor, tree in _partition_trees(model):
        normal, offset = _slice_cuts(regressor, tree, features, point)
        refined = []
        for leaves, poly in cells:
            stack = [(0, poly)]
            while stack:
                node, part = stack.pop()
                if tree.left[node] < 0:
                    refined.append(((*leaves, node), part))
                    continue
                below, above, on = _split_polygon(part, normal[node], offset[node])
                halves = [(child, half) for child, half in
                          ((tree.left[node], below), (tree.right[node], above))
                          if _polygon_area(half) > min_area]
                if len(halves) == 2:
                    along = on @ np.array([-normal[node, 1], normal[node, 0]])
                    segments.append(on[[along.argmin(), along.argmax()]])
                stack += halves
        cells = refined
    return cells, segments


def _partition_trees(model) -> list[tuple[QBSPRegressor, FlatTree]]:
    """The trees that decide the greedy action (all output trees; a dueling model's
    advantage trees), each with the regressor that routes it."""
    check_is_fitted(model)
    if hasattr(model, "advantage_"):
        regressors = [model.advantage_]
    else:
        regressors = getattr(model, "estimators_", [model])
    return [(regressor, tree) for regressor in regressors for tree in regressor.trees_]


def _default_ranges(regressor: QBSPRegressor, features: tuple[int, int]):
    """The range of the training data on each of ``features`` (read off the first tree's root
    hull on a pair that holds the feature: its bounded hull's extent on an axis is the data's),
    widened by 5% on each side."""
    ranges = []
    for f in features:
        holders = np.argwhere(regressor.feature_pairs_ == f)
        if holders.size == 0:
            raise ValueError(f"feature {f} is in none of the model's feature pairs (see "
                             "max_pairs); pass ranges= for it")
        pair, side = holders[0]
        coord = regressor.trees_[0].hull(0, int(pair))[:, side]
        lo = regressor.x_center_[f] + regressor.x_scale_[f] * coord.min()
        hi = regressor.x_center_[f] + regressor.x_scale_[f] * coord.max()
        pad = 0.05 * (hi - lo)
        ranges.append((float(lo - pad), float(hi + pad)))
    return ranges


def plot_partition(model, features: tuple[int, int] = (0, 1),
                   fixed: Mapping[int, float] | None = None,
                   resolution: int = 300, oracle: Callable | None = None, feature_names=None,
                   action_names=None, ranges=None, ax: Axes | Sequence[Axes] | None = None
                   ) -> Figure:
    """Draw the oblique cells of a fitted model on a 2-D slice of its feature space.

    Two features vary along the axes and the others are held fixed. The cells are exact
    polygons: the plot rectangle clipped by the half-planes on each leaf's path (by
    Sutherland-Hodgman), intersected across the trees that decide the greedy action; they are
    coloured by the greedy action (the argmax of ``predict``; of ``predict_advantage`` for a
    dueling model), or for a single-output model by its value, with a colorbar. The cut
    segments are drawn inside the cells they split.

    Parameters
    ----------
    model : QBSPRegressor, DuelingQBSPRegressor or QBSPForestRegressor
        A fitted model with at least two features.
    features : (int, int), default=(0, 1)
        Features on the horizontal and vertical axes.
    fixed : mapping of int to float, default=None
        Values of the other features, by index; those missing are held at the training
        means ``x_center_``.
    resolution : int, default=300
        The oracle panel and the agreement share use a ``resolution x resolution`` grid of
        the centres of equal cells of the plot rectangle.
    oracle : callable, default=None
        Maps (n, n_features) states to (n, n_actions) Q-values. When given, its greedy
        action on the grid is drawn in a second panel, and the share of the grid where the
        model's greedy action agrees with it is reported in the figure title.
    feature_names : sequence of str, default=None
        Names of the features, for the axis labels; ``x0, x1, ...`` when omitted.
    action_names : sequence of str, default=None
        Names of the outputs, for the legend (``action 0, ...`` when omitted); of a
        single-output model, the colorbar label (``prediction`` when omitted).
    ranges : ((float, float), (float, float)), default=None
        Limits of the two axes; the training data's extent on them, widened by 5%, when
        omitted.
    ax : matplotlib Axes, or two of them with an oracle, default=None
        Where to draw; a new figure when omitted.

    Returns
    -------
    fig : matplotlib Figure
        The figure drawn on.
    """
    trees = _partition_trees(model)
    d = model.n_features_in_
    features = tuple(int(f) for f in features)
    if d < 2 or len(features) != 2 or features[0] == features[1] \
            or not all(0 <= f < d for f in features):
        raise ValueError(f"features must be two distinct indices in [0, {d}), got {features}.")
    point = trees[0][0].x_center_.copy()
    for f, value in (fixed or {}).items():
        if not 0 <= f < d or f in features:
            raise ValueError(f"fixed holds feature {f}, which is not one of the other "
                             f"features of the slice.")
        point[f] = value
    feature_names = _checked_names(feature_names, d, "x{}", "feature_names", "features")
    n_outputs = model.n_outputs_
    action_names = _checked_names(action_names, n_outputs,
                                  "action {}" if n_outputs > 1 else "prediction",
                                  "action_names", "outputs")
    if oracle is not None and n_outputs < 2:
        raise ValueError("an oracle's greedy action needs a model with two or more outputs.")
    if resolution < 1:
        raise ValueError(f"resolution must be a positive integer, got {resolution}.")
    ranges = _default_ranges(trees[0][0], features) if ranges is None else ranges
    if ax is None:
        fig, axes = plt.subplots(1, 1 if oracle is None else 2, sharex=True, sharey=True,
                                 squeeze=False, figsize=(5.6 if oracle is None else 10.5, 4.6),
                                 layout="constrained")
        axes = list(axes[0])
    else:
        axes = [ax] if isinstance(ax, Axes) else list(ax)
        fig = axes[0].figure
    if len(axes) != (1 if oracle is None else 2):
        raise ValueError("ax must be one Axes, or two when an oracle is given.")

    cells, segments = slice_cells(model, features, point, ranges)
    polygons = [poly for _, poly in cells]
    states = np.tile(point, (len(cells), 1))
    states[:, features] = [_polygon_centroid(poly) for poly in polygons]
    scores = action_scores(model, states)
    cell_ax = axes[0]
    if n_outputs == 1:
        collection = PolyCollection(polygons, array=scores[:, 0], cmap="viridis")
        cell_ax.add_collection(collection)
        fig.colorbar(collection, ax=cell_ax, label=action_names[0])
    else:
        cmap = ListedColormap([_ACTION_COLORS[a % len(_ACTION_COLORS)]
                               for a in range(n_outputs)])
        cell_ax.add_collection(PolyCollection(polygons, facecolors=cmap(scores.argmax(axis=1)),
                                              alpha=0.8))
    cell_ax.add_collection(LineCollection(segments, colors="white", linewidths=0.7))
    cell_ax.set_title("Q-BSP policy" if n_outputs > 1 else "Q-BSP value")

    title = []
    if oracle is not None:
        grid = _grid(point, features, ranges, resolution)
        oracle_action = np.asarray(oracle(grid)).reshape(len(grid), -1).argmax(axis=1)
        agreement = float((action_scores(model, grid).argmax(axis=1) == oracle_action).mean())
        axes[1].imshow(oracle_action.reshape(resolution, resolution), origin="lower",
                       extent=(*ranges[0], *ranges[1]), cmap=cmap, vmin=-0.5,
                       vmax=n_outputs - 0.5, alpha=0.8, aspect="auto", interpolation="nearest")
        axes[1].set_title("Oracle policy")
        title.append(f"Q-BSP and oracle greedy actions agree on {agreement:.1%} of a "
                     f"{resolution} x {resolution} grid")
    others = [f"{feature_names[f]} = {point[f]:.3g}" for f in range(d) if f not in features]
    if others:
        title.append("slice at " + ", ".join(others))
    if title:
        fig.suptitle("\n".join(title))
    for a in axes:
        a.set_xlim(ranges[0])
        a.set_ylim(ranges[1])
        a.set_xlabel(feature_names[features[0]])
    axes[0].set_ylabel(feature_names[features[1]])
    if n_outputs > 1:
        handles = [Patch(facecolor=cmap(a), alpha=0.8, label=name)
                   for a, name in enumerate(action_names)]
        axes[-1].legend(handles=handles, title="greedy action", loc="upper left",
                        bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, frameon=False)
    return fig


def _grid(point: np.ndarray, features: tuple[int, int], ranges, resolution: int) -> np.ndarray:
    """States at the centres of a ``resolution x resolution`` grid of the plot rectangle, the
    first feature varying fastest."""
    (u0, u1), (v0, v1) = ranges
    u = u0 + (np.arange(resolution) + 0.5) * (u1 - u0) / resolution
    v = v0 + (np.arange(resolution) + 0.5) * (v1 - v0) / resolution
    uu, vv = np.meshgrid(u, v)
    grid = np.tile(point, (resolution * resolution, 1))
    grid[:, features[0]], grid[:, features[1]] = uu.ravel(), vv.ravel()
    return grid
