"""Publish the benchmark results: the README's benchmark block and the docs' benchmark page.

Run from the repository root, after the suites have written ``benchmarks/results/``::

    python -m benchmarks.publish

It reads ``<results>/<suite>.json`` and ``<results>/<suite>.md`` of every suite that has them
(missing suites are skipped) and

* replaces the text between ``<!-- benchmarks:start -->`` and ``<!-- benchmarks:end -->`` in
  ``README.md`` with each suite's headline tables, their notes and the suite's stamp, then the
  wall time of each suite's latest run and their sum (from ``<results>/run.json``);
* writes ``docs/_generated/benchmarks.inc`` (every table of every suite, in reStructuredText,
  included by ``docs/benchmarks.rst``) and copies the suites' PNG plots
  (``<suite>_*.png``) next to it.

Nothing in the tables is typed by hand: they are the sections of the suites' Markdown files.
Each suite's section, and the log, say whether it was measured on the current package source
(its stamp's ``sklearn_qbsp_source_sha256`` equals :func:`benchmarks._common.source_digest`),
so results left stale by a change of the package are published as such, not silently.
A suite picks its headline sections with ``data["headline"]`` (a list of section titles) in
its JSON; otherwise :data:`HEADLINES` decides, and failing that its first section is used.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import re
import shutil
from pathlib import Path
from typing import Any

from ._common import DEFAULT_OUT, REPO_ROOT, log, source_digest
from .run import latest_runs_table

#: Suites in the order they are published (``cartpole_proof``: :mod:`benchmarks.cartpole_proof`,
#: stamped like a suite but run on its own).
ORDER = ("fidelity", "gameplay", "heldout", "speed", "stream", "scale", "regression", "verify",
         "cartpole_proof", "influence")
#: Section titles of the Markdown file shown in the README, per suite (prefix match).
HEADLINES = {
    "fidelity": ("Fidelity on", "Where Q-BSP does not beat a peer"),
    "gameplay": ("Average return per episode", "Last and best iterate", "Rollout throughput"),
    "heldout": ("Targets on held-out oracles", "Held-out oracles"),
    "speed": ("Throughput and accuracy", "Ratios against a peer"),
    "stream": ("Targets of the online learner",),
    "scale": ("Targets and ratios of the scale suite",),
    "regression": ("Held-out R^2", "Oblique step"),
    "verify": ("Verification time",),
}
#: Titles of the suites' sections in the README and the docs.
TITLES = {
    "fidelity": "Fidelity to the oracle",
    "gameplay": "Gameplay",
    "heldout": "Gameplay on held-out oracles (the zoo)",
    "speed": "Speed",
    "stream": "Streaming (partial_fit)",
    "scale": "Scaling (curved stream, high dimension, Acrobot distillation)",
    "regression": "General regression",
    "verify": "Formal verification",
    "cartpole_proof": "Formal verification of one CartPole student",
    "influence": "Influence",
}
#: PNG plots shown first, per suite; every other ``<suite>_*.png`` follows in name order.
FIGURES = {"gameplay": ("gameplay_leaves.png",)}
START, END = "<!-- benchmarks:start -->", "<!-- benchmarks:end -->"
README = REPO_ROOT / "README.md"
DOCS_GENERATED = REPO_ROOT / "docs" / "_generated"


def parse_sections(markdown: str) -> list[tuple[str, str]]:
    """The ``## title`` sections of a suite's Markdown file as ``(title, body)`` pairs."""
    sections: list[tuple[str, list[str]]] = []
    for line in markdown.splitlines():
        if line.startswith("## "):
            sections.append((line[3:].strip(), []))
        elif sections:
            sections[-1][1].append(line)
    return [(title, "\n".join(body).strip("\n")) for title, body in sections]


def load_suite(results: Path, suite: str, digest: str) -> dict[str, Any] | None:
    """A suite's stamp, Markdown sections, headline, figures and freshness, or None if absent.

    Parameters
    ----------
    results : Path
        Results directory.
    suite : str
        Suite name.
    digest : str
        :func:`benchmarks._common.source_digest` of the package source being published.

    Returns
    -------
    suite : dict or None
        ``suite``, ``stamp``, ``sections``, ``headline``, ``figures`` and ``current``: whether
        the stamp's source digest is ``digest`` (None when the stamp has none).
    """
    json_path, md_path = results / f"{suite}.json", results / f"{suite}.md"
    if not json_path.is_file() or not md_path.is_file():
        return None
    payload = json.loads(json_path.read_text())
    sections = parse_sections(md_path.read_text())
    data = payload.get("data") or {}
    wanted = data.get("headline") if isinstance(data, dict) else None
    wanted = wanted or HEADLINES.get(suite)
    if wanted:
        headline = [s for s in sections if any(s[0].startswith(w) for w in wanted)]
    else:
        headline = sections[:1]
    st = payload.get("stamp") or {}
    measured = st.get("sklearn_qbsp_source_sha256")
    return {"suite": suite, "stamp": st, "sections": sections,
            "headline": headline or sections[:1],
            "figures": _figures(results, suite),
            "current": None if measured is None else measured == digest}


def _figures(results: Path, suite: str) -> list[str]:
    """The suite's PNG files in ``results``: those of :data:`FIGURES` first, then the rest."""
    found = sorted(p.name for p in results.glob(f"{suite}_*.png"))
    first = [f for f in FIGURES.get(suite, ()) if f in found]
    return first + [f for f in found if f not in first]


def stamp_sentence(st: dict[str, Any]) -> str:
    """One line naming the commit, machine, seeds, date and run time of a result file."""
    git = st.get("git") or {}
    commit = (git.get("commit") or "unknown")[:10]
    dirty = " + uncommitted changes" if git.get("dirty") else ""
    seeds = ", ".join(str(s) for s in st.get("seeds", []))
    quick = " **Quick (smoke-test) run: sizes too small to quote.**" if st.get("quick") else ""
    return (f"sklearn-qbsp {st.get('sklearn_qbsp')} at {commit}{dirty}; "
            f"{st.get('cpu_model')}, {st.get('cpu_count')} CPUs; seeds {seeds}; "
            f"{st.get('date_utc')}; suite run time {st.get('run_seconds')} s.{quick}")


def freshness(current: bool | None) -> str:
    """Whether a suite was measured on the package source being published, as a phrase."""
    if current is None:
        return "unknown (its stamp has no source digest)"
    return "yes" if current else "no: the package changed since, these results may be stale"


def source_sentence(s: dict[str, Any]) -> str:
    """The files a suite's published tables and stamp are read from, its stamp sentence, and
    whether it was measured on the current package source."""
    name, fresh = s["suite"], freshness(s["current"])
    return (f"Tables from `benchmarks/results/{name}.md`, stamp from "
            f"`benchmarks/results/{name}.json`: {stamp_sentence(s['stamp'])} "
            f"Measured on the current package source (checked when published): "
            f"{fresh if s['current'] is not False else f'**{fresh}**'}.")


def readme_block(suites: list[dict[str, Any]], run: dict[str, Any] | None) -> str:
    """The Markdown put between the README markers."""
    lines = ["", "<!-- Generated by `python -m benchmarks.publish` from benchmarks/results/; "
             "do not edit by hand. -->", ""]
    if not suites:
        lines += ["No benchmark results yet: run `python -m benchmarks.run --suite all`.", ""]
    for s in suites:
        lines += [f"### {TITLES.get(s['suite'], s['suite'])}", "", source_sentence(s), ""]
        for title, body in s["headline"]:
            lines += [f"**{title}**", "", body, ""]
        for fig in s["figures"]:
            lines += [f"![{fig}](benchmarks/results/{fig})", ""]
    if run:
        lines += ["**Wall time of each suite's latest run** (from `benchmarks/results/run.json`; "
                  "the suites may come from separate invocations)", "",
                  latest_runs_table(run["data"]["suites"]), ""]
    return "\n".join(lines)


def replace_block(text: str, block: str) -> str:
    """``text`` with the part between :data:`START` and :data:`END` replaced by ``block``."""
    start, end = text.find(START), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"README has no {START} ... {END} block")
    return text[:start + len(START)] + "\n" + block.strip("\n") + "\n\n" + text[end:]


# --------------------------------------------------------------------------- reStructuredText

_CODE = re.compile(r"`([^`]+)`")
_BOLD = re.compile(r"\*\*(.+?)\*\*")


def _rst_text(text: str) -> str:
    """Markdown inline text to reStructuredText: code spans, bold, the rest escaped."""
    out = []
    for i, part in enumerate(_CODE.split(text)):
        if i % 2:
            out.append(f"``{part}``")
            continue
        part = part.replace("\\|", "|").replace("\\", "\\\\")
        bolds = _BOLD.split(part)
        for j, piece in enumerate(bolds):
            piece = piece.replace("*", "\\*").replace("|", "\\|").replace("`", "\\`")
            piece = re.sub(r"(\w)_(?=\W|$)", r"\1\\_", piece)
            out.append(f"**{piece}**" if j % 2 and piece.strip() else piece)
    return "".join(out)


def _split_row(line: str) -> list[str]:
    """Cells of a Markdown table row (``\\|`` is a literal bar)."""
    cells = re.split(r"(?<!\\)\|", line.strip().strip("|")) if line.strip() != "|" else []
    return [c.strip() for c in cells]


def markdown_to_rst(body: str, title: str) -> str:
    """A section body (tables and paragraphs) as reStructuredText ``csv-table`` and text."""
    out: list[str] = []
    lines = body.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                cells = _split_row(lines[i])
                if not all(re.fullmatch(r":?-+:?", c) for c in cells if c):
                    rows.append(cells)
                i += 1
            buf = io.StringIO()
            writer = csv.writer(buf, quoting=csv.QUOTE_ALL, lineterminator="\n")
            for row in rows:
                writer.writerow([_rst_text(c) for c in row])
            out += [f".. csv-table:: {_rst_text(title)}", "   :header-rows: 1", ""]
            out += ["   " + r for r in buf.getvalue().splitlines()]
            out.append("")
            continue
        if line.strip():
            out.append(_rst_text(line))
        else:
            out.append("")
        i += 1
    return "\n".join(out).strip("\n") + "\n"


def docs_include(suites: list[dict[str, Any]]) -> str:
    """The reStructuredText included by ``docs/benchmarks.rst``: every suite, every table."""
    lines = [".. Generated by ``python -m benchmarks.publish``; do not edit by hand.", ""]
    if not suites:
        lines += ["No benchmark results yet.", ""]
    for s in suites:
        title = TITLES.get(s["suite"], s["suite"])
        lines += [title, "-" * len(title), "", _rst_text(source_sentence(s)), ""]
        for fig in s["figures"]:
            lines += [f".. image:: _generated/{fig}", f"   :alt: {fig}", ""]
        for sec_title, body in s["sections"]:
            lines += [_rst_text(sec_title), "~" * len(_rst_text(sec_title)), "",
                      markdown_to_rst(body, sec_title), ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def publish(results: Path = DEFAULT_OUT, readme: Path = README,
            docs_dir: Path = DOCS_GENERATED) -> list[str]:
    """Rewrite the README block and the docs include from ``results``.

    Returns
    -------
    suites : list of str
        The suites that had results.
    """
    digest = source_digest()
    suites = [s for name in ORDER if (s := load_suite(results, name, digest)) is not None]
    for s in suites:
        log(f"{s['suite']}: measured on the current package source: "
            f"{freshness(s['current'])}")
    run_path = results / "run.json"
    run = json.loads(run_path.read_text()) if run_path.is_file() else None
    readme.write_text(replace_block(readme.read_text(), readme_block(suites, run)))
    docs_dir.mkdir(parents=True, exist_ok=True)
    (docs_dir / "benchmarks.inc").write_text(docs_include(suites))
    for s in suites:
        for fig in s["figures"]:
            shutil.copyfile(results / fig, docs_dir / fig)
    names = [s["suite"] for s in suites]
    log(f"published {', '.join(names) or 'no suites'} to {readme.name} and "
        f"{docs_dir.relative_to(REPO_ROOT) if docs_dir.is_relative_to(REPO_ROOT) else docs_dir}")
    return names


def main(argv: list[str] | None = None) -> None:
    """Command line: ``--results``, ``--readme``, ``--docs-dir``."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.publish",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--readme", type=Path, default=README)
    parser.add_argument("--docs-dir", type=Path, default=DOCS_GENERATED)
    args = parser.parse_args(argv)
    publish(args.results, args.readme, args.docs_dir)


if __name__ == "__main__":
    main()
