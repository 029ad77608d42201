"""Exports and pictures: forest rules, DOT sources, plot_tree and the clipped partition."""

import re
import shutil
import subprocess
import sys

import matplotlib.pyplot as plt
import numpy as np
import pytest

from sklearn_qbsp import (
    DuelingQBSPRegressor,
    QBSPForestRegressor,
    QBSPRegressor,
    export_graphviz,
    export_text,
    plot_partition,
    plot_tree,
)
from sklearn_qbsp.export import _tree_blocks
from sklearn_qbsp.plotting import _polygon_area, _polygon_centroid, slice_cells

plt.switch_backend("Agg")

FEATURES = ["speed", "angle", "load"]
ACTIONS = ["left", "stay", "right"]
#: Features on very different scales, so that a slip between scaled and original units shows.
SCALE = np.array([1.0, 5.0, 0.1])


def _data(n=400, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, 3)) * SCALE
    Q = np.column_stack([X[:, 0] + X[:, 1] / 5, -X[:, 0] + 10 * X[:, 2], 0.3 * X[:, 1]])
    return X, Q


@pytest.fixture(scope="module")
def models():
    X, Q = _data()
    return {"tree": QBSPRegressor(max_leaf_nodes=8, random_state=0).fit(X, Q),
            "dueling": DuelingQBSPRegressor(6, 6, random_state=0).fit(X, Q),
            "forest": QBSPForestRegressor(2, max_leaf_nodes=6, random_state=0).fit(X, Q[:, :2]),
            "single": QBSPRegressor(max_leaf_nodes=8, random_state=0).fit(X, Q[:, 0])}


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _leaves_of(model, X):
    """Leaf of every row in every tree that decides the greedy action, as (n, n_trees)."""
    if hasattr(model, "advantage_"):
        model = model.advantage_
    return np.asarray(model.apply(X)).reshape(len(X), -1)


def test_forest_rules_have_one_block_per_tree_and_output(models):
    forest = models["forest"]
    text = export_text(forest, feature_names=FEATURES, output_names=ACTIONS[:2])
    assert text.startswith("2 trees per output; the prediction is their mean.\n")
    assert text.count("value:") == forest.get_n_leaves()
    for i, tree in enumerate(forest.estimators_):
        block = export_text(tree, feature_names=FEATURES, output_names=ACTIONS[:2])
        indented = "".join(f"    {line}\n" for line in block.splitlines())
        assert f"tree {i}:\n{indented}" in text
    assert text.count("    left:\n") == text.count("    stay:\n") == 2
    assert "x0" not in text and "speed" in text


def _check_dot(dot: str) -> tuple[set[str], list[tuple[str, str, str]]]:
    """A small DOT parser: balanced braces outside strings, every edge endpoint declared."""
    depth = 0
    for token in re.sub(r'"(\\.|[^"\\])*"', '""', dot):
        depth += (token == "{") - (token == "}")
        assert depth >= 0
    assert depth == 0
    nodes = set(re.findall(r"^\s*(\w+) \[label=", dot, flags=re.M))
    edges = re.findall(r'^\s*(\w+) -> (\w+) \[label="(yes|no)"\];$', dot, flags=re.M)
    assert edges and {e for a, b, _ in edges for e in (a, b)} <= nodes
    return nodes, edges


@pytest.mark.parametrize("kind", ["tree", "dueling", "forest"])
def test_graphviz_holds_every_tree_with_the_text_rules(models, kind, tmp_path):
    model = models[kind]
    names = ACTIONS[:model.n_outputs_]
    dot = export_graphviz(model, feature_names=FEATURES, output_names=names)
    nodes, edges = _check_dot(dot)
    blocks = _tree_blocks(model, names)
    assert dot.count("subgraph cluster_") == len(blocks)
    trees = [regressor.trees_[j] for _, regressor, j, _ in blocks]
    assert len(nodes) == sum(tree.n_nodes for tree in trees)
    assert dot.count('label="value: ') == sum(tree.n_leaves for tree in trees)
    assert [label for *_, label in edges].count("yes") == len(edges) // 2
    text = export_text(model, feature_names=FEATURES, output_names=names)
    rules = re.findall(r'\[label="([^"]*<=[^"]*)"\]', dot)
    assert rules and all(rule in text for rule in rules)
    if shutil.which("dot"):
        png = tmp_path / f"{kind}.png"
        subprocess.run(["dot", "-Tpng", "-o", str(png)], input=dot, text=True, check=True)
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("kind, output", [("tree", 1), ("dueling", 0), ("dueling", 3),
                                          ("forest", 3)])
def test_plot_tree_draws_every_node(models, kind, output, tmp_path):
    model = models[kind]
    title, regressor, j, _ = _tree_blocks(model)[output]
    ax = plot_tree(model, output, feature_names=FEATURES)
    assert ax.get_title() == title
    boxes = [t for t in ax.texts if t.get_text() not in ("yes", "no")]
    tree = regressor.trees_[j]
    assert len(boxes) == tree.n_nodes
    if kind == "dueling" and output == 3:
        # An advantage leaf shows A(s, a) in Q units, as predict_advantage gives it, not the
        # compressed value its tree fits (which differs by several percent here).
        X, _ = _data()
        leaf = model.apply(X)[:, output]
        shown = np.array([float(re.search(r"value: (\S+)", boxes[k].get_text())[1])
                          for k in leaf])
        np.testing.assert_allclose(shown, model.predict_advantage(X)[:, 2], rtol=1e-3)
        assert not np.allclose(shown, model.advantage_.predict(X)[:, 2], rtol=1e-2)
    ax.figure.savefig(tmp_path / "tree.png")
    assert (tmp_path / "tree.png").stat().st_size > 0
    with pytest.raises(ValueError, match="output must be in"):
        plot_tree(model, len(_tree_blocks(model)))


@pytest.mark.parametrize("kind", ["tree", "dueling", "forest", "single"])
def test_cells_tile_the_rectangle_and_lie_in_their_leaves(models, kind):
    model = models[kind]
    features, ranges = (0, 2), [(-1.2, 0.9), (-0.13, 0.07)]
    point = np.array([0.0, 1.7, 0.0])
    cells, segments = slice_cells(model, features, point, ranges)
    area = sum(_polygon_area(poly) for _, poly in cells)
    assert area == pytest.approx(2.1 * 0.2, abs=1e-9)
    states = np.tile(point, (len(cells), 1))
    states[:, features] = [_polygon_centroid(poly) for _, poly in cells]
    np.testing.assert_array_equal(_leaves_of(model, states), [leaves for leaves, _ in cells])
    # Every split that leaves area on both sides adds one cell and one cut segment.
    assert len(segments) == len(cells) - 1 > 0


def test_cuts_on_held_features_send_the_whole_slice_one_way():
    # The signal lives in features 2 and 3, which the (0, 1) slice holds fixed.
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, size=(500, 4))
    model = QBSPRegressor(max_leaf_nodes=4, random_state=0).fit(X, (X[:, 2] + X[:, 3] > 0) * 1.0)
    feat, coef, threshold = model._routing(model.trees_[0])
    assert list(feat[0]) == [2, 3]
    # Hold the root exactly on its cut line: rows on it go left, as in apply. A point whose
    # projection rounds to the threshold exactly is searched for near the line's x3 = 0 end
    # (with coefficients above 1 no x2 alone may hit it).
    (c2, c3), t = coef[0], threshold[0]
    on_line = [(x2, x3) for x2 in t / c2 + np.arange(-64, 65) * np.spacing(t / c2)
               for x3 in (t - c2 * x2) / c3 + np.arange(-8, 9) * np.spacing(1e-300 + abs(
                   (t - c2 * x2) / c3)) if x2 * c2 + x3 * c3 == t]
    assert on_line
    for held in ([0.5, 0.5], list(on_line[0])):
        point = np.array([0.0, 0.0, *held])
        cells, _ = slice_cells(model, (0, 1), point, [(-1, 1), (-1, 1)])
        assert sum(_polygon_area(poly) for _, poly in cells) == pytest.approx(4.0, abs=1e-9)
        states = np.tile(point, (len(cells), 1))
        states[:, :2] = [_polygon_centroid(poly) for _, poly in cells]
        np.testing.assert_array_equal(model.apply(states), [leaf for (leaf,), _ in cells])


def _oracle(S):
    return np.column_stack([S[:, 0], S[:, 1] / 5, 10 * S[:, 2] - 0.2])


@pytest.mark.parametrize("kind", ["tree", "dueling"])
def test_oracle_panel_reports_the_agreement_on_its_grid(models, kind, tmp_path):
    model = models[kind]
    fixed, ranges, resolution = {1: 2.0}, [(-1.0, 1.0), (-0.1, 0.1)], 40
    fig = plot_partition(model, features=(0, 2), fixed=fixed, resolution=resolution,
                         oracle=_oracle, feature_names=FEATURES, action_names=ACTIONS,
                         ranges=ranges)
    u = -1.0 + (np.arange(resolution) + 0.5) * 2.0 / resolution
    v = -0.1 + (np.arange(resolution) + 0.5) * 0.2 / resolution
    grid = np.column_stack([np.tile(u, resolution), np.full(resolution**2, 2.0),
                            np.repeat(v, resolution)])
    scores = model.predict_advantage(grid) if kind == "dueling" else model.predict(grid)
    agreement = np.mean(scores.argmax(axis=1) == _oracle(grid).argmax(axis=1))
    title = fig._suptitle.get_text()
    assert f"agree on {agreement:.1%} of a 40 x 40 grid" in title
    assert "slice at angle = 2" in title
    policy, teacher = fig.axes
    assert (policy.get_title(), teacher.get_title()) == ("Q-BSP policy", "Oracle policy")
    np.testing.assert_array_equal(teacher.images[0].get_array(),
                                  _oracle(grid).argmax(axis=1).reshape(resolution, resolution))
    assert teacher.images[0].origin == "lower"
    assert [t.get_text() for t in teacher.get_legend().get_texts()] == ACTIONS
    assert policy.get_xlim() == ranges[0] and policy.get_ylabel() == "load"
    fig.savefig(tmp_path / "partition.png")
    assert (tmp_path / "partition.png").stat().st_size > 0


def test_single_output_partition_is_coloured_by_value(models, tmp_path):
    model = models["single"]
    ranges = [(-1.0, 1.0), (-5.0, 5.0)]
    fig = plot_partition(model, feature_names=FEATURES, action_names=["q"], ranges=ranges)
    ax, colorbar = fig.axes
    assert ax.get_title() == "Q-BSP value" and colorbar.get_ylabel() == "q"
    cells, _ = slice_cells(model, (0, 1), model.x_center_, ranges)
    states = np.tile(model.x_center_, (len(cells), 1))
    states[:, :2] = [_polygon_centroid(poly) for _, poly in cells]
    np.testing.assert_allclose(ax.collections[0].get_array(), model.predict(states))
    fig.savefig(tmp_path / "value.png")
    # By default the axes span the training data.
    ax = plot_partition(model).axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    X, _ = _data()
    assert x0 < X[:, 0].min() < X[:, 0].max() < x1 and y0 < X[:, 1].min() < X[:, 1].max() < y1
    assert x1 - x0 < 2.2 and y1 - y0 < 11
    with pytest.raises(ValueError, match="two or more outputs"):
        plot_partition(model, oracle=_oracle)


def test_plot_partition_rejects_bad_slices(models):
    model = models["tree"]
    with pytest.raises(ValueError, match="two distinct indices"):
        plot_partition(model, features=(1, 1))
    with pytest.raises(ValueError, match="two distinct indices"):
        plot_partition(model, features=(0, 3))
    with pytest.raises(ValueError, match="not one of the other features"):
        plot_partition(model, fixed={0: 1.0})
    with pytest.raises(ValueError, match="action_names has 2 names"):
        plot_partition(model, action_names=["a", "b"])
    _, ax = plt.subplots()
    with pytest.raises(ValueError, match="two when an oracle"):
        plot_partition(model, oracle=_oracle, ax=ax)


def test_importing_the_package_does_not_import_matplotlib():
    code = "import sys, sklearn_qbsp; assert 'matplotlib' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
