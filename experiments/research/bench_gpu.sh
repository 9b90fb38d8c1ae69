#!/usr/bin/env bash
# The GPU check in one prepared script, in four parts (each under its own time limit):
#   1. speed benchmark: MAVEN and MGN (override with MODELS=...) at paper sizes on the MBD-, DP-
#      and CG-size scenes, quick settings, no ground-truth solver (it runs on the CPU and is
#      measured by `make bench`) -> docs/benchmarks_gpu.json, docs/benchmarks_gpu.md;
#   2. training rate of the `paper` preset (MAVEN 96 x 15, batch 8) with float32 and with
#      bfloat16 matrix products (model.matmul_dtype), paired, TRAIN_STEPS steps each, on a
#      small generated mbd dataset (made here with every core when data/mbd is absent)
#      -> docs/train_rate_gpu.json (steps/s of both, their ratio, the GPU named);
#   3. a bfloat16 `paper` training of LONG_STEPS steps (a few thousand) evaluated on the test
#      split -> docs/benchmarks_gpu_train.json (its metrics.json: rollout ms/step, errors);
#   4. the `paper` preset's training rate with the whole batch's gradient at once
#      (train.microbatch=0, its default) against 2 scenes at a time (the CPU's faster choice),
#      paired like part 2 -> docs/train_rate_gpu_microbatch.json.
# Parts run in the order 1, 2, 4, 3 (the long training last). Set PARTS=1,2 (etc.) to run some
# of them only: the four time limits add up to more than one 10-minute call.
#
# Needs a CUDA build of jaxlib matching jax 0.10.2 in the environment, e.g.
#   .venv/bin/pip install "jax[cuda12]==0.10.2"
# (not in pyproject.toml: the project's default install is CPU-only). The script stops with a
# one-line message when jax does not see a GPU.
#
# Usage: experiments/research/bench_gpu.sh [extra benchmark flags],
#        env PY=python MODELS=... SCENES=... PARTS=1,2,3,4 TRAIN_STEPS=200 LONG_STEPS=3000
#        LONG_MINUTES=6 PRESET=paper DATA=data/mbd DOCS=docs RUNS=runs
# REQUIRE_GPU=0 runs it on whatever jax sees. tests/test_bench_gpu.py checks every part's
# commands that way with a stand-in for PY (each command's arguments parsed by its own CLI,
# nothing run), so they are known to be accepted before a GPU is lent.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
PARTS=${PARTS:-1,2,3,4}
PRESET=${PRESET:-paper}
DATA=${DATA:-data/mbd}
DOCS=${DOCS:-docs}
RUNS=${RUNS:-runs}
"$PY" -c 'import jax, sys
backend = jax.default_backend()
if backend != "gpu" and sys.argv[1] != "0":
    sys.exit(f"bench_gpu.sh: jax backend is {backend!r}, not gpu (install a CUDA jaxlib)")
print("device:", jax.devices()[0].device_kind)' "${REQUIRE_GPU:-1}"
part() { [[ ",$PARTS," == *",$1,"* ]]; }
mkdir -p "$DOCS"

if part 1; then
  timeout "${BENCH_TIMEOUT:-300}" "$PY" -m experiments.research.benchmark --quick --fem-steps 0 \
    --models "${MODELS:-maven,mgn}" --scenes "${SCENES:-mbd,dp,cg}" \
    --out-json "$DOCS/benchmarks_gpu.json" --out-md "$DOCS/benchmarks_gpu.md" "$@"
fi
if part 2 || part 3 || part 4; then
  [ -f "$DATA/meta.json" ] || "$PY" -m data_tools.generate mbd --out "$DATA" \
    --workers "$(nproc)"
fi
if part 2; then
  timeout "${RATE_TIMEOUT:-300}" "$PY" -m experiments.research.train_rate --preset "$PRESET" \
    --pairs 1 --steps "${TRAIN_STEPS:-200}" --before model.matmul_dtype=float32 \
    --after model.matmul_dtype=bfloat16 --data "$DATA" --runs "$RUNS/gpu_rate" \
    --out "$DOCS/train_rate_gpu.json"
fi
if part 4; then
  timeout "${RATE_TIMEOUT:-300}" "$PY" -m experiments.research.train_rate --preset "$PRESET" \
    --pairs 1 --steps "${TRAIN_STEPS:-200}" --before train.microbatch=2 \
    --after train.microbatch=0 --data "$DATA" --runs "$RUNS/gpu_microbatch_rate" \
    --out "$DOCS/train_rate_gpu_microbatch.json"
fi
if part 3; then
  timeout "${LONG_TIMEOUT:-540}" "$PY" -m experiments.train --preset "$PRESET" \
    --steps "${LONG_STEPS:-3000}" --minutes "${LONG_MINUTES:-6}" --data "$DATA" \
    --run "$RUNS/gpu_paper_bf16" --config.model.matmul_dtype=bfloat16 \
    --config.train.checkpoint_every=500 --quiet
  cp "$RUNS/gpu_paper_bf16/metrics.json" "$DOCS/benchmarks_gpu_train.json"
fi
