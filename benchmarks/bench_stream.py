"""Streaming benchmark of :meth:`sklearn_qbsp.QBSPRegressor.partial_fit` against River.

Run from the repository root::

    python -m benchmarks.bench_stream [--quick] [--out benchmarks/results/stream.json]

Every figure is measured in one run, on one drifting stream, next to a peer from River
(single-sample online learners):

1. streaming throughput (samples per second) of ``QBSPRegressor.partial_fit`` in batches,
   against :class:`river.tree.HoeffdingTreeRegressor` with model leaves and
   :class:`river.forest.AMFRegressor`, timing River's ``learn_one`` calls apart from the
   conversion of each numpy batch to dicts;
2. accuracy (MAE, RMSE, :math:`R^2`) of each streamed model on a held-out set drawn over the
   whole drift range, with ``QBSPRegressor.fit`` on the whole stream at once as a reference;
3. peak resident memory growth and pickle size after a short and a long stream, each
   streamed in a fresh interpreter, against the Hoeffding tree;
4. the throughput of ``QBSPForestRegressor.partial_fit`` when the package has it.

The figures go to a JSON file with a stamp of the software and hardware (the one of
:mod:`benchmarks.bench_core`), and to a Markdown table next to it (same path, ``.md``), which
is also printed.
"""

from __future__ import annotations

import argparse
import gc
import inspect
import json
import math
import pickle
import platform
import resource
import subprocess
import sys
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import psutil
from river import forest, tree
from sklearn.metrics import mean_absolute_error, mean_squared_error, r2_score

import sklearn_qbsp
from sklearn_qbsp import QBSPRegressor

from .bench_core import N_FEATURES, source_digest, stamp

#: Seed of the training stream (sections 1, 2 and 4).
STREAM_SEED = 0
#: Seed of the held-out set.
TEST_SEED = 1
#: Seed of the tiny warm-up stream that compiles the kernels before anything is timed.
WARMUP_SEED = 2
#: Seed of the streams of the memory subprocesses.
MEMORY_SEED = 3
#: ``random_state`` / ``seed`` of every estimator.
MODEL_SEED = 0
#: The input mean drifts linearly from 0 to this value over the stream.
MU_END = 3.0
#: Standard deviation of the target noise on the stream (the held-out set is noiseless).
NOISE = 0.1
#: Fixed feature range mapped to [0, 1] for AMF: the drift range widened by 4 standard
#: deviations on each side (a value outside is clipped; about 6e-5 of the values).
AMF_LOW, AMF_HIGH = -4.0, MU_END + 4.0
#: Feature names of the River dicts.
FEATURE_NAMES = tuple(f"x{j}" for j in range(N_FEATURES))
#: A River memory run estimated to take longer than this (from the section 1 throughput)
#: uses :attr:`Sizes.river_fallback` samples instead of the long stream.
RIVER_MAX_S = 300.0
#: Rows and batches of the warm-up streams (several batches, so that the code paths of later
#: batches compile as well as the first).
WARMUP_BATCH, WARMUP_BATCHES = 500, 3
#: Trees of ``QBSPForestRegressor``.
FOREST_ESTIMATORS = 4

PEERS = {
    "htr": "River HTR (model leaves)",
    "amf": "River AMF (10 trees)",
}


@dataclass(frozen=True)
class Sizes:
    """Stream lengths of one run.

    Attributes
    ----------
    n_stream : int
        Samples of the stream of the throughput and accuracy sections.
    batch_size : int
        Rows per ``partial_fit`` call (River learns the same rows one at a time).
    n_test : int
        Noiseless held-out rows drawn over the whole drift range.
    n_memory_short, n_memory_long : int
        Stream lengths of the two memory subprocesses.
    river_fallback : int
        Long-stream length for River when the full one would exceed :data:`RIVER_MAX_S`.
    """

    n_stream: int
    batch_size: int
    n_test: int
    n_memory_short: int
    n_memory_long: int
    river_fallback: int


FULL = Sizes(n_stream=100_000, batch_size=5_000, n_test=10_000, n_memory_short=20_000,
             n_memory_long=1_000_000, river_fallback=200_000)
QUICK = Sizes(n_stream=20_000, batch_size=5_000, n_test=2_000, n_memory_short=20_000,
              n_memory_long=100_000, river_fallback=100_000)


# --------------------------------------------------------------------------------------- data

def target(X: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Noiseless target of the stream.

    Parameters
    ----------
    X : ndarray of shape (n_samples, 4)
        Inputs.
    mu : ndarray of shape (n_samples,)
        Input mean at the time each row was drawn.

    Returns
    -------
    y : ndarray of shape (n_samples,)
        ``sin(2 x0 + x1) + 0.5 [x2 > mu] + 0.3 x3``.
    """
    return np.sin(2.0 * X[:, 0] + X[:, 1]) + 0.5 * (X[:, 2] > mu) + 0.3 * X[:, 3]


def stream_batches(n_samples: int, batch_size: int,
                   seed: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Draw the drifting stream batch by batch (memory O(batch), not O(stream)).

    Sample ``t`` (0-based) has inputs ``x ~ N(mu_t 1, I_4)`` with
    ``mu_t = MU_END * t / (n_samples - 1)`` and target ``target(x, mu_t) + NOISE * eps``.

    Parameters
    ----------
    n_samples : int
        Length of the stream; sets the drift speed.
    batch_size : int
        Rows per batch (the last one may be shorter).
    seed : int
        Seed of the stream's generator.

    Yields
    ------
    X : ndarray of shape (batch, 4)
        Inputs of the next batch.
    y : ndarray of shape (batch,)
        Targets of the next batch.
    """
    rng = np.random.default_rng(seed)
    for start in range(0, n_samples, batch_size):
        t = np.arange(start, min(start + batch_size, n_samples))
        mu = MU_END * t / max(n_samples - 1, 1)
        X = mu[:, None] + rng.standard_normal((len(t), N_FEATURES))
        yield X, target(X, mu) + NOISE * rng.standard_normal(len(t))


def make_test(n_samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Noiseless held-out rows over the whole drift range.

    Each row gets its own ``mu ~ U(0, MU_END)``, so the rows follow the mixture of the
    stream's input distributions.

    Parameters
    ----------
    n_samples : int
        Rows to draw.
    seed : int
        Seed of the generator.

    Returns
    -------
    X : ndarray of shape (n_samples, 4)
        Inputs.
    y : ndarray of shape (n_samples,)
        ``target(X, mu)`` without noise.
    """
    rng = np.random.default_rng(seed)
    mu = rng.uniform(0.0, MU_END, n_samples)
    X = mu[:, None] + rng.standard_normal((n_samples, N_FEATURES))
    return X, target(X, mu)


def bayes_prediction(X: np.ndarray, n_grid: int = 601) -> np.ndarray:
    """``E[y | x]`` on the held-out distribution, the best any model of ``x`` alone can do.

    The step ``0.5 [x2 > mu]`` depends on the unseen ``mu``; its conditional mean is
    ``0.5 P(mu < x2 | x)`` under the posterior ``p(mu | x) ~ prod_j phi(x_j - mu)`` on the
    uniform prior over ``[0, MU_END]``, computed on a grid.

    Parameters
    ----------
    X : ndarray of shape (n_samples, 4)
        Held-out inputs.
    n_grid : int, default=601
        Grid points of ``mu``.

    Returns
    -------
    y : ndarray of shape (n_samples,)
        The conditional mean of the noiseless target.
    """
    grid = np.linspace(0.0, MU_END, n_grid)
    # -0.5 sum_j (x_j - mu)^2 up to a term free of mu
    log_post = np.outer(X.sum(axis=1), grid) - 0.5 * X.shape[1] * grid**2
    post = np.exp(log_post - log_post.max(axis=1, keepdims=True))
    post /= post.sum(axis=1, keepdims=True)
    p_step = (post * (X[:, 2:3] > grid[None, :])).sum(axis=1)
    return np.sin(2.0 * X[:, 0] + X[:, 1]) + 0.5 * p_step + 0.3 * X[:, 3]


def scale_for_amf(X: np.ndarray) -> np.ndarray:
    """Map the fixed range ``[AMF_LOW, AMF_HIGH]`` to ``[0, 1]``, clipping outside values."""
    return np.clip((X - AMF_LOW) / (AMF_HIGH - AMF_LOW), 0.0, 1.0)


def to_dicts(X: np.ndarray) -> list[dict[str, float]]:
    """Rows of ``X`` as River feature dicts ``{"x0": ..., "x3": ...}``."""
    return [dict(zip(FEATURE_NAMES, row, strict=True)) for row in X.tolist()]


# ------------------------------------------------------------------------------- estimators

def make_river(name: str) -> Any:
    """A fresh River peer: ``"htr"`` or ``"amf"``."""
    if name == "htr":
        return tree.HoeffdingTreeRegressor(leaf_prediction="model")
    if name == "amf":
        return forest.AMFRegressor(seed=MODEL_SEED)
    raise ValueError(f"unknown River peer {name!r}")


def river_inputs(name: str, X: np.ndarray) -> list[dict[str, float]]:
    """What River peer ``name`` learns from: dicts of the raw rows, scaled first for AMF."""
    return to_dicts(scale_for_amf(X) if name == "amf" else X)


def forest_class() -> type | None:
    """``sklearn_qbsp.QBSPForestRegressor`` if the installed package has it, else None."""
    return getattr(sklearn_qbsp, "QBSPForestRegressor", None)


def make_qbsp(name: str) -> Any:
    """A fresh Q-BSP model: ``"qbsp"``, ``"qbsp_1_thread"`` or ``"forest"``."""
    if name == "qbsp":
        return QBSPRegressor(random_state=MODEL_SEED)
    if name == "qbsp_1_thread":
        return QBSPRegressor(random_state=MODEL_SEED, n_threads=1)
    if name == "forest":
        cls = forest_class()
        if cls is None:
            raise RuntimeError("sklearn_qbsp has no QBSPForestRegressor")
        return cls(n_estimators=FOREST_ESTIMATORS, random_state=MODEL_SEED)
    raise ValueError(f"unknown Q-BSP model {name!r}")


def warm_up(name: str) -> None:
    """Compile (or load from the cache) the kernels of ``name`` on a tiny separate model.

    Parameters
    ----------
    name : str
        A name :func:`make_qbsp` accepts; River peers need no warm-up.
    """
    model = make_qbsp(name)
    X_last = None
    for X, y in stream_batches(WARMUP_BATCH * WARMUP_BATCHES, WARMUP_BATCH, WARMUP_SEED):
        model.partial_fit(X, y)
        X_last = X
    model.predict(X_last)


def _error(exc: BaseException) -> dict[str, str]:
    """An exception as JSON: its one-line summary and the full traceback."""
    return {"error": f"{type(exc).__name__}: {exc}",
            "traceback": "".join(traceback.format_exception(exc))}


def _params(model: Any) -> dict[str, Any]:
    """The model's JSON-representable parameters (``get_params`` when it has one)."""
    if not hasattr(model, "get_params"):
        return {}
    return {k: v for k, v in model.get_params(deep=False).items()
            if v is None or isinstance(v, bool | int | float | str)}


# ------------------------------------------------------------------- throughput and accuracy

def stream_qbsp(model: Any, batches: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, Any]:
    """Feed ``batches`` to ``model.partial_fit``, timing each call.

    Parameters
    ----------
    model : estimator with ``partial_fit``
        A fresh Q-BSP model.
    batches : list of (X, y)
        The stream, already drawn.

    Returns
    -------
    result : dict
        Seconds of each call, their sum and the samples per second over the sum.
    """
    times = []
    for X, y in batches:
        start = time.perf_counter()
        model.partial_fit(X, y)
        times.append(time.perf_counter() - start)
    n = sum(len(y) for _, y in batches)
    total = sum(times)
    return {"batch_times_s": times, "total_s": total, "samples_per_s": n / total}


def stream_river(model: Any, name: str,
                 batches: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, Any]:
    """Feed ``batches`` to a River model one sample at a time.

    Each batch is first converted to dicts (and scaled, for AMF), timed apart; then only the
    ``learn_one`` calls are timed.

    Parameters
    ----------
    model : River regressor
        A fresh peer.
    name : str
        ``"htr"`` or ``"amf"`` (selects the input conversion).
    batches : list of (X, y)
        The stream, already drawn.

    Returns
    -------
    result : dict
        Per batch, the conversion and ``learn_one`` seconds; their sums; samples per second of
        ``learn_one`` alone and with the conversion.
    """
    convert_times, learn_times = [], []
    for X, y in batches:
        start = time.perf_counter()
        rows, targets = river_inputs(name, X), y.tolist()
        mid = time.perf_counter()
        for row, value in zip(rows, targets, strict=True):
            model.learn_one(row, value)
        end = time.perf_counter()
        convert_times.append(mid - start)
        learn_times.append(end - mid)
    n = sum(len(y) for _, y in batches)
    convert, learn = sum(convert_times), sum(learn_times)
    return {"batch_convert_times_s": convert_times, "batch_learn_times_s": learn_times,
            "convert_s": convert, "learn_s": learn, "samples_per_s": n / learn,
            "samples_per_s_with_conversion": n / (learn + convert),
            "convert_samples_per_s": n / convert}


def accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    """MAE, RMSE and :math:`R^2` of ``y_pred``."""
    return {"mae": float(mean_absolute_error(y_true, y_pred)),
            "rmse": float(math.sqrt(mean_squared_error(y_true, y_pred))),
            "r2": float(r2_score(y_true, y_pred))}


def river_predict(model: Any, name: str, X: np.ndarray) -> np.ndarray:
    """``predict_one`` of a River model on every row of ``X``."""
    return np.array([model.predict_one(row) for row in river_inputs(name, X)])


def bench_stream(sizes: Sizes) -> dict[str, Any]:
    """Throughput and held-out accuracy of every learner on one drifting stream.

    Parameters
    ----------
    sizes : Sizes
        Stream, batch and test sizes.

    Returns
    -------
    result : dict
        Per learner: the throughput figures of :func:`stream_qbsp` or :func:`stream_river`,
        held-out accuracy, and size facts; ``fit_reference`` for ``QBSPRegressor.fit`` on the
        whole stream; ratios of Q-BSP's samples per second to each peer's. A Q-BSP learner
        that raised has ``error`` and ``traceback`` instead.
    """
    batches = list(stream_batches(sizes.n_stream, sizes.batch_size, STREAM_SEED))
    X_test, y_test = make_test(sizes.n_test, TEST_SEED)
    X_all = np.vstack([X for X, _ in batches])
    y_all = np.concatenate([y for _, y in batches])
    scaled = (X_all - AMF_LOW) / (AMF_HIGH - AMF_LOW)
    result: dict[str, Any] = {
        "n_samples": sizes.n_stream, "batch_size": sizes.batch_size, "n_test": sizes.n_test,
        "amf_clipped_values": int(((scaled < 0) | (scaled > 1)).sum()),
        "amf_clipped_test_values": int(((X_test < AMF_LOW) | (X_test > AMF_HIGH)).sum()),
        "bayes_accuracy": accuracy(y_test, bayes_prediction(X_test)),
    }

    qbsp_names = ["qbsp", "qbsp_1_thread"]
    if forest_class() is not None:
        qbsp_names.append("forest")
    else:
        result["forest"] = {"skipped": "sklearn_qbsp has no QBSPForestRegressor at run time"}
    for name in qbsp_names:
        try:
            warm_up(name)
            warm_up_error = None
        except Exception as exc:  # the timed stream is still tried: the kernels are shared
            warm_up_error = _error(exc)
        try:
            model = make_qbsp(name)
            entry = stream_qbsp(model, batches)
            entry["accuracy"] = accuracy(y_test, model.predict(X_test))
            entry["params"] = _params(model)
            if hasattr(model, "get_n_leaves"):
                entry["n_leaves"] = int(model.get_n_leaves())
            entry["pickle_bytes"] = len(pickle.dumps(model))
        except Exception as exc:  # reported in the results, not hidden
            entry = _error(exc)
        if warm_up_error is not None:
            entry["warm_up_error"] = warm_up_error
        result[name] = entry

    for name in PEERS:
        model = make_river(name)
        entry = stream_river(model, name, batches)
        entry["accuracy"] = accuracy(y_test, river_predict(model, name, X_test))
        entry["pickle_bytes"] = len(pickle.dumps(model))
        if name == "htr":
            entry["n_leaves"] = int(model.n_leaves)
        result[name] = entry

    try:
        start = time.perf_counter()
        ref = QBSPRegressor(random_state=MODEL_SEED).fit(X_all, y_all)
        fit_s = time.perf_counter() - start
        result["fit_reference"] = {"fit_s": fit_s, "samples_per_s": sizes.n_stream / fit_s,
                                   "accuracy": accuracy(y_test, ref.predict(X_test)),
                                   "n_leaves": int(ref.get_n_leaves())}
    except Exception as exc:  # reported in the results, not hidden
        result["fit_reference"] = _error(exc)

    for mine in qbsp_names:
        if "error" in result[mine]:
            continue
        for peer in PEERS:
            result[f"ratio_{mine}_{peer}"] = (result[mine]["samples_per_s"]
                                              / result[peer]["samples_per_s"])
    return result


# ------------------------------------------------------------------------------------ memory

def _status_kib(field: str) -> int | None:
    """A ``kB`` field of ``/proc/self/status`` (``VmRSS``, ``VmHWM``), None off Linux."""
    status = Path("/proc/self/status")
    if not status.is_file():
        return None
    for line in status.read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (``VmHWM``) to the current RSS; False if impossible."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return _status_kib("VmHWM") is not None


def _maxrss_bytes() -> int:
    """``getrusage`` peak RSS of this process in bytes (KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if platform.system() == "Darwin" else peak * 1024


def memory_worker(model_name: str, n_samples: int, batch_size: int) -> dict[str, Any]:
    """Stream ``n_samples`` into a fresh model in this process and measure its memory.

    Meant to run in a fresh interpreter (see :func:`bench_memory`). After the imports and a
    warm-up on a tiny separate model, the baseline RSS is read and the kernel's peak-RSS mark
    is reset to it (``/proc/self/clear_refs``); the stream is then drawn batch by batch and
    learnt, and the peak growth is the peak mark minus the baseline. Where the mark cannot be
    reset, the ``getrusage`` peak is used instead, which can only under-state the growth.

    Parameters
    ----------
    model_name : str
        ``"qbsp"`` (``partial_fit`` per batch) or ``"htr"`` (dict conversion and
        ``learn_one`` per sample).
    n_samples : int
        Stream length.
    batch_size : int
        Rows drawn (and, for Q-BSP, learnt) at a time.

    Returns
    -------
    result : dict
        Baseline, peak and final RSS in bytes, peak growth, pickle size, seconds to stream,
        and how the peak was measured.
    """
    process = psutil.Process()
    if model_name == "qbsp":
        warm_up("qbsp")
        model = make_qbsp("qbsp")
    else:
        model = make_river(model_name)
    gc.collect()
    baseline = process.memory_info().rss
    reset = _reset_peak_rss()
    maxrss_before = _maxrss_bytes()
    start = time.perf_counter()
    for X, y in stream_batches(n_samples, batch_size, MEMORY_SEED):
        if model_name == "qbsp":
            model.partial_fit(X, y)
        else:
            for row, value in zip(river_inputs(model_name, X), y.tolist(), strict=True):
                model.learn_one(row, value)
    stream_s = time.perf_counter() - start
    hwm = _status_kib("VmHWM") if reset else None
    peak = hwm * 1024 if hwm is not None else _maxrss_bytes()
    end_rss = process.memory_info().rss
    return {"model": model_name, "n_samples": n_samples, "batch_size": batch_size,
            "stream_s": stream_s, "baseline_rss_bytes": baseline, "peak_rss_bytes": peak,
            "end_rss_bytes": end_rss, "peak_growth_bytes": max(peak - baseline, 0),
            "end_growth_bytes": end_rss - baseline,
            "peak_method": "VmHWM after clear_refs reset" if reset else
            "getrusage ru_maxrss (lower bound on growth)",
            "maxrss_before_stream_bytes": maxrss_before,
            "pickle_bytes": len(pickle.dumps(model)), "params": _params(model),
            "source_sha256": source_digest()}


def _run_worker(model_name: str, n_samples: int, batch_size: int,
                timeout_s: float) -> dict[str, Any]:
    """Run :func:`memory_worker` in a fresh interpreter and parse the JSON it prints last.

    Parameters
    ----------
    model_name : str
        ``"qbsp"`` or ``"htr"``.
    n_samples, batch_size : int
        Passed to the worker.
    timeout_s : float
        The subprocess is killed after this many seconds.

    Returns
    -------
    result : dict
        What the worker returned, plus the subprocess wall time; on failure or timeout,
        ``error`` with the standard error (or the timeout) and the command.
    """
    cmd = [sys.executable, "-m", "benchmarks.bench_stream", "--memory-worker", model_name,
           "--n", str(n_samples), "--batch-size", str(batch_size)]
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False,
                              timeout=timeout_s, cwd=Path(__file__).resolve().parent.parent)
    except subprocess.TimeoutExpired:
        return {"model": model_name, "n_samples": n_samples, "command": " ".join(cmd),
                "error": f"timed out after {timeout_s:.0f} s"}
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        return {"model": model_name, "n_samples": n_samples, "command": " ".join(cmd),
                "wall_s": wall, "error": f"exit code {proc.returncode}",
                "traceback": proc.stderr[-20_000:]}
    return {**json.loads(proc.stdout.strip().splitlines()[-1]), "wall_s": wall}


def bench_memory(sizes: Sizes, stream: dict[str, Any]) -> dict[str, Any]:
    """Peak RSS growth and pickle size after a short and a long stream, Q-BSP against HTR.

    Each run is a fresh interpreter (:func:`memory_worker`), one after the other. The River
    long run is shortened to ``sizes.river_fallback`` samples when the section 1 throughput
    (with the dict conversion) says the full one would take more than :data:`RIVER_MAX_S`.

    Parameters
    ----------
    sizes : Sizes
        Stream lengths and the batch size.
    stream : dict
        What :func:`bench_stream` returned (for the time estimates).

    Returns
    -------
    result : dict
        ``qbsp`` and ``htr``, each with ``short`` and ``long`` worker results and the ratios
        long / short of peak growth and pickle size; ``htr_long_reason`` says why River's
        long stream has the length it has.
    """
    htr_rate = stream["htr"]["samples_per_s_with_conversion"]
    htr_estimate = sizes.n_memory_long / htr_rate
    n_htr_long = sizes.n_memory_long if htr_estimate <= RIVER_MAX_S else sizes.river_fallback
    qbsp_rate = stream["qbsp"].get("samples_per_s")
    qbsp_timeout = 3600.0 if qbsp_rate is None else max(900.0, 5 * sizes.n_memory_long
                                                         / qbsp_rate)
    result: dict[str, Any] = {
        "htr_long_estimate_s": htr_estimate,
        "htr_long_reason": (f"full length: estimated {htr_estimate:.0f} s <= {RIVER_MAX_S:.0f} s"
                            if n_htr_long == sizes.n_memory_long else
                            f"shortened: {sizes.n_memory_long:,} samples estimated at "
                            f"{htr_estimate:.0f} s > {RIVER_MAX_S:.0f} s"),
        "qbsp_timeout_s": qbsp_timeout,
    }
    for name, n_long, timeout in (("qbsp", sizes.n_memory_long, qbsp_timeout),
                                  ("htr", n_htr_long, max(900.0, 5 * htr_estimate))):
        runs = {label: _run_worker(name, n, sizes.batch_size, timeout)
                for label, n in (("short", sizes.n_memory_short), ("long", n_long))}
        entry: dict[str, Any] = dict(runs)
        if not any("error" in r for r in runs.values()):
            for key in ("peak_growth_bytes", "pickle_bytes"):
                short = runs["short"][key]
                entry[f"ratio_long_short_{key}"] = runs["long"][key] / short if short else None
        result[name] = entry
    return result


# ------------------------------------------------------------------------------------ report

def _fmt(value: float | str | None, kind: str) -> str:
    """A table cell: ``value`` in the format of ``kind``; a string as it is; None as ``n/a``."""
    if value is None:
        return "n/a"
    if isinstance(value, str):
        return value
    formats = {"rate": "{:,.0f}", "s": "{:.3f}", "err": "{:.4f}", "r2": "{:.4f}",
               "mib": "{:.1f}", "bytes": "{:,.0f}", "x": "{:.2f}"}
    return formats[kind].format(value)


def markdown_table(results: dict[str, Any]) -> str:
    """The benchmark figures as a Markdown table, each beside its peer, and notes below.

    Parameters
    ----------
    results : dict
        What :func:`run` returns.

    Returns
    -------
    table : str
        Markdown, ending with a newline.
    """
    s, mem = results["stream"], results["memory"]
    n, batch = s["n_samples"], s["batch_size"]
    rows: list[tuple[str, Any, str, Any, str]] = []
    notes: list[str] = []

    def get(entry: Any, *keys: str) -> Any:
        """``entry[k0][k1]...``: ``"failed"`` past an entry with an error, None if missing."""
        for key in keys:
            if isinstance(entry, dict) and "error" in entry:
                return "failed"
            if not isinstance(entry, dict) or key not in entry:
                return None
            entry = entry[key]
        return entry

    def mib(value: Any) -> Any:
        return value / 2.0**20 if isinstance(value, int | float) else value

    for mine, label in (("qbsp", "QBSP partial_fit"), ("qbsp_1_thread",
                                                       "QBSP partial_fit, n_threads=1")):
        for peer, peer_label in PEERS.items():
            rows.append((f"Stream {n:,}, {label}, batches of {batch:,} (samples/s)",
                         get(s[mine], "samples_per_s"), f"{peer_label}, learn_one only",
                         get(s[peer], "samples_per_s"), "rate"))
    for peer, peer_label in PEERS.items():
        rows.append((f"Stream {n:,}, QBSP partial_fit (samples/s)",
                     get(s["qbsp"], "samples_per_s"),
                     f"{peer_label}, learn_one + dict conversion",
                     get(s[peer], "samples_per_s_with_conversion"), "rate"))
    rows.append((f"Stream {n:,}, QBSP partial_fit (samples/s)", get(s["qbsp"], "samples_per_s"),
                 f"QBSP fit on all {n:,} at once", get(s["fit_reference"], "samples_per_s"),
                 "rate"))
    if "skipped" in s["forest"]:
        notes.append(f"QBSPForestRegressor: skipped ({s['forest']['skipped']}).")
    else:
        for peer, peer_label in PEERS.items():
            rows.append((f"Stream {n:,}, QBSPForest({FOREST_ESTIMATORS}) partial_fit (samples/s)",
                         get(s["forest"], "samples_per_s"), f"{peer_label}, learn_one only",
                         get(s[peer], "samples_per_s"), "rate"))

    n_test = s["n_test"]
    for metric, kind, name in (("mae", "err", "MAE"), ("rmse", "err", "RMSE"),
                               ("r2", "r2", "R^2")):
        for peer, peer_label in (*PEERS.items(), ("fit_reference", "QBSP fit on whole stream")):
            rows.append((f"Held-out {name} ({n_test:,} rows, all mu), QBSP after stream",
                         get(s["qbsp"], "accuracy", metric), peer_label,
                         get(s[peer], "accuracy", metric), kind))
        if "accuracy" in s.get("forest", {}):
            rows.append((f"Held-out {name}, QBSPForest({FOREST_ESTIMATORS}) after stream",
                         get(s["forest"], "accuracy", metric), PEERS["htr"],
                         get(s["htr"], "accuracy", metric), kind))

    q, h = mem["qbsp"], mem["htr"]
    for label in ("short", "long"):
        qn, hn = q[label]["n_samples"], h[label]["n_samples"]
        peer_label = PEERS["htr"] + ("" if hn == qn else f", {hn:,} samples")
        rows.append((f"Peak RSS growth, stream {qn:,} (MiB)",
                     mib(get(q, label, "peak_growth_bytes")), peer_label,
                     mib(get(h, label, "peak_growth_bytes")), "mib"))
        rows.append((f"Pickle size, stream {qn:,} (bytes)", get(q, label, "pickle_bytes"),
                     peer_label, get(h, label, "pickle_bytes"), "bytes"))
    qs, ql = q["short"]["n_samples"], q["long"]["n_samples"]
    hl = h["long"]["n_samples"]
    ratio_peer = PEERS["htr"] + ("" if hl == ql else f" ({hl:,} / {qs:,})")
    rows.append((f"Peak RSS growth ratio {ql:,} / {qs:,}",
                 get(q, "ratio_long_short_peak_growth_bytes"), ratio_peer,
                 get(h, "ratio_long_short_peak_growth_bytes"), "x"))
    rows.append((f"Pickle size ratio {ql:,} / {qs:,}", get(q, "ratio_long_short_pickle_bytes"),
                 ratio_peer, get(h, "ratio_long_short_pickle_bytes"), "x"))

    lines = ["| Figure | sklearn-qbsp | Peer | Peer value | qbsp / peer |",
             "|---|---:|---|---:|---:|"]
    for label, mine, peer, theirs, kind in rows:
        numbers = all(isinstance(v, int | float) for v in (mine, theirs))
        ratio = mine / theirs if numbers and theirs else None
        lines.append(f"| {label} | {_fmt(mine, kind)} | {peer} | {_fmt(theirs, kind)} "
                     f"| {_fmt(ratio, 'x')} |")

    for peer, peer_label in PEERS.items():
        e = s[peer]
        notes.append(f"{peer_label}: converting the {n:,} rows to dicts"
                     f"{' (with the [0, 1] scaling)' if peer == 'amf' else ''} took "
                     f"{e['convert_s']:.3f} s ({e['convert_samples_per_s']:,.0f} rows/s), "
                     f"learn_one {e['learn_s']:.3f} s.")
    best = s["bayes_accuracy"]
    notes.append(f"Best achievable held-out figures (E[y | x]; the step at x2 > mu cannot be "
                 f"told from x alone): MAE {best['mae']:.4f}, RMSE {best['rmse']:.4f}, "
                 f"R^2 {best['r2']:.4f}.")
    notes.append(f"River HTR long memory stream: {mem['htr_long_reason']}.")
    for name in ("qbsp", "qbsp_1_thread", "forest", "fit_reference"):
        if "warm_up_error" in s.get(name, {}):
            notes.append(f"{name} warm-up (tiny separate model, {WARMUP_BATCHES} batches of "
                         f"{WARMUP_BATCH}) FAILED: {s[name]['warm_up_error']['error']} "
                         "(traceback in the JSON); the timed stream ran after it.")
        if "error" in s.get(name, {}):
            notes.append(f"{name} FAILED: {s[name]['error']} (traceback in the JSON).")
    digest = results["stamp"].get("sklearn_qbsp_source_sha256")
    changed = [f"{name} {run['n_samples']:,}" for name in ("qbsp", "htr")
               for label in ("short", "long")
               if (run := mem[name][label]).get("source_sha256") not in (None, digest)]
    if results["stamp"].get("sklearn_qbsp_source_changed_during_run") or changed:
        notes.append("WARNING: the sklearn_qbsp source changed during the run"
                     + (f" (memory runs on other code: {', '.join(changed)})" if changed else "")
                     + ".")
    for name in ("qbsp", "htr"):
        for label in ("short", "long"):
            run = mem[name][label]
            if "error" in run:
                notes.append(f"Memory run {name} {run['n_samples']:,} FAILED: {run['error']} "
                             f"(`{run['command']}`; stderr in the JSON).")
    notes.append(f"Total run time: {results['stamp']['wall_time_s']:.1f} s.")
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {note}" for note in notes) + "\n"


def _versions() -> dict[str, str | None]:
    """Versions of the streaming peers and the memory tools."""
    out: dict[str, str | None] = {}
    for package in ("river", "psutil", "dask"):
        try:
            out[package] = version(package)
        except PackageNotFoundError:
            out[package] = None
    return out


def run(quick: bool) -> dict[str, Any]:
    """Run every benchmark.

    Parameters
    ----------
    quick : bool
        Use the small :data:`QUICK` sizes instead of :data:`FULL`.

    Returns
    -------
    results : dict
        ``stamp``, ``stream`` and ``memory`` figures.
    """
    sizes = QUICK if quick else FULL
    digest = source_digest()
    start = time.perf_counter()
    has_partial_fit = hasattr(QBSPRegressor, "partial_fit")
    stream = bench_stream(sizes)
    memory = bench_memory(sizes, stream)
    results = {"stamp": stamp(sizes, quick, digest), "stream": stream, "memory": memory}
    results["stamp"].update(_versions())
    results["stamp"]["seeds"] = {"stream": STREAM_SEED, "test": TEST_SEED,
                                 "warmup": WARMUP_SEED, "memory": MEMORY_SEED,
                                 "model": MODEL_SEED}
    results["stamp"]["partial_fit_module"] = (
        inspect.getmodule(QBSPRegressor.partial_fit).__name__ if has_partial_fit else None)
    forest_cls = forest_class()
    results["stamp"]["forest_module"] = None if forest_cls is None else forest_cls.__module__
    results["stamp"]["stream"] = {"mu_end": MU_END, "noise": NOISE,
                                  "amf_range": [AMF_LOW, AMF_HIGH]}
    results["stamp"]["wall_time_s"] = time.perf_counter() - start
    return results


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point: run, write the JSON and Markdown files, print the table.

    Parameters
    ----------
    argv : list of str or None, default=None
        Arguments; ``None`` reads ``sys.argv``.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="short streams, for a smoke test")
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).resolve().parent / "results" / "stream.json",
                        help="JSON output; the Markdown table goes next to it as .md "
                             "(default: benchmarks/results/stream.json)")
    # Internal: one memory run in this (fresh) interpreter, JSON on stdout.
    parser.add_argument("--memory-worker", choices=("qbsp", "htr"), help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--batch-size", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.memory_worker:
        print(json.dumps(memory_worker(args.memory_worker, args.n, args.batch_size)))
        return
    results = run(args.quick)
    table = markdown_table(results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(table)
    print(table, end="")


if __name__ == "__main__":
    main()
