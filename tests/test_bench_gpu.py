"""experiments/research/bench_gpu.sh: refuses a machine without a GPU in one line; with
REQUIRE_GPU=0 and `tests/python_stand_in.py` for PY every part's commands are parsed by their
own command lines (the paper preset's config overrides applied), in order, with the files
where the script says, and nothing is run. The commands themselves are tested beside their
modules (test_benchmark, test_train_rate, test_train)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import BENCH_GPU_SCRIPT, ROOT, train_env


def test_without_a_gpu_the_script_stops_with_one_line(tmp_path):
    env = dict(train_env(tmp_path / "xla"), DOCS=str(tmp_path), PY=sys.executable)
    proc = subprocess.run(["bash", str(BENCH_GPU_SCRIPT)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode != 0
    assert proc.stderr.strip().splitlines() == [
        "bench_gpu.sh: jax backend is 'cpu', not gpu (install a CUDA jaxlib)"]
    assert list(tmp_path.glob("*.json")) == []


def test_every_part_gives_its_command_line_arguments_its_cli_accepts(tmp_path,
                                                                    bench_gpu_script):
    proc, commands = bench_gpu_script(tmp_path, "--repeats", "2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert [c["module"] for c in commands] == [
        "experiments.research.benchmark", "data_tools.generate", "experiments.research.train_rate",
        "experiments.research.train_rate", "experiments.train"]
    bench, generate, rate, microbatch, train = (c["args"] for c in commands)
    docs, runs, data = tmp_path / "docs", tmp_path / "runs", tmp_path / "data"
    # 1: the quick benchmark of MAVEN and MGN on the three scene sizes, no solver, extra flags
    assert bench["quick"] and bench["fem_steps"] == 0 and bench["repeats"] == 2
    assert (bench["models"], bench["scenes"]) == ("maven,mgn", "mbd,dp,cg")
    assert (bench["out_json"], bench["out_md"]) == (f"{docs}/benchmarks_gpu.json",
                                                    f"{docs}/benchmarks_gpu.md")
    # the dataset is made (no meta.json in DATA) with every core
    assert generate["family"] == "mbd" and generate["out"] == str(data)
    assert generate["workers"] == os.cpu_count()
    # 2 and 4: paired paper-preset rates; each side's experiments.train command parsed
    for args, key, sides, name in ((rate, "model.matmul_dtype", ("float32", "bfloat16"),
                                    "train_rate_gpu.json"),
                                   (microbatch, "train.microbatch", ("2", "0"),
                                    "train_rate_gpu_microbatch.json")):
        assert (args["preset"], args["pairs"], args["steps"]) == ("paper", 1, 200)
        assert (args["before"], args["after"]) == ([f"{key}={sides[0]}"], [f"{key}={sides[1]}"])
        assert args["out"] == f"{docs}/{name}" and args["data"] == str(data)
        group, field = key.split(".")
        got = [str(args["train_commands"][s][group][field]) for s in ("before", "after")]
        assert got == list(sides)
        assert args["train_commands"]["before"]["train"]["steps"] == 200
    # 3: the long bfloat16 paper training, its metrics copied into DOCS
    config = train["config"]
    assert train["args"]["preset"] == "paper" and train["args"]["run"] == f"{runs}/gpu_paper_bf16"
    assert config["model"]["matmul_dtype"] == "bfloat16"
    assert (config["train"]["steps"], config["train"]["minutes"]) == (3000, 6.0)
    assert config["train"]["checkpoint_every"] == 500
    copied = json.loads((docs / "benchmarks_gpu_train.json").read_text())
    assert copied["command"][:1] == ["experiments.train"] and "--run" in copied["command"]
    assert copied["command"][copied["command"].index("--run") + 1] == f"{runs}/gpu_paper_bf16"


def test_parts_are_chosen_and_a_bad_argument_stops_the_script(tmp_path, bench_gpu_script):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "meta.json").write_text("{}")
    proc, commands = bench_gpu_script(tmp_path, PARTS="4", TRAIN_STEPS="40", PRESET="small")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert [c["module"] for c in commands] == ["experiments.research.train_rate"]  # data there
    assert commands[0]["args"]["train_commands"]["after"]["train"]["steps"] == 40
    proc, commands = bench_gpu_script(tmp_path, PARTS="1", MODELS="maven,nosuch")
    assert proc.returncode != 0 and commands == []
    assert "unknown model 'nosuch'" in proc.stderr
    proc, commands = bench_gpu_script(tmp_path, PARTS="2", TRAIN_STEPS="10")  # train_rate's
    assert proc.returncode != 0 and commands == []  # own check after its parser
    assert "--steps must be at least 20" in proc.stderr
    proc, commands = bench_gpu_script(tmp_path, PARTS="4", PRESET="huge")
    assert proc.returncode != 0 and commands == []
    assert "huge" in proc.stderr
