"""Where a generated figure comes from: the commit and a hash of the source files it describes.

A writer of a generated JSON (the benchmark, the study) stores `record(patterns, command)` under
its `provenance` key; `experiments.research.docs_check` compares the recorded hash with the same
files now and reports the JSON as stale when they differ (or when it has no record).
"""

from __future__ import annotations

import hashlib
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def source_files(patterns: Sequence[str], root: Path | None = None) -> list[Path]:
    """The files of `patterns` (globs relative to `root`, default ROOT; `**` allowed; a pattern
    starting with "!" leaves its files out), sorted, no duplicates; `__pycache__` left out."""
    root = root or ROOT
    glob = lambda pattern: {p for p in root.glob(pattern)  # noqa: E731
                            if p.is_file() and "__pycache__" not in p.parts}
    found = set().union(*(glob(p) for p in patterns if not p.startswith("!")))
    return sorted(found.difference(*(glob(p[1:]) for p in patterns if p.startswith("!"))))


def code_hash(patterns: Sequence[str], root: Path | None = None) -> str:
    """sha256 over each file's path relative to `root` (default ROOT) and its bytes, in path
    order (a file added, removed, renamed or edited changes it)."""
    root = root or ROOT
    h = hashlib.sha256()
    for path in source_files(patterns, root):
        h.update(path.relative_to(root).as_posix().encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()


def git_commit(root: Path | None = None) -> str | None:
    """`git rev-parse HEAD` of `root` (default ROOT); None outside a git checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root or ROOT, capture_output=True,
                             text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip() or None


def command(module: str, argv: Sequence[str] | None = None) -> str:
    """The shell command `python -m module ARGS` that ran (ARGS: `argv`, default the process's)."""
    return shlex.join(["python", "-m", module, *(sys.argv[1:] if argv is None else argv)])


def record(patterns: Sequence[str], command: str, root: Path | None = None) -> dict:
    """The provenance of a JSON written now: command, host, date, commit and the code hash."""
    return {"command": command, "host": platform.node(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "commit": git_commit(root),
            "code": {"patterns": list(patterns), "sha256": code_hash(patterns, root)}}
