"""What the pipeline loads: the commands a user runs (train, evaluate, simulate) import neither
the research tools (`experiments.research`) nor the FEM generator and its solver
(`data_tools.generate`, `data_tools.fem`), so each can change without touching the pipeline."""

from __future__ import annotations

import subprocess
import sys

from conftest import ROOT

PIPELINE = ("experiments.train", "experiments.evaluate", "experiments.simulate")
FORBIDDEN = ("experiments.research", "data_tools.generate", "data_tools.fem")
LOADED = """import sys
forbidden = sys.argv[1].split(",")
for name in sys.argv[2:]:
    __import__(name)
print(*[m for m in sys.modules if any(m == f or m.startswith(f + ".") for f in forbidden)])
"""


def test_the_pipeline_loads_neither_the_research_tools_nor_the_fem_generator():
    proc = subprocess.run([sys.executable, "-c", LOADED, ",".join(FORBIDDEN), *PIPELINE],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, check=True)
    assert proc.stdout.split() == []
