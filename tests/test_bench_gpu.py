"""experiments/research/bench_gpu.sh: refuses a machine without a GPU in one line, and with
REQUIRE_GPU=0 every part runs at the tiny preset on the CPU and writes its file."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from conftest import ROOT, train_env

SCRIPT = ROOT / "experiments" / "research" / "bench_gpu.sh"


def test_without_a_gpu_the_script_stops_with_one_line(tmp_path):
    env = dict(train_env(tmp_path / "xla"), DOCS=str(tmp_path), PY=sys.executable)
    proc = subprocess.run(["bash", str(SCRIPT)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode != 0
    assert proc.stderr.strip().splitlines() == [
        "bench_gpu.sh: jax backend is 'cpu', not gpu (install a CUDA jaxlib)"]
    assert list(tmp_path.glob("*.json")) == []


def test_every_part_runs_and_writes_its_file(reference, tmp_path):
    docs, runs = tmp_path / "docs", tmp_path / "runs"
    docs.mkdir()
    env = dict(train_env(reference["cache"]), PY=sys.executable, REQUIRE_GPU="0", PRESET="tiny",
               DATA=str(reference["data"]), DOCS=str(docs), RUNS=str(runs),
               MODELS="maven@16x2", SCENES="mbd", TRAIN_STEPS="20", LONG_STEPS="4")
    proc = subprocess.run(["bash", str(SCRIPT), "--rollout-steps", "3", "--repeats", "1"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    bench = json.loads((docs / "benchmarks_gpu.json").read_text())
    assert "maven@16x2" in json.dumps(bench)
    assert (docs / "benchmarks_gpu.md").stat().st_size > 0
    rate = json.loads((docs / "train_rate_gpu.json").read_text())
    assert rate["preset"] == "tiny" and rate["device"].endswith("(jax cpu)")
    assert rate["before"]["overrides"] == ["model.matmul_dtype=float32"]
    assert rate["after"]["overrides"] == ["model.matmul_dtype=bfloat16"]
    assert rate["speedup"] == pytest.approx(rate["after"]["median"] / rate["before"]["median"])
    trained = json.loads((docs / "benchmarks_gpu_train.json").read_text())
    config = json.loads((runs / "gpu_paper_bf16" / "config.json").read_text())
    assert config["model"]["matmul_dtype"] == "bfloat16" and config["train"]["steps"] == 4
    assert math.isfinite(trained["ms_per_step"]) and math.isfinite(trained["rmse_all"]["pos"])
