"""Entry point of the benchmark suites.

Run from the repository root::

    python -m benchmarks.run --suite all               # every suite, then publish
    python -m benchmarks.run --suite speed --quick     # one suite, smoke-test sizes
    python -m benchmarks.run --suite all --quick --out "$(mktemp -d)"   # CI

Each suite is the module ``benchmarks.suites.<name>``, imported only when it runs, with a
function ``run(ctx)`` that saves its results through :meth:`benchmarks._common.Context.save`.
A suite that fails (or whose module does not exist) is reported and the others still run; the
exit code is non-zero if any did. Every run writes ``run.json`` and ``run.md`` (status and wall
time of each suite, and the total) to the results directory: ``--out``, else
``benchmarks/results`` for a full run and the git-ignored ``benchmarks/results-quick`` for a
``--quick`` one, so that smoke-test figures never replace the published ones. A complete
non-quick ``all`` run into ``benchmarks/results`` then calls :mod:`benchmarks.publish`, which
rewrites the README's benchmark block and the generated docs page; ``--out`` elsewhere never
touches them.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from ._common import (
    DEFAULT_OUT,
    QUICK_OUT,
    Context,
    log,
    markdown_table,
    stamp,
    stamp_lines,
    to_jsonable,
)

#: Every suite, in the order ``--suite all`` runs them.
SUITES = ("fidelity", "gameplay", "heldout", "influence", "speed", "stream", "verify",
          "regression", "scale")
#: Lines of a failing suite's traceback kept in ``run.json`` / ``run.md``.
TRACEBACK_LINES = 12


def _is_missing_module(exc: ModuleNotFoundError, module: str) -> bool:
    """Whether ``exc`` says ``module`` itself is missing (not a module it imports)."""
    return exc.name == module


def run_suite(name: str, ctx: Context) -> dict[str, Any]:
    """Import ``benchmarks.suites.<name>`` and call its ``run(ctx)``.

    Parameters
    ----------
    name : str
        Suite name.
    ctx : Context
        The run's context; the suite gets a copy with its own start time.

    Returns
    -------
    entry : dict
        ``status`` (``ok``, ``missing`` or ``failed``), ``seconds``, and for a failure the
        error line and the last lines of its traceback.
    """
    module_name = f"benchmarks.suites.{name}"
    start = time.perf_counter()
    log(f"suite {name}: start")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if _is_missing_module(exc, module_name):
            log(f"suite {name}: MISSING (no module {module_name})")
            return {"status": "missing", "seconds": 0.0,
                    "error": f"no module {module_name}"}
        return _failure(name, exc, start)
    except Exception as exc:  # an import-time failure of the suite is that suite's failure
        return _failure(name, exc, start)
    try:
        module.run(ctx.fresh())
    except Exception as exc:  # reported, and the other suites still run
        return _failure(name, exc, start)
    seconds = time.perf_counter() - start
    log(f"suite {name}: ok in {seconds:.1f} s")
    return {"status": "ok", "seconds": round(seconds, 2)}


def _failure(name: str, exc: BaseException, start: float) -> dict[str, Any]:
    """The ``failed`` entry of a suite that raised ``exc``, logged with its traceback tail."""
    seconds = time.perf_counter() - start
    lines = "".join(traceback.format_exception(exc)).rstrip().splitlines()
    tail = lines[-TRACEBACK_LINES:]
    log(f"suite {name}: FAILED after {seconds:.1f} s: {type(exc).__name__}: {exc}")
    print("\n".join("    " + line for line in tail), file=sys.stderr, flush=True)
    return {"status": "failed", "seconds": round(seconds, 2),
            "error": f"{type(exc).__name__}: {exc}", "traceback": tail}


def write_summary(ctx: Context, suites: dict[str, dict[str, Any]], total: float,
                  argv: list[str]) -> None:
    """Write ``run.json`` and ``run.md``: each suite's status and wall time, and the total.

    Suites run separately into the same directory accumulate: every suite keeps the entry of
    its latest run, with that run's command, so the table states the time of each result file
    present. :func:`main` calls it after every suite with the run's wall time so far, so a
    run stopped part-way still records the suites it finished.
    """
    ctx.out.mkdir(parents=True, exist_ok=True)
    st = stamp(ctx)
    st["run_seconds"] = round(total, 2)
    command = f"python -m benchmarks.run {' '.join(argv)}"
    path = ctx.out / "run.json"
    latest: dict[str, Any] = {}
    if path.is_file():
        try:
            latest = json.loads(path.read_text())["data"]["suites"]
        except (ValueError, KeyError, TypeError):
            latest = {}
    for name, entry in suites.items():
        latest[name] = {**entry, "command": command, "finished": st.get("date_utc")}
    payload = {"stamp": st, "data": {"argv": argv, "suites": latest,
                                     "total_seconds": round(total, 2)}}
    path.write_text(json.dumps(to_jsonable(payload), indent=2) + "\n")
    md = ["# Benchmark run", "", *stamp_lines(st), "",
          f"Last command: `{command}` ({round(total, 1)} s)", "", latest_runs_table(latest)]
    for name, e in latest.items():
        if e["status"] == "failed" and "traceback" in e:
            md += [f"## {name} failed", "", "```", *e["traceback"], "```", ""]
    (ctx.out / "run.md").write_text("\n".join(md))


def latest_runs_table(suites: dict[str, dict[str, Any]]) -> str:
    """The Markdown table of each suite's latest run, and the sum of their wall times.

    Parameters
    ----------
    suites : dict
        ``run.json``'s ``data["suites"]``: per suite, the entry of its latest run.

    Returns
    -------
    table : str
        Status, wall time, finishing date, command and error of each suite. The last row sums
        the wall times: the suites may come from separate invocations, so this is the time of
        every result present, not of one run (``run.json``'s ``total_seconds``).
    """
    rows = [[name, e["status"], round(e["seconds"], 1), e.get("finished", ""),
             e.get("command", ""), e.get("error", "")] for name, e in suites.items()]
    rows.append(["sum of the latest runs", "",
                 round(sum(e["seconds"] for e in suites.values()), 1), "", "", ""])
    return markdown_table(["Suite", "Status", "Wall time (s)", "Finished (UTC)", "Command",
                           "Error"], rows)


def _positive_int(text: str) -> int:
    """``--jobs``' type: an integer >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.run",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True, nargs="+", choices=(*SUITES, "all"),
                        help="suite(s) to run, or all of them in order")
    parser.add_argument("--quick", action="store_true",
                        help="small sizes and one seed: a smoke test, not figures to quote")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="seeds (default 0 1 2; 0 with --quick)")
    parser.add_argument("--envs", nargs="+", default=None,
                        help="only these environments in the suites that loop over them")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"results directory (default {DEFAULT_OUT}, with --quick "
                             f"{QUICK_OUT}); README and docs are published only from "
                             f"{DEFAULT_OUT}")
    parser.add_argument("--jobs", type=_positive_int, default=1,
                        help="worker processes for the suites whose runs are independent "
                             "(heldout); the figures do not depend on it")
    parser.add_argument("--no-publish", action="store_true",
                        help="do not publish after a full 'all' run")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the selected suites; returns the exit code (non-zero if any suite failed)."""
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    ctx = Context.make(quick=args.quick, seeds=args.seeds, out=args.out, envs=args.envs,
                       jobs=args.jobs)
    names = SUITES if "all" in args.suite else tuple(dict.fromkeys(args.suite))
    log(f"suites {', '.join(names)}; quick={ctx.quick}; seeds={ctx.seeds}; envs={ctx.envs}; "
        f"jobs={ctx.jobs}; out={ctx.out}")
    if ctx.quick and args.out is None:
        log(f"quick run: results go to {ctx.out}, not to the published {DEFAULT_OUT}")
    start = time.perf_counter()
    results: dict[str, dict[str, Any]] = {}
    for name in names:
        results[name] = run_suite(name, ctx)
        # Recorded as each suite ends, so a run stopped part-way keeps the finished ones'.
        write_summary(ctx, {name: results[name]}, time.perf_counter() - start, argv)
    total = time.perf_counter() - start
    bad = [n for n, e in results.items() if e["status"] != "ok"]
    log(f"done in {total:.1f} s; " + (f"not ok: {', '.join(bad)}" if bad else "all ok")
        + f"; results in {ctx.out}")
    default_out = ctx.out.resolve() == DEFAULT_OUT.resolve()
    if "all" in args.suite and not ctx.quick and default_out and not args.no_publish:
        from . import publish

        publish.main([])
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
