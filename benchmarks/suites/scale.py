"""Scale suite: how Q-BSP trees scale along a curved stream, in high dimension, and in the
distillation of Acrobot.

Run from the repository root::

    python -m benchmarks.run --suite scale [--quick] [--seeds 0 1 2]

Three parts, each figure against a peer (or its own start) measured in the same run and seed:

1. curved stream: ``QBSPRegressor(random_state=seed).partial_fit`` on batches whose two
   features lie on the unit circle (every point is a vertex of the exact hull, the case that
   made exact hulls grow with the stream); seconds and pickle size after every batch, the mean
   seconds of the last batches against the first, the largest pickle of the last batches
   against that of the first (the pickle holds the points waiting for the next refresh, so it
   swings between refreshes) and the last against the first, and held-out MAE after the last batch
   against CART with as many leaves fitted on the whole stream;
2. high dimension: ``QBSPRegressor(random_state=seed).fit`` on ``d = 50`` features (a smooth
   target in two of them, and an oblique step in two others) and on ``d = 100``: fit seconds
   against ``RandomForestRegressor(n_estimators=10)``, the fit's peak RSS, and held-out MAE
   against ``DecisionTreeRegressor(max_leaf_nodes=<Q-BSP's leaves>)``; every fit runs in a
   fresh interpreter with a timeout and a resident-memory cap, so one slow or huge fit is
   reported as failed instead of stalling the run or the machine;
3. Acrobot distillation: the wall time of ``sklearn_qbsp.rl.distill("Acrobot-v1")`` at the
   package's defaults (in a fresh interpreter, with a timeout) and the APER of its student
   against the shipped oracle's, with VIPER on the same budget as the timing peer.

The table "Targets and ratios of the scale suite" (the README's headline) gives each figure as
mean ± std over the seeds, its target and whether every seed meets it. Results are saved after
every part, so a run stopped half-way still leaves the finished parts (marked incomplete).
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import pickle
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .._common import (
    Context,
    log,
    markdown_table,
    mean_std,
    measure_peak_rss,
    n_leaves_of,
    new_figure,
    run_json_worker,
    source_digest,
    summary,
    to_jsonable,
)
from .stream import mae, ratio, window_ratio
from .stream import make_model as make_qbsp
from .stream import stream as warm_up_stream

#: The worker module (this file), run as ``python -m`` in a fresh interpreter per fit.
WORKER = "benchmarks.suites.scale"
#: Target noise of the curved stream and of the two high-dimensional targets (held-out rows
#: are noise-free, so the MAE measures the model, not the noise).
CURVE_NOISE, SMOOTH_NOISE, OBLIQUE_NOISE = 0.1, 0.1, 0.05
#: Half-width of the uniform input cube of the high-dimensional data.
CUBE = 2.0
#: Offset added to the seed for held-out rows; the warm-up has its own seed.
TEST_OFFSET, WARMUP_SEED = 1000, 999_999
#: The distilled environment.
ENV = "Acrobot-v1"
#: A GB (10^9 bytes): the unit of the peak-RSS target.
GB = 1e9
#: Environment variable overriding the resident-memory cap of a worker (in GB).
RSS_LIMIT_ENV = "BENCH_SCALE_RSS_LIMIT_GB"


@dataclass(frozen=True)
class Sizes:
    """Sizes, budgets and timeouts of one run.

    Attributes
    ----------
    curve_batches, curve_batch : int
        Batches, and rows per batch, of the curved stream.
    curve_window : int
        Batches averaged at each end of the curved stream for the cost ratio.
    curve_test : int
        Noise-free held-out rows of the curved stream.
    curve_max_s : float
        Stop streaming once the ``partial_fit`` calls of a seed have taken this long (a call
        in progress is finished; the tables say how many batches were made).
    n_train, n_test : int
        Training and noise-free held-out rows of the high-dimensional fits.
    d, d_max : int
        The dimension of both high-dimensional targets, and the larger one of the smooth
        target (it needs ``d >= 18``: the oblique target uses ``x3`` and ``x17``).
    fit_timeout_s : float
        Seconds before a high-dimensional fit's worker is killed.
    rss_limit_fraction : float
        A worker whose resident memory passes this fraction of the machine's memory stops
        itself (``BENCH_SCALE_RSS_LIMIT_GB`` overrides it with an absolute cap).
    distill_iterations, distill_batch, distill_test_size, distill_eval_episodes : int or None
        The budget given to ``distill``; None leaves the package's default.
    episodes : int
        Greedy episodes of every APER.
    distill_timeout_s : float
        Seconds before the distillation's worker is killed.
    """

    curve_batches: int
    curve_batch: int
    curve_window: int
    curve_test: int
    curve_max_s: float
    n_train: int
    n_test: int
    d: int
    d_max: int
    fit_timeout_s: float
    rss_limit_fraction: float
    distill_iterations: int | None
    distill_batch: int | None
    distill_test_size: int | None
    distill_eval_episodes: int | None
    episodes: int
    distill_timeout_s: float


FULL = Sizes(curve_batches=20, curve_batch=5_000, curve_window=5, curve_test=10_000,
             curve_max_s=1800.0, n_train=30_000, n_test=10_000, d=50, d_max=100,
             fit_timeout_s=3600.0, rss_limit_fraction=0.5, distill_iterations=None,
             distill_batch=None, distill_test_size=None, distill_eval_episodes=None,
             episodes=100, distill_timeout_s=3600.0)
QUICK = Sizes(curve_batches=4, curve_batch=1_000, curve_window=2, curve_test=2_000,
              curve_max_s=60.0, n_train=2_000, n_test=1_000, d=20, d_max=30,
              fit_timeout_s=600.0, rss_limit_fraction=0.5, distill_iterations=2,
              distill_batch=1_000, distill_test_size=1_000, distill_eval_episodes=2,
              episodes=5, distill_timeout_s=600.0)


@dataclass(frozen=True)
class Figure:
    """One row of the headline table.

    Attributes
    ----------
    path : tuple of str
        Where the per-seed value is: ``per_seed[i][path[0]][path[1]]...``.
    label : str
        Figure name; ``{window}``, ``{d}`` and ``{d_max}`` are filled from the sizes.
    bound : float or None
        The target; None: reported without a target.
    at_most : bool
        True: met when the value is at most ``bound``; False: at least.
    flag : bool
        The value is a bool (met when every seed's is true), shown as a count of seeds.
    """

    path: tuple[str, ...]
    label: str
    bound: float | None = None
    at_most: bool = True
    flag: bool = False

    def met(self, value: Any) -> bool | None:
        """Whether ``value`` meets the target (None without one; a missing value does not)."""
        if self.flag:
            return bool(value)
        if self.bound is None:
            return None
        if value is None:
            return False
        return value <= self.bound if self.at_most else value >= self.bound

    def target(self) -> str:
        """The target as a table cell."""
        if self.flag:
            return "succeeds"
        if self.bound is None:
            return "(reported)"
        return f"{'<=' if self.at_most else '>='} {self.bound:g}"


#: The high-dimensional fits: key, target name, and the :class:`Sizes` field of their dimension.
HIGHDIM = (("smooth", "smooth", "d"), ("oblique", "oblique", "d"),
           ("smooth_max", "smooth", "d_max"))
#: Table labels of the two targets.
TARGET_LABELS = {"smooth": "(a) x0 + sin(x1)", "oblique": "(b) 1[x3 + 0.7 x17 > 0.2]"}

FIGURES = (
    Figure(("curve", "cost_ratio"), "Curved stream: seconds per partial_fit batch, mean of the "
           "last {window} / the first {window}", 1.3),
    Figure(("curve", "pickle_band_ratio"), "Curved stream: largest pickle of the last {window} "
           "batches / of the first {window}", 1.3),
    Figure(("curve", "pickle_ratio"), "Curved stream: pickle size after the last / the first "
           "batch"),
    Figure(("curve", "mae"), "Curved stream: held-out MAE after the last batch"),
    Figure(("curve", "mae_over_cart"), "Curved stream: held-out MAE after the last batch, "
           "Q-BSP / CART at its leaves (fit on the whole stream)"),
    *(fig for key, name, dim in HIGHDIM[:2] for fig in (
        Figure(("highdim", key, "fit_over_rf"),
               f"{TARGET_LABELS[name]}, d = {{{dim}}}: fit seconds, Q-BSP / RF(10)", 5.0),
        Figure(("highdim", key, "peak_rss_gb"),
               f"{TARGET_LABELS[name]}, d = {{{dim}}}: peak RSS of the Q-BSP fit (GB)", 2.0),
        Figure(("highdim", key, "mae_over_cart"),
               f"{TARGET_LABELS[name]}, d = {{{dim}}}: held-out MAE, Q-BSP / CART at its "
               "leaves", 1.0))),
    Figure(("highdim", "smooth_max", "succeeded"),
           f"{TARGET_LABELS['smooth']}, d = {{d_max}}: Q-BSP fit and predict succeed",
           flag=True),
    Figure(("highdim", "smooth_max", "fit_over_rf"),
           f"{TARGET_LABELS['smooth']}, d = {{d_max}}: fit seconds, Q-BSP / RF(10)"),
    Figure(("highdim", "smooth_max", "peak_rss_gb"),
           f"{TARGET_LABELS['smooth']}, d = {{d_max}}: peak RSS of the Q-BSP fit (GB)"),
    Figure(("distill", "seconds"), f"{ENV}: distill wall time (s)", 120.0),
    Figure(("distill", "aper_shortfall"),
           f"{ENV}: APER shortfall, (oracle - Q-BSP) / abs(oracle)", 0.05),
    Figure(("distill", "over_viper_seconds"),
           f"{ENV}: wall time, distill / VIPER on the same budget"),
)


# --------------------------------------------------------------------------------------- data

def curve_target(t: np.ndarray) -> np.ndarray:
    """Noise-free target of the curved stream at angle ``t``: ``sin(2 t) + 0.5 cos t``."""
    return np.sin(2.0 * t) + 0.5 * np.cos(t)


def curve_rows(rng: np.random.Generator, n: int,
               noise: float) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points ``(cos t, sin t)``, ``t ~ U(0, 2 pi)``, and their target plus noise."""
    t = rng.uniform(0.0, 2.0 * np.pi, n)
    return np.column_stack([np.cos(t), np.sin(t)]), curve_target(t) + noise * rng.standard_normal(n)


def highdim_target(name: str, X: np.ndarray) -> np.ndarray:
    """Noise-free high-dimensional target: ``smooth`` or ``oblique`` (see the module doc)."""
    if name == "smooth":
        return X[:, 0] + np.sin(X[:, 1])
    if name == "oblique":
        return (X[:, 3] + 0.7 * X[:, 17] > 0.2).astype(float)
    raise ValueError(f"unknown target {name!r}")


def highdim_data(name: str, d: int, n_train: int, n_test: int,
                 seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Training rows with noise and noise-free held-out rows, ``X ~ U(-2, 2)^d``.

    Each target, dimension and seed has its own stream (a :class:`numpy.random.SeedSequence`
    of all three), so the three fits of one configuration see the same rows in their workers.
    """
    noise = SMOOTH_NOISE if name == "smooth" else OBLIQUE_NOISE
    key = sorted(TARGET_LABELS).index(name)
    rng = np.random.default_rng([seed, key, d])
    X = rng.uniform(-CUBE, CUBE, (n_train, d))
    y = highdim_target(name, X) + noise * rng.standard_normal(n_train)
    X_test = np.random.default_rng([seed + TEST_OFFSET, key, d]).uniform(-CUBE, CUBE,
                                                                         (n_test, d))
    return X, y, X_test, highdim_target(name, X_test)


# ------------------------------------------------------------------------------------ helpers

def _failure(exc: BaseException) -> dict[str, Any]:
    """An exception raised by one part of one seed, as JSON, so the other parts still run."""
    return {"error": f"{type(exc).__name__}: {exc}",
            "traceback": "".join(traceback.format_exception(exc)).splitlines()[-8:]}


def warm_up_fit() -> None:
    """Compile (or load) the kernels of ``fit`` and ``predict`` on a tiny separate model, so
    the timed fit does not carry them."""
    X, y = next(warm_up_stream(1, 300, WARMUP_SEED))
    make_qbsp(0).fit(X, y).predict(X)


def warm_up_stream_kernels() -> None:
    """Compile (or load) the ``partial_fit`` kernels, the second call's included (they differ
    from the first call's), on a tiny separate model."""
    model = make_qbsp(0)
    for X, y in warm_up_stream(3, 300, WARMUP_SEED):
        model.partial_fit(X, y)
    model.predict(X)


def rss_limit_bytes(sizes: Sizes) -> int:
    """The resident-memory cap of a worker: ``BENCH_SCALE_RSS_LIMIT_GB`` or a fraction of RAM."""
    import psutil

    override = os.environ.get(RSS_LIMIT_ENV)
    if override:
        return int(float(override) * GB)
    return int(sizes.rss_limit_fraction * psutil.virtual_memory().total)


def start_rss_guard(limit_bytes: int, period_s: float = 0.2) -> None:
    """Stop this process (exit code 3, a message on standard error) if its RSS passes the cap.

    The full-size fits of the current package keep a sorted order per feature pair and
    particle, several GB in all at ``d = 50`` and more at ``d = 100``; on a shared machine the
    kernel's OOM killer could take another user's process instead, so the worker ends itself
    first and the suite reports the fit as failed. Polled, so a spike shorter than
    ``period_s`` can pass; a safety net, not the measurement.
    """
    import psutil

    process = psutil.Process()

    def watch() -> None:
        while True:
            rss = process.memory_info().rss
            if rss > limit_bytes:
                print(f"scale worker: RSS {rss / GB:.2f} GB passed the cap of "
                      f"{limit_bytes / GB:.2f} GB ({RSS_LIMIT_ENV} changes it)",
                      file=sys.stderr, flush=True)
                os._exit(3)
            time.sleep(period_s)

    threading.Thread(target=watch, daemon=True, name="rss-guard").start()


def _distill():
    """:func:`sklearn_qbsp.rl.distill` (imported late: it needs torch and gymnasium)."""
    from sklearn_qbsp.rl import distill

    return distill


def distill_kwargs(distill: Callable, seed: int, sizes: Sizes) -> dict[str, Any]:
    """The keyword arguments of the suite's ``distill`` call.

    The seed goes to ``random_state`` where ``distill`` has it, else to ``seed`` (today's
    name), so the suite runs on both sides of the package's rewrite. The budget fields of
    ``sizes`` that are None are left out, so a full run uses the package's defaults; the others
    are passed as they are, so a renamed parameter fails loudly instead of silently turning a
    quick run into a full one.
    """
    params = inspect.signature(distill).parameters
    kwargs: dict[str, Any] = {"random_state" if "random_state" in params else "seed": seed}
    if "progress" in params:
        kwargs["progress"] = False
    budget = {"iterations": sizes.distill_iterations, "batch_size": sizes.distill_batch,
              "test_size": sizes.distill_test_size,
              "eval_episodes": sizes.distill_eval_episodes}
    kwargs.update({k: v for k, v in budget.items() if v is not None})
    return kwargs


def distill_budget(distill: Callable, sizes: Sizes) -> dict[str, Any]:
    """The budget ``distill`` runs with: the sizes' values, else the signature's defaults."""
    params = inspect.signature(distill).parameters
    kwargs = distill_kwargs(distill, 0, sizes)
    return {k: kwargs.get(k, params[k].default if k in params else None)
            for k in ("iterations", "batch_size", "test_size", "eval_episodes")}


# ----------------------------------------------------------------------------- the workers

def fit_worker(model: str, target: str, d: int, n_train: int, n_test: int, seed: int,
               max_leaf_nodes: int | None = None,
               rss_limit: int | None = None) -> dict[str, Any]:
    """Fit one model to one high-dimensional data set in this process; time, memory, MAE.

    Meant for a fresh interpreter (:func:`bench_highdim`). The data are drawn and, for Q-BSP,
    the kernels warmed up before :func:`measure_peak_rss` takes its baseline, so the growth is
    the fit's working memory and the model.

    Parameters
    ----------
    model : {"qbsp", "rf", "cart"}
        ``QBSPRegressor(random_state=seed)``, ``RandomForestRegressor(n_estimators=10,
        random_state=seed)`` or ``DecisionTreeRegressor(max_leaf_nodes=max_leaf_nodes,
        random_state=seed)``.
    target : {"smooth", "oblique"}
        The target (:func:`highdim_target`).
    d, n_train, n_test, seed : int
        Dimension, rows and seed of :func:`highdim_data`.
    max_leaf_nodes : int or None
        CART's leaf budget (Q-BSP's leaf count).
    rss_limit : int or None
        Resident-memory cap in bytes (:func:`start_rss_guard`); None: no cap.

    Returns
    -------
    result : dict
        :func:`measure_peak_rss`'s figures of the fit, ``predict_seconds``, ``mae`` on the
        noise-free held-out rows, ``finite`` (every prediction finite), ``n_leaves`` and the
        package's ``source_sha256``.
    """
    X, y, X_test, y_test = highdim_data(target, d, n_train, n_test, seed)
    if model == "qbsp":
        warm_up_fit()
        estimator = make_qbsp(seed)
    elif model == "rf":
        from sklearn.ensemble import RandomForestRegressor

        estimator = RandomForestRegressor(n_estimators=10, random_state=seed)
    elif model == "cart":
        from sklearn.tree import DecisionTreeRegressor

        estimator = DecisionTreeRegressor(max_leaf_nodes=max_leaf_nodes, random_state=seed)
    else:
        raise ValueError(f"unknown model {model!r}")
    if rss_limit is not None:
        start_rss_guard(rss_limit)
    figures = measure_peak_rss(lambda: estimator.fit(X, y))
    start = time.perf_counter()
    pred = np.asarray(estimator.predict(X_test), dtype=float)
    predict_seconds = time.perf_counter() - start
    return {"model": model, **figures, "predict_seconds": predict_seconds,
            "mae": mae(y_test, pred), "finite": bool(np.isfinite(pred).all()),
            "n_leaves": n_leaves_of(estimator), "source_sha256": source_digest()}


def distill_worker(seed: int, sizes: Sizes) -> dict[str, Any]:
    """Distil :data:`ENV` in this process and play the student; time, memory, APER.

    Meant for a fresh interpreter (:func:`bench_distill`). The imports and the ``partial_fit``
    kernels (warmed up on a tiny separate model) come before the timed call, so the wall time
    is the distillation's as a user with a warm numba cache sees it: loading the oracle,
    playing, labelling, learning and the per-iteration evaluations.
    """
    from .gameplay import play

    distill = _distill()
    warm_up_stream_kernels()
    kwargs = distill_kwargs(distill, seed, sizes)
    out: dict[str, Any] = {}

    def work() -> None:
        out["student"], out["history"] = distill(ENV, **kwargs)

    figures = measure_peak_rss(work)
    student = out["student"]
    return {**figures, "kwargs": kwargs, "budget": distill_budget(distill, sizes),
            "n_leaves": n_leaves_of(student), "history": out["history"],
            "aper": play(ENV, student, {"episodes": sizes.episodes}, seed),
            "source_sha256": source_digest()}


# ------------------------------------------------------------------------------- the parts

def bench_curve(seed: int, sizes: Sizes) -> dict[str, Any]:
    """Stream the curved stream into a fresh model; seconds and pickle size per batch.

    Returns
    -------
    result : dict
        ``batch_seconds`` and ``pickle_bytes`` after every batch, ``leaves_curve``,
        ``n_batches`` made, ``stopped_early`` (the time budget ran out), the window means and
        ``cost_ratio``, ``pickle_ratio``, ``pickle_band_ratio``, held-out ``mae`` after the
        last batch, ``cart_mae`` of CART with as many leaves fitted on every row streamed,
        and ``mae_over_cart``.
    """
    from sklearn.tree import DecisionTreeRegressor

    rng = np.random.default_rng(seed)
    model = make_qbsp(seed)
    seconds: list[float] = []
    pickles: list[int] = []
    leaves: list[int | None] = []
    X_parts, y_parts = [], []
    for _ in range(sizes.curve_batches):
        Xb, yb = curve_rows(rng, sizes.curve_batch, CURVE_NOISE)
        X_parts.append(Xb)
        y_parts.append(yb)
        start = time.perf_counter()
        model.partial_fit(Xb, yb)
        seconds.append(time.perf_counter() - start)
        # pickled outside the timed call: the size is a figure, its cost is not the learner's
        pickles.append(len(pickle.dumps(model)))
        leaves.append(n_leaves_of(model))
        if sum(seconds) >= sizes.curve_max_s:
            break
    X_test, y_test = curve_rows(np.random.default_rng(seed + TEST_OFFSET), sizes.curve_test,
                                0.0)
    qbsp_mae = mae(y_test, model.predict(X_test))
    cart = DecisionTreeRegressor(max_leaf_nodes=max(2, leaves[-1] or 2), random_state=seed)
    cart.fit(np.vstack(X_parts), np.concatenate(y_parts))
    cart_mae = mae(y_test, cart.predict(X_test))
    w = sizes.curve_window
    return {"batch_seconds": seconds, "pickle_bytes": pickles, "leaves_curve": leaves,
            "n_batches": len(seconds), "stopped_early": len(seconds) < sizes.curve_batches,
            "first_window_mean_s": float(np.mean(seconds[:w])),
            "last_window_mean_s": float(np.mean(seconds[-w:])),
            "cost_ratio": window_ratio(seconds, w),
            "pickle_ratio": ratio(pickles[-1], pickles[0]),
            # The pickle holds the points waiting for the next refresh, so it swings between
            # refreshes; flat means the band it swings in does not widen.
            "pickle_band_ratio": ratio(max(pickles[-w:]), max(pickles[:w])), "mae": qbsp_mae,
            "cart_mae": cart_mae, "cart_n_leaves": n_leaves_of(cart),
            "mae_over_cart": ratio(qbsp_mae, cart_mae)}


def run_worker(args: list[str], timeout_s: float) -> dict[str, Any]:
    """:func:`benchmarks._common.run_json_worker` on this module, with the memory cap named.

    A worker stopped by :func:`start_rss_guard` exits with code 3 and says why on standard
    error; that line becomes the ``error``, so the tables say "passed the cap" rather than
    "exit code 3".
    """
    result = run_json_worker(WORKER, args, timeout_s)
    cap = [line for line in result.get("traceback") or [] if "passed the cap" in line]
    if "error" in result and cap:
        result["error"] = cap[-1].strip()
    return result


def _fit_args(model: str, target: str, d: int, seed: int, sizes: Sizes,
              rss_limit: int) -> list[str]:
    """The command line of one :func:`fit_worker` run."""
    return ["fit", "--model", model, "--target", target, "--d", str(d),
            "--n-train", str(sizes.n_train), "--n-test", str(sizes.n_test),
            "--seed", str(seed), "--rss-limit", str(rss_limit)]


def bench_highdim(seed: int, sizes: Sizes) -> dict[str, Any]:
    """Q-BSP, RF(10) and CART at Q-BSP's leaves on every high-dimensional configuration.

    Every fit runs in its own fresh interpreter (:func:`fit_worker`), killed after
    ``sizes.fit_timeout_s``; a failed fit comes back as ``error`` and its ratios as None (CART
    is then skipped: it has no leaf count to match).

    Returns
    -------
    result : dict
        Per configuration of :data:`HIGHDIM`: ``target``, ``d``, the three runs, and
        ``fit_over_rf``, ``peak_rss_gb``, ``rss_over_rf``, ``mae_over_cart``, ``succeeded``.
    """
    rss_limit = rss_limit_bytes(sizes)
    out: dict[str, Any] = {}
    for key, target, dim in HIGHDIM:
        d = getattr(sizes, dim)
        runs: dict[str, Any] = {}
        for model in ("qbsp", "rf"):
            log(f"scale seed {seed}: {key} (d = {d}): {model}")
            runs[model] = run_worker(_fit_args(model, target, d, seed, sizes, rss_limit),
                                     sizes.fit_timeout_s)
        leaves = runs["qbsp"].get("n_leaves")
        if leaves is None:
            runs["cart"] = {"error": "skipped: the Q-BSP fit gave no leaf count"}
        else:
            log(f"scale seed {seed}: {key} (d = {d}): cart at {leaves} leaves")
            args = [*_fit_args("cart", target, d, seed, sizes, rss_limit),
                    "--max-leaf-nodes", str(max(2, leaves))]
            runs["cart"] = run_worker(args, sizes.fit_timeout_s)
        qbsp, rf, cart = runs["qbsp"], runs["rf"], runs["cart"]
        peak = qbsp.get("peak_rss_bytes")
        out[key] = {"target": target, "d": d, **runs,
                    "fit_over_rf": ratio(qbsp.get("seconds"), rf.get("seconds")),
                    "peak_rss_gb": None if peak is None else peak / GB,
                    "rss_over_rf": ratio(peak, rf.get("peak_rss_bytes")),
                    "mae_over_cart": ratio(qbsp.get("mae"), cart.get("mae")),
                    "succeeded": "error" not in qbsp and bool(qbsp.get("finite"))}
    return out


def bench_distill(seed: int, sizes: Sizes) -> dict[str, Any]:
    """The oracle's APER, ``distill``'s time and APER (fresh interpreter), and VIPER's.

    Returns
    -------
    result : dict
        ``oracle`` and ``viper`` APERs, the ``qbsp`` worker's figures, ``budget``, and the
        ratios ``seconds`` (distill wall time), ``aper_shortfall`` ((oracle - Q-BSP) /
        abs(oracle); a student above the oracle has a negative shortfall) and
        ``over_viper_seconds``.
    """
    from sklearn_qbsp.rl import load_oracle

    from ..peers import TreePolicy, viper
    from .gameplay import play

    episodes = {"episodes": sizes.episodes}
    log(f"scale seed {seed}: {ENV} oracle")
    oracle = load_oracle(ENV)
    oracle_aper = play(ENV, oracle, episodes, seed)
    budget = distill_budget(_distill(), sizes)
    log(f"scale seed {seed}: {ENV} distill {budget}")
    args = ["distill", "--seed", str(seed), "--sizes", json.dumps(asdict(sizes))]
    qbsp = run_worker(args, sizes.distill_timeout_s)
    viper_entry: dict[str, Any]
    if "error" in qbsp:
        viper_entry = {"error": "skipped: distill gave no leaf count to match"}
    else:
        log(f"scale seed {seed}: {ENV} VIPER at {qbsp['n_leaves']} leaves")
        start = time.perf_counter()
        tree = viper(ENV, max_leaf_nodes=max(2, qbsp["n_leaves"]),
                     iterations=budget["iterations"], batch_size=budget["batch_size"],
                     seed=seed, eval_episodes=budget["eval_episodes"])
        viper_seconds = time.perf_counter() - start
        viper_entry = {"seconds": viper_seconds, "n_leaves": int(tree.get_n_leaves()),
                       "aper": play(ENV, TreePolicy(tree, oracle.n_actions), episodes, seed)}
    student = (qbsp.get("aper") or {}).get("mean")
    target = oracle_aper["mean"]
    shortfall = (None if student is None or target == 0
                 else (target - student) / abs(target))
    return {"oracle": oracle_aper, "qbsp": qbsp, "viper": viper_entry, "budget": budget,
            "seconds": qbsp.get("seconds"), "aper_shortfall": shortfall,
            "over_viper_seconds": ratio(qbsp.get("seconds"), viper_entry.get("seconds"))}


#: The parts, in the order they run: name and function of one seed.
PARTS: tuple[tuple[str, Callable[[int, Sizes], dict[str, Any]]], ...] = (
    ("curve", bench_curve), ("highdim", bench_highdim), ("distill", bench_distill))


# ------------------------------------------------------------------------------------ tables

def value_of(entry: dict[str, Any], path: tuple[str, ...]) -> Any:
    """The value at ``path`` in one seed's results, None where any step is missing."""
    for step in path:
        if not isinstance(entry, dict):
            return None
        entry = entry.get(step)
    return entry


def figure_rows(per_seed: list[dict[str, Any]], sizes: Sizes) -> list[dict[str, Any]]:
    """Every headline figure's per-seed values, their summary and whether every seed meets
    its target (None for a figure without a target)."""
    rows = []
    for fig in FIGURES:
        values = [value_of(s, fig.path) for s in per_seed]
        met = [fig.met(v) for v in values]
        rows.append({"figure": fig.label.format(window=sizes.curve_window, d=sizes.d,
                                                d_max=sizes.d_max),
                     "path": list(fig.path), "per_seed": values,
                     **({} if fig.flag else summary(values)), "target": fig.target(),
                     "met": None if fig.bound is None and not fig.flag
                     else bool(values) and all(met)})
    return rows


def _value_cell(row: dict[str, Any], flag: bool) -> str:
    """The value of a headline row: mean ± std, or for a flag how many seeds succeeded."""
    if flag:
        return f"{sum(bool(v) for v in row['per_seed'])} of {len(row['per_seed'])} seeds"
    return mean_std(row["per_seed"], ".4g")


def _mib(n_bytes: float | None) -> float | None:
    """Bytes in MiB."""
    return None if n_bytes is None else n_bytes / 2**20


def _errors(runs: list[dict[str, Any] | None]) -> str:
    """The first error among ``runs`` (one per seed), for a table's note column."""
    for run in runs:
        if isinstance(run, dict) and "error" in run:
            error = run["error"]
            return error if error.startswith("skipped") else f"failed: {error}"
    return ""


def tables(data: dict[str, Any]) -> dict[str, str]:
    """The Markdown tables of the suite (parts not run yet show n/a)."""
    seeds, sizes = data["per_seed"], Sizes(**data["sizes"])
    n = len(seeds)
    flags = {f.label: f.flag for f in FIGURES}
    rows = []
    for fig, row in zip(FIGURES, data["figures"], strict=True):
        rows.append([row["figure"], _value_cell(row, flags[fig.label]), row["target"],
                     row["met"]])
    headline = markdown_table(["Figure", "Value", "Target", "Met"], rows)
    headline += (f"\nMean ± standard deviation over {n} seed(s); met: every seed meets the "
                 "target; each ratio is taken per seed between figures of the same run. "
                 "Q-BSP uses every CPU, RF and CART one.\n")
    if not data.get("complete", True):
        headline += f"\n**Incomplete run: parts done so far: {', '.join(data['parts_done'])}.**\n"

    curve = [s.get("curve") or {} for s in seeds]
    w = sizes.curve_window

    def cv(key: str, fmt: str, scale: float = 1.0) -> str:
        return mean_std([None if c.get(key) is None else c[key] * scale for c in curve], fmt)

    curve_table = markdown_table(["Figure", "Value"], [
        ["Batches made", cv("n_batches", ",.0f")],
        [f"Mean seconds per batch, first {w}", cv("first_window_mean_s", ".4f")],
        [f"Mean seconds per batch, last {w}", cv("last_window_mean_s", ".4f")],
        ["Last / first", cv("cost_ratio", ".3f")],
        ["Total seconds", mean_std([sum(c["batch_seconds"]) if "batch_seconds" in c
                                    else None for c in curve], ".1f")],
        ["Pickle after the first batch (MiB)",
         mean_std([_mib(c["pickle_bytes"][0]) if "pickle_bytes" in c else None
                   for c in curve], ".3f")],
        ["Pickle after the last batch (MiB)",
         mean_std([_mib(c["pickle_bytes"][-1]) if "pickle_bytes" in c else None
                   for c in curve], ".3f")],
        ["Last / first pickle", cv("pickle_ratio", ".3f")],
        [f"Largest pickle, last {w} / first {w} batches", cv("pickle_band_ratio", ".3f")],
        ["Leaves at the end", mean_std([c["leaves_curve"][-1] if "leaves_curve" in c
                                        else None for c in curve], ",.0f")],
        ["Held-out MAE, Q-BSP after the last batch", cv("mae", ".4f")],
        ["Held-out MAE, CART at Q-BSP's leaves on the whole stream", cv("cart_mae", ".4f")],
        ["Q-BSP / CART", cv("mae_over_cart", ".3f")],
    ])
    stopped = sum(bool(c.get("stopped_early")) for c in curve)
    curve_table += (f"\n{sizes.curve_batches} partial_fit calls of {sizes.curve_batch:,} rows "
                    "(x, y) = (cos t, sin t), t ~ U(0, 2 pi), target sin(2t) + 0.5 cos t + "
                    f"N(0, {CURVE_NOISE}^2), after an untimed warm-up; streaming stops once "
                    f"the calls of a seed have taken {sizes.curve_max_s:g} s (seeds stopped "
                    f"early: {stopped}). MAE on {sizes.curve_test:,} noise-free fresh points. "
                    f"{_errors([s.get('curve') for s in seeds])}\n")

    rows = []
    for key, name, dim in HIGHDIM:
        d = getattr(sizes, dim)
        for model, label in (("qbsp", "QBSPRegressor (defaults)"),
                             ("rf", "RandomForestRegressor(n_estimators=10)"),
                             ("cart", "DecisionTreeRegressor(max_leaf_nodes=Q-BSP's)")):
            runs = [value_of(s, ("highdim", key, model)) or {} for s in seeds]

            def hv(field: str, fmt: str, scale: Callable = float, runs=runs) -> str:
                return mean_std([None if r.get(field) is None else scale(r[field])
                                 for r in runs], fmt)

            rows.append([f"{TARGET_LABELS[name]}, d = {d}", label, hv("seconds", ".2f"),
                         hv("predict_seconds", ".3f"), hv("peak_rss_bytes", ".0f", _mib),
                         hv("baseline_rss_bytes", ".0f", _mib),
                         hv("peak_growth_bytes", ".0f", _mib), hv("mae", ".4f"),
                         hv("n_leaves", ",.0f"), _errors(runs)])
    highdim_table = markdown_table(
        ["Data", "Model", "Fit (s)", "Predict (s)", "Peak RSS (MiB)", "RSS before fit (MiB)",
         "Peak growth (MiB)", "Held-out MAE", "Leaves", "Note"], rows)
    highdim_table += (f"\nX ~ U(-{CUBE:g}, {CUBE:g})^d, {sizes.n_train:,} training rows "
                      f"(noise sd {SMOOTH_NOISE} for (a), {OBLIQUE_NOISE} for (b)), "
                      f"{sizes.n_test:,} noise-free held-out rows. Every fit in a fresh "
                      "interpreter after the data are drawn (and Q-BSP's kernels warmed up): "
                      "the RSS before the fit, then the kernel's peak-RSS mark reset to it "
                      "(`measure_peak_rss`), then the fit; peak RSS is the process's, growth "
                      f"the peak minus the RSS before. Timeout {sizes.fit_timeout_s:g} s per "
                      "fit; a worker past the resident-memory cap stops itself "
                      f"({RSS_LIMIT_ENV}).\n")

    dist = [s.get("distill") or {} for s in seeds]
    budget = next((d["budget"] for d in dist if "budget" in d), {})

    def dv(*path: str, fmt: str) -> str:
        return mean_std([value_of(d, path) for d in dist], fmt)

    distill_table = markdown_table(
        ["Model", "Wall time (s)", "APER", "Leaves", "Peak RSS (MiB)", "Note"],
        [["DQN oracle (shipped)", None, dv("oracle", "mean", fmt=".2f"), None, None, ""],
         ["Q-BSP, distill (package defaults)" if sizes.distill_iterations is None
          else "Q-BSP, distill", dv("qbsp", "seconds", fmt=".1f"),
          dv("qbsp", "aper", "mean", fmt=".2f"), dv("qbsp", "n_leaves", fmt=",.0f"),
          mean_std([_mib(value_of(d, ("qbsp", "peak_rss_bytes"))) for d in dist], ".0f"),
          _errors([d.get("qbsp") for d in dist])],
         ["VIPER, same iterations and batch, Q-BSP's leaves", dv("viper", "seconds", fmt=".1f"),
          dv("viper", "aper", "mean", fmt=".2f"), dv("viper", "n_leaves", fmt=",.0f"), None,
          _errors([d.get("viper") for d in dist])]])
    distill_table += (f"\nBudget: {budget or 'n/a'}. APER: mean return of {sizes.episodes} "
                      "greedy episodes (the gameplay suite's seeds and `play`). distill runs in "
                      "a fresh interpreter after its kernels are warmed up, timeout "
                      f"{sizes.distill_timeout_s:g} s; VIPER in the suite's process.\n")
    return {"Targets and ratios of the scale suite": headline,
            "Curved stream (features on a circle)": curve_table,
            "High dimension (fresh interpreter per fit)": highdim_table,
            f"{ENV} distillation": distill_table}


def curve_figure(data: dict[str, Any]):
    """Seconds per ``partial_fit`` batch and pickle size against the batch index, per seed."""
    fig, (ax_t, ax_p) = new_figure(1, 2, figsize=(11, 4))
    from matplotlib.ticker import MaxNLocator

    for s in data["per_seed"]:
        curve = s.get("curve") or {}
        if "batch_seconds" not in curve:
            continue
        idx = np.arange(1, len(curve["batch_seconds"]) + 1)
        ax_t.plot(idx, curve["batch_seconds"], marker=".", lw=1, label=f"seed {s['seed']}")
        ax_p.plot(idx, np.asarray(curve["pickle_bytes"]) / 2**20, marker=".", lw=1,
                  label=f"seed {s['seed']}")
    batch = data["sizes"]["curve_batch"]
    for ax, ylabel in ((ax_t, "seconds per partial_fit call"), (ax_p, "pickle size (MiB)")):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel(f"batch ({batch:,} points on the circle each)")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("QBSPRegressor.partial_fit on a curved stream (features on a circle)")
    fig.tight_layout()
    return fig


# -------------------------------------------------------------------------------------- run

def save(ctx: Context, sizes: Sizes, per_seed: list[dict[str, Any]],
         parts_done: list[str]) -> dict[str, Any]:
    """Save ``scale.json``, ``scale.md`` and ``scale_curve.png`` with the parts done so far."""
    data = {"sizes": asdict(sizes), "per_seed": per_seed, "parts_done": list(parts_done),
            "complete": len(parts_done) == len(PARTS), "env": ENV,
            "noise": {"curve": CURVE_NOISE, "smooth": SMOOTH_NOISE, "oblique": OBLIQUE_NOISE},
            "headline": ["Targets and ratios of the scale suite"]}
    data["figures"] = figure_rows(per_seed, sizes)
    ctx.save("scale", data, tables(data), {"curve": curve_figure(data)})
    return data


def run(ctx: Context) -> dict[str, Any]:
    """Run the scale suite part by part over the seeds, saving after every part."""
    sizes = QUICK if ctx.quick else FULL
    log("scale: warm-up")
    warm_up_stream_kernels()
    per_seed: list[dict[str, Any]] = [{"seed": seed} for seed in ctx.seeds]
    done: list[str] = []
    data: dict[str, Any] = {}
    for part, bench in PARTS:
        for entry in per_seed:
            log(f"scale seed {entry['seed']}: {part}")
            start = time.perf_counter()
            try:
                entry[part] = bench(entry["seed"], sizes)
            except Exception as exc:  # reported in the tables; the other parts still run
                log(f"scale seed {entry['seed']}: {part} FAILED: {type(exc).__name__}: {exc}")
                entry[part] = _failure(exc)
            entry[f"{part}_wall_s"] = time.perf_counter() - start
        done.append(part)
        data = save(ctx, sizes, per_seed, done)
    return data


def main(argv: list[str] | None = None) -> None:
    """The workers: ``python -m benchmarks.suites.scale fit ...`` or ``... distill ...``.

    Each prints one JSON object as its last line of standard output
    (:func:`benchmarks._common.run_json_worker`).
    """
    parser = argparse.ArgumentParser(description="scale suite workers (internal)")
    sub = parser.add_subparsers(dest="worker", required=True)
    fit = sub.add_parser("fit")
    fit.add_argument("--model", choices=("qbsp", "rf", "cart"), required=True)
    fit.add_argument("--target", choices=tuple(TARGET_LABELS), required=True)
    fit.add_argument("--d", type=int, required=True)
    fit.add_argument("--n-train", type=int, required=True)
    fit.add_argument("--n-test", type=int, required=True)
    fit.add_argument("--seed", type=int, default=0)
    fit.add_argument("--max-leaf-nodes", type=int, default=None)
    fit.add_argument("--rss-limit", type=int, default=None, help="bytes")
    dist = sub.add_parser("distill")
    dist.add_argument("--seed", type=int, default=0)
    dist.add_argument("--sizes", required=True, help="the Sizes as JSON")
    args = parser.parse_args(argv)
    if args.worker == "fit":
        result = fit_worker(args.model, args.target, args.d, args.n_train, args.n_test,
                            args.seed, args.max_leaf_nodes, args.rss_limit)
    else:
        result = distill_worker(args.seed, Sizes(**json.loads(args.sizes)))
    print(json.dumps(to_jsonable(result), allow_nan=False))


if __name__ == "__main__":
    main()
