"""`python -m experiments.research.docs_check [--root DIR]` (`make docs-check`): are the generated
pages in step with their JSON, and is each JSON newer than the code it describes?

Two checks per generated page (PAGES):
- in step: the page equals what its generator renders now from its JSON (docs/study.md and
  docs/study.json from docs/study/*.json and the studies docs/study.json records;
  docs/benchmarks.md from docs/benchmarks.json and docs/study.json; docs/benchmarks_scaling.md
  from docs/benchmarks_scaling.json);
- fresh: the JSON's `provenance` (`experiments.research.provenance.record`: the commit and a hash
  of the source files it describes) holds the hash of those files now. A JSON without the
  record is stale too.

Every problem is one line naming the page and exits 1; nothing found exits 0. Not part of
`make test`: a page goes stale whenever the code it times changes, which is news for whoever
regenerates it, not a failure of the code.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

from experiments.research import provenance


def first_difference(have: str, want: str) -> str:
    """'line N (page '...x', render '...y')': where the page and its render first differ."""
    a, b = have.splitlines(), want.splitlines()
    n = next((k for k, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
    x, y = (lines[n] if n < len(lines) else None for lines in (a, b))
    col = next((k for k, (u, v) in enumerate(zip(x, y)) if u != v), min(len(x), len(y))) \
        if x is not None and y is not None else 0
    cut = lambda line: "the end" if line is None else repr(line[max(0, col - 10):col + 30])
    return f"line {n + 1} (page {cut(x)}, render {cut(y)})"


def stale(json_path: Path, data: dict, root: Path, regenerate: str) -> list[str]:
    """A line when the JSON has no provenance or its recorded code hash is not the code's now
    (`regenerate`: how to make it again, the end of the line)."""
    name = json_path.relative_to(root).as_posix()
    code = (data.get("provenance") or {}).get("code") or {}
    if not code.get("sha256"):
        return [f"{name}: stale: no record of the code it was made with (provenance.code); "
                f"{regenerate}"]
    now = provenance.code_hash(code["patterns"], root)
    if now != code["sha256"]:
        commit = data["provenance"].get("commit")
        commit = commit[:7] if commit else "an unrecorded commit"
        files = ", ".join(p for p in code["patterns"] if not p.startswith("!"))
        left_out = [p[1:] for p in code["patterns"] if p.startswith("!")]
        files += f" (not {', '.join(left_out)})" if left_out else ""
        return [f"{name}: stale: {files} changed since {commit} (code "
                f"sha256 {code['sha256'][:12]}, now {now[:12]}); {regenerate}"]
    return []


def out_of_step(page: Path, text: str, root: Path, source: str) -> list[str]:
    """A line when `page`'s text is not `text`, the render from `source`."""
    name = page.relative_to(root).as_posix()
    if not page.exists():
        return [f"{name}: missing (rendered from {source})"]
    have = page.read_text()
    if have == text:
        return []
    return [f"{name}: out of step with {source}: the render differs at "
            f"{first_difference(have, text)}"]


def check_study(root: Path) -> list[str]:
    """docs/study.md and docs/study.json against docs/study/*.json; docs/study.json's code."""
    from experiments.research import study

    docs = root / "docs"
    path = docs / "study.json"
    if not path.exists():
        return ["docs/study.json: missing"]
    saved = json.loads(path.read_text())
    studies = study.recorded_studies(docs)
    records = study.studied_records(docs / "study", studies)
    want = json.loads(json.dumps(study.study_json(records, studies)))
    problems = []
    if {k: v for k, v in saved.items() if k != "provenance"} != want:
        problems.append("docs/study.json: out of step with docs/study/*.json; regenerate with "
                        "`python -m experiments.research.study --report-only`")
    plot = study.CURVE_PLOT if study.curve_panels(records) else None
    long = study.long_records(docs / "study", studies)
    long_plot = study.LONG_CURVE_PLOT if long else None
    problems += out_of_step(docs / "study.md",
                            study.markdown(records, studies, plot, long, long_plot), root,
                            "docs/study.json and docs/study/*.json")
    return problems + stale(path, saved, root, "regenerate with `python -m "
                            "experiments.research.study --report-only` (after retraining the rows "
                            "the change touches: `make study`)")


def check_benchmarks(root: Path) -> list[str]:
    """docs/benchmarks.md against docs/benchmarks.json and docs/study.json (its speed against
    error); docs/benchmarks.json's code."""
    from experiments.research.benchmark import report

    path = root / "docs" / "benchmarks.json"
    if not path.exists():
        return ["docs/benchmarks.json: missing"]
    result = json.loads(path.read_text())
    study_json = root / "docs" / report.STUDY_JSON
    return (out_of_step(root / "docs" / "benchmarks.md",
                        report.markdown(result, report.load_study(study_json)), root,
                        "docs/benchmarks.json and docs/study.json (`python -m "
                        "experiments.research.benchmark --report-only`)")
            + stale(path, result, root, "regenerate with `make bench QUICK=1`"))


def check_scaling(root: Path) -> list[str]:
    """docs/benchmarks_scaling.md against docs/benchmarks_scaling.json; that JSON's code."""
    from experiments.research.benchmark import scaling

    path = root / scaling.OUT_JSON
    if not path.exists():
        return [f"{scaling.OUT_JSON.as_posix()}: missing"]
    result = json.loads(path.read_text())
    figure = scaling.figure_link(scaling.OUT_MD, scaling.OUT_PNG)
    return (out_of_step(root / scaling.OUT_MD, scaling.markdown(result, figure), root,
                        f"{scaling.OUT_JSON.as_posix()}")
            + stale(path, result, root, "regenerate with `make bench-scaling QUICK=1`"))


class Page(NamedTuple):
    name: str
    check: Callable[[Path], list[str]]


PAGES = (Page("docs/study.md", check_study), Page("docs/benchmarks.md", check_benchmarks),
         Page("docs/benchmarks_scaling.md", check_scaling))


def check(root: Path | None = None, pages: Sequence[Page] = PAGES) -> list[str]:
    """Every problem of every page under `root` (default: this checkout), one line each."""
    return [line for page in pages for line in page.check(root or provenance.ROOT)]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.research.docs_check",
                                description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=None,
                   help="the repository's root (default: this checkout)")
    a = p.parse_args(argv)
    problems = check(a.root.resolve() if a.root else None)
    for line in problems:
        print(line)
    if not problems:
        print(f"docs-check: {', '.join(page.name for page in PAGES)} in step and fresh")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
