"""Issue 11 (reliability): property-based fuzzing of the estimators, the hull kernels, model
and oracle files, oracle outputs and the command line.

Every property allows two outcomes only: a clean refusal (``ValueError`` or ``TypeError``
with a message; status 2 for the CLI) or success with finite results. Inputs are generated
by hypothesis under the profiles of ``tests/conftest.py``; ``TRIED`` counts them per target
and ``PROBLEMS`` counts what went wrong, and the last test prints both in one line. Crashes
found while writing the suite are kept as regression tests at the end.
"""

import contextlib
import io
import json
import math
import pickle
from collections import Counter
from functools import cache
from importlib import resources

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, QhullError

from sklearn_qbsp import DuelingQBSPRegressor, QBSPForestRegressor, QBSPRegressor, persist
from sklearn_qbsp.cli import EXIT_CRASH, EXIT_USAGE, main
from sklearn_qbsp.kernels import MAX_COORDINATE, convex_hull_2d, hull_perimeter

pytestmark = pytest.mark.fuzz

#: Inputs tried per target, and the failures seen (counted before a property fails, so the
#: summary line says what kind of failure a red run had).
TRIED: Counter = Counter()
PROBLEMS: Counter = Counter({"crashes": 0, "non-finite predictions": 0, "code executions": 0})

#: Magnitudes from the subnormal range to near the float64 limit (1e300 times the factors
#: below stays finite).
MAGNITUDES = (0.0, 5e-324, 1e-300, 1e-150, 1e-10, 1.0, 1e10, 1e150, 1e300)
SPOILERS = (math.nan, math.inf, -math.inf, 1e300, -1e300, 1e-300, 0.0, -1.0)


@contextlib.contextmanager
def _target(name):
    """Count an input of ``name``; an exception other than a failed check is a crash."""
    TRIED[name] += 1
    try:
        yield
    except AssertionError:
        raise
    except Exception:
        PROBLEMS["crashes"] += 1
        raise


def _refused(call, kinds=(ValueError, TypeError)):
    """Run ``call``; the clean refusal it raised, or None when it succeeded."""
    try:
        call()
    except kinds as exc:
        assert str(exc).strip(), f"{type(exc).__name__} without a message"
        return exc
    return None


def _assert_finite(*arrays):
    if not all(np.isfinite(a).all() for a in arrays):
        PROBLEMS["non-finite predictions"] += 1
        raise AssertionError("a fitted model predicted a non-finite value")


# ------------------------------------------------------------------------------ estimators


def _estimator(kind):
    """Small settings: the properties are about validation and arithmetic, not tree quality."""
    small = {"n_particles": 2, "n_stages": 2, "random_state": 0}
    if kind == "tree":
        return QBSPRegressor(max_leaf_nodes=4, n_threads=1, **small)
    if kind == "forest":
        return QBSPForestRegressor(n_estimators=2, max_leaf_nodes=3, n_jobs=1, **small)
    return DuelingQBSPRegressor(value_leaves=3, advantage_leaves=3, n_threads=1, **small)


@st.composite
def batches(draw, n_features, n_outputs, spoil=None):
    """One batch ``(X, y, sample_weight)``; ``n_outputs`` 0 gives a 1-D ``y``.

    The bulk values come from a drawn seed (cheap to generate); the structure hypothesis
    shrinks on: the row count, one magnitude per column and for ``y`` and the weights,
    constant columns, duplicated rows and up to ``spoil`` injected extreme values
    (default: drawn, mostly none).
    """
    n = draw(st.integers(1, 12))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    X = rng.uniform(-1.0, 1.0, (n, n_features))
    X *= np.array([draw(st.sampled_from(MAGNITUDES)) for _ in range(n_features)])
    for j in draw(st.sets(st.integers(0, n_features - 1), max_size=n_features)):
        X[:, j] = X[0, j]
    y = rng.normal(size=(n, max(n_outputs, 1))) * draw(st.sampled_from(MAGNITUDES))
    if draw(st.booleans()):
        duplicated = draw(st.integers(1, n))
        X[:duplicated], y[:duplicated] = X[0], y[0]
    weight_kind = draw(st.sampled_from(["none", "ones", "uniform", "counts", "scaled", "wide"]))
    w = {"none": None, "ones": np.ones(n), "uniform": rng.uniform(0.0, 10.0, n),
         "counts": rng.integers(0, 4, n).astype(float),
         "scaled": np.full(n, draw(st.sampled_from(MAGNITUDES))),
         "wide": rng.choice([1e-300, 1.0, 1e300], n)}[weight_kind]
    arrays = {"X": X, "y": y} if w is None else {"X": X, "y": y, "w": w}
    n_spoilt = draw(st.integers(0, 2)) if spoil is None else spoil
    for _ in range(n_spoilt):
        name = draw(st.sampled_from(sorted(arrays)))
        flat = arrays[name].reshape(-1)
        flat[draw(st.integers(0, flat.size - 1))] = draw(st.sampled_from(SPOILERS))
    return X, (y[:, 0] if n_outputs == 0 else y), w


def _check_predictions(model, X, y=None):
    mean = model.predict(X)
    mean_std, std = model.predict(X, return_std=True)
    np.testing.assert_array_equal(mean, mean_std)
    _assert_finite(mean, std)
    assert np.all(std >= 0)


KINDS = ("tree", "forest", "dueling")


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("kind", KINDS)
@given(data=st.data())
def test_fit_refuses_cleanly_or_predicts_finite_values(kind, data):
    n_features = data.draw(st.integers(1, 3), label="n_features")
    n_outputs = data.draw(st.sampled_from([0, 1, 2, 3]), label="n_outputs")
    X, y, w = data.draw(batches(n_features, n_outputs), label="batch")
    model = _estimator(kind)
    with _target(f"{kind} fit"):
        if _refused(lambda: model.fit(X, y, sample_weight=w)) is None:
            _check_predictions(model, X, y)


@st.composite
def streams(draw):
    """Batches of one shape, one of them (not the first) possibly spoilt: a NaN, a huge
    value, a negative weight, or a foreign feature or output count."""
    n_features = draw(st.integers(1, 3))
    n_outputs = draw(st.sampled_from([0, 2, 3]))
    n_batches = draw(st.integers(2, 4))
    bad = draw(st.integers(1, n_batches))  # n_batches: none is spoilt on purpose
    stream = []
    for i in range(n_batches):
        if i != bad:
            stream.append(draw(batches(n_features, n_outputs, spoil=0)))
            continue
        how = draw(st.sampled_from(["value", "features", "outputs"]))
        if how == "value":
            stream.append(draw(batches(n_features, n_outputs, spoil=1)))
        elif how == "features":
            stream.append(draw(batches(n_features + 1, n_outputs, spoil=0)))
        else:
            stream.append(draw(batches(n_features, 3 if n_outputs == 2 else 2, spoil=0)))
    return stream


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("kind", KINDS)
@given(stream=streams())
def test_partial_fit_refuses_without_a_trace(kind, stream):
    model = _estimator(kind)
    seen, targets = [], []
    with _target(f"{kind} partial_fit stream"):
        for X, y, w in stream:
            before = pickle.dumps(model)
            if _refused(lambda m=model, X=X, y=y, w=w: m.partial_fit(X, y, sample_weight=w)):
                assert pickle.dumps(model) == before, "a refused batch changed the model"
                continue
            seen.append(X)
            targets.append(np.ravel(y))
            _check_predictions(model, np.concatenate(seen), np.concatenate(targets))


# ------------------------------------------------------------------------------ hulls


@st.composite
def grid_points(draw):
    """Points on a small integer grid times a power of two: exactly representable, so Qhull
    and the kernel decide every orientation alike; duplicates and collinear sets included."""
    n = draw(st.integers(1, 80))
    line = draw(st.booleans())
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    if line:
        t = rng.integers(-8, 9, n)
        direction = np.array(draw(st.sampled_from([(1, 0), (0, 1), (1, 1), (2, -1)])))
        pts = t[:, None] * direction
    else:
        pts = rng.integers(-8, 9, (n, 2))
    exponent = draw(st.integers(-1070, 990))
    return np.ldexp(pts.astype(float), exponent), exponent


def _vertex_set(points, indices):
    return {tuple(p) for p in points[indices]}


@given(case=grid_points())
def test_hull_matches_qhull_on_exact_points(case):
    points, exponent = case
    with _target("hull vs Qhull"):
        vertices = convex_hull_2d(points)
        assert 1 <= len(vertices) <= len(points)
        assert vertices.min() >= 0 and vertices.max() < len(points)
        assert len(set(vertices.tolist())) == len(vertices)
        # Power-of-two scalings change no decision (the kernel's documented promise).
        base = np.ldexp(points, -exponent)
        assert _vertex_set(points, vertices) == _vertex_set(points, convex_hull_2d(base)) \
            or exponent < -1022  # subnormal coordinates may lose bits
        perimeter = hull_perimeter(points)
        assert math.isfinite(perimeter) and perimeter >= 0
        if exponent < -1022:
            return  # Qhull's own scaling is not exact on subnormals
        try:
            qhull = ConvexHull(points, qhull_options="QbB")
        except QhullError:
            return  # degenerate (collinear, < 3 distinct points): nothing to compare with
        assert _vertex_set(points, vertices) == _vertex_set(points, qhull.vertices)
        assert math.isclose(perimeter, np.ldexp(hull_perimeter(base), exponent),
                            rel_tol=1e-12)


coordinates = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(MAGNITUDES).flatmap(lambda m: st.floats(-1.0, 1.0).map(lambda f: m * f)),
    st.sampled_from([MAX_COORDINATE, -MAX_COORDINATE, 2 * MAX_COORDINATE, 1e308]))


@given(points=st.lists(st.tuples(coordinates, coordinates), min_size=0, max_size=60),
       shape=st.sampled_from(["k2", "flat", "k3"]))
def test_hull_of_any_floats_is_valid_or_refused(points, shape):
    array = np.array(points, dtype=float).reshape(-1, 2)
    if shape == "flat":
        array = array.reshape(-1)
    elif shape == "k3" and len(points) % 3 == 0 and points:
        array = array.reshape(-1, 3)
    with _target("hull of arbitrary floats"):
        if _refused(lambda: convex_hull_2d(array), ValueError) is not None:
            assert _refused(lambda: hull_perimeter(array), ValueError) is not None
            return
        vertices = convex_hull_2d(array)
        assert 1 <= len(vertices) <= len(array)
        assert vertices.min() >= 0 and vertices.max() < len(array)
        perimeter = hull_perimeter(array)
        assert math.isfinite(perimeter) and perimeter >= 0


# ------------------------------------------------------------------------------ model files


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@cache
def _fitted(kind):
    rng = np.random.default_rng(1)
    X = rng.uniform(-1.0, 1.0, (80, 3))
    Q = np.column_stack((X[:, 0] - X[:, 1], X[:, 1] * X[:, 2]))
    model = _estimator(kind)
    model.partial_fit(X[:40], Q[:40])
    return model.partial_fit(X[40:], Q[40:]), X


@cache
def _saved(kind, directory):
    path = directory / f"{kind}.npz"
    persist.save(_fitted(kind)[0], path, info={"env_id": "CartPole-v1"})
    return path.read_bytes()


@pytest.mark.parametrize("kind", KINDS)
@given(X=st.integers(0, 2**16).map(
    lambda seed: np.random.default_rng(seed).normal(size=(7, 3)) * 10.0 ** (seed % 7 - 3)))
def test_save_load_round_trip(kind, X, workdir):
    model, _ = _fitted(kind)
    path = workdir / f"round-{kind}.npz"
    with _target("model file round trip"):
        persist.save(model, path)
        loaded = persist.load(path)
        for a, b in zip(model.predict(X, return_std=True), loaded.predict(X, return_std=True),
                        strict=True):
            np.testing.assert_array_equal(a, b)


def _json_nodes(node, found):
    """Every JSON object of the metadata, so that an edit can reach any depth."""
    if isinstance(node, dict):
        found.append(node)
        for value in node.values():
            _json_nodes(value, found)
    elif isinstance(node, list):
        for value in node:
            _json_nodes(value, found)
    return found


#: Values an edit puts where the metadata has a class name, a key, a type or a parameter.
ODD_VALUES = ("LinearRegression", "QBSPRegressor", "QBSPForestRegressor",
              "DuelingQBSPRegressor", "FlatTree", "OnlineLearner", "Memory", "os.system",
              "builtins.eval", "__import__", "", "a0", "a999", "__metadata__", 3, -1, 1e308,
              math.nan, None, True, [], {}, {"type": "array", "key": "a0"})


def _edit_metadata(meta, data):
    nodes = _json_nodes(meta, [])
    node = data.draw(st.sampled_from(nodes), label="node")
    how = data.draw(st.sampled_from(["set", "delete", "dunder", "format"]), label="edit")
    if how == "format":
        meta[data.draw(st.sampled_from(["format", "format_version", "info"]))] = \
            data.draw(st.sampled_from(ODD_VALUES))
    elif how == "dunder":
        # Names that setattr would use to replace a class or method of the instance.
        target = node.setdefault("attributes", node.setdefault("fields", {}))
        target[data.draw(st.sampled_from(["__class__", "__reduce__", "__dict__", "9x"]))] = 1
    elif node:
        key = data.draw(st.sampled_from(sorted(node)), label="key")
        if how == "delete":
            del node[key]
        else:
            node[key] = data.draw(st.sampled_from(ODD_VALUES), label="value")


def _odd_array(data, array):
    """``array`` with another shape, dtype or content: what a tampered entry could hold."""
    how = data.draw(st.sampled_from(["shape", "dtype", "values", "empty"]), label="array")
    if how == "shape":
        return np.resize(array, data.draw(st.sampled_from([(), (1,), (3, 7), (2, 2, 2)])))
    if how == "dtype":
        dtype = data.draw(st.sampled_from(["int32", "float32", "complex128", "bool", "U3",
                                           "int64", "float64", "uint8"]))
        return np.zeros(array.shape, dtype=dtype)
    if how == "values":
        return np.full(array.shape, data.draw(st.sampled_from(
            [-1, 10**9, 2**62, math.nan, math.inf, -1e300]))).astype(array.dtype)
    return array[:0]


def _damaged_bytes(original: bytes, how: str, data) -> bytes:
    """``original`` with one to four bytes flipped, or cut short."""
    if how == "truncate":
        return original[:data.draw(st.integers(0, len(original) - 1))]
    raw = bytearray(original)
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] ^= data.draw(st.integers(1, 255))
    return bytes(raw)


def _tampered(original, data, workdir):
    """A tampered model file: bytes flipped, cut short, or its JSON or arrays rewritten."""
    how = data.draw(st.sampled_from(["flip", "truncate", "json", "array", "extra"]),
                    label="tamper")
    if how in ("flip", "truncate"):
        return _damaged_bytes(original, how, data)
    with np.load(io.BytesIO(original), allow_pickle=False) as archive:
        arrays = {key: archive[key] for key in archive.files}
    meta = json.loads(arrays["__metadata__"].tobytes())
    if how == "json":
        _edit_metadata(meta, data)
    elif how == "array":
        key = data.draw(st.sampled_from(sorted(k for k in arrays if k != "__metadata__")))
        arrays[key] = _odd_array(data, arrays[key])
    else:
        arrays[data.draw(st.sampled_from(["a0", "zz", "__metadata__x"]))] = np.zeros(2)
    arrays["__metadata__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("kind", KINDS)
@given(data=st.data())
def test_tampered_model_files_are_refused_cleanly(kind, data, workdir):
    path = workdir / f"tampered-{kind}.npz"
    path.write_bytes(_tampered(_saved(kind, workdir), data, workdir))
    with _target("tampered model file"):
        refused = _refused(lambda: persist.load(path), (ValueError,))
        if refused is None:
            # Tampering that load accepts (a flipped timestamp, an equal value) must leave
            # a model that still predicts.
            _check_predictions(persist.load(path), _fitted(kind)[1])
        else:
            assert str(path) in str(refused)


@given(wrapper=st.sampled_from(["pickle", "npz object array", "npy", "joblib"]))
def test_files_with_code_are_refused_and_never_run(wrapper, workdir, code_payload):
    import joblib

    marker = workdir / "ran"
    path = workdir / "payload.npz"
    payload = code_payload(marker)
    if wrapper == "pickle":
        path.write_bytes(pickle.dumps(payload))
    elif wrapper == "joblib":
        with open(path, "wb") as file:
            joblib.dump({"model": payload}, file)
    else:
        with open(path, "wb") as file:
            array = np.array([payload, 1], dtype=object)
            (np.savez if wrapper.startswith("npz") else np.save)(file, array)
    with _target("model file with code"):
        assert _refused(lambda: persist.load(path), ValueError) is not None
        if marker.exists():
            PROBLEMS["code executions"] += 1
            raise AssertionError(f"loading a {wrapper} ran its code")


# ------------------------------------------------------------------------------ oracles


def _rl():
    """The rl extra's modules; its tests skip without it, the rest of the suite runs."""
    pytest.importorskip("gymnasium")
    torch = pytest.importorskip("torch")
    from sklearn_qbsp.rl import evaluate, oracle, rollouts

    return torch, oracle, rollouts.RolloutStream, evaluate.evaluate_policy


@cache
def _shipped_oracle_bytes():
    with resources.as_file(resources.files("sklearn_qbsp.rl") / "pretrained"
                           / "CartPole-v1.pt") as file:
        return file.read_bytes()


HEADER_VALUES = (0, -1, 1, 4, 10**12, "4", 4.0, True, None, [64], [10**9], [-1], [], [0],
                 [64, 64], {"a": 1})


def _tampered_oracle(data):
    torch = _rl()[0]
    original = _shipped_oracle_bytes()
    how = data.draw(st.sampled_from(["flip", "truncate", "header", "delete", "weights"]),
                    label="tamper")
    if how in ("flip", "truncate"):
        return _damaged_bytes(original, how, data)
    content = torch.load(io.BytesIO(original), weights_only=True)
    if how == "header":
        key = data.draw(st.sampled_from(["format", "obs_dim", "n_actions", "hidden", "env_id"]))
        content[key] = data.draw(st.sampled_from(HEADER_VALUES))
    elif how == "delete":
        del content[data.draw(st.sampled_from(sorted(content)))]
    else:
        weights = content["state_dict"]
        key = data.draw(st.sampled_from(sorted(weights)))
        weights[key] = data.draw(st.sampled_from([
            torch.zeros(3), torch.zeros(weights[key].shape, dtype=torch.float64),
            torch.full(weights[key].shape, math.nan), torch.zeros(0), 1.5,
            torch.zeros((*weights[key].shape, 1))]))
    buffer = io.BytesIO()
    torch.save(content, buffer)
    return buffer.getvalue()


@pytest.mark.filterwarnings("ignore")
@given(data=st.data())
def test_tampered_oracle_files_are_refused_cleanly(data, workdir):
    _, oracles, _, _ = _rl()
    path = workdir / "tampered.pt"
    path.write_bytes(_tampered_oracle(data))
    with _target("tampered oracle file"):
        refused = _refused(lambda: oracles.load_oracle(path), ValueError)
        if refused is None:
            assert isinstance(oracles.load_oracle(path), oracles.TorchOracle)
        else:
            assert str(path) in str(refused) and "\n" not in str(refused)


class BrokenOracle:
    """Valid Q-values (zeros) until call ``bad_at``, then ``output``; errors name it by its
    repr, since an instance has no ``__qualname__``."""

    def __init__(self, bad_at, shape, value):
        self.bad_at, self.shape, self.value, self.calls = bad_at, shape, value, 0

    def __call__(self, states):
        self.calls += 1
        n = len(states)
        if self.calls != self.bad_at:
            return np.zeros((n, 2))
        shape = tuple(n if s == "n" else n + 1 if s == "n+1" else s for s in self.shape)
        return np.full(shape, self.value)

    def __repr__(self):
        return "BrokenOracle()"


class BrokenStudent(BrokenOracle):
    """A fitted-model lookalike: evaluate_policy calls ``predict`` and names it."""

    def predict(self, states):
        return self(states)


SHAPES = (("n", 2), ("n",), ("n", 1), ("n", 3), ("n+1", 2), (2, "n"), (), ("n", 2, 1))
Q_VALUES = (0.0, -3.5, 1e100, -1e100, 1e101, 1e300, -1e300, math.inf, -math.inf, math.nan)


def _valid(shape, value):
    return shape == ("n", 2) and abs(value) <= 1e100


@pytest.mark.filterwarnings("ignore")
@given(bad_at=st.integers(1, 6), shape=st.sampled_from(SHAPES), value=st.sampled_from(Q_VALUES),
       size=st.integers(1, 4), where=st.sampled_from(["stream", "student", "evaluate",
                                                      "evaluate predict"]))
def test_broken_oracle_outputs_are_named(bad_at, shape, value, size, where):
    _, _, RolloutStream, evaluate_policy = _rl()
    broken = (BrokenStudent if where == "evaluate predict" else BrokenOracle)(bad_at, shape,
                                                                              value)
    if where == "stream":
        run = lambda: RolloutStream("CartPole-v1", broken).batch(size)  # noqa: E731
        name = "oracle BrokenOracle()"
    elif where == "student":
        stream = RolloutStream("CartPole-v1", BrokenOracle(0, (), 0.0))
        run = lambda: stream.batch(size, student=broken, beta=0.0)  # noqa: E731
        name = "student BrokenOracle()"
    else:
        run = lambda: evaluate_policy("CartPole-v1", broken, n_episodes=size,  # noqa: E731
                                      max_episode_steps=3)
        name = "policy BrokenStudent.predict" if where == "evaluate predict" \
            else "policy BrokenOracle()"
    with _target("oracle outputs"):
        refused = _refused(run, ValueError)
        if refused is not None:
            assert name in str(refused), refused
        else:
            assert _valid(shape, value) or broken.calls < bad_at


# ------------------------------------------------------------------------------ CLI


@cache
def _cli_files(directory, code_payload):
    """Model arguments: a valid CartPole student and files that are not one."""
    three_features = _fitted("tree")[0]
    rng = np.random.default_rng(4)
    X4 = rng.uniform(-0.1, 0.1, (100, 4))
    cartpole = QBSPRegressor(max_leaf_nodes=2, n_particles=2, n_stages=2, n_threads=1,
                             random_state=0).fit(X4, np.c_[np.zeros(100), 1.0 + X4[:, 0]])
    files = {"student": directory / "CartPole-v1.npz", "three": directory / "three.npz",
             "bare": directory / "bare.npz", "garbage": directory / "garbage.npz",
             "empty": directory / "empty.npz", "arrays": directory / "arrays.npz",
             "oracle": directory / "oracle.pt", "pickle": directory / "evil.joblib",
             "directory": directory, "missing": directory / "absent.npz"}
    persist.save(cartpole, files["student"], info={"env_id": "CartPole-v1"})
    persist.save(three_features, files["three"], info={"env_id": "CartPole-v1"})
    persist.save(cartpole, files["bare"])
    files["garbage"].write_bytes(rng.bytes(300))
    files["empty"].write_bytes(b"")
    np.savez(files["arrays"], a=np.zeros(3), __metadata__=np.zeros(2))
    files["oracle"].write_bytes(_shipped_oracle_bytes())
    files["pickle"].write_bytes(pickle.dumps(code_payload(directory / "cli-ran")))
    return files


NUMBERS = ("nan", "inf", "-inf", "-1", "0", "1e309", "abc", "", "0x10", "1e-300", "0.05", "1")
COUNTS = ("0", "-1", "abc", "1.5", "", "1", "3", str(10**30))


def _bad_number(option, text):
    """Whether ``qbsp verify`` must refuse ``text`` for ``option``."""
    try:
        value = int(text) if option == "--horizon" else float(text)
    except ValueError:
        return True
    if option == "--horizon":
        return value < 1
    return not (math.isfinite(value) and (value >= 0 if option == "--init" else value > 0))


@st.composite
def command_lines(draw, files):
    command = draw(st.sampled_from(["rules", "evaluate", "verify"]))
    file = draw(st.sampled_from(sorted(files)))
    argv = [command, str(files[file])]
    if draw(st.booleans()):
        argv.append("--trust-pickle")
    options = {}
    if command == "verify":
        for option in ("--horizon", "--bound", "--init", "--timeout"):
            if draw(st.booleans()):
                options[option] = draw(st.sampled_from(COUNTS if option == "--horizon"
                                                       else NUMBERS))
        real = file == "student" and not any(_bad_number(o, v) for o, v in options.items())
        if real:
            # A valid command proves for real: keep it short (a huge horizon keeps to its
            # timeout: test_verify_huge_horizon_keeps_to_the_timeout).
            options.update({"--horizon": draw(st.sampled_from(["1", "3"])), "--timeout": "2"})
    elif command == "evaluate":
        for option in ("--episodes", "--max-steps", "--seed"):
            if draw(st.booleans()):
                options[option] = draw(st.sampled_from(COUNTS))
        if file == "student":
            # A valid command plays for real, so it plays a little.
            if options.get("--episodes", "") not in ("abc", "1.5", ""):
                options["--episodes"] = "2"
            if options.get("--max-steps", "") not in ("abc", "1.5", ""):
                options["--max-steps"] = "5"
    for option, value in options.items():
        argv.append(f"{option}={value}")  # "=": a value such as "-1" is not an option
    if draw(st.integers(0, 9)) == 0:
        argv.append(draw(st.sampled_from(["--nope", "extra", "--bound"])))
    return argv


def _run_cli(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            status = main(argv)
        except SystemExit as exc:  # argparse's own errors: usage lines, then one error line
            status = exc.code
    return status, err.getvalue()


@pytest.mark.filterwarnings("ignore")
@given(data=st.data())
def test_cli_user_errors_exit_2_in_one_line(data, workdir, code_payload):
    pytest.importorskip("z3")
    _rl()
    files = _cli_files(workdir, code_payload)
    argv = data.draw(command_lines(files), label="argv")
    with _target("CLI"):
        status, err = _run_cli(argv)
        if status == EXIT_CRASH:
            PROBLEMS["crashes"] += 1
        assert status != EXIT_CRASH, err
        assert not (workdir / "cli-ran").exists() or "--trust-pickle" in argv
        if status == EXIT_USAGE:
            lines = err.splitlines()
            assert lines and lines[-1].startswith("qbsp") and "error:" in lines[-1], err
            assert err.startswith("usage:") or len(lines) == 1, err
        else:
            assert status in (0, 1, 3), (status, err)


# ------------------------------------------------------------------------------ reproducers


def _student(tmp_path, code_payload):
    return str(_cli_files(tmp_path, code_payload)["student"])


@pytest.mark.parametrize("option", ["--episodes=0", "--episodes=-1", "--max-steps=0",
                                    "--seed=-1"])
def test_evaluate_refuses_bad_counts_as_usage_errors(option, tmp_path, code_payload):
    status, err = _run_cli(["evaluate", _student(tmp_path, code_payload), "--episodes=1", option])
    assert status == EXIT_USAGE, err


def test_verify_huge_horizon_keeps_to_the_timeout(tmp_path, code_payload):
    import subprocess
    import sys
    import time

    script = ("import sys; from sklearn_qbsp.cli import main; "
              "sys.exit(main(['verify', sys.argv[1], sys.argv[2], '--timeout=1']))")
    student = _student(tmp_path, code_payload)
    # The interpreter's start and the imports take seconds on a loaded machine: time a
    # one-step proof first, so that the limit below is on the verification alone.
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", script, student, "--horizon=1"], capture_output=True,
                   check=False)
    overhead = time.perf_counter() - start
    try:
        done = subprocess.run([sys.executable, "-c", script, student, "--horizon=1000000000"],
                              capture_output=True, timeout=overhead + 10)
    except subprocess.TimeoutExpired:
        pytest.fail("qbsp verify ran past its 1 s timeout by more than 10 s")
    assert done.returncode in (1, 3), done.stderr


@pytest.mark.parametrize(("kind", "X", "y", "w"), [
    ("tree", np.zeros((1, 1)), np.zeros(1), np.zeros(1)),
    ("dueling", np.ones((3, 2)), np.array([[1e308, -1e308]] * 3), None)])
def test_refused_first_batch_leaves_no_trace(kind, X, y, w):
    model = _estimator(kind)
    before = pickle.dumps(model)
    with pytest.raises(ValueError):
        model.partial_fit(X, y, sample_weight=w)
    assert pickle.dumps(model) == before


@pytest.mark.parametrize("output", ["abc", [[1.0, 2.0], [3.0]], {"q": 1}])
def test_non_numeric_oracle_output_is_named(output):
    RolloutStream = _rl()[2]

    def oracle(states):
        return output

    with pytest.raises(ValueError, match=r"^oracle .*returned"):
        RolloutStream("CartPole-v1", oracle).batch(1)


@pytest.mark.parametrize("kind", ["forest", "dueling"])
def test_std_of_huge_targets_is_finite(kind):
    model = _estimator(kind).fit(np.zeros((1, 1)), [[1e300]])
    assert np.isfinite(model.predict(np.zeros((1, 1)), return_std=True)[1]).all()


def test_every_byte_flip_of_a_model_file_is_a_value_error(tmp_path):
    model, _ = _fitted("tree")
    path = tmp_path / "model.npz"
    persist.save(model, path)
    original = path.read_bytes()
    for position in range(0, min(len(original), 2000)):
        raw = bytearray(original)
        raw[position] ^= 8
        path.write_bytes(bytes(raw))
        with contextlib.suppress(ValueError):
            persist.load(path)


def test_forest_continues_after_a_refused_first_batch():
    forest = _estimator("forest")
    with pytest.raises(ValueError):
        forest.partial_fit(np.zeros((1, 1)), np.zeros(1), sample_weight=np.zeros(1))
    forest.partial_fit(np.zeros((2, 1)), np.zeros(2))


def test_fuzz_summary(capsys):
    """The counts of this run, printed past pytest's capture as one line."""
    tried = ", ".join(f"{name} {count}" for name, count in sorted(TRIED.items()))
    problems = ", ".join(f"{name} {count}" for name, count in PROBLEMS.items())
    line = f"fuzz summary: inputs tried: {tried}; {problems}"
    with capsys.disabled():
        print(f"\n{line}")
    assert not any(PROBLEMS.values()), line
