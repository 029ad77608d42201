"""Core benchmark of :class:`sklearn_qbsp.QBSPRegressor` against scikit-learn peers.

Run from the repository root::

    python -m benchmarks.bench_core [--quick] [--out benchmarks/results/core.json]

Every figure is measured in one run next to a scikit-learn peer, so the ratios compare like
with like on a noisy machine:

1. first-call latency in a fresh interpreter (import, then the first fit and predict, which
   for Q-BSP includes loading the numba kernels from the on-disk cache), against
   :class:`~sklearn.tree.DecisionTreeRegressor`;
2. fit time on a regression problem with a smooth oblique part and an axis-aligned step,
   against :class:`~sklearn.ensemble.RandomForestRegressor` and a CART with as many leaves,
   with the held-out :math:`R^2` of each;
3. predict throughput against the CART with as many leaves.

The figures go to a JSON file with a stamp of the software and hardware, and to a Markdown
table next to it (same path, ``.md``), which is also printed.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
import scipy
import sklearn
from sklearn.ensemble import RandomForestRegressor
from sklearn.metrics import r2_score
from sklearn.tree import DecisionTreeRegressor
from threadpoolctl import threadpool_info

import sklearn_qbsp
from sklearn_qbsp import QBSPRegressor

#: Seed of the training and test data.
DATA_SEED = 0
#: Seed of the 1,000,000-row prediction inputs.
PREDICT_SEED = 1
#: ``random_state`` of every estimator.
MODEL_SEED = 0
#: Number of features of the fit and predict benchmarks.
N_FEATURES = 4
#: Threadpool fields kept in the stamp (the library paths are left out).
_THREADPOOL_KEYS = ("user_api", "internal_api", "prefix", "version", "num_threads",
                    "threading_layer", "architecture")
#: Environment variables recorded (never changed) in the stamp.
_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMBA_NUM_THREADS")

#: Script run in a fresh interpreter to time the import and the first fit and predict. The
#: placeholders are filled by :func:`_first_call_script`; the data are drawn between the two
#: timed sections.
_FIRST_CALL_TEMPLATE = """\
import json
import time
t0 = time.perf_counter()
{import_line}
t1 = time.perf_counter()
import numpy as np
rng = np.random.default_rng({seed})
X = rng.standard_normal((200, 2))
y = np.sin(2 * X[:, 0] + X[:, 1]) + 0.1 * rng.standard_normal(200)
t2 = time.perf_counter()
{estimator}.fit(X, y).predict(X)
t3 = time.perf_counter()
print(json.dumps({{"import_s": t1 - t0, "first_fit_predict_s": t3 - t2}}))
"""

_FIRST_CALL_PEERS = {
    "qbsp": ("from sklearn_qbsp import QBSPRegressor",
             f"QBSPRegressor(max_leaf_nodes=4, n_particles=2, random_state={MODEL_SEED})"),
    "cart": ("from sklearn.tree import DecisionTreeRegressor",
             f"DecisionTreeRegressor(random_state={MODEL_SEED})"),
}


@dataclass(frozen=True)
class Sizes:
    """Problem sizes and repetition counts of one run.

    Attributes
    ----------
    n_fit : int
        Training rows of the fit benchmark.
    n_test : int
        Noiseless held-out rows for :math:`R^2`.
    n_predict : int
        Rows of the predict benchmark.
    first_call_repeats : int
        Warm-cache subprocess runs of the first-call benchmark.
    fit_repeats : int
        Timed fits of each estimator.
    predict_repeats : int
        Timed predictions of each estimator.
    """

    n_fit: int
    n_test: int
    n_predict: int
    first_call_repeats: int
    fit_repeats: int
    predict_repeats: int


FULL = Sizes(n_fit=30_000, n_test=10_000, n_predict=1_000_000, first_call_repeats=3,
             fit_repeats=3, predict_repeats=5)
QUICK = Sizes(n_fit=5_000, n_test=2_000, n_predict=100_000, first_call_repeats=1,
              fit_repeats=1, predict_repeats=1)


def make_data(n_samples: int, rng: np.random.Generator,
              noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Draw standard-normal inputs and the benchmark target.

    Parameters
    ----------
    n_samples : int
        Rows to draw.
    rng : numpy.random.Generator
        Source of the inputs and the noise.
    noise : float
        Standard deviation of the Gaussian noise added to the target (0 for test data).

    Returns
    -------
    X : ndarray of shape (n_samples, 4)
        Standard-normal inputs.
    y : ndarray of shape (n_samples,)
        ``sin(2 x0 + x1) + 0.5 [x2 > 0] + noise * eps``.
    """
    X = rng.standard_normal((n_samples, N_FEATURES))
    y = np.sin(2.0 * X[:, 0] + X[:, 1]) + 0.5 * (X[:, 2] > 0)
    if noise:
        y = y + noise * rng.standard_normal(n_samples)
    return X, y


def _time_call(func: Callable[[], Any], repeats: int) -> tuple[list[float], Any]:
    """Time ``func`` ``repeats`` times.

    Parameters
    ----------
    func : callable
        Called with no arguments.
    repeats : int
        Number of timed calls.

    Returns
    -------
    times : list of float
        Wall-clock seconds of each call.
    result : object
        What the last call returned.
    """
    times = []
    result = None
    for _ in range(repeats):
        start = time.perf_counter()
        result = func()
        times.append(time.perf_counter() - start)
    return times, result


def _first_call_script(name: str) -> str:
    """The first-call script for estimator ``name`` (a key of ``_FIRST_CALL_PEERS``)."""
    import_line, estimator = _FIRST_CALL_PEERS[name]
    return _FIRST_CALL_TEMPLATE.format(import_line=import_line, estimator=estimator,
                                       seed=DATA_SEED)


def _run_first_call(script: str, env: dict[str, str]) -> dict[str, float]:
    """Run ``script`` in a fresh interpreter and parse the JSON it prints last.

    Parameters
    ----------
    script : str
        Python source passed to ``sys.executable -c``.
    env : dict of str to str
        Environment of the subprocess.

    Returns
    -------
    timings : dict of str to float
        ``import_s`` and ``first_fit_predict_s`` in seconds.

    Raises
    ------
    RuntimeError
        If the subprocess fails; the message carries its standard error.
    """
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"first-call subprocess failed ({proc.returncode}):\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_first_call(sizes: Sizes) -> dict[str, Any]:
    """Import and first fit+predict latency in fresh interpreters, Q-BSP against CART.

    The subprocesses share a numba cache directory that starts empty, so the first Q-BSP run
    compiles the kernels (the cold figure) and writes the cache that the following runs load
    (the warm figures).

    Parameters
    ----------
    sizes : Sizes
        Gives the number of warm runs.

    Returns
    -------
    result : dict
        Per estimator: the cold run, every warm run, and the medians of the warm runs.
    """
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="qbsp-numba-cache-") as cache_dir:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
        for name in _FIRST_CALL_PEERS:
            script = _first_call_script(name)
            cold = _run_first_call(script, env)
            warm = [_run_first_call(script, env) for _ in range(sizes.first_call_repeats)]
            result[name] = {
                "cold": cold,
                "warm": warm,
                "warm_median_import_s": statistics.median(w["import_s"] for w in warm),
                "warm_median_first_fit_predict_s": statistics.median(
                    w["first_fit_predict_s"] for w in warm),
            }
    return result


def bench_fit(sizes: Sizes) -> tuple[dict[str, Any], QBSPRegressor, DecisionTreeRegressor]:
    """Fit time and held-out :math:`R^2`: Q-BSP against a random forest and a CART.

    Parameters
    ----------
    sizes : Sizes
        Training and test rows and the number of timed fits.

    Returns
    -------
    result : dict
        Per estimator: every fit time, their median, the held-out :math:`R^2` and the number
        of leaves; plus the ratios of the Q-BSP median to each peer's.
    qbsp : QBSPRegressor
        The last fitted Q-BSP model.
    cart : DecisionTreeRegressor
        The last fitted CART with as many leaves as ``qbsp``.
    """
    rng = np.random.default_rng(DATA_SEED)
    X, y = make_data(sizes.n_fit, rng, noise=0.1)
    X_test, y_test = make_data(sizes.n_test, rng, noise=0.0)

    QBSPRegressor(random_state=MODEL_SEED).fit(X, y).predict(X_test)  # compile warm-up
    qbsp_times, qbsp = _time_call(lambda: QBSPRegressor(random_state=MODEL_SEED).fit(X, y),
                                  sizes.fit_repeats)
    n_leaves = qbsp.get_n_leaves()
    single_times, single = _time_call(
        lambda: QBSPRegressor(random_state=MODEL_SEED, n_threads=1).fit(X, y), sizes.fit_repeats)
    rf_times, rf = _time_call(
        lambda: RandomForestRegressor(n_estimators=10, n_jobs=1,
                                      random_state=MODEL_SEED).fit(X, y),
        sizes.fit_repeats)
    cart_times, cart = _time_call(
        lambda: DecisionTreeRegressor(max_leaf_nodes=n_leaves,
                                      random_state=MODEL_SEED).fit(X, y),
        sizes.fit_repeats)

    result: dict[str, Any] = {"n_samples": sizes.n_fit, "n_test": sizes.n_test}
    for name, times, model, leaves in (
            ("qbsp", qbsp_times, qbsp, n_leaves),
            ("qbsp_1_thread", single_times, single, single.get_n_leaves()),
            ("rf", rf_times, rf, sum(t.get_n_leaves() for t in rf.estimators_)),
            ("cart", cart_times, cart, cart.get_n_leaves())):
        result[name] = {"times_s": times, "median_s": statistics.median(times),
                        "r2": float(r2_score(y_test, model.predict(X_test))),
                        "n_leaves": int(leaves)}
    for peer in ("rf", "cart"):
        result[f"ratio_qbsp_{peer}"] = result["qbsp"]["median_s"] / result[peer]["median_s"]
    result["ratio_qbsp_1_thread_rf"] = (result["qbsp_1_thread"]["median_s"]
                                        / result["rf"]["median_s"])
    return result, qbsp, cart


def bench_predict(sizes: Sizes, qbsp: QBSPRegressor,
                  cart: DecisionTreeRegressor) -> dict[str, Any]:
    """Predict throughput of the fitted Q-BSP model against the CART with as many leaves.

    Parameters
    ----------
    sizes : Sizes
        Rows to predict and the number of timed predictions.
    qbsp : QBSPRegressor
        Fitted Q-BSP model (its predict kernel is already compiled by :func:`bench_fit`).
    cart : DecisionTreeRegressor
        Fitted CART with ``qbsp.get_n_leaves()`` leaves.

    Returns
    -------
    result : dict
        Per estimator: every predict time, the median and rows per second at the median; plus
        the ratio of Q-BSP's rows per second to the CART's (above 1: Q-BSP is faster).
    """
    X, _ = make_data(sizes.n_predict, np.random.default_rng(PREDICT_SEED), noise=0.0)
    result: dict[str, Any] = {"n_samples": sizes.n_predict}
    for name, model in (("qbsp", qbsp), ("cart", cart)):
        times, _ = _time_call(lambda model=model: model.predict(X), sizes.predict_repeats)
        median = statistics.median(times)
        result[name] = {"times_s": times, "median_s": median,
                        "rows_per_s": sizes.n_predict / median}
    result["ratio_qbsp_cart"] = result["qbsp"]["rows_per_s"] / result["cart"]["rows_per_s"]
    return result


def source_digest() -> str:
    """SHA-256 over the paths and contents of the package's Python files.

    Returns
    -------
    digest : str
        Hex digest; identifies the benchmarked code when it is not committed.
    """
    root = Path(sklearn_qbsp.__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _cpu_model() -> str:
    """The processor model from ``/proc/cpuinfo``, else :func:`platform.processor`."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor()


def stamp(sizes: Sizes, quick: bool, digest: str) -> dict[str, Any]:
    """Software and hardware description of the run, free of host names.

    Parameters
    ----------
    sizes : Sizes
        Sizes of the run.
    quick : bool
        Whether the run is a ``--quick`` smoke test.
    digest : str
        :func:`source_digest` taken when the run started.

    Returns
    -------
    stamp : dict
        Versions, machine, threadpools, date, seeds and sizes.
    """
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    return {
        "sklearn_qbsp": sklearn_qbsp.__version__,
        "sklearn_qbsp_source_sha256": digest,
        "sklearn_qbsp_source_changed_during_run": source_digest() != digest,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "sklearn": sklearn.__version__,
        "numba": numba.__version__,
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "machine": platform.machine(),
        "system": f"{platform.system()} {platform.release()}",
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity_count": len(affinity) if affinity is not None else None,
        "threadpools": [{k: pool[k] for k in _THREADPOOL_KEYS if k in pool}
                        for pool in threadpool_info()],
        "thread_env": {name: os.environ.get(name) for name in _THREAD_ENV},
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "seeds": {"data": DATA_SEED, "predict_data": PREDICT_SEED, "model": MODEL_SEED},
        "quick": quick,
        "sizes": asdict(sizes) if is_dataclass(sizes) else dict(sizes),
    }


def markdown_table(results: dict[str, Any]) -> str:
    """The benchmark figures as a Markdown table, each beside its peer.

    Parameters
    ----------
    results : dict
        What :func:`run` returns.

    Returns
    -------
    table : str
        Markdown, ending with a newline.
    """
    first, fit, pred = results["first_call"], results["fit"], results["predict"]
    n_warm = results["stamp"]["sizes"]["first_call_repeats"]
    q, c = first["qbsp"], first["cart"]
    rows = [
        (f"Import, median of {n_warm} warm runs (s)", q["warm_median_import_s"], "CART",
         c["warm_median_import_s"], "s"),
        ("First fit+predict, cold cache (s)", q["cold"]["first_fit_predict_s"], "CART",
         c["cold"]["first_fit_predict_s"], "s"),
        (f"First fit+predict, warm cache, median of {n_warm} runs (s)",
         q["warm_median_first_fit_predict_s"], "CART", c["warm_median_first_fit_predict_s"],
         "s"),
        (f"Fit {fit['n_samples']:,}x{N_FEATURES} (s), default threads", fit["qbsp"]["median_s"],
         "RF (10 trees, n_jobs=1)", fit["rf"]["median_s"], "s"),
        (f"Fit {fit['n_samples']:,}x{N_FEATURES} (s), n_threads=1",
         fit["qbsp_1_thread"]["median_s"], "RF (10 trees, n_jobs=1)", fit["rf"]["median_s"],
         "s"),
        (f"Fit {fit['n_samples']:,}x{N_FEATURES} (s)", fit["qbsp"]["median_s"],
         f"CART ({fit['cart']['n_leaves']} leaves)", fit["cart"]["median_s"], "s"),
        (f"Held-out R^2 ({fit['n_test']:,} rows)", fit["qbsp"]["r2"], "RF (10 trees)",
         fit["rf"]["r2"], "r2"),
        (f"Held-out R^2 ({fit['n_test']:,} rows)", fit["qbsp"]["r2"],
         f"CART ({fit['cart']['n_leaves']} leaves)", fit["cart"]["r2"], "r2"),
        (f"Predict {pred['n_samples']:,}x{N_FEATURES} (rows/s)", pred["qbsp"]["rows_per_s"],
         f"CART ({fit['cart']['n_leaves']} leaves)", pred["cart"]["rows_per_s"], "rows"),
    ]
    formats = {"s": "{:.3f}", "r2": "{:.4f}", "rows": "{:,.0f}"}
    lines = ["| Figure | sklearn-qbsp | Peer | Peer value | qbsp / peer |",
             "|---|---:|---|---:|---:|"]
    for label, mine, peer, theirs, kind in rows:
        fmt = formats[kind]
        lines.append(f"| {label} | {fmt.format(mine)} | {peer} | {fmt.format(theirs)} "
                     f"| {mine / theirs:.2f} |")
    return "\n".join(lines) + "\n"


def run(quick: bool) -> dict[str, Any]:
    """Run every benchmark.

    Parameters
    ----------
    quick : bool
        Use the small :data:`QUICK` sizes instead of :data:`FULL`.

    Returns
    -------
    results : dict
        ``stamp``, ``first_call``, ``fit`` and ``predict`` figures.
    """
    sizes = QUICK if quick else FULL
    digest = source_digest()
    start = time.perf_counter()
    first_call = bench_first_call(sizes)
    fit, qbsp, cart = bench_fit(sizes)
    predict = bench_predict(sizes, qbsp, cart)
    results = {"stamp": stamp(sizes, quick, digest), "first_call": first_call, "fit": fit,
               "predict": predict}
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
                        help="small sizes and one repetition, for a smoke test")
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).resolve().parent / "results" / "core.json",
                        help="JSON output; the Markdown table goes next to it as .md "
                             "(default: benchmarks/results/core.json)")
    args = parser.parse_args(argv)

    results = run(args.quick)
    table = markdown_table(results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(table)
    print(table, end="")


if __name__ == "__main__":
    main()
