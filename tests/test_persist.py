"""sklearn_qbsp.persist: model files of arrays and JSON that load without running code."""

import copy
import json
import pickle
from dataclasses import replace

import numpy as np
import pytest
from sklearn.linear_model import LinearRegression

from sklearn_qbsp import (
    DuelingQBSPRegressor,
    QBSPForestRegressor,
    QBSPRegressor,
    export_text,
    persist,
)

FAST = {"n_particles": 3, "n_stages": 3}


def _data(seed: int = 0, n: int = 300):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3))
    return X, np.column_stack((X[:, 0] + 0.3 * X[:, 1], -X[:, 1] * X[:, 2]))


@pytest.fixture(scope="module")
def models():
    X, Q = _data()
    return {
        "tree": QBSPRegressor(max_leaf_nodes=5, random_state=np.int64(3), **FAST).fit(X, Q),
        "tree-1d": QBSPRegressor(max_leaf_nodes=4, random_state=0, **FAST).fit(X, Q[:, 0]),
        "forest-mean": QBSPForestRegressor(3, max_leaf_nodes=3, random_state=0,
                                           **FAST).fit(X, Q),
        "forest-sum": QBSPForestRegressor(2, combine="sum", max_leaf_nodes=3,
                                          random_state=np.random.RandomState(1),
                                          **FAST).fit(X, Q),
        "dueling": DuelingQBSPRegressor(4, 4, random_state=0, **FAST).fit(X, Q),
        "tree-linear": QBSPRegressor(max_leaf_nodes=5, leaf_model="linear", random_state=0,
                                     **FAST).fit(X, Q),
        "forest-linear": QBSPForestRegressor(2, combine="sum", max_leaf_nodes=3,
                                             leaf_model="linear", random_state=0,
                                             **FAST).fit(X, Q),
        "dueling-linear": DuelingQBSPRegressor(4, 4, leaf_model="linear", random_state=0,
                                               **FAST).fit(X, Q),
        "dueling-linear-value": DuelingQBSPRegressor(4, 4, value_leaf_model="linear",
                                                     random_state=0, **FAST).fit(X, Q),
    }


@pytest.mark.parametrize("name", ["tree", "tree-1d", "forest-mean", "forest-sum", "dueling",
                                  "tree-linear", "forest-linear", "dueling-linear",
                                  "dueling-linear-value"])
def test_round_trip_predicts_bit_identically_and_continues_partial_fit(models, name, tmp_path):
    model = copy.deepcopy(models[name])
    path = tmp_path / "model.npz"
    persist.save(model, path, info={"env_id": "X-v0", "names": ["a", "b"]})
    loaded, info = persist.load(path, return_info=True)
    assert type(loaded) is type(model) and info == {"env_id": "X-v0", "names": ["a", "b"]}
    assert loaded.get_params(deep=False).keys() == model.get_params(deep=False).keys()
    X, Q = _data(seed=1)
    for a, b in zip(np.atleast_1d(model.predict(X, return_std=True)),
                    np.atleast_1d(loaded.predict(X, return_std=True)), strict=True):
        assert np.array_equal(a, b)
    assert export_text(loaded) == export_text(model)
    # The online learner's memory and random state came along: the next batch gives the same
    # model as it does to the original.
    y = Q[:, 0] if name == "tree-1d" else Q
    model.partial_fit(X[:60], y[:60])
    loaded.partial_fit(X[:60], y[:60])
    assert np.array_equal(model.predict(X), loaded.predict(X))


def test_file_is_plain_arrays_and_json(models, tmp_path):
    model = models["dueling"]
    path = tmp_path / "model"  # no suffix is added
    persist.save(model, path)
    assert path.is_file()
    with np.load(path, allow_pickle=False) as archive:
        meta = json.loads(archive["__metadata__"].tobytes())
        assert all(archive[key].dtype != object for key in archive.files)
    assert (meta["format"], meta["format_version"], meta["class"]) == (
        "sklearn-qbsp-model", 2, "DuelingQBSPRegressor")
    assert meta["params"]["value_leaves"] == 4 and meta["package_version"]
    assert {"value_", "advantage_", "n_outputs_", "n_features_in_"} <= meta["attributes"].keys()


def test_string_feature_names_survive(tmp_path):
    pd = pytest.importorskip("pandas")
    X, Q = _data()
    frame = pd.DataFrame(X, columns=["a", "b", "c"])
    model = QBSPRegressor(max_leaf_nodes=3, random_state=0, **FAST).fit(frame, Q)
    persist.save(model, tmp_path / "m.npz")
    loaded = persist.load(tmp_path / "m.npz")
    assert list(loaded.feature_names_in_) == ["a", "b", "c"]
    assert np.array_equal(loaded.predict(frame), model.predict(frame))


def test_save_refuses_what_it_cannot_store(models, tmp_path):
    with pytest.raises(ValueError, match="cannot save a LinearRegression"):
        persist.save(LinearRegression().fit([[0.0], [1.0]], [0.0, 1.0]), tmp_path / "m.npz")
    with pytest.raises(Exception, match="not fitted"):
        persist.save(QBSPRegressor(), tmp_path / "m.npz")
    model = models["tree"]
    with pytest.raises(ValueError, match="info is not JSON-serialisable"):
        persist.save(model, tmp_path / "m.npz", info={"oracle": object()})
    generator = QBSPRegressor(max_leaf_nodes=3, **FAST).fit(*_data())
    generator.random_state = np.random.default_rng(0).bit_generator  # not storable
    with pytest.raises(ValueError, match="cannot save random_state: a PCG64"):
        persist.save(generator, tmp_path / "m.npz")


def _entries(path) -> tuple[dict, dict]:
    with np.load(path, allow_pickle=False) as archive:
        arrays = {key: archive[key] for key in archive.files}
    return json.loads(arrays.pop("__metadata__").tobytes()), arrays


def _write(path, meta: dict, arrays: dict) -> None:
    text = json.dumps(meta).encode()
    np.savez(path, __metadata__=np.frombuffer(text, dtype=np.uint8), **arrays)


def _tampered(model, tmp_path, edit) -> str:
    """``model`` saved, then its metadata and arrays changed by ``edit(meta, arrays)``."""
    persist.save(model, tmp_path / "good.npz")
    meta, arrays = _entries(tmp_path / "good.npz")
    edit(meta, arrays)
    _write(tmp_path / "bad.npz", meta, arrays)
    return str(tmp_path / "bad.npz")


def _tree_key(meta, field: str) -> str:
    return meta["attributes"]["trees_"][0]["fields"][field]["key"]


def _object_array(meta, arrays):
    arrays[_tree_key(meta, "left")] = np.array([1, "x"], dtype=object)


def _drop_field(node, arrays, name: str) -> None:
    """Remove field ``name`` of an archived object, and the array it refers to if any."""
    value = node["fields"].pop(name)
    if isinstance(value, dict) and "key" in value:
        del arrays[value["key"]]


def _set(meta, path: tuple, value):
    target = meta
    for step in path[:-1]:
        target = target[step]
    target[path[-1]] = value


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m, a: m.update({"class": "LinearRegression"}), "unknown class 'LinearRegression'"),
    (lambda m, a: m.update({"class": "os.system"}), "unknown class 'os.system'"),
    (lambda m, a: m.update({"format_version": 99}), "format version 99"),
    (lambda m, a: m.pop("attributes"), "lacks attributes"),
    (lambda m, a: _set(m, ("attributes", "trees_", 0, "class"), "Popen"),
     "unknown class 'Popen'"),
    (lambda m, a: _set(m, ("attributes", "trees_", 0, "type"), "pickle"),
     "unknown type 'pickle'"),
    (lambda m, a: _set(m, ("attributes", "__class__"), 1), "attribute named '__class__'"),
    (lambda m, a: _set(m, ("params", "n_particles"), -1), "parameters of model"),
    (lambda m, a: _set(m, ("params", "shell"), "rm"), "parameters of model"),
    (lambda m, a: a.pop(_tree_key(m, "cut")), "missing array entry"),
    (lambda m, a: a.update({"extra": np.zeros(2)}), "entries no part of the model"),
    (lambda m, a: a[_tree_key(m, "left")].__setitem__(0, 10**6),
     "children are not a tree rooted at node 0"),
    (lambda m, a: a.update({_tree_key(m, "pair"): a[_tree_key(m, "pair")] + 50}),
     "pair outside"),
    (lambda m, a: a.update({_tree_key(m, "cut"): a[_tree_key(m, "cut")][:, :2]}),
     "FlatTree.cut is not a float64 array of shape"),
    (lambda m, a: _set(m, ("attributes", "trees_"), []), "trees_ holds 0 trees for 2 outputs"),
    (lambda m, a: _set(m, ("attributes", "_learner", "fields", "memories"), []),
     "learner does not hold state for 2 outputs"),
    (_object_array, "Object arrays cannot be loaded when allow_pickle=False"),
    (lambda m, a: _set(m, ("attributes", "_learner", "fields", "settings", "fields",
                           "n_sweeps"), 0), "sampler passes"),
    (lambda m, a: _set(m, ("attributes", "_learner", "fields", "settings", "fields",
                           "refresh_sweeps"), True), "sampler passes"),
    (lambda m, a: _set(m, ("attributes", "_learner", "fields", "n_refreshes"), -1),
     "n_refreshes is negative"),
])
def test_tampered_files_give_a_clear_error(models, tmp_path, edit, message):
    path = _tampered(models["tree"], tmp_path, edit)
    with pytest.raises(ValueError, match="is not a valid sklearn-qbsp model file") as info:
        persist.load(path)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_files_that_are_not_archives_are_refused_without_unpickling(tmp_path, code_payload):
    marker = tmp_path / "ran"
    evil = tmp_path / "evil.joblib"
    evil.write_bytes(pickle.dumps(code_payload(marker)))
    with pytest.raises(ValueError, match=r"not a sklearn-qbsp model file .*never unpickled"):
        persist.load(evil)
    assert not marker.exists()
    text = tmp_path / "text.npz"
    text.write_text("not a model")
    with pytest.raises(ValueError, match="not a sklearn-qbsp model file"):
        persist.load(text)
    np.save(tmp_path / "one.npy", np.zeros(3))
    with pytest.raises(ValueError, match=r"single \.npy array"):
        persist.load(tmp_path / "one.npy")
    with pytest.raises(ValueError, match="no such model file"):
        persist.load(tmp_path / "absent.npz")
    empty = tmp_path / "empty.npz"
    np.savez(empty, x=np.zeros(1))
    with pytest.raises(ValueError, match="no __metadata__ entry"):
        persist.load(empty)
    _write(tmp_path / "json.npz", {}, {})
    with pytest.raises(ValueError, match="does not say format"):
        persist.load(tmp_path / "json.npz")


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m, a: a.update({_tree_key(m, "lin_xx"): a[_tree_key(m, "lin_xx")][:, :2]}),
     "FlatTree.lin_xx is not a float64 array of shape"),
    (lambda m, a: a[_tree_key(m, "lin_xy")].__setitem__((0, 1), np.nan),
     "linear leaf statistics are not all finite"),
    (lambda m, a: _set(m, ("params", "leaf_model"), "constant"),
     "tree of constant leaves holds linear leaf statistics"),
    (lambda m, a: _set(m, ("attributes", "trees_", 0, "fields", "path_rho"), 2.0),
     "path_rho is 2.0, not in [0, 1]"),
    (lambda m, a: _set(m, ("attributes", "trees_", 0, "fields", "path_rho"), float("nan")),
     "path_rho is nan, not in [0, 1]"),
    (lambda m, a: _set(m, ("attributes", "trees_", 0, "fields", "path_prior_scale"), 0.0),
     "path_prior_scale is 0.0, not positive and finite"),
    (lambda m, a: a[_tree_key(m, "path_features")].__setitem__((0, 0), False),
     "path_features must each hold the intercept"),
    (lambda m, a: a.update({_tree_key(m, "path_features"):
                            np.repeat(a[_tree_key(m, "path_features")][:1], 2, axis=0),
                            _tree_key(m, "path_weights"): np.array([0.5, 0.5])}),
     "path_features repeat a subset"),
    (lambda m, a: a.update({_tree_key(m, "path_weights"):
                            2.0 * a[_tree_key(m, "path_weights")]}),
     "path_weights must be positive and sum to 1"),
    (lambda m, a: a.update({_tree_key(m, "path_weights"):
                            a[_tree_key(m, "path_weights")][:0]}),
     "must weigh one or more feature subsets"),
    # The cached posterior is derived state: a file may not supply it.
    (lambda m, a: _set(m, ("attributes", "trees_", 0, "fields", "_coef"), None),
     "has fields"),
])
def test_tampered_linear_leaves_give_a_clear_error(models, tmp_path, edit, message):
    path = _tampered(models["tree-linear"], tmp_path, edit)
    with pytest.raises(ValueError, match="is not a valid sklearn-qbsp model file") as info:
        persist.load(path)
    assert message in str(info.value)


def test_archive_from_before_linear_leaves_loads_as_constant(models, tmp_path):
    """Files written before ``leaf_model`` existed lack it and the trees' linear fields."""
    def strip(meta, arrays):
        del meta["params"]["leaf_model"]
        for tree in [*meta["attributes"]["trees_"],
                     *meta["attributes"]["_learner"]["fields"]["trees"]]:
            del tree["fields"]["lin_xx"], tree["fields"]["lin_xy"]
        del meta["attributes"]["_learner"]["fields"]["settings"]["fields"]["leaf_model"]

    loaded = persist.load(_tampered(models["tree"], tmp_path, strip))
    X, _ = _data(seed=1)
    assert loaded.leaf_model == "constant"
    assert np.array_equal(loaded.predict(X), models["tree"].predict(X))


def test_archive_from_before_the_path_model_predicts_with_independent_leaves(models,
                                                                          tmp_path):
    """Linear trees written before the path model lack ``path_rho``, ``path_prior_scale`` and
    the feature subsets; they load with the sampler's independent leaves on every feature,
    which is what such a file predicted."""
    def strip(meta, arrays):
        for tree in [*meta["attributes"]["trees_"],
                     *meta["attributes"]["_learner"]["fields"]["trees"]]:
            for name in ("path_rho", "path_prior_scale", "path_features", "path_weights"):
                _drop_field(tree, arrays, name)

    model = models["tree-linear"]
    loaded = persist.load(_tampered(model, tmp_path, strip))
    X, _ = _data(seed=1)
    independent = copy.deepcopy(model)
    independent.trees_ = list(independent._learner.trees)
    assert all((tree.path_rho, tree.path_prior_scale) == (0.0, 1.0) for tree in loaded.trees_)
    assert np.array_equal(loaded.predict(X), independent.predict(X))
    assert not np.array_equal(model.predict(X), independent.predict(X))  # so it tells


@pytest.mark.parametrize("scale", ["auto", None])
def test_advantage_scale_is_saved(models, tmp_path, scale):
    X, Q = _data()
    model = DuelingQBSPRegressor(4, 4, advantage_scale=scale, random_state=0, **FAST).fit(X, Q)
    persist.save(model, tmp_path / "m.npz")
    loaded = persist.load(tmp_path / "m.npz")
    assert loaded.advantage_scale == scale
    assert loaded.advantage_scale_ == model.advantage_scale_
    assert np.isfinite(loaded.advantage_scale_) == (scale == "auto")
    assert np.array_equal(loaded.predict_advantage(X), model.predict_advantage(X))


@pytest.mark.parametrize("value", [-1.0, 0.0, float("nan"), "wide", None])
def test_a_bad_advantage_scale_is_refused(models, tmp_path, value):
    path = _tampered(models["dueling"], tmp_path,
                     lambda m, a: _set(m, ("attributes", "advantage_scale_"), value))
    with pytest.raises(ValueError, match="is not a valid sklearn-qbsp model file") as info:
        persist.load(path)
    assert "advantage_scale_" in str(info.value)


def test_archive_from_before_advantage_scale_loads_uncompressed(tmp_path):
    """Files written before ``advantage_scale`` existed lack it and ``advantage_scale_``; their
    advantage trees fit raw advantages."""
    X, Q = _data()
    raw = DuelingQBSPRegressor(4, 4, advantage_scale=None, random_state=0, **FAST).fit(X, Q)

    def strip(meta, arrays):
        del meta["params"]["advantage_scale"], meta["attributes"]["advantage_scale_"]

    loaded = persist.load(_tampered(raw, tmp_path, strip))
    assert loaded.advantage_scale is None and loaded.advantage_scale_ == np.inf
    X_test, _ = _data(seed=1)
    assert np.array_equal(loaded.predict(X_test, return_std=True)[1],
                          raw.predict(X_test, return_std=True)[1])
    assert np.array_equal(loaded.predict(X_test), raw.predict(X_test))
    # A refit of the loaded model fits raw advantages too, as the saved one did.
    assert np.array_equal(loaded.fit(X, Q).predict(X_test), raw.predict(X_test))


def test_archive_from_before_feature_subsets_predicts_with_every_feature(models, tmp_path):
    """Linear trees written before the feature subsets lack ``path_features`` and
    ``path_weights``; they load with every regressor in every leaf, at their path model."""
    def strip(meta, arrays):
        for tree in [*meta["attributes"]["trees_"],
                     *meta["attributes"]["_learner"]["fields"]["trees"]]:
            _drop_field(tree, arrays, "path_features")
            _drop_field(tree, arrays, "path_weights")

    model = models["tree-linear"]
    loaded = persist.load(_tampered(model, tmp_path, strip))
    X, _ = _data(seed=1)
    every = copy.deepcopy(model)
    every.trees_ = [replace(tree, path_features=None, path_weights=None)
                    for tree in every.trees_]
    assert all(tree.path_features is None for tree in loaded.trees_)
    assert np.array_equal(loaded.predict(X), every.predict(X))


def test_cached_posterior_is_not_saved_and_is_recomputed_on_load(models, tmp_path):
    model = copy.deepcopy(models["tree-linear"])
    X, _ = _data(seed=1)
    expected = model.predict(X)  # fills every tree's node_coef cache
    assert all(tree._coef is not None for tree in model.trees_)
    persist.save(model, tmp_path / "model.npz")
    meta, _ = _entries(tmp_path / "model.npz")
    assert all("_coef" not in tree["fields"] for tree in meta["attributes"]["trees_"])
    loaded = persist.load(tmp_path / "model.npz")
    assert all(tree._coef is None for tree in loaded.trees_)
    assert np.array_equal(loaded.predict(X), expected)
