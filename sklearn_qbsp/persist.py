"""Model files that load without running code: numpy arrays plus a JSON description.

Loading a pickle (``joblib.load``) can run any code the file names. A fitted Q-BSP estimator
is made of numpy arrays, numbers and strings, so :func:`save` writes it as an ``.npz``
archive that :func:`load` reads with ``numpy.load(path, allow_pickle=False)``: the only
classes ever instantiated are the package's estimators and their internal state classes,
looked up by name in a fixed table, and numpy's random generators.

The archive (format version 2; version 1 files, whose trees held exact hulls, are refused
with a message naming the versions) holds:

``__metadata__``
    A uint8 array, the UTF-8 text of a JSON object with the keys ``format``
    (``"sklearn-qbsp-model"``), ``format_version`` (2), ``package_version``, ``class`` (the
    estimator's class name), ``params`` (its constructor parameters, ``get_params(deep=False)``),
    ``attributes`` (its fitted state, by attribute name) and ``info`` (JSON the caller
    attached; ``qbsp distill`` records the environment, the oracle, the feature and action
    names and the distillation history).
``a0``, ``a1``, ...
    The arrays, referred to from the JSON.

In ``params`` and ``attributes`` JSON null, booleans, numbers (``NaN`` and ``Infinity``
included), strings and lists stand for themselves; every JSON object is a tagged value with a
``"type"``: ``"array"`` and ``"scalar"`` (``"key"`` names the entry; a numpy scalar is a 0-d
entry, strings of an object array are stored as a unicode array with ``"object": true``),
``"tuple"`` and ``"dict"`` (``"items"``), ``"estimator"`` (``"class"``, ``"params"``,
``"attributes"``: a nested estimator, such as a forest's trees), ``"object"`` (``"class"`` and
``"fields"``: a fitted :class:`~sklearn_qbsp._tree.FlatTree` or the online learner's state),
``"generator"`` and ``"random_state"`` (``"state"``: a numpy ``Generator``'s bit generator
state, a ``RandomState``'s state). The online learner's state (its memory of weighted points,
exactness flags, pending points and random generator) is saved too, so a loaded model
continues ``partial_fit`` exactly as the saved one would. A
:class:`~sklearn_qbsp.DuelingQBSPRegressor` written before ``advantage_scale`` existed loads
with ``advantage_scale=None`` and ``advantage_scale_ = inf``: its advantage trees fit the raw
advantages.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import zipfile
import zlib

import numpy as np
from sklearn.utils.validation import check_is_fitted

from . import __version__
from ._online import Memory, OnlineLearner, Settings
from ._tree import FlatTree
from .dueling import DuelingQBSPRegressor
from .forest import QBSPForestRegressor
from .kernels.polygon import N_DIRECTIONS
from .tree import QBSPRegressor

FORMAT = "sklearn-qbsp-model"
FORMAT_VERSION = 2
_METADATA = "__metadata__"

#: The estimators a file may hold, by the class name written in it.
ESTIMATORS = {cls.__name__: cls for cls in
              (QBSPRegressor, QBSPForestRegressor, DuelingQBSPRegressor)}
#: The internal classes of their fitted state, built without calling their constructors.
_OBJECTS = {cls.__name__: cls for cls in (FlatTree, OnlineLearner, Memory, Settings)}
#: Bit generators a saved ``numpy.random.Generator`` may name.
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")
#: Nesting deeper than any fitted estimator's (a forest's learner's memory is about 10 levels)
#: is a malformed file; the limit keeps decoding away from Python's recursion limit.
_MAX_DEPTH = 64
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def save(model, path: str | os.PathLike, *, info: dict | None = None) -> None:
    """Write a fitted estimator to an ``.npz`` file that :func:`load` reads without pickle.

    Parameters
    ----------
    model : QBSPRegressor, QBSPForestRegressor or DuelingQBSPRegressor
        A fitted estimator.
    path : str or path-like
        Destination file, written as given (no suffix is added).
    info : dict or None, default=None
        JSON-serialisable data stored beside the model (names, provenance).

    Raises
    ------
    ValueError
        For another estimator, an unfitted one, or state or ``info`` that cannot be stored
        as arrays and JSON (for example a ``random_state`` that is a ``Generator``).
    """
    if type(model) not in ESTIMATORS.values():
        raise ValueError(f"cannot save a {type(model).__name__}; sklearn_qbsp.persist saves "
                         f"{', '.join(ESTIMATORS)}")
    check_is_fitted(model)
    arrays: dict[str, np.ndarray] = {}
    tree = _encode_estimator(model, arrays)
    metadata = {"format": FORMAT, "format_version": FORMAT_VERSION,
                "package_version": __version__, "class": tree["class"],
                "params": tree["params"], "attributes": tree["attributes"],
                "info": {} if info is None else info}
    try:
        text = json.dumps(metadata)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"info is not JSON-serialisable: {exc}") from None
    arrays[_METADATA] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    # An open file, because numpy.savez appends ".npz" to a name that lacks it.
    with open(path, "wb") as file:
        np.savez_compressed(file, **arrays)


def load(path: str | os.PathLike, *, return_info: bool = False):
    """Read an estimator written by :func:`save`, without unpickling anything.

    Parameters
    ----------
    path : str or path-like
        A file written by :func:`save`.
    return_info : bool, default=False
        Also return the ``info`` dict stored with the model.

    Returns
    -------
    model : QBSPRegressor, QBSPForestRegressor or DuelingQBSPRegressor
        Predicts bit for bit as the saved estimator did and continues ``partial_fit`` as it
        would have.
    info : dict
        Only with ``return_info=True``.

    Raises
    ------
    ValueError
        With one line naming the problem, for a missing file, one that is not an ``.npz``
        archive (a pickle included: it is never unpickled), a class outside the package's
        estimators, or arrays and JSON that do not make a consistent fitted estimator.
    """
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise ValueError(f"no such model file: {name}")
    try:
        archive = np.load(name, allow_pickle=False)
    except _READ_ERRORS as exc:
        # numpy says this of every file that is neither .npz nor .npy, and suggests
        # unpickling it, which is what this loader exists to avoid.
        why = "it is not an .npz archive (pickles are never unpickled here)" \
            if "pickle" in str(exc) else _first_line(exc)
        raise ValueError(f"{name} is not a sklearn-qbsp model file (.npz): {why}") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{name} is a single .npy array, not a sklearn-qbsp model file")
    with archive:
        try:
            model, info = _Decoder(archive, name).model()
        except RecursionError:
            raise ValueError(f"{name}: nesting too deep") from None
    return (model, info) if return_info else model


#: What reading a damaged archive raises: zipfile's and numpy's own errors, and zlib's for a
#: corrupted compressed entry.
_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0][:200] if lines else type(exc).__name__


# ---------------------------------------------------------------------------- encoding


def _encode_estimator(est, arrays: dict) -> dict:
    params = est.get_params(deep=False)
    attributes = {k: v for k, v in vars(est).items() if k not in params}
    return {"type": "estimator", "class": type(est).__name__,
            "params": {k: _encode(v, arrays, k) for k, v in params.items()},
            "attributes": {k: _encode(v, arrays, k) for k, v in attributes.items()}}


def _derived_fields(cls) -> set[str]:
    """Names of a dataclass's fields outside ``__init__``: state derived from the others (a
    cache), which an archive neither holds nor may set."""
    if not dataclasses.is_dataclass(cls):
        return set()
    return {f.name for f in dataclasses.fields(cls) if not f.init}


def _encode(value, arrays: dict, where: str):
    """``value`` as JSON, its arrays added to ``arrays``; ``where`` names it in errors."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list):
        return [_encode(v, arrays, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, tuple):
        return {"type": "tuple",
                "items": [_encode(v, arrays, f"{where}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise ValueError(f"cannot save {where}: a dict with keys that are not strings")
        return {"type": "dict",
                "items": {k: _encode(v, arrays, f"{where}[{k!r}]") for k, v in value.items()}}
    if isinstance(value, np.ndarray | np.generic):
        return _encode_array(value, arrays, where)
    if type(value) in ESTIMATORS.values():
        return _encode_estimator(value, arrays)
    if type(value) in _OBJECTS.values():
        derived = _derived_fields(type(value))
        return {"type": "object", "class": type(value).__name__,
                "fields": {k: _encode(v, arrays, f"{where}.{k}")
                           for k, v in vars(value).items() if k not in derived}}
    if isinstance(value, np.random.Generator):
        return {"type": "generator",
                "state": _encode(value.bit_generator.state, arrays, where)}
    if isinstance(value, np.random.RandomState):
        return {"type": "random_state",
                "state": _encode(value.get_state(legacy=False), arrays, where)}
    raise ValueError(f"cannot save {where}: a {type(value).__name__} is not an array, a "
                     "number, a string or part of a fitted sklearn-qbsp estimator")


def _encode_array(value, arrays: dict, where: str) -> dict:
    scalar = isinstance(value, np.generic)
    array = np.asarray(value)
    entry = {"type": "scalar" if scalar else "array", "key": f"a{len(arrays)}"}
    if array.dtype == object:
        # Object arrays of strings (feature_names_in_ of a DataFrame) as unicode arrays.
        if not all(isinstance(v, str) for v in array.flat):
            raise ValueError(f"cannot save {where}: an object array of other than strings")
        array, entry["object"] = array.astype(str), True
    arrays[entry["key"]] = array
    return entry


# ---------------------------------------------------------------------------- decoding


class _Decoder:
    """Rebuilds the estimator of one archive; every error is a ValueError naming the file."""

    def __init__(self, archive: np.lib.npyio.NpzFile, name: str):
        self.archive = archive
        self.name = name
        self.used: set[str] = set()

    def error(self, message: str) -> ValueError:
        return ValueError(f"{self.name} is not a valid sklearn-qbsp model file: {message}")

    def model(self):
        meta = self.metadata()
        cls_name = meta["class"]
        if cls_name not in ESTIMATORS:
            raise self.error(f"unknown class {cls_name!r}; a file may hold "
                             f"{', '.join(ESTIMATORS)}")
        model = self.estimator({"type": "estimator", "class": cls_name, "params": meta["params"],
                                "attributes": meta["attributes"]}, 0, "model")
        try:
            _check_estimator(model)
        except ValueError as exc:
            raise self.error(str(exc)) from None
        extra = set(self.archive.files) - self.used - {_METADATA}
        if extra:
            raise self.error(f"entries no part of the model refers to: {sorted(extra)[:5]}")
        info = meta["info"]
        if not isinstance(info, dict):
            raise self.error("'info' is not a JSON object")
        return model, info

    def metadata(self) -> dict:
        if _METADATA not in self.archive.files:
            raise self.error(f"no {_METADATA} entry")
        raw = self.array(_METADATA)
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise self.error(f"{_METADATA} is not a uint8 vector")
        try:
            meta = json.loads(raw.tobytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise self.error(f"{_METADATA} is not JSON ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise self.error(f"{_METADATA} does not say format {FORMAT!r}")
        if meta.get("format_version") != FORMAT_VERSION:
            raise self.error(f"format version {meta.get('format_version')!r}; this version "
                             f"(sklearn-qbsp {__version__}) reads {FORMAT_VERSION}")
        missing = [k for k in ("class", "params", "attributes", "info") if k not in meta]
        if missing:
            raise self.error(f"{_METADATA} lacks {', '.join(missing)}")
        return meta

    def array(self, key) -> np.ndarray:
        if not isinstance(key, str) or key not in self.archive.files:
            raise self.error(f"missing array entry {key!r}")
        try:
            array = self.archive[key]
        except _READ_ERRORS as exc:
            raise self.error(f"entry {key!r}: {_first_line(exc)}") from None
        self.used.add(key)
        return array

    def value(self, node, depth: int, where: str):
        if depth > _MAX_DEPTH:
            raise self.error(f"{where} is nested more than {_MAX_DEPTH} levels deep")
        if node is None or isinstance(node, bool | int | float | str):
            return node
        if isinstance(node, list):
            return [self.value(v, depth + 1, f"{where}[{i}]") for i, v in enumerate(node)]
        kind = node.get("type")
        if kind in ("array", "scalar"):
            array = self.array(node.get("key"))
            if node.get("object"):
                array = array.astype(object)
            return array[()] if kind == "scalar" else array
        if kind == "tuple":
            return tuple(self.value(v, depth + 1, f"{where}[{i}]")
                         for i, v in enumerate(self.field(node, "items", list, where)))
        if kind == "dict":
            return {k: self.value(v, depth + 1, f"{where}[{k!r}]")
                    for k, v in self.field(node, "items", dict, where).items()}
        if kind == "estimator":
            return self.estimator(node, depth, where)
        if kind == "object":
            return self.object(node, depth, where)
        if kind in ("generator", "random_state"):
            return self.generator(kind, self.value(node.get("state"), depth + 1, where), where)
        raise self.error(f"{where} has unknown type {kind!r}")

    def field(self, node: dict, key: str, kind: type, where: str):
        value = node.get(key)
        if not isinstance(value, kind):
            raise self.error(f"{where} lacks {key!r} ({kind.__name__})")
        return value

    def attributes(self, node: dict, key: str, depth: int, where: str) -> dict:
        values = self.field(node, key, dict, where)
        for name in values:
            # Plain identifiers only: no dunder name can reach setattr.
            if not _NAME.match(name) or name.startswith("__"):
                raise self.error(f"{where} has an attribute named {name!r}")
        return {k: self.value(v, depth + 1, f"{where}.{k}") for k, v in values.items()}

    def estimator(self, node: dict, depth: int, where: str):
        cls = ESTIMATORS.get(node.get("class"))
        if cls is None:
            raise self.error(f"{where} is of unknown class {node.get('class')!r}")
        params = self.attributes(node, "params", depth, where)
        try:
            est = cls(**params)
            est._validate_params()
        except (TypeError, ValueError) as exc:
            raise self.error(f"parameters of {where}: {_first_line(exc)}") from None
        if cls is DuelingQBSPRegressor and "advantage_scale" not in params:
            # Written before advantage_scale existed: the advantage trees fit the raw
            # advantages, which advantage_scale=None reproduces on a refit too.
            est.advantage_scale = None
            est.advantage_scale_ = np.inf
        for name, value in self.attributes(node, "attributes", depth, where).items():
            setattr(est, name, value)
        return est

    def object(self, node: dict, depth: int, where: str):
        cls = _OBJECTS.get(node.get("class"))
        if cls is None:
            raise self.error(f"{where} is of unknown class {node.get('class')!r}")
        fields = self.attributes(node, "fields", depth, where)
        defaults = {}
        if dataclasses.is_dataclass(cls):
            derived = _derived_fields(cls)
            expected = {f.name for f in dataclasses.fields(cls)} - derived
            # Fields added since an archive was written (leaf_model, the linear statistics,
            # the path model's path_rho and path_prior_scale, its path_features and
            # path_weights) take their defaults: an older archive loads as the model it was.
            defaults = {f.name: f.default for f in dataclasses.fields(cls)
                        if f.default is not dataclasses.MISSING and f.name not in fields
                        and f.name in expected}
            if set(fields) | set(defaults) != expected:
                raise self.error(f"{where}: a {cls.__name__} has fields "
                                 f"{sorted(expected)}, not {sorted(fields)}")
        # The state is restored as saved: no constructor runs.
        obj = object.__new__(cls)
        obj.__dict__.update({**defaults, **fields})
        return obj

    def generator(self, kind: str, state, where: str):
        try:
            if kind == "random_state":
                rng = np.random.RandomState()
                rng.set_state(state)
                return rng
            name = state.get("bit_generator") if isinstance(state, dict) else None
            if name not in _BIT_GENERATORS:
                raise ValueError(f"bit generator {name!r} is not one of {_BIT_GENERATORS}")
            bit_generator = getattr(np.random, name)()
            bit_generator.state = state
        except (TypeError, ValueError, KeyError) as exc:
            raise self.error(f"{where}: bad random state ({_first_line(exc)})") from None
        return np.random.Generator(bit_generator)


# ---------------------------------------------------------------------------- validation
# The kernels index arrays by the values in other arrays without bounds checks, so a file's
# arrays must be consistent before predict or partial_fit touches them.


def _check_estimator(est) -> None:
    if isinstance(est, QBSPForestRegressor):
        trees = _need(est, "estimators_", list)
        if len(trees) != est.n_estimators or not all(type(t) is QBSPRegressor for t in trees):
            raise ValueError(f"estimators_ is not a list of {est.n_estimators} QBSPRegressor")
        for tree in trees:
            _check_regressor(tree)
        _same_shape(est, trees[0])
    elif isinstance(est, DuelingQBSPRegressor):
        value, advantage = _need(est, "value_", QBSPRegressor), _need(est, "advantage_",
                                                                      QBSPRegressor)
        _check_regressor(value)
        _check_regressor(advantage)
        n_out = _need(est, "n_outputs_", int)
        if n_out < 2 or advantage.n_outputs_ != (1 if n_out == 2 else n_out):
            raise ValueError(f"advantage_ has {advantage.n_outputs_} outputs for "
                             f"n_outputs_={n_out}")
        # NaN fails the comparison too.
        if not _need(est, "advantage_scale_", float) > 0:
            raise ValueError("advantage_scale_ must be a positive float or inf, got "
                             f"{est.advantage_scale_!r}")
        _same_shape(est, value, outputs=False)
    else:
        _check_regressor(est)


def _same_shape(est, part, outputs: bool = True) -> None:
    if _need(est, "n_features_in_", int) != part.n_features_in_ or (
            outputs and _need(est, "n_outputs_", int) != part.n_outputs_):
        raise ValueError(f"the {type(est).__name__}'s feature or output count differs from "
                         "its trees'")


def _is_count(value) -> bool:
    """Whether ``value`` is an int (not a bool) of at least 1."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _need(obj, name: str, kind: type):
    value = getattr(obj, name, None)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is int):
        raise ValueError(f"{type(obj).__name__}.{name} is missing or not a {kind.__name__}")
    return value


def _array(obj, name: str, dtype, shape: tuple) -> np.ndarray:
    """``obj.name`` checked to be an array of ``dtype`` and ``shape`` (None: any length)."""
    value = getattr(obj, name, None)
    if not isinstance(value, np.ndarray) or value.dtype != dtype or value.ndim != len(shape) \
            or any(s is not None and s != n for s, n in zip(shape, value.shape, strict=True)):
        raise ValueError(f"{type(obj).__name__}.{name} is not a {np.dtype(dtype).name} array "
                         f"of shape {tuple('n' if s is None else s for s in shape)}")
    return value


def _check_regressor(est: QBSPRegressor) -> None:
    d = _need(est, "n_features_in_", int)
    m = _need(est, "n_outputs_", int)
    if d < 1 or m < 1:
        raise ValueError(f"n_features_in_={d} and n_outputs_={m} must be positive")
    _need(est, "_y_1d", bool)
    pairs = _array(est, "feature_pairs_", np.int64, (None, 2))
    if pairs.size == 0 or pairs.min() < 0 or pairs.max() > d:
        raise ValueError(f"feature_pairs_ must index the {d} features (and the constant {d})")
    for name in ("x_center_", "x_scale_"):
        _array(est, name, np.float64, (d,))
    for name in ("y_center_", "y_scale_", "sigma2_"):
        _array(est, name, np.float64, (m,))
    trees = _need(est, "trees_", list)
    if len(trees) != m:
        raise ValueError(f"trees_ holds {len(trees)} trees for {m} outputs")
    for tree in trees:
        _check_tree(tree, len(pairs), _linear_features(est))
    learner = getattr(est, "_learner", None)
    if learner is not None:
        _check_learner(learner, est)


def _linear_features(est: QBSPRegressor) -> int | None:
    """The feature count of ``est``'s linear leaves, None with constant leaves."""
    return est.n_features_in_ if est.leaf_model == "linear" else None


def _check_tree(tree, n_pairs: int, linear_features: int | None) -> None:
    """Check a tree's arrays; ``linear_features`` is the feature count of linear leaves, None
    for constant leaves."""
    if type(tree) is not FlatTree:
        raise ValueError(f"a tree is a {type(tree).__name__}, not a FlatTree")
    left = _array(tree, "left", np.int64, (None,))
    n = left.shape[0]
    right = _array(tree, "right", np.int64, (n,))
    pair = _array(tree, "pair", np.int64, (n,))
    for name, width in (("cut", 3), ("times", 2), ("stats", 3)):
        _array(tree, name, np.float64, (n, width))
    supports = _array(tree, "supports", np.float64, (n, n_pairs, N_DIRECTIONS))
    internal = left >= 0
    if n == 0 or not np.array_equal(internal, right >= 0):
        raise ValueError("a tree's left and right children disagree on which nodes are leaves")
    children = np.concatenate((left[internal], right[internal]))
    # Node 0 is the root and every other node is the child of exactly one earlier node.
    if not np.array_equal(np.sort(children), np.arange(1, n)) or np.any(
            np.minimum(left, right)[internal] <= np.flatnonzero(internal)):
        raise ValueError("a tree's children are not a tree rooted at node 0")
    if np.any((pair[internal] < 0) | (pair[internal] >= n_pairs)):
        raise ValueError(f"a tree's cut uses a pair outside 0..{n_pairs - 1}")
    if not np.isfinite(supports).all():
        raise ValueError("a tree's bounded hulls (supports) are not all finite")
    for name in ("sigma2", "prior_var", "clock", "path_rho", "path_prior_scale"):
        _need(tree, name, float)
    if not 0.0 <= tree.path_rho <= 1.0:
        raise ValueError(f"a tree's path_rho is {tree.path_rho}, not in [0, 1]")
    if not 0.0 < tree.path_prior_scale < np.inf:
        raise ValueError(f"a tree's path_prior_scale is {tree.path_prior_scale}, not positive "
                         "and finite")
    if linear_features is None:
        if any(getattr(tree, name, None) is not None
               for name in ("lin_xx", "lin_xy", "path_features", "path_weights")):
            raise ValueError("a tree of constant leaves holds linear leaf statistics")
        return
    p = linear_features + 1
    xx = _array(tree, "lin_xx", np.float64, (n, p, p))
    xy = _array(tree, "lin_xy", np.float64, (n, p))
    if not (np.isfinite(xx).all() and np.isfinite(xy).all()):
        raise ValueError("a tree's linear leaf statistics are not all finite")
    _check_feature_subsets(tree, p)


def _check_feature_subsets(tree: FlatTree, p: int) -> None:
    """Check a linear tree's ``path_features`` and ``path_weights`` over ``p`` regressors."""
    if tree.path_features is None and tree.path_weights is None:
        return
    weights = _array(tree, "path_weights", np.float64, (None,))
    if weights.shape[0] == 0:
        raise ValueError("a tree's path_weights must weigh one or more feature subsets")
    features = _array(tree, "path_features", np.bool_, (weights.shape[0], p))
    if not features[:, 0].all():
        raise ValueError("a tree's path_features must each hold the intercept")
    if len(np.unique(features, axis=0)) != len(features):
        raise ValueError("a tree's path_features repeat a subset")
    if not (np.all(weights > 0.0) and abs(float(weights.sum()) - 1.0) <= 1e-9):
        raise ValueError("a tree's path_weights must be positive and sum to 1")


def _check_learner(learner, est: QBSPRegressor) -> None:
    if type(learner) is not OnlineLearner:
        raise ValueError(f"_learner is a {type(learner).__name__}, not an OnlineLearner")
    d, m = est.n_features_in_, est.n_outputs_
    if type(getattr(learner, "settings", None)) is not Settings:
        raise ValueError("the learner's settings are not a Settings")
    if learner.settings.leaf_model != est.leaf_model:
        raise ValueError("the learner's leaf model differs from the estimator's leaf_model")
    n_pairs = len(est.feature_pairs_)
    _array(learner, "pairs", np.int64, (n_pairs, 2))
    for name in ("pair_i", "pair_j"):
        _array(learner, name, np.int64, (n_pairs,))
    if not (np.array_equal(learner.pairs, est.feature_pairs_)
            and np.array_equal(learner.pair_i, learner.pairs[:, 0])
            and np.array_equal(learner.pair_j, learner.pairs[:, 1])):
        raise ValueError("the learner's feature pairs differ from feature_pairs_")
    if _need(learner, "n_features", int) != d:
        raise ValueError("the learner's feature count differs from n_features_in_")
    for name in ("y_center", "y_scale", "prior_var", "noise_scale", "sigma2"):
        _array(learner, name, np.float64, (m,))
    _need(learner, "rng", np.random.Generator)
    # The passes a refresh makes: none would clear the pending rows without learning them.
    settings = learner.settings
    if not (_is_count(settings.n_sweeps)
            and (settings.refresh_sweeps is None or _is_count(settings.refresh_sweeps))):
        raise ValueError("the learner's sampler passes (n_sweeps, refresh_sweeps) are "
                         "not positive integers")
    if _need(learner, "n_refreshes", int) < 0:
        raise ValueError("OnlineLearner.n_refreshes is negative")
    trees, exact, inserted = (_need(learner, name, list)
                              for name in ("trees", "exact", "inserted"))
    memories = _need(learner, "memories", list)
    if not len(trees) == len(exact) == len(inserted) == len(memories) == m:
        raise ValueError(f"the learner does not hold state for {m} outputs")
    for tree, flags, made in zip(trees, exact, inserted, strict=True):
        if tree is None:
            continue
        _check_tree(tree, len(learner.pairs), _linear_features(est))
        for value in (flags, made):
            if not isinstance(value, np.ndarray) or value.dtype != bool \
                    or value.shape != (tree.n_nodes,):
                raise ValueError("the learner's node flags do not match its trees")
    for memory in [*memories, _need(learner, "pending", Memory)]:
        if type(memory) is not Memory:
            raise ValueError("a learner memory is not a Memory")
        XT = _array(memory, "XT", np.float64, (d, None))
        _array(memory, "Y", np.float64, (XT.shape[1], m))
        _array(memory, "w", np.float64, (XT.shape[1],))
