"""Stream suite: the online learner, ``QBSPRegressor.partial_fit``, on a stationary stream.

Run from the repository root::

    python -m benchmarks.run --suite stream [--quick] [--seeds 0 1 2]

The stream: ``x ~ U([-1, 1]^4)``, ``y = sin(2 x0) + x1 x2 + 0.5 x3 + 0.3 eps``; held-out rows
are noise-free. For every seed, each figure against a reference measured in the same run:

1. quality: held-out MAE after each batch of a short stream learnt by ``partial_fit``, against
   the first batch, against ``fit`` on the whole stream with as many leaves as the streamed
   tree, and River's Hoeffding tree (model leaves) after the same stream;
2. flat cost: seconds of every ``partial_fit`` call of a long stream, the mean of the last
   batches against the mean of the first;
3. a sample at a time: one-row ``partial_fit`` calls after a first batch, rows/s (every
   refresh included) against ``SGDRegressor.partial_fit`` on the same rows, and the slowest call;
4. memory: pickle size and peak RSS growth of streaming a short and a long stream into a fresh
   model, each in a fresh interpreter (:func:`benchmarks._common.measure_peak_rss`).

The table "Targets of the online learner" states each target, its value (mean ± std over the
seeds) and whether every seed meets it.
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from collections.abc import Iterator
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
)
from ..peers import HTR, SingleOutput

#: Features of the stream.
N_FEATURES = 4
#: Standard deviation of the target noise on the stream (the held-out rows are noise-free).
NOISE = 0.3
#: Offsets added to the seed for the held-out rows, the one-row stream and the memory streams
#: (the quality and cost streams use the seed itself); the warm-up has its own seed.
TEST_OFFSET, ONE_ROW_OFFSET, MEMORY_OFFSET, WARMUP_SEED = 1000, 2000, 3000, 999_999
#: Seconds before a memory worker is killed.
MEMORY_TIMEOUT_S = 3600.0


@dataclass(frozen=True)
class Sizes:
    """Sizes of one run.

    Attributes
    ----------
    quality_batches, quality_batch : int
        Batches, and rows per batch, of the quality stream.
    n_test : int
        Noise-free held-out rows.
    cost_batches, cost_batch : int
        Batches, and rows per batch, of the flat-cost stream.
    cost_window : int
        Batches averaged at each end of the flat-cost stream.
    one_row_first : int
        Rows of the first ``partial_fit`` call before the one-row calls.
    one_row_calls : int
        One-row ``partial_fit`` calls.
    one_row_max_s : float or None
        Stop the one-row calls once they have taken this long (the peer gets the same rows);
        None: make them all. Keeps ``--quick`` short whatever a call costs.
    memory_batch : int
        Rows per ``partial_fit`` call of the memory streams.
    memory_short, memory_long : int
        Rows of the two memory streams.
    """

    quality_batches: int
    quality_batch: int
    n_test: int
    cost_batches: int
    cost_batch: int
    cost_window: int
    one_row_first: int
    one_row_calls: int
    one_row_max_s: float | None
    memory_batch: int
    memory_short: int
    memory_long: int


FULL = Sizes(quality_batches=8, quality_batch=5_000, n_test=20_000, cost_batches=200,
             cost_batch=5_000, cost_window=20, one_row_first=1_000, one_row_calls=5_000,
             one_row_max_s=None, memory_batch=5_000, memory_short=20_000,
             memory_long=1_000_000)
QUICK = Sizes(quality_batches=8, quality_batch=1_000, n_test=5_000, cost_batches=20,
              cost_batch=1_000, cost_window=5, one_row_first=1_000, one_row_calls=500,
              one_row_max_s=15.0, memory_batch=5_000, memory_short=5_000, memory_long=50_000)


@dataclass(frozen=True)
class Target:
    """One row of the targets table.

    Attributes
    ----------
    section, key : str
        Where the per-seed value is: ``per_seed[i][section][key]``.
    label : str
        Figure name; ``{window}``, ``{short}`` and ``{long}`` are filled from the sizes.
    bound : float
        The target value.
    at_most : bool
        True: met when the value is at most ``bound``; False: at least.
    """

    section: str
    key: str
    label: str
    bound: float
    at_most: bool

    def met(self, value: float | None) -> bool:
        """Whether ``value`` meets the target (a missing value does not)."""
        if value is None:
            return False
        return value <= self.bound if self.at_most else value >= self.bound


TARGETS = (
    Target("quality", "last_over_first", "Held-out MAE, last batch / first batch", 1.0, True),
    Target("quality", "last_over_fit",
           "Held-out MAE, last batch / fit on the whole stream (same leaves)", 1.03, True),
    Target("cost", "last_over_first",
           "Seconds per partial_fit batch, mean of the last {window} / the first {window}",
           1.3, True),
    Target("one_row", "qbsp_over_sgd", "One-row partial_fit rows/s, Q-BSP / SGDRegressor",
           1.0, False),
    Target("memory", "pickle_ratio", "Pickle size, {long} / {short} samples streamed", 1.5,
           True),
    Target("memory", "peak_growth_ratio", "Peak RSS growth, {long} / {short} samples streamed",
           1.5, True),
)


# --------------------------------------------------------------------------------------- data

def target(X: np.ndarray) -> np.ndarray:
    """Noise-free target: ``sin(2 x0) + x1 x2 + 0.5 x3``."""
    return np.sin(2.0 * X[:, 0]) + X[:, 1] * X[:, 2] + 0.5 * X[:, 3]


def stream(n_batches: int, batch_size: int,
           seed: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Draw the stationary stream batch by batch (memory O(batch), not O(stream))."""
    rng = np.random.default_rng(seed)
    for _ in range(n_batches):
        X = rng.uniform(-1.0, 1.0, (batch_size, N_FEATURES))
        yield X, target(X) + NOISE * rng.standard_normal(batch_size)


def make_test(n_samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free held-out rows of the stream's input distribution."""
    X = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_samples, N_FEATURES))
    return X, target(X)


def make_model(seed: int, max_leaf_nodes: int | None = None) -> Any:
    """``QBSPRegressor(random_state=seed)``, its defaults or ``max_leaf_nodes`` leaves."""
    from sklearn_qbsp import QBSPRegressor

    # None is a valid max_leaf_nodes (no cap), so "not given" must leave the default alone
    if max_leaf_nodes is None:
        return QBSPRegressor(random_state=seed)
    return QBSPRegressor(random_state=seed, max_leaf_nodes=max_leaf_nodes)


def warm_up() -> None:
    """Compile (or load) the kernels: ``fit``, several ``partial_fit`` calls, one row, predict.

    The second ``partial_fit`` call takes kernels the first does not, so without this the
    first batches of the flat-cost stream would carry the compilation.
    """
    batches = list(stream(3, 500, WARMUP_SEED))
    model = make_model(0)
    for Xb, yb in batches:
        model.partial_fit(Xb, yb)
    model.partial_fit(batches[0][0][:1], batches[0][1][:1])
    model.predict(batches[0][0])
    make_model(0).fit(batches[0][0], batches[0][1])


def mae(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Mean absolute error."""
    return float(np.mean(np.abs(y_true - y_pred)))


def ratio(numerator: float | None, denominator: float | None) -> float | None:
    """``numerator / denominator``, None when either is missing or the denominator is not > 0."""
    if numerator is None or denominator is None or denominator <= 0:
        return None
    return numerator / denominator


def window_ratio(values: list[float], window: int) -> float | None:
    """Mean of the last ``window`` values over the mean of the first ``window``.

    None when there are fewer than ``2 * window`` values: the windows would overlap and the
    ratio would understate any growth.
    """
    if window < 1 or len(values) < 2 * window:
        return None
    return ratio(float(np.mean(values[-window:])), float(np.mean(values[:window])))


def call_stats(seconds: list[float]) -> dict[str, Any]:
    """Calls, total seconds, rows/s (one row per call), median and slowest call of one-row calls."""
    total = float(sum(seconds))
    return {"n_calls": len(seconds), "total_s": total,
            "rows_per_s": len(seconds) / total if total > 0 else None,
            "median_call_s": float(np.median(seconds)) if seconds else None,
            "slowest_call_s": max(seconds) if seconds else None}


# ------------------------------------------------------------------------------- benchmarks

def bench_quality(seed: int, sizes: Sizes) -> dict[str, Any]:
    """Held-out MAE after every ``partial_fit`` batch, against ``fit`` and River's HTR.

    Returns
    -------
    result : dict
        ``mae_curve`` and ``leaves_curve`` (after each batch), ``fit_mae`` and ``fit_n_leaves``
        of ``fit`` on the whole stream with the streamed tree's leaves, ``river_mae`` of
        ``HoeffdingTreeRegressor(leaf_prediction="model")`` after the same stream, and the
        ratios ``last_over_first``, ``last_over_fit`` and ``last_over_river``.
    """
    X_test, y_test = make_test(sizes.n_test, seed + TEST_OFFSET)
    batches = list(stream(sizes.quality_batches, sizes.quality_batch, seed))
    model = make_model(seed)
    curve, leaves = [], []
    for Xb, yb in batches:
        model.partial_fit(Xb, yb)
        curve.append(mae(y_test, model.predict(X_test)))
        leaves.append(n_leaves_of(model))
    X_all = np.vstack([b[0] for b in batches])
    y_all = np.concatenate([b[1] for b in batches])
    fitted = make_model(seed, leaves[-1]).fit(X_all, y_all)
    fit_mae = mae(y_test, fitted.predict(X_test))
    htr = SingleOutput(HTR()).fit(X_all, y_all)
    river_mae = mae(y_test, htr.predict(X_test))
    return {"mae_curve": curve, "leaves_curve": leaves, "fit_mae": fit_mae,
            "fit_n_leaves": n_leaves_of(fitted), "river_mae": river_mae,
            "last_over_first": ratio(curve[-1], curve[0]),
            "last_over_fit": ratio(curve[-1], fit_mae),
            "last_over_river": ratio(curve[-1], river_mae)}


def bench_cost(seed: int, sizes: Sizes) -> dict[str, Any]:
    """Seconds of every ``partial_fit`` call of the long stream, and the window ratio."""
    model = make_model(seed)
    seconds = []
    for Xb, yb in stream(sizes.cost_batches, sizes.cost_batch, seed):
        start = time.perf_counter()
        model.partial_fit(Xb, yb)
        seconds.append(time.perf_counter() - start)
    w = sizes.cost_window
    return {"batch_seconds": seconds, "first_window_mean_s": float(np.mean(seconds[:w])),
            "last_window_mean_s": float(np.mean(seconds[-w:])),
            "last_over_first": window_ratio(seconds, w), "n_leaves": n_leaves_of(model)}


def _one_row_seconds(model: Any, X: np.ndarray, y: np.ndarray,
                     max_s: float | None) -> list[float]:
    """Seconds of each one-row ``partial_fit`` call on the rows of ``X``, stopping at ``max_s``."""
    seconds: list[float] = []
    total = 0.0
    for i in range(len(X)):
        start = time.perf_counter()
        model.partial_fit(X[i:i + 1], y[i:i + 1])
        seconds.append(time.perf_counter() - start)
        total += seconds[-1]
        if max_s is not None and total >= max_s:
            break
    return seconds


def bench_one_row(seed: int, sizes: Sizes) -> dict[str, Any]:
    """One-row ``partial_fit`` calls after a first batch: Q-BSP against ``SGDRegressor``.

    Both models get the same first batch (untimed) and then the same rows one at a time; the
    peer gets exactly the rows Q-BSP learnt when :attr:`Sizes.one_row_max_s` stopped it early.
    """
    from sklearn.linear_model import SGDRegressor

    k = sizes.one_row_first
    X, y = next(stream(1, k + sizes.one_row_calls, seed + ONE_ROW_OFFSET))
    qbsp = make_model(seed)
    qbsp.partial_fit(X[:k], y[:k])
    qbsp_seconds = _one_row_seconds(qbsp, X[k:], y[k:], sizes.one_row_max_s)
    end = k + len(qbsp_seconds)
    sgd = SGDRegressor(random_state=seed)
    sgd.partial_fit(X[:k], y[:k])
    sgd_seconds = _one_row_seconds(sgd, X[k:end], y[k:end], None)
    result = {"qbsp": call_stats(qbsp_seconds), "sgd": call_stats(sgd_seconds)}
    result["qbsp_over_sgd"] = ratio(result["qbsp"]["rows_per_s"], result["sgd"]["rows_per_s"])
    return result


def memory_worker(n_samples: int, batch_size: int, seed: int) -> dict[str, Any]:
    """Stream ``n_samples`` into a fresh model in this process; its memory and pickle size.

    Meant for a fresh interpreter (:func:`bench_memory`). The imports and :func:`warm_up` (on
    separate models) come before :func:`measure_peak_rss` takes its baseline; the stream is
    drawn batch by batch, so the growth is the model's and one batch's.
    """
    n_batches, rest = divmod(n_samples, batch_size)
    if rest:
        raise ValueError(f"n_samples={n_samples} is not a multiple of batch_size={batch_size}")
    warm_up()
    model = make_model(seed)

    def learn() -> None:
        for Xb, yb in stream(n_batches, batch_size, seed + MEMORY_OFFSET):
            model.partial_fit(Xb, yb)

    return {"n_samples": n_samples, **measure_peak_rss(learn),
            "pickle_bytes": len(pickle.dumps(model)), "n_leaves": n_leaves_of(model),
            "source_sha256": source_digest()}


def bench_memory(seed: int, sizes: Sizes) -> dict[str, Any]:
    """The short and the long memory stream, each in a fresh interpreter, and their ratios."""
    runs = {}
    for key, n in (("short", sizes.memory_short), ("long", sizes.memory_long)):
        log(f"stream seed {seed}: memory, {n:,} samples")
        args = ["--n", str(n), "--batch-size", str(sizes.memory_batch), "--seed", str(seed)]
        runs[key] = {"n_samples": n,
                     **run_json_worker("benchmarks.suites.stream", args, MEMORY_TIMEOUT_S)}
    short, long = runs["short"], runs["long"]
    return {**runs,
            "pickle_ratio": ratio(long.get("pickle_bytes"), short.get("pickle_bytes")),
            "peak_growth_ratio": ratio(long.get("peak_growth_bytes"),
                                       short.get("peak_growth_bytes"))}


def bench_seed(seed: int, sizes: Sizes) -> dict[str, Any]:
    """Every section of the suite on ``seed``."""
    out: dict[str, Any] = {"seed": seed}
    for section, bench in (("quality", bench_quality), ("cost", bench_cost),
                           ("one_row", bench_one_row), ("memory", bench_memory)):
        log(f"stream seed {seed}: {section}")
        out[section] = bench(seed, sizes)
    return out


# ------------------------------------------------------------------------------------ tables

def _label(target: Target, sizes: Sizes) -> str:
    """The target's label with the sizes filled in."""
    return target.label.format(window=sizes.cost_window, short=f"{sizes.memory_short:,}",
                               long=f"{sizes.memory_long:,}")


def target_rows(per_seed: list[dict[str, Any]], sizes: Sizes) -> list[dict[str, Any]]:
    """Every target's per-seed values, their summary, and whether every seed meets it."""
    rows = []
    for t in TARGETS:
        values = [s[t.section][t.key] for s in per_seed]
        rows.append({"figure": _label(t, sizes), "section": t.section, "key": t.key,
                     "per_seed": values, **summary(values),
                     "target": f"{'<=' if t.at_most else '>='} {t.bound:g}",
                     "met": bool(values) and all(t.met(v) for v in values)})
    return rows


def _mib(n_bytes: float | None) -> float | None:
    """Bytes in MiB."""
    return None if n_bytes is None else n_bytes / 2**20


def tables(data: dict[str, Any]) -> dict[str, str]:
    """The Markdown tables of the suite."""
    seeds, sizes = data["per_seed"], Sizes(**data["sizes"])
    n = len(seeds)
    targets = markdown_table(["Figure", "Value", "Target", "Met"],
                             [[r["figure"], mean_std(r["per_seed"], ".4g"), r["target"],
                               r["met"]] for r in data["targets"]])
    targets += (f"\nMean ± standard deviation over {n} seed(s); met: every seed meets the "
                "target. Each ratio is taken per seed between figures of the same run.\n")

    quality = [s["quality"] for s in seeds]
    rows = [[f"partial_fit, after batch {i + 1}", (i + 1) * sizes.quality_batch,
             mean_std([q["mae_curve"][i] for q in quality], ".4f"),
             mean_std([q["leaves_curve"][i] for q in quality], ",.0f")]
            for i in range(sizes.quality_batches)]
    n_stream = sizes.quality_batches * sizes.quality_batch
    rows.append(["fit on the whole stream, the streamed tree's leaves", n_stream,
                 mean_std([q["fit_mae"] for q in quality], ".4f"),
                 mean_std([q["fit_n_leaves"] for q in quality], ",.0f")])
    rows.append(["River HoeffdingTreeRegressor (model leaves), learn_one", n_stream,
                 mean_std([q["river_mae"] for q in quality], ".4f"), None])
    quality_table = markdown_table(["Model", "Samples seen", "Held-out MAE", "Leaves"], rows)
    quality_table += (f"\nMAE on {sizes.n_test:,} noise-free held-out rows (the noise of the "
                      f"stream has standard deviation {NOISE}). Q-BSP last batch / River: "
                      f"{mean_std([q['last_over_river'] for q in quality], '.3f')}.\n")

    cost = [s["cost"] for s in seeds]
    w = sizes.cost_window
    cost_table = markdown_table(
        ["Figure", "Value"],
        [[f"Mean seconds per batch, first {w}", mean_std([c["first_window_mean_s"] for c in cost],
                                                          ".4f")],
         [f"Mean seconds per batch, last {w}", mean_std([c["last_window_mean_s"] for c in cost],
                                                         ".4f")],
         ["Last / first", mean_std([c["last_over_first"] for c in cost], ".3f")],
         ["Total seconds", mean_std([sum(c["batch_seconds"]) for c in cost], ".1f")],
         ["Leaves at the end", mean_std([c["n_leaves"] for c in cost], ",.0f")]])
    cost_table += (f"\n{sizes.cost_batches} partial_fit calls of {sizes.cost_batch:,} rows, "
                   "after an untimed warm-up that compiles the kernels.\n")

    one_row = [s["one_row"] for s in seeds]
    rows = [[label, mean_std([o[key]["n_calls"] for o in one_row], ",.0f"),
             mean_std([o[key]["rows_per_s"] for o in one_row], ",.0f"),
             mean_std([1e3 * o[key]["median_call_s"] for o in one_row], ".3f"),
             mean_std([1e3 * o[key]["slowest_call_s"] for o in one_row], ".3f")]
            for key, label in (("qbsp", "QBSPRegressor.partial_fit"),
                               ("sgd", "SGDRegressor.partial_fit"))]
    rows.append(["Q-BSP / SGDRegressor", None,
                 mean_std([o["qbsp_over_sgd"] for o in one_row], ".3g"), None, None])
    one_row_table = markdown_table(["Model", "One-row calls", "Rows/s", "Median call (ms)",
                                    "Slowest call (ms)"], rows)
    cap = (f", or until they have taken {sizes.one_row_max_s:g} s (SGDRegressor then gets "
           "the same rows)" if sizes.one_row_max_s is not None else "")
    one_row_table += (f"\nAfter a first partial_fit of {sizes.one_row_first:,} rows (untimed), "
                      f"{sizes.one_row_calls:,} one-row calls{cap}; rows/s counts every call, "
                      "refreshes included.\n")

    memory = [s["memory"] for s in seeds]
    rows = []
    for key in ("short", "long"):
        runs = [m[key] for m in memory]
        failed = [r["error"] for r in runs if "error" in r]
        rows.append([f"{runs[0]['n_samples']:,} samples",
                     mean_std([_mib(r.get("peak_growth_bytes")) for r in runs], ".1f"),
                     mean_std([r.get("pickle_bytes") for r in runs], ",.0f"),
                     mean_std([r.get("n_leaves") for r in runs], ",.0f"),
                     f"failed: {failed[0]}" if failed else ""])
    rows.append(["long / short", mean_std([m["peak_growth_ratio"] for m in memory], ".3f"),
                 mean_std([m["pickle_ratio"] for m in memory], ".3f"), None, "ratio"])
    memory_table = markdown_table(["Stream", "Peak RSS growth (MiB)", "Pickle (bytes)",
                                   "Leaves", "Note"], rows)
    memory_table += (f"\nA fresh model streams the rows in batches of {sizes.memory_batch:,}, "
                     "each run in a fresh interpreter after the imports and a warm-up; growth "
                     "= the kernel's peak-RSS mark minus the RSS before streaming.\n")
    return {"Targets of the online learner": targets,
            "Held-out MAE along the stream": quality_table,
            "Seconds per partial_fit batch": cost_table,
            "One row at a time": one_row_table,
            "Memory (fresh interpreter per run)": memory_table}


def cost_figure(data: dict[str, Any]):
    """Seconds per ``partial_fit`` batch against the batch index, one line per seed."""
    fig, ax = new_figure(figsize=(8, 4))
    from matplotlib.ticker import MaxNLocator

    sizes = data["sizes"]
    for s in data["per_seed"]:
        seconds = s["cost"]["batch_seconds"]
        ax.plot(np.arange(1, len(seconds) + 1), seconds, label=f"seed {s['seed']}", lw=1)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(f"batch ({sizes['cost_batch']:,} rows each)")
    ax.set_ylabel("seconds per partial_fit call")
    ax.set_ylim(bottom=0)
    ax.set_title("QBSPRegressor.partial_fit on a stationary stream")
    ax.legend(fontsize=8)
    return fig


# -------------------------------------------------------------------------------------- run

def run(ctx: Context) -> None:
    """Run the stream suite; save ``stream.json``, ``stream.md`` and ``stream_cost.png``."""
    from river import __version__ as river_version

    sizes = QUICK if ctx.quick else FULL
    ctx.extra_stamp["river"] = river_version
    log("stream: warm-up")
    warm_up()
    per_seed = [bench_seed(seed, sizes) for seed in ctx.seeds]
    data = {"sizes": asdict(sizes), "noise": NOISE, "n_features": N_FEATURES,
            "per_seed": per_seed, "targets": target_rows(per_seed, sizes)}
    ctx.save("stream", data, tables(data), {"cost": cost_figure(data)})


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.suites.stream --n N --batch-size B --seed S``: one memory run."""
    parser = argparse.ArgumentParser(description="stream suite memory worker (internal)")
    parser.add_argument("--n", type=int, required=True)
    parser.add_argument("--batch-size", type=int, required=True)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(json.dumps(memory_worker(args.n, args.batch_size, args.seed)))


if __name__ == "__main__":
    main()
