"""Speed suite: every model on the same data, each figure beside a peer from the same run.

Run from the repository root::

    python -m benchmarks.run --suite speed [--quick] [--seeds 0 1 2]

For every seed, one drifting stream (:func:`stream_batches`) is drawn; the batch models fit it
whole, the streaming models learn it in order (Q-BSP ``partial_fit`` in batches, River
``learn_one`` per sample), and every model predicts the same rows. Figures:

1. fit time and samples/s of the batch models (Q-BSP tree and forest, CART unrestricted and
   with the Q-BSP tree's leaves, random forest), after an untimed warm-up that compiles the
   numba kernels;
2. ``partial_fit`` / ``learn_one`` samples/s of the streaming models (Q-BSP tree, also with
   one thread, Q-BSP forest, River Hoeffding tree with model leaves, River AMF), River's
   conversion of numpy rows to dicts timed apart;
3. predict rows/s (River: ``predict_one`` per row on the held-out rows);
4. held-out MAE, RMSE and :math:`R^2` of every model, for context, with the best achievable
   figures of ``E[y | x]``;
5. peak RSS growth and pickle size of every model, each in a fresh interpreter: fitting the
   stream (batch models) or streaming it (streaming models), and a ten- to twenty-times longer
   stream for the Q-BSP tree and the Hoeffding tree to show whether memory stays bounded;
6. first-call latency in fresh interpreters: import, then the first fit and predict with an
   empty numba cache (the kernels compile) and with the cache the cold run wrote, against CART.

Ratios are taken per seed against a named peer measured in the same run, then summarised as
mean ± standard deviation over the seeds. Sections 5 and 6 run once (first seed).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .._common import (
    Context,
    accuracy,
    log,
    markdown_table,
    mean_std,
    measure_peak_rss,
    n_leaves_of,
    new_figure,
    run_json_worker,
    source_digest,
    summary,
)
from ..peers import AMF, HTR, M5P, weka_version

#: Features of the stream.
N_FEATURES = 4
#: The input mean drifts linearly from 0 to this value over the stream.
MU_END = 3.0
#: Standard deviation of the target noise on the stream (the held-out set is noiseless).
NOISE = 0.1
#: Fixed feature range mapped to [0, 1] for AMF: the drift range widened by 4 standard
#: deviations on each side (values outside are clipped; about 6e-5 of them).
AMF_LOW, AMF_HIGH = -4.0, MU_END + 4.0
#: Offsets added to the seed for the held-out rows, the predict rows, the warm-up stream and
#: the memory streams (the training stream uses the seed itself).
TEST_OFFSET, PREDICT_OFFSET, WARMUP_OFFSET, MEMORY_OFFSET = 1000, 2000, 3000, 4000
#: Rows and batches of the warm-up streams.
WARMUP_BATCH, WARMUP_BATCHES = 500, 3
#: Trees of the Q-BSP forest and of the random forest.
FOREST_ESTIMATORS, RF_ESTIMATORS = 4, 10
#: A River long memory run estimated to take longer than this is shortened.
RIVER_MAX_S = 300.0


@dataclass(frozen=True)
class Sizes:
    """Sizes of one run.

    Attributes
    ----------
    n_stream : int
        Rows of the training stream (fit on at once, or streamed in order).
    batch_size : int
        Rows per ``partial_fit`` call (River learns the same rows one at a time).
    n_test : int
        Noiseless held-out rows over the whole drift range; River's predict rows.
    n_predict : int
        Rows of the predict benchmark of the numpy models.
    n_memory_long : int
        Stream of the long memory runs (Q-BSP tree and Hoeffding tree).
    river_fallback : int
        Long stream of the Hoeffding tree when the full one would exceed :data:`RIVER_MAX_S`.
    first_call_repeats : int
        Warm-cache runs of the first-call benchmark.
    first_call_cold : bool
        Whether the first-call benchmark starts from an empty numba cache (a full compile, about
        half a minute); otherwise it uses the default cache, which the suite's warm-ups fill.
    memory_all_models : bool
        Memory runs for every model; otherwise only the Q-BSP tree and the Hoeffding tree.
    m5p : bool
        Whether Weka's M5P runs (its fit takes minutes on the full stream).
    """

    n_stream: int
    batch_size: int
    n_test: int
    n_predict: int
    n_memory_long: int
    river_fallback: int
    first_call_repeats: int
    first_call_cold: bool
    memory_all_models: bool
    m5p: bool


FULL = Sizes(n_stream=50_000, batch_size=5_000, n_test=10_000, n_predict=1_000_000,
             n_memory_long=1_000_000, river_fallback=200_000, first_call_repeats=3,
             first_call_cold=True, memory_all_models=True, m5p=True)
QUICK = Sizes(n_stream=10_000, batch_size=2_500, n_test=2_000, n_predict=100_000,
              n_memory_long=50_000, river_fallback=50_000, first_call_repeats=1,
              first_call_cold=False, memory_all_models=False, m5p=False)


# --------------------------------------------------------------------------------------- data

def target(X: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Noiseless target: ``sin(2 x0 + x1) + 0.5 [x2 > mu] + 0.3 x3``."""
    return np.sin(2.0 * X[:, 0] + X[:, 1]) + 0.5 * (X[:, 2] > mu) + 0.3 * X[:, 3]


def stream_batches(n_samples: int, batch_size: int,
                   seed: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Draw the drifting stream batch by batch (memory O(batch), not O(stream)).

    Sample ``t`` has inputs ``x ~ N(mu_t 1, I_4)`` with ``mu_t = MU_END t / (n_samples - 1)``
    and target ``target(x, mu_t) + NOISE eps``: the inputs drift and the step moves with them.
    """
    rng = np.random.default_rng(seed)
    for start in range(0, n_samples, batch_size):
        t = np.arange(start, min(start + batch_size, n_samples))
        mu = MU_END * t / max(n_samples - 1, 1)
        X = mu[:, None] + rng.standard_normal((len(t), N_FEATURES))
        yield X, target(X, mu) + NOISE * rng.standard_normal(len(t))


def make_test(n_samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Noiseless rows over the whole drift range, each with its own ``mu ~ U(0, MU_END)``."""
    rng = np.random.default_rng(seed)
    mu = rng.uniform(0.0, MU_END, n_samples)
    X = mu[:, None] + rng.standard_normal((n_samples, N_FEATURES))
    return X, target(X, mu)


def bayes_prediction(X: np.ndarray, n_grid: int = 601) -> np.ndarray:
    """``E[y | x]`` on the held-out distribution, the best any model of ``x`` alone can do.

    The step ``0.5 [x2 > mu]`` depends on the unseen ``mu``; its conditional mean is
    ``0.5 P(mu < x2 | x)`` under ``p(mu | x) ~ prod_j phi(x_j - mu)`` on the uniform prior.
    """
    grid = np.linspace(0.0, MU_END, n_grid)
    log_post = np.outer(X.sum(axis=1), grid) - 0.5 * X.shape[1] * grid**2
    post = np.exp(log_post - log_post.max(axis=1, keepdims=True))
    post /= post.sum(axis=1, keepdims=True)
    p_step = (post * (X[:, 2:3] > grid[None, :])).sum(axis=1)
    return np.sin(2.0 * X[:, 0] + X[:, 1]) + 0.5 * p_step + 0.3 * X[:, 3]


# ----------------------------------------------------------------------------------- models

@dataclass(frozen=True)
class Model:
    """One benchmarked model.

    Attributes
    ----------
    label : str
        Name in the tables.
    kind : str
        ``"qbsp"`` (``fit``, ``partial_fit``, ``predict``), ``"batch"`` (``fit``, ``predict``),
        ``"river"`` (the River peers of :mod:`benchmarks.peers`: ``learn_one`` through their
        ``partial_fit``, ``predict_one``) or ``"weka"`` (:class:`benchmarks.peers.M5P`: fit
        time inside the JVM, predictions piped to a JVM).
    """

    label: str
    kind: str


MODELS = {
    "qbsp": Model("QBSPRegressor", "qbsp"),
    "qbsp_1_thread": Model("QBSPRegressor n_threads=1", "qbsp"),
    "qbsp_forest": Model(f"QBSPForestRegressor ({FOREST_ESTIMATORS} trees)", "qbsp"),
    "cart": Model("CART (unrestricted)", "batch"),
    "cart_leaves": Model("CART (Q-BSP's leaves)", "batch"),
    "rf": Model(f"RandomForest ({RF_ESTIMATORS} trees, n_jobs=1)", "batch"),
    "htr": Model("River HoeffdingTree (model leaves)", "river"),
    "amf": Model("River AMF (10 trees)", "river"),
    "m5p": Model("Weka M5P (defaults)", "weka"),
}


def make_model(name: str, seed: int, n_leaves: int | None = None) -> Any:
    """A fresh model ``name`` (a key of :data:`MODELS`) seeded with ``seed``.

    The River and Weka models are the fidelity suite's peers (:mod:`benchmarks.peers`), each
    fitted as a single-output learner (a one-action Q).
    """
    if name in ("qbsp", "qbsp_1_thread", "qbsp_forest"):
        from sklearn_qbsp import QBSPForestRegressor, QBSPRegressor

        if name == "qbsp":
            return QBSPRegressor(random_state=seed)
        if name == "qbsp_1_thread":
            return QBSPRegressor(random_state=seed, n_threads=1)
        return QBSPForestRegressor(n_estimators=FOREST_ESTIMATORS, random_state=seed)
    if name in ("cart", "cart_leaves"):
        from sklearn.tree import DecisionTreeRegressor

        return DecisionTreeRegressor(max_leaf_nodes=n_leaves if name == "cart_leaves" else None,
                                     random_state=seed)
    if name == "rf":
        from sklearn.ensemble import RandomForestRegressor

        return RandomForestRegressor(n_estimators=RF_ESTIMATORS, n_jobs=1, random_state=seed)
    if name == "htr":
        return HTR()
    if name == "amf":
        return AMF(seed=seed, feature_range=(AMF_LOW, AMF_HIGH))
    if name == "m5p":
        # no model cache: the suite times the fit
        return M5P(cache=False)
    raise ValueError(f"unknown model {name!r}")


def warm_up(name: str) -> None:
    """Compile (or load) the kernels of Q-BSP model ``name``: fit, ``partial_fit``, predict."""
    batches = list(stream_batches(WARMUP_BATCH * WARMUP_BATCHES, WARMUP_BATCH, WARMUP_OFFSET))
    X = np.vstack([b[0] for b in batches])
    y = np.concatenate([b[1] for b in batches])
    make_model(name, 0).fit(X, y).predict(X)
    model = make_model(name, 0)
    for Xb, yb in batches:
        model.partial_fit(Xb, yb)
    model.predict(X)


def _timed(func: Callable[[], Any]) -> tuple[float, Any]:
    """Seconds of one call of ``func`` and what it returned."""
    start = time.perf_counter()
    result = func()
    return time.perf_counter() - start, result


def _error(exc: BaseException) -> dict[str, Any]:
    """An exception as JSON: its one-line summary and the traceback tail."""
    return {"error": f"{type(exc).__name__}: {exc}",
            "traceback": "".join(traceback.format_exception(exc)).splitlines()[-8:]}


# ----------------------------------------------------------------------------- one seed

def bench_seed(seed: int, sizes: Sizes) -> dict[str, Any]:
    """Every model on the stream of ``seed``: fit, stream, predict and accuracy figures.

    Returns
    -------
    result : dict
        Per model name, the measured figures (or ``error``); plus ``bayes`` accuracy and the
        number of AMF inputs clipped.
    """
    batches = list(stream_batches(sizes.n_stream, sizes.batch_size, seed))
    X_all = np.vstack([b[0] for b in batches])
    y_all = np.concatenate([b[1] for b in batches])
    X_test, y_test = make_test(sizes.n_test, seed + TEST_OFFSET)
    X_pred, _ = make_test(sizes.n_predict, seed + PREDICT_OFFSET)
    scaled = (X_all - AMF_LOW) / (AMF_HIGH - AMF_LOW)
    out: dict[str, Any] = {"seed": seed,
                           "bayes": accuracy(y_test, bayes_prediction(X_test)),
                           "amf_clipped_values": int(((scaled < 0) | (scaled > 1)).sum())}
    n = sizes.n_stream
    qbsp_leaves = None
    for name, spec in MODELS.items():
        log(f"speed seed {seed}: {name}")
        entry: dict[str, Any] = {}
        if spec.kind == "weka" and not sizes.m5p:
            out[name] = {"error": "skipped (--quick)"}
            continue
        try:
            if spec.kind in ("qbsp", "batch"):
                model = make_model(name, seed, qbsp_leaves)
                fit_s, _ = _timed(lambda model=model: model.fit(X_all, y_all))
                entry.update(fit_s=fit_s, fit_samples_per_s=n / fit_s,
                             n_leaves=n_leaves_of(model),
                             fit_accuracy=accuracy(y_test, model.predict(X_test)))
                if name == "qbsp":
                    qbsp_leaves = entry["n_leaves"]
                pred_s, _ = _timed(lambda model=model: model.predict(X_pred))
                entry.update(predict_s=pred_s, predict_rows_per_s=sizes.n_predict / pred_s)
            if spec.kind == "qbsp":
                model = make_model(name, seed)
                times = []
                for Xb, yb in batches:
                    t, _ = _timed(lambda model=model, Xb=Xb, yb=yb: model.partial_fit(Xb, yb))
                    times.append(t)
                entry.update(stream_batch_times_s=times, stream_s=sum(times),
                             stream_samples_per_s=n / sum(times),
                             stream_n_leaves=n_leaves_of(model),
                             stream_accuracy=accuracy(y_test, model.predict(X_test)))
            if spec.kind == "weka":
                entry.update(bench_m5p(make_model(name, seed), X_all, y_all, X_test, y_test))
            if spec.kind == "river":
                model = make_model(name, seed)
                for Xb, yb in batches:
                    model.partial_fit(Xb, yb[:, None])
                learn_s, convert_s = model.fit_seconds, model.convert_seconds
                rows = model.inputs(X_test)
                pred_s, pred = _timed(lambda model=model, rows=rows:
                                      model.predict_inputs(rows)[:, 0])
                entry.update(stream_s=learn_s, stream_samples_per_s=n / learn_s,
                             convert_s=convert_s,
                             stream_samples_per_s_with_conversion=n / (learn_s + convert_s),
                             predict_s=pred_s, predict_rows_per_s=len(rows) / pred_s,
                             stream_n_leaves=n_leaves_of(model),
                             stream_accuracy=accuracy(y_test, pred))
        except Exception as exc:  # reported in the results and the tables, not hidden
            entry = _error(exc)
            log(f"speed seed {seed}: {name} FAILED: {entry['error']}")
        out[name] = entry
    return out


def bench_m5p(model: M5P, X: np.ndarray, y: np.ndarray, X_test: np.ndarray,
              y_test: np.ndarray) -> dict[str, Any]:
    """Weka's M5P ``model`` (defaults, without its model cache) fitted and timed, then closed.

    ``fit_s`` is the model building inside the JVM (what the peer reports; JVM start-up and
    the ARFF file excluded), ``fit_wall_s`` the whole call. Predictions go through a JVM
    server over a pipe: one untimed call on a few rows starts it, then the held-out rows are
    timed, so ``predict_rows_per_s`` includes the text round trip.
    """
    try:
        wall, _ = _timed(lambda: model.fit(X, y[:, None]))
        model.predict(X_test[:10])
        pred_s, pred = _timed(lambda: model.predict(X_test)[:, 0])
        return {"fit_s": model.fit_seconds, "fit_wall_s": wall,
                "fit_samples_per_s": len(y) / model.fit_seconds, "n_leaves": model.n_leaves,
                "fit_accuracy": accuracy(y_test, pred), "predict_s": pred_s,
                "predict_rows_per_s": len(X_test) / pred_s, "weka": weka_version()}
    finally:
        model.close()


# ------------------------------------------------------------------------------------ memory

def memory_worker(name: str, mode: str, n_samples: int, batch_size: int,
                  seed: int) -> dict[str, Any]:
    """Fit or stream ``n_samples`` into a fresh model in this process and measure its memory.

    Meant for a fresh interpreter (:func:`bench_memory`). The imports and the warm-up of a
    Q-BSP model (on a tiny separate model) come before :func:`measure_peak_rss` takes its
    baseline. ``mode="stream"`` then draws the stream batch by batch and learns it
    (``partial_fit`` per batch; for River, dict conversion and ``learn_one`` per sample inside
    the peer's ``partial_fit``): the growth
    includes the model and one batch. ``mode="fit"`` draws the whole stream before the
    baseline and fits it at once: the growth is the fit's working memory and the model.
    """
    spec = MODELS[name]
    if spec.kind == "qbsp":
        warm_up(name)
    if spec.kind == "river":
        # The peer imports River with its first batch; imported here, before the baseline,
        # the import does not count as the model's memory.
        from river import forest, tree  # noqa: F401
    model = make_model(name, seed, 32 if name == "cart_leaves" else None)
    if mode == "fit":
        data = list(stream_batches(n_samples, batch_size, seed + MEMORY_OFFSET))
        X = np.vstack([b[0] for b in data])
        y = np.concatenate([b[1] for b in data])
        del data

    def learn() -> None:
        if mode == "fit":
            model.fit(X, y)
            return
        for Xb, yb in stream_batches(n_samples, batch_size, seed + MEMORY_OFFSET):
            model.partial_fit(Xb, yb[:, None] if spec.kind == "river" else yb)

    return {"model": name, "mode": mode, "n_samples": n_samples, **measure_peak_rss(learn),
            "pickle_bytes": len(pickle.dumps(model)), "source_sha256": source_digest()}


def _run_worker(name: str, mode: str, n_samples: int, batch_size: int, seed: int,
                timeout_s: float) -> dict[str, Any]:
    """Run :func:`memory_worker` in a fresh interpreter; failures come back as ``error``."""
    log(f"speed memory: {name} {mode} {n_samples:,}")
    args = ["--memory-worker", name, "--mode", mode, "--n", str(n_samples),
            "--batch-size", str(batch_size), "--seed", str(seed)]
    return {"model": name, "mode": mode, "n_samples": n_samples,
            **run_json_worker("benchmarks.suites.speed", args, timeout_s)}


def bench_memory(sizes: Sizes, seed: int, first: dict[str, Any]) -> dict[str, Any]:
    """Peak RSS growth and pickle size of every model, one fresh interpreter per run.

    Batch models fit the stream of ``sizes.n_stream`` rows, streaming models stream it; the
    Q-BSP tree and the Hoeffding tree also stream ``sizes.n_memory_long`` rows (the Hoeffding
    tree fewer when :data:`RIVER_MAX_S` would be exceeded, estimated from ``first``, the
    figures of the first seed).
    """
    n, batch = sizes.n_stream, sizes.batch_size
    runs: dict[str, Any] = {}
    for name, spec in MODELS.items():
        if name in ("qbsp_1_thread", "cart_leaves"):
            continue  # same model and data as qbsp / cart
        if spec.kind == "weka":
            continue  # the model lives in a JVM, not in the measured interpreter
        if not sizes.memory_all_models and name not in ("qbsp", "htr"):
            continue
        mode = "stream" if spec.kind in ("qbsp", "river") else "fit"
        runs[f"{name}:{mode}"] = _run_worker(name, mode, n, batch, seed, 1800.0)
        if spec.kind == "qbsp" and sizes.memory_all_models:
            runs[f"{name}:fit"] = _run_worker(name, "fit", n, batch, seed, 1800.0)
    htr_rate = first.get("htr", {}).get("stream_samples_per_s_with_conversion")
    estimate = sizes.n_memory_long / htr_rate if htr_rate else math.inf
    n_htr = sizes.n_memory_long if estimate <= RIVER_MAX_S else sizes.river_fallback
    long_runs = {"qbsp": sizes.n_memory_long, "htr": n_htr}
    for name, n_long in long_runs.items():
        runs[f"{name}:stream_long"] = _run_worker(name, "stream", n_long, batch, seed, 3600.0)
    ratios = {}
    for name in long_runs:
        short, long = runs.get(f"{name}:stream", {}), runs.get(f"{name}:stream_long", {})
        if "error" not in short and "error" not in long and short and long:
            ratios[name] = {
                "n_short": short["n_samples"], "n_long": long["n_samples"],
                "peak_growth": long["peak_growth_bytes"] / max(short["peak_growth_bytes"], 1),
                "pickle": long["pickle_bytes"] / max(short["pickle_bytes"], 1)}
    return {"runs": runs, "long_over_short": ratios, "htr_long_estimate_s": estimate}


# --------------------------------------------------------------------------------- first call

_FIRST_CALL_TEMPLATE = """\
import json
import time
t0 = time.perf_counter()
{import_line}
t1 = time.perf_counter()
import numpy as np
rng = np.random.default_rng(0)
X = rng.standard_normal((200, 2))
y = np.sin(2 * X[:, 0] + X[:, 1]) + 0.1 * rng.standard_normal(200)
t2 = time.perf_counter()
{estimator}.fit(X, y).predict(X)
t3 = time.perf_counter()
print(json.dumps({{"import_s": t1 - t0, "first_fit_predict_s": t3 - t2}}))
"""

_FIRST_CALL = {
    "qbsp": ("from sklearn_qbsp import QBSPRegressor",
             "QBSPRegressor(max_leaf_nodes=4, n_particles=2, random_state=0)"),
    "cart": ("from sklearn.tree import DecisionTreeRegressor",
             "DecisionTreeRegressor(random_state=0)"),
}


def bench_first_call(sizes: Sizes) -> dict[str, Any]:
    """Import and first fit+predict in fresh interpreters, Q-BSP against CART.

    The subprocesses share a numba cache directory that starts empty: the first Q-BSP run
    compiles the kernels (cold), the following ones load the cache it wrote (warm).
    Interpreter start-up is not included (each subprocess times its own sections).
    """
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="qbsp-numba-cache-") as cache_dir:
        env = dict(os.environ)
        if sizes.first_call_cold:
            env["NUMBA_CACHE_DIR"] = cache_dir
        for name, (import_line, estimator) in _FIRST_CALL.items():
            script = _FIRST_CALL_TEMPLATE.format(import_line=import_line, estimator=estimator)

            def once(script: str = script) -> dict[str, float]:
                proc = subprocess.run([sys.executable, "-c", script], capture_output=True,
                                      text=True, env=env, check=False)
                if proc.returncode != 0:
                    raise RuntimeError(f"first-call subprocess failed:\n{proc.stderr[-4000:]}")
                return json.loads(proc.stdout.strip().splitlines()[-1])

            log(f"speed first call: {name}")
            cold = once() if sizes.first_call_cold else None
            warm = [once() for _ in range(sizes.first_call_repeats)]
            result[name] = {
                "cold": cold, "warm": warm,
                "warm_median_import_s": statistics.median(w["import_s"] for w in warm),
                "warm_median_first_fit_predict_s": statistics.median(
                    w["first_fit_predict_s"] for w in warm)}
    return result


# ------------------------------------------------------------------------------------ tables

#: Ratios reported: (figure key, model, peer, what "above 1" means).
RATIOS = (
    ("fit_s", "qbsp", "rf", "fit time; above 1: Q-BSP slower"),
    ("fit_s", "qbsp_1_thread", "rf", "fit time; above 1: Q-BSP slower"),
    ("fit_s", "qbsp", "cart_leaves", "fit time; above 1: Q-BSP slower"),
    ("fit_s", "qbsp_forest", "rf", "fit time; above 1: Q-BSP slower"),
    ("fit_s", "qbsp", "m5p", "fit time; above 1: Q-BSP slower"),
    ("stream_samples_per_s", "qbsp", "htr", "partial_fit samples/s; above 1: Q-BSP faster"),
    ("stream_samples_per_s", "qbsp", "amf", "partial_fit samples/s; above 1: Q-BSP faster"),
    ("stream_samples_per_s", "qbsp_1_thread", "htr",
     "partial_fit samples/s; above 1: Q-BSP faster"),
    ("stream_samples_per_s", "qbsp_forest", "amf",
     "partial_fit samples/s; above 1: Q-BSP faster"),
    ("predict_rows_per_s", "qbsp", "cart_leaves", "predict rows/s; above 1: Q-BSP faster"),
    ("predict_rows_per_s", "qbsp_forest", "rf", "predict rows/s; above 1: Q-BSP faster"),
    ("fit_r2", "qbsp", "cart_leaves", "held-out R^2 after fit; above 1: Q-BSP better"),
    ("fit_r2", "qbsp", "rf", "held-out R^2 after fit; above 1: Q-BSP better"),
    ("stream_r2", "qbsp", "htr", "held-out R^2 after the stream; above 1: Q-BSP better"),
    ("stream_r2", "qbsp_forest", "amf", "held-out R^2 after the stream; above 1: Q-BSP better"),
)


def _figure(entry: dict[str, Any], key: str) -> float | None:
    """A per-seed figure of one model (``fit_r2``/``stream_r2`` from the accuracy dicts)."""
    if "error" in entry:
        return None
    if key in ("fit_r2", "stream_r2"):
        acc = entry.get(key.replace("_r2", "_accuracy"))
        return None if acc is None else acc["r2"]
    return entry.get(key)


def per_model_summary(seeds: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Mean, std, min, max over the seeds of every figure of every model."""
    keys = ("fit_s", "fit_samples_per_s", "stream_samples_per_s",
            "stream_samples_per_s_with_conversion", "predict_rows_per_s", "fit_r2",
            "stream_r2", "n_leaves", "stream_n_leaves")
    return {name: {key: summary([_figure(s[name], key) for s in seeds]) for key in keys}
            for name in MODELS}


def ratios(seeds: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per-seed ratios model / peer of :data:`RATIOS`, and their summary."""
    out = []
    for key, model, peer, meaning in RATIOS:
        values = []
        for s in seeds:
            mine, theirs = _figure(s[model], key), _figure(s[peer], key)
            values.append(mine / theirs if mine is not None and theirs else None)
        out.append({"figure": key, "model": model, "peer": peer, "meaning": meaning,
                    "per_seed": values, **summary(values)})
    return out


def _rate(values: list[Any]) -> str:
    """Samples/s or rows/s over the seeds: ``12,345 ± 678``."""
    return mean_std(values, ",.0f")


def tables(data: dict[str, Any]) -> dict[str, str]:
    """The Markdown tables of the suite."""
    seeds = data["per_seed"]
    sizes = data["sizes"]
    n_seeds = len(seeds)

    def figs(name: str, key: str) -> list[Any]:
        return [_figure(s[name], key) for s in seeds]

    rows = []
    for name, spec in MODELS.items():
        failed = [s[name]["error"] for s in seeds if "error" in s[name]]
        note = ""
        if failed:
            note = (" (skipped in --quick)" if failed[0].startswith("skipped")
                    else f" (failed: {failed[0]})")
        rows.append([
            spec.label,
            mean_std(figs(name, "fit_s"), ".3f") if spec.kind != "river" else "",
            _rate(figs(name, "stream_samples_per_s"))
            if spec.kind not in ("batch", "weka") else "",
            _rate(figs(name, "predict_rows_per_s")),
            mean_std(figs(name, "fit_r2"), ".4f") if spec.kind != "river" else "",
            mean_std(figs(name, "stream_r2"), ".4f")
            if spec.kind not in ("batch", "weka") else "",
            mean_std(figs(name, "n_leaves" if spec.kind != "river" else "stream_n_leaves"),
                     ",.0f") + note,
        ])
    throughput = markdown_table(
        ["Model", f"Fit {sizes['n_stream']:,}x{N_FEATURES} (s)",
         "partial_fit / learn_one (samples/s)", "Predict (rows/s)", "R^2 after fit",
         "R^2 after stream", "Leaves"], rows)
    bayes = summary([s["bayes"]["r2"] for s in seeds])["mean"]
    throughput += (f"\nMean ± standard deviation over {n_seeds} seed(s). Predict: "
                   f"{sizes['n_predict']:,} rows for the numpy models, `predict_one` on the "
                   f"{sizes['n_test']:,} held-out rows for River, and those rows piped to a "
                   "JVM for M5P (whose fit time is the model building inside the JVM, JVM "
                   "start-up excluded). River's learn_one figures "
                   "exclude the conversion of numpy rows to dicts (timed apart in the JSON). "
                   f"R^2 on {sizes['n_test']:,} noiseless held-out rows over the whole drift; "
                   f"the best achievable (E[y | x]) is {bayes:.4f}.\n")

    ratio_rows = [[MODELS[r["model"]].label, MODELS[r["peer"]].label, r["meaning"],
                   mean_std(r["per_seed"], ".2f")] for r in data["ratios"]]
    ratio_table = markdown_table(["Model", "Peer (same run)", "Figure", "Model / peer"],
                                 ratio_rows)

    mem = data["memory"]
    mem_rows = []
    for key, run in mem["runs"].items():
        name, mode = key.split(":")
        what = {"fit": "fit", "stream": "stream", "stream_long": "stream (long)"}[mode]
        if "error" in run:
            mem_rows.append([MODELS[name].label, what, run["n_samples"], "failed", "",
                             run["error"]])
        else:
            mem_rows.append([MODELS[name].label, what, run["n_samples"],
                             f"{run['peak_growth_bytes'] / 2**20:.1f}", run["pickle_bytes"],
                             ""])
    for name, r in mem["long_over_short"].items():
        mem_rows.append([MODELS[name].label, f"long / short ({r['n_long']:,} / "
                         f"{r['n_short']:,})", None, f"{r['peak_growth']:.2f}",
                         f"{r['pickle']:.2f}", "ratio"])
    mem_table = markdown_table(["Model", "Run", "Samples", "Peak RSS growth (MiB)",
                                "Pickle (bytes)", "Note"], mem_rows)

    fc = data["first_call"]
    fc_rows = []
    if "error" in fc:
        fc_rows.append(["failed", fc["error"], "", ""])
    else:
        q, c = fc["qbsp"], fc["cart"]
        k = sizes["first_call_repeats"]
        for label, mine, theirs in (
                (f"Import, median of {k} warm runs (s)", q["warm_median_import_s"],
                 c["warm_median_import_s"]),
                ("First fit+predict, cold numba cache (s)",
                 q["cold"] and q["cold"]["first_fit_predict_s"],
                 c["cold"] and c["cold"]["first_fit_predict_s"]),
                (f"First fit+predict, warm cache, median of {k} (s)",
                 q["warm_median_first_fit_predict_s"], c["warm_median_first_fit_predict_s"])):
            if mine is None:
                fc_rows.append([label, "skipped (--quick)", "", ""])
            else:
                fc_rows.append([label, f"{mine:.3f}", f"{theirs:.3f}",
                                f"{mine / theirs:.1f}"])
    fc_table = markdown_table(["Figure (fresh interpreter)", "QBSPRegressor", "CART",
                               "qbsp / CART"], fc_rows)
    return {"Throughput and accuracy, every model on the same stream": throughput,
            "Ratios against a peer measured in the same run": ratio_table,
            "Peak memory (fresh interpreter per run, first seed)": mem_table,
            "First-call latency": fc_table}


def throughput_figure(data: dict[str, Any]):
    """Bar chart (log scale) of fit, stream and predict throughput of every model."""
    fig, ax = new_figure(figsize=(9, 4.5))
    summ = data["summary"]
    names = list(MODELS)
    width = 0.27
    for i, (key, label) in enumerate((("fit_samples_per_s", "fit (samples/s)"),
                                      ("stream_samples_per_s", "partial_fit / learn_one "
                                                               "(samples/s)"),
                                      ("predict_rows_per_s", "predict (rows/s)"))):
        means = [summ[n][key]["mean"] or 0.0 for n in names]
        stds = [summ[n][key]["std"] or 0.0 for n in names]
        ax.bar(np.arange(len(names)) + (i - 1) * width, means, width, yerr=stds, label=label)
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(names)))
    ax.set_xticklabels([MODELS[n].label for n in names], rotation=25, ha="right", fontsize=8)
    ax.set_ylabel("per second (log scale)")
    ax.set_title(f"Throughput on the same {data['sizes']['n_stream']:,}-sample stream "
                 f"(mean ± std over {len(data['per_seed'])} seed(s))")
    ax.legend(fontsize=8)
    return fig


# -------------------------------------------------------------------------------------- run

def run(ctx: Context) -> None:
    """Run the speed suite and save ``speed.json``, ``speed.md`` and ``speed_throughput.png``."""
    sizes = QUICK if ctx.quick else FULL
    from river import __version__ as river_version

    ctx.extra_stamp["river"] = river_version
    try:
        first_call = bench_first_call(sizes)
    except Exception as exc:  # reported, the rest still runs
        first_call = _error(exc)
    for name in ("qbsp", "qbsp_1_thread", "qbsp_forest"):
        log(f"speed: warm-up {name}")
        warm_up(name)
    per_seed = [bench_seed(seed, sizes) for seed in ctx.seeds]
    memory = bench_memory(sizes, ctx.seeds[0], per_seed[0])
    data = {"sizes": asdict(sizes), "models": {k: asdict(v) for k, v in MODELS.items()},
            "stream": {"mu_end": MU_END, "noise": NOISE, "amf_range": [AMF_LOW, AMF_HIGH],
                       "n_features": N_FEATURES},
            "per_seed": per_seed, "summary": per_model_summary(per_seed),
            "ratios": ratios(per_seed), "memory": memory, "first_call": first_call}
    ctx.save("speed", data, tables(data), {"throughput": throughput_figure(data)})


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.suites.speed --memory-worker ...``: one memory run, JSON out."""
    parser = argparse.ArgumentParser(description="speed suite memory worker (internal)")
    parser.add_argument("--memory-worker", choices=list(MODELS), required=True)
    parser.add_argument("--mode", choices=("fit", "stream"), required=True)
    parser.add_argument("--n", type=int, required=True)
    parser.add_argument("--batch-size", type=int, required=True)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(json.dumps(memory_worker(args.memory_worker, args.mode, args.n, args.batch_size,
                                   args.seed)))


if __name__ == "__main__":
    main()
