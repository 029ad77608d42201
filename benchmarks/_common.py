"""Shared plumbing of the benchmark suites: the run context, the stamp, tables and saving.

Every suite module ``benchmarks.suites.<name>`` defines ``run(ctx: Context) -> None`` and ends
with one :meth:`Context.save` call, which writes

* ``<out>/<suite>.json``: ``{"stamp": stamp(ctx), "data": data}``;
* ``<out>/<suite>.md``: the stamp as a few lines, then ``## <title>`` and the Markdown table
  for every entry of ``tables``;
* ``<out>/<suite>_<key>.png`` for every matplotlib figure of ``figures`` (closed afterwards).

Memory figures come from :func:`run_json_worker` (a fresh interpreter per run, so nothing the
parent allocated counts) calling :func:`measure_peak_rss` around the work to measure.

The stamp names the package version and source digest, the git commit (and whether the
checkout had uncommitted changes), the versions of the scientific stack and of the peers that
are installed, the machine (processor model and count, no host name), the seeds, the quick
flag, the UTC time and the run's wall time.
"""

from __future__ import annotations

import dataclasses
import datetime
import gc
import hashlib
import json
import math
import os
import platform
import re
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

#: The repository root (the parent of ``benchmarks/``).
REPO_ROOT = Path(__file__).resolve().parent.parent
#: Where a full run's results go unless ``--out`` says otherwise; only runs writing here are
#: published.
DEFAULT_OUT = REPO_ROOT / "benchmarks" / "results"
#: Where a ``--quick`` run's results go unless ``--out`` says otherwise (git-ignored): smoke-test
#: figures must never replace the published ones.
QUICK_OUT = REPO_ROOT / "benchmarks" / "results-quick"
#: Seeds of a full run and of a ``--quick`` run.
DEFAULT_SEEDS = (0, 1, 2)
QUICK_SEEDS = (0,)
#: Distributions whose versions go into the stamp when installed (key: stamp name).
STAMP_DISTRIBUTIONS = {
    "numpy": "numpy", "scipy": "scipy", "sklearn": "scikit-learn", "numba": "numba",
    "torch": "torch", "gymnasium": "gymnasium", "river": "river", "z3": "z3-solver",
    "matplotlib": "matplotlib", "psutil": "psutil", "threadpoolctl": "threadpoolctl",
}
#: Threadpool fields kept in the stamp (the library paths are left out).
_THREADPOOL_KEYS = ("user_api", "internal_api", "version", "num_threads", "threading_layer",
                    "architecture")
#: Environment variables recorded (never changed) in the stamp.
THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
              "NUMBA_NUM_THREADS")


def log(message: str) -> None:
    """Print a progress line to standard error (suites report progress this way)."""
    print(f"[bench {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def source_digest() -> str:
    """SHA-256 over the paths and contents of the ``sklearn_qbsp`` package's Python files.

    Returns
    -------
    digest : str
        Hex digest; identifies the benchmarked code when it is not committed.
    """
    import sklearn_qbsp

    root = Path(sklearn_qbsp.__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def cpu_model() -> str:
    """The processor model from ``/proc/cpuinfo``, else :func:`platform.processor`."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor()


def _git(*args: str) -> str | None:
    """Output of ``git <args>`` in the repository root, or ``None`` if git fails."""
    try:
        proc = subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True,
                              check=False, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def git_info() -> dict[str, Any]:
    """The commit of the checkout and whether it has uncommitted changes.

    Returns
    -------
    info : dict
        ``commit`` (hex, or ``None`` outside a git checkout) and ``dirty`` (bool or ``None``).
    """
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def versions() -> dict[str, str | None]:
    """Versions of the scientific stack and the peers, ``None`` for those not installed.

    Read from the installed distributions' metadata, so nothing heavy (torch) is imported.
    """
    found: dict[str, str | None] = {}
    for key, dist in STAMP_DISTRIBUTIONS.items():
        try:
            found[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            found[key] = None
    return found


def _threadpools() -> list[dict[str, Any]]:
    """The threadpools found by :mod:`threadpoolctl`, without library paths."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    return [{k: pool[k] for k in _THREADPOOL_KEYS if k in pool} for pool in threadpool_info()]


@dataclass
class Context:
    """What a suite needs to know about the run, and where it saves.

    Attributes
    ----------
    quick : bool
        ``--quick``: small sizes, one seed; the figures only check that the suite works.
    seeds : tuple of int
        Seeds to repeat every measurement over (default ``(0, 1, 2)``; ``--quick``: ``(0,)``).
    out : Path
        Results directory (:meth:`make`'s default: ``benchmarks/results``, or
        ``benchmarks/results-quick`` for a quick run).
    started : float
        :func:`time.perf_counter` when the suite started; ``run_seconds`` of the stamp counts
        from it.
    digest : str
        :func:`source_digest` when the context was made, to flag source changes mid-run.
    extra_stamp : dict
        Suite-specific stamp entries (e.g. a peer's version found at run time), merged into
        :func:`stamp`.
    envs : tuple of str or None
        ``--envs``: restrict the suites that loop over environments to these (None: each
        suite's own list).
    jobs : int
        ``--jobs``: worker processes for the suites whose runs are independent of each other
        (today ``heldout``); each worker uses one torch thread. Results do not depend on it.
    """

    quick: bool = False
    seeds: tuple[int, ...] = DEFAULT_SEEDS
    out: Path = DEFAULT_OUT
    started: float = field(default_factory=time.perf_counter)
    digest: str = field(default_factory=source_digest)
    extra_stamp: dict[str, Any] = field(default_factory=dict)
    envs: tuple[str, ...] | None = None
    jobs: int = 1

    def pick_envs(self, envs) -> tuple[str, ...]:
        """The environments of ``envs`` that ``--envs`` selects, in ``envs``' order."""
        return tuple(e for e in envs if self.envs is None or e in self.envs)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.seeds = tuple(int(s) for s in self.seeds)

    @classmethod
    def make(cls, quick: bool = False, seeds: tuple[int, ...] | None = None,
             out: Path | str | None = None, envs: tuple[str, ...] | None = None,
             jobs: int = 1) -> Context:
        """A context with the defaults filled in.

        ``--quick`` implies the seed ``(0,)`` and the results directory :data:`QUICK_OUT`;
        an explicit ``out`` is kept either way.
        """
        if seeds is None:
            seeds = QUICK_SEEDS if quick else DEFAULT_SEEDS
        if not out:
            out = QUICK_OUT if quick else DEFAULT_OUT
        return cls(quick=quick, seeds=tuple(seeds), out=Path(out),
                   envs=tuple(envs) if envs else None, jobs=int(jobs))

    def fresh(self) -> Context:
        """A copy with a new start time and no extra stamp entries (one per suite)."""
        return dataclasses.replace(self, started=time.perf_counter(), extra_stamp={})

    def save(self, suite: str, data: dict, tables: dict[str, str],
             figures: dict | None = None) -> dict[str, Path]:
        """Write the suite's JSON, Markdown and PNG files to :attr:`out`.

        Parameters
        ----------
        suite : str
            Suite name, the stem of the files.
        data : dict
            Every figure of the run; numpy scalars and arrays, tuples, paths and dataclasses
            are converted, non-finite floats become ``null``.
        tables : dict of str to str
            Title to Markdown table, in the order they appear in ``<suite>.md``.
        figures : dict of str to matplotlib Figure, optional
            Saved as ``<suite>_<key>.png`` at 120 dpi, then closed.

        Returns
        -------
        paths : dict of str to Path
            ``json``, ``md`` and ``png:<key>`` paths written.
        """
        self.out.mkdir(parents=True, exist_ok=True)
        st = stamp(self)
        paths: dict[str, Path] = {}
        payload = to_jsonable({"stamp": st, "data": data})
        paths["json"] = self.out / f"{suite}.json"
        paths["json"].write_text(json.dumps(payload, indent=2, allow_nan=False) + "\n")
        parts = [f"# Benchmark suite `{suite}`", "", *stamp_lines(st), ""]
        for title, table in tables.items():
            parts += [f"## {title}", "", table.rstrip("\n"), ""]
        paths["md"] = self.out / f"{suite}.md"
        paths["md"].write_text("\n".join(parts))
        for key, fig in (figures or {}).items():
            path = self.out / f"{suite}_{key}.png"
            fig.savefig(path, dpi=120, bbox_inches="tight")
            paths[f"png:{key}"] = path
            import matplotlib.pyplot as plt

            plt.close(fig)
        log(f"{suite}: wrote " + ", ".join(p.name for p in paths.values()))
        return paths


def stamp(ctx: Context) -> dict[str, Any]:
    """Software and hardware description of a run, free of host names.

    Parameters
    ----------
    ctx : Context
        The run.

    Returns
    -------
    stamp : dict
        Package version and source digest (and whether it changed since ``ctx`` was made), git
        commit and dirty flag, versions, Python, platform, processor model and counts,
        threadpools and threading variables, seeds, quick flag, UTC time, run seconds, and
        ``ctx.extra_stamp``.
    """
    import sklearn_qbsp

    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    digest = source_digest()
    return {
        "sklearn_qbsp": sklearn_qbsp.__version__,
        "sklearn_qbsp_source_sha256": ctx.digest,
        "sklearn_qbsp_source_changed_during_run": digest != ctx.digest,
        "git": git_info(),
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "versions": versions(),
        "platform": platform.platform(terse=True),
        "machine": platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity_count": len(affinity) if affinity is not None else None,
        "threadpools": _threadpools(),
        "thread_env": {name: os.environ.get(name) for name in THREAD_ENV},
        "seeds": list(ctx.seeds),
        "quick": ctx.quick,
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "run_seconds": round(time.perf_counter() - ctx.started, 2),
        **ctx.extra_stamp,
    }


def stamp_lines(st: dict[str, Any]) -> list[str]:
    """The stamp as a few Markdown lines (for the top of ``<suite>.md`` and the docs)."""
    git = st.get("git") or {}
    commit = (git.get("commit") or "unknown")[:10]
    dirty = ", uncommitted changes" if git.get("dirty") else ""
    vers = ", ".join(f"{k} {v}" for k, v in (st.get("versions") or {}).items() if v)
    seeds = ", ".join(str(s) for s in st.get("seeds", []))
    changed = (" **The package source changed during the run.**"
               if st.get("sklearn_qbsp_source_changed_during_run") else "")
    return [
        f"- sklearn-qbsp {st.get('sklearn_qbsp')} (git {commit}{dirty}), "
        f"Python {st.get('python')}; {vers}",
        f"- {st.get('cpu_model')}, {st.get('cpu_count')} CPUs "
        f"({st.get('cpu_affinity_count')} usable), {st.get('platform')}",
        f"- seeds {seeds}; quick: {'yes' if st.get('quick') else 'no'}; "
        f"{st.get('date_utc')}; run time {st.get('run_seconds')} s{changed}",
    ]


def to_jsonable(obj: Any) -> Any:
    """``obj`` with numpy types, tuples, paths and dataclasses made JSON-serialisable.

    Non-finite floats become ``None`` (strict JSON has no NaN).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


#: A string cell that reads as a number (``1,234``, ``0.076 ± 0.003``, ``12.5 %``, ``1.2x``).
_NUMERIC_CELL = re.compile(r"^[-+]?[\d,]*\.?\d+(e[-+]?\d+)?( ± [\d,]*\.?\d+(e[-+]?\d+)?)?"
                           r"\s?(%|x|s|M)?$")


def _cell(value: Any) -> str:
    """One Markdown table cell: floats to 4 significant digits, ``None`` empty, ``|`` escaped."""
    if value is None:
        text = ""
    elif isinstance(value, (bool, np.bool_)):
        text = "yes" if value else "no"
    elif isinstance(value, (int, np.integer)):
        text = f"{int(value):,}"
    elif isinstance(value, (float, np.floating)):
        text = f"{float(value):.4g}" if math.isfinite(value) else "n/a"
    else:
        text = str(value)
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_table(header: list[str], rows: list[list]) -> str:
    """A GitHub Markdown table.

    Parameters
    ----------
    header : list of str
        Column titles.
    rows : list of list
        Cells; strings are kept, ints get thousands separators, floats 4 significant digits,
        ``None`` is empty. Columns whose cells are all numbers, strings that read as numbers
        (``"0.076 ± 0.003"``) or empty are right-aligned.

    Returns
    -------
    table : str
        Markdown, ending with a newline.
    """
    def numeric(v: Any) -> bool:
        if isinstance(v, str):
            return v in ("", "n/a") or _NUMERIC_CELL.match(v) is not None
        return v is None or (isinstance(v, (int, float, np.integer, np.floating))
                             and not isinstance(v, (bool, np.bool_)))

    align = []
    for j in range(len(header)):
        cells = [row[j] for row in rows if j < len(row)]
        align.append("---:" if cells and all(numeric(c) for c in cells)
                     and any(c not in (None, "", "n/a") for c in cells) else "---")
    lines = ["| " + " | ".join(_cell(h) for h in header) + " |",
             "|" + "|".join(align) + "|"]
    for row in rows:
        cells = [_cell(c) for c in row] + [""] * (len(header) - len(row))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _finite(values: Any) -> list[float]:
    """The finite floats of ``values`` (``None`` and NaN dropped)."""
    out = []
    for v in np.atleast_1d(np.asarray(values, dtype=object)).ravel().tolist():
        if v is None:
            continue
        f = float(v)
        if math.isfinite(f):
            out.append(f)
    return out


def mean_std(values: Any, fmt: str = ".3f") -> str:
    """``"mean ± std"`` of ``values`` (sample standard deviation, ``ddof=1``).

    A single value is formatted alone (no ``±``); ``None`` and NaN are dropped; nothing left
    gives ``"n/a"``.
    """
    vals = _finite(values)
    if not vals:
        return "n/a"
    if len(vals) == 1:
        return format(vals[0], fmt)
    return f"{format(float(np.mean(vals)), fmt)} ± {format(float(np.std(vals, ddof=1)), fmt)}"


def summary(values: Any) -> dict[str, Any]:
    """Mean, sample std, min, max and count of the finite ``values`` (for the JSON)."""
    vals = _finite(values)
    if not vals:
        return {"mean": None, "std": None, "min": None, "max": None, "n": 0}
    return {"mean": float(np.mean(vals)),
            "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0,
            "min": min(vals), "max": max(vals), "n": len(vals)}


def new_figure(*args: Any, **kwargs: Any):
    """``matplotlib.pyplot.subplots(*args, **kwargs)`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(*args, **kwargs)


def accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    """Held-out MAE, RMSE and :math:`R^2` of a regressor's predictions ``y_pred``."""
    from sklearn.metrics import mean_absolute_error, mean_squared_error, r2_score

    return {"mae": float(mean_absolute_error(y_true, y_pred)),
            "rmse": float(math.sqrt(mean_squared_error(y_true, y_pred))),
            "r2": float(r2_score(y_true, y_pred))}


def n_leaves_of(model: Any) -> int | None:
    """Leaves of a fitted model (summed over a forest's trees), None when it does not say."""
    if hasattr(model, "get_n_leaves"):
        return int(model.get_n_leaves())
    if hasattr(model, "estimators_"):
        return int(sum(e.get_n_leaves() for e in model.estimators_))
    if hasattr(model, "n_leaves"):
        return int(model.n_leaves)
    return None


# ------------------------------------------------------------------------------------ memory

def _status_kib(name: str) -> int | None:
    """A ``kB`` field of ``/proc/self/status`` (``VmRSS``, ``VmHWM``), None off Linux."""
    status = Path("/proc/self/status")
    if not status.is_file():
        return None
    for line in status.read_text().splitlines():
        if line.startswith(name + ":"):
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


def measure_peak_rss(work: Callable[[], Any]) -> dict[str, Any]:
    """Call ``work()`` and measure how far this process's resident memory grows meanwhile.

    After a garbage collection the baseline RSS is read and the kernel's peak-RSS mark is reset
    to it (``/proc/self/clear_refs``), so the peak is that of ``work`` alone, not of whatever
    ran before in the process (imports, warm-ups, data drawn beforehand). Without the reset the
    ``getrusage`` peak of the whole process is used, which can only under-state the growth.
    Meant for a fresh interpreter (:func:`run_json_worker`): the parent's heap would otherwise
    hide growth that reuses memory it freed.

    Parameters
    ----------
    work : callable
        What to measure; its return value is discarded.

    Returns
    -------
    figures : dict
        ``seconds`` (of ``work``), ``baseline_rss_bytes``, ``peak_rss_bytes``,
        ``peak_growth_bytes`` (peak - baseline, at least 0), ``end_growth_bytes`` (RSS after
        ``work`` - baseline) and ``peak_method`` (which peak was read).
    """
    import psutil

    process = psutil.Process()
    gc.collect()
    baseline = process.memory_info().rss
    reset = _reset_peak_rss()
    start = time.perf_counter()
    work()
    seconds = time.perf_counter() - start
    hwm = _status_kib("VmHWM") if reset else None
    peak = hwm * 1024 if hwm is not None else _maxrss_bytes()
    return {"seconds": seconds, "baseline_rss_bytes": baseline, "peak_rss_bytes": peak,
            "peak_growth_bytes": max(peak - baseline, 0),
            "end_growth_bytes": process.memory_info().rss - baseline,
            "peak_method": "VmHWM after clear_refs reset" if reset
            else "getrusage ru_maxrss (lower bound on growth)"}


def run_json_worker(module: str, args: list[str], timeout_s: float) -> dict[str, Any]:
    """Run ``python -m <module> <args>`` in a fresh interpreter and parse the JSON it prints.

    The interpreter starts in the repository root, so it imports this checkout's packages.

    Parameters
    ----------
    module : str
        Module whose ``__main__`` prints one JSON object as its last line of standard output.
    args : list of str
        Its command-line arguments.
    timeout_s : float
        Seconds before the worker is killed.

    Returns
    -------
    result : dict
        The parsed object; or, when the worker times out or exits non-zero, ``command``,
        ``error`` and the tail of its standard error as ``traceback``.
    """
    cmd = [sys.executable, "-m", module, *args]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False,
                              timeout=timeout_s, cwd=REPO_ROOT)
    except subprocess.TimeoutExpired:
        return {"command": " ".join(cmd), "error": f"timed out after {timeout_s:.0f} s"}
    if proc.returncode != 0:
        return {"command": " ".join(cmd), "error": f"exit code {proc.returncode}",
                "traceback": proc.stderr.splitlines()[-8:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])
